"""The crop rotation branch: inside CaRET, in the training step, and alone on a tiny set (the ladder)."""

from dataclasses import replace

import pytest
import torch

from caret.crop_rotation import CropRotationConfig, CropRotationNet, hypothesis_loss, point_distance
from caret.crops import crop_to_camera
from caret.dataset import PoseDataset, SplitSpec, generate
from caret.geometry import intrinsics_matrix
from caret.ladder import LadderConfig, load_objects, run_ladder
from caret.models import CaRET, CaretConfig, crop_inputs
from caret.rotations import random_rotations
from caret.scenes import SceneConfig
from caret.shapes import build_catalog
from caret.train import PRESETS, TrainConfig, training_step

SMALL_CROP = CropRotationConfig(crop_size=32, width=8, hidden=32)
CONFIG = replace(PRESETS["smoke"].model, rotation_input="crop", crop=SMALL_CROP)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    spec = SplitSpec("train", "train", seed=21, frames_per_scene=4, scene=SceneConfig(width=128, height=128, focal=140.0, distractors=1))
    generate(root, spec, 4, catalog=build_catalog(n_train=2, n_val=1, n_test=1), workers=1, progress=False)
    return root


def test_caret_with_the_crop_branch_outputs_camera_rotations():
    torch.manual_seed(0)
    model = CaRET(CONFIG).eval()
    B, N = 2, CONFIG.num_categories
    images = torch.rand(B, 3, 128, 128)
    points = torch.randn(B, N, 64, 3) * 0.05
    K = intrinsics_matrix(140.0, 140.0, 63.5, 63.5).expand(B, 3, 3)
    with pytest.raises(ValueError, match="needs K"):
        model(images, points)
    out = model(images, points, K=K)
    assert out["R_cam_canon"].shape == (B, N, 3, 3) and out["R_crop_canon"].shape == (B, N, 1, 3, 3)
    assert torch.allclose(out["R_cam_canon"], crop_to_camera(out["R_crop_canon"][:, :, 0], out["R_crop_cam"]), atol=1e-6)
    assert torch.allclose(out["R_cam_canon"] @ out["R_cam_canon"].transpose(-1, -2), torch.eye(3).expand(B, N, 3, 3), atol=1e-5)
    # crops given by the caller are used as they are
    masks = torch.zeros(B, N, 128, 128, dtype=torch.bool)
    masks[:, :, 40:80, 30:90] = True
    crops = crop_inputs(images, masks, K, SMALL_CROP)
    assert crops[0].shape == (B, N, 4, 32, 32)
    again = model(images, points, crops=crops)
    assert torch.equal(again["R_crop_cam"], crops[1])


def test_crop_config_round_trips_through_json():
    config = TrainConfig(model=CONFIG, rotation_loss="diameter")
    assert TrainConfig.from_json(config.to_json()) == config
    with pytest.raises(ValueError, match="rotation_input='crop'"):
        TrainConfig(rotation_loss="diameter")
    with pytest.raises(ValueError, match="rotation_input"):
        CaretConfig(rotation_input="features")


def test_training_step_trains_the_crop_branch_and_the_canonical_module(tiny):
    data = PoseDataset(tiny, "train", sizes=None)
    batch = torch.utils.data.default_collate([data[i] for i in range(2)])
    config = replace(PRESETS["smoke"], model=CONFIG, rotation_loss="diameter")
    torch.manual_seed(0)
    model = CaRET(CONFIG)
    result = training_step(model, batch, config, torch.Generator().manual_seed(0))
    assert torch.isfinite(result.loss) and result.terms["scene"] > 0
    result.loss.backward()
    assert model.crop_branch.head.weight.grad.abs().sum() > 0
    assert model.canonical.mlp[-1].weight.grad.abs().sum() > 0


def test_hypothesis_loss_follows_the_best_hypothesis():
    R_true = random_rotations(8, generator=0)
    points = torch.randn(8, 50, 3)
    far = random_rotations(8, generator=1)
    out = {"R": torch.stack((far, R_true), 1), "score": torch.zeros(8, 2)}
    diameter, symmetric = torch.ones(8), torch.zeros(8, dtype=torch.bool)
    loss = hypothesis_loss(out, R_true, points, diameter, symmetric, epsilon=0.0)
    assert torch.isclose(loss, torch.tensor(2.0).log(), atol=1e-5)  # the exact hypothesis costs 0; only the scores' cross-entropy remains
    assert (point_distance(far, R_true, points, diameter, symmetric) > 0.1).all()
    # symmetric objects: a turn about the symmetry axis costs (almost) nothing
    ring = torch.stack((torch.cos(torch.arange(360.0).deg2rad()), torch.sin(torch.arange(360.0).deg2rad()), torch.zeros(360)), -1)
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert point_distance(turn, torch.eye(3), ring, torch.tensor(2.0), torch.tensor(True)) < 1e-3
    assert point_distance(turn, torch.eye(3), ring, torch.tensor(2.0), torch.tensor(False)) > 0.5


def test_a_short_run_fits_a_tiny_set(tiny):
    """Overfitting: a few hundred steps on a dozen objects cut their median rotation error by a lot."""
    branch = CropRotationConfig(crop_size=32, width=8, hidden=64, jitter=False, inplane_deg=0.0)
    config = LadderConfig(branch=branch, seconds=600, max_steps=250, batch_size=16, lr=3e-3, warmup_steps=20, train_frames=4, eval_every_s=1e9)
    result = run_ladder(tiny, config, train_split="train", test_split="train", progress=False)
    objects = load_objects(tiny, "train", 4)
    assert len(objects) >= 8
    first, last = result["log"][0]["train"], result["log"][-1]["train"]
    before = sum(v["median"] for v in first.values()) / len(first)
    after = sum(v["median"] for v in last.values()) / len(last)
    assert before > 60 and after < 0.5 * before, (first, last)
    assert result["log"][-1]["samples"] == 250 * 16
