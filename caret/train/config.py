"""The training run's settings: :class:`TrainConfig`, the presets, and ``--set`` overrides checked against the fields' types."""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

from caret.crop_rotation import CropRotationConfig
from caret.errors import CaretError
from caret.models import CaretConfig
from caret.runtime import check_precision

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
