"""Crafted trajectories shared by the figure, report and playback tests."""

from __future__ import annotations

import numpy as np

from safeform.sim.trajectory import Trajectory


def make_traj(sc, T: int = 300, dt: float = 0.01, violate: bool = False) -> Trajectory:
    """A short clean run: the leader climbs from its start towards (4, 4, 1), the followers
    settle into their slots. ``violate`` puts F1 0.2 m from F2 for three samples (a pair
    separation violation and a velocity spike)."""
    n, L = sc.n, sc.leader
    t = np.arange(T) * dt
    s = (t / t[-1])[:, None]
    lead = sc.p0[L] + s * (np.array([4.0, 4.0, 1.0]) - sc.p0[L])
    w = np.exp(-t / 0.5)[:, None]
    p = np.stack([w * sc.p0[i] + (1 - w) * (lead + sc.offsets[i]) for i in range(n)], axis=1)
    if violate:
        k = T // 2
        p[k : k + 3, 0] = p[k : k + 3, 1] + np.array([0.2, 0.0, 0.0])
    v = np.zeros_like(p)
    v[:-1] = np.diff(p, axis=0) / dt
    z = np.zeros(T)
    return Trajectory(
        t=t, p=p, v=v, v_nom=v.copy(), names=np.array(sc.names), leader=L, offsets=sc.offsets.copy(), dt=dt,
        filter="qp", filter_status=np.zeros(T, np.int8), slack=z, active_rows=np.zeros(T, np.int32),
        intervention=z, solver_iterations=np.zeros(T, np.int32), solve_time=z,
        target=np.repeat(np.array([[4.0, 4.0, 1.0]]), T, 0), subgoal_t=np.array([0.0]),
        subgoals=np.array([[4.0, 4.0, 1.0]]),
    )
