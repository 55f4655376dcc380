"""The namer: a copy of the crop branch's encoder and classifier that learns to name the model's own candidates
(``CropRotationConfig.namer``, ``TrainConfig.naming_epochs``, ``caret train --init``)."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from caret.crop_rotation import CropRotationConfig
from caret.dataset import resize_labels
from caret.instances import candidate_labels
from caret.models import CaRET
from caret.train import PRESETS, CheckpointError, TrainingError, load_checkpoint, naming_step, train
from tests.helpers import first_batch, small_dataset

SMALL_CROP = CropRotationConfig(crop_size=32, width=8, hidden=32)
MODEL = replace(PRESETS["smoke"].model, rotation_input="crop", crop=SMALL_CROP, segmentation="foreground")
NAMER = replace(MODEL, crop=replace(SMALL_CROP, namer=True))
N = MODEL.num_categories


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return small_dataset(tmp_path_factory.mktemp("tiny"), frames=4, seed=21)


def test_candidates_are_labelled_by_the_object_they_stand_for():
    """One candidate per object (the best overlap); a fragment, a duplicate or a candidate on nothing is "no
    object"; a slot without a candidate is -1."""
    objects = torch.zeros(1, 3, 16, 16, dtype=torch.bool)
    objects[0, 0, 0:6, 0:6] = True  # category 3
    objects[0, 1, 8:16, 8:16] = True  # category 1
    category = torch.tensor([[3, 1, 0]])  # the third is padding
    candidates = torch.zeros(1, 5, 16, 16, dtype=torch.bool)
    candidates[0, 0, 0:6, 0:5] = True  # most of object 0
    candidates[0, 1, 0:6, 5:6] = True  # the rest of it: a fragment
    candidates[0, 2, 8:16, 8:16] = True  # object 1
    candidates[0, 3, 0:4, 10:14] = True  # nothing (a distractor)
    valid = candidates.flatten(2).any(-1)
    labels = candidate_labels(candidates, valid, objects, category, N)
    assert labels.tolist() == [[2, N, 0, N, -1]]
    shifted = candidate_labels(candidates, valid, objects, category, N, min_iou=0.99)  # too little overlap for object 0
    assert shifted.tolist() == [[N, N, 0, N, -1]]


def test_the_namer_starts_as_a_copy_of_the_classifier_and_is_saved_started():
    """Before start_namer the crop branch's classifier names the crops; after it the namer does, with the same
    logits for the N categories and a "no object" logit of -3; the started state travels in the state_dict."""
    with pytest.raises(ValueError, match="segmentation='foreground'"):
        replace(MODEL, segmentation="category", crop=replace(SMALL_CROP, namer=True))
    torch.manual_seed(0)
    model = CaRET(NAMER).eval()
    branch = model.crop_branch
    crops = torch.rand(6, 4, SMALL_CROP.crop_size, SMALL_CROP.crop_size)
    with torch.no_grad():
        before = branch.classify(crops)
        assert before.shape == (6, N) and torch.allclose(before, branch.classifier(branch.encoder(crops)))
        branch.start_namer()
        after = branch.classify(crops)
    assert after.shape == (6, N + 1)
    assert torch.allclose(after[:, :N], before, atol=1e-5) and torch.allclose(after[:, N], torch.tensor(-3.0))
    copy = CaRET(NAMER).eval()
    copy.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert bool(copy.crop_branch.namer_ready) and torch.allclose(copy.crop_branch.classify(crops), after)
    with pytest.raises(ValueError, match="no namer"):
        CaRET(MODEL).crop_branch.start_namer()
    torch.manual_seed(0)
    plain = CaRET(MODEL).state_dict()
    torch.manual_seed(0)
    with_namer = CaRET(NAMER).state_dict()  # the namer draws from a forked generator: every other weight is the same
    assert all(torch.equal(v, with_namer[k]) for k, v in plain.items())


def _fixed_candidates(batch):
    """Each frame's first object and a square of background that holds none: (B, N + 2, h, w) and valid."""
    labels = resize_labels(batch["instance_mask"].long(), batch["image"].shape[-1] // 2)  # (B, h, w)
    B, h, w = labels.shape
    candidates = torch.zeros(B, N + 2, h, w, dtype=torch.bool)
    candidates[:, 0] = labels == 0
    for b in range(B):
        empty = F.max_pool2d((labels[b] >= 0).float()[None, None], 9, stride=1, padding=4)[0, 0] == 0
        v, u = [int(x) for x in empty.nonzero()[0]]
        candidates[b, 1, max(v - 3, 0) : v + 4, max(u - 3, 0) : u + 4] = True
    return candidates, candidates.flatten(2).any(-1)


def test_a_naming_step_trains_the_namer_alone(tiny, monkeypatch):
    """naming_step: the namer's cross-entropy on the candidates (their objects' categories, "no object" for the
    others) falls over steps, and nothing else of the model changes, BatchNorm statistics included."""
    config = replace(PRESETS["smoke"], model=NAMER, rotation_loss="diameter", epochs=1, naming_epochs=1)
    torch.manual_seed(0)
    model = CaRET(NAMER)
    model.crop_branch.start_namer()
    batch = first_batch(tiny)
    candidates, valid = _fixed_candidates(batch)
    monkeypatch.setattr(model, "candidates", lambda out, slots: (candidates, valid))
    model.eval().requires_grad_(False)
    namer = model.crop_branch.namer.train().requires_grad_(True)
    others = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("crop_branch.namer")}
    optimizer = torch.optim.AdamW(namer.parameters(), lr=3e-3)
    losses = []
    for step in range(20):
        result = naming_step(model, batch, config, torch.Generator().manual_seed(step))
        optimizer.zero_grad()
        result.loss.backward()
        optimizer.step()
        losses.append(result.terms["category"])
    assert set(result.terms) >= {"category", "total", "scene"} and result.terms["scene"] == 0.0
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:3]) / 3, losses
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in others.items())


def test_naming_epochs_on_a_trained_model_resume_and_leave_the_rest_as_it_was(tiny, tmp_path):
    """train(init=...): a new run starts from a checkpoint's weights; its naming epochs change only the namer
    (the checkpoint's other weights come out bit for bit), and a run stopped and resumed ends as an
    uninterrupted one."""
    base = replace(PRESETS["smoke"], model=MODEL, rotation_loss="diameter", epochs=1, frames_per_epoch=2, batch_size=2)
    train(tiny, tmp_path / "base", base, progress=False)
    with pytest.raises(ValueError, match="model.crop.namer=true"):
        replace(base, epochs=2, naming_epochs=2)
    with pytest.raises(ValueError, match="naming_epochs must be 0 to epochs"):
        replace(base, model=NAMER, epochs=2, naming_epochs=3)
    with pytest.raises(ValueError, match="set naming_epochs too"):
        replace(base, model=NAMER)
    naming = replace(base, model=NAMER, epochs=2, naming_epochs=2)
    with pytest.raises(TrainingError, match="untrained model"):
        train(tiny, tmp_path / "scratch", naming, progress=False)
    init = tmp_path / "base" / "last.pt"
    log = train(tiny, tmp_path / "named", naming, progress=False, init=init)
    assert [row["stage"] for row in log] == ["naming", "naming"] and all(row["init"] == str(init) for row in log)
    assert all(0 < row["lr"] <= naming.naming_lr for row in log)
    before, after = load_checkpoint(init)["model"], load_checkpoint(tmp_path / "named" / "last.pt")["model"]
    assert bool(after["crop_branch.namer_ready"])
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert any(not torch.equal(v, after["crop_branch.encoder." + k.split("namer.0.", 1)[1]]) for k, v in after.items() if k.startswith("crop_branch.namer.0."))  # fmt: skip

    train(tiny, tmp_path / "split", naming, progress=False, init=init, stop_after=1)
    resumed = train(tiny, tmp_path / "split", naming, progress=False, resume=True)
    assert [row["init"] for row in resumed] == [str(init)] * 2
    final = load_checkpoint(tmp_path / "split" / "last.pt")["model"]
    assert all(torch.equal(v, final[k]) for k, v in after.items())


def test_init_refuses_another_architecture_and_resume(tiny, tmp_path):
    base = replace(PRESETS["smoke"], model=MODEL, rotation_loss="diameter", epochs=1, frames_per_epoch=2, batch_size=2)
    train(tiny, tmp_path / "base", base, progress=False)
    wider = replace(base, model=replace(MODEL, hidden=48))
    with pytest.raises(CheckpointError, match="another architecture"):
        train(tiny, tmp_path / "wider", wider, progress=False, init=tmp_path / "base" / "last.pt")
    with pytest.raises(CheckpointError, match="give one of them"):
        train(tiny, tmp_path / "base", base, progress=False, init=tmp_path / "base" / "last.pt", resume=True)


def test_naming_epochs_train_on_the_candidates_labels(tiny, tmp_path, monkeypatch):
    """Inside train(): the naming epochs label each candidate by the object it stands for (here fixed candidates:
    each frame's first object and a square of background), and those labels reach the namer's loss."""
    import caret.train.objective as training

    base = replace(PRESETS["smoke"], model=MODEL, rotation_loss="diameter", epochs=1, frames_per_epoch=2, batch_size=2)
    train(tiny, tmp_path / "base", base, progress=False)
    seen, labels = {}, []
    step_images, label_candidates = training._step_images, training.candidate_labels

    def recording(batch, config, generator):
        seen["batch"] = batch
        return step_images(batch, config, generator)

    def labelling(*args, **kwargs):
        labels.append(label_candidates(*args, **kwargs))
        return labels[-1]

    monkeypatch.setattr(training, "_step_images", recording)
    monkeypatch.setattr(training, "candidate_labels", labelling)
    monkeypatch.setattr(CaRET, "candidates", lambda self, out, slots: _fixed_candidates(seen["batch"]))
    naming = replace(base, model=NAMER, epochs=2, naming_epochs=2)
    log = train(tiny, tmp_path / "named", naming, progress=False, init=tmp_path / "base" / "last.pt")
    every = torch.cat([label.flatten() for label in labels])
    assert (
        len(labels) == 2 and bool(((every >= 0) & (every < N)).any()) and bool((every == N).any())
    )  # objects and "no object"
    last, category = labels[-1], seen["batch"]["category"][:, 0].long() - 1  # candidate 0 is each frame's first object
    assert torch.equal(last[:, 0][last[:, 0] >= 0], category[last[:, 0] >= 0]) and bool((last[:, 0] >= 0).any())
    assert all(row["loss_category"] > 0 for row in log)
