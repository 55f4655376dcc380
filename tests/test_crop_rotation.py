"""The crop rotation branch: inside CaRET, in the training step, and alone on a tiny set (the ladder)."""

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from caret.crop_rotation import CropRotationConfig, CropRotationNet, hypothesis_loss, point_distance
from caret.crops import crop_to_camera, decode_translation, object_extent
from caret.geometry import intrinsics_matrix
from caret.instances import centroid_offsets
from caret.ladder import LadderConfig, load_objects, run_ladder
from caret.models import CaRET, CaretConfig, crop_inputs
from caret.rotations import random_rotations, rotation_medoid
from caret.train import PRESETS, TrainConfig, TrainingError, training_step
from tests.helpers import first_batch, fit, small_dataset

SMALL_CROP = CropRotationConfig(crop_size=32, width=8, hidden=32)
CONFIG = replace(PRESETS["smoke"].model, rotation_input="crop", crop=SMALL_CROP)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return small_dataset(tmp_path_factory.mktemp("tiny"), frames=4, seed=21)


def _random_inputs(B: int, N: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``images`` (B, 3, 128, 128), ``points`` (B, N, 64, 3) and ``K`` (B, 3, 3) for a forward pass."""
    images = torch.rand(B, 3, 128, 128)
    points = torch.randn(B, N, 64, 3) * 0.05
    return images, points, intrinsics_matrix(140.0, 140.0, 63.5, 63.5).expand(B, 3, 3)


def _each_crop_rotation(out: dict, B: int, N: int, k: int) -> torch.Tensor:
    """``R_cam_canon`` as each of a slot's k crops gives it: (B, N, k, 3, 3)."""
    best = CropRotationNet.best({"R": out["R_crop_canon"].flatten(0, 1), "score": out["score"].flatten(0, 1)})
    return crop_to_camera(best.unflatten(0, (B, N * k)), out["R_crop_cam"]).unflatten(1, (N, k))


def test_caret_with_the_crop_branch_outputs_camera_rotations():
    torch.manual_seed(0)
    model = CaRET(CONFIG).eval()
    B, N = 2, CONFIG.num_categories
    images, points, K = _random_inputs(B, N)
    with pytest.raises(ValueError, match="needs K"):
        model(images, points)
    out = model(images, points, K=K)
    assert out["R_cam_canon"].shape == (B, N, 3, 3) and out["R_crop_canon"].shape == (B, N, 1, 3, 3)
    assert torch.allclose(
        out["R_cam_canon"], crop_to_camera(out["R_crop_canon"][:, :, 0], out["R_crop_cam"]), atol=1e-6
    )
    assert torch.allclose(
        out["R_cam_canon"] @ out["R_cam_canon"].transpose(-1, -2), torch.eye(3).expand(B, N, 3, 3), atol=1e-5
    )
    # crops given by the caller are used as they are
    masks = torch.zeros(B, N, 128, 128, dtype=torch.bool)
    masks[:, :, 40:80, 30:90] = True
    crops = crop_inputs(images, masks, K, SMALL_CROP)
    assert crops[0].shape == (B, N, 4, 32, 32)
    again = model(images, points, crops=crops)
    assert torch.equal(again["R_crop_cam"], crops[1])


def test_crop_inputs_cut_at_given_boxes_keep_the_masks_channel():
    images, _, K = _random_inputs(2, CONFIG.num_categories)
    masks = torch.zeros(2, CONFIG.num_categories, 64, 64, dtype=torch.bool)  # at half the image's resolution
    masks[:, :, 20:40, 15:45] = True
    own = crop_inputs(images, masks, K, SMALL_CROP, repeats=2)
    given = crop_inputs(
        images,
        masks,
        K,
        SMALL_CROP,
        repeats=2,
        boxes=torch.tensor([30.0, 40.0, 89.0, 79.0]).expand(2, CONFIG.num_categories, 4),
    )
    assert all(torch.allclose(a, b) for a, b in zip(own, given))  # the masks' own boxes, in image pixels
    away = crop_inputs(
        images, masks, K, SMALL_CROP, boxes=torch.tensor([0.0, 0.0, 19.0, 19.0]).expand(2, CONFIG.num_categories, 4)
    )
    assert (
        not torch.allclose(away[1], own[1][:, ::2]) and away[0][:, :, 3].sum() == 0
    )  # another place; the mask is not in it


def test_crop_config_round_trips_through_json():
    config = TrainConfig(model=CONFIG, rotation_loss="diameter")
    assert TrainConfig.from_json(config.to_json()) == config
    with pytest.raises(ValueError, match="rotation_input='crop'"):
        TrainConfig(rotation_loss="diameter")
    with pytest.raises(ValueError, match="rotation_input"):
        CaretConfig(rotation_input="features")


def test_training_step_trains_the_crop_branch_and_the_canonical_module(tiny):
    batch = first_batch(tiny)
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
    assert torch.isclose(
        loss, torch.tensor(2.0).log(), atol=1e-5
    )  # the exact hypothesis costs 0; only the scores' cross-entropy remains
    assert (point_distance(far, R_true, points, diameter, symmetric) > 0.1).all()
    # symmetric objects: a turn about the symmetry axis costs (almost) nothing
    ring = torch.stack(
        (torch.cos(torch.arange(360.0).deg2rad()), torch.sin(torch.arange(360.0).deg2rad()), torch.zeros(360)), -1
    )
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert point_distance(turn, torch.eye(3), ring, torch.tensor(2.0), torch.tensor(True)) < 1e-3
    assert point_distance(turn, torch.eye(3), ring, torch.tensor(2.0), torch.tensor(False)) > 0.5


def test_a_short_run_fits_a_tiny_set(tiny):
    """Overfitting: a few hundred steps on a dozen objects cut their median rotation error by a lot."""
    branch = CropRotationConfig(crop_size=32, width=8, hidden=64, jitter=False, inplane_deg=0.0)
    config = LadderConfig(
        branch=branch,
        seconds=600,
        max_steps=250,
        batch_size=16,
        lr=3e-3,
        warmup_steps=20,
        train_frames=4,
        eval_every_s=1e9,
    )
    result = run_ladder(tiny, config, train_split="train", test_split="train", progress=False)
    objects = load_objects(tiny, "train", 4)
    assert len(objects) >= 8
    first, last = result["log"][0]["train"], result["log"][-1]["train"]
    before = sum(v["median"] for v in first.values()) / len(first)
    after = sum(v["median"] for v in last.values()) / len(last)
    assert before > 60 and after < 0.5 * before, (first, last)
    assert result["log"][-1]["samples"] == 250 * 16


def test_training_step_with_anchor_bins(tiny):
    batch = first_batch(tiny)
    assert batch["symmetry_axis"].shape == batch["T_cam_obj"].shape[:2] + (3,)
    model_config = replace(CONFIG, crop=replace(SMALL_CROP, bins=64))
    config = replace(PRESETS["smoke"], model=model_config, rotation_loss="diameter")
    torch.manual_seed(0)
    model = CaRET(model_config)
    result = training_step(model, batch, config, torch.Generator().manual_seed(0))
    assert torch.isfinite(result.loss) and result.terms["scene"] > 0
    result.loss.backward()
    assert model.crop_branch.head.weight.grad.abs().sum() > 0


def test_anchors_cover_so3_and_soft_labels_peak_at_the_truth():
    from caret.crop_rotation import anchor_rotations, anchor_spacing_deg, bin_loss

    anchors = anchor_rotations(128)
    assert torch.equal(anchors, anchor_rotations(128))
    assert torch.allclose(anchors @ anchors.transpose(-1, -2), torch.eye(3).expand(128, 3, 3), atol=1e-5)
    spacing = float(anchor_spacing_deg(anchors))
    assert 25 < spacing < 60  # 128 rotations spread evenly are about 40 degrees apart
    # a score that puts the mass on the anchor nearest the truth costs less than one on the farthest
    R_true = random_rotations(4, generator=3)
    cosine = torch.einsum("kij,bij->bk", anchors, R_true)
    points, ones, no = torch.randn(4, 30, 3), torch.ones(4), torch.zeros(4, dtype=torch.bool)
    axis = torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3)
    R = anchors.expand(4, 128, 3, 3)
    good = bin_loss({"R": R, "score": cosine * 20}, anchors, R_true, points, ones, no, axis, spacing)
    bad = bin_loss({"R": R, "score": -cosine * 20}, anchors, R_true, points, ones, no, axis, spacing)
    assert good < bad


def test_several_crops_per_object(tiny):
    batch = first_batch(tiny)
    config = replace(PRESETS["smoke"], model=CONFIG, rotation_loss="diameter", crop_repeats=3)
    torch.manual_seed(0)
    model = CaRET(CONFIG)
    result = training_step(model, batch, config, torch.Generator().manual_seed(0))
    assert torch.isfinite(result.loss)
    images, K = batch["image"], batch["K"]
    masks = torch.zeros(2, CONFIG.num_categories, 128, 128, dtype=torch.bool)
    masks[..., 30:90, 20:100] = True
    crops, R_crop_cam, K_crop = crop_inputs(images, masks, K, SMALL_CROP, torch.Generator().manual_seed(1), repeats=3)
    assert crops.shape[:2] == (2, 3 * CONFIG.num_categories)
    assert not torch.allclose(R_crop_cam[:, 0], R_crop_cam[:, 1])  # each crop its own roll
    out = model.eval()(images, torch.randn(2, CONFIG.num_categories, 64, 3) * 0.05, crops=(crops, R_crop_cam, K_crop))
    assert (
        out["R_cam_canon"].shape == (2, CONFIG.num_categories, 3, 3)
        and out["R_crop_canon"].shape[1] == 3 * CONFIG.num_categories
    )


def test_crop_translation_is_decoded_and_fits_a_tiny_set(tiny):
    """translation_input='crop': the branch's (du, dv, log rho) decodes to t_cam_canon, and training fits it."""
    from caret.crops import decode_translation, object_extent
    from caret.decode import decode

    model_config = replace(CONFIG, translation_input="crop")
    with pytest.raises(ValueError, match="rotation_input='crop'"):
        replace(PRESETS["smoke"].model, translation_input="crop")
    config = replace(
        PRESETS["smoke"], model=model_config, rotation_loss="diameter", lr=3e-3, point_noise_deg=0.0, camera_noise=False
    )
    batch = first_batch(tiny)
    torch.manual_seed(0)
    model = CaRET(model_config)
    losses = [terms["translation"] for terms in fit(model, batch, config, 100)]
    assert losses[0] > 0 and sum(losses[-10:]) / 10 < 0.5 * losses[0], losses
    points = torch.randn(2, model_config.num_categories, 64, 3) * 0.05
    out = model.eval()(batch["image"], points, K=batch["K"])
    expected = decode_translation(
        out["t_code"], out["R_crop_cam"], out["K_crop"], object_extent(points), SMALL_CROP.crop_size
    )
    assert torch.allclose(out["t_cam_canon"], expected, atol=1e-6)
    decoded = decode(out, batch["K"], tuple(batch["image"].shape[-2:]))
    assert torch.equal(decoded["t_cam_canon"], out["t_cam_canon"]) and torch.allclose(
        decoded["depth"], out["t_cam_canon"][..., 2]
    )
    # evaluation with the crops cut at the true masks, not at the (untrained) predicted segmentation
    from caret.dataset import PoseDataset
    from caret.evaluate import predict

    split = PoseDataset(tiny, "train", sizes=None)
    true, predicted = (predict(model, split, num_points=64, limit=2, true_masks=flag) for flag in (True, False))
    assert torch.isfinite(true["T_est"]).all() and not torch.allclose(true["T_est"], predicted["T_est"])
    with pytest.raises(ValueError, match="crop branch"):
        predict(CaRET(PRESETS["smoke"].model), split, num_points=64, limit=1, true_masks=True)


def test_training_crops_from_the_predicted_segmentation(tiny, monkeypatch):
    """crop_masks='predicted' cuts the training crops where the network's own segmentation puts the objects."""
    import caret.train.objective as train_module

    with pytest.raises(ValueError, match="crop_masks"):
        TrainConfig(crop_masks="guessed")
    batch = first_batch(tiny)
    seen = []
    real = train_module.crop_inputs
    monkeypatch.setattr(
        train_module, "crop_inputs", lambda images, masks, *a, **k: seen.append(masks) or real(images, masks, *a, **k)
    )
    torch.manual_seed(0)
    model = CaRET(CONFIG)
    for masks in ("true", "predicted"):
        config = replace(PRESETS["smoke"], model=CONFIG, rotation_loss="diameter", crop_masks=masks)
        assert torch.isfinite(training_step(model, batch, config, torch.Generator().manual_seed(0)).loss)
    true, predicted = seen
    assert (
        true.shape[-1] == batch["image"].shape[-1] and predicted.shape[-1] == batch["image"].shape[-1] // 2
    )  # the segmentation's grid
    assert not torch.equal(true[..., ::2, ::2], predicted)


def test_foreground_segmentation_finds_and_names_its_objects(tiny):
    """segmentation='foreground': a two-class mask and centre offsets are trained, the crop branch learns to name
    each crop's category, and at test time every slot gets an object of its own (no pixel in two slots)."""
    with pytest.raises(ValueError, match="rotation_input='crop'"):
        CaretConfig(segmentation="foreground")
    config = replace(
        PRESETS["smoke"], model=replace(CONFIG, segmentation="foreground"), rotation_loss="diameter", lr=3e-3
    )
    torch.manual_seed(0)
    model = CaRET(config.model)
    batch = first_batch(tiny)
    first = training_step(model, batch, config, torch.Generator().manual_seed(0))
    assert first.terms["offset"] > 0 and first.terms["category"] > 0
    assert first.terms["category"] == pytest.approx(torch.log(torch.tensor(4.0)).item(), abs=0.5)  # chance at the start
    rows = fit(model, batch, config, 40)

    def mean(key, rows):  # single steps are noisy at this rate (and their numbers depend on the CPU)
        return sum(r[key] for r in rows) / len(rows)

    assert mean("category", rows[-20:]) < 0.7 * mean("category", rows[:5]), [round(r["category"], 2) for r in rows]
    assert mean("offset", rows[-20:]) < mean("offset", rows[:5])
    model.eval()
    with torch.no_grad():
        out = model(batch["image"], batch["points"][:, : CONFIG.num_categories], K=batch["K"])
    for masks in ("matched", "predicted"):  # the model's own objects (labels from the truth, or from its classifier)
        assert torch.isfinite(
            training_step(
                model.train(), batch, replace(config, crop_masks=masks), torch.Generator().manual_seed(0)
            ).loss
        )
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(PRESETS["smoke"], model=CONFIG, rotation_loss="diameter", crop_masks="matched")
    model.eval()
    assert out["seg_logits"].shape[1] == 2 and out["offsets"].shape[1] == 2
    assert out["masks"].shape == (batch["image"].shape[0], CONFIG.num_categories, *out["seg_logits"].shape[-2:])
    assert not (out["masks"].sum(1) > 1).any()
    assert out["masks"].flatten(2).any(-1).sum() >= batch["image"].shape[0]  # it found objects: not vacuously disjoint


def test_a_no_object_class_learns_the_candidates_that_are_no_object(tiny, monkeypatch):
    """crop.reject: a candidate on no annotated object is classified too, as class N ("no object"), in the same
    encoder pass as the slots' crops, and the classifier learns to say so."""
    from caret.dataset import resize_labels

    model_config = replace(CONFIG, segmentation="foreground", crop=replace(SMALL_CROP, reject=True))
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(CONFIG, crop=replace(SMALL_CROP, reject=True))
    with pytest.raises(ValueError, match="crop_masks='matched'"):
        replace(PRESETS["smoke"], model=model_config, rotation_loss="diameter")
    config = replace(PRESETS["smoke"], model=model_config, rotation_loss="diameter", crop_masks="matched", lr=3e-3)
    torch.manual_seed(0)
    model = CaRET(model_config)
    N = model_config.num_categories
    assert model.crop_branch.classifier.out_features == N + 1
    batch = first_batch(tiny)
    # fixed candidates: each frame's first object, and a square of background that holds no object
    labels = resize_labels(batch["instance_mask"].long(), batch["image"].shape[-1] // 2)  # (B, h, w)
    B, h, w = labels.shape
    candidates = torch.zeros(B, N + 2, h, w, dtype=torch.bool)
    candidates[:, 0] = labels == 0
    for b in range(B):
        empty = (
            F.max_pool2d((labels[b] >= 0).float()[None, None], 9, stride=1, padding=4)[0, 0] == 0
        )  # 9 x 9 of background
        v, u = [int(x) for x in empty.nonzero()[0]]
        candidates[b, 1, max(v - 3, 0) : v + 4, max(u - 3, 0) : u + 4] = True
    valid = candidates.flatten(2).any(-1)
    monkeypatch.setattr(model, "candidates", lambda out, slots: (candidates, valid))
    p_none = []
    real = model.crop_branch.forward

    def forward(crops, category, signature=None, reject_crops=None):
        out = real(crops, category, signature, reject_crops=reject_crops)
        assert reject_crops.shape == (B, 4, SMALL_CROP.crop_size, SMALL_CROP.crop_size)  # the background squares only
        p_none.append(float(out["reject_logits"].detach().softmax(-1)[:, N].mean()))
        return out

    monkeypatch.setattr(model.crop_branch, "forward", forward)
    fit(model, batch, config, 15)
    assert sum(p_none[-5:]) / 5 > max(0.5, p_none[0] + 0.3), p_none
    monkeypatch.setattr(model.crop_branch, "forward", real)
    with torch.no_grad():  # at test time each slot still takes one candidate: N slots, not N + 1
        out = model.eval()(batch["image"], batch["points"][:, :N], K=batch["K"])
    assert out["masks"].shape == (B, N, h, w) and out["R_cam_canon"].shape == (B, N, 3, 3)


def test_heat_naming_lets_the_heatmap_name_the_candidates(tiny, monkeypatch):
    """heat_naming: the per-category heatmap inside each candidate is added to the classifier's log-probabilities,
    so where the classifier swaps two objects and the heatmap marks them right, the slots follow the heatmap."""
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(CONFIG, heat_naming=1.0)
    for weight in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="a finite number at least 0"):
            replace(CONFIG, segmentation="foreground", heat_naming=weight)
    batch = first_batch(tiny)
    B, N = batch["image"].shape[0], CONFIG.num_categories
    h = w = batch["image"].shape[-1] // 2
    candidates = torch.zeros(B, N + 2, h, w, dtype=torch.bool)  # two squares far apart: candidates 0 and 1
    candidates[:, 0, 2:10, 2:10] = True
    candidates[:, 1, h - 10 : h - 2, w - 10 : w - 2] = True
    valid = candidates.flatten(2).any(-1)
    logits = torch.zeros(B, N + 2, N)
    logits[:, 0, 1], logits[:, 1, 0] = 3.0, 3.0  # the classifier: candidate 0 is category 1, candidate 1 category 0
    heat = torch.full((B, N, h // 4, w // 4), -8.0)
    heat[:, 0, 1, 1], heat[:, 1, -2, -2] = (
        4.0,
        4.0,
    )  # the heatmap: category 0 lies in candidate 0, category 1 in candidate 1
    slots = {}
    for weight in (0.0, 2.0):
        model = CaRET(replace(CONFIG, segmentation="foreground", heat_naming=weight)).eval()
        monkeypatch.setattr(model, "candidates", lambda out, slots: (candidates, valid))
        monkeypatch.setattr(model.crop_branch, "classify", lambda crops: logits.flatten(0, 1))
        with torch.no_grad():
            masks = model.object_masks(batch["image"], {"heatmap_logits": heat}, batch["K"], N)
        slots[weight] = [
            int(masks[0, n].flatten().float().argmax()) for n in (0, 1)
        ]  # the first pixel of each slot's mask
    corner, far = 2 * w + 2, (h - 10) * w + w - 10
    assert slots[0.0] == [far, corner] and slots[2.0] == [corner, far]


def test_split_merged_parts_two_objects_whose_votes_fused_into_one_candidate(tiny, monkeypatch):
    """split_merged: an image with fewer candidates than slots has a candidate split by its votes, so the two
    touching objects of one candidate get a slot each (two rounds for two such pairs); the other candidates, and the
    images with candidates enough, stay as they were."""
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(CONFIG, split_merged=True)
    batch = first_batch(tiny, count=3)
    N = CONFIG.num_categories
    assert N == 4
    h = w = batch["image"].shape[-1] // 2
    labels = torch.full((3, h, w), -1)
    pairs = {
        0: [(0, 1)],
        1: [(0, 1), (2, 3)],
        2: [],
    }  # image 0: one pair and two squares; 1: two pairs; 2: four squares
    for b, fused in pairs.items():
        for n in range(N):
            if any(n in pair for pair in fused):
                row, left = (4, 4 + 10 * (n % 2)) if n < 2 else (30, 4 + 10 * (n % 2))
                labels[b, row : row + 10, left : left + 10 + 2 * (n % 2)] = n  # touching its pair's other half
            else:
                labels[b, 50:58, 8 * n + 2 : 8 * n + 8] = n
    offsets, _ = centroid_offsets(labels)
    fused_pixels = torch.zeros_like(labels, dtype=torch.bool)
    rows = []
    for b, fused in pairs.items():
        masks = [(labels[b] == i) | (labels[b] == j) for i, j in fused]
        masks += [labels[b] == n for n in range(N) if not any(n in pair for pair in fused)]
        for i, j in fused:
            fused_pixels[b] |= (labels[b] == i) | (labels[b] == j)
        rows.append(torch.stack(masks + [torch.zeros(h, w, dtype=torch.bool)] * (N + 2 - len(masks))))
    candidates = torch.stack(rows)  # (3, N + 2, h, w)
    offsets = offsets * torch.where(fused_pixels, 0.8, 1.0)[:, None]  # the pairs' votes fall short of their centroids
    out = {"offsets": offsets, "heatmap_logits": torch.zeros(3, N, h // 4, w // 4)}
    masks = {}
    for split in (False, True):
        torch.manual_seed(0)  # the same (untrained) classifier for both readings
        model = CaRET(replace(CONFIG, segmentation="foreground", split_merged=split)).eval()
        monkeypatch.setattr(model, "candidates", lambda out, slots: (candidates, candidates.flatten(2).any(-1)))
        before = candidates.clone()
        with torch.no_grad():
            masks[split] = model.object_masks(batch["image"], out, batch["K"], N)
        assert torch.equal(candidates, before)  # the first stage's candidates are left as they were
    assert masks[False].flatten(2).any(-1).sum(1).tolist() == [3, 2, 4]  # a pair is one slot's mask, slots stay empty
    assert torch.equal(masks[True][2], masks[False][2])  # candidates enough: no split
    for b in range(3):
        for n in range(N):  # with the split every object is one slot's mask, each pair's two parted
            truth = labels[b] == n
            iou = (masks[True][b] & truth).flatten(1).sum(1) / (masks[True][b] | truth).flatten(1).sum(1)
            assert iou.max() > (0.9 if fused_pixels[b][truth].any() else 0.999), (b, n, iou)


def test_object_masks_classify_as_at_test_time_inside_a_training_step(tiny):
    """crop_masks='predicted' finds the objects inside a training step: the classifier runs with BatchNorm's running
    statistics (eval mode), leaves them untouched, and the model stays in training mode."""
    model = CaRET(replace(CONFIG, segmentation="foreground")).train()
    batch = first_batch(tiny)
    statistics = {k: v.clone() for k, v in model.crop_branch.state_dict().items() if "running" in k}
    with torch.no_grad():
        _, first = model.first_stage(batch["image"])
        masks = model.object_masks(batch["image"], first, batch["K"], CONFIG.num_categories)
    assert masks.dtype == torch.bool and model.training and model.crop_branch.training
    assert all(torch.equal(v, model.crop_branch.state_dict()[k]) for k, v in statistics.items())


def test_offset_weight_scales_the_offset_loss_alone(tiny):
    """TrainConfig.offset_weight multiplies the foreground's offset term in the total and nothing else."""
    with pytest.raises(ValueError, match="offset_weight"):
        replace(PRESETS["smoke"], offset_weight=-1.0)
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(PRESETS["smoke"], offset_weight=2.0)  # a category model predicts no offsets
    config = replace(PRESETS["smoke"], model=replace(CONFIG, segmentation="foreground"), rotation_loss="diameter")
    batch = first_batch(tiny)
    results = {}
    for weight in (1.0, 3.0):
        torch.manual_seed(0)
        model = CaRET(config.model).train()
        results[weight] = training_step(
            model, batch, replace(config, offset_weight=weight), torch.Generator().manual_seed(0)
        )
    assert results[1.0].terms["offset"] > 0 and results[1.0].terms == {
        **results[3.0].terms,
        "total": results[1.0].terms["total"],
    }
    assert results[3.0].loss.item() - results[1.0].loss.item() == pytest.approx(
        2 * results[1.0].terms["offset"], rel=1e-4
    )


def test_first_stage_steps_leave_the_branches_statistics_alone(tiny):
    """Staged training (first_stage_epochs): a first-stage step trains the first stage and moves its BatchNorm
    statistics, but neither runs nor moves the crop branches (a fine-tune of the first stage keeps the pose
    branches as they were)."""
    model_config = replace(CONFIG, segmentation="foreground", translation_input="crop")
    config = replace(PRESETS["smoke"], model=model_config, rotation_loss="diameter", crop_masks="matched")
    torch.manual_seed(0)
    model = CaRET(model_config).train()
    buffers = lambda module: [b.clone() for b in module.buffers()]  # noqa: E731
    branches, first = buffers(model.crop_branch) + buffers(model.crop_translation), buffers(model.backbone)
    result = training_step(model, first_batch(tiny), config, torch.Generator().manual_seed(0), first_stage_only=True)
    result.loss.backward()
    assert (
        result.terms["scene"] == result.terms["translation"] == result.terms["category"] == 0
        and result.terms["offset"] > 0
    )
    assert all(
        torch.equal(a, b) for a, b in zip(branches, buffers(model.crop_branch) + buffers(model.crop_translation))
    )
    assert not all(torch.equal(a, b) for a, b in zip(first, buffers(model.backbone)))
    assert (
        all(p.grad is None for p in model.crop_branch.parameters()) and model.seg_head[-1].weight.grad.abs().sum() > 0
    )


def test_branch_steps_train_the_crop_branches_alone(tiny):
    """branch_epochs: a branch step trains the rotation, translation and category heads on crops at the true masks;
    the first stage does not run (no first-stage losses), and the PointNet and canonical module get no gradients."""
    model_config = replace(CONFIG, segmentation="foreground", translation_input="crop")
    config = replace(PRESETS["smoke"], model=model_config, rotation_loss="diameter", crop_masks="matched")
    torch.manual_seed(0)
    model = CaRET(model_config).train()
    result = training_step(model, first_batch(tiny), config, torch.Generator().manual_seed(0), branches_only=True)
    result.loss.backward()
    assert (
        result.terms["seg"]
        == result.terms["offset"]
        == result.terms["heat"]
        == result.terms["z"]
        == result.terms["canonical"]
        == 0
    )
    assert min(result.terms["scene"], result.terms["translation"], result.terms["category"]) > 0
    assert all(
        p.grad is None
        for module in (model.backbone, model.seg_head, model.pointnet, model.canonical)
        for p in module.parameters()
    )
    assert model.crop_branch.classifier.weight.grad.abs().sum() > 0 and all(
        p.grad is not None for p in model.crop_translation.parameters()
    )


def test_branch_epochs_keep_the_first_stage_and_the_canonical_frame(tiny, tmp_path):
    """A run of branch epochs from a model (--init) changes the crop branches' weights and statistics only, on
    the crops of the curriculum (true masks, then the model's own)."""
    from caret.train import train

    with pytest.raises(ValueError, match="first_stage_epochs"):
        replace(PRESETS["smoke"], model=CONFIG, rotation_loss="diameter", branch_epochs=1, first_stage_epochs=1)
    with pytest.raises(ValueError, match="rotation_input"):
        replace(PRESETS["smoke"], branch_epochs=1)
    model_config = replace(CONFIG, segmentation="foreground", translation_input="crop")
    config = replace(
        PRESETS["smoke"], model=model_config, rotation_loss="diameter", epochs=1, frames_per_epoch=4, batch_size=2
    )
    train(tiny, tmp_path / "a", config, progress=False)
    fine_tune = replace(config, epochs=2, branch_epochs=2, true_crop_epochs=1, crop_masks="matched")
    with pytest.raises(TrainingError, match="--init"):  # a random first stage and canonical frame would stay random
        train(tiny, tmp_path / "c", fine_tune, progress=False)
    log = train(tiny, tmp_path / "b", fine_tune, progress=False, init=tmp_path / "a" / "last.pt")
    assert [(row["stage"], row["crop_masks"]) for row in log] == [("branches", "true"), ("branches", "matched")]
    before, after = (torch.load(tmp_path / run / "last.pt", weights_only=True)["model"] for run in ("a", "b"))
    branch = ("crop_branch.", "crop_translation.")
    assert all(torch.equal(before[k], v) for k, v in after.items() if not k.startswith(branch))
    moved = [k for k, v in after.items() if k.startswith(branch) and not torch.equal(before[k], v)]
    assert any(k.endswith("running_mean") for k in moved) and any(k.startswith("crop_translation.") for k in moved)


def test_true_crop_epochs_come_before_the_models_own_crops(tiny, tmp_path):
    """A curriculum: the first true_crop_epochs cut the training crops at the true masks, then crop_masks applies."""
    from caret.train import train

    with pytest.raises(ValueError, match="true_crop_epochs"):
        replace(PRESETS["smoke"], true_crop_epochs=1)
    model = replace(CONFIG, segmentation="foreground")
    config = replace(
        PRESETS["smoke"],
        model=model,
        rotation_loss="diameter",
        crop_masks="matched",
        true_crop_epochs=1,
        epochs=3,
        frames_per_epoch=2,
        batch_size=2,
    )
    log = list(train(tiny, tmp_path / "run", config, progress=False))
    assert [row["crop_masks"] for row in log] == ["true", "matched", "matched"]


def test_rolled_test_crops_turn_the_crop_and_its_camera_together():
    """crop_inputs without a generator and k > 1: the k crops of an object are its one crop turned by 360 j / k
    degrees about the optical axis, image and camera alike (a 90-degree roll maps the crop's pixel grid onto
    itself, so the pixels are the same ones)."""
    from caret.crops import roll

    torch.manual_seed(1)
    images = torch.rand(1, 3, 128, 128)
    K = intrinsics_matrix(140.0, 140.0, 63.5, 63.5)[None]
    masks = torch.zeros(1, 1, 128, 128, dtype=torch.bool)
    masks[:, :, 40:80, 30:90] = True
    crops, R_crop_cam, _ = crop_inputs(images, masks, K, replace(SMALL_CROP, num_categories=1), repeats=4)
    for j in range(1, 4):
        assert torch.allclose(R_crop_cam[0, j], roll(torch.tensor(-j * math.pi / 2)) @ R_crop_cam[0, 0], atol=1e-6)
        turned = [torch.rot90(crops[0, 0], k, dims=(-2, -1)) for k in (j, -j)]
        assert min(float((t - crops[0, j]).abs().max()) for t in turned) < 1e-4, j


def test_test_rolls_read_the_medoid_rotation_and_the_mean_translation(monkeypatch):
    """CaretConfig.test_rolls: at test time each slot's rotation is the medoid of its rolled crops' estimates
    and its translation their mean, also for crops given by the caller (evaluate --true-masks); in training mode a
    slot is read from its first crop."""
    with pytest.raises(ValueError, match="test_rolls"):
        replace(CONFIG, test_rolls=0)
    with pytest.raises(ValueError, match="rotation_input='crop'"):
        replace(PRESETS["smoke"].model, test_rolls=4)
    config = replace(CONFIG, translation_input="crop", test_rolls=4)
    torch.manual_seed(0)
    model = CaRET(config).eval()
    B, N = 2, config.num_categories
    images, points, K = _random_inputs(B, N)
    with torch.no_grad():
        out = model(images, points, K=K)
    each = _each_crop_rotation(out, B, N, 4)  # the estimate of every rolled crop
    assert out["R_crop_canon"].shape[1] == N * 4 and out["R_cam_canon"].shape == (B, N, 3, 3)
    assert torch.allclose(out["R_cam_canon"], rotation_medoid(each), atol=1e-6)
    assert ((out["R_cam_canon"][:, :, None] - each).abs().flatten(-2).amax(-1) < 1e-6).any(-1).all()  # one of them
    t = decode_translation(
        out["t_code"].float(),
        out["R_crop_cam"],
        out["K_crop"],
        object_extent(points).repeat_interleave(4, 1),
        config.crop.crop_size,
    )
    assert torch.allclose(out["t_cam_canon"], t.unflatten(1, (N, 4)).mean(2), atol=1e-5)
    masks = torch.zeros(B, N, 128, 128, dtype=torch.bool)
    masks[:, :, 40:80, 30:90] = True
    given_crops = crop_inputs(images, masks, K, config.crop, repeats=4)
    with torch.no_grad():
        evaluated = model(images, points, crops=given_crops)
        given = model.train()(
            images,
            points,
            crops=crop_inputs(images, masks, K, config.crop, torch.Generator().manual_seed(0), repeats=2),
        )
    assert torch.allclose(evaluated["R_cam_canon"], rotation_medoid(_each_crop_rotation(evaluated, B, N, 4)), atol=1e-6)
    assert torch.allclose(given["R_cam_canon"], _each_crop_rotation(given, B, N, 2)[:, :, 0], atol=1e-6)


def test_foreground_opening_keeps_specks_out_of_the_candidates():
    """CaretConfig.foreground_opening: a speck of foreground whose pixels vote for a nearby object's centre joins
    that object's candidate (swelling its box) after the default 3 x 3 opening, and is removed by a 5 x 5 one."""
    for bad in (0, 4, 17, True, 3.0):
        with pytest.raises(ValueError, match="foreground_opening"):
            replace(CONFIG, foreground_opening=bad)
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(CONFIG, foreground_opening=5)  # a category model has no foreground to open
    seg = torch.zeros(1, 2, 64, 64)
    seg[0, 1, 20:36, 20:36] = 5.0  # an object
    seg[0, 1, 40:43, 40:43] = 5.0  # a 3 x 3 speck off it
    labels = torch.full((1, 64, 64), -1)
    labels[0, 20:36, 20:36] = 0
    offsets, _ = centroid_offsets(labels)
    offsets[0, :, 40:43, 40:43] = offsets[
        0, :, 35:36, 35:36
    ]  # its votes land near the object's centre (too few for a candidate of its own)
    out = {"seg_logits": seg, "offsets": offsets}
    found = {}
    for opening in (3, 5):
        model = CaRET(replace(CONFIG, segmentation="foreground", foreground_opening=opening))
        masks, valid = model.candidates(out, CONFIG.num_categories)
        assert valid.sum() == 1
        found[opening] = masks[valid]
    assert found[3][0, 40:43, 40:43].all() and found[3].sum() == 16 * 16 + 9
    assert not found[5][0, 40:43, 40:43].any() and found[5].sum() == 16 * 16


def test_rotation_medoid_ignores_a_flipped_estimate():
    base = random_rotations(6, generator=3).reshape(2, 3, 3, 3)  # (2, 3) sets' centres
    from caret.rotations import axis_angle_to_matrix

    small = axis_angle_to_matrix(
        torch.tensor([[0.05, 0, 0], [0, 0.04, 0], [0, 0, -0.03], [3.0, 0, 0]])
    )  # three near, one flip
    sets = base[..., None, :, :] @ small  # (2, 3, 4, 3, 3)
    medoid = rotation_medoid(sets)
    assert medoid.shape == (2, 3, 3, 3)
    assert torch.allclose(medoid, sets[..., 0, :, :], atol=1e-6)  # the near one with the least summed angle


def test_zmap_depth_per_category_gives_each_slot_its_own_weight():
    """model.zmap_depth as one weight per category slot: each slot's translation is what the model with that slot's
    weight alone gives; the tuple has num_categories weights, reads back from JSON and from ``--set``."""
    from caret.train import override

    N = CONFIG.num_categories
    weights = tuple(float(w) for w in torch.linspace(0, 1, N))
    with pytest.raises(ValueError, match="one weight per category"):
        replace(CONFIG, translation_input="crop", zmap_depth=weights[:-1])
    with pytest.raises(ValueError, match="0 to 1"):
        replace(CONFIG, translation_input="crop", zmap_depth=(0.5,) * (N - 1) + (1.5,))
    assert (
        CaretConfig(**{**replace(CONFIG, translation_input="crop").__dict__, "zmap_depth": list(weights)}).zmap_depth
        == weights
    )
    assert override(PRESETS["cpu"], "model.zmap_depth=[0.5, 0.25, 0.5, 0.25]").model.zmap_depth == (
        0.5,
        0.25,
        0.5,
        0.25,
    )
    torch.manual_seed(0)
    images, points, K = _random_inputs(2, N)
    masks = torch.zeros(2, N, 64, 64, dtype=torch.bool)
    masks[:, :, 10:40, 20:50] = True
    crops = crop_inputs(images, masks, K, CONFIG.crop)
    per_slot = CaRET(replace(CONFIG, translation_input="crop", zmap_depth=weights)).eval()
    with torch.no_grad():
        t = per_slot(images, points, crops=crops, masks=masks)["t_cam_canon"]
        for n, w in enumerate(weights):
            one = CaRET(replace(CONFIG, translation_input="crop", zmap_depth=w)).eval()
            one.load_state_dict(per_slot.state_dict())
            assert torch.allclose(
                t[:, n], one(images, points, crops=crops, masks=masks)["t_cam_canon"][:, n], atol=1e-6
            )


def test_zmap_depth_puts_the_origin_at_the_zmaps_depth_over_the_mask():
    """model.zmap_depth = 1: the crop translation keeps its ray and takes the z-map's depth over each object's mask
    (the masks the crops were cut at); 0 or no masks: the crop's own depth."""
    from caret.decode import mean_depth

    with pytest.raises(ValueError, match="translation_input"):
        replace(CONFIG, zmap_depth=0.5)
    with pytest.raises(ValueError, match="0 to 1"):
        replace(CONFIG, translation_input="crop", zmap_depth=1.5)
    torch.manual_seed(0)
    images, points, K = _random_inputs(2, CONFIG.num_categories)
    masks = torch.zeros(2, CONFIG.num_categories, 64, 64, dtype=torch.bool)
    masks[:, :, 10:40, 20:50] = True
    crops = crop_inputs(images, masks, K, CONFIG.crop)
    plain = CaRET(replace(CONFIG, translation_input="crop")).eval()
    blended = CaRET(replace(CONFIG, translation_input="crop", zmap_depth=1.0)).eval()
    blended.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a = plain(images, points, crops=crops, masks=masks)
        b = blended(images, points, crops=crops, masks=masks)
        c = blended(images, points, crops=crops)
    assert torch.allclose(b["t_cam_canon"][..., 2], mean_depth(a["zmap"], masks), rtol=1e-5)
    assert torch.allclose(
        b["t_cam_canon"] / b["t_cam_canon"][..., 2:], a["t_cam_canon"] / a["t_cam_canon"][..., 2:], atol=1e-5
    )
    assert torch.equal(c["t_cam_canon"], a["t_cam_canon"])
    with torch.no_grad():  # the model's own objects: their masks, found by the model, are read too
        own = blended(images, points, K=K)
    assert torch.allclose(own["t_cam_canon"][..., 2], mean_depth(own["zmap"], own["masks"]), rtol=1e-5)
