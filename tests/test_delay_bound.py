"""The delay check of the protocol that flies: (26)'s linear part, on both sides of its bound.

The closed form is pi/(2 lambda_max(gamma W L)) (``world.validate.delay_bound``). The
simulations fly eleven_spheres' graph and gains without obstacles and without a filter,
from a start 1 m per axis off the slots with alternating signs (the steepest mode of the
graph), at 0.9 x and 1.1 x the bound.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from safeform.analysis.metrics import formation_errors
from safeform.cli import main
from safeform.errors import ScenarioError
from safeform.sim.loop import simulate
from safeform.world import load_scenario
from safeform.world.validate import W_SLOPE_MAX, delay_bound, delay_warning

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"


def _planner(sc, **kw):
    return sc.with_overrides(planner={**kw})


def test_the_closed_form_of_26_on_the_shipped_graph():
    sc = load_scenario(ELEVEN)
    b = delay_bound(sc)
    # followers' rows scaled by gamma W, the leader's by 1 (its (24) feedback has unit gain)
    g = np.array([4 * W_SLOPE_MAX] * 3 + [1.0])
    lam = max(np.linalg.eigvals(np.diag(g) @ sc.laplacian).real)
    assert b.value == pytest.approx(math.pi / (2 * lam), rel=1e-12)
    assert b.value == pytest.approx(0.04013, abs=5e-5)
    assert b.practical and "practical stability" in b.describe()
    assert W_SLOPE_MAX == pytest.approx(max(2 - (1 - 2 * x) * math.exp(-x) for x in np.linspace(0, 5, 50001)), rel=1e-9)
    # protocol (2) keeps the paper's pi/(2 lambda_n); (5) uses beta
    assert delay_bound(_planner(sc, protocol=2)).value == pytest.approx(math.pi / 8)
    assert delay_bound(_planner(sc, protocol=5, beta=2.0, tau=0.01)).formula == "pi/(2 lambda_max(beta L))"


def test_validate_warns_from_0_8_and_refuses_from_1():
    sc = load_scenario(ELEVEN)
    b = delay_bound(sc).value
    assert delay_warning(sc) is None  # tau = 0.01 s = 0.25 x
    warned = _planner(sc, tau=0.033)  # 0.82 x
    line = delay_warning(warned)
    assert line is not None and "\n" not in line and "0.82 x" in line and "planner.tau" in line
    with pytest.raises(ScenarioError) as exc:
        _planner(sc, tau=0.041)
    assert "planner.tau" in str(exc.value) and "not below" in str(exc.value)
    off = _planner(sc, tau=0.05, check_delay_bound=False)
    assert 0.05 > b and "past the delay bound" in delay_warning(off)


def test_validate_command_says_past_the_bound_when_the_check_is_off(tmp_path, capsys):
    text = ELEVEN.read_text().replace("tau: 0.01 ", "tau: 0.05 ")
    text = text.replace("  seed: 0\n", "  seed: 0\n  check_delay_bound: false\n", 1)
    f = tmp_path / "late.yaml"
    f.write_text(text)
    assert main(["validate", str(f)]) == 0
    out, err = capsys.readouterr()
    assert "tau = 0.05 s >= pi/(2 lambda_max(gamma W L)) = 0.04013 s" in out and " < " not in out
    assert len(err.strip().splitlines()) == 1 and "past the delay bound" in err


def _fly(frac: float) -> np.ndarray:
    """Formation errors (T, n) of 6 s without obstacles or filter at tau = frac x the bound."""
    sc0 = load_scenario(ELEVEN)
    b = delay_bound(sc0).value
    agents = [a.model_dump() for a in sc0.agents]
    pL = np.array(agents[sc0.leader]["initial_position"])
    for k, s in zip([0, 1, 2], [1, -1, 1]):
        agents[k]["initial_position"] = (pL + np.array(agents[k]["offset"]) + s * 1.0).tolist()
    tau = round(frac * b / 0.001) * 0.001
    sc = sc0.with_overrides(agents=agents, obstacles=[], filter={"kind": "none"}, limits={"R_C": 100.0},
                            planner={"tau": tau, "check_delay_bound": False},
                            simulation={"t_max": 6.0, "stop_at_arrival": False})
    tr = simulate(sc).trajectory
    return formation_errors(tr)[tr.t >= 5.0]


def test_below_the_bound_the_formation_converges_above_it_does_not():
    below, above = _fly(0.9), _fly(1.1)
    # practical stability: a residual oscillation of a few cm, inside the 0.05 m assembly tolerance
    assert np.isfinite(below).all() and below.max() < 0.05
    # past the bound the 1 m start swings up into an oscillation of metres
    assert not np.isfinite(above).all() or above.max() > 1.0
