"""Where a foreground CaRET loses its ADD-S between its own objects and the true masks (row F8 of docs/training.md).

The same weights read the first --frames frames of a split with the crops cut at masks that are each a step closer
to the truth, so the differences apportion the gap:

* ``named``: the model as it runs (its candidates, named by the crop classifier and the heatmap);
* ``oracle naming``: its own candidates, each slot given the one that overlaps its object most (a linear assignment
  on the IoU), so only the naming is corrected;
* ``- stray``: that candidate less its pixels on no annotated object (false foreground: distractors, shadows);
* ``- merged``: less its pixels on other objects too (the candidate within its own object);
* ``foreground & truth``: the predicted foreground within the object's true mask (its pixels that the grouping gave
  to other candidates come back);
* ``true``: the true mask at the candidates' resolution.

``--first-stage-from OTHER`` reads with OTHER's first stage (backbone, segmentation, offset, z-map and heatmap
heads) and --checkpoint's everything else (rows F8a / F8b: a fine-tuned first stage under the shipped pose branches).
Research script, kept as it ran:

    python docs/ladder/candidate_diagnosis.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --frames 96
"""

import argparse

import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset
from caret.evaluate import load_model, rows_from_outputs, summarise
from caret.instances import foreground_mask, match_to_truth
from caret.models import crop_inputs
from caret.train import category_slots, gather_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=96)
p.add_argument("--first-stage-from", default=None)
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"))
if args.first_stage_from:
    other = load_model(args.first_stage_from, torch.device("cpu"))[0]
    for name in ("backbone", "seg_head", "offset_head", "z_head", "heat_head"):
        getattr(model, name).load_state_dict(getattr(other, name).state_dict())
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)
names = ("named", "oracle naming", "- stray", "- merged", "foreground & truth", "true")
rows: dict[str, dict[str, list]] = {name: {} for name in names}
ious, first = [], 0
for batch in loader:
    index, present = category_slots(batch["category"], N)
    points = gather_slots(batch["points"], index)[..., : config.num_points, :].contiguous()
    out = model.first_stage(batch["image"])[1]
    candidates, valid = model.candidates(out, N)
    truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=candidates.shape[-2:], mode="nearest-exact") > 0.5
    chosen, matched, _ = match_to_truth(candidates & valid[..., None, None], truth, min_iou=1e-6)
    chosen = chosen & matched[..., None, None]  # the best-overlapping candidate, or nothing (not the truth)
    on_objects = truth.any(1, keepdim=True)
    masks = {"oracle naming": chosen, "- stray": chosen & on_objects, "- merged": chosen & truth,
             "foreground & truth": truth & foreground_mask(out["seg_logits"], model.config.foreground_opening)[:, None], "true": truth}  # fmt: skip
    b, n = present.nonzero(as_tuple=True)
    ious.append(((chosen & truth).flatten(2).sum(-1) / (chosen | truth).flatten(2).sum(-1).clamp_min(1))[b, n])
    for name in names:
        if name == "named":
            outputs = model(batch["image"], points, K=batch["K"])
        else:
            crops = crop_inputs(batch["image"], masks[name], batch["K"], model.config.crop, repeats=model.config.test_rolls)
            outputs = {**model(batch["image"], points, K=batch["K"], crops=crops, masks=masks[name]), "masks": masks[name]}
        for key, value in rows_from_outputs({k: v.float() for k, v in outputs.items()}, batch, N, first).items():
            rows[name].setdefault(key, []).append(value)
    first += batch["image"].shape[0]

print(f"{args.checkpoint}" + (f" with the first stage of {args.first_stage_from}" if args.first_stage_from else "") + f" on {args.split}, {first} frames")
for name in names:
    figures = summarise({k: torch.cat(v) for k, v in rows[name].items()})
    a = figures["all"]
    rotations = " / ".join(f"{figures['categories'][c]['median_rotation_deg']:.1f}" for c in ("drill", "camera", "sprayer"))
    print(f"{name:<20} ADD {a['add_auc']:5.1f}  ADD-S {a['adds_auc']:5.1f}  translation {a['median_translation_cm']:5.1f} cm  "
          f"rotation drill / camera / sprayer {rotations}")  # fmt: skip
iou = torch.cat(ious)
print("IoU of each slot's best-overlapping candidate with its object:",
      ", ".join(f"{lo}-{hi}: {((iou >= lo) & (iou < hi)).float().mean():.0%}" for lo, hi in ((0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 0.9), (0.9, 1.01))))  # fmt: skip
