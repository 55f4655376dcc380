"""The command line: ``python -m caret SUBCOMMAND`` (``--help`` lists them).

Each subcommand is one ``_add_*`` function that registers its parser and the function it runs. Later
subsystems join the same way: ``generate`` (the dataset), ``train`` and ``evaluate``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from caret.runtime import SMOKE, runs_dir

PLANNED = "planned, not yet available: generate (datasets), train (CaRET), evaluate (tables)"


def _quickstart(args: argparse.Namespace) -> int:
    from caret.io import write_bytes, write_json
    from caret.race import RaceConfig, race_table, run_race
    from caret.viz import plot_error_histograms, plot_race, save_figure

    steps = args.steps if args.steps is not None else (20 if SMOKE else 600)
    config = RaceConfig(steps=steps, eval_every=max(1, steps // 20), seed=args.seed)
    out = Path(args.out) if args.out else runs_dir() / "quickstart"
    print(f"caret quickstart: the rotation race (quat / 6d / 9d), {steps} steps each, seed {args.seed}")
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
    print(f"wrote {out / 'race.png'}, {out / 'race_errors.png'}, {out / 'race.json'} in {time.perf_counter() - start:.0f} s")
    return 0


def _add_quickstart(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("quickstart", help="the first thing to run: a small rotation race, a table and a figure")
    p.add_argument("--steps", type=int, default=None, help="training steps per representation (default 600; 20 under CARET_SMOKE)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default: runs/quickstart)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_quickstart)


def _bench(args: argparse.Namespace) -> int:
    from caret.bench import BENCHES

    print(BENCHES[args.target]())
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from caret.bench import BENCHES

    p = sub.add_parser("bench", help="speed benchmarks that print figures")
    p.add_argument("target", choices=sorted(BENCHES), help="what to measure")
    p.set_defaults(run=_bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m caret",
        description="CaRET: category-level 6D object pose estimation with a learned canonical frame.",
        epilog=PLANNED,
    )
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for add in (_add_quickstart, _add_bench):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
