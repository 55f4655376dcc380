"""CaRE: the rotation-only experiments of thesis section 5.1, at CPU scale.

CaRE (:class:`caret.models.CaRE`) predicts the rotation of one category's objects from an image:
``R_cam_obj = R_cam_canon @ R_canon_obj``, with ``R_canon_obj`` from the canonical module (PointNet + MLP on
the object's points) and ``R_cam_canon`` from an image encoder plus the point signature. The thesis trains it
on drills rendered against a white background, at a fixed position, in uniformly random orientations, without
occlusion, with ``PLoss + beta * CanonicalLoss`` (eq. 2.2, 4.3-4.4), and compares rotation representations
(Fig. 5.1), the weight beta (Fig. 5.3) and the accuracy on unknown drills (Fig. 5.4).

This module holds every piece of that, so that notebook 06 only calls it:

* data: :class:`CareDataConfig` -> :func:`build_care_dataset` renders ``count`` frames of single instances
  of one category from a catalog split (:mod:`caret.shapes`) with :meth:`caret.scenes.SceneRenderer.render_posed`
  and caches them as one ``.npz`` file, written atomically and reloaded when its settings match
  (:class:`CareData`); frame ``k`` depends only on ``(seed, k)``. Rotations are uniform on SO(3), or (for
  CPU-sized experiments) views within ``max_angle_deg`` of a nominal view of the category's design frame.
* training: :class:`CareTrainConfig` -> :func:`train_care` (Adam, fixed epochs, a per-epoch log of PLoss,
  CanonicalLoss, validation rotation error and ADD accuracy, canonical agreement of the training instances),
  seeded and deterministic on the CPU, optionally with the thesis's point noise, in-plane image rotations
  (:func:`rotate_images`) and bf16 autocast; :func:`run_or_load` caches a run (log + state dict) in a folder.
* evaluation: :func:`predict`, :func:`rotation_metrics` (rotation error, ADD < 0.1 d),
  :func:`canonical_transforms` and :func:`canonical_agreement` (do the instances agree in the canonical frame?).

**The fixed position.** Every frame puts the object's *centre* ``c`` (the mean of its surface points, in its
authoring frame) at the same camera-frame point ``p = (0, 0, distance)``, and turns the object about it:
``T_cam_obj = [R_cam_obj | p - R_cam_obj c]``. The translation is known, so a rotation estimate ``R`` is
scored as the pose ``[R | p - R c]`` (the centre stays put): the ADD of that pose is
``mean_x |(R - R_cam_obj)(x - c)|``, and the training loss is PLoss on the centred points,
``1/2m sum_x |(R - R_cam_obj)(x - c)|^2``, which is PoseCNN's loss of that same pose. Both are therefore
independent of where the mesh's creator put the authoring origin.

**CanonicalLoss in a batch.** A batch holds several frames of the same instance. Pairs of one instance with
itself would add zeros (without point noise its ``T_canon_obj`` is the same), so the loss is taken over the
*distinct* instances of the batch (the first frame of each). It is computed and logged at every step, also at
``beta = 0``, where it does not reach the gradient. CaRE's PLoss cannot see the canonical translation (the
centred points do not depend on it), so at ``beta = 0`` that translation is left wherever the network puts it;
the log therefore also holds a *centred* CanonicalLoss (each instance's points centred on ``c`` before its
canonical rotation), which measures whether the canonical *rotations* agree, and the gauge-free angle between
the learned frames and the category's design frame (:func:`caret.canonical.frame_disagreement`).

Frames follow ``docs/conventions.md``: ``x_a = T_a_b @ x_b``; ``obj`` is the instance's authoring frame (the
frame of its mesh), ``cam`` the OpenCV camera; points are rows ``(..., N, 3)``, metres.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import time
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor
from tqdm.auto import tqdm

from caret.augment import rotate_points_noise
from caret.canonical import frame_disagreement
from caret.errors import CaretError
from caret.geometry import make_transform, make_transform_np
from caret.io import write_bytes, write_json
from caret.losses import canonical_loss, ploss
from caret.metrics import accuracy_under, add, rotation_error
from caret.models import CaRE, CaretConfig
from caret.rotations import axis_angle_to_matrix
from caret.runtime import autocast, check_precision, data_dir, epoch_generator, runs_dir, seeded
from caret.runtime import device as default_device
from caret.scenes import SceneConfig, SceneRenderer, look_at
from caret.shapes import build_catalog

DATA_FORMAT = 1
"""Version of the ``.npz`` layout written by :func:`build_care_dataset`."""

RUN_FORMAT = 1
"""Version of the ``result.pt`` layout written by :func:`run_or_load`."""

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


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def pivot_poses(R_cam_obj: Tensor, centres: Tensor, position: Tensor) -> Tensor:
    """Poses that turn each object by ``R_cam_obj`` about its centre, placed at ``position``.

    Args:
        R_cam_obj: ``(..., 3, 3)`` rotations.
        centres: ``(..., 3)`` object centres in the authoring frame.
        position: ``(3,)`` or ``(..., 3)`` camera-frame point of the centre.

    Returns:
        ``(..., 4, 4)`` ``T_cam_obj = [R | position - R c]``.
    """
    t = position - (R_cam_obj @ centres[..., None])[..., 0]
    return make_transform(R_cam_obj, t)


def rotation_about_optical_axis(angles: Tensor) -> Tensor:
    """``R_z(angle)``: rotations of the camera frame about its optical axis (z), ``(...,) -> (..., 3, 3)``."""
    return axis_angle_to_matrix(angles[..., None] * angles.new_tensor([0.0, 0.0, 1.0]))


def rotate_images(images: Tensor, angles: Tensor, K: Tensor) -> Tensor:
    """The images an object turned by ``R_z(angle)`` about the optical axis would give (``fx = fy`` assumed).

    Turning the camera frame about its z axis turns every pixel's offset from the principal point by the same
    angle (``v`` points down as camera ``y`` does, so it is the same 2D rotation), exactly, under perspective.
    An object whose pose ``[R | t]`` becomes ``[R_z R | R_z t]`` is therefore seen in the image rotated by
    ``angle`` about the principal point; this is what CaRE's in-plane augmentation uses (its objects sit on
    the optical axis). Pixels from outside the image repeat the border (the background).

    Args:
        images: ``(B, C, H, W)`` float.
        angles: ``(B,)`` radians.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(B, C, H, W)`` bilinearly resampled images.
    """
    B, _, H, W = images.shape
    angles = angles.to(images)
    c, s = torch.cos(angles), torch.sin(angles)
    # output pixel q samples the input at pp + R2^T (q - pp); in align_corners=True coordinates x = 2u / (W - 1) - 1
    pp = torch.stack((2 * K[0, 2] / (W - 1) - 1, 2 * K[1, 2] / (H - 1) - 1)).to(images)  # principal point
    A = torch.stack((torch.stack((c, s), -1), torch.stack((-s, c), -1)), -2)  # (B, 2, 2) = R2^T
    scale = images.new_tensor([(W - 1) / 2, (H - 1) / 2])  # normalised -> pixels, per axis
    A = A * scale[None, None, :] / scale[None, :, None]  # pixel-space rotation in normalised coordinates
    offset = pp - (A @ pp[:, None])[..., 0]
    theta = torch.cat((A, offset[..., None]), -1)  # (B, 2, 3)
    grid = torch.nn.functional.affine_grid(theta, (B, images.shape[1], H, W), align_corners=True)
    return torch.nn.functional.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=True)


def rotation_metrics(R_pred: Tensor, data: CareData, fraction: float = 0.1) -> dict[str, Any]:
    """Rotation error and ADD accuracy of rotation estimates for the frames of ``data``.

    The estimate's pose keeps the object's centre where it is (:func:`pivot_poses`); the ADD is
    :func:`caret.metrics.add` (mean L2, float64) on all of the instance's points.

    Args:
        R_pred: ``(N, 3, 3)`` estimated ``R_cam_obj``, one per frame.
        data: the frames.
        fraction: a pose is correct when its ADD is below ``fraction`` of the diameter (the thesis: 0.1).

    Returns:
        ``errors_deg`` (N,) geodesic errors in degrees, ``add`` (N,) ADD in metres, ``median_deg``,
        ``mean_deg``, ``add_accuracy`` (fraction of correct poses), ``n``.
    """
    R_pred = R_pred.detach().double().cpu()
    errors = torch.rad2deg(rotation_error(R_pred, data.R_cam_obj.double()))
    inst = data.instance
    T_est = pivot_poses(R_pred, data.centres[inst].double(), data.position.double())
    distances = add(T_est, data.T_cam_obj.double(), data.points[inst])
    return {
        "errors_deg": errors,
        "add": distances,
        "median_deg": float(errors.median()),
        "mean_deg": float(errors.mean()),
        "add_accuracy": accuracy_under(distances, data.diameters[inst].double(), fraction),
        "n": len(data),
    }


def canonical_transforms(model: CaRE, points: Tensor, device: torch.device | None = None) -> Tensor:
    """The model's ``T_canon_obj`` for instances (no gradient, eval mode; the identity without a canonical module).

    Args:
        model: a :class:`caret.models.CaRE`.
        points: ``(I, P, 3)`` the instances' points in their authoring frames.

    Returns:
        ``(I, 4, 4)`` float32 on the CPU.
    """
    device = device or next(model.parameters()).device
    model.eval()
    with torch.no_grad():
        if model.canonical is None:
            return torch.eye(4).expand(len(points), 4, 4).clone()
        return model.canonical(model.pointnet(points.float().to(device))).float().cpu()


def centred_canonical_loss(points: Tensor, centres: Tensor, T_canon_obj: Tensor) -> Tensor:
    """The CanonicalLoss of the canonical *rotations* only: each instance centred on ``c`` before its rotation.

    Args:
        points: ``(B, N, 3)`` authoring-frame points; ``centres``: ``(B, 3)`` their centres;
        T_canon_obj: ``(B, 4, 4)`` (its translation is ignored).

    Returns:
        Scalar, squared metres (the mean over pairs of :func:`caret.losses.shape_match`).
    """
    centred = points - centres[:, None]
    rotated = make_transform(T_canon_obj[..., :3, :3], torch.zeros_like(centres))
    return canonical_loss(centred, rotated, torch.zeros(len(points), dtype=torch.long, device=points.device))


def canonical_agreement(T_canon_obj: Tensor, data: CareData) -> dict[str, float]:
    """How well the learned canonical frames of ``data``'s instances agree.

    Args:
        T_canon_obj: ``(I, 4, 4)`` the model's transforms for ``data``'s instances (:func:`canonical_transforms`).
        data: the instances (``points``, ``centres``, ``T_design_obj``).

    Returns:
        ``canonical_loss``: eq. 4.3-4.4 over all pairs of instances (m^2); ``canonical_loss_centred``: the same on
        centred points, rotations only (m^2); ``disagreement_deg`` and ``disagreement_cm``: the gauge-free
        disagreement with the category's design frame (:func:`caret.canonical.frame_disagreement`), which is
        small when the instances are aligned the way the design frame aligns them.
    """
    T = T_canon_obj.float().cpu()
    points = data.points.float()
    if len(points) < 2:
        nan = float("nan")
        return {"canonical_loss": nan, "canonical_loss_centred": nan, "disagreement_deg": nan, "disagreement_cm": nan}
    zeros = torch.zeros(len(points), dtype=torch.long)
    dist, angle = frame_disagreement(T, data.T_design_obj, points)
    return {
        "canonical_loss": float(canonical_loss(points, T, zeros)),
        "canonical_loss_centred": float(centred_canonical_loss(points, data.centres, T)),
        "disagreement_deg": math.degrees(float(angle)),
        "disagreement_cm": 100 * float(dist),
    }


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CareTrainConfig:
    """A CaRE training run.

    Attributes:
        model: the network (``num_categories`` must be 1; ``rotation`` "quat" / "6d" / "9d";
            ``canonical=False``: no canonical module, ``R_canon_obj = I``).
        epochs: passes over the training frames (each frame once per epoch, in a seeded order).
        batch_size: frames per step.
        lr: Adam's learning rate; with ``cosine`` annealed to 0 over all epochs (``CosineAnnealingLR``, per step).
        cosine: anneal the learning rate.
        beta: weight of the CanonicalLoss (eq. 4.20, the thesis: 0 or 0.5).
        num_points: points per object given to the PointNet (a random subset per step; the same subset for
            every object of the batch).
        loss_points: points per object in the PLoss.
        canonical_points: points per object in the CanonicalLoss.
        point_noise_deg: rotational noise on the input points, degrees (thesis 4.3 and 5.1.3; 0: none).
        inplane_deg: augment every training image by a rotation about the optical axis by an angle uniform in
            ``[-inplane_deg, inplane_deg]`` (exact for objects on the axis, :func:`rotate_images`), with the target
            turned to match; 180 keeps uniformly distributed rotations uniform (not in the thesis; 0: off).
        seed: seeds the weights, the frame order, the point subsets and the noise.
        precision: ``"fp32"``, ``"bf16"`` (autocast of the network; the losses in float32) or ``"auto"`` (bf16 where
            the hardware has it natively: :func:`caret.runtime.native_bf16`).
        eval_batch_size: frames per forward pass in evaluation.
    """

    model: CaretConfig = CaretConfig(num_categories=1, width=16, point_features=128, hidden=128, branch_channels=32)
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    cosine: bool = True
    beta: float = 0.5
    num_points: int = 256
    loss_points: int = 256
    canonical_points: int = 128
    point_noise_deg: float = 0.0
    inplane_deg: float = 0.0
    seed: int = 0
    precision: str = "fp32"
    eval_batch_size: int = 128

    def __post_init__(self):
        if self.model.num_categories != 1:
            raise ValueError(
                f"CaRE learns one category: model.num_categories must be 1, got {self.model.num_categories}"
            )
        check_precision(self.precision)
        if (
            min(
                self.epochs,
                self.batch_size,
                self.num_points,
                self.loss_points,
                self.canonical_points,
                self.eval_batch_size,
            )
            < 1
        ):
            raise ValueError(f"epochs, batch sizes and point counts must be >= 1: {self}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> CareTrainConfig:
        return cls(**{**record, "model": CaretConfig(**record["model"])})


@dataclass(frozen=True)
class CarePreset:
    """One scale of notebook 06's experiments: the images, the datasets and the training run.

    Attributes:
        size: image side, pixels (the focal length scales with it: 140 px at 128 px, a 49-degree view).
        frames: ``(train, val, test)`` frames per dataset.
        n_test: unknown instances in the catalog (its test split; the thesis trains on five drills).
        train: the training run.
    """

    size: int
    frames: tuple[int, int, int]
    n_test: int
    train: CareTrainConfig


PRESETS: dict[str, CarePreset] = {
    "smoke": CarePreset(
        size=32,
        frames=(16, 8, 8),
        n_test=2,
        train=CareTrainConfig(
            model=CaretConfig(num_categories=1, width=4, point_features=16, hidden=16, branch_channels=4),
            epochs=1,
            batch_size=8,
            lr=3e-4,
            num_points=64,
            loss_points=64,
            canonical_points=32,
        ),
    ),
    # notebook 06's full size (docs/results.md's CaRE figures): 64 px images, 2000 training frames, 15 epochs
    "cpu": CarePreset(
        size=64,
        frames=(2000, 300, 400),
        n_test=8,
        train=CareTrainConfig(
            model=CaretConfig(num_categories=1, width=16, point_features=128, hidden=128, branch_channels=32),
            epochs=15,
            batch_size=32,
            lr=3e-4,
            num_points=256,
            loss_points=256,
            canonical_points=128,
        ),
    ),
}
"""CaRE's presets, as :data:`caret.train.PRESETS` are CaRET's: ``"smoke"`` (seconds, for the tests and
``CARET_SMOKE=1``) and ``"cpu"`` (notebook 06 on a laptop); change a field with :func:`dataclasses.replace`."""


LOG_KEYS = (
    "ploss", "canonical", "canonical_centred", "val_median_deg", "val_mean_deg", "val_add_accuracy",
    "train_canonical_loss", "train_canonical_loss_centred", "train_disagreement_deg",
)  # fmt: skip
"""Per-epoch entries of a training log (besides ``epoch``, ``lr``, ``seconds``); epoch 0 has the evaluations only."""


def _subset(count: int, total: int, generator: torch.Generator) -> Tensor:
    """``count`` random indices of ``total`` (all of them, in order, when ``count >= total``)."""
    if count >= total:
        return torch.arange(total)
    return torch.randperm(total, generator=generator)[:count]


def _first_of_each(instance: Tensor) -> Tensor:
    """Positions of the first occurrence of every distinct value of ``(B,)`` ``instance``."""
    seen: dict[int, int] = {}
    for pos, value in enumerate(instance.tolist()):
        seen.setdefault(value, pos)
    return torch.tensor(sorted(seen.values()), dtype=torch.long)


def predict(
    model: CaRE, data: CareData, batch_size: int = 128, precision: str = "fp32", num_points: int = 256
) -> Tensor:
    """The model's ``R_cam_obj`` for every frame of ``data`` (eval mode, no gradient, no point noise).

    Args:
        model: a trained :class:`caret.models.CaRE`.
        data: the frames.
        batch_size: frames per forward pass.
        precision: one of :data:`caret.runtime.PRECISIONS` (autocast).
        num_points: each object's PointNet input is the first ``num_points`` of its farthest-point samples
            (evenly spread over the surface).

    Returns:
        ``(N, 3, 3)`` float32 on the CPU.
    """
    device = next(model.parameters()).device
    model.eval()
    points = data.points[:, : min(num_points, data.points.shape[1])]
    out = []
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            index = torch.arange(start, min(start + batch_size, len(data)))
            images = data.image_batch(index).to(device)
            with autocast(device, precision):
                R = model(images, points[data.instance[index]].to(device))["R_cam_obj"]
            out.append(R.float().cpu())
    return torch.cat(out)


def evaluate(
    model: CaRE,
    data: CareData,
    batch_size: int = 128,
    precision: str = "fp32",
    fraction: float = 0.1,
    num_points: int = 256,
) -> dict[str, Any]:
    """:func:`rotation_metrics` of the model's predictions on ``data`` plus :func:`canonical_agreement` of its
    instances; ``R_pred`` holds the predictions and ``T_canon_obj`` the instances' canonical transforms.

    Use it with the catalog's *test* split (unknown instances) for thesis Fig. 5.4."""
    R_pred = predict(model, data, batch_size, precision, num_points)
    T = canonical_transforms(model, data.points[:, : min(num_points, data.points.shape[1])])
    return {
        **rotation_metrics(R_pred, data, fraction),
        **canonical_agreement(T, data),
        "R_pred": R_pred,
        "T_canon_obj": T,
    }


def _epoch_evaluation(
    model: CaRE, config: CareTrainConfig, train_data: CareData, val_data: CareData | None
) -> dict[str, float]:
    row: dict[str, float] = {}
    if val_data is not None:
        m = rotation_metrics(
            predict(model, val_data, config.eval_batch_size, config.precision, config.num_points), val_data
        )
        row.update(val_median_deg=m["median_deg"], val_mean_deg=m["mean_deg"], val_add_accuracy=m["add_accuracy"])
    T = canonical_transforms(model, train_data.points[:, : min(config.num_points, train_data.points.shape[1])])
    agreement = canonical_agreement(T, train_data)
    row.update(
        train_canonical_loss=agreement["canonical_loss"],
        train_canonical_loss_centred=agreement["canonical_loss_centred"],
        train_disagreement_deg=agreement["disagreement_deg"],
    )
    model.train()
    return row


def care_step(
    model: CaRE, data: CareData, index: Tensor, config: CareTrainConfig, generator: torch.Generator
) -> tuple[Tensor, dict[str, float]]:
    """The loss of one batch: ``PLoss + beta * CanonicalLoss`` (see the module docstring).

    Args:
        model: the network (on its device, in train mode).
        data: the training frames.
        index: ``(B,)`` frames of the batch.
        config: the run's settings.
        generator: CPU generator of the point subsets and the noise.

    Returns:
        ``(loss, terms)``: the scalar loss to back-propagate and the float values of ``ploss``, ``canonical``
        and ``canonical_centred`` (the last two measured also at ``beta = 0``).
    """
    device = next(model.parameters()).device
    inst = data.instance[index]
    P = data.points.shape[1]
    points = data.points[inst]  # (B, P, 3) authoring frames
    centres = data.centres[inst]  # (B, 3)
    R_true = data.R_cam_obj[index]  # (B, 3, 3)
    if config.point_noise_deg > 0:
        points, T_noise_obj = rotate_points_noise(points, max_angle_deg=config.point_noise_deg, generator=generator)
        R_noise_obj = T_noise_obj[..., :3, :3]
        centres = (R_noise_obj @ centres[..., None])[..., 0]
        R_true = R_true @ R_noise_obj.transpose(-1, -2)  # the network sees the noise frame: R_cam_noise
    net_points = points[:, _subset(config.num_points, P, generator)]
    loss_points = (points - centres[:, None])[:, _subset(config.loss_points, P, generator)]
    canon_points = points[:, _subset(config.canonical_points, P, generator)]
    images = data.image_batch(index)
    if config.inplane_deg > 0:
        angles = (torch.rand(len(index), generator=generator, dtype=torch.float64) * 2 - 1) * math.radians(
            config.inplane_deg
        )
        images = rotate_images(images, angles, data.K)
        R_true = rotation_about_optical_axis(angles).float() @ R_true
    images = images.to(device)
    with autocast(device, config.precision):
        out = model(images, net_points.to(device))
    R_pred = out["R_cam_obj"].float()
    T_canon = out["T_canon_obj"].float()
    p_loss = ploss(R_pred, R_true.to(device), loss_points.to(device)).mean()
    first = _first_of_each(inst)
    if len(first) > 1:
        categories = torch.zeros(len(first), dtype=torch.long, device=device)
        with torch.set_grad_enabled(config.beta > 0 and torch.is_grad_enabled()):  # measured, not trained, at beta 0
            c_loss = canonical_loss(canon_points[first].to(device), T_canon[first], categories)
        with torch.no_grad():
            c_centred = centred_canonical_loss(
                canon_points[first].to(device), centres[first].to(device), T_canon[first]
            )
    else:
        c_loss, c_centred = T_canon.sum() * 0, torch.zeros(())
    loss = p_loss + config.beta * c_loss if config.beta > 0 else p_loss
    return loss, {
        "ploss": float(p_loss.detach()),
        "canonical": float(c_loss.detach()),
        "canonical_centred": float(c_centred),
    }


def train_care(
    config: CareTrainConfig,
    train_data: CareData,
    val_data: CareData | None = None,
    *,
    device: torch.device | None = None,
    progress: bool = False,
) -> tuple[CaRE, list[dict[str, float]]]:
    """Train CaRE on ``train_data``: Adam, ``config.epochs`` passes, a log row per epoch.

    Each epoch visits every training frame once, in an order drawn from ``(seed, epoch)``; the weights come from
    ``seed`` (:func:`caret.runtime.seeded`), so the same config and data give the same log and weights on the CPU.

    Args:
        config: the run's settings.
        train_data: training frames (and instances, whose canonical agreement is logged).
        val_data: held-out frames for the validation rotation error and ADD accuracy (optional).
        device: default :func:`caret.runtime.device`.
        progress: show a progress bar per epoch.

    Returns:
        ``(model, log)``: the trained :class:`caret.models.CaRE` (eval mode) and the log, a list of dicts with
        ``epoch`` (0 = before training, evaluations only), the epoch means of ``ploss``, ``canonical`` and
        ``canonical_centred`` (m^2), ``val_median_deg``, ``val_mean_deg``, ``val_add_accuracy`` (with
        ``val_data``), ``train_canonical_loss``, ``train_canonical_loss_centred`` (m^2, all training
        instances, no noise), ``train_disagreement_deg``, ``lr`` and ``seconds``.
    """
    device = device or default_device()
    with seeded(config.seed):
        model = CaRE(config.model)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    steps_per_epoch = math.ceil(len(train_data) / config.batch_size)
    scheduler = (
        torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.epochs * steps_per_epoch)
        if config.cosine
        else None
    )
    log = [{"epoch": 0, **_epoch_evaluation(model, config, train_data, val_data)}]
    for epoch in range(config.epochs):
        began = time.perf_counter()
        model.train()
        order = torch.randperm(len(train_data), generator=epoch_generator(config.seed, epoch, 0))
        generator = epoch_generator(config.seed, epoch, 1)
        sums = {"ploss": 0.0, "canonical": 0.0, "canonical_centred": 0.0}
        lr = optimizer.param_groups[0]["lr"]
        batches = order.split(config.batch_size)
        for index in tqdm(batches, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False):
            loss, terms = care_step(model, train_data, index, config, generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            for k in sums:
                sums[k] += terms[k]
        row = {"epoch": epoch + 1, **{k: v / len(batches) for k, v in sums.items()}, "lr": lr}
        row.update(_epoch_evaluation(model, config, train_data, val_data))
        row["seconds"] = time.perf_counter() - began
        log.append(row)
    model.eval()
    return model, log


def log_curve(log: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(epochs, values)`` of one entry of a training log, over the rows that have it."""
    rows = [r for r in log if r.get(key) is not None]
    return np.array([r["epoch"] for r in rows]), np.array([r[key] for r in rows], dtype=float)


# ---------------------------------------------------------------------------------------------
# Cached runs
# ---------------------------------------------------------------------------------------------


@dataclass
class CareRun:
    """A trained CaRE run (:func:`run_or_load`).

    Attributes:
        name: the run's name (its folder).
        config: the training settings.
        model: the trained network, eval mode, on the CPU.
        log: the training log (:func:`train_care`).
        path: the folder with ``result.pt`` and ``log.json``.
        status: ``"trained"`` or ``"loaded"``.
        seconds: training time (of the original run when loaded).
    """

    name: str
    config: CareTrainConfig
    model: CaRE
    log: list[dict]
    path: Path
    status: str
    seconds: float = 0.0
    record: dict = field(default_factory=dict)


def _run_record(name: str, config: CareTrainConfig, train_data: CareData, val_data: CareData | None) -> dict[str, Any]:
    return {
        "format": RUN_FORMAT,
        "name": name,
        "config": config.to_json(),
        "train_data": train_data.settings(),
        "val_data": None if val_data is None else val_data.settings(),
    }


def _load_run(path: Path, record: dict[str, Any]) -> tuple[dict, list[dict], float] | None:
    """The state dict, log and seconds of ``path/result.pt`` if it is readable and matches ``record``."""
    if not (path / "result.pt").is_file():
        return None
    try:
        state = torch.load(path / "result.pt", map_location="cpu", weights_only=True)
        stored = json.loads(state["record"])
        log = json.loads(state["log"])
    except Exception as err:  # torch raises several types for a damaged file
        warnings.warn(f"{path / 'result.pt'} is damaged ({type(err).__name__}: {err}); training again", stacklevel=3)
        return None
    if stored != json.loads(json.dumps(record)):
        return None
    return state["model"], log, float(state.get("seconds", 0.0))


def run_or_load(
    name: str,
    config: CareTrainConfig,
    train_data: CareData,
    val_data: CareData | None = None,
    *,
    root: str | Path | None = None,
    retrain: bool = False,
    progress: bool = False,
) -> CareRun:
    """Load the run ``root / name`` if it was trained with the same settings and data; otherwise train it.

    ``root / name / result.pt`` holds the state dict, the log and a record of the settings (the training
    config and both datasets' configs); ``log.json`` a readable copy of the record and the log. Both are written
    atomically. A run with other settings, or a damaged file, is trained again and overwritten.

    Args:
        name: the run's folder name.
        config: the training settings.
        train_data: training frames; val_data: validation frames (optional).
        root: the parent folder; default ``caret.runs_dir() / "care"``.
        retrain: train even if a matching result exists.
        progress: show progress bars while training.

    Returns:
        A :class:`CareRun` (model on the CPU, eval mode; ``status`` says whether it was trained or loaded).
    """
    path = (Path(root) if root is not None else runs_dir() / "care") / name
    record = _run_record(name, config, train_data, val_data)
    found = None if retrain else _load_run(path, record)
    if found is not None:
        state, log, seconds = found
        model = CaRE(config.model)
        model.load_state_dict(state)
        model.eval()
        return CareRun(name, config, model, log, path, "loaded", seconds, record)
    began = time.perf_counter()
    model, log = train_care(config, train_data, val_data, progress=progress)
    seconds = time.perf_counter() - began
    model = model.cpu().eval()
    buffer = io.BytesIO()
    torch.save(
        {
            "record": json.dumps(record, sort_keys=True),
            "log": json.dumps(log),
            "model": model.state_dict(),
            "seconds": seconds,
        },
        buffer,
    )
    write_bytes(path / "result.pt", buffer.getvalue())
    write_json(path / "log.json", {"record": record, "log": log, "seconds": seconds})
    return CareRun(name, config, model, log, path, "trained", seconds, record)
