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


def violate_everything(traj: Trajectory, sc) -> Trajectory:
    """Put a violation of every hard limit into ``traj`` (in place; returned):

    * agent 1 sits on the surface of obstacle 0 (rows 100-103) if the scenario has
      obstacles;
    * the last agent jumps 3 R_C away from everyone at rows 200-201 (range and, with
      the jump, velocity and acceleration);
    * agents 0 and 1 overlap at rows T/2 .. T/2 + 2 (``make_traj(violate=True)`` does
      that already; repeated here for any record).
    Velocities are recomputed from the positions, so the record stays consistent.
    """
    from safeform.world.geometry import ObstacleSet

    p = traj.p
    T = len(p)
    if sc.obstacles:
        obs = ObstacleSet.from_scenario(sc)
        q = obs.surface_distance(obs.centers[:1], 0)[2][0]  # on the surface (a mesh may be hollow)
        p[100:104, 1] = q + np.array([0.01, 0.0, 0.0]) * np.arange(4)[:, None]
    p[200:202, -1] += np.array([3 * sc.limits.R_C, 0.0, 0.0])
    k = T // 2
    p[k:k + 3, 0] = p[k:k + 3, 1] + np.array([0.2, 0.0, 0.0])
    traj.v[:-1] = np.diff(p, axis=0) / traj.dt
    traj.v[-1] = 0.0
    traj.v_nom[:] = traj.v
    return traj
