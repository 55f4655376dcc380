"""CaRE's data: single objects of one category rendered at a fixed position, cached as one ``.npz`` per settings."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor
from tqdm.auto import tqdm

from caret.errors import CaretError
from caret.geometry import make_transform, make_transform_np
from caret.io import write_bytes
from caret.runtime import data_dir
from caret.scenes import SceneConfig, SceneRenderer, look_at
from caret.shapes import build_catalog

DATA_FORMAT = 1
"""Version of the ``.npz`` layout written by :func:`build_care_dataset`."""

CAMERA_HEIGHT = 1.5
"""Height of the camera above pybullet's ground plane, metres: looking horizontally from there, the ground
(a 4 m x 4 m plane) stays out of view, so the object is seen against the empty background."""


NOMINAL_VIEW = (
    Rotation.from_euler("x", -25, degrees=True)
    * Rotation.from_euler("y", 35, degrees=True)
    * Rotation.from_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]))
).as_matrix()
"""``R_cam_design`` of the nominal view (for ``CareDataConfig.max_angle_deg``): the design frame's functional
direction (+x, the drill's chuck) to the right, its up (+z) up in the image, seen a little from above and
turned 35 degrees towards the camera."""


class CareDataError(CaretError, RuntimeError):
    """A cached CaRE dataset that cannot be used: damaged, or written with other settings."""


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CareDataConfig:
    """A rendered CaRE dataset: single objects of one category, a fixed position, random rotations.

    Attributes:
        category: the category (one of :data:`caret.shapes.CATEGORIES`).
        split: the catalog split the instances come from (``"train"``, ``"val"`` or ``"test"``).
        count: number of frames.
        seed: frame ``k`` is drawn from ``(seed, k)`` only (the instance, the rotation, colour and light).
        catalog_seed, n_train, n_val, n_test: the catalog (:func:`caret.shapes.build_catalog`); its test
            instances come first, so the same ``n_test`` keeps the same unknown instances.
        frames: authoring frames of the instances, ``"prealigned"``, ``"permuted"`` or ``"scattered"``.
        num_points: surface points kept per instance (farthest-point samples, ``Instance.points``).
        size: image side, pixels (square images).
        focal: focal length, pixels (140 px at 128 px: the 49-degree view of 280 px at 256 px).
        distance: depth of the object's centre in front of the camera, metres.
        max_angle_deg: ``None``: rotations uniform on SO(3) (the thesis's "random rotation"). A number: views
            around a fixed :data:`NOMINAL_VIEW` of the category's design frame, turned by an angle uniform in
            ``[0, max_angle_deg]`` about a uniformly random axis, ``R_cam_design = R_delta @ NOMINAL_VIEW``;
            the label is still the authoring frame's ``R_cam_obj = R_cam_design @ R_design_obj``, so with
            scattered authoring frames the labels are scattered while the views are not.
        shadows: TinyRenderer's shadows (off: faster, and there is no ground to fall on).
        background: grey level (0-255) painted on every pixel the object does not cover (255: white).
    """

    category: str = "drill"
    split: str = "train"
    count: int = 512
    seed: int = 0
    catalog_seed: int = 0
    n_train: int = 5
    n_val: int = 2
    n_test: int = 8
    frames: str = "prealigned"
    num_points: int = 512
    size: int = 128
    focal: float = 140.0
    distance: float = 0.5
    max_angle_deg: float | None = None
    shadows: bool = False
    background: int = 255

    def __post_init__(self):
        if self.split not in ("train", "val", "test"):
            raise ValueError(f"split must be 'train', 'val' or 'test', not {self.split!r}")
        if self.count < 1 or self.num_points < 1:
            raise ValueError(f"count and num_points must be >= 1: {self}")
        if not 0 <= self.background <= 255:
            raise ValueError(f"background is a grey level in [0, 255], got {self.background}")
        if self.distance <= 0:
            raise ValueError(f"distance must be positive, got {self.distance}")
        if self.max_angle_deg is not None and not 0 <= self.max_angle_deg <= 180:
            raise ValueError(f"max_angle_deg must be None or in [0, 180], got {self.max_angle_deg}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def catalog(self):
        """The :class:`caret.shapes.Catalog` the instances come from."""
        return build_catalog(
            seed=self.catalog_seed, n_train=self.n_train, n_val=self.n_val, n_test=self.n_test,
            frames=self.frames, num_points=self.num_points,
        )  # fmt: skip

    def scene_config(self) -> SceneConfig:
        """The renderer's settings (no distractors; image size and focal length from this config)."""
        return SceneConfig(width=self.size, height=self.size, focal=self.focal, distractors=0, shadows=self.shadows)

    def file_name(self) -> str:
        """``care_<category>_<split>_<frames>_<count>_<hash of all settings>.npz``."""
        digest = hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:10]
        return f"care_{self.category}_{self.split}_{self.frames}_{self.count}_{digest}.npz"


@dataclass
class CareData:
    """A rendered CaRE dataset in memory (:func:`build_care_dataset`).

    Attributes:
        config: the settings it was made with.
        images: ``(N, H, W, 3)`` uint8 RGB.
        masks: ``(N, H, W)`` bool, the object's pixels.
        R_cam_obj: ``(N, 3, 3)`` float32, the rotation of the object's authoring frame in the camera.
        t_cam_obj: ``(N, 3)`` float32, the translation of that frame, metres (``p - R_cam_obj c``).
        instance: ``(N,)`` int64 index into the instance arrays below.
        points: ``(I, P, 3)`` float32 surface points of each instance in its authoring frame, metres.
        centres: ``(I, 3)`` float32 the centre ``c`` of each instance (mean of ``points``), authoring frame.
        diameters: ``(I,)`` float32 diameters, metres.
        T_design_obj: ``(I, 4, 4)`` float32, authoring frame -> the category's design frame (for measuring
            how the learned canonical frames agree; the network never sees it).
        instance_ids: ``I`` names (``"drill_009"``).
        K: ``(3, 3)`` float32 intrinsics.
        position: ``(3,)`` float32 the fixed camera-frame point ``p`` of every object's centre.
        path: the cache file, if any.
    """

    config: CareDataConfig
    images: Tensor
    masks: Tensor
    R_cam_obj: Tensor
    t_cam_obj: Tensor
    instance: Tensor
    points: Tensor
    centres: Tensor
    diameters: Tensor
    T_design_obj: Tensor
    instance_ids: list[str]
    K: Tensor
    position: Tensor
    path: Path | None = None

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def T_cam_obj(self) -> Tensor:
        """``(N, 4, 4)`` float32 poses of the authoring frames in the camera."""
        return make_transform(self.R_cam_obj, self.t_cam_obj)

    def image_batch(self, index: Tensor) -> Tensor:
        """Network input for frames ``index``: ``(B, 3, H, W)`` float32 in [0, 1], contiguous.

        (Contiguous on purpose: torch 2.13's CPU backward of a strided 1 x 1 convolution on a channels-last
        input with 8 channels crashes, which is what the permuted ``(B, H, W, 3)`` images would become.)"""
        return (self.images[index].permute(0, 3, 1, 2).float() / 255.0).contiguous()

    def settings(self) -> dict[str, Any]:
        """The settings as a JSON-able dict (what :func:`run_or_load` compares)."""
        return self.config.to_json()


def frame_generator(seed: int, k: int) -> np.random.Generator:
    """The generator of frame ``k`` of a dataset seeded with ``seed``: frames never depend on each other."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(k)]))


def camera_pose() -> tuple[np.ndarray, np.ndarray]:
    """``(T_world_cam, T_cam_world)`` of the fixed camera: ``CAMERA_HEIGHT`` above the ground, looking along
    the world's +y axis, image "up" = world +z."""
    eye = np.array([0.0, 0.0, CAMERA_HEIGHT])
    T_world_cam = look_at(eye, eye + np.array([0.0, 1.0, 0.0]))
    return T_world_cam, np.linalg.inv(T_world_cam)


def render_frame(renderer: SceneRenderer, instances: list, config: CareDataConfig, k: int) -> dict[str, np.ndarray]:
    """Render frame ``k``: a random instance of ``instances`` in a uniformly random orientation about its centre.

    Args:
        renderer: a :class:`caret.scenes.SceneRenderer` with ``config.scene_config()``.
        instances: the :class:`caret.shapes.Instance` list to draw from.
        config: the dataset's settings.
        k: frame index.

    Returns:
        ``rgb`` (H, W, 3) uint8 (background painted ``config.background``), ``mask`` (H, W) bool,
        ``instance`` (int index into ``instances``), ``R_cam_obj`` (3, 3) and ``t_cam_obj`` (3,) float64.
    """
    rng = frame_generator(config.seed, k)
    i = int(rng.integers(len(instances)))
    if config.max_angle_deg is None:
        R = Rotation.random(random_state=rng).as_matrix()
    else:
        axis = rng.normal(size=3)
        angle = math.radians(rng.uniform(0.0, config.max_angle_deg))
        R_cam_design = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix() @ NOMINAL_VIEW
        R = R_cam_design @ np.asarray(instances[i].T_design_obj)[:3, :3]
    centre = np.asarray(instances[i].points, np.float64).mean(0)
    T_cam_obj = make_transform_np(R, np.array([0.0, 0.0, config.distance]) - R @ centre)
    T_world_cam, T_cam_world = camera_pose()
    frame = renderer.render_posed([instances[i]], [T_world_cam @ T_cam_obj], T_cam_world, rng)
    mask = frame.instance_mask == 0
    rgb = frame.rgb.copy()
    rgb[~mask] = config.background
    return {"rgb": rgb, "mask": mask, "instance": i, "R_cam_obj": R, "t_cam_obj": T_cam_obj[:3, 3]}


def _dataset_bytes(config: CareDataConfig, arrays: dict[str, np.ndarray]) -> bytes:
    """An ``.npz`` archive (what ``np.load`` reads), deflated, with fixed time stamps: the same data give the
    same bytes (``np.savez_compressed`` stamps the current time)."""
    header = json.dumps({"format": DATA_FORMAT, "config": config.to_json()}, sort_keys=True)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, array in {"header": np.array(header), **arrays}.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, member.getvalue(), compresslevel=6)
    return buffer.getvalue()


_ARRAYS = (
    "images",
    "masks",
    "R_cam_obj",
    "t_cam_obj",
    "instance",
    "points",
    "centres",
    "diameters",
    "T_design_obj",
    "instance_ids",
    "K",
    "position",
)


def _render_arrays(config: CareDataConfig, cache_dir: Path, progress: bool) -> dict[str, np.ndarray]:
    instances = config.catalog().instances(config.split, config.category)
    if not instances:
        raise ValueError(f"the catalog's {config.split!r} split has no {config.category} instances ({config})")
    frames = []
    with SceneRenderer(config.scene_config(), cache_dir) as renderer:
        for k in tqdm(range(config.count), desc=f"rendering {config.split}", disable=not progress, leave=False):
            frames.append(render_frame(renderer, instances, config, k))
    points = np.stack([np.asarray(inst.points, np.float32) for inst in instances])
    return {
        "images": np.stack([f["rgb"] for f in frames]),
        "masks": np.stack([f["mask"] for f in frames]),
        "R_cam_obj": np.stack([f["R_cam_obj"] for f in frames]).astype(np.float32),
        "t_cam_obj": np.stack([f["t_cam_obj"] for f in frames]).astype(np.float32),
        "instance": np.array([f["instance"] for f in frames], np.int64),
        "points": points,
        "centres": points.astype(np.float64).mean(1).astype(np.float32),
        "diameters": np.array([inst.diameter for inst in instances], np.float32),
        "T_design_obj": np.stack([inst.T_design_obj for inst in instances]).astype(np.float32),
        "instance_ids": np.array([inst.instance_id for inst in instances]),
        "K": config.scene_config().intrinsics.astype(np.float32),
        "position": np.array([0.0, 0.0, config.distance], np.float32),
    }


def _to_data(config: CareDataConfig, arrays: dict[str, np.ndarray], path: Path | None) -> CareData:
    t = {k: torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in _ARRAYS if k != "instance_ids"}
    return CareData(config=config, instance_ids=[str(s) for s in arrays["instance_ids"]], path=path, **t)


def load_care_dataset(path: str | Path, config: CareDataConfig | None = None) -> CareData:
    """Read a cached dataset, checking that it is complete and (if given) was made with ``config``.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        CareDataError: for a damaged file, another format version or other settings; the message says what
            to do (delete the file, or :func:`build_care_dataset` with ``rebuild=True``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: build it with caret.care.build_care_dataset")
    fix = "delete it, or call build_care_dataset(..., rebuild=True)"
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        header = json.loads(str(arrays.pop("header")))
    except Exception as err:  # zipfile, numpy and json raise many kinds for a damaged file
        raise CareDataError(f"{path} is damaged ({type(err).__name__}: {err}); {fix}") from None
    if header.get("format") != DATA_FORMAT:
        raise CareDataError(f"{path} has format {header.get('format')}, this caret writes {DATA_FORMAT}; {fix}")
    stored = CareDataConfig(**header["config"])
    if config is not None and stored != config:
        diff = sorted(k for k, v in config.to_json().items() if header["config"].get(k) != v)
        raise CareDataError(f"{path} was made with other settings (differs in {diff}); {fix}")
    missing = [k for k in _ARRAYS if k not in arrays]
    n, n_inst = stored.count, len(arrays.get("points", ()))
    if (
        missing
        or len(arrays["images"]) != n
        or len(arrays["R_cam_obj"]) != n
        or arrays["instance"].max(initial=0) >= n_inst
    ):
        raise CareDataError(f"{path} is incomplete (missing {missing} or wrong lengths); {fix}")
    return _to_data(stored, arrays, path)


def build_care_dataset(
    config: CareDataConfig, folder: str | Path | None = None, *, rebuild: bool = False, progress: bool = False
) -> CareData:
    """Render a CaRE dataset, or reload it from its cache file ``folder / config.file_name()``.

    Rendering runs in this process (pybullet's TinyRenderer, about 10-20 ms per 128 x 128 frame here); the
    file is written atomically (:mod:`caret.io`), so it is either complete or absent.

    Args:
        config: the settings.
        folder: the cache folder; default ``caret.data_dir() / "care"``.
        rebuild: render again and overwrite the file even if it exists (use it for a damaged file).
        progress: show a progress bar while rendering.

    Returns:
        The :class:`CareData`.

    Raises:
        CareDataError: if the file exists but is damaged or holds other settings, and ``rebuild`` is False.
    """
    folder = Path(folder) if folder is not None else data_dir() / "care"
    path = folder / config.file_name()
    if path.exists() and not rebuild:
        return load_care_dataset(path, config)
    arrays = _render_arrays(config, folder / "textures", progress)
    write_bytes(path, _dataset_bytes(config, arrays))
    return _to_data(config, arrays, path)
