"""Pose-error metrics as the field defines them (bop_toolkit ``pose_error.py``, PoseCNN's YCB toolbox).

* ADD: mean over model points of the L2 distance (not squared) between the point under the estimated
  and under the ground-truth pose. (The thesis's formulas square it; squares belong in losses only.)
* ADD-S: for each ground-truth-posed point, the distance to the nearest estimated-posed point, averaged.
  It forgives the pose ambiguity of symmetric objects.
* AUC: PoseCNN's area under the accuracy-threshold curve up to 0.1 m (``VOCap``), reported x100.

All distances are computed in float64, with points centred first, so millimetres survive far from the
origin. Poses are ``(..., 4, 4)`` ``T_cam_obj``; points are ``(..., N, 3)`` in the object frame, metres.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from caret.geometry import apply_transform, rotation_of, translation_of
from caret.rotations import geodesic_angle

AUC_MAX_THRESHOLD = 0.1
"""Upper end of the AUC's threshold range, metres (PoseCNN)."""

_CDIST_BUDGET = 2**24  # float64 entries of one pairwise-distance chunk (128 MiB)


def _posed(T_est: Tensor, T_gt: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Model points under both poses, float64, shifted by the ground-truth posed centroid."""
    T_est, T_gt, points = T_est.double(), T_gt.double(), points.double()
    x_gt = apply_transform(T_gt, points)
    x_est = apply_transform(T_est, points)
    centre = x_gt.mean(-2, keepdim=True)
    return x_est - centre, x_gt - centre


def add(T_est: Tensor, T_gt: Tensor, points: Tensor) -> Tensor:
    """ADD: mean distance between corresponding model points under the two poses.

    Args:
        T_est: ``(..., 4, 4)`` estimated ``T_cam_obj``.
        T_gt: ``(..., 4, 4)`` ground-truth ``T_cam_obj``.
        points: ``(..., N, 3)`` model points in the object frame (batch dims broadcast).

    Returns:
        ``(...)`` float64 distances, metres.
    """
    x_est, x_gt = _posed(T_est, T_gt, points)
    return (x_est - x_gt).norm(dim=-1).mean(-1)


def adds(T_est: Tensor, T_gt: Tensor, points: Tensor) -> Tensor:
    """ADD-S: mean over ground-truth-posed points of the distance to the nearest estimated-posed point.

    ``adds <= add`` always; it is 0 for a symmetric object rotated about its axis of symmetry.

    Args:
        T_est: ``(..., 4, 4)`` estimated ``T_cam_obj``.
        T_gt: ``(..., 4, 4)`` ground-truth ``T_cam_obj``.
        points: ``(..., N, 3)`` model points in the object frame (batch dims broadcast).

    Returns:
        ``(...)`` float64 distances, metres.
    """
    x_est, x_gt = _posed(T_est, T_gt, points)
    batch = torch.broadcast_shapes(x_est.shape[:-2], x_gt.shape[:-2])
    n = x_gt.shape[-2]
    x_est = x_est.expand(*batch, n, 3).reshape(-1, n, 3)
    x_gt = x_gt.expand(*batch, n, 3).reshape(-1, n, 3)
    chunk = max(1, _CDIST_BUDGET // (n * n))
    nearest = [torch.cdist(g, e).amin(-1).mean(-1) for g, e in zip(x_gt.split(chunk), x_est.split(chunk))]
    return torch.cat(nearest).reshape(batch)


def add_or_adds(T_est: Tensor, T_gt: Tensor, points: Tensor, symmetric: Tensor | bool) -> Tensor:
    """ADD(-S): ADD-S for symmetric objects, ADD for the others.

    Args:
        T_est: ``(..., 4, 4)``.
        T_gt: ``(..., 4, 4)``.
        points: ``(..., N, 3)``.
        symmetric: ``(...)`` booleans, or one bool for all.

    Returns:
        ``(...)`` float64 distances, metres.
    """
    symmetric = torch.as_tensor(symmetric, dtype=torch.bool)
    return torch.where(symmetric, adds(T_est, T_gt, points), add(T_est, T_gt, points))


def accuracy_under(distances: Tensor, diameters: Tensor | float, fraction: float = 0.1) -> float:
    """Fraction of poses whose error is below ``fraction`` of the object's diameter (the "ADD 0.1d" rule).

    Args:
        distances: ``(M,)`` ADD or ADD-S errors, metres.
        diameters: ``(M,)`` object diameters, metres, or one for all.
        fraction: threshold as a fraction of the diameter.

    Returns:
        Accuracy in [0, 1]; NaN for an empty set.
    """
    distances = torch.as_tensor(distances, dtype=torch.float64)
    if distances.numel() == 0:
        return float("nan")
    limit = torch.as_tensor(diameters, dtype=torch.float64) * fraction
    return (distances < limit).double().mean().item()


def auc(distances: Tensor | np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """Area under the accuracy-threshold curve up to ``max_threshold`` (PoseCNN's VOCap), times 100.

    Distances above the threshold count as misses; the accuracy after the k-th smallest distance is
    ``k / n`` with ``n`` including the misses; the curve is a step function from (0, 0) to
    (max_threshold, final accuracy). This step rule overestimates the exact area by up to ``100 / n``,
    so report ``n`` beside small test sets.

    Args:
        distances: ``(n,)`` ADD or ADD-S errors, metres.
        max_threshold: end of the threshold range, metres.

    Returns:
        AUC in [0, 100]; NaN for an empty set.
    """
    d = np.sort(np.asarray(torch.as_tensor(distances, dtype=torch.float64).cpu()).ravel())
    n = d.size
    if n == 0:
        return float("nan")
    hits = d[d <= max_threshold]
    accuracy = np.arange(1, hits.size + 1) / n
    rec = np.concatenate(([0.0], hits, [max_threshold]))
    prec = np.concatenate(([0.0], accuracy, [accuracy[-1] if accuracy.size else 0.0]))
    return float(np.sum(np.diff(rec) * prec[1:]) / max_threshold * 100)


def accuracy_curve(distances: Tensor, thresholds: Tensor) -> Tensor:
    """Accuracy (fraction of errors <= threshold) at each threshold: the curve whose area :func:`auc` is.

    Args:
        distances: ``(n,)`` errors.
        thresholds: ``(T,)`` thresholds, same unit.

    Returns:
        ``(T,)`` float64 accuracies in [0, 1].
    """
    d = torch.as_tensor(distances, dtype=torch.float64).reshape(-1, 1)
    t = torch.as_tensor(thresholds, dtype=torch.float64).reshape(1, -1)
    return (d <= t).double().mean(0)


def rotation_error(R_est: Tensor, R_gt: Tensor) -> Tensor:
    """Geodesic angle between rotations, radians, in float64: ``(..., 3, 3), (..., 3, 3) -> (...)``."""
    return geodesic_angle(R_est.double(), R_gt.double())


def axis_angle_deg(R_est: Tensor, R_gt: Tensor, axis: Tensor) -> Tensor:
    """Angle between an object-frame axis under two rotations, degrees, float64: the rotation error of an
    object with a continuous symmetry about that axis (a bottle), which the turn about it does not change.

    Args:
        R_est, R_gt: ``(..., 3, 3)`` ``R_cam_obj``. axis: ``(..., 3)`` the axis in the object frame (any length).

    Returns:
        ``(...)`` degrees in [0, 180].
    """
    a = axis.double()[..., None]
    a = a / a.norm(dim=-2, keepdim=True)
    cosine = ((R_est.double() @ a)[..., 0] * (R_gt.double() @ a)[..., 0]).sum(-1)
    return torch.rad2deg(torch.acos(cosine.clamp(-1, 1)))


def translation_error(t_est: Tensor, t_gt: Tensor) -> Tensor:
    """Euclidean distance between translations, metres, in float64: ``(..., 3), (..., 3) -> (...)``."""
    return (t_est.double() - t_gt.double()).norm(dim=-1)


def pose_errors(T_est: Tensor, T_gt: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation (radians) and translation (metres) errors of ``(..., 4, 4)`` poses, float64."""
    return (
        rotation_error(rotation_of(T_est), rotation_of(T_gt)),
        translation_error(translation_of(T_est), translation_of(T_gt)),
    )


def pixel_accuracy_curve(pred_pixels, true_pixels, thresholds) -> Tensor:
    """Heatmap pixel accuracy (thesis Fig. 5.12): the fraction of predicted pixels within each distance
    threshold of the true ones.

    A prediction counts as a hit at threshold ``t`` when its Euclidean distance to the true pixel is
    ``<= t`` (the same rule as :func:`accuracy_curve`), computed in float64.

    Args:
        pred_pixels: ``(..., 2)`` predicted ``(u, v)`` pixel coordinates (tensor or array).
        true_pixels: ``(..., 2)`` true ``(u, v)`` pixel coordinates, broadcast against ``pred_pixels``.
        thresholds: ``(T,)`` distance thresholds, pixels.

    Returns:
        ``(T,)`` float64 accuracies in [0, 1], non-decreasing in the threshold; all NaN for an empty set.
    """
    pred = torch.as_tensor(pred_pixels, dtype=torch.float64)
    true = torch.as_tensor(true_pixels, dtype=torch.float64)
    t = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    d = (pred - true).norm(dim=-1).reshape(-1, 1)
    if d.numel() == 0:
        return torch.full(t.shape, float("nan"), dtype=torch.float64)
    return (d <= t.reshape(1, -1)).double().mean(0)
