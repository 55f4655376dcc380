"""Probe: how much splitting a candidate could give in frames that have candidates enough (rows T, 2026-12-24).

Row R8 split a candidate also in frames with as many candidates as objects, keeping the split whose naming scores
highest, and lost ADD-S. Here, for each such frame, every split of one of its candidates
(:func:`caret.instances.split_alternatives`, as ``split_merged`` makes them) is named as the model names candidates,
and the summed IoU of the slots' masks with their objects is compared: as named now, after the split the naming
prefers (where it scores higher than now), and after the best split chosen by the true masks (an oracle: what any
rule choosing among these splits could reach). Research script, kept as it ran:

    python docs/ladder/split_oracle_probe.py --checkpoint runs/R10_export.pt --data data/caret --split val_known --frames 64
"""

import argparse

import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset
from caret.evaluate import load_model
from caret.instances import centre_votes, split_alternatives
from caret.models import SPLIT_MIN_PART, SPLIT_MIN_SEPARATION
from caret.train import category_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=64)
args = p.parse_args()

torch.set_grad_enabled(False)
model = load_model(args.checkpoint, torch.device("cpu"))[0]
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)


def slot_iou_sum(candidates, index, found, truth, present):
    """Summed IoU over the present slots of their masks (candidates (M, h, w) picked by index / found (N,))."""
    masks = candidates[index] & found[:, None, None]
    iou = (masks & truth).flatten(1).sum(-1) / (masks | truth).flatten(1).sum(-1).clamp_min(1)
    return float(iou[present].sum())


totals, frames, objects = dict(now=0.0, named=0.0, oracle=0.0), 0, 0
for batch in loader:
    index, present = category_slots(batch["category"], N)
    out = model.first_stage(batch["image"])[1]
    candidates, valid = model.candidates(out, N)
    truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=candidates.shape[-2:], mode="nearest-exact") > 0.5
    heat = out["heatmap_logits"]
    slot, found, score = model._name_candidates(batch["image"], heat, batch["K"], candidates, valid, N)
    enough = valid.sum(1) >= present.sum(1)  # the frames split_merged leaves as they are
    padded = torch.cat((candidates, candidates.new_zeros(candidates[:, :1].shape)), 1)  # a free row for the second part
    padded_valid = torch.cat((valid, valid.new_zeros(valid[:, :1].shape)), 1)
    splits, split_valid, image = split_alternatives(padded, padded_valid, centre_votes(out["offsets"]), enough, SPLIT_MIN_PART, SPLIT_MIN_SEPARATION)
    s_slot, s_found, s_score = model._name_candidates(batch["image"][image], heat[image], batch["K"][image], splits, split_valid, N)
    for b in enough.nonzero()[:, 0].tolist():
        now = slot_iou_sum(candidates[b], slot[b], found[b], truth[b], present[b])
        own = (image == b).nonzero()[:, 0].tolist()
        after = [slot_iou_sum(splits[a], s_slot[a], s_found[a], truth[b], present[b]) for a in own]
        best = max(range(len(own)), key=lambda i: float(s_score[own[i]]), default=None)
        totals["now"] += now
        totals["named"] += after[best] if best is not None and s_score[own[best]] > score[b] else now
        totals["oracle"] += max([now] + after)
        frames += 1
        objects += int(present[b].sum())
print(f"{args.checkpoint} on {args.split}: {frames} frames with candidates enough, {objects} objects")
print("summed slot IoU: as named now {now:.1f}; after the split the naming prefers {named:.1f}; after the best split by the truth {oracle:.1f}".format(**totals))
