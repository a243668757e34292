"""Which code produced an output: the one place that asks git (or the installed package).

A committed report (bench.md, a reproduction, a sweep's rows) says which revision of
safeform measured it, so that numbers from different code are never mixed silently.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

#: The repository root of this checkout (where ``git`` is asked).
_ROOT = Path(__file__).resolve().parents[2]


def package_version() -> str:
    """The installed safeform package's version, or ``unknown``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("safeform")
    except PackageNotFoundError:
        return "unknown"


def source_revision(dirty_suffix: str = " (with uncommitted changes)") -> str:
    """The short git commit of this checkout, with ``dirty_suffix`` when tracked files
    differ from it; ``unknown`` outside a git checkout (an installed wheel, say)."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=_ROOT, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=_ROOT,
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (rev + (dirty_suffix if dirty else "")) if rev else "unknown"
