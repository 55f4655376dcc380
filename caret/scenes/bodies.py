"""Rigid bodies for pybullet: each mesh split into convex parts (cached per mesh), masses, heights above the ground."""

from __future__ import annotations

import hashlib
import io
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from caret.geometry import apply_transform_np
from caret.io import write_bytes
from caret.shapes import Instance, MeshError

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


COLLISION_MARGIN = 2e-4  # metres; pybullet's default (1 mm) left every object resting 1 mm above its support
ROLLING_FRICTION = 5e-3  # without it 13 of 16 bottles dropped alone were still rolling when the settling ended, and 64% of piles hit settle_steps
_DENSITY = 400.0  # kg / m^3, plastic-ish objects with hollow bodies
_MIN_PART_FRACTION = 0.03  # parts below this share of the volume get no link of their own


_BODY_PARTS: dict[tuple[str, str], _BodyParts] = {}  # (instance id, _mesh_digest) -> parts

BODY_CACHE_VERSION = 1
"""Part of the cached convex parts' file names: bump it whenever :func:`_split_into_convex_parts` changes."""


def body_parts(instance: Instance, cache_dir: Path | None = None) -> _BodyParts:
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
def silenced_stdout():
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
