"""Figures for the notebooks and reports (matplotlib; headless-safe).

Each function draws into a new figure (or given axes) and returns the figure, so a notebook shows it
and a command saves it with :func:`save_figure`.
"""

from __future__ import annotations

import html
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import numpy as np
import torch
import trimesh
from matplotlib.colors import to_hex, to_rgb, to_rgba
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from trimesh.viewer.notebook import scene_to_html

from caret.geometry import apply_transform_np, project_np
from caret.io import atomic_path

if TYPE_CHECKING:
    from caret.race import RaceHistory

REPRESENTATION_COLOURS = {"quat": "tab:red", "6d": "tab:blue", "9d": "tab:green"}


def save_figure(fig: plt.Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` atomically (a temporary file renamed into place); returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=dpi, bbox_inches="tight")
    return path


def plot_race(results: dict[str, RaceHistory]) -> plt.Figure:
    """Training loss and validation median angle error against steps, one line per representation."""
    fig, (ax_loss, ax_err) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, h in results.items():
        colour = REPRESENTATION_COLOURS.get(name)
        ax_loss.plot(h.steps, h.train_loss, label=name, color=colour)
        ax_err.plot(h.steps, h.val_median_deg, label=name, color=colour)
    ax_loss.set(xlabel="training step", ylabel="PLoss (train)", yscale="log", title="loss")
    ax_err.set(xlabel="training step", ylabel="median angle error (deg)", yscale="log", title="validation error")
    for ax in (ax_loss, ax_err):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return fig


def plot_error_histograms(results: dict[str, RaceHistory], bins: int = 36) -> plt.Figure:
    """Histograms of the final validation angle errors (degrees), one row per representation."""
    fig, axes = plt.subplots(1, len(results), figsize=(3.4 * len(results), 3), sharey=True, squeeze=False)
    for ax, (name, h) in zip(axes[0], results.items()):
        ax.hist(h.final_errors_deg.numpy(), bins=np.linspace(0, 180, bins + 1), color=REPRESENTATION_COLOURS.get(name))
        ax.set(title=name, xlabel="angle error (deg)", yscale="log")
    axes[0][0].set_ylabel("count")
    fig.tight_layout()
    return fig


def _arrow(ax, vector, colour: str, label: str, style: str = "-") -> None:
    v = np.asarray(vector, dtype=float)
    ax.quiver(0, 0, 0, *v, color=colour, linestyle=style, arrow_length_ratio=0.08, linewidth=2)
    ax.text(*(1.08 * v), label, color=colour)


def plot_gram_schmidt(a1: torch.Tensor, a2: torch.Tensor, frame: torch.Tensor) -> plt.Figure:
    """The two raw 6D vectors ``a1, a2`` (dashed) and the orthonormal frame ``b1, b2, b3`` they give.

    Args:
        a1: ``(3,)`` first raw vector.
        a2: ``(3,)`` second raw vector.
        frame: ``(3, 3)`` rotation whose columns are ``b1, b2, b3``.
    """
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    _arrow(ax, a1, "tab:gray", "a1", "--")
    _arrow(ax, a2, "tab:olive", "a2", "--")
    for i, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        _arrow(ax, frame[:, i], colour, f"b{i + 1}")
    limit = float(max(1.0, a1.abs().max(), a2.abs().max()))
    ax.set(xlim=(-limit, limit), ylim=(-limit, limit), zlim=(-limit, limit), xlabel="x", ylabel="y", zlabel="z")
    ax.set_title("Gram-Schmidt: raw vectors (dashed) -> frame")
    return fig


# ---- meshes (notebook 02) ----


def _finish_point_axes(ax, point_sets: list, elev: float, azim: float, title: str | None) -> None:
    """Common end of the 3D point plots: the origin's frame, equal axes, the view, labels and title."""
    every = np.vstack(list(point_sets) + [np.zeros((1, 3))])
    draw_frame(ax, length=0.25 * float(np.ptp(every, 0).max()))
    _set_equal_3d(ax, every)
    ax.view_init(elev=elev, azim=azim)
    ax.set(xlabel="x", ylabel="y", zlabel="z")
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=9)


# Category meshes in their object or design frames: matplotlib (static, headless), trimesh's HTML viewer
# (self-contained, no server, no browser needed to write it) and meshcat (interactive, JupyterLab).
# trimesh and meshcat are imported inside the functions.

from collections.abc import Sequence  # noqa: E402

CATEGORY_COLOURS = {"drill": "#d9822b", "bottle": "#2b8cd9", "camera": "#555a64", "sprayer": "#3fb36b"}
"""One colour per category (matplotlib colour strings)."""

_LIGHT = np.array([0.35, -0.5, 0.8]) / np.linalg.norm([0.35, -0.5, 0.8])


def _in_frame(instance, points: np.ndarray, frame: str) -> np.ndarray:
    """``(N, 3)`` object-frame ``points`` of ``instance`` in ``frame`` ("object" or "design"), float64."""
    points = np.asarray(points, dtype=np.float64)
    if frame == "object":
        return points
    if frame == "design":
        if instance.T_design_obj is None:
            raise ValueError(f"{instance.instance_id} has no design frame (a loaded mesh): use frame='object'")
        return apply_transform_np(instance.T_design_obj, points)
    raise ValueError(f"frame must be 'object' or 'design', got {frame!r}")


def _instance_vertices(instance, frame: str) -> np.ndarray:
    """``(V, 3)`` vertices of an instance's mesh in ``frame`` ("object" or "design")."""
    return _in_frame(instance, instance.mesh.vertices, frame)


def _set_equal_3d(ax, points: np.ndarray, pad: float = 0.05) -> None:
    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-6) * (1 + pad)
    ax.set(
        xlim=(centre[0] - half, centre[0] + half),
        ylim=(centre[1] - half, centre[1] + half),
        zlim=(centre[2] - half, centre[2] + half),
    )
    ax.set_box_aspect((1, 1, 1))


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, colour: str = "tab:gray", alpha: float = 1.0) -> None:
    """Draw a triangle mesh on 3D axes with flat Lambert shading (a fixed light from above the viewer).

    Args:
        ax: matplotlib 3D axes.
        vertices: ``(V, 3)`` metres, in the frame the axes show.
        faces: ``(F, 3)`` vertex indices.
        colour: base colour.
        alpha: opacity.
    """

    triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs(normals @ _LIGHT)
    rgb = np.clip(np.asarray(to_rgb(colour))[None] * shade[:, None], 0, 1)
    collection = Poly3DCollection(triangles, facecolors=np.hstack([rgb, np.full((len(rgb), 1), alpha)]), linewidths=0)
    ax.add_collection3d(collection)


def draw_frame(ax, T: np.ndarray | None = None, length: float = 0.05, label: str = "") -> None:
    """Draw a coordinate frame (x red, y green, z blue) on 3D axes.

    Args:
        ax: matplotlib 3D axes.
        T: ``(4, 4)`` pose of the frame in the axes' frame (``None``: the axes' own origin and axes).
        length: arrow length, metres.
        label: text at the origin.
    """
    T = np.eye(4) if T is None else np.asarray(T, dtype=np.float64)
    origin = T[:3, 3]
    for k, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        ax.quiver(*origin, *(length * T[:3, k]), color=colour, linewidth=1.8, arrow_length_ratio=0.15)
    if label:
        ax.text(*origin, label, fontsize=7)


def plot_meshes(
    instances: Sequence,
    *,
    frame: str = "object",
    ncols: int = 4,
    size: float = 2.6,
    titles: Sequence[str] | None = None,
    show_frame: bool = True,
    elev: float = 18.0,
    azim: float = -60.0,
) -> plt.Figure:
    """A grid of shaded meshes, one instance per panel, each with the frame's axes at its origin.

    Args:
        instances: :class:`caret.shapes.Instance` objects.
        frame: ``"object"`` (the authoring frame the vertices are stored in) or ``"design"``.
        ncols: panels per row.
        size: inches per panel.
        titles: one per instance (default: the instance id and its size).
        show_frame: draw the frame's x/y/z axes (red/green/blue) at its origin.
        elev, azim: the view, degrees.
    """
    n = len(instances)
    ncols = max(1, min(ncols, n))
    nrows = -(-n // ncols)
    fig = plt.figure(figsize=(size * ncols, size * nrows))
    for k, inst in enumerate(instances):
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
        ax.computed_zorder = False  # draw in order: the frame's arrows stay visible over the mesh
        vertices = _instance_vertices(inst, frame)
        draw_mesh(ax, vertices, inst.mesh.faces, CATEGORY_COLOURS.get(inst.category, "tab:gray"))
        if show_frame:
            draw_frame(ax, length=0.3 * inst.diameter)
        _set_equal_3d(ax, np.vstack([vertices, np.zeros((1, 3))]))
        ax.view_init(elev=elev, azim=azim)
        ax.set_axis_off()
        title = (
            titles[k]
            if titles is not None
            else f"{inst.instance_id}\n{len(inst.mesh.faces)} faces, d = {inst.diameter * 100:.0f} cm"
        )
        ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return fig


def plot_overlay(
    instances: Sequence,
    *,
    frame: str = "object",
    ax=None,
    title: str | None = None,
    max_points: int = 300,
    elev: float = 18.0,
    azim: float = -60.0,
) -> plt.Figure:
    """Several instances' surface points in one set of axes, one colour each, with the frame at the origin.

    In object frames under ``frames="scattered"`` the instances point every which way; in the design frame
    they overlap: that common frame is what CaRET's canonical module has to learn (thesis 4.1.3).

    Args:
        instances: :class:`caret.shapes.Instance` objects.
        frame: ``"object"`` or ``"design"``.
        ax: 3D axes to draw into (default: a new figure).
        title: the axes' title.
        max_points: points drawn per instance (the first of the farthest-point samples: evenly spread).
        elev, azim: the view, degrees.
    """
    if ax is None:
        fig = plt.figure(figsize=(4.5, 4.5))
        ax = fig.add_subplot(projection="3d")
    fig = ax.figure
    cmap = plt.get_cmap("tab10")
    every = []
    for k, inst in enumerate(instances):
        pts = _in_frame(inst, inst.points[:max_points], frame)
        ax.scatter(*pts.T, s=2, color=cmap(k % 10), label=inst.instance_id, depthshade=False)
        every.append(pts)
    _finish_point_axes(ax, every, elev, azim, title)
    return fig


def _scene(instances: Sequence, frame: str, spacing: float | None):
    """A ``trimesh.Scene`` with the instances in a row along y, coloured by category, and their transforms."""

    scene = trimesh.Scene()
    gap = spacing if spacing is not None else 1.2 * max(inst.diameter for inst in instances)
    poses = []
    for k, inst in enumerate(instances):
        mesh = inst.mesh.copy()
        mesh.visual.face_colors = (np.array(to_rgba(CATEGORY_COLOURS.get(inst.category, "tab:gray"))) * 255).astype(
            np.uint8
        )
        T = np.eye(4) if frame == "object" else np.array(inst.T_design_obj, dtype=np.float64)
        if frame not in ("object", "design") or T is None:
            raise ValueError(f"frame must be 'object' or 'design' (a loaded mesh has only 'object'), got {frame!r}")
        T[1, 3] += k * gap
        scene.add_geometry(mesh, node_name=inst.instance_id, transform=T)
        poses.append(T)
    return scene, poses


def mesh_scene_html(
    instances: Sequence, *, frame: str = "design", spacing: float | None = None, height: int = 420
) -> str:
    """A self-contained interactive 3D view (trimesh's three.js viewer) as an ``<iframe>`` string.

    Needs neither a server nor a browser to make (show it with ``IPython.display.HTML``, or write it to a
    file): the static counterpart of :func:`show_meshcat`.

    Args:
        instances: :class:`caret.shapes.Instance` objects, laid out in a row along y.
        frame: ``"object"`` or ``"design"``.
        spacing: distance between neighbours, metres (default: 1.2 times the largest diameter).
        height: pixels.
    """

    scene, _ = _scene(instances, frame, spacing)
    page = scene_to_html(scene)
    return f'<iframe srcdoc="{html.escape(page, quote=True)}" width="100%" height="{int(height)}" frameborder="0"></iframe>'


def show_meshcat(instances: Sequence, *, frame: str = "design", spacing: float | None = None, vis=None):
    """Draw instances into a meshcat viewer (interactive, in JupyterLab) and return the viewer.

    ``meshcat.Visualizer()`` starts a zmq server subprocess; drawing works headless. Never call ``open()``
    or ``wait()`` in a script or CI (they need a browser); show ``vis.jupyter_cell()`` in a notebook, and end
    the server with :func:`close_meshcat`.

    Args:
        instances: :class:`caret.shapes.Instance` objects, laid out in a row along y.
        frame: ``"object"`` or ``"design"``.
        spacing: distance between neighbours, metres.
        vis: an existing ``meshcat.Visualizer`` (default: a new one).
    """
    import meshcat  # optional (pip install -e ".[viewer]"): imported only when the viewer is asked for
    import meshcat.geometry as g

    vis = meshcat.Visualizer() if vis is None else vis
    scene, poses = _scene(instances, frame, spacing)
    for inst, T in zip(instances, poses):
        colour = int(to_hex(CATEGORY_COLOURS.get(inst.category, "tab:gray"))[1:], 16)
        geometry = g.TriangularMeshGeometry(
            np.asarray(inst.mesh.vertices, dtype=np.float32), np.asarray(inst.mesh.faces, dtype=np.uint32)
        )
        node = vis["caret"][inst.instance_id]
        node.set_object(geometry, g.MeshLambertMaterial(color=colour))
        node.set_transform(T)  # meshcat takes 4x4 matrices directly (no quaternion order to convert)
    return vis


def close_meshcat(vis) -> None:
    """End a meshcat viewer's server subprocess (``Visualizer.close()`` raises AttributeError in 0.3.2)."""
    proc = getattr(getattr(vis, "window", None), "server_proc", None)
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


def interactive_3d_available() -> bool:
    """Whether to offer an interactive meshcat view rather than a static one.

    ``CARET_MESHCAT=1`` / ``0`` decides outright. Otherwise: yes only in a kernel started by Jupyter
    (``JPY_SESSION_NAME`` is set) on a machine with a display (macOS, Windows, or ``DISPLAY`` /
    ``WAYLAND_DISPLAY`` set) and not under CI (``CI`` unset). Headless runs (nbmake, CI, a server without a
    display) get the static view. Either way nothing waits for a browser: meshcat's ``open()`` and ``wait()``
    are never called.
    """

    forced = os.environ.get("CARET_MESHCAT", "").strip().lower()
    if forced:
        return forced in {"1", "true", "yes", "on"}
    if not os.environ.get("JPY_SESSION_NAME") or os.environ.get("CI"):
        return False
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# ---- scenes and datasets (notebook 03) ----


def draw_pose_axes(
    rgb: np.ndarray, T_cam_obj: np.ndarray, K: np.ndarray, length: float = 0.05, thickness: int = 1
) -> np.ndarray:
    """A copy of ``rgb`` with the object frame's axes drawn (x red, y green, z blue) at pose ``T_cam_obj``.

    Args:
        rgb: (H, W, 3) uint8.
        T_cam_obj: (4, 4) pose, metres.
        K: (3, 3) intrinsics.
        length: axis length, metres.
    """

    out = np.ascontiguousarray(rgb).copy()
    points = apply_transform_np(T_cam_obj, np.vstack((np.zeros(3), np.eye(3) * length)))
    if (points[:, 2] <= 1e-3).any():
        return out
    uv = project_np(points, K)
    origin = tuple(int(round(c)) for c in uv[0])
    for end, colour in zip(uv[1:], ((255, 0, 0), (0, 200, 0), (0, 80, 255))):
        cv2.line(out, origin, tuple(int(round(c)) for c in end), colour, thickness, cv2.LINE_AA)
    return out


def overlay_predictions(
    rgb: np.ndarray,
    K: np.ndarray,
    T_est: np.ndarray,
    points: np.ndarray,
    categories: Sequence[str],
    T_gt: np.ndarray | None = None,
) -> np.ndarray:
    """A copy of ``rgb`` with each object's model points projected under its *estimated* pose, in its
    category's colour, the estimated frame's axes, and (when ``T_gt`` is given) a white cross on the true origin.

    Args:
        rgb: (H, W, 3) uint8.
        K: (3, 3) intrinsics.
        T_est: (n, 4, 4) estimated ``T_cam_obj``, metres.
        points: (n, P, 3) object-frame model points.
        categories: n category names (for the colours).
        T_gt: optional (n, 4, 4) true poses.
    """

    out = np.ascontiguousarray(rgb).copy()
    H, W = out.shape[:2]
    for k, category in enumerate(categories):
        colour = tuple(int(255 * c) for c in mcolors.to_rgb(CATEGORY_COLOURS.get(category, "white")))
        cam = apply_transform_np(T_est[k], points[k])
        cam = cam[cam[:, 2] > 1e-3]
        uv = np.rint(project_np(cam, K)).astype(int)
        uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)]
        out[uv[:, 1], uv[:, 0]] = colour
        out = draw_pose_axes(out, T_est[k], K, length=0.04)
        if T_gt is not None and T_gt[k][2, 3] > 1e-3:
            u, v = project_np(T_gt[k][:3, 3], K)
            cv2.drawMarker(out, (int(round(u)), int(round(v))), (255, 255, 255), cv2.MARKER_CROSS, 7, 1)
    return out


def plot_rotation_histograms(
    histograms: dict[str, Sequence[int]], bins: Sequence[float], *, ax=None, title: str = "rotation error"
) -> plt.Figure:
    """Rotation-error histograms side by side (the thesis's Fig. 5.14-5.15: flips pile up near 180 degrees).

    Args:
        histograms: ``{label: counts}``, one count per bin.
        bins: the bins' edges, degrees (``len(counts) + 1``).
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.2))
    edges = np.asarray(bins, float)
    width = np.diff(edges) / (len(histograms) + 1)
    for k, (label, counts) in enumerate(histograms.items()):
        counts = np.asarray(counts, float)
        ax.bar(
            edges[:-1] + (k + 0.5) * width,
            counts / max(counts.sum(), 1),
            width=width,
            align="edge",
            label=f"{label} (n={int(counts.sum())})",
        )
    ax.set(xlabel="rotation error (degrees)", ylabel="fraction of objects", title=title, xticks=edges[::3])
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.figure.tight_layout()
    return ax.figure


def _labels(labels: np.ndarray, background: int) -> np.ndarray:
    """Label image as floats with the background as NaN, so that it is drawn white in every panel."""
    labels = np.asarray(labels, float)
    return np.where(labels == background, np.nan, labels)


def plot_frame(frame) -> plt.Figure:
    """A rendered frame's annotations side by side: RGB with boxes and pose axes, depth, class and
    instance segmentation (``frame`` is a :class:`caret.scenes.Frame`)."""
    rgb = frame.rgb
    for obj in frame.objects:
        rgb = draw_pose_axes(rgb, obj.T_cam_obj, frame.K, length=0.04)
    fig, axes = plt.subplots(1, 4, figsize=(15, 4))
    axes[0].imshow(rgb)
    for obj in frame.objects:
        x, y, w, h = obj.bbox_visib
        if w >= 0:
            axes[0].add_patch(plt.Rectangle((x - 0.5, y - 0.5), w + 1, h + 1, fill=False, color="yellow", lw=1))
            axes[0].text(x, y - 2, f"{obj.category} {obj.visib_fract:.0%}", color="yellow", fontsize=7)
    depth = np.where(frame.depth > 0, frame.depth, np.nan)
    im = axes[1].imshow(depth, cmap="viridis")
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="z (m)")
    axes[2].imshow(_labels(frame.class_mask, background=0), cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
    axes[3].imshow(_labels(frame.instance_mask, background=-1), cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
    for ax, title in zip(
        axes, ("RGB, visible boxes, object axes", "depth", "class segmentation", "instance segmentation")
    ):
        ax.set_title(title)
        ax.axis("off")
    fig.tight_layout()
    return fig


def plot_targets(sample: dict) -> plt.Figure:
    """A training sample and its targets: image, segmentation (128), z-map (64) and origin heatmap (32)."""
    fig, axes = plt.subplots(1, 4, figsize=(15, 4))
    axes[0].imshow(sample["image"].permute(1, 2, 0).numpy())
    axes[1].imshow(_labels(sample["seg"].numpy(), background=0), cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
    zmap = (sample["zmap"] * sample["zmask"]).amax(0).numpy()
    im = axes[2].imshow(np.where(sample["zmask"].any(0).numpy(), zmap, np.nan), cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=axes[2], fraction=0.046, label="origin z (m)")
    axes[3].imshow(sample["heatmap"].amax(0).numpy(), cmap="magma", vmin=0, vmax=1, interpolation="nearest")
    for ax, title in zip(axes, ("image", "seg target", "z-map target", "origin heatmap target")):
        ax.set_title(title)
        ax.axis("off")
    fig.tight_layout()
    return fig


def image_mosaic(images: list[np.ndarray], columns: int = 4) -> np.ndarray:
    """Tile equally sized (H, W, 3) uint8 images into one array, row by row (blank tiles fill the last row)."""
    if not images:
        raise ValueError("image_mosaic needs at least one image")
    rows = -(-len(images) // columns)
    blank = np.full_like(images[0], 255)
    tiles = list(images) + [blank] * (rows * columns - len(images))
    return np.vstack([np.hstack(tiles[r * columns : (r + 1) * columns]) for r in range(rows)])


def plot_visibility(visib_fractions: np.ndarray) -> plt.Figure:
    """Histogram of annotated objects' visible fractions, with the share occluded by more than 40%."""
    v = np.asarray(visib_fractions, float)
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.hist(v, bins=np.linspace(0, 1, 21), color="tab:blue")
    ax.axvline(0.6, color="tab:red", ls="--", label=f"> 40% occluded: {np.mean(v < 0.6):.0%} of {v.size}")
    ax.set(xlabel="visible fraction", ylabel="objects", title="occlusion over a batch of frames")
    ax.legend()
    fig.tight_layout()
    return fig


# ---- training (notebook 07) ----


def plot_training_log(log: list[dict]) -> plt.Figure:
    """Every loss term of a training log (``caret.train.train``'s return value, its log.jsonl, or a checkpoint's
    :func:`caret.train.training_history`) per epoch; terms that are zero throughout (a head the model does not
    have) are left out, epochs that do not train a term (e.g. first-stage epochs) leave a gap in its line, and a
    dotted line marks where a run started from the one before (``run``)."""
    epochs = [row["epoch"] for row in log]
    terms = sorted(
        {k for row in log for k in row if k.startswith("loss_") and row[k]}
    )  # over every row: runs may differ
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for key in terms:
        values = [
            row[key] if row.get(key, 0) > 0 else float("nan") for row in log
        ]  # a term an epoch does not train: a gap
        ax.plot(
            epochs, values, label=key[5:], lw=2.5 if key == "loss_total" else 1.2, marker=".", ms=3
        )  # a lone epoch shows
    for before, row in zip(log, log[1:]):
        if row.get("run", 0) != before.get("run", 0):
            ax.axvline(before["epoch"] + 0.5, color="0.4", ls=":", lw=1)
            ax.annotate(
                f"run {row['run'] + 1}",
                (before["epoch"] + 0.5, 1),
                xycoords=("data", "axes fraction"),
                fontsize=7,
                va="top",
                ha="left",
            )
    ax.set(xlabel="epoch", ylabel="loss (mean over the epoch)", yscale="log", title="training")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return fig


# ---- notebook 04 ----


def plot_point_sets(
    point_sets: Sequence,
    *,
    labels: Sequence[str] | None = None,
    ax=None,
    title: str | None = None,
    max_points: int = 300,
    elev: float = 18.0,
    azim: float = -60.0,
) -> plt.Figure:
    """Several point sets, already in one common frame (e.g. the canonical frame), overlaid in one 3D axes.

    Like :func:`plot_overlay`, but for points that have been mapped by any transform (``T_canon_obj``),
    with the frame's axes drawn at its origin.

    Args:
        point_sets: ``(N_k, 3)`` arrays or tensors, metres.
        labels: one per set (legend entries).
        ax: 3D axes to draw into (default: a new figure).
        title: the axes' title.
        max_points: points drawn per set (the first ones: farthest-point samples are evenly spread).
        elev, azim: the view, degrees.
    """
    if ax is None:
        fig = plt.figure(figsize=(4.5, 4.5))
        ax = fig.add_subplot(projection="3d")
    cmap = plt.get_cmap("tab10")
    every = []
    for k, pts in enumerate(point_sets):
        pts = np.asarray(torch.as_tensor(pts).detach().cpu().double())[:max_points]
        ax.scatter(*pts.T, s=2, color=cmap(k % 10), label=None if labels is None else labels[k], depthshade=False)
        every.append(pts)
    _finish_point_axes(ax, every, elev, azim, title)
    return ax.figure


def plot_curves(
    curves: dict, *, ax=None, xlabel: str = "step", ylabel: str = "", title: str = "", log: bool = False
) -> plt.Figure:
    """Named curves over steps: ``{label: y}`` or ``{label: (x, y)}``; ``log`` for a log y axis."""
    if ax is None:
        _, ax = plt.subplots(figsize=(5.5, 3.2))
    for label, values in curves.items():
        x, y = values if isinstance(values, tuple) else (np.arange(len(values)), values)
        ax.plot(x, np.maximum(np.asarray(y, float), 1e-12) if log else y, label=label)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if log:
        ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.figure.tight_layout()
    return ax.figure


# ---- notebook 05 ----


def plot_pixel_accuracy(
    thresholds, curves: dict, *, ax=None, cell: float | None = None, title: str = "heatmap pixel accuracy"
) -> plt.Figure:
    """Heatmap pixel accuracy against the pixel-distance threshold (thesis Fig. 5.12).

    Args:
        thresholds: ``(T,)`` thresholds, image pixels.
        curves: ``{label: (T,) accuracies}`` (e.g. from :func:`caret.metrics.pixel_accuracy_curve`), or
            ``{label: ((T,) accuracies, n)}`` to show the number of predictions in the legend.
        ax: axes to draw into (default: a new figure).
        cell: the side of one heatmap pixel in image pixels, drawn as a dotted line (quantisation scale).
        title: axes title.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(5.5, 3.4))
    x = np.asarray(thresholds, float)
    for label, values in curves.items():
        y, n = values if isinstance(values, tuple) else (values, None)
        ax.plot(x, 100 * np.asarray(y, float), label=label if n is None else f"{label} (n={n})")
    if cell is not None:
        ax.axvline(cell, color="k", ls=":", lw=1, label=f"one heatmap pixel ({cell:g} px)")
    ax.set(
        xlabel="threshold (image pixels)", ylabel="accuracy (%)", title=title, ylim=(0, 102), xlim=(x.min(), x.max())
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.figure.tight_layout()
    return ax.figure


# ---- notebook 06 ----


def plot_rotation_predictions(
    images,
    K,
    T_true,
    T_pred,
    points,
    *,
    titles: Sequence[str] | None = None,
    columns: int = 4,
    max_points: int = 60,
) -> plt.Figure:
    """Rotation estimates over their images: the object's points projected at the true pose (green) and at
    the estimated one (red), one panel per image (CaRE, notebook 06).

    Args:
        images: ``(M, H, W, 3)`` uint8 (array or tensor).
        K: ``(3, 3)`` intrinsics.
        T_true: ``(M, 4, 4)`` true ``T_cam_obj``.
        T_pred: ``(M, 4, 4)`` estimated ``T_cam_obj`` (e.g. :func:`caret.care.pivot_poses` of a rotation estimate).
        points: ``(M, N, 3)`` each object's points in its authoring frame, metres.
        titles: one per panel.
        columns: panels per row.
        max_points: points drawn per object (the first ones: farthest-point samples are evenly spread).
    """
    images = np.asarray(torch.as_tensor(images).cpu())
    K = np.asarray(torch.as_tensor(K, dtype=torch.float64).cpu())
    T_true = np.asarray(torch.as_tensor(T_true, dtype=torch.float64).cpu())
    T_pred = np.asarray(torch.as_tensor(T_pred, dtype=torch.float64).cpu())
    points = np.asarray(torch.as_tensor(points, dtype=torch.float64).cpu())[:, :max_points]
    M, H, W = images.shape[:3]
    rows = -(-M // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(2.4 * columns, 2.5 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.axis("off")
        if k >= M:
            continue
        ax.imshow(images[k])
        for T, colour in ((T_true[k], "tab:green"), (T_pred[k], "tab:red")):
            uv = project_np(apply_transform_np(T, points[k]), K)
            ax.scatter(uv[:, 0], uv[:, 1], s=7, color=colour, alpha=0.8, linewidths=0)
        ax.set(xlim=(-0.5, W - 0.5), ylim=(H - 0.5, -0.5))
        if titles is not None:
            ax.set_title(titles[k], fontsize=8)
    fig.suptitle("green: true pose, red: estimate (the centre kept at its known place)", fontsize=9)
    fig.tight_layout()
    return fig
