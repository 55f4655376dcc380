"""Probe: which part of the canonical origin's translation costs the ADD-S AUC (docs/training.md, rows B).

With the true canonical origin put in for the predicted one, the shipped model's ADD-S AUC is in the 80s (the
``gt_translation`` figures of ``evaluate``) where it is in the 40s as predicted: the translation is the lever of
ADD-S. This splits the predicted origin's error into its depth (along the camera's z) and its lateral part (the
point the origin projects to), and reads the ADD-S AUC with either part corrected: the depth corrected keeps the
predicted pixel and puts the origin at its true depth along that pixel's ray; the lateral part corrected keeps
the predicted depth and moves the origin onto the true origin's ray. Per category and pooled, for the model's
own masks and (``--true-masks``) the true ones. Research script:

    python docs/ladder/translation_diagnosis.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret \
        --split val_known [--true-masks] [--frames 200]
"""

import argparse

import torch

from caret import metrics
from caret.dataset import PoseDataset
from caret.evaluate import load_model, predict
from caret.geometry import make_transform
from caret.shapes import CATEGORIES

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=None)
p.add_argument("--true-masks", action="store_true")
args = p.parse_args()

model, config, _ = load_model(args.checkpoint, torch.device("cpu"), ["model.zmap_depth=0"])  # the crop's depth as trained (rows B)
data = PoseDataset(args.data, args.split, sizes=None)
rows = predict(model, data, num_points=config.num_points, limit=args.frames, true_masks=args.true_masks)
points = {i: torch.from_numpy(data.store.models[i].points).double() for i in data.store.models}

t_est, t_true = rows["t_cam_canon"], rows["true_t_cam_canon"]  # (R, 3) camera frame, metres
depth_fixed = t_est * (t_true[:, 2] / t_est[:, 2])[:, None]  # the predicted ray, the true depth
lateral_fixed = t_true * (t_est[:, 2] / t_true[:, 2])[:, None]  # the true ray, the predicted depth
R_cam_canon = rows["T_est"][:, :3, :3] @ rows["T_canon_obj"][:, :3, :3].transpose(-1, -2)


def adds_with(t_canon):
    """ADD-S (R,) of the predicted rotation with the canonical origin at ``t_canon``."""
    T = make_transform(R_cam_canon, t_canon) @ rows["T_canon_obj"]
    return torch.stack([metrics.adds(T[i : i + 1], rows["T_gt"][i : i + 1], points[int(rows["obj_id"][i])][None])[0] for i in range(len(T))])


variants = {"as predicted": rows["adds"], "depth true": adds_with(depth_fixed), "ray true": adds_with(lateral_fixed), "origin true": rows["adds_gt_t"]}
error = (t_est - t_true).norm(dim=-1) * 100
depth_error = (t_est[:, 2] - t_true[:, 2]).abs() * 100
relative_depth = (t_est[:, 2] / t_true[:, 2] - 1).abs() * 100
lateral = (lateral_fixed - t_est).norm(dim=-1) * 100  # how far the predicted origin is from the true ray, at its depth
print(f"{args.checkpoint} on {args.split} ({len(error)} objects; crops at the {'true' if args.true_masks else 'predicted'} masks)")
print(f"{'category':<9}{'origin err':>11}{'depth err':>10}{'depth %':>8}{'lateral':>8}" + "".join(f"{k:>14}" for k in variants))
for name, select in [(n, rows["category"] == k + 1) for k, n in enumerate(CATEGORIES)] + [("all", torch.ones_like(error, dtype=torch.bool))]:
    aucs = "".join(f"{metrics.auc(v[select]):>14.1f}" for v in variants.values())
    print(f"{name:<9}{error[select].median():>9.1f}cm{depth_error[select].median():>8.1f}cm{relative_depth[select].median():>7.1f}%{lateral[select].median():>6.1f}cm{aucs}")
