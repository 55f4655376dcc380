"""caret.metrics: ADD, ADD-S, AUC and pose errors."""

import math

import numpy as np
import pytest
import torch

from caret.geometry import apply_transform, make_transform
from caret.metrics import (
    accuracy_curve,
    accuracy_under,
    add,
    add_or_adds,
    adds,
    auc,
    axis_angle_deg,
    pose_errors,
    rotation_error,
)
from caret.rotations import axis_angle_to_matrix, random_rotations
from tests.helpers import ring_cylinder


def random_pose_pairs(n, seed):
    gen = torch.Generator().manual_seed(seed)
    T_gt = make_transform(
        random_rotations(n, generator=gen, dtype=torch.float64), torch.randn(n, 3, generator=gen, dtype=torch.float64)
    )
    T_est = make_transform(
        random_rotations(n, generator=gen, dtype=torch.float64), torch.randn(n, 3, generator=gen, dtype=torch.float64)
    )
    return T_est, T_gt


def test_add_is_mean_l2_not_squared():
    points = torch.randn(100, 3, dtype=torch.float64)
    T_gt = make_transform(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0, 1], dtype=torch.float64))
    T_est = make_transform(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.03, 1], dtype=torch.float64))
    assert add(T_est, T_gt, points).item() == pytest.approx(0.03, abs=1e-15)


def test_add_matches_brute_force():
    T_est, T_gt = random_pose_pairs(20, 0)
    points = torch.randn(20, 50, 3, dtype=torch.float64)
    brute = (apply_transform(T_est, points) - apply_transform(T_gt, points)).norm(dim=-1).mean(-1)
    torch.testing.assert_close(add(T_est, T_gt, points), brute)


def test_adds_matches_brute_force_and_is_at_most_add():
    T_est, T_gt = random_pose_pairs(64, 1)
    points = torch.randn(64, 80, 3, dtype=torch.float64) * 0.05
    x_est, x_gt = apply_transform(T_est, points).numpy(), apply_transform(T_gt, points).numpy()
    brute = np.linalg.norm(x_gt[:, :, None] - x_est[:, None], axis=-1).min(-1).mean(-1)
    got = adds(T_est, T_gt, points)
    np.testing.assert_allclose(got.numpy(), brute, atol=1e-12)
    assert (got <= add(T_est, T_gt, points) + 1e-12).all()


def test_adds_forgives_symmetry_add_does_not():
    points = ring_cylinder()
    T_gt = make_transform(
        random_rotations(1, generator=2, dtype=torch.float64)[0], torch.tensor([0.1, -0.2, 0.9], dtype=torch.float64)
    )
    about_axis = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) * (7 * 2 * math.pi / 36))
    T_est = T_gt.clone()
    T_est[:3, :3] = T_gt[:3, :3] @ about_axis  # rotate the object about its own axis
    assert adds(T_est, T_gt, points).item() < 1e-9  # float64 cdist (matmul form) is exact to ~1e-10 m
    assert add(T_est, T_gt, points).item() > 0.01
    assert add_or_adds(T_est, T_gt, points, symmetric=True).item() < 1e-9
    assert add_or_adds(T_est, T_gt, points, symmetric=False).item() > 0.01


def test_adds_keeps_millimetres_far_from_the_origin():
    """float32 cdist on raw coordinates 100 m away loses millimetres; centring in float64 does not."""
    points = (torch.randn(300, 3) * 0.05).float()
    far = torch.tensor([100.0, 50.0, 200.0])
    T_gt = make_transform(torch.eye(3), far)
    T_est = make_transform(torch.eye(3), far + torch.tensor([0.001, 0.0, 0.0]))
    assert adds(T_est, T_gt, points).item() <= 0.001 + 1e-9
    assert add(T_est, T_gt, points).item() == pytest.approx(0.001, rel=1e-3)


def vocap_reference(distances, max_threshold=0.1):
    """PoseCNN's YCB-toolbox VOCap, written as that toolbox does it (monotone envelope, change points)."""
    d = np.sort(np.asarray(distances, dtype=np.float64))
    n = len(d)
    d[d > max_threshold] = np.inf
    accuracy = np.cumsum(np.ones(n)) / n
    keep = np.isfinite(d)
    rec, prec = d[keep], accuracy[keep]
    mrec = np.concatenate(([0.0], rec, [max_threshold]))
    mpre = np.concatenate(([0.0], prec, [prec[-1] if prec.size else 0.0]))
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.where(mrec[1:] != mrec[:-1])[0] + 1
    return np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) * 10 * 100


def test_auc_known_lists():
    assert auc(torch.zeros(10)) == pytest.approx(100.0)
    assert auc(torch.full((10,), 0.2)) == 0.0
    n = 50
    uniform = torch.arange(1, n + 1, dtype=torch.float64) * 0.1 / n
    assert auc(uniform) == pytest.approx(50 * (n + 1) / n)  # the step rule...
    exact = 50 * (n - 1) / n  # ...against the exact area under k/n steps
    assert 0 <= auc(uniform) - exact <= 100 / n + 1e-9
    # half the poses missing (> 10 cm) halves the score
    assert auc(torch.cat((uniform, torch.full((n,), 0.5)))) == pytest.approx(auc(uniform) / 2)
    assert math.isnan(auc(torch.zeros(0)))


def test_auc_matches_the_posecnn_reference():
    rng = np.random.default_rng(3)
    for _ in range(20):
        d = rng.exponential(0.04, size=rng.integers(1, 200))
        assert auc(d) == pytest.approx(vocap_reference(d), abs=1e-9)


def test_accuracy_under_and_curve():
    d = torch.tensor([0.001, 0.005, 0.011, 0.2])
    assert accuracy_under(d, diameters=0.1) == pytest.approx(0.5)
    assert accuracy_under(d, diameters=torch.tensor([0.1, 0.1, 0.2, 0.1])) == pytest.approx(0.75)
    torch.testing.assert_close(
        accuracy_curve(d, torch.tensor([0.0, 0.005, 1.0])), torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    )


def test_rotation_and_translation_errors():
    axis = torch.tensor([1.0, 2.0, 2.0]) / 3
    R_est = axis_angle_to_matrix(axis * math.radians(30))
    assert math.degrees(rotation_error(R_est, torch.eye(3)).item()) == pytest.approx(30, abs=1e-4)
    T_est = make_transform(R_est, torch.tensor([0.3, 0.4, 1.0]))
    T_gt = make_transform(torch.eye(3), torch.tensor([0.0, 0.0, 1.0]))
    r, t = pose_errors(T_est, T_gt)
    assert r.dtype == torch.float64 and t.item() == pytest.approx(0.5)


def test_axis_angle_ignores_turns_about_the_axis():
    R_gt = random_rotations(16, generator=4, dtype=torch.float64)
    axis = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)  # any length
    turn = axis_angle_to_matrix(
        torch.rand(16, 1, dtype=torch.float64) * 6 * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    )
    assert torch.allclose(axis_angle_deg(R_gt @ turn, R_gt, axis), torch.zeros(16, dtype=torch.float64), atol=1e-5)
    tilt = axis_angle_to_matrix(torch.tensor([math.radians(37.0), 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(
        axis_angle_deg(R_gt @ tilt, R_gt, axis), torch.full((16,), 37.0, dtype=torch.float64), atol=1e-9
    )
