"""CaRE's training and evaluation: the rotation metrics, the in-plane augmentation, the step, :func:`train_care`, presets."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

from caret.augment import rotate_points_noise
from caret.canonical import frame_disagreement
from caret.care.data import CareData
from caret.crop_rotation import CropRotationConfig, anchor_labels, point_distance
from caret.geometry import make_transform
from caret.losses import canonical_loss, ploss
from caret.metrics import accuracy_under, add, rotation_error
from caret.models import CaRE, CaretConfig
from caret.rotations import axis_angle_to_matrix
from caret.runtime import autocast, check_precision, epoch_generator, seeded
from caret.runtime import device as default_device

# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def pivot_poses(R_cam_obj: Tensor, centres: Tensor, position: Tensor) -> Tensor:
    """Poses that turn each object by ``R_cam_obj`` about its centre, placed at ``position``.

    Args:
        R_cam_obj: ``(..., 3, 3)`` rotations.
        centres: ``(..., 3)`` object centres in the authoring frame.
        position: ``(3,)`` or ``(..., 3)`` camera-frame point of the centre.

    Returns:
        ``(..., 4, 4)`` ``T_cam_obj = [R | position - R c]``.
    """
    t = position - (R_cam_obj @ centres[..., None])[..., 0]
    return make_transform(R_cam_obj, t)


def rotation_about_optical_axis(angles: Tensor) -> Tensor:
    """``R_z(angle)``: rotations of the camera frame about its optical axis (z), ``(...,) -> (..., 3, 3)``."""
    return axis_angle_to_matrix(angles[..., None] * angles.new_tensor([0.0, 0.0, 1.0]))


def rotate_images(images: Tensor, angles: Tensor, K: Tensor) -> Tensor:
    """The images an object turned by ``R_z(angle)`` about the optical axis would give (``fx = fy`` assumed).

    Turning the camera frame about its z axis turns every pixel's offset from the principal point by the same
    angle (``v`` points down as camera ``y`` does, so it is the same 2D rotation), exactly, under perspective.
    An object whose pose ``[R | t]`` becomes ``[R_z R | R_z t]`` is therefore seen in the image rotated by
    ``angle`` about the principal point; this is what CaRE's in-plane augmentation uses (its objects sit on
    the optical axis). Pixels from outside the image repeat the border (the background).

    Args:
        images: ``(B, C, H, W)`` float.
        angles: ``(B,)`` radians.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(B, C, H, W)`` bilinearly resampled images.
    """
    B, _, H, W = images.shape
    angles = angles.to(images)
    c, s = torch.cos(angles), torch.sin(angles)
    # output pixel q samples the input at pp + R2^T (q - pp); in align_corners=True coordinates x = 2u / (W - 1) - 1
    pp = torch.stack((2 * K[0, 2] / (W - 1) - 1, 2 * K[1, 2] / (H - 1) - 1)).to(images)  # principal point
    A = torch.stack((torch.stack((c, s), -1), torch.stack((-s, c), -1)), -2)  # (B, 2, 2) = R2^T
    scale = images.new_tensor([(W - 1) / 2, (H - 1) / 2])  # normalised -> pixels, per axis
    A = A * scale[None, None, :] / scale[None, :, None]  # pixel-space rotation in normalised coordinates
    offset = pp - (A @ pp[:, None])[..., 0]
    theta = torch.cat((A, offset[..., None]), -1)  # (B, 2, 3)
    grid = torch.nn.functional.affine_grid(theta, (B, images.shape[1], H, W), align_corners=True)
    return torch.nn.functional.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=True)


def rotation_metrics(R_pred: Tensor, data: CareData, fraction: float = 0.1) -> dict[str, Any]:
    """Rotation error and ADD accuracy of rotation estimates for the frames of ``data``.

    The estimate's pose keeps the object's centre where it is (:func:`pivot_poses`); the ADD is
    :func:`caret.metrics.add` (mean L2, float64) on all of the instance's points.

    Args:
        R_pred: ``(N, 3, 3)`` estimated ``R_cam_obj``, one per frame.
        data: the frames.
        fraction: a pose is correct when its ADD is below ``fraction`` of the diameter (the thesis: 0.1).

    Returns:
        ``errors_deg`` (N,) geodesic errors in degrees, ``add`` (N,) ADD in metres, ``median_deg``,
        ``mean_deg``, ``add_accuracy`` (fraction of correct poses), ``add_accuracy_per_instance`` (I,) the same
        for each of ``data.instance_ids`` (float64), ``n``.
    """
    R_pred = R_pred.detach().double().cpu()
    errors = torch.rad2deg(rotation_error(R_pred, data.R_cam_obj.double()))
    inst = data.instance
    T_est = pivot_poses(R_pred, data.centres[inst].double(), data.position.double())
    distances = add(T_est, data.T_cam_obj.double(), data.points[inst])
    per_instance = [
        accuracy_under(distances[inst == i], data.diameters[i].double(), fraction)
        for i in range(len(data.instance_ids))
    ]
    return {
        "errors_deg": errors,
        "add": distances,
        "median_deg": float(errors.median()),
        "mean_deg": float(errors.mean()),
        "add_accuracy": accuracy_under(distances, data.diameters[inst].double(), fraction),
        "add_accuracy_per_instance": torch.tensor(per_instance, dtype=torch.float64),
        "n": len(data),
    }


def canonical_transforms(model: CaRE, points: Tensor, device: torch.device | None = None) -> Tensor:
    """The model's ``T_canon_obj`` for instances (no gradient, eval mode; the identity without a canonical module).

    Args:
        model: a :class:`caret.models.CaRE`.
        points: ``(I, P, 3)`` the instances' points in their authoring frames.

    Returns:
        ``(I, 4, 4)`` float32 on the CPU.
    """
    device = device or next(model.parameters()).device
    model.eval()
    with torch.no_grad():
        if model.canonical is None:
            return torch.eye(4).expand(len(points), 4, 4).clone()
        return model.canonical(model.pointnet(points.float().to(device))).float().cpu()


def centred_canonical_loss(points: Tensor, centres: Tensor, T_canon_obj: Tensor) -> Tensor:
    """The CanonicalLoss of the canonical *rotations* only: each instance centred on ``c`` before its rotation.

    Args:
        points: ``(B, N, 3)`` authoring-frame points; ``centres``: ``(B, 3)`` their centres;
        T_canon_obj: ``(B, 4, 4)`` (its translation is ignored).

    Returns:
        Scalar, squared metres (the mean over pairs of :func:`caret.losses.shape_match`).
    """
    centred = points - centres[:, None]
    rotated = make_transform(T_canon_obj[..., :3, :3], torch.zeros_like(centres))
    return canonical_loss(centred, rotated, torch.zeros(len(points), dtype=torch.long, device=points.device))


def canonical_agreement(T_canon_obj: Tensor, data: CareData) -> dict[str, float]:
    """How well the learned canonical frames of ``data``'s instances agree.

    Args:
        T_canon_obj: ``(I, 4, 4)`` the model's transforms for ``data``'s instances (:func:`canonical_transforms`).
        data: the instances (``points``, ``centres``, ``T_design_obj``).

    Returns:
        ``canonical_loss``: eq. 4.3-4.4 over all pairs of instances (m^2); ``canonical_loss_centred``: the same on
        centred points, rotations only (m^2); ``disagreement_deg`` and ``disagreement_cm``: the gauge-free
        disagreement with the category's design frame (:func:`caret.canonical.frame_disagreement`), which is
        small when the instances are aligned the way the design frame aligns them.
    """
    T = T_canon_obj.float().cpu()
    points = data.points.float()
    if len(points) < 2:
        nan = float("nan")
        return {"canonical_loss": nan, "canonical_loss_centred": nan, "disagreement_deg": nan, "disagreement_cm": nan}
    zeros = torch.zeros(len(points), dtype=torch.long)
    dist, angle = frame_disagreement(T, data.T_design_obj, points)
    return {
        "canonical_loss": float(canonical_loss(points, T, zeros)),
        "canonical_loss_centred": float(centred_canonical_loss(points, data.centres, T)),
        "disagreement_deg": math.degrees(float(angle)),
        "disagreement_cm": 100 * float(dist),
    }


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CareTrainConfig:
    """A CaRE training run.

    Attributes:
        model: the network (``num_categories`` must be 1; ``rotation`` "quat" / "6d" / "9d";
            ``canonical=False``: no canonical module, ``R_canon_obj = I``; ``rotation_input="crop"``: CaRET's crop
            branch reads the image, :class:`caret.models.CaRE`, trained by its anchors' loss where it has anchors).
        epochs: passes over the training frames (each frame once per epoch, in a seeded order).
        batch_size: frames per step.
        lr: Adam's learning rate; with ``cosine`` annealed to 0 over all epochs (``CosineAnnealingLR``, per step).
        cosine: anneal the learning rate.
        beta: weight of the CanonicalLoss (eq. 4.20, the thesis: 0 or 0.5).
        num_points: points per object given to the PointNet (a random subset per step; the same subset for
            every object of the batch).
        loss_points: points per object in the PLoss.
        canonical_points: points per object in the CanonicalLoss.
        point_noise_deg: rotational noise on the input points, degrees (thesis 4.3 and 5.1.3; 0: none).
        inplane_deg: augment every training image by a rotation about the optical axis by an angle uniform in
            ``[-inplane_deg, inplane_deg]`` (exact for objects on the axis, :func:`rotate_images`), with the target
            turned to match; 180 keeps uniformly distributed rotations uniform (not in the thesis; 0: off).
        seed: seeds the weights, the frame order, the point subsets and the noise.
        precision: ``"fp32"``, ``"bf16"`` (autocast of the network; the losses in float32) or ``"auto"`` (bf16 where
            the hardware has it natively: :func:`caret.runtime.native_bf16`).
        eval_batch_size: frames per forward pass in evaluation.
    """

    model: CaretConfig = CaretConfig(num_categories=1, width=16, point_features=128, hidden=128, branch_channels=32)
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    cosine: bool = True
    beta: float = 0.5
    num_points: int = 256
    loss_points: int = 256
    canonical_points: int = 128
    point_noise_deg: float = 0.0
    inplane_deg: float = 0.0
    seed: int = 0
    precision: str = "fp32"
    eval_batch_size: int = 128

    def __post_init__(self):
        if self.model.num_categories != 1:
            raise ValueError(
                f"CaRE learns one category: model.num_categories must be 1, got {self.model.num_categories}"
            )
        check_precision(self.precision)
        if (
            min(
                self.epochs,
                self.batch_size,
                self.num_points,
                self.loss_points,
                self.canonical_points,
                self.eval_batch_size,
            )
            < 1
        ):
            raise ValueError(f"epochs, batch sizes and point counts must be >= 1: {self}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> CareTrainConfig:
        return cls(**{**record, "model": CaretConfig(**record["model"])})


@dataclass(frozen=True)
class CarePreset:
    """One scale of notebook 06's experiments: the images, the datasets and the training run.

    Attributes:
        size: image side, pixels (the focal length scales with it: 140 px at 128 px, a 49-degree view).
        frames: ``(train, val, test)`` frames per dataset.
        n_test: unknown instances in the catalog (its test split; the thesis trains on five drills).
        train: the training run (the thesis's rotation branch).
        crop: the sizes of CaRET's crop branch at this scale, for :meth:`with_crop_branch` (``crop_size`` the
            image side).
    """

    size: int
    frames: tuple[int, int, int]
    n_test: int
    train: CareTrainConfig
    crop: CropRotationConfig = CropRotationConfig()

    def with_crop_branch(self, **changes) -> CareTrainConfig:
        """The preset's run with CaRET's crop branch (anchors and residuals) instead of the thesis's rotation
        branch: ``model.rotation_input="crop"``, ``model.crop=self.crop``; ``changes`` replace run fields."""
        model = dataclasses.replace(self.train.model, rotation_input="crop", crop=self.crop)
        return dataclasses.replace(self.train, model=model, **changes)


PRESETS: dict[str, CarePreset] = {
    "smoke": CarePreset(
        size=32,
        frames=(16, 8, 8),
        n_test=2,
        train=CareTrainConfig(
            model=CaretConfig(num_categories=1, width=4, point_features=16, hidden=16, branch_channels=4),
            epochs=1,
            batch_size=8,
            lr=3e-4,
            num_points=64,
            loss_points=64,
            canonical_points=32,
        ),
        crop=CropRotationConfig(crop_size=32, width=4, hidden=16, bins=64),
    ),
    # notebook 06's full size (docs/results.md's CaRE figures): 64 px images, 2000 training frames, 15 epochs
    "cpu": CarePreset(
        size=64,
        frames=(2000, 300, 400),
        n_test=8,
        train=CareTrainConfig(
            model=CaretConfig(num_categories=1, width=16, point_features=128, hidden=128, branch_channels=32),
            epochs=15,
            batch_size=32,
            lr=3e-4,
            num_points=256,
            loss_points=256,
            canonical_points=128,
        ),
        crop=CropRotationConfig(crop_size=64, width=16, hidden=128, bins=512),  # 512 anchors, as CaRET's cpu preset
    ),
}
"""CaRE's presets, as :data:`caret.train.PRESETS` are CaRET's: ``"smoke"`` (seconds, for the tests and
``CARET_SMOKE=1``) and ``"cpu"`` (notebook 06 on a laptop); change a field with :func:`dataclasses.replace`."""


LOG_KEYS = (
    "ploss", "canonical", "canonical_centred", "val_median_deg", "val_mean_deg", "val_add_accuracy",
    "train_canonical_loss", "train_canonical_loss_centred", "train_disagreement_deg",
)  # fmt: skip
"""Per-epoch entries of a training log (besides ``epoch``, ``lr``, ``seconds``); epoch 0 has the evaluations only."""


def _subset(count: int, total: int, generator: torch.Generator) -> Tensor:
    """``count`` random indices of ``total`` (all of them, in order, when ``count >= total``)."""
    if count >= total:
        return torch.arange(total)
    return torch.randperm(total, generator=generator)[:count]


def _first_of_each(instance: Tensor) -> Tensor:
    """Positions of the first occurrence of every distinct value of ``(B,)`` ``instance``."""
    seen: dict[int, int] = {}
    for pos, value in enumerate(instance.tolist()):
        seen.setdefault(value, pos)
    return torch.tensor(sorted(seen.values()), dtype=torch.long)


def predict_rotations(
    model: CaRE, data: CareData, batch_size: int = 128, precision: str = "fp32", num_points: int = 256
) -> Tensor:
    """The model's ``R_cam_obj`` for every frame of ``data`` (eval mode, no gradient, no point noise).

    Args:
        model: a trained :class:`caret.models.CaRE`.
        data: the frames.
        batch_size: frames per forward pass.
        precision: one of :data:`caret.runtime.PRECISIONS` (autocast).
        num_points: each object's PointNet input is the first ``num_points`` of its farthest-point samples
            (evenly spread over the surface).

    Returns:
        ``(N, 3, 3)`` float32 on the CPU.
    """
    device = next(model.parameters()).device
    model.eval()
    points = data.points[:, : min(num_points, data.points.shape[1])]
    out = []
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            index = torch.arange(start, min(start + batch_size, len(data)))
            images = data.image_batch(index).to(device)
            with autocast(device, precision):
                R = model(images, points[data.instance[index]].to(device))["R_cam_obj"]
            out.append(R.float().cpu())
    return torch.cat(out)


def evaluate_rotations(
    model: CaRE,
    data: CareData,
    batch_size: int = 128,
    precision: str = "fp32",
    fraction: float = 0.1,
    num_points: int = 256,
) -> dict[str, Any]:
    """:func:`rotation_metrics` of the model's predictions on ``data`` plus :func:`canonical_agreement` of its
    instances; ``R_pred`` holds the predictions and ``T_canon_obj`` the instances' canonical transforms.

    Use it with the catalog's *test* split (unknown instances) for thesis Fig. 5.4."""
    R_pred = predict_rotations(model, data, batch_size, precision, num_points)
    T = canonical_transforms(model, data.points[:, : min(num_points, data.points.shape[1])])
    return {
        **rotation_metrics(R_pred, data, fraction),
        **canonical_agreement(T, data),
        "R_pred": R_pred,
        "T_canon_obj": T,
    }


def _epoch_evaluation(
    model: CaRE, config: CareTrainConfig, train_data: CareData, val_data: CareData | None
) -> dict[str, float]:
    row: dict[str, float] = {}
    if val_data is not None:
        m = rotation_metrics(
            predict_rotations(model, val_data, config.eval_batch_size, config.precision, config.num_points), val_data
        )
        row.update(val_median_deg=m["median_deg"], val_mean_deg=m["mean_deg"], val_add_accuracy=m["add_accuracy"])
    T = canonical_transforms(model, train_data.points[:, : min(config.num_points, train_data.points.shape[1])])
    agreement = canonical_agreement(T, train_data)
    row.update(
        train_canonical_loss=agreement["canonical_loss"],
        train_canonical_loss_centred=agreement["canonical_loss_centred"],
        train_disagreement_deg=agreement["disagreement_deg"],
    )
    model.train()
    return row


def _anchor_loss(model: CaRE, out: dict[str, Tensor], R_true: Tensor, points: Tensor, diameter: Tensor) -> Tensor:
    """The crop branch's anchor loss, as CaRET's (:func:`caret.crop_rotation.bin_loss`), through the canonical frame.

    The branch predicts ``R_cam_canon``; its target is ``R_cam_obj @ (R_canon_obj)^T`` with the canonical module's
    current ``R_canon_obj`` (detached: the scores follow the canonical frame, they do not move it). The point distance
    of the hypothesis whose anchor is nearest that target is taken on the whole chain, ``R_hypothesis @ R_canon_obj``
    against ``R_cam_obj`` on the centred object points, so the canonical module learns through it as through the PLoss.

    Args:
        model: a CaRE with ``rotation_input == "crop"`` and anchors (``model.crop.bins > 0``).
        out: its outputs (``R_hypotheses`` (B, K, 3, 3), ``score`` (B, K), ``T_canon_obj`` (B, 4, 4)).
        R_true: (B, 3, 3) ``R_cam_obj``. points: (B, P, 3) centred object points. diameter: (B,) metres.

    Returns:
        ``()`` cross-entropy plus the point distance in diameters (the ``cpu`` preset's ``rotation_loss="diameter"``).
    """
    branch, B = model.crop_branch, R_true.shape[0]
    R_canon_obj = out["T_canon_obj"][..., :3, :3].float()
    target = R_true @ R_canon_obj.detach().transpose(-1, -2)  # (B, 3, 3) R_cam_canon
    no_symmetry = torch.zeros(B, dtype=torch.bool, device=R_true.device)  # CaRE's drills
    labels, nearest = anchor_labels(branch.anchors, target, no_symmetry, target.new_zeros(B, 3), branch.bin_sigma_deg)
    R_near = out["R_hypotheses"][torch.arange(B, device=nearest.device), nearest].float()  # (B, 3, 3)
    distance = point_distance(R_near @ R_canon_obj, R_true, points, diameter, no_symmetry)
    return F.cross_entropy(out["score"].float(), labels) + distance.mean()


def care_step(
    model: CaRE, data: CareData, index: Tensor, config: CareTrainConfig, generator: torch.Generator
) -> tuple[Tensor, dict[str, float]]:
    """The loss of one batch: ``PLoss + beta * CanonicalLoss`` (eq. 4.20 without the translation terms); with a
    crop branch that has anchors, its anchors' loss (:func:`_anchor_loss`) in place of the PLoss, which is then
    only measured.

    Args:
        model: the network (on its device, in train mode).
        data: the training frames.
        index: ``(B,)`` frames of the batch.
        config: the run's settings.
        generator: CPU generator of the point subsets and the noise.

    Returns:
        ``(loss, terms)``: the scalar loss to back-propagate and the float values of ``ploss``, ``canonical``
        and ``canonical_centred`` (the last two measured also at ``beta = 0``).
    """
    device = next(model.parameters()).device
    inst = data.instance[index]
    P = data.points.shape[1]
    points = data.points[inst]  # (B, P, 3) authoring frames
    centres = data.centres[inst]  # (B, 3)
    R_true = data.R_cam_obj[index]  # (B, 3, 3)
    if config.point_noise_deg > 0:
        points, T_noise_obj = rotate_points_noise(points, max_angle_deg=config.point_noise_deg, generator=generator)
        R_noise_obj = T_noise_obj[..., :3, :3]
        centres = (R_noise_obj @ centres[..., None])[..., 0]
        R_true = R_true @ R_noise_obj.transpose(-1, -2)  # the network sees the noise frame: R_cam_noise
    net_points = points[:, _subset(config.num_points, P, generator)]
    loss_points = (points - centres[:, None])[:, _subset(config.loss_points, P, generator)]
    canon_points = points[:, _subset(config.canonical_points, P, generator)]
    images = data.image_batch(index)
    if config.inplane_deg > 0:
        angles = (torch.rand(len(index), generator=generator, dtype=torch.float64) * 2 - 1) * math.radians(
            config.inplane_deg
        )
        images = rotate_images(images, angles, data.K)
        R_true = rotation_about_optical_axis(angles).float() @ R_true
    images = images.to(device)
    with autocast(device, config.precision):
        out = model(images, net_points.to(device))
    R_pred = out["R_cam_obj"].float()
    T_canon = out["T_canon_obj"].float()
    R_true = R_true.to(device)
    p_loss = ploss(R_pred, R_true, loss_points.to(device)).mean()
    if model.crop_branch is not None and model.crop_branch.config.bins > 0:  # the anchors' loss; PLoss only measured
        rotation_term = _anchor_loss(model, out, R_true, loss_points.to(device), data.diameters[inst].to(device))
        p_loss = p_loss.detach()
    else:
        rotation_term = p_loss
    first = _first_of_each(inst)
    if len(first) > 1:
        categories = torch.zeros(len(first), dtype=torch.long, device=device)
        with torch.set_grad_enabled(config.beta > 0 and torch.is_grad_enabled()):  # measured, not trained, at beta 0
            c_loss = canonical_loss(canon_points[first].to(device), T_canon[first], categories)
        with torch.no_grad():
            c_centred = centred_canonical_loss(
                canon_points[first].to(device), centres[first].to(device), T_canon[first]
            )
    else:
        c_loss, c_centred = T_canon.sum() * 0, torch.zeros(())
    loss = rotation_term + config.beta * c_loss if config.beta > 0 else rotation_term
    return loss, {
        "ploss": float(p_loss.detach()),
        "canonical": float(c_loss.detach()),
        "canonical_centred": float(c_centred),
    }


def train_care(
    config: CareTrainConfig,
    train_data: CareData,
    val_data: CareData | None = None,
    *,
    device: torch.device | None = None,
    progress: bool = False,
) -> tuple[CaRE, list[dict[str, float]]]:
    """Train CaRE on ``train_data``: Adam, ``config.epochs`` passes, a log row per epoch.

    Each epoch visits every training frame once, in an order drawn from ``(seed, epoch)``; the weights come from
    ``seed`` (:func:`caret.runtime.seeded`), so the same config and data give the same log and weights on the CPU.

    Args:
        config: the run's settings.
        train_data: training frames (and instances, whose canonical agreement is logged).
        val_data: held-out frames for the validation rotation error and ADD accuracy (optional).
        device: default :func:`caret.runtime.device`.
        progress: show a progress bar per epoch.

    Returns:
        ``(model, log)``: the trained :class:`caret.models.CaRE` (eval mode) and the log, a list of dicts with
        ``epoch`` (0 = before training, evaluations only), the epoch means of ``ploss``, ``canonical`` and
        ``canonical_centred`` (m^2), ``val_median_deg``, ``val_mean_deg``, ``val_add_accuracy`` (with
        ``val_data``), ``train_canonical_loss``, ``train_canonical_loss_centred`` (m^2, all training
        instances, no noise), ``train_disagreement_deg``, ``lr`` and ``seconds``.
    """
    device = device or default_device()
    with seeded(config.seed):
        model = CaRE(config.model)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    steps_per_epoch = math.ceil(len(train_data) / config.batch_size)
    scheduler = (
        torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.epochs * steps_per_epoch)
        if config.cosine
        else None
    )
    log = [{"epoch": 0, **_epoch_evaluation(model, config, train_data, val_data)}]
    for epoch in range(config.epochs):
        began = time.perf_counter()
        model.train()
        order = torch.randperm(len(train_data), generator=epoch_generator(config.seed, epoch, 0))
        generator = epoch_generator(config.seed, epoch, 1)
        sums = {"ploss": 0.0, "canonical": 0.0, "canonical_centred": 0.0}
        lr = optimizer.param_groups[0]["lr"]
        batches = order.split(config.batch_size)
        for index in tqdm(batches, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False):
            loss, terms = care_step(model, train_data, index, config, generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            for k in sums:
                sums[k] += terms[k]
        row = {"epoch": epoch + 1, **{k: v / len(batches) for k, v in sums.items()}, "lr": lr}
        row.update(_epoch_evaluation(model, config, train_data, val_data))
        row["seconds"] = time.perf_counter() - began
        log.append(row)
    model.eval()
    return model, log


def log_curve(log: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(epochs, values)`` of one entry of a training log, over the rows that have it."""
    rows = [r for r in log if r.get(key) is not None]
    return np.array([r["epoch"] for r in rows]), np.array([r[key] for r in rows], dtype=float)
