"""The command line: ``python -m caret SUBCOMMAND`` (``--help`` lists them).

Each subcommand is one ``_add_*`` function that registers its parser and the function it runs. Later
subsystems join the same way: ``generate`` (the dataset), ``train`` and ``evaluate``.

The functions that run a subcommand import the modules it needs (the only imports inside functions in
``caret``): ``python -m caret --help`` or a mistyped flag then answers in about 3 s instead of the 8 s that importing
the training, evaluation, dataset and benchmark modules takes on the 2-core machine (measured 2026-12-24).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from caret.errors import CaretError
from caret.runtime import PRECISIONS, SMOKE, data_dir, runs_dir

EPILOG = "Start with: python -m caret quickstart (then the notebooks, in order). --debug (or CARET_DEBUG=1) shows tracebacks."

MAX_SCENES = 1_000_000
"""The most frames one ``generate`` call writes (about 100 GB at 256 x 256); split larger sets with ``--start``."""
MAX_IMAGE_SIZE = 2048
"""The largest ``--size``: pybullet's renderer fails beyond it on these machines."""


class UsageError(CaretError):
    """A command line that argparse refuses."""


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors raised as one ``error:`` line (by :func:`main`), not usage text + exit."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message}; see {self.prog} --help")


def _number(kind: type, low: float | None = None, high: float | None = None, *, above: bool = False):
    """An argparse ``type``: a finite ``kind`` in ``[low, high]`` (``(low, high]`` with ``above``)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        bad = (
            not math.isfinite(value)
            or (low is not None and (value <= low if above else value < low))
            or (high is not None and value > high)
        )
        if bad:
            show = (lambda v: str(int(v))) if kind is int else (lambda v: f"{v:g}")  # noqa: E731
            bounds = [f"{'>' if above else '>='} {show(low)}"] if low is not None else []
            bounds += [f"<= {show(high)}"] if high is not None else []
            raise argparse.ArgumentTypeError(
                f"must be {'an integer' if kind is int else 'a finite number'} {' and '.join(bounds)}, got {text}"
            )
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


POSITIVE = _number(int, 1)
SEED = _number(int, 0, 2**32 - 1)

# AUC points by which a shipped checkpoint's re-checked figures may differ from the recorded ones: the frames and
# the inference are deterministic on one machine; other CPUs round differently. A real regression moves them by 10s.
CHECK_TOLERANCE = 2.0

# Frames per split of each generate preset (an explicit --scenes wins).
DATA_PRESETS = {
    "smoke": {"train": 8, "val": 4, "test": 4},
    "cpu": {"train": 3000, "val": 200, "test": 400},
    "paper": {"train": 50000, "val": 1000, "test": 2000},
}


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies below it (after resolving links)."""
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def _in_dataset_files(path: Path, data: Path) -> bool:
    """Whether ``path`` is a dataset's folder or lies among its own files: its splits' frames or its models."""
    from caret.dataset import MODEL_FOLDERS

    if not data.is_dir():
        return False
    if path.exists() and path.resolve() == data.resolve():
        return True
    parts = [p for p in data.iterdir() if p.is_dir() and ((p / "split.json").exists() or p.name in MODEL_FOLDERS)]
    return any(_inside(path, part) for part in parts)


def _output_file(path: str | Path, *, inputs: tuple = (), kind: str, is_kind=None) -> Path:
    """An output file that may be written: not a folder, not one of ``inputs``, and, when it exists, a file of
    the same ``kind`` (``is_kind(path) -> bool``), which is then replaced atomically.

    Raises:
        CaretError: with what to do.
    """
    out = Path(path)
    if out.is_dir():
        raise CaretError(f"--out {out} is a folder: give the path of the {kind} to write")
    for source in inputs:
        if source is not None and Path(source).exists() and out.resolve() == Path(source).resolve():
            raise CaretError(
                f"--out {out} is also an input ({source}): writing it would destroy it; choose another path"
            )
    if out.exists() and is_kind is not None and not is_kind(out):
        raise CaretError(
            f"--out {out} exists and is not a {kind}: it is left as it is; choose another path, or move it away"
        )
    return out


def _json_with(path: Path, key: str) -> bool:
    """Whether ``path`` holds a JSON object with ``key`` (an output of that kind, which may be replaced)."""
    try:
        return isinstance(record := json.loads(path.read_text()), dict) and key in record
    except (OSError, ValueError):
        return False


def _is_report(path: Path) -> bool:
    return _json_with(path, "splits")


def _is_metadata(path: Path) -> bool:
    return _json_with(path, "code_version")


def _is_exported(path: Path) -> bool:
    from caret.train import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(path).get("kind") == "weights"
    except CheckpointError:
        return False


def _race(args: argparse.Namespace) -> int:
    from caret.io import write_bytes, write_json
    from caret.race import RaceConfig, race_table, run_race
    from caret.viz import plot_error_histograms, plot_race, save_figure

    steps = args.steps if args.steps is not None else (20 if SMOKE else 600)
    config = RaceConfig(steps=steps, eval_every=max(1, steps // 20), seed=args.seed)
    out = Path(args.out) if args.out else runs_dir() / "race"
    if out.exists() and not out.is_dir():
        raise CaretError(f"--out {out} is a file: give a folder for the race's table and figures")
    print(f"caret race: the rotation race (quat / 6d / 9d), {steps} steps each, seed {args.seed}")
    start = time.perf_counter()
    results = run_race(config, progress=not args.quiet)
    table = race_table(results)
    print(table)
    save_figure(plot_race(results), out / "race.png")
    save_figure(plot_error_histograms(results), out / "race_errors.png")
    write_json(
        out / "race.json",
        {
            "config": vars(config) | {"representations": list(config.representations)},
            "results": {
                name: {
                    "steps": h.steps,
                    "train_loss": h.train_loss,
                    "val_median_deg": h.val_median_deg,
                    "final_median_deg": h.final_errors_deg.median().item(),
                    "final_mean_deg": h.final_errors_deg.mean().item(),
                    "seconds": h.seconds,
                }
                for name, h in results.items()
            },
        },
    )
    write_bytes(out / "race.txt", (table + "\n").encode())
    print(
        f"wrote {out / 'race.png'}, {out / 'race_errors.png'}, {out / 'race.json'} in {time.perf_counter() - start:.0f} s"
    )
    return 0


def _add_race(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("race", help="the rotation race of notebook 01 (quat / 6d / 9d): a table and figures")
    p.add_argument(
        "--steps",
        type=_number(int, 1, 10**6),
        default=None,
        help="training steps per representation (default 600; 20 under CARET_SMOKE)",
    )
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", default=None, help="output folder (default: runs/race)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_race)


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


def _add_quickstart(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "quickstart",
        help="the first thing to run: render test frames, load (or --train) a model, evaluate, write a report",
    )
    p.add_argument(
        "--train",
        action="store_true",
        help="train a short run of the cpu preset (8 epochs of 250 frames) instead of loading the shipped checkpoint",
    )
    p.add_argument("--frames", type=_number(int, 1, 10_000), default=48, help="frames of each test split")
    p.add_argument("--workers", type=_number(int, 1, 256), default=2, help="rendering processes")
    p.add_argument("--out", default=None, help="output folder (default: runs/quickstart)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_quickstart)


def _generate(args: argparse.Namespace) -> int:
    from caret.dataset import SplitSpec, check_existing, generate, repair, resumed_scene, stale_scene_files
    from caret.scenes import SceneConfig
    from caret.shapes import build_catalog

    instances = args.instances or (args.split if args.split in ("train", "val", "test") else None)
    if instances is None:
        raise UsageError(f"split {args.split!r} is not train/val/test: say which shapes it uses with --instances")
    preset = args.preset or ("smoke" if SMOKE else "cpu")
    frames = args.scenes if args.scenes is not None else DATA_PRESETS[preset].get(instances, 100)
    out = Path(args.out) if args.out else data_dir() / "caret"
    scene = SceneConfig(
        width=args.size, height=args.size, focal=args.focal * args.size / 256, per_category=args.per_category,
        distractors=args.distractors, container=args.container, shadows=not args.no_shadows, physics_hz=args.physics_hz,
        **({} if args.distractor_rolling_friction is None else {"distractor_rolling_friction": args.distractor_rolling_friction}),
    )  # fmt: skip
    chosen = () if args.distractor_rolling_friction is None else ("distractor_rolling_friction",)
    scene = resumed_scene(out, args.split, scene, chosen)  # a split made under an earlier default resumes with it
    spec = SplitSpec(args.split, instances, args.seed, args.frames_per_scene, scene)
    n_train, n_val, n_test = args.catalog
    catalog = build_catalog(
        seed=args.catalog_seed, frames=args.frames, n_train=n_train, n_val=n_val, n_test=n_test, meshes=args.meshes
    )
    check_existing(out, spec, catalog)  # a refused command changes nothing, also with --repair
    if args.repair and (out / args.split / "split.json").exists():
        stale = stale_scene_files(out, args.split)
        broken = repair(out, args.split)
        print(f"repair: {len(broken)} broken frame(s) will be rewritten" + (f": {broken[:20]}" if broken else ""))
        if stale:
            names = [str(p.relative_to(out / args.split)) for p in stale]
            print(
                f"repair: {len(stale)} scene file(s) disagree with frame_gt/: {names[:10]}; a run over their scenes' frames "
                "reassembles them (this one does for the frames from --start on)"
            )
    report = generate(
        out, spec, frames, catalog=catalog, workers=args.workers, start=args.start, progress=not args.quiet
    )
    print(
        f"{report.split_dir}: wrote {report.written} frame(s), {report.skipped} already there; "
        f"{report.seconds:.1f} s ({report.frames_per_second:.1f} frames/s with {args.workers} worker(s))"
        + (
            f"; the workers stalled {report.restarts} time(s) and were replaced (the frames are the same)"
            if report.restarts
            else ""
        )
    )
    if report.models_rewritten:
        names = [str(p.relative_to(out)) for p in report.models_rewritten]
        print(f"rewrote {len(names)} missing, broken or edited model file(s): {names[:10]}")
    return 0


def _add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="render a dataset in the BOP layout (parallel, resumable)")
    p.add_argument("--out", default=None, help="dataset folder (default: data/caret)")
    p.add_argument(
        "--split", default="train", help="split folder: train, val, test or your own (then give --instances)"
    )
    p.add_argument(
        "--instances",
        choices=("train", "val", "test"),
        default=None,
        help="which catalog split the shapes come from (default: the split's name)",
    )
    p.add_argument(
        "--scenes",
        type=_number(int, 0, MAX_SCENES),
        default=None,
        help=f"number of frames (one image per simulated scene; at most {MAX_SCENES}); default from --preset",
    )
    p.add_argument(
        "--preset",
        choices=sorted(DATA_PRESETS),
        default=None,
        help="frame counts (default: cpu; smoke under CARET_SMOKE)",
    )
    p.add_argument(
        "--workers",
        type=_number(int, 1, 256),
        default=max(1, os.cpu_count() or 1),
        help="rendering processes (default: all cores)",
    )
    p.add_argument("--seed", type=SEED, default=0, help="frames' seed: frame k depends only on (seed, k)")
    p.add_argument(
        "--start",
        type=_number(int, 0, MAX_SCENES),
        default=0,
        help="first frame (machines can share a dataset by disjoint ranges)",
    )
    p.add_argument("--frames-per-scene", type=_number(int, 1, 10**6), default=1000, help="images per BOP scene folder")
    p.add_argument("--per-category", type=_number(int, 1, 8), default=1, help="instances of each category per scene")
    p.add_argument("--distractors", type=_number(int, 0, 20), default=2, help="distractor objects per scene")
    p.add_argument("--container", choices=("plane", "bin"), default="plane")
    p.add_argument(
        "--size",
        type=_number(int, 32, MAX_IMAGE_SIZE),
        default=256,
        help=f"image width and height, pixels (32 to {MAX_IMAGE_SIZE})",
    )
    p.add_argument(
        "--focal",
        type=_number(float, 0, 1e5, above=True),
        default=280.0,
        help="focal length in pixels at 256 px (scaled with --size)",
    )
    p.add_argument("--no-shadows", action="store_true")
    p.add_argument(
        "--physics-hz",
        type=int,
        choices=(120, 240, 480, 960),
        default=240,  # caret.scenes.PHYSICS_HZ, not imported: +3 s to start
        help="physics steps per second: 120 generated 18%% faster, objects alone within 0.7 mm of the ground (docs/dataset.md); every recorded result used 240",
    )
    p.add_argument(
        "--distractor-rolling-friction",
        type=_number(float, 0, 1),
        default=None,
        help="the distractors' rolling friction (default: an existing split's own, else 0.02, which settles piles in a fifth "
        "fewer steps; splits whose split.json lacks the field used 0.005)",
    )
    p.add_argument(
        "--frames",
        choices=("prealigned", "permuted", "scattered"),
        default="prealigned",
        help="authoring frames of the shapes",
    )
    p.add_argument("--catalog-seed", type=SEED, default=0, help="seed of the shapes")
    p.add_argument(
        "--meshes",
        default=None,
        help="your own meshes: a folder with a manifest.json (category, symmetry, scale, split per file) instead of the parametric shapes",
    )
    p.add_argument(
        "--catalog",
        type=_number(int, 1, 1000),
        nargs=3,
        metavar=("TRAIN", "VAL", "TEST"),
        default=(16, 4, 4),
        help="instances per category in each split",
    )
    p.add_argument("--repair", action="store_true", help="check every written frame and rewrite broken ones")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_generate)


def _train(args: argparse.Namespace) -> int:
    import dataclasses

    from caret.train import PRESETS, override, train

    preset = args.preset or ("smoke" if SMOKE else "cpu")
    config = PRESETS[preset]
    overrides = {
        k: v
        for k, v in {
            "epochs": args.epochs,
            "beta": args.beta,
            "point_noise_deg": args.point_noise,
            "seed": args.seed,
            "precision": args.precision,
        }.items()
        if v is not None
    }
    model_overrides = {k: v for k, v in {"rotation": args.rotation}.items() if v is not None}
    if args.no_canonical:
        model_overrides["canonical"] = False
    config = dataclasses.replace(config, **overrides, model=dataclasses.replace(config.model, **model_overrides))
    config = override(config, *args.set)
    data = Path(args.data) if args.data else data_dir() / "caret"
    out = Path(args.out) if args.out else runs_dir() / f"train_{preset}"
    if out.exists() and not out.is_dir():
        raise CaretError(f"--out {out} is a file: give a run folder (it will hold last.pt, log.jsonl and config.json)")
    if _in_dataset_files(out, data):
        raise CaretError(
            f"--out {out} is the dataset's folder or lies among its frames or models ({data}): put runs outside them (e.g. runs/)"
        )
    log = train(
        data,
        out,
        config,
        split=args.split,
        resume=args.resume,
        progress=not args.quiet,
        stop_after=args.stop_after,
        init=args.init,
    )
    for row in log:
        terms = "  ".join(f"{k[5:]} {row[k]:.4f}" for k in sorted(row) if k.startswith("loss_"))
        print(
            f"epoch {row['epoch']:4d} ({row['stage']}): {terms}  lr {row['lr']:.2e}  {row['frames_per_second']:.1f} frames/s"
        )
    print(f"checkpoint: {out / 'last.pt'}; log: {out / 'log.jsonl'}")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train CaRET on a generated dataset (checkpoints every epoch; --resume)")
    p.add_argument("--data", default=None, help="dataset folder (default: data/caret)")
    p.add_argument("--split", default="train")
    p.add_argument("--out", default=None, help="run folder (default: runs/train_<preset>)")
    p.add_argument(
        "--preset",
        choices=("smoke", "cpu", "cpu_roi", "paper"),
        default=None,
        help="default: cpu (smoke under CARET_SMOKE)",
    )
    p.add_argument("--epochs", type=_number(int, 1, 10**6), default=None)
    p.add_argument("--beta", type=_number(float, 0, 1e6), default=None, help="weight of the CanonicalLoss")
    p.add_argument("--rotation", choices=("quat", "6d", "9d"), default=None)
    p.add_argument(
        "--point-noise",
        type=_number(float, 0, 180),
        default=None,
        metavar="DEG",
        help="largest rotational noise on the input points (0: none)",
    )
    p.add_argument("--no-canonical", action="store_true", help="the baseline without the canonical module")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=None,
        help="auto (the presets): bf16 where the hardware has it natively, else fp32",
    )
    p.add_argument("--seed", type=SEED, default=None)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="any TrainConfig field, nested ones dotted, after the flags above (repeatable): --set lr=3e-4 "
        "--set crop_masks='\"matched\"' --set model.crop.reject=true",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--init",
        default=None,
        metavar="CHECKPOINT",
        help="start a new run from this model's weights (fresh optimizer and schedule), e.g. naming epochs on a "
        "trained model (docs/training.md, row F6): --init data/checkpoints/caret_cpu.pt --set epochs=10 "
        "--set naming_epochs=10 --set model.crop.namer=true --set camera_noise=false",
    )
    p.add_argument("--stop-after", type=POSITIVE, default=None, help="stop after this many epochs (resume later)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=_train)


def _train_branches(args: argparse.Namespace) -> int:
    from caret.branch_training import BranchTrainingConfig, train_branches

    config = BranchTrainingConfig(crops=args.crops, seconds=args.seconds, batch_size=args.batch_size, lr=args.lr, own_masks=args.own_masks,
                                  eval_every=args.eval_every, parts=tuple(args.parts.split(",")), seed=args.seed, precision=args.precision,
                                  unmasked=args.unmasked, mask_head=args.mask_head)  # fmt: skip
    data = Path(args.data) if args.data else data_dir() / "caret"
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CaretError(f"--out {out} is a file: give a run folder (it will hold last.pt and log.json)")
    if _in_dataset_files(out, data):
        raise CaretError(
            f"--out {out} is the dataset's folder or lies among its frames or models ({data}): put runs outside them (e.g. runs/)"
        )
    eval_split = None if args.eval_split == "none" else args.eval_split
    train_branches(args.init, data, out, config, split=args.split, eval_split=eval_split, resume=args.resume, progress=not args.quiet,
                   stop_after=args.stop_after)  # fmt: skip
    print(f"checkpoint: {out / 'last.pt'}; log: {out / 'log.json'}")
    return 0


def _add_train_branches(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-branches",
        help="train a trained model's crop branches alone, on objects from all frames (docs/training.md, rows B; --resume)",
    )
    p.add_argument(
        "--init", required=True, metavar="CHECKPOINT", help="the trained model (a run's last.pt or an exported file)"
    )
    p.add_argument("--data", default=None, help="dataset folder (default: data/caret)")
    p.add_argument("--split", default="train")
    p.add_argument(
        "--eval-split", default="val_known", help="measured every --eval-every crops and at the end ('none': never)"
    )
    p.add_argument("--out", required=True, help="run folder (it will hold last.pt and log.json)")
    p.add_argument(
        "--crops", type=POSITIVE, default=120_000, help="the budget: crops seen (about 30 minutes on a 2-core CPU)"
    )
    p.add_argument(
        "--seconds",
        type=_number(float, 0, 10**7, above=True),
        default=None,
        help="a wall-clock budget instead of --crops",
    )
    p.add_argument(
        "--own-masks",
        type=_number(float, 0, 1),
        default=0.75,
        help="share of the crops cut at the model's own matched candidates",
    )
    p.add_argument("--batch-size", type=_number(int, 1, 4096), default=64)
    p.add_argument("--lr", type=_number(float, 0, 10, above=True), default=3e-4)
    p.add_argument(
        "--eval-every", type=_number(int, 0, 10**9), default=0, help="crops between measurements (0: at the end only)"
    )
    p.add_argument(
        "--parts",
        default="rotation,translation",
        help="the branches that learn: rotation (with the category head), translation",
    )
    p.add_argument("--seed", type=SEED, default=1)
    p.add_argument(
        "--precision", choices=PRECISIONS, default="fp32", help="the forward passes' autocast (rows B ran in fp32)"
    )
    p.add_argument(
        "--unmasked",
        action="store_true",
        help="widen the crop encoders to read the image unmasked beside the mask (row B10)",
    )
    p.add_argument(
        "--mask-head",
        action="store_true",
        help="give the crop translation a head that predicts the object's mask in the crop, trained with it (row R10)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--stop-after", type=POSITIVE, default=None, help="stop after this many steps in all (resume later)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=_train_branches)


def _evaluate(args: argparse.Namespace) -> int:
    from caret.evaluate import evaluate, format_report, write_report

    data = Path(args.data) if args.data else data_dir() / "caret"
    out = Path(args.out) if args.out else Path(args.checkpoint).with_name("evaluation.json")
    out = _output_file(out, inputs=(args.checkpoint,), kind="evaluation report (JSON)", is_kind=_is_report)
    if _in_dataset_files(out, data):
        raise CaretError(f"--out {out} lies among the dataset's frames or models ({data}): write reports outside them")
    if args.figures and (Path(args.figures).is_file() or _in_dataset_files(Path(args.figures), data)):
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


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--batch-size", type=_number(int, 1, 1024), default=8)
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
    _add_inference_settings(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=_evaluate)


_INFERENCE_FIELDS = (  # caret.train.INFERENCE_FIELDS, without importing torch here (a test keeps them equal)
    "model.heat_naming",
    "model.test_rolls",
    "model.foreground_opening",
    "model.zmap_depth",
    "model.split_merged",
    "model.refine_masks",
)


def _add_inference_settings(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                   help=f"change how the trained network's outputs are read (repeatable; only {', '.join(_INFERENCE_FIELDS)}), "
                        "e.g. --set model.heat_naming=2")  # fmt: skip


def _code_version() -> str:
    """The git commit of the working tree (``-dirty`` with uncommitted changes), else the package version."""
    import subprocess

    from caret import __version__

    try:
        root = Path(__file__).resolve().parent.parent
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return f"caret {__version__}"


def _export(args: argparse.Namespace) -> int:
    import datetime

    from caret.io import write_json
    from caret.train import config_of, export_weights, inference_override, load_checkpoint

    metadata = {
        "source": str(args.checkpoint),
        "command": args.command_line or "",
        "code_version": args.code_version or _code_version(),
        "exported": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if args.notes:
        metadata["notes"] = args.notes
    if Path(args.out).suffix == ".json":
        raise CaretError(
            f"--out {args.out} ends in .json, the name of the metadata written beside the weights: use e.g. model.pt"
        )
    out = _output_file(args.out, inputs=(args.checkpoint,), kind="exported checkpoint", is_kind=_is_exported)
    _output_file(
        out.with_suffix(".json"), inputs=(args.checkpoint,), kind="checkpoint metadata (JSON)", is_kind=_is_metadata
    )
    state = load_checkpoint(Path(args.checkpoint))
    config = inference_override(config_of(state, args.checkpoint), *args.set) if args.set else None
    metadata.update(epoch=state["epoch"], config=config.to_json() if config else json.loads(state["config"]))
    path = export_weights(args.checkpoint, args.out, metadata, config)
    if not args.no_check:
        import tempfile

        from caret.evaluate import check_figures

        print("export: rendering the check split (16 new frames) and evaluating the exported weights on it", flush=True)
        with tempfile.TemporaryDirectory() as workdir:
            metadata["check"] = {**check_figures(path, workdir), "tolerance": CHECK_TOLERANCE}
        print(f"check figures (tests/test_shipped_checkpoint.py): {metadata['check']}")
        path = export_weights(args.checkpoint, args.out, metadata, config)
    sidecar = write_json(path.with_suffix(".json"), metadata)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB: bf16 weights, config, log) and its metadata {sidecar}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="a small bf16 weights file (config, log, metadata) to ship from a training checkpoint"
    )
    p.add_argument("--checkpoint", required=True, help="a training checkpoint (last.pt)")
    p.add_argument("--out", required=True, help="file to write, e.g. data/checkpoints/caret_cpu.pt")
    p.add_argument("--command-line", default=None, help="the command that trained it, for the metadata")
    p.add_argument("--notes", default=None, help="free text for the metadata (data, seed, wall time)")
    p.add_argument("--code-version", default=None, help="the commit that trained it (default: this checkout's)")
    p.add_argument("--no-check", action="store_true", help="do not record the figures that the staleness test checks")
    _add_inference_settings(p)
    p.set_defaults(run=_export)


def _mosaic(args: argparse.Namespace) -> int:
    import cv2

    from caret.dataset import FrameStore
    from caret.io import write_bytes
    from caret.viz import image_mosaic

    if Path(args.out).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise CaretError(f"--out {args.out}: cannot write that kind of image; end the name in .png or .jpg")
    if _in_dataset_files(Path(args.out), Path(args.data)):
        raise CaretError(
            f"--out {args.out} lies among the dataset's frames or models ({args.data}): write the mosaic outside them"
        )
    out = _output_file(args.out, kind="image", is_kind=lambda p: cv2.imread(str(p)) is not None)
    store = FrameStore(args.data, args.split)
    images = [store.rgb(i) for i in range(min(args.count, len(store)))]
    ok, encoded = cv2.imencode(out.suffix.lower(), cv2.cvtColor(image_mosaic(images, args.columns), cv2.COLOR_RGB2BGR))
    write_bytes(out, encoded.tobytes())
    print(f"wrote {args.out}: {len(images)} frames of {args.data}/{args.split}")
    return 0


def _add_mosaic(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mosaic", help="tile the first frames of a dataset split into one image")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="train")
    p.add_argument("--count", type=_number(int, 1, 1000), default=12)
    p.add_argument("--columns", type=_number(int, 1, 100), default=4)
    p.add_argument("--out", required=True, help="image to write (.png or .jpg)")
    p.set_defaults(run=_mosaic)


def _stats(args: argparse.Namespace) -> int:
    import numpy as np

    from caret.dataset import FrameStore

    store = FrameStore(args.data, args.split)
    visib = np.array([a.visib_fract for i in range(len(store)) for a in store.annotations(i)])
    per_category: dict[str, list[float]] = {}
    for i in range(len(store)):
        for a in store.annotations(i):
            per_category.setdefault(store.models[a.obj_id].category, []).append(a.visib_fract)
    print(f"{args.data}/{args.split}: {len(store)} frames, {visib.size} annotated objects")
    print(f"visible fraction: mean {visib.mean():.3f}, median {np.median(visib):.3f}")
    for limit in (0.1, 0.2, 0.4, 0.6):
        print(f"  occluded by more than {limit:.0%}: {np.mean(visib < 1 - limit):6.1%}")
    print(f"  fully hidden or out of view (visible fraction 0): {np.mean(visib == 0):.1%}")
    for category, values in sorted(per_category.items()):
        print(f"  {category:<8} mean visible {np.mean(values):.3f} (n={len(values)})")
    return 0


def _add_stats(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("stats", help="occlusion statistics of a dataset split")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="train")
    p.set_defaults(run=_stats)


def _bench(args: argparse.Namespace) -> int:
    from caret.bench import BENCHES

    options = {"preset": args.preset} if args.target == "train" else {}
    print(f"caret bench {args.target}: measuring (the figures follow when it is done)", flush=True)
    print(BENCHES[args.target](frames=args.frames, workers=args.workers, size=args.size, data=args.data, **options))
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from caret.bench import BENCHES

    p = sub.add_parser("bench", help="speed benchmarks that print figures")
    p.add_argument("target", choices=sorted(BENCHES), help="what to measure")
    p.add_argument(
        "--frames",
        type=_number(int, 1, 10**5),
        default=64,
        help="generate/load: frames to write; rest: objects per category",
    )
    p.add_argument("--workers", type=_number(int, 1, 256), default=2, help="generate/load: processes")
    p.add_argument("--size", type=_number(int, 32, MAX_IMAGE_SIZE), default=256, help="generate/load: image size")
    p.add_argument("--data", default=None, help="load: an existing dataset folder (default: write a temporary one)")
    p.add_argument(
        "--preset", choices=("cpu", "cpu_roi", "paper"), default="cpu", help="train: the training preset to time"
    )
    p.set_defaults(run=_bench)


def _rotation_ladder(args: argparse.Namespace) -> int:
    from caret.crop_rotation import CropRotationConfig
    from caret.ladder import LadderConfig, run_ladder

    branch = CropRotationConfig(
        crop_size=args.crop_size, width=args.width, hypotheses=args.hypotheses, bins=args.bins, masked=not args.no_mask,
        allocentric=not args.egocentric, inplane_deg=args.inplane, jitter=not args.no_jitter,
    )  # fmt: skip
    config = LadderConfig(branch=branch, seconds=args.seconds, batch_size=args.batch_size, lr=args.lr, train_frames=args.frames, seed=args.seed,
                           eval_every_s=args.eval_every)  # fmt: skip
    out = Path(args.out) if args.out else runs_dir() / "rotation_ladder.json"
    out = _output_file(out, inputs=(args.data,), kind="ladder log (JSON)", is_kind=lambda p: _json_with(p, "log"))
    print(
        f"caret rotation-ladder: reading the objects of {args.data}, then training for {args.seconds:g} s", flush=True
    )
    result = run_ladder(args.data, config, train_split=args.split, test_split=args.test_split, out=out)
    print(f"wrote {out} ({result['samples_per_second']} samples/s)")
    return 0


def _add_rotation_ladder(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rotation-ladder",
        help="train the crop rotation branch for a time budget; per-category errors on fit and test objects",
    )
    p.add_argument("--data", required=True, help="a dataset folder written by generate")
    p.add_argument("--split", default="train")
    p.add_argument("--test-split", default="test_known")
    p.add_argument("--frames", type=POSITIVE, default=2000, help="first frames of the training split to use")
    p.add_argument(
        "--seconds", type=_number(float, 0, 10**6, above=True), default=300.0, help="wall-clock training budget"
    )
    p.add_argument(
        "--eval-every", type=_number(float, 0, 10**6, above=True), default=60.0, help="seconds between evaluations"
    )
    p.add_argument("--batch-size", type=_number(int, 1, 4096), default=64)
    p.add_argument("--lr", type=_number(float, 0, 10, above=True), default=1e-3)
    p.add_argument("--crop-size", type=_number(int, 16, 512), default=64)
    p.add_argument("--width", type=_number(int, 1, 512), default=32)
    p.add_argument("--hypotheses", type=_number(int, 1, 64), default=1)
    p.add_argument(
        "--bins",
        type=_number(int, 0, 8192),
        default=0,
        help="anchor rotations scored by cross-entropy, each with a residual (0: plain regression)",
    )
    p.add_argument(
        "--inplane", type=_number(float, 0, 180), default=180.0, help="in-plane roll augmentation, degrees (0: none)"
    )
    p.add_argument("--no-mask", action="store_true", help="RGB crops without the object's mask")
    p.add_argument("--egocentric", action="store_true", help="affine crops and camera-frame labels")
    p.add_argument("--no-jitter", action="store_true", help="crops at the exact boxes")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", default=None, help="JSON log (default: runs/rotation_ladder.json)")
    p.set_defaults(run=_rotation_ladder)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m caret",
        description="CaRET: category-level 6D object pose estimation with a learned canonical frame.",
        epilog=EPILOG,
    )
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for add in (
        _add_quickstart,
        _add_race,
        _add_generate,
        _add_train,
        _add_train_branches,
        _add_evaluate,
        _add_export,
        _add_mosaic,
        _add_stats,
        _add_bench,
        _add_rotation_ladder,
    ):
        add(sub)
    return parser


def _one_line(err: BaseException) -> str:
    """The message on one line; for an error re-raised from a DataLoader worker, the worker's own message."""
    text = str(err)
    if "Original Traceback" in text:  # torch's ExceptionWrapper: the original error is the last line
        text = text.strip().splitlines()[-1].split(": ", 1)[-1]
    return " ".join(text.split()) or type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; user errors print one ``error: what; what to do`` line and return non-zero.

    ``--debug`` anywhere on the line (or ``CARET_DEBUG=1``) lets every exception through with its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or bool(os.environ.get("CARET_DEBUG"))
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return args.run(args)
    except UsageError as err:
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        print(
            "error: interrupted; every file written so far is complete: rerun the same command to continue (train: add --resume)",
            file=sys.stderr,
        )
        return 130
    except (CaretError, ValueError, OSError) as err:  # bad input: the message says what to do
        if debug:
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return 1
    except Exception as err:
        if debug:
            raise
        print(
            f"error: unexpected {type(err).__name__}: {_one_line(err)} (rerun with --debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
