"""The renderer: drop a pile, settle it, light it, draw the camera and render one annotated frame (:class:`SceneRenderer`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet
import pybullet_utils.bullet_client as bullet_client

from caret.geometry import apply_transform_np, make_transform_np
from caret.scenes.bodies import COLLISION_MARGIN, ROLLING_FRICTION, body_parts, silenced_stdout
from caret.scenes.camera import (
    bop_box,
    box_xywh,
    depth_from_buffer,
    look_at,
    matrix_to_quat_xyzw,
    opengl_projection,
    opengl_view,
    pixels_to_mask,
    pose_matrix,
    silhouette_pixels,
)
from caret.scenes.core import LOST_DISTANCE, Frame, ObjectLabel, Pile, SceneConfig, SceneError
from caret.scenes.textures import random_colour, texture_file
from caret.shapes import CATEGORIES, Instance, class_id


class SceneRenderer:
    """A pybullet client (DIRECT mode) that turns a choice of instances into annotated frames.

    Each call of :meth:`render` resets the world, so frames do not depend on earlier ones. Keep one
    renderer per process (worker) and reuse it; call :meth:`close` (or use it as a context manager).
    """

    def __init__(self, config: SceneConfig, cache_dir: str | Path):
        self.config = config
        self.cache_dir = Path(cache_dir)
        with silenced_stdout():
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- world ------------------------------------------------------------------------------------

    def _reset_world(self, rng: np.random.Generator) -> None:
        p = self.client
        p.resetSimulation()
        p.setGravity(0, 0, -9.81)
        # Kubric's settling settings: no bounce, no warm start, no slop.
        # 10 solver iterations instead of 50 settle piles as well here at 2/3 of the cost (measured).
        p.setPhysicsEngineParameter(
            fixedTimeStep=1.0 / self.config.physics_hz,
            restitutionVelocityThreshold=0,
            warmStartingFactor=0,
            contactSlop=0,
            numSolverIterations=10,
        )
        half, tiles = 2.0, 8.0  # 4 m x 4 m, so the camera never sees past it; one texture tile per 0.5 m
        ground_visual = p.createVisualShape(
            pybullet.GEOM_MESH,
            vertices=[[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]],
            indices=[0, 1, 2, 0, 2, 3],
            uvs=[[0, 0], [tiles, 0], [tiles, tiles], [0, tiles]],
            normals=[[0, 0, 1]] * 4,
        )
        ground = p.createMultiBody(0, p.createCollisionShape(pybullet.GEOM_PLANE), ground_visual)
        texture = p.loadTexture(texture_file(str(self.cache_dir), int(rng.integers(self.config.texture_pool))))
        p.changeVisualShape(ground, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1])
        p.changeDynamics(ground, -1, lateralFriction=0.8, restitution=0.0)
        if self.config.container == "bin":
            wall_colour = random_colour(rng)
            for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
                extents = [0.01, 0.2, 0.06] if axis == 0 else [0.2, 0.01, 0.06]
                position = [0.0, 0.0, 0.06]
                position[axis] = sign * 0.2
                p.createMultiBody(
                    0,
                    p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=extents),
                    p.createVisualShape(pybullet.GEOM_BOX, halfExtents=extents, rgbaColor=wall_colour),
                    position,
                )

    def _add_instance(
        self, instance: Instance, position, quat, rng: np.random.Generator, static: bool = False
    ) -> tuple[int, np.ndarray]:
        """Create a rigid body for ``instance``: its convex parts welded by fixed joints, its mesh as visual.

        ``position`` and ``quat`` place the base link's frame, which is the object frame (pybullet then
        *reports* the base's centre-of-mass frame). Returns the body id and ``T_obj_com``, the
        centre-of-mass frame's pose in the object frame.
        """
        p = self.client
        parts = body_parts(instance, self.cache_dir)
        shapes = [p.createCollisionShape(pybullet.GEOM_MESH, vertices=v) for v in parts.hull_vertices]
        visual = p.createVisualShape(
            pybullet.GEOM_MESH,
            vertices=parts.vertices,
            indices=parts.indices,
            normals=parts.normals,
            rgbaColor=random_colour(rng),
            specularColor=[float(rng.uniform(0.0, 0.6))] * 3,
        )
        n_links = len(shapes) - 1
        T_obj_com = make_transform_np(translation=parts.part_centres[0])
        # The base link's frame is the object frame; pybullet puts the base's inertial frame at part 0's
        # centre and reports poses of that inertial frame (corrected in _object_pose).
        body = p.createMultiBody(
            baseMass=0.0 if static else parts.part_masses[0],
            baseCollisionShapeIndex=shapes[0],
            baseVisualShapeIndex=visual,
            basePosition=position,
            baseOrientation=quat,
            baseInertialFramePosition=parts.part_centres[0].tolist(),
            linkMasses=[0.0] * n_links if static else list(parts.part_masses[1:]),
            linkCollisionShapeIndices=shapes[1:],
            linkVisualShapeIndices=[-1] * n_links,
            linkPositions=[[0, 0, 0]] * n_links,
            linkOrientations=[[0, 0, 0, 1]] * n_links,
            linkInertialFramePositions=[c.tolist() for c in parts.part_centres[1:]],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n_links,
            linkParentIndices=[0] * n_links,
            linkJointTypes=[pybullet.JOINT_FIXED] * n_links,
            linkJointAxis=[[0, 0, 1]] * n_links,
        )
        for link in range(-1, n_links):  # every part: the base is not always the one that touches
            p.changeDynamics(
                body,
                link,
                lateralFriction=0.7,
                restitution=0.0,
                rollingFriction=ROLLING_FRICTION,
                spinningFriction=ROLLING_FRICTION,
            )
            p.changeDynamics(
                body, link, collisionMargin=COLLISION_MARGIN
            )  # alone: beside it, a link's other values are dropped
        return body, T_obj_com

    def _object_pose(self, body: int, T_obj_com: np.ndarray) -> np.ndarray:
        """``T_world_obj``: pybullet's base (centre-of-mass) pose corrected to the object frame."""
        position, quat = self.client.getBasePositionAndOrientation(body)
        return pose_matrix(position, quat) @ np.linalg.inv(T_obj_com)

    def _aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounding box of a body with all its links: (lo, hi), each (3,)."""
        p = self.client
        boxes = [p.getAABB(body, link) for link in range(-1, p.getNumJoints(body))]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def _lift_above(self, body: int, top: float, gap: float = 0.01) -> float:
        """Move a body straight up or down so that its lowest point is ``gap`` above ``top``; returns its new top.

        Objects then start one above the other, never inside the ground or inside each other.
        """
        p = self.client
        lo, hi = self._aabb(body)
        shift = top + gap - lo[2]
        position, quat = p.getBasePositionAndOrientation(body)  # centre-of-mass frame: shifting it is fine
        p.resetBasePositionAndOrientation(body, [position[0], position[1], position[2] + shift], quat)
        return float(hi[2] + shift)

    def _drop_pose(self, rng: np.random.Generator, height: float) -> tuple[list[float], list[float]]:
        r = self.config.drop_radius * math.sqrt(rng.random())
        a = rng.uniform(0, 2 * math.pi)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        return [r * math.cos(a), r * math.sin(a), height], quat.tolist()

    def _settle(self, bodies: list[int]) -> None:
        """Step the physics until every body is at rest, checked 12 times a simulated second (or until
        ``settle_steps / 240`` seconds have passed)."""
        p, hz = self.client, self.config.physics_hz
        for step in range(1, self.config.settle_steps * hz // 240 + 1):
            p.stepSimulation()
            if step % (hz // 12) == 0:
                speeds = [
                    np.linalg.norm(v) + 0.05 * np.linalg.norm(w) for v, w in (p.getBaseVelocity(b) for b in bodies)
                ]
                if max(speeds, default=0.0) < 0.01:
                    return

    def _lost(self, body: int) -> bool:
        """Through the ground, with a non-finite pose (a body that tunnelled through the ground can fall until the
        solver's state is no longer finite), or flung farther than :data:`LOST_DISTANCE`: unlike a body that rolled off
        the edge, not part of the scene."""
        position, orientation = self.client.getBasePositionAndOrientation(body)
        if not np.isfinite([*position, *orientation]).all():
            return True
        return position[2] < -0.05 or float(np.linalg.norm(position)) > LOST_DISTANCE

    def _fallen_off(self, body: int) -> bool:
        """Lost (:meth:`_lost`) or off the ground's edge."""
        if self._lost(body):
            return True
        position, _ = self.client.getBasePositionAndOrientation(body)
        limit = 0.18 if self.config.container == "bin" else 0.42
        return max(abs(position[0]), abs(position[1])) > limit

    # -- frame ------------------------------------------------------------------------------------

    def render(self, instances: Sequence[Instance], distractors: Sequence[Path], rng: np.random.Generator) -> Frame:
        """Build and settle a pile, place a camera, render: one annotated frame.

        The same as :meth:`build_pile`, then :meth:`draw_camera`, then :meth:`snapshot`, each drawing from
        ``rng`` in turn (notebook 03 calls the steps one by one).

        Args:
            instances: category objects to annotate, in a fixed order.
            distractors: URDF paths of unannotated distractor objects.
            rng: the frame's random generator (all draws come from it).

        Returns:
            The annotated :class:`Frame`.
        """
        pile = self.build_pile(instances, distractors, rng)
        T_cam_world, camera_info = self.draw_camera(pile, rng)
        return self.snapshot(pile, T_cam_world, rng, camera_info)

    def build_pile(
        self, instances: Sequence[Instance], distractors: Sequence[Path], rng: np.random.Generator, settle: bool = True
    ) -> Pile:
        """Reset the world (ground texture, optional bin), drop the objects above it and let them settle.

        Objects start one above the other within ``drop_radius`` of the centre, in random orientations;
        any that fall off the ground are dropped again (``redrops`` times at most).

        Args:
            instances: category objects, in a fixed order.
            distractors: URDF paths of distractor objects.
            rng: the frame's generator.
            settle: run the physics; ``False`` leaves the objects where they were dropped (in the air).

        Returns:
            The :class:`Pile`: bodies and the objects' poses ``T_world_obj`` (authoring frames).
        """
        p = self.client
        self._reset_world(rng)
        bodies, coms = [], []
        top = 0.0  # highest point of what has been dropped so far
        for instance in instances:
            position, quat = self._drop_pose(rng, 0.0)
            body, T_obj_com = self._add_instance(instance, position, quat, rng)
            top = self._lift_above(body, top)
            bodies.append(body)
            coms.append(T_obj_com)
        distractor_bodies = []
        for path in distractors:
            position, quat = self._drop_pose(rng, 0.0)
            body = p.loadURDF(str(path), position, quat)
            friction = self.config.distractor_rolling_friction  # pybullet_data's distractors are one link each
            p.changeDynamics(body, -1, rollingFriction=friction, spinningFriction=friction)
            top = self._lift_above(body, top)
            distractor_bodies.append(body)
        all_bodies = bodies + distractor_bodies
        if settle:
            self._settle(all_bodies)
            for _ in range(self.config.redrops):
                fallen = [b for b in all_bodies if self._fallen_off(b)]
                if not fallen:
                    break
                top = (
                    max(self._aabb(b)[1][2] for b in all_bodies if b not in fallen)
                    if len(fallen) < len(all_bodies)
                    else 0.0
                )
                for b in fallen:
                    position, quat = self._drop_pose(rng, 0.0)
                    p.resetBasePositionAndOrientation(b, position, quat)
                    p.resetBaseVelocity(b, [0, 0, 0], [0, 0, 0])
                    top = self._lift_above(b, top)
                self._settle(all_bodies)
            for b in [b for b in distractor_bodies if self._lost(b)]:  # through the ground after the redrops: taken
                p.removeBody(b)  # away, so that it cannot pull the camera's aim (draw_camera) off the pile
                all_bodies.remove(b)
        T_world_objs = [self._object_pose(b, c) for b, c in zip(bodies, coms)]
        if not all(np.isfinite(T).all() for T in T_world_objs):
            raise SceneError(f"the physics left an object with a non-finite pose after {self.config.redrops} redrops; "
                             "the frame's seed and index reproduce it: please report them")  # fmt: skip
        farthest = max((float(np.linalg.norm(T[:3, 3])) for T in T_world_objs), default=0.0)
        if farthest > LOST_DISTANCE:
            raise SceneError(f"the physics flung an object {farthest:.3g} m from the ground's centre (over LOST_DISTANCE, "
                             f"{LOST_DISTANCE:g} m) after {self.config.redrops} redrops; the frame's seed and index reproduce it: "
                             "please report them")  # fmt: skip
        return Pile(list(instances), bodies, T_world_objs, all_bodies)

    def render_posed(
        self,
        instances: Sequence[Instance],
        T_world_objs: Sequence[np.ndarray],
        T_cam_world: np.ndarray,
        rng: np.random.Generator,
    ) -> Frame:
        """Render instances at given poses, without physics (for tests, figures and step-by-step teaching).

        Args:
            instances: the objects.
            T_world_objs: (4, 4) pose of each object's authoring frame in the world (z up, ground at z = 0).
            T_cam_world: (4, 4) camera extrinsics (OpenCV camera).
            rng: draws the ground texture, the materials and the light.

        Returns:
            The annotated :class:`Frame`.
        """
        self._reset_world(rng)
        bodies = []
        for instance, T_world_obj in zip(instances, T_world_objs):
            T_world_obj = np.asarray(T_world_obj, float)
            quat = matrix_to_quat_xyzw(T_world_obj[:3, :3])
            body, _ = self._add_instance(instance, T_world_obj[:3, 3].tolist(), quat, rng, static=True)
            bodies.append(body)
        return self._render(
            instances, bodies, [np.asarray(T, float) for T in T_world_objs], np.asarray(T_cam_world, float), rng, {}
        )

    def draw_camera(self, pile: Pile, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        """A camera on a shell around the pile: random azimuth, elevation, distance and a little roll.

        Returns:
            ``T_cam_world`` (4, 4) and the draws (distance, elevation, azimuth).
        """
        cfg = self.config
        bodies = pile.all_bodies
        centres = (
            np.array([self.client.getBasePositionAndOrientation(b)[0] for b in bodies]) if bodies else np.zeros((1, 3))
        )
        target = centres.mean(0) + rng.normal(0, 0.02, 3)
        target[2] = max(target[2], 0.02)
        distance = rng.uniform(*cfg.camera_distance)
        elevation = math.radians(rng.uniform(*cfg.camera_elevation_deg))
        azimuth = rng.uniform(0, 2 * math.pi)
        roll = math.radians(rng.uniform(-cfg.camera_roll_deg, cfg.camera_roll_deg))
        eye = target + distance * np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
        T_world_cam = look_at(eye, target, roll)
        info = {"distance": distance, "elevation_deg": math.degrees(elevation), "azimuth_deg": math.degrees(azimuth)}
        return np.linalg.inv(T_world_cam), info

    def snapshot(
        self, pile: Pile, T_cam_world: np.ndarray, rng: np.random.Generator, camera_info: dict | None = None
    ) -> Frame:
        """Light the scene at random (direction, colour, ambient / diffuse / specular) and render it.

        Can be called several times on one pile, for other cameras or lights.
        """
        return self._render(pile.instances, pile.bodies, pile.T_world_objs, T_cam_world, rng, camera_info or {})

    def _render(self, instances, bodies, T_world_objs, T_cam_world, rng, camera_info) -> Frame:
        cfg, p = self.config, self.client
        K = cfg.intrinsics
        light_elevation = rng.uniform(math.radians(30), math.radians(85))
        light_azimuth = rng.uniform(0, 2 * math.pi)
        light = {
            "direction": [
                math.cos(light_elevation) * math.cos(light_azimuth),
                math.cos(light_elevation) * math.sin(light_azimuth),
                math.sin(light_elevation),
            ],
            "colour": (1 - rng.uniform(0, 0.25, 3)).tolist(),
            "ambient": float(rng.uniform(0.25, 0.6)),
            "diffuse": float(rng.uniform(0.4, 0.8)),
            "specular": float(rng.uniform(0.0, 0.4)),
        }
        _, _, rgba, depth_buffer, seg = p.getCameraImage(
            cfg.width,
            cfg.height,
            viewMatrix=opengl_view(T_cam_world),
            projectionMatrix=opengl_projection(K, cfg.width, cfg.height, cfg.near, cfg.far),
            shadow=int(cfg.shadows),
            lightDirection=light["direction"],
            lightColor=light["colour"],
            lightDistance=2.0,
            lightAmbientCoeff=light["ambient"],
            lightDiffuseCoeff=light["diffuse"],
            lightSpecularCoeff=light["specular"],
            renderer=pybullet.ER_TINY_RENDERER,
        )
        rgb = np.asarray(rgba, np.uint8).reshape(cfg.height, cfg.width, 4)[..., :3].copy()
        depth = depth_from_buffer(np.asarray(depth_buffer).reshape(cfg.height, cfg.width), cfg.near, cfg.far)
        seg = np.asarray(seg, np.int32).reshape(cfg.height, cfg.width)
        instance_mask = np.full(seg.shape, -1, np.int16)
        class_mask = np.zeros(seg.shape, np.uint8)
        objects = []
        for i, (instance, body, T_world_obj) in enumerate(zip(instances, bodies, T_world_objs)):
            visible = seg == body
            instance_mask[visible] = i
            class_mask[visible] = class_id(instance.category)
            T_cam_obj = T_cam_world @ T_world_obj
            vertices_cam = apply_transform_np(T_cam_obj, instance.mesh.vertices)
            pixels = silhouette_pixels(vertices_cam, np.asarray(instance.mesh.faces), K, (cfg.width, cfg.height))
            mask = pixels_to_mask(pixels, cfg.width, cfg.height)
            ys, xs = np.nonzero(visible & ~mask)  # rendered pixels the projection misses (rasterisers differ at edges)
            pixels = np.concatenate([pixels, np.stack([xs, ys], axis=1)])
            mask |= visible
            n_all, n_visib = len(pixels), int(visible.sum())
            objects.append(
                ObjectLabel(
                    instance_id=instance.instance_id,
                    category=instance.category,
                    T_cam_obj=T_cam_obj,
                    px_count_all=n_all,
                    px_count_valid=int((mask & (depth > 0)).sum()),
                    px_count_visib=n_visib,
                    visib_fract=n_visib / n_all if n_all else 0.0,
                    bbox_obj=bop_box(pixels[:, 0], pixels[:, 1]) if n_visib else [-1, -1, -1, -1],
                    bbox_visib=box_xywh(visible),
                    mask=mask,
                )
            )
        return Frame(
            rgb, depth, class_mask, instance_mask, objects, K, T_cam_world, {"light": light, "camera": camera_info}
        )


def choose_scene(
    rng: np.random.Generator, pool: dict[str, Sequence[Instance]], distractors: Sequence[Path], config: SceneConfig
) -> tuple[list[Instance], list[Path]]:
    """Draw a scene's contents: ``per_category`` instances of each category in ``pool`` and the distractors.

    Args:
        rng: the frame's generator.
        pool: instances available per category (e.g. a catalog split).
        distractors: distractor URDF paths to draw from.
        config: how many of each.

    Returns:
        The instances (categories in ``CATEGORIES`` order) and the distractor paths.
    """
    chosen = []
    for category in CATEGORIES:
        candidates = pool.get(category, ())
        if not candidates:
            continue
        picks = rng.choice(len(candidates), size=config.per_category, replace=len(candidates) < config.per_category)
        chosen += [candidates[int(i)] for i in picks]
    extra = []
    if config.distractors and distractors:
        extra = [distractors[int(i)] for i in rng.choice(len(distractors), size=config.distractors)]
    return chosen, extra
