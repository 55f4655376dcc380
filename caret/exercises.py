"""Checks for the notebooks' exercises: each runs a reader's answer on fresh inputs and compares it with the library.

Every notebook's exercises name one that a provided cell checks: the reader replaces the stub's ``return None``
with an answer and reruns the cell. A check prints one line and returns ``True`` (right), ``False`` (wrong, with
what differs) or ``None`` while the answer is still the stub (it returns ``None`` or raises ``NotImplementedError``),
so the notebooks run top to bottom before anyone answers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from caret.geometry import invert_transform, make_transform, project
from caret.metrics import adds, auc
from caret.rotations import axis_angle_to_matrix, random_rotations

_UNANSWERED = object()


def _attempt(answer: Callable, *args: Any) -> Any:
    """The answer's result, or :data:`_UNANSWERED` for the notebook's stub."""
    try:
        result = answer(*args)
    except NotImplementedError:
        return _UNANSWERED
    return _UNANSWERED if result is None else result


def _report(name: str, result: Any, expected: Tensor, atol: float) -> bool | None:
    """Compare ``result`` with ``expected`` (shape and values within ``atol``) and print the verdict."""
    if result is _UNANSWERED:
        print(f"{name}: not answered yet (replace the stub's `return None` and rerun the cell)")
        return None
    found = torch.as_tensor(np.asarray(result) if not isinstance(result, Tensor) else result).to(expected)
    if found.shape != expected.shape:
        print(f"{name}: wrong shape {tuple(found.shape)}, expected {tuple(expected.shape)}")
        return False
    error = (found - expected).abs().max().item()
    if not error <= atol:
        print(f"{name}: off by up to {error:.3g} (allowed {atol:g})")
        return False
    print(f"{name}: right (largest difference {error:.1e})")
    return True


def _random_poses(count: int, generator: torch.Generator) -> Tensor:
    """``(count, 4, 4)`` float64 poses about 0.5-1 m in front of the camera."""
    R = random_rotations(count, generator=generator, dtype=torch.float64)
    t = torch.rand(count, 3, generator=generator, dtype=torch.float64) * torch.tensor([0.2, 0.2, 0.5]) + torch.tensor(
        [-0.1, -0.1, 0.5]
    )
    return make_transform(R, t.to(torch.float64))


def check_euler_to_matrix(answer: Callable[[Tensor], Tensor]) -> bool | None:
    """Notebook 01: ``(..., 3)`` Z-Y-X angles ``(a, b, c)`` in radians to ``R_z(a) R_y(b) R_x(c)``, ``(..., 3, 3)``."""
    angles = (torch.rand(2, 32, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) - 0.5) * 2 * math.pi
    axes = torch.eye(3, dtype=torch.float64)
    R_z, R_y, R_x = (axis_angle_to_matrix(angles[..., i, None] * axes[2 - i]) for i in range(3))
    return _report("euler_to_matrix", _attempt(answer, angles), R_z @ R_y @ R_x, atol=1e-6)


def check_symmetry_axis(answer: Callable[[np.ndarray], np.ndarray], instances: list) -> bool | None:
    """Notebook 02: a bottle's symmetry axis from its ``(N, 3)`` object-frame points, as a unit ``(3,)`` vector.

    The axis's sign is free, so the answer is turned to agree with ``instance.symmetry_axis`` before the
    comparison; within 3 degrees counts as right.
    """
    found, expected = [], []
    for instance in instances:
        axis = _attempt(answer, np.asarray(instance.points, dtype=np.float64))
        if axis is _UNANSWERED:
            return _report("symmetry_axis", axis, torch.zeros(0), 0.0)
        axis = np.asarray(axis, dtype=np.float64).reshape(-1)
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        true = np.asarray(instance.symmetry_axis, dtype=np.float64)
        found.append(axis * np.sign(axis @ true or 1.0))
        expected.append(true)
    # compare as angles: the largest difference of unit vectors 3 degrees apart is 2 sin(1.5 degrees)
    return _report(
        "symmetry_axis", np.stack(found), torch.tensor(np.stack(expected)), atol=2 * math.sin(math.radians(1.5))
    )


def check_origin_pixels(answer: Callable[[Tensor, Tensor], Tensor]) -> bool | None:
    """Notebook 03: the pixels ``(M, 2)`` where the origins of ``(M, 4, 4)`` ``T_cam_obj`` project with ``(3, 3)`` K."""
    T_cam_obj = _random_poses(16, torch.Generator().manual_seed(3))
    K = torch.tensor([[280.0, 0.0, 127.5], [0.0, 280.0, 127.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    expected = project(T_cam_obj[:, None, :3, 3], K)[:, 0]
    return _report("origin_pixels", _attempt(answer, T_cam_obj, K), expected, atol=1e-6)


def check_adds(answer: Callable[[Tensor, Tensor, Tensor], Tensor]) -> bool | None:
    """Notebook 04: ADD-S ``(B,)`` of ``(B, 4, 4)`` estimates against ``(B, 4, 4)`` truths on ``(N, 3)`` points."""
    generator = torch.Generator().manual_seed(4)
    T_gt = _random_poses(8, generator)
    T_est = T_gt @ _random_poses(8, generator) @ invert_transform(_random_poses(8, generator))
    points = torch.randn(200, 3, generator=generator, dtype=torch.float64) * 0.05
    return _report("adds", _attempt(answer, T_est, T_gt, points), adds(T_est, T_gt, points), atol=1e-9)


def check_subpixel_peak(answer: Callable[[Tensor], Tensor]) -> bool | None:
    """Notebook 05: the ``(u, v)`` of a Gaussian's peak in a ``(32, 32)`` heatmap, to a tenth of a cell.

    The heatmaps are the training targets' Gaussians (sigma 1 cell) centred between the cells, where the argmax
    is off by up to half a cell.
    """
    generator = torch.Generator().manual_seed(5)
    centres = 8 + 16 * torch.rand(24, 2, generator=generator, dtype=torch.float64)
    grid = torch.arange(32, dtype=torch.float64)
    heatmaps = torch.exp(
        -(
            (grid[None, None, :] - centres[:, 0, None, None]) ** 2
            + (grid[None, :, None] - centres[:, 1, None, None]) ** 2
        )
        / 2
    )
    found = []
    for heatmap in heatmaps:
        peak = _attempt(answer, heatmap)
        if peak is _UNANSWERED:
            return _report("subpixel_peak", peak, centres, 0.0)
        found.append(torch.as_tensor(peak, dtype=torch.float64).reshape(-1))
    return _report("subpixel_peak", torch.stack(found), centres, atol=0.1)


def check_inplane_target(answer: Callable[[Tensor, Tensor], Tensor]) -> bool | None:
    """Notebook 06: the label ``(B, 3, 3)`` of a ``(B, 3, 3)`` ``R_cam_obj`` after its image turns by ``(B,)`` angles.

    Turning the image by ``angle`` about the principal point is turning the camera frame by ``R_z(angle)``
    (:func:`caret.care.rotate_images`), so the object's rotation becomes ``R_z(angle) @ R_cam_obj``.
    """
    generator = torch.Generator().manual_seed(6)
    R = random_rotations(16, generator=generator, dtype=torch.float64)
    angles = (torch.rand(16, generator=generator, dtype=torch.float64) - 0.5) * 2 * math.pi
    R_z = axis_angle_to_matrix(angles[:, None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    return _report("inplane_target", _attempt(answer, R, angles), R_z @ R, atol=1e-6)


def check_canonical_pose(answer: Callable[[Tensor, Tensor], Tensor]) -> bool | None:
    """Notebook 07: ``T_cam_canon`` ``(B, 4, 4)`` from ``T_cam_obj`` and ``T_canon_obj`` by eq. 4.2."""
    generator = torch.Generator().manual_seed(7)
    T_cam_canon, T_canon_obj = _random_poses(8, generator), _random_poses(8, generator)
    T_cam_obj = T_cam_canon @ T_canon_obj
    return _report("canonical_pose", _attempt(answer, T_cam_obj, T_canon_obj), T_cam_canon, atol=1e-9)


def check_auc(answer: Callable[[Tensor], float]) -> bool | None:
    """Notebook 08: the area under the accuracy-threshold curve up to 10 cm, in percent, of ``(n,)`` distances (m).

    :func:`caret.metrics.auc`'s step rule and a trapezoid both count: within half a point is right.
    """
    generator = torch.Generator().manual_seed(8)
    distances = torch.rand(400, generator=generator, dtype=torch.float64) ** 2 * 0.15
    result = _attempt(answer, distances)
    result = result if result is _UNANSWERED else torch.as_tensor(float(result), dtype=torch.float64)
    return _report("auc", result, torch.tensor(auc(distances), dtype=torch.float64), atol=0.5)
