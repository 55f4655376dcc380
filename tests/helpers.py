"""Small point sets with known symmetries, shared by the tests."""

import math

import torch


def ring_cylinder(n_around: int = 36, n_along: int = 5, radius: float = 0.03, height: float = 0.1) -> torch.Tensor:
    """``(n_around * n_along, 3)`` float64 points on a cylinder about z, evenly spaced in angle, so that
    a rotation about z by a multiple of ``360 / n_around`` degrees only permutes them."""
    phi = torch.arange(n_around, dtype=torch.float64) * 2 * math.pi / n_around
    z = torch.linspace(0, height, n_along, dtype=torch.float64)
    ring = torch.stack((radius * torch.cos(phi), radius * torch.sin(phi)), -1)  # (A, 2)
    xy = ring[None].expand(n_along, -1, -1)
    return torch.cat((xy, z[:, None, None].expand(-1, n_around, 1)), -1).reshape(-1, 3)


def small_dataset(
    root, frames: int, seed: int, split: str = "train", instances: str = "train", distractors: int = 1, size: int = 128
):
    """Render a tiny dataset (2 training instances per category, ``size`` x ``size`` frames) into ``root``."""
    from caret.dataset import SplitSpec, generate
    from caret.scenes import SceneConfig
    from caret.shapes import build_catalog

    scene = SceneConfig(width=size, height=size, focal=140.0 * size / 128, distractors=distractors)
    spec = SplitSpec(split, instances, seed=seed, frames_per_scene=4, scene=scene)
    generate(root, spec, frames, catalog=build_catalog(n_train=2, n_val=1, n_test=1), workers=1, progress=False)
    return root


def first_batch(root, split: str = "train", count: int = 2) -> dict:
    """The first ``count`` samples of a split, collated (no dataset-side targets)."""
    from caret.dataset import PoseDataset

    data = PoseDataset(root, split, sizes=None)
    return torch.utils.data.default_collate([data[i] for i in range(count)])


def fit(model, batch: dict, config, steps: int, first_stage_only: bool = False, same_noise: bool = False) -> list[dict]:
    """``steps`` Adam steps of :func:`caret.train.training_step` on one batch (step k's noise seeded by k, or by 0 at
    every step with ``same_noise``; the first stage's losses alone with ``first_stage_only``), at ``config.lr``, of the
    parameters that require grad; returns each step's loss terms."""
    from caret.train import training_step

    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    terms = []
    for step in range(steps):
        generator = torch.Generator().manual_seed(0 if same_noise else step)
        result = training_step(model, batch, config, generator, first_stage_only=first_stage_only)
        optimizer.zero_grad()
        result.loss.backward()
        optimizer.step()
        terms.append(result.terms)
    return terms
