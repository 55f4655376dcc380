"""Cluttered scenes with pybullet: drop, settle, light, texture, camera, render -> one annotated frame.

This is the thesis's Stillleben step (section 4.1.1) done on a CPU: objects are dropped into a pile on a
textured plane (or into a bin) and simulated until at rest; the light, the ground texture, the objects'
materials and a camera on a shell around the pile are drawn at random; TinyRenderer renders RGB, depth and
segmentation with shadows.

Conventions (see ``docs/conventions.md``):

* The camera is OpenCV's (x right, y down, z forward) with intrinsics ``K``. pybullet's OpenGL camera is
  converted here and nowhere else: view = ``diag(1, -1, -1, 1) @ T_cam_world``; the projection is built
  from ``K`` (:func:`opengl_projection`).
* Every object's pose is ``T_cam_obj`` in the object's *authoring* frame (the frame of its mesh), not its
  centre-of-mass frame, which is what pybullet reports.
* Frame ``k`` of a dataset depends only on ``(seed, k)``: each frame is simulated in a freshly reset world
  with bodies created in a fixed order, so a worker's history cannot change the result.

The package's modules: :mod:`~caret.scenes.core` (:class:`SceneConfig`, :class:`Frame`, :class:`Pile`),
:mod:`~caret.scenes.camera` (the OpenCV-OpenGL conversions, silhouettes, boxes), :mod:`~caret.scenes.textures`,
:mod:`~caret.scenes.bodies` (convex parts for the physics) and :mod:`~caret.scenes.renderer`
(:class:`SceneRenderer`, :func:`choose_scene`). Their public names are imported here: ``caret.scenes.X``.
"""

from caret.scenes.bodies import (
    BODY_CACHE_VERSION,
    height_above_ground,
)
from caret.scenes.camera import (
    OPENCV_TO_OPENGL,
    TINYRENDERER_ROW_OFFSET,
    bop_box,
    box_xywh,
    depth_from_buffer,
    look_at,
    opengl_projection,
    opengl_view,
    pixels_to_mask,
    pose_matrix,
    silhouette,
    silhouette_pixels,
)
from caret.scenes.core import (
    LOST_DISTANCE,
    PHYSICS_HZ,
    Frame,
    ObjectLabel,
    Pile,
    SceneConfig,
    SceneError,
)
from caret.scenes.renderer import (
    SceneRenderer,
    choose_scene,
)
from caret.scenes.textures import (
    TEXTURE_VERSION,
    procedural_texture,
    texture_file,
)

__all__ = [
    "BODY_CACHE_VERSION",
    "Frame",
    "LOST_DISTANCE",
    "OPENCV_TO_OPENGL",
    "ObjectLabel",
    "PHYSICS_HZ",
    "Pile",
    "SceneConfig",
    "SceneError",
    "SceneRenderer",
    "TEXTURE_VERSION",
    "TINYRENDERER_ROW_OFFSET",
    "bop_box",
    "box_xywh",
    "choose_scene",
    "depth_from_buffer",
    "height_above_ground",
    "look_at",
    "opengl_projection",
    "opengl_view",
    "pixels_to_mask",
    "pose_matrix",
    "procedural_texture",
    "silhouette",
    "silhouette_pixels",
    "texture_file",
]
