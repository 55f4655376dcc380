"""caret.geometry: transforms and the pinhole camera."""

import numpy as np
import torch

from caret.geometry import (
    apply_transform,
    apply_transform_np,
    backproject,
    compose,
    intrinsics_matrix,
    invert_transform,
    invert_transform_np,
    make_transform,
    make_transform_np,
    project,
    project_np,
    rotation_of,
    translation_of,
)
from caret.rotations import random_rotations


def random_poses(shape, seed):
    gen = torch.Generator().manual_seed(seed)
    R = random_rotations(shape, generator=gen, dtype=torch.float64)
    t = torch.randn(*((shape,) if isinstance(shape, int) else shape), 3, generator=gen, dtype=torch.float64)
    return make_transform(R, t)


def test_make_transform_layout():
    R = random_rotations(2, generator=0, dtype=torch.float64)
    t = torch.tensor([[1.0, 2, 3], [4, 5, 6]], dtype=torch.float64)
    T = make_transform(R, t)
    assert T.shape == (2, 4, 4)
    assert torch.equal(rotation_of(T), R) and torch.equal(translation_of(T), t)
    assert torch.equal(T[:, 3], torch.tensor([[0.0, 0, 0, 1]] * 2, dtype=torch.float64))


def test_invert_and_compose():
    T_a_b, T_b_c = random_poses((3, 5), 1), random_poses((3, 5), 2)
    eye = torch.eye(4, dtype=torch.float64).expand(3, 5, 4, 4)
    torch.testing.assert_close(compose(T_a_b, invert_transform(T_a_b)), eye)
    torch.testing.assert_close(invert_transform(T_a_b), torch.linalg.inv(T_a_b))
    x_c = torch.randn(3, 5, 10, 3, dtype=torch.float64)
    # mapping c -> b -> a equals mapping with the composed T_a_c
    torch.testing.assert_close(
        apply_transform(T_a_b, apply_transform(T_b_c, x_c)), apply_transform(compose(T_a_b, T_b_c), x_c)
    )


def test_apply_transform_matches_homogeneous_product():
    T = random_poses(4, 3)
    x = torch.randn(4, 7, 3, dtype=torch.float64)
    homog = torch.cat((x, torch.ones(4, 7, 1, dtype=torch.float64)), -1)
    torch.testing.assert_close(apply_transform(T, x), (homog @ T.transpose(-1, -2))[..., :3])


def test_known_point_projects_to_known_pixel_and_back():
    K = intrinsics_matrix(fx=200.0, fy=180.0, cx=127.5, cy=120.0, dtype=torch.float64)
    point = torch.tensor([[0.1, -0.05, 0.5]], dtype=torch.float64)  # right of and above the axis
    uv = project(point, K)
    torch.testing.assert_close(uv, torch.tensor([[127.5 + 200 * 0.2, 120.0 - 180 * 0.1]], dtype=torch.float64))
    torch.testing.assert_close(backproject(uv, point[:, 2], K), point, atol=1e-15, rtol=0)


def test_project_backproject_round_trip_batched():
    K = intrinsics_matrix(300.0, 300.0, 128.0, 128.0, dtype=torch.float64).expand(2, 3, 3, 3)
    points = torch.randn(2, 3, 50, 3, dtype=torch.float64) * 0.1 + torch.tensor([0, 0, 1.0], dtype=torch.float64)
    uv = project(points, K)
    torch.testing.assert_close(backproject(uv, points[..., 2], K), points)


def test_principal_point_is_the_optical_axis():
    K = intrinsics_matrix(250.0, 250.0, 100.0, 90.0)
    assert torch.equal(project(torch.tensor([[0.0, 0.0, 2.0]]), K), torch.tensor([[100.0, 90.0]]))


def test_numpy_twins_match_the_torch_functions():
    T = random_poses((2, 3), 4)
    R, t = rotation_of(T).numpy(), translation_of(T).numpy()
    assert np.array_equal(make_transform_np(R, t), T.numpy())
    np.testing.assert_allclose(invert_transform_np(T.numpy()), invert_transform(T).numpy(), rtol=0, atol=1e-15)
    assert np.array_equal(make_transform_np(), np.eye(4)) and np.array_equal(
        make_transform_np(translation=t[0, 0])[:3, 3], t[0, 0]
    )
    K = intrinsics_matrix(200.0, 180.0, 127.5, 120.0, dtype=torch.float64)
    x = torch.randn(7, 3, dtype=torch.float64) * 0.1 + torch.tensor([0, 0, 0.8], dtype=torch.float64)
    cam = apply_transform_np(T[0, 0].numpy(), x.numpy())
    np.testing.assert_allclose(cam, apply_transform(T[0, 0], x).numpy(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(project_np(x.numpy(), K.numpy()), project(x, K).numpy(), rtol=0, atol=1e-12)
