"""Probe: each slot's mask against its object when the foreground is read at another threshold (rows T, 2026-12-24).

The foreground is where the two-class head's object logit exceeds the background's; here the object logit is
shifted by each ``--bias`` before the opening (a negative bias keeps less foreground, a positive one more), the model
reads its candidates and names them as it runs (``split_merged`` included), and each present slot's mask is compared
with its object's true mask at the candidates' resolution. Prints the mean IoU and the share of slots over IoU 0.5.
Research script, kept as it ran:

    python docs/ladder/foreground_threshold_probe.py --checkpoint runs/R10_export.pt --data data/caret --split val_known --frames 64 --bias -1 0 1 2
"""

import argparse

import torch
import torch.nn.functional as F

import caret.models
from caret.dataset import PoseDataset
from caret.evaluate import load_model
from caret.instances import foreground_mask
from caret.train import category_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=64)
p.add_argument("--bias", type=float, nargs="+", default=[0.0])
args = p.parse_args()

torch.set_grad_enabled(False)
model = load_model(args.checkpoint, torch.device("cpu"))[0]
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)
print(f"{args.checkpoint} on {args.split}, {min(args.frames, len(data))} frames")
for bias in args.bias:
    def shifted_foreground(seg_logits, open_kernel=3, bias=bias):
        return foreground_mask(seg_logits + torch.tensor([0.0, bias]).view(1, 2, 1, 1), open_kernel)

    caret.models.foreground_mask = shifted_foreground  # what CaRET.candidates reads
    ious = []
    for batch in loader:
        index, present = category_slots(batch["category"], N)
        out = model.first_stage(batch["image"])[1]
        masks = model.object_masks(batch["image"], out, batch["K"], N)
        truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=masks.shape[-2:], mode="nearest-exact") > 0.5
        iou = (masks & truth).flatten(2).sum(-1) / (masks | truth).flatten(2).sum(-1).clamp_min(1)
        ious.append(iou[present])
    iou = torch.cat(ious)
    print(f"object logit {bias:+.1f}: {len(iou)} objects, mean IoU {iou.mean():.3f}, over 0.5 {(iou >= 0.5).float().mean():.1%}")
caret.models.foreground_mask = foreground_mask
