"""Hostile and careless inputs to ``python -m caret``: each gets one ``error:`` line, a non-zero exit and no
traceback, and leaves every file that existed before byte-identical (and writes none)."""

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from caret.cli import main
from tests.helpers import small_dataset


class _Payload:
    """Unpickling this creates ``path``: a checkpoint that holds it must be refused without running it."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny dataset, a smoke checkpoint and its export, and some files a user might have lying around."""
    import dataclasses

    from caret.train import PRESETS, export_weights, train

    root = tmp_path_factory.mktemp("world")
    data = small_dataset(root / "data", frames=4, seed=5)
    run = root / "run"
    train(
        data,
        run,
        dataclasses.replace(PRESETS["smoke"], epochs=1, frames_per_epoch=4, camera_noise=False),
        progress=False,
    )
    export_weights(run / "last.pt", root / "exported.pt", {"code_version": "test"})
    (root / "exported.json").write_text(json.dumps({"code_version": "test"}))
    (root / "user").mkdir()
    (root / "user" / "thesis.tex").write_text("my thesis")
    (root / "notes.txt").write_text("my notes")
    (root / "fake.png").write_text("not an image")
    (root / "report.json").write_text(json.dumps({"splits": {}}))
    cv2.imwrite(str(root / "picture.png"), np.zeros((4, 4, 3), np.uint8))
    (root / "truncated.pt").write_bytes((run / "last.pt").read_bytes()[:2000])
    import torch

    torch.save(
        {"format": 1, "kind": "weights", "model": {}, "config": "{}", "payload": _Payload(str(root / "PWNED"))},
        root / "malicious.pt",
    )
    (root / "orphan_log").mkdir()  # a run whose damaged last.pt was deleted as advised
    shutil.copy(run / "log.jsonl", root / "orphan_log" / "log.jsonl")
    (root / "evil_run").mkdir()
    shutil.copy(root / "malicious.pt", root / "evil_run" / "last.pt")
    for name, damage in CORRUPTIONS.items():
        copy = root / f"bad_{name}"
        shutil.copytree(data, copy)
        damage(copy)
    return root


def _scene_json(root: Path, name: str) -> Path:
    return root / "train" / "000000" / name


def _edit_json(path: Path, change) -> None:
    record = json.loads(path.read_text())
    change(record)
    path.write_text(json.dumps(record))


def _nan_pose(root):
    _edit_json(
        _scene_json(root, "scene_gt.json"), lambda r: r["0"][0].__setitem__("cam_t_m2c", [float("nan"), 0.0, 700.0])
    )


def _negative_focal(root):
    _edit_json(_scene_json(root, "scene_camera.json"), lambda r: r["0"]["cam_K"].__setitem__(0, -280.0))


CORRUPTIONS = {
    "nan_pose": _nan_pose,
    "flung_pose": lambda root: _edit_json(
        _scene_json(root, "scene_gt.json"), lambda r: r["0"][0].__setitem__("cam_t_m2c", [4.7e94, 2.9e95, -3.0e96])
    ),
    "negative_focal": _negative_focal,
    "zero_depth_scale": lambda root: _edit_json(
        _scene_json(root, "scene_camera.json"), lambda r: r["1"].__setitem__("depth_scale", 0)
    ),
    "gt_wrong_shape": lambda root: _scene_json(root, "scene_gt.json").write_text(json.dumps([1, 2, 3])),
    "gt_missing_key": lambda root: _edit_json(_scene_json(root, "scene_gt.json"), lambda r: r["0"][0].pop("cam_R_m2c")),
    "gt_truncated": lambda root: _scene_json(root, "scene_gt.json").write_bytes(
        _scene_json(root, "scene_gt.json").read_bytes()[:50]
    ),
    "unknown_object": lambda root: _edit_json(
        _scene_json(root, "scene_gt.json"), lambda r: r["0"][0].__setitem__("obj_id", 999)
    ),
    "info_shorter": lambda root: _edit_json(_scene_json(root, "scene_gt_info.json"), lambda r: r["0"].pop()),
    "no_models_info": lambda root: (root / "models" / "models_info.json").unlink(),
    "broken_points": lambda root: next((root / "models_points").glob("*.npy")).write_bytes(b"not numpy"),
    "no_split_json": lambda root: (root / "train" / "split.json").unlink(),
    "split_json_a_list": lambda root: (root / "train" / "split.json").write_text("[]"),
    "friction_true": lambda root: _edit_json(
        root / "train" / "split.json", lambda r: r["scene"].__setitem__("distractor_rolling_friction", True)
    ),
    "no_scene_camera": lambda root: _scene_json(root, "scene_camera.json").unlink(),
}

G = ["generate", "--quiet", "--workers", "1", "--catalog", "2", "1", "1"]

# (name, arguments given the world's root). Every one must be refused.
CASES = [
    # generate: values out of range are refused before anything is written
    ("generate focal 0", lambda w: [*G, "--out", f"{w}/new", "--focal", "0"]),
    ("generate focal negative", lambda w: [*G, "--out", f"{w}/new", "--focal", "-280"]),
    ("generate focal nan", lambda w: [*G, "--out", f"{w}/new", "--focal", "nan"]),
    ("generate scenes negative", lambda w: [*G, "--out", f"{w}/new", "--scenes", "-5"]),
    ("generate scenes over the ceiling", lambda w: [*G, "--out", f"{w}/new", "--scenes", "2000000000"]),
    ("generate scenes not a number", lambda w: [*G, "--out", f"{w}/new", "--scenes", "many"]),
    ("generate seed negative", lambda w: [*G, "--out", f"{w}/new", "--seed", "-1"]),
    ("generate distractors negative", lambda w: [*G, "--out", f"{w}/new", "--distractors", "-3"]),
    ("generate size huge", lambda w: [*G, "--out", f"{w}/new", "--size", "100000"]),
    ("generate size zero", lambda w: [*G, "--out", f"{w}/new", "--size", "0"]),
    ("generate frames per scene zero", lambda w: [*G, "--out", f"{w}/new", "--frames-per-scene", "0"]),
    ("generate workers zero", lambda w: [*G, "--out", f"{w}/new", "--workers", "0"]),
    ("generate per-category zero", lambda w: [*G, "--out", f"{w}/new", "--per-category", "0"]),
    ("generate start negative", lambda w: [*G, "--out", f"{w}/new", "--start", "-1"]),
    ("generate empty catalog", lambda w: [*G, "--out", f"{w}/new", "--catalog", "0", "4", "4"]),
    ("generate custom split without instances", lambda w: [*G, "--out", f"{w}/new", "--split", "mine", "--scenes", "1"]),
    ("generate into a file", lambda w: [*G, "--out", f"{w}/notes.txt", "--scenes", "1"]),
    ("generate into the user's folder", lambda w: [*G, "--out", f"{w}/user", "--scenes", "1"]),
    ("generate into a dataset with another catalog", lambda w: [*G[:-4], "--catalog", "3", "1", "1", "--out", f"{w}/data", "--scenes", "1"]),
    ("generate a split with other settings", lambda w: [*G, "--out", f"{w}/data", "--scenes", "4", "--seed", "6"]),
    ("generate a split whose split.json is gone", lambda w: [*G, "--out", f"{w}/bad_no_split_json", "--scenes", "5"]),
    ("generate a split whose split.json is a list", lambda w: [*G, "--out", f"{w}/bad_split_json_a_list", "--scenes", "5"]),
    ("generate a split whose friction is true", lambda w: [*G, "--out", f"{w}/bad_friction_true", "--scenes", "5"]),
    ("generate friction above 1", lambda w: [*G, "--out", f"{w}/new", "--distractor-rolling-friction", "2"]),
    ("generate a split named like the models folder", lambda w: [*G, "--out", f"{w}/data", "--split", "models", "--instances", "train", "--scenes", "1"]),
    # train
    ("train epochs zero", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--epochs", "0"]),
    ("train beta negative", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--beta", "-1"]),
    ("train point noise over 180", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--point-noise", "500"]),
    ("train seed negative", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--seed", "-3"]),
    ("train stop-after zero", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--stop-after", "0"]),
    ("train unknown preset", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--preset", "huge"]),
    ("train crop preset with quaternions", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--preset", "cpu", "--rotation", "quat"]),
    ("train missing dataset", lambda w: ["train", "--quiet", "--data", f"{w}/nothing", "--out", f"{w}/r"]),
    ("train on a split folder", lambda w: ["train", "--quiet", "--data", f"{w}/data/train", "--out", f"{w}/r"]),
    ("train missing split", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--split", "val", "--out", f"{w}/r"]),
    ("train out is a file", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/notes.txt"]),
    ("train out inside the dataset", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/data/train/run"]),
    ("train resume without a checkpoint", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/user", "--resume"]),
    ("train over an existing run", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/run"]),
    ("train set an unknown field", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "learning_rate=0.1"]),
    ("train set an unknown nested field", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "model.crop.depth=3"]),
    ("train set a value that is not JSON", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "crop_masks=matched"]),
    ("train set a value of another type", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "epochs=\"5\""]),
    ("train set a value the config refuses", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "batch_size=0"]),
    ("train set without a value", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "lr"]),
    ("train resume with other settings", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/run", "--resume", "--beta", "0.3"]),
    ("train out is the dataset", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/data"]),
    ("train over a log whose checkpoint is gone", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/orphan_log"]),
    ("train init from another architecture", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--preset", "cpu_roi", "--init", f"{w}/run/last.pt"]),
    ("train init a missing checkpoint", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--init", f"{w}/none.pt"]),
    ("train init and resume", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/run", "--resume", "--init", f"{w}/exported.pt"]),
    ("train naming epochs without a namer", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/r", "--set", "naming_epochs=1"]),
    # evaluate
    ("evaluate batch size zero", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--batch-size", "0"]),
    ("evaluate limit zero", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--limit", "0"]),
    ("evaluate missing checkpoint", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/none.pt", "--data", f"{w}/data", "--splits", "train"]),
    ("evaluate a run folder as checkpoint", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/e.json"]),
    ("evaluate truncated checkpoint", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/truncated.pt", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/e.json"]),
    ("evaluate a JSON file as checkpoint", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/report.json", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/e.json"]),
    ("evaluate out is the checkpoint", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/run/last.pt"]),
    ("evaluate out is a user file", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/notes.txt"]),
    ("evaluate out is a folder", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/user"]),
    ("evaluate out inside the dataset", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/data/train/e.json"]),
    ("evaluate a missing split", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/data", "--splits", "nothere", "--out", f"{w}/e.json"]),
    # export
    ("export over its own checkpoint", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/run/last.pt", "--out", f"{w}/run/last.pt"]),
    ("export to a .json name", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/run/last.pt", "--out", f"{w}/model.json"]),
    ("export to a folder", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/run/last.pt", "--out", f"{w}/user"]),
    ("export over a user file", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/run/last.pt", "--out", f"{w}/notes.txt"]),
    ("export over a training checkpoint", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/exported.pt", "--out", f"{w}/run/last.pt"]),
    ("export whose sidecar is a user file", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/run/last.pt", "--out", f"{w}/report.pt"]),
    ("export a missing checkpoint", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/none.pt", "--out", f"{w}/x.pt"]),
    ("export a truncated checkpoint", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/truncated.pt", "--out", f"{w}/x.pt"]),
    # checkpoints holding a malicious pickle: refused, and nothing in them runs (no PWNED file appears)
    ("evaluate a malicious checkpoint", lambda w: ["evaluate", "--quiet", "--checkpoint", f"{w}/malicious.pt", "--data", f"{w}/data", "--splits", "train", "--out", f"{w}/e.json"]),
    ("export a malicious checkpoint", lambda w: ["export", "--no-check", "--checkpoint", f"{w}/malicious.pt", "--out", f"{w}/x.pt"]),
    ("resume a malicious checkpoint", lambda w: ["train", "--quiet", "--data", f"{w}/data", "--out", f"{w}/evil_run", "--resume"]),
    # mosaic, stats
    ("mosaic to a text file", lambda w: ["mosaic", "--data", f"{w}/data", "--out", f"{w}/m.txt"]),
    ("mosaic over a user file", lambda w: ["mosaic", "--data", f"{w}/data", "--out", f"{w}/fake.png"]),
    ("mosaic inside the dataset", lambda w: ["mosaic", "--data", f"{w}/data", "--out", f"{w}/data/train/000000/rgb/000000.png"]),
    ("mosaic count zero", lambda w: ["mosaic", "--data", f"{w}/data", "--count", "0", "--out", f"{w}/m.png"]),
    ("mosaic missing dataset", lambda w: ["mosaic", "--data", f"{w}/nothing", "--out", f"{w}/m.png"]),
    ("stats missing dataset", lambda w: ["stats", "--data", f"{w}/nothing"]),
    ("stats missing split", lambda w: ["stats", "--data", f"{w}/data", "--split", "test"]),
    # the other subcommands
    ("quickstart frames zero", lambda w: ["quickstart", "--quiet", "--frames", "0", "--out", f"{w}/q"]),
    ("quickstart workers zero", lambda w: ["quickstart", "--quiet", "--workers", "0", "--out", f"{w}/q"]),
    ("race steps zero", lambda w: ["race", "--quiet", "--steps", "0", "--out", f"{w}/race"]),
    ("bench frames zero", lambda w: ["bench", "generate", "--frames", "0"]),
    ("rotation-ladder crop size 40", lambda w: ["rotation-ladder", "--data", f"{w}/data", "--crop-size", "40", "--out", f"{w}/l.json"]),
    ("rotation-ladder seconds zero", lambda w: ["rotation-ladder", "--data", f"{w}/data", "--seconds", "0", "--out", f"{w}/l.json"]),
    ("unknown subcommand", lambda w: ["fly"]),
    # damaged datasets, read by stats (the index) and by evaluate (the samples)
    *[(f"stats on a dataset with {name}", lambda w, name=name: ["stats", "--data", f"{w}/bad_{name}"]) for name in CORRUPTIONS],
    *[(f"evaluate on a dataset with {name}", lambda w, name=name: ["evaluate", "--quiet", "--checkpoint", f"{w}/run/last.pt", "--data", f"{w}/bad_{name}", "--splits", "train", "--out", f"{w}/e.json"]) for name in CORRUPTIONS],
]  # fmt: skip


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.parametrize("name, arguments", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gets_one_error_line_and_changes_nothing(world, capsys, name, arguments):
    before = _snapshot(world)
    code = main(arguments(world))
    out, err = capsys.readouterr()
    assert code != 0, (name, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in out + err
    after = _snapshot(world)
    assert after == before, {
        k: (before.get(k), after.get(k)) for k in set(before) | set(after) if before.get(k) != after.get(k)
    }


def test_there_are_at_least_fifty_cases():
    assert len(CASES) >= 50


def test_debug_shows_the_traceback(world):
    from caret.dataset import DatasetError

    with pytest.raises(DatasetError):
        main(["stats", "--data", f"{world}/bad_gt_wrong_shape", "--debug"])


def test_a_good_command_still_succeeds(world, capsys):
    assert main(["stats", "--data", f"{world}/data"]) == 0
    assert "annotated objects" in capsys.readouterr().out
