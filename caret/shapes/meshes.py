"""Real meshes (DeepCPD, ShapeNet, YCB, ...) from a folder with a small manifest: :func:`load_mesh_folder`."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from caret.shapes.core import (
    CATEGORIES,
    DIAMETER_RANGE,
    MAX_FACES,
    MIN_SURFACE_SAMPLES,
    SAMPLES_PER_POINT,
    SPLITS,
    Instance,
    MeshError,
    diameter_of,
    farthest_point_sampling,
    readonly_array,
)

MANIFEST = "manifest.json"
"""The manifest's file name inside a mesh folder."""


def _manifest_entries(folder: Path) -> list[dict[str, Any]]:
    if not folder.is_dir():
        raise MeshError(f"{folder}: no such folder; pass the folder that holds the meshes and {MANIFEST}")
    path = folder / MANIFEST
    if not path.is_file():
        raise MeshError(
            f"{path}: missing manifest; write a JSON list such as "
            '[{"file": "drill_a.obj", "category": "drill", "symmetric": false, "scale": 0.001}]'
        )
    try:
        entries = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MeshError(f"{path}: not valid JSON ({err}); fix the manifest") from err
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise MeshError(f"{path}: the manifest must be a JSON list of objects, one per mesh")
    for k, entry in enumerate(entries):
        for key in ("file", "category"):
            if key not in entry:
                raise MeshError(f"{path}: entry {k} has no {key!r}; every entry needs 'file' and 'category'")
    return entries


def _load_one(folder: Path, entry: Mapping[str, Any], max_faces: int) -> trimesh.Trimesh:
    path = folder / str(entry["file"])
    category = entry["category"]
    if category not in CATEGORIES:
        raise MeshError(f"{path}: unknown category {category!r} in {MANIFEST}; use one of {CATEGORIES}")
    if not path.is_file():
        raise MeshError(f"{path}: file not found; fix 'file' in {MANIFEST} (relative to {folder})")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many kinds for corrupt files
        raise MeshError(
            f"{path}: unreadable mesh ({type(err).__name__}: {err}); re-export it as OBJ, PLY, STL or GLB"
        ) from err
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshError(f"{path}: unreadable mesh (trimesh found no triangles); re-export it as OBJ, PLY, STL or GLB")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"{path}: empty mesh (no faces); check the export")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise MeshError(f"{path}: {bad} vertices are NaN or infinite; repair the mesh (e.g. in Blender or MeshLab)")
    scale = entry.get("scale", 1.0)
    if not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise MeshError(f"{path}: 'scale' must be a positive number (metres per file unit), got {scale!r}")
    mesh = trimesh.Trimesh(vertices * float(scale), np.asarray(mesh.faces), process=True)
    if len(mesh.faces) == 0:
        raise MeshError(f"{path}: empty mesh (all faces degenerate); check the export")
    diameter = diameter_of(mesh.vertices)
    lo, hi = DIAMETER_RANGE
    if not lo <= diameter <= hi:
        hint = ""
        for unit, factor in (("millimetres", 0.001), ("centimetres", 0.01), ("inches", 0.0254)):
            if lo <= diameter * factor <= hi:
                hint = f' (if the file is in {unit}, "scale": {factor})'
                break
        raise MeshError(
            f"{path}: absurd size, diameter {diameter:.4g} m after scale {scale} (expected {lo}-{hi} m); "
            f'set "scale" in {MANIFEST} to convert the file\'s unit to metres{hint}'
        )
    if len(mesh.faces) > max_faces:
        try:
            mesh = mesh.simplify_quadric_decimation(face_count=max_faces)
        except (ImportError, ModuleNotFoundError) as err:
            warnings.warn(
                f"{path}: {len(mesh.faces)} faces exceed {max_faces} and cannot be simplified ({err}); kept as is, "
                "scenes will render slowly (pip install fast-simplification, or decimate it in MeshLab)",
                stacklevel=3,
            )
    return mesh


def load_mesh_folder(
    folder: str | Path, *, num_points: int = 1024, max_faces: int = MAX_FACES, seed: int = 0
) -> list[Instance]:
    """Real meshes (OBJ / PLY / STL / GLB) listed in ``folder/manifest.json``, as instances.

    The manifest is a JSON list with one object per mesh::

        [{"file": "bottle_a.ply", "category": "bottle", "symmetric": true,
          "symmetry_axis": [0, 0, 1], "scale": 0.001, "split": "train"}]

    ``file`` is relative to ``folder``; ``symmetric`` defaults to ``False``; ``symmetry_axis`` (object frame)
    defaults to z for a symmetric mesh and passes through the object origin; ``scale`` (metres per file unit)
    defaults to 1; ``split`` (``train`` / ``val`` / ``test``, default ``train``) is read by
    :func:`build_catalog` (``meshes=``), which makes datasets of them. The object frame is the file's own;
    ``T_design_obj`` is ``None``.

    Args:
        folder: the folder.
        num_points: ``P``, farthest-point surface samples per instance.
        max_faces: meshes with more faces are simplified (needs ``fast_simplification``; otherwise a warning).
        seed: seed of the surface sampling.

    Returns:
        The instances, in manifest order, ids ``"real_<file stem>"`` (made unique with a suffix).

    Raises:
        MeshError: for a missing folder, manifest or file, invalid JSON, an unknown category, an unreadable
            or empty mesh, NaN / infinite vertices, or an absurd size (diameter outside
            :data:`DIAMETER_RANGE`): the message names the file and what to do.
    """
    folder = Path(folder)
    out: list[Instance] = []
    seen: set[str] = set()
    for k, entry in enumerate(_manifest_entries(folder)):
        mesh = _load_one(folder, entry, max_faces)
        stem = Path(str(entry["file"])).stem
        instance_id, n = f"real_{stem}", 1
        while instance_id in seen:
            n += 1
            instance_id = f"real_{stem}_{n}"
        seen.add(instance_id)
        symmetric = bool(entry.get("symmetric", False))
        axis = None
        if symmetric:
            axis = np.asarray(entry.get("symmetry_axis", [0.0, 0.0, 1.0]), dtype=np.float64)
            if axis.shape != (3,) or not np.isfinite(axis).all() or np.linalg.norm(axis) < 1e-9:
                raise MeshError(
                    f"{folder / str(entry['file'])}: 'symmetry_axis' must be a non-zero [x, y, z], got {entry['symmetry_axis']!r}"
                )
            axis = readonly_array(axis / np.linalg.norm(axis))
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), k]))
        samples = np.asarray(
            trimesh.sample.sample_surface(mesh, max(MIN_SURFACE_SAMPLES, SAMPLES_PER_POINT * num_points), seed=rng)[0]
        )
        points = samples[farthest_point_sampling(samples, min(num_points, len(samples)))].astype(np.float32)
        out.append(
            Instance(
                category=str(entry["category"]),
                instance_id=instance_id,
                mesh=mesh,
                symmetric=symmetric,
                symmetry_axis=axis,
                diameter=diameter_of(mesh.vertices),
                points=readonly_array(points),
                T_design_obj=None,
                symmetry_offset=readonly_array(np.zeros(3)) if symmetric else None,
                params={"source": str(folder / str(entry["file"])), "scale": float(entry.get("scale", 1.0))},
            )
        )
    return out


def mesh_folder_sha1(folder: str | Path) -> str:
    """SHA-1 of a mesh folder's manifest and of every file it lists (in manifest order)."""
    folder = Path(folder)
    entries = _manifest_entries(folder)  # a MeshError for a missing or broken manifest
    digest = hashlib.sha1((folder / MANIFEST).read_bytes())
    for entry in entries:
        path = folder / str(entry["file"])
        digest.update(path.read_bytes() if path.is_file() else b"missing")
    return digest.hexdigest()


@functools.lru_cache(maxsize=8)
def mesh_folder_instances(folder: str, sha1: str, num_points: int, seed: int) -> tuple[tuple[Instance, str], ...]:
    """The instances of a mesh folder with the split each manifest entry names (memoised per fingerprint).

    Raises:
        MeshError: as :func:`load_mesh_folder`; an entry's ``"split"`` that is not one of :data:`SPLITS`; or
            files that changed since the catalog was made (``sha1``).
    """
    if sha1 and mesh_folder_sha1(folder) != sha1:
        raise MeshError(f"{folder}: the meshes or their manifest changed since this dataset was made; "
                        "generate a new dataset from them (or restore the files)")  # fmt: skip
    entries = _manifest_entries(Path(folder))
    splits = [str(entry.get("split", "train")) for entry in entries]
    for entry, split in zip(entries, splits):
        if split not in SPLITS:
            raise MeshError(
                f"{Path(folder) / MANIFEST}: {entry['file']}: 'split' must be one of {SPLITS}, got {split!r}"
            )
    return tuple(zip(load_mesh_folder(folder, num_points=num_points, seed=seed), splits))
