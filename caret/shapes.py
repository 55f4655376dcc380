"""Category mesh families and their instances: drill, bottle, camera, sprayer.

The thesis trained on DeepCPD meshes, which cannot be downloaded here. Each category is therefore a
*parametric family*: a generator that draws proportions and part styles from a seed and assembles the
instance from watertight parts (profiles of revolution, convex lofts, rounded boxes, cylinders) concatenated
into one mesh (no boolean engine). Instances of a family differ the way real products do (a stubby or a long
drill, a waisted or a straight bottle, a DSLR or a rangefinder camera), so a held-out instance is new.

Frames (see ``docs/conventions.md``):

* **design frame** (``design``): shared by all instances of a category. z up, the base on ``z = 0``, and
  the functional direction along ``+x``: the drill's chuck, the camera's lens, the sprayer's nozzle. The
  bottle's axis of symmetry is the design z axis.
* **authoring frame** (``obj``): the origin and axes the instance's "creator" chose; the mesh's vertices are
  expressed in it. Its origin is one of :data:`ORIGINS` (base centre, bounding-box centre, surface
  centroid, all measured in the design frame), drawn per instance from the seed. Its axes depend on
  ``frames``:

  - ``"prealigned"``: the design axes up to a small rotation, a uniformly random axis and an angle uniform
    in ``[0, PREALIGNED_MAX_DEG]`` degrees (as DeepCPD roughly is);
  - ``"permuted"``: a uniformly random one of the 24 signed axis permutations with det +1 (a creator who
    picked "y up" or "x forward");
  - ``"scattered"``: a uniformly random rotation (scipy's ``Rotation.random``): the hardest case, the one
    that makes the canonical module of thesis 4.1.3 necessary.

  ``Instance.T_design_obj`` maps object-frame points into the design frame, ``x_design = T_design_obj @
  x_obj``. The network never sees it: CaRET learns its own ``T_canon_obj`` (eq. 4.2).

The shape of an instance depends only on ``(category, index, seed)``; the authoring origin too; ``frames``
changes only the axes. The same arguments give the same bytes.

Real meshes (DeepCPD, ShapeNet, YCB, ...) load from a folder with a small manifest: :func:`load_mesh_folder`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet_data
import torch
import trimesh
from matplotlib.path import Path as _MplPath
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from caret.errors import CaretError
from caret.geometry import apply_transform_np, make_transform_np
from caret.rotations import cube_rotations

CATEGORIES: tuple[str, ...] = ("drill", "bottle", "camera", "sprayer")
"""The four categories, in class-id order: ``class_id = CATEGORIES.index(name) + 1`` (0 is background)."""

FRAMES: tuple[str, ...] = ("prealigned", "permuted", "scattered")
"""How the authoring axes are drawn (see the module docstring)."""

ORIGINS: tuple[str, ...] = ("base", "bbox", "centroid")
"""Authoring origins: the centre of the bounding box's bottom face, the bounding-box centre, the
area-weighted surface centroid (all in the design frame)."""

SPLITS: tuple[str, ...] = ("train", "val", "test")

PREALIGNED_MAX_DEG = 10.0
"""Largest rotation between the design axes and a ``"prealigned"`` authoring frame, degrees."""

MAX_FACES = 5000
"""Face budget per instance: scenes render fast only with small meshes."""

SIZE_RANGES: dict[str, tuple[int, float, float]] = {
    "drill": (0, 0.18, 0.30),  # length along x (back of the motor to the chuck or bit)
    "bottle": (2, 0.15, 0.32),  # height
    "camera": (1, 0.10, 0.16),  # width
    "sprayer": (2, 0.20, 0.30),  # height
}
"""Real-world size of each family: ``category -> (design axis, min, max)`` in metres."""

DIAMETER_RANGE = (0.01, 2.0)
"""Diameters (metres) that :func:`load_mesh_folder` accepts; outside it the mesh's unit is likely wrong."""

_SECTIONS = 40  # segments around a profile of revolution (a multiple of 4: symmetric bounding boxes)
_SAMPLES_PER_POINT = 8  # surface samples per farthest-point sample
_MIN_SAMPLES = 4096
_DESIGN_SAMPLES = 12000  # surface samples per family instance, before burying and farthest-point sampling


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
    _check_category(category)
    return CATEGORIES.index(category) + 1


# ---------------------------------------------------------------------------------------------------------
# small geometry helpers (design frame, metres)


@dataclass
class _Part:
    """A watertight part and a test for points strictly inside it (to drop buried surface samples)."""

    mesh: trimesh.Trimesh
    inside: Callable[[np.ndarray], np.ndarray]


def _hull(points: np.ndarray, margin: float = 2e-4) -> _Part:
    """The convex hull of ``(N, 3)`` points as a part; ``inside`` is the half-space test with a margin."""
    mesh = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    normals = mesh.face_normals
    offsets = np.einsum("ij,ij->i", normals, mesh.triangles[:, 0])

    lo, hi = mesh.bounds

    def inside(x: np.ndarray) -> np.ndarray:
        out = np.all((x > lo) & (x < hi), axis=1)
        out[out] = np.all(x[out] @ normals.T - offsets < -margin, axis=1)
        return out

    return _Part(mesh, inside)


def _revolve(
    profile: Sequence[Sequence[float]], transform: np.ndarray | None = None, sections: int = _SECTIONS
) -> _Part:
    """A solid of revolution about the local z axis, then ``transform`` (any affine ``(4, 4)``).

    Args:
        profile: ``(K, 2)`` ``(radius, z)`` from the axis at the bottom, outwards and up, back to the axis
            at the top (this orientation gives outward normals).
        transform: local -> design; may scale non-uniformly (an oval bottle).
        sections: segments around the axis.
    """
    profile = np.asarray(profile, dtype=np.float64)
    mesh = trimesh.creation.revolve(profile, sections=sections)
    T = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    mesh.apply_transform(T)
    T_inv = np.linalg.inv(T)
    polygon = np.concatenate([profile, [[0.0, profile[-1, 1]], [0.0, profile[0, 1]]]])

    path = _MplPath(polygon)

    lo, hi = mesh.bounds

    def inside(x: np.ndarray) -> np.ndarray:
        out = np.all((x > lo) & (x < hi), axis=1)
        local = apply_transform_np(T_inv, x[out])
        rz = np.stack([np.hypot(local[:, 0], local[:, 1]), local[:, 2]], axis=1)
        out[out] = path.contains_points(rz)
        return out

    return _Part(mesh, inside)


def _rounded_box(extents: Sequence[float], radius: float, centre: Sequence[float], detail: int = 1) -> _Part:
    """A box with rounded edges and corners: the hull of 8 spheres of ``radius`` inside the corners."""
    ext = np.asarray(extents, dtype=np.float64)
    radius = float(min(radius, 0.49 * ext.min()))
    half = ext / 2 - radius
    sphere = trimesh.creation.icosphere(subdivisions=detail).vertices * radius
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    points = (corners[:, None, :] + sphere[None]).reshape(-1, 3) + np.asarray(centre, dtype=np.float64)
    return _hull(points)


def _box(extents: Sequence[float], centre: Sequence[float]) -> _Part:
    ext = np.asarray(extents, dtype=np.float64) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * ext
    return _hull(corners + np.asarray(centre, dtype=np.float64))


def _cylinder(radius: float, start: Sequence[float], end: Sequence[float], sections: int = 24) -> _Part:
    mesh = trimesh.creation.cylinder(radius=radius, segment=np.array([start, end], dtype=np.float64), sections=sections)
    return _hull(mesh.vertices)


def _superellipse(a: float, b: float, power: float, count: int = 20) -> np.ndarray:
    """``(count, 2)`` points of ``|u/a|^p + |v/b|^p = 1``: an ellipse at p = 2, a rounded rectangle above."""
    phi = np.linspace(0.0, 2 * np.pi, count, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    e = 2.0 / power
    return np.stack([a * np.sign(c) * np.abs(c) ** e, b * np.sign(s) * np.abs(s) ** e], axis=1)


def _section(
    axis: str, at: float, u0: float, v0: float, a: float, b: float, power: float, count: int = 20
) -> np.ndarray:
    """A superellipse cross-section, ``(count, 3)``, in the plane normal to ``axis`` ("x" or "z") at ``at``.

    For ``axis="x"`` the section lies in (y, z) centred at ``(y, z) = (u0, v0)``, half-sizes ``a`` (y) and
    ``b`` (z); for ``axis="z"`` it lies in (x, y) centred at ``(x, y) = (u0, v0)``, half-sizes ``a`` (x) and
    ``b`` (y).
    """
    uv = _superellipse(a, b, power, count) + (u0, v0)
    at_col = np.full((len(uv), 1), at)
    if axis == "x":
        return np.hstack([at_col, uv])
    return np.hstack([uv, at_col])


def _z_to_x() -> np.ndarray:
    """``(4, 4)`` rotation taking the local z axis to +x (for profiles of revolution along x)."""
    return make_transform_np(Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).as_matrix())


def _translate(T: np.ndarray, offset: Sequence[float]) -> np.ndarray:
    out = np.array(T, dtype=np.float64)
    out[:3, 3] += np.asarray(offset, dtype=np.float64)
    return out


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# ---------------------------------------------------------------------------------------------------------
# the four families: each returns (parts, params) in the design frame


def _drill(rng: np.random.Generator) -> tuple[list[_Part], dict[str, Any]]:
    """Pistol-grip cordless drill: battery pack, raked handle, motor housing, gear body, trigger, chuck."""
    u = functools.partial(_uniform, rng)
    p: dict[str, Any] = {
        "battery_length": u(0.085, 0.125),
        "battery_width": u(0.055, 0.08),
        "battery_height": u(0.03, 0.06),
        "battery_round": u(0.004, 0.012),
        "handle_length": u(0.075, 0.105),
        "handle_depth": u(0.032, 0.046),
        "handle_width": u(0.026, 0.036),
        "handle_rake": math.radians(u(4.0, 22.0)),
        "handle_power": u(2.2, 3.5),
        "handle_x": u(-0.012, 0.012),
        "motor_radius": u(0.026, 0.037),
        "motor_length": u(0.055, 0.09),
        "motor_rear": u(0.02, 0.045),
        "motor_power": u(2.0, 3.2),
        "body_length": u(0.03, 0.06),
        "body_taper": u(0.62, 0.86),
        "clutch": bool(rng.random() < 0.6),
        "clutch_length": u(0.008, 0.018),
        "chuck_radius": u(0.013, 0.021),
        "chuck_length": u(0.035, 0.06),
        "chuck_grooves": int(rng.integers(2, 5)),
        "trigger_depth": u(0.012, 0.02),
        "trigger_height": u(0.018, 0.03),
        "trigger_width": u(0.011, 0.017),
        "bit": bool(rng.random() < 0.4),
        "bit_length": u(0.03, 0.065),
        "bit_radius": u(0.0018, 0.0035),
    }
    parts: list[_Part] = []
    bl, bw, bh = p["battery_length"], p["battery_width"], p["battery_height"]
    parts.append(_rounded_box((bl, bw, bh), p["battery_round"], (0.0, 0.0, bh / 2)))
    latch_h = 0.25 * bh
    parts.append(
        _rounded_box(
            (0.8 * bl, 0.85 * bw, latch_h), 0.5 * p["battery_round"], (0.02 * bl, 0.0, bh + latch_h / 2 - 0.002)
        )
    )

    hl, hd, hw, rake = p["handle_length"], p["handle_depth"], p["handle_width"], p["handle_rake"]
    r_m = p["motor_radius"]
    z_axis = bh + latch_h + hl + 0.55 * r_m  # the motor / chuck axis height
    z0, z1 = bh + 0.5 * latch_h, z_axis - 0.2 * r_m
    x0 = p["handle_x"] - 0.5 * (z1 - z0) * math.tan(rake)
    x1 = x0 + (z1 - z0) * math.tan(rake)
    handle = [
        _section("z", z0, x0, 0.0, 0.6 * hd, 0.58 * hw, p["handle_power"]),
        _section("z", 0.5 * (z0 + z1), 0.5 * (x0 + x1), 0.0, 0.5 * hd, 0.5 * hw, p["handle_power"]),
        _section("z", z1, x1, 0.0, 0.55 * hd, 0.5 * hw, p["handle_power"]),
    ]
    parts.append(_hull(np.concatenate(handle)))

    x_rear = x1 - 0.5 * hd - p["motor_rear"]
    x_mf = x_rear + p["motor_length"]
    pw = p["motor_power"]
    motor = [
        _section("x", x_rear, 0.0, z_axis, 0.55 * r_m, 0.6 * r_m, pw),
        _section("x", x_rear + 0.18 * r_m, 0.0, z_axis, 0.92 * r_m, 0.95 * r_m, pw),
        _section("x", x_rear + 0.5 * r_m, 0.0, z_axis, r_m, r_m, pw),
        _section("x", x_mf, 0.0, z_axis, r_m, r_m, pw),
    ]
    parts.append(_hull(np.concatenate(motor)))
    r_g = p["body_taper"] * r_m
    x_gf = x_mf + p["body_length"]
    body = [
        _section("x", x_mf - 0.3 * r_m, 0.0, z_axis - 0.1 * r_m, 0.9 * r_m, 1.05 * r_m, 2.4),
        _section("x", x_gf, 0.0, z_axis, r_g, r_g, 2.0),
    ]
    parts.append(_hull(np.concatenate(body)))
    x_front = x_gf
    if p["clutch"]:
        x_front = x_gf + p["clutch_length"]
        parts.append(_cylinder(1.06 * r_g, (x_gf - 0.004, 0, z_axis), (x_front, 0, z_axis), sections=28))

    r_c, l_c, n_g = p["chuck_radius"], p["chuck_length"], p["chuck_grooves"]
    prof = [[0.0, 0.0], [1.12 * r_c, 0.0], [1.12 * r_c, 0.22 * l_c]]
    ring_z = np.linspace(0.25 * l_c, 0.8 * l_c, 2 * n_g + 1)
    for k, zk in enumerate(ring_z):
        radius = r_c * (1.0 - 0.12 * (zk / l_c)) * (0.94 if k % 2 else 1.0)
        prof += [[radius, zk]]
    prof += [[0.72 * r_c, 0.92 * l_c], [0.45 * r_c, l_c], [0.0, l_c]]
    parts.append(_revolve(prof, _translate(_z_to_x(), (x_front - 0.003, 0.0, z_axis)), sections=24))
    tip = x_front - 0.003 + l_c
    if p["bit"]:
        parts.append(
            _cylinder(p["bit_radius"], (tip - 0.005, 0, z_axis), (tip + p["bit_length"], 0, z_axis), sections=10)
        )

    td, th, tw = p["trigger_depth"], p["trigger_height"], p["trigger_width"]
    z_bottom = z_axis - 0.9 * r_m
    parts.append(_rounded_box((td, tw, th), 0.35 * td, (x1 + 0.5 * hd + 0.4 * td, 0.0, z_bottom - 0.4 * th), detail=1))
    # forward / reverse switch: a small button across the body above the trigger
    parts.append(
        _cylinder(
            0.005,
            (x1 + 0.5 * hd, -0.55 * r_m, z_bottom + 0.2 * r_m),
            (x1 + 0.5 * hd, 0.55 * r_m, z_bottom + 0.2 * r_m),
            sections=12,
        )
    )
    return parts, p


def _bottle_profile(p: Mapping[str, Any]) -> list[list[float]]:
    R, H = p["radius"], p["height"]
    hb, hs, hn = p["body_fraction"] * H, p["shoulder_fraction"] * H, p["neck_height"]
    hc, rn, rc = p["cap_height"], p["neck_radius"], p["neck_radius"] + p["cap_overhang"]
    bevel = min(0.2 * R, 0.25 * hb)
    prof = [[0.0, 0.0], [0.86 * R, 0.0], [0.97 * R, 0.3 * bevel]]
    style = p["style"]
    for s in np.linspace(0.0, 1.0, 7):
        if style == "waist":
            f = 1.0 - p["style_depth"] * math.sin(math.pi * s) ** 2
        elif style == "bulge":
            f = 1.0 + p["style_depth"] * math.sin(math.pi * s) - p["style_depth"] * s
        elif style == "taper":
            f = 1.0 - p["style_depth"] * (1.0 - s)
        else:
            f = 1.0
        prof.append([R * f, bevel + s * (hb - bevel)])
    power = p["shoulder_power"]
    for s in np.linspace(0.0, 1.0, 9)[1:]:
        r = rn + (R - rn) * max(0.0, 1.0 - s**power) ** (1.0 / power)
        prof.append([r, hb + s * hs])
    z = hb + hs
    if p["neck_ring"]:
        prof += [
            [rn, z + 0.35 * hn],
            [rn + 0.6 * p["cap_overhang"] + 0.002, z + 0.35 * hn],
            [rn + 0.6 * p["cap_overhang"] + 0.002, z + 0.45 * hn],
        ]
    prof += [[rn, z + 0.45 * hn if p["neck_ring"] else z + 0.5 * hn], [rn, z + hn]]
    z += hn
    prof += [[rc, z], [rc, z + 0.85 * hc], [0.9 * rc, z + hc], [0.0, z + hc]]
    return prof


def _bottle(rng: np.random.Generator) -> tuple[list[_Part], dict[str, Any]]:
    """A bottle: one profile of revolution (base bevel, body, shoulder, neck, cap), symmetric about z."""
    u = functools.partial(_uniform, rng)
    height = u(0.155, 0.315)
    radius = u(0.028, 0.05) * (0.75 + 0.5 * (height - 0.155) / 0.16)
    radius = float(np.clip(radius, 0.024, 0.052))
    neck_radius = float(np.clip(u(0.3, 0.5) * radius, 0.010, 0.02))
    cap_height = u(0.015, 0.03)
    neck_height = u(0.01, 0.05)
    shoulder = u(0.08, 0.28)
    body = 1.0 - shoulder - (neck_height + cap_height) / height
    p: dict[str, Any] = {
        "height": height,
        "radius": radius,
        "neck_radius": neck_radius,
        "cap_height": cap_height,
        "cap_overhang": u(0.001, 0.004),
        "neck_height": neck_height,
        "shoulder_fraction": shoulder,
        "body_fraction": body,
        "shoulder_power": u(1.2, 3.0),
        "style": str(rng.choice(["straight", "waist", "bulge", "taper"])),
        "style_depth": u(0.06, 0.16),
        "neck_ring": bool(rng.random() < 0.5),
    }
    return [_revolve(_bottle_profile(p))], p


def _camera(rng: np.random.Generator) -> tuple[list[_Part], dict[str, Any]]:
    """A camera: rounded body, grip (on the -y side), lens barrel along +x, viewfinder hump, dial, buttons."""
    u = functools.partial(_uniform, rng)
    p: dict[str, Any] = {
        "width": u(0.102, 0.155),
        "height": u(0.058, 0.095),
        "depth": u(0.032, 0.055),
        "round": u(0.004, 0.013),
        "grip": str(rng.choice(["deep", "deep", "slim"])),
        "grip_width": u(0.022, 0.036),
        "grip_depth": u(0.008, 0.028),
        "lens_radius": u(0.021, 0.036),
        "lens_length": u(0.015, 0.09),
        "lens_y": u(-0.05, 0.12),
        "lens_z": u(0.46, 0.56),
        "lens_rings": int(rng.integers(1, 4)),
        "hump": str(rng.choice(["prism", "prism", "evf", "none"])),
        "hump_width": u(0.032, 0.052),
        "hump_height": u(0.012, 0.026),
        "dial_radius": u(0.008, 0.012),
        "dial_height": u(0.004, 0.008),
        "shutter_radius": u(0.0035, 0.006),
        "back_buttons": int(rng.integers(1, 4)),
    }
    W, H, D = p["width"], p["height"], p["depth"]
    parts = [_rounded_box((D, W, H), p["round"], (0.0, 0.0, H / 2), detail=2)]

    gw = p["grip_width"]
    gd = p["grip_depth"] if p["grip"] == "deep" else 0.3 * p["grip_depth"]
    gh = 0.96 * H
    parts.append(
        _rounded_box(
            (D * 0.7 + gd, gw, gh),
            0.4 * min(gw, D * 0.7 + gd) * 0.8,
            (0.15 * D + gd / 2, -W / 2 + gw / 2, gh / 2 + 0.005 * H),
            detail=1,
        )
    )

    z_l = p["lens_z"] * H
    r_l = min(p["lens_radius"], (z_l - 0.003) / 1.12, (H - z_l) / 1.05)
    y_l = float(np.clip(p["lens_y"] * W, -W / 2 + gw + 1.1 * r_l - 0.25 * W, W / 2 - 1.12 * r_l))
    L = p["lens_length"]
    prof = [[0.0, 0.0], [1.12 * r_l, 0.0], [1.12 * r_l, 0.006], [r_l, 0.007]]
    n_r = p["lens_rings"]
    for k in range(n_r):
        a = 0.1 * L + (k + 0.2) / n_r * 0.75 * L
        b = a + 0.45 / n_r * 0.75 * L
        prof += [[r_l, a], [1.05 * r_l, a + 0.0015], [1.05 * r_l, b], [r_l, b + 0.0015]]
    prof += [
        [1.06 * r_l, 0.008 + L],
        [1.06 * r_l, 0.012 + L],
        [0.8 * r_l, 0.012 + L],
        [0.75 * r_l, 0.009 + L],
        [0.0, 0.009 + L],
    ]
    parts.append(_revolve(prof, _translate(_z_to_x(), (D / 2 - 0.002, y_l, z_l)), sections=32))

    hw, hh = p["hump_width"], p["hump_height"]
    if p["hump"] == "prism":
        base = np.array([[sx * 0.42 * D, sy * hw / 2, H - 0.004] for sx in (-1, 1) for sy in (-1, 1)])
        top = np.array([[-0.3 * D + sx * 0.2 * D, sy * 0.3 * hw, H + hh] for sx in (-1, 1) for sy in (-1, 1)])
        parts.append(_hull(np.concatenate([base, top]) + (0.0, y_l, 0.0)))
        parts.append(_box((0.4 * D, 0.4 * hw, 0.003), (-0.25 * D, y_l, H + hh + 0.0012)))  # hot shoe
    elif p["hump"] == "evf":
        parts.append(
            _rounded_box(
                (0.8 * D, 0.7 * hw, 0.6 * hh + 0.004),
                0.003,
                (-0.05 * D, W / 2 - 0.45 * hw, H + 0.3 * hh - 0.002),
                detail=1,
            )
        )
    # mode dial at +y, shutter button on the grip, buttons on the back (-x)
    y_dial = W / 2 - 0.07 * W - p["dial_radius"]
    if p["hump"] == "evf":
        y_dial = min(y_dial, W / 2 - 0.9 * hw - p["dial_radius"])
    parts.append(
        _cylinder(
            p["dial_radius"], (-0.1 * D, y_dial, H - 0.003), (-0.1 * D, y_dial, H + p["dial_height"]), sections=20
        )
    )
    parts.append(
        _cylinder(
            p["shutter_radius"],
            (0.2 * D + gd / 2, -W / 2 + gw / 2, gh - 0.002),
            (0.2 * D + gd / 2, -W / 2 + gw / 2, gh + 0.005 * H + 0.003),
            sections=14,
        )
    )
    for k in range(p["back_buttons"]):
        y_b = W / 2 - 0.015 - 0.012 * k
        parts.append(
            _cylinder(
                0.0035,
                (-D / 2 + 0.003, y_b, 0.75 * H - 0.012 * k),
                (-D / 2 - 0.0025, y_b, 0.75 * H - 0.012 * k),
                sections=10,
            )
        )
    return parts, p


def _sprayer(rng: np.random.Generator) -> tuple[list[_Part], dict[str, Any]]:
    """A trigger sprayer: an oval bottle (profile of revolution, squashed in y), closure, head, nozzle, trigger."""
    u = functools.partial(_uniform, rng)
    p: dict[str, Any] = {
        "body_height": u(0.11, 0.175),
        "radius": u(0.03, 0.046),
        "oval": u(0.62, 1.0),
        "neck_radius": u(0.013, 0.017),
        "shoulder": u(0.025, 0.05),
        "waist": bool(rng.random() < 0.5),
        "waist_depth": u(0.05, 0.14),
        "closure_height": u(0.012, 0.02),
        "head_rear": u(0.016, 0.026),
        "head_front": u(0.045, 0.075),
        "head_height": u(0.035, 0.055),
        "head_width": u(0.022, 0.032),
        "head_slope": u(0.2, 0.55),
        "nozzle_size": u(0.011, 0.017),
        "nozzle_length": u(0.008, 0.02),
        "trigger_length": u(0.035, 0.06),
        "trigger_width": u(0.012, 0.018),
        "trigger_thickness": u(0.007, 0.012),
        "trigger_angle": math.radians(u(8.0, 25.0)),
    }
    R, hb, rn = p["radius"], p["body_height"], p["neck_radius"]
    prof = [[0.0, 0.0], [0.9 * R, 0.0], [R, 0.008]]
    for s in np.linspace(0.0, 1.0, 7):
        f = 1.0 - (p["waist_depth"] * math.sin(math.pi * s) ** 2 if p["waist"] else 0.0)
        prof.append([R * f, 0.008 + s * (hb - p["shoulder"] - 0.008)])
    for s in np.linspace(0.0, 1.0, 7)[1:]:
        prof.append([rn + (R - rn) * math.sqrt(max(0.0, 1.0 - s * s)), hb - p["shoulder"] + s * p["shoulder"]])
    z_n = hb + 0.012
    prof += [[rn, z_n], [0.0, z_n]]
    squash = np.diag([1.0, p["oval"], 1.0, 1.0])
    parts = [_revolve(prof, squash, sections=32)]
    ch = p["closure_height"]
    rc = rn + 0.004
    parts.append(
        _revolve(
            [[0, 0], [rc, 0], [rc + 0.0015, 0.3 * ch], [rc + 0.0015, 0.7 * ch], [rc, ch], [0, ch]],
            _translate(np.eye(4), (0, 0, z_n - 0.002)),
            sections=24,
        )
    )

    z_h = z_n - 0.002 + ch  # head base
    hr, hf, hh, hw, slope = p["head_rear"], p["head_front"], p["head_height"], p["head_width"], p["head_slope"]
    xs = np.array([-hr, -0.4 * hr, 0.35 * hf, hf])
    tops = np.array([hh, hh, hh * (1.0 - 0.5 * slope), hh * (1.0 - slope)])
    bottoms = np.array([0.0, -0.003, 0.25 * hh, 0.35 * hh * (1 - slope) + 0.2 * hh])
    head = [
        _section("x", x, 0.0, z_h + 0.5 * (t + b), (0.5 if i else 0.42) * hw, 0.5 * (t - b), 3.0)
        for i, (x, t, b) in enumerate(zip(xs, tops, bottoms))
    ]
    parts.append(_hull(np.concatenate(head)))
    ns, nl = p["nozzle_size"], p["nozzle_length"]
    z_noz = z_h + 0.5 * (tops[-1] + bottoms[-1])
    nozzle_h = min(ns, 0.9 * (tops[-1] - bottoms[-1]) + 0.004)
    parts.append(_rounded_box((nl, ns, nozzle_h), 0.002, (hf + nl / 2 - 0.002, 0.0, z_noz), detail=1))
    parts.append(_cylinder(0.0025, (hf + nl - 0.003, 0, z_noz), (hf + nl + 0.002, 0, z_noz), sections=12))

    tl, tw, tt, ang = p["trigger_length"], p["trigger_width"], p["trigger_thickness"], p["trigger_angle"]
    top = np.array([0.55 * hf, 0.0, z_h + 0.25 * hh + 0.002])
    direction = np.array([math.sin(ang), 0.0, -math.cos(ang)])
    mid = top + 0.55 * tl * direction
    bend = np.array([math.sin(2 * ang), 0.0, -math.cos(2 * ang)])
    end = mid + 0.45 * tl * bend
    upper = [_section("z", c[2], c[0], 0.0, 0.5 * tt, 0.5 * tw, 3.0, count=12) for c in (top, mid)]
    lower = [
        _section("z", c[2], c[0], 0.0, 0.5 * tt * s, 0.5 * tw * s, 3.0, count=12) for c, s in ((mid, 1.0), (end, 0.85))
    ]
    parts.append(_hull(np.concatenate(upper)))
    parts.append(_hull(np.concatenate(lower)))
    return parts, p


_FAMILIES: dict[str, Callable[[np.random.Generator], tuple[list[_Part], dict[str, Any]]]] = {
    "drill": _drill,
    "bottle": _bottle,
    "camera": _camera,
    "sprayer": _sprayer,
}


# ---------------------------------------------------------------------------------------------------------
# sampling, frames, diameters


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


def _outer_samples(parts: Sequence[_Part], mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """``(M, 3)`` area-uniform surface samples of ``mesh`` (the concatenated parts) not buried in another part."""
    samples, face = trimesh.sample.sample_surface(mesh, count, seed=rng)
    samples = np.asarray(samples, dtype=np.float64)
    owner = np.searchsorted(np.cumsum([len(part.mesh.faces) for part in parts]), face, side="right")
    keep = np.ones(len(samples), dtype=bool)
    if len(parts) > 1:
        for j, part in enumerate(parts):
            others = owner != j
            keep[others] &= ~part.inside(samples[others])
    return samples[keep]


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


def _authoring_rotation(frames: str, rng: np.random.Generator) -> np.ndarray:
    """``R_design_obj`` (columns: the authoring axes in design coordinates), ``(3, 3)`` float64."""
    if frames == "prealigned":
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = math.radians(rng.uniform(0.0, PREALIGNED_MAX_DEG))
        return Rotation.from_rotvec(angle * axis).as_matrix()
    if frames == "permuted":
        return cube_rotations(torch.float64)[int(rng.integers(24))].numpy()
    return Rotation.random(random_state=rng).as_matrix()


def _origin_point(name: str, mesh: trimesh.Trimesh) -> np.ndarray:
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    if name == "base":
        return np.array([centre[0], centre[1], lo[2]])
    if name == "bbox":
        return centre
    return np.asarray(mesh.centroid, dtype=np.float64)


def _check_category(category: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; choose one of {CATEGORIES}")


def _check_frames(frames: str) -> None:
    if frames not in FRAMES:
        raise ValueError(f"unknown frames {frames!r}; choose one of {FRAMES}")


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@functools.lru_cache(maxsize=1024)
def _design_shape(category: str, index: int, seed: int) -> tuple[trimesh.Trimesh, np.ndarray, dict[str, Any]]:
    """The instance in its design frame: mesh, outer surface samples (float64), parameters. Memoised."""
    cat = CATEGORIES.index(category)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), cat, int(index), 0]))
    parts, params = _FAMILIES[category](rng)
    mesh = trimesh.util.concatenate([part.mesh for part in parts])
    if len(mesh.faces) > MAX_FACES:
        raise AssertionError(f"{category} {index}: {len(mesh.faces)} faces exceed the budget of {MAX_FACES}")
    samples = _outer_samples(parts, mesh, _DESIGN_SAMPLES, rng)
    # base on z = 0, and the size inside the category's real-world range (uniform scale about the origin)
    axis, lo, hi = SIZE_RANGES[category]
    shift = np.array([0.0, 0.0, -mesh.bounds[0, 2]])
    size = float(np.ptp(mesh.vertices[:, axis]))
    scale = float(np.clip(size, lo * 1.01, hi * 0.99) / size)
    T = np.diag([scale, scale, scale, 1.0])
    T[:3, 3] = scale * shift
    mesh.apply_transform(T)
    params["scale"] = scale
    return mesh, apply_transform_np(T, samples), params


def make_instance(
    category: str, index: int, *, seed: int = 0, frames: str = "prealigned", num_points: int = 1024
) -> Instance:
    """Instance ``index`` of ``category``'s family, in its authoring frame. Deterministic and memoised.

    Args:
        category: one of :data:`CATEGORIES`.
        index: which instance of the family (``>= 0``); the shape and the origin depend on
            ``(category, index, seed)`` only.
        seed: the family seed.
        frames: how the authoring axes are drawn, one of :data:`FRAMES`.
        num_points: ``P``, the farthest-point samples in ``Instance.points``.

    Returns:
        An :class:`Instance` (shared between callers: do not modify it).
    """
    _check_category(category)
    _check_frames(frames)
    if int(index) < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    if int(num_points) < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    # one cache entry per instance, however the arguments were spelled
    return _make_instance(category, int(index), int(seed), frames, int(num_points))


@functools.lru_cache(maxsize=1024)
def _make_instance(category: str, index: int, seed: int, frames: str, num_points: int) -> Instance:
    design_mesh, design_samples, params = _design_shape(category, int(index), int(seed))
    cat = CATEGORIES.index(category)
    rng_origin = np.random.default_rng(np.random.SeedSequence([int(seed), cat, int(index), 1]))
    origin = ORIGINS[int(rng_origin.integers(len(ORIGINS)))]
    rng_axes = np.random.default_rng(np.random.SeedSequence([int(seed), cat, int(index), 2 + FRAMES.index(frames)]))
    R = _authoring_rotation(frames, rng_axes)
    T_design_obj = make_transform_np(R, _origin_point(origin, design_mesh))
    T_obj_design = make_transform_np(R.T, -R.T @ T_design_obj[:3, 3])

    mesh = design_mesh.copy()
    mesh.apply_transform(T_obj_design)
    candidates = design_samples[: max(_MIN_SAMPLES, _SAMPLES_PER_POINT * int(num_points))]
    samples = apply_transform_np(T_obj_design, candidates)
    count = min(int(num_points), len(samples))
    points = samples[farthest_point_sampling(samples, count)].astype(np.float32)
    symmetric = category == "bottle"
    return Instance(
        category=category,
        instance_id=f"{category}_{int(index):03d}",
        mesh=mesh,
        symmetric=symmetric,
        symmetry_axis=_readonly(R.T @ np.array([0.0, 0.0, 1.0])) if symmetric else None,
        diameter=diameter_of(mesh.vertices),
        points=_readonly(points),
        T_design_obj=_readonly(T_design_obj),
        symmetry_offset=_readonly(T_obj_design[:3, 3].copy()) if symmetric else None,
        index=int(index),
        seed=int(seed),
        origin=origin,
        frames=frames,
        params=dict(params),
    )


# ---------------------------------------------------------------------------------------------------------
# catalog: a fixed split of instances


@dataclass(frozen=True)
class Catalog:
    """A fixed split of each family's instances into train / val / test.

    Per category, instance indices ``[0, n_test)`` are the test set, the next ``n_val`` the validation set,
    the next ``n_train`` the training set. Test first: growing ``n_train`` never changes the held-out
    instances, so results with more training shapes stay comparable. The shapes themselves come from
    ``seed``; every split has all four categories.

    With ``meshes`` (a folder with a ``manifest.json``, :func:`load_mesh_folder`) the instances are the user's
    meshes instead, each in the split its manifest entry names (``"split"``, default ``"train"``);
    ``meshes_sha1`` fingerprints the manifest and the files (:func:`mesh_folder_sha1`), so a dataset records
    which meshes it was made of. ``n_train``, ``n_val``, ``n_test`` and ``frames`` are then unused.
    """

    seed: int = 0
    n_train: int = 16
    n_val: int = 4
    n_test: int = 4
    frames: str = "prealigned"
    num_points: int = 1024
    meshes: str = ""
    meshes_sha1: str = ""

    def indices(self, split: str) -> range:
        """The family indices of ``split`` (the same for every category)."""
        if split == "test":
            return range(0, self.n_test)
        if split == "val":
            return range(self.n_test, self.n_test + self.n_val)
        if split == "train":
            return range(self.n_test + self.n_val, self.n_test + self.n_val + self.n_train)
        raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")

    def instances(self, split: str, category: str | None = None) -> list[Instance]:
        """The instances of ``split``, of one category or (``None``) of all, category by category."""
        categories = CATEGORIES if category is None else (category,)
        for c in categories:
            _check_category(c)
        if self.meshes:
            if split not in SPLITS:
                raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")
            loaded = _mesh_catalog(self.meshes, self.meshes_sha1, self.num_points, self.seed)
            return [instance for c in categories for instance, s in loaded if instance.category == c and s == split]
        return [
            make_instance(c, i, seed=self.seed, frames=self.frames, num_points=self.num_points)
            for c in categories
            for i in self.indices(split)
        ]

    def split_of(self, instance_id: str) -> str:
        """Which split an instance id (``"drill_007"``) belongs to."""
        if self.meshes:
            for instance, split in _mesh_catalog(self.meshes, self.meshes_sha1, self.num_points, self.seed):
                if instance.instance_id == instance_id:
                    return split
            raise ValueError(f"{instance_id} is not among the meshes of {self.meshes}")
        category, _, number = instance_id.rpartition("_")
        _check_category(category)
        index = int(number)
        for split in SPLITS:
            if index in self.indices(split):
                return split
        raise ValueError(f"{instance_id} is in none of this catalog's splits")


def build_catalog(
    *,
    seed: int = 0,
    n_train: int = 16,
    n_val: int = 4,
    n_test: int = 4,
    frames: str = "prealigned",
    num_points: int = 1024,
    meshes: str | Path | None = None,
) -> Catalog:
    """A :class:`Catalog` (checked arguments; instances are built lazily and memoised).

    ``meshes``: a folder of the user's meshes with a ``manifest.json`` instead of the parametric families; it is
    loaded once here, so that a broken manifest or mesh is reported before anything is written.
    """
    _check_frames(frames)
    for name, n in (("n_train", n_train), ("n_val", n_val), ("n_test", n_test)):
        if int(n) < 0:
            raise ValueError(f"{name} must be >= 0, got {n}")
    folder, sha1 = "", ""
    if meshes is not None:
        folder = str(Path(meshes).resolve())
        sha1 = mesh_folder_sha1(folder)
        _mesh_catalog(folder, sha1, int(num_points), int(seed))
    return Catalog(int(seed), int(n_train), int(n_val), int(n_test), frames, int(num_points), folder, sha1)


@functools.lru_cache(maxsize=64)
def split_instances(
    split: str,
    *,
    seed: int = 0,
    n_train: int = 16,
    n_val: int = 4,
    n_test: int = 4,
    frames: str = "prealigned",
    num_points: int = 1024,
) -> tuple[Instance, ...]:
    """All four categories' instances of one split of :func:`build_catalog`'s catalog (memoised)."""
    catalog = build_catalog(
        seed=seed, n_train=n_train, n_val=n_val, n_test=n_test, frames=frames, num_points=num_points
    )
    return tuple(catalog.instances(split))


# ---------------------------------------------------------------------------------------------------------
# distractors and real meshes


_DISTRACTOR_EXTRAS = ("duck_vhacd.urdf", "teddy_vhacd.urdf", "objects/mug.urdf", "lego/lego.urdf", "jenga/jenga.urdf")


def distractor_paths() -> list[Path]:
    """URDFs of distractor objects from ``pybullet_data``: ``random_urdfs/*/*.urdf`` plus a duck, a teddy,
    a mug, a lego brick and a jenga block (those present), sorted; each checked to exist.

    Raises:
        FileNotFoundError: if ``pybullet_data`` has none of them.
    """

    root = Path(pybullet_data.getDataPath())
    paths = set((root / "random_urdfs").glob("*/*.urdf"))
    paths.update(root / extra for extra in _DISTRACTOR_EXTRAS if (root / extra).is_file())
    paths = sorted(p for p in paths if p.is_file())
    if not paths:
        raise FileNotFoundError(f"no distractor URDFs under {root}; reinstall pybullet (pip install pybullet==3.2.7)")
    return paths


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
            axis = _readonly(axis / np.linalg.norm(axis))
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), k]))
        samples = np.asarray(
            trimesh.sample.sample_surface(mesh, max(_MIN_SAMPLES, _SAMPLES_PER_POINT * num_points), seed=rng)[0]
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
                points=_readonly(points),
                T_design_obj=None,
                symmetry_offset=_readonly(np.zeros(3)) if symmetric else None,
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
def _mesh_catalog(folder: str, sha1: str, num_points: int, seed: int) -> tuple[tuple[Instance, str], ...]:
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
