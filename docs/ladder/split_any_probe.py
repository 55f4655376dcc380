"""Probe: a candidate split in two also where a frame has candidates enough, when the naming scores higher (row R8).

``CaretConfig.split_merged`` (row R6) splits a candidate only in a frame with fewer candidates than category slots.
A frame whose two touching objects fused into one candidate can still have candidates enough: a stray piece of
foreground or a fragment of a large object fills the count, and a slot gets it. Here every frame is offered the
splits of each of its candidates (:func:`caret.instances.split_alternatives`); a frame with objects enough keeps the
best split only where the assignment's summed log-probability (:func:`caret.instances.assignment_score`) rises by
more than ``--margin`` (the deficient frames split as row R6 does, one round). The crops are then cut at the new
masks and the branches read as the model does. Research script:

    python docs/ladder/split_any_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --margin 0 1 3
"""

import argparse
import math

import torch

from caret import metrics
from caret.dataset import PoseDataset
from caret.evaluate import load_model, rows_from_outputs
from caret.instances import centre_votes, split_alternatives
from caret.models import SPLIT_MIN_PART, crop_inputs
from caret.shapes import CATEGORIES
from caret.train import category_slots, gather_slots

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=None)
p.add_argument("--margin", type=float, nargs="+", default=[0.0, 1.0, 3.0], help="log-probability a split must gain")
p.add_argument("--set", action="append", default=[], help="inference fields, as evaluate --set")
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"), [*args.set, "model.split_merged=false"])
mc = model.config
N = mc.num_categories
data = PoseDataset(args.data, args.split, sizes=None)
frames = list(range(len(data) if args.frames is None else min(args.frames, len(data))))


def slot_masks_with_splits(images, out, K, margin):
    """Each slot's mask as CaRET.object_masks with split_merged, one round, with frames of objects enough split too
    where the naming gains more than ``margin``; and how many frames of each kind were split."""
    candidates, valid = model.candidates(out, N)
    heat = out["heatmap_logits"]
    index, found, score = model._name_candidates(images, heat, K, candidates, valid, N)
    every = torch.ones(len(valid), dtype=torch.bool)
    alternatives, alternative_valid, image = split_alternatives(candidates, valid, centre_votes(out["offsets"]), every, SPLIT_MIN_PART)
    split = {"short": 0, "enough": 0}
    if len(image):
        a_index, a_found, a_score = model._name_candidates(images[image], heat[image], K[image], alternatives, alternative_valid, N)
        for b in image.unique().tolist():
            a = int(torch.where(image == b, a_score, torch.full_like(a_score, -math.inf)).argmax())
            short = bool(valid[b].sum() < N)
            if short or a_score[a] > score[b] + margin:
                candidates[b], index[b], found[b] = alternatives[a], a_index[a], a_found[a]
                split["short" if short else "enough"] += 1
    masks = candidates.gather(1, index[..., None, None].expand(-1, -1, *candidates.shape[-2:]))
    return masks & found[..., None, None], split


variants = [f"margin {m:g}" for m in args.margin]
rows = {v: {} for v in variants}
counts = {v: {"short": 0, "enough": 0} for v in variants}
for batch in torch.utils.data.DataLoader(torch.utils.data.Subset(data, frames), batch_size=8):
    index, present = category_slots(batch["category"], N)
    points = gather_slots(batch["points"], index)[..., : config.num_points, :].float().contiguous()
    images, K = batch["image"], batch["K"]
    _, out0 = model.first_stage(images)
    out0 = {key: v.float() for key, v in out0.items()}
    first = sum(len(v) for v in rows[variants[0]].get("frame", []))
    for name, margin in zip(variants, args.margin):
        masks, split = slot_masks_with_splits(images, out0, K, margin)
        for key in split:
            counts[name][key] += split[key]
        out = model(images, points, K=K, crops=crop_inputs(images, masks, K, mc.crop, repeats=mc.test_rolls), masks=masks)
        out = {key: v.float() if v.is_floating_point() else v for key, v in out.items()}
        out["masks"] = masks
        for key, value in rows_from_outputs(out, batch, N, first).items():
            rows[name].setdefault(key, []).append(value)

print(f"{args.checkpoint} on {args.split} ({len(frames)} frames; inference fields {args.set or 'as exported'}, split_merged as below)")
print(f"{'splits kept where the naming gains':<36}{'frames split (short / enough)':>30}" + "".join(f"{c:>16}" for c in CATEGORIES) + f"{'mean ADD / ADD-S':>20}")
for name in variants:
    r = {key: torch.cat(v) for key, v in rows[name].items()}
    aucs = [(metrics.auc(r["add"][r["category"] == c + 1]), metrics.auc(r["adds"][r["category"] == c + 1])) for c in range(N)]
    mean = [sum(a[j] for a in aucs) / N for j in (0, 1)]
    c = counts[name]
    print(f"{name:<36}{c['short']:>22} / {c['enough']:<5}" + "".join(f"{a:>7.1f} / {s:>5.1f}" for a, s in aucs) + f"{mean[0]:>11.1f} / {mean[1]:>5.1f}")
