"""Cluttered scenes with pybullet: drop, settle, light, texture, camera, render -> one annotated frame.

This is the thesis's Stillleben step (section 4.1.1) done on a CPU: objects are dropped into a pile on a
textured plane (or into a bin) and simulated until at rest; the light, the ground texture, the objects'
materials and a camera on a shell around the pile are drawn at random; TinyRenderer renders RGB, depth and
segmentation with shadows.

Conventions (see ``docs/conventions.md``):

* The camera is OpenCV's (x right, y down, z forward) with intrinsics ``K``. pybullet's OpenGL camera is
  converted here and nowhere else: view = ``diag(1, -1, -1, 1) @ T_cam_world``; the projection is built
  from ``K`` (:func:`opengl_projection`).
* Every object's pose is ``T_cam_obj`` in the object's *authoring* frame (the frame of its mesh), not its
  centre-of-mass frame, which is what pybullet reports.
* Frame ``k`` of a dataset depends only on ``(seed, k)``: each frame is simulated in a freshly reset world
  with bodies created in a fixed order, so a worker's history cannot change the result.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import sys
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pybullet
import pybullet_utils.bullet_client as bullet_client
import trimesh
from scipy.spatial.transform import Rotation

from caret.errors import CaretError
from caret.geometry import apply_transform_np, make_transform_np, project_np
from caret.io import write_bytes
from caret.shapes import CATEGORIES, Instance, MeshError, class_id

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Camera-axis flip between OpenCV (x right, y down, z forward) and OpenGL (x right, y up, z backward)."""

TINYRENDERER_ROW_OFFSET = 1.0
"""TinyRenderer samples image rows one pixel off from OpenGL's convention (columns are exact): measured
by rendering spheres at known camera-frame points, and checked by ``tests/test_scenes.py``."""


class SceneError(CaretError, RuntimeError):
    """A pile the physics could not settle into valid poses."""


PHYSICS_HZ = (120, 240, 480, 960)
"""The physics rates ``SceneConfig.physics_hz`` takes: each a whole number of steps between the at-rest checks
(12 a simulated second) and of steps in ``settle_steps / 240`` seconds."""

LOST_DISTANCE = 10.0
"""Metres (Euclidean) from the ground's centre beyond which a body counts as lost (:meth:`SceneRenderer._lost`): the solver
blew up. Objects of frames 8516 and 17996 of a 20 000-frame split came to rest 3e93 and 4e34 m away, finite, and a
first-stage training on the split met them as a NaN loss (docs/dataset.md)."""


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines how a frame is drawn. Stored with a dataset, checked when it is read.

    Attributes:
        width, height: image size, pixels.
        focal: focal length ``fx = fy``, pixels (280 px at 256 x 256 gives a 49-degree field of view).
        near, far: clipping planes, metres.
        per_category: instances of each category in a scene (the thesis: 1).
        distractors: distractor objects from pybullet_data (the thesis: 1 YCB object).
        container: ``"plane"`` (a pile on a textured plane) or ``"bin"`` (inside four walls).
        shadows: render shadows.
        drop_radius: objects start within this horizontal radius of the centre, metres.
        camera_distance: range of the camera's distance to the pile, metres.
        camera_elevation_deg: range of the camera's elevation above the ground plane, degrees.
        camera_roll_deg: largest roll of the camera about its optical axis, degrees.
        texture_pool: number of procedural ground textures.
        settle_steps: how long to wait at most for the pile to come to rest, in steps of 1/240 s (480: 2 s).
        redrops: how often an object that fell off the ground is dropped again.
        physics_hz: physics steps per simulated second, one of :data:`PHYSICS_HZ` (pybullet's default: 240). At
            120, piles were built 24% faster and whole generation ran 18% faster, objects alone resting within
            0.7 mm of the ground (docs/dataset.md); it changes every frame, so the default stays 240, under which
            every recorded result was measured.
        distractor_rolling_friction: rolling and spinning friction of the distractors (the category objects have
            ``_ROLLING_FRICTION``). At 0.005 the last distractor was still rolling across the ground long after the
            pile had settled, and 17% of the settlings waited the whole ``settle_steps``; at 0.02 piles settle in a
            fifth fewer steps and 2% reach the cap (docs/dataset.md). Splits written before the field existed used
            0.005 (``caret.dataset.resumed_scene`` resumes them with it).
    """

    width: int = 256
    height: int = 256
    focal: float = 280.0
    near: float = 0.05
    far: float = 4.0
    per_category: int = 1
    distractors: int = 2
    container: str = "plane"
    shadows: bool = True
    drop_radius: float = 0.08
    camera_distance: tuple[float, float] = (0.5, 0.85)
    camera_elevation_deg: tuple[float, float] = (35.0, 80.0)
    camera_roll_deg: float = 10.0
    texture_pool: int = 32
    settle_steps: int = 480
    redrops: int = 2
    physics_hz: int = 240
    distractor_rolling_friction: float = 0.02

    def __post_init__(self):
        if self.container not in ("plane", "bin"):
            raise ValueError(f"SceneConfig.container must be 'plane' or 'bin', not {self.container!r}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size {self.width}x{self.height} is too small (>= 16 x 16)")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")
        if self.physics_hz not in PHYSICS_HZ:
            raise ValueError(
                f"SceneConfig.physics_hz must be one of {PHYSICS_HZ} steps per second, not {self.physics_hz!r}"
            )
        friction = self.distractor_rolling_friction
        if isinstance(friction, bool) or not isinstance(friction, (int, float)) or not 0 <= friction <= 1:
            raise ValueError(f"SceneConfig.distractor_rolling_friction must be a number in [0, 1], not {friction!r}")
        object.__setattr__(
            self, "distractor_rolling_friction", float(friction) + 0.0
        )  # -0 is 0 (split.json compares it)

    @property
    def intrinsics(self) -> np.ndarray:
        """``K`` (3, 3) float64, principal point at the image centre ((W - 1) / 2, (H - 1) / 2)."""
        return np.array(
            [[self.focal, 0.0, (self.width - 1) / 2], [0.0, self.focal, (self.height - 1) / 2], [0.0, 0.0, 1.0]]
        )


@dataclass
class ObjectLabel:
    """Ground truth of one annotated object in a frame.

    Attributes:
        instance_id: the shape's instance id (``caret.shapes.Instance.instance_id``).
        category: category name.
        T_cam_obj: (4, 4) float64 pose of the object's authoring frame in the camera, metres.
        px_count_all: pixels of the object's whole unoccluded silhouette, also the part outside the image
            (:func:`silhouette_pixels`, with the rendered visible pixels added), as BOP counts it.
        px_count_valid: pixels of the silhouette inside the image where the depth image is valid (BOP's).
        px_count_visib: pixels where it is visible.
        visib_fract: ``px_count_visib / px_count_all`` (0 when it is outside the image).
        bbox_obj: BOP box ``[x, y, w, h]`` (:func:`bop_box`) of the whole silhouette, not clipped to the image
            (``[-1, -1, -1, -1]`` when the object is not visible, as BOP has it).
        bbox_visib: BOP box of the visible mask (``[-1, -1, -1, -1]`` if empty).
        mask: (H, W) bool, the unoccluded silhouette inside the image (BOP's amodal ``mask/``).
    """

    instance_id: str
    category: str
    T_cam_obj: np.ndarray
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float
    bbox_obj: list[int]
    bbox_visib: list[int]
    mask: np.ndarray = field(repr=False)

    @property
    def category_id(self) -> int:
        """1-based class index (0 is the background)."""
        return class_id(self.category)


@dataclass
class Frame:
    """One rendered, annotated frame.

    Attributes:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 z-depth in metres, 0 where nothing was rendered.
        class_mask: (H, W) uint8 category id per pixel, 0 for background and distractors.
        instance_mask: (H, W) int16 index into ``objects`` per pixel, -1 elsewhere.
        objects: annotations of the category objects (distractors are not annotated).
        K: (3, 3) float64 intrinsics.
        T_cam_world: (4, 4) float64 camera extrinsics.
        info: the random draws (light, camera) for reference.
    """

    rgb: np.ndarray
    depth: np.ndarray
    class_mask: np.ndarray
    instance_mask: np.ndarray
    objects: list[ObjectLabel]
    K: np.ndarray
    T_cam_world: np.ndarray
    info: dict = field(default_factory=dict)


@dataclass
class Pile:
    """Objects at rest in the simulated world (:meth:`SceneRenderer.build_pile`).

    Attributes:
        instances: the annotated objects.
        bodies: their pybullet body ids.
        T_world_objs: their poses (authoring frames) in the world, (4, 4) float64 each.
        all_bodies: every dropped body, distractors included (but those lost through the ground: see
            :meth:`SceneRenderer.build_pile`).
    """

    instances: list[Instance]
    bodies: list[int]
    T_world_objs: list[np.ndarray]
    all_bodies: list[int]


# ---------------------------------------------------------------------------------------------
# Camera conversions (pure functions)
# ---------------------------------------------------------------------------------------------


def look_at(
    eye: np.ndarray, target: np.ndarray, roll: float = 0.0, up: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera at ``eye`` looking at ``target``.

    Args:
        eye: (3,) camera position in the world, metres.
        target: (3,) point the optical axis passes through.
        roll: rotation about the optical axis, radians.
        up: world direction that appears "up" in the image (before roll); must not be parallel to the view.

    Returns:
        (4, 4) float64 ``T_world_cam``: columns of its rotation are the camera's x (right), y (down) and
        z (forward) axes in world coordinates.
    """
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return make_transform_np(np.stack((right, down, forward), axis=1), eye)


def opengl_view(T_cam_world: np.ndarray) -> list[float]:
    """pybullet's view matrix (column-major 16 floats) for an OpenCV camera with extrinsics ``T_cam_world``."""
    return (OPENCV_TO_OPENGL @ T_cam_world).T.ravel().tolist()


def opengl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> list[float]:
    """pybullet's projection matrix (column-major 16 floats) that renders like the pinhole camera ``K``.

    The textbook conversion from ``K`` would shift the principal point by half a pixel (OpenGL puts pixel
    centres at half-integers); TinyRenderer, as measured, needs no shift for columns and a whole pixel for
    rows (:data:`TINYRENDERER_ROW_OFFSET`). With these, a camera-frame point projected with ``K`` lands on
    the centre of its rendered pixels.
    """
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2], K[1, 2] + TINYRENDERER_ROW_OFFSET
    proj = np.array(
        [
            [2 * fx / width, 0.0, 1 - 2 * cx / width, 0.0],
            [0.0, 2 * fy / height, 2 * cy / height - 1, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return proj.T.ravel().tolist()


def depth_from_buffer(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """z-depth in metres from an OpenGL depth buffer in [0, 1]; 0 where the buffer is 1 (background)."""
    buffer = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * buffer)
    return np.where(buffer >= 1.0, 0.0, z).astype(np.float32)


def pose_matrix(position: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """(4, 4) float64 transform from a pybullet position and (x, y, z, w) quaternion."""
    return make_transform_np(np.asarray(pybullet.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3), position)


def _matrix_to_quat_xyzw(R: np.ndarray) -> list[float]:

    return Rotation.from_matrix(R).as_quat().tolist()


def box_xywh(mask: np.ndarray) -> list[int]:
    """BOP box ``[x, y, w, h]`` of a boolean mask (:func:`bop_box`), ``[-1, -1, -1, -1]`` when it is empty."""
    ys, xs = np.nonzero(mask)
    return bop_box(xs, ys)


def bop_box(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP's box of pixel coordinates, unclipped: ``[x_min, y_min, x_max - x_min, y_max - y_min]`` (bop_toolkit's
    ``calc_2d_bbox``: one pixel wide is ``w = 0``); ``[-1, -1, -1, -1]`` when there are none."""
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def silhouette_pixels(
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int] | None = None,
    subpixels: int = 16,
) -> np.ndarray:
    """Every pixel whose centre the unoccluded, projected mesh covers, also outside the image (BOP's
    ``px_count_all`` and ``bbox_obj`` count the truncated part of a silhouette too).

    The camera-facing triangles are projected with ``K`` and filled one by one (``cv2.fillPoly`` on many polygons
    would apply the even-odd rule and punch holes where triangles overlap) on a canvas ``subpixels`` times finer
    than the image, around the projection only; a pixel is covered when the canvas is filled at its centre
    (integer coordinates, as ``K`` has them). OpenCV fills every canvas cell an edge touches, so the silhouette
    grows by at most ``1 / subpixels`` pixel (a 1/16 pixel rim by default: 0.3% of a 40-pixel object's area).
    For a closed, consistently wound mesh the camera-facing triangles cover the silhouette; other meshes are
    filled with every triangle. Triangles that reach behind the camera are left out.

    Args:
        vertices_cam: (V, 3) vertices in the camera frame, metres.
        faces: (F, 3) vertex indices.
        K: (3, 3) intrinsics.
        image_size: ``(W, H)``: count only pixels in ``[-W, 2W) x [-H, 2H)``, the canvas on which bop_toolkit's
            ``calc_gt_info.py`` renders, and leave out triangles far beyond it (a mesh that reaches the camera
            plane projects without bound). ``None``: no limit.
        subpixels: canvas cells per pixel side (lowered for projections more than a few hundred pixels wide).

    Returns:
        (P, 2) int64 ``(u, v)`` pixel coordinates, each covered pixel once; empty when nothing projects.
    """
    v = vertices_cam[faces]  # (F, 3, 3)
    keep = (v[..., 2] > 1e-3).all(axis=1)
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    facing = (normals * v[:, 0]).sum(-1) < 0
    if facing[keep].any() and (~facing[keep]).any():  # consistently wound: the facing half suffices
        keep &= facing
    uv = project_np(v[keep], K)  # (F', 3, 2) pixels
    if image_size is not None:
        size = np.asarray(image_size)
        uv = uv[((uv > -8 * size) & (uv < 9 * size)).all(axis=(1, 2))]  # no fixed-point overflow below
    if not len(uv):
        return np.zeros((0, 2), np.int64)
    lo = np.floor(uv.reshape(-1, 2).min(0)).astype(np.int64)
    hi = np.ceil(uv.reshape(-1, 2).max(0)).astype(np.int64)
    if image_size is not None:
        lo, hi = np.maximum(lo, -size), np.minimum(hi, 2 * size - 1)
        if (hi < lo).any():
            return np.zeros((0, 2), np.int64)
    extent = hi - lo + 1  # pixels (w, h) of the canvas
    f = int(max(1, min(subpixels, 8192 // int(extent.max()))))  # canvas side <= 8192 cells (unless > 8192 pixels)
    canvas = np.zeros((int(extent[1]) * f, int(extent[0]) * f), np.uint8)
    shift = 4  # fixed-point bits of the canvas coordinates
    cells = np.round((uv - lo) * f * (1 << shift)).astype(np.int32)
    for triangle in cells:
        cv2.fillConvexPoly(canvas, triangle, 1, cv2.LINE_8, shift)
    rows, cols = np.nonzero(canvas[::f, ::f])  # the cells at the pixel centres
    return np.stack([cols + lo[0], rows + lo[1]], axis=1)


def silhouette(vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The part of :func:`silhouette_pixels` inside a ``width`` x ``height`` image, as an (H, W) bool mask."""
    return pixels_to_mask(silhouette_pixels(vertices_cam, faces, K, (width, height)), width, height)


def pixels_to_mask(pixels: np.ndarray, width: int, height: int) -> np.ndarray:
    """(P, 2) ``(u, v)`` pixel coordinates -> (H, W) bool mask of those inside the image."""
    mask = np.zeros((height, width), bool)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    mask[pixels[inside, 1], pixels[inside, 0]] = True
    return mask


# ---------------------------------------------------------------------------------------------
# Procedural textures and materials
# ---------------------------------------------------------------------------------------------


TEXTURE_VERSION = 1
"""Part of the texture cache's file names: bump it whenever :func:`procedural_texture` changes, so that
no machine renders with stale cached textures (frames must depend only on the seed and the code)."""


def procedural_texture(index: int, size: int = 256) -> np.ndarray:
    """A ground texture, the same for the same ``index``: blotchy noise, stripes, tiles or wood grain.

    Args:
        index: which texture of the pool.
        size: side length, pixels.

    Returns:
        (size, size, 3) uint8 RGB.
    """
    rng = np.random.default_rng([7331, index])
    base = rng.uniform(0.15, 0.9, 3)
    accent = np.clip(base + rng.normal(0, 0.25, 3), 0, 1)
    y, x = np.mgrid[0:size, 0:size] / size
    kind = index % 4
    if kind == 0:  # blotches: smoothed noise at two scales
        noise = sum(
            cv2.resize(rng.random((n, n)), (size, size), interpolation=cv2.INTER_CUBIC) / k
            for n, k in ((6, 1), (24, 2))
        )
        t = (noise - noise.min()) / (np.ptp(noise) + 1e-9)
    elif kind == 1:  # stripes at a random angle
        a = rng.uniform(0, math.pi)
        t = 0.5 + 0.5 * np.sin(2 * math.pi * rng.integers(3, 12) * (x * math.cos(a) + y * math.sin(a)))
    elif kind == 2:  # tiles with grout
        n = int(rng.integers(3, 9))
        t = ((np.floor(x * n) + np.floor(y * n)) % 2) * 0.6 + 0.2
        t = np.where((np.abs((x * n) % 1 - 0.5) > 0.45) | (np.abs((y * n) % 1 - 0.5) > 0.45), 0.0, t)
    else:  # wood-like rings
        cx, cy = rng.uniform(-1, 2, 2)
        r = np.hypot(x - cx, (y - cy) * 0.25) * rng.uniform(15, 40)
        t = 0.5 + 0.5 * np.sin(r + 2 * cv2.resize(rng.random((8, 8)), (size, size)))
    t = t + rng.normal(0, 0.04, t.shape)  # fine grain
    img = base[None, None] * (1 - t[..., None]) + accent[None, None] * t[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


@cache
def texture_file(cache_dir: str, index: int) -> str:
    """Path of pool texture ``index`` as a PNG under ``cache_dir`` (written once, atomically)."""
    path = Path(cache_dir) / f"ground_v{TEXTURE_VERSION}_{index:03d}.png"
    if not path.exists():
        ok, png = cv2.imencode(".png", cv2.cvtColor(procedural_texture(index), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"could not encode texture {index}")
        write_bytes(path, png.tobytes())
    return str(path)


def _random_colour(rng: np.random.Generator) -> list[float]:
    """An object material: any hue, mostly saturated, never black or white."""
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(60, 256), rng.integers(70, 240)]]])
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return [*rgb.tolist(), 1.0]


# ---------------------------------------------------------------------------------------------
# Bodies
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _BodyParts:
    """What pybullet needs of a mesh, computed once per instance: convex parts, masses, the visual mesh."""

    hull_vertices: tuple[list, ...]  # convex hull vertices of each part, object frame (lists: pybullet's input)
    part_centres: tuple[np.ndarray, ...]  # centre of mass of each part, object frame
    part_masses: tuple[float, ...]
    vertices: list
    indices: list
    normals: list


_COLLISION_MARGIN = 2e-4  # metres; pybullet's default (1 mm) left every object resting 1 mm above its support
_ROLLING_FRICTION = 5e-3  # without it 13 of 16 bottles dropped alone were still rolling when the settling ended, and 64% of piles hit settle_steps
_DENSITY = 400.0  # kg / m^3, plastic-ish objects with hollow bodies
_MIN_PART_FRACTION = 0.03  # parts below this share of the volume get no link of their own


_BODY_PARTS: dict[tuple[str, str], _BodyParts] = {}  # (instance id, _mesh_digest) -> parts

BODY_CACHE_VERSION = 1
"""Part of the cached convex parts' file names: bump it whenever :func:`_split_into_convex_parts` changes."""


def _body_parts(instance: Instance, cache_dir: Path | None = None) -> _BodyParts:
    """Split a mesh into its connected parts and take each part's convex hull (a cheap convex decomposition).

    The category families are built from watertight parts, so connected components are exactly those parts.
    Cached per instance in memory (keyed by its id and :func:`_mesh_digest`, so a rebuilt instance is not confused
    with it) and, with ``cache_dir``, in a file per mesh there (:func:`_cached_parts`).
    """
    mesh = instance.mesh
    key = (instance.instance_id, _mesh_digest(mesh))
    if key not in _BODY_PARTS:
        _BODY_PARTS[key] = (
            _cached_parts(mesh, instance.instance_id, key[1], cache_dir)
            if cache_dir
            else _split_into_convex_parts(mesh, instance.instance_id)
        )
    return _BODY_PARTS[key]


def _mesh_digest(mesh) -> str:
    """What the convex parts depend on: the mesh's vertices and faces, the splitting's settings and trimesh's version
    (its hulls and normals), as 20 hex digits of a SHA-1."""
    settings = f"{BODY_CACHE_VERSION} {_DENSITY} {_MIN_PART_FRACTION} {trimesh.__version__}".encode()
    data = (
        np.ascontiguousarray(mesh.vertices, np.float64).tobytes() + np.ascontiguousarray(mesh.faces, np.int64).tobytes()
    )
    return hashlib.sha1(settings + data).hexdigest()[:20]


def _read_parts(path: Path) -> _BodyParts | None:
    """The parts stored by :func:`_cached_parts`, or ``None`` for a missing, damaged or foreign file."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            n, centres, masses = int(stored["parts"]), stored["centres"], stored["masses"]
            hulls = [stored[f"hull_{i}"] for i in range(n)]
            if centres.shape != (n, 3) or masses.shape != (n,) or any(h.ndim != 2 or h.shape[1] != 3 for h in hulls):
                return None
            return _BodyParts(
                hull_vertices=tuple(h.tolist() for h in hulls),
                part_centres=tuple(np.array(c) for c in centres),
                part_masses=tuple(float(m) for m in masses),
                vertices=stored["vertices"].tolist(),
                indices=stored["indices"].tolist(),
                normals=stored["normals"].tolist(),
            )
    except Exception:  # any unreadable file (zip, header or shape errors of several types): computing it is safe
        return None


def _cached_parts(mesh, name: str, digest: str, cache_dir: Path) -> _BodyParts:
    """:func:`_split_into_convex_parts` through a file per mesh (named by :func:`_mesh_digest`) in ``cache_dir``, so
    that later runs, the other splits of a dataset and, usually, the second worker of a run take a mesh's parts
    from there (about 48 ms a mesh to compute). The file holds the exact float64 values, so frames do not depend on
    whether it was there; one that does not read is computed again, and a folder that cannot be written to is
    only not cached."""
    path = Path(cache_dir) / f"bodies_v{BODY_CACHE_VERSION}_{digest}.npz"
    parts = _read_parts(path)
    if parts is not None:
        return parts
    parts = _split_into_convex_parts(mesh, name)
    arrays = {f"hull_{i}": np.asarray(v, np.float64) for i, v in enumerate(parts.hull_vertices)}
    buffer = io.BytesIO()
    np.savez(buffer, parts=len(parts.hull_vertices), centres=np.stack(parts.part_centres), masses=np.asarray(parts.part_masses, np.float64),
             vertices=np.asarray(parts.vertices, np.float64), indices=np.asarray(parts.indices, np.int64), normals=np.asarray(parts.normals, np.float64), **arrays)  # fmt: skip
    try:
        write_bytes(path, buffer.getvalue())
    except OSError:  # a read-only or full disk: render without the cache
        pass
    return parts


def _split_into_convex_parts(mesh, name: str) -> _BodyParts:
    try:
        hulls = [part.convex_hull for part in (mesh.split(only_watertight=False) or [mesh])]
    except Exception as err:  # qhull refuses flat input outright
        raise MeshError(
            f"{name}: qhull finds no convex hull: its parts enclose no volume (a flat or degenerate mesh)"
        ) from err
    total = sum(h.volume for h in hulls)
    if not total > 1e-9:
        raise MeshError(f"{name}: its parts enclose no volume (a flat or degenerate mesh): pybullet cannot simulate it")
    hulls = _merge_small_parts(hulls, _MIN_PART_FRACTION * total)
    return _BodyParts(
        hull_vertices=tuple(np.asarray(h.vertices).tolist() for h in hulls),
        part_centres=tuple(np.asarray(h.center_mass) for h in hulls),
        part_masses=tuple(max(float(h.volume) * _DENSITY, 1e-3) for h in hulls),
        vertices=np.asarray(mesh.vertices).tolist(),
        indices=np.asarray(mesh.faces).ravel().tolist(),
        normals=np.asarray(mesh.vertex_normals).tolist(),
    )


def height_above_ground(instance: Instance, T_world_obj: np.ndarray) -> float:
    """Height of an instance's lowest posed vertex above the ground plane (world z = 0), metres."""
    return float(apply_transform_np(T_world_obj, instance.mesh.vertices)[:, 2].min())


def _merge_small_parts(hulls: list, min_volume: float) -> list:
    """Convex hulls of the parts, largest first, each small part (a button, a lens, a trigger) merged into the
    hull of the nearest large one: a link fewer per small part, and the collision shape still holds every
    vertex of the rendered mesh, so nothing sinks into the ground (the hull's lowest point is a mesh vertex)."""
    large = sorted((h for h in hulls if h.volume >= min_volume), key=lambda h: -h.volume) or [
        max(hulls, key=lambda h: h.volume)
    ]
    groups = [[np.asarray(h.vertices)] for h in large]
    centres = np.array([h.centroid for h in large])
    for h in hulls:
        if any(h is kept for kept in large):
            continue
        groups[int(np.linalg.norm(centres - h.centroid, axis=1).argmin())].append(np.asarray(h.vertices))
    return [trimesh.convex.convex_hull(np.concatenate(g)) if len(g) > 1 else hull for g, hull in zip(groups, large)]


@contextmanager
def _silenced_stdout():
    """Hide what C code prints on file descriptor 1 (pybullet's connect prints a stray ``argv[0]=``)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class SceneRenderer:
    """A pybullet client (DIRECT mode) that turns a choice of instances into annotated frames.

    Each call of :meth:`render` resets the world, so frames do not depend on earlier ones. Keep one
    renderer per process (worker) and reuse it; call :meth:`close` (or use it as a context manager).
    """

    def __init__(self, config: SceneConfig, cache_dir: str | Path):
        self.config = config
        self.cache_dir = Path(cache_dir)
        with _silenced_stdout():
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
            wall_colour = _random_colour(rng)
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
        parts = _body_parts(instance, self.cache_dir)
        shapes = [p.createCollisionShape(pybullet.GEOM_MESH, vertices=v) for v in parts.hull_vertices]
        visual = p.createVisualShape(
            pybullet.GEOM_MESH,
            vertices=parts.vertices,
            indices=parts.indices,
            normals=parts.normals,
            rgbaColor=_random_colour(rng),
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
                rollingFriction=_ROLLING_FRICTION,
                spinningFriction=_ROLLING_FRICTION,
            )
            p.changeDynamics(
                body, link, collisionMargin=_COLLISION_MARGIN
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
            quat = _matrix_to_quat_xyzw(T_world_obj[:3, :3])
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
