"""caret.augment: the camera model of thesis section 4.3 and rotational point-cloud noise.

Speed (not asserted, measured by hand on the 2-core development CPU, torch 2.13): ``camera_noise`` on a
float32 batch of 16 x 3 x 256 x 256 with the default config takes about 0.25 s (about 15 ms per image;
0.3 s on one thread). Each step alone: Poisson-Gaussian noise ~110 ms (the Poisson draw), hue ~45 ms,
aberration ~35 ms, exposure ~20 ms, blur ~10 ms, final blur ~6 ms.
"""

import math

import pytest
import torch

from caret.augment import (
    STEPS,
    CameraNoiseConfig,
    apply_camera_noise,
    camera_noise,
    chromatic_aberration,
    exposure,
    gaussian_blur,
    hue_shift,
    poisson_gaussian_noise,
    rotate_points_noise,
    sample_camera_noise_params,
)
from caret.geometry import apply_transform, rotation_of, translation_of
from caret.rotations import geodesic_angle


def _images(*shape, seed=0, dtype=torch.float32):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _colourful(seed=0, size=24):
    """A smooth, saturated test image (blur and resampling have something to act on)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, 6, 6, generator=g)
    return torch.nn.functional.interpolate(coarse, size=(size, size), mode="bilinear", align_corners=False)[0]


# --------------------------------------------------------------------------------------------
# Each step at zero strength is the identity
# --------------------------------------------------------------------------------------------


def test_every_step_is_identity_at_zero_strength():
    x = _images(2, 3, 20, 24)
    torch.testing.assert_close(chromatic_aberration(x, 0.0, 1.0), x, atol=1e-6, rtol=0)
    assert torch.equal(gaussian_blur(x, 0.0), x)
    torch.testing.assert_close(gaussian_blur(x, torch.tensor([0.0, 0.0])), x, atol=1e-6, rtol=0)
    torch.testing.assert_close(exposure(x, 0.0), x, atol=1e-6, rtol=0)
    assert torch.equal(exposure(x, 0.0, linear=False), x)
    assert torch.equal(poisson_gaussian_noise(x, 0.0, 0.0, generator=0), x)
    torch.testing.assert_close(hue_shift(x, 0.0), x, atol=1e-6, rtol=0)
    torch.testing.assert_close(hue_shift(x, 1.0), x, atol=1e-5, rtol=0)  # a full turn
    torch.testing.assert_close(camera_noise(x, generator=3, config=CameraNoiseConfig.disabled()), x)


def test_config_only_and_without_switch_steps():
    cfg = CameraNoiseConfig()
    blur_only = cfg.only("blur")
    assert blur_only.blur_p == cfg.blur_p and blur_only.blur_sigma == cfg.blur_sigma
    assert blur_only.noise_p == 0 and blur_only.hue == 0 and blur_only.final_sigma == 0
    assert blur_only.exposure_stops == (0.0, 0.0) and blur_only.aberration_shift == 0
    assert cfg.without("hue").hue == 0 and cfg.without("hue").blur_p == cfg.blur_p
    assert CameraNoiseConfig.disabled() == cfg.only()
    with pytest.raises(ValueError, match="unknown camera-noise step"):
        cfg.only("jpeg")
    # With only the final blur on, camera_noise is exactly that blur.
    x = _images(2, 3, 16, 16)
    final_only = camera_noise(x, generator=0, config=cfg.only("final_blur"))
    torch.testing.assert_close(final_only, gaussian_blur(x, 0.4))
    assert set(STEPS) == {"aberration", "blur", "exposure", "noise", "hue", "final_blur"}


# --------------------------------------------------------------------------------------------
# camera_noise: determinism, shapes, ranges, per-image parameters, probabilities
# --------------------------------------------------------------------------------------------


def test_camera_noise_deterministic_per_seed_and_different_across_seeds():
    x = _images(4, 3, 32, 32)
    a = camera_noise(x, generator=7)
    assert torch.equal(a, camera_noise(x, generator=7))
    assert torch.equal(a, camera_noise(x, generator=torch.Generator().manual_seed(7)))
    assert not torch.allclose(a, camera_noise(x, generator=8))
    assert not torch.allclose(a, x)


@pytest.mark.parametrize("shape", [(3, 20, 24), (2, 3, 3, 20, 24)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_camera_noise_preserves_shape_dtype_and_range(shape, dtype):
    # Extremes (all 0, all 1) plus random values: exposure and noise must not leave [0, 1].
    x = _images(*shape, dtype=dtype)
    x[..., :4, :] = 1.0
    x[..., -4:, :] = 0.0
    y = camera_noise(x, generator=1)
    assert y.shape == x.shape and y.dtype == dtype and y.device == x.device
    assert y.min() >= 0 and y.max() <= 1 and torch.isfinite(y).all()


def test_sampled_parameters_are_in_range_and_per_image():
    cfg = CameraNoiseConfig()
    p = sample_camera_noise_params((40,), generator=0, config=cfg)
    assert p.aberration_shift.shape == (40, 3, 2) and p.aberration_scale.shape == (40, 3)
    assert p.aberration_shift.abs().max() <= cfg.aberration_shift
    assert ((p.aberration_scale - 1).abs() <= cfg.aberration_scale + 1e-7).all()
    assert torch.equal(p.aberration_shift[:, 1], torch.zeros(40, 2)) and (p.aberration_scale[:, 1] == 1).all()
    assert ((p.blur_sigma >= 0) & (p.blur_sigma <= 3)).all()
    assert ((p.exposure_stops >= -2) & (p.exposure_stops <= 1.2)).all()
    assert (p.hue.abs() <= 0.05).all()
    on = p.noise_signal > 0
    assert torch.equal(on, p.noise_read > 0)
    assert ((p.noise_signal[on] >= 0.0005) & (p.noise_signal[on] <= 0.002)).all()
    assert ((p.noise_read[on] >= 0.005) & (p.noise_read[on] <= 0.03)).all()
    assert p.final_sigma == 0.4
    # Each image its own draw: the continuous parameters are all distinct.
    for values in (p.exposure_stops, p.hue, p.aberration_shift[:, 0, 0], p.aberration_scale[:, 2]):
        assert values.unique().numel() == 40


def test_each_image_in_a_batch_gets_its_own_parameters():
    # Identical images come out different, and image i of the batch is image i processed alone with
    # parameters i (noise off, so the steps are deterministic given their parameters).
    x = _colourful().expand(5, 3, 24, 24).contiguous()
    cfg = CameraNoiseConfig().without("noise")
    params = sample_camera_noise_params(5, generator=11, config=cfg)
    y = apply_camera_noise(x, params, generator=0)
    for i in range(5):
        torch.testing.assert_close(y[i], apply_camera_noise(x[i], params[i], generator=0), atol=1e-6, rtol=0)
        if i:
            assert (y[i] - y[0]).abs().max() > 1e-3
    z = camera_noise(x, generator=11)
    assert all((z[i] - z[0]).abs().max() > 1e-3 for i in range(1, 5))


def test_probability_knobs():
    n = 4000
    never = sample_camera_noise_params(n, generator=0, config=CameraNoiseConfig(blur_p=0.0, noise_p=0.0))
    assert (never.blur_sigma == 0).all() and (never.noise_signal == 0).all() and (never.noise_read == 0).all()
    always = sample_camera_noise_params(n, generator=0, config=CameraNoiseConfig(blur_p=1.0, noise_p=1.0))
    assert (always.blur_sigma > 0).all() and (always.noise_read > 0).all()
    default = sample_camera_noise_params(n, generator=0)
    for frac in ((default.blur_sigma > 0).float().mean(), (default.noise_read > 0).float().mean()):
        assert abs(frac - 0.7) < 0.03  # 4 standard errors
    # blur p = 0 never blurs: a noise image keeps its exact pixels through camera_noise.
    x = _images(6, 3, 16, 16)
    assert torch.equal(camera_noise(x, generator=2, config=CameraNoiseConfig(blur_p=0.0).only("blur")), x)


# --------------------------------------------------------------------------------------------
# Blur
# --------------------------------------------------------------------------------------------


def test_blur_keeps_constant_images_and_their_mean():
    x = torch.full((2, 3, 17, 23), 0.37)
    y = gaussian_blur(x, torch.tensor([3.0, 1.3]))
    torch.testing.assert_close(y, x, atol=1e-6, rtol=0)


def test_blur_reduces_noise_variance_as_theory_says():
    # White noise of variance v through a 2D Gaussian of sigma s has variance ~ v / (4 pi s^2).
    x = _images(1, 3, 128, 128, seed=5, dtype=torch.float64)
    for sigma in (1.0, 2.0):
        y = gaussian_blur(x, sigma)[..., 16:-16, 16:-16]  # away from the replicated border
        ratio = y.var() / x.var()
        assert ratio == pytest.approx(1 / (4 * math.pi * sigma**2), rel=0.15)
    assert gaussian_blur(x, 2.0).mean() == pytest.approx(float(x.mean()), abs=2e-3)


def test_blur_sigma_per_image():
    x = _images(2, 3, 32, 32)
    y = gaussian_blur(x, torch.tensor([0.0, 2.0]))
    torch.testing.assert_close(y[0], x[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(y[1], gaussian_blur(x[1], 2.0), atol=1e-6, rtol=0)
    with pytest.raises(ValueError):
        gaussian_blur(x, -1.0)


# --------------------------------------------------------------------------------------------
# Exposure
# --------------------------------------------------------------------------------------------


def test_exposure_plus_one_stop_doubles_dark_pixels():
    dark = torch.linspace(0.0, 0.02, 3 * 4 * 5).reshape(3, 4, 5)  # within sRGB's linear segment at 2x
    torch.testing.assert_close(exposure(dark, 1.0), 2 * dark, atol=1e-6, rtol=1e-5)
    mid = torch.linspace(0.0, 0.5, 60).reshape(3, 4, 5)
    torch.testing.assert_close(exposure(mid, 1.0, linear=False), 2 * mid)
    torch.testing.assert_close(exposure(dark, -2.0), dark / 4, atol=1e-6, rtol=1e-5)


def test_exposure_acts_on_linear_intensity_and_clamps():
    # sRGB 0.5 is linear 0.21404; doubled, 0.428082, which encodes as 0.685836.
    x = torch.full((3, 2, 2), 0.5)
    torch.testing.assert_close(exposure(x, 1.0), torch.full_like(x, 0.685836), atol=2e-6, rtol=0)
    bright = torch.full((3, 2, 2), 0.9)
    assert torch.equal(exposure(bright, 1.2, linear=False), torch.ones_like(bright))
    torch.testing.assert_close(exposure(bright, 1.2), torch.ones_like(bright), atol=1e-6, rtol=0)  # saturated
    # One stop per image: image 0 brighter, image 1 darker.
    y = exposure(torch.full((2, 3, 2, 2), 0.3), torch.tensor([1.0, -1.0]))
    assert (y[0] > 0.3).all() and (y[1] < 0.3).all()


# --------------------------------------------------------------------------------------------
# Poisson-Gaussian noise
# --------------------------------------------------------------------------------------------


def test_noise_is_zero_mean_with_variance_a_x_plus_b_squared():
    a, b = 0.002, 0.02
    levels = torch.tensor([0.2, 0.5, 0.8], dtype=torch.float64)
    x = levels[:, None, None, None].expand(3, 3, 64, 64)  # three flat images
    y = poisson_gaussian_noise(x, a, b, generator=0)
    err = (y - x).flatten(1)
    n = err.shape[1]
    for i, level in enumerate(levels.tolist()):
        var = a * level + b**2
        assert abs(err[i].mean()) < 4 * math.sqrt(var / n)
        assert err[i].var() == pytest.approx(var, rel=0.06)
    assert err[0].var() < err[1].var() < err[2].var()  # signal-dependent
    # Read noise alone is the same at every level; shot noise alone grows linearly.
    read = (poisson_gaussian_noise(x, 0.0, b, generator=1) - x).flatten(1).var(1)
    torch.testing.assert_close(read, torch.full((3,), b**2, dtype=torch.float64), rtol=0.06, atol=0)
    shot = (poisson_gaussian_noise(x, a, 0.0, generator=1) - x).flatten(1).var(1)
    torch.testing.assert_close(shot, a * levels, rtol=0.06, atol=0)


def test_noise_stays_in_range_and_is_seeded():
    x = _images(2, 3, 16, 16)
    y = poisson_gaussian_noise(x, 0.01, 0.1, generator=3)
    assert y.min() >= 0 and y.max() <= 1 and y.dtype == x.dtype
    assert torch.equal(y, poisson_gaussian_noise(x, 0.01, 0.1, generator=3))
    assert not torch.equal(y, poisson_gaussian_noise(x, 0.01, 0.1, generator=4))
    # Per image: image 0 without noise is untouched.
    z = poisson_gaussian_noise(x, torch.tensor([0.0, 0.01]), torch.tensor([0.0, 0.1]), generator=3)
    assert torch.equal(z[0], x[0]) and not torch.equal(z[1], x[1])


# --------------------------------------------------------------------------------------------
# Hue
# --------------------------------------------------------------------------------------------


def test_hue_shift_keeps_grey_and_round_trips():
    grey = torch.linspace(0, 1, 30).reshape(1, 5, 6).expand(3, 5, 6)
    assert torch.equal(hue_shift(grey, 0.05), grey)
    x = _images(4, 3, 16, 16, seed=2)
    for shift in (0.05, -0.05, 0.3):
        y = hue_shift(x, shift)
        assert y.min() >= 0 and y.max() <= 1
        torch.testing.assert_close(hue_shift(y, -shift), x, atol=1e-5, rtol=0)
    assert (hue_shift(x, 0.05) - x).abs().max() > 0.05
    # Saturation (max - min) and value (max) are kept.
    y = hue_shift(x, 0.05)
    torch.testing.assert_close(y.amax(-3), x.amax(-3), atol=1e-6, rtol=0)
    torch.testing.assert_close(y.amin(-3), x.amin(-3), atol=1e-6, rtol=0)


def test_hue_shift_known_colours():
    red = torch.tensor([1.0, 0.0, 0.0])[:, None, None].expand(3, 2, 2)
    green = torch.tensor([0.0, 1.0, 0.0])[:, None, None].expand(3, 2, 2)
    yellow = torch.tensor([1.0, 1.0, 0.0])[:, None, None].expand(3, 2, 2)
    torch.testing.assert_close(hue_shift(red, 1 / 3), green, atol=1e-6, rtol=0)
    torch.testing.assert_close(hue_shift(red, 1 / 6), yellow, atol=1e-6, rtol=0)
    torch.testing.assert_close(hue_shift(green, -1 / 3), red, atol=1e-6, rtol=0)
    # One shift per image.
    both = hue_shift(torch.stack((red, red)), torch.tensor([1 / 3, 1 / 6]))
    torch.testing.assert_close(both, torch.stack((green, yellow)), atol=1e-6, rtol=0)


# --------------------------------------------------------------------------------------------
# Chromatic aberration
# --------------------------------------------------------------------------------------------


def test_chromatic_aberration_moves_edges_in_r_and_b_only():
    h = w = 32
    edge = (torch.arange(w) >= 16).float().expand(h, w)  # 0 left of column 16, 1 from it on
    x = torch.stack((edge, edge, edge.T))  # R, G: vertical edge; B: horizontal edge (row 16)
    shift = torch.tensor([[4 / w, 0.0], [0.0, 0.0], [0.0, -3 / h]])  # R 4 px right, B 3 px up
    y = chromatic_aberration(x, shift, torch.ones(3))
    cols = torch.arange(w)
    torch.testing.assert_close(y[0], (cols >= 20).float().expand(h, w), atol=1e-5, rtol=0)
    torch.testing.assert_close(y[1], x[1], atol=1e-6, rtol=0)
    torch.testing.assert_close(y[2], (cols >= 13).float().expand(h, w).T, atol=1e-5, rtol=0)
    # A half-pixel shift gives a half-way value at the edge.
    half = chromatic_aberration(x, torch.tensor([[0.5 / w, 0], [0, 0], [0, 0]]), torch.ones(3))
    torch.testing.assert_close(half[0, :, 16], torch.full((h,), 0.5), atol=1e-5, rtol=0)


def test_chromatic_aberration_scales_about_the_centre():
    w = 33
    ramp = (torch.arange(w, dtype=torch.float64) / (w - 1)).expand(w, w)
    x = torch.stack((ramp, ramp, ramp))
    s = 1.25
    y = chromatic_aberration(x, torch.zeros(3, 2, dtype=torch.float64), torch.tensor([s, 1.0, 1 / s]))
    c = 0.5  # the centre column's value
    torch.testing.assert_close(y[0], c + (ramp - c) / s)  # magnified: values pulled towards the centre
    torch.testing.assert_close(y[1], x[1])
    interior = slice(7, -7)  # where the shrunk channel samples inside the image (no border padding)
    torch.testing.assert_close(y[2][:, interior], (c + (ramp - c) * s)[:, interior])


def test_sampled_aberration_is_sub_pixel_at_256():
    # +-0.002 of 256 px is at most ~0.5 px (plus 0.002 * 128 px from the scale at the border).
    x = _colourful(size=256)[None]
    y = camera_noise(x, generator=0, config=CameraNoiseConfig().only("aberration"))
    assert not torch.equal(y, x)
    torch.testing.assert_close(y[:, 1], x[:, 1], atol=1e-6, rtol=0)  # G fixed
    assert (y - x).abs().max() < 0.1


# --------------------------------------------------------------------------------------------
# Rotational noise on point clouds
# --------------------------------------------------------------------------------------------


def test_rotate_points_noise_properties():
    pts = torch.randn(2, 50, 40, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    noisy, T = rotate_points_noise(pts, generator=0)
    assert noisy.shape == pts.shape and T.shape == (2, 50, 4, 4) and T.dtype == pts.dtype
    assert torch.equal(noisy, apply_transform(T, pts))
    homog = torch.cat((pts, torch.ones(*pts.shape[:-1], 1, dtype=pts.dtype)), -1)
    torch.testing.assert_close(noisy, (homog @ T.transpose(-1, -2))[..., :3])
    R = rotation_of(T)
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(2, 50, dtype=torch.float64))
    assert torch.equal(translation_of(T), torch.zeros(2, 50, 3, dtype=torch.float64))
    assert torch.equal(T[..., 3, :], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(2, 50, 4))
    angles = torch.rad2deg(geodesic_angle(eye, R))
    assert angles.min() >= 0 and angles.max() <= 15 + 1e-9
    assert angles.max() > 13 and angles.min() < 2  # uniform in [0, 15]: both ends are reached
    # Norms (distances to the object origin) are kept: a rotation about the origin.
    torch.testing.assert_close(noisy.norm(dim=-1), pts.norm(dim=-1))


def test_rotate_points_noise_seed_max_angle_and_single_cloud():
    pts = torch.randn(100, 3, generator=torch.Generator().manual_seed(1))
    a, Ta = rotate_points_noise(pts, generator=5)
    b, Tb = rotate_points_noise(pts, generator=5)
    assert torch.equal(a, b) and torch.equal(Ta, Tb) and Ta.shape == (4, 4) and a.dtype == torch.float32
    assert not torch.equal(Ta, rotate_points_noise(pts, generator=6)[1])
    _, T0 = rotate_points_noise(pts, max_angle_deg=0.0, generator=5)
    torch.testing.assert_close(T0, torch.eye(4))
    many = torch.zeros(500, 1, 3)
    _, T = rotate_points_noise(many, max_angle_deg=5.0, generator=0)
    angles = torch.rad2deg(geodesic_angle(torch.eye(3).expand(500, 3, 3), rotation_of(T)))
    assert angles.max() <= 5 + 1e-3 and angles.mean() == pytest.approx(2.5, abs=0.3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_camera_noise_on_gpu():
    x = _images(4, 3, 64, 64).cuda()
    y = camera_noise(x, generator=0)
    assert y.device == x.device and y.shape == x.shape and 0 <= y.min() and y.max() <= 1
    assert torch.equal(y, camera_noise(x, generator=0))
    # A CPU generator draws on the CPU: same parameters as on CPU images.
    cpu = camera_noise(x.cpu(), generator=torch.Generator().manual_seed(1))
    gpu = camera_noise(x, generator=torch.Generator().manual_seed(1))
    assert (gpu.cpu() - cpu).abs().mean() < 1e-4  # mean, not max: a Poisson count may differ by one


@pytest.mark.parametrize("rate", [0.5, 3.0, 31.0, 40.0, 400.0])
def test_poisson_draws_have_the_poisson_mean_and_variance(rate):
    """Exact Poisson draws below the switch-over rate (integers), the normal approximation above it: the mean
    and the variance equal the rate either way."""
    from caret.augment import _NORMAL_POISSON_RATE, _poisson

    draws = _poisson(torch.full((400_000,), rate), torch.Generator().manual_seed(0))
    assert float(draws.mean()) == pytest.approx(rate, rel=0.01, abs=0.01)
    assert float(draws.var()) == pytest.approx(rate, rel=0.02, abs=0.01)
    if rate < _NORMAL_POISSON_RATE:
        assert torch.equal(draws, draws.round()) and bool((draws >= 0).all())
