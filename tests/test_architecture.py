"""The house: the move into subpackages changed no behaviour, and the old paths still import.

The digest is of eleven_spheres' recorded p and v (float64, little-endian) with the paper
planner and the qp filter, taken at commit 113b162 (the last commit before the move into
subpackages). A change of behaviour re-pins it only in a commit that says why. Re-pinned
once: the run now goes on past arrival until the leader settles (issue 13 item 1); its
first 14648 rows still carry the digest of 113b162.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from safeform.sim.loop import simulate
from safeform.world import load_scenario

ROOT = Path(__file__).resolve().parents[1]

#: sha256 of p then v, eleven_spheres, commit 113b162 (numba JIT on): the 14648 rows up
#: to the first entry into the goal tolerance, where the run used to stop.
ELEVEN_SPHERES_DIGEST_TO_ARRIVAL = "c58260289ae93c0a1d254fba6748fd0f22ba650cc4266c29b100c46553743997"
ARRIVAL_ROWS = 14648
#: The whole run since stop_at_arrival waits for the leader to settle (issue 13 item 1):
#: the paper planner's leader never settles, so it flies on to t_max = 25 s.
ELEVEN_SPHERES_DIGEST = "ee9fd6c51c496c762803952715663bcffff72b5a4537aff645af9cb4d28aa5fe"


def trajectory_digest(traj, rows: int | None = None) -> str:
    """sha256 over the trajectory's p then v (the first ``rows`` rows) as little-endian float64."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(traj.p[:rows], dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(traj.v[:rows], dtype="<f8").tobytes())
    return h.hexdigest()


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="the digest is of the compiled kernels")
def test_eleven_spheres_is_bit_identical_to_before_the_move():
    r = simulate(load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml"))
    assert r.trajectory.p.shape == (25001, 4, 3)
    assert trajectory_digest(r.trajectory, ARRIVAL_ROWS) == ELEVEN_SPHERES_DIGEST_TO_ARRIVAL
    assert trajectory_digest(r.trajectory) == ELEVEN_SPHERES_DIGEST


@pytest.mark.parametrize("old", sorted(importlib.import_module("safeform._compat").MOVED))
def test_old_module_paths_still_import_with_a_deprecation_warning(old):
    import sys

    from safeform._compat import MOVED

    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert mod is importlib.import_module(MOVED[old])
    assert any(issubclass(w.category, DeprecationWarning) and MOVED[old] in str(w.message) for w in caught)
