"""Sweep how a foreground CaRET's foreground is split into candidates, at inference (row F8 of docs/training.md).

Each variant replaces ``model.candidates`` by a copy of :func:`caret.instances.group_instances` with other settings
and reads the first --frames frames of a split twice: as the model runs (``named``: ADD / ADD-S AUC, median
translation) and with each slot given its best-overlapping candidate (``oracle``: the grouping alone). Also printed:
the foreground's pixel precision and recall, the share of slots whose best candidate has IoU > 0.75 / < 0.5 with
the object, of objects split (two candidates each covering >= 20% of it) and of best candidates > 20% on other objects.

Variant keys: ``margin`` (foreground where logit_fg - logit_bg > margin), ``open`` (the opening's side), ``cell``,
``min_votes``, ``nms`` (the peaks' window, cells), ``share`` (keep a candidate's connected components of at least
this share of its largest), ``iters`` with ``merge_px`` (k-means steps on the votes from the peaks, centres closer
than merge_px merged), ``grow`` with ``drop`` (pixels whose vote lies within ``grow`` pixels of a centre seed their
candidates, which then grow through the foreground, each pixel joining the adjacent candidate whose centre its vote
is nearest; ``drop``: pixels no seed reaches join none). Research script, kept as it ran:

    python docs/ladder/grouping_sweep.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --variants '[{}, {"open": 5}]'
"""

import argparse
import json
import types

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset
from caret.evaluate import load_model, rows_from_outputs, summarise
from caret.instances import OFFSET_UNIT, match_to_truth
from caret.models import crop_inputs
from caret.train import category_slots, gather_slots, slot_masks


def fgmask(seg, margin=0.0, open_kernel=3):
    m = ((seg[:, 1] - seg[:, 0]) > margin).float()[:, None]
    if open_kernel > 1:
        pd = open_kernel // 2
        m = F.max_pool2d(-F.max_pool2d(-m, open_kernel, stride=1, padding=pd), open_kernel, stride=1, padding=pd)
    return m[:, 0] > 0.5

def keep_components(masks, share):
    out = masks.clone()
    m = masks.numpy().astype(np.uint8)
    for b in range(m.shape[0]):
        for k in range(m.shape[1]):
            if not m[b, k].any():
                continue
            n, lab, stats, _ = cv2.connectedComponentsWithStats(m[b, k], connectivity=8)
            areas = stats[1:, cv2.CC_STAT_AREA]
            keep = np.zeros(n, bool); keep[1:] = areas >= share * areas.max()
            out[b, k] = torch.from_numpy(keep[lab])
    return out

def group(foreground, offsets, count, cell=4, min_votes=12, nms=3, merge_px=None, share=None, iters=0, grow=None, drop=False):
    B, h, w = foreground.shape
    device = foreground.device
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32), torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    votes = torch.stack((u, v), 0) + offsets.float() * OFFSET_UNIT
    gh, gw = h // cell + 1, w // cell + 1
    cu = (votes[:, 0] / cell).round().long().clamp(0, gw - 1)
    cv = (votes[:, 1] / cell).round().long().clamp(0, gh - 1)
    index = (cv * gw + cu + gh * gw * torch.arange(B, device=device)[:, None, None]).flatten()
    grid = torch.zeros(B * gh * gw, device=device).index_add_(0, index, foreground.flatten().float()).view(B, 1, gh, gw).double()
    votes_near = F.conv2d(grid, torch.ones(1, 1, 3, 3, dtype=grid.dtype), padding=1)
    tent = torch.tensor([1.0, 2.0, 1.0], dtype=grid.dtype)
    smooth = F.conv2d(grid, (tent[:, None] * tent[None, :] / 4)[None, None], padding=1)
    smooth = smooth + torch.arange(gh * gw, dtype=grid.dtype).view(1, 1, gh, gw) * 1e-6
    peaks = (smooth == F.max_pool2d(smooth, nms, stride=1, padding=nms // 2)) & (votes_near >= min_votes)
    score = torch.where(peaks, votes_near, torch.zeros_like(votes_near)).flatten(1)
    top, where = score.topk(min(count, score.shape[1]), dim=1)
    valid = top > 0
    centres = torch.stack(((where % gw).float(), torch.div(where, gw, rounding_mode="floor").float()), -1) * cell
    distance = (votes.flatten(2).transpose(1, 2)[:, :, None] - centres[:, None]).norm(dim=-1)
    distance = torch.where(valid[:, None], distance, torch.full_like(distance, float("inf")))
    closest, nearest = distance.min(-1)
    V = votes.flatten(2).transpose(1, 2)  # (B, hw, 2)
    fgf = foreground.flatten(1).float()  # (B, hw)
    for _ in range(iters):
        onehot = F.one_hot(nearest, centres.shape[1]).float() * fgf[..., None]  # (B, hw, M)
        n = onehot.sum(1)  # (B, M)
        new = torch.einsum("bpm,bpc->bmc", onehot, V) / n[..., None].clamp_min(1)
        centres = torch.where((n > 0)[..., None], new, centres)
        valid = valid & (n > 0)
        if merge_px is not None:
            d = (centres[:, :, None] - centres[:, None]).norm(dim=-1)  # (B, M, M)
            M = centres.shape[1]
            earlier = torch.ones(M, M).triu(1).bool().T  # j < i
            dup = ((d < merge_px) & earlier[None] & valid[:, None, :] & valid[:, :, None]).any(-1)  # a stronger (earlier) centre near
            valid = valid & ~dup
        distance = (V[:, :, None] - centres[:, None]).norm(dim=-1)
        distance = torch.where(valid[:, None], distance, torch.full_like(distance, float("inf")))
        closest, nearest = distance.min(-1)
    if grow is not None:
        M = centres.shape[1]
        dist = distance.transpose(1, 2).reshape(B, M, h, w)
        labels = torch.where(foreground & (closest.view(B, h, w) < grow), nearest.view(B, h, w), torch.full_like(nearest.view(B, h, w), -1))
        for _ in range(256):
            onehot = F.one_hot(labels + 1, M + 1)[..., 1:].permute(0, 3, 1, 2).float()
            adj = F.max_pool2d(onehot, 3, 1, 1) > 0
            cand = foreground & (labels < 0) & adj.any(1)
            if not cand.any():
                break
            pick = torch.where(adj, dist, torch.full_like(dist, float("inf"))).argmin(1)
            labels = torch.where(cand, pick, labels)
        if not drop:
            labels = torch.where(foreground & (labels < 0), nearest.view(B, h, w), labels)
        nearest = torch.where(labels < 0, torch.full_like(labels, M + 5), labels).view(B, h * w)
    masks = (nearest.view(B, h, w)[:, None] == torch.arange(top.shape[1])[None, :, None, None]) & foreground[:, None] & valid[..., None, None]
    if masks.shape[1] < count:
        masks = torch.cat((masks, masks.new_zeros(B, count - masks.shape[1], h, w)), 1)
        valid = torch.cat((valid, valid.new_zeros(B, count - valid.shape[1])), 1)
    if share is not None:
        masks = keep_components(masks, share)
    return masks, valid & masks.flatten(2).any(-1)

p = argparse.ArgumentParser(); p.add_argument("--checkpoint"); p.add_argument("--data"); p.add_argument("--split", default="val_known"); p.add_argument("--frames", type=int, default=96)
p.add_argument("--variants", default='[{}]')
a = p.parse_args()
torch.set_grad_enabled(False)
model, config, _ = load_model(a.checkpoint, torch.device("cpu"))
N = model.config.num_categories
data = PoseDataset(a.data, a.split)
batches = list(torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(a.frames, len(data)))), batch_size=8))
for kw in json.loads(a.variants):
    model.candidates = types.MethodType(lambda self, out, slots: group(fgmask(out["seg_logits"], kw.get("margin", 0.0), kw.get("open", model.config.foreground_opening)), out["offsets"], slots + 2, **{k: v for k, v in kw.items() if k not in ("margin", "open")}), model)
    rows = {"named": {}, "oracle": {}}; ious = []; frag = []; merged = []; prec = []; rec = []; first = 0
    for batch in batches:
        index, present = category_slots(batch["category"], N)
        points = gather_slots(batch["points"], index)[..., : config.num_points, :].contiguous()
        out = model(batch["image"], points, K=batch["K"])
        for k, v in rows_from_outputs({k: v.float() for k, v in out.items()}, batch, N, first).items():
            rows["named"].setdefault(k, []).append(v)
        fs = model.first_stage(batch["image"])[1]
        cand, valid = model.candidates(fs, N)
        truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=cand.shape[-2:], mode="nearest-exact") > 0.5
        masks, matched, _ = match_to_truth(cand & valid[..., None, None], truth, 0.01)
        masks = masks & matched[..., None, None]  # the best-overlapping candidate, or nothing
        crops = crop_inputs(batch["image"], masks, batch["K"], model.config.crop, repeats=model.config.test_rolls)
        o = model(batch["image"], points, K=batch["K"], crops=crops, masks=masks); o["masks"] = masks
        for k, v in rows_from_outputs({k: v.float() for k, v in o.items()}, batch, N, first).items():
            rows["oracle"].setdefault(k, []).append(v)
        b, n = present.nonzero(as_tuple=True)
        ious.append(((masks & truth).flatten(2).sum(-1).float() / (masks | truth).flatten(2).sum(-1).float().clamp_min(1))[b, n])
        # fragmentation: candidates covering >= 20% of a true object; merge: share of the matched candidate on other objects
        cover = torch.einsum("bmhw,bnhw->bnm", (cand & valid[..., None, None]).float(), truth.float()) / truth.flatten(2).sum(-1)[..., None].clamp_min(1)
        frag.append((cover >= 0.2).sum(-1)[b, n])
        anyobj = truth.any(1, keepdim=True)
        other = (masks & anyobj & ~truth).flatten(2).sum(-1).float() / masks.flatten(2).sum(-1).float().clamp_min(1)
        merged.append(other[b, n])
        fgp = fgmask(fs["seg_logits"], kw.get("margin", 0.0), kw.get("open", model.config.foreground_opening))
        onobj = (batch["instance_mask"] >= 0)[:, None].float()
        onobj = F.interpolate(onobj, size=fgp.shape[-2:], mode="nearest-exact")[:, 0] > 0.5
        prec.append((fgp & onobj).sum() / fgp.sum().clamp_min(1)); rec.append((fgp & onobj).sum() / onobj.sum().clamp_min(1))
        first += batch["image"].shape[0]
    print("fg precision", round(float(torch.stack(prec).mean()), 3), "recall", round(float(torch.stack(rec).mean()), 3))
    merged = torch.cat(merged)
    iou = torch.cat(ious); frag = torch.cat(frag)
    res = {}
    for name, r in rows.items():
        s = summarise({k: torch.cat(v) for k, v in r.items()})["all"]
        res[name] = f'{s["add_auc"]:.1f}/{s["adds_auc"]:.1f} t {s["median_translation_cm"]:.1f}'
    print(kw, res, "IoU>0.75", f"{(iou > 0.75).float().mean():.2f}", "<0.5", f"{(iou < 0.5).float().mean():.2f}", "objects split (>=2 cand. cover 20%)", f"{(frag >= 2).float().mean():.2f}", "matched candidate >20% on other objects", f"{(merged > 0.2).float().mean():.2f}", flush=True)
