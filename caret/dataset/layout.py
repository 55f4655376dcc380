"""The dataset folder's layout in the BOP format: the split settings, the models, the camera, the checks.

The folder's files are listed in :mod:`caret.dataset`; this module names them, writes the files beside the
splits (models, camera, categories) and checks a folder against the settings of the split asked for.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caret.errors import CaretError
from caret.io import read_json, write_bytes, write_json
from caret.scenes import SceneConfig
from caret.shapes import CATEGORIES, Catalog, Instance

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


def describe_mismatch(found: dict, expected: dict, prefix: str = "", partial: bool = False) -> list[str]:
    """Keys whose values differ between two nested records, as ``key: found != expected`` lines.

    With ``partial``, only the keys of ``expected`` are compared (at every level).
    """
    lines = []
    for key in sorted(set(expected) if partial else set(found) | set(expected)):
        a, b = found.get(key), expected.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            lines += describe_mismatch(a, b, f"{prefix}{key}.", partial)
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
    differences = describe_mismatch(found, expected)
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


def frame_location(k: int, frames_per_scene: int) -> tuple[int, int]:
    """``(scene, image)`` numbers of frame ``k``."""
    return divmod(int(k), int(frames_per_scene))
