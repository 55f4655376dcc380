"""caret.models: output shapes of every head, RoI-align, initial state, gradients."""

import pytest
import torch

from caret.models import CaRE, CaRET, CaretConfig, baseline, normalised_boxes, parameter_count, roi_align
from caret.rotations import REPRESENTATIONS

TINY = CaretConfig(width=8, refine_channels=16, roi_size=8, branch_channels=8, point_features=32, hidden=32)


def inputs(batch=2, size=256, n=4, p=64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, size, size, generator=gen), torch.randn(batch, n, p, 3, generator=gen) * 0.05


@pytest.mark.parametrize("rotation", sorted(REPRESENTATIONS))
def test_caret_output_shapes(rotation):
    model = CaRET(CaretConfig(**{**TINY.__dict__, "rotation": rotation}))
    images, points = inputs()
    out = model(images, points)
    assert out["seg_logits"].shape == (2, 5, 128, 128)  # thesis 4.2.1: (N + 1) x 128 x 128
    assert out["zmap"].shape == (2, 4, 64, 64)
    assert out["heatmap_logits"].shape == (2, 4, 32, 32)
    assert out["R_cam_canon"].shape == (2, 4, 3, 3) and out["T_canon_obj"].shape == (2, 4, 4, 4)
    assert out["signature"].shape == (2, 4, 32) and out["rois"].shape == (2, 4, 4)
    R = out["R_cam_canon"]
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5, rtol=0)


def test_initial_outputs():
    model = CaRET(TINY)
    images, points = inputs()
    out = model(images, points)
    # canonical module and rotation heads start near the identity; heatmaps at the focal prior; z near 0.7 m
    assert (out["T_canon_obj"] - torch.eye(4)).abs().max() < 0.1
    assert (out["R_cam_canon"] - torch.eye(3)).abs().max() < 0.1
    assert torch.sigmoid(out["heatmap_logits"]).mean().item() == pytest.approx(0.1, abs=0.05)
    assert out["zmap"].mean().item() == pytest.approx(0.7, abs=0.3)


def test_every_parameter_gets_a_gradient():
    model = CaRET(TINY)
    images, points = inputs()
    out = model(images, points)
    loss = sum(v.float().square().mean() for k, v in out.items() if k not in ("rois",))
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


def test_baseline_has_no_canonical_module():
    model = baseline(TINY)
    assert model.canonical is None and parameter_count(model) < parameter_count(CaRET(TINY))
    out = model(*inputs())
    assert torch.equal(out["T_canon_obj"], torch.eye(4).expand(2, 4, 4, 4))


def test_given_rois_are_used():
    model = CaRET(TINY).eval()
    images, points = inputs(batch=1)
    rois = torch.tensor([[[0.1, 0.1, 0.5, 0.5]] * 4])
    a = model(images, points, rois=rois)["R_cam_canon"]
    b = model(images, points, rois=rois * 0.5 + 0.25)["R_cam_canon"]
    assert torch.equal(model(images, points, rois=rois)["rois"], rois) and not torch.allclose(a, b)


def test_roi_align_samples_the_box():
    H, W = 16, 32
    xs = torch.arange(W, dtype=torch.float32).expand(H, W)
    ys = torch.arange(H, dtype=torch.float32)[:, None].expand(H, W)
    features = torch.stack((xs, ys))[None]  # channel 0: x, channel 1: y of each pixel centre
    boxes = normalised_boxes(torch.tensor([[[8.0, 4.0, 15.0, 11.0]]]), W, H)  # pixels 8..15 x 4..11
    patch = roi_align(features, boxes, 8)
    assert patch.shape == (1, 1, 2, 8, 8)
    torch.testing.assert_close(patch[0, 0, 0, 0], torch.arange(8.0, 16.0))  # one sample per pixel centre
    torch.testing.assert_close(patch[0, 0, 1, :, 0], torch.arange(4.0, 12.0))


def test_care_shapes_and_composition():
    model = CaRE(CaretConfig(**{**TINY.__dict__, "num_categories": 1}))
    images = torch.rand(3, 3, 256, 256)
    out = model(images, torch.randn(3, 64, 3) * 0.05)
    assert out["R_cam_obj"].shape == (3, 3, 3)
    torch.testing.assert_close(out["R_cam_obj"], out["R_cam_canon"] @ out["T_canon_obj"][..., :3, :3])


def test_config_validation():
    with pytest.raises(ValueError, match="quat"):
        CaretConfig(rotation="euler")
    with pytest.raises(ValueError, match="power of two"):
        CaretConfig(roi_size=12)


def test_bf16_autocast_keeps_rotations_float32_and_orthonormal():
    model = CaRET(TINY)
    images, points = inputs(batch=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images.contiguous(memory_format=torch.channels_last), points)
    R = out["R_cam_canon"]
    assert R.dtype == torch.float32 and out["T_canon_obj"].dtype == torch.float32
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5, rtol=0)
