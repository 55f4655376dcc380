"""The command line, the run-time settings and atomic writes."""

import json
import math
import os
import subprocess
import sys

import pytest
import torch

from caret import io, runtime
from caret.cli import build_parser, main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("quickstart", "race", "generate", "train", "evaluate", "export", "bench"))


def test_no_subcommand_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "SUBCOMMAND" in capsys.readouterr().out


def test_race_smoke_writes_table_and_figures(tmp_path):
    env = dict(os.environ, CARET_SMOKE="1")
    done = subprocess.run(
        [sys.executable, "-m", "caret", "race", "--quiet", "--out", str(tmp_path)],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    for name in ("quat", "6d", "9d", "median deg"):
        assert name in done.stdout
    assert (tmp_path / "race.png").stat().st_size > 1000
    record = json.loads((tmp_path / "race.json").read_text())
    assert set(record["results"]) == {"quat", "6d", "9d"} and record["config"]["steps"] == 20


@pytest.mark.parametrize("train", [False, True], ids=["shipped", "train"])
def test_quickstart_smoke_end_to_end(tmp_path, train):
    from caret.evaluate import SHIPPED_CHECKPOINT

    if not train and not SHIPPED_CHECKPOINT.exists():
        pytest.fail(f"{SHIPPED_CHECKPOINT} is missing: it is committed with the repository")
    env = dict(os.environ, CARET_SMOKE="1")
    args = [sys.executable, "-m", "caret", "quickstart", "--quiet", "--out", str(tmp_path)] + (
        ["--train"] if train else []
    )
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "ADD-S AUC" in done.stdout and "test_known" in done.stdout and "test (unknown" in done.stdout
    report = (tmp_path / "report.md").read_text()
    assert "ADD-S AUC" in report and "overlays.png" in report
    assert (tmp_path / "overlays.png").stat().st_size > 5000
    evaluation = json.loads((tmp_path / "evaluation.json").read_text())
    assert set(evaluation["splits"]) == {"test_known", "test"}
    assert evaluation["checkpoint"].endswith("run/last.pt" if train else "caret_cpu.pt")


def test_bench_rotations_prints_figures(capsys, monkeypatch):
    from caret import bench

    monkeypatch.setitem(bench.BENCHES, "rotations", lambda **_: bench.bench_rotations(batch=256, points=20, poses=4))
    assert main(["bench", "rotations"]) == 0
    out = capsys.readouterr().out
    assert "6d -> matrix" in out and "ADD-S" in out
    assert out.splitlines()[0].startswith("caret bench rotations: measuring")  # a line before the (long) measurement


def test_generate_offers_the_physics_settings_the_scenes_take():
    from caret.scenes import PHYSICS_HZ

    generate = build_parser()._subparsers._group_actions[0].choices["generate"]
    assert next(a for a in generate._actions if a.dest == "physics_hz").choices == PHYSICS_HZ
    from caret.scenes import SceneConfig

    defaults = {a.dest: a.default for a in generate._actions}
    assert defaults["physics_hz"] == SceneConfig().physics_hz
    friction = next(a for a in generate._actions if a.dest == "distractor_rolling_friction")
    assert (
        friction.default is None and f"else {SceneConfig().distractor_rolling_friction}," in friction.help
    )  # a split's own, else
    stored = SceneConfig(distractor_rolling_friction=-0.0).distractor_rolling_friction  # "-0" on the command line
    assert (
        stored == 0
        and math.copysign(1.0, stored) == 1.0
        and isinstance(SceneConfig(distractor_rolling_friction=0).distractor_rolling_friction, float)
    )


def test_generate_profile_finds_where_a_frames_time_goes(monkeypatch):
    from caret import bench
    from caret.scenes import bodies
    from caret.shapes import build_catalog

    monkeypatch.setattr(bodies, "_BODY_PARTS", {})  # as in a fresh process: earlier tests split these meshes already

    report = bench.bench_generate_profile(
        frames=2, size=64, warmup=1, catalog=build_catalog(n_train=2, n_val=1, n_test=1)
    )
    rows = {line[:66].strip(): float(line[66:75]) for line in report.splitlines()[2:]}
    per_frame = float(report.split(" ms a frame")[0].rsplit(" ", 1)[1])
    assert (
        rows["settling the pile (physics)"] > 0
        and rows["rendering and annotating"] > 0
        and rows["writing the files, the JSON record too (fsync each)"] > 0
    )
    assert rows["of which silhouettes (px_count_all, mask/)"] <= rows["rendering and annotating"]
    assert 0 < rows["of which convex parts (once per mesh and process: made or read)"] <= rows["building the bodies"]
    rest = rows["the rest (scene choice, poses, annotations, start-up)"]
    assert -0.5 <= rest < 0.5 * per_frame  # the named phases are most of the frame, and none is counted twice


def test_smoke_flag_is_set_for_the_test_session():
    assert runtime.SMOKE and os.environ["CARET_SMOKE"] == "1"


def test_device_is_cpu_without_cuda_and_refuses_missing_cuda(monkeypatch):
    monkeypatch.delenv("CARET_DEVICE", raising=False)
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert runtime.device().type == expected
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA is not available"):
            runtime.device("cuda")


def test_auto_precision_uses_bf16_only_where_the_hardware_has_it(monkeypatch):
    def inside(precision):
        with runtime.autocast("cpu", precision):
            return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16

    assert runtime.native_bf16("meta") is False
    for native in (False, True):
        monkeypatch.setattr(runtime, "native_bf16", lambda dev, native=native: native)
        assert inside("auto") == native
        assert inside("bf16") and not inside("fp32")
    assert not torch.is_autocast_enabled("cpu")  # the context leaves nothing behind
    with pytest.raises(ValueError, match="precision"):
        runtime.uses_bf16("fp16", "cpu")


def test_paths_are_absolute_and_overridable(monkeypatch, tmp_path):
    monkeypatch.delenv("CARET_DATA_DIR", raising=False)
    assert runtime.data_dir() == runtime.repo_root() / "data"
    assert (runtime.repo_root() / "caret" / "runtime.py").exists()
    monkeypatch.setenv("CARET_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("CARET_RUNS_DIR", str(tmp_path / "runs"))
    assert runtime.data_dir() == tmp_path and runtime.runs_dir() == tmp_path / "runs"


def test_seeded_is_reproducible_and_leaves_global_state_alone():
    before = torch.random.get_rng_state()
    with runtime.seeded(7):
        a = torch.nn.Linear(4, 4).weight.detach().clone()
    with runtime.seeded(7):
        b = torch.nn.Linear(4, 4).weight.detach().clone()
    assert torch.equal(a, b)
    assert torch.equal(torch.random.get_rng_state(), before)


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    target = tmp_path / "result.json"
    io.write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with io.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed mid-write")
    assert io.read_json(target) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no stray temporary file


def test_read_json_errors_say_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        io.read_json(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{"a": [1, 2')
    with pytest.raises(ValueError, match="truncated"):
        io.read_json(broken)


def test_generate_command_writes_resumes_and_refuses_other_settings(tmp_path, capsys):
    args = ["generate", "--out", str(tmp_path), "--scenes", "2", "--workers", "1", "--catalog", "1", "1", "1",
            "--size", "64", "--distractors", "0", "--quiet"]  # fmt: skip
    assert main(args) == 0
    assert "wrote 2 frame(s), 0 already there" in capsys.readouterr().out
    assert main(args[:4] + ["3"] + args[5:]) == 0  # one more frame: the first two are kept
    assert "wrote 1 frame(s), 2 already there" in capsys.readouterr().out
    assert main(args + ["--seed", "9"]) == 1
    assert "seed: 0 on disk, 9 asked for" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path), "--split", "test_known", "--scenes", "1"]) == 2
    assert "--instances" in capsys.readouterr().err
    assert main(["stats", "--data", str(tmp_path)]) == 0
    assert "3 frames, 12 annotated objects" in capsys.readouterr().out
    assert (
        main(["mosaic", "--data", str(tmp_path), "--count", "3", "--columns", "2", "--out", str(tmp_path / "m.png")])
        == 0
    )
    import cv2

    assert cv2.imread(str(tmp_path / "m.png")).shape == (128, 128, 3)
    assert main(["stats", "--data", str(tmp_path / "nowhere")]) == 1
    assert "not a caret dataset" in capsys.readouterr().err


def test_json_is_strict(tmp_path):
    path = io.write_json(tmp_path / "r.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf")}})
    reject = lambda constant: pytest.fail(f"non-standard JSON constant {constant}")  # noqa: E731
    assert json.loads(path.read_text(), parse_constant=reject) == {"a": None, "b": [1.0, None], "c": {"d": None}}


def test_atomic_writes_have_ordinary_permissions(tmp_path):
    path = io.write_bytes(tmp_path / "f.bin", b"data")
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_train_command_trains_and_resumes(tmp_path, capsys):
    assert (
        main(
            [
                "generate",
                "--out",
                str(tmp_path / "d"),
                "--scenes",
                "4",
                "--workers",
                "1",
                "--catalog",
                "1",
                "1",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    args = ["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run"), "--preset", "smoke", "--quiet"]
    assert main(args + ["--stop-after", "1"]) == 0
    assert "epoch    1" in capsys.readouterr().out
    assert main(args) == 1 and "--resume" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0
    out = capsys.readouterr().out
    assert "epoch    2" in out and "total" in out
    import json as _json

    from caret.viz import plot_training_log

    log = [_json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(plot_training_log(log).axes[0].lines) == 7


def test_own_meshes_generate_train_and_evaluate(tmp_path, capsys):
    """A folder of two user meshes with a manifest: a dataset, a smoke training run and an evaluation, three commands."""
    import json as _json

    import trimesh

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.cylinder(radius=30, height=160, sections=24).export(meshes / "my_bottle.stl")  # millimetres
    trimesh.creation.box(extents=(0.12, 0.08, 0.06)).export(meshes / "my_camera.obj")  # metres
    (meshes / "manifest.json").write_text(_json.dumps([
        {"file": "my_bottle.stl", "category": "bottle", "symmetric": True, "scale": 0.001, "split": "train"},
        {"file": "my_camera.obj", "category": "camera", "split": "test"},
    ]))  # fmt: skip
    data, run = tmp_path / "d", tmp_path / "run"
    common = ["--out", str(data), "--meshes", str(meshes), "--scenes", "3", "--workers", "1", "--size", "64", "--quiet"]
    assert main(["generate", "--split", "train", *common]) == 0
    assert main(["generate", "--split", "test_known", "--instances", "train", "--seed", "1000", *common]) == 0
    assert main(["generate", "--split", "test", "--seed", "2000", *common]) == 0
    categories = _json.loads((data / "categories.json").read_text())
    assert sorted((c["instance_id"], c["split"]) for c in categories.values()) == [
        ("real_my_bottle", "train"),
        ("real_my_camera", "test"),
    ]
    assert main(["generate", "--split", "val", *common]) == 1
    assert 'no mesh with "split": "val"' in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--out", str(run), "--preset", "smoke", "--quiet"]) == 0
    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--data", str(data), "--quiet"]) == 0
    report = _json.loads((run / "evaluation.json").read_text())
    assert report["splits"]["test_known"]["categories"]["bottle"]["n"] == 3
    assert report["splits"]["test"]["categories"]["camera"]["n"] == 3
    import shutil

    moved = shutil.copytree(meshes, tmp_path / "elsewhere")  # the same meshes in another folder (another machine)
    assert (
        main(["generate", "--split", "train", *common[:2], "--meshes", str(moved), "--scenes", "4", *common[6:]]) == 0
    )
    assert "wrote 1 frame(s), 3 already there" in capsys.readouterr().out
    (meshes / "my_bottle.stl").write_bytes(trimesh.creation.icosphere(radius=40).export(file_type="stl"))
    assert main(["generate", "--split", "train", *common[:4], "--scenes", "5", *common[6:]]) == 1  # changed meshes
    assert "meshes_sha1" in capsys.readouterr().err
