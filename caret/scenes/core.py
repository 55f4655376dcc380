"""What a scene is made of: :class:`SceneConfig` (the generator's settings), the annotated :class:`Frame`, the :class:`Pile`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from caret.errors import CaretError
from caret.shapes import Instance, class_id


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
            ``ROLLING_FRICTION``). At 0.005 the last distractor was still rolling across the ground long after the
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
