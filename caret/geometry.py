"""Rigid transforms and the pinhole camera.

Conventions (see ``docs/conventions.md``):

* A pose ``T_a_b`` is a ``(..., 4, 4)`` homogeneous matrix that maps points from frame ``b`` to frame
  ``a``: ``x_a = T_a_b @ x_b``. Composition reads like a chain: ``T_a_c = T_a_b @ T_b_c``.
* Points are batched as rows, ``(..., N, 3)``.
* The camera is OpenCV's: x right, y down, z forward; ``K`` is ``(..., 3, 3)``, pixel centres sit at
  integer coordinates, and ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.

The functions take torch tensors; the ``*_np`` twins at the end do the same on numpy arrays (float64) for the
renderer, the dataset files and the figures, which work in numpy.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Homogeneous transform ``[[R, t], [0, 1]]``.

    Args:
        rotation: ``(..., 3, 3)``.
        translation: ``(..., 3)``, broadcast against ``rotation``'s batch dims.

    Returns:
        ``(..., 4, 4)``.
    """
    batch = torch.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1
    return out


def rotation_of(transform: Tensor) -> Tensor:
    """The rotation block, ``(..., 4, 4) -> (..., 3, 3)``."""
    return transform[..., :3, :3]


def translation_of(transform: Tensor) -> Tensor:
    """The translation column, ``(..., 4, 4) -> (..., 3)``."""
    return transform[..., :3, 3]


def compose(*transforms: Tensor) -> Tensor:
    """Chain transforms left to right: ``compose(T_a_b, T_b_c) = T_a_c`` (batch dims broadcast)."""
    if not transforms:
        raise ValueError("compose needs at least one transform")
    out = transforms[0]
    for transform in transforms[1:]:
        out = out @ transform
    return out


def invert_transform(transform: Tensor) -> Tensor:
    """Inverse of a rigid transform, ``T_b_a`` from ``T_a_b``, using ``R^T`` (no general inverse).

    Args:
        transform: ``(..., 4, 4)`` rigid transforms.

    Returns:
        ``(..., 4, 4)``.
    """
    rot_t = rotation_of(transform).transpose(-1, -2)
    return make_transform(rot_t, -(rot_t @ translation_of(transform)[..., None])[..., 0])


def apply_transform(transform: Tensor, points: Tensor) -> Tensor:
    """Map row points from frame b to frame a with ``T_a_b``.

    Args:
        transform: ``(..., 4, 4)`` ``T_a_b``.
        points: ``(..., N, 3)`` points in frame b (batch dims broadcast).

    Returns:
        ``(..., N, 3)`` points in frame a: ``x @ R^T + t``.
    """
    return apply_rotation(rotation_of(transform), points) + translation_of(transform)[..., None, :]


def apply_rotation(rotation: Tensor, points: Tensor) -> Tensor:
    """Rotate row points: ``(..., 3, 3)``, ``(..., N, 3) -> (..., N, 3)`` as ``x @ R^T``."""
    return points @ rotation.transpose(-1, -2)


def project(points: Tensor, intrinsics: Tensor) -> Tensor:
    """Pinhole projection of camera-frame points to pixels.

    Args:
        points: ``(..., N, 3)`` points in the camera frame (OpenCV), ``z > 0``.
        intrinsics: ``(..., 3, 3)`` ``K`` (batch dims broadcast).

    Returns:
        ``(..., N, 2)`` pixel coordinates ``(u, v)``; pixel centres are integers.
    """
    homog = points @ intrinsics.transpose(-1, -2)
    return homog[..., :2] / homog[..., 2:3]


def backproject(pixels: Tensor, depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Camera-frame points from pixels and their z-depths: the inverse of :func:`project`.

    Args:
        pixels: ``(..., N, 2)`` pixel coordinates ``(u, v)``.
        depth: ``(..., N)`` z-depth in metres (distance along the optical axis, not along the ray).
        intrinsics: ``(..., 3, 3)`` ``K`` (batch dims broadcast).

    Returns:
        ``(..., N, 3)`` points in the camera frame.
    """
    fx, fy = intrinsics[..., 0, 0, None], intrinsics[..., 1, 1, None]
    cx, cy = intrinsics[..., 0, 2, None], intrinsics[..., 1, 2, None]
    x = (pixels[..., 0] - cx) / fx * depth
    y = (pixels[..., 1] - cy) / fy * depth
    return torch.stack((x, y, depth), dim=-1)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float, dtype: torch.dtype = torch.float32) -> Tensor:
    """``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` as a ``(3, 3)`` tensor."""
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


# numpy twins, for the code that works in numpy (scenes, dataset files, figures).


def make_transform_np(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """numpy :func:`make_transform`: ``[[R, t], [0, 1]]`` as float64.

    Args:
        rotation: ``(..., 3, 3)``; ``None`` for the identity.
        translation: ``(..., 3)``, broadcast against ``rotation``'s batch dims; ``None`` for zero.

    Returns:
        ``(..., 4, 4)`` float64.
    """
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    translation = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
    out = np.zeros((*np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1]), 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_transform_np(transform: np.ndarray) -> np.ndarray:
    """numpy :func:`invert_transform`: ``T_b_a`` from rigid ``(..., 4, 4)`` ``T_a_b`` with ``R^T``."""
    rot_t = np.swapaxes(np.asarray(transform, dtype=np.float64)[..., :3, :3], -1, -2)
    return make_transform_np(rot_t, -(rot_t @ transform[..., :3, 3, None])[..., 0])


def apply_transform_np(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """numpy :func:`apply_transform`: row points ``(..., N, 3)`` from frame b to frame a with ``(4, 4)`` ``T_a_b``.

    Returns float64 ``x @ R^T + t``.
    """
    transform = np.asarray(transform, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


def project_np(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """numpy :func:`project` for a zero-skew ``K``: ``(..., 3)`` camera-frame points to ``(..., 2)`` pixels.

    Computed as ``xy / z * (fx, fy) + (cx, cy)``; points with ``z <= 0`` give meaningless pixels (filter first).
    """
    points, intrinsics = np.asarray(points), np.asarray(intrinsics)
    return points[..., :2] / points[..., 2:3] * intrinsics[[0, 1], [0, 1]] + intrinsics[:2, 2]
