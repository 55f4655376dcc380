"""Inference-only probe: pixels whose centre vote lies far from every candidate join none (``max_distance``).

Evaluates one foreground checkpoint with :func:`caret.instances.group_instances` at several ``max_distance``
values (``none``: today's grouping, every foreground pixel joins its nearest centre) and prints the mean ADD /
ADD-S AUC per split; ``--extra`` also varies how many candidates beyond the N slots the grouping keeps (CaRET:
2). The checkpoint's own ``heat_naming`` names them. Research script, kept as it ran; see docs/training.md, rows F.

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
p.add_argument("--extra", nargs="+", type=int, default=[2], help="candidates beyond the N slots (CaRET: 2)")
p.add_argument("--limit", type=int, default=None)
p.add_argument("--out", required=True)
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"))
results = {}
for radius in args.radii:
    for extra in args.extra:
        limit = None if radius == "none" else float(radius)

        def candidates(out, slots, radius=limit, extra=extra):  # CaRET.candidates with max_distance: what CaRET.object_masks calls
            return group_instances(foreground_mask(out["seg_logits"]), out["offsets"], slots + extra, max_distance=radius)

        model.candidates = candidates
        summaries, _ = evaluate_splits(model, config, args.data, args.splits, limit=args.limit)
        key = radius if args.extra == [2] else f"{radius}, +{extra}"  # the keys of the runs before --extra
        results[key] = {split: summary["mean"] for split, summary in summaries.items()}
        print(key, {split: {k: round(v, 1) for k, v in mean.items() if k in ("add_auc", "adds_auc")} for split, mean in results[key].items()}, flush=True)
with open(args.out, "w") as f:
    json.dump({"checkpoint": args.checkpoint, "heat_naming": config.model.heat_naming, "limit": args.limit, "results": results}, f, indent=1)
