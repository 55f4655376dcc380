"""The centre heatmap (``CaretConfig.centre_head``): a class-agnostic head whose peaks are the foreground's
candidate centres, trained by focal loss towards the objects' visible centroids, added to a trained model by
``train --init``."""

from dataclasses import replace

import pytest
import torch

from caret.crop_rotation import CropRotationConfig
from caret.models import CaRET
from caret.train import PRESETS, load_checkpoint, train, training_step
from tests.helpers import first_batch, small_dataset

SMALL_CROP = CropRotationConfig(crop_size=32, width=8, hidden=32)
MODEL = replace(PRESETS["smoke"].model, rotation_input="crop", crop=SMALL_CROP, segmentation="foreground")
CENTRES = replace(MODEL, centre_head=True)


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
    model = CaRET(CENTRES)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    losses = []
    for step in range(20):
        result = training_step(model, batch, config, torch.Generator().manual_seed(step), first_stage_only=True)
        optimizer.zero_grad()
        result.loss.backward()
        optimizer.step()
        losses.append(result.terms["centre"])
    assert losses[0] > 0 and losses[-1] < 0.9 * losses[0], losses  # about 2.8 -> 2.4


def test_init_adds_an_untrained_centre_head_to_a_trained_model_and_first_stage_epochs_leave_the_branches(tiny, tmp_path):
    base = replace(PRESETS["smoke"], model=MODEL, rotation_loss="diameter", epochs=1, frames_per_epoch=2, batch_size=2)
    train(tiny, tmp_path / "base", base, progress=False)
    before = load_checkpoint(tmp_path / "base" / "last.pt")["model"]
    staged = replace(base, model=CENTRES, first_stage_epochs=1)
    log = train(tiny, tmp_path / "centres", staged, progress=False, init=tmp_path / "base" / "last.pt")
    after = load_checkpoint(tmp_path / "centres" / "last.pt")["model"]
    assert {k for k in after if k not in before} == {k for k in after if k.startswith("centre_head.")} != set()
    assert all(torch.equal(v, after[k]) for k, v in before.items() if k.startswith(("crop_branch.", "crop_translation.")))
    assert log[-1]["loss_centre"] > 0
