"""Diagnosis: how good are a checkpoint's object masks, per object, and where do its pixels go?

Per annotated object of the first --frames frames of a split: the IoU of the mask the model gives its category
slot (:meth:`caret.models.CaRET.object_masks`, at half the image size: the category's pixels, or with
``segmentation="foreground"`` the foreground split by centre votes and named by the crop classifier) with the true
mask, and the IoU of the boxes around them; then, for a category segmentation, the fraction of each category's
true pixels that the network calls background or each category, and for a foreground one the foreground's IoU.
Research script, kept as it ran; see docs/training.md, rows S.

    python docs/ladder/seg_diagnosis.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split test_known
"""

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset
from caret.decode import boxes_from_masks
from caret.evaluate import load_model
from caret.runtime import autocast
from caret.shapes import CATEGORIES
from caret.train import category_slots

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="test_known")
p.add_argument("--frames", type=int, default=200)
args = p.parse_args()

torch.set_grad_enabled(False)
model, _, _ = load_model(args.checkpoint)
model.eval()
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)


def box_iou(a: list[float], b: list[float]) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]) + 1)
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]) + 1)
    area = lambda r: (r[2] - r[0] + 1) * (r[3] - r[1] + 1)  # noqa: E731
    return w * h / (area(a) + area(b) - w * h)


mask_iou, boxes_iou, foreground_iou = [[] for _ in range(N)], [[] for _ in range(N)], []
where = np.zeros((N, N + 1))  # true category -> predicted class (0 = background), pixel counts
for batch in loader:
    index, present = category_slots(batch["category"], N)
    with autocast("cpu", "auto"):
        out = {k: v.float() for k, v in model.first_stage(batch["image"])[1].items()}
        predicted = model.object_masks(batch["image"], out, batch["K"], N)
    labels = out["seg_logits"].argmax(1)
    owner = F.interpolate(batch["instance_mask"][:, None].float(), size=labels.shape[-2:], mode="nearest")[:, 0].long()
    for b in range(len(predicted)):
        for n in range(N):
            true = (owner[b] == index[b, n]) & present[b, n]
            if not true.any():
                continue
            pred = predicted[b, n]
            mask_iou[n].append(float((pred & true).sum() / (pred | true).sum()))
            pred_box = boxes_from_masks(pred[None, None])[0][0, 0].tolist()
            true_box = boxes_from_masks(true[None, None])[0][0, 0].tolist()
            boxes_iou[n].append(box_iou(pred_box, true_box))
            where[n] += np.bincount(labels[b][true].numpy(), minlength=N + 1)[: N + 1]
        if model.config.segmentation == "foreground":
            truth = owner[b] >= 0
            foreground_iou.append(float((truth & (labels[b] == 1)).sum() / (truth | (labels[b] == 1)).sum()))

print(f"{args.checkpoint} on {args.split}, {len(loader.dataset)} frames")
for n, name in enumerate(CATEGORIES):
    print(f"{name:8s} objects {len(mask_iou[n]):4d}  median mask IoU {np.median(mask_iou[n]):.2f}  median box IoU {np.median(boxes_iou[n]):.2f}")
if foreground_iou:
    print(f"foreground (all objects of a frame) median IoU {np.median(foreground_iou):.2f}")
    print("share of each category's true pixels predicted as: background, foreground")
    classes = ["background", "foreground"]
else:
    print("share of each category's true pixels predicted as: background, " + ", ".join(CATEGORIES))
    classes = ["background", *CATEGORIES]
for n, name in enumerate(CATEGORIES):
    print(f"{name:8s} " + " ".join(f"{v:.2f}" for v in (where[n] / where[n].sum())[: len(classes)]))
