"""caret.care: the CaRE dataset (determinism, poses that match the render, the cache), training and runs."""

import dataclasses
import math
import shutil

import numpy as np
import pytest
import torch

from caret import care
from caret.crop_rotation import CropRotationConfig
from caret.geometry import apply_transform, make_transform, project
from caret.models import CaRE, CaretConfig
from caret.runtime import seeded


def data_config(**overrides) -> care.CareDataConfig:
    base = dict(count=8, size=48, focal=52.5, n_train=2, n_val=0, n_test=1, num_points=128, seed=0)
    return care.CareDataConfig(**{**base, **overrides})


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny networks: one thread (on a shared 2-core machine, two threads can be 10-100x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("care")


@pytest.fixture(scope="module")
def data(folder):
    return care.build_care_dataset(data_config(count=12), folder)


def tiny_train(**overrides) -> care.CareTrainConfig:
    """The smoke preset's run, two epochs of batch 4 at a higher learning rate."""
    return dataclasses.replace(care.PRESETS["smoke"].train, **{"epochs": 2, "batch_size": 4, "lr": 3e-3, **overrides})


def mask_hits(masks: torch.Tensor, T_cam_obj: torch.Tensor, data: care.CareData) -> torch.Tensor:
    """Per frame, the fraction of the object's points that project onto its mask grown by one pixel."""
    grown = torch.nn.functional.max_pool2d(masks[:, None].float(), 3, stride=1, padding=1)[:, 0] > 0
    uv = (
        project(apply_transform(T_cam_obj.double(), data.points[data.instance].double()), data.K.double())
        .round()
        .long()
    )
    H, W = masks.shape[-2:]
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
    frame = torch.arange(len(masks))[:, None].expand_as(uv[..., 0])
    hit = grown[frame, uv[..., 1].clamp(0, H - 1), uv[..., 0].clamp(0, W - 1)] & inside
    return hit.double().mean(-1)


def test_poses_match_the_render(data):
    """Every surface point, posed with the stored T_cam_obj and projected with K, lands on the object's mask;
    another frame's rotation does not; the centre sits at the fixed position; the background is white."""
    assert mask_hits(data.masks, data.T_cam_obj, data).min() > 0.97
    wrong = care.pivot_poses(data.R_cam_obj.roll(1, 0), data.centres[data.instance], data.position)
    assert mask_hits(data.masks, wrong, data).mean() < 0.85
    centres_cam = apply_transform(data.T_cam_obj, data.centres[data.instance][:, None])[:, 0]
    torch.testing.assert_close(centres_cam, data.position.expand_as(centres_cam), atol=1e-5, rtol=0)
    assert (data.images[~data.masks] == 255).all() and data.masks.any((1, 2)).all()
    R = data.R_cam_obj.double()
    torch.testing.assert_close(
        R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-5, rtol=0
    )


def test_dataset_is_deterministic_frame_by_frame(data, folder, tmp_path):
    """Frame k depends only on (seed, k): a shorter dataset is the start of a longer one, rebuilt byte for byte."""
    short = care.build_care_dataset(data_config(count=5), tmp_path)
    for name in ("images", "masks", "R_cam_obj", "t_cam_obj", "instance"):
        assert torch.equal(getattr(short, name), getattr(data, name)[:5]), name
    again = care.build_care_dataset(data_config(count=5), tmp_path / "other")
    assert again.path.read_bytes() == short.path.read_bytes()
    other_seed = care.build_care_dataset(data_config(count=5, seed=1), tmp_path)
    assert not torch.equal(other_seed.R_cam_obj, short.R_cam_obj)


def test_cache_reloads_and_refuses_damaged_or_foreign_files(tmp_path, monkeypatch):
    config = data_config(count=3)
    built = care.build_care_dataset(config, tmp_path)
    assert built.path == tmp_path / config.file_name() and built.path.is_file()
    monkeypatch.setattr(care.data, "_render_arrays", lambda *a, **k: pytest.fail("rendered again instead of loading"))
    loaded = care.build_care_dataset(config, tmp_path)
    for name in ("images", "masks", "R_cam_obj", "t_cam_obj", "instance", "points", "centres", "T_design_obj"):
        assert torch.equal(getattr(loaded, name), getattr(built, name)), name
    assert loaded.instance_ids == built.instance_ids and loaded.config == config
    # a file made with other settings, under this config's name
    other = data_config(count=3, seed=5)
    shutil.copy(built.path, tmp_path / other.file_name())
    with pytest.raises(care.CareDataError, match="other settings.*seed"):
        care.build_care_dataset(other, tmp_path)
    # a truncated file
    data = built.path.read_bytes()
    built.path.write_bytes(data[: len(data) // 2])
    with pytest.raises(care.CareDataError, match="damaged"):
        care.build_care_dataset(config, tmp_path)
    monkeypatch.undo()
    rebuilt = care.build_care_dataset(config, tmp_path, rebuild=True)
    assert torch.equal(rebuilt.images, built.images) and rebuilt.path.read_bytes() == data


def test_inplane_rotation_of_images_matches_the_turned_pose(data):
    """rotate_images turns the image exactly as R_z turns the pose: the points still land on the mask."""
    angles = torch.linspace(-math.pi, math.pi, len(data), dtype=torch.float64)
    masks = care.rotate_images(data.masks[:, None].float(), angles, data.K)[:, 0] > 0.5
    Rz = care.rotation_about_optical_axis(angles)
    turned = make_transform(Rz @ data.R_cam_obj.double(), (Rz @ data.t_cam_obj.double()[..., None])[..., 0])
    assert mask_hits(masks, turned, data).min() > 0.95
    backwards = make_transform(Rz.mT @ data.R_cam_obj.double(), (Rz.mT @ data.t_cam_obj.double()[..., None])[..., 0])
    assert mask_hits(masks, backwards, data).mean() < 0.85
    zero = care.rotate_images(data.image_batch(torch.arange(2)), torch.zeros(2), data.K)
    torch.testing.assert_close(zero, data.image_batch(torch.arange(2)), atol=1e-5, rtol=0)


def test_rotation_metrics_known_values(data):
    exact = care.rotation_metrics(data.R_cam_obj, data)
    assert exact["median_deg"] < 1e-3 and exact["add_accuracy"] == 1.0 and float(exact["add"].max()) < 1e-6
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0]))  # 180 degrees about the camera's x axis
    flipped = care.rotation_metrics(flip @ data.R_cam_obj, data)
    assert flipped["median_deg"] == pytest.approx(180.0, abs=1e-3) and flipped["add_accuracy"] == 0.0
    # the ADD of a rotation-only estimate is that of the pose that keeps the centre fixed
    x = data.points[data.instance].double() - data.centres[data.instance].double()[:, None]
    R = (flip @ data.R_cam_obj).double()
    expected = ((x @ R.mT) - (x @ data.R_cam_obj.double().mT)).norm(dim=-1).mean(-1)
    torch.testing.assert_close(flipped["add"], expected)
    # per instance: the exact estimate is right on every drill; a mix is right on exactly the drills left exact
    assert exact["add_accuracy_per_instance"].tolist() == [1.0] * len(data.instance_ids)
    mixed = torch.where((data.instance == 0)[:, None, None], data.R_cam_obj, flip @ data.R_cam_obj)
    per = care.rotation_metrics(mixed, data)["add_accuracy_per_instance"].tolist()
    assert per == [1.0] + [0.0] * (len(data.instance_ids) - 1)


def test_canonical_agreement_is_zero_in_the_design_frame(data):
    design = care.canonical_agreement(data.T_design_obj, data)
    assert design["disagreement_deg"] < 1e-3 and design["disagreement_cm"] < 1e-4
    identity = care.canonical_agreement(torch.eye(4).expand(len(data.points), 4, 4), data)
    assert identity["disagreement_deg"] > 0.1  # prealigned authoring frames: off by up to 10 degrees
    assert identity["canonical_loss"] > identity["canonical_loss_centred"] >= 0


def test_short_training_lowers_the_ploss_and_logs_the_canonical_loss_at_beta_0(data):
    config = tiny_train(epochs=6, beta=0.0, lr=1e-2)
    model, log = care.train_care(config, data, data)
    assert [row["epoch"] for row in log] == list(range(7))
    assert log[-1]["ploss"] < 0.9 * log[1]["ploss"]
    for row in log[1:]:
        assert math.isfinite(row["canonical"]) and row["canonical"] > 0 and row["canonical_centred"] > 0
        assert math.isfinite(row["val_median_deg"]) and 0 <= row["val_add_accuracy"] <= 1
    # at beta 0 nothing trains the canonical translation: its output rows keep their initial values
    with seeded(config.seed):
        fresh = CaRE(config.model)
    last, first = model.canonical.mlp[-1], fresh.canonical.mlp[-1]
    dim = 6
    assert torch.equal(last.weight[dim:], first.weight[dim:]) and torch.equal(last.bias[dim:], first.bias[dim:])
    assert not torch.equal(last.weight[:dim], first.weight[:dim])
    _, log_half = care.train_care(tiny_train(epochs=1, beta=0.5), data)
    assert log_half[1]["canonical"] > 0


def test_run_or_load_trains_once_then_loads(data, tmp_path):
    config = tiny_train(epochs=1)
    first = care.run_or_load("tiny", config, data, data, root=tmp_path)
    assert (
        first.status == "trained"
        and (tmp_path / "tiny" / "result.pt").is_file()
        and (tmp_path / "tiny" / "log.json").is_file()
    )
    second = care.run_or_load("tiny", config, data, data, root=tmp_path)
    assert second.status == "loaded" and second.log == first.log
    for (k, a), b in zip(first.model.state_dict().items(), second.model.state_dict().values()):
        assert torch.equal(a, b), k
    torch.testing.assert_close(care.predict_rotations(second.model, data), care.predict_rotations(first.model, data))
    # training is deterministic: retraining gives the same log and weights
    again = care.run_or_load("tiny", config, data, data, root=tmp_path, retrain=True)
    assert again.status == "trained"
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in again.log] == [
        {k: v for k, v in r.items() if k != "seconds"} for r in first.log
    ]
    other = care.run_or_load("tiny", tiny_train(epochs=1, beta=0.0), data, data, root=tmp_path)
    assert other.status == "trained"
    (tmp_path / "tiny" / "result.pt").write_bytes(b"not a checkpoint")
    with pytest.warns(UserWarning, match="damaged"):
        assert care.run_or_load("tiny", config, data, data, root=tmp_path).status == "trained"


def test_configs_are_checked():
    with pytest.raises(ValueError, match="num_categories"):
        care.CareTrainConfig(model=CaretConfig(num_categories=2))
    with pytest.raises(ValueError, match="split"):
        care.CareDataConfig(split="everything")
    record = tiny_train(beta=0.25).to_json()
    assert care.CareTrainConfig.from_json(record) == tiny_train(beta=0.25)
    for name, preset in care.PRESETS.items():
        assert care.CareTrainConfig.from_json(preset.train.to_json()) == preset.train, name
        assert len(preset.frames) == 3 and min(preset.frames) >= 1 and preset.size >= 16, name


def test_uniform_rotations_in_the_data(folder):
    """The rotations cover SO(3): their mean matrix is near zero (it is 0 for the uniform distribution)."""
    many = care.build_care_dataset(data_config(count=48, size=16, focal=17.5), folder)
    assert float(many.R_cam_obj.double().mean(0).abs().max()) < 0.3
    assert np.unique(many.instance.numpy()).size == 2


def test_the_crop_branch_reads_the_image_and_learns_through_its_anchors(data):
    """CaRE with CaRET's crop branch (``rotation_input="crop"``): the whole image is the crop, the anchors' scores
    and residuals come out beside the best hypothesis, and a short run lowers the PLoss of the chain; at beta 0 the
    canonical module's rotation still learns, through the point distance of ``R_hypothesis @ R_canon_obj``."""
    crop = CropRotationConfig(crop_size=48, width=4, hidden=16, bins=64)
    model_config = dataclasses.replace(care.PRESETS["smoke"].train.model, rotation_input="crop", crop=crop)
    with seeded(0):
        net = CaRE(model_config)
    index = torch.arange(4)
    out = net(data.image_batch(index), data.points[data.instance[index]])
    assert out["R_hypotheses"].shape == (4, 64, 3, 3) and out["score"].shape == (4, 64)
    best = out["R_hypotheses"][torch.arange(4), out["score"].argmax(-1)]
    torch.testing.assert_close(out["R_cam_canon"], best)
    torch.testing.assert_close(out["R_cam_obj"], out["R_cam_canon"] @ out["T_canon_obj"][..., :3, :3])
    with pytest.raises(ValueError, match="crop_size"):
        net(torch.zeros(1, 3, 32, 32), data.points[:1])
    with pytest.raises(ValueError, match="hypotheses"):  # hypotheses without anchors: nothing would train their scores
        CaRE(dataclasses.replace(model_config, crop=dataclasses.replace(crop, bins=0, hypotheses=4)))

    # overfitting one batch (the same point subsets every step): the anchors' loss falls, the chain's PLoss vanishes
    config = tiny_train(model=model_config, beta=0.0)
    first = net.canonical.mlp[-1].weight[:6].detach().clone()
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    history = []
    for _ in range(40):
        loss, terms = care.care_step(net, data, index, config, torch.Generator().manual_seed(0))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append((float(loss.detach()), terms["ploss"]))
    assert history[-1][0] < 0.9 * history[0][0] and history[-1][1] < 0.05 * history[0][1]
    assert not torch.equal(net.canonical.mlp[-1].weight[:6], first)  # beta 0: learned through the point distance
