"""Probe: the objects' masks grouped again by the silhouettes of their first poses (inference only, row R5).

The first stage's candidates lose most of their points where two touching objects' votes fuse, or a large object's
votes split (docs/training.md, row B12's diagnosis: 8 of the 12 points between the model's own masks and the true
ones are pixels of an object given to another candidate). Row N4 cut each object again at the box of its own first
pose and gained nothing: where an object's mask is wrong its pose is wrong too. Here the *other* objects' poses
speak: every found slot's mesh (the method's input) is posed at its first estimate and its silhouette drawn at the
masks' resolution (H/2), and each foreground pixel goes to a slot whose silhouette (grown by ``--grow`` pixels)
covers it, the nearest such object first (``--rule front``), or only when the slot that holds it now does not
cover it itself (``--rule keep``); pixels no silhouette covers stay where they were. Then the crops are cut at the
new masks and the branches read once more (``--passes`` times). Reports ADD / ADD-S AUC per category, the median
translation error and the masks' mean IoU with the true visible masks after each pass. Research script:

    python docs/ladder/pose_regroup_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --frames 64
"""

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import trimesh

from caret import metrics
from caret.dataset import PoseDataset
from caret.decode import decode
from caret.evaluate import load_model, rows_from_outputs
from caret.instances import foreground_mask
from caret.models import crop_inputs
from caret.scenes import pixels_to_mask, silhouette_pixels
from caret.shapes import CATEGORIES
from caret.train import category_slots, gather_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=None)
p.add_argument("--passes", type=int, default=1)
p.add_argument("--rule", nargs="+", default=["front", "keep"], choices=["front", "keep"])
p.add_argument("--grow", type=int, nargs="+", default=[0], help="silhouettes dilated by this many pixels (H/2)")
p.add_argument("--true-poses", action="store_true", help="also the silhouettes at the true poses (the rule's ceiling)")
p.add_argument("--set", action="append", default=[], help="inference fields, as evaluate --set")
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"), args.set)
crop_config, k, N = model.config.crop, model.config.test_rolls, model.config.num_categories
data = PoseDataset(args.data, args.split, sizes=None)
frames = list(range(len(data) if args.frames is None else min(args.frames, len(data))))
meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def mesh_of(obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices in metres and (F, 3) faces of a stored model."""
    if obj_id not in meshes:
        mesh = trimesh.load(Path(args.data) / "models" / f"obj_{obj_id:06d}.ply", process=False)
        meshes[obj_id] = np.asarray(mesh.vertices) / 1000.0, np.asarray(mesh.faces)
    return meshes[obj_id]


def silhouettes(T_est: torch.Tensor, obj_id: torch.Tensor, use: torch.Tensor, K: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(B, N, H/2, W/2) bool: each used slot's mesh posed at ``T_est`` (B, N, 4, 4), drawn at H and pooled to H/2."""
    B = T_est.shape[0]
    out = torch.zeros(B, N, H, W)
    for b, n in use.nonzero().tolist():
        V, faces = mesh_of(int(obj_id[b, n]))
        T = T_est[b, n].double().numpy()
        out[b, n] = torch.from_numpy(pixels_to_mask(silhouette_pixels(V @ T[:3, :3].T + T[:3, 3], faces, K[b].double().numpy(), (W, H), subpixels=2), W, H))
    return F.avg_pool2d(out, 2) >= 0.5


def regroup(masks: torch.Tensor, fg: torch.Tensor, sil: torch.Tensor, depth: torch.Tensor, rule: str, grow: int) -> torch.Tensor:
    """New slot masks (B, N, h, w) from the old ``masks``, the foreground ``fg`` (B, h, w), the silhouettes ``sil``
    (B, N, h, w) and each slot's depth (B, N), by ``rule`` (see the module's docstring)."""
    if grow:
        sil = F.max_pool2d(sil.float(), 2 * grow + 1, stride=1, padding=grow) > 0.5
    owner = torch.where(masks.any(1), masks.float().argmax(1), -1)  # (B, h, w) the slot holding each pixel now
    order = torch.where(sil, depth[..., None, None], torch.full_like(sil, float("inf"), dtype=depth.dtype))  # (B, N, h, w)
    nearest_depth, nearest = order.min(1)  # the nearest covering slot
    covered = torch.isfinite(nearest_depth) & fg
    if rule == "keep":  # a pixel its own slot's silhouette covers stays
        own = sil.gather(1, owner.clamp_min(0)[:, None])[:, 0] & (owner >= 0)
        covered = covered & ~own
    new_owner = torch.where(covered, nearest, owner)
    return (new_owner[:, None] == torch.arange(N)[None, :, None, None]) & (new_owner >= 0)[:, None]


def mean_iou(masks: torch.Tensor, truth: torch.Tensor, present: torch.Tensor) -> float:
    truth = F.avg_pool2d(truth.float(), 2) >= 0.5
    inter = (masks & truth).flatten(2).sum(-1).float()
    union = (masks | truth).flatten(2).sum(-1).float()
    return float((inter / union.clamp_min(1))[present].mean())


variants = ["as the model reads it"] + [f"{rule}, grow {g}, pass {i + 1}" for rule in args.rule for g in args.grow for i in range(args.passes)]
variants += [f"{rule}, true poses" for rule in args.rule] if args.true_poses else []
rows = {v: {} for v in variants}
ious = {v: [] for v in variants}
for batch in torch.utils.data.DataLoader(torch.utils.data.Subset(data, frames), batch_size=8):
    index, present = category_slots(batch["category"], N)
    points = gather_slots(batch["points"], index)[..., : config.num_points, :].float().contiguous()
    obj_id = gather_slots(batch["obj_id"], index)
    images, K = batch["image"], batch["K"]
    H, W = images.shape[-2:]
    truth = slot_masks(batch["instance_mask"], index, present)
    out0 = {key: v.float() if v.is_floating_point() else v for key, v in model(images, points, K=K).items()}
    fg = foreground_mask(out0["seg_logits"], model.config.foreground_opening)
    first = sum(len(v) for v in rows[variants[0]].get("frame", []))
    outs = {variants[0]: out0}
    for rule in args.rule:
        for grow in args.grow:
            out = out0
            for i in range(args.passes):
                found = out["masks"].flatten(2).any(-1) & present
                T_est = decode(out, K, (H, W))["T_cam_obj"]
                sil = silhouettes(T_est, obj_id, found, K, H, W)
                masks = regroup(out["masks"], fg, sil, T_est[..., 2, 3], rule, grow)
                out = model(images, points, K=K, crops=crop_inputs(images, masks, K, crop_config, repeats=k), masks=masks)
                out = {key: v.float() if v.is_floating_point() else v for key, v in out.items()}
                out["masks"] = masks
                outs[f"{rule}, grow {grow}, pass {i + 1}"] = out
        if args.true_poses:
            T_gt = gather_slots(batch["T_cam_obj"], index).float()
            masks = regroup(out0["masks"], fg, silhouettes(T_gt, obj_id, present, K, H, W), T_gt[..., 2, 3], rule, 0)
            out = model(images, points, K=K, crops=crop_inputs(images, masks, K, crop_config, repeats=k), masks=masks)
            out = {key: v.float() if v.is_floating_point() else v for key, v in out.items()}
            out["masks"] = masks
            outs[f"{rule}, true poses"] = out
    for name, out in outs.items():
        ious[name].append(mean_iou(out["masks"], truth, present))
        for key, value in rows_from_outputs(out, batch, N, first).items():
            rows[name].setdefault(key, []).append(value)

print(f"{args.checkpoint} on {args.split} ({len(frames)} frames; inference fields {args.set or 'as exported'})")
print(f"{'masks':<28}{'IoU':>6}{'t err':>8}" + "".join(f"{c:>16}" for c in CATEGORIES) + f"{'mean ADD / ADD-S':>20}")
for name in variants:
    r = {key: torch.cat(v) for key, v in rows[name].items()}
    aucs = [(metrics.auc(r["add"][r["category"] == c + 1]), metrics.auc(r["adds"][r["category"] == c + 1])) for c in range(N)]
    mean = [sum(a[j] for a in aucs) / N for j in (0, 1)]
    print(f"{name:<28}{np.mean(ious[name]):>6.3f}{100 * r['translation_error'].median():>6.1f}cm"
          + "".join(f"{a:>7.1f} / {s:>5.1f}" for a, s in aucs) + f"{mean[0]:>11.1f} / {mean[1]:>5.1f}")  # fmt: skip
