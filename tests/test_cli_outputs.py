"""Outputs that cannot be written are bad input: one line naming the path, exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from safeform.cli import main

ROOT = Path(__file__).resolve().parents[1]
SIX = str(ROOT / "scenarios" / "six_formation.yaml")
SMOKE = str(ROOT / "scenarios" / "sweeps" / "smoke.yaml")


@pytest.mark.parametrize("argv", [
    ["plan", SIX, "--quiet", "--out"],
    ["compare", SIX, "--variants", "paper", "--t-max", "0.1", "--out"],
    ["reproduce", SIX, "--variants", "paper", "--t-max", "0.1", "--out"],
    ["generate", "spheres", "--seed", "1", "-o"],
    ["sweep", SMOKE, "--quiet", "--out"],
], ids=["plan", "compare", "reproduce", "generate", "sweep"])
def test_unwritable_output_is_exit_2_naming_the_path(tmp_path, capsys, argv):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    target = blocker / "out"  # a path below a regular file cannot be created
    assert main(argv + [str(target)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(blocker) in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]
