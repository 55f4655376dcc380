"""Training losses of PoseCNN and CaRET.

* :func:`ploss` (PoseCNN's PoseLoss, thesis eq. 2.2) and :func:`sloss` (ShapeMatch-Loss, eq. 2.3):
  half the mean squared distance between model points under the predicted and the true rotation;
  SLoss matches each predicted point to its nearest true point, so symmetric objects are not punished
  for an equivalent pose.
* :func:`shape_match`: the SLoss core on already-posed point sets, eq. 4.3's ``SLoss^m``.
* :func:`canonical_loss` (eq. 4.3-4.4): ``SLoss^m`` between every pair of instances of the same
  category in a batch, each mapped into the canonical frame by its own ``T_canon_obj``.
* :func:`origin_centroid_penalty` (eq. 4.8) and :func:`origin_surface_penalty` (eq. 4.10): keep the
  learned canonical origin near the object so that a heatmap can find it.
* :func:`focal_loss`: CornerNet's penalty-reduced focal loss for the origin heatmap.

Nearest neighbours are found without gradient, in chunks, and only the matched squared distances are
differentiated (the gradient of a minimum is the gradient of the term that attains it), so memory is
``O(pairs x N)``, never ``O(pairs x N x N)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from caret.geometry import apply_rotation, apply_transform

FOCAL_PRIOR_BIAS = -math.log((1 - 0.1) / 0.1)
"""Initial bias of a heatmap head (about -2.19): a sigmoid output of 0.1 everywhere at the start."""

_NN_BUDGET = 2**22  # entries of one pairwise-distance chunk in the nearest-neighbour search


def _nearest_indices(query: Tensor, reference: Tensor) -> Tensor:
    """Index of the nearest reference point for every query point, without gradient.

    Args:
        query: ``(B, N, 3)``.
        reference: ``(B, M, 3)``.

    Returns:
        ``(B, N)`` int64 indices into ``reference``.
    """
    with torch.no_grad():
        chunk = max(1, _NN_BUDGET // max(1, query.shape[-2] * reference.shape[-2]))
        return torch.cat([torch.cdist(q, r).argmin(-1) for q, r in zip(query.split(chunk), reference.split(chunk))])


def shape_match(x_pred: Tensor, x_true: Tensor) -> Tensor:
    """Half the mean squared distance from each predicted point to its nearest true point (eq. 4.3).

    Args:
        x_pred: ``(..., N, 3)`` points, already posed.
        x_true: ``(..., M, 3)`` points in the same frame (batch dims broadcast).

    Returns:
        ``(...)`` losses, in squared input units.
    """
    batch = torch.broadcast_shapes(x_pred.shape[:-2], x_true.shape[:-2])
    pred = x_pred.expand(*batch, *x_pred.shape[-2:]).reshape(-1, *x_pred.shape[-2:])
    true = x_true.expand(*batch, *x_true.shape[-2:]).reshape(-1, *x_true.shape[-2:])
    idx = _nearest_indices(pred, true)
    matched = true.gather(1, idx[..., None].expand(-1, -1, 3))
    return (((pred - matched) ** 2).sum(-1).mean(-1) / 2).reshape(batch)


def ploss(R_pred: Tensor, R_true: Tensor, points: Tensor) -> Tensor:
    """PoseLoss (thesis eq. 2.2): ``1/(2m) sum_x |R_pred x - R_true x|^2``.

    Args:
        R_pred: ``(..., 3, 3)`` predicted rotations.
        R_true: ``(..., 3, 3)`` true rotations.
        points: ``(..., N, 3)`` model points (batch dims broadcast).

    Returns:
        ``(...)`` losses.
    """
    diff = apply_rotation(R_pred, points) - apply_rotation(R_true, points)
    return (diff**2).sum(-1).mean(-1) / 2


def sloss(R_pred: Tensor, R_true: Tensor, points: Tensor) -> Tensor:
    """ShapeMatch-Loss (thesis eq. 2.3): like :func:`ploss`, but each predicted point is compared
    with the nearest true point, so a symmetric object's equivalent poses cost nothing.

    Args:
        R_pred: ``(..., 3, 3)`` predicted rotations.
        R_true: ``(..., 3, 3)`` true rotations.
        points: ``(..., N, 3)`` model points (batch dims broadcast).

    Returns:
        ``(...)`` losses.
    """
    return shape_match(apply_rotation(R_pred, points), apply_rotation(R_true, points))


def scene_loss(T_pred: Tensor, T_true: Tensor, points: Tensor, symmetric: Tensor) -> Tensor:
    """SceneLoss (section 4.3): SLoss for symmetric objects, PLoss for the others, on full poses.

    Args:
        T_pred: ``(B, 4, 4)`` predicted ``T_cam_obj``.
        T_true: ``(B, 4, 4)`` true ``T_cam_obj``.
        points: ``(B, N, 3)`` model points in the object frame.
        symmetric: ``(B,)`` booleans.

    Returns:
        ``(B,)`` losses.
    """
    x_pred = apply_transform(T_pred, points)
    x_true = apply_transform(T_true, points)
    plain = ((x_pred - x_true) ** 2).sum(-1).mean(-1) / 2
    if not bool(symmetric.any()):
        return plain
    matched = torch.zeros_like(plain)
    matched[symmetric] = shape_match(x_pred[symmetric], x_true[symmetric])
    return torch.where(symmetric, matched, plain)


def _same_category_pairs(categories: Tensor) -> tuple[Tensor, Tensor]:
    """Index pairs ``(i, j)``, ``i < j``, of batch items with the same category: ``(P,), (P,)``."""
    same = categories[:, None] == categories[None, :]
    upper = torch.triu(torch.ones_like(same), diagonal=1)
    return torch.nonzero(same & upper, as_tuple=True)


def canonical_loss(points: Tensor, T_canon_obj: Tensor, categories: Tensor) -> Tensor:
    """CanonicalLoss (thesis eq. 4.3-4.4): how badly instances of a category disagree in the canonical frame.

    Each instance ``i`` is mapped into the canonical frame by its own ``T_canon_obj[i]``; for every pair
    ``i < j`` of the same category, ``SLoss^m`` compares the two point sets. The loss is the mean over
    all such pairs (the thesis writes ``1/N``; a mean over pairs keeps the scale independent of the
    batch size). Pass sub-sampled points (a few hundred): the cost is ``O(pairs x N^2)`` time but only
    ``O(pairs x N)`` memory.

    Args:
        points: ``(B, N, 3)`` each instance's points in its own object (authoring) frame.
        T_canon_obj: ``(B, 4, 4)`` predicted object-to-canonical transforms.
        categories: ``(B,)`` integer category labels.

    Returns:
        Scalar loss; 0 (connected to the graph) when no two items share a category.
    """
    first, second = _same_category_pairs(categories)
    canon = apply_transform(T_canon_obj, points)
    if first.numel() == 0:
        return canon.sum() * 0
    return shape_match(canon[first], canon[second]).mean()


def _hinge_above(value: Tensor, threshold: float) -> Tensor:
    """``value`` where it is at least ``threshold``, else 0 (eq. 4.8 and 4.10's case split)."""
    return torch.where(value < threshold, torch.zeros_like(value), value)


def origin_centroid_penalty(points_canon: Tensor, threshold: float) -> Tensor:
    """Eq. 4.8: squared distance of the object's centroid from the canonical origin, if above ``threshold``.

    Args:
        points_canon: ``(..., N, 3)`` the object's points in the canonical frame.
        threshold: squared distance (m^2) below which there is no penalty.

    Returns:
        ``(...)`` penalties.
    """
    return _hinge_above((points_canon.mean(-2) ** 2).sum(-1), threshold)


def origin_surface_penalty(points_canon: Tensor, threshold: float) -> Tensor:
    """Eq. 4.9-4.10: squared distance from the canonical origin to the closest object point, if above
    ``threshold``. Lets the origin slide along the surface, but not far inside a bulky object.

    Args:
        points_canon: ``(..., N, 3)`` the object's points in the canonical frame.
        threshold: squared distance (m^2) below which there is no penalty.

    Returns:
        ``(...)`` penalties.
    """
    return _hinge_above((points_canon**2).sum(-1).amin(-1), threshold)


def focal_loss(logits: Tensor, target: Tensor, alpha: float = 2.0, gamma: float = 4.0) -> Tensor:
    """CornerNet's penalty-reduced focal loss for keypoint heatmaps.

    With ``p = clamp(sigmoid(logits), 1e-4, 1 - 1e-4)`` and ``N`` the number of target peaks (pixels
    where the target equals 1):
    ``L = -(1/N) [ sum_peaks (1-p)^alpha log p + sum_others (1-y)^gamma p^alpha log(1-p) ]``.

    Args:
        logits: ``(B, C, H, W)`` raw heatmap outputs.
        target: ``(B, C, H, W)`` Gaussian-splatted targets in [0, 1], exactly 1 at each peak.
        alpha: focusing exponent (2 in CornerNet).
        gamma: penalty-reduction exponent around peaks (4 in CornerNet).

    Returns:
        Scalar loss.
    """
    p = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    target = target.float()
    peak = target.eq(1)
    pos = ((1 - p) ** alpha * torch.log(p))[peak].sum()
    neg = ((1 - target) ** gamma * p**alpha * torch.log(1 - p))[~peak].sum()
    return -(pos + neg) / peak.sum().clamp_min(1)
