"""The nominal-planner contract (planners/base.py), checked on every planner in PLANNERS.

``safeform.testing.check_planner`` (shipped for users' own planners) is in the spirit of
Gymnasium's ``check_env``: it drives a planner with a tiny single-integrator loop
(p += dt * v_nom clipped per axis to v_max, the delayed states read from a history of
tau / dt steps) and checks the interface, the outputs, the determinism and that the
planner never writes into what it is given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planners import PLANNERS, NominalPlanner
from safeform.testing import check_planner, replay
from safeform.world.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {
    "eleven_spheres": ROOT / "scenarios" / "eleven_spheres.yaml",
    "six_formation": ROOT / "scenarios" / "six_formation.yaml",
}


@pytest.fixture(params=sorted(SCENARIOS))
def scenario(request) -> Scenario:
    # a fresh Scenario per test: check_planner makes its cached arrays read-only
    return load_scenario(SCENARIOS[request.param])


#: Planners whose reset is a whole-flight solve (~20 s cold on these scenarios, six of them
#: per check): tests/test_optimal.py runs the same checker on a small world instead.
HEAVY_RESET = {"optimal"}


@pytest.mark.parametrize("planner_name", sorted(set(PLANNERS) - HEAVY_RESET))
def test_planner_contract(planner_name, scenario):
    run = check_planner(PLANNERS[planner_name], scenario)
    # the loop actually moved something (the checker is not vacuous)
    assert np.abs(run.outputs).max() > 0


@pytest.mark.parametrize("planner_name", sorted(n for n, c in PLANNERS.items() if c.perturbs_leader))
def test_seed_changes_only_the_perturbation(planner_name):
    # With v_min huge, (19) triggers on every step: two seeds must then differ, and only
    # in the leader's row.
    sc = load_scenario(SCENARIOS["eleven_spheres"]).with_overrides(planner={"v_min": 1e6})
    cls = PLANNERS[planner_name]
    run = check_planner(cls, sc, seed=3)
    other = replay(cls(), sc, 4, run.observations)
    diff = np.abs(other - run.outputs)
    assert diff[:, sc.leader].max() > 0
    assert diff[:, sc.leader].max() <= 2 * sc.planner.lambda_
    followers = [i for i in range(sc.n) if i != sc.leader]
    assert diff[:, followers].max() == 0


@pytest.mark.parametrize("planner_name", sorted(set(PLANNERS) - HEAVY_RESET))
def test_make_planner_matches_registry(planner_name):
    from planners import make_planner

    sc = load_scenario(SCENARIOS["six_formation"])
    pl = make_planner(sc)
    assert isinstance(pl, PLANNERS[sc.planner.kind])
    pl.reset(sc, np.random.default_rng(0))
    assert isinstance(pl, NominalPlanner)


@pytest.mark.parametrize("planner_name", sorted(PLANNERS))
def test_target_exists_before_reset(planner_name):
    planner = PLANNERS[planner_name]()
    assert hasattr(planner, "target")
    assert isinstance(planner, NominalPlanner)


# ---- the checker itself catches broken planners --------------------------------------------


def _broken(kind: str):
    base = PLANNERS["paper"]

    class Broken(base):
        def reset(self, scenario, rng):
            super().reset(scenario, rng)
            if kind == "writes_scenario":
                self.offsets[1, 0] += 1.0

        def step(self, obs):
            out = super().step(obs)
            if kind == "writes_input":
                obs.p[0, 0] += 0.0
            elif kind == "aliases_input":
                return obs.p
            elif kind == "global_random":
                out[0, 0] += np.random.random() * 1e-9
            elif kind == "seeded_follower_noise":
                out[1] += 1e-6 * self.rng.random(3)
            elif kind == "int_output":
                return out.astype(int)
            elif kind == "nan_output":
                out[0, 0] = np.nan
            elif kind == "bad_shape":
                return out[:, :2]
            return out

    return Broken


@pytest.mark.parametrize(
    "kind",
    ["writes_scenario", "writes_input", "aliases_input", "global_random", "seeded_follower_noise",
     "int_output", "nan_output", "bad_shape"],
)
def test_checker_catches_broken_planners(kind):
    sc = load_scenario(SCENARIOS["six_formation"])
    with pytest.raises((AssertionError, ValueError)):
        check_planner(_broken(kind), sc)
