"""How much the crop translation's mask head mends the objects' masks (row R10 of docs/training.md).

The first --frames frames of a split are read twice by the same weights, with ``model.refine_masks`` off and on;
for every annotated object of each frame the mask its category slot gets is compared with the true visible mask
at the masks' resolution (H/2): the mean and median IoU, and the share of objects under IoU 0.5. Research script,
kept as it ran:

    python docs/ladder/mask_refine_probe.py --checkpoint runs/R10/last.pt --data data/caret --split val_known --frames 64
"""

import argparse

import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset
from caret.evaluate import load_model
from caret.train import category_slots, gather_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=64)
args = p.parse_args()

torch.set_grad_enabled(False)
data = PoseDataset(args.data, args.split)
subset = torch.utils.data.Subset(data, range(min(args.frames, len(data))))
results = {}
for refine in ("false", "true"):
    model, config, _ = load_model(args.checkpoint, torch.device("cpu"), [f"model.refine_masks={refine}"])
    N = model.config.num_categories
    ious = []
    for batch in torch.utils.data.DataLoader(subset, batch_size=8):
        index, present = category_slots(batch["category"], N)
        points = gather_slots(batch["points"], index)[..., : config.num_points, :].contiguous()
        masks = model(batch["image"], points, K=batch["K"])["masks"]
        truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=masks.shape[-2:], mode="nearest-exact") > 0.5
        iou = (masks & truth).flatten(2).sum(-1) / (masks | truth).flatten(2).sum(-1).clamp_min(1)
        ious.append(iou[present])
    iou = torch.cat(ious).double()
    print(f"refine_masks={refine}: {len(iou)} objects, IoU mean {iou.mean():.3f}, median {iou.median():.3f}, "
          f"under 0.5 {(iou < 0.5).double().mean() * 100:.1f}%", flush=True)
    results[refine] = iou
change = results["true"] - results["false"]
print(f"per object: IoU up by more than 0.05 for {int((change > 0.05).sum())}, down by more than 0.05 for {int((change < -0.05).sum())}")
for low, high in ((0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 0.9), (0.9, 1.01)):
    sel = (results["false"] >= low) & (results["false"] < high)
    if bool(sel.any()):
        print(f"  first IoU {low:.2f}-{high:.2f}: {int(sel.sum())} objects, IoU {results['false'][sel].mean():.3f} -> {results['true'][sel].mean():.3f}")
