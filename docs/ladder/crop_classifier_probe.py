"""Probe: how fast does a crop network learn an object's category from its masked zoom-in crop?

Rows S (docs/training.md) found the four-class segmentation slow and a one-class foreground fast. If a crop of one
object names its category quickly, CaRET can segment class-agnostically and let the crop network classify. This
trains the crop encoder of the `cpu` preset (:class:`caret.crop_rotation.CropEncoder`, masked 64 x 64 crops cut at
jittered ground-truth boxes, as the rotation branch sees them) with a linear 4-way head for a wall-clock budget,
and every --eval-every seconds measures the accuracy per category on test_known crops (true boxes, no jitter).
Research script, kept as it ran; see docs/training.md, row S6.
"""

import argparse
import json
import math
import time

import torch
import torch.nn.functional as F
from torch import nn

from caret.crop_rotation import CropEncoder
from caret.ladder import load_objects
from caret.runtime import autocast
from caret.shapes import CATEGORIES
from caret.train import PRESETS

p = argparse.ArgumentParser()
p.add_argument("--data", default="/tmp/d/caret")
p.add_argument("--seconds", type=float, default=300)
p.add_argument("--eval-every", type=float, default=60)
p.add_argument("--train-frames", type=int, default=2000)
p.add_argument("--out", required=True)
args = p.parse_args()

config = PRESETS["cpu"].model.crop
torch.manual_seed(0)
model = nn.Sequential(CropEncoder(config), nn.Linear(config.hidden, len(CATEGORIES))).to(memory_format=torch.channels_last)
optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
train = load_objects(args.data, "train", args.train_frames)
test = load_objects(args.data, "test_known", 10**9)
generator = torch.Generator().manual_seed(1)


@torch.no_grad()
def accuracy() -> dict[str, float]:
    model.eval()
    hits = []
    for s in range(0, len(test), 256):
        index = torch.arange(s, min(s + 256, len(test)))
        crops = test.crops(index, config)[0].contiguous(memory_format=torch.channels_last)
        with autocast("cpu", "auto"):
            hits.append(model(crops).argmax(-1) == test.category[index])
    model.train()
    hits = torch.cat(hits).float()
    return {name: round(float(hits[test.category == c].mean()), 3) for c, name in enumerate(CATEGORIES)}


log, step, seen, last, losses = [], 0, 0, -math.inf, []
start = time.perf_counter()
while True:
    elapsed = time.perf_counter() - start
    if elapsed - last >= args.eval_every or elapsed >= args.seconds:
        last = elapsed
        row = {"seconds": round(elapsed), "steps": step, "crops": seen, "loss": round(sum(losses[-50:]) / max(len(losses[-50:]), 1), 3),
               "test_known_accuracy": accuracy()}  # fmt: skip
        log.append(row)
        print(json.dumps(row), flush=True)
        if elapsed >= args.seconds:
            json.dump({"args": vars(args), "log": log}, open(args.out, "w"), indent=1)
            break
    for g in optimizer.param_groups:
        g["lr"] = 1e-3 * min(1.0, (step + 1) / 200)
    index = torch.randint(len(train), (64,), generator=generator)
    crops = train.crops(index, config, generator)[0].contiguous(memory_format=torch.channels_last)
    with autocast("cpu", "auto"):
        loss = F.cross_entropy(model(crops).float(), train.category[index])
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    losses.append(float(loss.detach()))
    step += 1
    seen += len(index)
