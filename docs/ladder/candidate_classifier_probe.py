"""Probe: a classifier trained on the model's own candidates, masked (as today) or seeing their context.

A foreground CaRET names each candidate object with a linear head on its crop branch's encoder, which reads the
candidate's *masked* crop; a fragment or a merge of two objects then hides what would name it (rows F: 36% of
the slots get another object or none). This probe freezes a trained model and trains only a new classifier,
initialised from the model's encoder and head, on the candidates the model finds in the training frames (each
labelled with the true object it stands in for, one candidate per object by a linear assignment on the IoU, or
"no object"), with the training augmentation (jittered boxes, rolls). ``--input masked``: the crop as today (RGB
blacked out outside the candidate, plus its mask). ``--input context``: the unmasked RGB plus the candidate's mask
as the fourth channel. The trained classifier then names the candidates inside the full pipeline
(:func:`caret.instances.assign_slots`, the "no object" class lowering every category) and the script prints the
naming accuracy on test_known's candidates and the mean ADD / ADD-S AUC per split (with the heatmap's vote
beside it for each ``--heat-weights`` value: ``CaretConfig.heat_naming``). ``--seconds 0`` evaluates the model's
own classifier. Research script; see docs/training.md, rows F.

    python docs/ladder/candidate_classifier_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret \
        --input context --seconds 600 --out C.json
"""

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import nn

from caret.crop_rotation import CropEncoder, make_crops
from caret.dataset import PoseDataset
from caret.decode import boxes_from_masks, scale_boxes
from caret.evaluate import evaluate_splits, load_model
from caret.instances import assign_slots, heatmap_scores
from caret.models import crop_inputs
from caret.runtime import autocast
from caret.shapes import CATEGORIES
from caret.train import category_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--input", choices=("masked", "context"), default="masked")
p.add_argument("--seconds", type=float, default=600)
p.add_argument("--train-frames", type=int, default=2000)
p.add_argument("--lr", type=float, default=3e-4)
p.add_argument("--batch", type=int, default=64)
p.add_argument("--heat-weights", nargs="+", type=float, default=[0.0], help="CaretConfig.heat_naming values to evaluate the pipeline with")
p.add_argument("--cache", default=None, help="where the candidates of each split are kept (.pt files; default: beside --out)")
p.add_argument("--save", default=None, help="also write the trained classifier's state_dict here")
p.add_argument("--out", required=True)
args = p.parse_args()
torch.manual_seed(0)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"))
model.eval()
N, crop_config = model.config.num_categories, model.config.crop


@torch.no_grad()
def candidates_of(split: str, frames: int) -> dict[str, torch.Tensor]:
    """Every frame's candidates: ``image`` (F, H, W, 3) uint8, ``owners`` (F, H, W) candidate per pixel (-1 none),
    ``boxes`` (F, M, 4) full-size pixels, ``label`` (F, M) category 0..N-1, N "no object", -1 no candidate,
    ``iou`` (F, M) with the object it stands in for, ``K`` (F, 3, 3)."""
    cache = Path(args.cache or Path(args.out).parent) / f"candidates_{Path(args.checkpoint).stem}_{split}_{frames}.pt"
    if cache.exists():
        return torch.load(cache)
    data = PoseDataset(args.data, split, sizes=None)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(frames, len(data)))), batch_size=8)
    parts: dict[str, list] = {}
    for batch in loader:
        _, out = model.first_stage(batch["image"])
        masks, valid = model.candidates(out, N)  # (B, M, h, w)
        B, M, h, w = masks.shape
        index, present = category_slots(batch["category"], N)
        truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=(h, w), mode="nearest-exact") > 0.5
        inter = torch.einsum("bmhw,bnhw->bmn", masks.float(), truth.float())
        iou = inter / (masks.flatten(2).sum(-1)[..., None] + truth.flatten(2).sum(-1)[:, None] - inter).clamp_min(1)  # (B, M, N)
        label = torch.where(valid, N, -1)
        best = torch.zeros(B, M)
        for b in range(B):
            rows, cols = linear_sum_assignment(-iou[b].numpy())
            good = iou[b, rows, cols] >= 0.25
            label[b, rows[good]] = torch.from_numpy(cols[good])
            best[b, rows] = iou[b, rows, cols].float()
        owners = (masks * torch.arange(1, M + 1)[:, None, None]).amax(1) - 1  # candidates are disjoint
        H, W = batch["image"].shape[-2:]
        boxes, _ = boxes_from_masks(masks)
        parts.setdefault("image", []).append((batch["image"].permute(0, 2, 3, 1) * 255).round().to(torch.uint8))
        parts.setdefault("owners", []).append(F.interpolate(owners[:, None].float(), size=(H, W), mode="nearest")[:, 0].to(torch.int8))
        parts.setdefault("boxes", []).append(scale_boxes(boxes, W / w))
        parts.setdefault("label", []).append(label)
        parts.setdefault("iou", []).append(best)
        parts.setdefault("K", []).append(batch["K"])
    result = {k: torch.cat(v) for k, v in parts.items()}
    torch.save(result, cache)
    return result


def crops_of(store: dict, frame: torch.Tensor, cand: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """The classifier's input for candidates ``cand`` of frames ``frame`` (B,): (B, 4, S, S)."""
    local, inverse = frame.unique(return_inverse=True)
    images, owners = store["image"][local], store["owners"][local].long()
    boxes, K = store["boxes"][frame, cand], store["K"][frame]
    state = generator.get_state() if generator is not None else None
    masked, _, _ = make_crops(images, owners, inverse, cand, boxes, K, crop_config, generator)
    if args.input == "masked":
        return masked
    if generator is not None:
        generator.set_state(state)  # the same boxes and rolls
    rgb, _, _ = make_crops(images, owners, inverse, cand, boxes, K, replace(crop_config, masked=False), generator)
    return torch.cat((rgb, masked[:, 3:]), 1)


classifier = nn.Sequential(CropEncoder(crop_config), nn.Linear(crop_config.hidden, N + 1))
classifier[0].load_state_dict(model.crop_branch.encoder.state_dict())
with torch.no_grad():
    head = model.crop_branch.classifier
    classifier[1].weight.zero_(), classifier[1].bias.zero_()
    classifier[1].weight[: head.out_features] = head.weight
    classifier[1].bias[: head.out_features] = head.bias
    if head.out_features == N:  # no "no object" row yet: it starts unlikely (untrained, it never counts)
        classifier[1].bias[N] = -3.0 if args.seconds > 0 else -1e4
classifier = classifier.to(memory_format=torch.channels_last)

train = candidates_of("train", args.train_frames) if args.seconds > 0 else None
test = candidates_of("test_known", 10**9)


@torch.no_grad()
def naming_accuracy() -> dict[str, float]:
    classifier.eval()
    frame, cand = (test["label"] >= 0).nonzero(as_tuple=True)
    predicted = torch.cat([classifier(crops_of(test, frame[s:s + 256], cand[s:s + 256], None)).argmax(-1) for s in range(0, len(frame), 256)])
    truth = test["label"][frame, cand]
    return {name: round(float((predicted == truth)[truth == c].float().mean()), 3) for c, name in enumerate([*CATEGORIES, "none"])}


log = [{"seconds": 0, "steps": 0, "test_known_naming": naming_accuracy()}]
print(json.dumps(log[-1]), flush=True)
if args.seconds > 0:
    optimizer = torch.optim.AdamW(classifier.parameters(), lr=args.lr, weight_decay=1e-4)
    frames, cands = (train["label"] >= 0).nonzero(as_tuple=True)
    generator = torch.Generator().manual_seed(1)
    start, step, losses = time.perf_counter(), 0, []
    classifier.train()
    while (elapsed := time.perf_counter() - start) < args.seconds:
        for g in optimizer.param_groups:  # warm-up, then cosine over the budget
            g["lr"] = args.lr * min(1.0, (step + 1) / 50) * 0.5 * (1 + math.cos(math.pi * elapsed / args.seconds))
        pick = torch.randint(len(frames), (args.batch,), generator=generator)
        x = crops_of(train, frames[pick], cands[pick], generator).contiguous(memory_format=torch.channels_last)
        with autocast("cpu", "auto"):
            loss = F.cross_entropy(classifier(x).float(), train["label"][frames[pick], cands[pick]])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        step += 1
        if step % 100 == 0:
            print(f"step {step} {elapsed:.0f} s loss {np.mean(losses[-100:]):.3f}", flush=True)
    log.append({"seconds": round(elapsed), "steps": step, "crops": step * args.batch, "loss": round(float(np.mean(losses[-100:])), 3),
                "test_known_naming": naming_accuracy()})  # fmt: skip
    print(json.dumps(log[-1]), flush=True)
classifier.eval()
if args.save:
    torch.save(classifier.state_dict(), args.save)


@torch.no_grad()
def object_masks(images, out, K, slots):  # CaRET.object_masks with the probe's classifier
    candidates, valid = model.candidates(out, slots)
    patches = crop_inputs(images, candidates, K, crop_config)[0]  # (B, M, 4, S, S) masked
    if args.input == "context":
        rgb = crop_inputs(images, candidates, K, replace(crop_config, masked=False))[0]
        patches = torch.cat((rgb, patches[:, :, 3:]), 2)
    logits = classifier(patches.flatten(0, 1)).unflatten(0, patches.shape[:2])  # (B, M, N + 1)
    extra = heat_weight * heatmap_scores(out["heatmap_logits"], candidates) if heat_weight else None
    index, found = assign_slots(logits, valid, slots, extra)
    return candidates.gather(1, index[..., None, None].expand(-1, -1, *candidates.shape[-2:])) & found[..., None, None]


torch.set_grad_enabled(False)
model.object_masks = object_masks
evaluation = {}
for heat_weight in args.heat_weights:
    summaries, _ = evaluate_splits(model, config, args.data, ["test_known", "test"])
    evaluation[str(heat_weight)] = {split: {k: round(v, 2) for k, v in s["mean"].items() if k in ("add_auc", "adds_auc")} for split, s in summaries.items()}
    print(f"heat_naming {heat_weight}:", json.dumps(evaluation[str(heat_weight)]), flush=True)
json.dump({"args": vars(args), "log": log, "evaluation": evaluation}, open(args.out, "w"), indent=1)
