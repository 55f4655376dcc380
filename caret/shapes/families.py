"""The four parametric families (drill, bottle, camera, sprayer) and the instances made from them.

Each family draws proportions and part styles from a seed and returns watertight parts in the design frame;
:func:`make_instance` joins them, draws the authoring frame and samples the surface points.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import trimesh
from matplotlib.path import Path as _MplPath
from scipy.spatial.transform import Rotation

from caret.geometry import apply_transform_np, make_transform_np
from caret.rotations import cube_rotations
from caret.shapes.core import (
    CATEGORIES,
    FRAMES,
    MAX_FACES,
    MIN_SURFACE_SAMPLES,
    ORIGINS,
    SAMPLES_PER_POINT,
    Instance,
    check_category,
    check_frames,
    diameter_of,
    farthest_point_sampling,
    readonly_array,
)

PREALIGNED_MAX_DEG = 10.0
"""Largest rotation between the design axes and a ``"prealigned"`` authoring frame, degrees."""

SIZE_RANGES: dict[str, tuple[int, float, float]] = {
    "drill": (0, 0.18, 0.30),  # length along x (back of the motor to the chuck or bit)
    "bottle": (2, 0.15, 0.32),  # height
    "camera": (1, 0.10, 0.16),  # width
    "sprayer": (2, 0.20, 0.30),  # height
}
"""Real-world size of each family: ``category -> (design axis, min, max)`` in metres."""

_SECTIONS = 40  # segments around a profile of revolution (a multiple of 4: symmetric bounding boxes)
_DESIGN_SAMPLES = 12000  # surface samples per family instance, before burying and farthest-point sampling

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
    check_category(category)
    check_frames(frames)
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
    candidates = design_samples[: max(MIN_SURFACE_SAMPLES, SAMPLES_PER_POINT * int(num_points))]
    samples = apply_transform_np(T_obj_design, candidates)
    count = min(int(num_points), len(samples))
    points = samples[farthest_point_sampling(samples, count)].astype(np.float32)
    symmetric = category == "bottle"
    return Instance(
        category=category,
        instance_id=f"{category}_{int(index):03d}",
        mesh=mesh,
        symmetric=symmetric,
        symmetry_axis=readonly_array(R.T @ np.array([0.0, 0.0, 1.0])) if symmetric else None,
        diameter=diameter_of(mesh.vertices),
        points=readonly_array(points),
        T_design_obj=readonly_array(T_design_obj),
        symmetry_offset=readonly_array(T_obj_design[:3, 3].copy()) if symmetric else None,
        index=int(index),
        seed=int(seed),
        origin=origin,
        frames=frames,
        params=dict(params),
    )
