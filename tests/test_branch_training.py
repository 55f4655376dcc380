"""train-branches: the crop branches of a trained model trained alone, on objects from all frames (caret.branch_training)."""

import json
from dataclasses import replace

import pytest
import torch

from caret.branch_training import (
    BranchTrainingConfig,
    measure_branches,
    own_candidates,
    train_branches,
    with_mask_head,
    with_unmasked_crops,
)
from caret.crop_rotation import CropRotationConfig, make_crops
from caret.dataset import PoseDataset
from caret.evaluate import load_model, predict
from caret.ladder import load_objects
from caret.train import PRESETS, CheckpointError, TrainConfig, load_checkpoint, run_logs, train
from tests.helpers import small_dataset

BRANCHES = ("crop_branch.", "crop_translation.")
CPU = torch.device("cpu")  # bit-for-bit comparisons: no nondeterministic GPU kernels


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny dataset and a foreground model with crop branches trained on it for one epoch."""
    root = tmp_path_factory.mktemp("branches")
    data = small_dataset(root / "data", frames=4, seed=33)
    model = replace(PRESETS["smoke"].model, rotation_input="crop", translation_input="crop", segmentation="foreground",
                    crop=CropRotationConfig(crop_size=32, width=8, hidden=32))  # fmt: skip
    config = replace(
        PRESETS["smoke"], model=model, rotation_loss="diameter", epochs=1, frames_per_epoch=4, batch_size=2
    )
    train(data, root / "init", config, progress=False)
    return data, root / "init" / "last.pt"


def _weights(path):
    return load_checkpoint(path)["model"]


def test_own_candidates_are_matched_objects_of_the_frame(trained):
    """Each object's own crop lies where its matched candidate is: a box inside the frame, over pixels that the
    candidate assigns to that object; unmatched objects own no pixels."""
    data, init = trained
    model, _, _ = load_model(init, CPU)
    objects = load_objects(data, "train", 10**9, 0.1)
    own, matched = own_candidates(model, objects)
    assert bool(matched.any()), "the one-epoch model finds none of the objects: the test would check nothing"
    assert (
        own.owners.shape == objects.owners.shape
        and torch.equal(own.images, objects.images)
        and matched.shape == (len(objects),)
    )
    for o in range(len(objects)):
        pixels = own.owners[objects.frame[o]] == objects.gt[o]
        assert bool(pixels.any()) == bool(matched[o])
        if matched[o]:
            x0, y0, x1, y1 = own.boxes[o].tolist()
            ys, xs = pixels.nonzero(as_tuple=True)
            assert 0 <= x0 <= x1 < objects.images.shape[2] and 0 <= y0 <= y1 < objects.images.shape[1]
            assert xs.min() >= x0 - 2 and xs.max() <= x1 + 2 and ys.min() >= y0 - 2 and ys.max() <= y1 + 2


def test_branches_learn_alone_and_the_rest_keeps_its_weights(trained, tmp_path):
    """The branches' loss falls on the objects they train on; every other weight and statistic, the config,
    epoch and training logs stay those of the model it started from."""
    data, init = trained
    config = BranchTrainingConfig(crops=8 * 40, batch_size=8, lr=3e-3, warmup_steps=5, own_masks=0.5, eval_every=8 * 20)
    log = train_branches(init, data, tmp_path / "run", config, eval_split="train", progress=False, device=CPU)
    assert [row["steps"] for row in log] == [0, 20, 40]
    first, last = log[1], log[2]
    assert last["rotation"] + last["translation"] < first["rotation"] + first["translation"]
    assert set(last["eval"]) <= {"drill", "bottle", "camera", "sprayer"} and "eval_own" in last
    before, after = load_checkpoint(init), load_checkpoint(tmp_path / "run" / "last.pt")
    assert all(torch.equal(before["model"][k], v) for k, v in after["model"].items() if not k.startswith(BRANCHES))
    moved = [k for k, v in after["model"].items() if k.startswith(BRANCHES) and not torch.equal(before["model"][k], v)]
    assert any(k.startswith("crop_translation.") for k in moved) and any(k.startswith("crop_branch.") for k in moved)
    assert any(k.endswith("running_mean") for k in moved)
    assert (
        after["epoch"] == before["epoch"]
        and after["config"] == before["config"]
        and run_logs(after) == run_logs(before)
    )
    assert json.loads((tmp_path / "run" / "log.json").read_text())["log"] == json.loads(json.dumps(log))


def test_an_interrupted_run_resumes_to_the_same_weights_and_log(trained, tmp_path):
    """A run stopped after some steps and resumed ends bit for bit where the uninterrupted run does, with the same
    log; a resume with other settings, a second run into the same folder, or `train --resume` there is refused."""
    data, init = trained
    config = BranchTrainingConfig(
        crops=8 * 12, batch_size=8, warmup_steps=3, own_masks=0.5, eval_every=8 * 5, checkpoint_every=5
    )
    go = dict(eval_split="train", progress=False, device=CPU)
    whole_log = train_branches(init, data, tmp_path / "whole", config, **go)
    train_branches(init, data, tmp_path / "split", config, stop_after=7, **go)
    assert json.loads(load_checkpoint(tmp_path / "split" / "last.pt")["branch_training"])["step"] == 7
    with pytest.raises(CheckpointError, match="another run"):
        train_branches(init, data, tmp_path / "split", replace(config, lr=1e-3), resume=True, **go)
    with pytest.raises(CheckpointError, match="--resume"):
        train_branches(init, data, tmp_path / "split", config, **go)
    with pytest.raises(CheckpointError, match="train-branches --resume"):
        train(
            data,
            tmp_path / "split",
            TrainConfig.from_json(json.loads(load_checkpoint(init)["config"])),
            resume=True,
            progress=False,
        )
    split_log = train_branches(init, data, tmp_path / "split", replace(config, checkpoint_every=3), resume=True, **go)
    strip = lambda log: [{k: v for k, v in row.items() if k != "seconds"} for row in log]  # noqa: E731
    assert strip(split_log) == strip(whole_log) and [row["steps"] for row in whole_log] == [0, 5, 10, 12]
    whole, split = _weights(tmp_path / "whole" / "last.pt"), _weights(tmp_path / "split" / "last.pt")
    assert all(torch.equal(whole[k], split[k]) for k in whole)
    assert not all(torch.equal(whole[k], v) for k, v in _weights(init).items())
    assert (
        train_branches(init, data, tmp_path / "split", config, resume=True, **go) == split_log
    )  # finished: nothing to do


def test_a_resumed_run_reads_its_candidates_and_finds_them_again_if_the_file_is_broken(trained, tmp_path, monkeypatch):
    """`--resume` reads the candidates the run wrote before its first step instead of running the first stage over
    every frame again; a truncated file, or one written for other objects, is found again (and the run still ends as
    an uninterrupted one)."""
    import caret.branch_training as branch_training

    data, init = trained
    config = BranchTrainingConfig(
        crops=8 * 6, batch_size=8, warmup_steps=1, own_masks=0.5, eval_every=8 * 3, checkpoint_every=2
    )
    go = dict(eval_split="train", progress=False, device=CPU)
    whole_log = train_branches(init, data, tmp_path / "whole", config, **go)
    for name in ("kept", "truncated", "foreign"):
        train_branches(init, data, tmp_path / name, config, stop_after=2, **go)
    cached = tmp_path / "kept" / branch_training.CANDIDATES
    assert cached.exists() and set(torch.load(cached, weights_only=True)) == {"train", "eval"}
    truncated = tmp_path / "truncated" / branch_training.CANDIDATES
    truncated.write_bytes(truncated.read_bytes()[:100])
    foreign = tmp_path / "foreign" / branch_training.CANDIDATES  # as if the split's frames were generated again
    record = torch.load(foreign, weights_only=True)
    record["train"]["fingerprint"] = "0" * 40
    torch.save(record, foreign)
    found_again, find = [], branch_training.own_candidates
    monkeypatch.setattr(branch_training, "own_candidates", lambda *a, **k: found_again.append(1) or find(*a, **k))
    strip = lambda log: [{k: v for k, v in row.items() if k != "seconds"} for row in log]  # noqa: E731
    assert strip(train_branches(init, data, tmp_path / "kept", config, resume=True, **go)) == strip(whole_log)
    assert found_again == []
    assert strip(train_branches(init, data, tmp_path / "truncated", config, resume=True, **go)) == strip(whole_log)
    assert len(found_again) == 2  # the training objects' and the held-out ones'
    assert set(torch.load(truncated, weights_only=True)) == {"train", "eval"}  # written whole again
    assert strip(train_branches(init, data, tmp_path / "foreign", config, resume=True, **go)) == strip(whole_log)
    assert len(found_again) == 4
    whole, kept = _weights(tmp_path / "whole" / "last.pt"), _weights(tmp_path / "kept" / "last.pt")
    assert all(torch.equal(whole[k], kept[k]) for k in whole)


def test_only_the_named_parts_learn(trained, tmp_path):
    """parts=("translation",): the rotation branch and its statistics stay as they were."""
    data, init = trained
    config = BranchTrainingConfig(crops=8 * 4, batch_size=8, own_masks=0.0, parts=("translation",))
    train_branches(init, data, tmp_path / "t", config, eval_split=None, progress=False, device=CPU)
    before, after = _weights(init), _weights(tmp_path / "t" / "last.pt")
    assert all(torch.equal(before[k], v) for k, v in after.items() if not k.startswith("crop_translation."))
    assert not all(torch.equal(before[k], v) for k, v in after.items() if k.startswith("crop_translation."))


def test_unmasked_crops_start_where_the_model_was_and_learn_from_the_image(trained, tmp_path):
    """Widened to read the image unmasked beside the mask, the model first predicts what it did; its crops hold
    the masked crop, the mask and the image as it is; a run trains the new inputs and its checkpoint loads as
    the wider model."""
    data, init = trained
    model, train_config, _ = load_model(init, CPU)
    wide, wide_config = with_unmasked_crops(model, train_config)
    assert wide_config.model.crop.unmasked and not train_config.model.crop.unmasked and wide_config.model == wide.config
    split = PoseDataset(data, "train", sizes=None)
    before, after = (predict(m, split, num_points=train_config.num_points, limit=2) for m in (model, wide))
    torch.testing.assert_close(after["T_est"], before["T_est"], atol=1e-5, rtol=1e-5)

    objects = load_objects(data, "train", 10**9, 0.1)
    args = (objects.images, objects.owners, objects.frame, objects.gt, objects.boxes, objects.K)
    narrow_crops, _, _ = make_crops(*args, model.config.crop)
    wide_crops, _, _ = make_crops(*args, wide.config.crop)
    assert wide_crops.shape[1] == 7 and torch.equal(wide_crops[:, :4], narrow_crops)
    mask = narrow_crops[:, 3:4]
    assert torch.equal(wide_crops[:, 4:] * mask, narrow_crops[:, :3]) and bool(
        (wide_crops[:, 4:] * (1 - mask)).abs().sum() > 0
    )

    config = BranchTrainingConfig(crops=8 * 6, batch_size=8, warmup_steps=2, own_masks=0.5, unmasked=True)
    train_branches(init, data, tmp_path / "u", config, eval_split=None, progress=False, device=CPU)
    trained_wide, trained_config, _ = load_model(tmp_path / "u" / "last.pt", CPU)
    assert trained_config.model.crop.unmasked
    stem = trained_wide.crop_branch.encoder.stem[0].weight
    assert stem.shape[1] == 7 and bool(stem[:, 4:].abs().sum() > 0), "the new inputs did not learn"


def test_the_command_line_reaches_the_config():
    from caret.cli import build_parser

    args = build_parser().parse_args(
        [
            "train-branches",
            "--init",
            "m.pt",
            "--out",
            "r",
            "--crops",
            "640",
            "--own-masks",
            "0.5",
            "--parts",
            "rotation",
        ]
    )
    assert (args.crops, args.own_masks, args.parts, args.eval_split, args.unmasked) == (
        640,
        0.5,
        "rotation",
        "val_known",
        False,
    )
    assert build_parser().parse_args(["train-branches", "--init", "m.pt", "--out", "r", "--unmasked"]).unmasked


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="own_masks"):
        BranchTrainingConfig(own_masks=1.5)
    with pytest.raises(ValueError, match="parts"):
        BranchTrainingConfig(parts=("rotation", "zmap"))
    with pytest.raises(ValueError, match="one batch"):
        BranchTrainingConfig(crops=10, batch_size=64)


def test_a_mask_head_starts_where_the_model_was_and_learns_the_true_masks(trained, tmp_path):
    """Grown a mask head, the model predicts what it did; a run trains the head with the translation (its loss,
    against the true mask in each crop, falls) and its checkpoint loads with the head; refine_masks needs it."""
    data, init = trained
    model, train_config, _ = load_model(init, CPU)
    grown, grown_config = with_mask_head(model, train_config)
    assert (
        grown_config.model.crop.mask_head
        and grown.crop_translation.mask_head is not None
        and grown_config.model == grown.config
    )
    split = PoseDataset(data, "train", sizes=None)
    before, after = (predict(m, split, num_points=train_config.num_points, limit=2) for m in (model, grown))
    torch.testing.assert_close(after["T_est"], before["T_est"])
    with pytest.raises(ValueError, match="mask head"):
        replace(model.config, refine_masks=True)

    config = BranchTrainingConfig(
        crops=8 * 30, batch_size=8, lr=3e-3, warmup_steps=2, own_masks=0.5, eval_every=8 * 15, mask_head=True
    )
    log = train_branches(init, data, tmp_path / "m", config, progress=False, device=CPU, eval_split="train")
    assert 0 < log[-1]["mask"] < log[1]["mask"]  # log[0]: the measurement before the first step
    assert all("mask_iou" in row for row in log[-1]["eval"].values())
    trained_model, trained_config, _ = load_model(tmp_path / "m" / "last.pt", CPU, ["model.refine_masks=true"])
    assert trained_config.model.crop.mask_head and trained_config.model.refine_masks
    refined = predict(
        trained_model, split, num_points=train_config.num_points, limit=2
    )  # the whole reading, masks taken again
    assert refined["T_est"].shape == before["T_est"].shape and bool(torch.isfinite(refined["T_est"]).all())

    objects = load_objects(
        data, "train", 10**9, 0.1
    )  # the head is scored against the truth, also at the own candidates
    own, matched = own_candidates(trained_model, objects)
    at_own = matched.nonzero()[:, 0]
    against_own = measure_branches(trained_model, own, at_own)
    against_truth = measure_branches(trained_model, own, at_own, true_owners=objects.owners)
    assert all(
        row["cut_mask_iou"] == 1.0 for row in against_own.values()
    )  # its own mask channel, scored against itself
    assert any(row["cut_mask_iou"] < 1.0 for row in against_truth.values())
    with pytest.raises(ValueError, match="translation"):
        BranchTrainingConfig(mask_head=True, parts=("rotation",))


def test_refined_masks_follow_the_mask_head(trained):
    """A head sure of every crop pixel gives each found slot its crops' whole footprint (a superset of its mask);
    a head that sees nothing leaves every mask as it was; an empty slot stays empty."""
    data, init = trained
    model, train_config, _ = load_model(init, CPU)
    grown, _ = with_mask_head(model, train_config)
    grown.config = replace(grown.config, refine_masks=True, test_rolls=2)
    batch = next(iter(torch.utils.data.DataLoader(PoseDataset(data, "train", sizes=None), batch_size=2)))
    N = grown.config.num_categories
    masks = torch.zeros(2, N, 32, 32, dtype=torch.bool)
    masks[0, 0, 10:20, 12:18] = True
    masks[1, 2, 4:9, 20:30] = True
    signature = torch.zeros(2, N, grown.config.point_features)
    last = grown.crop_translation.mask_head.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(10.0)
        sure = grown.refined_masks(batch["image"], masks, batch["K"], signature)
        last.bias.fill_(-10.0)
        blind = grown.refined_masks(batch["image"], masks, batch["K"], signature)
    assert torch.equal(blind, masks)
    found = masks.flatten(2).any(-1)
    assert bool((sure >= masks).all()) and bool(
        (sure.flatten(2).sum(-1)[found] > masks.flatten(2).sum(-1)[found]).all()
    )
    assert not bool(sure[~found].any())


def test_a_pixel_two_refined_masks_claim_goes_to_the_likelier_slot(trained, monkeypatch):
    """Two found slots of one image whose crops overlap: where both heads are sure of the object, the pixel goes to
    the slot whose head is surer; each slot keeps the rest of its footprint."""
    data, init = trained
    model, train_config, _ = load_model(init, CPU)
    grown, _ = with_mask_head(model, train_config)
    grown.config = replace(grown.config, refine_masks=True, test_rolls=1)
    batch = next(iter(torch.utils.data.DataLoader(PoseDataset(data, "train", sizes=None), batch_size=1)))
    N, s = grown.config.num_categories, grown.config.crop.crop_size // 4
    masks = torch.zeros(1, N, 32, 32, dtype=torch.bool)
    masks[0, 0, 8:18, 8:18] = True
    masks[0, 1, 12:22, 12:22] = True  # crops of the two overlap
    sureness = torch.tensor([8.0, 4.0, 0.0, 0.0])  # slot 0's head surer than slot 1's

    def code_and_mask(crops, category, signature=None):
        return torch.zeros(len(crops), 3), sureness[category][:, None, None].expand(-1, s, s).clone()

    monkeypatch.setattr(grown.crop_translation, "code_and_mask", code_and_mask)
    refined = grown.refined_masks(batch["image"], masks, batch["K"], torch.zeros(1, N, grown.config.point_features))
    assert not bool((refined[0, 0] & refined[0, 1]).any())
    assert (
        bool(refined[0, 0, 12:18, 12:18].all())
        and bool(refined[0, 1].any())
        and not bool(refined[0, 1, 12:18, 12:18].any())
    )
    assert not bool(refined[0, 2:].any())
