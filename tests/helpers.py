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
