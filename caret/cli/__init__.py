"""The command line: ``python -m caret SUBCOMMAND`` (``--help`` lists them).

Each subcommand is one ``add_*`` function that registers its parser and the function it runs, in the module of
its kind: :mod:`~caret.cli.data_commands` (``generate``, ``mosaic``, ``stats``),
:mod:`~caret.cli.training_commands` (``train``, ``train-branches``, ``rotation-ladder``, ``race``) and
:mod:`~caret.cli.evaluation_commands` (``quickstart``, ``evaluate``, ``export``, ``bench``); what they share is in
:mod:`~caret.cli.common`. This module builds the parser and runs one subcommand with its errors on one line.

The functions that run a subcommand import the modules it needs (the only imports inside functions in
``caret``): ``python -m caret --help`` or a mistyped flag then answers in about 3 s instead of the 8 s that importing
the training, evaluation, dataset and benchmark modules takes on the 2-core machine (measured 2026-12-24).
"""

from __future__ import annotations

import argparse
import os
import sys

from caret.cli.common import EPILOG, Parser, UsageError
from caret.cli.data_commands import add_generate, add_mosaic, add_stats
from caret.cli.evaluation_commands import add_bench, add_evaluate, add_export, add_quickstart
from caret.cli.training_commands import add_race, add_rotation_ladder, add_train, add_train_branches
from caret.errors import CaretError

__all__ = ["UsageError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="python -m caret",
        description="CaRET: category-level 6D object pose estimation with a learned canonical frame.",
        epilog=EPILOG,
    )
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for add in (
        add_quickstart,
        add_race,
        add_generate,
        add_train,
        add_train_branches,
        add_evaluate,
        add_export,
        add_mosaic,
        add_stats,
        add_bench,
        add_rotation_ladder,
    ):
        add(sub)
    return parser


def one_line(err: BaseException) -> str:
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
        print(f"error: {one_line(err)}", file=sys.stderr)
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
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 1
    except Exception as err:
        if debug:
            raise
        print(
            f"error: unexpected {type(err).__name__}: {one_line(err)} (rerun with --debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1
