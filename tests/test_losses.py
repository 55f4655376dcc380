"""caret.losses: PLoss, SLoss, CanonicalLoss, origin penalties, focal loss."""

import math

import pytest
import torch

from caret.geometry import apply_transform, invert_transform, make_transform
from caret.losses import (
    FOCAL_PRIOR_BIAS,
    canonical_loss,
    focal_loss,
    origin_centroid_penalty,
    origin_surface_penalty,
    ploss,
    scene_loss,
    shape_match,
    sloss,
)
from caret.rotations import axis_angle_to_matrix, random_rotations
from tests.helpers import ring_cylinder

Z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)


def test_ploss_known_value():
    points = torch.tensor([[1.0, 0, 0], [0, 1, 0]], dtype=torch.float64)
    half_turn = axis_angle_to_matrix(Z * math.pi)  # moves both points by 2 -> squared 4
    assert ploss(half_turn, torch.eye(3, dtype=torch.float64), points).item() == pytest.approx(4 / 2)
    assert ploss(half_turn, half_turn, points).item() == 0


def test_sloss_forgives_symmetry_ploss_does_not():
    points = ring_cylinder()
    R_true = random_rotations(1, generator=0, dtype=torch.float64)[0]
    R_pred = R_true @ axis_angle_to_matrix(Z * (5 * 2 * math.pi / 36))  # a symmetry of the shape
    assert sloss(R_pred, R_true, points).item() < 1e-20
    assert ploss(R_pred, R_true, points).item() > 1e-4


def test_sloss_at_most_ploss_and_equal_gradient_to_brute_force():
    gen = torch.Generator().manual_seed(1)
    points = torch.randn(4, 60, 3, generator=gen, dtype=torch.float64)
    R_true = random_rotations(4, generator=gen, dtype=torch.float64)
    R_pred = random_rotations(4, generator=gen, dtype=torch.float64).requires_grad_(True)
    ours = sloss(R_pred, R_true, points)
    assert (ours <= ploss(R_pred, R_true, points) + 1e-12).all()
    (g_ours,) = torch.autograd.grad(ours.sum(), R_pred)
    x_pred, x_true = points @ R_pred.transpose(-1, -2), points @ R_true.transpose(-1, -2)
    brute = ((x_pred[:, :, None] - x_true[:, None]) ** 2).sum(-1).amin(-1).mean(-1) / 2
    (g_brute,) = torch.autograd.grad(brute.sum(), R_pred)
    torch.testing.assert_close(ours, brute)
    torch.testing.assert_close(g_ours, g_brute)


def test_scene_loss_uses_sloss_only_for_symmetric():
    points = ring_cylinder().expand(2, -1, -1)
    T_true = make_transform(
        torch.eye(3, dtype=torch.float64).expand(2, 3, 3), torch.tensor([0.0, 0, 1], dtype=torch.float64)
    )
    T_pred = T_true.clone()
    T_pred[:, :3, :3] = axis_angle_to_matrix(Z * (2 * math.pi / 36))
    losses = scene_loss(T_pred, T_true, points, symmetric=torch.tensor([True, False]))
    assert losses[0].item() < 1e-20 and losses[1].item() > 1e-6


def _category_batch(seed, n_per_category=3, categories=(0, 1), points=64):
    """Instances with scattered authoring frames: each is one canonical shape per category, seen from T_obj_canon."""
    gen = torch.Generator().manual_seed(seed)
    shapes = {
        c: torch.randn(points, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.1, 0.05, 0.02])
        for c in categories
    }
    cats, obj_points, T_canon_obj = [], [], []
    for c in categories:
        for _ in range(n_per_category):
            T_obj_canon = make_transform(
                random_rotations((), generator=gen, dtype=torch.float64),
                torch.randn(3, generator=gen, dtype=torch.float64) * 0.1,
            )
            obj_points.append(apply_transform(T_obj_canon, shapes[c]))
            T_canon_obj.append(invert_transform(T_obj_canon))
            cats.append(c)
    return torch.stack(obj_points), torch.stack(T_canon_obj), torch.tensor(cats)


def test_canonical_loss_zero_for_consistent_transforms_positive_otherwise():
    points, T_canon_obj, cats = _category_batch(2)
    assert canonical_loss(points, T_canon_obj, cats).item() < 1e-20
    # the authoring frames themselves (identity transforms) disagree
    eye = torch.eye(4, dtype=torch.float64).expand_as(T_canon_obj)
    assert canonical_loss(points, eye, cats).item() > 1e-4
    # one instance out of line is enough
    wrong = T_canon_obj.clone()
    wrong[1] = make_transform(axis_angle_to_matrix(Z * 0.5), torch.zeros(3, dtype=torch.float64)) @ wrong[1]
    assert canonical_loss(points, wrong, cats).item() > 1e-6


def test_canonical_loss_ignores_pairs_across_categories():
    points, T_canon_obj, cats = _category_batch(3, n_per_category=1, categories=(0, 1, 2))
    T = T_canon_obj.clone().requires_grad_(True)
    loss = canonical_loss(points, T, cats)  # no two instances share a category
    assert loss.item() == 0
    loss.backward()
    assert torch.equal(T.grad, torch.zeros_like(T))


def test_canonical_loss_is_the_mean_over_same_category_pairs():
    points, T_canon_obj, cats = _category_batch(4, n_per_category=3, categories=(0, 1))
    eye = torch.eye(4, dtype=torch.float64).expand_as(T_canon_obj)
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6) if cats[i] == cats[j]]
    expected = torch.stack([shape_match(points[i], points[j]) for i, j in pairs]).mean()
    torch.testing.assert_close(canonical_loss(points, eye, cats), expected)


def test_canonical_loss_memory_stays_bounded():
    """64 instances of one category, 512 points: the naive B x B x N x N tensor would be 2 GiB."""
    gen = torch.Generator().manual_seed(5)
    points = torch.randn(64, 512, 3, generator=gen)
    T = make_transform(random_rotations(64, generator=gen), torch.zeros(64, 3)).requires_grad_(True)
    loss = canonical_loss(points, T, torch.zeros(64, dtype=torch.long))
    loss.backward()
    assert torch.isfinite(T.grad).all() and loss.item() > 0


def test_origin_penalties():
    cloud = torch.randn(100, 3, dtype=torch.float64) * 0.01
    near = cloud + torch.tensor([0.0, 0.0, 0.005], dtype=torch.float64)
    far = cloud + torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    t = 0.01**2
    assert origin_centroid_penalty(near, t).item() == 0
    assert origin_centroid_penalty(far, t).item() == pytest.approx((far.mean(0) ** 2).sum().item())
    assert origin_surface_penalty(near, t).item() == 0
    assert origin_surface_penalty(far, t).item() == pytest.approx((far**2).sum(-1).min().item())
    # the two differ: an origin at the centre of a wide ring is 0.2 m from every surface point...
    ring = ring_cylinder(radius=0.2)
    ring = ring - ring.mean(0)
    assert origin_centroid_penalty(ring, t).item() < 1e-20 and origin_surface_penalty(ring, t).item() > 0.03
    # ...while an origin on the surface is fine for eq. 4.10 and penalised by eq. 4.8
    on_surface = ring - ring[0]
    assert origin_surface_penalty(on_surface, t).item() == 0 and origin_centroid_penalty(on_surface, t).item() > 0.03
    # its gradient pulls the origin towards the object
    offset = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64, requires_grad=True)
    origin_surface_penalty(cloud + offset, t).backward()
    assert offset.grad[2] > 0


def test_focal_loss_values():
    target = torch.zeros(1, 1, 5, 5)
    target[0, 0, 2, 2] = 1.0
    target[0, 0, 2, 3] = 0.5
    good = torch.where(target == 1, 20.0, -20.0)
    assert focal_loss(good, target).item() < 1e-6
    logits = torch.full((1, 1, 5, 5), FOCAL_PRIOR_BIAS)
    p = 0.1
    # one peak, one half-weight neighbour, 23 plain negatives
    expected = -((1 - p) ** 2 * math.log(p) + (0.5**4 + 23) * p**2 * math.log(1 - p))
    assert focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-5)
    assert torch.sigmoid(torch.tensor(FOCAL_PRIOR_BIAS)).item() == pytest.approx(0.1)
    # a confidently wrong peak is finite thanks to the clamp
    assert math.isfinite(focal_loss(-good, target).item())
