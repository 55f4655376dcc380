"""Inference-only probe: name the candidates by how well each category's predicted pose explains them.

A foreground CaRET names its candidates with the crop classifier alone (:func:`caret.instances.assign_slots` on
its log-probabilities). Here every (candidate, category) pair is also verified: the pose branches of category
``n`` read candidate ``m``'s crop, slot ``n``'s surface points are posed there and splatted into a silhouette
at the mask's resolution (H/2), and the silhouette's IoU with the candidate's mask is added to the score,
``log p(n | m) + weight * IoU``, before the same linear assignment. ``--heat`` adds instead the per-category
origin heatmap's largest log-probability inside the candidate (a second category cue from the first stage).
Prints the mean ADD / ADD-S AUC per split for each weight. Research script; see docs/training.md, rows F.

    python docs/ladder/verify_probe.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --weights 0 2 4 --out V.json
"""

import argparse
import json

import torch
import torch.nn.functional as F

from caret.crop_rotation import CropRotationNet
from caret.crops import crop_to_camera, decode_translation, object_extent
from caret.decode import compose_pose
from caret.evaluate import evaluate_splits, load_model
from caret.geometry import project
from caret.instances import assign_slots, heatmap_scores
from caret.models import crop_inputs
from caret.runtime import evaluating

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--splits", nargs="+", default=["test_known", "test"])
p.add_argument("--weights", nargs="+", type=float, default=[0.0, 2.0, 4.0], help="weight of the cue; 0 = the classifier alone")
p.add_argument("--heat", action="store_true", help="the cue is the origin heatmap inside the candidate, not the silhouette IoU")
p.add_argument("--heat-mode", choices=("max", "mass"), default="max",
               help="max: the largest log-probability of the heatmap inside the candidate; mass: the log of the share of "
               "the category's heatmap (a softmax over the image) inside it")
p.add_argument("--dilate", type=int, default=3, help="side of the square that closes the splatted points, pixels")
p.add_argument("--limit", type=int, default=None)
p.add_argument("--out", required=True)
args = p.parse_args()


def silhouettes(points, T_cam_obj, K, size, dilate):
    """Posed points (..., P, 3) splatted into (..., h, w) bool masks at ``size = (h, w)`` (K of the full image, 2x)."""
    h, w = size
    cam = points @ T_cam_obj[..., :3, :3].transpose(-1, -2) + T_cam_obj[..., None, :3, 3]
    uv = project(cam, K) / 2 - 0.25  # half-size pixel centres: (u + 0.5) / 2 - 0.5
    u, v = uv[..., 0].round().long(), uv[..., 1].round().long()
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (cam[..., 2] > 0)
    flat = torch.zeros(*cam.shape[:-2], h * w)
    flat.scatter_(-1, (v.clamp(0, h - 1) * w + u.clamp(0, w - 1)), inside.float())
    masks = flat.view(-1, 1, h, w)
    masks = F.max_pool2d(masks, dilate, 1, dilate // 2)
    return masks.view(*cam.shape[:-2], h, w) > 0


def verified_masks(model, images, out, K, points, weight):
    """CaRET.object_masks with each (candidate, category) score raised by ``weight`` times its verification cue."""
    N = points.shape[1]
    candidates, valid = model.candidates(out, N)  # (B, M, h, w), (B, M)
    B, M, h, w = candidates.shape
    patches, R_crop_cam, K_crop = crop_inputs(images, candidates, K, model.config.crop)  # (B, M, ...)
    flat = patches.flatten(0, 1)
    with evaluating(model.crop_branch):
        logits = model.crop_branch.classify(flat).unflatten(0, (B, M))  # (B, M, N)
    cue = torch.zeros(B, M, N)
    if weight and args.heat and args.heat_mode == "max":
        cue = heatmap_scores(out["heatmap_logits"], candidates)  # what CaretConfig.heat_naming uses
    elif weight and args.heat:
        heat = out["heatmap_logits"].float()  # (B, N, H/8, W/8)
        small = F.adaptive_max_pool2d(candidates.float().flatten(0, 1)[:, None], heat.shape[-2:]).view(B, M, *heat.shape[-2:]) > 0
        share = heat.flatten(2).softmax(-1).view_as(heat)  # where category n's origin is
        cue = torch.einsum("bmhw,bnhw->bmn", small.float(), share).clamp_min(1e-6).log()
    elif weight:
        signature = model.pointnet(points)  # (B, N, F)
        T_canon_obj = model.canonical(signature) if model.canonical is not None else torch.eye(4).expand(B, N, 4, 4)
        extent = object_extent(points.float())  # (B, N)
        for n in range(N):
            category = torch.full((B * M,), n, dtype=torch.long)
            sig = signature[:, n].repeat_interleave(M, 0)
            R = crop_to_camera(CropRotationNet.best(model.crop_branch(flat, category, sig)).unflatten(0, (B, M)), R_crop_cam)
            code = model.crop_translation(flat, category, sig).unflatten(0, (B, M)).float()
            t = decode_translation(code, R_crop_cam.float(), K_crop.float(), extent[:, n, None].expand(B, M), model.config.crop.crop_size)
            T = compose_pose(R.float(), t, T_canon_obj[:, n, None].float())  # (B, M, 4, 4)
            sil = silhouettes(points[:, n, None].float().expand(B, M, -1, 3), T, K.float()[:, None].expand(B, M, 3, 3), (h, w), args.dilate)
            inter = (sil & candidates).flatten(2).sum(-1).float()
            cue[..., n] = inter / (sil | candidates).flatten(2).sum(-1).clamp_min(1)
    index, found = assign_slots(logits, valid, N, weight * cue)
    return candidates.gather(1, index[..., None, None].expand(-1, -1, h, w)) & found[..., None, None]


torch.set_grad_enabled(False)
model, config, _ = load_model(args.checkpoint, torch.device("cpu"))
forward = model.forward
results = {}
for weight in args.weights:
    state = {}

    def patched_forward(images, points, *a, **kw):
        state["points"] = points
        return forward(images, points, *a, **kw)

    model.forward = patched_forward
    model.object_masks = lambda images, out, K, slots, w=weight: verified_masks(model, images, out, K, state["points"], w)
    summaries, _ = evaluate_splits(model, config, args.data, args.splits, limit=args.limit)
    results[str(weight)] = {split: summary["mean"] for split, summary in summaries.items()}
    print(weight, {s: {k: round(v, 1) for k, v in m.items() if k in ("add_auc", "adds_auc")} for s, m in results[str(weight)].items()}, flush=True)
with open(args.out, "w") as f:
    json.dump({"checkpoint": args.checkpoint, "heat": args.heat, "heat_mode": args.heat_mode, "dilate": args.dilate, "limit": args.limit, "results": results}, f, indent=1)
