"""Benchmarks behind ``python -m caret bench TARGET``: each prints its figures, none asserts a time.

Targets register themselves in :data:`BENCHES`; later subsystems (dataset generation, loading,
training) add theirs here.
"""

from __future__ import annotations

import time
from typing import Callable

import torch

from caret.geometry import make_transform
from caret.metrics import add, adds
from caret.rotations import REPRESENTATIONS, random_rotations


def _rate(fn: Callable[[], object], items: int, min_seconds: float = 0.5) -> float:
    """Items per second of ``fn`` (which processes ``items`` items), after one warm-up call."""
    fn()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_seconds or calls < 3:
        fn()
        calls += 1
    return items * calls / elapsed


def bench_rotations(batch: int = 65536, points: int = 500, poses: int = 256) -> str:
    """Throughput of the rotation maps (forward, forward + backward) and of ADD / ADD-S."""
    gen = torch.Generator().manual_seed(0)
    lines = [f"rotations: batch {batch}, float32, {torch.get_num_threads()} threads", ""]
    lines.append(f"{'map':<22}{'forward /s':>14}{'fwd+bwd /s':>14}")
    for name, rep in REPRESENTATIONS.items():
        raw = torch.randn(batch, rep.dim, generator=gen)

        def forward(raw=raw, rep=rep):
            return rep.to_matrix(raw)

        def backward(raw=raw, rep=rep):
            x = raw.clone().requires_grad_(True)
            rep.to_matrix(x).sum().backward()

        lines.append(f"{name + ' -> matrix':<22}{_rate(forward, batch):>14,.0f}{_rate(backward, batch):>14,.0f}")
    for name, rep in REPRESENTATIONS.items():
        matrices = random_rotations(batch, generator=1)
        lines.append(f"{'matrix -> ' + name:<22}{_rate(lambda: rep.from_matrix(matrices), batch):>14,.0f}{'':>14}")
    cloud = torch.randn(points, 3, generator=gen) * 0.05
    T_gt = make_transform(random_rotations(poses, generator=2), torch.tensor([0.0, 0.0, 0.8]))
    T_est = make_transform(random_rotations(poses, generator=3), torch.tensor([0.01, 0.0, 0.8]))
    lines += ["", f"metrics: {poses} poses x {points} points, float64", f"{'metric':<22}{'poses /s':>14}"]
    lines.append(f"{'ADD':<22}{_rate(lambda: add(T_est, T_gt, cloud), poses):>14,.0f}")
    lines.append(f"{'ADD-S':<22}{_rate(lambda: adds(T_est, T_gt, cloud), poses):>14,.0f}")
    return "\n".join(lines)


BENCHES: dict[str, Callable[[], str]] = {"rotations": bench_rotations}
