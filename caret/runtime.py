"""Run-time settings shared by the library, the notebooks and the CLI.

Everything that depends on the machine or the environment is decided here and nowhere else:

* ``SMOKE``: ``True`` when the environment variable ``CARET_SMOKE`` is set to a true value
  (``1``, ``true``, ``yes``). Notebooks and presets shrink to a few seconds of work under it; the
  test session sets it for every notebook kernel.
* :func:`device`: the one place that picks CUDA when present, else the CPU.
* :func:`autocast`: bfloat16 autocast for a config's ``precision`` (``"auto"``: only where the hardware computes
  in bfloat16 natively; emulated, it is ten times slower than float32).
* :func:`torch_generator` / :func:`numpy_generator`: explicit random generators from a seed; the
  library never touches global RNG state.
* :func:`repo_root`, :func:`data_dir`, :func:`runs_dir`: absolute paths, so that a notebook (which
  nbmake runs with its own folder as the working directory) finds the same files as the CLI.
  ``CARET_DATA_DIR`` and ``CARET_RUNS_DIR`` override the defaults.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

_TRUE = {"1", "true", "yes", "on"}


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in _TRUE


SMOKE: bool = _env_flag("CARET_SMOKE")
"""Smoke mode: tiny sizes everywhere (read once, at import, from ``CARET_SMOKE``)."""


def device(prefer: str | None = None) -> torch.device:
    """The device every model and batch goes to.

    Args:
        prefer: ``"cpu"`` or ``"cuda"`` to force one; ``None`` reads ``CARET_DEVICE`` and otherwise
            picks CUDA when available. Under ``torchrun`` each process takes the GPU of its ``LOCAL_RANK``.

    Returns:
        A ``torch.device``.

    Raises:
        RuntimeError: if CUDA is asked for and not available.
    """
    choice = (prefer or os.environ.get("CARET_DEVICE", "")).strip().lower()
    if not choice:
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and "LOCAL_RANK" in os.environ:  # one GPU per process under torchrun
        choice = f"cuda:{int(os.environ['LOCAL_RANK'])}"
    dev = torch.device(choice)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            f"device {choice!r} was asked for (argument or CARET_DEVICE) but CUDA is not available; "
            "unset CARET_DEVICE or use 'cpu'"
        )
    return dev


PRECISIONS = ("fp32", "bf16", "auto")
"""The values of every config's ``precision`` field."""


def check_precision(precision: str) -> None:
    """Raise ``ValueError`` unless ``precision`` is one of :data:`PRECISIONS`."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, not {precision!r}")


def native_bf16(dev: torch.device | str) -> bool:
    """Whether ``dev`` computes bfloat16 matrix products in hardware.

    On the CPU that needs AMX or AVX512-BF16: elsewhere (AVX2 laptops, AMD EPYC up to Zen 3) oneDNN emulates
    bfloat16, and a training step of the ``cpu`` preset took 58 s under autocast against 5.6 s in float32
    (2026-12-17, 2-core AMD EPYC, AVX2; ``docs/training.md``). The fast case was measured on AMX; AVX512-BF16
    alone is expected to be fast too (not measured). On CUDA it needs compute capability 8.0 or more.

    Args:
        dev: a device or its name (``"cpu"``, ``"cuda:0"``).

    Returns:
        ``True`` where bf16 autocast is fast; ``False`` on other device types.
    """
    dev = torch.device(dev)
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    if dev.type != "cpu":
        return False
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # torch.cpu's own probes (private, hence getattr)
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)


def uses_bf16(precision: str, dev: torch.device | str) -> bool:
    """Whether a config's ``precision`` runs the network under bfloat16 autocast on ``dev``.

    Args:
        precision: one of :data:`PRECISIONS`: ``"bf16"`` always, ``"auto"`` where :func:`native_bf16`, ``"fp32"`` never.
        dev: the device the network runs on.

    Raises:
        ValueError: for another ``precision``.
    """
    check_precision(precision)
    return precision == "bf16" or (precision == "auto" and native_bf16(dev))


def autocast(dev: torch.device | str, precision: str) -> torch.autocast:
    """The autocast context of a config's ``precision`` on ``dev``: wrap the network's forward pass in it (the
    losses stay in float32).

    Args:
        dev: the device the network runs on.
        precision: one of :data:`PRECISIONS` (:func:`uses_bf16` decides).

    Returns:
        ``torch.autocast`` to bfloat16, disabled where the run computes in float32.
    """
    dev = torch.device(dev)
    return torch.autocast(dev.type, dtype=torch.bfloat16, enabled=uses_bf16(precision, dev))


def torch_generator(seed: int | torch.Generator, device: str | torch.device = "cpu") -> torch.Generator:
    """A ``torch.Generator`` seeded with ``seed`` (returned unchanged if it already is one)."""
    if isinstance(seed, torch.Generator):
        return seed
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    return gen


def epoch_generator(seed: int, epoch: int, stream: int) -> torch.Generator:
    """A CPU generator for one purpose (``stream``) of one training epoch, from ``(seed, epoch, stream)`` alone,
    so that no epoch depends on the ones before it (runs resume exactly)."""
    return torch_generator((int(seed) * 1_000_003 + int(epoch)) * 16 + int(stream))


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run a block under a fixed global torch seed, then restore the global RNG state.

    For code that takes no generator argument, such as ``nn.Module`` weight initialisation:
    ``with seeded(0): model = Net()`` gives the same weights every time and leaves no trace.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


@contextmanager
def evaluating(module: torch.nn.Module) -> Iterator[torch.nn.Module]:
    """Run a block with ``module`` in eval mode (BatchNorm's running statistics, no dropout), then restore the
    mode it had: test-time behaviour inside a training step, with no trace on the running statistics."""
    modes = [(m, m.training) for m in module.modules()]  # each submodule's own mode comes back
    module.eval()
    try:
        yield module
    finally:
        for m, training in modes:
            m.training = training


def numpy_generator(seed: int | np.random.Generator) -> np.random.Generator:
    """A ``numpy.random.Generator`` from ``seed`` (returned unchanged if it already is one)."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(int(seed))


def repo_root() -> Path:
    """The checkout's top folder (the parent of the ``caret`` package)."""
    return Path(__file__).resolve().parent.parent


def data_dir() -> Path:
    """Where generated datasets and committed assets live: ``$CARET_DATA_DIR`` or ``<repo>/data``."""
    env = os.environ.get("CARET_DATA_DIR")
    return Path(env).expanduser().resolve() if env else repo_root() / "data"


def runs_dir() -> Path:
    """Where training runs, reports and figures are written: ``$CARET_RUNS_DIR`` or ``<repo>/runs``."""
    env = os.environ.get("CARET_RUNS_DIR")
    return Path(env).expanduser().resolve() if env else repo_root() / "runs"
