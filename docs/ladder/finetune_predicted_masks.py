"""Probe: fine-tune a trained `cpu` CaRET with the crops cut at its own predicted segmentation (or, for a
foreground model, ``--crop-masks matched``: at the objects it finds, with the labels of the true ones).

The `cpu` run's crop branches were trained on crops masked by the true masks and fail on the predicted ones
(docs/training.md, "The `cpu` run, measured"). This continues from its checkpoint for a wall-clock budget with
``crop_masks="predicted"`` (everything else as the preset; AdamW at a constant, lower rate after a short
warm-up) and writes a checkpoint that ``python -m caret evaluate`` reads. Research script, kept as it ran.
"""

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from caret.dataset import PoseDataset
from caret.evaluate import load_model
from caret.models import CaRET
from caret.train import PRESETS, epoch_indices, run_logs, save_checkpoint, training_step

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True, help="the cpu run's last.pt")
p.add_argument("--data", default="data/caret")
p.add_argument("--seconds", type=float, default=720)
p.add_argument("--lr", type=float, default=2e-4)
p.add_argument("--out", required=True, help="folder for last.pt and log.json")
p.add_argument("--crop-masks", default="predicted", choices=("predicted", "matched"), help="TrainConfig.crop_masks of the fine-tuning")
p.add_argument("--reject", action="store_true", help="add the classifier's 'no object' class (model.crop.reject; needs --crop-masks matched)")
args = p.parse_args()

model, base, state = load_model(args.checkpoint, torch.device("cpu"))
config = dataclasses.replace(base, crop_masks=args.crop_masks, workers=1, precision="auto")  # checkpoints of before "auto" say "bf16"
if args.reject:  # the same weights, and a "no object" row of zeros in the classifier (no preference at first)
    crop = dataclasses.replace(base.model.crop, reject=True)
    config = dataclasses.replace(config, model=dataclasses.replace(base.model, crop=crop))
    weights = model.state_dict()
    model = CaRET(config.model)
    for name in ("crop_branch.classifier.weight", "crop_branch.classifier.bias"):
        grown = torch.zeros_like(model.state_dict()[name])
        grown[: weights[name].shape[0]] = weights[name]
        weights[name] = grown
    model.load_state_dict(weights)
model.train().to(memory_format=torch.channels_last)
optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=config.weight_decay)
scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
dataset = PoseDataset(args.data, "train", sizes=None)
generator = torch.Generator().manual_seed(1)
log, step, start, epoch = [], 0, time.perf_counter(), 1000  # epochs the cpu run never drew
while time.perf_counter() - start < args.seconds:
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, epoch_indices(len(dataset), config, epoch)), batch_size=config.batch_size, num_workers=1)
    sums = {}
    for batch in loader:
        if time.perf_counter() - start >= args.seconds:
            break
        for group in optimizer.param_groups:
            group["lr"] = args.lr * min(1.0, (step + 1) / 20)
        result = training_step(model, batch, config, generator)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        optimizer.step()
        step += 1
        for k, v in result.terms.items():
            sums.setdefault(k, []).append(v)
    row = {"pass": epoch - 999, "steps": step, "seconds": round(time.perf_counter() - start), **{k: round(sum(v) / len(v), 4) for k, v in sums.items()}}
    log.append(row)
    print(json.dumps(row), flush=True)
    epoch += 1
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
*earlier_logs, own_log = run_logs(state)
save_checkpoint(out / "last.pt", model, optimizer, scheduler, state["epoch"], config, own_log, earlier_logs)
(out / "log.json").write_text(json.dumps({"args": vars(args), "log": log}, indent=1))
print(f"wrote {out / 'last.pt'} after {step} steps")
