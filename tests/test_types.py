"""The type check that backs ``py.typed``: mypy on safeform and planners, as configured in
pyproject.toml (``[tool.mypy]``; the modules not yet clean are listed there)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mypy(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mypy", *args], cwd=cwd, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_mypy_passes():
    res = _mypy()
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "Success" in res.stdout


@pytest.mark.slow
def test_mypy_finds_a_type_error(tmp_path):
    """The same configuration fails on a wrong type in a module that must be clean."""
    bad = tmp_path / "bad.py"
    bad.write_text("from safeform.errors import ScenarioError\n\nx: int = ScenarioError('f', 'm')\n", encoding="utf-8")
    res = _mypy("--config-file", str(ROOT / "pyproject.toml"), str(bad))
    assert res.returncode == 1 and "Incompatible types in assignment" in res.stdout, res.stdout
