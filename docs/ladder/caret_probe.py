"""Probe: why does the crop branch learn alone (the ladder) but not inside CaRET?

Trains CaRET (the cpu preset as it was before this probe: rotation from the crop branch, translation from the
heatmap, no warm-up, plain Adam) for a wall-clock budget with one or more of the ladder's conditions switched on, and
every --eval-every seconds measures the crop branch on test_known (ground-truth boxes, as the ladder does).
Research script, kept as it ran; see docs/training.md.
"""

import argparse
import dataclasses
import json
import math
import time

import torch

from caret.crop_rotation import CropRotationConfig, CropRotationNet, rotation_errors_deg
from caret.crops import crop_to_camera
from caret.dataset import PoseDataset
from caret.ladder import load_objects
from caret.models import CaRET
from caret.runtime import autocast
from caret.shapes import CATEGORIES
from caret.train import PRESETS, epoch_indices, training_step

p = argparse.ArgumentParser()
p.add_argument("--data", default="/tmp/d/caret")
p.add_argument("--seconds", type=float, default=480)
p.add_argument("--eval-every", type=float, default=120)
p.add_argument("--no-signature", action="store_true")
p.add_argument("--point-noise", type=float, default=15.0)
p.add_argument("--no-camera-noise", action="store_true")
p.add_argument("--warmup", type=int, default=0, help="linear warm-up steps (ladder: 200), AdamW wd 1e-4 when > 0")
p.add_argument("--repeats", type=int, default=2)
p.add_argument("--beta", type=float, default=0.5)
p.add_argument("--out", required=True)
args = p.parse_args()

cpu = PRESETS["cpu"]
base = dataclasses.replace(cpu, model=dataclasses.replace(cpu.model, translation_input="heatmap"), warmup_steps=0, weight_decay=0.0, epochs=40)
config = dataclasses.replace(base, point_noise_deg=args.point_noise, camera_noise=not args.no_camera_noise,
                             crop_repeats=args.repeats, beta=args.beta, workers=1)
torch.manual_seed(0)
model = CaRET(config.model)
if args.no_signature:
    model.crop_branch = CropRotationNet(dataclasses.replace(config.model.crop, num_categories=4, signature_features=0))
model.to(memory_format=torch.channels_last)
if args.warmup:
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=1e-4)
else:
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
dataset = PoseDataset(args.data, "train", sizes=None)
test = load_objects(args.data, "test_known", 10**9)


@torch.no_grad()
def evaluate():
    model.eval()
    errors = []
    for s in range(0, len(test), 256):
        index = torch.arange(s, min(s + 256, len(test)))
        crops, R_crop_cam, _ = test.crops(index, model.crop_branch.config)
        signature = model.pointnet(test.points[index][:, None])[:, 0]
        with autocast("cpu", "auto"):
            out = model.crop_branch(crops.contiguous(memory_format=torch.channels_last), test.category[index], signature)
        errors.append(crop_to_camera(CropRotationNet.best(out), R_crop_cam))
    model.train()
    e = rotation_errors_deg(torch.cat(errors), test.R_cam_obj, test.symmetric, test.axis)
    return {name: round(float(e[test.category == c].median()), 1) for c, name in enumerate(CATEGORIES)}


generator = torch.Generator().manual_seed(1)
log, step, crops_seen, last_eval, scene = [], 0, 0, -math.inf, []
start = time.perf_counter()
epoch = 0
while True:
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, epoch_indices(len(dataset), config, epoch)),
                                         batch_size=config.batch_size, num_workers=1)
    for batch in loader:
        elapsed = time.perf_counter() - start
        if elapsed - last_eval >= args.eval_every or elapsed >= args.seconds:
            last_eval = elapsed
            row = {"seconds": round(elapsed), "steps": step, "crops": crops_seen,
                   "bin_loss": round(sum(scene[-50:]) / max(len(scene[-50:]), 1), 3), "test_known": evaluate()}
            log.append(row)
            print(json.dumps(row), flush=True)
            if elapsed >= args.seconds:
                json.dump({"args": vars(args), "log": log}, open(args.out, "w"), indent=1)
                raise SystemExit
        if args.warmup:
            for g in optimizer.param_groups:
                g["lr"] = config.lr * min(1.0, (step + 1) / args.warmup)
        result = training_step(model, batch, config, generator)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        optimizer.step()
        scene.append(result.terms["scene"])
        step += 1
        crops_seen += int((batch["category"] > 0).sum()) * args.repeats
    epoch += 1
