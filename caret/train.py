"""Training CaRET (thesis section 4.3): the full objective, staged training, checkpoints that resume exactly.

One training step (:func:`training_step`):

1. Gather one object per category slot from the batch, sub-sample its points, and rotate them by a random
   0-15 degree noise rotation ``T_noise_obj`` (section 4.3).
2. Run the network. The canonical module sees the *noisy* points, so it predicts ``T_canon_noise``.
3. Build the translation targets from the predicted canonical origin (eq. 4.6-4.7):
   ``T_cam_canon = T_cam_obj @ inv(T_canon_noise @ T_noise_obj)``; its translation is the origin whose pixel
   the heatmap must mark and whose depth the z-map must hold (:func:`caret.dataset.dense_targets`).
4. The objective (eq. 4.17-4.20): ``L_seg + L_z + L_heat + alpha * SceneLoss + beta * CanonicalLoss +
   gamma * L_reg`` (the terms in m^2 times ``metric_loss_scale``, 1 in every preset). SceneLoss compares the
   noisy points under the predicted ``T_cam_canon @ T_canon_noise`` (rotation from the branch, translation from
   the targets) with their true camera positions, with SLoss for symmetric and PLoss for the other categories.

Epochs are a fixed number of frames drawn with a generator seeded by ``(seed, epoch)``, so a run resumed from
the checkpoint of epoch ``e`` continues exactly as an uninterrupted one (on the CPU).
"""

from __future__ import annotations

import dataclasses
import io
import json
import lzma
import math
import os
import time
import types
import typing
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel
from tqdm.auto import tqdm

from caret.augment import camera_noise, rotate_points_noise
from caret.crop_rotation import CropRotationConfig, branch_loss
from caret.crops import encode_translation, object_extent
from caret.dataset import PoseDataset, TargetSizes, dense_targets, resize_labels
from caret.errors import CaretError
from caret.geometry import apply_transform, invert_transform, make_transform, rotation_of, translation_of
from caret.instances import candidate_labels, centre_targets, centroid_offsets, match_to_truth
from caret.io import write_bytes
from caret.losses import canonical_loss, focal_loss, origin_surface_penalty, scene_loss
from caret.models import CaRET, CaretConfig, crop_inputs
from caret.runtime import autocast, check_precision, epoch_generator, evaluating, seeded, uses_bf16
from caret.runtime import device as default_device

LOSS_TERMS = ("seg", "offset", "centre", "category", "z", "heat", "scene", "translation", "canonical", "reg", "total")


@dataclass(frozen=True)
class TrainConfig:
    """A training run. Presets in :data:`PRESETS`; every field can be overridden.

    Attributes:
        model: the network's sizes and rotation representation (``model.canonical=False``: the baseline).
        epochs: number of epochs.
        frames_per_epoch: frames sampled (with replacement) per epoch (the thesis: 1000).
        batch_size: frames per step.
        lr: Adam's learning rate, annealed by a cosine over all epochs.
        alpha, beta, gamma: weights of SceneLoss, CanonicalLoss and the origin regulariser.
        metric_loss_scale: multiplies the terms measured in m^2 (z-map, SceneLoss, CanonicalLoss, origin
            regulariser) against the unitless segmentation and heatmap losses (100: decimetres). The thesis
            does not state its units. At `cpu` scale 100 gave a better z-map but a worse heatmap and worse
            poses than 1 (``docs/training.md``), so every preset keeps 1.
        reg_threshold: squared distance (m^2) from the canonical origin to the object under which L_reg is 0.
        first_stage_epochs: epochs that train segmentation, offsets, z-map and heatmap only (staged training;
            the branches do not run, so their BatchNorm statistics stay as they are: a first-stage fine-tune).
        freeze_canonical_after: epoch after which the canonical module stops learning (``None``: never).
        point_noise_deg: largest rotational noise on the input points, degrees (0: none).
        camera_noise: apply Stillleben's camera model to the images.
        num_points: points per object given to the PointNet.
        canonical_points: points per object in CanonicalLoss.
        seed: seeds the initialisation, the sampling and the noise.
        workers: DataLoader processes.
        precision: ``"fp32"``, ``"bf16"`` (autocast of the network; losses stay in float32) or ``"auto"``: bf16 where
            the hardware has it natively (:func:`caret.runtime.native_bf16`; emulated it is 10x slower), else fp32.
        channels_last: use the channels-last memory layout for the images and convolutions.
        crop_repeats: crops of each object per step for the crop branch, each with its own jitter and roll
            (1: one; the thesis has no crops).
        rotation_loss: ``"scene"`` (the thesis): SceneLoss in m^2, weighted by ``alpha``; ``"diameter"``: the
            point distance in units of the object's diameter, not squared, over the crop branch's hypotheses
            (:func:`caret.crop_rotation.branch_loss`; needs ``model.rotation_input == "crop"``).
        crop_masks: where the crop branches' training crops come from: ``"true"`` masks, or the network's own
            ``"predicted"`` segmentation (detached), as at test time (docs/training.md, the cpu run); or, with a
            foreground model, the objects it finds itself, each ``"matched"`` to the true object it overlaps most
            (the true mask where none overlaps it by a quarter; :func:`caret.instances.match_to_truth`), so the
            labels stay true. Both cost one more forward pass of the first stage per step, without gradients.
        true_crop_epochs: epochs whose training crops are cut at the true masks before ``crop_masks`` takes over (a
            curriculum: the pose branches leave their plateau on clean crops first, docs/training.md rows F; 0:
            ``crop_masks`` from the first epoch).
        warmup_steps: the learning rate rises linearly over this many steps (0: none, the thesis).
        weight_decay: AdamW's decoupled weight decay (0: plain Adam, the thesis).
        naming_epochs: the last epochs of the run train only the namer (``model.crop.namer``, started from a copy
            of the crop branch's encoder and classifier) on the candidates the rest of the network, frozen and in
            eval mode, finds in the frames (:func:`naming_step`; docs/training.md, row F6; 0: none, the thesis).
            The other epochs' cosine then spans ``epochs - naming_epochs``.
        naming_lr: the naming epochs' learning rate, after a warm-up of 50 steps annealed by a cosine over
            those epochs.
        branch_epochs: the first epochs of the run train only the crop branches (rotation, translation and the
            category head), on the crops that ``true_crop_epochs`` and ``crop_masks`` give; the first stage, the
            PointNet and the canonical module stay as they are (in eval mode; the first stage runs without
            gradients where the crops are the model's own). A fine-tune of a trained model's pose branches
            (``--init``; docs/training.md, row B2); 0: none (the thesis has no crops).
        offset_weight: ``model.segmentation == "foreground"`` only (elsewhere it must stay 1): the weight of the L1
            loss on the centre offsets that split the foreground into objects (docs/training.md, row F8b; the
            thesis has no offsets).
    """

    model: CaretConfig = CaretConfig()
    epochs: int = 2
    frames_per_epoch: int = 8
    batch_size: int = 4
    lr: float = 1e-4
    alpha: float = 1.0
    beta: float = 0.5
    gamma: float = 1.0
    metric_loss_scale: float = 1.0
    reg_threshold: float = 0.02**2
    first_stage_epochs: int = 0
    freeze_canonical_after: int | None = None
    point_noise_deg: float = 15.0
    camera_noise: bool = True
    num_points: int = 256
    canonical_points: int = 128
    seed: int = 0
    workers: int = 0
    precision: str = "fp32"
    channels_last: bool = False
    rotation_loss: str = "scene"
    crop_repeats: int = 1
    crop_masks: str = "true"
    true_crop_epochs: int = 0
    warmup_steps: int = 0
    weight_decay: float = 0.0
    naming_epochs: int = 0
    naming_lr: float = 3e-4
    offset_weight: float = 1.0
    branch_epochs: int = 0

    def __post_init__(self):
        if self.rotation_loss not in ("scene", "diameter"):
            raise ValueError(f"rotation_loss must be 'scene' or 'diameter', not {self.rotation_loss!r}")
        if self.rotation_loss == "diameter" and self.model.rotation_input != "crop":
            raise ValueError(
                "rotation_loss='diameter' trains the crop branch's hypotheses: set model.rotation_input='crop'"
            )
        if self.model.translation_input == "crop" and self.rotation_loss != "diameter":
            raise ValueError(
                "model.translation_input='crop' is trained with the crop branch's loss: set rotation_loss='diameter'"
            )
        check_precision(self.precision)
        if self.channels_last and self.model.width == 8:
            # torch 2.13's CPU backward of the 1x1 stride-2 shortcut with 8 channels aborts on channels-last input
            raise ValueError(
                "channels_last=True with model.width=8 crashes torch 2.13 on the CPU (docs/training.md): use channels_last=False or another width"
            )
        if self.crop_masks not in ("true", "predicted", "matched"):
            raise ValueError(f"crop_masks must be 'true', 'predicted' or 'matched', not {self.crop_masks!r}")
        if self.model.segmentation == "foreground" and self.rotation_loss != "diameter":
            raise ValueError(
                "segmentation='foreground' trains its classifier with the crop branch's loss: set rotation_loss='diameter'"
            )
        if self.crop_masks == "matched" and self.model.segmentation != "foreground":
            raise ValueError(
                "crop_masks='matched' matches the foreground's objects: set model.segmentation='foreground'"
            )
        if self.true_crop_epochs and self.crop_masks == "true":
            raise ValueError(
                f"true_crop_epochs={self.true_crop_epochs} comes before crop_masks 'predicted' or 'matched'; with 'true' set it to 0"
            )
        if self.model.crop.reject and self.crop_masks != "matched":
            raise ValueError(
                "model.crop.reject learns 'no object' from the unmatched candidates: set crop_masks='matched'"
            )
        if not 0 <= self.offset_weight < math.inf:
            raise ValueError(f"offset_weight is a loss weight, a finite number at least 0; got {self.offset_weight}")
        if self.offset_weight != 1.0 and self.model.segmentation != "foreground":
            raise ValueError(
                "offset_weight weighs the foreground's centre offsets: set model.segmentation='foreground' too"
            )
        if not (
            math.isfinite(self.lr)
            and self.lr > 0
            and math.isfinite(self.metric_loss_scale)
            and self.metric_loss_scale > 0
        ):
            raise ValueError(f"lr and metric_loss_scale must be finite and > 0: {self.lr}, {self.metric_loss_scale}")
        if not all(math.isfinite(w) and w >= 0 for w in (self.alpha, self.beta, self.gamma, self.reg_threshold)):
            raise ValueError(
                f"alpha, beta, gamma and reg_threshold must be finite and >= 0: {self.alpha}, {self.beta}, {self.gamma}, {self.reg_threshold}"
            )
        if not 0 <= self.point_noise_deg <= 180:
            raise ValueError(f"point_noise_deg must be 0 to 180 degrees, not {self.point_noise_deg}")
        if (
            not 0 <= self.seed < 2**32
            or min(self.workers, self.first_stage_epochs, self.true_crop_epochs, self.freeze_canonical_after or 0) < 0
        ):
            values = (
                self.seed,
                self.workers,
                self.first_stage_epochs,
                self.true_crop_epochs,
                self.freeze_canonical_after,
            )
            raise ValueError(
                f"seed (0 to 2^32 - 1), workers, first_stage_epochs, true_crop_epochs and freeze_canonical_after must be >= 0: {values}"
            )
        if not 0 <= self.naming_epochs <= self.epochs or not (math.isfinite(self.naming_lr) and self.naming_lr > 0):
            raise ValueError(
                f"naming_epochs must be 0 to epochs ({self.epochs}) and naming_lr finite and > 0: {self.naming_epochs}, {self.naming_lr}"
            )
        if self.naming_epochs and not self.model.crop.namer:
            raise ValueError(
                "naming_epochs train the namer of the foreground's candidates: set model.crop.namer=true too"
            )
        if self.model.crop.namer and not self.naming_epochs:
            raise ValueError(
                "model.crop.namer is trained in the naming epochs only: set naming_epochs too (or drop the namer)"
            )
        if self.branch_epochs:
            if self.model.rotation_input != "crop":
                raise ValueError(
                    "branch_epochs train the crop branches alone: set model.rotation_input='crop' (or branch_epochs=0)"
                )
            if self.first_stage_epochs:
                raise ValueError("branch_epochs and first_stage_epochs are both the first epochs of a run: set one of them to 0 "
                                 "(fine-tune the first stage and the branches in two runs, each --init the one before)")  # fmt: skip
            if not 0 <= self.branch_epochs <= self.epochs - self.naming_epochs:
                raise ValueError(
                    f"branch_epochs must be 0 to epochs - naming_epochs ({self.epochs - self.naming_epochs}), not {self.branch_epochs}"
                )
        if self.warmup_steps < 0 or not self.weight_decay >= 0:
            raise ValueError(f"warmup_steps and weight_decay must be >= 0: {self.warmup_steps}, {self.weight_decay}")
        if (
            min(
                self.epochs,
                self.frames_per_epoch,
                self.batch_size,
                self.num_points,
                self.canonical_points,
                self.crop_repeats,
            )
            < 1
        ):
            counts = (
                self.epochs,
                self.frames_per_epoch,
                self.batch_size,
                self.num_points,
                self.canonical_points,
                self.crop_repeats,
            )
            raise ValueError(
                f"epochs, frames_per_epoch, batch_size, num_points, canonical_points and crop_repeats must be >= 1: {counts}"
            )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> TrainConfig:
        return cls(**{**record, "model": CaretConfig(**record["model"])})  # CaretConfig reads its nested crop dict


def override(config: TrainConfig, *settings: str) -> TrainConfig:
    """``config`` with fields set from ``"field=JSON"`` strings; nested fields are dotted.

    ``override(PRESETS["cpu"], 'crop_masks="matched"', "model.crop.reject=true")``. Each value is JSON (strings in
    double quotes, ``true``/``false``/``null``) of the field's declared type (an integer where a float is declared
    becomes a float; ``null`` only where the field may be ``None``). Every setting is applied before the config
    checks itself, so their order does not matter.

    Raises:
        CaretError: for an unknown field, a value that is not JSON or not of the field's type, or a config that
            refuses the values, with what to do.
    """
    record = config.to_json()
    for setting in settings:
        dotted, value = _parse_setting(setting)
        node, kind, names = record, type(config), dotted.split(".")
        for depth, name in enumerate(names):
            hints = typing.get_type_hints(kind)
            fields = [f.name for f in dataclasses.fields(kind)]
            if name not in fields:
                raise CaretError(
                    f"--set {dotted}: {kind.__name__} has no field {name!r}; its fields: {', '.join(fields)}"
                )
            hint = hints[name]
            if depth < len(names) - 1:
                if not dataclasses.is_dataclass(hint):
                    raise CaretError(f"--set {dotted}: {name!r} is a value, not a group of fields")
                node, kind = node[name], hint
            elif dataclasses.is_dataclass(hint):
                first = dataclasses.fields(hint)[0].name
                raise CaretError(
                    f"--set {dotted}: {name!r} is a group of fields: set them one by one, e.g. --set {dotted}.{first}=..."
                )
            else:
                node[name] = _of_type(value, hint, dotted)
    try:
        return TrainConfig.from_json(record)
    except (TypeError, ValueError) as error:
        raise CaretError(f"--set {' '.join(settings)}: {error}") from None


INFERENCE_FIELDS = (
    "model.heat_naming",
    "model.test_rolls",
    "model.foreground_opening",
    "model.zmap_depth",
    "model.split_merged",
    "model.refine_masks",
)
"""Config fields that change how a trained network's outputs are read, not what its weights are: ``evaluate`` and
``export`` take them in ``--set`` (:func:`inference_override`). Where training reads them too, a run does not
resume across them (:data:`_RESUMABLE_ACROSS`)."""


_FOREGROUND_FIELDS = {"model.heat_naming": float, "model.foreground_opening": int, "model.split_merged": bool}
"""The inference fields that only a ``segmentation="foreground"`` model reads, with their types."""


def inference_override(config: TrainConfig, *settings: str) -> TrainConfig:
    """:func:`override` for a trained network: only the fields of :data:`INFERENCE_FIELDS` may change.

    Raises:
        CaretError: for an unknown field or a bad value (as :func:`override`), any other field (its value is fixed
            by the weights: retrain instead), or ``model.heat_naming`` / ``model.foreground_opening`` /
            ``model.split_merged`` on a model without a foreground.
    """
    for setting in settings:
        name = setting.partition("=")[0]
        if name not in INFERENCE_FIELDS:
            override(config, setting)  # an unknown field or a bad value: its own message
            raise CaretError(f"--set {name}: a trained network's {name} is fixed by its weights; after training only "
                             f"{', '.join(INFERENCE_FIELDS)} can change (train again for the others)")  # fmt: skip
        if name in _FOREGROUND_FIELDS and config.model.segmentation != "foreground":
            _of_type(
                _parse_setting(setting)[1], _FOREGROUND_FIELDS[name], name
            )  # a value of the wrong kind: its own message first
            raise CaretError(f"--set {name}: this network finds its objects by its category segmentation "
                             f"(model.segmentation={config.model.segmentation!r}); {name.split('.')[-1]} applies to foreground models only")  # fmt: skip
    return override(config, *settings)


def config_of(state: dict, path: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` stored in a checkpoint ``state`` read from ``path``.

    Raises:
        CheckpointError: for a config of another caret version (fields this one does not know).
    """
    try:
        return TrainConfig.from_json(json.loads(state["config"]))
    except (TypeError, ValueError, KeyError) as err:
        raise foreign_checkpoint(path, err) from None


def foreign_checkpoint(path: str | Path, err: Exception) -> CheckpointError:
    """The error for a checkpoint whose config fields or weights are another caret version's."""
    detail = " ".join(str(err).split())[:200]
    return CheckpointError(
        f"{path} was written by another version of caret ({type(err).__name__}: {detail}); train it again with this one"
    )


def _parse_setting(setting: str) -> tuple[str, Any]:
    """``"field=JSON"`` -> ``(field, value)``; NaN and infinities are refused."""
    dotted, sep, text = setting.partition("=")
    if not sep or not dotted:
        raise CaretError(f"--set {setting!r}: write FIELD=VALUE, e.g. --set lr=3e-4 or --set crop_masks='\"matched\"'")

    def no_constant(name: str) -> None:
        raise ValueError(name)

    try:
        return dotted, json.loads(text, parse_constant=no_constant)
    except ValueError:
        pass
    if text in ("True", "False", "None"):
        hint = "write " + {"True": "true", "False": "false", "None": "null"}[text]
    elif _is_number(text):
        hint = f"write numbers as JSON, e.g. {float(text)!r}" if math.isfinite(float(text)) else "give a finite number"
    else:
        hint = f"strings in double quotes: {dotted}='\"{text}\"'"
    raise CaretError(f"--set {setting!r}: {text!r} is not a JSON value ({hint})")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _is_json_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _of_type(value: Any, hint: Any, name: str) -> Any:
    """``value`` as the declared type ``hint`` (``float``, ``int``, ``bool``, ``str``, ``tuple[float, ...]`` from a
    JSON list, or a union of them with ``None``), or a :class:`CaretError`."""
    kinds = (
        typing.get_args(hint)
        if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union
        else (hint,)
    )
    if value is None and type(None) in kinds:
        return None
    for kind in kinds:
        if kind is float and _is_json_number(value):
            return float(value)
        if kind in (int, bool, str) and type(value) is kind:
            return value
        if typing.get_origin(kind) is tuple and isinstance(value, list) and all(_is_json_number(v) for v in value):
            return tuple(float(v) for v in value)
    wanted = " or ".join(
        "null" if k is type(None) else "a list of numbers" if typing.get_origin(k) is tuple else k.__name__
        for k in kinds
    )
    raise CaretError(f"--set {name}: expected {wanted}, got {json.dumps(value)}")


PRESETS: dict[str, TrainConfig] = {
    "smoke": TrainConfig(
        model=CaretConfig(width=8, refine_channels=16, roi_size=8, branch_channels=8, point_features=32, hidden=32),
        epochs=2, frames_per_epoch=8, batch_size=4, lr=1e-3, num_points=64, canonical_points=32,
    ),
    # the 60-minute preset (docs/training.md, "The rotation ladder"): rotation and translation from a crop branch
    # on masked, allocentric zoom-in crops (512 anchors + residuals, scale-invariant translation), trained in
    # units of the diameter from ground-truth masks, with a warm-up and AdamW; objects found by a class-agnostic
    # foreground and centre votes, named by the crop branch (rows S); 46 epochs on crops at the true masks, then
    # 20 on the objects it finds itself (row F4), named by the crop classifier and the origin heatmap together (row F5),
    # each pose read from 8 rolled crops (rows F7, R7), its depth blended with the z-map's (row B3), a candidate split where
    # two objects' votes fused (row R6);
    # 66 epochs take about 53 minutes on 2 cores with AMX (bf16), an estimated 2.8 hours on 2 AVX2 cores (fp32:
    # precision="auto"; docs/training.md)
    "cpu": TrainConfig(
        model=CaretConfig(width=16, refine_channels=48, roi_size=16, branch_channels=32, point_features=128, hidden=128,
                          rotation_input="crop", translation_input="crop", crop=CropRotationConfig(bins=512), segmentation="foreground",
                          heat_naming=4.0, test_rolls=8, zmap_depth=0.75, split_merged=True),
        epochs=66, frames_per_epoch=500, batch_size=16, lr=1e-3, first_stage_epochs=0, workers=2, num_points=256,
        canonical_points=96, precision="auto", channels_last=True, rotation_loss="diameter", crop_repeats=2,
        crop_masks="matched", true_crop_epochs=46, warmup_steps=200, weight_decay=1e-4,
    ),
    # the thesis's network at cpu scale (RoI features, heatmap and z-map, SceneLoss): docs/results.md's tables
    "cpu_roi": TrainConfig(
        model=CaretConfig(width=16, refine_channels=48, roi_size=16, branch_channels=32, point_features=128, hidden=128),
        epochs=40, frames_per_epoch=500, batch_size=16, lr=1e-3, first_stage_epochs=5, workers=2,
        num_points=256, canonical_points=96, precision="auto", channels_last=True,  # fastest here: python -m caret bench train
    ),
    "paper": TrainConfig(  # the thesis's settings (section 4.3, 5.2), for a GPU
        model=CaretConfig(width=64, refine_channels=256, roi_size=32, branch_channels=128, point_features=512, hidden=512),
        epochs=1400, frames_per_epoch=1000, batch_size=16, lr=1e-4, beta=0.5, first_stage_epochs=20,
        freeze_canonical_after=300, point_noise_deg=15.0, workers=8, num_points=512, canonical_points=256,
    ),
}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The objective
# ---------------------------------------------------------------------------------------------


def category_slots(category: Tensor, num_categories: int) -> tuple[Tensor, Tensor]:
    """For each category, the first object of that category in each sample.

    Args:
        category: (B, M) class ids (1..N, 0 for padding).
        num_categories: N.

    Returns:
        ``index`` (B, N) into the M objects (0 where absent) and ``present`` (B, N) bool.
    """
    wanted = torch.arange(1, num_categories + 1, device=category.device)
    match = category[:, None, :] == wanted[None, :, None]  # (B, N, M)
    present = match.any(-1)
    index = match.float().argmax(-1)
    return index, present


def slot_masks(instance_mask: Tensor, index: Tensor, present: Tensor) -> Tensor:
    """The true mask of each category slot's object: ``instance_mask`` (B, H, W) annotation index per pixel (-1
    none), ``index``, ``present`` (B, N) from :func:`category_slots` -> (B, N, H, W) bool (empty where absent)."""
    return (instance_mask.long()[:, None] == index[..., None, None]) & present[..., None, None]


def gather_slots(x: Tensor, index: Tensor) -> Tensor:
    """Each category slot's row of a per-object tensor: ``x[b, index[b, n]]`` for (B, M, ...) ``x`` and the
    (B, N) ``index`` of :func:`category_slots` -> (B, N, ...)."""
    shape = index.shape + x.shape[2:]
    return x.gather(1, index.reshape(*index.shape, *([1] * (x.dim() - 2))).expand(shape))


def _subsample(points: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """The same random ``count`` of the P points for every object: (..., P, 3) -> (..., count, 3)."""
    P = points.shape[-2]
    if count >= P:
        return points
    keep = torch.randperm(P, generator=generator)[:count].to(points.device)
    return points[..., keep, :]


@dataclass
class StepResult:
    loss: Tensor
    terms: dict[str, float] = field(default_factory=dict)


def training_step(
    model: CaRET,
    batch: dict[str, Tensor],
    config: TrainConfig,
    generator: torch.Generator,
    first_stage_only: bool = False,
    crop_masks: str | None = None,
    branches_only: bool = False,
) -> StepResult:
    """The loss of one batch (see the module docstring); call ``.loss.backward()`` on the result.

    Args:
        model: a :class:`caret.models.CaRET`.
        batch: a collated batch of :class:`caret.dataset.PoseDataset` samples, on the model's device.
        config: loss weights and noise settings.
        generator: CPU generator for the point sub-sampling and the noise.
        first_stage_only: only the segmentation, offset, z-map and heatmap losses (staged training); the
            branches do not run, so their BatchNorm statistics stay as they are.
        crop_masks: where the crops come from in this step (``None``: ``config.crop_masks``; the training loop
            passes ``"true"`` during ``config.true_crop_epochs``).
        branches_only: only the crop branches' losses (rotation, translation, category; ``config.branch_epochs``):
            the first stage runs only to find the objects where ``crop_masks`` asks for them, without gradients.
    """
    crop_masks = crop_masks or config.crop_masks
    net = model.module if isinstance(model, DistributedDataParallel) else model
    N = net.config.num_categories
    device = batch["image"].device
    images = _step_images(batch, config, generator)
    index, present = category_slots(batch["category"], N)
    points = _subsample(
        gather_slots(batch["points"], index), config.num_points, generator
    )  # (B, N, P, 3), object frames
    T_cam_obj = gather_slots(batch["T_cam_obj"], index)  # (B, N, 4, 4)
    if config.point_noise_deg > 0:
        noisy, T_noise_obj = rotate_points_noise(
            points.cpu(), max_angle_deg=config.point_noise_deg, generator=generator
        )
        noisy, T_noise_obj = noisy.to(device), T_noise_obj.to(device)
    else:
        noisy, T_noise_obj = points, torch.eye(4, device=device).expand(*points.shape[:2], 4, 4)

    crops = reject_crops = None
    if net.config.rotation_input == "crop" and not first_stage_only:  # ground-truth masks, jittered boxes, rolled crops
        owner = slot_masks(batch["instance_mask"], index, present)  # (B, N, H, W)
        if crop_masks == "predicted":  # the crops the branches will see at test time
            first = _first_stage_outputs(net, images, config)
            with torch.no_grad(), autocast(device, config.precision):  # named as at test time
                owner = (
                    net.object_masks(images.float(), first, batch["K"], N) & present[..., None, None]
                )  # (B, N, H/2, W/2)
        elif crop_masks == "matched":  # the model's own objects, each with the labels of the truth it covers
            first = _first_stage_outputs(net, images, config)
            candidates, valid = net.candidates(first, N)
            truth = F.interpolate(owner.float(), size=candidates.shape[-2:], mode="nearest-exact") > 0.5
            owner, _, claimed = match_to_truth(candidates, truth)  # (B, N, H/2, W/2)
            if net.config.crop.reject:  # the candidates on no annotated object at all
                every = _annotation_masks(batch, candidates.shape[-1])  # (B, M, H/2, W/2)
                unclaimed = (
                    valid & ~claimed & ~match_to_truth(candidates, every)[2]
                )  # (B, N + 2): distractors, fragments, duplicates
                if bool(unclaimed.any()):
                    reject_crops = crop_inputs(images.float(), candidates, batch["K"], net.config.crop, generator)[0][
                        unclaimed
                    ]
        crops = crop_inputs(images.float(), owner, batch["K"], net.config.crop, generator, repeats=config.crop_repeats)
    with autocast(device, config.precision):
        out = model(
            images,
            noisy,
            crops=crops,
            reject_crops=reject_crops,
            first_stage_only=first_stage_only,
            branches_only=branches_only,
        )
    out = {k: v.float() for k, v in out.items()}

    # eq. 4.6-4.7: targets follow the predicted canonical origin (the prediction itself is not trained by them)
    T_canon_noise = out["T_canon_obj"]
    T_cam_canon_true = T_cam_obj @ invert_transform(T_canon_noise.detach() @ T_noise_obj)  # (B, N, 4, 4)
    zero = (out["R_crop_canon"] if branches_only else out["zmap"]).sum() * 0
    terms = (
        {"seg": zero, "z": zero, "heat": zero}
        if branches_only
        else _first_stage_terms(out, batch, T_cam_canon_true, index, present, N)
    )
    terms["offset"] = terms["centre"] = terms["category"] = terms["translation"] = (
        zero  # the foreground's and the crop branch's
    )
    if "offsets" in out:  # L1 on the offsets to the centre of each object's visible pixels
        instance = resize_labels(
            batch["instance_mask"].long(), batch["image"].shape[-2] // 2
        )  # the segmentation's size
        offsets, on_object = centroid_offsets(instance)
        if bool(on_object.any()):
            terms["offset"] = (out["offsets"] - offsets).abs().sum(1)[on_object].mean()
        if "centre_logits" in out:  # the centres themselves, as the origin heatmap's peaks are learned
            terms["centre"] = focal_loss(out["centre_logits"], centre_targets(instance))
    if first_stage_only or not bool(present.any()):
        terms.update(scene=zero, canonical=zero, reg=zero)
    else:
        symmetric = gather_slots(batch["symmetric"], index)
        T_cam_noise_true = T_cam_obj @ invert_transform(T_noise_obj)
        T_cam_canon_pred = make_transform(out["R_cam_canon"], translation_of(T_cam_canon_true))
        T_cam_noise_pred = T_cam_canon_pred @ T_canon_noise
        sel = present
        if config.rotation_loss == "diameter":  # in the crop camera, on the points in the canonical frame
            k = config.crop_repeats
            each = lambda x: x.repeat_interleave(k, 1)  # noqa: E731  (B, N, ...) -> (B, N * k, ...), slot-major
            R_crop_canon_true = out["R_crop_cam"] @ each(rotation_of(T_cam_canon_true))  # (B, N * k, 3, 3)
            canon_points = each(apply_transform(T_canon_noise, noisy))  # (B, N * k, P, 3)
            diameter, axis = gather_slots(batch["diameter"], index), gather_slots(batch["symmetry_axis"], index)
            axis = (rotation_of(T_canon_noise.detach() @ T_noise_obj) @ axis[..., None])[..., 0]  # the canonical frame
            s = each(sel)
            hypotheses = {"R": out["R_crop_canon"][s], "score": out["score"][s]}
            if "category_logits" in out:  # the crop names its slot's category
                slot = torch.arange(N, device=device).repeat_interleave(k).expand(s.shape)
                logits, labels = out["category_logits"][s], slot[s]
                if "reject_logits" in out:  # and the candidates that are no object say so (class N)
                    logits = torch.cat((logits, out["reject_logits"]))
                    labels = torch.cat((labels, labels.new_full(out["reject_logits"].shape[:1], N)))
                terms["category"] = F.cross_entropy(logits, labels)
            terms["scene"] = branch_loss(
                net.crop_branch,
                hypotheses,
                R_crop_canon_true[s],
                canon_points[s],
                each(diameter)[s],
                each(symmetric)[s],
                each(axis)[s],
            )
            if "t_code" in out:  # L1 on (du, dv, log rho) of the canonical origin in each crop
                extent = each(object_extent(noisy))
                code_true = encode_translation(
                    each(translation_of(T_cam_canon_true)),
                    out["R_crop_cam"],
                    out["K_crop"],
                    extent,
                    net.config.crop.crop_size,
                )
                # an object almost wholly outside the image can have its origin beside or behind the crop's camera
                # (no finite log-depth): such crops teach no translation
                usable = s & torch.isfinite(code_true).all(-1) & (code_true[..., :2].abs() <= 1).all(-1)
                if bool(usable.any()):
                    terms["translation"] = (out["t_code"][usable] - code_true[usable]).abs().sum(-1).mean()
        else:
            terms["scene"] = scene_loss(T_cam_noise_pred[sel], T_cam_noise_true[sel], noisy[sel], symmetric[sel]).mean()
        canon_points = _subsample(noisy, config.canonical_points, generator)
        categories = torch.arange(1, N + 1, device=device).expand_as(present)
        if branches_only:  # the canonical module runs without gradients: nothing to train
            terms["canonical"] = terms["reg"] = zero
        else:
            terms["canonical"] = canonical_loss(canon_points[sel], T_canon_noise[sel], categories[sel])
            terms["reg"] = origin_surface_penalty(
                apply_transform(T_canon_noise[sel], canon_points[sel]), config.reg_threshold
            ).mean()
    metric = terms["z"] + config.beta * terms["canonical"] + config.gamma * terms["reg"]  # m^2
    rotation = config.alpha * terms["scene"] + terms["translation"]
    if config.rotation_loss == "scene":
        metric, rotation = metric + rotation, 0.0  # SceneLoss is in m^2 too
    loss = (
        terms["seg"]
        + config.offset_weight * terms["offset"]
        + terms["centre"]
        + terms["category"]
        + terms["heat"]
        + rotation
        + config.metric_loss_scale * metric
    )
    return StepResult(loss, {**{k: float(v.detach()) for k, v in terms.items()}, "total": float(loss.detach())})


def _first_stage_terms(
    out: dict[str, Tensor], batch: dict[str, Tensor], T_cam_canon_true: Tensor, index: Tensor, present: Tensor, N: int
) -> dict[str, Tensor]:
    """The segmentation, z-map and heatmap losses; the heatmap and z-map targets follow each slot's canonical origin
    in ``T_cam_canon_true`` (B, N, 4, 4) (eq. 4.6-4.7)."""
    origins = translation_of(batch["T_cam_obj"]).clone()  # (B, M, 3): other objects keep their own origin
    b, n = present.nonzero(as_tuple=True)
    origins[b, index[b, n]] = translation_of(T_cam_canon_true)[b, n]
    H, W = batch["image"].shape[-2:]  # the heads' output sizes follow the image (256 -> 128 / 64 / 32)
    sizes = TargetSizes(seg=H // 2, zmap=H // 4, heatmap=H // 8)
    targets = dense_targets(
        batch["instance_mask"].long(), batch["category"], origins, batch["K"], num_categories=N, sizes=sizes
    )
    return {
        "seg": F.cross_entropy(
            out["seg_logits"], targets["seg"].clamp_max(out["seg_logits"].shape[1] - 1)
        ),  # foreground: 0 / 1
        "z": (((out["zmap"] - targets["zmap"]) ** 2) * targets["zmask"]).sum() / targets["zmask"].sum().clamp_min(1),
        "heat": focal_loss(out["heatmap_logits"], targets["heatmap"]),
    }


def _annotation_masks(batch: dict[str, Tensor], size: int) -> Tensor:
    """The visible mask of every annotated object of the batch at ``size`` x ``size``: (B, M, size, size) bool
    (empty for padding)."""
    labels = resize_labels(batch["instance_mask"].long(), size)  # (B, size, size), -1 none
    return labels[:, None] == torch.arange(batch["category"].shape[1], device=labels.device)[None, :, None, None]


def _first_stage_outputs(net: CaRET, images: Tensor, config: TrainConfig) -> dict[str, Tensor]:
    """The first stage's outputs without gradients, in float32 (where a step reads the model's own objects)."""
    with torch.no_grad(), autocast(images.device, config.precision):
        return {k: v.float() for k, v in net.first_stage(images)[1].items()}


def _step_images(batch: dict[str, Tensor], config: TrainConfig, generator: torch.Generator) -> Tensor:
    """The batch's images as a step feeds them to the network: (B, 3, H, W), with the camera noise and memory
    layout of ``config``."""
    images = batch["image"]
    if config.camera_noise:
        images = camera_noise(images.cpu(), generator=generator).to(images.device)
    return images.contiguous(memory_format=torch.channels_last) if config.channels_last else images


def naming_step(model: CaRET, batch: dict[str, Tensor], config: TrainConfig, generator: torch.Generator) -> StepResult:
    """The loss of one batch in the naming epochs (``config.naming_epochs``): the namer's cross-entropy on the
    candidates that the (frozen) first stage finds in the frames, each labelled with the category of the
    annotated object it stands for or "no object" (:func:`caret.instances.candidate_labels`), cut as
    ``config.crop_repeats`` crops each with the training augmentation (jittered boxes, rolls). Only the namer
    gets gradients; the terms other than ``category`` are 0.

    Args:
        model: a :class:`caret.models.CaRET` (or its DistributedDataParallel wrapper) whose crop branch has a
            started namer. batch, config, generator: as for :func:`training_step`.
    """
    net = model.module if isinstance(model, DistributedDataParallel) else model
    N, device = net.config.num_categories, batch["image"].device
    images = _step_images(batch, config, generator)
    first = _first_stage_outputs(net, images, config)
    candidates, valid = net.candidates(first, N)  # (B, N + 2, H/2, W/2)
    labels = candidate_labels(
        candidates, valid, _annotation_masks(batch, candidates.shape[-1]), batch["category"], N
    )  # (B, N + 2)
    namer = net.crop_branch.namer
    if not bool(
        valid.any()
    ):  # nothing found in these frames: no gradient (weight decay and momentum still move the namer)
        loss = sum(p.sum() for p in namer.parameters()) * 0.0
    else:
        k = config.crop_repeats
        chosen = valid.repeat_interleave(k, 1)  # (B, (N + 2) * k), candidate-major as the crops
        crops = crop_inputs(images.float(), candidates, batch["K"], net.config.crop, generator, repeats=k)[0][
            chosen
        ]  # (C, 4, S, S)
        if config.channels_last:
            crops = crops.contiguous(memory_format=torch.channels_last)
        with autocast(device, config.precision):
            logits = namer(crops).float()  # (C, N + 1)
        loss = F.cross_entropy(logits, labels.repeat_interleave(k, 1)[chosen])
    terms = {k: 0.0 for k in LOSS_TERMS}
    terms["category"] = terms["total"] = float(loss.detach())
    return StepResult(loss, terms)


_NAMING_WARMUP_STEPS = 50  # the probe's (docs/training.md, row F6); the naming epochs have a few hundred steps


def _naming_lr(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
    """The naming epochs' learning rate at ``step`` of ``epoch``: a linear warm-up, then a cosine to 0."""
    done = (epoch - (config.epochs - config.naming_epochs)) * steps_per_epoch + step
    progress = done / max(config.naming_epochs * steps_per_epoch, 1)
    return config.naming_lr * min(1.0, (done + 1) / _NAMING_WARMUP_STEPS) * 0.5 * (1 + math.cos(math.pi * progress))


# ---------------------------------------------------------------------------------------------
# Runs, checkpoints, logs
# ---------------------------------------------------------------------------------------------


def distributed_context() -> tuple[int, int]:
    """``(rank, world_size)``; joins the process group when launched by ``torchrun`` with several processes
    (NCCL on CUDA, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


class CheckpointError(CaretError, RuntimeError):
    """A checkpoint that cannot be used: corrupt, or written for another configuration."""


class TrainingError(CaretError, RuntimeError):
    """A run that cannot go on (a non-finite loss or weights); the last checkpoint is left as it was."""


def _epoch_indices(n: int, config: TrainConfig, epoch: int) -> list[int]:
    """The frames of an epoch: ``frames_per_epoch`` draws with replacement, from ``(seed, epoch)``."""
    return torch.randint(n, (config.frames_per_epoch,), generator=epoch_generator(config.seed, epoch, 0)).tolist()


def save_checkpoint(
    path: Path,
    model,
    optimizer,
    scheduler,
    epoch: int,
    config: TrainConfig,
    log: list[dict],
    earlier_logs: list[list[dict]] = (),
    extra: dict[str, Any] | None = None,
) -> None:
    """Write everything needed to continue after ``epoch`` epochs, atomically (loadable with weights_only).
    ``earlier_logs``: the logs of the runs this one started from (``init``), oldest first (:func:`training_history`).
    ``extra``: more entries (strings and tensors), e.g. :func:`caret.branch_training.train_branches`' progress."""
    state = {
        "format": 1,
        "epoch": epoch,
        "config": json.dumps(config.to_json(), sort_keys=True),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "log": json.dumps(log),
        "earlier_logs": json.dumps(list(earlier_logs)),
        **(extra or {}),
    }
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_bytes(path, buffer.getvalue())


def export_weights(
    checkpoint: str | Path, out: str | Path, metadata: dict | None = None, config: TrainConfig | None = None
) -> Path:
    """A small file to ship from a training checkpoint: the weights in bfloat16 (half the bytes; the
    network trains under bf16 autocast anyway), the config, the log, the logs of the runs it started from
    (``earlier_logs``, :func:`training_history`; both lzma-packed, as each ``train`` run adds some 200 kB of canonical
    poses) and ``metadata`` (command, code version, evaluation), without the optimizer. :func:`load_checkpoint`
    reads it; ``--resume`` refuses it.
    ``config``: the config to store instead of the checkpoint's (one of :func:`inference_override`).

    Evaluate the exported file, not the checkpoint: its weights are rounded.
    """
    state = load_checkpoint(Path(checkpoint))
    if config is not None:
        state["config"] = json.dumps(config.to_json(), sort_keys=True)
    weights = {k: v.to(torch.bfloat16) for k, v in state["model"].items() if v.is_floating_point()}
    others = {k: v for k, v in state["model"].items() if not v.is_floating_point()}
    exported = {"format": 1, "kind": "weights", "epoch": state["epoch"], "config": state["config"], "model": others,
                "packed_weights": _pack_bf16(weights), "packed_logs": _pack_logs(state["log"], state.get("earlier_logs", "[]")),
                "metadata": json.dumps(metadata or {}, sort_keys=True)}  # fmt: skip
    buffer = io.BytesIO()
    torch.save(exported, buffer)
    return write_bytes(Path(out), buffer.getvalue())


_CODECS = {  # name -> (compress, decompress); files written before "codec" was stored are zlib's
    "zlib": (lambda data: zlib.compress(data, 9), zlib.decompress),
    "lzma": (lambda data: lzma.compress(data, preset=9 | lzma.PRESET_EXTREME), lzma.decompress),
}


def _pack_bf16(weights: dict[str, Tensor], codec: str = "lzma") -> dict[str, Any]:
    """bfloat16 tensors, losslessly smaller: their high bytes (sign, exponent) and low bytes (mantissa) apart,
    each compressed (the shipped model's 25.5 MB of bf16 weights pack to 17.6 MB with lzma, 18.1 with zlib; row F6b's
    33 MB, whose namer is a lightly trained copy of an encoder, to 21.2 and 23.6)."""
    compress = _CODECS[codec][0]
    flat = (
        torch.cat([v.detach().cpu().contiguous().view(torch.int16).flatten() for v in weights.values()])
        .numpy()
        .view(np.uint8)
    )
    planes = {
        name: torch.frombuffer(bytearray(compress(flat[i::2].tobytes())), dtype=torch.uint8)
        for i, name in enumerate(("low", "high"))
    }
    return {"names": list(weights), "shapes": [list(v.shape) for v in weights.values()], "codec": codec, **planes}


def _pack_logs(log: str, earlier_logs: str) -> Tensor:
    """A checkpoint's two log strings (JSON), lzma-compressed into one byte tensor (2.3 MB -> 0.12 MB for the
    shipped model's); :func:`_unpack_logs` reads them back."""
    return torch.frombuffer(bytearray(_CODECS["lzma"][0](json.dumps([log, earlier_logs]).encode())), dtype=torch.uint8)


def _unpack_logs(packed: Tensor) -> tuple[str, str]:
    """The inverse of :func:`_pack_logs`: ``(log, earlier_logs)``.

    Raises:
        ValueError: where the bytes do not hold two log strings.
    """
    logs = json.loads(_CODECS["lzma"][1](packed.numpy().tobytes()))
    if not (isinstance(logs, list) and len(logs) == 2 and all(isinstance(log, str) for log in logs)):
        raise ValueError("packed_logs does not hold two log strings")
    return logs[0], logs[1]


def _unpack_bf16(packed: dict[str, Any]) -> dict[str, Tensor]:
    """The inverse of :func:`_pack_bf16`."""
    decompress = _CODECS[packed.get("codec", "zlib")][1]
    low, high = (np.frombuffer(decompress(packed[name].numpy().tobytes()), np.uint8) for name in ("low", "high"))
    values = torch.from_numpy(np.stack((low, high), -1).reshape(-1).copy()).view(torch.int16).view(torch.bfloat16)
    sizes = [math.prod(shape) for shape in packed["shapes"]]
    return {name: v.reshape(shape) for name, v, shape in zip(packed["names"], values.split(sizes), packed["shapes"])}


def _normalised(record: dict) -> dict:
    """A stored config as this version writes it (fields added since then take their defaults); the record
    itself where it no longer reads (the mismatch is then reported key by key)."""
    try:
        return json.loads(json.dumps(TrainConfig.from_json(record).to_json()))
    except (TypeError, ValueError, KeyError):
        return record


_RESUMABLE_ACROSS = ("precision", *INFERENCE_FIELDS)
"""Config fields (dotted) a run may change when it resumes: how fast it computes or how its outputs are read,
not what it learns (a run of the ``bf16`` presets of before ``"auto"`` resumes under ``"auto"``; each log row's
``bf16`` says how its epoch ran). The inference fields only where training does not read them: none where it
trains on its own named objects (``crop_masks="predicted"``), and not ``model.foreground_opening`` where it cuts
crops at its own candidates at all (``"matched"`` crops, which ``crop.reject`` needs, or naming epochs)."""


def _resumable_across(config: TrainConfig) -> tuple[str, ...]:
    if config.crop_masks == "predicted":
        return tuple(k for k in _RESUMABLE_ACROSS if k not in INFERENCE_FIELDS)
    if config.crop_masks == "matched" or config.naming_epochs:  # the candidates depend on the opening
        return tuple(k for k in _RESUMABLE_ACROSS if k != "model.foreground_opening")
    return _RESUMABLE_ACROSS


def _dotted(record: dict, prefix: str = "") -> dict[str, Any]:
    """A nested config record as ``{"model.crop.bins": 512, ...}``."""
    flat = {}
    for key, value in record.items():
        flat.update(_dotted(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return flat


def run_logs(state: dict) -> list[list[dict]]:
    """Every run's log in a checkpoint, oldest first, its own last: the runs it started from (``train(init=...)``)
    and its own. ``state``: as :func:`load_checkpoint` reads it (files written before the earlier runs' logs were
    kept hold their own log only)."""
    return json.loads(state.get("earlier_logs", "[]")) + [json.loads(state["log"])]


def training_history(state: dict) -> list[dict]:
    """A checkpoint's whole training as one log: the logs of the runs it started from (``train(init=...)``),
    oldest first, then its own; each row with ``epoch`` counted on across the runs and ``run`` (0: the first).
    Steps outside ``train`` leave no rows (``docs/ladder/finetune_predicted_masks.py`` keeps the log it read).

    Args:
        state: a checkpoint as :func:`load_checkpoint` reads it (:func:`run_logs`).
    """
    rows, done = [], 0
    for run, log in enumerate(run_logs(state)):
        rows += [{**row, "epoch": done + row["epoch"], "run": run} for row in log]
        done += log[-1]["epoch"] if log else 0
    return rows


def load_checkpoint(path: Path, config: TrainConfig | None = None) -> dict:
    """Read a checkpoint (``weights_only=True``), checking it against ``config`` when given.

    Reads training checkpoints and the files of :func:`export_weights` (``state["kind"] == "weights"``,
    weights in bfloat16: ``load_state_dict`` converts them to the model's dtype).

    Raises:
        CheckpointError: for a missing, corrupt or mismatched checkpoint, with what to do.
    """
    if Path(path).is_dir():
        raise CheckpointError(
            f"{path} is a folder: give the checkpoint file in it (a run's is {Path(path) / 'last.pt'})"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(
            f"{path} does not exist: give a checkpoint file (a run's last.pt, or data/checkpoints/caret_cpu.pt), or train first"
        ) from None
    except Exception as err:  # torch raises several types for a damaged file
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({type(err).__name__}: {err}); delete it, or restore a copy"
        ) from None
    if not isinstance(state, dict) or state.get("format") != 1:
        raise CheckpointError(f"{path} is not a caret checkpoint of this version")
    if "packed_weights" in state:  # an exported file (export_weights)
        try:
            state["model"] = {**state["model"], **_unpack_bf16(state.pop("packed_weights"))}
            if "packed_logs" in state:  # files exported before d097254 hold the logs as plain strings
                state["log"], state["earlier_logs"] = _unpack_logs(state.pop("packed_logs"))
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError, zlib.error, lzma.LZMAError) as err:
            raise CheckpointError(
                f"{path}: its packed weights or logs do not read ({type(err).__name__}); export it again"
            ) from None
    if config is not None:
        found, asked = (
            _dotted(_normalised(json.loads(state["config"]))),
            _dotted(json.loads(json.dumps(config.to_json()))),
        )
        keys = sorted(
            k for k in set(found) | set(asked) if found.get(k) != asked.get(k) and k not in _resumable_across(config)
        )
        if keys:
            raise CheckpointError(
                f"{path} was written for another configuration (differs in {keys}): use the same settings to resume, or another --out"
            )
    return state


def train(
    data: str | Path,
    out: str | Path,
    config: TrainConfig,
    *,
    split: str = "train",
    resume: bool = False,
    device: torch.device | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    init: str | Path | None = None,
) -> list[dict]:
    """Train CaRET on a stored split; a checkpoint (``out/last.pt``) and a log line (``out/log.jsonl``) per epoch.

    Args:
        data: dataset folder (:func:`caret.dataset.generate`).
        out: run folder.
        config: the run's settings.
        split: split to train on.
        resume: continue from ``out/last.pt`` (refused if it was written with another configuration).
        device: default :func:`caret.runtime.device`.
        progress: show a progress bar.
        stop_after: stop once this many epochs are done (the schedule still spans ``config.epochs``), e.g.
            to split a run into sessions.
        init: a new run starts from this checkpoint's weights (a run's ``last.pt`` or an exported file) with a
            fresh optimizer and schedule, e.g. naming epochs on a trained model (``--set epochs=K --set
            naming_epochs=K --set model.crop.namer=true``). Its architecture must be the config's, except that
            a namer it lacks starts as the config says. Recorded in each log row's ``init``; the checkpoints
            keep its log and those it started from (:func:`training_history`).

    Returns:
        The log: one dict per epoch with every loss term, the learning rate, the throughput, ``crop_masks``,
        ``bf16`` (whether the epoch ran under bf16 autocast: ``precision="auto"`` decides per machine), and
        ``canonical_poses`` (:func:`canonical_poses` of the split's instances after the epoch).

    Under ``torchrun --nproc_per_node K`` (DistributedDataParallel) each process takes every K-th frame of an
    epoch, so the global batch is ``K * batch_size``; rank 0 writes the checkpoints and the log.
    """
    out = Path(out)
    rank, world = distributed_context()
    device = device or default_device()
    dataset = PoseDataset(data, split, sizes=None)  # targets are built in the step, for the predicted origin
    with seeded(config.seed):
        model = CaRET(config.model)
    model.to(device)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)  # wd 0: Adam
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=max(config.epochs - config.naming_epochs, 1)
    )
    log: list[dict] = []
    earlier_logs: list[list[dict]] = []  # of the runs this one started from (init), oldest first
    start_epoch = 0
    checkpoint = out / "last.pt"
    if init is not None and resume:
        raise CheckpointError(
            "init starts a new run from a model's weights and resume continues a run: give one of them"
        )
    if resume:
        if not checkpoint.exists():
            orphan = (
                " (move its log.jsonl away first: it holds an earlier run's log)"
                if (out / "log.jsonl").exists()
                else ""
            )
            raise CheckpointError(
                f"{checkpoint} does not exist, so there is nothing to resume: drop --resume to start the run{orphan}"
            )
        state = load_checkpoint(checkpoint, config)
        if "branch_training" in state:
            raise CheckpointError(
                f"{checkpoint} was written by train-branches: resume it with `python -m caret train-branches --resume`"
            )
        if state.get("kind") == "weights":
            raise CheckpointError(f"{checkpoint} holds exported weights without the optimizer: it cannot be resumed")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = state["epoch"]
        *earlier_logs, log = run_logs(state)
    elif checkpoint.exists():
        raise CheckpointError(f"{checkpoint} exists: pass --resume to continue it, or choose another --out")
    elif (out / "log.jsonl").exists():  # a run whose checkpoint was deleted (e.g. a damaged one): keep its log
        raise CheckpointError(f"{out / 'log.jsonl'} holds the log of an earlier run whose last.pt is gone: move the log away to "
                              "start again in this folder, or choose another --out")  # fmt: skip
    if init is not None:
        earlier_logs = _load_initial_weights(model, init)
    elif config.branch_epochs and not resume:
        raise TrainingError("branch epochs train the crop branches of a trained model, whose first stage and canonical frame stay "
                            "as they are: start from one with --init (or set branch_epochs=0)")  # fmt: skip
    elif config.naming_epochs == config.epochs and not resume:
        raise TrainingError("every epoch is a naming epoch, so the namer would name the candidates of an untrained model: "
                            "start from a trained one with --init, or set naming_epochs below epochs")  # fmt: skip
    known = _training_models(dataset)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_bytes(out / "config.json", (json.dumps(config.to_json(), indent=2, sort_keys=True) + "\n").encode())
    runner = model
    if world > 1:
        # find_unused_parameters: the first stage and a frozen canonical module leave parameters without gradients
        runner = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )
    for epoch in range(start_epoch, min(config.epochs, stop_after or config.epochs)):
        row = _train_epoch(
            runner, model, optimizer, dataset, config, epoch, device, progress and rank == 0, rank, world
        )
        row.setdefault("lr", optimizer.param_groups[0]["lr"])
        origin = str(init) if init is not None else log[0].get("init") if log else None
        if origin:
            row["init"] = origin
        row["bf16"] = uses_bf16(config.precision, device)  # what precision="auto" chose on this machine
        if not all(bool(torch.isfinite(v).all()) for v in model.state_dict().values() if v.is_floating_point()):
            raise TrainingError(
                f"the weights became non-finite in epoch {epoch + 1}; {checkpoint} is kept as it was: lower the learning rate"
            )
        row["canonical_poses"] = canonical_poses(model, known, config.num_points)
        scheduler.step()
        log.append(row)
        if rank == 0:
            save_checkpoint(checkpoint, model, optimizer, scheduler, epoch + 1, config, log, earlier_logs)
            write_bytes(out / "log.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in log).encode())
        if world > 1:
            dist.barrier()
    return log


def _load_initial_weights(model: CaRET, path: str | Path) -> list[list[dict]]:
    """``model`` takes the weights of the checkpoint at ``path``; only a namer (``model.crop.namer``; it starts as a
    copy in the naming epochs), a centre head (``model.centre_head``; it starts untrained) or a fine head (``model.fine_head``;
    it starts at zero) may be missing from it.
    Returns the logs of that checkpoint's training, oldest first (the earlier logs of a run started from it)."""
    state = load_checkpoint(Path(path))
    weights = state["model"]
    ours = model.state_dict()
    differ = [
        k for k in ours if k not in weights and not k.startswith(("crop_branch.namer", "centre_head.", "fine_head."))
    ]
    differ += [k for k, v in weights.items() if k not in ours or ours[k].shape != v.shape]
    if differ:
        names = ", ".join(differ[:4]) + (", ..." if len(differ) > 4 else "")
        raise CheckpointError(f"{path} holds another architecture than this run's config (weights {names} differ): start from "
                              "a checkpoint of the same preset and model settings")  # fmt: skip
    model.load_state_dict(weights, strict=False)
    return run_logs(state)


def _training_models(dataset: PoseDataset) -> dict[int, Tensor]:
    """The object models that appear in a split's frames (the known instances): ``{obj_id: (P, 3) points}``."""
    store = dataset.store
    seen = sorted({a.obj_id for i in range(len(store)) for a in store.annotations(i)})
    return {k: torch.from_numpy(store.models[k].points) for k in seen if store.models[k].class_id > 0}


@torch.no_grad()
def canonical_poses(model: CaRET, points: dict[int, Tensor], num_points: int) -> dict[str, list]:
    """``T_canon_obj`` that the canonical module gives each instance (its first ``num_points`` points, no
    noise), as nested lists keyed by ``obj_id`` (for the log: the learned canonical pose over epochs,
    thesis Fig. 5.5-5.7). Empty for the baseline."""
    if model.canonical is None or not points:
        return {}
    device = next(model.parameters()).device
    ids = list(points)
    cloud = torch.stack([points[k][:num_points] for k in ids]).to(device)  # (I, P, 3)
    with evaluating(model):
        T = model.canonical(model.pointnet(cloud)).cpu()
    return {str(k): [[round(float(x), 5) for x in row] for row in T[i]] for i, k in enumerate(ids)}


def _train_epoch(
    runner,
    model,
    optimizer,
    dataset,
    config: TrainConfig,
    epoch: int,
    device,
    progress: bool,
    rank: int = 0,
    world: int = 1,
) -> dict:
    """One epoch; ``runner`` is ``model`` or its DistributedDataParallel wrapper."""
    naming = epoch >= config.epochs - config.naming_epochs
    if naming:  # the namer alone; the rest as at test time
        if not bool(model.crop_branch.namer_ready):
            model.crop_branch.start_namer()
        model.eval().requires_grad_(False)
        model.crop_branch.namer.train().requires_grad_(True)
    elif epoch < config.branch_epochs:  # the crop branches alone; the rest as at test time
        model.eval().requires_grad_(False)
        for branch in (model.crop_branch, model.crop_translation):
            if branch is not None:
                branch.train().requires_grad_(True)
    else:
        model.train().requires_grad_(True)
        if model.canonical is not None:
            frozen = config.freeze_canonical_after is not None and epoch >= config.freeze_canonical_after
            model.canonical.requires_grad_(not frozen)
    first_stage_only = epoch < config.first_stage_epochs
    branches_only = not naming and epoch < config.branch_epochs
    crop_masks = "true" if epoch < config.true_crop_epochs else config.crop_masks
    subset = torch.utils.data.Subset(dataset, _epoch_indices(len(dataset), config, epoch)[rank::world])
    loader = torch.utils.data.DataLoader(
        subset, batch_size=config.batch_size, shuffle=False, num_workers=config.workers, drop_last=False
    )
    generator = epoch_generator(config.seed, epoch, 1 + 2 * rank)
    sums = {k: 0.0 for k in LOSS_TERMS}
    steps, frames, began = 0, 0, time.perf_counter()
    epoch_lr = [group["lr"] for group in optimizer.param_groups]  # the cosine's value, set by the scheduler
    for batch in tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False):
        batch = {k: v.to(device) for k, v in batch.items()}
        if naming:
            lr = _naming_lr(config, epoch, steps, len(loader))
            for group in optimizer.param_groups:
                group["lr"] = lr
        elif config.warmup_steps:
            warm = min(1.0, (epoch * len(loader) + steps + 1) / config.warmup_steps)
            for group, lr in zip(optimizer.param_groups, epoch_lr):
                group["lr"] = lr * warm
        result = (
            naming_step(runner, batch, config, generator)
            if naming
            else training_step(runner, batch, config, generator, first_stage_only, crop_masks, branches_only)
        )
        finite = math.isfinite(result.terms["total"])
        if world > 1:  # every process stops at the same step (alone, one would leave the others waiting)
            flag = torch.tensor([0.0 if finite else 1.0], device=device)
            dist.all_reduce(flag)
            if finite and float(flag) > 0:
                raise TrainingError(f"non-finite loss on another process in epoch {epoch + 1}, step {steps + 1}; the checkpoint "
                                    f"of epoch {epoch} is kept as it was (that process's error names the terms)")  # fmt: skip
        if not finite:
            bad = ", ".join(f"{k} {v}" for k, v in result.terms.items() if not math.isfinite(v))
            raise TrainingError(f"non-finite loss in epoch {epoch + 1}, step {steps + 1} ({bad}); the checkpoint of epoch {epoch} is "
                                "kept as it was. Check the data for NaN or inf values (python -m caret stats), or lower the learning rate")  # fmt: skip
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        if naming and world > 1:  # the namer runs outside the DistributedDataParallel wrapper: average by hand
            for p in model.crop_branch.namer.parameters():
                dist.all_reduce(p.grad)
                p.grad /= world
        optimizer.step()
        for k in LOSS_TERMS:
            sums[k] += result.terms[k]
        steps += 1
        frames += batch["image"].shape[0]
    for group, lr in zip(optimizer.param_groups, epoch_lr):
        group["lr"] = lr  # the scheduler's recursive cosine continues from its own value
    seconds = time.perf_counter() - began
    means = torch.tensor([sums[k] / max(steps, 1) for k in LOSS_TERMS] + [float(frames)], dtype=torch.float64)
    if world > 1:  # the log reports the mean over processes and the frames of all of them
        means_device = means.to(device)
        dist.all_reduce(means_device)
        means = means_device.cpu()
        means[:-1] /= world
    row = {
        "epoch": epoch + 1,
        "stage": "naming" if naming else "first" if first_stage_only else "branches" if branches_only else "full",
        "crop_masks": "matched" if naming else crop_masks,
        **{f"loss_{k}": float(v) for k, v in zip(LOSS_TERMS, means[:-1])},
        "frames_per_second": float(means[-1]) / seconds if seconds > 0 else math.nan,
        "seconds": seconds,
        "world_size": world,
    }
    if naming:
        row["lr"] = _naming_lr(
            config, epoch, 0, len(loader)
        )  # the epoch's first step's (the naming epochs set their own)
    return row
