"""The categories, the :class:`Instance` record, and what every shape source shares (sampling, diameters, checks)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from caret.errors import CaretError
from caret.geometry import apply_transform_np

CATEGORIES: tuple[str, ...] = ("drill", "bottle", "camera", "sprayer")
"""The four categories, in class-id order: ``class_id = CATEGORIES.index(name) + 1`` (0 is background)."""

FRAMES: tuple[str, ...] = ("prealigned", "permuted", "scattered")
"""How the authoring axes are drawn (see the module docstring)."""

ORIGINS: tuple[str, ...] = ("base", "bbox", "centroid")
"""Authoring origins: the centre of the bounding box's bottom face, the bounding-box centre, the
area-weighted surface centroid (all in the design frame)."""

SPLITS: tuple[str, ...] = ("train", "val", "test")

MAX_FACES = 5000
"""Face budget per instance: scenes render fast only with small meshes."""

DIAMETER_RANGE = (0.01, 2.0)
"""Diameters (metres) that :func:`load_mesh_folder` accepts; outside it the mesh's unit is likely wrong."""

SAMPLES_PER_POINT = 8
"""Surface samples drawn per farthest-point sample kept (``Instance.points``)."""
MIN_SURFACE_SAMPLES = 4096
"""The fewest surface samples the farthest points are chosen from."""


class MeshError(CaretError, ValueError):
    """A mesh (or its manifest entry) that cannot be used; the message names the file, the problem and a fix."""


@dataclass(frozen=True, eq=False)
class Instance:
    """One object instance: its mesh in its authoring frame, and what is known about it.

    Instances are memoised and shared (:func:`make_instance`): treat ``mesh`` and the arrays as read-only
    and ``mesh.copy()`` before changing anything. Equality and hashing are by identity.

    Attributes:
        category: one of :data:`CATEGORIES`.
        instance_id: unique name, ``"drill_007"``, or ``"real_<file stem>"`` for a loaded mesh.
        mesh: ``trimesh.Trimesh``, vertices in the object (authoring) frame, metres.
        symmetric: ``True`` for a continuous symmetry about ``symmetry_axis`` (the bottle).
        symmetry_axis: ``(3,)`` unit axis in the object frame, or ``None``. The axis passes through
            ``symmetry_offset``, which is the design frame's origin (the base centre).
        diameter: largest distance between two vertices, metres (exact, over the convex hull).
        points: ``(P, 3)`` float32 surface points in the object frame, farthest-point sampled (from the
            outer surface: points buried inside another part of the instance are left out).
        T_design_obj: ``(4, 4)`` float64, object frame -> the category's design frame; ``None`` for a loaded
            mesh.
        symmetry_offset: ``(3,)`` a point of the symmetry axis in the object frame, metres, or ``None``
            (BOP's ``symmetries_continuous`` ``offset``, in metres here).
        index: the family index (``None`` for a loaded mesh).
        seed: the family seed (``None`` for a loaded mesh).
        origin: which of :data:`ORIGINS` the authoring origin is (``None`` for a loaded mesh).
        frames: which of :data:`FRAMES` drew the authoring axes (``None`` for a loaded mesh).
        params: the family parameters that built the shape (lengths in metres, angles in radians, style
            names), or ``{"source": path}`` for a loaded mesh.
    """

    category: str
    instance_id: str
    mesh: trimesh.Trimesh
    symmetric: bool
    symmetry_axis: np.ndarray | None
    diameter: float
    points: np.ndarray
    T_design_obj: np.ndarray | None
    symmetry_offset: np.ndarray | None = None
    index: int | None = None
    seed: int | None = None
    origin: str | None = None
    frames: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def class_id(self) -> int:
        """``CATEGORIES.index(category) + 1`` (0 is the background)."""
        return class_id(self.category)

    @property
    def num_faces(self) -> int:
        return int(len(self.mesh.faces))

    def design_points(self) -> np.ndarray:
        """``points`` mapped into the design frame, ``(P, 3)`` float64 (needs ``T_design_obj``)."""
        if self.T_design_obj is None:
            raise ValueError(f"{self.instance_id} is a loaded mesh: it has no design frame")
        return apply_transform_np(self.T_design_obj, self.points)

    def design_vertices(self) -> np.ndarray:
        """The mesh's vertices in the design frame, ``(V, 3)`` float64 (needs ``T_design_obj``)."""
        if self.T_design_obj is None:
            raise ValueError(f"{self.instance_id} is a loaded mesh: it has no design frame")
        return apply_transform_np(self.T_design_obj, self.mesh.vertices)


def class_id(category: str) -> int:
    """The class id of a category: its index in :data:`CATEGORIES` plus one (0 is the background)."""
    check_category(category)
    return CATEGORIES.index(category) + 1


def farthest_point_sampling(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` points chosen greedily, each the farthest from those already chosen.

    Args:
        points: ``(N, 3)``.
        count: how many to choose (``<= N``).
        start: the first index.

    Returns:
        ``(count,)`` int64 indices into ``points``.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if not 0 < count <= n:
        raise ValueError(f"cannot choose {count} of {n} points")
    x, y, z = (np.ascontiguousarray(points[:, k]) for k in range(3))
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    dist = np.full(n, np.inf)
    for k in range(count):
        if k:
            chosen[k] = int(np.argmax(dist))
        i = chosen[k]
        np.minimum(dist, (x - x[i]) ** 2 + (y - y[i]) ** 2 + (z - z[i]) ** 2, out=dist)
    return chosen


def diameter_of(vertices: np.ndarray) -> float:
    """Largest distance between two of ``(V, 3)`` vertices, exact (over the vertices of their convex hull)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    try:
        hull_points = vertices[ConvexHull(vertices).vertices]
    except Exception:  # flat or degenerate: fall back to all vertices
        hull_points = vertices
    if len(hull_points) > 20000:  # pdist would not fit; vertices of a sane mesh's hull never get here
        hull_points = hull_points[farthest_point_sampling(hull_points, 20000)]
    return float(pdist(hull_points).max()) if len(hull_points) > 1 else 0.0


def check_category(category: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; choose one of {CATEGORIES}")


def check_frames(frames: str) -> None:
    if frames not in FRAMES:
        raise ValueError(f"unknown frames {frames!r}; choose one of {FRAMES}")


def readonly_array(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array
