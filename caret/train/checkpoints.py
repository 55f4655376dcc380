"""Checkpoints: written atomically every epoch, loaded with clear errors, exported as packed bf16 weights with their logs."""

from __future__ import annotations

import io
import json
import lzma
import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from caret.errors import CaretError
from caret.io import write_bytes
from caret.train.config import INFERENCE_FIELDS, TrainConfig


class CheckpointError(CaretError, RuntimeError):
    """A checkpoint that cannot be used: corrupt, or written for another configuration."""


def config_of(state: dict, path: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` stored in a checkpoint ``state`` read from ``path``.

    Raises:
        CheckpointError: for a config of another caret version (fields this one does not know).
    """
    try:
        return TrainConfig.from_json(json.loads(state["config"]))
    except (TypeError, ValueError, KeyError) as err:
        raise foreign_checkpoint(path, err) from None


def foreign_checkpoint(path: str | Path, err: Exception) -> CheckpointError:
    """The error for a checkpoint whose config fields or weights are another caret version's."""
    detail = " ".join(str(err).split())[:200]
    return CheckpointError(
        f"{path} was written by another version of caret ({type(err).__name__}: {detail}); train it again with this one"
    )


def save_checkpoint(
    path: Path,
    model,
    optimizer,
    scheduler,
    epoch: int,
    config: TrainConfig,
    log: list[dict],
    earlier_logs: list[list[dict]] = (),
    extra: dict[str, Any] | None = None,
) -> None:
    """Write everything needed to continue after ``epoch`` epochs, atomically (loadable with weights_only).
    ``earlier_logs``: the logs of the runs this one started from (``init``), oldest first (:func:`training_history`).
    ``extra``: more entries (strings and tensors), e.g. :func:`caret.branch_training.train_branches`' progress."""
    state = {
        "format": 1,
        "epoch": epoch,
        "config": json.dumps(config.to_json(), sort_keys=True),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "log": json.dumps(log),
        "earlier_logs": json.dumps(list(earlier_logs)),
        **(extra or {}),
    }
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_bytes(path, buffer.getvalue())


def export_weights(
    checkpoint: str | Path, out: str | Path, metadata: dict | None = None, config: TrainConfig | None = None
) -> Path:
    """A small file to ship from a training checkpoint: the weights in bfloat16 (half the bytes; the
    network trains under bf16 autocast anyway), the config, the log, the logs of the runs it started from
    (``earlier_logs``, :func:`training_history`; both lzma-packed, as each ``train`` run adds some 200 kB of canonical
    poses) and ``metadata`` (command, code version, evaluation), without the optimizer. :func:`load_checkpoint`
    reads it; ``--resume`` refuses it.
    ``config``: the config to store instead of the checkpoint's (one of :func:`inference_override`).

    Evaluate the exported file, not the checkpoint: its weights are rounded.
    """
    state = load_checkpoint(Path(checkpoint))
    if config is not None:
        state["config"] = json.dumps(config.to_json(), sort_keys=True)
    weights = {k: v.to(torch.bfloat16) for k, v in state["model"].items() if v.is_floating_point()}
    others = {k: v for k, v in state["model"].items() if not v.is_floating_point()}
    exported = {"format": 1, "kind": "weights", "epoch": state["epoch"], "config": state["config"], "model": others,
                "packed_weights": _pack_bf16(weights), "packed_logs": _pack_logs(state["log"], state.get("earlier_logs", "[]")),
                "metadata": json.dumps(metadata or {}, sort_keys=True)}  # fmt: skip
    buffer = io.BytesIO()
    torch.save(exported, buffer)
    return write_bytes(Path(out), buffer.getvalue())


_CODECS = {  # name -> (compress, decompress); files written before "codec" was stored are zlib's
    "zlib": (lambda data: zlib.compress(data, 9), zlib.decompress),
    "lzma": (lambda data: lzma.compress(data, preset=9 | lzma.PRESET_EXTREME), lzma.decompress),
}


def _pack_bf16(weights: dict[str, Tensor], codec: str = "lzma") -> dict[str, Any]:
    """bfloat16 tensors, losslessly smaller: their high bytes (sign, exponent) and low bytes (mantissa) apart,
    each compressed (the shipped model's 25.5 MB of bf16 weights pack to 17.6 MB with lzma, 18.1 with zlib; row F6b's
    33 MB, whose namer is a lightly trained copy of an encoder, to 21.2 and 23.6)."""
    compress = _CODECS[codec][0]
    flat = (
        torch.cat([v.detach().cpu().contiguous().view(torch.int16).flatten() for v in weights.values()])
        .numpy()
        .view(np.uint8)
    )
    planes = {
        name: torch.frombuffer(bytearray(compress(flat[i::2].tobytes())), dtype=torch.uint8)
        for i, name in enumerate(("low", "high"))
    }
    return {"names": list(weights), "shapes": [list(v.shape) for v in weights.values()], "codec": codec, **planes}


def _pack_logs(log: str, earlier_logs: str) -> Tensor:
    """A checkpoint's two log strings (JSON), lzma-compressed into one byte tensor (2.3 MB -> 0.12 MB for the
    shipped model's); :func:`_unpack_logs` reads them back."""
    return torch.frombuffer(bytearray(_CODECS["lzma"][0](json.dumps([log, earlier_logs]).encode())), dtype=torch.uint8)


def _unpack_logs(packed: Tensor) -> tuple[str, str]:
    """The inverse of :func:`_pack_logs`: ``(log, earlier_logs)``.

    Raises:
        ValueError: where the bytes do not hold two log strings.
    """
    logs = json.loads(_CODECS["lzma"][1](packed.numpy().tobytes()))
    if not (isinstance(logs, list) and len(logs) == 2 and all(isinstance(log, str) for log in logs)):
        raise ValueError("packed_logs does not hold two log strings")
    return logs[0], logs[1]


def _unpack_bf16(packed: dict[str, Any]) -> dict[str, Tensor]:
    """The inverse of :func:`_pack_bf16`."""
    decompress = _CODECS[packed.get("codec", "zlib")][1]
    low, high = (np.frombuffer(decompress(packed[name].numpy().tobytes()), np.uint8) for name in ("low", "high"))
    values = torch.from_numpy(np.stack((low, high), -1).reshape(-1).copy()).view(torch.int16).view(torch.bfloat16)
    sizes = [math.prod(shape) for shape in packed["shapes"]]
    return {name: v.reshape(shape) for name, v, shape in zip(packed["names"], values.split(sizes), packed["shapes"])}


def _normalised(record: dict) -> dict:
    """A stored config as this version writes it (fields added since then take their defaults); the record
    itself where it no longer reads (the mismatch is then reported key by key)."""
    try:
        return json.loads(json.dumps(TrainConfig.from_json(record).to_json()))
    except (TypeError, ValueError, KeyError):
        return record


_RESUMABLE_ACROSS = ("precision", *INFERENCE_FIELDS)
"""Config fields (dotted) a run may change when it resumes: how fast it computes or how its outputs are read,
not what it learns (a run of the ``bf16`` presets of before ``"auto"`` resumes under ``"auto"``; each log row's
``bf16`` says how its epoch ran). The inference fields only where training does not read them: none where it
trains on its own named objects (``crop_masks="predicted"``), and not ``model.foreground_opening`` where it cuts
crops at its own candidates at all (``"matched"`` crops, which ``crop.reject`` needs, or naming epochs)."""


def _resumable_across(config: TrainConfig) -> tuple[str, ...]:
    if config.crop_masks == "predicted":
        return tuple(k for k in _RESUMABLE_ACROSS if k not in INFERENCE_FIELDS)
    if config.crop_masks == "matched" or config.naming_epochs:  # the candidates depend on the opening
        return tuple(k for k in _RESUMABLE_ACROSS if k != "model.foreground_opening")
    return _RESUMABLE_ACROSS


def _dotted(record: dict, prefix: str = "") -> dict[str, Any]:
    """A nested config record as ``{"model.crop.bins": 512, ...}``."""
    flat = {}
    for key, value in record.items():
        flat.update(_dotted(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return flat


def run_logs(state: dict) -> list[list[dict]]:
    """Every run's log in a checkpoint, oldest first, its own last: the runs it started from (``train(init=...)``)
    and its own. ``state``: as :func:`load_checkpoint` reads it (files written before the earlier runs' logs were
    kept hold their own log only)."""
    return json.loads(state.get("earlier_logs", "[]")) + [json.loads(state["log"])]


def training_history(state: dict) -> list[dict]:
    """A checkpoint's whole training as one log: the logs of the runs it started from (``train(init=...)``),
    oldest first, then its own; each row with ``epoch`` counted on across the runs and ``run`` (0: the first).
    Steps outside ``train`` leave no rows (``docs/ladder/finetune_predicted_masks.py`` keeps the log it read).

    Args:
        state: a checkpoint as :func:`load_checkpoint` reads it (:func:`run_logs`).
    """
    rows, done = [], 0
    for run, log in enumerate(run_logs(state)):
        rows += [{**row, "epoch": done + row["epoch"], "run": run} for row in log]
        done += log[-1]["epoch"] if log else 0
    return rows


def load_checkpoint(path: Path, config: TrainConfig | None = None) -> dict:
    """Read a checkpoint (``weights_only=True``), checking it against ``config`` when given.

    Reads training checkpoints and the files of :func:`export_weights` (``state["kind"] == "weights"``,
    weights in bfloat16: ``load_state_dict`` converts them to the model's dtype).

    Raises:
        CheckpointError: for a missing, corrupt or mismatched checkpoint, with what to do.
    """
    if Path(path).is_dir():
        raise CheckpointError(
            f"{path} is a folder: give the checkpoint file in it (a run's is {Path(path) / 'last.pt'})"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(
            f"{path} does not exist: give a checkpoint file (a run's last.pt, or data/checkpoints/caret_cpu.pt), or train first"
        ) from None
    except Exception as err:  # torch raises several types for a damaged file
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({type(err).__name__}: {err}); delete it, or restore a copy"
        ) from None
    if not isinstance(state, dict) or state.get("format") != 1:
        raise CheckpointError(f"{path} is not a caret checkpoint of this version")
    if "packed_weights" in state:  # an exported file (export_weights)
        try:
            state["model"] = {**state["model"], **_unpack_bf16(state.pop("packed_weights"))}
            if "packed_logs" in state:  # files exported before d097254 hold the logs as plain strings
                state["log"], state["earlier_logs"] = _unpack_logs(state.pop("packed_logs"))
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError, zlib.error, lzma.LZMAError) as err:
            raise CheckpointError(
                f"{path}: its packed weights or logs do not read ({type(err).__name__}); export it again"
            ) from None
    if config is not None:
        found, asked = (
            _dotted(_normalised(json.loads(state["config"]))),
            _dotted(json.loads(json.dumps(config.to_json()))),
        )
        keys = sorted(
            k for k in set(found) | set(asked) if found.get(k) != asked.get(k) and k not in _resumable_across(config)
        )
        if keys:
            raise CheckpointError(
                f"{path} was written for another configuration (differs in {keys}): use the same settings to resume, or another --out"
            )
    return state
