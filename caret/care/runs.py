"""Cached CaRE runs: a run's log and weights in a folder, trained once and loaded after (:func:`run_or_load`)."""

from __future__ import annotations

import io
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from caret.care.data import CareData
from caret.care.training import CareTrainConfig, train_care
from caret.io import write_bytes, write_json
from caret.models import CaRE
from caret.runtime import runs_dir

RUN_FORMAT = 1
"""Version of the ``result.pt`` layout written by :func:`run_or_load`."""

# ---------------------------------------------------------------------------------------------
# Cached runs
# ---------------------------------------------------------------------------------------------


@dataclass
class CareRun:
    """A trained CaRE run (:func:`run_or_load`).

    Attributes:
        name: the run's name (its folder).
        config: the training settings.
        model: the trained network, eval mode, on the CPU.
        log: the training log (:func:`train_care`).
        path: the folder with ``result.pt`` and ``log.json``.
        status: ``"trained"`` or ``"loaded"``.
        seconds: training time (of the original run when loaded).
    """

    name: str
    config: CareTrainConfig
    model: CaRE
    log: list[dict]
    path: Path
    status: str
    seconds: float = 0.0
    record: dict = field(default_factory=dict)


def _run_record(name: str, config: CareTrainConfig, train_data: CareData, val_data: CareData | None) -> dict[str, Any]:
    return {
        "format": RUN_FORMAT,
        "name": name,
        "config": config.to_json(),
        "train_data": train_data.settings(),
        "val_data": None if val_data is None else val_data.settings(),
    }


def _load_run(path: Path, record: dict[str, Any]) -> tuple[dict, list[dict], float] | None:
    """The state dict, log and seconds of ``path/result.pt`` if it is readable and matches ``record``."""
    if not (path / "result.pt").is_file():
        return None
    try:
        state = torch.load(path / "result.pt", map_location="cpu", weights_only=True)
        stored = json.loads(state["record"])
        log = json.loads(state["log"])
    except Exception as err:  # torch raises several types for a damaged file
        warnings.warn(f"{path / 'result.pt'} is damaged ({type(err).__name__}: {err}); training again", stacklevel=3)
        return None
    if stored != json.loads(json.dumps(record)):
        return None
    return state["model"], log, float(state.get("seconds", 0.0))


def run_or_load(
    name: str,
    config: CareTrainConfig,
    train_data: CareData,
    val_data: CareData | None = None,
    *,
    root: str | Path | None = None,
    retrain: bool = False,
    progress: bool = False,
) -> CareRun:
    """Load the run ``root / name`` if it was trained with the same settings and data; otherwise train it.

    ``root / name / result.pt`` holds the state dict, the log and a record of the settings (the training
    config and both datasets' configs); ``log.json`` a readable copy of the record and the log. Both are written
    atomically. A run with other settings, or a damaged file, is trained again and overwritten.

    Args:
        name: the run's folder name.
        config: the training settings.
        train_data: training frames; val_data: validation frames (optional).
        root: the parent folder; default ``caret.runs_dir() / "care"``.
        retrain: train even if a matching result exists.
        progress: show progress bars while training.

    Returns:
        A :class:`CareRun` (model on the CPU, eval mode; ``status`` says whether it was trained or loaded).
    """
    path = (Path(root) if root is not None else runs_dir() / "care") / name
    record = _run_record(name, config, train_data, val_data)
    found = None if retrain else _load_run(path, record)
    if found is not None:
        state, log, seconds = found
        model = CaRE(config.model)
        model.load_state_dict(state)
        model.eval()
        return CareRun(name, config, model, log, path, "loaded", seconds, record)
    began = time.perf_counter()
    model, log = train_care(config, train_data, val_data, progress=progress)
    seconds = time.perf_counter() - began
    model = model.cpu().eval()
    buffer = io.BytesIO()
    torch.save(
        {
            "record": json.dumps(record, sort_keys=True),
            "log": json.dumps(log),
            "model": model.state_dict(),
            "seconds": seconds,
        },
        buffer,
    )
    write_bytes(path / "result.pt", buffer.getvalue())
    write_json(path / "log.json", {"record": record, "log": log, "seconds": seconds})
    return CareRun(name, config, model, log, path, "trained", seconds, record)
