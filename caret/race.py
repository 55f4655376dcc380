"""The rotation-representation race: Zhou et al.'s point-cloud experiment at CPU scale.

One small PointNet sees an asymmetric point cloud under a random rotation and regresses that
rotation. The same network, the same initial weights and the same stream of training batches are used
for every representation; only the output size and the map to SO(3) change. The thesis's Fig. 5.1 made
the same comparison inside CaRE: the 6D and 9D representations converge faster than quaternions.

Used by notebook 01 and ``python -m caret quickstart``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from caret.geometry import apply_rotation
from caret.losses import ploss
from caret.rotations import geodesic_angle, get_representation, random_rotations
from caret.runtime import seeded, torch_generator

TRIPOD_ARMS = (1.0, 0.6, 0.3)
"""Arm lengths of the race's shape along x, y, z: unequal, so no rotation maps it onto itself."""


def tripod_points(num_points: int, *, generator: int | torch.Generator) -> Tensor:
    """An asymmetric point cloud: three orthogonal arms of unequal length with a little thickness.

    Args:
        num_points: number of points ``N``.
        generator: a seed or a CPU ``torch.Generator``.

    Returns:
        ``(N, 3)`` float32 points, centred on their mean.
    """
    gen = torch_generator(generator)
    arm = torch.randint(0, 3, (num_points,), generator=gen)
    along = torch.rand(num_points, generator=gen) * torch.tensor(TRIPOD_ARMS)[arm]
    points = 0.03 * torch.randn(num_points, 3, generator=gen)
    points[torch.arange(num_points), arm] += along
    return points - points.mean(0)


class PointNetRegressor(nn.Module):
    """Vanilla PointNet: a shared per-point MLP, max-pooling, then an MLP to ``out_dim`` numbers.

    ``(B, N, 3) -> (B, out_dim)``; invariant to the order of the points.
    """

    def __init__(self, out_dim: int, width: int = 96):
        super().__init__()
        self.point_mlp = nn.Sequential(
            nn.Linear(3, width // 2), nn.ReLU(), nn.Linear(width // 2, width), nn.ReLU(),
            nn.Linear(width, 2 * width), nn.ReLU(),
        )  # fmt: skip
        self.head = nn.Sequential(
            nn.Linear(2 * width, 2 * width), nn.ReLU(), nn.Linear(2 * width, width), nn.ReLU(),
            nn.Linear(width, out_dim),
        )  # fmt: skip

    def forward(self, points: Tensor) -> Tensor:
        features = self.point_mlp(points)  # (B, N, 2W)
        return self.head(features.amax(dim=-2))  # (B, out_dim)


@dataclass
class RaceConfig:
    """Sizes of one race. ``steps`` and ``batch_size`` set the cost; the rest rarely needs changing."""

    steps: int = 3000
    batch_size: int = 64
    num_points: int = 64
    width: int = 96
    lr: float = 1e-3
    eval_every: int = 100
    num_eval: int = 512
    seed: int = 0
    representations: tuple[str, ...] = ("quat", "6d", "9d")


@dataclass
class RaceHistory:
    """What one representation did: curves sampled every ``eval_every`` steps, and its final errors."""

    representation: str
    steps: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    val_median_deg: list[float] = field(default_factory=list)
    val_mean_deg: list[float] = field(default_factory=list)
    final_errors_deg: Tensor | None = None
    seconds: float = 0.0


def _angles_deg(model: nn.Module, to_matrix, points: Tensor, rotations: Tensor) -> Tensor:
    """Geodesic errors (degrees) of the model on fixed validation rotations."""
    model.eval()
    with torch.no_grad():
        predicted = to_matrix(model(apply_rotation(rotations, points)))
    model.train()
    return torch.rad2deg(geodesic_angle(predicted.double(), rotations.double())).float()


def train_one(name: str, config: RaceConfig, progress: bool = True) -> RaceHistory:
    """Train the race network for one representation and record its curves.

    Args:
        name: a key of :data:`caret.rotations.REPRESENTATIONS`.
        config: race sizes and seed.
        progress: show a progress bar.

    Returns:
        The representation's :class:`RaceHistory`.
    """
    rep = get_representation(name)
    points = tripod_points(config.num_points, generator=config.seed)
    val_rotations = random_rotations(config.num_eval, generator=config.seed + 1)
    with seeded(config.seed):  # the same trunk initialisation for every representation
        model = PointNetRegressor(rep.dim, config.width)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    batches = torch_generator(config.seed + 2)  # the same stream of rotations for every representation
    history = RaceHistory(name)
    running, count = 0.0, 0
    start = time.perf_counter()
    for step in tqdm(range(1, config.steps + 1), desc=f"race {name}", disable=not progress, leave=False):
        rotations = random_rotations(config.batch_size, generator=batches)
        predicted = rep.to_matrix(model(apply_rotation(rotations, points)))
        loss = ploss(predicted, rotations, points).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running, count = running + loss.item(), count + 1
        if step % config.eval_every == 0 or step == config.steps:
            errors = _angles_deg(model, rep.to_matrix, points, val_rotations)
            history.steps.append(step)
            history.train_loss.append(running / count)
            history.val_median_deg.append(errors.median().item())
            history.val_mean_deg.append(errors.mean().item())
            running, count = 0.0, 0
    history.seconds = time.perf_counter() - start
    history.final_errors_deg = _angles_deg(model, rep.to_matrix, points, val_rotations)
    return history


def run_race(config: RaceConfig, progress: bool = True) -> dict[str, RaceHistory]:
    """Run :func:`train_one` for every representation in ``config``; results keyed by name."""
    return {name: train_one(name, config, progress) for name in config.representations}


def race_table(results: dict[str, RaceHistory]) -> str:
    """A plain-text table of final validation errors (degrees) and training time per representation."""
    header = f"{'representation':<15}{'median deg':>11}{'mean deg':>10}{'p90 deg':>9}{'max deg':>9}{'seconds':>9}"
    lines = [header, "-" * len(header)]
    for name, h in results.items():
        e = h.final_errors_deg
        p90 = e.quantile(0.9).item()
        lines.append(
            f"{name:<15}{e.median().item():>11.2f}{e.mean().item():>10.2f}{p90:>9.2f}{e.max().item():>9.2f}{h.seconds:>9.1f}"
        )
    steps = next(iter(results.values())).steps[-1] if results else 0
    lines.append(f"(validation: {len(e) if results else 0} random rotations; {steps} training steps each)")
    return "\n".join(lines)


def steps_to_reach(history: RaceHistory, median_deg: float) -> int | float:
    """First recorded step at which the validation median error fell below ``median_deg`` (inf if never)."""
    for step, value in zip(history.steps, history.val_median_deg):
        if value < median_deg:
            return step
    return math.inf
