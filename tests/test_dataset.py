"""caret.dataset: BOP layout, determinism across workers, resume after SIGKILL, clear errors, targets."""

import dataclasses
import filecmp
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from caret.dataset import (
    DatasetError,
    FrameStore,
    MixedDataset,
    PoseDataset,
    SplitSpec,
    TargetSizes,
    bop_toolkit_params,
    broken_frames,
    dense_targets,
    generate,
    repair,
    resumed_scene,
    stale_scene_files,
    writer,
)
from caret.io import read_json, write_json
from caret.scenes import SceneConfig
from caret.shapes import build_catalog

CATALOG = build_catalog(n_train=2, n_val=1, n_test=1)
SCENE = SceneConfig(width=96, height=96, focal=105.0, distractors=1)
SPEC = SplitSpec("train", "train", seed=3, frames_per_scene=4, scene=SCENE)
N = 6


def tree_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and ".cache" not in p.parts)


def assert_same_tree(a: Path, b: Path):
    files = tree_files(a)
    assert files == tree_files(b)
    _, mismatch, errors = filecmp.cmpfiles(a, b, files, shallow=False)
    assert not mismatch and not errors, mismatch or errors


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A small dataset written by one worker in this process."""
    root = tmp_path_factory.mktemp("reference")
    report = generate(root, SPEC, N, catalog=CATALOG, workers=1, progress=False)
    assert report.written == N
    return root


def test_bop_layout(reference):
    scene = reference / "train" / "000000"
    for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
        assert (scene / name).exists()
    assert (reference / "train" / "000001" / "rgb" / "000001.jpg").exists()  # frame 5 = scene 1, image 1
    gt = json.loads((scene / "scene_gt.json").read_text())
    assert sorted(gt, key=int) == ["0", "1", "2", "3"]
    assert {"obj_id", "cam_R_m2c", "cam_t_m2c"} <= set(gt["0"][0])
    info = json.loads((reference / "models" / "models_info.json").read_text())
    assert len(info) == 16 and all(v["diameter"] > 20 for v in info.values())  # millimetres
    bottles = [
        k for k, c in json.loads((reference / "categories.json").read_text()).items() if c["category"] == "bottle"
    ]
    assert all("symmetries_continuous" in info[k] for k in bottles)
    assert (reference / "models" / "obj_000001.ply").stat().st_size > 1000
    camera = json.loads((reference / "camera.json").read_text())
    assert camera["width"] == camera["height"] == 96 and camera["fx"] > 0 and camera["depth_scale"] == 0.1


def test_models_have_vertex_normals(reference):
    """BOP's phong renderer reads per-vertex normals from the PLYs."""
    for ply in sorted((reference / "models").glob("*.ply")):
        header = ply.read_bytes()[:1000].split(b"end_header")[0]
        assert b"property float nx" in header and b"property float nz" in header, ply.name
        mesh = trimesh.load(ply, process=False)
        assert np.allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-3)


def test_bop_toolkit_params(reference):
    params = bop_toolkit_params(reference)
    categories = json.loads((reference / "categories.json").read_text())
    assert params["obj_ids"] == list(range(1, 17)) and params["im_size"] == (96, 96)
    assert params["symmetric_obj_ids"] == sorted(int(k) for k, c in categories.items() if c["category"] == "bottle")
    assert params["scene_ids"] == {"train": [0, 1]}  # 6 frames, 4 per scene folder


def test_gt_info_follows_bop(reference):
    """px_count_valid <= px_count_all, visib <= valid, boxes in BOP's convention, amodal masks beside mask_visib."""
    store = FrameStore(reference, "train")
    scene = reference / "train" / "000000"
    info = json.loads((scene / "scene_gt_info.json").read_text())
    for im, objects in info.items():
        for gt, o in enumerate(objects):
            assert 0 <= o["px_count_visib"] <= o["px_count_valid"] <= o["px_count_all"]
            assert o["visib_fract"] == pytest.approx(o["px_count_visib"] / o["px_count_all"])
            amodal = cv2.imread(str(scene / "mask" / f"{int(im):06d}_{gt:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            visible = store.mask_visib(int(im), gt)
            assert not (visible & ~amodal).any() and amodal.sum() == o["px_count_valid"]  # every pixel has depth here
            if o["px_count_visib"]:
                ys, xs = np.nonzero(visible)
                assert o["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                x, y, w, h = o["bbox_obj"]  # the whole silhouette's box holds the visible one
                bx, by, bw, bh = o["bbox_visib"]
                assert x <= bx and y <= by and x + w >= bx + bw and y + h >= by + bh


def test_same_bytes_whatever_the_number_of_workers(reference, tmp_path):
    generate(tmp_path, SPEC, N, catalog=CATALOG, workers=2, progress=False)
    assert_same_tree(reference, tmp_path)


def test_disjoint_ranges_make_the_same_dataset(reference, tmp_path):
    generate(tmp_path, SPEC, 3, catalog=CATALOG, workers=1, progress=False)
    generate(tmp_path, SPEC, N, catalog=CATALOG, workers=1, start=3, progress=False)
    assert_same_tree(reference, tmp_path)


def test_resume_after_sigkill(reference, tmp_path):
    """Kill a generating process mid-run with SIGKILL, rerun: nothing missing, duplicated or broken."""
    script = (
        "from caret.dataset import generate, SplitSpec; from caret.scenes import SceneConfig; "
        "from caret.shapes import build_catalog; import sys; "
        f"generate(sys.argv[1], SplitSpec('train', 'train', 3, 4, SceneConfig(width=96, height=96, focal=105.0, distractors=1)), "
        f"{N}, catalog=build_catalog(n_train=2, n_val=1, n_test=1), workers=1, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)])
    deadline = time.time() + 120
    while time.time() < deadline and len(list(tmp_path.glob("train/*/frame_gt/*.json"))) < 2:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    written = len(list(tmp_path.glob("train/*/frame_gt/*.json")))
    assert 2 <= written < N, "the kill should land mid-run"
    with pytest.raises(DatasetError, match="unfinished|rerun"):
        FrameStore(tmp_path, "train")  # the killed run never assembled its scenes
    report = generate(tmp_path, SPEC, N, catalog=CATALOG, workers=1, progress=False)
    assert report.written == N - written and report.skipped == written
    assert broken_frames(tmp_path, "train") == []
    assert_same_tree(reference, tmp_path)


def test_other_settings_are_refused(reference, tmp_path):
    import shutil

    shutil.copytree(reference, tmp_path / "d")
    other = SplitSpec("train", "train", seed=4, frames_per_scene=4, scene=SCENE)
    with pytest.raises(DatasetError, match="seed: 3 on disk, 4 asked for"):
        generate(tmp_path / "d", other, N, catalog=CATALOG, workers=1, progress=False)
    with pytest.raises(DatasetError, match="catalog.n_train"):
        generate(
            tmp_path / "d", SPEC, N, catalog=build_catalog(n_train=3, n_val=1, n_test=1), workers=1, progress=False
        )
    with pytest.raises(DatasetError, match="scene.width: 96 on disk, 256 asked for"):
        FrameStore(tmp_path / "d", "train", expect={"scene": {"width": 256}})
    assert len(FrameStore(tmp_path / "d", "train", expect={"scene": {"width": 96}, "seed": 3})) == N  # partial is fine


def test_a_split_written_before_later_scene_fields_still_resumes(reference, tmp_path):
    """Datasets written before ``SceneConfig.physics_hz`` and ``distractor_rolling_friction`` have no such keys: they
    resume with the values they were made with (240 Hz, 0.005) and refuse others, whose frames would differ."""
    import shutil

    shutil.copytree(reference, tmp_path / "d")
    path = tmp_path / "d" / "train" / "split.json"
    record = read_json(path)
    assert record["scene"].pop("physics_hz") == 240
    assert record["scene"].pop("distractor_rolling_friction") == SCENE.distractor_rolling_friction
    write_json(path, record)
    old = SplitSpec.from_json(record)
    assert old.scene.physics_hz == 240 and old.scene.distractor_rolling_friction == 0.005
    assert generate(tmp_path / "d", old, N, catalog=CATALOG, workers=1, progress=False).skipped == N
    faster = SplitSpec(
        "train", "train", seed=3, frames_per_scene=4, scene=dataclasses.replace(old.scene, physics_hz=120)
    )
    with pytest.raises(DatasetError, match="scene.physics_hz: 240 on disk, 120 asked for"):
        generate(tmp_path / "d", faster, N, catalog=CATALOG, workers=1, progress=False)
    with pytest.raises(DatasetError, match="scene.distractor_rolling_friction: 0.005 on disk, 0.02 asked for"):
        generate(tmp_path / "d", SPEC, N, catalog=CATALOG, workers=1, progress=False)


def test_a_rerun_resumes_a_split_made_under_an_earlier_default(reference, tmp_path, capsys):
    """A split written when the distractors' friction was 0.005 (no such key in split.json): ``resumed_scene`` takes
    that value unless the caller chose one, so the same ``generate`` command resumes it; a chosen other value is
    refused, as any other setting that differs."""
    import shutil

    from caret.cli import main

    shutil.copytree(reference, tmp_path / "d")
    path = tmp_path / "d" / "train" / "split.json"
    record = read_json(path)
    del record["scene"]["distractor_rolling_friction"]
    write_json(path, record)
    assert resumed_scene(tmp_path / "d", "train", SCENE).distractor_rolling_friction == 0.005
    assert resumed_scene(tmp_path / "d", "train", SCENE, chosen=["distractor_rolling_friction"]) == SCENE
    assert resumed_scene(tmp_path / "d", "test", SCENE) == SCENE  # no such split: as given
    command = ["generate", "--out", str(tmp_path / "d"), "--split", "train", "--scenes", str(N), "--seed", "3", "--frames-per-scene", "4",
               "--size", "96", "--distractors", "1", "--catalog", "2", "1", "1", "--workers", "1", "--quiet"]  # fmt: skip
    assert main(command) == 0
    assert f"wrote 0 frame(s), {N} already there" in capsys.readouterr().out
    assert read_json(path) == record
    assert main([*command, "--distractor-rolling-friction", "0.02"]) != 0
    assert "scene.distractor_rolling_friction: 0.005 on disk, 0.02 asked for" in capsys.readouterr().err


def test_split_spec_validation():
    with pytest.raises(ValueError, match="plain folder name"):
        SplitSpec("../up", "train", 0)
    with pytest.raises(ValueError, match="instances"):
        SplitSpec("train", "everything", 0)
    with pytest.raises(ValueError, match="frames_per_scene"):
        SplitSpec("train", "train", 0, frames_per_scene=0)


def test_generate_keeps_the_callers_threads_and_others_temporaries(reference, tmp_path):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    fresh = root / "train" / "000000" / "rgb" / ".000009.jpg.abc.tmp"  # another run's file in flight
    stale = root / "train" / "000000" / "rgb" / ".000008.jpg.def.tmp"  # left by a run killed long ago
    fresh.write_bytes(b"x")
    stale.write_bytes(b"x")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    threads = torch.get_num_threads()
    generate(root, SPEC, N, catalog=CATALOG, workers=1, progress=False)
    assert fresh.exists() and not stale.exists()
    assert torch.get_num_threads() == threads


def test_wrong_folder_and_missing_split(reference, tmp_path):
    with pytest.raises(DatasetError, match="not a caret dataset"):
        FrameStore(tmp_path, "train")
    with pytest.raises(DatasetError, match="no split 'val'"):
        FrameStore(reference, "val")


def test_an_object_the_physics_flung_away_is_refused_on_reading(reference, tmp_path):
    """A finite pose 3e93 m from the camera (frames 8516 and 17996 of a 20 000-frame split, written before the
    generator dropped such bodies) names its frame and the way to render it again, instead of training on it."""
    import shutil

    root = tmp_path / "flung"
    shutil.copytree(reference, root)
    path = root / "train" / "000000" / "scene_gt.json"
    gt = json.loads(path.read_text())
    gt["0"][0]["cam_t_m2c"] = [4.7e94, 2.9e95, -3.0e96]  # millimetres, as BOP writes them
    path.write_text(json.dumps(gt))
    with pytest.raises(
        DatasetError, match=r"000000, frame 0: .*lies 3\.01e\+93 m from the camera.*delete this frame's frame_gt"
    ):
        FrameStore(root, "train")


def test_missing_truncated_files_are_named_and_repaired(reference, tmp_path):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    rgb = root / "train" / "000000" / "rgb" / "000002.jpg"
    rgb.write_bytes(rgb.read_bytes()[:-300])  # truncated (a JPEG decoder would return a partial image)
    (root / "train" / "000001" / "segmentation" / "000000.png").unlink()  # missing
    body = root / "train" / "000000" / "rgb" / "000003.jpg"
    damaged = bytearray(body.read_bytes())
    damaged[len(damaged) // 2 : len(damaged) // 2 + 16] = bytes(16)  # a corrupt body of the same length...
    body.write_bytes(bytes(damaged))
    assert cv2.imread(str(body)) is not None  # ...that still decodes: only the recorded checksums find it
    store = FrameStore(root, "train")
    with pytest.raises(DatasetError, match="000002.jpg is missing or unreadable.*--repair"):
        store.rgb(2)
    with pytest.raises(DatasetError, match="segmentation/000000.png"):
        store.instance_mask(4)
    assert broken_frames(root, "train") == [2, 3, 4]
    assert repair(root, "train") == [2, 3, 4]
    ply = root / "models" / "obj_000003.ply"
    ply.write_bytes(ply.read_bytes()[:-500])  # a truncated model, and an edited one
    (root / "models" / "obj_000004.ply").write_bytes((reference / "models" / "obj_000005.ply").read_bytes())
    points = root / "models_points" / "obj_000002.npy"
    np.save(points, np.load(points) * 1.01)  # loads, but is not the model's
    report = generate(root, SPEC, N, catalog=CATALOG, workers=1, progress=False)
    assert sorted(p.relative_to(root) for p in report.models_rewritten) == [
        Path("models/obj_000003.ply"), Path("models/obj_000004.ply"), Path("models_points/obj_000002.npy")]  # fmt: skip
    assert_same_tree(reference, root)
    assert stale_scene_files(root, "train") == []
    scene_gt = root / "train" / "000000" / "scene_gt.json"
    edited = json.loads(scene_gt.read_text())
    edited["1"][0]["cam_t_m2c"][2] += 10.0  # a pose 1 cm off: valid JSON that disagrees with frame_gt/
    scene_gt.write_text(json.dumps(edited))
    (root / "train" / "000001" / "scene_camera.json").unlink()
    assert [p.relative_to(root) for p in stale_scene_files(root, "train")] == [
        Path("train/000000/scene_gt.json"), Path("train/000001/scene_camera.json")]  # fmt: skip
    generate(root, SPEC, N, catalog=CATALOG, workers=1, progress=False)
    assert_same_tree(reference, root)
    scene_gt.write_text(scene_gt.read_text()[:50])
    with pytest.raises(DatasetError, match="truncated.*reassembles"):
        FrameStore(root, "train")


def test_read_back_poses_and_masks_agree(reference):
    """Projected model points of unoccluded objects fall inside their visible box; masks agree."""
    store = FrameStore(reference, "train")
    checked = 0
    for index in range(len(store)):
        K = store.K(index)
        segmentation = store.instance_mask(index)
        for gt, a in enumerate(store.annotations(index)):
            assert np.array_equal(store.mask_visib(index, gt), segmentation == gt)
            if a.visib_fract < 0.9:
                continue
            model = store.models[a.obj_id]
            x = model.points @ a.T_cam_obj[:3, :3].T + a.T_cam_obj[:3, 3]
            uv = x[:, :2] / x[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
            in_image = (uv > -0.5).all(1) & (uv[:, 0] < 95.5) & (uv[:, 1] < 95.5)  # objects may be cut by the border
            bx, by, bw, bh = a.bbox_visib
            inside = (
                (uv[:, 0] > bx - 1.5) & (uv[:, 0] < bx + bw + 1.5) & (uv[:, 1] > by - 1.5) & (uv[:, 1] < by + bh + 1.5)
            )
            assert inside[in_image].mean() > 0.98
            checked += 1
    assert checked >= 3
    depth = store.depth(0)
    assert depth.dtype == np.float32 and 0.2 < depth[depth > 0].mean() < 2.0


def test_pose_dataset_sample(reference):
    ds = PoseDataset(reference, "train")
    s = ds[1]
    assert (
        s["image"].shape == (3, 96, 96)
        and s["image"].dtype == torch.float32
        and 0 <= s["image"].min() <= s["image"].max() <= 1
    )
    assert s["seg"].shape == (128, 128) and s["zmap"].shape == (4, 64, 64) and s["heatmap"].shape == (4, 32, 32)
    assert s["valid"].sum() == 4 and sorted(s["category"].tolist()) == [1, 2, 3, 4]
    assert s["points"].shape[:2] == (4, 1024)
    for j in range(4):  # z-map holds the object's depth on its pixels
        c = s["category"][j] - 1
        if s["zmask"][c].any():
            assert torch.allclose(s["zmap"][c][s["zmask"][c]], s["T_cam_obj"][j, 2, 3])
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["T_cam_obj"].shape == (2, 4, 4, 4)
    bare = PoseDataset(reference, "train", sizes=None)[1]  # for training, which builds its own targets
    assert "heatmap" not in bare and torch.equal(bare["image"], s["image"])


def test_dense_targets_known_answers():
    K = torch.tensor([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]])[None]
    mask = torch.full((1, 64, 64), -1)
    mask[0, 10:20, 30:40] = 0
    mask[0, 40:50, 5:15] = 1
    categories = torch.tensor([[2, 3]])
    origins = torch.tensor([[[0.0, 0.0, 0.5], [-0.2, 0.1, 0.8]]])  # (31.5, 31.5) and (6.5, 44.0)
    t = dense_targets(mask, categories, origins, K, sizes=TargetSizes(seg=64, zmap=64, heatmap=32))
    assert t["seg"][0, 15, 35] == 2 and t["seg"][0, 45, 10] == 3 and t["seg"][0, 0, 0] == 0
    assert t["zmap"][0, 1, 15, 35] == pytest.approx(0.5) and t["zmap"][0, 2, 45, 10] == pytest.approx(0.8)
    assert not t["zmask"][0, 0].any() and t["zmask"][0, 1].sum() == 100
    heat = t["heatmap"][0]
    assert heat[1].max() == 1 and divmod(int(heat[1].argmax()), 32) == (16, 16)  # pixel (31.5+0.5)/2-0.5 = 15.5 -> 16
    assert heat[2].max() == 1 and divmod(int(heat[2].argmax()), 32) == (22, 3)
    assert heat[0].max() == 0 and heat[3].max() == 0
    # an origin that moves (a predicted canonical frame, eq. 4.6-4.7) moves the peak with it
    moved = origins.clone()
    moved[0, 0, 0] = 0.1  # 10 cm right at 0.5 m -> u = 51.5 -> heatmap column 25.5 -> 26
    heat2 = dense_targets(mask, categories, moved, K, sizes=TargetSizes(heatmap=32))["heatmap"][0]
    assert divmod(int(heat2[1].argmax()), 32) == (16, 26)
    # an origin outside the image has no peak
    outside = origins.clone()
    outside[0, 0, 0] = 1.0
    assert dense_targets(mask, categories, outside, K)["heatmap"][0, 1].max() == 0


def test_mixed_dataset(reference):
    stored = PoseDataset(reference, "train")
    all_stored = MixedDataset(stored, 0.0, seed=1)
    assert torch.equal(all_stored[2]["image"], stored[2]["image"])
    all_fresh = MixedDataset(stored, 1.0, seed=1)
    fresh = all_fresh[2]
    assert fresh["image"].shape == stored[2]["image"].shape and not torch.equal(fresh["image"], stored[2]["image"])
    assert torch.equal(MixedDataset(stored, 1.0, seed=1)[2]["image"], fresh["image"])  # reproducible
    all_fresh.set_epoch(1)
    assert not torch.equal(all_fresh[2]["image"], fresh["image"])  # new frames each epoch
    import pickle

    assert pickle.loads(pickle.dumps(all_fresh))._state is None  # can go to spawned DataLoader workers
    half = MixedDataset(stored, 0.5, seed=1)
    share = np.mean([half.is_fresh(i) for i in range(2000)])
    assert 0.45 < share < 0.55


def _stall_once(marker: Path, frame: int):
    """A render_frame_k that hangs the first time it renders ``frame`` (a stalled worker), then behaves."""
    from caret import dataset

    original = dataset.render_frame_k

    def render(state, k):
        if k == frame and not marker.exists():
            marker.write_text("stalled")
            time.sleep(3600)
        return original(state, k)

    return render


def test_a_stalled_worker_is_replaced_and_the_frames_are_the_same(reference, tmp_path, monkeypatch):
    monkeypatch.setattr(
        writer, "render_frame_k", _stall_once(tmp_path / "stalled", frame=2)
    )  # forked workers inherit it
    out = tmp_path / "d"
    report = generate(out, SPEC, N, catalog=CATALOG, workers=2, progress=False, frame_timeout=8)
    assert (tmp_path / "stalled").exists() and report.restarts == 1 and report.written == N
    assert_same_tree(reference, out)


def test_a_dataset_of_the_old_format_reads_but_takes_no_new_frames(reference, tmp_path):
    import shutil

    root = tmp_path / "old"
    shutil.copytree(reference, root)
    record = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps({**record, "format_version": 1}))
    assert len(FrameStore(root, "train")) == N  # version 1 datasets still read
    with pytest.raises(DatasetError, match="format version 1.*new --out folder"):
        generate(root, SPEC, N + 1, catalog=CATALOG, workers=1, progress=False)


def test_frames_that_always_stall_end_with_a_clear_error(tmp_path, monkeypatch):
    def hang(state, k):
        time.sleep(3600)

    monkeypatch.setattr(writer, "render_frame_k", hang)
    with pytest.raises(DatasetError, match=r"frames \[0, 1\] stalled 2 fresh pools.*--workers 1"):
        generate(tmp_path, SPEC, 2, catalog=CATALOG, workers=2, progress=False, frame_timeout=2)
    with pytest.raises(ValueError, match="frame_timeout"):
        generate(tmp_path, SPEC, 2, catalog=CATALOG, workers=2, progress=False, frame_timeout=0)


def test_a_frame_whose_physics_diverges_is_named_in_the_error(tmp_path):
    """A SceneError from the renderer reaches the generate run with the split, the frame and the seed in it."""
    from types import SimpleNamespace

    from caret.dataset import render_frame_k
    from caret.scenes import SceneError

    def diverge(instances, distractors, rng):
        raise SceneError("the physics left an object with a non-finite pose")

    state = SimpleNamespace(spec=SimpleNamespace(seed=7, scene=SceneConfig(per_category=1, distractors=1)),
                            pool={"drill": ["d1"], "bottle": ["b1"]}, distractors=["x"],
                            split_dir=tmp_path / "train", renderer=SimpleNamespace(render=diverge))  # fmt: skip
    with pytest.raises(SceneError, match=r"train, frame 11004 \(seed 7\): the physics"):
        render_frame_k(state, 11004)
