"""Probe: one checkpoint with a centre heatmap read twice, its candidates' centres from the heatmap's peaks and from the
densest cells of the offsets' votes (row R9: the same weights, so the difference is the centres alone).

    python docs/ladder/centre_head_reading.py --checkpoint runs/R9_export.pt --data data/caret --splits val_known test_known test
"""

import argparse

import torch

from caret.dataset import PoseDataset
from caret.evaluate import load_model, predict, summarise

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--splits", nargs="+", default=["val_known"])
p.add_argument("--set", action="append", default=[], help="inference fields, as evaluate --set")
args = p.parse_args()

model, config, _ = load_model(args.checkpoint, torch.device("cpu"), args.set)
if model.centre_head is None:
    raise SystemExit(f"{args.checkpoint}: no centre head (model.centre_head=false)")
head = model.centre_head
print(f"{args.checkpoint} ({config.model.split_merged=}, {config.model.test_rolls=})")
for split in args.splits:
    data = PoseDataset(args.data, split, sizes=None)
    for name, centre_head in (("centres from the heatmap", head), ("centres from the votes", None)):
        model.centre_head = centre_head  # CaRET.first_stage leaves centre_logits out without it: the votes' cells
        figures = summarise(predict(model, data, num_points=config.num_points))
        mean, c = figures["mean"], figures["categories"]
        rotations = " / ".join(f"{c[k]['median_rotation_deg']:.1f}" for k in ("drill", "camera", "sprayer"))
        print(f"{split:<11} {name:<26} ADD {mean['add_auc']:5.1f}  ADD-S {mean['adds_auc']:5.1f}  found {figures['all']['found']:.3f}  "
              f"drill / camera / sprayer {rotations}; bottle axis {c['bottle']['median_axis_deg']:.1f}")
