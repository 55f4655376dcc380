"""The crop branches of a trained CaRET trained alone, on objects drawn from all training frames (rows B).

Inside :func:`caret.train.train` the crop branches learn in steps of whole frames (every object of 16 frames) and
each step also pays for the first stage. The rotation ladder's recipe teaches them more per second
(docs/training.md, rows B1-B11): batches of objects drawn from every training frame, the first stage, PointNet and
canonical module frozen (weights and BatchNorm statistics), so only the rotation, translation and category heads
learn. A share ``own_masks`` of the crops is cut where the model itself finds the object: the frozen first stage's
candidates in each un-augmented frame, computed once and matched one to one to the frame's annotated objects
(:func:`caret.instances.match_to_truth`), so the labels stay true; the rest at the true masks, jittered and rolled
as in training (:func:`caret.crop_rotation.make_crops`).

``python -m caret train-branches --init CHECKPOINT`` runs :func:`train_branches`. It writes a training checkpoint
(``out/last.pt``) that ``evaluate`` and ``export`` read and ``--resume`` continues; the model's config, epoch and
training logs stay those of the checkpoint it started from (with ``unmasked`` or ``mask_head``, only its crop config
changes: the crop encoders then read the image unmasked beside the mask, :func:`with_unmasked_crops`, or the crop
translation grows a mask head, :func:`with_mask_head`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from caret.crop_rotation import (
    CropRotationConfig,
    CropRotationNet,
    branch_loss,
    crop_mask_target,
    mask_loss,
    rotation_errors_deg,
    widen_stem,
)
from caret.crops import camera_to_crop, crop_to_camera, decode_translation, encode_translation, object_extent
from caret.dataset import resize_labels
from caret.decode import boxes_from_masks, scale_boxes
from caret.errors import CaretError
from caret.evaluate import load_model
from caret.geometry import apply_transform, invert_transform, make_transform, rotation_of, translation_of
from caret.instances import match_to_truth
from caret.io import atomic_path, write_json
from caret.ladder import ObjectSet, load_objects
from caret.models import CaRET
from caret.runtime import autocast, check_precision, evaluating
from caret.runtime import device as default_device
from caret.shapes import CATEGORIES
from caret.train import CheckpointError, TrainConfig, TrainingError, load_checkpoint, run_logs, save_checkpoint

PARTS = ("rotation", "translation")


@dataclass(frozen=True)
class BranchTrainingConfig:
    """One run of :func:`train_branches`: the budget, the batches and which crops they hold."""

    crops: int = 120_000  # the budget in crops seen (rows B4-B6: 115k-129k in 30 minutes on the 2-core AMD machine)
    seconds: float | None = (
        None  # a wall-clock budget instead (the probe of rows B4-B6); the schedule then follows the clock
    )
    batch_size: int = 64  # objects per step, each from any training frame
    lr: float = 3e-4  # AdamW, linear warm-up, then a cosine over the budget
    warmup_steps: int = 100
    own_masks: float = (
        0.75  # share of the objects that have a matched candidate of the model's own cut there (0: true masks only)
    )
    min_visib: float = 0.1  # objects less visible than this take no part (as the ladder's and evaluate's)
    eval_every: int = 0  # crops between measurements on the evaluation split (0: only after the last step)
    checkpoint_every: int = 200  # steps between checkpoints (--resume continues from the last)
    parts: tuple[str, ...] = PARTS  # which branches learn: "rotation" (with the category head), "translation"
    seed: int = 1  # of the batches, their jitter and rolls
    precision: str = "fp32"  # caret.runtime.PRECISIONS; rows B ran in fp32 (the 2-core AMD machine has no native bf16)
    unmasked: bool = False  # widen the crop encoders to read the crop's image unmasked beside the mask (CropRotationConfig.unmasked; row B10)
    mask_head: bool = (
        False  # give the crop translation a mask head, trained with it (CropRotationConfig.mask_head; row R10)
    )

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be positive, not {self.batch_size}")
        if self.crops < self.batch_size:
            raise ValueError(f"crops ({self.crops}) must be at least one batch (batch_size {self.batch_size})")
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"seconds must be positive or None, not {self.seconds}")
        if not 0 <= self.own_masks <= 1:
            raise ValueError(f"own_masks is a share of the crops, in [0, 1], not {self.own_masks}")
        if not self.parts or set(self.parts) - set(PARTS):
            raise ValueError(f"parts must be some of {PARTS}, not {self.parts}")
        if self.mask_head and "translation" not in self.parts:
            raise ValueError("mask_head trains the mask head with the crop translation: put 'translation' in parts")
        if self.warmup_steps < 1 or self.checkpoint_every < 1 or self.eval_every < 0:
            raise ValueError("warmup_steps and checkpoint_every must be positive, eval_every at least 0")
        check_precision(self.precision)

    @property
    def steps(self) -> int:
        """Steps in the crops budget (whole batches)."""
        return self.crops // self.batch_size


# ---------------------------------------------------------------------------------------------
# The objects, their crops and targets
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def own_candidates(model: CaRET, objects: ObjectSet, batch_size: int = 16) -> tuple[ObjectSet, Tensor]:
    """The objects at the candidates the model's first stage finds in their (un-augmented) frames.

    Each frame's candidates are matched one to one to all its annotated objects (:func:`caret.instances.match_to_truth`,
    also those that ``objects`` leaves out), so a candidate's label is the object it overlaps most.

    Args:
        model: a CaRET with ``segmentation == "foreground"``.
        objects: :func:`caret.ladder.load_objects`' set; its frames must be square.

    Returns:
        ``(own, matched)``: ``objects`` with ``owners`` (F, H, W) holding the annotation each candidate is matched
        to (-1 none) and ``boxes`` (O, 4) those candidates', and ``matched`` (O,) bool (False: the assignment left
        the object without a candidate; it owns no pixels in ``own``, so its crop is never cut there).
    """
    frames, H, W = objects.owners.shape
    if H != W:
        raise ValueError(
            f"frames of {H}x{W}: the masks are resized as squares (resize_labels), so own candidates need square frames"
        )
    device = next(model.parameters()).device
    owners = torch.full_like(objects.owners, -1)
    boxes, matched = [], []
    annotations = int(objects.owners.max()) + 1
    for start in range(0, frames, batch_size):
        f = torch.arange(start, min(start + batch_size, frames))
        images = (
            (objects.images[f].permute(0, 3, 1, 2).float() / 255)
            .to(device)
            .contiguous(memory_format=torch.channels_last)
        )
        with evaluating(model):
            candidates, _ = model.candidates(
                model.first_stage(images)[1], model.config.num_categories
            )  # (b, N + 2, H/2, W/2)
        w = candidates.shape[-1]
        truth = (
            resize_labels(objects.owners[f].long(), w)[:, None] == torch.arange(annotations)[None, :, None, None]
        )  # (b, A, w, w)
        masks, found, _ = match_to_truth(candidates.cpu(), truth)  # (b, A, w, w), (b, A)
        up = F.interpolate(masks.float(), size=(H, W), mode="nearest") > 0.5  # (b, A, H, W)
        for a in range(annotations):
            owners[f] = torch.where(up[:, a] & found[:, a, None, None], torch.tensor(a, dtype=owners.dtype), owners[f])
        boxes.append(scale_boxes(boxes_from_masks(masks)[0], W / w))
        matched.append(found)
    boxes, matched = torch.cat(boxes), torch.cat(matched)  # (F, A, 4), (F, A)
    own = dataclasses.replace(objects, owners=owners, boxes=boxes[objects.frame, objects.gt])
    return own, matched[objects.frame, objects.gt]


CANDIDATES = "candidates.pt"
"""A run folder's own candidates (:func:`own_candidates` of its training and held-out objects), written before the
first step, so that ``--resume`` reads them instead of running the first stage over every frame again (17 minutes
for 20 000 frames here); about ``frames x H x W`` bytes of both sets (1.3 GB for 20 000 frames of 256 x 256)."""


def _fingerprint(objects: ObjectSet) -> str:
    """sha1 of which annotations the set holds and where they are: another dataset under the same split name (its
    frames generated again) gives another one."""
    digest = hashlib.sha1()
    for t in (objects.frame, objects.gt, objects.t_cam_obj, torch.tensor(objects.owners.shape)):
        digest.update(t.contiguous().numpy().tobytes())
    return digest.hexdigest()


def _write_candidates(path: Path, found: dict[str, tuple[ObjectSet, Tensor]], sets: dict[str, ObjectSet]) -> None:
    """Keep :func:`own_candidates`' result per set (``owners`` (F, H, W) int8, ``boxes`` (O, 4), ``matched`` (O,) bool)
    with its set's :func:`_fingerprint`; a failed write (a full disk) is reported and the run goes on without it."""
    record = {name: {"owners": own.owners, "boxes": own.boxes, "matched": matched, "fingerprint": _fingerprint(sets[name])}
              for name, (own, matched) in found.items()}  # fmt: skip
    try:
        with atomic_path(path) as tmp:
            torch.save(record, tmp)
    except OSError as err:
        print(
            f"train-branches: could not keep the candidates in {path} ({err}); a --resume will find them again",
            flush=True,
        )


def _read_candidates(path: Path, sets: dict[str, ObjectSet]) -> dict[str, tuple[ObjectSet, Tensor]] | None:
    """The candidates :func:`_write_candidates` kept for these object sets, as :func:`own_candidates` returns them;
    None if the file is missing, unreadable or written for other objects (they are then found again)."""
    try:
        saved = torch.load(path, weights_only=True)
    except FileNotFoundError:
        return None
    except (RuntimeError, EOFError, pickle.UnpicklingError) as err:  # truncated or not a torch file
        print(f"train-branches: {path} is unreadable ({type(err).__name__}); finding the candidates again", flush=True)
        return None
    if not isinstance(saved, dict) or set(saved) != set(sets):
        return None
    found = {}
    for name, objects in sets.items():
        entry = saved[name]
        owners, boxes, matched = entry["owners"], entry["boxes"], entry["matched"]
        if (
            entry["fingerprint"] != _fingerprint(objects)
            or owners.dtype != objects.owners.dtype
            or matched.dtype != torch.bool
        ):
            print(f"train-branches: {path} was written for other objects; finding the candidates again", flush=True)
            return None
        found[name] = dataclasses.replace(objects, owners=owners, boxes=boxes), matched
    return found


def batch_crops(objects: ObjectSet, own: ObjectSet | None, matched: Tensor | None, index: Tensor, own_masks: float,
                crop: CropRotationConfig, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """The training crops of objects ``index`` (B,): each one that has a matched candidate cut there with
    probability ``own_masks``, the others at their true masks, all jittered and rolled.

    Args:
        objects: the objects at their true masks; ``own`` and ``matched`` (O,) bool: :func:`own_candidates` (None
            with ``own_masks = 0``).
        index: (B,) objects of the batch.
        crop: the crop branch's config (size, jitter, roll).
        generator: draws which objects go to their own candidates, then the crops' jitter and rolls.

    Returns:
        ``(index, crops, R_crop_cam, K_crop)``: ``index`` reordered (the true masks' objects first) to match
        ``crops`` (B, 4, S, S), ``R_crop_cam`` (B, 3, 3) and ``K_crop`` (B, 3, 3).
    """
    if own is None or not own_masks:
        return (index, *objects.crops(index, crop, generator))
    at_own = matched[index] & (torch.rand(len(index), generator=generator) < own_masks)
    true_part, own_part = index[~at_own], index[at_own]
    parts = [s.crops(i, crop, generator) for s, i in ((objects, true_part), (own, own_part)) if len(i)]
    crops, R_crop_cam, K_crop = (torch.cat(x) for x in zip(*parts))
    return torch.cat((true_part, own_part)), crops, R_crop_cam, K_crop


@torch.no_grad()
def branch_targets(
    model: CaRET, objects: ObjectSet, index: Tensor, R_crop_cam: Tensor, K_crop: Tensor
) -> dict[str, Tensor]:
    """What the crop branches of objects ``index`` (B,) should output, in the frozen canonical frame.

    Args:
        model: the CaRET whose PointNet and canonical module define the canonical frame.
        objects: the objects (on the CPU); ``index`` (B,) those of the batch.
        R_crop_cam: (B, 3, 3) each crop's virtual camera rotation and ``K_crop`` (B, 3, 3) its intrinsics, on the
            model's device (:func:`caret.crop_rotation.make_crops`).

    Returns:
        ``signature`` (B, F) and ``T_canon_obj`` (B, 4, 4) of the frozen PointNet and canonical module (the
        identity for the baseline); ``R_crop_canon`` (B, 3, 3) the canonical frame's rotation in the crop's camera;
        ``canon_points`` (B, P, 3) the object's points in the canonical frame; ``axis`` (B, 3) its symmetry axis
        there; ``extent`` (B,); ``code`` (B, 3) the crop translation's target (:func:`caret.crops.encode_translation`).
    """
    device = R_crop_cam.device
    points = objects.points[index].to(device)
    signature = model.pointnet(points[:, None])[:, 0]
    if model.canonical is not None:
        T_canon_obj = model.canonical(signature[:, None])[:, 0]
    else:
        T_canon_obj = torch.eye(4, device=device).expand(len(index), 4, 4)
    T_cam_obj = make_transform(objects.R_cam_obj[index].to(device), objects.t_cam_obj[index].to(device))
    T_cam_canon = T_cam_obj @ invert_transform(T_canon_obj)
    extent = object_extent(points)
    return {
        "signature": signature,
        "T_canon_obj": T_canon_obj,
        "R_crop_canon": camera_to_crop(rotation_of(T_cam_canon), R_crop_cam),
        "canon_points": apply_transform(T_canon_obj, points),
        "axis": (rotation_of(T_canon_obj) @ objects.axis[index].to(device)[..., None])[..., 0],
        "extent": extent,
        "code": encode_translation(
            translation_of(T_cam_canon), R_crop_cam, K_crop, extent, model.config.crop.crop_size
        ),
    }


def branch_terms(model: CaRET, objects: ObjectSet, index: Tensor, crops: Tensor, R_crop_cam: Tensor, K_crop: Tensor,
                 parts: tuple[str, ...], precision: str = "fp32") -> dict[str, Tensor]:  # fmt: skip
    """The loss terms of one batch of crops.

    Args:
        model, objects, index, R_crop_cam, K_crop: as :func:`branch_targets`; ``crops`` (B, 4, S, S) on the model's
            device (:func:`batch_crops`).
        parts: the branches that learn (:data:`PARTS`).
        precision: the forward passes' autocast (:func:`caret.runtime.autocast`).

    Returns:
        Scalars: ``rotation`` (the branch's own loss, :func:`branch_loss`) and ``category`` (cross entropy) where
        ``"rotation"`` is in ``parts``; ``translation`` (L1 of the crop translation's code, over the objects whose
        origin lies in their crop) where ``"translation"`` is, and with a mask head ``mask`` (:func:`mask_loss` against
        the object's true visible mask in the crop, :func:`caret.crop_rotation.crop_mask_target`).
    """
    device = crops.device
    g = branch_targets(model, objects, index, R_crop_cam, K_crop)
    category = objects.category[index].to(device)
    terms = {}
    if "rotation" in parts:
        with autocast(device, precision):
            out = model.crop_branch(crops, category, g["signature"])
        terms["rotation"] = branch_loss(model.crop_branch, out, g["R_crop_canon"], g["canon_points"], objects.diameter[index].to(device),
                                        objects.symmetric[index].to(device), g["axis"])  # fmt: skip
        terms["category"] = F.cross_entropy(out["category_logits"].float(), category)
    if "translation" in parts:
        with autocast(device, precision):
            code, mask_logits = _code_and_mask(model, crops, category, g["signature"])
        if mask_logits is not None:
            target = _mask_target(model, objects.owners, objects, index, R_crop_cam, K_crop)
            terms["mask"] = mask_loss(mask_logits, target.to(device))
        usable = torch.isfinite(g["code"]).all(-1) & (g["code"][..., :2].abs() <= 1).all(-1)
        terms["translation"] = (
            (code[usable] - g["code"][usable]).abs().sum(-1).mean() if bool(usable.any()) else code.sum() * 0
        )
    return terms


@torch.no_grad()
def measure_branches(model: CaRET, objects: ObjectSet, subset: Tensor | None = None, batch_size: int = 256, precision: str = "fp32",
                     true_owners: Tensor | None = None) -> dict[str, dict[str, float]]:  # fmt: skip
    """The crop branches on un-augmented crops of ``objects`` (``subset`` (K,) of them; default all), in eval mode.

    ``true_owners`` (F, H, W): the frames' true annotation masks where ``objects.owners`` are not (the model's own
    candidates, :func:`own_candidates`); by default ``objects.owners``.

    Returns:
        Empty for an empty subset; else per category: ``rotation`` the median rotation error (degrees; bottle: its symmetry axis),
        ``translation_cm`` the median error of the object's origin, ``named`` the % of crops the category head
        names right; with a mask head ``mask_iou``, the median IoU of its mask (probability > 0.5) with the true one
        in the crop (cells more than half covered), and ``cut_mask_iou`` the same of the mask the crop was cut at
        (its mask channel): what the head has to beat.
    """
    device = next(model.parameters()).device
    every = torch.arange(len(objects)) if subset is None else subset
    if not len(every):
        return {}
    R_err, t_err, right, iou, cut_iou = [], [], [], [], []
    true_owners = objects.owners if true_owners is None else true_owners
    for start in range(0, len(every), batch_size):
        index = every[start : start + batch_size]
        crops, R_crop_cam, K_crop = (x.to(device) for x in objects.crops(index, model.config.crop))
        crops = crops.contiguous(memory_format=torch.channels_last)
        g = branch_targets(model, objects, index, R_crop_cam, K_crop)
        category = objects.category[index].to(device)
        with evaluating(model.crop_branch), evaluating(model.crop_translation), autocast(device, precision):
            out = model.crop_branch(crops, category, g["signature"])
            code, mask_logits = _code_and_mask(model, crops, category, g["signature"])
        if mask_logits is not None:  # the target outside autocast: its pixel coordinates in float32
            truth = _mask_target(model, true_owners, objects, index, R_crop_cam, K_crop) > 0.5
            iou.append(_iou(mask_logits.cpu() > 0, truth))
            if model.config.crop.masked:
                cut = F.avg_pool2d(crops[:, 3:4].float(), 4)[:, 0].cpu() > 0.5  # the mask channel, at the head's cells
                cut_iou.append(_iou(cut, truth))
        R_cam_canon = crop_to_camera(CropRotationNet.best(out).float(), R_crop_cam)
        t_cam_canon = decode_translation(code, R_crop_cam, K_crop, g["extent"], model.config.crop.crop_size)
        T_cam_obj = make_transform(R_cam_canon, t_cam_canon) @ g["T_canon_obj"]
        R_err.append(
            rotation_errors_deg(
                rotation_of(T_cam_obj).cpu(), objects.R_cam_obj[index], objects.symmetric[index], objects.axis[index]
            )
        )
        t_err.append((translation_of(T_cam_obj).cpu() - objects.t_cam_obj[index]).norm(dim=-1) * 100)
        right.append(out["category_logits"].argmax(-1).cpu() == objects.category[index])
    R_err, t_err, right = torch.cat(R_err), torch.cat(t_err), torch.cat(right)
    row = {}
    for c, name in enumerate(CATEGORIES):
        sel = objects.category[every] == c
        if bool(sel.any()):
            row[name] = {"rotation": round(float(R_err[sel].median()), 1), "translation_cm": round(float(t_err[sel].median()), 2),
                         "named": round(float(right[sel].double().mean()) * 100, 1)}  # fmt: skip
            if iou:
                row[name]["mask_iou"] = round(float(torch.cat(iou)[sel].median()), 3)
            if cut_iou:
                row[name]["cut_mask_iou"] = round(float(torch.cat(cut_iou)[sel].median()), 3)
    return row


def _code_and_mask(model: CaRET, crops: Tensor, category: Tensor, signature: Tensor) -> tuple[Tensor, Tensor | None]:
    """The crop translation's ``code`` (B, 3) float32, and its mask head's logits (B, S/4, S/4) where it has one."""
    if model.crop_translation.mask_head is None:
        return model.crop_translation(crops, category, signature).float(), None
    code, mask_logits = model.crop_translation.code_and_mask(crops, category, signature)
    return code.float(), mask_logits


def _mask_target(
    model: CaRET, owners: Tensor, objects: ObjectSet, index: Tensor, R_crop_cam: Tensor, K_crop: Tensor
) -> Tensor:
    """:func:`caret.crop_rotation.crop_mask_target` of the crops of objects ``index`` (on the CPU, where ``owners`` are)."""
    return crop_mask_target(
        owners,
        objects.frame[index],
        objects.gt[index],
        R_crop_cam.cpu(),
        K_crop.cpu(),
        objects.K[index],
        model.config.crop.crop_size,
    )


def _iou(a: Tensor, b: Tensor) -> Tensor:
    """``(B,)`` IoU of two ``(B, h, w)`` bool masks (0 where both are empty)."""
    return (a & b).sum((1, 2)) / (a | b).sum((1, 2)).clamp_min(1)


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------


def _lr(config: BranchTrainingConfig, step: int, elapsed: float) -> float:
    """Linear warm-up over ``warmup_steps``, then a cosine over the budget (crops, or seconds)."""
    fraction = min(elapsed / config.seconds, 1.0) if config.seconds is not None else min(step / config.steps, 1.0)
    return config.lr * min(1.0, (step + 1) / config.warmup_steps) * 0.5 * (1 + math.cos(math.pi * fraction))


def _freeze_all_but(model: CaRET, parts: tuple[str, ...]) -> list[torch.nn.Parameter]:
    """Eval mode and no gradients for all but the learning branches (train mode); returns their parameters."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    learning = [
        m for part, m in (("rotation", model.crop_branch), ("translation", model.crop_translation)) if part in parts
    ]
    params = [p for m in learning for p in m.parameters()]
    for m in learning:
        m.train()
    for p in params:
        p.requires_grad_(True)
    return params


def with_unmasked_crops(model: CaRET, train_config: TrainConfig) -> tuple[CaRET, TrainConfig]:
    """The same model with crop encoders that also read the crop's image unmasked (``CropRotationConfig.unmasked``).

    The stems' new input channels start at zero, so the wider model computes exactly what ``model`` did until it
    learns; every other weight and buffer is ``model``'s. Returns the model (on ``model``'s device, in eval mode)
    and ``train_config`` with the changed model config, which the run's checkpoint then holds.
    """
    model_config = dataclasses.replace(model.config, crop=dataclasses.replace(model.config.crop, unmasked=True))
    wide = CaRET(model_config)
    target, state = wide.state_dict(), model.state_dict()
    for key, weight in state.items():
        if key.endswith("stem.0.weight") and target[key].shape[1] != weight.shape[1]:
            state[key] = widen_stem(weight, target[key].shape[1])
    wide.load_state_dict(state)
    device = next(model.parameters()).device
    return wide.to(device).eval(), dataclasses.replace(train_config, model=model_config)


def with_mask_head(model: CaRET, train_config: TrainConfig) -> tuple[CaRET, TrainConfig]:
    """The same model with a mask head on the crop translation's encoder (``CropRotationConfig.mask_head``), freshly
    initialised; every other weight and buffer is ``model``'s, so it reads poses exactly as ``model`` did. Returns the
    model (on ``model``'s device, in eval mode) and ``train_config`` with the changed model config."""
    model_config = dataclasses.replace(model.config, crop=dataclasses.replace(model.config.crop, mask_head=True))
    grown = CaRET(model_config)
    missing, unexpected = grown.load_state_dict(model.state_dict(), strict=False)
    if unexpected or not all(".mask_head." in key for key in missing):
        raise CaretError(
            f"could not add a mask head: the model's weights do not fit (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    device = next(model.parameters()).device
    return grown.to(device).eval(), dataclasses.replace(train_config, model=model_config)


def _check_model(model: CaRET, config: BranchTrainingConfig, init: str | Path) -> None:
    """Refuse a model that :func:`train_branches` cannot train as ``config`` asks, saying what to do."""
    if model.crop_branch is None or model.crop_translation is None:
        raise CaretError(f"{init} has no crop branches (rotation_input='crop', translation_input='crop'): train-branches trains those; "
                         "train other models with `python -m caret train`")  # fmt: skip
    if config.own_masks and model.config.segmentation != "foreground":
        raise CaretError(
            f"{init} segments by category, so it has no candidates of its own to cut crops at: set own_masks=0"
        )


def train_branches(
    init: str | Path,
    data: str | Path,
    out: str | Path,
    config: BranchTrainingConfig = BranchTrainingConfig(),
    *,
    split: str = "train",
    eval_split: str | None = "val_known",
    resume: bool = False,
    device: torch.device | None = None,
    progress: bool = True,
    stop_after: int | None = None,
) -> list[dict[str, Any]]:
    """Train the crop branches of the model in ``init`` alone; a checkpoint ``out/last.pt`` and ``out/log.json``.

    Args:
        init: a trained CaRET with crop branches (a run's ``last.pt`` or an exported file).
        data: dataset folder.
        out: run folder.
        config: the budget and batches.
        split: the objects of this split with ``visib_fract >= config.min_visib`` are trained on.
        eval_split: measured every ``config.eval_every`` crops and at the end (:func:`measure_branches`, at the true
            masks and at the objects' own candidates); None: never.
        resume: continue the run in ``out`` from its last checkpoint (every ``config.checkpoint_every`` steps),
            refused if it was written with another config, ``init`` or splits. With a crops budget the resumed run
            ends bit for bit as an uninterrupted one on the same machine; with a wall-clock budget it goes on from
            the clock time saved in the checkpoint. The first stage's candidates are read from ``out/candidates.pt``
            (:data:`CANDIDATES`) instead of found again.
        device: default :func:`caret.runtime.device`.
        progress: print the measurements as they come.
        stop_after: stop once this many steps are done in all (the schedule still spans the budget), e.g. to split
            a run into sessions.

    Returns:
        The log: per measurement the crops and steps so far, the seconds, the mean loss terms since the last row,
        ``eval`` and ``eval_own`` (:func:`measure_branches` at the true masks and at the own candidates).

    Raises:
        caret.train.CheckpointError: a missing, foreign or mismatched checkpoint, or a run in ``out`` without ``resume``.
        caret.train.TrainingError: the loss became non-finite (the last checkpoint is kept).
    """
    out = Path(out)
    checkpoint = out / "last.pt"
    device = device or default_device()
    record = {"config": dataclasses.asdict(config), "init": str(init), "split": split, "eval_split": eval_split}
    comparable = lambda r: {**r, "config": {k: v for k, v in r["config"].items() if k != "checkpoint_every"}}  # noqa: E731  (changes no result)
    if resume:
        if not checkpoint.exists():
            raise CheckpointError(
                f"{checkpoint} does not exist, so there is nothing to resume: drop --resume to start the run"
            )
        state = load_checkpoint(checkpoint)
        if "branch_training" not in state:
            raise CheckpointError(
                f"{checkpoint} was not written by train-branches: resume it with the command that wrote it"
            )
        run = json.loads(state["branch_training"])
        run["config"] = {
            **dataclasses.asdict(BranchTrainingConfig()),
            **run["config"],
        }  # a run of before a field has its default
        if comparable({k: run[k] for k in record}) != comparable(json.loads(json.dumps(record))):
            raise CheckpointError(f"{checkpoint} was written for another run (config, init or splits differ): use the same settings "
                                  "to resume, or another --out")  # fmt: skip
        if run["finished"]:
            if progress:
                print(
                    f"train-branches: {checkpoint} holds a finished run ({run['crops_seen']} crops); nothing to do",
                    flush=True,
                )
            return run["log"]
        model, train_config, _ = load_model(checkpoint, device)
    elif checkpoint.exists():
        raise CheckpointError(f"{checkpoint} exists: pass --resume to continue it, or choose another --out")
    else:
        model, train_config, state = load_model(init, device)
        _check_model(model, config, init)  # before the model grows inputs or a head it could not use
        if config.unmasked and not model.config.crop.unmasked:
            model, train_config = with_unmasked_crops(model, train_config)
        if config.mask_head and not model.config.crop.mask_head:
            model, train_config = with_mask_head(model, train_config)
        run = {
            **record,
            "step": 0,
            "crops_seen": 0,
            "seconds": 0.0,
            "finished": False,
            "sums": {},
            "steps_summed": 0,
            "log": [],
        }
    _check_model(model, config, init)
    out.mkdir(parents=True, exist_ok=True)  # before the minutes of reading and candidates, so a bad --out shows at once
    model.to(memory_format=torch.channels_last)  # about 1.25x on the 2-core CPUs here (fp32)
    *earlier_logs, own_log = run_logs(state)  # the model's own training logs, kept as they are

    started = time.perf_counter()
    objects = load_objects(data, split, 10**9, config.min_visib)
    held_out = load_objects(data, eval_split, 10**9, config.min_visib) if eval_split else None
    own = matched = own_eval = matched_eval = None
    if config.own_masks:
        sets = {"train": objects, **({"eval": held_out} if held_out is not None else {})}
        found = _read_candidates(out / CANDIDATES, sets) if resume else None
        if found is None:
            found = {name: own_candidates(model, s) for name, s in sets.items()}
            _write_candidates(out / CANDIDATES, found, sets)
        own, matched = found["train"]
        own_eval, matched_eval = found.get("eval", (None, None))
        # a resumed run keeps the first run's figures
        run.setdefault("own_candidates", {"train_matched": round(float(matched.double().mean()), 4), "seconds": round(time.perf_counter() - started, 1),
                                          **({"eval_matched": round(float(matched_eval.double().mean()), 4)} if held_out is not None else {})})  # fmt: skip
    if progress:
        share = (
            f"; {run['own_candidates']['train_matched'] * 100:.1f}% have a matched candidate of their own"
            if config.own_masks
            else ""
        )
        print(
            f"train-branches: {len(objects)} training objects{share} ({time.perf_counter() - started:.0f} s)",
            flush=True,
        )

    params = _freeze_all_but(model, config.parts)
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=train_config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda _: 1.0
    )  # the lr is set per step (_lr); kept for the checkpoint's format
    generator = torch.Generator().manual_seed(config.seed)
    if resume:
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["branch_generator"])
    step, seen, log, sums, summed = run["step"], run["crops_seen"], run["log"], run["sums"], run["steps_summed"]

    def measure_row(elapsed: float) -> dict[str, Any]:
        row = {
            "crops": seen,
            "steps": step,
            "seconds": round(elapsed, 1),
            **{k: round(v / max(summed, 1), 4) for k, v in sums.items()},
        }
        row["eval"] = measure_branches(model, held_out, precision=config.precision)
        if own_eval is not None:
            row["eval_own"] = measure_branches(
                model, own_eval, matched_eval.nonzero()[:, 0], precision=config.precision, true_owners=held_out.owners
            )
        if progress:
            print(json.dumps(row), flush=True)
        return row

    def save(elapsed: float, finished: bool = False) -> None:
        run.update(
            step=step,
            crops_seen=seen,
            seconds=round(elapsed, 1),
            finished=finished,
            sums=sums,
            steps_summed=summed,
            log=log,
        )
        save_checkpoint(checkpoint, model, optimizer, scheduler, state["epoch"], train_config, own_log, earlier_logs,
                        extra={"branch_training": json.dumps(run), "branch_generator": generator.get_state()})  # fmt: skip
        write_json(out / "log.json", run)

    started, before = time.perf_counter(), run["seconds"]
    clock = lambda: before + time.perf_counter() - started  # noqa: E731  (the run's seconds, across resumes)
    if step == 0 and config.eval_every and held_out is not None:
        log.append(measure_row(0.0))
    while True:
        done = clock() >= config.seconds if config.seconds is not None else step >= config.steps
        if done or (stop_after is not None and step >= stop_after):
            break
        lr = _lr(config, step, clock())
        for group in optimizer.param_groups:
            group["lr"] = lr
        index = torch.randint(len(objects), (config.batch_size,), generator=generator)
        index, crops, R_crop_cam, K_crop = batch_crops(
            objects, own, matched, index, config.own_masks, model.config.crop, generator
        )
        crops = crops.to(device).contiguous(memory_format=torch.channels_last)
        terms = branch_terms(
            model, objects, index, crops, R_crop_cam.to(device), K_crop.to(device), config.parts, config.precision
        )
        loss = sum(terms.values())
        if not bool(torch.isfinite(loss)):
            raise TrainingError(
                f"the loss became non-finite at step {step + 1}; {checkpoint} is kept as it was: lower the learning rate"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        summed, step, seen = summed + 1, step + 1, seen + config.batch_size
        if (
            config.eval_every
            and held_out is not None
            and seen // config.eval_every > (seen - config.batch_size) // config.eval_every
        ):
            log.append(measure_row(clock()))
            sums, summed = {}, 0
        if step % config.checkpoint_every == 0:
            save(clock())
    if done and held_out is not None and (not log or log[-1]["steps"] != step):
        log.append(measure_row(clock()))
    save(clock(), finished=done)
    if progress:
        print(f"train-branches: {seen} crops, {step} steps in {clock():.0f} s; checkpoint {checkpoint}", flush=True)
    return log
