"""caret.shapes: the category families, authoring frames, the split, distractors and real-mesh loading."""

import json
import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from caret import shapes as S
from caret.metrics import add, adds
from caret.shapes import families


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _bbox_centre(v: np.ndarray) -> np.ndarray:
    return 0.5 * (v.min(0) + v.max(0))


def _distance_to_mesh(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """For each point, the distance to the nearest triangle whose plane it projects inside (brute force)."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = points[:, None, :] - a[None]  # (P, F, 3)
    height = np.einsum("pfk,fk->pf", d, n)
    proj = d - height[..., None] * n[None]
    # barycentric coordinates of the projection
    g11, g12, g22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    r1, r2 = np.einsum("pfk,fk->pf", proj, e1), np.einsum("pfk,fk->pf", proj, e2)
    det = g11 * g22 - g12**2
    u, v = (g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det
    ok = (u >= -1e-4) & (v >= -1e-4) & (u + v <= 1 + 1e-4)
    return np.where(ok, np.abs(height), np.inf).min(1)


def test_categories_and_class_ids():
    assert S.CATEGORIES == ("drill", "bottle", "camera", "sprayer")
    assert [S.class_id(c) for c in S.CATEGORIES] == [1, 2, 3, 4]
    assert S.make_instance("camera", 0).class_id == 3
    with pytest.raises(ValueError, match="unknown category"):
        S.make_instance("teapot", 0)
    with pytest.raises(ValueError, match="unknown frames"):
        S.make_instance("drill", 0, frames="random")


def test_same_arguments_same_bytes_and_indices_differ():
    first = S.make_instance("sprayer", 3, seed=5, frames="scattered")
    families._make_instance.cache_clear()
    families._design_shape.cache_clear()
    again = S.make_instance("sprayer", 3, seed=5, frames="scattered")
    assert first is not again
    assert first.mesh.vertices.tobytes() == again.mesh.vertices.tobytes()
    assert first.mesh.faces.tobytes() == again.mesh.faces.tobytes()
    assert first.points.tobytes() == again.points.tobytes()
    assert first.T_design_obj.tobytes() == again.T_design_obj.tobytes()
    assert S.make_instance("sprayer", 3, seed=5, frames="scattered") is again  # memoised
    other = S.make_instance("sprayer", 4, seed=5, frames="scattered")
    assert other.instance_id == "sprayer_004" != again.instance_id
    assert other.params != again.params
    assert S.make_instance("sprayer", 3, seed=6).params != again.params  # the seed changes the shape


@pytest.mark.parametrize("category", S.CATEGORIES)
def test_sizes_faces_and_base(category):
    axis, lo, hi = S.SIZE_RANGES[category]
    sizes = []
    for index in range(8):
        inst = S.make_instance(category, index)
        v = inst.design_vertices()
        sizes.append(np.ptp(v[:, axis]))
        assert lo <= sizes[-1] <= hi, (inst.instance_id, sizes[-1])
        assert abs(v[:, 2].min()) < 1e-9, "the base sits on z = 0 of the design frame"
        assert 100 < inst.num_faces <= S.MAX_FACES
        assert inst.points.shape == (1024, 3) and inst.points.dtype == np.float32
        assert 0.05 < inst.diameter < 0.45
        assert not inst.points.flags.writeable
    assert np.ptp(sizes) > 0.15 * (hi - lo), "instances differ in size"


def test_catalog_split_is_disjoint_fixed_and_sized():
    cat = S.build_catalog(seed=1, n_train=3, n_val=2, n_test=1)
    ids = {split: [inst.instance_id for inst in cat.instances(split)] for split in S.SPLITS}
    assert {k: len(v) for k, v in ids.items()} == {"train": 12, "val": 8, "test": 4}
    assert len(set(ids["train"]) | set(ids["val"]) | set(ids["test"])) == 24
    assert [inst.category for inst in cat.instances("test")] == list(S.CATEGORIES)
    assert len(cat.instances("val", "bottle")) == 2
    assert all(cat.split_of(i) == split for split, v in ids.items() for i in v)
    bigger = S.build_catalog(seed=1, n_train=5, n_val=2, n_test=1)
    assert [i.instance_id for i in bigger.instances("test")] == ids["test"], "more training shapes, same test set"
    assert bigger.instances("test")[0] is cat.instances("test")[0]
    with pytest.raises(ValueError, match="unknown split"):
        cat.instances("holdout")
    split = S.split_instances("val", seed=1, n_train=3, n_val=2, n_test=1)
    assert split is S.split_instances("val", seed=1, n_train=3, n_val=2, n_test=1)
    assert [i.instance_id for i in split] == ids["val"]


def test_bottle_is_symmetric_about_its_axis():
    bottle = S.make_instance("bottle", 2, frames="scattered")
    assert bottle.symmetric and np.isclose(np.linalg.norm(bottle.symmetry_axis), 1.0)
    assert not S.make_instance("drill", 2).symmetric and S.make_instance("drill", 2).symmetry_axis is None
    vertices = torch.as_tensor(np.asarray(bottle.mesh.vertices))

    def about_axis(angle: float, axis: np.ndarray, through: np.ndarray) -> torch.Tensor:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(angle * axis).as_matrix()
        T[:3, 3] = through - T[:3, :3] @ through
        return torch.as_tensor(T)

    identity = torch.eye(4, dtype=torch.float64)
    step = 2 * math.pi / families._SECTIONS  # the mesh is a polygon of revolution: this permutes its vertices
    T = about_axis(3 * step, bottle.symmetry_axis, bottle.symmetry_offset)
    assert adds(T, identity, vertices) < 1e-9
    assert add(T, identity, vertices) > 0.01
    # any angle: the dense points of the turned bottle still lie on the bottle (ADD-S ~ sampling gap)
    points = torch.tensor(bottle.points)  # a copy: instance arrays are read-only
    T = about_axis(1.0, bottle.symmetry_axis, bottle.symmetry_offset)
    assert adds(T, identity, points) < 0.004 < 0.03 < add(T, identity, points)
    # a turn about another axis, or of the drill about its up axis, is seen by ADD-S
    tilt = about_axis(
        1.0,
        np.cross(bottle.symmetry_axis, [1.0, 0, 0]) / np.linalg.norm(np.cross(bottle.symmetry_axis, [1.0, 0, 0])),
        bottle.symmetry_offset,
    )
    assert adds(tilt, identity, points) > 0.01
    drill = S.make_instance("drill", 2)
    up = drill.T_design_obj[:3, :3].T @ [0, 0, 1.0]
    assert (
        adds(
            about_axis(1.0, up, drill.T_design_obj[:3, :3].T @ -drill.T_design_obj[:3, 3]),
            identity,
            torch.tensor(drill.points),
        )
        > 0.01
    )


def test_authoring_origins_follow_their_rule_and_differ():
    origins = set()
    for index in range(12):
        inst = S.make_instance("drill", index)
        origins.add(inst.origin)
        v = inst.design_vertices()
        o = inst.T_design_obj[:3, 3]
        if inst.origin == "base":
            assert np.allclose(o, [*_bbox_centre(v)[:2], 0.0], atol=1e-9)
        elif inst.origin == "bbox":
            assert np.allclose(o, _bbox_centre(v), atol=1e-9)
        else:
            assert np.allclose(o, trimesh.Trimesh(v, inst.mesh.faces, process=False).centroid, atol=1e-9)
    assert origins == set(S.ORIGINS)
    # in the object frames the origin really moves: the bbox centre sits at 0 for "bbox" only (axes
    # permuted, so that the object frame's bounding box is the design frame's)
    by_origin = {}
    for index in range(12):
        inst = S.make_instance("camera", index, frames="permuted")
        by_origin.setdefault(inst.origin, []).append(np.linalg.norm(_bbox_centre(np.asarray(inst.mesh.vertices))))
    assert max(by_origin["bbox"]) < 1e-9 < 0.02 < min(by_origin["base"])


def test_frames_prealigned_small_scattered_uniform_permuted_axes():
    pre, sca = [], []
    for index in range(24):
        a = S.make_instance("camera", index, frames="prealigned")
        b = S.make_instance("camera", index, frames="scattered")
        c = S.make_instance("camera", index, frames="permuted")
        for inst in (a, b, c):
            R = inst.T_design_obj[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        pre.append(_angle_deg(a.T_design_obj[:3, :3]))
        sca.append(_angle_deg(b.T_design_obj[:3, :3]))
        assert np.allclose(np.abs(c.T_design_obj[:3, :3]).sum(0), 1.0)  # a signed permutation
        # the frame changes, the object does not
        assert a.origin == b.origin and np.allclose(a.design_vertices(), b.design_vertices(), atol=1e-12)
        assert np.allclose(a.design_points(), b.design_points(), atol=1e-6)
    assert max(pre) <= S.PREALIGNED_MAX_DEG + 1e-9
    assert np.median(sca) > 60 and max(sca) > 120  # uniform rotations: median angle ~126 degrees


@pytest.mark.parametrize("category", S.CATEGORIES)
def test_design_frame_overlays_a_categorys_instances(category):
    insts = [S.make_instance(category, i, frames="scattered") for i in range(5)]
    pairs = [(a, b) for k, a in enumerate(insts) for b in insts[k + 1 :]]
    in_design = np.mean([_chamfer(a.design_points(), b.design_points()) for a, b in pairs])
    in_object = np.mean([_chamfer(a.points, b.points) for a, b in pairs])
    diameter = np.mean([inst.diameter for inst in insts])
    assert in_design < 0.75 * in_object
    assert in_design < 0.08 * diameter
    centres = np.array([_bbox_centre(inst.design_vertices()) for inst in insts])
    assert pdist(centres).max() < 0.25 * diameter


def test_diameter_is_exact_and_points_lie_on_the_surface():
    for category in S.CATEGORIES:
        inst = S.make_instance(category, 1, frames="scattered")
        assert math.isclose(inst.diameter, pdist(np.asarray(inst.mesh.vertices)).max(), rel_tol=1e-12)
        sample = inst.points[::8].astype(np.float64)
        assert _distance_to_mesh(sample, inst.mesh).max() < 1e-5
        assert len(np.unique(inst.points, axis=0)) == len(inst.points)
        # farthest-point samples spread out: no two much closer than a uniform sample would allow
        nearest = cKDTree(inst.points).query(inst.points, k=2)[0][:, 1]
        assert nearest.min() > 0.1 * np.median(nearest)
    assert S.make_instance("drill", 0, num_points=64).points.shape == (64, 3)


def test_distractor_paths_exist():
    paths = S.distractor_paths()
    assert len(paths) > 100 and paths == sorted(paths)
    assert all(p.is_file() and p.suffix == ".urdf" for p in paths)
    assert any(p.name == "duck_vhacd.urdf" for p in paths)


# ---- real meshes from a folder --------------------------------------------------------------------------


def _write(folder, entries, meshes=None):
    for name, mesh in (meshes or {}).items():
        mesh.export(folder / name)
    (folder / "manifest.json").write_text(json.dumps(entries))
    return folder


def test_load_valid_obj_and_ply(tmp_path):
    box_mm = trimesh.creation.box(extents=(100.0, 60.0, 40.0))  # millimetres
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.2, sections=32)
    folder = _write(
        tmp_path,
        [
            {"file": "box.obj", "category": "camera", "symmetric": False, "scale": 0.001},
            {"file": "can.ply", "category": "bottle", "symmetric": True, "symmetry_axis": [0, 0, 2]},
        ],
        {"box.obj": box_mm, "can.ply": cyl},
    )
    box, can = S.load_mesh_folder(folder, num_points=256)
    assert (box.instance_id, box.category, box.symmetric, box.T_design_obj) == ("real_box", "camera", False, None)
    assert math.isclose(box.diameter, math.sqrt(0.1**2 + 0.06**2 + 0.04**2), rel_tol=1e-9)
    assert box.points.shape == (256, 3) and np.abs(box.points).max() <= 0.05 + 1e-6
    assert can.symmetric and np.allclose(can.symmetry_axis, [0, 0, 1])
    assert _distance_to_mesh(can.points[::4].astype(np.float64), can.mesh).max() < 1e-5


def test_large_mesh_is_simplified_or_warned(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20480 faces
    folder = _write(tmp_path, [{"file": "ball.stl", "category": "bottle", "symmetric": True}], {"ball.stl": sphere})
    try:
        import fast_simplification  # noqa: F401
    except ImportError:
        with pytest.warns(UserWarning, match="cannot be simplified"):
            (ball,) = S.load_mesh_folder(folder, num_points=32, max_faces=5000)
    else:
        (ball,) = S.load_mesh_folder(folder, num_points=32, max_faces=5000)
        assert len(ball.mesh.faces) <= 5000


@pytest.mark.parametrize(
    "case, match",
    [
        ("no_folder", r"no such folder"),
        ("no_manifest", r"missing manifest"),
        ("bad_json", r"not valid JSON"),
        ("no_category_key", r"has no 'category'"),
        ("missing_file", r"gone\.obj: file not found"),
        ("unknown_category", r"teapot\.obj: unknown category 'teapot'"),
        ("unreadable", r"junk\.ply: unreadable mesh"),
        ("empty", r"empty\.obj: empty mesh"),
        ("nan", r"nan\.obj: 1 vertices are NaN or infinite"),
        ("millimetres", r"big\.obj: absurd size.*\"scale\": 0\.001"),
        ("tiny", r"tiny\.obj: absurd size.*set \"scale\""),
    ],
)
def test_broken_meshes_are_refused_with_a_message(tmp_path, case, match):
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    folder = tmp_path
    if case == "no_folder":
        folder = tmp_path / "absent"
    elif case == "no_manifest":
        box.export(tmp_path / "a.obj")
    elif case == "bad_json":
        (tmp_path / "manifest.json").write_text("[{'file': 'a.obj'}")
    elif case == "no_category_key":
        _write(tmp_path, [{"file": "a.obj"}], {"a.obj": box})
    elif case == "missing_file":
        _write(tmp_path, [{"file": "gone.obj", "category": "drill"}])
    elif case == "unknown_category":
        _write(tmp_path, [{"file": "teapot.obj", "category": "teapot"}], {"teapot.obj": box})
    elif case == "unreadable":
        (tmp_path / "junk.ply").write_text("this is not a ply file")
        _write(tmp_path, [{"file": "junk.ply", "category": "drill"}])
    elif case == "empty":
        (tmp_path / "empty.obj").write_text("# no vertices, no faces\n")
        _write(tmp_path, [{"file": "empty.obj", "category": "drill"}])
    elif case == "nan":
        (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 3 4\n")
        _write(tmp_path, [{"file": "nan.obj", "category": "drill"}])
    elif case == "millimetres":
        _write(
            tmp_path,
            [{"file": "big.obj", "category": "drill"}],
            {"big.obj": trimesh.creation.box(extents=(200.0, 60, 150))},
        )
    elif case == "tiny":
        _write(tmp_path, [{"file": "tiny.obj", "category": "drill", "scale": 0.001}], {"tiny.obj": box})
    with pytest.raises(S.MeshError, match=match) as info:
        S.load_mesh_folder(folder)
    assert isinstance(info.value, ValueError)


def test_make_instance_is_one_object_however_called():
    assert S.make_instance("drill", 0) is S.make_instance("drill", 0, seed=0, frames="prealigned")
