"""The closed loop: delayed states -> nominal planner -> filter -> x' = v -> record.

``simulate`` returns a :class:`SimulationResult`; it does no I/O (a progress callback
can be given) and is reproducible from ``planner.seed``.

With ``simulation.record_every = k`` (default 1) only every k-th control step becomes a
row of the trajectory: row j is step j k (p, v, v_nom and the leader's target at that
step), and its filter record aggregates the steps j k ... j k + k - 1 that follow it up
to the next row: worst status (ok < slack < fallback), max slack, max active rows, max
iterations, max solve time, max intervention. A run stopped at arrival ends on the first
recorded step at or after the stop time (at most k - 1 steps later).

Stop rule (``simulation.stop_at_arrival``): the run goes on past the first entry into the
goal tolerance (``arrival_time``) until the leader has settled: within the tolerance with
every axis of its applied velocity <= ``SETTLE_SPEED`` (0.1 m/s). It then flies
``hold_after_arrival`` more seconds, or stops at t_max. The result's step
counts (``uncertified_steps``, ``fallback_steps``) stay exact: the loop counts them.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from planners import NominalPlanner, Observation, make_planner

from safeform.filter import STATUS_FALLBACK, STATUS_OK, SafetyFilter, make_filter
from safeform.world.scenario import Scenario
from safeform.sim.trajectory import Trajectory

#: m/s per axis: the leader has settled at the goal when it is within the goal tolerance
#: and no axis of its applied velocity exceeds this (``analysis.metrics.settled_time``).
SETTLE_SPEED = 0.1


@dataclass
class SimulationResult:
    """One simulated run.

    Attributes:
        scenario: what ran (with any overrides applied).
        trajectory: the record, one row per control step.
        arrival_time: first t with the leader within the goal tolerance, or None.
        settled_time: first t at which the leader was settled (within the tolerance, every
            axis speed <= 0.1 m/s), or None; the trajectory's ``metrics.settled_time``
            also asks that it stays so to the end of the run.
        wall_time: seconds of computation for the loop.
        planner_time, filter_time: seconds spent in each stage.
        steps: control steps simulated (= trajectory rows when record_every is 1).
        step_uncertified, step_fallbacks: exact counts over all control steps, also
            those between recorded rows (None: count from the trajectory's rows).
        filter_info: what the filter reports of the whole run, from its optional
            ``summary()`` method (qp-distributed: message counts and deadlock episodes),
            or None.
    """

    scenario: Scenario
    trajectory: Trajectory
    arrival_time: float | None
    wall_time: float
    planner_time: float
    filter_time: float
    steps: int | None = None
    step_uncertified: int | None = None
    step_fallbacks: int | None = None
    settled_time: float | None = None
    planner_info: dict | None = None
    planner_fallback: str | None = None
    filter_info: dict | None = None

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        if self.trajectory.record_every == 1 or self.steps is None:
            sim = self.trajectory.t[-1] + self.trajectory.dt
        else:
            sim = self.steps * self.trajectory.dt
        return sim / self.wall_time if self.wall_time > 0 else math.inf

    @property
    def fallback_steps(self) -> int:
        """Control steps on which the filter fell back to braking."""
        if self.step_fallbacks is not None:
            return int(self.step_fallbacks)
        return int(np.sum(self.trajectory.filter_status == STATUS_FALLBACK))

    @property
    def uncertified_steps(self) -> int:
        """Control steps the filter could not certify (slack or fallback)."""
        if self.step_uncertified is not None:
            return int(self.step_uncertified)
        return int(np.sum(self.trajectory.filter_status != STATUS_OK))


#: Record arrays at least this large (bytes) are backed by transparent huge pages where the
#: kernel offers them (``_record_array``).
HUGE_RECORD_BYTES = 4 << 20


def _libc_madvise():
    """libc's madvise(addr, length, advice) through ctypes, or None where it cannot be had."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        madvise = libc.madvise
        madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        madvise.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return madvise


def _record_array(shape: tuple[int, ...], dtype=float) -> np.ndarray:
    """``np.empty(shape, dtype)``, on Linux advised into transparent huge pages when large.

    The loop writes its record row by row into fresh memory, and each first touch of a 4 KiB
    page faults: on the 2-core VM of the bench that cost 97 ms per 24 MB array (1000 agents,
    1001 rows), ~0.2 ms per step for p, v and v_nom together, more than the filter. With
    ``madvise(MADV_HUGEPAGE)`` on the array's 2 MiB-aligned interior the same writes took
    7 ms. Only the page size changes; where madvise is missing or refused, nothing does.
    """
    a = np.empty(shape, dtype=dtype)
    if a.nbytes < HUGE_RECORD_BYTES or not sys.platform.startswith("linux"):
        return a
    madvise = _libc_madvise()
    if madvise is None:
        return a
    page = 2 << 20
    addr = a.ctypes.data
    start = addr + (-addr) % page
    length = (addr + a.nbytes - start) // page * page
    if length > 0:
        madvise(start, length, 14)  # MADV_HUGEPAGE; a refusal (a return of -1) leaves 4 KiB pages
    return a


#: madvise(MADV_POPULATE_WRITE) (Linux 5.14): fault a range's pages in, writable, without
#: writing to them.
MADV_POPULATE_WRITE = 23


def _populate_behind(arrays: list[np.ndarray], stop: threading.Event, chunk: int = 2 << 20) -> threading.Thread | None:
    """Fault the record arrays' pages in from a daemon thread while the loop writes them.

    On the bench's VM the first touch of fresh memory is the costly part of writing the
    record (~0.1-0.2 s of system time per flight at n = 1000, against ~7 ms to write the
    same 72 MB once mapped). madvise(MADV_POPULATE_WRITE) maps pages writable without
    changing their contents, so it may run beside the loop's own writes; each call is a
    ctypes call, which releases the GIL, so the faults are taken on another core. The
    arrays are walked together, ``chunk`` bytes of each in turn, in the order the loop
    fills them, until ``stop`` is set (the loop has ended). Linux only; where the call is
    refused (a kernel older than 5.14) the thread stops and the loop's writes fault the
    pages in as before. Returns the thread (None: nothing to do).
    """
    big = [a for a in arrays if a.nbytes >= HUGE_RECORD_BYTES]
    if not big or not sys.platform.startswith("linux"):
        return None
    madvise = _libc_madvise()
    if madvise is None:
        return None
    page = 4096

    def run() -> None:
        top = max(a.nbytes for a in big)
        for off in range(0, top, chunk):
            for a in big:
                if stop.is_set():
                    return
                if off >= a.nbytes:
                    continue
                lo = (a.ctypes.data + off) // page * page
                hi = a.ctypes.data + min(off + chunk, a.nbytes)
                if madvise(lo, hi - lo, MADV_POPULATE_WRITE) != 0:
                    return

    t = threading.Thread(target=run, name="safeform-record-populate", daemon=True)
    t.start()
    return t


def _intervention(V: np.ndarray, VN: np.ndarray, chunk: int = 64) -> np.ndarray:
    """max_i ||V - VN|| per row, (T,), m/s; in chunks of rows, so that a long record
    needs no (T, n, 3) temporary. Each row's norm is the same number whatever the chunk;
    64 rows keep the temporaries small enough to be reused from the heap (at n = 1000 a
    1001-row chunk was a fresh 24 MB mapping whose first touches cost ~0.1-0.25 s)."""
    out = np.empty(len(V))
    for a in range(0, len(V), chunk):
        out[a:a + chunk] = np.linalg.norm(V[a:a + chunk] - VN[a:a + chunk], axis=2).max(axis=1)
    return out


def _max_change(v: np.ndarray, v_nom: np.ndarray) -> float:
    """max_i ||v_i - v_nom,i||, m/s."""
    return float(np.linalg.norm(v - v_nom, axis=1).max())


def _rows_of_steps(steps: int, ke: int, status, reason, slack, active, iters, stime, interv):
    """The record's filter columns from the per-step ones: row j aggregates steps j ke ..
    j ke + ke - 1 (of the first ``steps``): worst status, first non-zero reason, max of the
    others (see the module docstring)."""
    starts = np.arange(0, steps, ke)
    worst = np.maximum.reduceat(status[:steps], starts)
    rs = reason[:steps]
    nz = np.flatnonzero(rs)  # the first non-zero reason at or after each row's first step
    at = np.searchsorted(nz, starts)
    ends = np.minimum(starts + ke, steps)
    first = np.zeros(len(starts), dtype=rs.dtype)
    ok = at < len(nz)
    inside = ok.copy()
    inside[ok] = nz[at[ok]] < ends[ok]  # and before the row's last step
    first[inside] = rs[nz[at[inside]]]
    agg = [np.maximum.reduceat(x[:steps], starts) for x in (slack, active, iters, stime)]
    change = np.maximum.reduceat(interv[:steps], starts) if ke > 1 else None
    return (worst, first, *agg, change)


def simulate(
    scenario: Scenario,
    planner: NominalPlanner | None = None,
    safety_filter: SafetyFilter | None = None,
    progress: Callable[[float, float], None] | None = None,
    progress_every: int = 250,
) -> SimulationResult:
    """Fly ``scenario`` and record every control step (every ``record_every``-th, see above).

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
    ke = int(getattr(sc.simulation, "record_every", 1))
    R = (K - 1) // ke + 1  # rows: steps 0, ke, 2 ke, ...
    t = np.arange(R) * dt * ke
    P = _record_array((R, n, 3))
    V = _record_array((R, n, 3))
    VN = _record_array((R, n, 3))
    populated = threading.Event()
    _populate_behind([P, V, VN], populated)
    # the filter's per-step scalars, one entry per control step; rows aggregate them after the loop
    step_status = np.zeros(K, dtype=np.int8)
    step_reason = np.zeros(K, dtype=np.int8)
    step_slack = np.zeros(K)
    step_active = np.zeros(K, dtype=np.int32)
    step_iters = np.zeros(K, dtype=np.int32)
    step_time = np.zeros(K)
    step_interv = np.zeros(K) if ke > 1 else np.zeros(0)
    target = np.empty((R, 3))

    D = sc.delay_steps
    ring = np.empty((D + 1, n, 3))
    ring[:] = sc.p0  # history before t = 0: the agents were at their initial positions
    p = sc.p0.copy()
    v = np.zeros((n, 3))
    goal = np.asarray(sc.goal, dtype=float)
    L = sc.leader
    tol = sc.simulation.goal_tolerance
    arrival: float | None = None
    settled: float | None = None
    t_stop = math.inf
    t_planner = t_filter = 0.0
    start = time.perf_counter()
    last = R - 1
    steps = K
    try:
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
            j, phase = divmod(k, ke)
            if phase == 0:
                P[j], V[j], VN[j] = p, out.v, v_nom
                target[j] = planner.target
            step_status[k], step_slack[k], step_active[k], step_reason[k] = out.status, out.slack, out.active, out.reason
            step_iters[k], step_time[k] = out.iterations, out.solve_time
            if ke > 1:
                step_interv[k] = _max_change(out.v, v_nom)
            if settled is None and (p[L] - goal) @ (p[L] - goal) <= tol * tol:
                if arrival is None:
                    arrival = tk
                if np.abs(out.v[L]).max() <= SETTLE_SPEED:
                    settled = tk
                    if sc.simulation.stop_at_arrival:
                        t_stop = tk + sc.simulation.hold_after_arrival
            if tk >= t_stop - 1e-12 and phase == 0:
                last = j
                steps = k + 1
                break
            p = p + dt * out.v
            v = out.v
            if progress is not None and k % progress_every == 0:
                progress(tk, sc.simulation.t_max)
    finally:
        populated.set()  # the populate thread stops with the loop, also when a step raises
    wall = time.perf_counter() - start
    T = last + 1
    status, reason, slack, active, iters, stime, interv = _rows_of_steps(
        steps, ke, step_status, step_reason, step_slack, step_active, step_iters, step_time, step_interv)
    n_uncertified = int(np.count_nonzero(step_status[:steps] != STATUS_OK))
    n_fallback = int(np.count_nonzero(step_status[:steps] == STATUS_FALLBACK))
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
        filter_status=status,
        slack=slack,
        active_rows=active,
        intervention=_intervention(V[:T], VN[:T]) if ke == 1 else interv,
        solver_iterations=iters,
        solve_time=stime,
        target=target[:T],
        subgoal_t=np.array([s[0] for s in sub], dtype=float),
        subgoals=np.array([s[1] for s in sub], dtype=float).reshape(-1, 3),
        record_every=ke,
        filter_reason=reason,
        steps=int(steps),
        step_uncertified=int(n_uncertified),
        step_fallbacks=int(n_fallback),
    )
    return SimulationResult(sc, traj, arrival, wall, t_planner, t_filter, steps=steps,
                            step_uncertified=int(n_uncertified), step_fallbacks=int(n_fallback), settled_time=settled,
                            planner_info=getattr(planner, "plan_info", None) or None,
                            planner_fallback=getattr(planner, "fallback_reason", None),
                            filter_info=_filter_info(flt))


def _filter_info(flt: object) -> dict | None:
    """The filter's report of the whole run: its optional ``summary()`` (qp-distributed), or None."""
    report = getattr(flt, "summary", None)
    return report() if callable(report) else None
