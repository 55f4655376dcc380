"""Writing frames: one frame's files, atomically; a split's frames in parallel workers, resumable (:func:`generate`).

Frame ``k`` depends only on ``(seed, k)``; a frame counts as written once its ``frame_gt`` record exists.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from caret.dataset.layout import (
    DEPTH_SCALE,
    DatasetError,
    SplitSpec,
    cache_dir,
    check_existing,
    frame_location,
    obj_ids_by_instance,
    write_camera,
    write_models,
)
from caret.io import read_json, write_bytes, write_json
from caret.scenes import Frame, SceneError, SceneRenderer, choose_scene
from caret.shapes import CATEGORIES, Catalog, Instance, build_catalog, distractor_paths

RGB_JPEG_QUALITY = 95
"""RGB frames are JPEG, as BOP's own PBR training sets: decoding is 3-4x faster than PNG, which is most
of the cost of reading a training sample. Depth and masks stay lossless PNG."""


def encode_image(array: np.ndarray, ext: str) -> bytes:
    """The bytes of an ``(H, W[, 3])`` uint8 / uint16 image (BGR) as ``ext``: ``".jpg"`` or ``".png"`` (lossless)."""
    # PNG level 1: masks decode ~2x faster than at the default level and are barely larger.
    params = [cv2.IMWRITE_JPEG_QUALITY, RGB_JPEG_QUALITY] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buffer = cv2.imencode(ext, array, params)
    if not ok:
        raise RuntimeError(f"{ext} encoding failed")
    return buffer.tobytes()


def _png(array: np.ndarray) -> bytes:
    return encode_image(array, ".png")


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
        f"rgb/{im:06d}.jpg": encode_image(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), ".jpg"),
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
class WorkerState:
    """What a rendering process holds for one split: its settings, instances, distractors and pybullet client."""

    spec: SplitSpec
    split_dir: Path
    pool: dict[str, list[Instance]]
    distractors: list[Path]
    obj_ids: dict[str, int]
    renderer: SceneRenderer


_STATE: WorkerState | None = None


def _init_worker(root: str, spec_record: dict, catalog_record: dict) -> None:
    """Per-process set-up: the catalog's instances, the distractor list and a pybullet client."""
    global _STATE
    spec = SplitSpec.from_json(spec_record)
    catalog = Catalog(**catalog_record)
    pool = {c: catalog.instances(spec.instances, c) for c in CATEGORIES}
    _STATE = WorkerState(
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


def render_frame_k(state: WorkerState, k: int) -> Frame:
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
