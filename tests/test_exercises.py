"""caret.exercises: each check accepts a right answer, rejects a wrong one and waits for an unanswered stub."""

import numpy as np
import pytest
import torch

from caret import exercises
from caret.geometry import invert_transform, project
from caret.metrics import adds, auc
from caret.rotations import axis_angle_to_matrix
from caret.shapes import build_catalog


def _euler(angles):
    axes = torch.eye(3, dtype=angles.dtype)
    turns = [axis_angle_to_matrix(angles[..., i, None] * axes[2 - i]) for i in range(3)]
    return turns[0] @ turns[1] @ turns[2]


def _principal_axis(points):
    return np.linalg.svd(points - points.mean(0), full_matrices=False)[2][0]


def _centroid_peak(heatmap):
    """Weighted mean over the 5 x 5 cells around the argmax."""
    v, u = divmod(int(heatmap.argmax()), heatmap.shape[1])
    window = heatmap[v - 2 : v + 3, u - 2 : u + 3]
    us, vs = torch.meshgrid(torch.arange(u - 2, u + 3), torch.arange(v - 2, v + 3), indexing="xy")
    return torch.stack(((window * us).sum() / window.sum(), (window * vs).sum() / window.sum()))


def _argmax_peak(heatmap):
    v, u = divmod(int(heatmap.argmax()), heatmap.shape[1])
    return torch.tensor([u, v], dtype=torch.float64)


def _trapezoid_auc(distances):
    thresholds = np.linspace(0, 0.1, 1001)
    accuracy = (distances.numpy()[None] <= thresholds[:, None]).mean(1)
    return float(np.trapezoid(accuracy, thresholds) / 0.1 * 100)


@pytest.fixture(scope="module")
def bottles():
    catalog = build_catalog(n_train=3, n_val=0, n_test=0, frames="scattered")
    return catalog.instances("train", "bottle")


def _stub(*args):
    return None


CASES = {
    "euler_to_matrix": (exercises.check_euler_to_matrix, _euler, lambda a: _euler(a.flip(-1))),
    "origin_pixels": (
        exercises.check_origin_pixels,
        lambda T, K: project(T[:, None, :3, 3], K)[:, 0],
        lambda T, K: T[:, :2, 3] * K[0, 0] + K[:2, 2],  # forgot to divide by z
    ),
    "adds": (exercises.check_adds, adds, lambda T_est, T_gt, points: adds(T_gt, T_est, points) * 1.5),
    "subpixel_peak": (exercises.check_subpixel_peak, _centroid_peak, _argmax_peak),
    "inplane_target": (
        exercises.check_inplane_target,
        lambda R, a: axis_angle_to_matrix(a[:, None] * torch.tensor([0.0, 0, 1], dtype=R.dtype)) @ R,
        lambda R, a: R @ axis_angle_to_matrix(a[:, None] * torch.tensor([0.0, 0, 1], dtype=R.dtype)),
    ),
    "canonical_pose": (
        exercises.check_canonical_pose,
        lambda T_cam_obj, T_canon_obj: T_cam_obj @ invert_transform(T_canon_obj),
        lambda T_cam_obj, T_canon_obj: invert_transform(T_canon_obj) @ T_cam_obj,
    ),
    "auc": (exercises.check_auc, _trapezoid_auc, lambda d: auc(d, max_threshold=0.05)),
}


@pytest.mark.parametrize("name", CASES)
def test_check_accepts_right_rejects_wrong_waits_for_stub(name, capsys):
    check, right, wrong = CASES[name]
    assert check(right) is True
    assert check(wrong) is False
    assert check(_stub) is None
    assert "not answered yet" in capsys.readouterr().out


def test_symmetry_axis_check(bottles):
    assert exercises.check_symmetry_axis(_principal_axis, bottles) is True
    assert exercises.check_symmetry_axis(lambda p: -_principal_axis(p), bottles) is True  # the sign is free
    assert exercises.check_symmetry_axis(lambda p: np.array([0.0, 0.0, 1.0]), bottles) is False  # scattered frames
    assert exercises.check_symmetry_axis(_stub, bottles) is None
