"""The notebooks' prose against what it quotes: measured figures against their results files, settings against presets.

Two conventions make a notebook's markdown checkable:

* a section of a cell (up to its next heading) that quotes measured numbers names its results file in backticks (a ``docs/results/*.json`` written by
  :func:`caret.measured.save_measured`, or an evaluation report such as
  ``data/checkpoints/caret_cpu.evaluation.json``); every number it quotes with a decimal point or a unit must then
  be one of those files' figures or settings, at the precision it is quoted;
* a claim about a preset's setting is written ```field` = value`` and must hold for the notebook's preset (or,
  followed by "in every preset", for all of them).
"""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import pytest

from caret import care, measured, train
from caret.io import read_json
from caret.runtime import repo_root

NOTEBOOKS = sorted((repo_root() / "notebooks").glob("*.ipynb"))

PRESET_OF = {
    "06_care_rotation_only.ipynb": (care.PRESETS["cpu"], care.PRESETS),
    "07_training_caret.ipynb": (train.PRESETS["cpu"], train.PRESETS),
    "08_evaluation.ipynb": (train.PRESETS["cpu"], train.PRESETS),
}
"""The preset each notebook's ```field` = value`` claims are about, and the presets "in every preset" means."""

_CODE_OR_MATH = re.compile(r"\$\$.*?\$\$|\$[^$]*\$|`[^`]*`", re.S)
_QUOTED = re.compile(r"(?<![\w.\-])(\d+(?:\.\d+)?)(?![\w]|\.\d)(\s*(?:%|°|cm|mm|px|degrees|minutes|s\b))?")
_REFERENCE = re.compile(
    r"\b(?:Figs?\.|eq\.|Eq\.|Tables?|sections?|chapter|thesis(?:'s|:)?|notebook|rows?)"
    r"\s*(?:[\d.]+\s*(?:,|and|-|to)?\s*)*$"
)  # a reference, or a number of the thesis's own ("the thesis's 85%", "thesis: 85.0")
_CITED = re.compile(r"`((?:docs/results|data/checkpoints)/[\w./-]+\.json)`")
_CLAIM = re.compile(r"`([A-Za-z_][\w.]*)` = ([^\s,;:)]+)( in every preset)?")


def _markdown(path: Path) -> list[str]:
    """The notebook's markdown, one entry per section (a cell's text up to its next heading)."""
    cells = ["".join(c["source"]) for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "markdown"]
    return [section for text in cells for section in re.split(r"\n(?=#+ )", text)]


def quoted_numbers(markdown: str) -> list[str]:
    """The numbers a markdown text quotes as measurements: with a decimal point or a unit, outside code and maths,
    not a reference to a figure, equation, table or section."""
    text = _CODE_OR_MATH.sub(" ", markdown)
    return [
        m.group(1)
        for m in _QUOTED.finditer(text)
        if ("." in m.group(1) or m.group(2)) and not _REFERENCE.search(text[: m.start()][-40:])
    ]


def _figures_of(path: Path) -> dict[str, float]:
    """The numbers a cited file offers: a results file's figures and settings, a report's per-split means."""
    record = read_json(path)
    if "figures" in record:
        loaded = measured.load_measured(path)
        return {f"{path.name}/{key}": value for key, value in (loaded["figures"] | loaded["settings"]).items()}
    return {
        f"{path.name}/{split}/{key}": value
        for split, report in record["splits"].items()
        for key, value in report["mean"].items()
        if isinstance(value, (int, float))
    }


def _matches(quoted: str, figures: dict[str, float]) -> bool:
    decimals = len(quoted.partition(".")[2])
    return any(f"{value:.{decimals}f}" == quoted for value in figures.values())


def _leaves(config, prefix: str = "") -> dict[str, object]:
    """A config dataclass flattened: ``{"epochs": 66, "model.crop.bins": 512, ...}``."""
    out = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            out |= _leaves(value, f"{prefix}{field.name}.")
        else:
            out[prefix + field.name] = value
    return out


def _claimed_values(name: str, path: Path, config) -> list:
    """The values ```name``` has in ``config`` (a field, or a field of a nested config), else in the notebook's code
    (``name = literal`` at the start of a line)."""
    values = [v for key, v in _leaves(config).items() if key == name or key.endswith("." + name)]
    if values:
        return values
    code = "\n".join("".join(c["source"]) for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code")
    return [
        ast.literal_eval(m.group(1)) for m in re.finditer(rf"^{re.escape(name)} = ([^#\n]+?)\s*(?:#|$)", code, re.M)
    ]


def _equal(value, claimed) -> bool:
    if isinstance(value, (list, tuple)) and isinstance(claimed, (list, tuple)):
        return list(value) == list(claimed)
    return value == claimed


def test_quoted_numbers_are_measurements_only():
    text = (
        "After 15 epochs the median is 20.3° (Fig. 5.1, eq. 4.20) with 67% correct (the thesis's 85%), `x = 2.5` and "
        "$0.75$; 1.5 minutes. As in Fig. 5.1, and 12.2°; arrows 12.5 cm."
    )
    assert quoted_numbers(text) == ["20.3", "67", "1.5", "12.2", "12.5"]


def test_a_number_matches_a_figure_at_its_precision():
    figures = {"a": 19.54, "b": 0.7371}
    assert _matches("19.5", figures) and _matches("0.737", figures) and _matches("20", figures)
    assert not _matches("19.6", figures) and not _matches("0.74", {"b": 0.7349})


@pytest.mark.parametrize(
    "notebook, cited, least",
    [
        ("01_rotation_representations.ipynb", "notebook01.json", 5),
        ("05_translation_from_heatmaps.ipynb", "notebook05.json", 15),
        ("06_care_rotation_only.ipynb", "notebook06.json", 40),
        ("07_training_caret.ipynb", "caret_cpu.evaluation.json", 4),
    ],
)
def test_notebooks_quote_their_results_files(notebook, cited, least):
    """The check is not vacuous: these notebooks' summaries cite their files and quote many numbers from them."""
    sections = [text for text in _markdown(repo_root() / "notebooks" / notebook) if cited in text]
    assert sections, f"{notebook} cites {cited}"
    assert sum(len(quoted_numbers(text)) for text in sections) >= least


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_full_size_results_cite_their_file(path):
    """A notebook's report of its full-size run ("**What we got at full size**") cites the results file it quotes."""
    for text in _markdown(path):
        if "What we got at full size" in text:
            assert _CITED.search(text), f"{path.name}: its full-size results cite no docs/results/*.json"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_quoted_figures_are_in_the_files_they_cite(path):
    for text in _markdown(path):
        cited = _CITED.findall(text)
        if not cited:
            continue
        figures = {}
        for name in cited:
            assert (repo_root() / name).exists(), f"{path.name} cites {name}, which does not exist"
            figures |= _figures_of(repo_root() / name)
        wrong = [q for q in quoted_numbers(text) if not _matches(q, figures)]
        assert not wrong, f"{path.name} quotes {wrong}, which none of {cited} holds: rerun it or fix the prose"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_preset_claims_hold(path):
    claims = [m for text in _markdown(path) for m in _CLAIM.finditer(_strip_math(text))]
    if not claims:
        return
    preset, presets = PRESET_OF[path.name]
    for m in claims:
        name, text, everywhere = m.group(1), m.group(2), m.group(3)
        try:
            claimed = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            claimed = text
        for preset_name, config in presets.items() if everywhere else [("the notebook's", preset)]:
            values = _claimed_values(name, path, config)
            assert values, (
                f"{path.name} claims `{name}` = {text}: neither {preset_name} preset nor the notebook sets it"
            )
            wrong = [v for v in values if not _equal(v, claimed)]
            assert not wrong, f"{path.name} claims `{name}` = {text}, but {preset_name} preset has {wrong}"


def _strip_math(text: str) -> str:
    return re.sub(r"\$\$.*?\$\$|\$[^$]*\$", " ", text, flags=re.S)
