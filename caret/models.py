"""CaRET, CaRE and the baseline: the networks of the thesis (sections 4.2 and 5.1), trained from scratch.

CaRET has two stages (thesis Fig. 4.6):

1. A RefineNet-style backbone (a small ResNet-like encoder at four scales, multi-path refinement with residual
   conv units, multi-resolution fusion and chained residual pooling; section 2.6) with three heads: class
   segmentation ``(N + 1) x 128 x 128``, z-map ``N x 64 x 64`` and origin heatmap ``N x 32 x 32``.
2. A PointNet over each object's surface points gives a shape signature. The canonical module (an MLP on the
   signature) predicts ``T_canon_obj``; a rotation branch per category (RoI-aligned backbone features, a
   VGG-like stack with stride-2 convolutions, then an MLP that also sees the signature) predicts
   ``R_cam_canon``. The translation comes from the heatmap and z-map (:mod:`caret.decode`).

CaRE (section 5.1) predicts rotation only, from its own image encoder. The baseline is CaRET without the
canonical module (``T_canon_obj = I``). There are no ImageNet weights here: everything trains from scratch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caret.blocks import BasicBlock, conv3x3
from caret.crop_rotation import CropRotationConfig, CropRotationNet, CropTranslationNet, make_crops
from caret.crops import crop_to_camera, decode_translation, object_extent, paste_crop_maps
from caret.decode import blend_depth, boxes_from_masks, category_masks, mean_depth, scale_boxes
from caret.geometry import make_transform
from caret.instances import (
    assign_slots,
    assignment_score,
    centre_peaks,
    centre_votes,
    foreground_mask,
    group_instances,
    heatmap_scores,
    split_alternatives,
)
from caret.losses import FOCAL_PRIOR_BIAS
from caret.rotations import get_representation, rotation_medoid
from caret.runtime import evaluating

SPLIT_MIN_PART = 24
"""``CaretConfig.split_merged``: the fewest pixels (H/2; 96 of the image) in each part of a split candidate, about the
smallest object a candidate stands for."""

SPLIT_MIN_SEPARATION = 2.5
"""``CaretConfig.split_merged``: the least distance (pixels at H/2) between the mean votes of a split's two parts. On
val_known the 5 of 39 splits under it parted one object, none two (docs/training.md, row R6)."""


@dataclass(frozen=True)
class CaretConfig:
    """Sizes of a CaRET / CaRE model.

    Attributes:
        num_categories: N, categories with their own heads and branches.
        rotation: ``"quat"``, ``"6d"`` or ``"9d"`` for both ``T_canon_obj`` and ``R_cam_canon``.
        width: channels of the encoder's first stage (stages: w, 2w, 4w, 8w).
        refine_channels: channels of the refinement path and the heads.
        roi_size: side of the RoI-aligned feature patch (the thesis: 128).
        branch_channels: channels of the rotation branches' convolutions.
        point_features: size of the PointNet signature.
        hidden: width of the MLPs.
        canonical: learn ``T_canon_obj``; ``False`` is the baseline.
        initial_depth: the z-map head's initial output, metres (about the cameras' distance).
        rotation_input: ``"roi"`` (the thesis): the rotation branches read RoI-aligned backbone features;
            ``"crop"``: one crop rotation branch (:mod:`caret.crop_rotation`) reads a perspective zoom-in crop
            of the image around each object's box, masked by its segmentation, and predicts the allocentric
            rotation (docs/training.md, the rotation ladder).
        crop: the crop branch's sizes (used when ``rotation_input == "crop"``).
        translation_input: ``"heatmap"`` (the thesis): the canonical origin from the heatmap's peak and the
            z-map; ``"crop"``: from the crop branch, as an offset in the crop and a depth relative to the crop's
            scale and the object's size (:func:`caret.crops.encode_translation`; needs ``rotation_input ==
            "crop"``), by its own small crop network (``translation_width`` channels in its first stage). The
            heatmap and z-map are still trained and output.
        crop_signature: the crop branch's head also reads the PointNet signature, as the thesis's rotation MLP
            does (``False``: the crop alone; docs/training.md, probe rows K).
        segmentation: ``"category"`` (the thesis): an ``(N + 1)``-class segmentation, one mask per category;
            ``"foreground"``: a two-class foreground and per-pixel offsets to the object's centre, split into
            objects by their votes, each named by the crop branch's classifier (:mod:`caret.instances`; needs
            ``rotation_input == "crop"``; docs/training.md, rows S).
        heat_naming: ``segmentation == "foreground"`` only: the weight of the first stage's per-category origin
            heatmap beside the crop classifier when the candidates are named, ``log p(n | crop of m) + heat_naming *
            heatmap_scores[m, n]`` (:func:`caret.instances.heatmap_scores`); 0: the classifier alone
            (docs/training.md, row F5).
        test_rolls: crop branch only: at test time each object's crop is seen turned by ``360 j / test_rolls``
            degrees about its optical axis, j = 0..test_rolls-1; the rotation is the medoid of their estimates
            (:func:`caret.rotations.rotation_medoid`) and the translation their mean (1: one crop, docs/training.md,
            row F7).
        foreground_opening: ``segmentation == "foreground"`` only: the side (odd, pixels of the mask's resolution)
            of the square morphological opening that cleans the predicted foreground before it is split into
            candidates (:func:`caret.instances.foreground_mask`; 1 to 15, 1: none; docs/training.md, row F8).
        zmap_depth: ``translation_input == "crop"`` only: the weight ``w`` of the first stage's z-map in the
            canonical origin's depth, ``log z = (1 - w) log z_crop + w log z_map`` along the crop translation's ray,
            with ``z_map`` the z-map averaged over the object's mask (the thesis's decoding,
            :func:`caret.decode.mean_depth`): the z-map does not rest on the mask's box, whose errors the crop's
            depth follows (0: the crop's alone; 0 to 1; docs/training.md, row B3). A tuple gives one weight per
            category slot, in class-id order (``num_categories`` of them; docs/training.md, row Q3).
        centre_head: ``segmentation == "foreground"`` only: the first stage also predicts a class-agnostic centre
            heatmap (``centre_logits``, trained towards Gaussians at the objects' visible centroids,
            :func:`caret.instances.centre_targets`), and the candidates' centres are its peaks
            (:func:`caret.instances.centre_peaks`) instead of the densest cells of the offsets' votes
            (Panoptic-DeepLab's centres; docs/training.md, row M1). The thesis has neither.
        fine_head: ``segmentation == "foreground"`` only: the foreground's logits and centre offsets are refined at
            H/2 (:class:`FineHead`): a head reads the backbone's features (H/4, upsampled) beside the encoder's stem
            (H/2) and adds a correction to both upsampled outputs, so that the offsets can change sharply between
            two touching objects. Its last layer starts at zero: a trained model given the head reads as before
            (docs/training.md, row R3). The thesis has no candidates.
        split_merged: ``segmentation == "foreground"`` only: an image with fewer candidates than category slots (each
            image holds one object per category; two touching objects' votes fused into one centre) has one of its
            candidates split in two by 2-means over the pixels' centre votes (:func:`caret.instances.split_in_two`),
            each candidate in turn, and keeps the split whose naming scores highest, until the slots are filled or no
            candidate splits into parts of :data:`SPLIT_MIN_PART` pixels whose votes lie :data:`SPLIT_MIN_SEPARATION`
            apart (docs/training.md, row R6). Inference only.
        refine_masks: with ``crop.mask_head``: each object's mask is taken again from the crop translation's mask
            head, read on the crops cut at the mask found first (its ``test_rolls`` looks averaged where they see a
            pixel; more than half likely, each pixel to one slot), and the crops are cut again at it before the
            branches read them and the z-map is averaged over it (:meth:`CaRET.refined_masks`; docs/training.md, row
            R10). A slot the head sees nothing of keeps its first mask. Inference only.
    """

    num_categories: int = 4
    rotation: str = "6d"
    width: int = 32
    refine_channels: int = 64
    roi_size: int = 16
    branch_channels: int = 64
    point_features: int = 256
    hidden: int = 256
    canonical: bool = True
    initial_depth: float = 0.7
    rotation_input: str = "roi"
    crop: CropRotationConfig = CropRotationConfig()
    translation_input: str = "heatmap"
    translation_width: int = 16
    crop_signature: bool = True
    segmentation: str = "category"
    heat_naming: float = 0.0
    test_rolls: int = 1
    foreground_opening: int = 3
    zmap_depth: float | tuple[float, ...] = 0.0
    centre_head: bool = False
    fine_head: bool = False
    split_merged: bool = False
    refine_masks: bool = False

    @property
    def zmap_weights(self) -> tuple[float, ...]:
        """``zmap_depth`` as one weight per category slot (a single weight repeated)."""
        return self.zmap_depth if isinstance(self.zmap_depth, tuple) else (self.zmap_depth,) * self.num_categories

    def __post_init__(self):
        get_representation(self.rotation)  # raises with the valid names
        if isinstance(self.crop, dict):  # read back from JSON
            object.__setattr__(self, "crop", CropRotationConfig(**self.crop))
        if self.rotation_input not in ("roi", "crop"):
            raise ValueError(f"rotation_input must be 'roi' or 'crop', not {self.rotation_input!r}")
        if self.translation_input not in ("heatmap", "crop"):
            raise ValueError(f"translation_input must be 'heatmap' or 'crop', not {self.translation_input!r}")
        if self.segmentation not in ("category", "foreground"):
            raise ValueError(f"segmentation must be 'category' or 'foreground', not {self.segmentation!r}")
        if self.segmentation == "foreground" and self.rotation_input != "crop":
            raise ValueError(
                "segmentation='foreground' names its objects with the crop branch: set rotation_input='crop' too"
            )
        if not 0 <= self.heat_naming < math.inf:
            raise ValueError(f"heat_naming is a weight, a finite number at least 0; got {self.heat_naming}")
        if self.heat_naming and self.segmentation != "foreground":
            raise ValueError(
                "heat_naming weighs the heatmap when the foreground's candidates are named: set segmentation='foreground' too"
            )
        if self.crop.reject and self.segmentation != "foreground":
            raise ValueError(
                "crop.reject adds a 'no object' class to the foreground's classifier: set segmentation='foreground' too"
            )
        if isinstance(self.test_rolls, bool) or not isinstance(self.test_rolls, int) or not 1 <= self.test_rolls <= 36:
            raise ValueError(f"test_rolls is a count of crops, 1 to 36; got {self.test_rolls!r}")
        if self.test_rolls > 1 and self.rotation_input != "crop":
            raise ValueError("test_rolls turns the crop branch's crops: set rotation_input='crop' too")
        opening = self.foreground_opening
        if isinstance(opening, bool) or not isinstance(opening, int) or not 1 <= opening <= 15 or opening % 2 == 0:
            raise ValueError(f"foreground_opening is the odd side of a square, 1 to 15 pixels; got {opening!r}")
        if opening != 3 and self.segmentation != "foreground":
            raise ValueError("foreground_opening cleans the foreground's candidates: set segmentation='foreground' too")
        if self.crop.namer and self.segmentation != "foreground":
            raise ValueError("crop.namer names the foreground's candidates: set segmentation='foreground' too")
        if self.centre_head and self.segmentation != "foreground":
            raise ValueError("centre_head finds the foreground's candidates: set segmentation='foreground' too")
        if self.fine_head and self.segmentation != "foreground":
            raise ValueError("fine_head refines the foreground and its offsets: set segmentation='foreground' too")
        if self.split_merged and self.segmentation != "foreground":
            raise ValueError("split_merged splits the foreground's candidates: set segmentation='foreground' too")
        if not isinstance(self.refine_masks, bool):
            raise ValueError(f"refine_masks is true or false, not {self.refine_masks!r}")
        if self.crop.mask_head and self.translation_input != "crop":
            raise ValueError("crop.mask_head sits on the crop translation: set translation_input='crop' too")
        if self.refine_masks and not self.crop.mask_head:
            raise ValueError(
                "refine_masks reads the crop translation's mask head, which this network has not got: "
                "`python -m caret train-branches --mask-head` trains one"
            )
        if self.translation_input == "crop" and self.rotation_input != "crop":
            raise ValueError("translation_input='crop' is predicted by the crop branch: set rotation_input='crop' too")
        if isinstance(self.zmap_depth, list):  # read back from JSON
            object.__setattr__(self, "zmap_depth", tuple(self.zmap_depth))
        if isinstance(self.zmap_depth, tuple) and len(self.zmap_depth) != self.num_categories:
            raise ValueError(
                f"zmap_depth has one weight per category: {self.num_categories} of them, not {len(self.zmap_depth)}"
            )
        if any(isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w <= 1 for w in self.zmap_weights):
            raise ValueError(
                f"zmap_depth is the z-map's weight in the depth, 0 to 1 (or one such weight per category); got {self.zmap_depth!r}"
            )
        if any(self.zmap_weights) and self.translation_input != "crop":
            raise ValueError(
                "zmap_depth blends the z-map into the crop translation's depth: set translation_input='crop' too"
            )
        if self.rotation_input == "crop" and self.rotation != "6d":
            raise ValueError(
                "the crop rotation branch predicts 6D rotations: use rotation='6d' with rotation_input='crop'"
            )
        if self.roi_size < 4 or self.roi_size & (self.roi_size - 1):
            raise ValueError(f"roi_size must be a power of two >= 4, got {self.roi_size}")
        if (
            min(
                self.num_categories,
                self.width,
                self.refine_channels,
                self.branch_channels,
                self.point_features,
                self.hidden,
            )
            < 1
        ):
            raise ValueError(f"every size in {self} must be positive")


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


class Encoder(nn.Module):
    """A small ResNet: ``(B, 3, H, W) ->`` features at 1/4, 1/8, 1/16 and 1/32 of the input size."""

    def __init__(self, width: int):
        super().__init__()
        w = width
        self.stem = nn.Sequential(conv3x3(3, w, 2), nn.BatchNorm2d(w), nn.ReLU(inplace=True))  # 1/2
        self.stages = nn.ModuleList(
            [
                nn.Sequential(BasicBlock(w, w, 2), BasicBlock(w, w)),  # 1/4
                nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w)),  # 1/8
                nn.Sequential(BasicBlock(2 * w, 4 * w, 2), BasicBlock(4 * w, 4 * w)),  # 1/16
                nn.Sequential(BasicBlock(4 * w, 8 * w, 2), BasicBlock(8 * w, 8 * w)),  # 1/32
            ]
        )
        self.channels = (w, 2 * w, 4 * w, 8 * w)

    def forward(self, images: Tensor) -> list[Tensor]:
        return self.features(images)[1]

    def features(self, images: Tensor) -> tuple[Tensor, list[Tensor]]:
        """The stem's output (B, w, H/2, W/2) and the four stages' features."""
        x = stem = self.stem(images)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return stem, features


class ResidualConvUnit(nn.Module):
    """RefineNet's RCU: ``x + conv(relu(conv(relu(x))))``."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class ChainedResidualPool(nn.Module):
    """RefineNet's chained residual pooling: context from growing windows, added back to the input."""

    def __init__(self, channels: int, stages: int = 2):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1, bias=False) for _ in range(stages))

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        path, out = x, x
        for conv in self.convs:
            path = conv(F.max_pool2d(path, 5, stride=1, padding=2))
            out = out + path
        return out


class RefineBlock(nn.Module):
    """One RefineNet unit: adapt each input (conv + 2 RCUs), fuse at the finest resolution, pool, RCU."""

    def __init__(self, in_channels: tuple[int, ...], channels: int):
        super().__init__()
        self.adapt = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(c, channels, 3, padding=1, bias=False), ResidualConvUnit(channels), ResidualConvUnit(channels)
            )
            for c in in_channels
        )
        self.fuse = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1, bias=False) for _ in in_channels)
        self.pool = ChainedResidualPool(channels)
        self.out = ResidualConvUnit(channels)

    def forward(self, *inputs: Tensor) -> Tensor:
        size = max((x.shape[-2:] for x in inputs), key=lambda s: s[0])
        fused = 0
        for x, adapt, fuse in zip(inputs, self.adapt, self.fuse):
            y = fuse(adapt(x))
            fused = fused + (
                y if y.shape[-2:] == size else F.interpolate(y, size=size, mode="bilinear", align_corners=False)
            )
        return self.out(self.pool(fused))


class RefineNetBackbone(nn.Module):
    """Encoder + cascaded refinement from 1/32 to 1/4: ``(B, 3, H, W) -> (B, C, H/4, W/4)``."""

    def __init__(self, width: int, channels: int):
        super().__init__()
        self.encoder = Encoder(width)
        c1, c2, c3, c4 = self.encoder.channels
        self.refine4 = RefineBlock((c4,), channels)
        self.refine3 = RefineBlock((c3, channels), channels)
        self.refine2 = RefineBlock((c2, channels), channels)
        self.refine1 = RefineBlock((c1, channels), channels)

    def forward(self, images: Tensor) -> Tensor:
        return self.features(images)[0]

    def features(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """The refined features (B, C, H/4, W/4) and the encoder's stem output (B, w, H/2, W/2)."""
        stem, (f1, f2, f3, f4) = self.encoder.features(images)
        x = self.refine4(f4)
        x = self.refine3(f3, x)
        x = self.refine2(f2, x)
        return self.refine1(f1, x), stem


class FineHead(nn.Module):
    """A correction at H/2 of the foreground's logits and offsets (``CaretConfig.fine_head``):
    ``features (B, C, H/4, W/4)``, ``stem (B, w, H/2, W/2) -> (B, 4, H/2, W/2)``, 2 logits then 2 offsets.

    The features are narrowed to ``w`` channels at H/4 (a 1 x 1 convolution commutes with the bilinear upsampling,
    so it is done where it is cheap), upsampled, and read beside the stem by two 3 x 3 convolutions. The last layer
    starts at zero, so the head adds nothing until it is trained.
    """

    def __init__(self, channels: int, stem_channels: int):
        super().__init__()
        w = stem_channels
        self.narrow = nn.Conv2d(channels, w, 1)
        self.refine = nn.Sequential(
            nn.Conv2d(2 * w, 2 * w, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(2 * w, 2 * w, 3, padding=1),
            nn.ReLU(inplace=True), nn.Conv2d(2 * w, 4, 1),
        )  # fmt: skip
        nn.init.zeros_(self.refine[-1].weight)
        nn.init.zeros_(self.refine[-1].bias)

    def forward(self, features: Tensor, stem: Tensor) -> Tensor:
        narrow = F.interpolate(self.narrow(features), size=stem.shape[-2:], mode="bilinear", align_corners=False)
        return self.refine(torch.cat((narrow, stem), 1))


class PointNet(nn.Module):
    """Vanilla PointNet: a shared per-point MLP and max-pooling, ``(..., P, 3) -> (..., F)``."""

    def __init__(self, features: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(3, 64), nn.ReLU(inplace=True), nn.Linear(64, 128), nn.ReLU(inplace=True), nn.Linear(128, features)
        )  # fmt: skip

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(points).amax(-2)


def _identity_output(layer: nn.Linear, rotation: str, extra: int = 0) -> None:
    """Start a rotation head near the identity: small weights, the identity's representation as bias."""
    rep = get_representation(rotation)
    with torch.no_grad():
        layer.weight.mul_(0.01)
        layer.bias.zero_()
        layer.bias[: rep.dim] = rep.from_matrix(torch.eye(3))


class CanonicalModule(nn.Module):
    """MLP(signature) -> rotation representation + 3 translation parameters = ``T_canon_obj`` (eq. 4.16).

    Starts at the identity (the canonical frame is the authoring frame until it learns otherwise).
    """

    def __init__(self, config: CaretConfig):
        super().__init__()
        self.rep = get_representation(config.rotation)
        self.mlp = nn.Sequential(
            nn.Linear(config.point_features, config.hidden), nn.ReLU(inplace=True),
            nn.Linear(config.hidden, config.hidden), nn.ReLU(inplace=True),
            nn.Linear(config.hidden, self.rep.dim + 3),
        )  # fmt: skip
        _identity_output(self.mlp[-1], config.rotation)

    def forward(self, signature: Tensor) -> Tensor:
        out = self.mlp(signature).float()  # the map to SO(3) in float32, also under bf16 autocast
        return make_transform(self.rep.to_matrix(out[..., : self.rep.dim]), out[..., self.rep.dim :])


def roi_align(features: Tensor, boxes: Tensor, size: int) -> Tensor:
    """Bilinear RoI-align (one sample per output cell), without torchvision.

    Args:
        features: (B, C, H, W).
        boxes: (B, N, 4) ``[x0, y0, x1, y1]`` as fractions of the image's width and height (edges, not pixel
            centres: ``[0, 0, 1, 1]`` is the whole map).
        size: output side S.

    Returns:
        (B, N, C, S, S) features.
    """
    B, N = boxes.shape[:2]
    steps = (torch.arange(size, device=features.device, dtype=features.dtype) + 0.5) / size  # (S,)
    x = boxes[..., 0:1] + (boxes[..., 2:3] - boxes[..., 0:1]) * steps  # (B, N, S)
    y = boxes[..., 1:2] + (boxes[..., 3:4] - boxes[..., 1:2]) * steps
    grid = torch.stack((x[:, :, None, :].expand(B, N, size, size), y[:, :, :, None].expand(B, N, size, size)), -1)
    grid = (grid * 2 - 1).reshape(B, N * size, size, 2)  # grid_sample's [-1, 1], align_corners=False
    sampled = F.grid_sample(features, grid.to(features.dtype), mode="bilinear", align_corners=False)  # (B, C, N*S, S)
    return sampled.reshape(B, -1, N, size, size).permute(0, 2, 1, 3, 4)


def normalised_boxes(boxes: Tensor, width: int, height: int) -> Tensor:
    """Inclusive pixel boxes ``[x0, y0, x1, y1]`` of a (height, width) map -> edge fractions for :func:`roi_align`."""
    scale = boxes.new_tensor([width, height, width, height])
    return (boxes + boxes.new_tensor([0.0, 0.0, 1.0, 1.0])) / scale


class RotationBranch(nn.Module):
    """One category's rotation head (thesis Fig. 4.8): RoI features -> VGG-like stack -> MLP with the signature."""

    def __init__(self, config: CaretConfig, in_channels: int):
        super().__init__()
        b = config.branch_channels
        layers, size, c = [], config.roi_size, in_channels
        while size > 4:  # 3x3 convolutions, then a stride-2 convolution, until 4 x 4
            layers += [
                nn.Conv2d(c, b, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(b, b, 3, stride=2, padding=1),
                nn.ReLU(inplace=True),
            ]
            c, size = b, size // 2
        self.features = nn.Sequential(*layers, nn.Flatten())
        self.image_mlp = nn.Sequential(nn.Linear(c * 16, config.hidden), nn.ReLU(inplace=True))
        self.rep = get_representation(config.rotation)
        self.head = nn.Sequential(
            nn.Linear(config.hidden + config.point_features, config.hidden), nn.ReLU(inplace=True), nn.Linear(config.hidden, self.rep.dim)
        )  # fmt: skip
        _identity_output(self.head[-1], config.rotation)

    def forward(self, rois: Tensor, signature: Tensor) -> Tensor:
        image = self.image_mlp(self.features(rois))  # (B, hidden)
        return self.rep.to_matrix(self.head(torch.cat((image, signature), -1)).float())  # (B, 3, 3), float32


# ---------------------------------------------------------------------------------------------
# The models
# ---------------------------------------------------------------------------------------------


class CaRET(nn.Module):
    """The full pipeline: ``images (B, 3, H, W)``, ``points (B, N, P, 3)`` (one object per category slot) ->
    outputs for the losses and :func:`caret.decode.decode`.

    Outputs: ``seg_logits`` (B, N + 1, H/2, W/2) (2 classes with ``segmentation == "foreground"``, which adds
    ``offsets`` (B, 2, H/2, W/2)); ``zmap`` (B, N, H/4, W/4); ``heatmap_logits`` (B, N, H/8, W/8); ``signature``
    (B, N, F); ``T_canon_obj`` (B, N, 4, 4) (the identity for the baseline); ``rois`` (B, N, 4) the boxes used,
    as edge fractions; ``R_cam_canon`` (B, N, 3, 3); ``masks`` (B, N, H/2, W/2) each slot's object where the crop
    branch found them itself.
    """

    def __init__(self, config: CaretConfig = CaretConfig()):
        super().__init__()
        self.config = config
        n, c = config.num_categories, config.refine_channels
        self.backbone = RefineNetBackbone(config.width, c)
        classes = 2 if config.segmentation == "foreground" else n + 1
        self.seg_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, classes, 1))
        self.offset_head = None
        if config.segmentation == "foreground":  # per pixel, (du, dv) to its object's centre
            self.offset_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, 2, 1))
        self.centre_head = None
        if config.centre_head:  # per pixel, the logit of an object's visible centroid being there
            self.centre_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, 1, 1))
            nn.init.constant_(self.centre_head[-1].bias, FOCAL_PRIOR_BIAS)
        self.fine_head = FineHead(c, config.width) if config.fine_head else None
        self.z_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, n, 1))
        self.heat_head = nn.Sequential(
            nn.Conv2d(c, c, 3, stride=2, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, n, 1)
        )
        nn.init.constant_(self.z_head[-1].bias, config.initial_depth)
        nn.init.constant_(self.heat_head[-1].bias, FOCAL_PRIOR_BIAS)
        self.pointnet = PointNet(config.point_features)
        self.canonical = CanonicalModule(config) if config.canonical else None
        if config.rotation_input == "crop":
            crop = replace(
                config.crop,
                num_categories=n,
                signature_features=config.point_features if config.crop_signature else 0,
                classify=config.segmentation == "foreground",
            )
            self.crop_branch = CropRotationNet(crop)
            self.crop_translation = (
                CropTranslationNet(replace(crop, width=config.translation_width))
                if config.translation_input == "crop"
                else None
            )
            self.branches = nn.ModuleList()
        else:
            self.crop_branch = self.crop_translation = None
            self.branches = nn.ModuleList(RotationBranch(config, c) for _ in range(n))

    def first_stage(self, images: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Backbone features (B, C, H/4, W/4) and the segmentation, z-map and heatmap outputs (and ``offsets``
        (B, 2, H/2, W/2) with ``segmentation == "foreground"``, ``centre_logits`` (B, 1, H/2, W/2) with
        ``centre_head``; with ``fine_head`` the foreground's logits and offsets carry its correction)."""
        features, stem = self.backbone.features(images)
        up = lambda x: F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)  # noqa: E731
        out = {
            "seg_logits": up(self.seg_head(features)),
            "zmap": self.z_head(features),
            "heatmap_logits": self.heat_head(features),
        }
        if self.offset_head is not None:
            out["offsets"] = up(self.offset_head(features))
        if self.fine_head is not None:  # corrections at H/2 from the stem's detail
            correction = self.fine_head(features, stem)
            if (
                correction.shape[-2:] != out["offsets"].shape[-2:]
            ):  # H not a multiple of 4: the stem's grid is not twice H/4's
                correction = F.interpolate(
                    correction, size=out["offsets"].shape[-2:], mode="bilinear", align_corners=False
                )
            out["seg_logits"] = out["seg_logits"] + correction[:, :2]
            out["offsets"] = out["offsets"] + correction[:, 2:]
        if self.centre_head is not None:
            out["centre_logits"] = up(self.centre_head(features))
        return features, out

    def candidates(self, out: dict[str, Tensor], slots: int) -> tuple[Tensor, Tensor]:
        """The objects a foreground model finds: its foreground (opened by ``foreground_opening``) split by the
        centre votes into at most ``slots + 2`` candidates (:func:`caret.instances.group_instances`; with
        ``centre_head``, around the centre heatmap's peaks), ``masks`` (B, slots + 2, H/2, W/2) bool and ``valid``
        (B, slots + 2) bool, from the first stage's outputs ``out``."""
        foreground = foreground_mask(out["seg_logits"].detach(), self.config.foreground_opening)
        centres = centre_peaks(out["centre_logits"].detach(), slots + 2) if "centre_logits" in out else None
        return group_instances(foreground, out["offsets"].detach(), slots + 2, centres=centres)

    def object_masks(self, images: Tensor, out: dict[str, Tensor], K: Tensor, slots: int) -> Tensor:
        """Each category slot's mask from the first stage's outputs, (B, N, H/2, W/2) bool (empty: not found).

        ``"category"``: the category's pixels (:func:`caret.decode.category_masks`). ``"foreground"``: the
        foreground split into objects by their centre votes (:func:`caret.instances.group_instances`, up to
        ``N + 2`` candidates), each candidate's crop classified, and each slot given its most likely candidate
        (:func:`caret.instances.assign_slots`; with ``heat_naming``, the heatmap's vote added). With ``split_merged``,
        an image with fewer candidates than slots has its candidates split (:func:`caret.instances.split_alternatives`)
        and named again, keeping the split whose names score highest, one round per missing candidate.
        """
        if self.config.segmentation == "category":
            return category_masks(out["seg_logits"].detach())
        candidates, valid = self.candidates(out, slots)
        heat = out["heatmap_logits"].detach()
        index, found, _ = self._name_candidates(images, heat, K, candidates, valid, slots)
        if self.config.split_merged:
            candidates, index, found = self._split_short_images(
                images, heat, K, out["offsets"].detach(), candidates, valid, index, found
            )
        masks = candidates.gather(1, index[..., None, None].expand(-1, -1, *candidates.shape[-2:]))
        return masks & found[..., None, None]

    def refined_masks(self, images: Tensor, masks: Tensor, K: Tensor, signature: Tensor) -> Tensor:
        """``refine_masks``: each slot's mask (B, N, h, w) bool taken again from the crop translation's mask head.

        The slot's ``test_rolls`` crops are cut at ``masks`` as the branches' would be; the head's probabilities are
        read back at the mask's pixels (:func:`caret.crops.paste_crop_maps`) and averaged over the looks that see each
        pixel; the new mask is where that exceeds one half, each pixel going to the slot most likely to hold it (so
        the new masks are disjoint, as visible masks are, but for exact ties). Empty slots, and slots whose new mask
        is empty, keep ``masks`` (which may then overlap another slot's new one). ``signature`` (B, N, F) is the
        slots' PointNet signature.
        """
        B, N, h, w = masks.shape
        k = self.config.test_rolls
        patches, R_crop_cam, K_crop = crop_inputs(images, masks, K, self.config.crop, repeats=k)  # (B, N * k, ...)
        category = torch.arange(N, device=images.device).repeat_interleave(k).expand(B, N * k)
        _, logits = self.crop_translation.code_and_mask(
            patches.flatten(0, 1), category.flatten(), signature.repeat_interleave(k, 1).flatten(0, 1)
        )
        with torch.autocast(images.device.type, enabled=False):
            probability, inside = paste_crop_maps(torch.sigmoid(logits.float()), R_crop_cam.flatten(0, 1).float(), K_crop.flatten(0, 1).float(),
                                                  K.float().repeat_interleave(N * k, 0), self.config.crop.crop_size, images.shape[-2:], (h, w))  # fmt: skip
        found = masks.flatten(2).any(-1)  # (B, N); an empty slot's crop is the whole image: it claims nothing
        looks = inside.unflatten(0, (B, N, k)).sum(2)  # (B, N, h, w)
        probability = probability.unflatten(0, (B, N, k)).sum(2) / looks.clamp_min(1) * found[..., None, None]
        refined = (probability > 0.5) & (
            probability >= probability.amax(1, keepdim=True)
        )  # a pixel to its likeliest slot
        keep = found & refined.flatten(2).any(-1)
        return torch.where(keep[..., None, None], refined, masks)

    def _split_short_images(
        self,
        images: Tensor,
        heat: Tensor,
        K: Tensor,
        offsets: Tensor,
        candidates: Tensor,
        valid: Tensor,
        index: Tensor,
        found: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``split_merged``: in the images with fewer ``valid`` candidates (B, M) than slots, one candidate more per
        round, the split (:func:`caret.instances.split_alternatives`) whose names score highest; returns new
        ``candidates`` (B, M, H/2, W/2), ``index`` and ``found`` (B, N) (the arguments are left as they were)."""
        slots = index.shape[1]
        candidates, valid, index, found = candidates.clone(), valid.clone(), index.clone(), found.clone()
        votes = centre_votes(offsets)
        for _ in range(slots):
            alternatives, alternative_valid, image = split_alternatives(
                candidates, valid, votes, valid.sum(1) < slots, SPLIT_MIN_PART, SPLIT_MIN_SEPARATION
            )
            if len(image) == 0:
                break
            a_index, a_found, a_score = self._name_candidates(
                images[image], heat[image], K[image], alternatives, alternative_valid, slots
            )
            for b in image.unique().tolist():
                own = (image == b).nonzero()[:, 0]  # image b's alternatives
                a = int(own[a_score[own].argmax()])
                candidates[b], valid[b], index[b], found[b] = (
                    alternatives[a],
                    alternative_valid[a],
                    a_index[a],
                    a_found[a],
                )
        return candidates, index, found

    def _name_candidates(
        self, images: Tensor, heat: Tensor, K: Tensor, candidates: Tensor, valid: Tensor, slots: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Each slot's candidate (:func:`caret.instances.assign_slots` over the crop classifier's names of the
        candidates (B, M, H/2, W/2), with ``heat_naming`` the heatmap ``heat``'s vote added): ``index``, ``found``
        (B, N) and the assignment's summed log-probability ``score`` (B,)."""
        patches = crop_inputs(images, candidates, K, self.config.crop)[0]  # (B, M, C, S, S)
        with evaluating(self.crop_branch):  # as at test time, also inside a training step (crop_masks="predicted")
            logits = self.crop_branch.classify(patches.flatten(0, 1)).unflatten(0, patches.shape[:2])  # (B, M, N [+ 1])
        extra = self.config.heat_naming * heatmap_scores(heat, candidates) if self.config.heat_naming else None
        index, found = assign_slots(logits, valid, slots, extra)
        return index, found, assignment_score(logits, index, found, extra)

    def forward(
        self,
        images: Tensor,
        points: Tensor,
        rois: Tensor | None = None,
        *,
        K: Tensor | None = None,
        crops: tuple[Tensor, Tensor, Tensor] | None = None,
        reject_crops: Tensor | None = None,
        first_stage_only: bool = False,
        branches_only: bool = False,
        masks: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Run both stages (or one alone).

        Args:
            images: (B, 3, H, W) float in [0, 1].
            points: (B, N, P, 3) each category slot's surface points in its object frame (after any noise).
            rois: optional (B, N, 4) boxes as edge fractions (e.g. from ground-truth masks during staged
                training); by default they come from the predicted segmentation.
            K: (B, 3, 3) intrinsics; needed by the crop branch when ``crops`` is not given.
            crops: crop branch only: ``(crops (B, N * k, C, S, S), R_crop_cam, K_crop (B, N * k, 3, 3))`` made
                by the caller, ``k`` crops per category slot (training: ground-truth masks, jittered boxes and rolls,
                :func:`crop_inputs`); by default ``test_rolls`` per slot, cut at the boxes of the predicted
                segmentation and rolled evenly. In eval mode a slot's k crops are read together (the medoid of their
                rotations, the mean of their translations), in training mode from the first.
            reject_crops: crop branch with ``crop.reject`` only: (R, C, S, S) crops of candidates that are no
                object, to be classified (training).
            first_stage_only: return the first stage's outputs, ``signature`` and ``T_canon_obj`` alone (staged
                training; the latter two without gradients): the rotation and translation branches do not run,
                so their BatchNorm statistics stay as they are.
            branches_only: crop branch only: run the crop branches alone on the given ``crops`` (training them
                without the first stage); the first stage does not run and its outputs are left out, and the
                signature and ``T_canon_obj`` come without gradients.
            masks: (B, N, h, w) bool, the objects the given ``crops`` were cut at, for ``config.zmap_depth`` (the
                crops cut here bring their own; given crops without masks read the crop's depth alone, as in
                training).

        Returns:
            The dict described in the class docstring; the crop branch adds ``R_crop_canon`` (B, N * k, H, 3, 3)
            (its hypotheses for every crop), ``score`` (B, N * k, H), ``R_crop_cam`` and ``K_crop`` (B, N * k, 3, 3);
            ``R_cam_canon`` is read from the first crop of each slot (in eval mode: the medoid of its k crops). With
            ``translation_input == "crop"`` also ``t_code`` (B, N * k, 3) and ``t_cam_canon`` (B, N, 3) from the first
            crop of each slot (in eval mode: the mean of its k crops, its depth blended with the z-map's where
            ``config.zmap_depth`` and the masks say so). With ``branches_only`` the first stage's outputs are absent. With
            ``reject_crops`` also ``reject_logits`` (R, N + 1).
        """
        if branches_only and (crops is None or self.crop_branch is None or masks is not None):
            raise ValueError(
                "branches_only trains the crop branches on the crops it is given: pass crops (rotation_input='crop'), no masks"
            )
        if masks is not None and crops is None:
            raise ValueError(
                "masks name the objects the given crops were cut at: pass them with crops (without crops the model cuts its own)"
            )
        features, out = (None, {}) if branches_only else self.first_stage(images)
        # staged training reads the canonical frame (for the targets) without training it: no graph to keep
        with torch.set_grad_enabled(torch.is_grad_enabled() and not (first_stage_only or branches_only)):
            signature = self.pointnet(points)  # (B, N, F)
            B, N = signature.shape[:2]
            if self.canonical is not None:
                T_canon_obj = self.canonical(signature)
            else:
                T_canon_obj = torch.eye(4, device=images.device, dtype=signature.dtype).expand(B, N, 4, 4)
        if first_stage_only:
            return {**out, "signature": signature, "T_canon_obj": T_canon_obj}
        if self.crop_branch is not None:
            if crops is None:
                if K is None:
                    raise ValueError("CaRET with rotation_input='crop' needs K (or crops) in forward")
                out["masks"] = self.object_masks(images, out, K, N)
                if self.config.refine_masks:
                    out["masks"] = self.refined_masks(images, out["masks"], K, signature)
                crops = crop_inputs(
                    images, out["masks"], K, self.config.crop, repeats=self.config.test_rolls
                )  # rolled evenly
            patches, R_crop_cam, K_crop = crops  # (B, N * k, ...): k crops of each category slot, slot-major
            k = patches.shape[1] // N
            rolled = k > 1 and not (
                self.training or branches_only
            )  # at test time a slot's k looks are read together; in training its first
            category = torch.arange(N, device=images.device).repeat_interleave(k).expand(B, N * k)
            flat = (
                patches.flatten(0, 1),
                category.flatten(),
                signature.repeat_interleave(k, 1).flatten(0, 1),
            )  # (B * N * k, ...)
            rotation = self.crop_branch(*flat, reject_crops=reject_crops)
            best = CropRotationNet.best(rotation).unflatten(0, (B, N * k))  # (B, N * k, 3, 3)
            R = crop_to_camera(best, R_crop_cam)  # (B, N * k, 3, 3) R_cam_canon from each crop
            R = (
                rotation_medoid(R.unflatten(1, (N, k)).float()) if rolled else R[:, ::k]
            )  # (B, N, 3, 3): the looks' medoid, or the first
            extra = {"R_crop_canon": rotation["R"].unflatten(0, (B, N * k)), "score": rotation["score"].unflatten(0, (B, N * k)),
                     "R_crop_cam": R_crop_cam, "K_crop": K_crop}  # fmt: skip
            if "category_logits" in rotation:
                extra["category_logits"] = rotation["category_logits"].unflatten(0, (B, N * k))
            if "reject_logits" in rotation:
                extra["reject_logits"] = rotation["reject_logits"]
            if self.crop_translation is not None:
                code = self.crop_translation(*flat).unflatten(0, (B, N * k))  # (B, N * k, 3)
                extent = object_extent(points.float())  # (B, N)
                extra["t_code"] = code
                with torch.autocast(images.device.type, enabled=False):  # metres: float32, not bf16
                    t = decode_translation(
                        code.float(),
                        R_crop_cam.float(),
                        K_crop.float(),
                        extent.repeat_interleave(k, 1),
                        self.config.crop.crop_size,
                    )  # (B, N * k, 3)
                    t = (
                        t.unflatten(1, (N, k)).mean(2) if rolled else t[:, ::k]
                    )  # (B, N, 3) the looks' mean, or the first
                    masks = out.get("masks") if masks is None else masks
                    if masks is not None and any(
                        self.config.zmap_weights
                    ):  # the z-map over each object's mask (eq. 4.7) too
                        weight = torch.tensor(
                            self.config.zmap_weights, device=t.device
                        )  # (N,), broadcast over the batch
                        t = blend_depth(t, mean_depth(out["zmap"].float(), masks), weight)
                    extra["t_cam_canon"] = t
            if rois is None:
                rois = torch.zeros(B, N, 4, device=images.device)  # unused by the crop branch
        else:
            if rois is None:
                masks = category_masks(out["seg_logits"].detach())
                boxes, _ = boxes_from_masks(masks)
                rois = normalised_boxes(boxes, masks.shape[-1], masks.shape[-2])
            patches = roi_align(features, rois, self.config.roi_size)  # (B, N, C, S, S)
            R = torch.stack([branch(patches[:, k], signature[:, k]) for k, branch in enumerate(self.branches)], 1)
            extra = {}
        return {**out, "signature": signature, "T_canon_obj": T_canon_obj, "rois": rois, "R_cam_canon": R, **extra}


def crop_inputs(
    images: Tensor,
    masks: Tensor,
    K: Tensor,
    config: CropRotationConfig,
    generator: torch.Generator | None = None,
    repeats: int = 1,
    boxes: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The crop branch's inputs from per-category masks: ``repeats`` crops per (image, category).

    Args:
        images: (B, 3, H, W) float in [0, 1].
        masks: (B, N, h, w) bool per-category masks at any resolution that divides the image's (the predicted
            segmentation at H/2, or ground truth at H); at most one object per category.
        K: (B, 3, 3).
        config: crop settings. generator: augmentation (jittered boxes, roll) when given.
        repeats: k, crops of each object (each with its own augmentation): more rotation samples per frame.
            Without a generator the k crops of an object are rolled by ``360 j / k`` degrees, j = 0..k-1 (for
            test-time augmentation: ``CaretConfig.test_rolls``).
        boxes: (B, N, 4) inclusive ``[x0, y0, x1, y1]`` image-pixel boxes to cut at instead of the masks' (e.g.
            the boxes of a first pose's projected mesh, docs/training.md row N4); the masks still give the mask
            channel. ``None``: the masks' boxes.

    Returns:
        ``crops`` (B, N * k, C, S, S), ``R_crop_cam`` and ``K_crop`` (B, N * k, 3, 3), slot-major (the k crops
        of slot 0 first). An empty mask gives a crop of the whole image.
    """
    B, N, h, w = masks.shape
    H, W = images.shape[-2:]
    if boxes is None:
        boxes = scale_boxes(boxes_from_masks(masks)[0], W / w)  # (B, N, 4) image pixels
    labels = (masks * torch.arange(1, N + 1, device=masks.device)[:, None, None]).amax(1)  # (B, h, w) 0 = none
    if (h, w) != (H, W):
        labels = F.interpolate(labels[:, None].float(), size=(H, W), mode="nearest")[:, 0].long()
    k = repeats
    frame = torch.arange(B, device=images.device).repeat_interleave(N * k)
    gt = torch.arange(1, N + 1, device=images.device).repeat_interleave(k).repeat(B)
    boxes = boxes.repeat_interleave(k, 1).flatten(0, 1)
    theta = None
    if generator is None and k > 1:
        theta = (torch.arange(k, device=images.device, dtype=K.dtype) * (2 * math.pi / k)).repeat(B * N)
    patches, R_crop_cam, K_crop = make_crops(
        images.permute(0, 2, 3, 1), labels, frame, gt, boxes, K.repeat_interleave(N * k, 0), config, generator, theta
    )
    return patches.unflatten(0, (B, N * k)), R_crop_cam.unflatten(0, (B, N * k)), K_crop.unflatten(0, (B, N * k))


class CaRE(nn.Module):
    """Rotation only (thesis section 5.1): ``images (B, 3, H, W)``, ``points (B, P, 3)`` -> rotations.

    Its own encoder reads the whole image (the object sits at a fixed place); the canonical module and one
    rotation branch as in CaRET. Outputs: ``T_canon_obj`` (B, 4, 4), ``R_cam_canon`` (B, 3, 3) and
    ``R_cam_obj = R_cam_canon @ R_canon_obj`` (B, 3, 3).
    """

    def __init__(self, config: CaretConfig = CaretConfig(num_categories=1)):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config.width)
        self.pointnet = PointNet(config.point_features)
        self.canonical = CanonicalModule(config) if config.canonical else None
        self.branch = RotationBranch(replace(config, roi_size=self.PATCH), self.encoder.channels[-1])

    PATCH = 8  # the encoder's last features are pooled to 8 x 8 (a 256 x 256 image gives exactly that)

    def forward(self, images: Tensor, points: Tensor) -> dict[str, Tensor]:
        features = self.encoder(images)[-1]  # (B, 8w, H/32, W/32)
        patch = F.adaptive_avg_pool2d(features, self.PATCH)
        signature = self.pointnet(points)
        if self.canonical is not None:
            T_canon_obj = self.canonical(signature)
        else:
            T_canon_obj = torch.eye(4, device=images.device, dtype=signature.dtype).expand(points.shape[0], 4, 4)
        R_cam_canon = self.branch(patch, signature)
        return {
            "T_canon_obj": T_canon_obj,
            "R_cam_canon": R_cam_canon,
            "R_cam_obj": R_cam_canon @ T_canon_obj[..., :3, :3],
        }


def baseline(config: CaretConfig = CaretConfig()) -> CaRET:
    """CaRET without the canonical module (the thesis's baseline)."""
    return CaRET(replace(config, canonical=False))


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
