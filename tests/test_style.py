"""The library, the tests and the notebooks pass the linter and are formatted (ruff, configured in pyproject.toml)."""

import importlib.util
import re
import subprocess
import sys

import pytest

from caret.runtime import repo_root


def _ruff(*args: str) -> subprocess.CompletedProcess:
    if importlib.util.find_spec("ruff") is None:
        pytest.fail("ruff is not installed: pip install -r environment.txt")
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args, "--no-cache", "."], cwd=repo_root(), capture_output=True, text=True
    )


def test_lint():
    result = _ruff("check")
    assert result.returncode == 0, f"ruff check found problems (`ruff check --fix .` mends most):\n{result.stdout}"


def test_format():
    result = _ruff("format", "--check")
    assert result.returncode == 0, f"files that `ruff format .` would change:\n{result.stdout}"


def test_readme_layout_table_names_every_module():
    rows = [
        line.split("|")[1]
        for line in (repo_root() / "README.md").read_text().splitlines()
        if line.startswith("| `caret.")
    ]
    table = {name for first_column in rows for name in re.findall(r"`caret\.(\w+)`", first_column)}
    caret = repo_root() / "caret"
    modules = {p.stem for p in caret.glob("*.py") if p.stem not in ("__init__", "__main__")}
    modules |= {p.parent.name for p in caret.glob("*/__init__.py")}  # packages (caret.dataset)
    assert modules <= table, f"README's layout table leaves out {sorted(modules - table)}"
    assert table <= modules, f"README's layout table names modules that do not exist: {sorted(table - modules)}"
