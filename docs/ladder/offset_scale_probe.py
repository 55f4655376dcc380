"""Probe: the foreground's centre votes lengthened by a factor before they are grouped (docs/training.md, row R2).

The first stage's offsets fall short of the visible centroids they are trained towards (on the first 64 val_known
frames the least-squares slope of predicted on true offsets is 0.83, and 0.61 for pixels 64 image pixels or more
from their centroid: 2 offset units of 16 pixels at H/2), so a large
object's votes spread towards its pixels instead of meeting at one point, and two neighbours' spreads meet. This
multiplies the offsets by each ``--scales`` factor inside ``caret.instances.group_instances`` (inference only), then
reports, per factor, the candidates' fit to the true masks (``candidate_failures.py``'s figures) on the first
``--frames`` frames and, with ``--evaluate``, the whole model's ADD / ADD-S AUC on the split. Research script:

    python docs/ladder/offset_scale_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --scales 1 1.1 1.2 1.3
"""

import argparse

import torch
import torch.nn.functional as F

import caret.models
from caret.dataset import PoseDataset
from caret.evaluate import evaluate_splits, load_model
from caret.instances import centroid_offsets, group_instances, match_to_truth
from caret.train import category_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=64, help="frames for the candidates' figures")
p.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.1, 1.2, 1.3])
p.add_argument("--evaluate", action="store_true", help="also the whole model on all frames of the split")
p.add_argument("--set", action="append", default=[], help="inference fields, as evaluate --set")
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"), args.set)
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)

# the offsets' shortfall: least-squares slope of predicted on true, over the objects' pixels
predicted, true = [], []
for batch in loader:
    out = model.first_stage(batch["image"])[1]
    instance = F.interpolate(batch["instance_mask"][:, None].float(), size=out["offsets"].shape[-2:], mode="nearest-exact")[:, 0].long()
    target, on_object = centroid_offsets(instance)
    predicted.append(out["offsets"].permute(0, 2, 3, 1)[on_object])
    true.append(target.permute(0, 2, 3, 1)[on_object])
predicted, true = torch.cat(predicted), torch.cat(true)
far = true.norm(dim=1) >= 2  # 2 units of OFFSET_UNIT (16 pixels at H/2): 64 image pixels and more from the centroid
slope = lambda s: float((predicted[s] * true[s]).sum() / true[s].square().sum())  # noqa: E731
print(f"{args.checkpoint} on {args.split}, first {len(loader.dataset)} frames: slope of predicted on true offsets "
      f"{slope(slice(None)):.3f} over {len(true)} object pixels, {slope(far):.3f} over the {int(far.sum())} of them 64+ image pixels from their centroid")

print("scale  objects  IoU<0.5  mean best IoU  pixels kept  [ADD / ADD-S AUC on all frames, means over the categories]")
for scale in args.scales:
    caret.models.group_instances = lambda fg, offsets, *a, _s=scale, **k: group_instances(fg, offsets * _s, *a, **k)
    objects, missed, ious, kept, pixels = 0, 0, [], 0, 0
    for batch in loader:
        index, present = category_slots(batch["category"], N)
        out = model.first_stage(batch["image"])[1]
        candidates, valid = model.candidates(out, N)
        candidates = candidates & valid[..., None, None]
        truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=candidates.shape[-2:], mode="nearest-exact") > 0.5
        chosen, matched, _ = match_to_truth(candidates, truth, min_iou=1e-6)
        chosen = chosen & matched[..., None, None]  # the best-overlapping candidate, or nothing (not the truth)
        sizes = truth.flatten(2).sum(-1)
        iou = (chosen & truth).flatten(2).sum(-1) / (chosen | truth).flatten(2).sum(-1).clamp_min(1)
        has = present & (sizes > 0)
        objects += int(has.sum())
        missed += int((iou[has] < 0.5).sum())
        ious.append(iou[has])
        kept += int((chosen & truth).flatten(2).sum(-1)[has].sum())
        pixels += int(sizes[has].sum())
    line = f"{scale:5.2f}  {objects:7d}  {missed:7d}  {float(torch.cat(ious).mean()):13.3f}  {kept / pixels:11.1%}"
    if args.evaluate:
        summary = evaluate_splits(model, config, args.data, [args.split])[0][args.split]
        line += f"  {summary['mean']['add_auc']:.1f} / {summary['mean']['adds_auc']:.1f}"
    print(line, flush=True)
