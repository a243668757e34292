"""The one per-sample limit checker (safeform.analysis.limits) and its consumers.

The summary, the figures, the playback and the audit's per-sample pass all read
``limits_of``; on crafted trajectories that break every hard limit they must agree with
each other and with a dense brute force over every (row, agent, obstacle) and pair.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import safeform.analysis.limits as limits_mod
from safeform.analysis import metrics
from safeform.analysis.audit import audit_trajectory
from safeform.analysis.limits import REL_TOL, check_limits, limits_of
from safeform.analysis.metrics import summarize
from safeform.world.geometry import SPHERE, ObstacleSet
from safeform.world.scenario import load_scenario
from safeform.sim.trajectory import Trajectory

from crafted import make_traj, violate_everything

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ["eleven_spheres", "box_corridor", "cylinder_forest", "mesh_obstacle", "six_formation"]


def _bad_traj(name: str, T: int = 300):
    sc = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
    return violate_everything(make_traj(sc, T=T), sc), sc


def _brute(traj: Trajectory, sc):
    """Dense reference: clearances (T, n, K), pair distances (T, P), pairs."""
    obs = ObstacleSet.from_scenario(sc)
    cl = metrics.obstacle_clearances(traj, obs, sc.limits.R_S) if len(obs) else np.zeros((traj.T, traj.n, 0))
    pd, pairs = metrics.pair_distances(traj)
    return obs, cl, pd, np.array(pairs)


def test_the_distance_only_closed_forms_match_surface_distance():
    """ObstacleSet.signed_distance and signed_distance_rows (what the checker measures
    with) against surface_distance, inside, outside and on every face, edge and cap."""
    rng = np.random.default_rng(7)
    for name in ("box_corridor", "cylinder_forest", "eleven_spheres", "mesh_obstacle"):
        obs = ObstacleSet.from_scenario(load_scenario(ROOT / "scenarios" / f"{name}.yaml"))
        K = len(obs)
        ks = rng.integers(0, K, 400)
        # points around each obstacle: inside, near the surface and far out
        P = obs.centers[ks] + rng.normal(size=(400, 3)) * obs.radii[ks, None] * rng.choice([0.3, 1.0, 2.0], (400, 1))
        ref = obs.surface_distance(P, ks)[0]
        np.testing.assert_allclose(obs.signed_distance(P, ks), ref, rtol=0, atol=1e-12)
        rows = obs.centers[ks][None] + rng.normal(size=(3, 400, 3))
        grid = obs.signed_distance_rows(rows, ks)
        for r in range(3):
            np.testing.assert_allclose(grid[r], obs.surface_distance(rows[r], ks)[0], rtol=0, atol=1e-12)
        assert (ref < 0).any() and (ref > 0).any()


@pytest.mark.parametrize("name", SCENARIOS)
def test_checker_matches_a_dense_brute_force(name):
    traj, sc = _bad_traj(name)
    chk = check_limits(traj, sc)
    obs, cl, pd, pairs = _brute(traj, sc)
    R_S, R_C = sc.limits.R_S, sc.limits.R_C
    # obstacles: the nearest clearance per sample, every violating sample, each obstacle's worst
    if len(obs):
        # the checker measures boxes and cylinders by the distance-only closed forms
        # (ObstacleSet.signed_distance), the reference by surface_distance: equal to rounding
        np.testing.assert_allclose(chk.obstacle_margin, cl.min(axis=2), rtol=0, atol=1e-12)
        bad = cl < -REL_TOL * R_S
        assert bad.any()
        got = set(zip(chk.obstacles.rows.tolist(), chk.obstacles.a.tolist(), chk.obstacles.b.tolist()))
        assert got == set(zip(*(x.tolist() for x in np.nonzero(bad))))
        np.testing.assert_array_equal(chk.obstacle_rows_bad, bad.any(axis=1))
        np.testing.assert_allclose(chk.obstacle_worst, cl.min(axis=(0, 1)), rtol=0, atol=1e-12)
        sph = obs.kind == SPHERE
        if sph.any():
            assert chk.min_sphere_centre_distance == float(metrics.centre_distances(traj, obs)[:, :, sph].min())
    # pairs: nearest and farthest partner per sample; every pair too close or out of range
    close = pd < 2 * R_S * (1 - REL_TOL)
    rmask = sc.range_pair_mask[pairs[:, 0], pairs[:, 1]]
    far = (pd > R_C * (1 + REL_TOL)) & rmask[None]
    assert close.any() and far.any()
    cb, rb = chk.pair_flags(pairs)
    np.testing.assert_array_equal(cb, close)
    np.testing.assert_array_equal(rb, far)
    assert chk.min_pair_distance == float(pd.min()) and chk.max_pair_distance == float(pd.max())
    # velocity and acceleration boxes
    vmax, amax = np.asarray(sc.limits.v_max), np.asarray(sc.limits.a_max)
    np.testing.assert_array_equal(chk.v_bad, np.abs(traj.v) > vmax * (1 + REL_TOL))
    acc = np.abs(traj.v - traj.v_before()) / traj.dt
    np.testing.assert_array_equal(chk.a_bad, acc > amax * (1 + REL_TOL))
    assert chk.peak_axis_acceleration == float(acc.max())
    assert not chk.passed


@pytest.mark.parametrize("name", SCENARIOS)
def test_summary_audit_figures_and_playback_agree(name, monkeypatch):
    from safeform.present.figures import render_figures
    from safeform.present.playback import playback_commands

    traj, sc = _bad_traj(name)
    calls = []
    real = limits_mod.check_limits
    monkeypatch.setattr(limits_mod, "check_limits", lambda *a, **k: calls.append(1) or real(*a, **k))
    s = summarize(traj, sc)
    rep = audit_trajectory(traj, sc)
    figs = render_figures(traj, sc)
    _, _, info = playback_commands(traj, sc)
    assert len(calls) == 1  # one pass serves all four consumers
    chk = limits_of(traj, sc)

    # the summary quotes the checker's extremes
    assert s.min_obstacle_clearance == chk.min_obstacle_clearance
    assert s.min_pair_distance == chk.min_pair_distance and s.max_pair_distance == chk.max_pair_distance
    assert s.peak_axis_acceleration == chk.peak_axis_acceleration
    # the audit's per-sample pass counts the same violating rows and worst margins
    obs = rep.constraint("obstacle_clearance")
    if chk.K:
        assert obs.violating_samples == len(np.unique(chk.obstacles.rows))
        assert obs.worst_margin == pytest.approx(chk.min_obstacle_clearance, abs=1e-12)
        assert obs.metrics["fcl_sample_check"]["verdict_disagreements"] == 0
    sep = rep.constraint("pair_separation")
    assert sep.violating_samples == len(np.unique(chk.close.rows))
    assert sep.worst_margin == pytest.approx(chk.min_pair_distance - 2 * sc.limits.R_S, abs=1e-12)
    rng = rep.constraint("communication_range")
    assert rng.violating_samples == len(np.unique(chk.range.rows))
    assert rep.constraint("velocity").violating_samples == len(np.unique(chk.velocity.rows))
    assert rep.constraint("acceleration").violating_samples == len(np.unique(chk.acceleration.rows))
    assert not rep.passed
    # the playback names every pair and obstacle the checker flags, and nothing else
    names = list(sc.names)
    flagged = {f"{names[i]}-{names[j]}" for i, j in chk.violating_pairs()}
    shown = {v.split()[1] for v in info.violations if v.startswith("pair ")}
    assert shown == flagged
    onames = [o.name or f"O{k + 1}" for k, o in enumerate(sc.obstacles)]
    hit = {onames[k] for k in np.flatnonzero(chk.obstacle_rows_bad.any(axis=0))}
    assert {o for o in onames if any(f"inside {o} " in v for v in info.violations)} == hit
    assert len(figs) == 6


def test_record_every_rows_use_the_row_spacing():
    sc = load_scenario(ROOT / "scenarios" / "six_formation.yaml")
    traj = make_traj(sc, T=200)
    traj.record_every = 10  # rows 10 steps apart: the acceleration is dv over 10 dt
    chk = check_limits(traj, sc)
    acc = np.abs(traj.v - traj.v_before()) / (10 * traj.dt)
    assert chk.peak_axis_acceleration == float(acc.max())


def test_cache_is_dropped_when_the_record_changes():
    traj, sc = _bad_traj("six_formation")
    a = limits_of(traj, sc)
    assert limits_of(traj, sc) is a
    traj.p[5:, 0] += 10.0
    assert limits_of(traj, sc) is not a


def test_no_dense_tables_for_a_big_swarm():
    """60 agents, 150 obstacles, 1500 rows: a (T, n, K) float table would be 108 MB and
    a (T, n, n) one 43 MB; the streamed pass must stay far below either."""
    from safeform.workflows.bench import SCENARIO_PATH, scaling_scenario

    sc = scaling_scenario(60, load_scenario(SCENARIO_PATH), 1.0, n_obstacles=150)
    traj = make_traj(sc, T=1500, dt=0.002)
    dense_obstacles = traj.T * traj.n * len(sc.obstacles) * 8
    tracemalloc.start()
    chk = check_limits(traj, sc)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < dense_obstacles / 3, (peak, dense_obstacles)
    # and it is still exact
    obs, cl, _, _ = _brute(traj, sc)
    np.testing.assert_array_equal(chk.obstacle_margin, cl.min(axis=2))


def test_a_diverged_record_breaks_every_limit_without_crashing():
    sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml")
    traj = make_traj(sc, T=60)
    traj.p[40:, 1] = np.nan
    traj.v[39:, 1] = np.inf
    chk = check_limits(traj, sc)
    assert not chk.passed and chk.nonfinite[39:, 1].all() and chk.agent_bad[39:, 1].all()
    assert np.isnan(chk.min_pair_distance) and np.isnan(chk.min_obstacle_clearance)
    # the far stand-ins of the diverged samples leave no violation of their own behind
    assert not np.isin(chk.close.rows, np.arange(39, 60)).any() and not len(chk.range)
    s = summarize(traj, sc)
    assert np.isnan(s.peak_axis_speed) and np.isnan(s.max_pair_distance)
