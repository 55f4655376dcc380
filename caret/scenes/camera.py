"""The camera: OpenCV poses and intrinsics to pybullet's OpenGL view and projection, depth buffers, silhouettes, BOP boxes.

Pure functions; pybullet's OpenGL camera (y up, z backward) is converted here and nowhere else.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import pybullet
from scipy.spatial.transform import Rotation

from caret.geometry import make_transform_np, project_np

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Camera-axis flip between OpenCV (x right, y down, z forward) and OpenGL (x right, y up, z backward)."""

TINYRENDERER_ROW_OFFSET = 1.0
"""TinyRenderer samples image rows one pixel off from OpenGL's convention (columns are exact): measured
by rendering spheres at known camera-frame points, and checked by ``tests/test_scenes.py``."""


# ---------------------------------------------------------------------------------------------
# Camera conversions (pure functions)
# ---------------------------------------------------------------------------------------------


def look_at(
    eye: np.ndarray, target: np.ndarray, roll: float = 0.0, up: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera at ``eye`` looking at ``target``.

    Args:
        eye: (3,) camera position in the world, metres.
        target: (3,) point the optical axis passes through.
        roll: rotation about the optical axis, radians.
        up: world direction that appears "up" in the image (before roll); must not be parallel to the view.

    Returns:
        (4, 4) float64 ``T_world_cam``: columns of its rotation are the camera's x (right), y (down) and
        z (forward) axes in world coordinates.
    """
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return make_transform_np(np.stack((right, down, forward), axis=1), eye)


def opengl_view(T_cam_world: np.ndarray) -> list[float]:
    """pybullet's view matrix (column-major 16 floats) for an OpenCV camera with extrinsics ``T_cam_world``."""
    return (OPENCV_TO_OPENGL @ T_cam_world).T.ravel().tolist()


def opengl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> list[float]:
    """pybullet's projection matrix (column-major 16 floats) that renders like the pinhole camera ``K``.

    The textbook conversion from ``K`` would shift the principal point by half a pixel (OpenGL puts pixel
    centres at half-integers); TinyRenderer, as measured, needs no shift for columns and a whole pixel for
    rows (:data:`TINYRENDERER_ROW_OFFSET`). With these, a camera-frame point projected with ``K`` lands on
    the centre of its rendered pixels.
    """
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2], K[1, 2] + TINYRENDERER_ROW_OFFSET
    proj = np.array(
        [
            [2 * fx / width, 0.0, 1 - 2 * cx / width, 0.0],
            [0.0, 2 * fy / height, 2 * cy / height - 1, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return proj.T.ravel().tolist()


def depth_from_buffer(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """z-depth in metres from an OpenGL depth buffer in [0, 1]; 0 where the buffer is 1 (background)."""
    buffer = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * buffer)
    return np.where(buffer >= 1.0, 0.0, z).astype(np.float32)


def pose_matrix(position: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """(4, 4) float64 transform from a pybullet position and (x, y, z, w) quaternion."""
    return make_transform_np(np.asarray(pybullet.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3), position)


def matrix_to_quat_xyzw(R: np.ndarray) -> list[float]:

    return Rotation.from_matrix(R).as_quat().tolist()


def box_xywh(mask: np.ndarray) -> list[int]:
    """BOP box ``[x, y, w, h]`` of a boolean mask (:func:`bop_box`), ``[-1, -1, -1, -1]`` when it is empty."""
    ys, xs = np.nonzero(mask)
    return bop_box(xs, ys)


def bop_box(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP's box of pixel coordinates, unclipped: ``[x_min, y_min, x_max - x_min, y_max - y_min]`` (bop_toolkit's
    ``calc_2d_bbox``: one pixel wide is ``w = 0``); ``[-1, -1, -1, -1]`` when there are none."""
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def silhouette_pixels(
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int] | None = None,
    subpixels: int = 16,
) -> np.ndarray:
    """Every pixel whose centre the unoccluded, projected mesh covers, also outside the image (BOP's
    ``px_count_all`` and ``bbox_obj`` count the truncated part of a silhouette too).

    The camera-facing triangles are projected with ``K`` and filled one by one (``cv2.fillPoly`` on many polygons
    would apply the even-odd rule and punch holes where triangles overlap) on a canvas ``subpixels`` times finer
    than the image, around the projection only; a pixel is covered when the canvas is filled at its centre
    (integer coordinates, as ``K`` has them). OpenCV fills every canvas cell an edge touches, so the silhouette
    grows by at most ``1 / subpixels`` pixel (a 1/16 pixel rim by default: 0.3% of a 40-pixel object's area).
    For a closed, consistently wound mesh the camera-facing triangles cover the silhouette; other meshes are
    filled with every triangle. Triangles that reach behind the camera are left out.

    Args:
        vertices_cam: (V, 3) vertices in the camera frame, metres.
        faces: (F, 3) vertex indices.
        K: (3, 3) intrinsics.
        image_size: ``(W, H)``: count only pixels in ``[-W, 2W) x [-H, 2H)``, the canvas on which bop_toolkit's
            ``calc_gt_info.py`` renders, and leave out triangles far beyond it (a mesh that reaches the camera
            plane projects without bound). ``None``: no limit.
        subpixels: canvas cells per pixel side (lowered for projections more than a few hundred pixels wide).

    Returns:
        (P, 2) int64 ``(u, v)`` pixel coordinates, each covered pixel once; empty when nothing projects.
    """
    v = vertices_cam[faces]  # (F, 3, 3)
    keep = (v[..., 2] > 1e-3).all(axis=1)
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    facing = (normals * v[:, 0]).sum(-1) < 0
    if facing[keep].any() and (~facing[keep]).any():  # consistently wound: the facing half suffices
        keep &= facing
    uv = project_np(v[keep], K)  # (F', 3, 2) pixels
    if image_size is not None:
        size = np.asarray(image_size)
        uv = uv[((uv > -8 * size) & (uv < 9 * size)).all(axis=(1, 2))]  # no fixed-point overflow below
    if not len(uv):
        return np.zeros((0, 2), np.int64)
    lo = np.floor(uv.reshape(-1, 2).min(0)).astype(np.int64)
    hi = np.ceil(uv.reshape(-1, 2).max(0)).astype(np.int64)
    if image_size is not None:
        lo, hi = np.maximum(lo, -size), np.minimum(hi, 2 * size - 1)
        if (hi < lo).any():
            return np.zeros((0, 2), np.int64)
    extent = hi - lo + 1  # pixels (w, h) of the canvas
    f = int(max(1, min(subpixels, 8192 // int(extent.max()))))  # canvas side <= 8192 cells (unless > 8192 pixels)
    canvas = np.zeros((int(extent[1]) * f, int(extent[0]) * f), np.uint8)
    shift = 4  # fixed-point bits of the canvas coordinates
    cells = np.round((uv - lo) * f * (1 << shift)).astype(np.int32)
    for triangle in cells:
        cv2.fillConvexPoly(canvas, triangle, 1, cv2.LINE_8, shift)
    rows, cols = np.nonzero(canvas[::f, ::f])  # the cells at the pixel centres
    return np.stack([cols + lo[0], rows + lo[1]], axis=1)


def silhouette(vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The part of :func:`silhouette_pixels` inside a ``width`` x ``height`` image, as an (H, W) bool mask."""
    return pixels_to_mask(silhouette_pixels(vertices_cam, faces, K, (width, height)), width, height)


def pixels_to_mask(pixels: np.ndarray, width: int, height: int) -> np.ndarray:
    """(P, 2) ``(u, v)`` pixel coordinates -> (H, W) bool mask of those inside the image."""
    mask = np.zeros((height, width), bool)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    mask[pixels[inside, 1], pixels[inside, 0]] = True
    return mask
