"""Research probe of docs/training.md: how often do two views far apart in rotation give nearly the same crop?

For the training objects of each category, un-augmented allocentric 32 x 32 crops of the object's mask (its
silhouette) are compared pairwise (IoU), as are the masked grey-level crops (normalised correlation: shading
within the silhouette). Among the pairs that look nearly the same (IoU >= 0.9; correlation >= 0.9), it reports
the share whose allocentric rotations differ by more than 90 degrees (bottle: its symmetry axis by more than 45).

    python docs/ladder/ambiguity.py --data DATASET [--frames 2000] [--per-category 1500]
"""
import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from caret.crop_rotation import CropRotationConfig, rotation_errors_deg  # noqa: E402
from caret.crops import camera_to_crop  # noqa: E402
from caret.ladder import load_objects  # noqa: E402
from caret.shapes import CATEGORIES  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--data", required=True)
p.add_argument("--frames", type=int, default=2000)
p.add_argument("--per-category", type=int, default=1500)
args = p.parse_args()
objects = load_objects(args.data, "train", args.frames)
config = CropRotationConfig(crop_size=32, masked=True, jitter=False, inplane_deg=0)
for c, name in enumerate(CATEGORIES):
    index = (objects.category == c).nonzero()[:, 0][: args.per_category]
    crops, R_crop_cam, _ = objects.crops(index, config)
    R = camera_to_crop(objects.R_cam_obj[index], R_crop_cam).double()
    mask = crops[:, 3].flatten(1).double()
    grey = (crops[:, :3].mean(1).flatten(1).double()) * mask
    grey = grey - (grey.sum(1, keepdim=True) / mask.sum(1, keepdim=True)) * mask
    grey = grey / grey.norm(dim=1, keepdim=True).clamp_min(1e-9)
    inter = mask @ mask.T
    iou = inter / (mask.sum(1)[:, None] + mask.sum(1)[None] - inter)
    corr = grey @ grey.T
    n = len(index)
    i, j = torch.triu_indices(n, n, 1)
    sym = objects.symmetric[index][i]
    axis = objects.axis[index][i]
    angle = rotation_errors_deg(R[i], R[j], sym, axis)
    far = angle > (45 if name == "bottle" else 90)
    same_shape = iou[i, j] >= 0.9
    same_look = same_shape & (corr[i, j] >= 0.9)
    print(f"{name:8s} n={n}: pairs {len(i)}; silhouette IoU>=0.9: {int(same_shape.sum())} pairs, {100 * float(far[same_shape].double().mean()):.1f}% far apart; "
          f"+ shading corr>=0.9: {int(same_look.sum())} pairs, {100 * float(far[same_look].double().mean()):.1f}% far apart; all pairs: {100 * float(far.double().mean()):.1f}% far apart")
