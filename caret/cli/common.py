"""What the subcommands share: the parser that raises usage errors, checked number types, and the checks of an
output path (not a folder, not an input, not among a dataset's own files, and of the kind it replaces)."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
from pathlib import Path

from caret import __version__
from caret.errors import CaretError
from caret.runtime import repo_root

EPILOG = "Start with: python -m caret quickstart (then the notebooks, in order). --debug (or CARET_DEBUG=1) shows tracebacks."

MAX_SCENES = 1_000_000
"""The most frames one ``generate`` call writes (about 100 GB at 256 x 256); split larger sets with ``--start``."""
MAX_IMAGE_SIZE = 2048
"""The largest ``--size``: pybullet's renderer fails beyond it on these machines."""


class UsageError(CaretError):
    """A command line that argparse refuses."""


class Parser(argparse.ArgumentParser):
    """argparse with its usage errors raised as one ``error:`` line (by :func:`main`), not usage text + exit."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message}; see {self.prog} --help")


def number(kind: type, low: float | None = None, high: float | None = None, *, above: bool = False):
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


POSITIVE = number(int, 1)


SEED = number(int, 0, 2**32 - 1)


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies below it (after resolving links)."""
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def in_dataset_files(path: Path, data: Path) -> bool:
    """Whether ``path`` is a dataset's folder or lies among its own files: its splits' frames or its models."""
    from caret.dataset import MODEL_FOLDERS

    if not data.is_dir():
        return False
    if path.exists() and path.resolve() == data.resolve():
        return True
    parts = [p for p in data.iterdir() if p.is_dir() and ((p / "split.json").exists() or p.name in MODEL_FOLDERS)]
    return any(_inside(path, part) for part in parts)


def check_run_folder(out: Path, data: Path, *, holds: str) -> None:
    """Refuse a training run's ``--out`` that is a file, the dataset's folder, or among its frames or models.

    Raises:
        CaretError: with what to do; ``holds`` names the files the run will write.
    """
    if out.exists() and not out.is_dir():
        raise CaretError(f"--out {out} is a file: give a run folder (it will hold {holds})")
    if in_dataset_files(out, data):
        raise CaretError(
            f"--out {out} is the dataset's folder or lies among its frames or models ({data}): put runs outside them (e.g. runs/)"
        )


def output_file(path: str | Path, *, inputs: tuple = (), kind: str, is_kind=None) -> Path:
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


def json_with(path: Path, key: str) -> bool:
    """Whether ``path`` holds a JSON object with ``key`` (an output of that kind, which may be replaced)."""
    try:
        return isinstance(record := json.loads(path.read_text()), dict) and key in record
    except (OSError, ValueError):
        return False


def is_report(path: Path) -> bool:
    return json_with(path, "splits")


def is_metadata(path: Path) -> bool:
    return json_with(path, "code_version")


def is_exported(path: Path) -> bool:
    from caret.train import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(path).get("kind") == "weights"
    except CheckpointError:
        return False


INFERENCE_FIELDS = (  # caret.train.INFERENCE_FIELDS, without importing torch here (a test keeps them equal)
    "model.heat_naming",
    "model.test_rolls",
    "model.foreground_opening",
    "model.zmap_depth",
    "model.split_merged",
    "model.refine_masks",
)


def add_inference_settings(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                   help=f"change how the trained network's outputs are read (repeatable; only {', '.join(INFERENCE_FIELDS)}), "
                        "e.g. --set model.heat_naming=2")  # fmt: skip


def code_version() -> str:
    """The git commit of the working tree (``-dirty`` with uncommitted changes), else the package version."""
    try:
        root = repo_root()
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return f"caret {__version__}"
