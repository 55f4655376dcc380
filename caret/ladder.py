"""The rotation ladder (docs/training.md): the crop rotation branch trained alone on stored frames.

:func:`run_ladder` trains one rung for a wall-clock budget and logs the median rotation error per category
(bottle: its symmetry axis) on a fixed set of training objects (does it fit?) and on a test split (does it
generalise?), with the fractions under 30 degrees and over 150 degrees (flips). ``python -m caret
rotation-ladder`` calls it. Frames are held in memory as uint8 and crops read only the pixels they need.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from caret.crop_rotation import CropRotationConfig, CropRotationNet, branch_loss, make_crops, rotation_errors_deg
from caret.crops import camera_to_crop, crop_to_camera
from caret.dataset import FrameStore
from caret.io import read_json, write_json
from caret.runtime import autocast, check_precision
from caret.shapes import CATEGORIES


@dataclass
class ObjectSet:
    """The visible objects of the first frames of a split, with their frames' images in memory."""

    images: Tensor  # (F, H, W, 3) uint8
    owners: Tensor  # (F, H, W) int8 index of the annotation visible per pixel (-1 none)
    frame: Tensor  # (O,) index into images
    gt: Tensor  # (O,) annotation index in its frame
    category: Tensor  # (O,) 0..N-1
    boxes: Tensor  # (O, 4) inclusive xyxy
    K: Tensor  # (O, 3, 3)
    R_cam_obj: Tensor  # (O, 3, 3)
    t_cam_obj: Tensor  # (O, 3) metres
    diameter: Tensor  # (O,)
    symmetric: Tensor  # (O,) bool
    axis: Tensor  # (O, 3)
    points: Tensor  # (O, P, 3)

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, index: Tensor) -> ObjectSet:
        return dataclasses.replace(
            self,
            **{
                f.name: getattr(self, f.name)[index]
                for f in dataclasses.fields(self)
                if f.name not in ("images", "owners")
            },
        )

    def crops(
        self, index: Tensor, config: CropRotationConfig, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:func:`make_crops` for objects ``index``."""
        return make_crops(
            self.images,
            self.owners,
            self.frame[index],
            self.gt[index],
            self.boxes[index],
            self.K[index],
            config,
            generator,
        )


def load_objects(
    root: str | Path, split: str, max_frames: int, min_visib: float = 0.3, num_points: int = 256
) -> ObjectSet:
    """Every annotated object with ``visib_fract >= min_visib`` in the first ``max_frames`` frames of a split."""
    store = FrameStore(root, split)
    n = min(max_frames, len(store))
    info = read_json(Path(root) / "models" / "models_info.json")
    images, owners, rows = [], [], []
    for i in range(n):
        images.append(torch.from_numpy(store.rgb(i)))
        owners.append(torch.from_numpy(store.instance_mask(i).astype(np.int8)))
        for gt, a in enumerate(store.annotations(i)):
            model = store.models[a.obj_id]
            if a.visib_fract < min_visib:
                continue
            x, y, w, h = a.bbox_visib
            sym = info[str(a.obj_id)].get("symmetries_continuous") or [{"axis": [0.0, 0.0, 1.0]}]
            rows.append((i, gt, model.class_id - 1, [x, y, x + w, y + h], store.K(i), a.T_cam_obj[:3, :3], a.T_cam_obj[:3, 3],
                         model.diameter, model.symmetric, sym[0]["axis"], model.points[:num_points]))  # fmt: skip
    columns = list(zip(*rows))
    f32 = torch.float32
    return ObjectSet(
        images=torch.stack(images), owners=torch.stack(owners),
        frame=torch.tensor(columns[0]), gt=torch.tensor(columns[1]), category=torch.tensor(columns[2]),
        boxes=torch.tensor(columns[3], dtype=f32), K=torch.tensor(np.stack(columns[4]), dtype=f32),
        R_cam_obj=torch.tensor(np.stack(columns[5]), dtype=f32), t_cam_obj=torch.tensor(np.stack(columns[6]), dtype=f32),
        diameter=torch.tensor(columns[7], dtype=f32), symmetric=torch.tensor(columns[8]), axis=torch.tensor(columns[9], dtype=f32),
        points=torch.tensor(np.stack(columns[10])),
    )  # fmt: skip


@torch.no_grad()
def predict_rotations(
    model: CropRotationNet, objects: ObjectSet, batch_size: int = 256, precision: str = "auto"
) -> Tensor:
    """``R_cam_obj`` (O, 3, 3) predicted from un-augmented crops at the objects' boxes."""
    was_training = model.training
    model.eval()
    out = []
    for start in range(0, len(objects), batch_size):
        index = torch.arange(start, min(start + batch_size, len(objects)))
        crops, R_crop_cam, _ = objects.crops(index, model.config)
        with autocast("cpu", precision):
            R_crop_obj = CropRotationNet.best(
                model(crops.contiguous(memory_format=torch.channels_last), objects.category[index])
            )
        out.append(crop_to_camera(R_crop_obj, R_crop_cam))
    model.train(was_training)
    return torch.cat(out)


def error_summary(model: CropRotationNet, objects: ObjectSet, precision: str = "auto") -> dict[str, dict[str, float]]:
    """Per category: median error (deg; bottle: axis), % under 30 deg, % over 150 deg (flips), n."""
    errors = rotation_errors_deg(
        predict_rotations(model, objects, precision=precision), objects.R_cam_obj, objects.symmetric, objects.axis
    )
    summary = {}
    for c, name in enumerate(CATEGORIES):
        e = errors[objects.category == c]
        if len(e):
            summary[name] = {"median": round(float(e.median()), 1), "under30": round(float((e < 30).double().mean()) * 100, 1),
                             "over150": round(float((e > 150).double().mean()) * 100, 1), "n": len(e)}  # fmt: skip
    return summary


@dataclass(frozen=True)
class LadderConfig:
    """One rung: the branch, the data and the budget."""

    branch: CropRotationConfig = CropRotationConfig()
    seconds: float = 300.0
    batch_size: int = 64
    lr: float = 1e-3
    warmup_steps: int = 200
    weight_decay: float = 1e-4
    train_frames: int = 2000
    eval_every_s: float = 60.0
    fit_objects: int = 400
    seed: int = 0
    max_steps: int | None = None  # stop after this many steps even within the budget (tests)
    precision: str = "auto"  # caret.runtime.PRECISIONS; the ladder's rows ran in bf16 on a CPU with AMX

    def __post_init__(self):
        check_precision(self.precision)


def run_ladder(root: str | Path, config: LadderConfig, train_split: str = "train", test_split: str = "test_known",
               out: str | Path | None = None, progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Train a crop rotation branch for ``config.seconds`` of wall time and log errors as it goes.

    AdamW, linear warm-up then a cosine over the wall-clock budget, channels-last, autocast as ``config.precision``
    says (``"auto"``: bf16 where the CPU has it natively). Returns (and writes to ``out`` as JSON)
    ``{"config", "log"}``; each log row has the elapsed seconds, the samples seen and :func:`error_summary` on the
    fixed training objects and on the test split.
    """
    torch.manual_seed(config.seed)
    train = load_objects(root, train_split, config.train_frames)
    test = load_objects(root, test_split, 10**9)
    fit = train.subset(torch.randperm(len(train), generator=torch.Generator().manual_seed(7))[: config.fit_objects])
    model = CropRotationNet(config.branch).to(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(config.seed)
    log, seen, step, last_eval = [], 0, 0, -math.inf
    if progress:
        print(
            f"rotation-ladder: {len(train)} training objects ({config.train_frames} frames), {len(test)} test objects",
            flush=True,
        )
    start = time.perf_counter()
    while True:
        elapsed = time.perf_counter() - start
        done = elapsed >= config.seconds or (config.max_steps is not None and step >= config.max_steps)
        if elapsed - last_eval >= config.eval_every_s or done:
            last_eval = elapsed
            row = {
                "seconds": round(elapsed, 1),
                "samples": seen,
                "train": error_summary(model, fit, config.precision),
                "test": error_summary(model, test, config.precision),
            }
            log.append(row)
            if progress:
                print(json.dumps(row), flush=True)
            if done:
                break
        fraction = min(elapsed / config.seconds, 1.0) if config.max_steps is None else step / config.max_steps
        lr = config.lr * min(1.0, (step + 1) / config.warmup_steps) * 0.5 * (1 + math.cos(math.pi * fraction))
        for group in optimizer.param_groups:
            group["lr"] = lr
        index = torch.randint(len(train), (config.batch_size,), generator=generator)
        crops, R_crop_cam, _ = train.crops(index, config.branch, generator)
        with autocast("cpu", config.precision):
            out_ = model(crops.contiguous(memory_format=torch.channels_last), train.category[index])
        R_true = camera_to_crop(train.R_cam_obj[index], R_crop_cam)
        loss = branch_loss(
            model, out_, R_true, train.points[index], train.diameter[index], train.symmetric[index], train.axis[index]
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        seen += config.batch_size
        step += 1
    result = {"config": dataclasses.asdict(config), "train_split": train_split, "test_split": test_split, "log": log,
              "samples_per_second": round(seen / (time.perf_counter() - start), 1)}  # fmt: skip
    if out is not None:
        write_json(Path(out), result)
    return result
