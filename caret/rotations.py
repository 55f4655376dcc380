"""Rotation representations and their maps to and from SO(3).

Conventions (see ``docs/conventions.md``):

* Rotation matrices are ``(..., 3, 3)`` and act on column vectors, ``x_a = R_a_b @ x_b``; on batched
  row points ``(..., N, 3)`` apply them as ``x @ R.transpose(-1, -2)``.
* Quaternions are ``(..., 4)`` in **(x, y, z, w)** order, as scipy, roma and pybullet use.
  pytorch3d and meshcat use (w, x, y, z): convert at their boundary.
* The 6D representation is the first two **columns** of ``R`` concatenated, ``[R[:, 0], R[:, 1]]``
  (Zhou et al. 2019; thesis eq. 2.9). pytorch3d's ``matrix_to_rotation_6d`` takes rows: do not mix.
* The 9D representation is any 3x3 matrix, flattened row-major, projected to the nearest rotation
  with det +1 by SVD (Levinson et al. 2020; thesis eq. 2.12).

Every function accepts any leading batch dimensions, works in float32 and float64, and is safe on
degenerate input: a zero quaternion, a zero or collinear 6D pair and a rank-deficient 9D matrix give a
finite rotation and finite gradients.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import NamedTuple

import roma
import torch
from torch import Tensor

from caret.runtime import torch_generator

_EPS = 1e-8


def _safe_norm(v: Tensor, eps: float = _EPS) -> Tensor:
    """Euclidean norm over the last dim, ``(..., D) -> (..., 1)``, never below ``eps`` (finite gradient at 0)."""
    return (v * v).sum(-1, keepdim=True).clamp_min(eps * eps).sqrt()


def _sqrt_positive_part(x: Tensor) -> Tensor:
    """``sqrt(max(x, 0))`` with a zero (not infinite) gradient where ``x <= 0``."""
    out = torch.zeros_like(x)
    positive = x > 0
    out[positive] = torch.sqrt(x[positive])
    return out


# --------------------------------------------------------------------------------------------
# Quaternions (x, y, z, w)
# --------------------------------------------------------------------------------------------


def quat_to_matrix(quat: Tensor) -> Tensor:
    """Rotation matrix of a quaternion.

    The quaternion is normalised first, so any non-zero 4-vector is a valid input (as a network
    output is); the zero quaternion maps to the identity.

    Args:
        quat: ``(..., 4)`` quaternions in (x, y, z, w) order.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    x, y, z, w = (quat / _safe_norm(quat)).unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def matrix_to_quat(matrix: Tensor) -> Tensor:
    """Unit quaternion of a rotation matrix, with ``w >= 0``.

    Uses the numerically best of the four closed forms (Shepperd's method): the one whose
    denominator, twice the largest quaternion component, is largest.

    Args:
        matrix: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 4)`` unit quaternions in (x, y, z, w) order, sign chosen so that ``w >= 0``. The
        choice of sign is itself a discontinuity at 180 degrees (the double cover): see notebook 01.
    """
    m = matrix
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 2|x|, 2|y|, 2|z|, 2|w| from the diagonal.
    two_abs = _sqrt_positive_part(
        torch.stack(
            (1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22),
            dim=-1,
        )
    )
    # Row k: 2 * two_abs[k] * (x, y, z, w), computed from the off-diagonal terms.
    numerators = torch.stack(
        (
            torch.stack((two_abs[..., 0] ** 2, m10 + m01, m02 + m20, m21 - m12), dim=-1),
            torch.stack((m10 + m01, two_abs[..., 1] ** 2, m21 + m12, m02 - m20), dim=-1),
            torch.stack((m02 + m20, m21 + m12, two_abs[..., 2] ** 2, m10 - m01), dim=-1),
            torch.stack((m21 - m12, m02 - m20, m10 - m01, two_abs[..., 3] ** 2), dim=-1),
        ),
        dim=-2,
    )  # (..., 4, 4)
    # The best candidate has two_abs >= 1, so the clamp only touches discarded rows.
    candidates = numerators / (2 * two_abs[..., None].clamp_min(0.1))
    best = two_abs.argmax(dim=-1)[..., None, None].expand(*two_abs.shape[:-1], 1, 4)
    quat = candidates.gather(-2, best).squeeze(-2)
    quat = torch.where(quat[..., 3:] < 0, -quat, quat)
    return quat / _safe_norm(quat)


# --------------------------------------------------------------------------------------------
# 6D: Gram-Schmidt on the first two columns
# --------------------------------------------------------------------------------------------


def _any_orthogonal_unit(b1: Tensor) -> Tensor:
    """A unit vector orthogonal to the unit vector ``b1``, ``(..., 3) -> (..., 3)``.

    Projects out ``b1`` from the basis axis least aligned with it, so the result is well-conditioned.
    """
    axis = torch.nn.functional.one_hot(b1.abs().argmin(-1), 3).to(b1)
    v = axis - (b1 * axis).sum(-1, keepdim=True) * b1
    return v / _safe_norm(v)


def sixd_to_matrix(sixd: Tensor, eps: float = 1e-6) -> Tensor:
    """Rotation matrix from the 6D representation by Gram-Schmidt (thesis eq. 2.10-2.11).

    With ``a1, a2`` the two 3-vectors: ``b1 = a1 / |a1|``, ``b2 = N(a2 - (b1 . a2) b1)``,
    ``b3 = b1 x b2``, and ``R = [b1 b2 b3]`` (as columns).

    Degenerate inputs have no unique answer; they get a valid one: if ``|a1| < eps`` then
    ``b1 = e_x``; if ``a2`` is (nearly) collinear with ``b1``, ``b2`` is a fixed unit vector
    orthogonal to ``b1``. Outputs and gradients stay finite.

    Args:
        sixd: ``(..., 6)``, the first column of ``R`` followed by the second.
        eps: length below which a vector counts as zero.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    a1, a2 = sixd[..., :3], sixd[..., 3:]
    n1 = _safe_norm(a1)
    e_x = torch.zeros_like(a1)
    e_x[..., 0] = 1
    b1 = torch.where(n1 < eps, e_x, a1 / n1)
    u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    n2 = _safe_norm(u2)
    b2 = torch.where(n2 < eps, _any_orthogonal_unit(b1), u2 / n2)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def matrix_to_sixd(matrix: Tensor) -> Tensor:
    """6D representation of a rotation matrix: its first two columns (thesis eq. 2.9).

    Args:
        matrix: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 6)``: ``[R[..., :, 0], R[..., :, 1]]``.
    """
    return torch.cat((matrix[..., :, 0], matrix[..., :, 1]), dim=-1)


# --------------------------------------------------------------------------------------------
# 9D: SVD projection (special Procrustes)
# --------------------------------------------------------------------------------------------


def special_procrustes(matrix: Tensor) -> Tensor:
    """Nearest rotation (det +1) to a 3x3 matrix in the Frobenius norm (thesis eq. 2.12).

    ``M = U S V^T  ->  R = U diag(1, 1, det(U V^T)) V^T``. The backward pass is roma's: it divides by
    pairwise sums of signed singular values (not by their differences, as the naive SVD backward does,
    which is NaN at ``M = I``), with a damped inverse where those sums vanish (rank-deficient ``M``).

    Args:
        matrix: ``(..., 3, 3)`` arbitrary matrices.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    return roma.special_procrustes(matrix)


def nined_to_matrix(nined: Tensor) -> Tensor:
    """Rotation matrix from the 9D representation: the row-major 3x3 matrix, SVD-projected to SO(3).

    Args:
        nined: ``(..., 9)`` row-major matrix entries.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    return special_procrustes(nined.unflatten(-1, (3, 3)))


def matrix_to_nined(matrix: Tensor) -> Tensor:
    """9D representation of a rotation matrix: its entries, row-major, ``(..., 3, 3) -> (..., 9)``."""
    return matrix.flatten(-2)


# --------------------------------------------------------------------------------------------
# Distances and sampling
# --------------------------------------------------------------------------------------------


def geodesic_angle(r1: Tensor, r2: Tensor) -> Tensor:
    """Angle of the relative rotation ``r1^T r2``, in radians in [0, pi].

    Computed as ``atan2(sin, cos)`` from the skew and trace parts, which is accurate at both 0 and pi
    (``acos`` of the trace loses about 0.02 degrees near 0 in float32) and has a finite gradient at 0.

    Args:
        r1: ``(..., 3, 3)`` rotation matrices.
        r2: ``(..., 3, 3)`` rotation matrices (broadcast against ``r1``).

    Returns:
        ``(...)`` angles in radians.
    """
    rel = r1.transpose(-1, -2) @ r2
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack(
        (rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]),
        dim=-1,
    )
    sin = _safe_norm(skew, eps=1e-12).squeeze(-1) / 2
    return torch.atan2(sin, cos)


def rotation_medoid(rotations: Tensor) -> Tensor:
    """The member of each set of rotations whose summed geodesic angle to the others is least: a robust
    consensus (one flipped estimate among several does not move it, where it would move a mean).

    Args:
        rotations: ``(..., k, 3, 3)`` sets of k rotation matrices.

    Returns:
        ``(..., 3, 3)`` one of each set's members (the first of equals).
    """
    angles = geodesic_angle(rotations[..., :, None, :, :], rotations[..., None, :, :, :])  # (..., k, k)
    best = angles.sum(-1).argmin(-1)  # (...)
    return rotations.gather(-3, best[..., None, None, None].expand(*best.shape, 1, 3, 3)).squeeze(-3)


def chordal_distance(r1: Tensor, r2: Tensor) -> Tensor:
    """Squared Frobenius distance ``|r1 - r2|_F^2 = 4 (1 - cos(angle))``: a smooth loss on rotations.

    Args:
        r1: ``(..., 3, 3)``.
        r2: ``(..., 3, 3)``.

    Returns:
        ``(...)`` squared distances, in [0, 8].
    """
    return ((r1 - r2) ** 2).sum((-1, -2))


def random_rotations(
    shape: int | tuple[int, ...],
    *,
    generator: int | torch.Generator,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
) -> Tensor:
    """Rotations uniformly distributed on SO(3) (Haar measure).

    Normalised 4D Gaussian vectors are uniform on the unit sphere of quaternions, hence uniform on
    SO(3) (as scipy's ``Rotation.random``).

    Args:
        shape: batch shape.
        generator: a seed or a CPU ``torch.Generator``.
        dtype: output dtype.
        device: output device (sampling happens on the CPU, so results do not depend on it).

    Returns:
        ``(*shape, 3, 3)`` rotation matrices.
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    quat = torch.randn(*shape, 4, generator=torch_generator(generator), dtype=torch.float64)
    return quat_to_matrix(quat).to(dtype=dtype, device=device)


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation matrix of a rotation vector (axis times angle in radians), by Rodrigues' formula.

    Args:
        rotvec: ``(..., 3)``.

    Returns:
        ``(..., 3, 3)`` rotation matrices; the zero vector gives the identity.
    """
    return roma.rotvec_to_rotmat(rotvec)


def random_rotations_up_to(
    shape: int | tuple[int, ...],
    max_angle: float,
    *,
    generator: int | torch.Generator,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Rotations about a uniformly random axis by an angle uniform in ``[0, max_angle]`` radians.

    This is the thesis's rotational noise on input point clouds (section 4.3, 0-15 degrees).

    Args:
        shape: batch shape.
        max_angle: largest angle, radians.
        generator: a seed or a CPU ``torch.Generator``.
        dtype: output dtype.

    Returns:
        ``(*shape, 3, 3)`` rotation matrices.
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    gen = torch_generator(generator)
    axis = torch.randn(*shape, 3, generator=gen, dtype=torch.float64)
    axis = axis / _safe_norm(axis)
    angle = torch.rand(*shape, 1, generator=gen, dtype=torch.float64) * max_angle
    return axis_angle_to_matrix(axis * angle).to(dtype)


def cube_rotations(dtype: torch.dtype = torch.float32) -> Tensor:
    """The 24 rotations of the cube: signed axis permutations with det +1, ``(24, 3, 3)``, in a fixed order.

    Typical uses: an authoring frame that only swaps and flips axes ("y up"), and the starts of an
    alignment search that should not get stuck in a 90- or 180-degree flip.
    """

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = torch.zeros(3, 3, dtype=torch.float64)
            M[torch.arange(3), torch.tensor(perm)] = torch.tensor(signs, dtype=torch.float64)
            if torch.linalg.det(M) > 0:
                mats.append(M)
    return torch.stack(mats).to(dtype)


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------


class Representation(NamedTuple):
    """A rotation representation a network can output: its size and its maps to and from SO(3)."""

    dim: int
    to_matrix: Callable[[Tensor], Tensor]
    from_matrix: Callable[[Tensor], Tensor]


REPRESENTATIONS: dict[str, Representation] = {
    "quat": Representation(4, quat_to_matrix, matrix_to_quat),
    "6d": Representation(6, sixd_to_matrix, matrix_to_sixd),
    "9d": Representation(9, nined_to_matrix, matrix_to_nined),
}
"""Rotation representations by name: ``dim, to_matrix, from_matrix = REPRESENTATIONS["6d"]``."""


def get_representation(name: str) -> Representation:
    """The representation called ``name``, with an error that lists the valid names otherwise."""
    try:
        return REPRESENTATIONS[name]
    except KeyError:
        raise ValueError(f"unknown rotation representation {name!r}; choose one of {sorted(REPRESENTATIONS)}") from None
