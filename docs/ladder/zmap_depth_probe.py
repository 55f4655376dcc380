"""Probe: the first stage's z-map as the canonical origin's depth, alone or blended with the crop's (row B3).

The crop translation reads the origin's depth from the object's size in a crop cut at the predicted mask, so a
wrong mask gives a wrong depth (docs/training.md, rows B: with the true depth the model's own objects would reach
ADD-S 70 instead of 47). The z-map (thesis eq. 4.7) is dense and does not depend on the mask's box. This reads, for
each slot, the z-map's depth averaged over the slot's predicted mask (the thesis's decoding,
:func:`caret.decode.mean_depth`), moves the crop's origin along its own ray to that depth or to a blend of the two
depths (geometric mean, weight w on the z-map), and reports the median depth errors and the ADD-S AUC per
category. Inference only. Research script:

    python docs/ladder/zmap_depth_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known
"""

import argparse

import torch

from caret import metrics
from caret.dataset import PoseDataset
from caret.decode import mean_depth
from caret.evaluate import load_model, rows_from_outputs
from caret.geometry import make_transform
from caret.shapes import CATEGORIES
from caret.train import category_slots, gather_slots

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=None)
p.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0])
args = p.parse_args()

model, config, _ = load_model(args.checkpoint, torch.device("cpu"), ["model.zmap_depth=0"])  # the crop's depth as trained
data = PoseDataset(args.data, args.split, sizes=None)
N = model.config.num_categories
frames = list(range(len(data) if args.frames is None else min(args.frames, len(data))))
rows, zdepth = {}, []
with torch.no_grad():
    for batch in torch.utils.data.DataLoader(torch.utils.data.Subset(data, frames), batch_size=8):
        index, present = category_slots(batch["category"], N)
        points = gather_slots(batch["points"], index)[..., : config.num_points, :].contiguous()
        out = {k: v.float() for k, v in model(batch["image"], points, K=batch["K"]).items()}
        first = sum(len(v) for v in rows.get("frame", []))
        for key, value in rows_from_outputs(out, batch, N, first).items():
            rows.setdefault(key, []).append(value)
        b, n = present.nonzero(as_tuple=True)
        zdepth.append(mean_depth(out["zmap"], out["masks"])[b, n].double())  # (R,) the z-map over each slot's mask
rows = {k: torch.cat(v) for k, v in rows.items()}
z_map = torch.cat(zdepth)
t_crop, t_true = rows["t_cam_canon"], rows["true_t_cam_canon"]
points = {i: torch.from_numpy(data.store.models[i].points).double() for i in data.store.models}
R_cam_canon = rows["T_est"][:, :3, :3] @ rows["T_canon_obj"][:, :3, :3].transpose(-1, -2)


def adds_with(t_canon):
    T = make_transform(R_cam_canon, t_canon) @ rows["T_canon_obj"]
    return torch.stack([metrics.adds(T[i : i + 1], rows["T_gt"][i : i + 1], points[int(rows["obj_id"][i])][None])[0] for i in range(len(T))])


z_crop, z_true = t_crop[:, 2], t_true[:, 2]
print(f"{args.checkpoint} on {args.split} ({len(z_true)} objects)")
print(f"median |depth error|: crop {100 * (z_crop - z_true).abs().median():.1f} cm, z-map over the mask {100 * (z_map - z_true).abs().median():.1f} cm; "
      f"correlation of their errors {torch.corrcoef(torch.stack((z_crop - z_true, z_map - z_true)))[0, 1]:.2f}")  # fmt: skip
print(f"{'w (z-map)':<10}{'depth err':>10}" + "".join(f"{c:>9}" for c in CATEGORIES) + f"{'mean':>8}")
for w in args.weights:
    z = torch.exp((1 - w) * torch.log(z_crop.clamp_min(1e-3)) + w * torch.log(z_map.clamp_min(1e-3)))
    adds = adds_with(t_crop * (z / z_crop)[:, None])
    aucs = [metrics.auc(adds[rows["category"] == k + 1]) for k in range(N)]
    print(f"{w:<10.2f}{100 * (z - z_true).abs().median():>8.1f}cm" + "".join(f"{a:>9.1f}" for a in aucs) + f"{sum(aucs) / N:>8.1f}")
