"""The committed checkpoint still does what its metadata says, so it cannot go stale silently."""

import json

import pytest

from caret.evaluate import SHIPPED_CHECKPOINT, check_figures
from caret.train import TrainConfig, load_checkpoint


@pytest.fixture(scope="module")
def metadata():
    if not SHIPPED_CHECKPOINT.exists():
        pytest.fail(f"{SHIPPED_CHECKPOINT} is missing: it is committed with the repository (git checkout it)")
    return json.loads(SHIPPED_CHECKPOINT.with_suffix(".json").read_text())


def test_metadata_names_its_origin(metadata):
    state = load_checkpoint(SHIPPED_CHECKPOINT)
    assert state["kind"] == "weights" and json.loads(state["metadata"]) == metadata
    assert metadata["command"].startswith("python -m caret train") and len(metadata["code_version"]) >= 40
    config = TrainConfig.from_json(metadata["config"])
    assert (
        config == TrainConfig.from_json(json.loads(state["config"]))
        and metadata["epoch"] == state["epoch"] == config.epochs
    )
    # the cpu preset's crop branch (a 512-anchor head per category) is most of its 24 MiB of bf16 weights, packed to 18
    assert SHIPPED_CHECKPOINT.stat().st_size < 20 * 10**6, "tracked files stay under 20 MB"


def test_checkpoint_reaches_its_recorded_figures(metadata, tmp_path):
    recorded = metadata["check"]
    found = check_figures(SHIPPED_CHECKPOINT, tmp_path, seed=recorded["seed"], frames=recorded["frames"])
    assert found["n"] == recorded["n"], (
        "the check split has other objects: the generator changed; re-export (docs/results.md)"
    )
    for key in ("adds_auc", "add_auc"):
        assert abs(found[key] - recorded[key]) <= recorded["tolerance"], (
            f"{key} {found[key]:.2f} vs the recorded {recorded[key]:.2f}: the generator, decoding or model changed; "
            "retrain or re-export the checkpoint as docs/results.md says"
        )
