"""Network outputs -> regions of interest, translations and poses (thesis section 4.2.1).

The first stage of CaRET predicts, per category, a segmentation channel, a z-map and an origin heatmap. This
module turns them into what the second stage and the metrics need:

1. per-category masks from the segmentation (3 x 3 erosion then dilation to remove speckle, eq. 4.11-4.12);
2. a box per mask (eq. 4.13-4.14), the whole image where a mask is empty;
3. the origin's pixel: the heatmap upsampled to the image's resolution, then its argmax;
4. the origin's depth: the mean of the z-map over the category's mask;
5. back-projection with ``K``: ``t_cam_canon``; and the pose ``T_cam_obj = T_cam_canon @ T_canon_obj`` (eq. 4.2).

Everything is batched over images ``B`` and categories ``N`` and runs on any device. Pixel coordinates follow
the project's convention (pixel centres at integers), at every resolution: pixel ``j`` of a map ``s`` times
smaller than the image covers image coordinates ``[s j - 0.5, s (j + 1) - 0.5)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from caret.geometry import backproject, make_transform, project


def category_masks(seg_logits: Tensor, open_kernel: int = 3) -> Tensor:
    """Per-category masks from segmentation logits: the pixels whose most likely class is the category,
    cleaned by a morphological opening (erosion, then dilation, with a square ``open_kernel``).

    Args:
        seg_logits: (B, N + 1, H, W), channel 0 the background.
        open_kernel: side of the square structuring element (odd); 1 disables the opening.

    Returns:
        (B, N, H, W) bool masks.
    """
    labels = seg_logits.argmax(1)  # (B, H, W)
    n = seg_logits.shape[1] - 1
    masks = F.one_hot(labels, n + 1)[..., 1:].permute(0, 3, 1, 2).float()  # (B, N, H, W)
    if open_kernel > 1:
        pad = open_kernel // 2
        eroded = -F.max_pool2d(-masks, open_kernel, stride=1, padding=pad)
        masks = F.max_pool2d(eroded, open_kernel, stride=1, padding=pad)
    return masks > 0.5


def boxes_from_masks(masks: Tensor) -> tuple[Tensor, Tensor]:
    """The box around each mask (thesis eq. 4.13-4.14), or the whole image where a mask is empty.

    Args:
        masks: (B, N, H, W) bool.

    Returns:
        ``boxes`` (B, N, 4) float ``[x0, y0, x1, y1]`` in the mask's pixel coordinates, inclusive, and
        ``found`` (B, N) bool, False where the mask was empty (the box is then ``[0, 0, W - 1, H - 1]``).
    """
    B, N, H, W = masks.shape
    cols = masks.any(2)  # (B, N, W)
    rows = masks.any(3)  # (B, N, H)
    found = cols.any(-1)
    xs = torch.arange(W, device=masks.device, dtype=torch.float32)
    ys = torch.arange(H, device=masks.device, dtype=torch.float32)
    big = float(max(H, W))
    x0 = torch.where(cols, xs, big).amin(-1)
    x1 = torch.where(cols, xs, -1.0).amax(-1)
    y0 = torch.where(rows, ys, big).amin(-1)
    y1 = torch.where(rows, ys, -1.0).amax(-1)
    boxes = torch.stack((x0, y0, x1, y1), -1)
    whole = torch.tensor([0.0, 0.0, W - 1.0, H - 1.0], device=masks.device)
    return torch.where(found[..., None], boxes, whole), found


def scale_boxes(boxes: Tensor, factor: float) -> Tensor:
    """Boxes from one resolution to another ``factor`` times larger, covering the same area.

    Low-resolution pixel ``j`` covers the fine pixels ``factor * j`` to ``factor * (j + 1) - 1``.

    Args:
        boxes: (..., 4) ``[x0, y0, x1, y1]`` inclusive pixel coordinates.
        factor: new size / old size.

    Returns:
        (..., 4) inclusive boxes at the new resolution.
    """
    lo = boxes[..., :2] * factor
    hi = (boxes[..., 2:] + 1) * factor - 1
    return torch.cat((lo, hi), -1)


def heatmap_peaks(heatmap_logits: Tensor, image_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The origin's pixel per category: the heatmap resized to the image's resolution, then its argmax.

    Args:
        heatmap_logits: (B, N, h, w) raw heatmap outputs (or probabilities: argmax is the same).
        image_size: (H, W) of the image.

    Returns:
        ``pixels`` (B, N, 2) float ``(u, v)`` image coordinates, and ``score`` (B, N) the sigmoid at the peak.
    """
    H, W = image_size
    up = F.interpolate(heatmap_logits.float(), size=(H, W), mode="bilinear", align_corners=False)
    flat = up.flatten(2)
    value, index = flat.max(-1)
    pixels = torch.stack(((index % W).float(), torch.div(index, W, rounding_mode="floor").float()), -1)
    return pixels, torch.sigmoid(value)


def mean_depth(zmap: Tensor, masks: Tensor) -> Tensor:
    """The mean predicted z over each category's mask; over the whole map where the mask is empty.

    The mask is brought to the z-map's resolution by area averaging, and only z-map cells that lie wholly
    inside it are used (cells on the object's border mix object and background); a mask too thin for any
    such cell falls back to the cells it covers at least half.

    Args:
        zmap: (B, N, h, w) predicted z, metres.
        masks: (B, N, H, W) bool masks at any resolution.

    Returns:
        (B, N) depths, metres.
    """
    cover = F.interpolate(masks.float(), size=zmap.shape[-2:], mode="area")
    inner = cover > 0.999
    small = torch.where(inner.any((-1, -2), keepdim=True), inner, cover > 0.5)
    count = small.sum((-1, -2))
    masked = (zmap * small).sum((-1, -2)) / count.clamp_min(1)
    return torch.where(count > 0, masked, zmap.mean((-1, -2)))


def blend_depth(t_cam: Tensor, depth: Tensor, weight: float | Tensor, min_depth: float = 1e-3) -> Tensor:
    """Move each translation along its own ray to a depth between its own and another estimate's.

    The new depth is ``exp((1 - weight) log t_z + weight log depth)`` (a weighted geometric mean: depth errors are
    relative), and the point keeps the pixel it projects to.

    Args:
        t_cam: (..., 3) translations in the camera frame, metres.
        depth: (...) the other estimate of their depths (z), metres.
        weight: the other estimate's weight, 0 (``t_cam`` as it is) to 1 (its depth alone); a number, or a tensor
            that broadcasts against ``depth`` (e.g. (N,), one weight per category slot).
        min_depth: depths are clamped to at least this, metres (the logarithm needs them positive; a translation
            at or behind the camera, which no crop of an object in view decodes to, does not keep its pixel).

    Returns:
        (..., 3) metres.
    """
    z = t_cam[..., 2].clamp_min(min_depth)
    blended = torch.exp((1 - weight) * torch.log(z) + weight * torch.log(depth.clamp_min(min_depth)))
    return t_cam * (blended / z)[..., None]


def translations(pixels: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Back-project origin pixels at their depths: ``t_cam_canon``.

    Args:
        pixels: (B, N, 2) image coordinates.
        depth: (B, N) z, metres.
        K: (B, 3, 3) intrinsics.

    Returns:
        (B, N, 3) translations in the camera frame, metres.
    """
    return backproject(pixels, depth, K)


def compose_pose(R_cam_canon: Tensor, t_cam_canon: Tensor, T_canon_obj: Tensor) -> Tensor:
    """``T_cam_obj = T_cam_canon @ T_canon_obj`` (thesis eq. 4.2), with ``T_cam_canon = [R | t]``.

    Args:
        R_cam_canon: (..., 3, 3).
        t_cam_canon: (..., 3).
        T_canon_obj: (..., 4, 4).

    Returns:
        (..., 4, 4).
    """
    return make_transform(R_cam_canon, t_cam_canon) @ T_canon_obj


def decode(outputs: dict[str, Tensor], K: Tensor, image_size: tuple[int, int]) -> dict[str, Tensor]:
    """Poses and their ingredients from CaRET's outputs.

    Args:
        outputs: ``seg_logits`` (B, N + 1, S, S) (or the slots' ``masks`` (B, N, S, S) where the model found its
            objects itself, :meth:`caret.models.CaRET.object_masks`), ``zmap`` (B, N, Z, Z), ``heatmap_logits`` (B, N, R, R),
            and, when present, ``R_cam_canon`` (B, N, 3, 3), ``T_canon_obj`` (B, N, 4, 4) and ``t_cam_canon``
            (B, N, 3) (a translation predicted directly, which then replaces the heatmap's and z-map's).
        K: (B, 3, 3) intrinsics of the input images.
        image_size: (H, W) of the input images.

    Returns:
        ``masks`` (B, N, S, S), ``found`` (B, N), ``boxes`` (B, N, 4) in image pixels, ``pixels`` (B, N, 2),
        ``depth`` (B, N), ``t_cam_canon`` (B, N, 3), and ``T_cam_obj`` (B, N, 4, 4) when rotations are given.
    """
    masks = outputs["masks"] if "masks" in outputs else category_masks(outputs["seg_logits"])
    boxes, found = boxes_from_masks(masks)
    pixels, score = heatmap_peaks(outputs["heatmap_logits"], image_size)
    if "t_cam_canon" in outputs:  # the crop branch's translation (CaretConfig.translation_input == "crop")
        t = outputs["t_cam_canon"]
        pixels, depth = project(t[..., None, :], K[:, None])[..., 0, :], t[..., 2]
    else:
        depth = mean_depth(outputs["zmap"], masks)
        t = translations(pixels, depth, K)
    result = {
        "masks": masks,
        "found": found,
        "boxes": scale_boxes(boxes, image_size[1] / masks.shape[-1]),
        "pixels": pixels,
        "heatmap_score": score,
        "depth": depth,
        "t_cam_canon": t,
    }
    if "R_cam_canon" in outputs:
        T_canon_obj = outputs.get("T_canon_obj")
        if T_canon_obj is None:
            T_canon_obj = torch.eye(4, device=t.device, dtype=t.dtype).expand(*t.shape[:-1], 4, 4)
        result["T_cam_obj"] = compose_pose(outputs["R_cam_canon"], t, T_canon_obj)
    return result
