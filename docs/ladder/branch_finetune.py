"""Probe: train a trained CaRET's crop branches alone, on crops of stored objects, as the rotation ladder trains.

Inside CaRET the crop branch has seen about as many crops as the ladder's 30-minute run C2 (docs/training.md), but
in steps of 16 frames (every object of a frame, twice), and each step also pays for the first stage. This
continues a checkpoint's rotation, translation and category heads on batches of objects drawn from all training
frames (crops at the true masks, jittered and rolled as in training; the first stage, PointNet and canonical module
frozen), for a wall-clock budget, and measures the branch on a held-out split every ``--eval-every`` seconds:
median rotation error per category (bottle: its axis), median translation error, category accuracy, with the
crops at the true masks (and, with ``--own-masks``, at the model's own candidates). It writes a training checkpoint
(``last.pt``) that ``python -m caret evaluate`` reads.

``--own-masks P`` cuts the crop of each training object that has a candidate of the model's own at that candidate
instead, with probability P (rows B4-B5): the candidates its frozen first stage finds in the un-augmented frame, matched
one to one to the frame's annotated objects (:func:`caret.instances.match_to_truth`: a linear assignment maximising the
summed IoU, at least 0.25; all annotated objects take part, also those under ``--min-visib``, as in ``train``'s
``crop_masks = "matched"``), so the labels stay true; an object left without a candidate keeps its true mask.
Research script:

    python docs/ladder/branch_finetune.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret \
        --seconds 1800 --out runs/branch [--own-masks 0.75]
"""

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from caret.crop_rotation import CropRotationNet, branch_loss, rotation_errors_deg
from caret.crops import camera_to_crop, crop_to_camera, decode_translation, encode_translation, object_extent
from caret.dataset import FrameStore, resize_labels
from caret.decode import boxes_from_masks, scale_boxes
from caret.evaluate import load_model
from caret.geometry import apply_transform, invert_transform, make_transform, rotation_of, translation_of
from caret.instances import match_to_truth
from caret.io import write_json
from caret.ladder import load_objects
from caret.shapes import CATEGORIES
from caret.train import run_logs, save_checkpoint

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--train-split", default="train")
p.add_argument("--eval-split", default="val_known")
p.add_argument("--seconds", type=float, default=1800)
p.add_argument("--batch", type=int, default=64)
p.add_argument("--lr", type=float, default=3e-4)
p.add_argument("--warmup", type=int, default=100)
p.add_argument("--eval-every", type=float, default=300)
p.add_argument("--min-visib", type=float, default=0.1)
p.add_argument("--parts", default="rotation,translation,category", help="which heads learn: rotation (and the category head), translation")
p.add_argument("--own-masks", type=float, default=0.0, help="share of the training crops cut at the model's own (matched) candidates")
p.add_argument("--out", required=True)
args = p.parse_args()
torch.manual_seed(0)

model, config, state = load_model(args.checkpoint, torch.device("cpu"))
net = model.to(memory_format=torch.channels_last)  # about 1.25x on this CPU (fp32)
crop = net.config.crop


def with_translations(objects, split):
    """The objects' ``t_cam_obj`` (O, 3), read in the order :func:`load_objects` keeps them."""
    store = FrameStore(args.data, split)
    t = [store.annotations(int(i))[int(g)].T_cam_obj[:3, 3] for i, g in zip(objects.frame, objects.gt)]
    return torch.tensor(np.stack(t), dtype=torch.float32)


train = load_objects(args.data, args.train_split, 10**9, args.min_visib)
test = load_objects(args.data, args.eval_split, 10**9, args.min_visib)
t_train, t_test = with_translations(train, args.train_split), with_translations(test, args.eval_split)
print(f"{len(train)} training objects, {len(test)} {args.eval_split} objects", flush=True)


@torch.no_grad()
def own_candidates(objects, batch=16):
    """The objects at their own candidates: ``objects`` with ``owners`` (F, H, W) holding the annotation index each
    candidate is matched to (-1 none) and ``boxes`` (O, 4) those candidates', and ``matched`` (O,) bool (False: the
    assignment left the object without a candidate; its box and mask there are empty)."""
    model.eval()
    frames, H, W = objects.owners.shape
    assert H == W, "resize_labels makes square masks: square frames only"
    owners = torch.full_like(objects.owners, -1)
    per_frame_boxes, per_frame_matched = [], []
    A = int(objects.owners.max()) + 1
    for start in range(0, frames, batch):
        f = torch.arange(start, min(start + batch, frames))
        images = (objects.images[f].permute(0, 3, 1, 2).float() / 255).contiguous(memory_format=torch.channels_last)
        candidates, _ = net.candidates(net.first_stage(images)[1], net.config.num_categories)  # (b, N + 2, H/2, W/2)
        w = candidates.shape[-1]
        truth = resize_labels(objects.owners[f].long(), w)[:, None] == torch.arange(A)[None, :, None, None]  # (b, A, w, w)
        masks, matched, _ = match_to_truth(candidates, truth)
        up = F.interpolate(masks.float(), size=(H, W), mode="nearest") > 0.5
        for a in range(A):
            owners[f] = torch.where(up[:, a] & matched[:, a, None, None], torch.tensor(a, dtype=owners.dtype), owners[f])
        per_frame_boxes.append(scale_boxes(boxes_from_masks(masks)[0], W / w))
        per_frame_matched.append(matched)
    boxes, matched = torch.cat(per_frame_boxes), torch.cat(per_frame_matched)  # (F, A, 4), (F, A)
    return dataclasses.replace(objects, owners=owners, boxes=boxes[objects.frame, objects.gt]), matched[objects.frame, objects.gt]


own_summary = {}
if args.own_masks:
    start = time.perf_counter()
    (own_train, matched_train), (own_test, matched_test) = own_candidates(train), own_candidates(test)
    own_summary = {"train_matched": float(matched_train.double().mean()), "test_matched": float(matched_test.double().mean()),
                   "seconds": round(time.perf_counter() - start, 1)}  # fmt: skip
    print(f"own candidates: {own_summary['train_matched'] * 100:.1f}% of the training objects and "
          f"{own_summary['test_matched'] * 100:.1f}% of the {args.eval_split} objects matched ({time.perf_counter() - start:.0f} s)", flush=True)  # fmt: skip


@torch.no_grad()
def canonical(points):
    """Signature (O, F) and T_canon_obj (O, 4, 4) of each object's points (frozen modules)."""
    signature = net.pointnet(points[:, None])[:, 0]
    return signature, net.canonical(signature[:, None])[:, 0]


def targets(objects, t, index, crop_cameras):
    """The branch's targets for objects ``index`` in their crops."""
    R_crop_cam, K_crop = crop_cameras
    points = objects.points[index]
    signature, T_canon_obj = canonical(points)
    T_cam_obj = make_transform(objects.R_cam_obj[index], t[index])
    T_cam_canon = T_cam_obj @ invert_transform(T_canon_obj)
    R_crop_canon = camera_to_crop(rotation_of(T_cam_canon), R_crop_cam)
    axis = (rotation_of(T_canon_obj) @ objects.axis[index][..., None])[..., 0]
    extent = object_extent(points)
    code = encode_translation(translation_of(T_cam_canon), R_crop_cam, K_crop, extent, crop.crop_size)
    return dict(signature=signature, T_canon_obj=T_canon_obj, R_crop_canon=R_crop_canon, canon_points=apply_transform(T_canon_obj, points),
                axis=axis, extent=extent, code=code)  # fmt: skip


@torch.no_grad()
def measure(own=False):
    """The branches on the held-out objects' crops, at the true masks (or, with ``own``, the objects that have a
    candidate of their own, at it: a subset)."""
    source = own_test if own else test
    net.crop_branch.eval(), net.crop_translation.eval()
    R_err, t_err, right = [], [], []
    every = matched_test.nonzero()[:, 0] if own else torch.arange(len(test))
    for start in range(0, len(every), 256):
        index = every[start : start + 256]
        crops, R_crop_cam, K_crop = source.crops(index, crop)
        crops = crops.contiguous(memory_format=torch.channels_last)
        g = targets(test, t_test, index, (R_crop_cam, K_crop))
        out = net.crop_branch(crops, test.category[index], g["signature"])
        R_cam_canon = crop_to_camera(CropRotationNet.best(out), R_crop_cam)
        code = net.crop_translation(crops, test.category[index], g["signature"])
        t_cam_canon = decode_translation(code, R_crop_cam, K_crop, g["extent"], crop.crop_size)
        T_cam_obj = make_transform(R_cam_canon, t_cam_canon) @ g["T_canon_obj"]
        R_err.append(rotation_errors_deg(rotation_of(T_cam_obj), test.R_cam_obj[index], test.symmetric[index], test.axis[index]))
        t_err.append((translation_of(T_cam_obj) - t_test[index]).norm(dim=-1) * 100)
        right.append(out["category_logits"].argmax(-1) == test.category[index])
    net.crop_branch.train(), net.crop_translation.train()
    R_err, t_err, right = torch.cat(R_err), torch.cat(t_err), torch.cat(right)
    row = {}
    for c, name in enumerate(CATEGORIES):
        sel = test.category[every] == c
        if not bool(sel.any()):
            continue
        row[name] = {"rotation": round(float(R_err[sel].median()), 1), "translation_cm": round(float(t_err[sel].median()), 2),
                     "named": round(float(right[sel].double().mean()) * 100, 1)}  # fmt: skip
    return row


parts = set(args.parts.split(","))
params = []
if "rotation" in parts:
    params += list(net.crop_branch.parameters())
if "translation" in parts:
    params += list(net.crop_translation.parameters())
model.eval()  # first stage, PointNet, canonical: frozen, BatchNorm statistics kept
for p_ in model.parameters():
    p_.requires_grad_(False)
for p_ in params:
    p_.requires_grad_(True)
if "rotation" in parts:
    net.crop_branch.train()
if "translation" in parts:
    net.crop_translation.train()
optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=config.weight_decay)
generator = torch.Generator().manual_seed(1)
log, seen, step, last_eval = [], 0, 0, -math.inf
out_dir = Path(args.out)
out_dir.mkdir(parents=True, exist_ok=True)
start = time.perf_counter()
sums = {"rotation": 0.0, "translation": 0.0, "category": 0.0, "n": 0}
while True:
    elapsed = time.perf_counter() - start
    done = elapsed >= args.seconds
    if elapsed - last_eval >= args.eval_every or done:
        last_eval = elapsed
        row = {"seconds": round(elapsed, 1), "samples": seen, "steps": step, **{k: round(v / max(sums["n"], 1), 4) for k, v in sums.items() if k != "n"},
               "test": measure(), **({"test_own": measure(own=True)} if args.own_masks else {})}  # fmt: skip
        sums = {k: 0.0 for k in sums} | {"n": 0}
        log.append(row)
        print(json.dumps(row), flush=True)
        write_json(out_dir / "log.json", {"args": vars(args), "own_candidates": own_summary, "log": log})
        if done:
            break
    lr = args.lr * min(1.0, (step + 1) / args.warmup) * 0.5 * (1 + math.cos(math.pi * min(elapsed / args.seconds, 1.0)))
    for group in optimizer.param_groups:
        group["lr"] = lr
    index = torch.randint(len(train), (args.batch,), generator=generator)
    if args.own_masks:  # the first objects of the batch at the true masks, the rest at their own candidates
        own = matched_train[index] & (torch.rand(args.batch, generator=generator) < args.own_masks)
        true_part, own_part = index[~own], index[own]
        index = torch.cat((true_part, own_part))
        parts_ = ([train.crops(true_part, crop, generator)] if len(true_part) else []) + ([own_train.crops(own_part, crop, generator)] if len(own_part) else [])
        crops, R_crop_cam, K_crop = (torch.cat(x) for x in zip(*parts_))
    else:
        crops, R_crop_cam, K_crop = train.crops(index, crop, generator)
    crops = crops.contiguous(memory_format=torch.channels_last)
    g = targets(train, t_train, index, (R_crop_cam, K_crop))
    category = train.category[index]
    loss = 0.0
    if "rotation" in parts:
        out = net.crop_branch(crops, category, g["signature"])
        rot = branch_loss(net.crop_branch, out, g["R_crop_canon"], g["canon_points"], train.diameter[index], train.symmetric[index], g["axis"])
        cat = F.cross_entropy(out["category_logits"], category)
        loss = loss + rot + cat
        sums["rotation"] += float(rot.detach())
        sums["category"] += float(cat.detach())
    if "translation" in parts:
        code = net.crop_translation(crops, category, g["signature"])
        usable = torch.isfinite(g["code"]).all(-1) & (g["code"][..., :2].abs() <= 1).all(-1)
        tl = (code[usable] - g["code"][usable]).abs().sum(-1).mean() if bool(usable.any()) else code.sum() * 0
        loss = loss + tl
        sums["translation"] += float(tl.detach())
    sums["n"] += 1
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    seen += args.batch
    step += 1

scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
save_checkpoint(out_dir / "last.pt", model, optimizer, scheduler, state["epoch"], config, [], run_logs(state))
print(f"wrote {out_dir / 'last.pt'}; {seen} samples in {time.perf_counter() - start:.0f} s", flush=True)
