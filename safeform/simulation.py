"""The closed loop: delayed states -> nominal planner -> filter -> x' = v -> record.

``simulate`` returns a :class:`SimulationResult`; it does no I/O (a progress callback
can be given) and is reproducible from ``planner.seed``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from planners import NominalPlanner, Observation, make_planner

from .filter import STATUS_FALLBACK, STATUS_OK, SafetyFilter, make_filter
from .scenario import Scenario
from .trajectory import Trajectory


@dataclass
class SimulationResult:
    """One simulated run.

    Attributes:
        scenario: what ran (with any overrides applied).
        trajectory: the record, one row per control step.
        arrival_time: first t with the leader within the goal tolerance, or None.
        wall_time: seconds of computation for the loop.
        planner_time, filter_time: seconds spent in each stage.
    """

    scenario: Scenario
    trajectory: Trajectory
    arrival_time: float | None
    wall_time: float
    planner_time: float
    filter_time: float

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        sim = self.trajectory.t[-1] + self.trajectory.dt
        return sim / self.wall_time if self.wall_time > 0 else math.inf

    @property
    def fallback_steps(self) -> int:
        """Steps on which the filter fell back to braking."""
        return int(np.sum(self.trajectory.filter_status == STATUS_FALLBACK))

    @property
    def uncertified_steps(self) -> int:
        """Steps the filter could not certify (slack or fallback)."""
        return int(np.sum(self.trajectory.filter_status != STATUS_OK))


def simulate(
    scenario: Scenario,
    planner: NominalPlanner | None = None,
    safety_filter: SafetyFilter | None = None,
    progress: Callable[[float, float], None] | None = None,
    progress_every: int = 250,
) -> SimulationResult:
    """Fly ``scenario`` and record every control step.

    Args:
        scenario: a validated scenario.
        planner: defaults to the one the scenario names.
        safety_filter: defaults to ``scenario.filter.kind``.
        progress: called as ``progress(t, t_max)`` every ``progress_every`` steps.
    """
    sc = scenario
    dt = sc.simulation.dt
    n = sc.n
    planner = planner or make_planner(sc)
    flt = safety_filter or make_filter(sc.filter.kind)
    planner.reset(sc, np.random.default_rng(sc.planner.seed))
    flt.reset(sc)

    K = int(math.floor(sc.simulation.t_max / dt + 1e-9)) + 1
    t = np.arange(K) * dt
    P = np.empty((K, n, 3))
    V = np.empty((K, n, 3))
    VN = np.empty((K, n, 3))
    status = np.zeros(K, dtype=np.int8)
    slack = np.zeros(K)
    active = np.zeros(K, dtype=np.int32)
    iters = np.zeros(K, dtype=np.int32)
    stime = np.zeros(K)
    target = np.empty((K, 3))

    D = sc.delay_steps
    ring = np.empty((D + 1, n, 3))
    ring[:] = sc.p0  # history before t = 0: the agents were at their initial positions
    p = sc.p0.copy()
    v = np.zeros((n, 3))
    goal = np.asarray(sc.goal, dtype=float)
    L = sc.leader
    tol = sc.simulation.goal_tolerance
    arrival: float | None = None
    t_stop = math.inf
    t_planner = t_filter = 0.0
    start = time.perf_counter()
    last = K - 1
    for k in range(K):
        tk = k * dt
        ring[k % (D + 1)] = p
        delayed = ring[(k - D) % (D + 1)]
        a = time.perf_counter()
        v_nom = planner.step(Observation(k=k, t=tk, p=p, p_delayed=delayed, v=v))
        b = time.perf_counter()
        out = flt.step(p, v, v_nom)
        c = time.perf_counter()
        t_planner += b - a
        t_filter += c - b
        P[k], V[k], VN[k] = p, out.v, v_nom
        status[k], slack[k], active[k] = out.status, out.slack, out.active
        iters[k], stime[k] = out.iterations, out.solve_time
        target[k] = planner.target
        if arrival is None and np.linalg.norm(p[L] - goal) <= tol:
            arrival = tk
            if sc.simulation.stop_at_arrival:
                t_stop = tk + sc.simulation.hold_after_arrival
        if tk >= t_stop - 1e-12:
            last = k
            break
        p = p + dt * out.v
        v = out.v
        if progress is not None and k % progress_every == 0:
            progress(tk, sc.simulation.t_max)
    wall = time.perf_counter() - start
    T = last + 1
    if progress is not None:
        progress(t[last], sc.simulation.t_max)
    sub = getattr(planner, "subgoals", [])
    traj = Trajectory(
        t=t[:T],
        p=P[:T],
        v=V[:T],
        v_nom=VN[:T],
        names=np.asarray(sc.names, dtype="U32"),
        leader=L,
        offsets=sc.offsets,
        dt=dt,
        filter=flt.name,
        filter_status=status[:T],
        slack=slack[:T],
        active_rows=active[:T],
        intervention=np.linalg.norm(V[:T] - VN[:T], axis=2).max(axis=1),
        solver_iterations=iters[:T],
        solve_time=stime[:T],
        target=target[:T],
        subgoal_t=np.array([s[0] for s in sub], dtype=float),
        subgoals=np.array([s[1] for s in sub], dtype=float).reshape(-1, 3),
    )
    return SimulationResult(sc, traj, arrival, wall, t_planner, t_filter)
