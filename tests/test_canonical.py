"""caret.canonical: fitting canonical frames directly and with the PointNet canonical module."""

import numpy as np
import pytest
import torch

from caret import shapes
from caret.canonical import (
    apply_canonical_module,
    fit_canonical_transforms,
    frame_disagreement,
    origin_distances,
    train_canonical_module,
)
from caret.geometry import apply_transform, compose, invert_transform, make_transform
from caret.losses import canonical_loss
from caret.rotations import cube_rotations, geodesic_angle, random_rotations


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: these small problems run faster so on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _points(category, indices, frames="prealigned", n=128):
    insts = [shapes.make_instance(category, i, frames=frames) for i in indices]
    return torch.tensor(np.stack([i.points[:n] for i in insts])), torch.tensor(
        np.stack([i.T_design_obj for i in insts])
    )


@pytest.fixture(scope="module")
def copies():
    """Four copies of one drill, each seen in a known random frame: points_i = T_i^-1 @ drill."""
    drill = torch.tensor(shapes.make_instance("drill", 0).points[:128], dtype=torch.float32)
    R = random_rotations(4, generator=3)
    t = torch.randn(4, 3, generator=torch.Generator().manual_seed(4)) * 0.05
    T_shape_obj = make_transform(R, t)  # obj_i -> the drill's own frame
    points = apply_transform(invert_transform(T_shape_obj), drill)
    return points, T_shape_obj


def test_cube_rotations_are_the_24_proper_ones():
    R = cube_rotations(torch.float64)
    assert R.shape == (24, 3, 3) and torch.equal(R[0], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(24, 3, 3))
    assert torch.allclose(torch.linalg.det(R), torch.ones(24, dtype=torch.float64))
    assert len({tuple(m.flatten().tolist()) for m in R}) == 24


def test_fit_recovers_known_transforms_up_to_the_gauge(copies):
    points, T_shape_obj = copies
    cats = torch.zeros(4, dtype=torch.long)
    fit = fit_canonical_transforms(points, cats, steps=150, lr=0.01, starts=24, seed=0, T_ref_obj=T_shape_obj)
    assert torch.equal(fit.T_canon_obj[0], torch.eye(4))  # the gauge: instance 0's authoring frame
    # with T_canon_obj[0] = I, the canonical frame is obj_0: T_canon_obj[i] = T_shape_obj[0]^-1 @ T_shape_obj[i]
    expected = compose(invert_transform(T_shape_obj[0]).expand(4, 4, 4), T_shape_obj)
    angle = geodesic_angle(fit.T_canon_obj[:, :3, :3].double(), expected[:, :3, :3].double())
    assert float(angle.max()) < np.radians(1.0), angle
    assert (fit.T_canon_obj[:, :3, 3] - expected[:, :3, 3]).norm(dim=-1).max() < 2e-3
    identity = float(canonical_loss(points, torch.eye(4).expand(4, 4, 4), cats))
    assert fit.final_loss < 1e-6 < identity
    assert fit.alignment_error[-1] < 2e-3  # gauge-free error against the known common frame, metres


def test_loss_curve_falls_on_scattered_instances():
    points, T_design_obj = _points("drill", range(4), frames="scattered")
    fit = fit_canonical_transforms(points, torch.zeros(4, dtype=torch.long), steps=60, seed=0, T_ref_obj=T_design_obj)
    identity = float(canonical_loss(points, torch.eye(4).expand(4, 4, 4), torch.zeros(4, dtype=torch.long)))
    assert fit.loss[-1] < fit.loss[0] and fit.final_loss < 0.2 * identity
    assert fit.alignment_error[-1] < 0.03  # within 3 cm of the design frame's alignment, up to the gauge


def test_frame_disagreement_is_gauge_free(copies):
    points, T_shape_obj = copies
    T_canon_obj = invert_transform(T_shape_obj)  # wrong way round: a real disagreement
    G = make_transform(random_rotations((), generator=9), torch.tensor([0.3, -0.2, 0.1]))
    d1, a1 = frame_disagreement(T_canon_obj, T_shape_obj, points)
    d2, a2 = frame_disagreement(compose(G.expand(4, 4, 4), T_canon_obj), T_shape_obj, points)
    assert d1 > 0.01 and torch.allclose(d1, d2) and torch.allclose(a1, a2)
    d0, a0 = frame_disagreement(compose(G.expand(4, 4, 4), T_shape_obj), T_shape_obj, points)  # = reference up to G
    assert d0 < 1e-5 and a0 < 1e-3


def test_regulariser_keeps_the_origin_near_the_object():
    points, _ = _points("drill", range(3), frames="scattered", n=96)
    cats = torch.zeros(3, dtype=torch.long)
    kwargs = dict(steps=300, lr=0.02, starts=1, fix_first=False, anneal=False, translation_noise=0.01, seed=1)
    free = fit_canonical_transforms(points, cats, reg_weight=0.0, **kwargs)
    held = fit_canonical_transforms(points, cats, reg_weight=1.0, reg_threshold=0.02**2, **kwargs)
    dmin, _ = origin_distances(apply_transform(held.T_canon_obj, points))
    assert dmin.max() < 0.03 and held.origin_min_distance[-50:].max() < 0.05  # noise kicks it 1 cm a step
    assert free.origin_min_distance[-1] > 0.1  # without the regulariser the origin wanders off


def test_fit_is_deterministic():
    points, _ = _points("drill", range(3), frames="scattered", n=64)
    cats = torch.zeros(3, dtype=torch.long)
    kwargs = dict(steps=20, prealign_steps=5, starts=30, fix_first=False, translation_noise=0.002, seed=5)
    a = fit_canonical_transforms(points, cats, **kwargs)
    b = fit_canonical_transforms(points, cats, **kwargs)
    assert torch.equal(a.T_canon_obj, b.T_canon_obj) and np.array_equal(a.loss, b.loss)


def test_module_aligns_held_out_instances_and_is_deterministic():
    train, _ = _points("drill", range(6), n=192)
    test, _ = _points("drill", range(100, 104), n=128)
    kwargs = dict(steps=120, lr=2e-3, point_noise_deg=15.0, batch_points=128, eval_points=test, eval_every=60, seed=0)
    net, hist = train_canonical_module(train, torch.zeros(6, dtype=torch.long), **kwargs)
    cats = torch.zeros(4, dtype=torch.long)
    held_out = float(canonical_loss(test, apply_canonical_module(net, test), cats))
    identity = float(canonical_loss(test, torch.eye(4).expand(4, 4, 4), cats))
    assert held_out < 0.5 * identity, (held_out, identity)
    assert np.isclose(hist["eval_loss"][-1], held_out) and np.isclose(hist["eval_identity"], identity)
    assert hist["loss"][-10:].mean() < hist["loss"][:10].mean()
    net2, hist2 = train_canonical_module(train, torch.zeros(6, dtype=torch.long), **{**kwargs, "steps": 5})
    net3, hist3 = train_canonical_module(train, torch.zeros(6, dtype=torch.long), **{**kwargs, "steps": 5})
    assert np.array_equal(hist2["loss"], hist3["loss"])
    assert torch.equal(apply_canonical_module(net2, test), apply_canonical_module(net3, test))
