"""caret.evaluate: oracle outputs decode to the true poses, the summaries' known answers, the CLI end to end."""

import dataclasses
import json
import math

import pytest
import torch
import torch.nn.functional as F

from caret.cli import main
from caret.dataset import PoseDataset, SplitSpec, TargetSizes, dense_targets, generate
from caret.errors import CaretError
from caret.evaluate import ROTATION_BINS, evaluate, format_report, predict, rows_from_outputs, summarise
from caret.geometry import invert_transform, make_transform, translation_of
from caret.rotations import random_rotations
from caret.scenes import SceneConfig
from caret.shapes import CATEGORIES, build_catalog
from caret.train import PRESETS, CheckpointError, category_slots, gather_slots, train

N = len(CATEGORIES)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate_data")
    spec = SplitSpec(
        "test_known",
        "train",
        seed=7,
        frames_per_scene=100,
        scene=SceneConfig(width=128, height=128, focal=140.0, distractors=0),
    )
    generate(root, spec, 4, catalog=build_catalog(n_train=2, n_val=1, n_test=1), workers=1, progress=False)
    return root


def _batch(root):
    data = PoseDataset(root, "test_known", sizes=None)
    return torch.utils.data.default_collate([data[i] for i in range(len(data))])


def _oracle_outputs(batch, T_canon_obj):
    """Network outputs made from the ground truth, for a given canonical transform per (frame, category)."""
    index, _ = category_slots(batch["category"], N)
    T_cam_obj = gather_slots(batch["T_cam_obj"], index).double()
    T_cam_canon = T_cam_obj @ invert_transform(T_canon_obj)
    origins = translation_of(batch["T_cam_obj"]).double().clone()
    origins.scatter_(1, index[..., None].expand(-1, -1, 3), translation_of(T_cam_canon))
    H = batch["image"].shape[-1]
    targets = dense_targets(
        batch["instance_mask"].long(),
        batch["category"],
        origins,
        batch["K"].double(),
        num_categories=N,
        sizes=TargetSizes(H // 2, H // 4, H // 8),
    )
    return {
        "seg_logits": F.one_hot(targets["seg"], N + 1).permute(0, 3, 1, 2).float() * 10,
        "zmap": targets["zmap"].float(),
        "heatmap_logits": targets["heatmap"].float() * 20 - 10,
        "T_canon_obj": T_canon_obj.float(),
        "R_cam_canon": T_cam_canon[..., :3, :3].float(),
    }


def test_oracle_outputs_give_the_true_poses(data):
    batch = _batch(data)
    B = batch["image"].shape[0]
    generator = torch.Generator().manual_seed(0)
    # a known canonical transform per (frame, category): a rotation and a 2 cm shift of the origin
    T_canon_obj = make_transform(
        random_rotations(B * N, generator=generator, dtype=torch.float64).reshape(B, N, 3, 3),
        torch.full((B, N, 3), 0.02, dtype=torch.float64),
    )
    rows = rows_from_outputs(_oracle_outputs(batch, T_canon_obj), batch, N)
    assert len(rows["category"]) == int(category_slots(batch["category"], N)[1].sum()) > 0
    # rotation and the substituted translation are exact
    assert rows["rotation_error"].max() < 0.01
    assert torch.allclose(rows["T_est_gt_t"], rows["T_gt"], atol=1e-5)
    assert rows["adds_gt_t"].max() < 1e-5 and rows["add_gt_t"].max() < 1e-5
    # the heatmap peak is within its cell (8 px on 128 px with a 16-cell map) of the projected canonical origin
    visible = rows["visib_fract"] > 0.3
    inside = ((rows["true_pixel"] > 0) & (rows["true_pixel"] < 127)).all(-1)
    pixel_error = (rows["pixel"] - rows["true_pixel"]).norm(dim=-1)
    assert pixel_error[visible & inside].max() <= 8 * math.sqrt(2) / 2 + 1, pixel_error
    report = summarise(rows)
    assert report["all"]["gt_translation"]["adds_auc"] > 99.9
    assert sum(report["all"]["rotation_histogram"]) == len(rows["category"])


def test_summaries_known_answers():
    n = 10
    eye = torch.eye(4, dtype=torch.float64).expand(n, 4, 4)
    rows = {
        "category": torch.tensor([1] * 5 + [2] * 5),
        "symmetric": torch.tensor([False] * 5 + [True] * 5),
        "diameter": torch.full((n,), 0.2, dtype=torch.float64),
        "found": torch.ones(n, dtype=torch.bool),
        # category 1: every ADD 1 cm (below 0.1 d = 2 cm); category 2: ADD 5 cm but ADD-S 1 cm. With n = 5, VOCap's
        # step rule gives AUC = 100 * (d * 1/5 + (0.1 - d) * 1) / 0.1: 92 for d = 1 cm, 60 for d = 5 cm
        "add": torch.tensor([0.01] * 5 + [0.05] * 5, dtype=torch.float64),
        "adds": torch.full((n,), 0.01, dtype=torch.float64),
        "add_gt_t": torch.zeros(n, dtype=torch.float64),
        "adds_gt_t": torch.zeros(n, dtype=torch.float64),
        "rotation_error": torch.tensor([5.0] * 5 + [175.0] * 5, dtype=torch.float64),
        "axis_error": torch.tensor([4.0] * 5 + [2.0] * 5, dtype=torch.float64),  # a bottle turned about its axis
        "translation_error": torch.full((n,), 0.03, dtype=torch.float64),
        "pixel": torch.zeros(n, 2, dtype=torch.float64),
        "true_pixel": torch.tensor([[3.0, 4.0]] * n, dtype=torch.float64),  # 5 px off
        "T_est": eye,
    }
    report = summarise(rows)
    drill, bottle = report["categories"]["drill"], report["categories"]["bottle"]
    assert drill["n"] == bottle["n"] == 5
    assert drill["add_auc"] == pytest.approx(92.0) and bottle["add_auc"] == pytest.approx(60.0)
    assert drill["accuracy_0.1d"] == 1.0 and bottle["accuracy_0.1d"] == 1.0  # ADD-S for the symmetric category
    assert drill["flips_over_150deg"] == 0.0 and bottle["flips_over_150deg"] == 1.0
    assert bottle["rotation_histogram"][-1] == 5 and len(bottle["rotation_histogram"]) == len(ROTATION_BINS) - 1
    assert drill["median_translation_cm"] == pytest.approx(3.0) and drill["median_pixel_error"] == pytest.approx(5.0)
    assert bottle["median_axis_deg"] == pytest.approx(2.0) and bottle["median_rotation_deg"] == pytest.approx(175.0)
    assert drill["pixel_accuracy"][4] == 0.0 and drill["pixel_accuracy"][5] == 1.0
    assert report["mean"]["add_auc"] == pytest.approx(76.0)
    assert set(report["categories"]) == {"drill", "bottle"}  # absent categories are left out, not reported as 0


def test_evaluate_checkpoint_and_cli(data, tmp_path, capsys):
    config = dataclasses.replace(PRESETS["smoke"], epochs=1, frames_per_epoch=4, camera_noise=False)
    train(data, tmp_path / "run", config, split="test_known", progress=False)
    checkpoint = tmp_path / "run" / "last.pt"
    report = evaluate(checkpoint, data, ["test_known"])
    split = report["splits"]["test_known"]
    assert split["frames"] == 4 and report["epoch"] == 1
    assert split["all"]["n"] == sum(c["n"] for c in split["categories"].values()) > 0
    table = format_report(report)
    assert "test_known" in table and all(name in table for name in split["categories"])
    # the rows do not depend on the batch size
    from caret.evaluate import load_model

    model, _, _ = load_model(checkpoint, torch.device("cpu"))
    data_split = PoseDataset(data, "test_known", sizes=None)
    a = predict(model, data_split, num_points=config.num_points, batch_size=1)
    b = predict(model, data_split, num_points=config.num_points, batch_size=4)
    assert torch.allclose(a["adds"], b["adds"], atol=1e-5) and torch.equal(a["frame"], b["frame"])
    assert (a["axis_error"] <= a["rotation_error"] + 1e-6).all()  # an axis turns by at most the rotation's angle

    out = tmp_path / "report.json"
    figures = tmp_path / "figures"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(checkpoint),
                "--data",
                str(data),
                "--splits",
                "test_known",
                "--out",
                str(out),
                "--quiet",
                "--figures",
                str(figures),
                "--figure-prefix",
                "m_",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in figures.iterdir()) == [
        "m_pixel_accuracy.png",
        "m_rotation_errors.png",
        "m_training_log.png",
    ]
    stored = json.loads(out.read_text())
    assert stored["splits"]["test_known"]["all"]["n"] == split["all"]["n"]
    stored["splits"]["test_known"]["all"]["median_axis_deg"] = None  # strict JSON's NaN
    assert "nan" in format_report(stored)
    assert "ADD-S AUC" in capsys.readouterr().out
    assert main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt"), "--data", str(data), "--quiet"]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert (
        main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--splits", "nosuchsplit", "--quiet"])
        == 1
    )


def test_exported_weights(data, tmp_path):
    config = dataclasses.replace(PRESETS["smoke"], epochs=1, frames_per_epoch=4, camera_noise=False)
    train(data, tmp_path / "run", config, split="test_known", progress=False)
    shipped = tmp_path / "shipped" / "model.pt"
    assert (
        main(
            [
                "export",
                "--checkpoint",
                str(tmp_path / "run" / "last.pt"),
                "--out",
                str(shipped),
                "--command-line",
                "python -m caret train",
            ]
        )
        == 0
    )
    meta = json.loads(shipped.with_suffix(".json").read_text())
    assert meta["command"] == "python -m caret train" and meta["epoch"] == 1 and meta["config"]["seed"] == config.seed
    assert shipped.stat().st_size < 0.6 * (tmp_path / "run" / "last.pt").stat().st_size  # no optimizer, bf16
    from caret.evaluate import load_model

    full, _, _ = load_model(tmp_path / "run" / "last.pt", torch.device("cpu"))
    small, _, _ = load_model(shipped, torch.device("cpu"))
    a, b = full.state_dict(), small.state_dict()
    assert all(b[k].dtype == a[k].dtype and torch.allclose(a[k], b[k], rtol=1e-2, atol=1e-3) for k in a)
    # a weights file cannot be resumed
    (tmp_path / "again").mkdir()
    (tmp_path / "again" / "last.pt").write_bytes(shipped.read_bytes())
    with pytest.raises(CheckpointError, match="cannot be resumed"):
        train(data, tmp_path / "again", config, split="test_known", progress=False, resume=True)


def test_overlay_predictions_marks_the_projected_points():
    import numpy as np
    from matplotlib.colors import to_rgb

    from caret.viz import CATEGORY_COLOURS, overlay_predictions

    rgb = np.zeros((64, 64, 3), np.uint8)
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    T = np.eye(4)[None].copy()
    T[0, :3, 3] = [0.0, 0.0, 0.5]
    points = np.array([[[0.1, 0.0, 0.0], [0.0, -0.1, 0.0]]])  # project to (42, 32) and (32, 22)
    out = overlay_predictions(rgb, K, T, points, ["bottle"])
    colour = np.array([int(255 * c) for c in to_rgb(CATEGORY_COLOURS["bottle"])])
    assert (out[32, 42] == colour).all() and (out[22, 32] == colour).all()
    assert rgb.sum() == 0  # the input is not drawn on
    assert out[5, 5].sum() == 0  # far from the object, nothing is drawn


def test_comparison_table_places_ours_beside_the_thesis():
    from caret.evaluate import THESIS_AUC, comparison_table

    categories = {c: {"adds_auc": 10.0 + k, "add_auc": 1.0} for k, c in enumerate(CATEGORIES)}
    report = {"splits": {"test": {"categories": categories, "mean": {"adds_auc": 11.5, "add_auc": 1.0}}}}
    table = comparison_table({"baseline": report}, "test").splitlines()
    drill = next(line for line in table if line.startswith("drill"))
    assert drill.split()[1:4] == ["-", "/", f"{THESIS_AUC['test']['adds']['drill'][0]:.1f}"]  # no beta 0.5 report
    assert drill.split()[-3:] == ["10.0", "/", f"{THESIS_AUC['test']['adds']['drill'][2]:.1f}"]
    assert table[-1].split()[-3] == "11.5"


def test_inference_settings_change_how_a_trained_network_is_read(data, tmp_path, capsys):
    """``evaluate --set`` and ``export --set`` take the fields that do not change the weights (heat_naming,
    foreground_opening, split_merged, refine_masks where the network has a mask head), and
    refuse the others; a checkpoint of another caret version is a clear error."""
    from caret.cli.common import INFERENCE_FIELDS as CLI_INFERENCE_FIELDS
    from caret.crop_rotation import CropRotationConfig
    from caret.evaluate import load_model
    from caret.train import INFERENCE_FIELDS, inference_override, load_checkpoint

    assert CLI_INFERENCE_FIELDS == INFERENCE_FIELDS
    model = dataclasses.replace(PRESETS["smoke"].model, rotation_input="crop", translation_input="crop", segmentation="foreground",
                                crop=CropRotationConfig(crop_size=32, width=8, hidden=32))  # fmt: skip
    config = dataclasses.replace(
        PRESETS["smoke"], model=model, rotation_loss="diameter", epochs=1, frames_per_epoch=4, camera_noise=False
    )
    train(data, tmp_path / "run", config, split="test_known", progress=False)
    checkpoint = tmp_path / "run" / "last.pt"
    assert load_model(checkpoint, torch.device("cpu"))[0].config.heat_naming == 0.0
    assert load_model(checkpoint, torch.device("cpu"), ["model.heat_naming=2"])[0].config.heat_naming == 2.0
    load_checkpoint(checkpoint, inference_override(config, "model.heat_naming=2"))  # a run resumes with another readout
    predicted = dataclasses.replace(config, crop_masks="predicted")  # unless training reads its own outputs
    state = torch.load(checkpoint, weights_only=True)
    state["config"] = json.dumps(predicted.to_json())
    torch.save(state, tmp_path / "predicted.pt")
    load_checkpoint(tmp_path / "predicted.pt", predicted)
    with pytest.raises(CheckpointError, match=r"differs in \['model.heat_naming'\]"):
        load_checkpoint(tmp_path / "predicted.pt", inference_override(predicted, "model.heat_naming=2"))
    matched = dataclasses.replace(config, crop_masks="matched")  # its crops are cut at its own candidates
    state["config"] = json.dumps(matched.to_json())
    torch.save(state, tmp_path / "matched.pt")
    load_checkpoint(
        tmp_path / "matched.pt", inference_override(matched, "model.heat_naming=2")
    )  # the naming it does not read
    with pytest.raises(CheckpointError, match=r"differs in \['model.foreground_opening'\]"):
        load_checkpoint(tmp_path / "matched.pt", inference_override(matched, "model.foreground_opening=5"))
    load_checkpoint(checkpoint, inference_override(config, "model.foreground_opening=5"))  # true-mask crops only
    named = dataclasses.replace(
        config, naming_epochs=1, model=dataclasses.replace(model, crop=dataclasses.replace(model.crop, namer=True))
    )
    state["config"] = json.dumps(named.to_json())  # true-mask crops, but naming epochs on its own candidates
    torch.save(state, tmp_path / "named.pt")
    with pytest.raises(CheckpointError, match=r"differs in \['model.foreground_opening'\]"):
        load_checkpoint(tmp_path / "named.pt", inference_override(named, "model.foreground_opening=5"))
    assert load_model(checkpoint, torch.device("cpu"), ["model.foreground_opening=5"])[0].config.foreground_opening == 5
    load_checkpoint(
        tmp_path / "matched.pt", inference_override(matched, "model.split_merged=true")
    )  # it names no objects
    with pytest.raises(CheckpointError, match=r"differs in \['model.split_merged'\]"):
        load_checkpoint(tmp_path / "predicted.pt", inference_override(predicted, "model.split_merged=true"))
    assert load_model(checkpoint, torch.device("cpu"), ["model.split_merged=true"])[0].config.split_merged
    with pytest.raises(CaretError, match="expected bool"):
        inference_override(config, "model.split_merged=1")
    with pytest.raises(CaretError, match="train-branches --mask-head"):  # refine_masks reads a head this network lacks
        inference_override(config, "model.refine_masks=true")
    with pytest.raises(CaretError, match="expected bool"):
        inference_override(config, "model.refine_masks=1")
    for setting in ("model.heat_naming=2", "model.foreground_opening=5", "model.split_merged=true"):
        with pytest.raises(CaretError, match="foreground models only"):
            inference_override(PRESETS["smoke"], setting)
    assert inference_override(config, "model.foreground_opening=5").model.foreground_opening == 5
    with pytest.raises(CaretError, match="foreground_opening is the odd side"):
        inference_override(config, "model.foreground_opening=4")
    with pytest.raises(CaretError, match="expected float"):  # a bad value is named first, whatever the model
        inference_override(PRESETS["smoke"], 'model.heat_naming="abc"')
    report = tmp_path / "report.json"
    args = [
        "evaluate",
        "--checkpoint",
        str(checkpoint),
        "--data",
        str(data),
        "--splits",
        "test_known",
        "--quiet",
        "--out",
        str(report),
    ]
    assert main([*args, "--set", "model.heat_naming=2"]) == 0
    assert json.loads(report.read_text())["config"]["model"]["heat_naming"] == 2.0
    capsys.readouterr()
    assert main([*args, "--set", "model.width=8"]) == 1
    assert "fixed by its weights" in capsys.readouterr().err
    assert main([*args, "--set", "heat_naming=2"]) == 1  # not a field at all (it is model.heat_naming)
    assert "has no field 'heat_naming'" in capsys.readouterr().err
    shipped = tmp_path / "shipped" / "model.pt"
    export = ["export", "--checkpoint", str(checkpoint), "--out", str(shipped), "--no-check"]
    assert main([*export, "--set", "model.width=8"]) == 1 and not shipped.exists()
    assert "fixed by its weights" in capsys.readouterr().err
    assert main([*export, "--set", "model.heat_naming=1.5"]) == 0
    assert json.loads(shipped.with_suffix(".json").read_text())["config"]["model"]["heat_naming"] == 1.5
    exported, _, _ = load_model(shipped, torch.device("cpu"))
    assert exported.config.heat_naming == 1.5
    # a config field this version does not know
    state = torch.load(checkpoint, weights_only=True)
    record = json.loads(state["config"])
    record["model"]["from_the_future"] = 1
    state["config"] = json.dumps(record)
    torch.save(state, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="another version of caret"):
        load_model(tmp_path / "future.pt", torch.device("cpu"))
    capsys.readouterr()
    assert (
        main(
            [
                "export",
                "--checkpoint",
                str(tmp_path / "future.pt"),
                "--out",
                str(tmp_path / "f" / "m.pt"),
                "--no-check",
                "--set",
                "model.heat_naming=1",
            ]
        )
        == 1
    )
    assert "another version of caret" in capsys.readouterr().err
