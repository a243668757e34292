"""The suite's own configuration: the slow marker and the hypothesis profile of CI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_SHOW = ("import sys; sys.path.insert(0, 'tests'); import conftest; from hypothesis import settings; "
         "print(settings.default.derandomize, settings.default.database)")


def _settings(env: dict) -> str:
    res = subprocess.run([sys.executable, "-c", _SHOW], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


def test_ci_derandomises_hypothesis():
    import os

    base = {k: v for k, v in os.environ.items() if k not in ("CI", "HYPOTHESIS_PROFILE")}
    assert _settings({**base, "CI": "true"}) == "True None"
    assert _settings(base).startswith("False")


def test_slow_marker_is_registered(pytestconfig):
    assert any(m.startswith("slow:") for m in pytestconfig.getini("markers"))
