"""Training-time augmentation (thesis section 4.3): Stillleben's camera model and point-cloud noise.

The rendered images are too clean; at each training step the thesis passes them through Stillleben's
camera model (after Carlson et al. 2018, "Modeling Camera Effects to Improve Visual Learning from
Synthetic Data"), in this order:

1. chromatic aberration: R and B are shifted by up to +-0.002 of the image size and scaled by
   0.998-1.002 about the image centre, relative to G (:func:`chromatic_aberration`);
2. Gaussian blur with probability 0.7, sigma uniform in [0, 3] px (:func:`gaussian_blur`);
3. an exposure shift uniform in [-2, 1.2] stops (:func:`exposure`);
4. Poisson-Gaussian sensor noise with probability 0.7 (:func:`poisson_gaussian_noise`);
5. a hue shift uniform in +-0.05 of the hue circle (:func:`hue_shift`);
6. a final blur of sigma 0.4 px.

:func:`camera_noise` draws one set of parameters per image (:func:`sample_camera_noise_params`) and
applies them (:func:`apply_camera_noise`); :class:`CameraNoiseConfig` holds the ranges, and
``CameraNoiseConfig.only("blur")`` switches every other step off, so a notebook can show each effect
by itself. The point-cloud half of section 4.3 is :func:`rotate_points_noise` (0-15 degrees, the
``T_noise_obj`` of eq. 4.7).

Conventions:

* Images are float ``(..., 3, H, W)`` RGB in [0, 1], stored sRGB-encoded (as the renderer writes them):
  one image or any batch. Every function returns the same shape, dtype and device.
* Per-image parameters have the images' batch shape ``(...)``; a Python float applies to every image.
* Randomness comes only from an explicit seed or ``torch.Generator`` (see :func:`_generator`); the
  same seed gives the same output. Every step is a pure function of its parameters, so the random part
  (the sampler and the noise field) is separate from the deterministic part.
* Pixel coordinates follow ``docs/conventions.md``: pixel centres at integers, x right, y down.

Documented choices:

* **sRGB.** Exposure is applied to *linear* intensity: sRGB is decoded with the exact piecewise sRGB
  transfer function, multiplied by ``2**stops``, clamped to [0, 1] and re-encoded
  (``exposure(..., linear=False)`` multiplies the stored values instead). Every other step works on the
  stored values, as Stillleben does.
* **Noise.** Foi et al. (2008)'s Poisson-Gaussian model on the stored values:
  ``y = a * Poisson(x / a) + b * N(0, 1)``, so ``E[y] = x`` and ``Var[y] = a * x + b**2``, then clamped
  to [0, 1]. Stillleben fixes ``a = 0.001`` and ``b = 0.01`` or ``0.03``; here ``a`` is uniform in
  [0.0005, 0.002] and ``b`` uniform in [0.005, 0.03] per image (at ``x = 0.5``: noise std 0.017-0.04,
  i.e. 4-10 grey levels of 255).
* **Hue.** An exact rotation of the HSV hue (Stillleben's ``color_jitter``, torchvision's
  ``adjust_hue``): saturation and value are kept, so grey pixels (S = 0) are unchanged, the result stays
  in [0, 1] without clamping, and ``+x`` then ``-x`` returns the input up to rounding.
* **Chromatic aberration.** Bilinear resampling with border padding; a shift is a fraction of the image
  width (x) or height (y), positive moving content right/down; a scale above 1 magnifies about the
  image centre. G is never moved by the sampler (only relative misalignment is visible).
* **Blur.** A separable Gaussian kernel of radius ``ceil(3 * sigma)`` with replicate padding (a constant
  image stays constant); sigma 0 is the identity.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from caret.geometry import apply_transform, make_transform
from caret.rotations import random_rotations_up_to
from caret.runtime import torch_generator

STEPS = ("aberration", "blur", "exposure", "noise", "hue", "final_blur")
"""The camera model's steps, in the order they are applied (names for :meth:`CameraNoiseConfig.only`)."""

_STEP_OFF: dict[str, dict] = {
    "aberration": {"aberration_shift": 0.0, "aberration_scale": 0.0},
    "blur": {"blur_p": 0.0},
    "exposure": {"exposure_stops": (0.0, 0.0)},
    "noise": {"noise_p": 0.0},
    "hue": {"hue": 0.0},
    "final_blur": {"final_sigma": 0.0},
}
"""The :class:`CameraNoiseConfig` fields that switch each step off."""


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _check_images(images: Tensor) -> None:
    if images.dim() < 3 or images.shape[-3] != 3:
        raise ValueError(f"images must be (..., 3, H, W), got shape {tuple(images.shape)}")
    if not images.is_floating_point():
        raise TypeError(f"images must be floating point in [0, 1], got {images.dtype}")


def _flat(images: Tensor) -> Tensor:
    """``(..., 3, H, W) -> (B, 3, H, W)`` with ``B`` the product of the batch dims (1 for one image)."""
    return images.reshape(-1, *images.shape[-3:])


def _per_image(value: float | Tensor, images: Tensor, trailing: tuple[int, ...] = ()) -> Tensor:
    """A per-image parameter as ``(B, *trailing)`` in the images' dtype and device.

    ``value`` is a float or a tensor broadcastable to ``(..., *trailing)`` with ``...`` the images'
    batch shape.
    """
    batch = images.shape[:-3]
    value = torch.as_tensor(value, dtype=images.dtype, device=images.device)
    return value.expand((*batch, *trailing)).reshape(-1, *trailing)


def _generator(generator: int | torch.Generator, device: torch.device) -> torch.Generator:
    """A generator from a seed (made on ``device``, so GPU batches draw on the GPU) or the one given.

    Pass a CPU ``torch.Generator`` to draw on the CPU whatever the images' device (slower on a GPU, but
    the random numbers do not then depend on the device).
    """
    return torch_generator(generator, device=device)


def _randn_like(x: Tensor, gen: torch.Generator) -> Tensor:
    """Standard normal noise shaped like ``x``, drawn on the generator's device, moved to ``x``'s."""
    return torch.randn(x.shape, generator=gen, dtype=x.dtype, device=gen.device).to(x.device)


_NORMAL_POISSON_RATE = 32.0
"""Rates from which :func:`_poisson` draws the normal approximation ``N(rate, rate)`` (its skewness is
``rate ** -0.5`` < 0.18 there); ``torch.poisson`` is one thread and took half of the camera model's time."""


def _poisson(rate: Tensor, gen: torch.Generator) -> Tensor:
    """Poisson samples of ``rate``, drawn on the generator's device, returned on ``rate``'s: exact below
    :data:`_NORMAL_POISSON_RATE`, the normal approximation (same mean and variance) above it."""
    r = rate.to(gen.device)
    out = (r + r.sqrt() * torch.randn(r.shape, generator=gen, dtype=r.dtype, device=r.device)).clamp_min(0)
    small = r < _NORMAL_POISSON_RATE
    if small.any():
        out[small] = torch.poisson(r[small], generator=gen)
    return out.to(rate.device)


def _uniform(shape: tuple[int, ...], low: float, high: float, gen: torch.Generator) -> Tensor:
    """``U(low, high)`` of ``shape`` in float32 on the generator's device."""
    return low + (high - low) * torch.rand(shape, generator=gen, device=gen.device)


# --------------------------------------------------------------------------------------------
# The steps (pure functions of their parameters)
# --------------------------------------------------------------------------------------------


def chromatic_aberration(images: Tensor, shift: float | Tensor, scale: float | Tensor) -> Tensor:
    """Misalign the colour channels: shift and scale each one about the image centre.

    Channel ``c`` of the output at pixel ``p`` samples the input channel at
    ``centre + (p - centre - shift_c * size) / scale_c`` (bilinear, border padding). A zero shift and a
    unit scale leave the channel unchanged (up to rounding in ``grid_sample``).

    Args:
        images: ``(..., 3, H, W)`` RGB in [0, 1].
        shift: ``(..., 3, 2)`` per-channel ``(dx, dy)`` as a fraction of the image width / height;
            positive moves content right / down. A float applies to every channel and axis.
        scale: ``(..., 3)`` per-channel magnification about the image centre (1 = none).

    Returns:
        ``(..., 3, H, W)``, same dtype and device.
    """
    _check_images(images)
    flat = _flat(images)
    b, c, h, w = flat.shape
    shift = _per_image(shift, images, (3, 2)).reshape(b * c, 2)
    scale = _per_image(scale, images, (3,)).reshape(b * c)
    # affine_grid maps output coordinates in [-1, 1] (the image spans 2 units) to input coordinates.
    theta = torch.zeros(b * c, 2, 3, dtype=flat.dtype, device=flat.device)
    theta[:, 0, 0] = 1 / scale
    theta[:, 1, 1] = 1 / scale
    theta[:, :, 2] = -2 * shift / scale[:, None]
    grid = F.affine_grid(theta, [b * c, 1, h, w], align_corners=False)
    out = F.grid_sample(flat.reshape(b * c, 1, h, w), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(images.shape)


def _gaussian_kernels(sigma: Tensor, radius: int) -> Tensor:
    """Normalised 1D Gaussians ``(B,) -> (B, 2 * radius + 1)``; sigma 0 gives the unit impulse.

    Each kernel is truncated at its own radius ``ceil(3 * sigma)`` (zero beyond), so an image's result
    does not depend on the other sigmas of the batch.
    """
    x = torch.arange(-radius, radius + 1, dtype=sigma.dtype, device=sigma.device)
    s = sigma.clamp_min(1e-3)[:, None]  # exp(-1 / (2e-6)) underflows to 0: an exact impulse
    k = torch.exp(-0.5 * (x / s) ** 2)
    k = torch.where(x.abs() <= torch.ceil(3 * sigma)[:, None], k, torch.zeros_like(k))
    return k / k.sum(-1, keepdim=True)


def gaussian_blur(images: Tensor, sigma: float | Tensor) -> Tensor:
    """Gaussian blur, separable, one sigma per image.

    Each image's kernel has radius ``ceil(3 * sigma)`` (zero-padded to the batch's largest, so an image's
    result does not depend on the rest of the batch), padding replicates the border (so a constant image
    stays constant), and sigma 0 returns the input unchanged.

    Args:
        images: ``(..., 3, H, W)``.
        sigma: ``(...)`` standard deviations in pixels, ``>= 0`` (a float for all images).

    Returns:
        ``(..., 3, H, W)``, same dtype and device.
    """
    _check_images(images)
    flat = _flat(images)
    b, c, h, w = flat.shape
    sigma = _per_image(sigma, images)
    if (sigma < 0).any():
        raise ValueError("blur sigma must be >= 0")
    radius = math.ceil(3 * float(sigma.max())) if sigma.numel() else 0
    if radius == 0:
        return images.clone()
    kernels = _gaussian_kernels(sigma, radius).repeat_interleave(c, dim=0)  # (B*C, K)
    x = flat.reshape(1, b * c, h, w)
    x = F.pad(x, (radius, radius, 0, 0), mode="replicate")
    x = F.conv2d(x, kernels[:, None, None, :], groups=b * c)
    x = F.pad(x, (0, 0, radius, radius), mode="replicate")
    x = F.conv2d(x, kernels[:, None, :, None], groups=b * c)
    return x.reshape(images.shape)


def _srgb_to_linear(x: Tensor) -> Tensor:
    """sRGB-encoded values in [0, 1] to linear intensity (IEC 61966-2-1)."""
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(x: Tensor) -> Tensor:
    """Linear intensity in [0, 1] to sRGB-encoded values (IEC 61966-2-1)."""
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def exposure(images: Tensor, stops: float | Tensor, *, linear: bool = True) -> Tensor:
    """Re-expose: multiply intensity by ``2**stops`` and clamp to [0, 1].

    Args:
        images: ``(..., 3, H, W)`` sRGB-encoded in [0, 1].
        stops: ``(...)`` exposure change in stops (+1 doubles the light, -1 halves it).
        linear: decode sRGB to linear intensity first and re-encode afterwards (physically right);
            ``False`` multiplies the stored values. Either way, dark pixels in sRGB's linear segment
            (encoded values below about ``0.02`` for +1 stop) are exactly multiplied by ``2**stops``.

    Returns:
        ``(..., 3, H, W)`` in [0, 1], same dtype and device.
    """
    _check_images(images)
    gain = (2.0 ** _per_image(stops, images)).reshape(*images.shape[:-3], 1, 1, 1)
    if not linear:
        return (images * gain).clamp(0, 1)
    return _linear_to_srgb((_srgb_to_linear(images) * gain).clamp(0, 1)).clamp(0, 1)


def poisson_gaussian_noise(
    images: Tensor, signal: float | Tensor, read: float | Tensor, *, generator: int | torch.Generator
) -> Tensor:
    """Poisson-Gaussian sensor noise (Foi et al. 2008): ``a * Poisson(x / a) + b * N(0, 1)``, clamped.

    Before the clamp the noise is zero-mean with variance ``a * x + b**2``: signal-dependent shot noise
    plus signal-independent read noise. ``a = 0`` drops the Poisson part, ``b = 0`` the Gaussian part;
    both zero return the input.

    Args:
        images: ``(..., 3, H, W)`` in [0, 1].
        signal: ``(...)`` ``a >= 0``, the variance per unit intensity of the signal-dependent part.
        read: ``(...)`` ``b >= 0``, the standard deviation of the read noise.
        generator: a seed or a ``torch.Generator`` for the noise field.

    Returns:
        ``(..., 3, H, W)`` in [0, 1], same dtype and device.
    """
    _check_images(images)
    gen = _generator(generator, images.device)
    flat = _flat(images)
    a, b = _per_image(signal, images), _per_image(read, images)
    if (a < 0).any() or (b < 0).any():
        raise ValueError("noise parameters must be >= 0")
    out = flat.clone()
    shot = (a > 0).nonzero().flatten()
    if shot.numel():  # Poisson only for the images that have shot noise (it is the costly draw)
        a_shot = a[shot, None, None, None]
        out[shot] = _poisson(flat[shot].clamp_min(0) / a_shot, gen) * a_shot
    read_idx = (b > 0).nonzero().flatten()
    if read_idx.numel():
        out[read_idx] += b[read_idx, None, None, None] * _randn_like(flat[read_idx], gen)
    return out.clamp_(0, 1).reshape(images.shape)


def _rgb_to_hsv(rgb: Tensor) -> Tensor:
    """``(..., 3, H, W)`` RGB in [0, 1] to HSV, hue in [0, 1) (a full turn is 1), S and V in [0, 1]."""
    r, g, b = rgb.unbind(-3)
    maxc, _ = rgb.max(-3)
    minc, _ = rgb.min(-3)
    chroma = maxc - minc
    sat = chroma / torch.where(maxc > 0, maxc, torch.ones_like(maxc))
    safe = torch.where(chroma > 0, chroma, torch.ones_like(chroma))
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    is_r = maxc == r
    is_g = (maxc == g) & ~is_r
    hue = torch.where(is_r, bc - gc, torch.where(is_g, 2 + rc - bc, 4 + gc - rc))
    hue = torch.where(chroma > 0, hue / 6, torch.zeros_like(hue)).remainder(1.0)
    return torch.stack((hue, sat, maxc), -3)


def _hsv_to_rgb(hsv: Tensor) -> Tensor:
    """Inverse of :func:`_rgb_to_hsv`."""
    h, s, v = hsv.unbind(-3)
    h6 = h.remainder(1.0) * 6
    sector = h6.floor()
    f = h6 - sector
    sector = sector.long().remainder(6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    # (R, G, B) per sector 0..5, each picked from (v, p, q, t).
    table = torch.tensor([[0, 3, 1], [2, 0, 1], [1, 0, 3], [1, 2, 0], [3, 1, 0], [0, 1, 2]], device=h.device)
    choices = torch.stack((v, p, q, t), -3)  # (..., 4, H, W)
    index = table[sector].movedim(-1, -3)  # (..., 3, H, W)
    return choices.gather(-3, index)


def hue_shift(images: Tensor, shift: float | Tensor) -> Tensor:
    """Rotate the hue in HSV space, keeping saturation and value.

    Grey pixels (R = G = B) have no hue and are unchanged; the output stays in [0, 1]; a shift of 1 is a
    full turn (the identity).

    Args:
        images: ``(..., 3, H, W)`` RGB in [0, 1].
        shift: ``(...)`` hue change as a fraction of the full hue circle (+0.05 = +18 degrees,
            red towards yellow).

    Returns:
        ``(..., 3, H, W)``, same dtype and device.
    """
    _check_images(images)
    hsv = _rgb_to_hsv(images.clamp(0, 1))
    shift = _per_image(shift, images).reshape(*images.shape[:-3], 1, 1)
    hue = (hsv[..., 0, :, :] + shift).remainder(1.0)
    return _hsv_to_rgb(torch.stack((hue, hsv[..., 1, :, :], hsv[..., 2, :, :]), -3)).to(images.dtype)


# --------------------------------------------------------------------------------------------
# The camera model: configuration, sampler, application
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraNoiseConfig:
    """Ranges and probabilities of the camera model (defaults: the thesis's section 4.3 / Stillleben).

    Attributes:
        aberration_shift: largest ``|dx|``, ``|dy|`` of R and B, as a fraction of the image size.
        aberration_scale: R and B scale uniform in ``[1 - aberration_scale, 1 + aberration_scale]``.
        blur_p: probability that an image is blurred.
        blur_sigma: ``(low, high)`` of the uniform blur sigma, pixels.
        exposure_stops: ``(low, high)`` of the uniform exposure shift, stops.
        exposure_linear: apply exposure to linear intensity (see :func:`exposure`).
        noise_p: probability that an image gets sensor noise.
        noise_signal: ``(low, high)`` of the uniform Poisson factor ``a`` (variance per unit intensity).
        noise_read: ``(low, high)`` of the uniform read-noise standard deviation ``b``.
        hue: hue shift uniform in ``[-hue, hue]``, fraction of the hue circle.
        final_sigma: sigma of the final blur applied to every image, pixels (0 = none).
    """

    aberration_shift: float = 0.002
    aberration_scale: float = 0.002
    blur_p: float = 0.7
    blur_sigma: tuple[float, float] = (0.0, 3.0)
    exposure_stops: tuple[float, float] = (-2.0, 1.2)
    exposure_linear: bool = True
    noise_p: float = 0.7
    noise_signal: tuple[float, float] = (0.0005, 0.002)
    noise_read: tuple[float, float] = (0.005, 0.03)
    hue: float = 0.05
    final_sigma: float = 0.4

    def without(self, *steps: str) -> CameraNoiseConfig:
        """This configuration with the named steps (see :data:`STEPS`) switched off."""
        changes: dict = {}
        for step in steps:
            if step not in STEPS:
                raise ValueError(f"unknown camera-noise step {step!r}; choose from {STEPS}")
            changes.update(_STEP_OFF[step])
        return dataclasses.replace(self, **changes)

    def only(self, *steps: str) -> CameraNoiseConfig:
        """This configuration with every step but the named ones switched off (e.g. ``only("blur")``)."""
        for step in steps:
            if step not in STEPS:
                raise ValueError(f"unknown camera-noise step {step!r}; choose from {STEPS}")
        return self.without(*(s for s in STEPS if s not in steps))

    @classmethod
    def disabled(cls) -> CameraNoiseConfig:
        """Every step off: :func:`camera_noise` is then the identity (up to rounding)."""
        return cls().without(*STEPS)


@dataclass(frozen=True)
class CameraNoiseParams:
    """One draw of the camera model's parameters, for a batch of shape ``(...)``.

    Attributes:
        aberration_shift: ``(..., 3, 2)`` per-channel ``(dx, dy)``, fraction of the image size (G is 0).
        aberration_scale: ``(..., 3)`` per-channel scale (G is 1).
        blur_sigma: ``(...)`` pixels; 0 for images not blurred.
        exposure_stops: ``(...)``.
        noise_signal: ``(...)`` Poisson factor ``a``; 0 for images without noise.
        noise_read: ``(...)`` read-noise std ``b``; 0 for images without noise.
        hue: ``(...)`` fraction of the hue circle.
        final_sigma: pixels, the same for all images.
        exposure_linear: whether exposure acts on linear intensity.
    """

    aberration_shift: Tensor
    aberration_scale: Tensor
    blur_sigma: Tensor
    exposure_stops: Tensor
    noise_signal: Tensor
    noise_read: Tensor
    hue: Tensor
    final_sigma: float
    exposure_linear: bool = True

    def __getitem__(self, index) -> CameraNoiseParams:
        """The parameters of a sub-batch, indexing the batch dims (``params[i]`` for image ``i``)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return CameraNoiseParams(**{k: (v[index] if isinstance(v, Tensor) else v) for k, v in fields.items()})


def sample_camera_noise_params(
    batch_shape: int | tuple[int, ...],
    *,
    generator: int | torch.Generator,
    config: CameraNoiseConfig = CameraNoiseConfig(),
) -> CameraNoiseParams:
    """Draw independent camera-model parameters for every image of a batch.

    Args:
        batch_shape: the images' batch shape (``()`` for one image).
        generator: a seed (a CPU generator is made from it) or a ``torch.Generator``.
        config: ranges and probabilities.

    Returns:
        Parameters as float32 tensors on the generator's device.
    """
    shape = (batch_shape,) if isinstance(batch_shape, int) else tuple(batch_shape)
    gen = torch_generator(generator)
    cfg = config
    # Chromatic aberration: R and B move relative to G.
    shift = _uniform((*shape, 3, 2), -cfg.aberration_shift, cfg.aberration_shift, gen)
    scale = _uniform((*shape, 3), 1 - cfg.aberration_scale, 1 + cfg.aberration_scale, gen)
    shift[..., 1, :] = 0
    scale[..., 1] = 1
    blurred = torch.rand(shape, generator=gen, device=gen.device) < cfg.blur_p
    sigma = torch.where(blurred, _uniform(shape, *cfg.blur_sigma, gen), 0.0)
    stops = _uniform(shape, *cfg.exposure_stops, gen)
    noisy = torch.rand(shape, generator=gen, device=gen.device) < cfg.noise_p
    signal = torch.where(noisy, _uniform(shape, *cfg.noise_signal, gen), 0.0)
    read = torch.where(noisy, _uniform(shape, *cfg.noise_read, gen), 0.0)
    hue = _uniform(shape, -cfg.hue, cfg.hue, gen)
    return CameraNoiseParams(
        aberration_shift=shift,
        aberration_scale=scale,
        blur_sigma=sigma,
        exposure_stops=stops,
        noise_signal=signal,
        noise_read=read,
        hue=hue,
        final_sigma=float(cfg.final_sigma),
        exposure_linear=cfg.exposure_linear,
    )


def apply_camera_noise(images: Tensor, params: CameraNoiseParams, *, generator: int | torch.Generator) -> Tensor:
    """Apply the six steps with given parameters, in the thesis's order; only the noise field is random.

    Steps whose parameters are neutral for the whole batch (zero shift and unit scale, sigma 0, 0 stops,
    no noise, no hue shift) are skipped, so a disabled step costs nothing and changes nothing.

    Args:
        images: ``(..., 3, H, W)`` RGB in [0, 1].
        params: parameters for the batch shape ``(...)`` (see :func:`sample_camera_noise_params`).
        generator: a seed or a ``torch.Generator`` for the sensor-noise field.

    Returns:
        ``(..., 3, H, W)`` in [0, 1], same dtype and device.
    """
    _check_images(images)
    p = params
    x = images
    if (p.aberration_shift != 0).any() or (p.aberration_scale != 1).any():
        x = chromatic_aberration(x, p.aberration_shift, p.aberration_scale)
    if (p.blur_sigma > 0).any():
        x = gaussian_blur(x, p.blur_sigma)
    if (p.exposure_stops != 0).any():
        x = exposure(x, p.exposure_stops, linear=p.exposure_linear)
    if (p.noise_signal > 0).any() or (p.noise_read > 0).any():
        x = poisson_gaussian_noise(x, p.noise_signal, p.noise_read, generator=generator)
    if (p.hue != 0).any():
        x = hue_shift(x, p.hue)
    if p.final_sigma > 0:
        x = gaussian_blur(x, p.final_sigma)
    return x.clamp(0, 1)


def camera_noise(
    images: Tensor, *, generator: int | torch.Generator, config: CameraNoiseConfig = CameraNoiseConfig()
) -> Tensor:
    """Stillleben's camera model (thesis section 4.3) with independent random parameters per image.

    Draws the parameters first (:func:`sample_camera_noise_params`), then the noise field, both from
    ``generator``, so the same seed gives the same output.

    Args:
        images: ``(..., 3, H, W)`` RGB in [0, 1], one image or a batch, on any device.
        generator: a seed or a ``torch.Generator``. A seed makes a generator on the images' device (so a
            GPU batch draws its noise on the GPU); pass a CPU generator for device-independent draws.
        config: ranges and probabilities; e.g. ``CameraNoiseConfig().only("blur")``.

    Returns:
        ``(..., 3, H, W)`` in [0, 1], same dtype and device.
    """
    _check_images(images)
    gen = _generator(generator, images.device)
    params = sample_camera_noise_params(images.shape[:-3], generator=gen, config=config)
    return apply_camera_noise(images, params, generator=gen)


# --------------------------------------------------------------------------------------------
# Point clouds
# --------------------------------------------------------------------------------------------


def rotate_points_noise(
    points: Tensor, *, max_angle_deg: float = 15.0, generator: int | torch.Generator
) -> tuple[Tensor, Tensor]:
    """Rotational noise on object point clouds (thesis section 4.3, the ``T_noise_obj`` of eq. 4.7).

    Each cloud is rotated about the object-frame origin by an angle uniform in ``[0, max_angle_deg]``
    about a uniformly random axis (:func:`caret.rotations.random_rotations_up_to`).

    Args:
        points: ``(..., N, 3)`` points in the object frame, metres.
        max_angle_deg: largest rotation angle, degrees.
        generator: a seed or a CPU ``torch.Generator``.

    Returns:
        ``(noisy_points, T_noise_obj)``: ``(..., N, 3)`` points in the noise frame, equal to
        ``apply_transform(T_noise_obj, points)``, and ``(..., 4, 4)`` pure rotations (zero translation).
    """
    if points.dim() < 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be (..., N, 3), got shape {tuple(points.shape)}")
    rotation = random_rotations_up_to(
        tuple(points.shape[:-2]), math.radians(max_angle_deg), generator=generator, dtype=points.dtype
    ).to(points.device)
    zero = torch.zeros(*points.shape[:-2], 3, dtype=points.dtype, device=points.device)
    T_noise_obj = make_transform(rotation, zero)
    return apply_transform(T_noise_obj, points), T_noise_obj
