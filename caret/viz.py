"""Figures for the notebooks and reports (matplotlib; headless-safe).

Each function draws into a new figure (or given axes) and returns the figure, so a notebook shows it
and a command saves it with :func:`save_figure`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
import torch

from caret.io import atomic_path

if TYPE_CHECKING:
    from caret.race import RaceHistory

REPRESENTATION_COLOURS = {"quat": "tab:red", "6d": "tab:blue", "9d": "tab:green"}


def save_figure(fig: plt.Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` atomically (a temporary file renamed into place); returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=dpi, bbox_inches="tight")
    return path


def plot_race(results: dict[str, RaceHistory]) -> plt.Figure:
    """Training loss and validation median angle error against steps, one line per representation."""
    fig, (ax_loss, ax_err) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, h in results.items():
        colour = REPRESENTATION_COLOURS.get(name)
        ax_loss.plot(h.steps, h.train_loss, label=name, color=colour)
        ax_err.plot(h.steps, h.val_median_deg, label=name, color=colour)
    ax_loss.set(xlabel="training step", ylabel="PLoss (train)", yscale="log", title="loss")
    ax_err.set(xlabel="training step", ylabel="median angle error (deg)", yscale="log", title="validation error")
    for ax in (ax_loss, ax_err):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return fig


def plot_error_histograms(results: dict[str, RaceHistory], bins: int = 36) -> plt.Figure:
    """Histograms of the final validation angle errors (degrees), one row per representation."""
    fig, axes = plt.subplots(1, len(results), figsize=(3.4 * len(results), 3), sharey=True, squeeze=False)
    for ax, (name, h) in zip(axes[0], results.items()):
        ax.hist(h.final_errors_deg.numpy(), bins=np.linspace(0, 180, bins + 1), color=REPRESENTATION_COLOURS.get(name))
        ax.set(title=name, xlabel="angle error (deg)", yscale="log")
    axes[0][0].set_ylabel("count")
    fig.tight_layout()
    return fig


def _arrow(ax, vector, colour: str, label: str, style: str = "-") -> None:
    v = np.asarray(vector, dtype=float)
    ax.quiver(0, 0, 0, *v, color=colour, linestyle=style, arrow_length_ratio=0.08, linewidth=2)
    ax.text(*(1.08 * v), label, color=colour)


def plot_gram_schmidt(a1: torch.Tensor, a2: torch.Tensor, frame: torch.Tensor) -> plt.Figure:
    """The two raw 6D vectors ``a1, a2`` (dashed) and the orthonormal frame ``b1, b2, b3`` they give.

    Args:
        a1: ``(3,)`` first raw vector.
        a2: ``(3,)`` second raw vector.
        frame: ``(3, 3)`` rotation whose columns are ``b1, b2, b3``.
    """
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    _arrow(ax, a1, "tab:gray", "a1", "--")
    _arrow(ax, a2, "tab:olive", "a2", "--")
    for i, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        _arrow(ax, frame[:, i], colour, f"b{i + 1}")
    limit = float(max(1.0, a1.abs().max(), a2.abs().max()))
    ax.set(xlim=(-limit, limit), ylim=(-limit, limit), zlim=(-limit, limit), xlabel="x", ylabel="y", zlabel="z")
    ax.set_title("Gram-Schmidt: raw vectors (dashed) -> frame")
    return fig
