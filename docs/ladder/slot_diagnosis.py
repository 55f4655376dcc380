"""Diagnosis of a foreground CaRET (``segmentation="foreground"``): which slots get the wrong object, and why.

On the first --frames frames of a split: (1) each category slot's mask (the candidate the classifier gave it)
against its true mask, the pose errors by that overlap, and what the wrong slots hold (another object, no object,
nothing); (2) the crop classifier's accuracy on the candidates, by how well a candidate covers the object under it.
Research script, kept as it ran; see docs/training.md, rows F.

    python docs/ladder/slot_diagnosis.py --checkpoint runs/cpu/last.pt --data data/caret --split test_known --frames 100
"""

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset, resize_labels
from caret.evaluate import load_model, rows_from_outputs
from caret.models import crop_inputs
from caret.train import gather_slots, category_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="test_known")
p.add_argument("--frames", type=int, default=100)
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"))
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)

ious, rotation, translation = [], [], []
held = {"nothing": 0, "another object": 0, "mostly no object": 0, "its own object, IoU < 0.25": 0}
candidates_seen = []  # (true category or -1, IoU with the object under it, predicted category, pixels)
for batch in loader:
    index, present = category_slots(batch["category"], N)
    points = gather_slots(batch["points"], index)[..., : config.num_points, :].contiguous()
    out = model(batch["image"], points, K=batch["K"])
    owner = resize_labels(batch["instance_mask"].long(), out["masks"].shape[-1])
    truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=out["masks"].shape[-2:], mode="nearest-exact") > 0.5
    iou = (out["masks"] & truth).flatten(2).sum(-1) / (out["masks"] | truth).flatten(2).sum(-1).clamp_min(1)
    rows = rows_from_outputs({k: v.float() for k, v in out.items()}, batch, N)
    b, n = present.nonzero(as_tuple=True)
    ious.append(iou[b, n])
    rotation.append(rows["rotation_error"])
    translation.append(rows["translation_error"])
    for bb, nn in zip(b.tolist(), n.tolist()):
        mask = out["masks"][bb, nn]
        if not truth[bb, nn].any() or iou[bb, nn] >= 0.25:
            continue
        under = owner[bb][mask]
        if not mask.any():
            held["nothing"] += 1
        elif (under < 0).float().mean() > 0.5:
            held["mostly no object"] += 1
        elif (under == index[bb, nn]).float().mean() > 0.5:
            held["its own object, IoU < 0.25"] += 1
        else:
            held["another object"] += 1
    # the classifier on every candidate
    first = model.first_stage(batch["image"])[1]
    cand, valid = model.candidates(first, N)
    patches = crop_inputs(batch["image"], cand, batch["K"], model.config.crop)[0]
    named = model.crop_branch.classify(patches.flatten(0, 1)).unflatten(0, patches.shape[:2]).argmax(-1)
    for bb, c in valid.nonzero().tolist():
        under = owner[bb][cand[bb, c]]
        if (under < 0).float().mean() > 0.5:
            candidates_seen.append((-1, 0.0, int(named[bb, c]), int(cand[bb, c].sum())))
            continue
        j = int(under[under >= 0].mode().values)
        overlap = float((cand[bb, c] & (owner[bb] == j)).sum() / (cand[bb, c] | (owner[bb] == j)).sum())
        candidates_seen.append((int(batch["category"][bb, j]) - 1, overlap, int(named[bb, c]), int(cand[bb, c].sum())))

iou, rotation, translation = (torch.cat(x).numpy() for x in (ious, rotation, translation))
print(f"{args.checkpoint} on {args.split}, {len(loader.dataset)} frames, {len(iou)} slots")
for lo, hi in ((0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)):
    s = (iou >= lo) & (iou < hi)
    print(f"slot mask IoU {lo:.2f}-{min(hi, 1):.2f}: {s.mean():5.1%} of the slots; median rotation error "
          f"{np.median(rotation[s]) if s.any() else float('nan'):6.1f} deg, translation {100 * np.median(translation[s]) if s.any() else float('nan'):5.1f} cm")
print("the slots with IoU < 0.25 hold:", held)
c = np.array(candidates_seen)
on_object = c[:, 0] >= 0
print(f"{len(c)} candidates, {(~on_object).sum()} mostly on no object (median {np.median(c[~on_object, 3]) if (~on_object).any() else 0:.0f} "
      f"pixels; on objects {np.median(c[on_object, 3]):.0f})")
for lo, hi in ((0, 0.5), (0.5, 0.75), (0.75, 1.01)):
    s = on_object & (c[:, 1] >= lo) & (c[:, 1] < hi)
    print(f"candidates with IoU {lo}-{min(hi, 1)} of the object under them: {s.sum()}, named right {np.mean(c[s, 0] == c[s, 2]):.2f}"
          + (f", called no object {np.mean(c[s, 2] == N):.2f}" if model.config.crop.reject else ""))
if model.config.crop.reject:  # the "no object" class (crop.reject): how often it says so on candidates mostly on no object
    print(f"candidates mostly on no object called no object: {np.mean(c[~on_object, 2] == N) if (~on_object).any() else float('nan'):.2f}")
