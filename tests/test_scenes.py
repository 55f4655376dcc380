"""caret.scenes: the camera conventions against what pybullet renders, physics poses, determinism."""

import math

import numpy as np
import pytest
import trimesh

from caret.scenes import (
    SceneConfig,
    SceneRenderer,
    choose_scene,
    depth_from_buffer,
    look_at,
    silhouette,
)
from caret.shapes import Instance, make_instance


def probe_sphere(radius=0.02, centre=(0.0, 0.0, 0.0)):
    """A sphere instance whose authoring origin is ``centre`` away from its centre of mass."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    mesh.apply_translation(centre)
    return Instance("bottle", "probe", mesh, False, None, 2 * radius, np.asarray(mesh.vertices[:64], np.float32), None)


@pytest.fixture(scope="module")
def renderer(tmp_path_factory):
    with SceneRenderer(SceneConfig(), tmp_path_factory.mktemp("cache")) as r:
        yield r


def test_look_at_is_an_opencv_camera():
    T_world_cam = look_at(np.array([1.0, 0.0, 1.0]), np.zeros(3))
    R = T_world_cam[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], np.array([-1.0, 0, -1]) / math.sqrt(2))  # z looks at the target
    assert R[2, 1] < 0  # image y (down) points down in the world


def test_depth_buffer_conversion():
    near, far = 0.05, 4.0
    z = np.array([0.1, 0.5, 3.0])
    buffer = (far / (far - near)) * (1 - near / z)  # OpenGL's depth for z
    np.testing.assert_allclose(depth_from_buffer(buffer, near, far), z, rtol=1e-6)
    assert depth_from_buffer(np.ones(1), near, far)[0] == 0


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.03, -0.01, 0.02)])
@pytest.mark.parametrize("point", [(0.0, 0.0, 0.6), (0.08, -0.05, 0.5), (-0.1, 0.07, 0.7), (0.02, 0.09, 0.45)])
def test_known_point_projects_onto_its_rendered_mask_and_depth(renderer, point, offset):
    """A sphere at a known camera-frame point: its mask is centred within half a pixel of the point's
    projection with K, and the depth at its centre is the sphere's front, z - r. With ``offset``, the
    mesh's origin is away from its centre of mass, which pybullet treats differently."""
    cfg, K = renderer.config, renderer.config.intrinsics
    T_world_cam = look_at(
        np.array([0.3, -0.4, 1.2]), np.array([0.0, 0.0, 0.6]), roll=0.3
    )  # points float above the ground
    T_cam_world = np.linalg.inv(T_world_cam)
    offset = np.array(offset)
    sphere = probe_sphere(radius=0.02, centre=offset)  # centre at ``offset`` in the object frame
    p_cam = np.array(point)
    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = T_world_cam[:3, :3]  # object axes = camera axes, so the centre is p_cam + offset
    T_world_obj[:3, 3] = T_world_cam[:3, :3] @ (p_cam - offset) + T_world_cam[:3, 3]
    frame = renderer.render_posed([sphere], [T_world_obj], T_cam_world, np.random.default_rng(0))
    mask = frame.instance_mask == 0
    ys, xs = np.nonzero(mask)
    u, v, w = K @ p_cam
    # the disc's centroid sits at the projected centre up to perspective (< 0.05 px at these distances)
    assert abs(xs.mean() - u / w) < 0.5 and abs(ys.mean() - v / w) < 0.5
    centre_depth = frame.depth[int(round(v / w)), int(round(u / w))]
    assert centre_depth == pytest.approx(p_cam[2] - 0.02, abs=1e-3)
    np.testing.assert_allclose(frame.objects[0].T_cam_obj[:3, 3], p_cam - offset, atol=1e-6)
    # our own silhouette of the same mesh covers the rendered mask, with at most a one-pixel rim more
    full = silhouette(
        np.asarray(sphere.mesh.vertices) - offset + p_cam, np.asarray(sphere.mesh.faces), K, cfg.width, cfg.height
    )
    rim = np.pi * 2 * np.sqrt(mask.sum() / np.pi)  # perimeter of a disc of the mask's area
    assert (mask & ~full).sum() <= 2 and (full & ~mask).sum() <= rim
    assert frame.objects[0].visib_fract > 0.85


def test_physics_pose_is_the_authoring_frame_not_the_centre_of_mass(renderer):
    """pybullet reports the centre of mass; the label must be the mesh frame's pose."""
    offset = np.array([0.05, -0.03, 0.02])  # the mesh's origin is 6 cm from its centre
    sphere = probe_sphere(radius=0.03, centre=offset)
    frame = renderer.render([sphere], [], np.random.default_rng(3))
    T_cam_obj = frame.objects[0].T_cam_obj
    ground_z_in_cam = frame.T_cam_world[:3, :3] @ np.array([0, 0, 1.0])
    # the settled sphere rests on the ground: its centre is one radius above z = 0
    centre_world = np.linalg.inv(frame.T_cam_world) @ np.append(T_cam_obj[:3, :3] @ offset + T_cam_obj[:3, 3], 1)
    assert centre_world[2] == pytest.approx(0.03, abs=2e-3)
    assert np.isfinite(ground_z_in_cam).all()
    # and the projected mesh lands on the rendered mask
    K = renderer.config.intrinsics
    vertices_cam = np.asarray(sphere.mesh.vertices) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    uv = vertices_cam[:, :2] / vertices_cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    x, y, w, h = frame.objects[0].bbox_visib
    inside = (uv[:, 0] > x - 1) & (uv[:, 0] < x + w + 1) & (uv[:, 1] > y - 1) & (uv[:, 1] < y + h + 1)
    assert inside.mean() > 0.99


def test_frames_do_not_depend_on_history(tmp_path):
    cfg = SceneConfig(width=96, height=96, focal=105, distractors=1)
    pool = {c: [make_instance(c, i, seed=0) for i in range(2)] for c in ("drill", "bottle", "camera", "sprayer")}
    from caret.shapes import distractor_paths

    distractors = distractor_paths()[:10]

    def frame(renderer, k):
        rng = np.random.default_rng([5, k])
        return renderer.render(*choose_scene(rng, pool, distractors, cfg), rng)

    with SceneRenderer(cfg, tmp_path) as a, SceneRenderer(cfg, tmp_path) as b:
        first = frame(a, 3)
        frame(b, 1)
        frame(b, 2)  # b has another history
        second = frame(b, 3)
    assert np.array_equal(first.rgb, second.rgb)
    assert np.array_equal(first.instance_mask, second.instance_mask)
    assert all(np.array_equal(o.T_cam_obj, p.T_cam_obj) for o, p in zip(first.objects, second.objects))
    assert len(first.objects) == 4 and first.rgb.shape == (96, 96, 3)


def test_choose_scene_counts():
    cfg = SceneConfig(per_category=2, distractors=3)
    pool = {"drill": ["d1", "d2", "d3"], "bottle": ["b1"]}
    instances, distractors = choose_scene(np.random.default_rng(0), pool, ["x", "y"], cfg)
    assert len(instances) == 4 and instances[:2] != ["d1", "d1"] and len(distractors) == 3
    assert set(instances[2:]) == {"b1"}


def test_scene_config_rejects_nonsense():
    with pytest.raises(ValueError, match="container"):
        SceneConfig(container="box")
    with pytest.raises(ValueError, match="near"):
        SceneConfig(near=0.0)


def test_objects_start_above_the_ground_and_each_other(renderer):
    pool = {c: [make_instance(c, i, seed=0) for i in range(2)] for c in ("drill", "bottle", "camera", "sprayer")}
    from caret.shapes import distractor_paths

    for k in range(3):
        rng = np.random.default_rng([11, k])
        pile = renderer.build_pile(*choose_scene(rng, pool, distractor_paths()[:5], renderer.config), rng, settle=False)
        boxes = sorted((renderer._aabb(b) for b in pile.all_bodies), key=lambda box: box[0][2])
        assert boxes[0][0][2] > 0  # nothing starts inside the ground
        for below, above in zip(boxes, boxes[1:]):
            assert above[0][2] >= below[1][2] - 1e-6  # each starts above the previous one's top


def test_flat_mesh_is_refused_with_its_name(renderer):
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], faces=[[0, 1, 2]])
    instance = Instance("bottle", "flat_thing", flat, False, None, 0.14, np.zeros((3, 3), np.float32), None)
    from caret.shapes import MeshError

    with pytest.raises(MeshError, match="flat_thing.*no volume"):
        renderer.render([instance], [], np.random.default_rng(0))


def _analytic_disc(centre_cam: np.ndarray, radius: float, K: np.ndarray, width: int, height: int) -> tuple[int, int]:
    """Pixel centres whose rays meet a sphere (the exact silhouette, a conic): (in the image, in all)."""
    u, v = np.meshgrid(np.arange(-2 * width, 3 * width), np.arange(-2 * height, 3 * height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    cos = rays @ centre_cam / (np.linalg.norm(rays, axis=-1) * np.linalg.norm(centre_cam))
    hit = cos >= np.cos(np.arcsin(radius / np.linalg.norm(centre_cam)))
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return int((hit & inside).sum()), int(hit.sum())


def _floating_sphere(renderer, p_cam, radius=0.03):
    """A fine sphere at a camera-frame point, above the ground, rendered alone."""
    T_world_cam = look_at(np.array([0.3, -0.4, 1.2]), np.array([0.0, 0.0, 0.6]))
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    sphere = Instance(
        "bottle", "probe", mesh, False, None, 2 * radius, np.asarray(mesh.vertices[:64], np.float32), None
    )
    T_world_obj = np.eye(4)
    T_world_obj[:3, 3] = T_world_cam[:3, :3] @ np.asarray(p_cam) + T_world_cam[:3, 3]
    return renderer.render_posed([sphere], [T_world_obj], np.linalg.inv(T_world_cam), np.random.default_rng(0)).objects[
        0
    ]


def test_an_object_alone_in_view_is_wholly_visible(renderer):
    label = _floating_sphere(renderer, (0.02, -0.01, 0.55))
    assert label.visib_fract >= 0.99
    assert label.px_count_visib <= label.px_count_valid <= label.px_count_all
    _, analytic = _analytic_disc(np.array([0.02, -0.01, 0.55]), 0.03, renderer.config.intrinsics, 256, 256)
    assert label.px_count_all == pytest.approx(analytic, rel=0.02)


@pytest.mark.parametrize("side", ["left", "bottom"])
def test_an_object_cut_by_the_border_counts_its_outside_part(renderer, side):
    """BOP counts the whole silhouette: a sphere whose centre projects onto the image border is half visible,
    and its ``bbox_obj`` reaches past the image."""
    K, size = renderer.config.intrinsics, renderer.config.width
    z = 0.55
    u, v = (-0.5, 100.0) if side == "left" else (140.0, size - 0.5)  # the border runs through the centre
    p_cam = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    label = _floating_sphere(renderer, p_cam)
    in_image, whole = _analytic_disc(p_cam, 0.03, K, size, size)
    assert label.visib_fract == pytest.approx(in_image / whole, abs=0.02)
    assert 0.4 < label.visib_fract < 0.6
    x, y, w, h = label.bbox_obj
    if side == "left":
        assert x < -10 and x + w > 10
    else:
        assert y + h > size + 10
    assert label.mask.sum() == label.px_count_valid < label.px_count_all


def test_settled_objects_rest_on_the_ground(renderer):
    """The collision shapes follow the rendered meshes: an object dropped alone comes to rest with its lowest
    vertex within 1 mm of the ground (small parts such as a camera's lens used to sink 2 cm into it), and no
    object of a pile ends up below the ground."""
    from caret.scenes import height_above_ground
    from caret.shapes import CATEGORIES, build_catalog

    catalog = build_catalog(n_train=3, n_val=1, n_test=1)
    for c, category in enumerate(CATEGORIES):
        for i, instance in enumerate(catalog.instances("train", category)):
            pile = renderer.build_pile([instance], [], np.random.default_rng([5, c, i]))
            assert abs(height_above_ground(instance, pile.T_world_objs[0])) <= 1e-3, instance.instance_id
    instances = [catalog.instances("train", category)[0] for category in CATEGORIES]
    pile = renderer.build_pile(instances, [], np.random.default_rng(6))
    assert min(height_above_ground(i, T) for i, T in zip(pile.instances, pile.T_world_objs)) >= -1e-3


def test_convex_parts_come_from_the_cache_with_the_same_physics(tmp_path):
    """The convex parts are written once per mesh under the renderer's cache folder and read back exactly: a pile
    settles to the same poses whether they were computed, read, or recomputed after the file was truncated."""
    import caret.scenes.bodies as scenes
    from caret.shapes import build_catalog

    instance = build_catalog(n_train=1, n_val=1, n_test=1).instances("train", "drill")[0]
    poses = []
    with SceneRenderer(SceneConfig(), tmp_path) as renderer:
        for step in ("computed", "read", "truncated"):
            scenes._BODY_PARTS.clear()  # as in a fresh worker
            (cached,) = tmp_path.glob("bodies_*.npz") if step != "computed" else (None,)
            if step == "truncated":
                cached.write_bytes(cached.read_bytes()[:100])
            poses.append(renderer.build_pile([instance], [], np.random.default_rng(3)).T_world_objs[0])
    (cached,) = tmp_path.glob("bodies_*.npz")
    assert np.array_equal(poses[0], poses[1]) and np.array_equal(poses[0], poses[2])
    computed, read = scenes._split_into_convex_parts(instance.mesh, instance.instance_id), scenes._read_parts(cached)
    assert read is not None and len(read.hull_vertices) > 1  # rewritten whole after the truncation
    for field in ("hull_vertices", "part_masses", "vertices", "indices", "normals"):  # what pybullet is given, exactly
        assert getattr(read, field) == getattr(computed, field), field
    assert type(read.indices[0]) is int and type(read.vertices[0][0]) is float and type(read.part_masses[0]) is float
    assert all(np.array_equal(a, b) for a, b in zip(read.part_centres, computed.part_centres))
    cached.write_bytes(b"not a zip file")
    assert scenes._read_parts(cached) is None


def test_objects_rest_on_the_ground_at_120_hz_too(tmp_path):
    """physics_hz=120 (half the steps): objects dropped alone still rest within 1 mm of the ground."""
    from caret.scenes import height_above_ground
    from caret.shapes import CATEGORIES, build_catalog

    with pytest.raises(ValueError, match="physics_hz"):
        SceneConfig(physics_hz=100)
    catalog = build_catalog(n_train=2, n_val=1, n_test=1)
    with SceneRenderer(SceneConfig(physics_hz=120), tmp_path) as renderer:
        for c, category in enumerate(CATEGORIES):
            for i, instance in enumerate(catalog.instances("train", category)):
                pile = renderer.build_pile([instance], [], np.random.default_rng([5, c, i]))
                assert abs(height_above_ground(instance, pile.T_world_objs[0])) <= 1e-3, instance.instance_id


def test_distractors_that_roll_less_let_piles_settle_sooner(tmp_path):
    """The distractors' rolling friction reaches pybullet, and with the default (0.02) the same piles come to rest
    in fewer physics steps than at the 0.005 of earlier datasets, whose last distractor kept rolling."""
    from caret.scenes import choose_scene
    from caret.shapes import CATEGORIES, build_catalog, distractor_paths

    catalog, distractors = build_catalog(n_train=2, n_val=1, n_test=1), distractor_paths()
    pool = {c: catalog.instances("train", c) for c in CATEGORIES}
    steps = {}
    for friction in (0.005, SceneConfig().distractor_rolling_friction):
        config = SceneConfig(distractor_rolling_friction=friction)
        with SceneRenderer(config, tmp_path) as renderer:
            real, count = renderer.client.stepSimulation, [0]
            renderer.client.stepSimulation = lambda count=count, real=real: count.__setitem__(0, count[0] + 1) or real()
            for k in range(16):
                rng = np.random.default_rng([11, k])
                pile = renderer.build_pile(*choose_scene(rng, pool, distractors, config), rng)
                for body in pile.all_bodies[len(pile.bodies) :]:  # the distractors
                    info = renderer.client.getDynamicsInfo(body, -1)
                    assert info[6] == pytest.approx(friction) and info[7] == pytest.approx(
                        friction
                    )  # rolling, spinning
            steps[friction] = count[0]
    assert steps[0.02] < 0.95 * steps[0.005], steps  # 5540 against 6320 steps when written
    with pytest.raises(ValueError, match="distractor_rolling_friction"):
        SceneConfig(distractor_rolling_friction=-0.1)


def _pile_with_a_broken_body(renderer, monkeypatch, broken: str, which: int):
    """Build a settled pile in which body ``which`` of the pile (in drop order: the objects, then the distractors)
    reads as having tunnelled through the ground (``broken="through"``: 5 m below it, 3 m to the side), diverged (``"nan"``)
    or been flung away (``"flung"``: 1e90 m up and aside, finite) after every settling, as a thin distractor did in frame
    11004 of a 20 000-frame split and two objects in frames 8516 and 17996."""
    pool = {c: [make_instance(c, 0, seed=0)] for c in ("drill", "bottle", "camera", "sprayer")}
    from caret.shapes import distractor_paths

    client, settle, get_pose = renderer.client, renderer._settle, renderer.client.getBasePositionAndOrientation
    target = []  # the broken body, known at the first settling (which is given every body in drop order)

    def broken_settle(bodies):
        target[:] = target or [bodies[which]]
        settle(bodies)
        if broken in ("through", "flung"):
            position = [3.0, 0.0, -5.0] if broken == "through" else [1e90, -1e90, 1e90]
            client.resetBasePositionAndOrientation(target[0], position, [0.0, 0.0, 0.0, 1.0])

    def broken_pose(body):
        return (
            ((math.nan,) * 3, (math.nan,) * 4) if target and body == target[0] and broken == "nan" else get_pose(body)
        )

    monkeypatch.setattr(renderer, "_settle", broken_settle)
    monkeypatch.setattr(client, "getBasePositionAndOrientation", broken_pose)
    rng = np.random.default_rng([17, 0])
    return renderer.build_pile(*choose_scene(rng, pool, distractor_paths()[:2], renderer.config), rng), target[0], rng


@pytest.mark.parametrize("broken", ["through", "nan", "flung"])
def test_a_distractor_lost_through_the_ground_leaves_the_pile(renderer, monkeypatch, broken):
    pile, lost, rng = _pile_with_a_broken_body(renderer, monkeypatch, broken, which=4)  # 4 objects, then 2 distractors
    assert len(pile.bodies) == 4 and len(pile.all_bodies) == 5 and lost not in pile.all_bodies
    T_cam_world, _ = renderer.draw_camera(pile, rng)
    T_world_cam = np.linalg.inv(T_cam_world)
    assert np.isfinite(T_cam_world).all()
    centre = np.mean([T[:3, 3] for T in pile.T_world_objs], axis=0)
    ray = T_world_cam[:3, 2]  # the optical axis in the world
    miss = np.linalg.norm(np.cross(centre - T_world_cam[:3, 3], ray))
    assert miss < 0.15  # the camera looks at the pile, not at a point pulled 0.5 m aside (or at NaN)


def test_an_object_whose_physics_diverges_is_refused(renderer, monkeypatch):
    from caret.scenes import SceneError

    with pytest.raises(SceneError, match="non-finite pose"):
        _pile_with_a_broken_body(renderer, monkeypatch, "nan", which=0)


def test_an_object_flung_away_by_the_physics_is_refused(renderer, monkeypatch):
    """A finite pose 1e90 m away (frames 8516 and 17996 of a 20 000-frame split) is lost too, not an annotation."""
    from caret.scenes import SceneError

    with pytest.raises(SceneError, match=r"flung an object 1\.73e\+90 m from the ground's centre"):
        _pile_with_a_broken_body(renderer, monkeypatch, "flung", which=0)
