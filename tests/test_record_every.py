"""``simulation.record_every``: a thinned record that agrees with the full one, and an
audit that says what it could and could not check between rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from safeform.analysis.audit import audit_trajectory
from safeform.world.scenario import load_scenario
from safeform.sim.loop import simulate
from safeform.sim.trajectory import Trajectory

HEAD_ON = Path(__file__).resolve().parent.parent / "scenarios" / "head_on_swap.yaml"


@pytest.fixture(scope="module")
def runs():
    sc = load_scenario(HEAD_ON).with_overrides(simulation={"t_max": 2.0})
    out = {}
    for kind in ("qp", "none"):
        for k in (1, 10):
            s = sc.with_overrides(filter={"kind": kind}, simulation={"record_every": k})
            out[kind, k] = (s, simulate(s))
    return out


def test_rows_are_every_kth_step_of_the_full_record(runs):
    for kind in ("qp", "none"):
        full = runs[kind, 1][1].trajectory
        thin = runs[kind, 10][1].trajectory
        assert thin.record_every == 10 and full.record_every == 1
        assert thin.T == (full.T - 1) // 10 + 1
        np.testing.assert_allclose(np.diff(thin.t), 10 * full.dt)
        np.testing.assert_array_equal(thin.p, full.p[::10][: thin.T])
        np.testing.assert_array_equal(thin.v, full.v[::10][: thin.T])
        # the filter record of a row aggregates its 10 steps
        for j in range(thin.T):
            seg = slice(10 * j, min(10 * j + 10, full.T))
            assert thin.filter_status[j] == full.filter_status[seg].max()
            assert thin.slack[j] == full.slack[seg].max()
            assert thin.intervention[j] == pytest.approx(full.intervention[seg].max())
        assert runs[kind, 10][1].uncertified_steps == runs[kind, 1][1].uncertified_steps
        assert runs[kind, 10][1].steps == full.T


def test_audit_coverage_note(runs):
    s1, r1 = runs["qp", 1]
    rep1 = audit_trajectory(r1.trajectory, s1)
    assert rep1.coverage["complete"] is True and rep1.to_json()["coverage"]["record_every"] == 1
    assert "Coverage" not in rep1.to_markdown()

    s, r = runs["qp", 10]
    rep = audit_trajectory(r.trajectory, s)
    cov = rep.coverage
    assert cov["complete"] is False and cov["record_every"] == 10
    assert cov["reach_m"] == pytest.approx(np.linalg.norm(s.limits.v_max) * 10 * s.simulation.dt / 2)
    b = cov["between_rows"]["pair_separation"]
    assert b["guaranteed_margin"] == pytest.approx(b["worst_row_margin"] - 2 * cov["reach_m"])
    assert b["certified"] == (b["guaranteed_margin"] >= 0)
    assert rep.passed  # the qp run keeps every limit at the rows
    assert not any("positions do not follow" in i for i in rep.consistency["issues"])
    md = rep.to_markdown()
    assert "## Coverage (record_every > 1)" in md and "Not checked" in md

    # without the filter, the average speed between rows proves a velocity violation
    sn, rn = runs["none", 10]
    repn = audit_trajectory(rn.trajectory, sn)
    assert "velocity" in repn.coverage["proven_violations"] and not repn.passed
    assert repn.coverage["certified_between_rows"] is False


def test_record_every_round_trips_and_old_files_load(runs, tmp_path):
    _, r = runs["qp", 10]
    r.trajectory.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    assert back.record_every == 10 and back.T == r.trajectory.T
    with np.load(tmp_path / "t.npz") as z:
        old = {k: z[k] for k in z.files if k != "record_every"}
    np.savez(tmp_path / "old.npz", **old)
    assert Trajectory.load(tmp_path / "old.npz").record_every == 1


def test_exact_step_counts_are_recorded_and_used(runs, tmp_path):
    from safeform.analysis.metrics import summarize

    s, r = runs["qp", 10]
    tr = r.trajectory
    assert tr.steps == r.steps and tr.step_uncertified == r.uncertified_steps
    assert tr.step_fallbacks == r.fallback_steps
    tr.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    assert (back.steps, back.step_uncertified, back.step_fallbacks) == (tr.steps, tr.step_uncertified,
                                                                        tr.step_fallbacks)
    # a record whose rows aggregate 10 steps: 3 rows flagged, 21 steps uncertified (1 fallback)
    back.filter_status[:] = 0
    back.filter_status[[2, 5]] = 1
    back.filter_status[7] = 2
    back.step_uncertified, back.step_fallbacks = 21, 1
    assert summarize(back, s).uncertified_steps == 21
    rec = audit_trajectory(back, s).filter_record
    assert rec["steps"] == tr.steps and rec["rows"] == tr.T
    assert rec["uncertified_steps"] == 21 and rec["fallback_steps"] == 1 and rec["steps_with_slack"] == 20
    assert rec["status_counts"]["slack"] == 2  # of rows
    # an older file without the counts: counted from its rows
    with np.load(tmp_path / "t.npz") as z:
        old = {k: z[k] for k in z.files if k not in ("steps", "step_uncertified", "step_fallbacks")}
    old["filter_status"] = back.filter_status
    np.savez(tmp_path / "old.npz", **old)
    legacy = Trajectory.load(tmp_path / "old.npz")
    assert legacy.steps == -1 and summarize(legacy, s).uncertified_steps == 3


def _orbit(sc, gap: float, k: int, rows: int = 60):
    """F1 of eleven_spheres on a circle round the first sphere at clearance ``gap`` (m),
    3 m/s, recorded every ``k`` control steps (the others parked far away)."""
    from safeform.world.geometry import ObstacleSet

    obs = ObstacleSet.from_scenario(sc)
    c, R = obs.centers[0], obs.radii[0] + sc.limits.R_S + gap
    dt = sc.simulation.dt
    t = np.arange(rows) * k * dt
    w = 3.0 / R
    p = np.tile(np.array([[100.0, 100.0, 50.0]]) + np.arange(sc.n)[:, None] * 10.0, (rows, 1, 1))
    p[:, 0] = c + R * np.stack([np.cos(w * t), np.sin(w * t), np.zeros(rows)], axis=1)
    v = np.zeros_like(p)
    v[:, 0] = R * w * np.stack([-np.sin(w * t), np.cos(w * t), np.zeros(rows)], axis=1)
    v[:, 0] = np.clip(v[:, 0], -3.0, 3.0)
    return _traj(sc, t, p, v, k)


def _traj(sc, t, p, v, k):
    rows = len(t)
    return Trajectory(t=t, p=p, v=v, v_nom=v.copy(), names=np.asarray(sc.names), leader=sc.leader,
                      offsets=sc.offsets, dt=sc.simulation.dt, filter="qp", filter_status=np.zeros(rows, np.int8),
                      slack=np.zeros(rows), active_rows=np.zeros(rows, np.int32), intervention=np.zeros(rows),
                      solver_iterations=np.zeros(rows, np.int32), solve_time=np.zeros(rows),
                      target=np.zeros((rows, 3)), subgoal_t=np.zeros(0), subgoals=np.zeros((0, 3)), record_every=k)


def test_with_record_every_a_chord_proves_a_violation_only_deeper_than_the_paths_reach():
    """A flight hugging a sphere at 2e-5 m, recorded every 10 steps: the straight segments
    between rows (chords of the arc) cut ~1e-4 m into the keep-out, less than the 0.026 m
    the flown path may lie from them, so nothing is proven: the audit passes, says so, and
    is not certified between rows. A flight whose rows pass 0.05 m inside the keep-out
    between them (a chord deeper than the reach) still fails."""
    from safeform.analysis.audit import audit_trajectory
    from safeform.world.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "eleven_spheres.yaml")
    sc = sc.with_overrides(simulation={"record_every": 10})
    rep = audit_trajectory(_orbit(sc, 2e-5, 10), sc)
    c = rep.constraint("obstacle_clearance")
    b = c.between_samples
    assert c.violating_samples == 0 and b["steps_violating"] == 0 and b["chord_steps_entering"] > 0
    reach = float(np.linalg.norm(sc.limits.v_max)) * 10 * sc.simulation.dt / 2
    assert -reach < b["worst_margin"] < 0 and c.ok and "obstacle_clearance" not in rep.hard_violations
    assert rep.coverage["between_rows"]["obstacle_clearance"]["certified"] is False
    assert "no violation is proven" in rep.to_markdown()
    # a chord deeper than the reach: rows 0.01 s apart on either side of the sphere (a record
    # no flight within v_max makes, so the average speed proves a violation too)
    from safeform.world.geometry import ObstacleSet

    o = ObstacleSet.from_scenario(sc)
    side = (o.radii[0] + sc.limits.R_S + 0.05) * np.array([1.0, 0.0, 0.0])
    orb = _orbit(sc, 0.05, 10, rows=6)
    orb.p[:, 0] = o.centers[0] + side * np.array([1, -1, 1, -1, 1, -1])[:, None]
    orb.v[:] = 0.0
    rep_deep = audit_trajectory(orb, sc)
    assert rep_deep.constraint("obstacle_clearance").violating_samples == 0
    assert "obstacle_clearance" in rep_deep.hard_violations and "chord_note" not in \
        rep_deep.constraint("obstacle_clearance").between_samples
