"""Inference-only probe: pixels whose centre vote lies far from every candidate join none (``max_distance``).

Evaluates one foreground checkpoint with :func:`caret.instances.group_instances` at several ``max_distance``
values (``none``: today's grouping, every foreground pixel joins its nearest centre) and prints the mean ADD /
ADD-S AUC per split. Research script, kept as it ran; see docs/training.md, rows F.

    python docs/ladder/vote_radius_probe.py --checkpoint runs/cpu/last.pt --data data/caret --radii none 16 8 --out R.json
"""

import argparse
import json

import torch

from caret.evaluate import evaluate_splits, load_model
from caret.instances import foreground_mask, group_instances

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--splits", nargs="+", default=["test_known", "test"])
p.add_argument("--radii", nargs="+", default=["none", "16", "8"], help="max_distance values, pixels at half the image size")
p.add_argument("--limit", type=int, default=None)
p.add_argument("--out", required=True)
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"))
results = {}
for radius in args.radii:
    limit = None if radius == "none" else float(radius)

    def candidates(out, slots, radius=limit):  # CaRET.candidates with max_distance: what CaRET.object_masks calls
        return group_instances(foreground_mask(out["seg_logits"]), out["offsets"], slots + 2, max_distance=radius)

    model.candidates = candidates
    summaries, _ = evaluate_splits(model, config, args.data, args.splits, limit=args.limit)
    results[radius] = {split: summary["mean"] for split, summary in summaries.items()}
    print(radius, {split: {k: round(v, 1) for k, v in mean.items() if k in ("add_auc", "adds_auc")} for split, mean in results[radius].items()}, flush=True)
with open(args.out, "w") as f:
    json.dump({"checkpoint": args.checkpoint, "limit": args.limit, "results": results}, f, indent=1)
