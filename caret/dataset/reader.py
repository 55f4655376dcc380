"""Reading a split: :class:`FrameStore` (images, masks, depth and annotations of a frame), with clear errors
for missing or damaged files; :func:`broken_frames` and :func:`repair` find and un-mark damaged frames.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from caret.dataset.layout import (
    MAX_OBJECT_DISTANCE,
    READABLE_VERSIONS,
    DatasetError,
    SplitSpec,
    describe_mismatch,
    frame_location,
)
from caret.geometry import make_transform_np
from caret.io import read_json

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
            differences = describe_mismatch(self.spec.to_json(), json.loads(json.dumps(expect)), partial=True)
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
