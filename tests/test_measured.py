"""caret.measured: a results file round-trips, rejects what is not a flat dict of numbers, and compares runs."""

import json

import numpy as np
import pytest
import torch

from caret import measured


def test_a_results_file_round_trips(tmp_path):
    path = tmp_path / "results" / "run.json"
    measured.save_measured(path, {"a/median_deg": 19.54, "n": 3}, command="make it", settings={"epochs": 15})
    record = measured.load_measured(path)
    assert record["figures"] == {"a/median_deg": 19.54, "n": 3.0}
    assert record["settings"] == {"epochs": 15.0}
    assert record["command"] == "make it" and "cores" in record["machine"]
    assert not list(path.parent.glob("*.tmp*")), "the write leaves no temporary file"


@pytest.mark.parametrize("value", [float("nan"), float("inf"), "12", True, [1.0], None])
def test_a_figure_must_be_a_finite_number(tmp_path, value):
    path = tmp_path / "run.json"
    with pytest.raises(ValueError, match="'x'"):
        measured.save_measured(path, {"x": value}, command="c", settings={})
    assert not path.exists(), "nothing is written when a figure is wrong"


def test_a_truncated_or_foreign_file_says_what_to_do(tmp_path):
    path = tmp_path / "run.json"
    measured.save_measured(path, {"x": 1.0}, command="c", settings={})
    path.write_text(path.read_text()[:20])
    with pytest.raises(ValueError, match="regenerate"):
        measured.load_measured(path)
    path.write_text(json.dumps({"splits": {}}))
    with pytest.raises(ValueError, match="no format, command, settings, figures"):
        measured.load_measured(path)
    path.write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match="not a JSON object"):
        measured.load_measured(path)
    path.write_text(json.dumps({"format": 99, "command": "c", "settings": {}, "figures": {}}))
    with pytest.raises(ValueError, match="format 99"):
        measured.load_measured(path)


def test_compare_sets_both_runs_side_by_side():
    table = measured.compare_measured({"a": 1.23456, "new": 2.0}, {"a": 1.2, "old": 5.0}).splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in table[1:]}
    assert rows == {"a": ["1.2", "1.23"], "old": ["5", "-"], "new": ["-", "2"]}


def test_a_notebook_writes_its_results_file_then_reads_it(tmp_path, monkeypatch):
    monkeypatch.setattr(measured, "results_dir", lambda: tmp_path)
    with pytest.raises(FileNotFoundError):  # no file yet and not asked to write one
        measured.notebook_results("09_new.ipynb", {"a": 1.0}, settings={}, write=False)
    text = measured.notebook_results("09_new.ipynb", {"a": 1.0}, settings={"epochs": 3}, write=True, note="seed 0")
    record = measured.load_measured(tmp_path / "notebook09.json")
    assert record["command"] == measured.notebook_command("09_new.ipynb") and "notebooks/09_new.ipynb" in text
    rerun = measured.notebook_results("09_new.ipynb", {"a": 2.0}, settings={}, write=False).splitlines()
    assert rerun[-1].split() == ["a", "1", "2"] and "seed 0" in rerun[1]
    with pytest.raises(ValueError, match="'x'"):  # a bad figure is found in every run, not only when writing
        measured.notebook_results("09_new.ipynb", {"x": torch.tensor(1.0)}, settings={}, write=False)
    numpy_figures = {"a": np.float32(1.5), "b": np.int64(3), "c": float("nan")}  # NaN: a tiny run's, not written
    assert "1.5" in measured.notebook_results("09_new.ipynb", numpy_figures, settings={}, write=False)
