"""Zoom-in crops seen through a virtual camera, allocentric rotations, and dense object-coordinate targets.

A rotation head learns far faster from a crop that is centred on the object and scaled to its size (CDPN,
GDR-Net's "dynamic zoom-in") than from features of the whole image. Here a crop is an image taken by a
*virtual camera* at the real camera's centre, turned so that its optical axis passes through the crop's
centre and rolled by an in-plane angle:

* ``R_crop_cam`` (..., 3, 3) turns camera-frame vectors into the crop camera's frame. It is the rotation
  taking the ray through the crop centre onto the optical axis (the smallest such rotation), followed by a
  roll ``theta`` about the new optical axis (in-plane augmentation).
* ``K_crop`` (..., 3, 3): focal ``f * S / size`` for a crop of ``S`` pixels that spans ``size`` pixels of the
  image, principal point at the crop's centre ``(S - 1) / 2`` (pixel centres at integers, as everywhere).

Because the crop is a true perspective image of that camera (a homography of the image, not an affine cut),
the rotation it shows is exactly the *allocentric* rotation ``R_crop_obj = R_crop_cam @ R_cam_obj``: an object
looks the same wherever it sits in the image, and rotating the crop by ``theta`` rotates the label about z.
A network predicts ``R_crop_obj``; :func:`crop_to_camera` turns it back into ``R_cam_obj`` for the loss and the
output. Every function takes any leading batch dims.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from caret.geometry import backproject, project
from caret.rotations import axis_angle_to_matrix


def boxes_to_centres(boxes: Tensor) -> tuple[Tensor, Tensor]:
    """Centres and sides of inclusive pixel boxes.

    Args:
        boxes: ``(..., 4)`` ``[x0, y0, x1, y1]`` inclusive pixel coordinates (a one-pixel box has x0 == x1).

    Returns:
        ``centre`` ``(..., 2)`` pixels and ``side`` ``(...)``: the longer side in pixels (``x1 - x0 + 1``).
    """
    centre = (boxes[..., :2] + boxes[..., 2:]) / 2
    side = torch.maximum(boxes[..., 2] - boxes[..., 0], boxes[..., 3] - boxes[..., 1]) + 1
    return centre, side


def jitter_boxes(
    centre: Tensor,
    side: Tensor,
    generator: torch.Generator,
    shift: float = 0.25,
    scale: tuple[float, float] = (0.75, 1.25),
) -> tuple[Tensor, Tensor]:
    """Dynamic zoom-in (CDPN): move each centre by ``U[-shift, shift]`` of the side, scale the side by ``U[scale]``.

    Args:
        centre: ``(..., 2)`` pixels. side: ``(...)`` pixels.
        generator: CPU generator (the draws are made on the CPU and moved to ``centre``'s device).

    Returns:
        The jittered ``(centre, side)``.
    """
    u = torch.rand((*side.shape, 3), generator=generator).to(side)
    centre = centre + (u[..., :2] * 2 - 1) * shift * side[..., None]
    return centre, side * (scale[0] + (scale[1] - scale[0]) * u[..., 2])


def ray_to_axis(pixels: Tensor, K: Tensor) -> Tensor:
    """The smallest rotation taking the ray through each pixel onto the optical axis (0, 0, 1).

    Args:
        pixels: ``(..., 2)`` pixel coordinates. K: ``(..., 3, 3)`` intrinsics (broadcast).

    Returns:
        ``(..., 3, 3)`` ``R_axis_cam``; the identity for the principal point.
    """
    ray = backproject(pixels[..., None, :], torch.ones_like(pixels[..., :1]), K)[..., 0, :]
    ray = ray / ray.norm(dim=-1, keepdim=True)
    z = torch.zeros_like(ray)
    z[..., 2] = 1
    axis = torch.linalg.cross(ray, z, dim=-1)
    sine = axis.norm(dim=-1, keepdim=True)
    angle = torch.atan2(sine, ray[..., 2:])
    return axis_angle_to_matrix(axis / sine.clamp_min(1e-12) * angle)


def roll(theta: Tensor) -> Tensor:
    """Rotations by ``theta`` radians about the optical axis z, ``(...) -> (..., 3, 3)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    one, zero = torch.ones_like(theta), torch.zeros_like(theta)
    return torch.stack((c, -s, zero, s, c, zero, zero, zero, one), -1).reshape(*theta.shape, 3, 3)


def crop_camera(
    centre: Tensor, side: Tensor, K: Tensor, crop_size: int, theta: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The virtual camera of a zoom-in crop.

    Args:
        centre: ``(..., 2)`` crop centre in image pixels. side: ``(...)`` image pixels the crop spans.
        K: ``(..., 3, 3)`` the real camera's intrinsics (square pixels assumed: ``fx`` sets the zoom).
        crop_size: S, the crop's side in pixels.
        theta: optional ``(...)`` in-plane roll, radians: the crop shows the image turned by ``-theta``.

    Returns:
        ``R_crop_cam`` ``(..., 3, 3)`` and ``K_crop`` ``(..., 3, 3)``.
    """
    R_crop_cam = ray_to_axis(centre, K)
    if theta is not None:
        R_crop_cam = roll(-theta) @ R_crop_cam
    f = K[..., 0, 0] * crop_size / side
    K_crop = torch.zeros(*f.shape, 3, 3, dtype=f.dtype, device=f.device)
    K_crop[..., 0, 0] = f
    K_crop[..., 1, 1] = f
    K_crop[..., :2, 2] = (crop_size - 1) / 2
    K_crop[..., 2, 2] = 1
    return R_crop_cam, K_crop


def scale_intrinsics(K_crop: Tensor, crop_size: int, size: int) -> Tensor:
    """``K_crop`` of an S-pixel crop for the same view sampled at ``size`` pixels (e.g. a head's output grid)."""
    K = K_crop.clone()
    K[..., :2, :] *= size / crop_size
    K[..., :2, 2] = (size - 1) / 2
    return K


def crop_pixels(R_crop_cam: Tensor, K_crop: Tensor, K: Tensor, size: int) -> Tensor:
    """Where each crop pixel looks in the image.

    Args:
        R_crop_cam: ``(B, 3, 3)``. K_crop: ``(B, 3, 3)`` for a crop of ``size`` pixels. K: ``(B, 3, 3)``.
        size: the crop's side in pixels.

    Returns:
        ``(B, size, size, 2)`` image pixel coordinates ``(u, v)`` of the crop's pixel centres.
    """
    B = R_crop_cam.shape[0]
    v, u = torch.meshgrid(*(torch.arange(size, dtype=K.dtype, device=K.device),) * 2, indexing="ij")
    pixels = torch.stack((u, v), -1).reshape(1, -1, 2).expand(B, -1, -1)
    rays_crop = backproject(pixels, torch.ones_like(pixels[..., 0]), K_crop)  # (B, S*S, 3)
    rays_cam = rays_crop @ R_crop_cam  # row form of R_cam_crop @ r
    return project(rays_cam, K).reshape(B, size, size, 2)


def image_to_crop(pixels: Tensor, R_crop_cam: Tensor, K_crop: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Where image pixels fall in crops: the inverse of :func:`crop_pixels`.

    Args:
        pixels: ``(B, P, 2)`` image pixel coordinates ``(u, v)``, pixel centres at integers.
        R_crop_cam, K_crop, K: ``(B, 3, 3)`` each crop's virtual camera and the real one.

    Returns:
        ``(B, P, 2)`` crop pixel coordinates (centres at integers) and ``(B, P)`` bool, whether the pixel's ray
        points in front of the crop's camera (behind it the coordinates mean nothing).
    """
    rays_cam = backproject(pixels, torch.ones_like(pixels[..., 0]), K)  # (B, P, 3)
    rays_crop = rays_cam @ R_crop_cam.transpose(-1, -2)  # row form of R_crop_cam @ r
    ahead = rays_crop[..., 2] > 0
    rays_crop = torch.cat(
        (rays_crop[..., :2], rays_crop[..., 2:].clamp_min(1e-9)), -1
    )  # behind: finite, and masked out
    return project(rays_crop, K_crop), ahead


def sample_at(images: Tensor, pixels: Tensor, mode: str = "bilinear") -> Tensor:
    """Sample ``(B, C, H, W)`` maps at image pixel coordinates ``(B, h, w, 2)`` -> ``(B, C, h, w)`` (zeros outside)."""
    H, W = images.shape[-2:]
    scale = pixels.new_tensor([W, H])
    grid = (pixels + 0.5) / scale * 2 - 1  # grid_sample's [-1, 1] with align_corners=False: edges at +-1
    return F.grid_sample(images, grid.to(images.dtype), mode=mode, padding_mode="zeros", align_corners=False)


def paste_crop_maps(maps: Tensor, R_crop_cam: Tensor, K_crop: Tensor, K: Tensor, crop_size: int, image_size: tuple[int, int],
                    size: tuple[int, int]) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Maps predicted over crops, read back at the pixels of the image they were cut from.

    Args:
        maps: ``(B, s, s)`` a value per cell of each crop (``crop_size / s`` crop pixels a side), e.g. a mask's
            probability.
        R_crop_cam, K_crop, K: ``(B, 3, 3)`` the crops' cameras (:func:`crop_camera`) and the real one.
        crop_size: the crops' side in pixels. image_size: ``(H, W)`` of the image ``K`` belongs to.
        size: ``(h, w)`` the output's resolution (dividing ``(H, W)``), e.g. the object masks' ``H/2``.

    Returns:
        ``values`` ``(B, h, w)``, each crop's map bilinearly read at the output pixels' centres (the edge cells' values
        out to the crop's border; 0 outside it), and
        ``inside`` ``(B, h, w)`` bool, whether the crop sees that pixel.
    """
    (H, W), (h, w), s = image_size, size, maps.shape[-1]
    v, u = torch.meshgrid(
        torch.arange(h, dtype=K.dtype, device=K.device), torch.arange(w, dtype=K.dtype, device=K.device), indexing="ij"
    )
    fy, fx = H / h, W / w
    pixels = (
        torch.stack((u * fx + (fx - 1) / 2, v * fy + (fy - 1) / 2), -1).reshape(1, -1, 2).expand(len(maps), -1, -1)
    )  # centres, H x W pixels
    xy, ahead = image_to_crop(pixels, R_crop_cam, K_crop, K)  # (B, h * w, 2) crop pixels
    inside = ahead & (xy >= -0.5).all(-1) & (xy <= crop_size - 0.5).all(-1)
    cell = crop_size / s
    at = ((xy - (cell - 1) / 2) / cell).clamp(
        0, s - 1
    )  # cells' centres at integers; the outer half-cells read the edge cells
    values = sample_at(maps[:, None], at[:, None])[:, 0, 0]  # (B, h * w)
    return (values * inside).reshape(-1, h, w), inside.reshape(-1, h, w)


def sample_frames(bank: Tensor, frame: Tensor, pixels: Tensor, mode: str = "bilinear") -> Tensor:
    """Sample frames of a channels-last bank at image pixel coordinates, without copying whole frames.

    A batch of crops from frames held in memory (uint8 RGB, int8 masks) costs only the pixels it reads: the
    four neighbours of each sample are gathered from the flattened bank.

    Args:
        bank: ``(F, H, W, C)`` any dtype (e.g. uint8 images).
        frame: ``(B,)`` int64 index into the bank.
        pixels: ``(B, h, w, 2)`` pixel coordinates ``(u, v)``, pixel centres at integers.
        mode: ``"bilinear"`` (float32 output, or the bank's floating dtype) or ``"nearest"`` (the bank's dtype).

    Returns:
        ``(B, C, h, w)``; zeros where the sample falls outside its frame (bilinear: per neighbour).
    """
    F_, H, W, C = bank.shape
    flat = bank.reshape(-1, C)
    base = (frame * (H * W)).reshape(-1, 1, 1)

    def read(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
        index = base + y.clamp(0, H - 1) * W + x.clamp(0, W - 1)
        return flat[index.flatten()].reshape(*x.shape, C), inside

    u, v = pixels[..., 0], pixels[..., 1]
    if mode == "nearest":
        values, inside = read(u.round().long(), v.round().long())
        return (values * inside[..., None].to(values.dtype)).permute(0, 3, 1, 2)
    dtype = bank.dtype if bank.is_floating_point() else torch.float32
    x0, y0 = u.floor().long(), v.floor().long()
    fx, fy = (u - x0).to(dtype), (v - y0).to(dtype)
    out = 0
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        values, inside = read(x0 + dx, y0 + dy)
        out = out + values.to(dtype) * (weight * inside)[..., None]
    return out.permute(0, 3, 1, 2)


def crop_images(images: Tensor, R_crop_cam: Tensor, K_crop: Tensor, K: Tensor, size: int) -> Tensor:
    """Perspective zoom-in crops: ``(B, C, H, W)`` images -> ``(B, C, size, size)`` (bilinear, black outside)."""
    return sample_at(images, crop_pixels(R_crop_cam, K_crop, K, size))


def camera_to_crop(R_cam_obj: Tensor, R_crop_cam: Tensor) -> Tensor:
    """Egocentric ``R_cam_obj`` -> the rotation the crop shows, ``R_crop_obj`` (allocentric, rolled)."""
    return R_crop_cam @ R_cam_obj


def crop_to_camera(R_crop_obj: Tensor, R_crop_cam: Tensor) -> Tensor:
    """``R_crop_obj`` (a network's output on a crop) -> egocentric ``R_cam_obj``."""
    return R_crop_cam.transpose(-1, -2) @ R_crop_obj


def object_extent(points: Tensor) -> Tensor:
    """A rotation-invariant size of each object: twice the RMS distance of its points from their centroid.

    It sets the scale of :func:`encode_translation`'s depth; any size works if training and testing use the
    same one, and this one needs only the model's points (the mesh is an input of the method).

    Args:
        points: ``(..., P, 3)`` surface points in any frame, metres.

    Returns:
        ``(...)`` metres.
    """
    centred = points - points.mean(-2, keepdim=True)
    return 2 * centred.square().sum(-1).mean(-1).sqrt()


def encode_translation(t_cam: Tensor, R_crop_cam: Tensor, K_crop: Tensor, extent: Tensor, crop_size: int) -> Tensor:
    """A point's position as a crop sees it, scale-invariant (SITE, as in CDPN and GDR-Net).

    ``(du, dv)`` is where the point projects in the crop, from the crop's centre, in units of the crop's side;
    ``log(rho)`` with ``rho = z_crop * S / (f_crop * extent)`` is its depth relative to the depth at which an
    object of that extent would span the whole crop. Both are nearly constant for a given object and crop
    context, wherever it sits in the image and however far away: what a crop network can learn.

    Args:
        t_cam: ``(..., 3)`` the point in the camera frame (an object's origin), metres, in front of the camera.
        R_crop_cam, K_crop: ``(..., 3, 3)`` the crop's camera (:func:`crop_camera`) for ``crop_size`` pixels.
        extent: ``(...)`` the object's size (:func:`object_extent`), metres.
        crop_size: S.

    Returns:
        ``(..., 3)`` ``(du, dv, log rho)``.
    """
    t_crop = (R_crop_cam @ t_cam[..., None])[..., 0]
    f, centre = K_crop[..., 0, 0], K_crop[..., :2, 2]
    uv = f[..., None] * t_crop[..., :2] / t_crop[..., 2:] + centre
    rho = t_crop[..., 2] * crop_size / (f * extent)
    return torch.cat(((uv - centre) / crop_size, rho.log()[..., None]), -1)


def decode_translation(code: Tensor, R_crop_cam: Tensor, K_crop: Tensor, extent: Tensor, crop_size: int) -> Tensor:
    """The inverse of :func:`encode_translation`: ``(du, dv, log rho)`` -> ``t_cam`` ``(..., 3)``, metres."""
    f, centre = K_crop[..., 0, 0], K_crop[..., :2, 2]
    z = code[..., 2].exp() * f * extent / crop_size
    uv = code[..., :2] * crop_size + centre
    t_crop = torch.cat(((uv - centre) / f[..., None] * z[..., None], z[..., None]), -1)
    return (R_crop_cam.transpose(-1, -2) @ t_crop[..., None])[..., 0]


def object_coordinates(
    depth: Tensor, owner: Tensor, T_cam_obj: Tensor, R_crop_cam: Tensor, K_crop: Tensor, K: Tensor, size: int
) -> tuple[Tensor, Tensor]:
    """Dense targets: the object-frame coordinates of the surface each crop pixel sees (NOCS-style, in metres).

    Each crop pixel takes the image pixel nearest to where it looks; that pixel's depth is back-projected at
    the pixel's own centre (so the target is the surface point the image shows there, not a blend) and mapped
    into the object frame with the ground-truth pose.

    Args:
        depth: ``(B, H, W)`` z-depth, metres (0 = none).
        owner: ``(B, H, W)`` bool, the pixels where this crop's object is visible.
        T_cam_obj: ``(B, 4, 4)``. R_crop_cam, K_crop: the crop's camera (``K_crop`` for ``size`` pixels).
        K: ``(B, 3, 3)``. size: side of the target grid.

    Returns:
        ``coords`` ``(B, 3, size, size)`` object-frame points (0 where ``mask`` is False) and ``mask``
        ``(B, size, size)`` bool: the object is visible there with a valid depth.
    """
    H, W = depth.shape[-2:]
    pixels = crop_pixels(R_crop_cam, K_crop, K, size).round()  # (B, S, S, 2): the nearest image pixel
    pixels = torch.where(
        (pixels >= 0).all(-1, keepdim=True) & (pixels[..., :1] < W) & (pixels[..., 1:] < H),
        pixels,
        pixels.new_tensor(-10.0),
    )
    z = sample_at(depth[:, None].float(), pixels, mode="nearest")[:, 0]
    mask = (sample_at(owner[:, None].float(), pixels, mode="nearest")[:, 0] > 0.5) & (z > 0)
    points_cam = backproject(pixels.flatten(1, 2), z.flatten(1), K)  # (B, S*S, 3)
    R, t = T_cam_obj[:, :3, :3], T_cam_obj[:, :3, 3]
    points_obj = (points_cam - t[:, None]) @ R  # row form of R^T (x - t)
    coords = points_obj.reshape(-1, size, size, 3).permute(0, 3, 1, 2) * mask[:, None]
    return coords, mask
