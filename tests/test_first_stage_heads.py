"""The first stage's optional heads of a foreground model, each added to a trained model by ``train --init``: the
centre heatmap (``CaretConfig.centre_head``), a class-agnostic head whose peaks are the foreground's candidate
centres, trained by focal loss towards the objects' visible centroids; and the fine head (``CaretConfig.fine_head``),
the foreground's logits and offsets corrected at H/2 from the encoder's stem, starting at zero so that a trained
model given it reads as before."""

from dataclasses import replace

import pytest
import torch

from caret.crop_rotation import CropRotationConfig
from caret.models import CaRET
from caret.train import PRESETS, load_checkpoint, train
from tests.helpers import first_batch, fit, small_dataset

SMALL_CROP = CropRotationConfig(crop_size=32, width=8, hidden=32)
MODEL = replace(PRESETS["smoke"].model, rotation_input="crop", crop=SMALL_CROP, segmentation="foreground")
CENTRES = replace(MODEL, centre_head=True)
FINE = replace(MODEL, fine_head=True)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return small_dataset(tmp_path_factory.mktemp("tiny"), frames=4, seed=23)


def test_the_centre_head_needs_a_foreground_and_outputs_one_map_at_the_segmentations_size():
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(MODEL, segmentation="category", centre_head=True)
    torch.manual_seed(0)
    out = CaRET(CENTRES).eval().first_stage(torch.rand(2, 3, 64, 64))[1]
    assert out["centre_logits"].shape == (2, 1, 32, 32) == (2, 1, *out["seg_logits"].shape[-2:])
    assert "centre_logits" not in CaRET(MODEL).eval().first_stage(torch.rand(1, 3, 64, 64))[1]


def test_first_stage_steps_teach_the_centre_heatmap(tiny):
    config = replace(PRESETS["smoke"], model=CENTRES, rotation_loss="diameter", lr=3e-3)
    batch = first_batch(tiny, count=2)
    torch.manual_seed(0)
    losses = [terms["centre"] for terms in fit(CaRET(CENTRES), batch, config, 20, first_stage_only=True)]
    assert losses[0] > 0 and losses[-1] < 0.9 * losses[0], losses  # about 2.8 -> 2.4


def test_the_fine_head_needs_a_foreground_and_starts_as_no_change():
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(MODEL, segmentation="category", fine_head=True)
    torch.manual_seed(0)
    plain = CaRET(MODEL).eval()
    fine = CaRET(FINE).eval()
    missing, unexpected = fine.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith("fine_head.") for k in missing)
    for size in (64, 66):  # 66: the stem's grid (33) is not twice the features' (17)
        images = torch.rand(2, 3, size, size)
        with torch.no_grad():
            a, b = plain.first_stage(images)[1], fine.first_stage(images)[1]
        assert b["seg_logits"].shape[-2:] == b["offsets"].shape[-2:] == a["offsets"].shape[-2:]
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert b["offsets"].shape == (2, 2, 34, 34) and a["seg_logits"].shape == (2, 2, 34, 34)


def test_first_stage_steps_teach_the_fine_head_alone_to_lower_the_offset_loss(tiny):
    config = replace(PRESETS["smoke"], model=FINE, rotation_loss="diameter", lr=1e-2)
    batch = first_batch(tiny, count=2)
    torch.manual_seed(0)
    model = CaRET(FINE)
    for name, parameter in model.named_parameters():  # only the head learns: what the loss loses, the head did
        parameter.requires_grad_(name.startswith("fine_head."))
    # one batch, the same augmentation at each step
    losses = [terms["offset"] for terms in fit(model, batch, config, 60, first_stage_only=True, same_noise=True)]
    assert losses[-1] < 0.85 * losses[0], losses  # about 0.61 -> 0.46


@pytest.mark.parametrize("head", ["centre_head", "fine_head"])
def test_init_adds_a_new_head_to_a_trained_model_and_first_stage_epochs_leave_the_branches(tiny, tmp_path, head):
    base = replace(PRESETS["smoke"], model=MODEL, rotation_loss="diameter", epochs=1, frames_per_epoch=2, batch_size=2)
    train(tiny, tmp_path / "base", base, progress=False)
    before = load_checkpoint(tmp_path / "base" / "last.pt")["model"]
    staged = replace(base, model=replace(MODEL, **{head: True}), first_stage_epochs=1)
    log = train(tiny, tmp_path / "headed", staged, progress=False, init=tmp_path / "base" / "last.pt")
    after = load_checkpoint(tmp_path / "headed" / "last.pt")["model"]
    assert {k for k in after if k not in before} == {k for k in after if k.startswith(head + ".")} != set()
    assert all(
        torch.equal(v, after[k]) for k, v in before.items() if k.startswith(("crop_branch.", "crop_translation."))
    )
    assert log[-1]["loss_centre" if head == "centre_head" else "loss_offset"] > 0
    if head == "fine_head":  # its last layer, zero at the start, has learned
        assert after["fine_head.refine.4.weight"].abs().sum() > 0
