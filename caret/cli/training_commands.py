"""The training subcommands: ``train`` (CaRET), ``train-branches`` (a trained model's crop branches alone),
``rotation-ladder`` (the crop rotation branch alone for a time budget) and ``race`` (notebook 01's rotation race)."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from caret.cli.common import (
    POSITIVE,
    SEED,
    check_run_folder,
    json_with,
    number,
    output_file,
)
from caret.errors import CaretError
from caret.runtime import PRECISIONS, SMOKE, data_dir, runs_dir


def _train(args: argparse.Namespace) -> int:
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
    check_run_folder(out, data, holds="last.pt, log.jsonl and config.json")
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


def add_train(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--epochs", type=number(int, 1, 10**6), default=None)
    p.add_argument("--beta", type=number(float, 0, 1e6), default=None, help="weight of the CanonicalLoss")
    p.add_argument("--rotation", choices=("quat", "6d", "9d"), default=None)
    p.add_argument(
        "--point-noise",
        type=number(float, 0, 180),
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
    check_run_folder(out, data, holds="last.pt and log.json")
    eval_split = None if args.eval_split == "none" else args.eval_split
    train_branches(args.init, data, out, config, split=args.split, eval_split=eval_split, resume=args.resume, progress=not args.quiet,
                   stop_after=args.stop_after)  # fmt: skip
    print(f"checkpoint: {out / 'last.pt'}; log: {out / 'log.json'}")
    return 0


def add_train_branches(sub: argparse._SubParsersAction) -> None:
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
        type=number(float, 0, 10**7, above=True),
        default=None,
        help="a wall-clock budget instead of --crops",
    )
    p.add_argument(
        "--own-masks",
        type=number(float, 0, 1),
        default=0.75,
        help="share of the crops cut at the model's own matched candidates",
    )
    p.add_argument("--batch-size", type=number(int, 1, 4096), default=64)
    p.add_argument("--lr", type=number(float, 0, 10, above=True), default=3e-4)
    p.add_argument(
        "--eval-every", type=number(int, 0, 10**9), default=0, help="crops between measurements (0: at the end only)"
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
    out = output_file(out, inputs=(args.data,), kind="ladder log (JSON)", is_kind=lambda p: json_with(p, "log"))
    print(
        f"caret rotation-ladder: reading the objects of {args.data}, then training for {args.seconds:g} s", flush=True
    )
    result = run_ladder(args.data, config, train_split=args.split, test_split=args.test_split, out=out)
    print(f"wrote {out} ({result['samples_per_second']} samples/s)")
    return 0


def add_rotation_ladder(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rotation-ladder",
        help="train the crop rotation branch for a time budget; per-category errors on fit and test objects",
    )
    p.add_argument("--data", required=True, help="a dataset folder written by generate")
    p.add_argument("--split", default="train")
    p.add_argument("--test-split", default="test_known")
    p.add_argument("--frames", type=POSITIVE, default=2000, help="first frames of the training split to use")
    p.add_argument(
        "--seconds", type=number(float, 0, 10**6, above=True), default=300.0, help="wall-clock training budget"
    )
    p.add_argument(
        "--eval-every", type=number(float, 0, 10**6, above=True), default=60.0, help="seconds between evaluations"
    )
    p.add_argument("--batch-size", type=number(int, 1, 4096), default=64)
    p.add_argument("--lr", type=number(float, 0, 10, above=True), default=1e-3)
    p.add_argument("--crop-size", type=number(int, 16, 512), default=64)
    p.add_argument("--width", type=number(int, 1, 512), default=32)
    p.add_argument("--hypotheses", type=number(int, 1, 64), default=1)
    p.add_argument(
        "--bins",
        type=number(int, 0, 8192),
        default=0,
        help="anchor rotations scored by cross-entropy, each with a residual (0: plain regression)",
    )
    p.add_argument(
        "--inplane", type=number(float, 0, 180), default=180.0, help="in-plane roll augmentation, degrees (0: none)"
    )
    p.add_argument("--no-mask", action="store_true", help="RGB crops without the object's mask")
    p.add_argument("--egocentric", action="store_true", help="affine crops and camera-frame labels")
    p.add_argument("--no-jitter", action="store_true", help="crops at the exact boxes")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", default=None, help="JSON log (default: runs/rotation_ladder.json)")
    p.set_defaults(run=_rotation_ladder)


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


def add_race(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("race", help="the rotation race of notebook 01 (quat / 6d / 9d): a table and figures")
    p.add_argument(
        "--steps",
        type=number(int, 1, 10**6),
        default=None,
        help="training steps per representation (default 600; 20 under CARET_SMOKE)",
    )
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", default=None, help="output folder (default: runs/race)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_race)
