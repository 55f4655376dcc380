"""Probe: a frame with fewer candidates than objects splits one candidate in two (inference only, row R6).

Every frame of the splits holds one object per category, and the method is given each object's mesh, so it knows
how many objects to find (as BOP's localisation task tells a method the objects and their counts). Where the first
stage's centre votes of two touching objects fuse into one peak, the frame has fewer candidates than objects and a
category slot stays empty: on the first 64 val_known frames 12 of 256 objects (7 of them inside another object's
candidate, 3 outside the foreground, 2 fully occluded: the script's first line of counts). Here each of the
frame's candidates in turn is split in two by 2-means over its pixels' centre votes, the crop classifier names the
frame's candidates again (as :meth:`caret.models.CaRET.object_masks` does), and the split whose assignment scores the
most (the summed log-probabilities of the chosen slot-candidate pairs) is kept. Then the crops are cut at the new
masks and the branches read once more. Reports ADD / ADD-S AUC per category, objects found, and the masks' mean IoU
with the true visible masks. Research script:

    python docs/ladder/merged_split_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --frames 64
"""

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from caret import metrics
from caret.dataset import PoseDataset
from caret.evaluate import load_model, rows_from_outputs
from caret.instances import OFFSET_UNIT, foreground_mask, group_instances, heatmap_scores
from caret.models import crop_inputs
from caret.shapes import CATEGORIES
from caret.train import category_slots, gather_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=None)
p.add_argument("--min-part", type=int, default=24, help="fewest pixels (H/2) in each half of a split")
p.add_argument("--accept", type=float, nargs="+", default=[0.0],
               help="a split is kept when the naming's probability changes by at least this factor (0: always)")
p.add_argument("--set", action="append", default=[], help="inference fields, as evaluate --set")
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"), args.set)
mc = model.config
crop_config, k, N = mc.crop, mc.test_rolls, mc.num_categories
data = PoseDataset(args.data, args.split, sizes=None)
frames = list(range(len(data) if args.frames is None else min(args.frames, len(data))))


def two_means(votes: torch.Tensor, iterations: int = 10) -> torch.Tensor:
    """(P, 2) vote positions -> (P,) bool, the second of two clusters (farthest-point start, Lloyd's steps)."""
    a = votes[(votes - votes.mean(0)).norm(dim=1).argmax()]
    b = votes[(votes - a).norm(dim=1).argmax()]
    for _ in range(iterations):
        second = (votes - b).norm(dim=1) < (votes - a).norm(dim=1)
        if second.all() or not second.any():
            break
        a, b = votes[~second].mean(0), votes[second].mean(0)
    return second


def name_candidates(images, cands, valid, heat, K):
    """As CaRET.object_masks: each slot's candidate; returns (masks (N, h, w), found (N,), score)."""
    patches = crop_inputs(images, cands[None], K, crop_config)[0]  # (1, M, C, S, S)
    logits = model.crop_branch.classify(patches.flatten(0, 1))  # (M, N [+ 1])
    log_p = logits.float().log_softmax(-1)[:, :N]
    if mc.heat_naming:
        log_p = log_p + mc.heat_naming * heatmap_scores(heat[None], cands[None])[0]
    log_p = torch.where(valid[:, None], log_p, torch.full_like(log_p, -1e9))
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(-log_p.numpy())
    good = valid[rows].numpy()
    rows, cols = rows[good], cols[good]
    masks = torch.zeros(N, *cands.shape[-2:], dtype=torch.bool)
    found = torch.zeros(N, dtype=torch.bool)
    masks[cols], found[cols] = cands[rows], True
    return masks, found, float(log_p[rows, cols].sum())


def split_frame(image, K, out_b, present_count):
    """The best split of the frame's candidates, ``(masks, found, log-probability gained)`` (None when the frame
    has objects enough or no candidate splits)."""
    fg = foreground_mask(out_b["seg_logits"][None], mc.foreground_opening)
    cands, valid = group_instances(fg, out_b["offsets"][None], N + 2)
    cands, valid = cands[0], valid[0]
    if int(valid.sum()) >= present_count:
        return None
    h, w = cands.shape[-2:]
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    votes = torch.stack((u, v), -1) + out_b["offsets"].permute(1, 2, 0) * OFFSET_UNIT  # (h, w, 2)
    best, base = None, name_candidates(image[None], cands, valid, out_b["heatmap_logits"], K[None])[2]
    for m in valid.nonzero()[:, 0].tolist():
        pixels = cands[m]
        second = two_means(votes[pixels])
        if min(int(second.sum()), int((~second).sum())) < args.min_part:
            continue
        part = torch.zeros_like(pixels)
        part[pixels] = second
        free = (~valid).nonzero()[:, 0]
        if len(free) == 0:
            continue
        new, new_valid = cands.clone(), valid.clone()
        new[m] = pixels & ~part
        new[free[0]], new_valid[free[0]] = part, True
        masks, found, score = name_candidates(image[None], new, new_valid, out_b["heatmap_logits"], K[None])
        if best is None or score - base > best[2]:
            best = (masks, found, score - base)
    return best


variants = ["as the model reads it"] + [f"split where objects are missing, accept {a:g}" for a in args.accept]
rows = {v: {} for v in variants}
ious = {v: [] for v in variants}
found_counts = {v: [0, 0] for v in variants}
changed: dict[float, int] = {}
unfound: dict[str, int] = {}
for batch in torch.utils.data.DataLoader(torch.utils.data.Subset(data, frames), batch_size=8):
    index, present = category_slots(batch["category"], N)
    points = gather_slots(batch["points"], index)[..., : config.num_points, :].float().contiguous()
    images, K = batch["image"], batch["K"]
    truth = F.avg_pool2d(slot_masks(batch["instance_mask"], index, present).float(), 2) >= 0.5
    out0 = {key: v.float() if v.is_floating_point() else v for key, v in model(images, points, K=K).items()}
    splits = [split_frame(images[b], K[b], {key: out0[key][b] for key in ("seg_logits", "offsets", "heatmap_logits")}, int(present[b].sum()))
              for b in range(images.shape[0])]  # fmt: skip
    outs = [out0]
    fg = foreground_mask(out0["seg_logits"], mc.foreground_opening)
    for b, n in (present & ~out0["masks"].flatten(2).any(-1)).nonzero().tolist():  # the objects no candidate stands for
        t, px = truth[b, n], int(truth[b, n].sum())
        where = "occluded" if px == 0 else "in another slot" if (t & out0["masks"][b].any(0)).sum() > px / 2 else "off the foreground" if (t & fg[b]).sum() < px / 2 else "elsewhere"
        unfound[where] = unfound.get(where, 0) + 1
    for accept in args.accept:
        masks = out0["masks"].clone()
        for b, best in enumerate(splits):
            if best is not None and (accept == 0 or best[2] >= np.log(accept)):
                masks[b] = best[0]
                changed[accept] = changed.get(accept, 0) + 1
        out1 = model(images, points, K=K, crops=crop_inputs(images, masks, K, crop_config, repeats=k), masks=masks)
        out1 = {key: v.float() if v.is_floating_point() else v for key, v in out1.items()}
        out1["masks"] = masks
        outs.append(out1)
    first = sum(len(v) for v in rows[variants[0]].get("frame", []))
    for name, out in zip(variants, outs):
        inter = (out["masks"] & truth).flatten(2).sum(-1).float()
        union = (out["masks"] | truth).flatten(2).sum(-1).float()
        ious[name].append((inter / union.clamp_min(1))[present])
        found = out["masks"].flatten(2).any(-1) & present
        found_counts[name][0] += int(found.sum())
        found_counts[name][1] += int(present.sum())
        for key, value in rows_from_outputs(out, batch, N, first).items():
            rows[name].setdefault(key, []).append(value)

print(f"{args.checkpoint} on {args.split} ({len(frames)} frames; frames split, by accept: {changed}; inference fields {args.set or 'as exported'})")
print(f"objects without a candidate as read, by where their pixels are: {unfound}")
print(f"{'masks':<46}{'found':>10}{'IoU':>7}{'t err':>8}" + "".join(f"{c:>16}" for c in CATEGORIES) + f"{'mean ADD / ADD-S':>20}")
for name in variants:
    r = {key: torch.cat(v) for key, v in rows[name].items()}
    aucs = [(metrics.auc(r["add"][r["category"] == c + 1]), metrics.auc(r["adds"][r["category"] == c + 1])) for c in range(N)]
    mean = [sum(a[j] for a in aucs) / N for j in (0, 1)]
    f, n = found_counts[name]
    print(f"{name:<46}{f:>5}/{n:<4}{float(torch.cat(ious[name]).mean()):>7.3f}{100 * r['translation_error'].median():>6.1f}cm"
          + "".join(f"{a:>7.1f} / {s:>5.1f}" for a, s in aucs) + f"{mean[0]:>11.1f} / {mean[1]:>5.1f}")  # fmt: skip
