"""caret.train: the objective, eq. 4.6-4.7 targets, a short run whose loss falls, exact resume, checkpoints."""

import dataclasses
import json
import math
import re

import pytest
import torch

from caret.dataset import PoseDataset, SplitSpec, generate
from caret.errors import CaretError
from caret.geometry import invert_transform, make_transform, translation_of
from caret.models import CaRET
from caret.rotations import random_rotations
from caret.scenes import SceneConfig
from caret.shapes import build_catalog
from caret.train import (
    PRESETS,
    CheckpointError,
    TrainConfig,
    category_slots,
    export_weights,
    load_checkpoint,
    override,
    run_logs,
    train,
    training_history,
    training_step,
)

SMOKE = dataclasses.replace(PRESETS["smoke"], camera_noise=False)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_data")
    spec = SplitSpec("train", "train", seed=0, frames_per_scene=100, scene=SceneConfig(distractors=1))
    generate(root, spec, 8, catalog=build_catalog(n_train=2, n_val=1, n_test=1), workers=1, progress=False)
    return root


def test_category_slots():
    index, present = category_slots(torch.tensor([[2, 1, 0, 4], [3, 3, 1, 0]]), 4)
    assert index.tolist() == [[1, 0, 0, 3], [2, 0, 0, 0]]
    assert present.tolist() == [[True, True, False, True], [True, False, True, False]]


def test_canonical_targets_follow_the_predicted_origin():
    """eq. 4.6-4.7: with T_canon_noise and T_noise_obj known, the target origin is T_cam_obj's image of the
    canonical origin, i.e. inv(T_canon_noise @ T_noise_obj) applied to 0, posed by T_cam_obj."""
    T_cam_obj = make_transform(random_rotations((), generator=0), torch.tensor([0.05, -0.02, 0.7]))
    T_noise_obj = make_transform(random_rotations((), generator=1), torch.zeros(3))
    T_canon_noise = make_transform(random_rotations((), generator=2), torch.tensor([0.03, 0.01, -0.02]))
    T_cam_canon = T_cam_obj @ invert_transform(T_canon_noise @ T_noise_obj)
    # a point at the canonical origin, expressed in the object frame, then posed in the camera
    origin_obj = invert_transform(T_canon_noise @ T_noise_obj)[:3, 3]
    torch.testing.assert_close(translation_of(T_cam_canon), T_cam_obj[:3, :3] @ origin_obj + T_cam_obj[:3, 3])


def test_training_step_terms(data):
    from caret.dataset import PoseDataset

    batch = torch.utils.data.default_collate([PoseDataset(data, "train")[i] for i in range(3)])
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = CaRET(SMOKE.model)
    result = training_step(model, batch, SMOKE, torch.Generator().manual_seed(0))
    assert set(result.terms) == {
        "seg",
        "offset",
        "centre",
        "category",
        "z",
        "heat",
        "scene",
        "translation",
        "canonical",
        "reg",
        "total",
    }
    assert result.terms["translation"] == 0  # only the crop branch predicts a translation
    assert (
        result.terms["offset"] == 0 and result.terms["centre"] == 0 and result.terms["category"] == 0
    )  # only a foreground model has them
    assert all(torch.isfinite(torch.tensor(v)) for v in result.terms.values())
    assert result.terms["scene"] > 0 and result.terms["canonical"] > 0
    first = training_step(model, batch, SMOKE, torch.Generator().manual_seed(0), first_stage_only=True)
    assert first.terms["scene"] == 0 and first.terms["canonical"] == 0
    result.loss.backward()
    assert (
        model.branches[0].head[-1].weight.grad.abs().sum() > 0 and model.canonical.mlp[-1].weight.grad.abs().sum() > 0
    )


def test_short_run_loss_falls(data, tmp_path):
    config = dataclasses.replace(SMOKE, epochs=6, frames_per_epoch=8, batch_size=4, lr=3e-3)
    log = train(data, tmp_path / "run", config, progress=False)
    assert len(log) == 6 and not any(r["bf16"] for r in log)  # the smoke preset trains in fp32 everywhere
    assert log[-1]["loss_total"] < 0.7 * log[0]["loss_total"], [round(r["loss_total"], 3) for r in log]
    lines = (tmp_path / "run" / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2, 3, 4, 5, 6]
    # the canonical pose of every known instance, after every epoch: rigid, and moving as the module learns
    store = PoseDataset(data, "train", sizes=None).store
    known = {
        str(a.obj_id) for i in range(len(store)) for a in store.annotations(i) if store.models[a.obj_id].class_id > 0
    }
    assert set(log[0]["canonical_poses"]) == set(log[-1]["canonical_poses"]) == known
    T = torch.tensor([log[-1]["canonical_poses"][k] for k in sorted(known)], dtype=torch.float64)
    assert torch.allclose(
        T[:, :3, :3] @ T[:, :3, :3].mT, torch.eye(3, dtype=torch.float64).expand(len(known), 3, 3), atol=1e-4
    )
    T0 = torch.tensor([log[0]["canonical_poses"][k] for k in sorted(known)], dtype=torch.float64)
    assert not torch.allclose(T0, T)


@pytest.mark.parametrize("schedule", [{}, {"warmup_steps": 5, "weight_decay": 1e-2}], ids=["adam", "warmup-adamw"])
def test_resume_continues_exactly(data, tmp_path, schedule):
    """Also with a warm-up that spans the interruption (2 steps per epoch, 5 warm-up steps)."""
    config = dataclasses.replace(SMOKE, epochs=3, **schedule)
    straight = train(data, tmp_path / "a", config, progress=False)
    train(data, tmp_path / "b", config, progress=False, stop_after=1)  # interrupted after epoch 1
    resumed = train(data, tmp_path / "b", config, progress=False, resume=True)

    def strip(log):
        return [{k: v for k, v in r.items() if k not in ("seconds", "frames_per_second")} for r in log]

    assert strip(resumed) == strip(straight)
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert [r["lr"] for r in straight] == pytest.approx(
        [SMOKE.lr * 0.5 * (1 + math.cos(math.pi * e / 3)) for e in (0, 1, 2)]
    )
    if schedule:  # the warm-up and the decay change the weights
        train(data, tmp_path / "plain", dataclasses.replace(SMOKE, epochs=3), progress=False)
        plain = load_checkpoint(tmp_path / "plain" / "last.pt")
        assert not all(torch.equal(a["model"][k], plain["model"][k]) for k in a["model"])


def test_a_non_finite_loss_stops_the_run_and_keeps_the_checkpoint(data, tmp_path, monkeypatch):
    from caret.train import TrainingError
    from caret.train import loop as train_module

    config = dataclasses.replace(SMOKE, epochs=2)
    train(data, tmp_path / "run", config, progress=False, stop_after=1)
    before = (tmp_path / "run" / "last.pt").read_bytes()
    real = train_module.training_step

    def poisoned(*args, **kwargs):
        result = real(*args, **kwargs)
        result.terms["z"], result.terms["total"] = float("nan"), float("nan")
        return result

    monkeypatch.setattr(train_module, "training_step", poisoned)
    with pytest.raises(TrainingError, match="non-finite loss in epoch 2, step 1 .*z nan"):
        train(data, tmp_path / "run", config, progress=False, resume=True)
    assert (tmp_path / "run" / "last.pt").read_bytes() == before


def test_a_run_resumes_in_another_precision_and_logs_it(data, tmp_path, monkeypatch):
    """precision says how fast a run computes, not what it learns: a run resumes under another one (the presets'
    "bf16" became "auto"), and each epoch's log row says whether it ran under bf16 autocast."""
    from caret import runtime

    config = dataclasses.replace(SMOKE, epochs=2)
    train(data, tmp_path / "run", config, progress=False, stop_after=1)
    monkeypatch.setattr(runtime, "native_bf16", lambda dev: True)  # a machine with bf16 units
    log = train(data, tmp_path / "run", dataclasses.replace(config, precision="auto"), progress=False, resume=True)
    assert [r["bf16"] for r in log] == [False, True]


def test_checkpoint_errors(data, tmp_path):
    config = dataclasses.replace(SMOKE, epochs=1)
    train(data, tmp_path / "run", config, progress=False)
    with pytest.raises(CheckpointError, match="--resume"):
        train(data, tmp_path / "run", config, progress=False)
    with pytest.raises(CheckpointError, match="another configuration.*beta"):
        train(data, tmp_path / "run", dataclasses.replace(config, beta=0.0), progress=False, resume=True)
    with pytest.raises(
        CheckpointError, match=r"another configuration \(differs in \['model.hidden'\]"
    ):  # nested fields by name
        train(
            data,
            tmp_path / "run",
            dataclasses.replace(config, model=dataclasses.replace(config.model, hidden=16)),
            progress=False,
            resume=True,
        )
    path = tmp_path / "run" / "last.pt"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing.pt")


def test_config_round_trip_and_validation():
    with pytest.raises(ValueError, match="channels_last"):
        dataclasses.replace(PRESETS["smoke"], channels_last=True)
    for preset in PRESETS.values():
        assert TrainConfig.from_json(json.loads(json.dumps(preset.to_json()))) == preset
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")


def test_override_sets_any_field_nested_ones_too():
    cpu = override(PRESETS["cpu"], 'crop_masks="true"', "true_crop_epochs=0")
    assert cpu.crop_masks == "true" and cpu.true_crop_epochs == 0 and cpu.epochs == PRESETS["cpu"].epochs
    config = override(
        cpu, "model.crop.reject=true", 'crop_masks="matched"', "lr=1"
    )  # reject needs matched: one check at the end
    assert (
        config.crop_masks == "matched"
        and config.model.crop.reject
        and config.lr == 1.0
        and isinstance(config.lr, float)
    )
    assert (
        dataclasses.replace(config, crop_masks=cpu.crop_masks, lr=cpu.lr, model=cpu.model) == cpu
    )  # nothing else moved
    assert override(cpu, "freeze_canonical_after=10").freeze_canonical_after == 10  # an int or null field
    assert override(cpu) == cpu
    for bad, says in [
        ("lr=fast", "double quotes"),
        ("lr=.001", "e.g. 0.001"),
        ("camera_noise=True", "write true"),
        ("lr=NaN", "finite"),
        ("speed=1", "no field 'speed'"),
        ("lr.x=1", "not a group"),
        ("model={}", "set them one by one"),
        ("epochs=2.5", "expected int"),
        ("camera_noise=null", "expected bool"),
        ("epochs=true", "expected int"),
        ("model.crop.reject=true", "crop_masks='matched'"),
        ("model.width=0", "positive"),
        ("beta=-1", ">= 0"),
        ("point_noise_deg=500", "0 to 180"),
        ("lr=0", "> 0"),
    ]:
        with pytest.raises(CaretError, match=re.escape(says)):
            override(cpu, bad)


def test_a_run_from_another_keeps_the_training_history(data, tmp_path):
    """train(init=...) keeps the logs of the runs it started from, through a resume and an export:
    training_history reads a checkpoint's whole training as one log, its epochs counted on across the runs."""
    first = train(data, tmp_path / "a", dataclasses.replace(SMOKE, epochs=2), progress=False)
    staged = dataclasses.replace(SMOKE, epochs=2, first_stage_epochs=2)
    train(data, tmp_path / "b", staged, progress=False, init=tmp_path / "a" / "last.pt", stop_after=1)
    second = train(data, tmp_path / "b", staged, progress=False, resume=True)
    export_weights(tmp_path / "b" / "last.pt", tmp_path / "b.pt")
    third = train(data, tmp_path / "c", dataclasses.replace(SMOKE, epochs=1), progress=False, init=tmp_path / "b.pt")
    history = training_history(load_checkpoint(tmp_path / "c" / "last.pt"))
    assert [(row["run"], row["epoch"], row["stage"]) for row in history] == [
        (0, 1, "full"),
        (0, 2, "full"),
        (1, 3, "first"),
        (1, 4, "first"),
        (2, 5, "full"),
    ]
    assert [row["loss_total"] for row in history] == [row["loss_total"] for row in first + second + third]
    assert training_history(load_checkpoint(tmp_path / "a" / "last.pt")) == [{**row, "run": 0} for row in first]
    assert training_history({"log": json.dumps(first)}) == [{**row, "run": 0} for row in first]  # a file of before
    from caret.viz import plot_training_log

    axes = plot_training_log(history).axes[0]  # the run boundaries marked; scene drawn in runs 1 and 3 only
    assert [t.get_text() for t in axes.texts] == ["run 2", "run 3"]
    scene = next(line for line in axes.lines if line.get_label() == "scene").get_ydata()
    assert [math.isnan(v) for v in scene] == [False, False, True, True, False]


@pytest.mark.parametrize("staged", [False, True], ids=["full", "first-stage-epoch"])
def test_two_process_ddp_with_gloo(data, tmp_path, staged):
    """torchrun with 2 CPU processes (gloo): both train, rank 0 writes one log and one checkpoint; also with a
    first-stage epoch, whose steps give most parameters no gradient (the branches do not run)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "CARET_SMOKE": "1", "OMP_NUM_THREADS": "1"}
    env.pop("CARET_DEVICE", None)
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "caret", "train", "--data", str(data), "--out", str(tmp_path / "ddp"), "--preset", "smoke", "--quiet",
         *(["--set", "first_stage_epochs=1"] if staged else [])],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    log = [json.loads(line) for line in (tmp_path / "ddp" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2] and all(r["world_size"] == 2 for r in log)
    assert [r["stage"] for r in log] == (["first", "full"] if staged else ["full", "full"])
    assert all(torch.isfinite(torch.tensor(r["loss_total"])) for r in log)
    state = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert state["epoch"] == 2
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == ["config.json", "last.pt", "log.jsonl"]


def _poisoned_rank(rank: int, data: str, out: str, port: int, errors) -> None:
    """One process of a 2-process gloo run whose rank 1 meets a NaN loss at its first step."""
    import os

    from caret.train import loop as train_module

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    real = train_module.training_step

    def step(*args, **kwargs):
        result = real(*args, **kwargs)
        if rank == 1:
            result.terms["total"] = float("nan")
        return result

    train_module.training_step = step
    try:
        train(data, out, dataclasses.replace(SMOKE, epochs=2), progress=False, device=torch.device("cpu"))
        errors.put((rank, "no error"))
    except train_module.TrainingError as err:
        errors.put((rank, str(err)))
    finally:
        torch.distributed.destroy_process_group()


def test_a_non_finite_loss_on_one_ddp_process_stops_every_process(data, tmp_path):
    """Under DDP every process stops at the step where any of them meets a non-finite loss (none is left waiting in
    an all-reduce), and no checkpoint is written."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    context = mp.get_context("spawn")
    errors = context.Queue()
    processes = [
        context.Process(target=_poisoned_rank, args=(r, str(data), str(tmp_path / "run"), port, errors)) for r in (0, 1)
    ]
    for p in processes:
        p.start()
    for p in processes:
        p.join(timeout=300)
    hung = [p for p in processes if p.exitcode is None]
    for p in hung:
        p.kill()
    assert not hung and all(p.exitcode == 0 for p in processes), "a process hung or crashed"
    messages = dict(errors.get(timeout=5) for _ in processes)
    assert "non-finite loss in epoch 1, step 1" in messages[1] and "total nan" in messages[1]
    assert "non-finite loss on another process in epoch 1, step 1" in messages[0]
    assert not (tmp_path / "run" / "last.pt").exists()


def test_exported_weights_are_the_checkpoints_in_bfloat16(data, tmp_path):
    """export_weights packs the bf16 weights (byte planes, lzma; zlib in files of before) without loss: they read
    back bit for bit."""
    from caret.train import export_weights

    train(data, tmp_path / "run", SMOKE, progress=False)
    export_weights(tmp_path / "run" / "last.pt", tmp_path / "exported.pt", {"code_version": "test"})
    original, exported = (
        load_checkpoint(tmp_path / "run" / "last.pt")["model"],
        load_checkpoint(tmp_path / "exported.pt")["model"],
    )
    assert exported.keys() == original.keys()
    for name, value in original.items():
        expected = value.to(torch.bfloat16) if value.is_floating_point() else value
        assert exported[name].dtype == expected.dtype and torch.equal(exported[name], expected), name
    from caret.train.checkpoints import _pack_bf16, _unpack_bf16

    weights = {k: v.to(torch.bfloat16) for k, v in original.items() if v.is_floating_point()}
    older = _pack_bf16(weights, codec="zlib")
    del older["codec"]  # as files exported before lzma hold them
    assert all(torch.equal(v, weights[k]) for k, v in _unpack_bf16(older).items())


def test_exported_logs_are_packed_and_read_back(data, tmp_path):
    """The exported file stores its logs lzma-packed (they grow by a run's canonical poses each ``train``), and
    both that file and one of before, whose logs are plain strings, read back the checkpoint's logs, the earlier
    runs' included; damaged packed logs are refused."""
    train(data, tmp_path / "first", SMOKE, progress=False)
    train(data, tmp_path / "run", SMOKE, progress=False, init=tmp_path / "first" / "last.pt")
    export_weights(tmp_path / "run" / "last.pt", tmp_path / "exported.pt")
    original = load_checkpoint(tmp_path / "run" / "last.pt")
    raw = torch.load(tmp_path / "exported.pt", weights_only=True)
    assert "log" not in raw and "earlier_logs" not in raw and raw["packed_logs"].dtype == torch.uint8
    exported = load_checkpoint(tmp_path / "exported.pt")
    assert run_logs(exported) == run_logs(original) and len(run_logs(exported)) == 2 and all(run_logs(exported))
    older = {k: v for k, v in raw.items() if k != "packed_logs"} | {
        "log": original["log"],
        "earlier_logs": original["earlier_logs"],
    }
    torch.save(older, tmp_path / "older.pt")
    assert run_logs(load_checkpoint(tmp_path / "older.pt")) == run_logs(original)
    torch.save(raw | {"packed_logs": raw["packed_logs"][:-20]}, tmp_path / "damaged.pt")
    with pytest.raises(CheckpointError, match="packed weights or logs do not read"):
        load_checkpoint(tmp_path / "damaged.pt")
