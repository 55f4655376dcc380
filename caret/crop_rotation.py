"""A rotation branch on zoom-in crops of the image, and the runner of the rotation ladder (docs/training.md).

The network reads a perspective crop of the image around an object (:mod:`caret.crops`), optionally with the
object's mask as a fourth channel and the background blacked out, and predicts the rotation the crop shows,
``R_crop_obj`` (allocentric), as ``hypotheses`` 6D rotations with a score each. Training uses a relaxed
winner-takes-all point loss (the best hypothesis gets almost all the weight, so views that two poses far apart
explain equally leave two hypotheses instead of their mean) and cross-entropy on the scores; the output is the
best-scored hypothesis, turned back into the camera frame.

:func:`run_ladder` trains one rung of the ladder for a wall-clock budget on a stored dataset and logs the
median rotation error per category (bottle: its symmetry axis) on a fixed set of training objects (does it
fit?) and on a test split (does it generalise?). ``python -m caret rotation-ladder`` calls it.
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
import torch.nn.functional as F
from torch import Tensor, nn

from caret.crops import boxes_to_centres, camera_to_crop, crop_camera, crop_pixels, crop_to_camera, jitter_boxes, roll, sample_frames
from caret.dataset import FrameStore
from caret.io import read_json, write_json
from caret.models import BasicBlock
from caret.rotations import geodesic_angle, sixd_to_matrix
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
        allocentric: crops through the virtual camera aimed at the box (``False``: an affine cut of the image,
            labels stay egocentric).
        inplane_deg: in-plane roll augmentation, uniform in ``[-inplane_deg, inplane_deg]``.
        jitter: dynamic zoom-in (box centre +-0.25 of its side, side x U[0.75, 1.25]) during training.
        wta_epsilon: weight shared by the hypotheses that are not the best (relaxed winner-takes-all).
    """

    crop_size: int = 64
    context: float = 1.5
    width: int = 32
    hidden: int = 256
    num_categories: int = len(CATEGORIES)
    hypotheses: int = 1
    masked: bool = True
    allocentric: bool = True
    inplane_deg: float = 180.0
    jitter: bool = True
    wta_epsilon: float = 0.05

    def __post_init__(self):
        if self.crop_size < 16 or self.crop_size % 16:
            raise ValueError(f"crop_size must be a multiple of 16 (>= 16), got {self.crop_size}")
        if min(self.width, self.hidden, self.num_categories, self.hypotheses) < 1 or self.context <= 0:
            raise ValueError(f"sizes must be positive: {self}")


class CropRotationNet(nn.Module):
    """``crops (B, C, S, S)``, ``category (B,)`` class index 0..N-1 -> ``R`` (B, H, 3, 3) and ``score`` (B, H)."""

    def __init__(self, config: CropRotationConfig = CropRotationConfig()):
        super().__init__()
        self.config = config
        w, c_in = config.width, 3 + int(config.masked)
        self.stem = nn.Sequential(nn.Conv2d(c_in, w, 3, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))
        stages, c = [], w
        for cout in (w, 2 * w, 4 * w, 8 * w):  # S -> S/2 -> S/4 -> S/8 -> S/16
            stages.append(nn.Sequential(BasicBlock(c, cout, 2), BasicBlock(cout, cout)))
            c = cout
        self.stages = nn.Sequential(*stages)
        side = config.crop_size // 16
        H, N = config.hypotheses, config.num_categories
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(c * side * side, config.hidden), nn.ReLU(inplace=True), nn.Linear(config.hidden, N * H * 7)
        )  # fmt: skip

    def forward(self, crops: Tensor, category: Tensor) -> dict[str, Tensor]:
        out = self.head(self.stages(self.stem(crops))).float()  # (B, N * H * 7); the maps to SO(3) in float32
        B, H = crops.shape[0], self.config.hypotheses
        out = out.reshape(B, self.config.num_categories, H, 7)[torch.arange(B, device=crops.device), category]
        return {"R": sixd_to_matrix(out[..., :6]), "score": out[..., 6]}

    @staticmethod
    def best(out: dict[str, Tensor]) -> Tensor:
        """The best-scored hypothesis, ``(B, 3, 3)``."""
        return out["R"][torch.arange(out["R"].shape[0], device=out["R"].device), out["score"].argmax(-1)]


def make_crops(
    images: Tensor, owners: Tensor, frame: Tensor, gt: Tensor, boxes: Tensor, K: Tensor, config: CropRotationConfig,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Crops for the network and their cameras.

    Args:
        images: (F, H, W, 3) uint8 frames (channels last, as read from disk).
        owners: (F, H, W) integer masks: the index of the object visible at each pixel (-1: none).
        frame: (B,) the frame of each object. gt: (B,) its index in ``owners``.
        boxes: (B, 4) inclusive ``[x0, y0, x1, y1]`` pixel boxes of the objects.
        K: (B, 3, 3).
        config: crop settings.
        generator: CPU generator for the augmentation (jitter, roll); ``None``: no augmentation.

    Returns:
        ``crops`` (B, 3 or 4, S, S) and ``R_crop_cam`` (B, 3, 3).
    """
    centre, side = boxes_to_centres(boxes.to(K.dtype))
    side = side * config.context
    theta = None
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
    crops = sample_frames(images, frame, pixels) / 255
    if config.masked:
        mask = (sample_frames(owners[..., None], frame, pixels, mode="nearest")[:, 0] == gt[:, None, None]).to(crops.dtype)
        crops = torch.cat((crops * mask[:, None], mask[:, None]), 1)
    return crops, R_crop_cam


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
        a_s, b_s = a.expand(*distance.shape, *a.shape[-2:])[symmetric], b.expand(*distance.shape, *b.shape[-2:])[symmetric]
        distance = distance.masked_scatter(symmetric, torch.cdist(b_s, a_s).amin(-1).mean(-1))
    return distance / diameter


def hypothesis_loss(out: dict[str, Tensor], R_true: Tensor, points: Tensor, diameter: Tensor, symmetric: Tensor, epsilon: float) -> Tensor:
    """Relaxed winner-takes-all point loss over the hypotheses plus cross-entropy on the scores (mean over B)."""
    H = out["R"].shape[1]
    distance = point_distance(out["R"], R_true[:, None], points[:, None], diameter[:, None], symmetric[:, None])  # (B, H)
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
    R_pred, R_true = R_pred.double(), R_true.double()
    angle = geodesic_angle(R_pred, R_true)
    a = axis.double()[..., None]
    cosine = ((R_pred @ a)[..., 0] * (R_true @ a)[..., 0]).sum(-1) / (a[..., 0].norm(dim=-1) ** 2)
    return torch.rad2deg(torch.where(symmetric, torch.acos(cosine.clamp(-1, 1)), angle))


# ---------------------------------------------------------------------------------------------
# The ladder: objects of a stored split in memory, training for a wall-clock budget
# ---------------------------------------------------------------------------------------------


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
    diameter: Tensor  # (O,)
    symmetric: Tensor  # (O,) bool
    axis: Tensor  # (O, 3)
    points: Tensor  # (O, P, 3)

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, index: Tensor) -> "ObjectSet":
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self) if f.name not in ("images", "owners")})

    def crops(self, index: Tensor, config: CropRotationConfig, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """:func:`make_crops` for objects ``index``."""
        return make_crops(self.images, self.owners, self.frame[index], self.gt[index], self.boxes[index], self.K[index], config, generator)


def load_objects(root: str | Path, split: str, max_frames: int, min_visib: float = 0.3, num_points: int = 256) -> ObjectSet:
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
            rows.append((i, gt, model.class_id - 1, [x, y, x + w - 1, y + h - 1], store.K(i), a.T_cam_obj[:3, :3],
                         model.diameter, model.symmetric, sym[0]["axis"], model.points[:num_points]))  # fmt: skip
    columns = list(zip(*rows))
    f32 = torch.float32
    return ObjectSet(
        images=torch.stack(images), owners=torch.stack(owners),
        frame=torch.tensor(columns[0]), gt=torch.tensor(columns[1]), category=torch.tensor(columns[2]),
        boxes=torch.tensor(columns[3], dtype=f32), K=torch.tensor(np.stack(columns[4]), dtype=f32),
        R_cam_obj=torch.tensor(np.stack(columns[5]), dtype=f32), diameter=torch.tensor(columns[6], dtype=f32),
        symmetric=torch.tensor(columns[7]), axis=torch.tensor(columns[8], dtype=f32), points=torch.tensor(np.stack(columns[9])),
    )  # fmt: skip


@torch.no_grad()
def predict(model: CropRotationNet, objects: ObjectSet, batch_size: int = 256, precision: str = "bf16") -> Tensor:
    """``R_cam_obj`` (O, 3, 3) predicted from un-augmented crops at the objects' boxes."""
    was_training = model.training
    model.eval()
    out = []
    for start in range(0, len(objects), batch_size):
        index = torch.arange(start, min(start + batch_size, len(objects)))
        crops, R_crop_cam = objects.crops(index, model.config)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            R_crop_obj = CropRotationNet.best(model(crops.contiguous(memory_format=torch.channels_last), objects.category[index]))
        out.append(crop_to_camera(R_crop_obj, R_crop_cam))
    model.train(was_training)
    return torch.cat(out)


def error_summary(model: CropRotationNet, objects: ObjectSet) -> dict[str, dict[str, float]]:
    """Per category: median error (deg; bottle: axis), % under 30 deg, % over 150 deg (flips), n."""
    errors = rotation_errors_deg(predict(model, objects), objects.R_cam_obj, objects.symmetric, objects.axis)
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


def run_ladder(root: str | Path, config: LadderConfig, train_split: str = "train", test_split: str = "test_known",
               out: str | Path | None = None, progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Train a crop rotation branch for ``config.seconds`` of wall time and log errors as it goes.

    AdamW, linear warm-up then a cosine over the wall-clock budget, bf16 autocast with channels-last on the
    CPU. Returns (and writes to ``out`` as JSON) ``{"config", "log"}``; each log row has the elapsed seconds,
    the samples seen and :func:`error_summary` on the fixed training objects and on the test split.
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
        print(f"rotation-ladder: {len(train)} training objects ({config.train_frames} frames), {len(test)} test objects", flush=True)
    start = time.perf_counter()
    while True:
        elapsed = time.perf_counter() - start
        done = elapsed >= config.seconds or (config.max_steps is not None and step >= config.max_steps)
        if elapsed - last_eval >= config.eval_every_s or done:
            last_eval = elapsed
            row = {"seconds": round(elapsed, 1), "samples": seen, "train": error_summary(model, fit), "test": error_summary(model, test)}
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
        crops, R_crop_cam = train.crops(index, config.branch, generator)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out_ = model(crops.contiguous(memory_format=torch.channels_last), train.category[index])
        R_true = camera_to_crop(train.R_cam_obj[index], R_crop_cam)
        loss = hypothesis_loss(out_, R_true, train.points[index], train.diameter[index], train.symmetric[index], config.branch.wta_epsilon)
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
