"""Procedural ground textures (cached as files for TinyRenderer) and random object colours."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from caret.io import write_bytes

# ---------------------------------------------------------------------------------------------
# Procedural textures and materials
# ---------------------------------------------------------------------------------------------


TEXTURE_VERSION = 1
"""Part of the texture cache's file names: bump it whenever :func:`procedural_texture` changes, so that
no machine renders with stale cached textures (frames must depend only on the seed and the code)."""


def procedural_texture(index: int, size: int = 256) -> np.ndarray:
    """A ground texture, the same for the same ``index``: blotchy noise, stripes, tiles or wood grain.

    Args:
        index: which texture of the pool.
        size: side length, pixels.

    Returns:
        (size, size, 3) uint8 RGB.
    """
    rng = np.random.default_rng([7331, index])
    base = rng.uniform(0.15, 0.9, 3)
    accent = np.clip(base + rng.normal(0, 0.25, 3), 0, 1)
    y, x = np.mgrid[0:size, 0:size] / size
    kind = index % 4
    if kind == 0:  # blotches: smoothed noise at two scales
        noise = sum(
            cv2.resize(rng.random((n, n)), (size, size), interpolation=cv2.INTER_CUBIC) / k
            for n, k in ((6, 1), (24, 2))
        )
        t = (noise - noise.min()) / (np.ptp(noise) + 1e-9)
    elif kind == 1:  # stripes at a random angle
        a = rng.uniform(0, math.pi)
        t = 0.5 + 0.5 * np.sin(2 * math.pi * rng.integers(3, 12) * (x * math.cos(a) + y * math.sin(a)))
    elif kind == 2:  # tiles with grout
        n = int(rng.integers(3, 9))
        t = ((np.floor(x * n) + np.floor(y * n)) % 2) * 0.6 + 0.2
        t = np.where((np.abs((x * n) % 1 - 0.5) > 0.45) | (np.abs((y * n) % 1 - 0.5) > 0.45), 0.0, t)
    else:  # wood-like rings
        cx, cy = rng.uniform(-1, 2, 2)
        r = np.hypot(x - cx, (y - cy) * 0.25) * rng.uniform(15, 40)
        t = 0.5 + 0.5 * np.sin(r + 2 * cv2.resize(rng.random((8, 8)), (size, size)))
    t = t + rng.normal(0, 0.04, t.shape)  # fine grain
    img = base[None, None] * (1 - t[..., None]) + accent[None, None] * t[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


@cache
def texture_file(cache_dir: str, index: int) -> str:
    """Path of pool texture ``index`` as a PNG under ``cache_dir`` (written once, atomically)."""
    path = Path(cache_dir) / f"ground_v{TEXTURE_VERSION}_{index:03d}.png"
    if not path.exists():
        ok, png = cv2.imencode(".png", cv2.cvtColor(procedural_texture(index), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"could not encode texture {index}")
        write_bytes(path, png.tobytes())
    return str(path)


def random_colour(rng: np.random.Generator) -> list[float]:
    """An object material: any hue, mostly saturated, never black or white."""
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(60, 256), rng.integers(70, 240)]]])
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return [*rgb.tolist(), 1.0]
