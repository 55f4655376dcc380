"""Does the object's mesh fix the depth? Each estimated pose moved along its ray to the depth at which the mesh's
silhouette best fits the object's predicted mask (docs/training.md, row R0). Inference-only probe.

For each object the model found, the mesh (the method's input) is posed at the estimate with its translation scaled
by ``s`` (the origin's projection stays where it is) for ``s`` on a grid; the silhouette ``S(s)`` is scored against
the object's predicted mask ``M`` and ``F``, the union of the masks the model gave its category slots (a candidate
it named for no slot counts as background): ``|M \\ S| + mu |S \\ F|``: the mask's pixels the silhouette leaves
uncovered, and the silhouette's pixels on the background (pixels on other objects may be occluded, so they cost
nothing). The grid's ends clamp the fit (the script prints how often). The best ``s`` rescales the
translation; ADD / ADD-S and the median translation error are printed before and after, per category. Research
script, kept as it ran:

    python docs/ladder/silhouette_depth_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --frames 200
"""

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import trimesh

from caret import metrics
from caret.dataset import PoseDataset
from caret.evaluate import load_model, rows_from_outputs
from caret.scenes import pixels_to_mask, silhouette_pixels
from caret.shapes import CATEGORIES
from caret.train import category_slots, gather_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=200)
p.add_argument("--mu", type=float, nargs="+", default=[0.5, 1.0, 2.0])
p.add_argument("--range", type=float, default=0.2, help="s in [1 - range, 1 + range]")
p.add_argument("--steps", type=int, default=21)
p.add_argument("--blend", type=float, nargs="+", default=[1.0, 0.5], help="the fitted scale taken as s ** blend")
p.add_argument("--fit-true-masks", action="store_true", help="fit to the true visible masks (a ceiling of the fit)")
p.add_argument("--set", action="append", default=[])
args = p.parse_args()

torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"), args.set)
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)
meshes: dict[int, trimesh.Trimesh] = {}
scales = np.linspace(1 - args.range, 1 + args.range, args.steps)


def mesh_of(obj_id: int) -> trimesh.Trimesh:
    if obj_id not in meshes:
        mesh = trimesh.load(Path(args.data) / "models" / f"obj_{obj_id:06d}.ply", process=False)
        meshes[obj_id] = trimesh.Trimesh(np.asarray(mesh.vertices) / 1000.0, np.asarray(mesh.faces), process=False)
    return meshes[obj_id]


rows: dict[str, list] = {}
best: dict[float, list] = {mu: [] for mu in args.mu}
first = 0
for batch in loader:
    index, present = category_slots(batch["category"], N)
    points = gather_slots(batch["points"], index)[..., : config.num_points, :].contiguous()
    out = model(batch["image"], points, K=batch["K"])
    r = rows_from_outputs({k: v.float() for k, v in out.items()}, batch, N, first)
    H, W = batch["image"].shape[-2:]
    masks = F.interpolate(out["masks"].float(), size=(H, W), mode="nearest") > 0.5  # (B, N, H, W)
    if args.fit_true_masks:
        masks = slot_masks(batch["instance_mask"], index, present)
    b, n = present.nonzero(as_tuple=True)
    for i in range(len(b)):
        K = batch["K"][b[i]].double().numpy()
        M = masks[b[i], n[i]].numpy()
        fg = masks[b[i]].any(0).numpy()
        T = r["T_est"][i].numpy()
        mesh = mesh_of(int(r["obj_id"][i]))
        V = np.asarray(mesh.vertices) @ T[:3, :3].T
        costs = np.zeros((len(args.mu), len(scales)))
        for j, s in enumerate(scales):
            S = pixels_to_mask(silhouette_pixels(V + s * T[:3, 3], np.asarray(mesh.faces), K, (W, H), subpixels=2), W, H)
            uncovered, background = (M & ~S).sum(), (S & ~fg).sum()
            costs[:, j] = [uncovered + mu * background for mu in args.mu]
        for k, mu in enumerate(args.mu):
            best[mu].append(scales[int(np.argmin(costs[k]))] if M.any() else 1.0)
    for key in ("category", "T_gt", "T_est", "symmetric", "diameter", "found"):
        rows.setdefault(key, []).append(r[key])
    rows.setdefault("points", []).append(gather_slots(batch["points"], index)[b, n].double())
    first += batch["image"].shape[0]

rows = {k: torch.cat(v) for k, v in rows.items()}


def table(T_est: torch.Tensor, name: str) -> None:
    T_gt, pts = rows["T_gt"], rows["points"]
    add, adds = metrics.add(T_est, T_gt, pts), metrics.adds(T_est, T_gt, pts)
    terr = (T_est[:, :3, 3] - T_gt[:, :3, 3]).norm(dim=-1)
    depth = (T_est[:, 2, 3] / T_gt[:, 2, 3] - 1).abs()
    cells, auc_add, auc_adds = [], [], []
    for c, category in enumerate(CATEGORIES, 1):
        sel = rows["category"] == c
        auc_add.append(metrics.auc(add[sel]))  # as caret.evaluate's tables: ADD and ADD-S AUC up to 10 cm
        auc_adds.append(metrics.auc(adds[sel]))
        cells.append(f"{category} {terr[sel].median() * 100:.1f} cm / {depth[sel].median() * 100:.1f}%")
    print(f"{name:<24} ADD {np.mean(auc_add):5.1f}  ADD-S {np.mean(auc_adds):5.1f}  translation / depth error: " + ", ".join(cells))


print(f"{args.checkpoint} on {args.split}, {first} frames, {len(rows['category'])} objects; s in {scales[0]:.2f}..{scales[-1]:.2f}")
table(rows["T_est"], "as estimated")
for mu in args.mu:
    for blend in args.blend:
        s = torch.tensor(best[mu], dtype=torch.float64) ** blend
        T = rows["T_est"].clone()
        T[:, :3, 3] *= s[:, None]
        table(T, f"fit, mu {mu}, s^{blend}")
    print(f"    chosen s: 10/50/90% {np.percentile(best[mu], [10, 50, 90]).round(3).tolist()}, at the grid's ends {np.mean(np.isin(best[mu], scales[[0, -1]])):.0%}")
oracle = rows["T_est"].clone()
oracle[:, :3, 3] *= (rows["T_gt"][:, 2, 3] / rows["T_est"][:, 2, 3])[:, None]
table(oracle, "true depth (ceiling)")
