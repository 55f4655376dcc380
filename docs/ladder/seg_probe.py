"""Probe: how fast does CaRET's first stage learn the category segmentation on its own?

The crop branches learn within the hour when they are given the true masks (docs/training.md, "The `cpu` run,
measured"), but the segmentation they are cut from does not fit even its training frames (mask IoU 0.2-0.4). This
trains the backbone and the segmentation head alone (cross-entropy, nothing else) for a wall-clock budget and every
--eval-every seconds measures the category masks (:func:`caret.decode.category_masks`) against the true ones on
test_known and on training frames. Research script, kept as it ran; see docs/training.md, rows S.
"""

import argparse
import dataclasses
import json
import math
import time

import torch
import torch.nn.functional as F

from caret.augment import camera_noise
from caret.dataset import PoseDataset, TargetSizes, dense_targets
from caret.decode import category_masks
from caret.models import CaRET
from caret.runtime import autocast
from caret.shapes import CATEGORIES
from caret.train import PRESETS, epoch_indices, category_slots

p = argparse.ArgumentParser()
p.add_argument("--data", default="/tmp/d/caret")
p.add_argument("--seconds", type=float, default=480)
p.add_argument("--eval-every", type=float, default=120)
p.add_argument("--width", type=int, default=16)
p.add_argument("--refine", type=int, default=48)
p.add_argument("--lr", type=float, default=1e-3)
p.add_argument("--batch-size", type=int, default=16)
p.add_argument("--no-camera-noise", action="store_true")
p.add_argument("--object-weight", type=float, default=1.0, help="cross-entropy weight of the object classes (background: 1)")
p.add_argument("--eval-frames", type=int, default=96)
p.add_argument("--scale", type=float, default=1.0, help="the first stage reads the image resized by this factor")
p.add_argument("--agnostic", action="store_true", help="one foreground class for every category object (distractors stay background)")
p.add_argument("--out", required=True)
args = p.parse_args()

cpu = PRESETS["cpu"]
config = dataclasses.replace(cpu, model=dataclasses.replace(cpu.model, width=args.width, refine_channels=args.refine),
                             batch_size=args.batch_size, lr=args.lr, workers=1)
N = config.model.num_categories
torch.manual_seed(0)
model = CaRET(dataclasses.replace(config.model, num_categories=1) if args.agnostic else config.model)
parameters = [*model.backbone.parameters(), *model.seg_head.parameters()]
model.to(memory_format=torch.channels_last)
optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay)
dataset = PoseDataset(args.data, "train", sizes=None)
splits = {"test_known": PoseDataset(args.data, "test_known", sizes=None), "train": dataset}
class_weight = torch.tensor([1.0] + [args.object_weight] * (1 if args.agnostic else N))


def segment(images):
    """Segmentation logits at half the full image's resolution, whatever the first stage's input scale."""
    H = images.shape[-1]
    if args.scale != 1:
        images = F.interpolate(images, scale_factor=args.scale, mode="bilinear", align_corners=False, antialias=True)
    seg = model.first_stage(images.contiguous(memory_format=torch.channels_last))[1]["seg_logits"]
    return seg if seg.shape[-1] == H // 2 else F.interpolate(seg.float(), size=(H // 2, H // 2), mode="bilinear", align_corners=False)


def true_masks(batch, shape):
    index, present = category_slots(batch["category"], N)
    owner = (batch["instance_mask"].long()[:, None] == index[..., None, None]) & present[..., None, None]
    return F.interpolate(owner.float(), size=shape, mode="nearest") > 0.5, present


@torch.no_grad()
def evaluate():
    model.eval()
    figures = {}
    for name, data in splits.items():
        loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(args.eval_frames)), batch_size=16)
        ious = [[] for _ in range(N)]
        for batch in loader:
            with autocast("cpu", "auto"):
                seg = segment(batch["image"]).float()
            predicted = category_masks(seg)
            true, present = true_masks(batch, predicted.shape[-2:])
            if args.agnostic:  # the foreground mask against the union of the objects
                predicted, true = predicted.expand_as(true), true.any(1, keepdim=True).expand_as(true)
            iou = (predicted & true).sum((-1, -2)) / (predicted | true).sum((-1, -2)).clamp_min(1)
            for n in range(N):
                ious[n] += iou[:, n][present[:, n]].tolist()
        figures[name] = {c: round(float(torch.tensor(v).median()), 3) for c, v in zip(CATEGORIES, ious)}
    model.train()
    return figures


generator = torch.Generator().manual_seed(1)
log, step, frames_seen, last_eval, losses = [], 0, 0, -math.inf, []
start = time.perf_counter()
epoch = 0
while True:
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, epoch_indices(len(dataset), config, epoch)),
                                         batch_size=config.batch_size, num_workers=1)
    for batch in loader:
        elapsed = time.perf_counter() - start
        if elapsed - last_eval >= args.eval_every or elapsed >= args.seconds:
            last_eval = elapsed
            row = {"seconds": round(elapsed), "steps": step, "frames": frames_seen,
                   "seg_loss": round(sum(losses[-50:]) / max(len(losses[-50:]), 1), 3), "mask_iou": evaluate()}
            log.append(row)
            print(json.dumps(row), flush=True)
            if elapsed >= args.seconds:
                json.dump({"args": vars(args), "log": log}, open(args.out, "w"), indent=1)
                raise SystemExit
        for g in optimizer.param_groups:
            g["lr"] = config.lr * min(1.0, (step + 1) / config.warmup_steps)
        images = batch["image"]
        if not args.no_camera_noise:
            images = camera_noise(images, generator=generator)
        H = images.shape[-1]
        targets = dense_targets(batch["instance_mask"].long(), batch["category"], batch["T_cam_obj"][..., :3, 3], batch["K"],
                                num_categories=N, sizes=TargetSizes(seg=H // 2, zmap=H // 4, heatmap=H // 8))
        with autocast("cpu", "auto"):
            seg = segment(images)
        labels = targets["seg"].clamp_max(1) if args.agnostic else targets["seg"]
        loss = F.cross_entropy(seg.float(), labels, weight=class_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        step += 1
        frames_seen += images.shape[0]
    epoch += 1
