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


def test_when_every_solve_fails_the_plan_plays_out_then_brakes_to_rest():
    # one good solve, then failures only (a stub that returns NaN without solving): the
    # command follows the plan for its horizon N h, then brakes to rest at a_max per axis
    # (it used to hold the plan's last velocity for ever)
    sc = _mpc(ROOT / "scenarios" / "eleven_spheres.yaml")
    pl = MPCPlanner()
    pl.reset(sc, np.random.default_rng(0))
    real = pl._solver
    state = {"calls": 0, "out": None}

    class FailAfterFirst:
        def __call__(self, **kw):
            state["calls"] += 1
            if state["out"] is None:
                state["out"] = real(**kw)
                return state["out"]
            return {"x": state["out"]["x"] * np.nan}

        def stats(self):
            return {"success": state["calls"] <= 1}

    pl._solver = FailAfterFirst()
    dt = sc.simulation.dt
    a_max = np.asarray(sc.limits.a_max)
    horizon_steps = int(round(pl.N * pl.h / dt))
    p = sc.p0.copy()
    v = np.zeros((sc.n, 3))
    speeds = []
    for k in range(horizon_steps + 4000):
        out = pl.step(Observation(k=k, t=k * dt, p=p, p_delayed=p, v=v))
        assert np.all(np.abs(out - v) <= a_max * dt * (1 + 1e-9) + 1e-15)
        v = out
        p = p + dt * out
        speeds.append(np.abs(v).max())
    assert pl.solver_failures == pl.solves - 1 > 30
    speeds = np.asarray(speeds)
    at_end = speeds[horizon_steps - 1]
    assert at_end > 0.5  # the plan ended in motion: braking had something to do
    assert np.all(np.diff(speeds[horizon_steps:]) <= 1e-12)  # only slower after the plan's end
    stop = horizon_steps + int(np.ceil(at_end / a_max.min() / dt)) + 1
    assert stop < len(speeds) and np.all(speeds[stop:] == 0.0)  # at rest, within |v| / a_max


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_mpc_runs_every_shipped_scenario_and_the_audit_holds(path):
    sc = _mpc(path, t_max=1.0).with_overrides(filter={"kind": "qp"})
    res = simulate(sc)
    report = audit_trajectory(res.trajectory, sc)
    assert report.passed, report.hard_violations
    assert np.abs(res.trajectory.v).max() > 0.1
