"""Datasets on disk in the BOP layout: writing (parallel, resumable, atomic), reading, training targets.

Layout of a dataset folder ``DIR`` (BOP's, plus a few caret files that other tools ignore)::

    DIR/dataset.json                  caret: format version and the catalog (which shapes, which frames)
    DIR/categories.json               caret: obj_id -> instance id, category, class id, symmetry, split
    DIR/models/obj_000001.ply         BOP: meshes in millimetres, object (authoring) frame
    DIR/models/models_info.json       BOP: diameter, extents, symmetries_continuous (millimetres)
    DIR/models_points/obj_000001.npy  caret: the network's surface points, metres, object frame
    DIR/camera.json                   BOP: the camera (camera_<split>.json for a split with another one)
    DIR/<split>/split.json            caret: the split's settings (scene config, seed, frame count)
    DIR/<split>/<scene:06d>/rgb/<im:06d>.jpg, depth/<im:06d>.png (uint16, mm = value * depth_scale),
        mask/<im:06d>_<gt:06d>.png (unoccluded), mask_visib/<im:06d>_<gt:06d>.png, segmentation/<im:06d>.png (caret: gt index + 1, 0 elsewhere),
        frame_gt/<im:06d>.json (caret: the frame's annotations, written last: the frame's commit mark),
        scene_gt.json, scene_camera.json, scene_gt_info.json (BOP, assembled from frame_gt/)

Frame ``k`` is image ``k % frames_per_scene`` of scene folder ``k // frames_per_scene``; its content
depends only on ``(seed, k)``, so any number of workers, or machines writing disjoint ranges, produce the
same bytes. Every file is written atomically and a frame counts as written only once its
``frame_gt/<im>.json`` exists, so an interrupted run (even by SIGKILL) leaves each frame complete or
absent, and running the same command again completes what is missing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import multiprocessing
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from caret.errors import CaretError
from caret.geometry import make_transform_np
from caret.io import read_json, write_bytes, write_json
from caret.scenes import Frame, SceneConfig, SceneError, SceneRenderer, choose_scene
from caret.shapes import CATEGORIES, Catalog, Instance, build_catalog, distractor_paths

FORMAT_VERSION = 2
"""2: BOP's gt_info definitions (whole silhouettes, also outside the image; ``w = x_max - x_min``), amodal
``mask/``, ``camera.json``, PLY normals. Version 1 datasets still read (their visibility figures are the old ones)."""
READABLE_VERSIONS = (1, 2)
DEPTH_SCALE = 0.1
"""BOP depth scale: millimetres per depth-PNG unit (0.1 mm steps, up to 6.5 m)."""
MAX_OBJECT_DISTANCE = 100.0
"""Metres: an annotated object farther than this from the camera is not part of a scene but a physics blow-up
(generators from b085573, 2026-12-24, on drop such bodies again: :data:`caret.scenes.LOST_DISTANCE`); reading refuses
its frame."""

SPLITS_OF_INSTANCES = ("train", "val", "test")


class DatasetError(CaretError, RuntimeError):
    """A dataset on disk that cannot be used as asked; the message says what to do."""


# ---------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------


_IMPLIED_SCENE_SETTINGS = {"physics_hz": 240, "distractor_rolling_friction": 0.005}
"""``SceneConfig`` fields added after datasets were written without them, with the value those datasets used."""

_CHANGED_SCENE_DEFAULTS = ("distractor_rolling_friction",)
"""``SceneConfig`` fields whose default is not the value earlier datasets used: :func:`resumed_scene` takes them
from a split already on disk, so that rerunning a command resumes it instead of being refused."""


MODEL_FOLDERS = ("models", "models_points")  # beside the splits, written by write_models


@dataclass(frozen=True)
class SplitSpec:
    """What one split of a dataset is: stored as ``<split>/split.json`` and checked on every later write.

    Attributes:
        split: folder name (``train``, ``val``, ``test``, or your own such as ``test_known``).
        instances: which catalog split the shapes come from (``train`` / ``val`` / ``test``).
        seed: the frames' seed; frame ``k`` is drawn from ``numpy.random.default_rng([seed, k])``.
        frames_per_scene: images per BOP scene folder.
        scene: how frames are drawn.
    """

    split: str
    instances: str
    seed: int
    frames_per_scene: int = 1000
    scene: SceneConfig = SceneConfig()

    def __post_init__(self):
        if not self.split or not self.split.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"split name {self.split!r} must be a plain folder name (letters, digits, _ or -)")
        if self.split in MODEL_FOLDERS:
            raise ValueError(
                f"split name {self.split!r} is the dataset's folder of object models: choose another name (e.g. train2)"
            )
        if self.instances not in SPLITS_OF_INSTANCES:
            raise ValueError(f"instances must be one of {SPLITS_OF_INSTANCES}, not {self.instances!r}")
        if self.frames_per_scene < 1:
            raise ValueError(f"frames_per_scene must be >= 1, got {self.frames_per_scene}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> SplitSpec:
        try:
            scene = SceneConfig(
                **{
                    **_IMPLIED_SCENE_SETTINGS,
                    **{k: tuple(v) if isinstance(v, list) else v for k, v in record["scene"].items()},
                }
            )
            return cls(record["split"], record["instances"], record["seed"], record["frames_per_scene"], scene)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise DatasetError(
                f"split.json does not describe a split of this caret version ({err!r}): regenerate the split"
            ) from None


def _catalog_record(catalog: Catalog) -> dict[str, Any]:
    return {"format_version": FORMAT_VERSION, "catalog": dataclasses.asdict(catalog)}


def _describe_mismatch(found: dict, expected: dict, prefix: str = "", partial: bool = False) -> list[str]:
    """Keys whose values differ between two nested records, as ``key: found != expected`` lines.

    With ``partial``, only the keys of ``expected`` are compared (at every level).
    """
    lines = []
    for key in sorted(set(expected) if partial else set(found) | set(expected)):
        a, b = found.get(key), expected.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            lines += _describe_mismatch(a, b, f"{prefix}{key}.", partial)
        elif a != b:
            lines.append(f"{prefix}{key}: {a!r} on disk, {b!r} asked for")
    return lines


def _check_record(path: Path, expected: dict, what: str) -> None:
    """Raise a :class:`DatasetError` listing the differences if ``path`` holds other settings than ``expected``."""
    found = read_json(path)
    if not isinstance(found, dict):
        raise DatasetError(f"{path} does not hold {what} (a JSON object, as generate writes it; found {type(found).__name__}): "
                           "restore it, or generate into a new --out folder")  # fmt: skip
    if isinstance(found.get("scene"), dict):  # a split.json of an earlier caret
        found["scene"] = {**_IMPLIED_SCENE_SETTINGS, **found["scene"]}
    if "format_version" in expected and found.get("format_version") != expected["format_version"]:
        raise DatasetError(f"{path.parent} was written by another caret (dataset format version {found.get('format_version')}; "
                           f"this one writes {expected['format_version']}, see caret.dataset.FORMAT_VERSION): it still reads, "
                           "but new frames would not match it; generate into a new --out folder")  # fmt: skip
    # JSON has no tuples: compare through a JSON round trip
    expected = json.loads(json.dumps(expected))
    differences = _describe_mismatch(found, expected)
    if differences:
        raise DatasetError(
            f"{path} was written with other {what} than asked for: "
            + "; ".join(differences)
            + ". Use the same settings to add to or complete it, or write to another --out folder."
        )


# ---------------------------------------------------------------------------------------------
# Models: meshes, info, points, categories
# ---------------------------------------------------------------------------------------------


def catalog_instances(catalog: Catalog) -> list[Instance]:
    """Every instance of the catalog in obj_id order (category by category, then train, val, test)."""
    return [i for c in CATEGORIES for s in SPLITS_OF_INSTANCES for i in catalog.instances(s, c)]


def _ply_bytes(instance: Instance) -> bytes:
    """The instance's mesh as a binary PLY in millimetres (BOP's unit)."""
    mesh = instance.mesh.copy()
    mesh.apply_scale(1000.0)
    return mesh.export(file_type="ply", encoding="binary", vertex_normal=True)  # normals: BOP's phong renderer


def _model_info(instance: Instance) -> dict[str, Any]:
    lo, hi = instance.mesh.bounds * 1000.0
    info = {
        "diameter": instance.diameter * 1000.0,
        "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
        "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2],
    }  # fmt: skip
    if instance.symmetric:
        offset = instance.symmetry_offset if instance.symmetry_offset is not None else np.zeros(3)
        info["symmetries_continuous"] = [
            {"axis": list(map(float, instance.symmetry_axis)), "offset": list(map(float, offset * 1000.0))}
        ]
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in info.items()}


def _refuse_foreign_folder(root: Path) -> None:
    """``generate`` writes only into a new or empty folder or a caret dataset, never over the user's files.

    Raises:
        DatasetError: ``root`` is a file, or a folder without a ``dataset.json`` that holds anything but hidden
            entries (a texture cache, temporaries).
    """
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root} is a file: give a dataset folder (new, empty, or a caret dataset) as --out")
    if (
        root.is_dir()
        and not (root / "dataset.json").exists()
        and any(not p.name.startswith(".") for p in root.iterdir())
    ):
        raise DatasetError(f"{root} is not empty and holds no caret dataset (no dataset.json): nothing was written; "
                           "give a new or empty folder, or a caret dataset, as --out")  # fmt: skip


def check_existing(root: str | Path, spec: SplitSpec, catalog: Catalog) -> None:
    """Refuse, before anything is written, a folder that :func:`generate` must not write into: a file, a
    non-empty folder that is not a caret dataset, a dataset of another catalog, a split of other settings.

    Raises:
        DatasetError: with the differences and what to do.
    """
    root = Path(root)
    _refuse_foreign_folder(root)
    if (root / "dataset.json").exists():
        _check_catalog(root, catalog)
    split_dir = root / spec.split
    if (split_dir / "split.json").exists():
        _check_record(split_dir / "split.json", spec.to_json(), "split settings")
    elif (
        next(split_dir.glob("*/frame_gt/*.json"), None) is not None
    ):  # new frames would join others of unknown settings
        raise DatasetError(f"{split_dir} holds frames but no split.json, so the settings they were made with are unknown: "
                           f"restore its split.json, or delete the folder {split_dir} and generate the split again")  # fmt: skip


def resumed_scene(root: str | Path, split: str, scene: SceneConfig, chosen: Iterable[str] = ()) -> SceneConfig:
    """``scene`` with the fields of :data:`_CHANGED_SCENE_DEFAULTS` that the caller did not set (``chosen``: the
    names it did) taken from split ``split`` of ``root`` where that split exists: a split written before a default
    changed resumes with the value it was made with. Without such a split, or when its ``split.json`` cannot be
    read (:func:`check_existing` then says why), ``scene`` as given."""
    path = Path(root) / split / "split.json"
    if not path.is_file():
        return scene
    try:
        stored = SplitSpec.from_json(read_json(path)).scene
    except CaretError:
        return scene
    chosen = set(chosen)
    return dataclasses.replace(
        scene, **{name: getattr(stored, name) for name in _CHANGED_SCENE_DEFAULTS if name not in chosen}
    )


def _check_catalog(root: Path, catalog: Catalog) -> None:
    """:func:`_check_record` of ``dataset.json`` against ``catalog``; a dataset of the user's meshes is the same
    wherever their folder is now (another machine, a moved folder): the SHA-1 of the files decides, not the path."""
    expected = _catalog_record(catalog)
    found = _read_or_none(root / "dataset.json")
    on_disk = found.get("catalog") if isinstance(found, dict) else None
    if catalog.meshes and isinstance(on_disk, dict) and on_disk.get("meshes_sha1") == catalog.meshes_sha1:
        expected["catalog"]["meshes"] = on_disk.get("meshes")
    _check_record(root / "dataset.json", expected, "shapes (catalog)")


def write_models(root: Path, catalog: Catalog) -> list[Path]:
    """Write ``dataset.json``, ``categories.json``, ``models/`` and ``models_points/`` (rewriting only the files that
    are missing or differ from what the catalog gives).

    Returns:
        The model files of an existing dataset that were missing, broken or edited and were written again
        (``models/*.ply``, ``models_points/*.npy``); none for a new dataset.

    Raises:
        DatasetError: if ``root`` already holds a dataset built from another catalog.
    """
    existed = (root / "dataset.json").exists()
    if existed:
        _check_catalog(root, catalog)
    else:  # first, so that an interrupted run's models are never taken for another catalog's
        write_json(root / "dataset.json", _catalog_record(catalog))
    categories, models_info, rewritten = {}, {}, []
    for obj_id, instance in enumerate(catalog_instances(catalog), start=1):
        categories[str(obj_id)] = {
            "instance_id": instance.instance_id,
            "category": instance.category,
            "class_id": instance.class_id,
            "symmetric": bool(instance.symmetric),
            "split": catalog.split_of(instance.instance_id),
        }
        models_info[str(obj_id)] = _model_info(instance)
        ply, mesh = root / "models" / f"obj_{obj_id:06d}.ply", _ply_bytes(instance)
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(instance.points, np.float32))
        points, samples = root / "models_points" / f"obj_{obj_id:06d}.npy", buffer.getvalue()
        for path, content in ((ply, mesh), (points, samples)):
            if not path.is_file() or path.read_bytes() != content:  # a missing, broken or edited model is written again
                write_bytes(path, content)
                rewritten.append(path)
    write_json(root / "models" / "models_info.json", models_info)
    write_json(root / "categories.json", categories)
    return rewritten if existed else []


def cache_dir(root: str | Path) -> Path:
    """A dataset's ``.cache`` folder: ground textures and each mesh's convex parts, made once and safe to delete."""
    return Path(root) / ".cache"


def camera_record(spec: SplitSpec) -> dict[str, float | int]:
    """BOP's dataset-level ``camera.json`` of a split: one pinhole camera for all its frames."""
    K = spec.scene.intrinsics
    return {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": DEPTH_SCALE, "fx": float(K[0, 0]), "fy": float(K[1, 1]),
            "height": spec.scene.height, "width": spec.scene.width}  # fmt: skip


def write_camera(root: Path, spec: SplitSpec) -> Path:
    """Write ``camera.json`` (BOP) unless the dataset has one for another camera; then the split's goes to
    ``camera_<split>.json`` (every frame's own camera is in its scene's ``scene_camera.json`` in any case)."""
    record = camera_record(spec)
    path = root / "camera.json"
    if path.exists() and _read_or_none(path) not in (None, record):  # a broken one is rewritten
        path = root / f"camera_{spec.split}.json"
    write_json(path, record)
    return path


def bop_toolkit_params(root: str | Path) -> dict[str, Any]:
    """What bop_toolkit's ``dataset_params.py`` must know of a caret dataset to run its scripts on it (it keeps
    these per dataset name in code): the object ids, the symmetric ones (evaluated with ADI), the image size and
    each split's scene ids. docs/dataset.md shows where each goes.

    Returns:
        ``{"obj_ids": [...], "symmetric_obj_ids": [...], "im_size": (W, H), "scene_ids": {split: [...]},
        "rgb_ext": ".jpg"}``.
    """
    root = Path(root)
    categories = read_json(root / "categories.json")
    camera = read_json(root / "camera.json")
    splits = sorted(p.parent.name for p in root.glob("*/split.json"))
    return {
        "obj_ids": sorted(int(k) for k in categories),
        "symmetric_obj_ids": sorted(int(k) for k, c in categories.items() if c["symmetric"]),
        "im_size": (camera["width"], camera["height"]),
        "scene_ids": {
            split: sorted(int(d.name) for d in (root / split).iterdir() if d.is_dir() and d.name.isdigit())
            for split in splits
        },
        "rgb_ext": ".jpg",
    }


def _read_or_none(path: Path) -> Any:
    try:
        return read_json(path)
    except ValueError:
        return None


def obj_ids_by_instance(catalog: Catalog) -> dict[str, int]:
    """``instance_id -> obj_id`` (1-based, in :func:`catalog_instances` order)."""
    return {instance.instance_id: obj_id for obj_id, instance in enumerate(catalog_instances(catalog), start=1)}


# ---------------------------------------------------------------------------------------------
# Writing frames
# ---------------------------------------------------------------------------------------------


def frame_location(k: int, frames_per_scene: int) -> tuple[int, int]:
    """``(scene, image)`` numbers of frame ``k``."""
    return divmod(int(k), int(frames_per_scene))


RGB_JPEG_QUALITY = 95
"""RGB frames are JPEG, as BOP's own PBR training sets: decoding is 3-4x faster than PNG, which is most
of the cost of reading a training sample. Depth and masks stay lossless PNG."""


def _encode(array: np.ndarray, ext: str) -> bytes:
    # PNG level 1: masks decode ~2x faster than at the default level and are barely larger.
    params = [cv2.IMWRITE_JPEG_QUALITY, RGB_JPEG_QUALITY] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buffer = cv2.imencode(ext, array, params)
    if not ok:
        raise RuntimeError(f"{ext} encoding failed")
    return buffer.tobytes()


def _png(array: np.ndarray) -> bytes:
    return _encode(array, ".png")


def _pose_record(T_cam_obj: np.ndarray) -> dict[str, list[float]]:
    """BOP's ``cam_R_m2c`` (row-major 9) and ``cam_t_m2c`` (millimetres)."""
    return {"cam_R_m2c": T_cam_obj[:3, :3].ravel().tolist(), "cam_t_m2c": (T_cam_obj[:3, 3] * 1000.0).tolist()}


def frame_record(frame: Frame, obj_ids: dict[str, int]) -> dict[str, Any]:
    """The JSON record of one frame: BOP's per-image entries of scene_gt, scene_camera and scene_gt_info."""
    return {
        "camera": {
            "cam_K": frame.K.ravel().tolist(),
            "depth_scale": DEPTH_SCALE,
            "cam_R_w2c": frame.T_cam_world[:3, :3].ravel().tolist(),
            "cam_t_w2c": (frame.T_cam_world[:3, 3] * 1000.0).tolist(),
        },
        "gt": [{"obj_id": obj_ids[o.instance_id], **_pose_record(o.T_cam_obj)} for o in frame.objects],
        "gt_info": [
            {
                "bbox_obj": o.bbox_obj,
                "bbox_visib": o.bbox_visib,
                "px_count_all": o.px_count_all,
                "px_count_valid": o.px_count_valid,
                "px_count_visib": o.px_count_visib,
                "visib_fract": o.visib_fract,
            }
            for o in frame.objects
        ],
        "caret": {"instance_ids": [o.instance_id for o in frame.objects], **frame.info},
    }


def write_frame(split_dir: Path, k: int, frame: Frame, obj_ids: dict[str, int], frames_per_scene: int) -> None:
    """Write frame ``k``'s images, masks and finally its ``frame_gt`` record, each atomically."""
    scene, im = frame_location(k, frames_per_scene)
    d = split_dir / f"{scene:06d}"
    depth = np.round(frame.depth * 1000.0 / DEPTH_SCALE).clip(0, 65535).astype(np.uint16)
    files = {
        f"rgb/{im:06d}.jpg": _encode(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), ".jpg"),
        f"depth/{im:06d}.png": _png(depth),
        **{f"mask/{im:06d}_{gt:06d}.png": _png((o.mask * 255).astype(np.uint8)) for gt, o in enumerate(frame.objects)},
        **{
            f"mask_visib/{im:06d}_{gt:06d}.png": _png(((frame.instance_mask == gt) * 255).astype(np.uint8))
            for gt in range(len(frame.objects))
        },
        f"segmentation/{im:06d}.png": _png((frame.instance_mask.astype(np.int32) + 1).astype(np.uint8)),
    }
    for name, data in files.items():
        write_bytes(d / name, data)
    record = frame_record(frame, obj_ids)
    record["caret"]["sha1"] = {
        name: hashlib.sha1(data).hexdigest() for name, data in files.items()
    }  # what --repair checks
    write_json(d / "frame_gt" / f"{im:06d}.json", record)


def _frame_done(split_dir: Path, k: int, frames_per_scene: int) -> bool:
    scene, im = frame_location(k, frames_per_scene)
    return (split_dir / f"{scene:06d}" / "frame_gt" / f"{im:06d}.json").exists()


def _scene_files(scene_dir: Path) -> dict[str, dict]:
    """A scene folder's BOP JSON files (``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``) as its
    ``frame_gt`` records say they must read."""
    records = {int(p.stem): read_json(p) for p in sorted((scene_dir / "frame_gt").glob("*.json"))}
    return {name: {str(im): r[key] for im, r in records.items()}
            for name, key in (("scene_gt.json", "gt"), ("scene_camera.json", "camera"), ("scene_gt_info.json", "gt_info"))}  # fmt: skip


def assemble_scene(scene_dir: Path) -> int:
    """Write a scene folder's BOP JSON files from its ``frame_gt`` records; returns the number of frames."""
    files = _scene_files(scene_dir)
    for name, content in files.items():
        write_json(scene_dir / name, content)
    return len(files["scene_gt.json"])


def stale_scene_files(root: str | Path, split: str) -> list[Path]:
    """The scene JSON files of a split that disagree with the ``frame_gt`` records they are assembled from
    (edited, truncated, missing, or listing other frames); :func:`generate` reassembles them."""
    stale = []
    for scene_dir in sorted(p.parent for p in (Path(root) / split).glob("*/frame_gt")):
        try:
            expected = _scene_files(scene_dir)
        except (ValueError, KeyError, TypeError, OSError):  # a broken record: broken_frames() finds its frame
            continue
        for name, content in expected.items():
            try:
                same = read_json(scene_dir / name) == json.loads(json.dumps(content))
            except (ValueError, OSError):
                same = False
            if not same:
                stale.append(scene_dir / name)
    return stale


def _remove_stray_temporaries(split_dir: Path, older_than_s: float = 600.0) -> int:
    """Delete temporary files left by an interrupted run; returns how many.

    Only those older than ``older_than_s``: another run writing the same split (a second machine on shared
    storage) holds its temporaries for milliseconds, and must not lose them.
    """
    now = time.time()
    stray = [p for p in split_dir.rglob(".*.tmp") if now - p.stat().st_mtime > older_than_s]
    for path in stray:
        path.unlink(missing_ok=True)
    return len(stray)


@dataclass
class _WorkerState:
    spec: SplitSpec
    split_dir: Path
    pool: dict[str, list[Instance]]
    distractors: list[Path]
    obj_ids: dict[str, int]
    renderer: SceneRenderer


_STATE: _WorkerState | None = None


def _init_worker(root: str, spec_record: dict, catalog_record: dict) -> None:
    """Per-process set-up: the catalog's instances, the distractor list and a pybullet client."""
    global _STATE
    spec = SplitSpec.from_json(spec_record)
    catalog = Catalog(**catalog_record)
    pool = {c: catalog.instances(spec.instances, c) for c in CATEGORIES}
    _STATE = _WorkerState(
        spec,
        Path(root) / spec.split,
        pool,
        distractor_paths(),
        obj_ids_by_instance(catalog),
        SceneRenderer(spec.scene, cache_dir=cache_dir(root)),
    )


def _init_pool_worker(*args) -> None:
    torch.set_num_threads(1)  # a rendering process needs no torch threads (and forked ones must not share)
    _init_worker(*args)


def render_frame_k(state: _WorkerState, k: int) -> Frame:
    """Frame ``k`` of a split: its contents and every random draw come from ``default_rng([seed, k])``."""
    rng = np.random.default_rng([state.spec.seed, int(k)])
    instances, distractors = choose_scene(rng, state.pool, state.distractors, state.spec.scene)
    try:
        return state.renderer.render(instances, distractors, rng)
    except SceneError as err:
        raise SceneError(f"{state.split_dir.name}, frame {k} (seed {state.spec.seed}): {err}") from err


def _generate_one(k: int) -> tuple[int, int]:
    """Worker job: render and write frame ``k``; returns ``(k, number of annotated objects)``."""
    state = _STATE
    frame = render_frame_k(state, k)
    write_frame(state.split_dir, k, frame, state.obj_ids, state.spec.frames_per_scene)
    return k, len(frame.objects)


@dataclass
class GenerateReport:
    """What :func:`generate` did."""

    written: int
    skipped: int
    seconds: float
    split_dir: Path
    restarts: int = 0  # times the watchdog replaced stalled workers
    models_rewritten: list[Path] = field(default_factory=list)  # broken or edited model files written again

    @property
    def frames_per_second(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else float("nan")


def generate(
    root: str | Path,
    spec: SplitSpec,
    num_frames: int,
    *,
    catalog: Catalog | None = None,
    workers: int = 1,
    start: int = 0,
    progress: bool = True,
    frame_timeout: float = 300.0,
) -> GenerateReport:
    """Write frames ``start .. num_frames - 1`` of a split (those not written yet) and assemble the BOP files.

    Args:
        root: dataset folder (created if needed).
        spec: the split's settings; must match those of frames already written there.
        num_frames: end of the frame range (exclusive).
        catalog: the shapes (default: :func:`caret.shapes.build_catalog`'s defaults).
        workers: processes rendering in parallel (1: in this process).
        start: first frame of the range, so that machines can share one dataset by disjoint ranges.
        progress: show a progress bar.
        frame_timeout: with several workers, seconds without any finished frame after which the workers are
            replaced and the missing frames rendered again (a frame takes well under a second; one stalled
            worker for minutes in a 6000-frame run).

    Returns:
        A :class:`GenerateReport`.

    Raises:
        DatasetError: if ``root`` holds a dataset with other settings.
    """
    root = Path(root)
    if not frame_timeout > 0:
        raise ValueError(f"frame_timeout must be > 0 seconds, got {frame_timeout}")
    catalog = catalog or build_catalog()
    if not catalog.instances(spec.instances):
        where = (
            f'the manifest of {catalog.meshes} names no mesh with "split": "{spec.instances}"'
            if catalog.meshes
            else f"the catalog has no {spec.instances!r} instances"
        )
        raise DatasetError(
            f"{where}: nothing to render in split {spec.split!r}; give those shapes, or another --instances"
        )
    check_existing(root, spec, catalog)  # before anything is written
    split_dir = root / spec.split
    models_rewritten = write_models(root, catalog)
    if not (split_dir / "split.json").exists():  # an existing one was compared by check_existing
        write_json(split_dir / "split.json", spec.to_json())
    write_camera(root, spec)
    _remove_stray_temporaries(split_dir)
    todo = [k for k in range(start, num_frames) if not _frame_done(split_dir, k, spec.frames_per_scene)]
    began = time.perf_counter()
    restarts = 0
    init_args = (str(root), spec.to_json(), dataclasses.asdict(catalog))
    bar = tqdm(total=len(todo), desc=f"generate {spec.split}", unit="frame", disable=not progress)
    if not todo:
        pass
    elif workers <= 1:
        _init_worker(*init_args)
        try:
            for k in todo:
                _generate_one(k)
                bar.update()
        finally:
            _STATE.renderer.close()
    else:
        restarts = _render_in_pool(workers, init_args, todo, bar, split_dir, spec.frames_per_scene, frame_timeout)
    bar.close()
    seconds = time.perf_counter() - began
    scenes = sorted({frame_location(k, spec.frames_per_scene)[0] for k in range(start, num_frames)})
    for scene in scenes:
        if (split_dir / f"{scene:06d}" / "frame_gt").exists():
            assemble_scene(split_dir / f"{scene:06d}")
    return GenerateReport(len(todo), num_frames - start - len(todo), seconds, split_dir, restarts, models_rewritten)


def _render_in_pool(
    workers: int, init_args: tuple, todo: list[int], bar, split_dir: Path, frames_per_scene: int, timeout: float
) -> int:
    """Render frames ``todo`` in a pool of ``workers`` processes, with a watchdog: when no frame has come back for
    ``timeout`` seconds (a worker stalled), the pool is terminated and a fresh one renders the frames still
    missing. A frame depends only on ``(seed, k)``, so a retried frame has the same bytes. Returns the number of
    restarts.

    Raises:
        DatasetError: when :data:`_MAX_IDLE_POOLS` fresh pools in a row finish no frame (those frames would stall
            every pool).
    """
    # fork (where the OS has it) lets workers inherit the shapes already built here for write_models;
    # workers use numpy, OpenCV and pybullet only, never torch, so forking after importing torch is safe.
    context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
    restarts, idle, remaining = 0, 0, list(todo)
    while remaining:
        counted = 0
        # maxtasksperchild restarts workers now and then: pybullet leaks a little memory per reset.
        with context.Pool(workers, initializer=_init_pool_worker, initargs=init_args, maxtasksperchild=2000) as pool:
            results = pool.imap_unordered(_generate_one, remaining, chunksize=1)
            try:
                for _ in remaining:
                    results.next(timeout=timeout)
                    bar.update()
                    counted += 1
                return restarts
            except multiprocessing.TimeoutError:
                pool.terminate()
        left = [k for k in remaining if not _frame_done(split_dir, k, frames_per_scene)]
        bar.update(len(remaining) - len(left) - counted)  # frames that finished while the pool was stopped
        idle = idle + 1 if len(left) == len(remaining) else 0
        if idle >= _MAX_IDLE_POOLS:
            raise DatasetError(f"frames {left[:10]} stalled {idle} fresh pools of workers in a row ({timeout:.0f} s each); "
                               "render one alone to see why: generate ... --start K --scenes K+1 --workers 1")  # fmt: skip
        restarts += 1
        remaining = left
        bar.write(
            f"generate: no frame finished for {timeout:.0f} s; restarted the workers for the {len(left)} frame(s) left"
        )
    return restarts


_MAX_IDLE_POOLS = 2


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


@dataclass
class FrameAnnotation:
    """One annotated object of a stored frame (object frame = the mesh's authoring frame)."""

    obj_id: int
    T_cam_obj: np.ndarray  # (4, 4) float64, metres
    visib_fract: float
    bbox_visib: list[int]


@dataclass
class ModelInfo:
    """What the reader knows of one object model."""

    obj_id: int
    instance_id: str
    category: str
    class_id: int
    symmetric: bool
    diameter: float  # metres
    points: np.ndarray  # (P, 3) float32, metres, object frame
    symmetry_axis: np.ndarray = field(
        default_factory=lambda: np.array([0.0, 0.0, 1.0], np.float32)
    )  # (3,) unit, object frame


_END_MARKS = {".jpg": b"\xff\xd9", ".png": b"IEND\xaeB`\x82"}


def _decode(path: Path, flags: int) -> np.ndarray | None:
    """Decode an image file; ``None`` if it is missing, or truncated (checked by its end marker, since
    decoders return a partial image for a JPEG cut short)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if not data.endswith(_END_MARKS.get(path.suffix, b"")):
        return None
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def _read_image(path: Path, flags: int) -> np.ndarray:
    image = _decode(path, flags)
    if image is None:
        raise DatasetError(
            f"{path} is missing or unreadable (truncated?). Repair the dataset with the same generate command "
            "plus --repair: it re-renders every frame with a broken file."
        )
    return image


class FrameStore:
    """Read access to one split of a dataset written by :func:`generate`.

    Args:
        root: dataset folder.
        split: split folder name.
        expect: optional ``{"scene": {...}, "seed": ...}`` (a partial split.json): raise if the split was
            written with other settings.

    Raises:
        DatasetError: for a missing folder, a missing or broken settings file, or unfinished scenes.
    """

    def __init__(self, root: str | Path, split: str, expect: dict | None = None):
        self.root = Path(root)
        self.split_dir = self.root / split
        if not (self.root / "dataset.json").exists():
            if (self.root / "split.json").exists():
                raise DatasetError(
                    f"{self.root} is a split folder of a dataset, not the dataset: give its parent, {self.root.parent}"
                )
            raise DatasetError(
                f"{self.root} is not a caret dataset (no dataset.json): check the path, or create it with "
                f"`python -m caret generate --out {self.root} --split {split}`"
            )
        if not (self.split_dir / "split.json").exists():
            present = sorted(p.parent.name for p in self.root.glob("*/split.json"))
            raise DatasetError(f"{self.root} has no split {split!r} (it has {present or 'none'}); generate it first")
        version = read_json(self.root / "dataset.json").get("format_version")
        if version not in READABLE_VERSIONS:
            raise DatasetError(
                f"{self.root} has format version {version}, this caret reads {READABLE_VERSIONS}: regenerate it"
            )
        self.spec = SplitSpec.from_json(read_json(self.split_dir / "split.json"))
        if expect:
            differences = _describe_mismatch(self.spec.to_json(), json.loads(json.dumps(expect)), partial=True)
            if differences:
                raise DatasetError(
                    f"{self.split_dir} was written with other settings than expected:\n  " + "\n  ".join(differences)
                )
        self.models = self._read_models()
        self.frames: list[tuple[Path, int, dict, list[FrameAnnotation]]] = []
        for scene_dir in sorted(p for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit()):
            self.frames += self._index_scene(scene_dir)
        if not self.frames:
            raise DatasetError(f"{self.split_dir} holds no frames: run `python -m caret generate` for it")

    def _read_models(self) -> dict[int, ModelInfo]:
        try:
            return self._read_models_unchecked()
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            detail = f"missing key {err}" if isinstance(err, KeyError) else str(err)
            raise DatasetError(f"{self.root}: the model files (categories.json, models/models_info.json) cannot be read "
                               f"({detail}); rerun the generate command, which rewrites them") from None  # fmt: skip

    def _read_models_unchecked(self) -> dict[int, ModelInfo]:
        categories = read_json(self.root / "categories.json")
        info = read_json(self.root / "models" / "models_info.json")
        models = {}
        for key, c in categories.items():
            path = self.root / "models_points" / f"obj_{int(key):06d}.npy"
            try:
                points = np.load(path)
            except (OSError, ValueError) as err:
                raise DatasetError(
                    f"{path} is missing or broken ({err}): rerun generate to rewrite the models"
                ) from None
            symmetries = info[key].get("symmetries_continuous") or [{"axis": [0.0, 0.0, 1.0]}]
            models[int(key)] = ModelInfo(
                int(key), c["instance_id"], c["category"], c["class_id"], c["symmetric"], info[key]["diameter"] / 1000.0, points,
                np.asarray(symmetries[0]["axis"], np.float32),
            )  # fmt: skip
        return models

    def _index_scene(self, scene_dir: Path):
        names = ("scene_gt.json", "scene_camera.json", "scene_gt_info.json")
        missing = [n for n in names if not (scene_dir / n).exists()]
        if missing:
            raise DatasetError(
                f"{scene_dir} is unfinished (no {', '.join(missing)}): rerun the generate command to complete it"
            )
        try:
            gt, camera, info = (read_json(scene_dir / n) for n in names)
        except ValueError as err:
            raise DatasetError(f"{err}; rerunning the generate command reassembles it from frame_gt/") from None
        n_marks = len(list((scene_dir / "frame_gt").glob("*.json")))
        if n_marks != len(gt):
            raise DatasetError(
                f"{scene_dir}: scene_gt.json lists {len(gt)} frames but {n_marks} are written: rerun generate to reassemble it"
            )
        frames, im = [], "?"
        try:
            for im in sorted(gt, key=int):
                _check_camera(camera[im])
                if len(gt[im]) != len(info[im]):
                    raise ValueError(f"{len(gt[im])} poses but {len(info[im])} scene_gt_info entries")
                annotations = [_annotation(g, gi, self.models) for g, gi in zip(gt[im], info[im])]
                frames.append((scene_dir, int(im), camera[im], annotations))
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as err:
            detail = f"missing key {err}" if isinstance(err, KeyError) else str(err)
            raise DatasetError(f"{scene_dir}, frame {im}: bad annotation in the scene's JSON files ({detail}); rerun the generate "
                               "command, which reassembles them from frame_gt/ (if the error stays, delete that frame's "
                               "frame_gt/ record so that it is rendered again)") from None  # fmt: skip
        return frames

    def __len__(self) -> int:
        return len(self.frames)

    def K(self, index: int) -> np.ndarray:
        """(3, 3) float64 intrinsics of frame ``index``."""
        return np.asarray(self.frames[index][2]["cam_K"], np.float64).reshape(3, 3)

    def annotations(self, index: int) -> list[FrameAnnotation]:
        return self.frames[index][3]

    def rgb(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        scene_dir, im, _, _ = self.frames[index]
        return cv2.cvtColor(_read_image(scene_dir / "rgb" / f"{im:06d}.jpg", cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def depth(self, index: int) -> np.ndarray:
        """(H, W) float32 z-depth in metres (0 = no depth)."""
        scene_dir, im, camera, _ = self.frames[index]
        raw = _read_image(scene_dir / "depth" / f"{im:06d}.png", cv2.IMREAD_UNCHANGED)
        return raw.astype(np.float32) * camera["depth_scale"] / 1000.0

    def instance_mask(self, index: int) -> np.ndarray:
        """(H, W) int64: the index of the visible annotated object per pixel, -1 elsewhere."""
        scene_dir, im, _, _ = self.frames[index]
        return _read_image(scene_dir / "segmentation" / f"{im:06d}.png", cv2.IMREAD_UNCHANGED).astype(np.int64) - 1

    def mask_visib(self, index: int, gt: int) -> np.ndarray:
        """(H, W) bool BOP visible mask of annotation ``gt``."""
        scene_dir, im, _, _ = self.frames[index]
        return _read_image(scene_dir / "mask_visib" / f"{im:06d}_{gt:06d}.png", cv2.IMREAD_UNCHANGED) > 0


def _check_camera(record: dict) -> None:
    """``cam_K`` holds 9 finite numbers with positive focal lengths, and ``depth_scale`` is finite and positive."""
    K = np.asarray(record["cam_K"], np.float64)
    if K.shape != (9,) or not np.isfinite(K).all() or K[0] <= 0 or K[4] <= 0:
        raise ValueError(f"cam_K must be 9 finite numbers with positive focal lengths, got {record['cam_K']}")
    scale = float(record["depth_scale"])
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"depth_scale must be a positive number, got {record['depth_scale']}")


def _annotation(gt: dict, info: dict, models: dict) -> FrameAnnotation:
    """One object's annotation, checked: a known ``obj_id``, a finite rigid pose within :data:`MAX_OBJECT_DISTANCE` of
    the camera, a finite visible fraction."""
    if gt["obj_id"] not in models:
        raise ValueError(f"obj_id {gt['obj_id']} is not among the dataset's models")
    T = _pose_from_record(gt)
    R = T[:3, :3]
    if not np.isfinite(T).all() or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"the pose of obj_id {gt['obj_id']} is not a finite rotation and translation")
    if np.linalg.norm(T[:3, 3]) > MAX_OBJECT_DISTANCE:
        raise ValueError(
            f"obj_id {gt['obj_id']} lies {np.linalg.norm(T[:3, 3]):.3g} m from the camera: the physics flung it away "
            "when the frame was made; delete this frame's frame_gt/ record and run generate again to render it anew "
            "(generate drops such bodies again since 2026-12-24)"
        )
    visib, box = float(info["visib_fract"]), [float(x) for x in info["bbox_visib"]]
    if not (0 <= visib <= 1) or len(box) != 4 or not np.isfinite(box).all():
        raise ValueError(
            f"visib_fract {info['visib_fract']} or bbox_visib {info['bbox_visib']} of obj_id {gt['obj_id']} is not valid"
        )
    return FrameAnnotation(gt["obj_id"], T, visib, info["bbox_visib"])


def _pose_from_record(record: dict) -> np.ndarray:
    return make_transform_np(
        np.asarray(record["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(record["cam_t_m2c"], np.float64) / 1000.0
    )


def broken_frames(root: str | Path, split: str) -> list[int]:
    """Frames whose files are missing or damaged; they can be regenerated.

    A frame's ``frame_gt`` record holds the SHA-1 of every file written with it, so any changed byte is found
    (also a JPEG body that still decodes); records of older datasets without them fall back to decoding each
    image.
    """
    split_dir = Path(root) / split
    spec = SplitSpec.from_json(read_json(split_dir / "split.json"))
    broken = []
    for mark in sorted(split_dir.glob("*/frame_gt/*.json")):
        scene_dir, im = mark.parent.parent, int(mark.stem)
        k = int(scene_dir.name) * spec.frames_per_scene + im
        try:
            record = read_json(mark)
            sums = record.get("caret", {}).get("sha1")
            if sums:  # every byte of every file, as written
                if any(
                    hashlib.sha1((scene_dir / name).read_bytes()).hexdigest() != digest for name, digest in sums.items()
                ):
                    broken.append(k)
                continue
            files = [
                scene_dir / "rgb" / f"{im:06d}.jpg",
                scene_dir / "depth" / f"{im:06d}.png",
                scene_dir / "segmentation" / f"{im:06d}.png",
            ]
            files += [scene_dir / "mask_visib" / f"{im:06d}_{gt:06d}.png" for gt in range(len(record["gt"]))]
            if any(_decode(f, cv2.IMREAD_UNCHANGED) is None for f in files):
                broken.append(k)
        except (ValueError, KeyError, TypeError, AttributeError, OSError):
            broken.append(k)
    return broken


def repair(root: str | Path, split: str) -> list[int]:
    """Un-mark broken frames (delete their ``frame_gt`` record) so that the next :func:`generate` rewrites them."""
    split_dir = Path(root) / split
    spec = SplitSpec.from_json(read_json(split_dir / "split.json"))
    broken = broken_frames(root, split)
    for k in broken:
        scene, im = frame_location(k, spec.frames_per_scene)
        (split_dir / f"{scene:06d}" / "frame_gt" / f"{im:06d}.json").unlink(missing_ok=True)
    return broken


# ---------------------------------------------------------------------------------------------
# Training targets
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetSizes:
    """Output sizes of the network's heads (thesis section 4.2.1) and the heatmap's Gaussian width."""

    seg: int = 128
    zmap: int = 64
    heatmap: int = 32
    heatmap_sigma: float = 1.0  # pixels of the heatmap


def resize_labels(labels: torch.Tensor, size: int) -> torch.Tensor:
    """(B, H, W) integer labels -> (B, size, size), sampling the nearest pixel centre."""
    return torch.nn.functional.interpolate(labels[:, None].float(), size=(size, size), mode="nearest-exact")[
        :, 0
    ].long()


def dense_targets(
    instance_mask: torch.Tensor,
    categories: torch.Tensor,
    origins_cam: torch.Tensor,
    K: torch.Tensor,
    num_categories: int = len(CATEGORIES),
    sizes: TargetSizes = TargetSizes(),
) -> dict[str, torch.Tensor]:
    """Segmentation, z-map and origin-heatmap targets for a batch, for given object origins.

    The origin is the point whose pixel the heatmap marks and whose depth the z-map holds: the object
    frame's origin for stored labels, or the *predicted canonical* origin during CaRET training (thesis
    eq. 4.6-4.7), which is why this is a batched torch function usable inside the training step.

    Args:
        instance_mask: (B, H, W) int64, index of the visible object per pixel, -1 elsewhere.
        categories: (B, M) int64 class ids (1..N) of the objects, 0 for padding.
        origins_cam: (B, M, 3) origins in the camera frame, metres.
        K: (B, 3, 3) intrinsics of the (H, W) image.
        num_categories: N.
        sizes: output sizes.

    Returns:
        ``seg`` (B, S, S) int64 class ids; ``zmap`` (B, N, Z, Z) float32 origin depth at the object's
        visible pixels (0 elsewhere); ``zmask`` (B, N, Z, Z) bool where ``zmap`` is defined; ``heatmap``
        (B, N, R, R) float32 Gaussians peaking at exactly 1 on the pixel of each projected origin
        (combined by maximum; an origin outside the image gives none).
    """
    B, H, W = instance_mask.shape
    device = instance_mask.device
    padded_cats = torch.cat(
        (torch.zeros(B, 1, dtype=torch.long, device=device), categories.long()), 1
    )  # index 0: background
    seg = padded_cats.gather(1, (resize_labels(instance_mask, sizes.seg) + 1).flatten(1)).view(B, sizes.seg, sizes.seg)

    small = resize_labels(instance_mask, sizes.zmap) + 1  # (B, Z, Z), 0 = background
    z_per_object = torch.cat((torch.zeros(B, 1, device=device), origins_cam[..., 2].float()), 1)
    z = z_per_object.gather(1, small.flatten(1)).view_as(small)
    cls = padded_cats.gather(1, small.flatten(1)).view_as(small)
    onehot = torch.nn.functional.one_hot(cls, num_categories + 1)[..., 1:].permute(0, 3, 1, 2).bool()  # (B, N, Z, Z)
    zmap = onehot * z[:, None]

    uvw = origins_cam.float() @ K.float().transpose(-1, -2)
    uv = uvw[..., :2] / uvw[..., 2:].clamp_min(1e-6)  # (B, M, 2) image pixels
    scale = torch.tensor([sizes.heatmap / W, sizes.heatmap / H], device=device)
    peak = torch.round((uv + 0.5) * scale - 0.5)  # the heatmap pixel containing the origin
    inside = (peak >= 0).all(-1) & (peak < sizes.heatmap).all(-1) & (uvw[..., 2] > 0) & (categories > 0)
    grid = torch.arange(sizes.heatmap, device=device, dtype=torch.float32)
    gx = torch.exp(-((grid - peak[..., 0:1]) ** 2) / (2 * sizes.heatmap_sigma**2))  # (B, M, R)
    gy = torch.exp(-((grid - peak[..., 1:2]) ** 2) / (2 * sizes.heatmap_sigma**2))
    blobs = gy[..., :, None] * gx[..., None, :] * inside[..., None, None]  # (B, M, R, R)
    owner = torch.nn.functional.one_hot(categories.long(), num_categories + 1)[..., 1:].float()  # (B, M, N)
    heatmap = (blobs[:, :, None] * owner[..., None, None]).amax(1)  # (B, N, R, R)
    return {"seg": seg, "zmap": zmap.float(), "zmask": onehot, "heatmap": heatmap}


# ---------------------------------------------------------------------------------------------
# torch Datasets
# ---------------------------------------------------------------------------------------------


def _to_sample(
    rgb: np.ndarray,
    instance_mask: np.ndarray,
    K: np.ndarray,
    annotations: Sequence[tuple[ModelInfo, np.ndarray, float]],
    max_objects: int,
    sizes: TargetSizes,
) -> dict[str, torch.Tensor]:
    """One training sample from a frame's arrays; annotations are ``(model, T_cam_obj, visib_fract)``."""
    M = max_objects
    P = max((m.points.shape[0] for m, _, _ in annotations), default=1)
    category = torch.zeros(M, dtype=torch.long)
    T = torch.eye(4).repeat(M, 1, 1)
    points = torch.zeros(M, P, 3)
    symmetric = torch.zeros(M, dtype=torch.bool)
    axis = torch.zeros(M, 3)
    axis[:, 2] = 1
    diameter = torch.zeros(M)
    obj_id = torch.zeros(M, dtype=torch.long)
    visib = torch.zeros(M)
    for j, (model, T_cam_obj, visib_fract) in enumerate(annotations[:M]):
        category[j] = model.class_id
        T[j] = torch.as_tensor(T_cam_obj, dtype=torch.float32)
        points[j, : model.points.shape[0]] = torch.from_numpy(model.points)
        symmetric[j] = model.symmetric
        axis[j] = torch.from_numpy(model.symmetry_axis)
        diameter[j] = model.diameter
        obj_id[j] = model.obj_id
        visib[j] = visib_fract
    K_t = torch.as_tensor(K, dtype=torch.float32)
    mask = torch.from_numpy(np.where(instance_mask < M, instance_mask, -1).astype(np.int64))
    targets = (
        {} if sizes is None else dense_targets(mask[None], category[None], T[None, :, :3, 3], K_t[None], sizes=sizes)
    )
    return {
        "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0,
        "K": K_t,
        "valid": category > 0,
        "category": category,
        "T_cam_obj": T,
        "points": points,
        "symmetric": symmetric,
        "symmetry_axis": axis,
        "diameter": diameter,
        "obj_id": obj_id,
        "visib_fract": visib,
        "instance_mask": mask.to(torch.int16),  # compact: DataLoader workers pass every sample through shared memory
        **{k: v[0] for k, v in targets.items()},
    }


class PoseDataset(torch.utils.data.Dataset):
    """Training samples from a stored split: the image, masks, poses, ``K``, the instances' points, and
    the segmentation / z-map / heatmap targets at the network's output sizes (for the object origins).

    Each item is a dict of tensors (objects padded to ``max_objects``; ``valid`` says which are real):
    ``image`` (3, H, W) float32 in [0, 1]; ``K`` (3, 3); ``category`` (M,) class ids; ``T_cam_obj``
    (M, 4, 4); ``points`` (M, P, 3) object-frame surface points, metres; ``symmetry_axis`` (M, 3) (object frame; z
    where there is no symmetry); ``symmetric``, ``diameter``,
    ``obj_id``, ``visib_fract`` (M,); ``instance_mask`` (H, W) int16 (-1 = none); ``seg`` (128, 128); ``zmap``,
    ``zmask`` (N, 64, 64); ``heatmap`` (N, 32, 32). Images are not augmented here: the training step does
    that on whole batches (:mod:`caret.augment`).

    Args:
        root: dataset folder.
        split: split folder name.
        sizes: target sizes; ``None`` leaves out ``seg``, ``zmap``, ``zmask`` and ``heatmap`` (the training
            step builds them itself, for the predicted canonical origin).
        expect: settings the split must have been written with (see :class:`FrameStore`).
    """

    def __init__(
        self, root: str | Path, split: str, sizes: TargetSizes | None = TargetSizes(), expect: dict | None = None
    ):
        self.store = FrameStore(root, split, expect)
        self.sizes = sizes
        self.max_objects = self.store.spec.scene.per_category * len(CATEGORIES)

    def __len__(self) -> int:
        return len(self.store)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        store = self.store
        annotations = [(store.models[a.obj_id], a.T_cam_obj, a.visib_fract) for a in store.annotations(index)]
        return _to_sample(
            store.rgb(index), store.instance_mask(index), store.K(index), annotations, self.max_objects, self.sizes
        )


class MixedDataset(torch.utils.data.Dataset):
    """Stored frames mixed with frames rendered on the fly (thesis section 4.1.2).

    Item ``i`` is a fresh frame with probability ``fresh_fraction``, decided by ``(seed, epoch, i)``;
    fresh frames are drawn with the stored split's settings but from their own stream of seeds, so they
    never repeat a stored frame. Call :meth:`set_epoch` at the start of each epoch for new fresh frames
    (with DataLoader workers, do not use ``persistent_workers=True``: they would keep the epoch they
    started with). Fresh RGB goes through the same JPEG encoding as stored frames, so the two sources do
    not differ systematically. Rendering takes about 0.1-0.2 s a frame: use DataLoader workers, and a small
    fraction on a CPU.

    Args:
        stored: the stored split.
        fresh_fraction: share of items rendered on the fly, in [0, 1].
        seed: seed of the mixing and of the fresh frames.
    """

    def __init__(self, stored: PoseDataset, fresh_fraction: float, seed: int = 0):
        if not 0.0 <= fresh_fraction <= 1.0:
            raise ValueError(f"fresh_fraction must be in [0, 1], got {fresh_fraction}")
        self.stored = stored
        self.fresh_fraction = fresh_fraction
        self.seed = seed
        self.epoch = 0
        self._state: _WorkerState | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_state": None}  # a pybullet client does not travel to worker processes

    def __len__(self) -> int:
        return len(self.stored)

    def is_fresh(self, index: int) -> bool:
        return bool(np.random.default_rng([self.seed, self.epoch, int(index), 1]).random() < self.fresh_fraction)

    def _worker_state(self) -> _WorkerState:
        if self._state is None:  # built lazily, once per DataLoader worker process
            store = self.stored.store
            catalog = Catalog(**read_json(store.root / "dataset.json")["catalog"])
            spec = store.spec
            self._state = _WorkerState(
                spec,
                store.split_dir,
                {c: catalog.instances(spec.instances, c) for c in CATEGORIES},
                distractor_paths(),
                obj_ids_by_instance(catalog),
                SceneRenderer(spec.scene, cache_dir=cache_dir(store.root)),
            )
        return self._state

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not self.is_fresh(index):
            return self.stored[index]
        state = self._worker_state()
        rng = np.random.default_rng([self.seed, self.epoch, int(index), 2])
        instances, distractors = choose_scene(rng, state.pool, state.distractors, state.spec.scene)
        frame = state.renderer.render(instances, distractors, rng)
        models = self.stored.store.models
        annotations = [(models[state.obj_ids[o.instance_id]], o.T_cam_obj, o.visib_fract) for o in frame.objects]
        rgb = cv2.cvtColor(
            cv2.imdecode(
                np.frombuffer(_encode(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), ".jpg"), np.uint8), cv2.IMREAD_COLOR
            ),
            cv2.COLOR_BGR2RGB,
        )
        return _to_sample(
            rgb, frame.instance_mask.astype(np.int64), frame.K, annotations, self.stored.max_objects, self.stored.sizes
        )
