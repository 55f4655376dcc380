"""The end-to-end path a new user runs first (``python -m caret quickstart``).

1. Render a small test set: new frames of the known instances and of unknown ones (the default catalog,
   which the shipped checkpoint was trained on).
2. Load the shipped `cpu`-scale checkpoint (:data:`caret.evaluate.SHIPPED_CHECKPOINT`), or, with
   ``train=True``, render a small training set and train a short run of the `cpu` preset.
3. Evaluate it per category (:mod:`caret.evaluate`) and write ``report.md`` with the table and an overlay
   figure of predictions, beside ``evaluation.json``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from caret import viz
from caret.dataset import PoseDataset, SplitSpec, generate, resumed_scene
from caret.evaluate import SHIPPED_CHECKPOINT, evaluate_splits, format_report, frame_overlay, load_model, write_report
from caret.io import write_bytes
from caret.scenes import SceneConfig
from caret.shapes import build_catalog
from caret.train import PRESETS, CheckpointError, train


@dataclass(frozen=True)
class QuickstartConfig:
    """Sizes of the quickstart.

    Attributes:
        test_frames: frames of each test split (known and unknown instances).
        train: train a short run instead of loading the shipped checkpoint.
        train_frames: stored training frames when ``train``.
        epochs, frames_per_epoch: the short run's length (the `cpu` preset otherwise, with 20 warm-up steps).
        seed: seed of the test frames (6000 and 6001: used by no training set or test) and of the training.
        workers: rendering processes.
        smoke: tiny everything (the test suite), numbers meaningless.
    """

    test_frames: int = 48
    train: bool = False
    train_frames: int = 400
    epochs: int = 8
    frames_per_epoch: int = 250
    seed: int = 6000
    workers: int = 2
    smoke: bool = False


def _train_config(config: QuickstartConfig):
    if config.smoke:
        return dataclasses.replace(PRESETS["smoke"], epochs=2, frames_per_epoch=8, seed=config.seed)
    return dataclasses.replace(
        PRESETS["cpu"],
        epochs=config.epochs,
        frames_per_epoch=config.frames_per_epoch,
        warmup_steps=20,
        seed=config.seed,
    )


def run_quickstart(
    out: str | Path, config: QuickstartConfig = QuickstartConfig(), *, progress: bool = True, log=print
) -> dict:
    """Render, load or train, evaluate, and write ``out/report.md``; returns the evaluation report.

    Raises:
        caret.train.CheckpointError: without ``train``, when the shipped checkpoint is missing.
    """
    out = Path(out)
    began = time.perf_counter()
    catalog = build_catalog(n_train=2, n_val=1, n_test=1) if config.smoke else build_catalog()
    data = out / "data"
    n_test = 4 if config.smoke else config.test_frames
    for split, instances, seed in (("test_known", "train", config.seed), ("test", "test", config.seed + 1)):
        spec = SplitSpec(
            split, instances, seed=seed, frames_per_scene=1000, scene=resumed_scene(data, split, SceneConfig())
        )
        log(
            f"[{time.perf_counter() - began:5.0f} s] rendering {n_test} frames of {split} ({'known' if instances == 'train' else 'unknown'} instances)"
        )
        generate(data, spec, n_test, catalog=catalog, workers=1 if config.smoke else config.workers, progress=progress)
    if config.train:
        train_config = _train_config(config)
        n_train = 8 if config.smoke else config.train_frames
        log(
            f"[{time.perf_counter() - began:5.0f} s] rendering {n_train} training frames, then {train_config.epochs} epochs of {train_config.frames_per_epoch}"
        )
        spec = SplitSpec(
            "train",
            "train",
            seed=config.seed + 2,
            frames_per_scene=1000,
            scene=resumed_scene(data, "train", SceneConfig()),
        )
        generate(data, spec, n_train, catalog=catalog, workers=1 if config.smoke else config.workers, progress=progress)
        run = out / "run"
        train(data, run, train_config, resume=(run / "last.pt").exists(), progress=progress)
        checkpoint = run / "last.pt"
    else:
        checkpoint = SHIPPED_CHECKPOINT
        if not checkpoint.exists():
            raise CheckpointError(
                f"{checkpoint} is missing (it ships with the repository: restore it with git checkout), or pass --train"
            )
    log(f"[{time.perf_counter() - began:5.0f} s] evaluating {checkpoint}")
    model, train_config, state = load_model(checkpoint, torch.device("cpu"))
    summaries, rows_of = evaluate_splits(model, train_config, data, ("test_known", "test"), progress=progress)
    report = {
        "checkpoint": str(checkpoint),
        "epoch": state["epoch"],
        "config": train_config.to_json(),
        "splits": summaries,
    }
    write_report(report, out / "evaluation.json")
    figure = _overlay_figure(data, "test_known", PoseDataset(data, "test_known", sizes=None), rows_of["test_known"])
    table = format_report(report)
    seconds = time.perf_counter() - began
    write_bytes(
        out / "report.md", _report_markdown(checkpoint, state["epoch"], table, figure.name, seconds, config).encode()
    )
    log(table)
    log(f"[{seconds:5.0f} s] wrote {out / 'report.md'}, {figure} and {out / 'evaluation.json'}")
    return report


def _overlay_figure(data: Path, split: str, dataset: PoseDataset, rows: dict, count: int = 8) -> Path:
    """A mosaic of the first frames with the predictions drawn (:func:`caret.viz.overlay_predictions`)."""

    images = [frame_overlay(dataset.store, rows, f) for f in range(min(count, len(dataset)))]
    fig, ax = plt.subplots(figsize=(12, 3.2 * -(-len(images) // 4)))
    ax.imshow(viz.image_mosaic(images, columns=4))
    ax.set_axis_off()
    ax.set_title(
        f"{split}: model points under the predicted pose (colour), predicted axes, true origin (white cross)",
        fontsize=9,
    )
    path = data.parent / "overlays.png"
    viz.save_figure(fig, path)
    plt.close(fig)
    return path


def _report_markdown(
    checkpoint: Path, epoch: int, table: str, figure: str, seconds: float, config: QuickstartConfig
) -> str:
    source = (
        "trained here (a short run: numbers far below the shipped model's)"
        if config.train
        else "the shipped checkpoint"
    )
    return (
        "# caret quickstart\n\n"
        f"Model: `{checkpoint}` ({source}, {epoch} epochs). Test frames: seeds {config.seed} (known instances) and "
        f"{config.seed + 1} (unknown instances), used by no training run. Wall time {seconds:.0f} s.\n\n"
        f"```\n{table}\n```\n\n![predictions]({figure})\n\n"
        "What the columns mean, and the thesis's numbers beside ours: `notebooks/08_evaluation.ipynb` and `docs/results.md`.\n"
    )
