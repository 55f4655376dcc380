"""Notebooks are committed clean and follow the course's structure (nbmake runs them separately)."""

import json

import pytest

from caret.runtime import repo_root

NOTEBOOKS = sorted((repo_root() / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/ holds no .ipynb files"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_committed_without_outputs(path):
    nb = json.loads(path.read_text())
    dirty = [
        i
        for i, c in enumerate(nb["cells"])
        if c["cell_type"] == "code" and (c.get("outputs") or c.get("execution_count"))
    ]
    assert not dirty, (
        f"{path.name}: cells {dirty} carry outputs; clear them (Kernel > Restart and Clear Outputs) before committing"
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_structure(path):
    nb = json.loads(path.read_text())
    assert nb["metadata"]["kernelspec"]["name"] == "python3", "nbmake needs the python3 kernel"
    assert path.name[:2].isdigit(), "notebooks are numbered: NN_topic.ipynb"
    first = "".join(nb["cells"][0]["source"])
    assert nb["cells"][0]["cell_type"] == "markdown" and first.startswith("# "), "starts with a title"
    code = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    assert "caret.SMOKE" in code, "one parameters cell reads caret.SMOKE"
    text = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "markdown")
    assert "## Summary" in text and "## Exercises" in text


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_an_exercise_has_a_check_cell(path):
    nb = json.loads(path.read_text())
    start = next(
        i for i, c in enumerate(nb["cells"]) if c["cell_type"] == "markdown" and "## Exercises" in "".join(c["source"])
    )
    after = ["".join(c["source"]) for c in nb["cells"][start + 1 :] if c["cell_type"] == "code"]
    assert any("exercises.check_" in code and "return None" in code for code in after), (
        f"{path.name}: after ## Exercises, a cell with a stub answer (return None) and a caret.exercises check"
    )
