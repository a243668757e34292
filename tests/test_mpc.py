"""The casadi MPC planner (planners/mpc.py): its own limits, failures, every shipped scenario.

The contract (reset/step) is checked for every planner in tests/test_planner_contract.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planners import MPCPlanner, Observation
from safeform.analysis.audit import audit_trajectory
from safeform.analysis.metrics import summarize
from safeform.world.scenario import load_scenario
from safeform.sim.loop import simulate

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "scenarios").glob("*.yaml"))


def _mpc(path: Path, **sim):
    sc = load_scenario(path)
    return sc.with_overrides(planner={"kind": "mpc"}, simulation=sim) if sim else sc.with_overrides(planner={"kind": "mpc"})


def test_the_plan_itself_keeps_the_velocity_and_acceleration_boxes():
    # no filter behind it: what the MPC commands is what flies
    sc = _mpc(ROOT / "scenarios" / "eleven_spheres.yaml", t_max=1.5).with_overrides(filter={"kind": "none"})
    tr = simulate(sc).trajectory
    v_max = np.asarray(sc.limits.v_max)
    a_max = np.asarray(sc.limits.a_max)
    assert np.all(np.abs(tr.v) <= v_max + 1e-12)
    dv = np.abs(np.diff(tr.v, axis=0))
    assert np.all(dv <= a_max * sc.simulation.dt * (1 + 1e-9) + 1e-15)
    assert np.abs(tr.v[0]).max() <= a_max.max() * sc.simulation.dt + 1e-15  # starts from rest
    # and it moves: the leader heads for the goal
    L = sc.leader
    g = np.asarray(sc.goal)
    assert np.linalg.norm(tr.p[-1, L] - g) < np.linalg.norm(tr.p[0, L] - g) - 0.5


def test_six_formation_assembles_and_keeps_the_limits():
    sc = _mpc(ROOT / "scenarios" / "six_formation.yaml", t_max=6.0)
    res = simulate(sc)
    summary = summarize(res.trajectory, sc)
    assert summary.assembly_time is not None
    assert audit_trajectory(res.trajectory, sc).passed


def _failing(planner, fail_from: int):
    real = planner._solver
    calls = {"n": 0}

    class Solver:
        def __call__(self, **kw):
            calls["n"] += 1
            if calls["n"] > fail_from:
                out = real(**kw)
                out["x"] = out["x"] * np.nan
                return out
            return real(**kw)

        def stats(self):
            return {"success": calls["n"] <= fail_from}

    planner._solver = Solver()


@pytest.mark.parametrize("fail_from", [0, 1])
def test_solver_failure_plays_on_or_brakes(fail_from):
    sc = _mpc(ROOT / "scenarios" / "eleven_spheres.yaml")
    pl = MPCPlanner()
    pl.reset(sc, np.random.default_rng(0))
    _failing(pl, fail_from)
    dt = sc.simulation.dt
    p = sc.p0.copy()
    v = np.full((sc.n, 3), 0.5) if fail_from == 0 else np.zeros((sc.n, 3))
    a_max = np.asarray(sc.limits.a_max)
    prev = v
    for k in range(600):
        out = pl.step(Observation(k=k, t=k * dt, p=p, p_delayed=p, v=v))
        assert np.all(np.isfinite(out))
        assert np.all(np.abs(out - prev) <= a_max * dt * (1 + 1e-9) + 1e-15)
        prev = v = out
        p = p + dt * out
    assert pl.solver_failures == pl.solves - fail_from > 0
    assert pl.solves == 6   # one try per replanning period (0.1 s), not one per step
    if fail_from == 0:
        # no plan ever: braked to rest at a_max from 0.5 m/s per axis within 0.5 s
        assert np.abs(v).max() <= 1e-12


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_mpc_runs_every_shipped_scenario_and_the_audit_holds(path):
    sc = _mpc(path, t_max=1.0).with_overrides(filter={"kind": "qp"})
    res = simulate(sc)
    report = audit_trajectory(res.trajectory, sc)
    assert report.passed, report.hard_violations
    assert np.abs(res.trajectory.v).max() > 0.1
