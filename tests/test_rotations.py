"""caret.rotations: round trips, agreement with scipy, gradients, degenerate inputs."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from caret.rotations import (
    REPRESENTATIONS,
    axis_angle_to_matrix,
    chordal_distance,
    geodesic_angle,
    get_representation,
    matrix_to_nined,
    matrix_to_quat,
    matrix_to_sixd,
    nined_to_matrix,
    quat_to_matrix,
    random_rotations,
    random_rotations_up_to,
    sixd_to_matrix,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-5, torch.float64: 1e-12}


def assert_rotations(R, atol):
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_to_matrix_agrees_with_scipy(dtype):
    q = torch.randn(500, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3
    expected = Rotation.from_quat(q.numpy()).as_matrix()  # scipy: (x, y, z, w), normalises
    got = quat_to_matrix(q.to(dtype))
    np.testing.assert_allclose(got.double().numpy(), expected, atol=10 * TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_to_quat_agrees_with_scipy(dtype):
    R = Rotation.random(500, random_state=1)
    expected = R.as_quat(canonical=True)  # w >= 0
    got = matrix_to_quat(torch.as_tensor(R.as_matrix(), dtype=dtype))
    np.testing.assert_allclose(got.double().numpy(), expected, atol=10 * TOL[dtype])
    assert (got[..., 3] >= 0).all()


@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, 1e-9, 0.0])
def test_matrix_to_quat_near_identity_and_half_turn(angle):
    axes = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    R = axis_angle_to_matrix(axes * angle)
    q = matrix_to_quat(R)
    torch.testing.assert_close(quat_to_matrix(q), R, atol=1e-12, rtol=0)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(4, dtype=torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", sorted(REPRESENTATIONS))
def test_round_trip_matrix_representation_matrix(name, dtype):
    rep = get_representation(name)
    R = random_rotations((7, 11), generator=2, dtype=dtype)  # two leading batch dims
    encoded = rep.from_matrix(R)
    assert encoded.shape == (7, 11, rep.dim)
    torch.testing.assert_close(rep.to_matrix(encoded), R, atol=20 * TOL[dtype], rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", sorted(REPRESENTATIONS))
def test_any_output_maps_to_a_rotation(name, dtype):
    rep = get_representation(name)
    raw = torch.randn(3, 5, rep.dim, generator=torch.Generator().manual_seed(3), dtype=dtype)
    assert_rotations(rep.to_matrix(raw), atol=20 * TOL[dtype])


def test_quat_round_trip_up_to_sign():
    q = torch.randn(300, 4, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    back = matrix_to_quat(quat_to_matrix(q))
    torch.testing.assert_close(back, q * torch.sign(q[..., 3:]), atol=1e-12, rtol=0)
    torch.testing.assert_close(quat_to_matrix(-q), quat_to_matrix(q))  # the double cover


def test_sixd_is_gram_schmidt_on_columns():
    raw = torch.randn(200, 6, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    R = sixd_to_matrix(raw)
    a1, a2 = raw[:, :3], raw[:, 3:]
    # b1 is a1's direction; b2 lies in span(a1, a2) on a2's side; columns, not rows.
    torch.testing.assert_close(R[:, :, 0], a1 / a1.norm(dim=-1, keepdim=True))
    normal = torch.linalg.cross(a1, a2, dim=-1)
    torch.testing.assert_close((R[:, :, 1] * normal).sum(-1), torch.zeros(200, dtype=torch.float64), atol=1e-12, rtol=0)
    assert ((R[:, :, 1] * a2).sum(-1) > 0).all()
    torch.testing.assert_close(matrix_to_sixd(R)[:, :3], R[:, :, 0])


@pytest.mark.parametrize("dtype", DTYPES)
def test_nined_is_the_nearest_rotation(dtype):
    M = torch.randn(100, 3, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    R = nined_to_matrix(matrix_to_nined(M).to(dtype)).double()
    U, _, Vh = np.linalg.svd(M.numpy())
    d = np.linalg.det(U @ Vh)
    expected = U @ (np.eye(3)[None] * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[:, None, :]) @ Vh
    np.testing.assert_allclose(R.numpy(), expected, atol=100 * TOL[dtype])
    # and no other rotation is closer to M in the Frobenius norm
    others = random_rotations((100, 50), generator=7, dtype=torch.float64)
    assert ((others - M[:, None]) ** 2).sum((-1, -2)).min(1).values.ge(((R - M) ** 2).sum((-1, -2)) - 1e-9).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_angle_agrees_with_scipy(dtype):
    r1, r2 = Rotation.random(300, random_state=8), Rotation.random(300, random_state=9)
    expected = (r1.inv() * r2).magnitude()
    got = geodesic_angle(torch.as_tensor(r1.as_matrix(), dtype=dtype), torch.as_tensor(r2.as_matrix(), dtype=dtype))
    np.testing.assert_allclose(got.double().numpy(), expected, atol=1e-5 if dtype == torch.float32 else 1e-10)


def test_geodesic_angle_accurate_for_small_angles_in_float32():
    axis = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    for angle in (1e-4, 1e-3, 3.0, math.pi - 1e-3):
        R = axis_angle_to_matrix(axis * angle).float()
        got = geodesic_angle(torch.eye(3), R).item()
        assert abs(got - angle) < 2e-6 + 1e-5 * angle, (angle, got)


def test_chordal_distance_is_four_times_one_minus_cos():
    R1 = random_rotations(50, generator=10, dtype=torch.float64)
    R2 = random_rotations(50, generator=11, dtype=torch.float64)
    torch.testing.assert_close(chordal_distance(R1, R2), 4 * (1 - torch.cos(geodesic_angle(R1, R2))))


def test_random_rotations_are_uniform_and_reproducible():
    R = random_rotations(20000, generator=12, dtype=torch.float64)
    assert_rotations(R, atol=1e-12)
    # Haar measure: E[R] = 0, and trace(R) = 1 + 2cos(angle) has mean 0 and variance 1.
    assert R.mean(0).abs().max() < 0.03
    trace = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    assert abs(trace.mean()) < 0.03 and abs(trace.var() - 1) < 0.05
    assert torch.equal(random_rotations(5, generator=12), random_rotations(5, generator=12))
    assert not torch.equal(random_rotations(5, generator=12), random_rotations(5, generator=13))


def test_random_rotations_up_to_respects_max_angle():
    R = random_rotations_up_to(2000, math.radians(15), generator=14, dtype=torch.float64)
    angles = geodesic_angle(torch.eye(3, dtype=torch.float64), R)
    assert angles.max() <= math.radians(15) + 1e-12
    assert angles.max() > math.radians(14.5)


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(REPRESENTATIONS))
def test_gradcheck_to_matrix(name):
    rep = get_representation(name)
    raw = torch.randn(4, rep.dim, generator=torch.Generator().manual_seed(15), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rep.to_matrix, (raw,))


def test_gradcheck_matrix_to_quat_and_geodesic():
    R = random_rotations(4, generator=16, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(matrix_to_quat, (R,))
    R2 = random_rotations(4, generator=17, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: geodesic_angle(a, R2), (R,))


def _finite_forward_backward(fn, x):
    x = x.clone().requires_grad_(True)
    out = fn(x)
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(18), dtype=out.dtype)
    (out * weights).sum().backward()
    return out, x.grad


DEGENERATE = {
    "zero quaternion": ("quat", torch.zeros(4)),
    "zero 6d": ("6d", torch.zeros(6)),
    "zero first 6d vector": ("6d", torch.tensor([0.0, 0, 0, 0, 1, 0])),
    "collinear 6d": ("6d", torch.tensor([1.0, 2, 3, 2, 4, 6])),
    "anti-parallel 6d": ("6d", torch.tensor([0.0, 0, 1, 0, 0, -5])),
    "identity 9d": ("9d", torch.eye(3).flatten()),
    "rank-2 9d": ("9d", torch.diag(torch.tensor([2.0, 1.0, 0.0])).flatten()),
    "rank-1 9d": ("9d", torch.outer(torch.tensor([1.0, 2, 3]), torch.tensor([0.5, -1, 2])).flatten()),
    "zero 9d": ("9d", torch.zeros(9)),
}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", sorted(DEGENERATE))
def test_degenerate_inputs_give_rotations_and_finite_gradients(case, dtype):
    name, raw = DEGENERATE[case]
    R, grad = _finite_forward_backward(get_representation(name).to_matrix, raw.to(dtype))
    assert torch.isfinite(R).all() and torch.isfinite(grad).all(), case
    assert_rotations(R, atol=20 * TOL[dtype])


def test_naive_svd_backward_is_nan_where_ours_is_not():
    """The reason for special_procrustes: the textbook SVD backward fails at M = I."""

    def naive(m9):
        U, _, Vh = torch.linalg.svd(m9.reshape(3, 3))
        return U @ Vh

    _, naive_grad = _finite_forward_backward(naive, torch.eye(3, dtype=torch.float64).flatten())
    _, our_grad = _finite_forward_backward(nined_to_matrix, torch.eye(3, dtype=torch.float64).flatten())
    assert not torch.isfinite(naive_grad).all()
    assert torch.isfinite(our_grad).all()


def test_geodesic_gradient_finite_at_zero_angle():
    R = random_rotations(3, generator=19, dtype=torch.float64)
    _, grad = _finite_forward_backward(lambda a: geodesic_angle(a, R), R)
    assert torch.isfinite(grad).all()


def test_unknown_representation_names_the_choices():
    with pytest.raises(ValueError, match="quat"):
        get_representation("euler")
