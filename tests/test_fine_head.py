"""The fine head (``CaretConfig.fine_head``): the foreground's logits and offsets corrected at H/2 from the encoder's
stem, starting at zero so that a trained model given the head reads as before, then taught by first-stage steps."""

from dataclasses import replace

import pytest
import torch

from caret.crop_rotation import CropRotationConfig
from caret.models import CaRET
from caret.train import PRESETS, load_checkpoint, train, training_step
from tests.helpers import first_batch, small_dataset

SMALL_CROP = CropRotationConfig(crop_size=32, width=8, hidden=32)
MODEL = replace(PRESETS["smoke"].model, rotation_input="crop", crop=SMALL_CROP, segmentation="foreground")
FINE = replace(MODEL, fine_head=True)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return small_dataset(tmp_path_factory.mktemp("tiny"), frames=4, seed=29)


def test_the_fine_head_needs_a_foreground_and_starts_as_no_change():
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(MODEL, segmentation="category", fine_head=True)
    torch.manual_seed(0)
    plain = CaRET(MODEL).eval()
    fine = CaRET(FINE).eval()
    missing, unexpected = fine.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith("fine_head.") for k in missing)
    images = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        a, b = plain.first_stage(images)[1], fine.first_stage(images)[1]
    assert b["seg_logits"].shape == (2, 2, 32, 32) and b["offsets"].shape == (2, 2, 32, 32)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_first_stage_steps_teach_the_fine_head_and_lower_the_offset_loss(tiny):
    config = replace(PRESETS["smoke"], model=FINE, rotation_loss="diameter", lr=3e-3)
    batch = first_batch(tiny, count=2)
    torch.manual_seed(0)
    model = CaRET(FINE)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    start = model.fine_head.refine[-1].weight.detach().clone()
    losses = []
    for _ in range(30):  # one batch, the same augmentation each step: the head must help fit it
        result = training_step(model, batch, config, torch.Generator().manual_seed(0), first_stage_only=True)
        optimizer.zero_grad()
        result.loss.backward()
        optimizer.step()
        losses.append(result.terms["offset"])
    assert not torch.equal(start, model.fine_head.refine[-1].weight)
    assert losses[-1] < 0.8 * losses[0], losses  # about 0.70 -> 0.43


def test_init_adds_a_zero_fine_head_to_a_trained_model(tiny, tmp_path):
    base = replace(PRESETS["smoke"], model=MODEL, rotation_loss="diameter", epochs=1, frames_per_epoch=2, batch_size=2)
    train(tiny, tmp_path / "base", base, progress=False)
    before = load_checkpoint(tmp_path / "base" / "last.pt")["model"]
    staged = replace(base, model=FINE, first_stage_epochs=1)
    train(tiny, tmp_path / "fine", staged, progress=False, init=tmp_path / "base" / "last.pt")
    after = load_checkpoint(tmp_path / "fine" / "last.pt")["model"]
    assert {k for k in after if k not in before} == {k for k in after if k.startswith("fine_head.")} != set()
    assert all(torch.equal(v, after[k]) for k, v in before.items() if k.startswith(("crop_branch.", "crop_translation.")))
