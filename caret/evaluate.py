"""Evaluating a trained CaRET on stored test splits (thesis chapter 5).

:func:`predict` runs a model over a split and keeps one row per object that the network had to find (the
first object of each category in each frame, as in training): the decoded pose, the pose with the
ground-truth translation substituted (Fig. 5.16), the errors, and the heatmap's pixels. :func:`summarise`
turns the rows into per-category figures, :func:`evaluate` does both for several splits of one checkpoint,
and :func:`format_report` prints the tables. ``python -m caret evaluate`` writes the report as JSON.

Conventions:

* ADD and ADD-S use the instance's stored surface points (1024 farthest-point samples, object frame); the
  AUC runs to 10 cm (PoseCNN), x100; "acc 0.1d" is ADD(-S) below 10% of the diameter, with ADD-S for the
  symmetric category (the bottle) and ADD for the others.
* The heatmap's true pixel is the projection of the *canonical* origin ``T_cam_obj @ inv(T_canon_obj)``
  (the point the network was trained to mark); for the baseline that is the object's own origin.
* Rotation errors of the symmetric category are reported but mean little: any turn about its axis is right.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from caret import metrics, viz
from caret.dataset import PoseDataset, SplitSpec, generate
from caret.decode import decode
from caret.geometry import invert_transform, make_transform, project, translation_of
from caret.io import write_json
from caret.models import CaRET, crop_inputs
from caret.runtime import device as default_device
from caret.runtime import repo_root
from caret.scenes import SceneConfig
from caret.shapes import CATEGORIES, build_catalog
from caret.train import (
    TrainConfig,
    category_slots,
    config_of,
    foreign_checkpoint,
    gather_slots,
    inference_override,
    load_checkpoint,
    slot_masks,
)
from caret.viz import overlay_predictions

PIXEL_THRESHOLDS = tuple(range(0, 31))
"""Distance thresholds (px) of the heatmap pixel accuracy curve (Fig. 5.12)."""

ROTATION_BINS = tuple(range(0, 181, 10))
"""Edges (degrees) of the rotation-error histogram, where 180-degree flips show (Fig. 5.14-5.15)."""

SPLIT_NAMES = {"test_known": "known instances", "test": "unknown instances"}

SHIPPED_CHECKPOINT = repo_root() / "data" / "checkpoints" / "caret_cpu.pt"
"""The `cpu`-scale CaRET committed with the project (``python -m caret export``); its metadata and
evaluation lie beside it (``caret_cpu.json``, ``caret_cpu.evaluation.json``)."""


def load_model(
    checkpoint: str | Path, device: torch.device | None = None, settings: Sequence[str] = ()
) -> tuple[CaRET, TrainConfig, dict]:
    """The network of a training checkpoint, in eval mode.

    Args:
        checkpoint: a training checkpoint or an exported file.
        device: default: :func:`caret.runtime.default_device`.
        settings: ``"field=JSON"`` changes of :data:`caret.train.INFERENCE_FIELDS` (e.g. ``"model.heat_naming=2"``).

    Returns:
        ``(model, config, state)``: ``state`` holds the epoch and the training log.

    Raises:
        caret.train.CheckpointError: for a missing, corrupt or foreign file.
        caret.errors.CaretError: for ``settings`` that are not inference fields, or bad values.
    """
    state = load_checkpoint(Path(checkpoint))
    config = inference_override(config_of(state, checkpoint), *settings)
    try:
        model = CaRET(config.model)
        model.load_state_dict(state["model"])
    except (TypeError, ValueError, KeyError, RuntimeError) as err:
        raise foreign_checkpoint(checkpoint, err) from None
    model.to(device or default_device()).eval()
    return model, config, state


def rows_from_outputs(
    outputs: dict[str, Tensor], batch: dict[str, Tensor], num_categories: int, first: int = 0
) -> dict[str, Tensor]:
    """Decode one batch of network outputs and compare with its ground truth: the rows of :func:`predict`.

    Args:
        outputs: CaRET's outputs for the batch (see :class:`caret.models.CaRET`), on the CPU.
        batch: the collated :class:`caret.dataset.PoseDataset` samples.
        num_categories: N.
        first: index of the batch's first frame in the split (for the ``frame`` column).
    """
    index, present = category_slots(batch["category"], num_categories)  # (B, N)
    pick = lambda key: gather_slots(batch[key], index)  # noqa: E731  (B, M, ...) -> (B, N, ...)
    res = decode(outputs, batch["K"], tuple(batch["image"].shape[-2:]))
    T_gt = pick("T_cam_obj").double()
    T_canon_obj = outputs["T_canon_obj"].double()
    t_canon_true = translation_of(T_gt @ invert_transform(T_canon_obj))  # (B, N, 3) the true canonical origin
    T_est = res["T_cam_obj"].double()
    T_est_gt_t = make_transform(outputs["R_cam_canon"].double(), t_canon_true) @ T_canon_obj
    b, n = present.nonzero(as_tuple=True)
    points = pick("points")[b, n]  # all stored points, for the metrics
    T_est, T_est_gt_t, T_gt = T_est[b, n], T_est_gt_t[b, n], T_gt[b, n]
    rotation_error, translation_error = metrics.pose_errors(T_est, T_gt)
    return {
        "frame": first + b,
        "category": n + 1,
        "obj_id": pick("obj_id")[b, n],
        "symmetric": pick("symmetric")[b, n].bool(),
        "diameter": pick("diameter")[b, n].double(),
        "visib_fract": pick("visib_fract")[b, n].double(),
        "found": res["found"][b, n],
        "T_gt": T_gt,
        "T_est": T_est,
        "T_est_gt_t": T_est_gt_t,
        "T_canon_obj": T_canon_obj[b, n],
        "add": metrics.add(T_est, T_gt, points),
        "adds": metrics.adds(T_est, T_gt, points),
        "add_gt_t": metrics.add(T_est_gt_t, T_gt, points),
        "adds_gt_t": metrics.adds(T_est_gt_t, T_gt, points),
        "rotation_error": torch.rad2deg(rotation_error),
        "axis_error": metrics.axis_angle_deg(T_est[:, :3, :3], T_gt[:, :3, :3], pick("symmetry_axis")[b, n].double()),
        "translation_error": translation_error,
        "pixel": res["pixels"][b, n].double(),
        "true_pixel": project(t_canon_true[b, n][:, None], batch["K"].double()[b])[:, 0],
        "t_cam_canon": res["t_cam_canon"][b, n].double(),
        "true_t_cam_canon": t_canon_true[b, n],
    }


@torch.no_grad()
def predict(
    model: CaRET,
    data: PoseDataset,
    *,
    num_points: int = 256,
    batch_size: int = 8,
    device: torch.device | None = None,
    progress: bool = False,
    limit: int | None = None,
    true_masks: bool = False,
) -> dict[str, Tensor]:
    """Run ``model`` over a split; one row per (frame, category) whose object is in the frame.

    Args:
        model: a trained :class:`caret.models.CaRET` (or the baseline).
        data: the split.
        num_points: points given to the PointNet: the first ``num_points`` of the stored farthest-point
            samples, which are themselves a farthest-point sample (deterministic, unlike training's random
            subsets). Use the training run's ``num_points``.
        batch_size: frames per forward pass.
        device: default: the model's.
        progress: show a progress bar.
        limit: evaluate only the first ``limit`` frames.
        true_masks: crop models only: cut the crops at the ground-truth masks instead of the predicted
            segmentation (a diagnosis: the pose branches' error without the segmentation's).

    Returns:
        Rows (R = objects): ``frame``, ``category`` (1..N), ``obj_id``, ``symmetric``, ``diameter``,
        ``visib_fract``, ``found`` (a mask was predicted) (R,); ``T_gt``, ``T_est``, ``T_est_gt_t`` (the
        estimate with the true canonical origin substituted), ``T_canon_obj`` (R, 4, 4); ``add``, ``adds``,
        ``add_gt_t``, ``adds_gt_t`` (metres), ``rotation_error``, ``axis_error`` (degrees; the angle between the
        estimated and true symmetry axes, see ``models_info``), ``translation_error`` (metres)
        (R,); ``pixel``, ``true_pixel`` (R, 2) the decoded and true heatmap pixels; ``t_cam_canon``,
        ``true_t_cam_canon`` (R, 3) the decoded and true canonical origins in the camera (the depth is ``[:, 2]``).
    """
    device = device or next(model.parameters()).device
    N = model.config.num_categories
    frames = range(len(data) if limit is None else min(limit, len(data)))
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, list(frames)), batch_size=batch_size)
    rows: dict[str, list[Tensor]] = {}
    first = 0
    for batch in tqdm(loader, desc="evaluate", disable=not progress, leave=False):
        index, present = category_slots(batch["category"], N)
        points = gather_slots(batch["points"], index)[..., :num_points, :].contiguous()  # (B, N, P', 3)
        crops = None
        if true_masks:
            if model.crop_branch is None:
                raise ValueError("true_masks needs a model with the crop branch (rotation_input='crop')")
            owner = slot_masks(batch["instance_mask"], index, present)  # (B, N, H, W)
            crops = tuple(
                x.to(device)
                for x in crop_inputs(
                    batch["image"], owner, batch["K"], model.config.crop, repeats=model.config.test_rolls
                )
            )
        masks = (
            owner.to(device) if true_masks else None
        )  # the objects the true-mask crops were cut at (zmap_depth reads them)
        outputs = model(batch["image"].to(device), points.to(device), K=batch["K"].to(device), crops=crops, masks=masks)
        if true_masks:
            outputs["masks"] = masks  # the masks the crops were cut at: boxes and "found" follow them
        for key, value in rows_from_outputs({k: v.float().cpu() for k, v in outputs.items()}, batch, N, first).items():
            rows.setdefault(key, []).append(value)
        first += batch["image"].shape[0]
    if not rows:
        raise ValueError(f"{data.store.root}: no frames to evaluate")
    return {k: torch.cat(v) for k, v in rows.items()}


def _figures(rows: dict[str, Tensor], select: Tensor) -> dict[str, Any]:
    """The figures of one group of rows (a category, or all)."""
    r = {k: v[select] for k, v in rows.items()}
    n = int(select.sum())
    add_s = torch.where(r["symmetric"], r["adds"], r["add"])
    add_s_gt_t = torch.where(r["symmetric"], r["adds_gt_t"], r["add_gt_t"])
    median = lambda x: float(x.median()) if x.numel() else math.nan  # noqa: E731
    histogram = np.histogram(r["rotation_error"].numpy(), bins=ROTATION_BINS)[0]
    pixel_error = (r["pixel"] - r["true_pixel"]).norm(dim=-1)
    return {
        "n": n,
        "add_auc": metrics.auc(r["add"]),
        "adds_auc": metrics.auc(r["adds"]),
        "accuracy_0.1d": metrics.accuracy_under(add_s, r["diameter"]),
        "median_rotation_deg": median(r["rotation_error"]),
        "median_axis_deg": median(r["axis_error"]),
        "median_translation_cm": median(r["translation_error"]) * 100,
        "median_pixel_error": median(pixel_error),
        "found": float(r["found"].double().mean()) if n else math.nan,
        "flips_over_150deg": float((r["rotation_error"] > 150).double().mean()) if n else math.nan,
        "gt_translation": {
            "add_auc": metrics.auc(r["add_gt_t"]),
            "adds_auc": metrics.auc(r["adds_gt_t"]),
            "accuracy_0.1d": metrics.accuracy_under(add_s_gt_t, r["diameter"]),
        },
        "pixel_accuracy": metrics.pixel_accuracy_curve(r["pixel"], r["true_pixel"], PIXEL_THRESHOLDS).tolist(),
        "rotation_histogram": histogram.tolist(),
    }


def summarise(rows: dict[str, Tensor], categories: Sequence[str] = CATEGORIES) -> dict[str, Any]:
    """Per-category figures of :func:`predict`'s rows, plus ``"mean"`` (the mean of the categories' AUCs and
    accuracies, as the thesis's tables) and ``"all"`` (all objects pooled).

    Each category maps to: ``n``; ``add_auc``, ``adds_auc`` (0-100); ``accuracy_0.1d`` (0-1);
    ``median_rotation_deg``, ``median_axis_deg`` (the error of the symmetry axis: what a symmetric object's
    rotation is, up to its symmetry), ``median_translation_cm``, ``median_pixel_error``; ``found`` and
    ``flips_over_150deg`` (fractions); ``gt_translation`` (the AUCs and accuracy with the true translation);
    ``pixel_accuracy`` at :data:`PIXEL_THRESHOLDS`; ``rotation_histogram`` counts in :data:`ROTATION_BINS`.
    """
    report: dict[str, Any] = {"categories": {}}
    for k, name in enumerate(categories, start=1):
        select = rows["category"] == k
        if bool(select.any()):
            report["categories"][name] = _figures(rows, select)
    report["all"] = _figures(rows, torch.ones_like(rows["category"], dtype=torch.bool))
    per = list(report["categories"].values())
    mean = lambda key, sub=None: float(np.mean([(c[sub] if sub else c)[key] for c in per]))  # noqa: E731
    report["mean"] = {
        "add_auc": mean("add_auc"),
        "adds_auc": mean("adds_auc"),
        "accuracy_0.1d": mean("accuracy_0.1d"),
        "gt_translation": {key: mean(key, "gt_translation") for key in ("add_auc", "adds_auc", "accuracy_0.1d")},
    }
    return report


def evaluate_splits(
    model: CaRET,
    config: TrainConfig,
    data: str | Path,
    splits: Sequence[str],
    *,
    batch_size: int = 8,
    limit: int | None = None,
    device: torch.device | None = None,
    progress: bool = False,
    true_masks: bool = False,
) -> tuple[dict[str, Any], dict[str, dict[str, Tensor]]]:
    """:func:`predict` and :func:`summarise` on each split of a dataset folder.

    Returns:
        ``({split: summarise(...) + {"frames"}}, {split: rows})``.
    """
    summaries, rows_of = {}, {}
    for split in splits:
        dataset = PoseDataset(data, split, sizes=None)
        rows = predict(
            model,
            dataset,
            num_points=config.num_points,
            batch_size=batch_size,
            device=device,
            progress=progress,
            limit=limit,
            true_masks=true_masks,
        )
        frames = len(dataset) if limit is None else min(limit, len(dataset))
        summaries[split], rows_of[split] = {"frames": frames, **summarise(rows)}, rows
    return summaries, rows_of


def evaluate(
    checkpoint: str | Path,
    data: str | Path,
    splits: Sequence[str] = ("test_known", "test"),
    *,
    batch_size: int = 8,
    limit: int | None = None,
    device: torch.device | None = None,
    progress: bool = False,
    true_masks: bool = False,
    settings: Sequence[str] = (),
) -> dict[str, Any]:
    """Evaluate a checkpoint on stored splits (by default known, then unknown instances).

    ``true_masks`` cuts a crop model's crops at the ground-truth masks (:func:`predict`): the report then says
    ``"true_masks": true``, and its errors are those of the pose branches alone. ``settings`` change inference
    fields of the config (:func:`load_model`); the report's config has them.

    Returns:
        ``{"checkpoint", "epoch", "config", "splits": {split: summarise(...) + {"frames"}}}``.

    Raises:
        caret.train.CheckpointError: the checkpoint cannot be read.
        caret.dataset.DatasetError: a split is missing or damaged.
    """
    model, config, state = load_model(checkpoint, device, settings)
    summaries, _ = evaluate_splits(
        model,
        config,
        data,
        splits,
        batch_size=batch_size,
        limit=limit,
        device=device,
        progress=progress,
        true_masks=true_masks,
    )
    report = {"checkpoint": str(checkpoint), "epoch": state["epoch"], "config": config.to_json(), "splits": summaries}
    return {**report, "true_masks": True} if true_masks else report


def _numbers(figures: dict[str, Any]) -> dict[str, Any]:
    """A report's figures with ``null`` (a NaN in strict JSON) and absent keys (older reports) as NaN."""
    keys = (
        "add_auc",
        "adds_auc",
        "accuracy_0.1d",
        "median_rotation_deg",
        "median_axis_deg",
        "median_translation_cm",
        "median_pixel_error",
    )
    nan = lambda x: math.nan if x is None else x  # noqa: E731
    out = {**figures, **{k: nan(figures.get(k)) for k in keys}}
    out["gt_translation"] = {k: nan(v) for k, v in figures.get("gt_translation", {"adds_auc": None}).items()}
    return out


def format_report(report: dict[str, Any]) -> str:
    """The report as text tables, one per split, in the layout of the thesis's Tables 5.1 and 5.2."""
    lines = []
    head = f"{'category':<10}{'n':>5}{'ADD AUC':>9}{'ADD-S AUC':>11}{'acc.1d':>8}{'rot med':>9}{'axis med':>9}{'t med':>8}{'px med':>8}{'ADD-S|t':>9}"
    order = {name: k for k, name in enumerate(SPLIT_NAMES)}  # known, then unknown (JSON files sort their keys)
    for split, result in sorted(report["splits"].items(), key=lambda item: order.get(item[0], len(order))):
        lines += ["", f"{split} ({SPLIT_NAMES.get(split, split)}, {result['frames']} frames)", head]
        categories = sorted(
            result["categories"].items(),
            key=lambda item: CATEGORIES.index(item[0]) if item[0] in CATEGORIES else len(CATEGORIES),
        )
        rows = categories + [("all", result["all"])]
        for name, c in rows:
            c = _numbers(c)
            lines.append(
                f"{name:<10}{c['n']:>5}{c['add_auc']:>9.1f}{c['adds_auc']:>11.1f}{c['accuracy_0.1d'] * 100:>7.1f}%"
                f"{c['median_rotation_deg']:>8.1f}°{c['median_axis_deg']:>8.1f}°{c['median_translation_cm']:>6.1f}cm{c['median_pixel_error']:>8.1f}"
                f"{c['gt_translation']['adds_auc']:>9.1f}"
            )
        m = _numbers(result["mean"])
        lines.append(
            f"{'mean':<10}{'':>5}{m['add_auc']:>9.1f}{m['adds_auc']:>11.1f}{m['accuracy_0.1d'] * 100:>7.1f}%{'':>34}{m['gt_translation']['adds_auc']:>9.1f}"
        )
    lines += ["", "AUC to 10 cm (x100); acc.1d: ADD(-S) < 10% of the diameter; medians of rotation (deg), of the",
              "symmetry axis's angle (deg; the bottle's rotation error), translation and origin pixel error;",
              "ADD-S|t: ADD-S AUC with the ground-truth translation substituted (Fig. 5.16)."]  # fmt: skip
    return "\n".join(lines).lstrip("\n")


def write_report(report: dict[str, Any], path: str | Path) -> Path:
    """Write the report as JSON, atomically."""
    write_json(Path(path), report)
    return Path(path)


# The thesis's Tables 5.1 (known instances) and 5.2 (unknown instances): AUC x100 after 1400 GPU epochs.
THESIS_MODELS = ("beta 0.5, noise", "beta 0, no noise", "baseline")
THESIS_AUC = {
    "test_known": {
        "add": {"drill": (70.57, 70.85, 70.00), "bottle": (56.68, 58.88, 57.68), "camera": (67.45, 66.47, 64.51), "sprayer": (70.07, 67.59, 66.55)},
        "adds": {"drill": (84.18, 84.39, 84.27), "bottle": (86.71, 86.62, 86.59), "camera": (84.50, 83.64, 83.98), "sprayer": (84.59, 83.76, 83.25)},
    },
    "test": {
        "add": {"drill": (51.39, 40.21, 49.52), "bottle": (28.61, 22.30, 29.26), "camera": (53.89, 48.41, 50.92), "sprayer": (15.14, 14.10, 15.66)},
        "adds": {"drill": (78.32, 72.71, 75.13), "bottle": (59.98, 55.74, 60.80), "camera": (80.00, 78.15, 78.96), "sprayer": (50.20, 48.27, 50.80)},
    },
}  # fmt: skip


def comparison_table(reports: dict[str, dict], split: str, metric: str = "adds") -> str:
    """Ours next to the thesis's, in the layout of Tables 5.1 / 5.2: one row per category, for each of the
    thesis's three models (``reports`` maps names in :data:`THESIS_MODELS` to :func:`evaluate` reports; a
    missing model shows as ``-``) our AUC and the thesis's.

    Args:
        reports: ``{model name: report}``.
        split: ``"test_known"`` (Table 5.1) or ``"test"`` (Table 5.2).
        metric: ``"add"`` or ``"adds"``.
    """
    key = {"add": "add_auc", "adds": "adds_auc"}[metric]
    head = f"{'':<9}" + "".join(f"{name:>22}" for name in THESIS_MODELS)
    lines = [f"{'ADD' if metric == 'add' else 'ADD-S'} AUC, {SPLIT_NAMES.get(split, split)}: ours / thesis", head]
    for category, thesis in THESIS_AUC[split][metric].items():
        cells = []
        for name, theirs in zip(THESIS_MODELS, thesis):
            ours = (
                reports.get(name, {}).get("splits", {}).get(split, {}).get("categories", {}).get(category, {}).get(key)
            )
            cells.append(f"{('-' if ours is None else f'{ours:.1f}'):>13} / {theirs:5.1f}")
        lines.append(f"{category:<9}" + "".join(f"{c:>22}" for c in cells))
    cells = []
    for k, name in enumerate(THESIS_MODELS):
        ours = reports.get(name, {}).get("splits", {}).get(split, {}).get("mean", {}).get(key)
        theirs = float(np.mean([t[k] for t in THESIS_AUC[split][metric].values()]))
        cells.append(f"{('-' if ours is None else f'{ours:.1f}'):>13} / {theirs:5.1f}")
    lines.append(f"{'mean':<9}" + "".join(f"{c:>22}" for c in cells))
    return "\n".join(lines)


CHECK_SEED = 7000
"""Seed of the small known-instance split on which a shipped checkpoint's figures are recorded and
re-checked (``tests/test_shipped_checkpoint.py``); no training or test set uses it."""


def check_figures(
    checkpoint: str | Path, workdir: str | Path, *, seed: int = CHECK_SEED, frames: int = 16, workers: int = 1
) -> dict[str, float]:
    """Render ``frames`` new frames of the known instances (default catalog, seed ``seed``) into ``workdir``
    and evaluate ``checkpoint`` on them: the figures recorded beside a shipped checkpoint, so that a test can
    tell when a change of the generator, the decoding or the model has left it stale.

    Returns:
        ``{"seed", "frames", "n", "add_auc", "adds_auc"}`` (means over the categories, x100).
    """

    spec = SplitSpec("check", "train", seed=seed, frames_per_scene=1000, scene=SceneConfig())
    generate(Path(workdir), spec, frames, catalog=build_catalog(), workers=workers, progress=False)
    model, config, _ = load_model(checkpoint, torch.device("cpu"))
    summary = evaluate_splits(model, config, workdir, ["check"])[0]["check"]
    return {
        "seed": seed,
        "frames": frames,
        "n": summary["all"]["n"],
        "add_auc": summary["mean"]["add_auc"],
        "adds_auc": summary["mean"]["adds_auc"],
    }


def frame_overlay(store, rows: dict[str, Tensor], frame: int, pose_key: str = "T_est") -> np.ndarray:
    """Frame ``frame`` of a split with :func:`predict`'s poses drawn on it (:func:`caret.viz.overlay_predictions`).

    Args:
        store: the split's :class:`caret.dataset.FrameStore` (``PoseDataset.store``).
        rows: :func:`predict`'s rows for that split.
        frame: the frame's index in the split.
        pose_key: ``"T_est"`` (the predictions) or ``"T_est_gt_t"`` (with the true translation).

    Returns:
        (H, W, 3) uint8.
    """

    sel = (rows["frame"] == frame).nonzero().flatten()
    names = [CATEGORIES[int(c) - 1] for c in rows["category"][sel]]
    points = [store.models[int(k)].points for k in rows["obj_id"][sel]]
    return overlay_predictions(
        store.rgb(frame), store.K(frame), rows[pose_key][sel].numpy(), points, names, rows["T_gt"][sel].numpy()
    )


def write_figures(
    report: dict[str, Any], out: str | Path, log: list[dict] | None = None, prefix: str = ""
) -> list[Path]:
    """The report's figures as PNG files in ``out``: heatmap pixel accuracy per split (Fig. 5.12), rotation-error
    histograms per category and split (Fig. 5.14-5.15), and the training log when given.

    Returns:
        The paths written.
    """

    out = Path(out)
    order = sorted(report["splits"], key=lambda s: list(SPLIT_NAMES).index(s) if s in SPLIT_NAMES else len(SPLIT_NAMES))
    curves = {
        SPLIT_NAMES.get(s, s): (report["splits"][s]["all"]["pixel_accuracy"], report["splits"][s]["all"]["n"])
        for s in order
    }
    fig = viz.plot_pixel_accuracy(PIXEL_THRESHOLDS, curves, cell=256 / 32)
    paths = [viz.save_figure(fig, out / f"{prefix}pixel_accuracy.png")]
    plt.close(fig)
    fig, axes = plt.subplots(1, len(CATEGORIES), figsize=(4 * len(CATEGORIES), 3.2), squeeze=False)
    for ax, category in zip(axes[0], CATEGORIES):
        histograms = {
            SPLIT_NAMES.get(s, s): report["splits"][s]["categories"][category]["rotation_histogram"]
            for s in order
            if category in report["splits"][s]["categories"]
        }
        viz.plot_rotation_histograms(histograms, ROTATION_BINS, ax=ax, title=category)
    paths.append(viz.save_figure(fig, out / f"{prefix}rotation_errors.png"))
    plt.close(fig)
    if log:
        fig = viz.plot_training_log(log)
        paths.append(viz.save_figure(fig, out / f"{prefix}training_log.png"))
        plt.close(fig)
    return paths
