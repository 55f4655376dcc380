"""The subcommands that use a trained model: ``quickstart``, ``evaluate``, ``export`` (the shipped file and its
check figures) and ``bench``."""

from __future__ import annotations

import argparse
import datetime
import json
import tempfile
from pathlib import Path

from caret.cli.common import (
    MAX_IMAGE_SIZE,
    POSITIVE,
    add_inference_settings,
    code_version,
    in_dataset_files,
    is_exported,
    is_metadata,
    is_report,
    number,
    output_file,
)
from caret.errors import CaretError
from caret.runtime import SMOKE, data_dir, runs_dir


def _quickstart(args: argparse.Namespace) -> int:
    from caret.quickstart import QuickstartConfig, run_quickstart

    config = QuickstartConfig(test_frames=args.frames, train=args.train, workers=args.workers, smoke=SMOKE)
    out = Path(args.out) if args.out else runs_dir() / "quickstart"
    if out.exists() and not out.is_dir():
        raise CaretError(f"--out {out} is a file: give a folder for the quickstart's data and report")
    print(
        f"caret quickstart: render test frames, {'train a short run' if args.train else 'load the shipped checkpoint'}, evaluate, report -> {out}"
    )
    run_quickstart(out, config, progress=not args.quiet)
    return 0


def add_quickstart(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "quickstart",
        help="the first thing to run: render test frames, load (or --train) a model, evaluate, write a report",
    )
    p.add_argument(
        "--train",
        action="store_true",
        help="train a short run of the cpu preset (8 epochs of 250 frames) instead of loading the shipped checkpoint",
    )
    p.add_argument("--frames", type=number(int, 1, 10_000), default=48, help="frames of each test split")
    p.add_argument("--workers", type=number(int, 1, 256), default=2, help="rendering processes")
    p.add_argument("--out", default=None, help="output folder (default: runs/quickstart)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_quickstart)


def _evaluate(args: argparse.Namespace) -> int:
    from caret.evaluate import evaluate, format_report, write_report

    data = Path(args.data) if args.data else data_dir() / "caret"
    out = Path(args.out) if args.out else Path(args.checkpoint).with_name("evaluation.json")
    out = output_file(out, inputs=(args.checkpoint,), kind="evaluation report (JSON)", is_kind=is_report)
    if in_dataset_files(out, data):
        raise CaretError(f"--out {out} lies among the dataset's frames or models ({data}): write reports outside them")
    if args.figures and (Path(args.figures).is_file() or in_dataset_files(Path(args.figures), data)):
        raise CaretError(f"--figures {args.figures} must be a folder outside the dataset's frames and models")
    if any(c in args.figure_prefix for c in "/\\") or args.figure_prefix.startswith("."):
        raise CaretError(f"--figure-prefix {args.figure_prefix!r} must be a plain file-name prefix (no folders)")
    report = evaluate(args.checkpoint, data, args.splits, batch_size=args.batch_size, limit=args.limit, progress=not args.quiet,
                      true_masks=args.true_masks, settings=args.set)  # fmt: skip
    print(f"{args.checkpoint} (epoch {report['epoch']}) on {data}")
    print(format_report(report))
    print(f"report: {write_report(report, out)}")
    if args.figures:
        from caret.evaluate import write_figures
        from caret.train import load_checkpoint, training_history

        log = training_history(load_checkpoint(Path(args.checkpoint)))
        paths = write_figures(report, args.figures, log, prefix=args.figure_prefix)
        print("figures:", ", ".join(str(p) for p in paths))
    return 0


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="per-category ADD / ADD-S AUC and errors of a checkpoint on test splits")
    p.add_argument("--checkpoint", required=True, help="a training checkpoint (last.pt)")
    p.add_argument("--data", default=None, help="dataset folder (default: data/caret)")
    p.add_argument(
        "--splits",
        nargs="+",
        default=["test_known", "test"],
        help="splits to evaluate (default: known, then unknown instances)",
    )
    p.add_argument("--out", default=None, help="JSON report (default: evaluation.json beside the checkpoint)")
    p.add_argument("--batch-size", type=number(int, 1, 1024), default=8)
    p.add_argument("--limit", type=POSITIVE, default=None, help="only the first LIMIT frames of each split")
    p.add_argument(
        "--figures",
        default=None,
        metavar="DIR",
        help="also write pixel accuracy, rotation-error and training-log figures here",
    )
    p.add_argument("--figure-prefix", default="", help="prefix of the figures' file names")
    p.add_argument(
        "--true-masks",
        action="store_true",
        help="crop models: cut the crops at the true masks (the pose branches without the segmentation's errors)",
    )
    add_inference_settings(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=_evaluate)


# AUC points by which a shipped checkpoint's re-checked figures may differ from the recorded ones: the frames and
# the inference are deterministic on one machine; other CPUs round differently. A real regression moves them by 10s.
CHECK_TOLERANCE = 2.0


def _export(args: argparse.Namespace) -> int:
    from caret.io import write_json
    from caret.train import config_of, export_weights, inference_override, load_checkpoint

    metadata = {
        "source": str(args.checkpoint),
        "command": args.command_line or "",
        "code_version": args.code_version or code_version(),
        "exported": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if args.notes:
        metadata["notes"] = args.notes
    if Path(args.out).suffix == ".json":
        raise CaretError(
            f"--out {args.out} ends in .json, the name of the metadata written beside the weights: use e.g. model.pt"
        )
    out = output_file(args.out, inputs=(args.checkpoint,), kind="exported checkpoint", is_kind=is_exported)
    output_file(
        out.with_suffix(".json"), inputs=(args.checkpoint,), kind="checkpoint metadata (JSON)", is_kind=is_metadata
    )
    state = load_checkpoint(Path(args.checkpoint))
    config = inference_override(config_of(state, args.checkpoint), *args.set) if args.set else None
    metadata.update(epoch=state["epoch"], config=config.to_json() if config else json.loads(state["config"]))
    path = export_weights(args.checkpoint, args.out, metadata, config)
    if not args.no_check:
        from caret.evaluate import check_figures

        print("export: rendering the check split (16 new frames) and evaluating the exported weights on it", flush=True)
        with tempfile.TemporaryDirectory() as workdir:
            metadata["check"] = {**check_figures(path, workdir), "tolerance": CHECK_TOLERANCE}
        print(f"check figures (tests/test_shipped_checkpoint.py): {metadata['check']}")
        path = export_weights(args.checkpoint, args.out, metadata, config)
    sidecar = write_json(path.with_suffix(".json"), metadata)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB: bf16 weights, config, log) and its metadata {sidecar}")
    return 0


def add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="a small bf16 weights file (config, log, metadata) to ship from a training checkpoint"
    )
    p.add_argument("--checkpoint", required=True, help="a training checkpoint (last.pt)")
    p.add_argument("--out", required=True, help="file to write, e.g. data/checkpoints/caret_cpu.pt")
    p.add_argument("--command-line", default=None, help="the command that trained it, for the metadata")
    p.add_argument("--notes", default=None, help="free text for the metadata (data, seed, wall time)")
    p.add_argument("--code-version", default=None, help="the commit that trained it (default: this checkout's)")
    p.add_argument("--no-check", action="store_true", help="do not record the figures that the staleness test checks")
    add_inference_settings(p)
    p.set_defaults(run=_export)


def _bench(args: argparse.Namespace) -> int:
    from caret.bench import BENCHES

    options = {"preset": args.preset} if args.target == "train" else {}
    print(f"caret bench {args.target}: measuring (the figures follow when it is done)", flush=True)
    print(BENCHES[args.target](frames=args.frames, workers=args.workers, size=args.size, data=args.data, **options))
    return 0


def add_bench(sub: argparse._SubParsersAction) -> None:
    from caret.bench import BENCHES

    p = sub.add_parser("bench", help="speed benchmarks that print figures")
    p.add_argument("target", choices=sorted(BENCHES), help="what to measure")
    p.add_argument(
        "--frames",
        type=number(int, 1, 10**5),
        default=64,
        help="generate/load: frames to write; rest: objects per category",
    )
    p.add_argument("--workers", type=number(int, 1, 256), default=2, help="generate/load: processes")
    p.add_argument("--size", type=number(int, 32, MAX_IMAGE_SIZE), default=256, help="generate/load: image size")
    p.add_argument("--data", default=None, help="load: an existing dataset folder (default: write a temporary one)")
    p.add_argument(
        "--preset", choices=("cpu", "cpu_roi", "paper"), default="cpu", help="train: the training preset to time"
    )
    p.set_defaults(run=_bench)
