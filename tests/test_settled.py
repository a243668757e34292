"""Arrival that means arrival: ``settled_time`` and the loop's stop rule on a fly-through.

A leader that crosses the goal at speed has *arrived* (first entry into the goal
tolerance) but not *settled* (within the tolerance with every axis speed <= 0.1 m/s, to
the end of the run). The loop must not stop at the crossing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crafted import make_traj
from safeform.analysis.metrics import settled_time, summarize
from safeform.sim.loop import SETTLE_SPEED, simulate
from safeform.world import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _scenario(**sim):
    sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml")
    L = sc.leader
    goal = (sc.p0[L] + np.array([0.5, 0.0, 0.0])).tolist()
    return sc.with_overrides(goal=goal, obstacles=[], filter={"kind": "none"},
                             simulation={"dt": 0.01, "t_max": 6.0, **sim})


def _fly_through(traj, goal, speed=3.0):
    """Rewrite the leader of ``traj`` to cross ``goal`` along x at ``speed`` m/s."""
    L = traj.leader
    traj.p[:, L] = np.asarray(goal) + np.outer(traj.t - traj.t[-1] / 2, [speed, 0.0, 0.0])
    traj.v[:, L] = [speed, 0.0, 0.0]
    return traj


def test_fly_through_arrives_but_does_not_settle():
    sc = _scenario()
    traj = _fly_through(make_traj(sc, T=300, dt=0.01), sc.goal)
    s = summarize(traj, sc)
    assert s.arrival_time is not None and abs(s.arrival_time - (1.495 - 0.1 / 3)) < 0.02
    assert s.settled_time is None


def test_settled_time_is_the_start_of_the_last_settled_stretch():
    sc = _scenario()
    traj = make_traj(sc, T=300, dt=0.01)
    L, g = traj.leader, np.asarray(sc.goal)
    traj.p[:, L] = g + [0.5, 0, 0]
    traj.v[:, L] = 0.0
    traj.p[100:, L] = g  # at the goal from row 100 ...
    traj.v[150:160, L] = [0, 2 * SETTLE_SPEED, 0]  # ... but too fast on rows 150-159
    assert settled_time(traj, g, 0.1) == traj.t[160]
    traj.v[-1, L] = [0, 0, -2 * SETTLE_SPEED]  # not settled at the last row: never
    assert settled_time(traj, g, 0.1) is None


class _Overshoot:
    """The leader flies +x at 1 m/s through the goal for 1 s, then returns under a
    proportional law (gain 2/s, at most 1 m/s); the followers hover."""

    name = "overshoot"
    perturbs_leader = False

    def reset(self, scenario, rng):
        self.sc = scenario
        self.goal = np.asarray(scenario.goal, float)

    def step(self, obs):
        u = np.zeros((self.sc.n, 3))
        L = self.sc.leader
        u[L] = [1.0, 0, 0] if obs.t < 1.0 else np.clip(2.0 * (self.goal - obs.p[L]), -1.0, 1.0)
        return u

    @property
    def target(self):
        return self.goal.copy()


def test_the_run_goes_on_from_arrival_until_the_leader_has_settled():
    sc = _scenario()
    r = simulate(sc, planner=_Overshoot())
    s = summarize(r.trajectory, sc)
    assert r.arrival_time is not None and r.arrival_time < 0.5  # crossing at 1 m/s
    assert r.settled_time is not None and r.settled_time > 1.0  # after the return
    assert s.arrival_time == r.arrival_time
    assert s.settled_time == r.settled_time == r.trajectory.t[-1]  # stopped there
    vL = r.trajectory.v[-1, sc.leader]
    assert np.abs(vL).max() <= SETTLE_SPEED


def test_hold_after_arrival_counts_from_settling():
    sc = _scenario(hold_after_arrival=0.5)
    r = simulate(sc, planner=_Overshoot())
    assert abs(r.trajectory.t[-1] - (r.settled_time + 0.5)) < 1e-9
    assert summarize(r.trajectory, sc).settled_time == r.settled_time


def test_without_stop_at_arrival_the_run_flies_to_t_max():
    sc = _scenario(stop_at_arrival=False)
    r = simulate(sc, planner=_Overshoot())
    assert abs(r.trajectory.t[-1] - 6.0) < 1e-9
    assert summarize(r.trajectory, sc).settled_time == r.settled_time
