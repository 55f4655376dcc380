"""Probe: each object's crops cut again at the box of its predicted pose (inference only, row N4).

The crop branches cut each object at the box of its predicted mask, so a mask that misses part of the object (its
pixels given to another candidate) or takes in a neighbour gives a crop of the wrong scale and place, and the crop's
depth (``log rho``, relative to the crop's scale) follows the box's error (docs/training.md, rows B and N3: with the
true depth ADD-S would be 80 instead of 62). The object's mesh is known, so a first pose gives a second box that
does not rest on the mask: the box around the projection of the posed mesh points. This reads every frame once as
the model does, then cuts each slot's crops again at that box (the mask channel still the candidate's), reads the
branches once more, and repeats ``--passes`` times; it reports the ADD / ADD-S AUC per category after each pass,
with the box from the pose alone or the union of it and the mask's box. Research script:

    python docs/ladder/recrop_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known
"""

import argparse

import torch

from caret import metrics
from caret.dataset import PoseDataset
from caret.decode import boxes_from_masks, scale_boxes
from caret.evaluate import load_model, rows_from_outputs
from caret.geometry import apply_transform, make_transform, project
from caret.models import crop_inputs
from caret.shapes import CATEGORIES
from caret.train import category_slots, gather_slots

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=None)
p.add_argument("--passes", type=int, default=2, help="crops cut again this many times")
p.add_argument("--set", action="append", default=[], help="inference fields, as evaluate --set")
args = p.parse_args()

model, config, _ = load_model(args.checkpoint, torch.device("cpu"), args.set)
crop_config, k = model.config.crop, model.config.test_rolls
data = PoseDataset(args.data, args.split, sizes=None)
N = model.config.num_categories
frames = list(range(len(data) if args.frames is None else min(args.frames, len(data))))


def pose_boxes(out, points, K):
    """(B, N, 4) inclusive pixel boxes around the projected points of each slot's predicted pose."""
    T_cam_obj = make_transform(out["R_cam_canon"].float(), out["t_cam_canon"].float()) @ out["T_canon_obj"].float()
    uv = project(apply_transform(T_cam_obj, points), K[:, None])  # (B, N, P, 2)
    return torch.cat((uv.amin(2), uv.amax(2)), -1)


variants = ["as the model reads it"] + [f"{box} box, pass {i + 1}" for box in ("pose", "union") for i in range(args.passes)]
rows = {v: {} for v in variants}
with torch.no_grad():
    for batch in torch.utils.data.DataLoader(torch.utils.data.Subset(data, frames), batch_size=8):
        index, present = category_slots(batch["category"], N)
        all_points = gather_slots(batch["points"], index).float()  # (B, N, P, 3) object frame
        points = all_points[..., : config.num_points, :].contiguous()
        images, K = batch["image"], batch["K"]
        first_out = {key: v.float() if v.is_floating_point() else v for key, v in model(images, points, K=K).items()}
        masks = first_out["masks"]
        mask_boxes, found = boxes_from_masks(masks)
        mask_boxes = scale_boxes(mask_boxes, images.shape[-1] / masks.shape[-1])
        first = sum(len(v) for v in rows[variants[0]].get("frame", []))
        outs = {variants[0]: first_out}
        for box in ("pose", "union"):
            out = first_out
            for i in range(args.passes):
                boxes = pose_boxes(out, all_points, K)
                if box == "union":
                    boxes = torch.cat((torch.minimum(boxes[..., :2], mask_boxes[..., :2]), torch.maximum(boxes[..., 2:], mask_boxes[..., 2:])), -1)
                boxes = torch.where(found[..., None], boxes, mask_boxes)  # no object found: the crop as before
                out = model(images, points, K=K, crops=crop_inputs(images, masks, K, crop_config, repeats=k, boxes=boxes), masks=masks)
                out = {key: v.float() if v.is_floating_point() else v for key, v in out.items()}
                out["masks"] = masks
                outs[f"{box} box, pass {i + 1}"] = out
        for name, out in outs.items():
            for key, value in rows_from_outputs(out, batch, N, first).items():
                rows[name].setdefault(key, []).append(value)

print(f"{args.checkpoint} on {args.split} ({len(frames)} frames; inference fields {args.set or 'as exported'})")
print(f"{'crops cut at':<24}{'depth err':>10}{'t err':>8}" + "".join(f"{c:>16}" for c in CATEGORIES) + f"{'mean ADD / ADD-S':>20}")
for name in variants:
    r = {key: torch.cat(v) for key, v in rows[name].items()}
    aucs = [(metrics.auc(r["add"][r["category"] == c + 1]), metrics.auc(r["adds"][r["category"] == c + 1])) for c in range(N)]
    depth = (r["T_est"][:, 2, 3] - r["T_gt"][:, 2, 3]).abs().median() * 100
    mean = [sum(a[j] for a in aucs) / N for j in (0, 1)]
    print(f"{name:<24}{depth:>8.1f}cm{100 * r['translation_error'].median():>6.1f}cm" + "".join(f"{a:>7.1f} / {s:>5.1f}" for a, s in aucs)
          + f"{mean[0]:>11.1f} / {mean[1]:>5.1f}")  # fmt: skip
