"""Where a frame's rendering time goes: pybullet's TinyRenderer with and without shadows and the textured ground.

Builds 12 piles of the default scene (the first 2 are warm-up), places the camera as `generate` does, and times
per pile (3 renders each): the whole `snapshot` (render and annotate) with and without shadows, and the bare
`getCameraImage` with and without shadows, with the ground drawn and with it made fully transparent. Ad hoc
research script, kept as it ran (docs/dataset.md, "Where the rendering goes"):

    python docs/ladder/render_probe.py
"""

import tempfile
import time

import numpy as np
import pybullet

from caret.scenes import SceneConfig, SceneRenderer, choose_scene, opengl_projection, opengl_view
from caret.shapes import CATEGORIES, build_catalog, distractor_paths

catalog = build_catalog()
config = SceneConfig(width=256, height=256)
pool = {c: catalog.instances("train", c) for c in CATEGORIES}
distractors = distractor_paths()
K = config.intrinsics


def bare(renderer, T_cam_world, shadow: int) -> float:
    """ms for one bare getCameraImage, the mean of 3."""
    start = time.perf_counter()
    for _ in range(3):
        renderer.client.getCameraImage(256, 256, viewMatrix=opengl_view(T_cam_world), projectionMatrix=opengl_projection(K, 256, 256, config.near, config.far),
                                       shadow=shadow, lightDirection=[0.3, 0.3, 0.9], renderer=pybullet.ER_TINY_RENDERER)  # fmt: skip
    return (time.perf_counter() - start) / 3 * 1000


rows = []
with tempfile.TemporaryDirectory() as cache, SceneRenderer(config, cache) as renderer:
    for i in range(12):
        rng = np.random.default_rng([1, i])
        instances, extra = choose_scene(rng, pool, distractors, config)
        pile = renderer.build_pile(instances, extra, rng)
        T_cam_world, info = renderer.draw_camera(pile, rng)
        row = {}
        for shadows in (True, False):
            object.__setattr__(renderer.config, "shadows", shadows)  # a frozen dataclass: the probe changes it in place
            start = time.perf_counter()
            for k in range(3):
                renderer.snapshot(pile, T_cam_world, np.random.default_rng(k), info)
            row[f"snapshot, shadows {shadows}"] = (time.perf_counter() - start) / 3 * 1000
        object.__setattr__(renderer.config, "shadows", True)
        row["getCameraImage, shadows"] = bare(renderer, T_cam_world, 1)
        row["getCameraImage, no shadows"] = bare(renderer, T_cam_world, 0)
        renderer.client.changeVisualShape(0, -1, rgbaColor=[1, 1, 1, 0])  # body 0 is the ground
        row["getCameraImage, shadows, no ground"] = bare(renderer, T_cam_world, 1)
        row["getCameraImage, no shadows, no ground"] = bare(renderer, T_cam_world, 0)
        if i >= 2:
            rows.append(row)
for key in rows[0]:
    print(f"{key:<40} {np.mean([r[key] for r in rows]):6.1f} ms")
