"""A rotation branch on zoom-in crops of the image, and the runner of the rotation ladder (docs/training.md).

The network reads a perspective crop of the image around an object (:mod:`caret.crops`), optionally with the
object's mask as a fourth channel and the background blacked out, and predicts the rotation the crop shows,
``R_crop_obj`` (allocentric), as ``hypotheses`` 6D rotations with a score each. Training uses a relaxed
winner-takes-all point loss (the best hypothesis gets almost all the weight, so views that two poses far apart
explain equally leave two hypotheses instead of their mean) and cross-entropy on the scores; the output is the
best-scored hypothesis, turned back into the camera frame.

The ladder of docs/training.md trains this branch alone on stored frames (:mod:`caret.ladder`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caret.blocks import BasicBlock
from caret.crops import boxes_to_centres, crop_camera, crop_pixels, jitter_boxes, roll, sample_frames
from caret.metrics import axis_angle_deg
from caret.rotations import geodesic_angle, random_rotations, sixd_to_matrix
from caret.shapes import CATEGORIES


@dataclass(frozen=True)
class CropRotationConfig:
    """A crop rotation branch and how its crops are made.

    Attributes:
        crop_size: side S of the input crop, pixels.
        context: crop side as a multiple of the object's box side (CDPN: 1.5).
        width: channels of the first encoder stage (stages w, 2w, 4w, 8w down to S / 16).
        hidden: width of the head's MLP.
        num_categories: one head per category.
        hypotheses: rotations predicted per object (1: plain regression).
        masked: add the object's mask as a fourth channel and black out everything else.
        unmasked: with ``masked``, also the crop's image as it is (three more channels after the mask), so that a
            mask that misses part of its object, or claims a neighbour's pixels, hides nothing from the network
            (docs/training.md, row B10; ``False`` in every preset, so the thesis's method is unchanged).
        allocentric: crops through the virtual camera aimed at the box (``False``: an affine cut of the image,
            labels stay egocentric).
        inplane_deg: in-plane roll augmentation, uniform in ``[-inplane_deg, inplane_deg]``.
        jitter: dynamic zoom-in (box centre +-0.25 of its side, side x U[0.75, 1.25]) during training.
        wta_epsilon: weight shared by the hypotheses that are not the best (relaxed winner-takes-all).
        signature_features: size of a shape signature (CaRET's PointNet) that the head also reads; 0: none.
        bins: 0, or the number of fixed anchor rotations (spread over SO(3) by farthest-point sampling): the
            head then scores every anchor (cross-entropy against soft labels around the truth) and predicts a
            residual rotation per anchor; the hypotheses are ``anchor @ residual`` (``hypotheses`` is unused).
        bin_sigma_deg: width of the soft labels, degrees (0: the anchors' median nearest-neighbour angle).
        classify: also name the crop's category (a linear head on the crop's features, without the shape
            signature): how CaRET with a class-agnostic foreground tells its objects apart
            (:mod:`caret.instances`).
        reject: the classifier also has a "no object" class (index ``num_categories``), trained on the candidates
            that stand in for no object (distractors, fragments, duplicates; :func:`caret.instances.match_to_truth`
            with ``TrainConfig.crop_masks == "matched"``), so that a slot prefers a real object (with ``classify``; CaRET
            sets ``classify`` with ``segmentation == "foreground"``).
        mask_head: the crop translation's encoder also predicts the object's visible mask in the crop, at ``S / 4``
            (:class:`CropMaskHead`; trained by ``train-branches --mask-head`` against the true mask in the crop, whatever
            mask the crop was cut at; ``train``'s steps leave it as it is), from which CaRET's ``refine_masks`` takes
            the objects' masks again (docs/training.md, row R10; ``False`` in every preset, so the thesis's method is
            unchanged).
        namer: a second encoder and classifier, with a "no object" class, that name the candidates once it is
            started (:meth:`CropRotationNet.start_namer`: a copy of the crop branch's encoder and classifier),
            trained alone on the model's own candidates (``TrainConfig.naming_epochs``) while the rotation's
            encoder stays as it is (with ``classify``; docs/training.md, row F6). Until it is started the crop
            branch's own classifier names them.
    """

    crop_size: int = 64
    context: float = 1.5
    width: int = 32
    hidden: int = 256
    num_categories: int = len(CATEGORIES)
    hypotheses: int = 1
    masked: bool = True
    unmasked: bool = False
    allocentric: bool = True
    inplane_deg: float = 180.0
    jitter: bool = True
    wta_epsilon: float = 0.05
    signature_features: int = 0
    bins: int = 0
    bin_sigma_deg: float = 0.0
    classify: bool = False
    reject: bool = False
    namer: bool = False
    mask_head: bool = False

    def __post_init__(self):
        if self.crop_size < 16 or self.crop_size % 16:
            raise ValueError(f"crop_size must be a multiple of 16 (>= 16), got {self.crop_size}")
        if self.unmasked and not self.masked:
            raise ValueError("unmasked adds the image beside the masked one: it needs masked=True")
        if min(self.width, self.hidden, self.num_categories, self.hypotheses) < 1 or self.context <= 0 or self.bins < 0:
            raise ValueError(f"sizes must be positive: {self}")


def crop_channels(config: CropRotationConfig) -> int:
    """Channels of :func:`make_crops`' crops: RGB (3); masked: RGB outside the mask blacked out, and the mask (4);
    unmasked too: those and the RGB as it is (7)."""
    return 3 + int(config.masked) + 3 * int(config.unmasked)


def widen_stem(weight: Tensor, channels: int) -> Tensor:
    """A stem convolution's ``(out, c, k, k)`` weight for ``channels >= c`` input channels, the new ones at zero.

    The wider stem computes exactly what the narrow one did on the first ``c`` channels, so a trained crop
    encoder can start learning from more inputs (e.g. ``unmasked``) without losing what it knows.
    """
    if channels < weight.shape[1]:
        raise ValueError(f"a stem of {weight.shape[1]} input channels cannot narrow to {channels}")
    return torch.cat((weight, weight.new_zeros(weight.shape[0], channels - weight.shape[1], *weight.shape[2:])), 1)


class CropEncoder(nn.Module):
    """``crops (B, C, S, S) -> features (B, hidden)``: a stem and four ResNet stages (w, 2w, 4w, 8w channels, down
    to S / 16), flattened into an MLP layer."""

    def __init__(self, config: CropRotationConfig):
        super().__init__()
        w, c_in = config.width, crop_channels(config)
        self.stem = nn.Sequential(
            nn.Conv2d(c_in, w, 3, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)
        )
        stages, c = [], w
        for cout in (w, 2 * w, 4 * w, 8 * w):  # S -> S/2 -> S/4 -> S/8 -> S/16
            stages.append(nn.Sequential(BasicBlock(c, cout, 2), BasicBlock(cout, cout)))
            c = cout
        self.stages = nn.Sequential(*stages)
        side = config.crop_size // 16
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(c * side * side, config.hidden), nn.ReLU(inplace=True))

    def forward(self, crops: Tensor) -> Tensor:
        return self.mlp(self.stages(self.stem(crops)))

    def features_and_maps(self, crops: Tensor) -> tuple[Tensor, list[Tensor]]:
        """``(features (B, hidden), maps)``: the features and every stage's output, ``(B, w * 2^i, S / 2^(i+1), ...)``."""
        maps, x = [], self.stem(crops)
        for stage in self.stages:
            x = stage(x)
            maps.append(x)
        return self.mlp(x), maps


class CropMaskHead(nn.Module):
    """``maps`` of :meth:`CropEncoder.features_and_maps` -> ``logits (B, S/4, S/4)``: which crop cells show the
    object (its visible pixels), from the ``S/4`` stage and the ``S/8`` one upsampled beside it."""

    def __init__(self, config: CropRotationConfig):
        super().__init__()
        w = config.width
        self.layers = nn.Sequential(nn.Conv2d(2 * w + 4 * w, 2 * w, 3, padding=1, bias=False), nn.BatchNorm2d(2 * w), nn.ReLU(inplace=True),
                                    nn.Conv2d(2 * w, 1, 1))  # fmt: skip

    def forward(self, maps: list[Tensor]) -> Tensor:
        quarter, eighth = maps[1], maps[2]  # (B, 2w, S/4, S/4), (B, 4w, S/8, S/8)
        up = F.interpolate(eighth, size=quarter.shape[-2:], mode="bilinear", align_corners=False)
        return self.layers(torch.cat((quarter, up), 1))[:, 0]


def _with_signature(features: Tensor, signature: Tensor | None, config: CropRotationConfig) -> Tensor:
    """``features (B, hidden)``, with the shape signature ``(B, F)`` appended when the config reads one."""
    return torch.cat((features, signature.to(features.dtype)), -1) if config.signature_features else features


class CropRotationNet(nn.Module):
    """``crops (B, C, S, S)``, ``category (B,)`` class index 0..N-1 (and ``signature (B, F)`` when the config
    has ``signature_features``) -> ``R`` (B, H, 3, 3) the rotations the crops show and ``score`` (B, H); with
    ``classify`` also ``category_logits`` (B, N) (B, N + 1 with ``reject``: the last is "no object"), the crop's
    category as the crop alone shows it, and for ``reject_crops`` (R, C, S, S) (training: candidates that are no
    object) their ``reject_logits`` (R, N + 1)."""

    def __init__(self, config: CropRotationConfig = CropRotationConfig()):
        super().__init__()
        self.config = config
        H, N = config.bins or config.hypotheses, config.num_categories
        self.encoder = CropEncoder(config)
        self.head = nn.Linear(config.hidden + config.signature_features, N * H * 7)
        self.classifier = nn.Linear(config.hidden, N + int(config.reject)) if config.classify else None
        self.namer = None
        if config.namer:
            if not config.classify:
                raise ValueError(
                    "CropRotationConfig.namer names candidates: it needs classify=True (CaRET: segmentation='foreground')"
                )
            with torch.random.fork_rng(
                devices=[]
            ):  # start_namer overwrites it: the modules built after keep their draws
                self.namer = nn.Sequential(
                    CropEncoder(config), nn.Linear(config.hidden, N + 1)
                )  # the last class: "no object"
            self.register_buffer("namer_ready", torch.tensor(False))  # saved: whether start_namer has run
        if config.bins:
            self.register_buffer("anchors", anchor_rotations(config.bins), persistent=False)  # (H, 3, 3), deterministic
            self.bin_sigma_deg = config.bin_sigma_deg or float(anchor_spacing_deg(self.anchors))  # once, not per step
            with torch.no_grad():  # residuals start at the identity: 6D (1, 0, 0, 0, 1, 0) plus small outputs
                self.head.weight.view(N, H, 7, -1)[..., :6, :].mul_(0.01)
                self.head.bias.view(N, H, 7)[..., :6] = torch.tensor([1.0, 0, 0, 0, 1, 0])

    def forward(
        self, crops: Tensor, category: Tensor, signature: Tensor | None = None, reject_crops: Tensor | None = None
    ) -> dict[str, Tensor]:
        B = crops.shape[0]
        if reject_crops is not None and len(
            reject_crops
        ):  # one encoder pass: one set of BatchNorm statistics, as at test time
            encoded, rejected = self.encoder(torch.cat((crops, reject_crops.to(crops.dtype)))).split(
                (B, len(reject_crops))
            )
        else:
            encoded, rejected = self.encoder(crops), None  # (B, hidden)
        features = _with_signature(encoded, signature, self.config)  # (B, hidden [+ F])
        out = self.head(features).float()  # (B, N * H * 7); the maps to SO(3) in float32
        out = out.reshape(B, self.config.num_categories, -1, 7)[torch.arange(B, device=crops.device), category]
        R = sixd_to_matrix(out[..., :6])
        if self.config.bins:
            with torch.autocast(crops.device.type, enabled=False):
                R = self.anchors @ R  # anchor @ residual, float32
        result = {"R": R, "score": out[..., 6]}
        if self.classifier is not None:
            result["category_logits"] = self.classifier(encoded).float()
            if rejected is not None:
                result["reject_logits"] = self.classifier(rejected).float()
        return result

    def classify(self, crops: Tensor) -> Tensor:
        """``crops (B, C, S, S)`` -> ``category_logits`` (B, N), or (B, N + 1) with ``config.reject`` or a started
        namer (the last: "no object"; needs ``config.classify``)."""
        if self.classifier is None:
            raise ValueError("this crop branch has no classifier (CropRotationConfig.classify=False)")
        if self.namer is not None and bool(self.namer_ready):
            return self.namer(crops).float()
        return self.classifier(self.encoder(crops)).float()

    @torch.no_grad()
    def start_namer(self) -> None:
        """Make the namer a copy of the crop branch's encoder and classifier, from which it names the candidates
        (``config.namer``). Its "no object" row starts at zero weights and a bias of -3 (about 1% of the probability
        against four equally likely categories) unless the classifier has one (``config.reject``)."""
        if self.namer is None:
            raise ValueError("this crop branch has no namer (CropRotationConfig.namer=False)")
        encoder, head = self.namer
        encoder.load_state_dict(self.encoder.state_dict())
        rows = self.classifier.out_features
        head.weight.zero_(), head.bias.zero_()
        head.weight[:rows], head.bias[:rows] = self.classifier.weight, self.classifier.bias
        if rows == self.config.num_categories:
            head.bias[rows] = -3.0
        self.namer_ready.fill_(True)

    @staticmethod
    def best(out: dict[str, Tensor]) -> Tensor:
        """The best-scored hypothesis, ``(B, 3, 3)``."""
        return out["R"][torch.arange(out["R"].shape[0], device=out["R"].device), out["score"].argmax(-1)]


class CropTranslationNet(nn.Module):
    """``crops (B, C, S, S)``, ``category (B,)`` (and ``signature (B, F)``) -> ``t_code`` (B, 3): where the
    object's origin lies as the crop sees it, ``(du, dv, log rho)`` (:func:`caret.crops.encode_translation`).

    It has its own encoder: trained through the rotation branch's features, the translation's L1 gradients slowed
    the rotation's escape from its plateau, and on those features detached it learned little (docs/training.md,
    rows K3 and K4). It shares the PointNet signature with the rotation branch.
    """

    def __init__(self, config: CropRotationConfig):
        super().__init__()
        self.config = config
        self.encoder = CropEncoder(config)
        features, N = config.hidden + config.signature_features, config.num_categories
        self.head = nn.Sequential(
            nn.Linear(features, config.hidden), nn.ReLU(inplace=True), nn.Linear(config.hidden, N * 3)
        )
        self.mask_head = CropMaskHead(config) if config.mask_head else None

    def forward(self, crops: Tensor, category: Tensor, signature: Tensor | None = None) -> Tensor:
        return self._code(self.encoder(crops), category, signature)

    def code_and_mask(self, crops: Tensor, category: Tensor, signature: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(t_code (B, 3), mask_logits (B, S/4, S/4))`` from one pass of the encoder (needs ``config.mask_head``)."""
        if self.mask_head is None:
            raise ValueError("this crop translation has no mask head (CropRotationConfig.mask_head=False)")
        features, maps = self.encoder.features_and_maps(crops)
        return self._code(features, category, signature), self.mask_head(maps).float()

    def _code(self, features: Tensor, category: Tensor, signature: Tensor | None) -> Tensor:
        features = _with_signature(features, signature, self.config)
        code = self.head(features).float().reshape(features.shape[0], self.config.num_categories, 3)
        return code[torch.arange(features.shape[0], device=features.device), category]


def crop_mask_target(
    owners: Tensor, frame: Tensor, gt: Tensor, R_crop_cam: Tensor, K_crop: Tensor, K: Tensor, crop_size: int
) -> Tensor:
    """The share of each ``4 x 4``-pixel cell of a crop that shows its object: :class:`CropMaskHead`'s target.

    Args:
        owners: ``(F, H, W)`` integer masks, the annotation visible at each pixel (-1: none); the truth, whatever
            mask the crop was cut at.
        frame, gt: ``(B,)`` each crop's frame and its object's index in ``owners``.
        R_crop_cam, K_crop, K: ``(B, 3, 3)`` the crops' cameras (:func:`make_crops`) and the real one.
        crop_size: S.

    Returns:
        ``(B, S/4, S/4)`` float in [0, 1].
    """
    visible = _object_mask(owners, frame, gt, crop_pixels(R_crop_cam, K_crop, K, crop_size))  # (B, S, S)
    return F.avg_pool2d(visible.float()[:, None], 4)[:, 0]


def _object_mask(owners: Tensor, frame: Tensor, gt: Tensor, pixels: Tensor) -> Tensor:
    """``(B, h, w)`` bool: whether object ``gt`` (B,) of ``frame`` (B,) is visible at image pixels ``(B, h, w, 2)`` (nearest
    pixel; outside the image nothing is, though :func:`caret.crops.sample_frames` reads 0 there, annotation 0's index)."""
    nearest = pixels.round()
    inside = ((nearest >= 0) & (nearest <= nearest.new_tensor(owners.shape[:0:-1]) - 1)).all(
        -1
    )  # owners (F, H, W): (W, H)
    return (sample_frames(owners[..., None], frame, pixels, mode="nearest")[:, 0] == gt[:, None, None]) & inside


def mask_loss(logits: Tensor, target: Tensor) -> Tensor:
    """Binary cross-entropy of :class:`CropMaskHead`'s logits ``(B, s, s)`` against soft targets of the same shape (mean)."""
    return F.binary_cross_entropy_with_logits(logits.float(), target.float())


def anchor_rotations(count: int, candidates: int = 8192, seed: int = 0) -> Tensor:
    """``count`` rotations spread over SO(3): a farthest-point sample (chordal distance) of uniform random ones.

    Returns:
        ``(count, 3, 3)`` float32, the same for the same arguments.
    """
    pool = random_rotations(candidates, generator=seed, dtype=torch.float64).reshape(candidates, 9)
    chosen = [0]
    distance = (pool - pool[0]).norm(dim=-1)
    for _ in range(count - 1):
        chosen.append(int(distance.argmax()))
        distance = torch.minimum(distance, (pool - pool[chosen[-1]]).norm(dim=-1))
    return pool[chosen].reshape(count, 3, 3).float()


def anchor_labels(
    anchors: Tensor, R_true: Tensor, symmetric: Tensor, axis: Tensor, sigma_deg: float
) -> tuple[Tensor, Tensor]:
    """The anchors' training targets: soft labels ``exp(-angle^2 / 2 sigma^2)`` of each anchor's angle to the truth
    (bottle: of its symmetry axis), normalised over the anchors, and the anchor nearest the truth.

    Args:
        anchors: (K, 3, 3). R_true: (B, 3, 3). symmetric: (B,) bool. axis: (B, 3) object-frame symmetry axes.
        sigma_deg: soft-label width, degrees (> 0).

    Returns:
        ``(labels (B, K) float32 summing to 1, nearest (B,) anchor index)``.
    """
    B, K = R_true.shape[0], anchors.shape[0]
    angle = rotation_errors_deg(anchors.expand(B, K, 3, 3).flatten(0, 1), R_true.repeat_interleave(K, 0),
                                symmetric.repeat_interleave(K), axis.repeat_interleave(K, 0)).reshape(B, K).float()  # fmt: skip
    return torch.softmax(-(angle**2) / (2 * sigma_deg**2), -1), angle.argmin(-1)


def bin_loss(out: dict[str, Tensor], anchors: Tensor, R_true: Tensor, points: Tensor, diameter: Tensor, symmetric: Tensor,
             axis: Tensor, sigma_deg: float) -> Tensor:  # fmt: skip
    """Anchors and residuals: cross-entropy of the scores against :func:`anchor_labels`, plus the point distance of
    the nearest anchor's hypothesis (mean over B).

    Args:
        out: the net's ``R`` (B, K, 3, 3) and ``score`` (B, K). anchors: (K, 3, 3). R_true: (B, 3, 3).
        points: (B, P, 3). diameter, symmetric: (B,). axis: (B, 3) object-frame symmetry axes.
        sigma_deg: soft-label width, degrees (> 0).
    """
    target, nearest = anchor_labels(anchors, R_true, symmetric, axis, sigma_deg)
    R_near = out["R"][torch.arange(R_true.shape[0], device=nearest.device), nearest]
    return F.cross_entropy(out["score"], target) + point_distance(R_near, R_true, points, diameter, symmetric).mean()


def branch_loss(net: CropRotationNet, out: dict[str, Tensor], R_true: Tensor, points: Tensor, diameter: Tensor,
                symmetric: Tensor, axis: Tensor) -> Tensor:  # fmt: skip
    """The crop branch's training loss for its config: :func:`bin_loss` with anchors, else :func:`hypothesis_loss`."""
    config = net.config
    if config.bins:
        return bin_loss(out, net.anchors, R_true, points, diameter, symmetric, axis, net.bin_sigma_deg)
    return hypothesis_loss(out, R_true, points, diameter, symmetric, config.wta_epsilon)


def anchor_spacing_deg(anchors: Tensor) -> Tensor:
    """Median angle from each anchor to its nearest neighbour, degrees."""
    K = anchors.shape[0]
    cosine = ((torch.einsum("aij,bij->ab", anchors.double(), anchors.double()) - 1) / 2).clamp(-1, 1)
    cosine.fill_diagonal_(-1.0)
    return torch.rad2deg(torch.acos(cosine.amax(-1))).median() if K > 1 else torch.tensor(180.0)


def make_crops(
    images: Tensor,
    owners: Tensor,
    frame: Tensor,
    gt: Tensor,
    boxes: Tensor,
    K: Tensor,
    config: CropRotationConfig,
    generator: torch.Generator | None = None,
    theta: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Crops for the network and their cameras.

    Args:
        images: (F, H, W, 3) frames, channels last: uint8 (as read from disk) or float in [0, 1].
        owners: (F, H, W) integer masks: the index of the object visible at each pixel (-1: none).
        frame: (B,) the frame of each object. gt: (B,) its index in ``owners``.
        boxes: (B, 4) inclusive ``[x0, y0, x1, y1]`` pixel boxes of the objects.
        K: (B, 3, 3).
        config: crop settings.
        generator: CPU generator for the augmentation (jitter, roll); ``None``: no augmentation.
        theta: ``(B,)`` a fixed in-plane roll of each crop, radians, where no generator draws one (test-time
            augmentation; ``None``: none).

    Returns:
        ``crops`` (B, :func:`crop_channels`, S, S), ``R_crop_cam`` (B, 3, 3) and ``K_crop`` (B, 3, 3), the crops' camera.
    """
    centre, side = boxes_to_centres(boxes.to(K.dtype))
    side = side * config.context
    if generator is not None:
        if config.jitter:
            centre, side = jitter_boxes(centre, side, generator)
        if config.inplane_deg > 0:
            theta = ((torch.rand(side.shape, generator=generator) * 2 - 1) * math.radians(config.inplane_deg)).to(side)
    S = config.crop_size
    R_crop_cam, K_crop = crop_camera(centre, side, K, S, theta)
    if not config.allocentric:  # an affine cut of the image: the crop camera keeps the real one's axis, rolled
        R_crop_cam = roll(-theta) if theta is not None else torch.eye(3, dtype=K.dtype).expand(*side.shape, 3, 3)
        offset = (R_crop_cam[..., :2, :2] @ (centre - K[..., :2, 2])[..., None])[..., 0]  # the centre, rolled
        K_crop = K_crop.clone()
        K_crop[..., :2, 2] -= offset * (K_crop[..., 0, 0] / K[..., 0, 0])[..., None]
    pixels = crop_pixels(R_crop_cam, K_crop, K, S)
    crops = sample_frames(images, frame, pixels)
    if not images.is_floating_point():
        crops = crops / 255
    if config.masked:
        mask = _object_mask(owners, frame, gt, pixels).to(crops.dtype)
        crops = torch.cat((crops * mask[:, None], mask[:, None], *((crops,) if config.unmasked else ())), 1)
    return crops, R_crop_cam, K_crop


def point_distance(R_pred: Tensor, R_true: Tensor, points: Tensor, diameter: Tensor, symmetric: Tensor) -> Tensor:
    """Mean point distance in units of the diameter (PLoss; SLoss's nearest point for symmetric objects).

    Args:
        R_pred, R_true: (..., 3, 3). points: (..., P, 3) object frame. diameter: (...). symmetric: (...) bool.

    Returns:
        (...) unitless distances (not squared: O(0.1-1) for wrong rotations).
    """
    a, b = points @ R_pred.transpose(-1, -2), points @ R_true.transpose(-1, -2)
    distance = (a - b).norm(dim=-1).mean(-1)
    if bool(symmetric.any()):  # nearest points only where needed: cdist is the costly part
        symmetric = symmetric.expand(distance.shape)
        a_s, b_s = (
            a.expand(*distance.shape, *a.shape[-2:])[symmetric],
            b.expand(*distance.shape, *b.shape[-2:])[symmetric],
        )
        distance = distance.masked_scatter(symmetric, torch.cdist(b_s, a_s).amin(-1).mean(-1))
    return distance / diameter


def hypothesis_loss(
    out: dict[str, Tensor], R_true: Tensor, points: Tensor, diameter: Tensor, symmetric: Tensor, epsilon: float
) -> Tensor:
    """Relaxed winner-takes-all point loss over the hypotheses plus cross-entropy on the scores (mean over B)."""
    H = out["R"].shape[1]
    distance = point_distance(
        out["R"], R_true[:, None], points[:, None], diameter[:, None], symmetric[:, None]
    )  # (B, H)
    if H == 1:
        return distance.mean()
    best = distance.detach().argmin(-1)
    weights = torch.full_like(distance, epsilon / (H - 1))
    weights[torch.arange(len(best)), best] = 1 - epsilon
    return (weights * distance).sum(-1).mean() + F.cross_entropy(out["score"], best)


def rotation_errors_deg(R_pred: Tensor, R_true: Tensor, symmetric: Tensor, axis: Tensor) -> Tensor:
    """Geodesic error in degrees, float64; for symmetric objects the angle between the symmetry axes.

    Args:
        R_pred, R_true: (B, 3, 3) ``R_cam_obj``. symmetric: (B,) bool. axis: (B, 3) object-frame symmetry axes.
    """
    angle = torch.rad2deg(geodesic_angle(R_pred.double(), R_true.double()))
    return torch.where(symmetric, axis_angle_deg(R_pred, R_true, axis), angle)
