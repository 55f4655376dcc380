"""Measured figures that a notebook's prose quotes, kept in a results file beside the command that measured them.

A notebook that quotes numbers from a full-size run (minutes or hours of training: more than the test suite's
smoke mode can afford) collects them in a flat ``{name: number}`` dict in a cell, and the full-size run writes that
dict to ``docs/results/`` with :func:`save_measured`. The markdown that follows quotes the file, and a test
(``tests/test_notebook_prose.py``) fails when one of its numbers matches none of the file's figures, so the
prose cannot drift from what was measured. In any run, :func:`compare_measured` sets this run's figures beside
the committed ones: a reader sees at once whether their machine reproduced them.
"""

from __future__ import annotations

import datetime
import math
import numbers
import os
import platform
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from caret.io import read_json, write_json
from caret.runtime import device, repo_root

MEASURED_FORMAT = 1
"""Version of the results file's layout (``format`` in the file)."""


def results_dir() -> Path:
    """The folder of committed results: ``docs/results/`` of the checkout."""
    return repo_root() / "docs" / "results"


def describe_machine() -> str:
    """The machine figures are measured on, in words: CPU model, cores, torch's threads, the device, torch's version."""
    cpu = platform.processor() or platform.machine()
    try:
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]  # fmt: skip
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} on {torch.get_num_threads()} thread(s), "
        f"device {device().type}"
    )


def _check_figures(figures: Mapping[str, Any], what: str, finite: bool = True) -> dict[str, float]:
    """``figures`` as ``{str: float}``, or a ValueError that names the entry that is not a (``finite``) number."""
    checked = {}
    for name, value in figures.items():
        if not isinstance(name, str) or isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"{what}: {name!r} = {value!r} is not a number (figures are a flat dict of numbers)")
        if finite and not math.isfinite(value):
            raise ValueError(f"{what}: {name!r} = {value!r} is not finite")
        checked[name] = float(value)
    return checked


def save_measured(
    path: str | Path,
    figures: Mapping[str, float],
    *,
    command: str,
    settings: Mapping[str, float],
    note: str = "",
) -> Path:
    """Write a full-size run's figures atomically (JSON, sorted keys).

    Args:
        path: the results file, e.g. ``results_dir() / "notebook06.json"``.
        figures: ``{name: number}`` what the run measured (errors, accuracies, losses, seconds).
        command: the exact command that ran it.
        settings: ``{name: number}`` the settings the prose also quotes (image size, epochs, thresholds), so
            the prose can be checked against them too.
        note: anything else a reader needs to repeat the run (the machine is recorded by itself).

    Returns:
        The path written.
    """
    record = {
        "format": MEASURED_FORMAT,
        "command": command,
        "date": datetime.date.today().isoformat(),
        "machine": describe_machine(),
        "note": note,
        "settings": _check_figures(settings, f"{path} settings"),
        "figures": _check_figures(figures, f"{path} figures"),
    }
    return write_json(path, record)


def load_measured(path: str | Path) -> dict[str, Any]:
    """Read a results file written by :func:`save_measured`.

    Returns:
        The record: ``command``, ``date``, ``machine``, ``note``, ``settings`` and ``figures`` (both ``{name: float}``).

    Raises:
        ValueError: the file is not such a record (the message says which key is missing).
    """
    record = read_json(path)
    if not isinstance(record, dict):
        raise ValueError(f"{path} is not a results file of caret.measured (not a JSON object): regenerate it")
    missing = [key for key in ("format", "command", "settings", "figures") if key not in record]
    if missing:
        raise ValueError(f"{path} is not a results file of caret.measured (no {', '.join(missing)}): regenerate it")
    if record["format"] != MEASURED_FORMAT:
        raise ValueError(f"{path} has format {record['format']}, this caret reads {MEASURED_FORMAT}: regenerate it")
    record["settings"] = _check_figures(record["settings"], f"{path} settings")
    record["figures"] = _check_figures(record["figures"], f"{path} figures")
    return record


def compare_measured(figures: Mapping[str, float], committed: Mapping[str, float], digits: int = 3) -> str:
    """A table of this run's figures beside the committed ones, one line per name of either.

    Args:
        figures: ``{name: number}`` measured now.
        committed: ``{name: number}`` from the results file (``load_measured(path)["figures"]``).
        digits: significant digits shown.

    Returns:
        The table as text; a figure missing on one side shows as ``-``.
    """

    def show(table: Mapping[str, float], name: str) -> str:
        return f"{table[name]:.{digits}g}" if name in table else "-"

    names = list(committed) + [name for name in figures if name not in committed]
    width = max((len(name) for name in names), default=6)
    lines = [f"{'figure':<{width}}  {'committed':>10}  {'this run':>10}"]
    lines += [f"{name:<{width}}  {show(committed, name):>10}  {show(figures, name):>10}" for name in names]
    return "\n".join(lines)


def notebook_command(notebook: str) -> str:
    """The command that runs ``notebooks/<notebook>`` at full size and writes its results file."""
    return (
        "CARET_SMOKE=0 jupyter nbconvert --to notebook --execute --ExecutePreprocessor.timeout=1800 "
        f"notebooks/{notebook}, with WRITE_RESULTS = True in the parameters cell"
    )


def notebook_results(
    notebook: str, figures: Mapping[str, float], *, settings: Mapping[str, float], write: bool, note: str = ""
) -> str:
    """A notebook's results file: written from this run's figures when ``write``, then compared with this run.

    The file is ``docs/results/notebookNN.json`` for ``notebook`` ``"NN_title.ipynb"``, the file its markdown cites.

    Args:
        notebook: the notebook's file name, e.g. ``"06_care_rotation_only.ipynb"``.
        figures: ``{name: number}`` this run's figures.
        settings: ``{name: number}`` the settings the prose quotes.
        write: write the file (a full-size run with ``WRITE_RESULTS = True``); never in smoke mode, whose
            numbers mean nothing.
        note: free text for the file (e.g. the seed).

    Returns:
        The text to print: the committed file's command, date and machine, and :func:`compare_measured`'s table.
    """
    path = results_dir() / f"notebook{notebook.split('_', 1)[0]}.json"
    # numbers in every run, so that smoke mode finds a wrong one; finite when written (a tiny run may measure NaN)
    figures = _check_figures(figures, f"{notebook}'s figures", finite=write)
    settings = _check_figures(settings, f"{notebook}'s settings", finite=write)
    if write:
        save_measured(path, figures, command=notebook_command(notebook), settings=settings, note=note)
    committed = load_measured(path)
    about = ", ".join(str(committed.get(key, "?")) for key in ("date", "machine", "note"))
    header = f"{path.name}: {committed['command']}\n({about})"
    return header + "\n" + compare_measured(figures, committed["figures"])
