"""``safeform bench``: speed of the safety filter and of the whole loop, measured in one run.

``run_benchmarks(out_dir, quick=False)`` writes ``out_dir/bench.md`` and
``out_dir/bench.json`` (atomically) and returns the path of ``bench.md``. Every number in
them is measured in that call on this machine; ratios are against baselines measured in
the same call. Sections:

a. Filter latency per step on ``eleven_spheres``. A closed-loop run with the qp filter is
   recorded first; its steps (p, v before the step, v_nom) are then replayed through
   (1) ``QPFilter.step`` (OSQP direct, one instance, in order, so warm start works),
   (2) :class:`~safeform.filter.reference.ParametricReference` (cvxpy with parameters, OSQP)
   and (3) :func:`~safeform.filter.reference.solve_reference` (cvxpy rebuilt each step, OSQP,
   on a subset of the steps). The cvxpy forms get exactly the filter's safety rows (same
   layout, same broad-phase refresh), evaluated inside their timed step, so the three
   "whole step" times differ only in how the QP is posed and solved.
b. Real-time factor of the closed loop (``simulate``: planner, filter, dynamics, record)
   on ``eleven_spheres`` with the ``qp`` filter, and with ``clamp`` and ``none`` as
   baselines.
c. Filter cost per step as the formation grows: n agents on a grid among 100 random
   sphere obstacles, generated in code.
d. Scaling curve (``bench_scaling_curve``): n = 4, 10, 30, 100, 200, 500, 1000 in the
   generated forest of issue 16 (``safeform generate forest --seed 5 --agents n
   --formation grid --t-max 1``, ``forest_scenario``), flown 1 s with the qp filter and
   with qp-distributed, each point in its own Python subprocess so that its
   peak resident memory (``peak_rss_mib``: VmHWM read in the child
   after the run) belongs to that run alone: filter cost per step, whole-loop real-time
   factor, peak RSS; targets: real-time factor >= 1 at the largest n and growth of the
   wall time per simulated second <= 12x from n = 100 to it, for both filters. Then the
   memory of a long flight: 100 agents among 200 random spheres, 60 s at dt = 1 ms,
   with record_every 1 and 10 (quick mode: 10 agents, 0.5 s), flown with the qp filter,
   and the qp filter's own memory measured on short flights against none; the report
   says exactly which filter flew it and for how long. ``safeform bench --scaling`` runs only d and merges it into
   an existing bench.json.
e. Start-up weight of ``safeform validate`` (``bench_validate_weight``): its wall time in
   a subprocess beside the import floor of numpy + yaml + pydantic, and the heavy modules
   it loads (none, by design).
f. Whole plans at scale (``bench_plans``), each ``safeform plan`` with every artefact in
   its own subprocess: a generated 400-agent forest flown 1 s (peak RSS <= 1 GiB,
   post-processing <= 2x the loop's time) and the long flight of d with record_every 10
   (peak RSS <= 2 GiB); quick mode: 40 agents for 0.3 s, 10 agents for 0.5 s. Like d, it
   runs only with ``scaling`` (otherwise an existing bench.json's section f is kept).
h. The optimal planner's cold solve (``bench_optimal_solves``): ``planners.optimal``'s
   whole-flight problem built and solved once, cold, in its own subprocess per point, for
   eleven_spheres (n = 4; target <= 10 s) and generated sphere worlds with n = 4, 10, 30
   agents in a grid: build time, IPOPT time, iterations, status, T, rows after pruning.
   Runs only with ``scaling``, like d and f, and not in quick mode.

The first step of each replay (OSQP setup, cvxpy compilation) is reported on its own and
left out of the per-step statistics. Times are wall-clock (``time.perf_counter``) with
the garbage collector on, as in a real run; on a shared machine the tails (p99, max) move
with the load, which the header records.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from safeform.errors import UsageError
from safeform.workflows.provenance import source_revision
from safeform.filter import STATUS_OK, make_filter
from safeform.formatting import fmt_number
from safeform.formatting import jsonable as _jsonable
from safeform.filter.qp.filter import (
    CANDIDATE_REFRESH,
    QPFilter,
    obstacle_candidates,
    safety_rows,
    slot_table,
)
from safeform.world.scenario import Scenario, load_scenario, scenario_from_dict
from safeform.sim.loop import simulate
from safeform.sim.trajectory import atomic_write_text

#: The reference scenario of sections a and b.
SCENARIO_PATH = Path(__file__).resolve().parents[2] / "scenarios" / "eleven_spheres.yaml"

#: Targets, checked against what is measured (never against a fixed number).
TARGET_OSQP_MEDIAN_US = 50.0
TARGET_OSQP_P99_US = 500.0
TARGET_SPEEDUP_PARAMETRIC = 20.0
TARGET_RTF = 10.0
TARGET_N100_MEDIAN_US = 1000.0

#: Scaling scenarios: grid spacing (m), obstacles, obstacle radius (m), clearance (m).
GRID_SPACING = 1.2
N_OBSTACLES = 100
OBSTACLE_RADIUS = 0.25
OBSTACLE_CLEARANCE = 1.0
SCALING_SEED = 2024
#: Leader's start-to-goal distance along +x, and the obstacle corridor (m).
GOAL_DISTANCE = 20.0
CORRIDOR_AHEAD = 6.0
CORRIDOR_SIDE = 1.5


@dataclass(frozen=True)
class BenchConfig:
    """How much each section runs (quick: a smoke run; full: the record)."""

    mode: str
    record_seconds: float  # a: length of the recorded window that is replayed
    record_lead_seconds: float  # a: extra recorded time to look for the window's start in
    rebuilt_steps: int  # a: steps replayed through solve_reference
    rtf_t_max: float | None  # b: None = the scenario's own t_max
    scaling_n: tuple[int, ...]  # c
    scaling_seconds: float  # c
    curve_n: tuple[int, ...] = (4, 10, 30, 100, 200, 500, 1000)  # d
    curve_seconds: float = 1.0  # d, simulated per point
    curve_obstacles: int = 200  # d: the spheres of the long flight's world
    curve_filters: tuple[str, ...] = ("qp", "qp-distributed")  # d: one curve each
    memory_n: int = 100  # d, the long flight
    memory_seconds: float = 60.0  # d
    memory_filter: str = "qp"  # d: the filter of the long flight
    memory_record_every: tuple[int, ...] = (1, 10)  # d

    @classmethod
    def make(cls, quick: bool) -> "BenchConfig":
        if quick:
            return cls("quick", 0.3, 0.7, 20, 1.0, (4, 10), 0.2, curve_n=(4, 10), curve_seconds=0.1,
                       curve_obstacles=50, memory_n=10, memory_seconds=0.5)
        return cls("full", 3.0, 2.0, 200, None, (4, 10, 30, 100), 2.0)


# ---- small helpers -------------------------------------------------------------------


def _stats_us(seconds) -> dict[str, float | int]:
    """median, p99, max and mean of per-step times given in seconds, in microseconds."""
    a = np.asarray(seconds, float) * 1e6
    if a.size == 0:
        return {"n": 0, "median_us": math.nan, "p99_us": math.nan, "max_us": math.nan, "mean_us": math.nan}
    return {
        "n": int(a.size),
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
        "mean_us": float(a.mean()),
    }


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den and den > 0 and np.isfinite(num) else math.nan


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _source_hashes() -> dict[str, str]:
    """Short content hashes of the modules measured (others may edit them between runs)."""
    import hashlib

    here = Path(__file__).resolve().parents[1]
    out = {}
    for name in ("filter/qp/filter.py", "filter/qp/kernels.py", "sim/loop.py", "filter/reference.py"):
        try:
            out[name] = hashlib.sha256((here / name).read_bytes()).hexdigest()[:12]
        except OSError:
            out[name] = "unreadable"
    return out


def machine_info(mode: str) -> dict[str, Any]:
    """What ran the benchmark: machine, versions, date, mode, load."""
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    try:
        usable: int | None = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "mode": mode,
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "load_average_at_start": load,
        "python": platform.python_version(),
        "numpy": _version("numpy"),
        "scipy": _version("scipy"),
        "osqp": _version("osqp"),
        "cvxpy": _version("cvxpy"),
        "numba": _version("numba"),
        "safeform_revision": source_revision(),
        "source_sha256": _source_hashes(),
    }


class _TimedFilter:
    """A filter wrapper that records the wall time of every ``step``."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.times: list[float] = []

    def reset(self, scenario: Scenario) -> None:
        self.inner.reset(scenario)
        self.times = []

    def step(self, p, v, v_nom):
        t0 = time.perf_counter()
        out = self.inner.step(p, v, v_nom)
        self.times.append(time.perf_counter() - t0)
        return out


class _TimedPlanner:
    """A planner wrapper that records the wall time of every ``step``."""

    def __init__(self, inner):
        self.inner = inner
        self.times: list[float] = []

    def __getattr__(self, name):  # target, subgoals, name, ...
        return getattr(self.inner, name)

    def reset(self, scenario, rng) -> None:
        self.inner.reset(scenario, rng)
        self.times = []

    def step(self, obs):
        t0 = time.perf_counter()
        out = self.inner.step(obs)
        self.times.append(time.perf_counter() - t0)
        return out


def _timed_simulate(sc: Scenario) -> tuple[Any, _TimedFilter, _TimedPlanner, float]:
    from planners import make_planner

    flt = _TimedFilter(make_filter(sc.filter.kind))
    pl = _TimedPlanner(make_planner(sc))
    t0 = time.perf_counter()
    res = simulate(sc, planner=pl, safety_filter=flt)
    return res, flt, pl, time.perf_counter() - t0


# ---- a: filter latency per step -------------------------------------------------------


class _RowSource:
    """The safety rows QPFilter.step evaluates, for a fixed layout.

    Mirrors the filter's broad phase: obstacle candidates with a horizon of
    CANDIDATE_REFRESH steps, refreshed every CANDIDATE_REFRESH steps.
    """

    def __init__(self, f: QPFilter, layout):
        self.f, self.layout = f, layout
        self.k = 0
        self.next_refresh = 0
        self.table = None

    def rows(self, p, v):
        f, lim = self.f, self.f.limits
        self.k += 1
        if self.table is None or self.k >= self.next_refresh:
            cand = obstacle_candidates(p, v, self.layout.K_obs, f.obstacles, lim, CANDIDATE_REFRESH * lim.dt)
            self.table = slot_table(self.layout, cand, f.obstacles, lim)
            self.next_refresh = self.k + CANDIDATE_REFRESH
        return safety_rows(p, v, self.layout, lim, f.obstacles, table=self.table)


def bench_filter_latency(sc: Scenario, cfg: BenchConfig) -> dict[str, Any]:
    """Section a: one recorded closed loop replayed through three forms of the filter."""
    from safeform.filter.reference import ParametricReference, SolverError, solve_reference

    # Record lead + window seconds, then replay the window that starts where the recorded
    # filter first called OSQP (before that the QP may be solved without it, e.g. while
    # no safety row can bind), or at t = 0 if it never did.
    rec_sc = sc.with_overrides(filter={"kind": "qp"},
                               simulation={"t_max": cfg.record_lead_seconds + cfg.record_seconds})
    rec = simulate(rec_sc)
    traj = rec.trajectory
    called_rec = np.flatnonzero(traj.solver_iterations > 0)
    width = int(round(cfg.record_seconds / traj.dt))
    k0 = int(called_rec[0]) if len(called_rec) else 0
    k0 = max(0, min(k0, len(traj.t) - width))
    win = slice(k0, k0 + width)
    P, V, VN = traj.p[win], traj.v_before()[win], traj.v_nom[win]
    V_rec = traj.v[win]
    T = len(P)

    # (1) OSQP direct: one filter stepping through the record in order.
    f = QPFilter()
    f.reset(rec_sc)
    osqp_total = np.empty(T)
    osqp_solve = np.empty(T)
    osqp_iters = np.empty(T, dtype=int)
    osqp_v = np.empty_like(V)
    status = np.empty(T, dtype=int)
    solved_rows = np.zeros(T, dtype=int)
    for k in range(T):
        t0 = time.perf_counter()
        out = f.step(P[k], V[k], VN[k])
        osqp_total[k] = time.perf_counter() - t0
        osqp_solve[k], osqp_iters[k], status[k] = out.solve_time, out.iterations, out.status
        solved_rows[k] = f.solved_rows
        osqp_v[k] = out.v
    replay_matches = float(np.abs(osqp_v - V_rec).max())

    # The layout the cvxpy forms use: the first step's QPFilter.build(...).rows.
    probe = QPFilter()
    probe.reset(rec_sc)
    layout = probe.build(P[0], V[0], VN[0]).rows.layout
    if f.layout is not None and f.layout.M != layout.M:
        raise RuntimeError(f"the filter's layout changed during the replay ({layout.M} -> {f.layout.M} rows)")
    lim = probe.limits

    # (2) cvxpy with parameters (OSQP, the filter's tolerances), every step.
    par = ParametricReference(rec_sc.n, layout.M, solver="OSQP", eps_abs=lim.eps, eps_rel=lim.eps,
                              max_iter=lim.max_iter)
    src = _RowSource(probe, layout)
    par_total = np.empty(T)
    par_solver = np.full(T, np.nan)
    par_dev = np.full(T, np.nan)
    par_fail = 0
    for k in range(T):
        t0 = time.perf_counter()
        rows = src.rows(P[k], V[k])
        try:
            vk = par.solve(V[k], VN[k], rows, lim)
        except (SolverError, ValueError):
            vk = None
        par_total[k] = time.perf_counter() - t0
        st = par.problem.solver_stats
        if st is not None and st.solve_time is not None:
            par_solver[k] = st.solve_time
        if vk is None or not np.all(np.isfinite(vk)):
            par_fail += 1
        else:
            par_dev[k] = np.abs(vk - osqp_v[k]).max()

    # (3) cvxpy rebuilt every step (OSQP, cvxpy's default tolerances), on evenly spaced
    # steps; the rows still come from the same in-order broad phase.
    m = min(cfg.rebuilt_steps, T - 1)
    pick = set(np.unique(np.linspace(1, T - 1, m).round().astype(int)).tolist())
    src = _RowSource(probe, layout)
    reb_total, reb_dev, reb_fail = [], [], 0
    for k in range(T):
        if k not in pick:
            src.rows(P[k], V[k])  # keep the broad phase in step
            continue
        t0 = time.perf_counter()
        rows = src.rows(P[k], V[k])
        try:
            vk = solve_reference(V[k], VN[k], rows, lim, solver="OSQP")
        except (SolverError, ValueError):
            vk = None
        reb_total.append(time.perf_counter() - t0)
        if vk is None or not np.all(np.isfinite(vk)):
            reb_fail += 1
        else:
            reb_dev.append(float(np.abs(vk - osqp_v[k]).max()))

    o_tot, o_sol = _stats_us(osqp_total[1:]), _stats_us(osqp_solve[1:])
    called = osqp_iters[1:] > 0  # steps on which OSQP ran (a shortcut may skip it)
    p_tot, p_sol = _stats_us(par_total[1:]), _stats_us(par_solver[1:][np.isfinite(par_solver[1:])])
    r_tot = _stats_us(reb_total)
    speed_par = _ratio(p_tot["median_us"], o_tot["median_us"])
    speed_reb = _ratio(r_tot["median_us"], o_tot["median_us"])
    return {
        "scenario": sc.name,
        "recorded_seconds": float(T * traj.dt),
        "window_start_s": float(traj.t[k0]),
        "window_end_s": float(traj.t[k0 + T - 1] + traj.dt),
        "record_total_seconds": float(len(traj.t) * traj.dt),
        "record_first_osqp_call_s": float(traj.t[called_rec[0]]) if len(called_rec) else None,
        "steps": T,
        "n_agents": rec_sc.n,
        "dt": float(traj.dt),
        "safety_rows": int(layout.M),
        "record_real_time_factor": float(rec.real_time_factor),
        "osqp_direct": {
            "whole_step": o_tot,
            "solve_time": o_sol,
            "first_step_us": float(osqp_total[0] * 1e6),
            "solver_called_steps": int(called.sum()),
            "whole_step_solver_called": _stats_us(osqp_total[1:][called]),
            "whole_step_solver_skipped": _stats_us(osqp_total[1:][~called]),
            "iterations": {"median": float(np.median(osqp_iters[1:][called])) if called.any() else math.nan,
                           "max": int(osqp_iters.max())},
            "solved_rows": {"median": float(np.median(solved_rows[1:][called])) if called.any() else math.nan,
                            "max": int(solved_rows.max())},
            "uncertified_steps": int(np.sum(status != STATUS_OK)),
            "osqp_setups": int(f.setups),
            "replay_max_abs_diff_from_record_m_s": replay_matches,
        },
        "cvxpy_parametric": {
            "whole_step": p_tot,
            "solver_time": p_sol,
            "first_step_us": float(par_total[0] * 1e6),
            "failures": par_fail,
            "max_abs_diff_from_osqp_m_s": float(np.nanmax(par_dev)) if np.isfinite(par_dev).any() else math.nan,
            "options": {"solver": "OSQP", "eps_abs": lim.eps, "eps_rel": lim.eps, "max_iter": lim.max_iter},
        },
        "cvxpy_rebuilt": {
            "whole_step": r_tot,
            "failures": reb_fail,
            "max_abs_diff_from_osqp_m_s": max(reb_dev) if reb_dev else math.nan,
            "options": {"solver": "OSQP", "tolerances": "cvxpy defaults"},
        },
        "speedup_vs_cvxpy_parametric": speed_par,
        "speedup_vs_cvxpy_rebuilt": speed_reb,
        "solver_speedup_vs_cvxpy_parametric": _ratio(p_sol["median_us"], o_sol["median_us"]),
        "targets": {
            "osqp_median_us": {"target": f"<= {TARGET_OSQP_MEDIAN_US:g} us", "measured": o_tot["median_us"],
                               "met": bool(o_tot["median_us"] <= TARGET_OSQP_MEDIAN_US)},
            "osqp_p99_us": {"target": f"<= {TARGET_OSQP_P99_US:g} us", "measured": o_tot["p99_us"],
                            "met": bool(o_tot["p99_us"] <= TARGET_OSQP_P99_US)},
            "speedup_vs_cvxpy_parametric": {"target": f">= {TARGET_SPEEDUP_PARAMETRIC:g}x", "measured": speed_par,
                                            "met": bool(speed_par >= TARGET_SPEEDUP_PARAMETRIC)},
        },
    }


# ---- b: real-time factor of the loop -------------------------------------------------


def bench_real_time(sc: Scenario, cfg: BenchConfig) -> dict[str, Any]:
    """Section b: the closed loop with the qp filter and with the clamp / none baselines."""
    runs = {}
    for kind in ("qp", "clamp", "none"):
        over: dict[str, dict] = {"filter": {"kind": kind}}
        if cfg.rtf_t_max is not None:
            over["simulation"] = {"t_max": cfg.rtf_t_max}
        s = sc.with_overrides(**over)
        res, flt, pl, _ = _timed_simulate(s)
        T = len(res.trajectory.t)
        runs[kind] = {
            "real_time_factor": float(res.real_time_factor),
            "simulated_seconds": float(res.trajectory.t[-1] + res.trajectory.dt),
            "wall_seconds": float(res.wall_time),
            "steps": T,
            "t_max": float(s.simulation.t_max),
            "arrival_time_s": res.arrival_time,
            "uncertified_steps": int(res.uncertified_steps),
            "filter_step": _stats_us(flt.times),
            "planner_step": _stats_us(pl.times),
            "filter_share_of_wall": _ratio(res.filter_time, res.wall_time),
            "planner_share_of_wall": _ratio(res.planner_time, res.wall_time),
        }
    rtf = runs["qp"]["real_time_factor"]
    for kind in ("clamp", "none"):
        runs[kind]["qp_rtf_over_this"] = _ratio(rtf, runs[kind]["real_time_factor"])
    return {
        "scenario": sc.name,
        "runs": runs,
        "targets": {"qp_real_time_factor": {"target": f">= {TARGET_RTF:g}", "measured": rtf,
                                            "met": bool(rtf >= TARGET_RTF)}},
    }


# ---- c: scaling with the number of agents ------------------------------------------


def _grid(n: int) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Offsets (n, 3) on a horizontal grid behind and beside a leader at the corner, and
    grid-neighbour links (index pairs)."""
    cols = int(math.ceil(math.sqrt(n)))
    rc = [(k // cols, k % cols) for k in range(n)]
    offsets = np.array([(-GRID_SPACING * r, -GRID_SPACING * c, 0.0) for r, c in rc])
    index = {cell: k for k, cell in enumerate(rc)}
    edges = []
    for k, (r, c) in enumerate(rc):
        for nb in ((r, c + 1), (r + 1, c)):
            if nb in index:
                edges.append((k, index[nb]))
    return offsets, edges


def corridor_box(p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box obstacles are drawn in: the corridor the formation flies into during a short
    run, from CORRIDOR_SIDE m behind its last row to CORRIDOR_AHEAD m ahead of the leader,
    CORRIDOR_SIDE m beyond it sideways and vertically. Returns (lo, hi) corners."""
    lo = p0.min(0) - CORRIDOR_SIDE
    hi = p0.max(0) + CORRIDOR_SIDE
    hi[0] = p0[:, 0].max() + CORRIDOR_AHEAD
    return lo, hi


def scaling_scenario(n: int, base: Scenario, t_max: float, seed: int = SCALING_SEED,
                     n_obstacles: int = N_OBSTACLES, tries: int = 50) -> Scenario:
    """n agents on a grid (spacing GRID_SPACING, leader at a corner, grid-neighbour links,
    ``range_pairs: edges``) flying GOAL_DISTANCE m along +x among ``n_obstacles`` random spheres.

    Obstacles are drawn uniformly in the corridor ahead of and around the formation (the
    part of the flight path a short run reaches, so that the safety rows bind),
    rejecting any whose surface is within OBSTACLE_CLEARANCE of an initial position or of
    a goal slot; a layout ``scenario_from_dict`` rejects is drawn again.
    """
    rng = np.random.default_rng(seed + n)
    offsets, edges = _grid(n)
    start = np.array([0.0, 0.0, 3.0])
    goal = start + np.array([GOAL_DISTANCE, 0.0, 0.0])
    p0 = start + offsets + rng.uniform(-0.1, 0.1, size=(n, 3))
    slots = goal + offsets
    keep_out = np.concatenate([p0, slots])
    lo, hi = corridor_box(p0)
    names = ["L"] + [f"A{k}" for k in range(1, n)]
    agents = [{"name": names[k], "role": "leader" if k == 0 else "follower",
               "initial_position": [float(x) for x in p0[k]], "offset": [float(x) for x in offsets[k]]}
              for k in range(n)]
    data_base = base.model_dump(by_alias=True)
    last_err: Exception | None = None
    for _ in range(tries):
        centres: list[np.ndarray] = []
        while len(centres) < n_obstacles:
            c = rng.uniform(lo, hi, size=(4 * n_obstacles, 3))
            d = np.linalg.norm(c[:, None, :] - keep_out[None], axis=2).min(axis=1) - OBSTACLE_RADIUS
            centres.extend(c[d >= OBSTACLE_CLEARANCE])
        data = {
            "name": f"grid_{n}",
            "description": f"bench: {n} agents on a grid among {n_obstacles} random spheres",
            "agents": agents,
            "topology": {"edges": [[names[i], names[j]] for i, j in edges]},
            "goal": [float(x) for x in goal],
            "obstacles": [{"type": "sphere", "center": [float(x) for x in c], "radius": OBSTACLE_RADIUS}
                          for c in centres[:n_obstacles]],
            "limits": {**data_base["limits"], "range_pairs": "edges"},
            "planner": data_base["planner"],
            "simulation": {**data_base["simulation"], "t_max": t_max},
            "filter": {**data_base["filter"], "kind": "qp"},
        }
        try:
            return scenario_from_dict(data)
        except Exception as exc:  # noqa: BLE001 - resample on any rejected layout
            last_err = exc
    raise RuntimeError(f"no valid scaling scenario for n = {n} after {tries} draws: {last_err}")


def bench_scaling(base: Scenario, cfg: BenchConfig) -> dict[str, Any]:
    """Section c: filter, planner and loop cost per step for growing n."""
    rows: list[dict[str, Any]] = []
    for n in cfg.scaling_n:
        s = scaling_scenario(n, base, cfg.scaling_seconds)
        res, flt, pl, _ = _timed_simulate(s)
        traj = res.trajectory
        T = len(traj.t)
        inner: QPFilter = flt.inner
        lo, hi = corridor_box(s.p0)
        rows.append({
            "n": n,
            "obstacles": len(s.obstacles),
            "obstacle_box_m3": float(np.prod(hi - lo)),
            "links": len(s.topology.edges),
            "steps": T,
            "safety_rows": int(inner.layout.M) if inner.layout is not None else 0,
            "osqp_setups": int(inner.setups),
            "filter_step": _stats_us(flt.times[1:]),
            "filter_first_step_us": float(flt.times[0] * 1e6),
            "filter_mean_us_from_result": float(res.filter_time / T * 1e6),
            "solve_time": _stats_us(traj.solve_time[1:]),
            "solver_called_steps": int(np.sum(traj.solver_iterations > 0)),
            "filter_step_solver_called": _stats_us(np.asarray(flt.times)[1:][traj.solver_iterations[1:] > 0]),
            "filter_step_solver_skipped": _stats_us(np.asarray(flt.times)[1:][traj.solver_iterations[1:] == 0]),
            "planner_step": _stats_us(pl.times),
            "planner_mean_us_from_result": float(res.planner_time / T * 1e6),
            "real_time_factor": float(res.real_time_factor),
            "uncertified_steps": int(res.uncertified_steps),
        })
    base_row = rows[0]
    for r in rows:
        r["filter_median_ratio_to_first"] = _ratio(r["filter_step"]["median_us"], base_row["filter_step"]["median_us"])
        r["solve_median_ratio_to_first"] = _ratio(r["solve_time"]["median_us"], base_row["solve_time"]["median_us"])
        r["planner_median_ratio_to_first"] = _ratio(r["planner_step"]["median_us"], base_row["planner_step"]["median_us"])
        r["filter_osqp_median_ratio_to_first"] = _ratio(r["filter_step_solver_called"]["median_us"],
                                                        base_row["filter_step_solver_called"]["median_us"])
    big = next((r for r in rows if r["n"] == 100), None)
    target: dict[str, Any] = {"target": f"< {TARGET_N100_MEDIAN_US:g} us median filter step at n = 100"}
    if big is None:
        target.update(measured=None, met=None, note=f"n = 100 not run in {cfg.mode} mode")
    else:
        m = big["filter_step"]["median_us"]
        mo = big["filter_step_solver_called"]["median_us"]
        target.update(measured=m, met=bool(m < TARGET_N100_MEDIAN_US), median_us_on_osqp_steps=mo,
                      met_on_osqp_steps=bool(mo < TARGET_N100_MEDIAN_US) if np.isfinite(mo) else None)
    return {
        "grid_spacing_m": GRID_SPACING,
        "obstacle_radius_m": OBSTACLE_RADIUS,
        "goal_distance_m": GOAL_DISTANCE,
        "corridor_ahead_m": CORRIDOR_AHEAD,
        "corridor_side_m": CORRIDOR_SIDE,
        "simulated_seconds": cfg.scaling_seconds,
        "seed": SCALING_SEED,
        "ratio_baseline_n": base_row["n"],
        "rows": rows,
        "targets": {"n100_filter_median_us": target},
    }


# ---- d: scaling curve and long-flight memory, one subprocess per point -------------------


def peak_rss_mib() -> float:
    """This process's peak resident memory, MiB.

    Linux: VmHWM of /proc/self/status, the high-water mark of this process's own memory
    since exec. ``getrusage(...).ru_maxrss`` is not used there: Linux carries it over
    fork and exec, so a child of a large ``safeform bench`` process reported the parent's
    peak (303 MiB for every point) instead of its own. Elsewhere ru_maxrss is the fallback.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


#: Section d's world: ``safeform generate forest --seed FOREST_SEED --agents n --formation grid``.
FOREST_SEED = 5
#: Section d's targets (issue 16): real-time factor at the largest n, and growth of the wall
#: time per simulated second from n = GROWTH_FROM to the largest n.
TARGET_CURVE_RTF = 1.0
TARGET_CURVE_GROWTH = 12.0
GROWTH_FROM = 100


def forest_scenario(n: int, seconds: float) -> Scenario:
    """The world of ``safeform generate forest --seed 5 --agents n --formation grid --t-max seconds``."""
    from safeform.world.generate import GenerateParams, generate_scenario

    return scenario_from_dict(generate_scenario(GenerateParams(kind="forest", seed=FOREST_SEED, agents=n,
                                                               formation="grid", t_max=seconds)))


def measure_point(n: int, seconds: float, n_obstacles: int, record_every: int = 1,
                  filter_kind: str = "qp", stop_at_arrival: bool = True, world: str = "spheres") -> dict[str, Any]:
    """Fly ``scaling_scenario(n)`` (``n_obstacles`` spheres) or, with ``world="forest"``,
    :func:`forest_scenario` for ``seconds`` in *this* process and measure it: filter and
    planner cost per step (us), real-time factor, and this process's peak RSS (MiB)
    before and after; ``stop_at_arrival=False`` flies the whole ``seconds`` even after the
    leader reaches the goal. Meant to run in a fresh subprocess (:func:`run_point`), where
    the peak belongs to this run alone."""
    base = load_scenario(SCENARIO_PATH)
    rss_start = peak_rss_mib()
    s = forest_scenario(n, seconds) if world == "forest" else scaling_scenario(n, base, seconds, n_obstacles=n_obstacles)
    s = s.with_overrides(filter={"kind": filter_kind},
                         simulation={"record_every": int(record_every), "stop_at_arrival": bool(stop_at_arrival)})
    rss_before = peak_rss_mib()
    res, flt, pl, _ = _timed_simulate(s)
    rss_after = peak_rss_mib()
    traj = res.trajectory
    record_bytes = sum(np.asarray(getattr(traj, f)).nbytes for f in
                       ("t", "p", "v", "v_nom", "filter_status", "slack", "active_rows", "intervention",
                        "solver_iterations", "solve_time", "target"))
    inner = getattr(flt, "inner", None)
    layout = getattr(inner, "layout", None)
    return {
        "n": n, "obstacles": len(s.obstacles), "filter": filter_kind, "record_every": int(record_every), "world": world,
        "simulated_seconds": float(res.steps * traj.dt) if res.steps else float(traj.t[-1] + traj.dt),
        "steps": int(res.steps or traj.T), "rows": int(traj.T),
        "safety_rows": int(layout.M) if layout is not None else None,
        "filter_step": _stats_us(flt.times[1:]),
        "planner_step": _stats_us(pl.times),
        "real_time_factor": float(res.real_time_factor),
        "wall_seconds": float(res.wall_time),
        "uncertified_steps": int(res.uncertified_steps),
        "record_mib": record_bytes / 2**20,
        "peak_rss_mib_at_start": rss_start,
        "peak_rss_mib_before_flight": rss_before,
        "peak_rss_mib": rss_after,
    }


def _point_main() -> None:  # pragma: no cover - the body of run_point's subprocess
    args = json.loads(sys.argv[1])
    print("SAFEFORM-POINT " + json.dumps(_jsonable(measure_point(**args))), flush=True)


def run_point(timeout: float | None = None, **kwargs) -> dict[str, Any]:
    """:func:`measure_point` in a fresh Python subprocess; returns its dict, with
    ``process_wall_seconds`` and, on failure, ``error`` (the last line of its stderr)."""
    code = "from safeform.workflows.bench import _point_main; _point_main()"
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], capture_output=True, text=True,
                              timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {**kwargs, "error": f"timed out after {timeout} s"}
    wall = time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("SAFEFORM-POINT "):
            out = json.loads(line[len("SAFEFORM-POINT "):])
            out["process_wall_seconds"] = wall
            return out
    err = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
    return {**kwargs, "error": err, "process_wall_seconds": wall}


def bench_scaling_curve(cfg: BenchConfig, kept_memory: dict | None = None) -> dict[str, Any]:
    """Section d: the scaling curve (qp filter) and the long-flight memory check.

    ``kept_memory``: a memory part measured earlier (``d["memory"]`` of a bench.json) to
    keep instead of flying the long flights again (they take most of section d's time).
    """
    curves = {kind: _curve(cfg, kind) for kind in cfg.curve_filters}
    first = curves[cfg.curve_filters[0]]
    extra = {"curves": curves, "targets": _curve_targets(curves)}
    if kept_memory is not None:
        return {"curve": first, **extra, "memory": kept_memory}
    memory = [run_point(n=cfg.memory_n, seconds=cfg.memory_seconds, n_obstacles=cfg.curve_obstacles,
                        record_every=k, filter_kind=cfg.memory_filter, stop_at_arrival=False)
              for k in cfg.memory_record_every]
    # the qp filter's own memory at the same n, from a short flight of each kind
    short = {kind: run_point(n=cfg.memory_n, seconds=cfg.curve_seconds, n_obstacles=cfg.curve_obstacles,
                             record_every=max(cfg.memory_record_every), filter_kind=kind)
             for kind in ("none", "qp")}
    qp_extra = None
    if all("error" not in v for v in short.values()):
        qp_extra = short["qp"]["peak_rss_mib"] - short["none"]["peak_rss_mib"]
    return {
        "curve": first, **extra,
        "memory": {"n": cfg.memory_n, "seconds": cfg.memory_seconds, "filter": cfg.memory_filter,
                   "runs": memory, "short_runs": short, "qp_extra_peak_rss_mib": qp_extra},
    }


def _curve(cfg: BenchConfig, kind: str) -> dict[str, Any]:
    """One filter's points of the scaling curve in the forest world, each in its own subprocess."""
    points = [run_point(n=n, seconds=cfg.curve_seconds, n_obstacles=0, filter_kind=kind, world="forest")
              for n in cfg.curve_n]
    ok = [p for p in points if "error" not in p]
    for p in ok:
        p["filter_median_ratio_to_first"] = _ratio(p["filter_step"]["median_us"], ok[0]["filter_step"]["median_us"])
        p["wall_per_simulated_second"] = _ratio(p["wall_seconds"], p["simulated_seconds"])
    return {"seconds": cfg.curve_seconds, "world": f"safeform generate forest --seed {FOREST_SEED} --agents n "
            f"--formation grid --t-max {cfg.curve_seconds:g}", "filter": kind, "points": points}


def _curve_targets(curves: dict[str, dict]) -> dict[str, dict[str, Any]]:
    """Per filter: real-time factor at the largest n (>= 1) and the growth of the wall time per
    simulated second from n = GROWTH_FROM to it (<= 12x); met None where a point is missing."""
    out: dict[str, dict[str, Any]] = {}
    for kind, cv in curves.items():
        pts = {p["n"]: p for p in cv["points"]}
        big = max(pts)
        top = pts[big]
        rtf = top.get("real_time_factor")
        out[f"{kind}_rtf_n{big}"] = {"target": f">= {TARGET_CURVE_RTF:g} at n = {big}, {kind}", "measured": rtf,
                                     "met": None if rtf is None else bool(rtf >= TARGET_CURVE_RTF)}
        base = pts.get(GROWTH_FROM)
        growth = (float("nan") if base is None or "error" in base or "error" in top
                  else _ratio(top["wall_per_simulated_second"], base["wall_per_simulated_second"]))
        out[f"{kind}_growth_{GROWTH_FROM}_to_{big}"] = _ratio_target(
            f"<= {TARGET_CURVE_GROWTH:g}x wall per simulated second, n = {GROWTH_FROM} -> {big}, {kind}", growth,
            TARGET_CURVE_GROWTH)
    return out


def render_scaling_markdown(d: dict, mode: str) -> list[str]:
    """The section d lines of bench.md."""
    mem = d["memory"]
    L = ["## d. Scaling curve: filter cost, real-time factor and peak memory against n", ""]
    for cv in d.get("curves", {"qp": d["curve"]}).values():
        L.extend(_render_curve(cv))
    for name, t in d.get("targets", {}).items():
        L.append(f"- {name}: {t['target']}: measured {_f(t['measured'])}, {_met(t['met'])}")
    if d.get("targets"):
        L.append("")
    L.append(f"### Memory of a long flight: {mem['n']} agents, {mem['seconds']:g} s at dt = 1 ms")
    L.append("")
    L.append(f"Measured, not estimated: each row below flew the whole {mem['seconds']:g} s (the leader does not "
             f"stop at the goal) in its own subprocess, with the **{mem['filter']}** filter, the planner, the loop "
             "and the record at full length. Peak RSS includes the temporaries made when the record is assembled "
             "into a Trajectory at the end of the loop.")
    L.append("")
    L.append("| record_every | steps | rows | record arrays (MiB) | peak RSS before / after flight (MiB) | wall (s) "
             "| uncertified steps |")
    L.append("|---:|---:|---:|---:|---:|---:|---:|")
    for r in mem["runs"]:
        if "error" in r:
            L.append(f"| {r.get('record_every')} | failed: {r['error']} | | | | | |")
            continue
        L.append(f"| {r['record_every']} | {r['steps']} | {r['rows']} | {_f(r['record_mib'])} | "
                 f"{_f(r['peak_rss_mib_before_flight'])} / {_f(r['peak_rss_mib'])} | {_f(r['wall_seconds'])} | "
                 f"{r.get('uncertified_steps', '')} |")
    L.append("")
    sh = mem["short_runs"]
    if mem["qp_extra_peak_rss_mib"] is not None:
        L.append(f"Short flights ({cv['seconds']:g} s, n = {mem['n']}, record_every {sh['qp']['record_every']}): peak RSS "
                 f"{_f(sh['none']['peak_rss_mib'])} MiB with none, {_f(sh['qp']['peak_rss_mib'])} MiB with qp: the qp "
                 f"filter itself adds {_f(mem['qp_extra_peak_rss_mib'])} MiB"
                 + ("; the rest of the long flight's peak is the record." if mem["filter"] == "qp" else
                    f". The {mem['seconds']:g} s flight above used {mem['filter']}, so its peak with qp is an estimate: "
                    "that row plus this difference."))
    else:
        L.append("The short comparison flights failed: " + "; ".join(f"{k}: {v.get('error')}" for k, v in sh.items()))
    if mode == "quick":
        L.append("")
        L.append("(quick mode: small n and short flights, a smoke run, not for the record.)")
    L.append("")
    return L


def _render_curve(cv: dict) -> list[str]:
    """One filter's scaling table of section d."""
    world = cv.get("world") or f"n agents on a grid (as in c) among {cv.get('obstacles')} random spheres"
    L = [f"### {cv['filter']}", ""]
    L.append(f"World: {world}; {cv['seconds']:g} s simulated with the {cv['filter']} filter, every point in its "
             "own Python subprocess; peak RSS is that process's own peak (VmHWM) after the flight (the interpreter "
             "and imports included; the value before the flight is shown beside it). Wall per simulated second: "
             "planner, filter, dynamics and record.")
    L.append("")
    L.append("| n | obstacles | safety rows | filter step median / p99 (us) | planner step median (us) "
             "| real-time factor | wall per simulated s | peak RSS before / after flight (MiB) | uncertified "
             "| process wall (s) |")
    L.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for p in cv["points"]:
        if "error" in p:
            L.append(f"| {p['n']} | | | failed: {p['error']} | | | | | | |")
            continue
        L.append(f"| {p['n']} | {p['obstacles']} | {_f(p['safety_rows'])} | {_f(p['filter_step']['median_us'])} / "
                 f"{_f(p['filter_step']['p99_us'])} | {_f(p['planner_step']['median_us'])} | "
                 f"{_f(p['real_time_factor'])} | {_f(p.get('wall_per_simulated_second'))} | "
                 f"{_f(p['peak_rss_mib_before_flight'])} / {_f(p['peak_rss_mib'])} | "
                 f"{p['uncertified_steps']} | {_f(p['process_wall_seconds'])} |")
    L.append("")
    return L


def _kept_section(json_path: Path, key: str) -> dict | None:
    """Section ``key`` of an existing bench.json, or None."""
    try:
        return json.loads(json_path.read_text(encoding="utf-8")).get(key)
    except (OSError, ValueError, AttributeError):
        return None


def run_scaling_only(out_dir: Path, quick: bool = False, keep_memory: bool = False) -> Path:
    """Run section d alone and merge it into ``out_dir/bench.json`` (kept sections a-c
    stay as they were measured); rewrite bench.md. Returns the path of bench.md.

    ``keep_memory``: re-measure only the curve; the long-flight memory part of the
    existing section d is kept as it was measured (it is the slow part)."""
    out_dir = Path(out_dir)
    cfg = BenchConfig.make(quick)
    start = time.perf_counter()
    info = machine_info(cfg.mode)
    kept = None
    if keep_memory:
        prev = _kept_section(out_dir / "bench.json", "d") or {}
        kept = prev.get("memory")
        if kept is not None:
            kept.setdefault("measured_on", prev.get("machine", {}).get("date", "an earlier run"))
    d = bench_scaling_curve(cfg, kept)
    d["machine"] = info
    d["measured_at"] = info["date"]
    d["wall_seconds"] = time.perf_counter() - start
    json_path, md_path = out_dir / "bench.json", out_dir / "bench.md"
    data: dict[str, Any] = {}
    if json_path.is_file():
        try:
            data = json.loads(json_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            data = {}
    data["d"] = _jsonable(d)
    if isinstance(data.get("targets"), dict):
        data["targets"] = {k: t for k, t in data["targets"].items() if not k.startswith("d.")}
        data["targets"].update({f"d.{k}": t for k, t in d["targets"].items()})
    if all(k in data for k in ("a", "b", "c", "machine")):
        md = render_markdown(data)
    else:
        md = "\n".join(["# safeform benchmarks (scaling only)", "", f"- date: {info['date']}, mode {cfg.mode}",
                        f"- machine: {info['platform']}, CPU {info['cpu_model']}, {info['cpu_count']} cores", ""]
                       + render_scaling_markdown(data["d"], cfg.mode))
    atomic_write_text(json_path, json.dumps(_jsonable(data), indent=2, allow_nan=True) + "\n")
    atomic_write_text(md_path, md)
    return md_path


# ---- e. start-up weight of ``safeform validate`` ----------------------------------------

#: ``safeform validate`` may take at most this multiple of the import floor's wall time.
TARGET_VALIDATE_OVER_FLOOR = 1.3
#: Modules ``safeform validate`` and ``--help`` must not load.
HEAVY_MODULES = ("numba", "osqp", "casadi", "cvxpy", "meshcat", "matplotlib", "dask", "distributed")
#: What each timed subprocess runs (``{scenario}`` is filled in).
_STARTUP_COMMANDS = {
    "floor": ["-c", "import numpy, yaml, pydantic"],
    "floor_with_a_model": ["-c", "import numpy, yaml\nfrom pydantic import BaseModel\nclass M(BaseModel):\n    x: int"],
    "validate": ["-m", "safeform", "validate", "{scenario}"],
    "help": ["-m", "safeform", "--help"],
}
_HEAVY_PROBE = (
    "import runpy, sys\n"
    "sys.argv = ['safeform', 'validate', sys.argv[1]]\n"
    "try:\n    runpy.run_module('safeform', run_name='__main__')\nexcept SystemExit:\n    pass\n"
    "print('heavy:' + ','.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))))\n"
)


def bench_validate_weight(scenario_path: Path, repeats: int) -> dict[str, Any]:
    """Section e: wall time of ``safeform validate`` beside the import floor, in subprocesses.

    The floor is a Python that imports numpy, yaml and pydantic. ``import pydantic`` alone
    loads little (pydantic imports lazily; its schema machinery and its plugin scan of
    the installed packages come with the first model), so a second floor also defines
    one pydantic model: the least any use of pydantic costs. The commands run interleaved, ``repeats`` rounds, so a
    change of the machine's load reaches all of them alike; medians in seconds.
    """
    root = Path(__file__).resolve().parents[2]
    cmds = {k: [sys.executable, *(a.format(scenario=scenario_path) for a in v)] for k, v in _STARTUP_COMMANDS.items()}
    times: dict[str, list[float]] = {k: [] for k in cmds}
    with tempfile.TemporaryDirectory(prefix="safeform-pycache-") as cache:
        # Bytecode is cached as after an install (PYTHONDONTWRITEBYTECODE would make every
        # run compile safeform anew), but in a folder of its own, not in the source tree.
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = cache
        for _ in range(repeats + 1):  # the first round compiles and warms the file cache; dropped
            for k, cmd in cmds.items():
                t0 = time.perf_counter()
                subprocess.run(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
                times[k].append(time.perf_counter() - t0)
        probe = subprocess.run([sys.executable, "-c", _HEAVY_PROBE.format(heavy=HEAVY_MODULES), str(scenario_path)],
                               cwd=root, env=env, capture_output=True, text=True, check=True)
    med = {k: float(np.median(v[1:])) for k, v in times.items()}
    line = next(ln for ln in reversed(probe.stdout.splitlines()) if ln.startswith("heavy:"))
    heavy = [m for m in line.removeprefix("heavy:").split(",") if m]
    ratio = _ratio(med["validate"], med["floor"])
    return {
        "scenario": Path(scenario_path).name,
        "repeats": repeats,
        "commands": {k: " ".join(v) for k, v in _STARTUP_COMMANDS.items()},
        "median_s": med,
        "samples_s": {k: v[1:] for k, v in times.items()},
        "validate_over_floor": ratio,
        "validate_over_floor_with_a_model": _ratio(med["validate"], med["floor_with_a_model"]),
        "heavy_modules_loaded_by_validate": heavy,
        "targets": {"validate_over_floor": _ratio_target(f"<= {TARGET_VALIDATE_OVER_FLOOR:g}x the import floor",
                                                         ratio, TARGET_VALIDATE_OVER_FLOOR)},
    }


def _ratio_target(text: str, ratio: float, limit: float) -> dict[str, Any]:
    """A target of the form ``ratio <= limit`` (met None when the ratio could not be measured)."""
    return {"target": text, "measured": ratio, "met": bool(ratio <= limit) if np.isfinite(ratio) else None}


def render_validate_markdown(e: dict) -> list[str]:
    """The section e lines of bench.md."""
    m = e["median_s"]
    L = ["## e. Start-up weight of `safeform validate`", ""]
    L.append(f"Wall time of one Python subprocess per command, median of {e['repeats']} interleaved rounds "
             f"(after one warm-up round that also caches the bytecode, in a temporary folder), on {e['scenario']}.")
    L.append("")
    L.append("| command | median (s) | / floor |")
    L.append("|---|---:|---:|")
    labels = {"floor": "floor: `import numpy, yaml, pydantic`",
              "floor_with_a_model": "floor with one pydantic model defined (`class M(BaseModel): x: int`)",
              "validate": f"`safeform validate {e['scenario']}`", "help": "`safeform --help`"}
    for k, label in labels.items():
        L.append(f"| {label} | {_f(m[k])} | {_f(_ratio(m[k], m['floor']))} |")
    L.append("")
    L.append(f"validate takes {_f(e['validate_over_floor'])}x the floor, {_f(e['validate_over_floor_with_a_model'])}x "
             "the floor with one pydantic model. "
             f"Heavy modules loaded by validate: {', '.join(e['heavy_modules_loaded_by_validate']) or 'none'}.")
    L.append("")
    return L


# ---- f: post-processing memory and time of whole plans, one subprocess per plan ------------

#: Targets of section f (issue 12): peak RSS (MiB) of a plan with all artefacts, and the
#: post-processing (everything after the flight) as a multiple of the loop's time.
TARGET_PLAN400_PEAK_MIB = 1024.0
TARGET_PLAN400_POST_RATIO = 2.0
TARGET_LONG100_PEAK_MIB = 2048.0
#: Issue 16: a 1000-agent, 10 s flight at record_every 10, post-processing included.
TARGET_SWARM1000_PEAK_MIB = 4096.0


def _plan_main() -> None:  # pragma: no cover - the body of run_plan_point's subprocess
    """``safeform plan SCENARIO --out DIR --quiet`` in this process, with the loop timed:
    simulate is wrapped before anything imports it, so the post-processing (summary,
    audit, figures, report, playback, the files) is what follows its return."""
    args = json.loads(sys.argv[1])
    import safeform.sim.loop as loop

    inner = loop.simulate
    marks: dict[str, float] = {}

    def timed(*a, **kw):
        res = inner(*a, **kw)
        marks["loop_end"] = time.perf_counter()
        marks["loop_wall"] = float(res.wall_time)
        marks["rss_after_loop"] = peak_rss_mib()
        marks["steps"] = int(res.steps or res.trajectory.T)
        marks["rows"] = int(res.trajectory.T)
        return res

    loop.simulate = timed
    import runpy

    rss0 = peak_rss_mib()
    # the command itself, as `python -m safeform plan ...` runs it (no import of the CLI
    # from this layer: workflows sit below cli)
    sys.argv = ["safeform", "plan", args["scenario"], "--out", args["out"], "--quiet"] + list(args.get("flags", []))
    try:
        runpy.run_module("safeform", run_name="__main__", alter_sys=True)
        rc = 0
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    end = time.perf_counter()
    out = {"exit_code": rc, "peak_rss_mib_at_start": rss0, "peak_rss_mib": peak_rss_mib()}
    if "loop_end" in marks:
        out.update(loop_seconds=marks["loop_wall"], post_seconds=end - marks["loop_end"],
                   peak_rss_mib_after_loop=marks["rss_after_loop"], steps=marks["steps"], rows=marks["rows"])
    print("SAFEFORM-PLAN " + json.dumps(_jsonable(out)), flush=True)


def run_plan_point(scenario: Path, out: Path, timeout: float | None = None,
                   flags: tuple[str, ...] = ()) -> dict[str, Any]:
    """A whole ``safeform plan`` (all artefacts, unless ``flags`` holds ``--no-artifacts``)
    in a fresh subprocess: its own peak RSS (VmHWM), the loop's wall time and the
    post-processing wall time."""
    code = "from safeform.workflows.bench import _plan_main; _plan_main()"
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", code, json.dumps({"scenario": str(scenario), "out": str(out),
                                                                    "flags": list(flags)})],
                              capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    wall = time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("SAFEFORM-PLAN "):
            res = json.loads(line[len("SAFEFORM-PLAN "):])
            res["process_wall_seconds"] = wall
            if res.get("loop_seconds"):
                res["post_to_loop_ratio"] = res["post_seconds"] / res["loop_seconds"]
            return res
    err = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
    return {"error": err, "process_wall_seconds": wall}


def bench_plans(cfg: BenchConfig, work: Path) -> dict[str, Any]:
    """Section f: three whole plans with every artefact, each in its own subprocess.

    (1) a generated forest, ``safeform generate forest --seed 5 --agents N --formation
    grid --t-max T``: peak RSS <= 1 GiB and post-processing <= 2x the loop's time;
    (2) the long flight of section d (n agents, 60 s, no stop at the goal) with
    ``record_every: 10``: peak RSS <= 2 GiB; (3) the same forest with 1000 agents, 10 s,
    ``record_every: 10`` (issue 16): peak RSS <= 4 GiB. Scenario files and run folders go
    to ``work``.
    """
    from safeform.sim.runfolder import scenario_yaml

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)

    def forest_plan(n: int, t: float, name: str, record_every: int = 1) -> dict[str, Any]:
        path = work / f"{name}.yaml"
        gen = subprocess.run([sys.executable, "-m", "safeform", "generate", "forest", "--seed", "5", "--agents",
                              str(n), "--formation", "grid", "--t-max", f"{t:g}", "-o", str(path)],
                             capture_output=True, text=True, check=False)
        if gen.returncode != 0:
            r: dict[str, Any] = {"error": (gen.stderr.strip().splitlines() or ["generate failed"])[-1]}
        else:
            if record_every > 1:
                sc = load_scenario(path).with_overrides(simulation={"record_every": record_every})
                atomic_write_text(path, scenario_yaml(sc, "safeform bench, section f"))
            r = run_plan_point(path, work / f"run_{name}")
        r.update(agents=n, t_max=t, record_every=record_every,
                 command=f"safeform generate forest --seed 5 --agents {n} --formation grid --t-max {t:g}"
                         + (f"; record_every: {record_every}" if record_every > 1 else "") + "; safeform plan (all artefacts)")
        return r

    n_forest, t_forest = (40, 0.3) if cfg.mode == "quick" else (400, 1.0)
    a = forest_plan(n_forest, t_forest, f"forest{n_forest}")
    # the floor of the ratio: the same plan without figures, report and playback (summary,
    # the independent audit and the core files only)
    floor = run_plan_point(work / f"forest{n_forest}.yaml", work / f"run_forest{n_forest}_core", flags=("--no-artifacts",))
    a["core_only"] = {k: floor.get(k) for k in ("loop_seconds", "post_seconds", "post_to_loop_ratio", "exit_code",
                                                 "error") if k in floor}
    long_sc = scaling_scenario(cfg.memory_n, load_scenario(SCENARIO_PATH), cfg.memory_seconds,
                               n_obstacles=cfg.curve_obstacles)
    long_sc = long_sc.with_overrides(simulation={"record_every": 10, "stop_at_arrival": False})
    long_path = work / f"long{cfg.memory_n}.yaml"
    atomic_write_text(long_path, scenario_yaml(long_sc, "safeform bench, section f"))
    b = run_plan_point(long_path, work / "run_long")
    b.update(agents=cfg.memory_n, t_max=cfg.memory_seconds, record_every=10, obstacles=cfg.curve_obstacles)
    n_swarm, t_swarm = (60, 1.0) if cfg.mode == "quick" else (1000, 10.0)
    c = forest_plan(n_swarm, t_swarm, f"swarm{n_swarm}", record_every=10)

    def met(x, ok):
        return None if x is None else bool(ok(x))

    targets = {
        "forest_peak_rss": {"target": f"<= {TARGET_PLAN400_PEAK_MIB:g} MiB peak RSS, {n_forest} agents, all artefacts",
                            "measured": a.get("peak_rss_mib"),
                            "met": met(a.get("peak_rss_mib"), lambda x: x <= TARGET_PLAN400_PEAK_MIB)},
        "forest_post_ratio": {"target": f"post-processing <= {TARGET_PLAN400_POST_RATIO:g}x the loop's time",
                              "measured": a.get("post_to_loop_ratio"),
                              "met": met(a.get("post_to_loop_ratio"), lambda x: x <= TARGET_PLAN400_POST_RATIO)},
        "long_peak_rss": {"target": f"<= {TARGET_LONG100_PEAK_MIB:g} MiB peak RSS, {cfg.memory_n} agents, "
                                    f"{cfg.memory_seconds:g} s, record_every 10, all artefacts",
                          "measured": b.get("peak_rss_mib"),
                          "met": met(b.get("peak_rss_mib"), lambda x: x <= TARGET_LONG100_PEAK_MIB)},
        "swarm_peak_rss": {"target": f"<= {TARGET_SWARM1000_PEAK_MIB:g} MiB peak RSS, {n_swarm} agents, "
                                     f"{t_swarm:g} s, record_every 10, all artefacts",
                           "measured": c.get("peak_rss_mib"),
                           "met": met(c.get("peak_rss_mib"), lambda x: x <= TARGET_SWARM1000_PEAK_MIB)},
    }
    return {"forest": a, "long": b, "swarm": c, "targets": targets}


def render_plans_markdown(e: dict, mode: str) -> list[str]:
    """The section f lines of bench.md."""
    L = ["## f. Whole plans at scale: peak memory and post-processing time", ""]
    L.append("Each row is one `safeform plan SCENARIO --out DIR` with every artefact (summary, audit, figures, "
             "report, playback), in its own Python subprocess. Peak RSS is that process's VmHWM (imports and "
             "the flight included; after the loop in brackets). Post-processing is the wall time from the "
             "end of the flight to the end of the command; the loop's time is the simulation's own.")
    L.append("")
    L.append("| plan | steps / rows | loop (s) | post-processing (s) | post / loop | peak RSS (MiB) | exit |")
    L.append("|---|---:|---:|---:|---:|---:|---:|")
    rows = [("forest", f"forest, {e['forest'].get('agents')} agents, {_f(e['forest'].get('t_max'))} s"),
            ("long", f"grid, {e['long'].get('agents')} agents, {_f(e['long'].get('t_max'))} s, record_every 10")]
    if "swarm" in e:  # bench.json files from before the swarm row
        rows.append(("swarm", f"forest, {e['swarm'].get('agents')} agents, {_f(e['swarm'].get('t_max'))} s, "
                              "record_every 10"))
    for key, label in rows:
        r = e[key]
        if "error" in r:
            L.append(f"| {label} | failed: {r['error']} | | | | | |")
            continue
        L.append(f"| {label} | {r.get('steps')} / {r.get('rows')} | {_f(r.get('loop_seconds'))} | "
                 f"{_f(r.get('post_seconds'))} | {_f(r.get('post_to_loop_ratio'))} | {_f(r.get('peak_rss_mib'))} "
                 f"({_f(r.get('peak_rss_mib_after_loop'))}) | {r.get('exit_code')} |")
    core = e["forest"].get("core_only") or {}
    if core.get("post_seconds") is not None:
        L.append("")
        L.append(f"The forest's floor, the same plan with `--no-artifacts` (the summary's per-sample limit checks, "
                 f"the independent audit's exact geometry and the core files; no figures, report or playback): "
                 f"loop {_f(core.get('loop_seconds'))} s, post-processing {_f(core.get('post_seconds'))} s, "
                 f"{_f(core.get('post_to_loop_ratio'))}x the loop. Checking every sample twice (1001 rows x "
                 f"{e['forest'].get('agents')} agents against each obstacle's exact shape and every nearby pair) "
                 "costs more than flying them once the loop is compiled.")
    if mode == "quick":
        L.append("")
        L.append("(quick mode: a 40-agent forest, a 10-agent flight and a 60-agent swarm, a smoke run; the targets are "
                 "for the full sizes.)")
    L.append("")
    return L


# ---- g: the cost of the artefacts: plan with every artefact against --no-artifacts ------

#: Target of section g (issue 14): ``safeform plan`` with every artefact takes at most this
#: multiple of ``--no-artifacts``, same scenario, same machine, same run of the bench.
TARGET_ARTIFACTS_OVER_CORE = 1.5


def bench_plan_artifacts(scenario_path: Path, repeats: int) -> dict[str, Any]:
    """Section g: wall time of ``safeform plan SCENARIO --quiet`` with every artefact and with
    ``--no-artifacts``, each in a fresh subprocess, ``repeats`` interleaved rounds after a
    warm-up round of each (which fills the compiled-kernel cache); medians in seconds."""
    root = Path(__file__).resolve().parents[2]
    modes = {"no_artifacts": ["--no-artifacts"], "all_artifacts": []}
    times: dict[str, list[float]] = {k: [] for k in modes}
    codes: dict[str, list[int]] = {k: [] for k in modes}
    with tempfile.TemporaryDirectory(prefix="safeform-bench-g-") as work:
        for rnd in range(repeats + 1):  # round 0 warms the kernel and file caches; dropped
            for k, extra in modes.items():
                cmd = [sys.executable, "-m", "safeform", "plan", str(scenario_path), "--quiet", "--force",
                       "--out", str(Path(work) / f"{k}-{rnd}"), *extra]
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
                times[k].append(time.perf_counter() - t0)
                codes[k].append(proc.returncode)
    med = {k: float(np.median(v[1:])) for k, v in times.items()}
    ratio = _ratio(med["all_artifacts"], med["no_artifacts"])
    return {
        "scenario": Path(scenario_path).name,
        "repeats": repeats,
        "median_s": med,
        "samples_s": {k: v[1:] for k, v in times.items()},
        "exit_codes": codes,
        "artifacts_over_core": ratio,
        "targets": {"artifacts_over_core": _ratio_target(
            f"plan with every artefact <= {TARGET_ARTIFACTS_OVER_CORE:g}x --no-artifacts", ratio, TARGET_ARTIFACTS_OVER_CORE)},
    }


def render_artifacts_markdown(g: dict) -> list[str]:
    """The section g lines of bench.md."""
    m = g["median_s"]
    L = ["## g. What the artefacts cost: `safeform plan` with and without them", ""]
    L.append(f"`safeform plan {g['scenario']} --quiet` (the paper planner, the qp filter) in a fresh Python "
             f"subprocess per run, with every artefact (figures, report.html, playback.html) and with "
             f"`--no-artifacts`; median of {g['repeats']} interleaved rounds after one warm-up round of each, which "
             "fills the compiled-kernel cache. The figures are drawn on two cores (part in a forked child, "
             "`safeform.present.figure_jobs`), so the ratio also depends on how busy the other core is: compare the "
             "load averages in the header.")
    L.append("")
    L.append("| command | median (s) | samples (s) | / --no-artifacts |")
    L.append("|---|---:|---|---:|")
    for k, label in (("no_artifacts", "`--no-artifacts`"), ("all_artifacts", "every artefact")):
        L.append(f"| {label} | {_f(m[k])} | {', '.join(_f(x) for x in g['samples_s'][k])} "
                 f"| {_f(_ratio(m[k], m['no_artifacts']))} |")
    L.append("")
    return L


# ---- report ----------------------------------------------------------------------------


def _f(x, digits: int = 3) -> str:
    return fmt_number(x, digits, none="n/a", inf=("n/a", "n/a"), whole_above=True)  # the one formatter


def _met(m) -> str:
    return "not measured" if m is None else ("met" if m else "NOT met")


def _meaning(a: dict, b: dict, c: dict) -> str:
    """The 'what the numbers mean' paragraph, worded from the measured numbers."""
    od = a["osqp_direct"]
    tot, sol = od["whole_step"]["median_us"], od["solve_time"]["median_us"]
    outside = 1.0 - _ratio(sol, tot)
    pr = a["cvxpy_parametric"]
    runs = b["runs"]
    qp = runs["qp"]
    parts = [
        f"On {a['scenario']} (n = {a['n_agents']}, {a['safety_rows']} safety rows laid out) the median "
        f"OSQP-direct filter step is {_f(tot)} us. OSQP solves only the rows that can bind in the step and "
        f"the agents they involve (an exact reduction): a median of {_f(od['solved_rows']['median'])} rows "
        f"(max {od['solved_rows']['max']}) on the steps that called it. Of the step, {_f(100 * outside, 2)} % "
        f"lies outside the part the filter reports as `solve_time` (layout check, broad phase, re-checking "
        f"every row after the solve, Python around the calls). `solve_time` ({_f(sol)} us) holds evaluating "
        f"every row and the QP's vectors (one compiled call), `OSQP.update` (new constraint-matrix values, so "
        f"OSQP refactors its KKT matrix) and `OSQP.solve` with polishing (a median of "
        f"{_f(od['iterations']['median'])} iterations when called).",
    ]
    if np.isfinite(outside):
        parts.append(
            "For this small n the per-step overhead around the solver is the larger share of the step."
            if outside > 0.5 else
            "Even at this small n the `solve_time` part is the larger share of the step."
        )
    parts.append(
        f"cvxpy with parameters needs {_f(pr['whole_step']['median_us'])} us per step for the same rows "
        f"(all {a['safety_rows']} of them: its parameters fix the problem's shape), "
        f"of which cvxpy reports {_f(pr['solver_time']['median_us'])} us as OSQP's time: the rest is cvxpy "
        f"mapping parameters into the canonical problem and back, which the direct path avoids. OSQP direct is "
        f"{_f(a['speedup_vs_cvxpy_parametric'])}x faster per step (median) than cvxpy with parameters and "
        f"{_f(a['speedup_vs_cvxpy_rebuilt'])}x faster than rebuilding the problem in cvxpy each step."
    )
    budget = a["dt"] * 1e6 / TARGET_RTF
    none_planner = runs["none"]["planner_step"]["median_us"]
    parts.append(
        f"In the whole loop with the qp filter the filter takes {_f(100 * qp['filter_share_of_wall'], 2)} % of "
        f"the wall time and the planner {_f(100 * qp['planner_share_of_wall'], 2)} %; the clamp and none "
        f"baselines (real-time factor {_f(runs['clamp']['real_time_factor'])} and "
        f"{_f(runs['none']['real_time_factor'])}, against {_f(qp['real_time_factor'])} with qp) show what the "
        f"loop costs without the QP. With dt = {_f(a['dt'] * 1e3)} ms a real-time factor of {TARGET_RTF:g} "
        f"leaves {_f(budget)} us per step for planner, filter and recording together"
        + (f"; the planner alone takes {_f(none_planner)} us (median, none run), so that target is out of reach "
           f"whatever the filter costs." if none_planner >= budget else
           f"; the planner takes {_f(none_planner)} us of it (median, none run).")
    )
    rows = c["rows"]
    if len(rows) > 1:
        first, last = rows[0], rows[-1]
        growth = last["n"] / first["n"]
        text = (f"In the scaling runs the median filter step grows from {_f(first['filter_step']['median_us'])} us "
                f"at n = {first['n']} to {_f(last['filter_step']['median_us'])} us at n = {last['n']} "
                f"({_f(last['filter_median_ratio_to_first'])}x for {_f(growth)}x the agents)")
        fo, lo = first["filter_step_solver_called"]["median_us"], last["filter_step_solver_called"]["median_us"]
        if fo is not None and lo is not None and np.isfinite(fo) and np.isfinite(lo):
            text += (f", and on the steps that called OSQP from {_f(fo)} us to {_f(lo)} us "
                     f"({_f(last['filter_osqp_median_ratio_to_first'])}x)")
        else:
            text += "; OSQP was not called on every run, so only the all-steps figure compares"
        text += (". A ratio well below the growth in n means the fixed per-step overhead still dominates; a ratio "
                 "near or above it means the work that grows with the problem (rows grow with n K_obs plus the "
                 "pair set) has taken over.")
        parts.append(text)
    unc = [(r["n"], r["uncertified_steps"], r["steps"]) for r in rows if r["uncertified_steps"]]
    if unc:
        parts.append(
            "The uncertified column is a safety finding, not a speed one: in these random fields the filter "
            "could not certify " + ", ".join(f"{u} of {T} steps at n = {n}" for n, u, T in unc)
            + " (it used slack or fell back to braking)."
        )
    parts.append(
        "p99 and max are sensitive to other load on the machine (see the load averages in the header) and to "
        "garbage-collector pauses; the medians are the stable figures."
    )
    return " ".join(parts)


def _in_short(data: dict) -> list[str]:
    """Three or four plain lines: how many targets are met, and the headline numbers."""
    ts = data["targets"]
    met = sum(1 for t in ts.values() if t["met"])
    missed = [k for k, t in ts.items() if t["met"] is False]
    a, b = data["a"], data["b"]
    L = [f"- {met} of {len(ts)} targets met" + (f"; not met: {', '.join(missed)}." if missed else "."),
         f"- The QP filter's median step on {a['scenario']}: {_f(a['osqp_direct']['whole_step']['median_us'])} us; "
         f"the whole loop with it runs at {_f(b['runs']['qp']['real_time_factor'])}x real time."]
    if "g" in data:
        g = data["g"]
        L.append(f"- `safeform plan {g['scenario']}` takes {_f(g['median_s']['all_artifacts'])} s with every artefact, "
                 f"{_f(g['median_s']['no_artifacts'])} s without ({_f(g['artifacts_over_core'])}x).")
    return L


def render_markdown(data: dict) -> str:
    """bench.md from the bench.json data."""
    h, a, b, c = data["machine"], data["a"], data["b"], data["c"]
    L: list[str] = []
    L.append("# safeform benchmarks")
    L.append("")
    L.append(f"- date: {h['date']}")
    L.append(f"- mode: **{h['mode']}**" + (" (a smoke run, not for the record)" if h["mode"] == "quick" else ""))
    L.append(f"- machine: {h['platform']}, {h['machine']}, CPU {h['cpu_model']}, {h['cpu_count']} cores "
             f"({h['cpus_usable']} usable), load average at start {h['load_average_at_start']}, "
             f"at end {h.get('load_average_at_end', [])}")
    L.append("- measured sources (sha256): " + ", ".join(f"{k} {v}" for k, v in h["source_sha256"].items()))
    L.append(f"- versions: Python {h['python']}, numpy {h['numpy']}, scipy {h['scipy']}, osqp {h['osqp']}, "
             f"cvxpy {h['cvxpy']}, numba {h.get('numba', 'n/a')}; safeform {h['safeform_revision']}")
    L.append(f"- bench wall time: {data['bench_wall_seconds']:.1f} s")
    L.append("")
    dates = {k: data[k].get("measured_at") for k in SECTIONS if isinstance(data.get(k), dict)}
    kept = {k: v for k, v in dates.items() if v and v != h["date"]}
    if kept:
        L.append("Sections " + ", ".join(k for k in dates if k not in kept) + " were measured in this run; "
                 + "; ".join(f"{k} on {v}" for k, v in kept.items()) + " (kept from earlier runs, on the "
                 "same machine unless their own header says otherwise). Ratios are against baselines measured "
                 "in the same run as their section.")
    else:
        L.append("All numbers below were measured in this run; ratios are against baselines measured in this run.")
    L.append("")
    L.append("## In short")
    L.append("")
    L.extend(_in_short(data))
    L.append("")
    L.append("## What the numbers mean")
    L.append("")
    L.append(_meaning(a, b, c))
    L.append("")
    L.append("## Targets")
    L.append("")
    L.append("Every target of every section, once; the sections below give the measurements behind each.")
    L.append("")
    L.append("| target | measured | result |")
    L.append("|---|---:|---|")
    for name, t in data["targets"].items():
        L.append(f"| {name}: {t['target']} | {_f(t['measured'])} | {_met(t['met'])} |")
    L.append("")

    # a
    od, pr, rb = a["osqp_direct"], a["cvxpy_parametric"], a["cvxpy_rebuilt"]
    L.append(f"## a. Filter latency per step ({a['scenario']})")
    L.append("")
    first = a["record_first_osqp_call_s"]
    L.append(f"A closed-loop run with the qp filter ({a['record_total_seconds']:.3g} s simulated, n = {a['n_agents']}, "
             f"{a['safety_rows']} safety rows) was recorded; the recorded filter first called OSQP at t = "
             f"{_f(first)} s. The window of {a['steps']} steps from t = {a['window_start_s']:.3g} s to "
             f"{a['window_end_s']:.3g} s (p, v before the step, v_nom) was replayed through each form, a fresh "
             f"instance of each stepping through it in order. The cvxpy forms get the filter's own safety rows, "
             f"evaluated inside their timed step. The first step (OSQP setup / cvxpy compilation) is "
             f"excluded from the statistics and shown on its own.")
    L.append("")
    L.append("| form | steps | median (us) | p99 (us) | max (us) | first step (us) | median speed-up of OSQP direct |")
    L.append("|---|---:|---:|---:|---:|---:|---:|")
    L.append(f"| OSQP direct (`QPFilter.step`), whole step | {od['whole_step']['n']} | {_f(od['whole_step']['median_us'])} "
             f"| {_f(od['whole_step']['p99_us'])} | {_f(od['whole_step']['max_us'])} | {_f(od['first_step_us'])} | 1 |")
    L.append(f"| OSQP direct, `solve_time` | {od['solve_time']['n']} | {_f(od['solve_time']['median_us'])} "
             f"| {_f(od['solve_time']['p99_us'])} | {_f(od['solve_time']['max_us'])} | | |")
    for key, label in (("whole_step_solver_called", "steps that called OSQP"),
                       ("whole_step_solver_skipped", "steps that skipped OSQP (no row can bind)")):
        st = od[key]
        if st["n"] and st["n"] < od["whole_step"]["n"]:
            L.append(f"| OSQP direct, whole step, {label} | {st['n']} | {_f(st['median_us'])} | {_f(st['p99_us'])} "
                     f"| {_f(st['max_us'])} | | |")
    L.append(f"| cvxpy with parameters (OSQP), whole step | {pr['whole_step']['n']} | {_f(pr['whole_step']['median_us'])} "
             f"| {_f(pr['whole_step']['p99_us'])} | {_f(pr['whole_step']['max_us'])} | {_f(pr['first_step_us'])} "
             f"| {_f(a['speedup_vs_cvxpy_parametric'])}x |")
    L.append(f"| cvxpy with parameters, solver time (cvxpy `solver_stats`) | {pr['solver_time']['n']} "
             f"| {_f(pr['solver_time']['median_us'])} | {_f(pr['solver_time']['p99_us'])} "
             f"| {_f(pr['solver_time']['max_us'])} | | {_f(a['solver_speedup_vs_cvxpy_parametric'])}x (solver vs `solve_time`) |")
    L.append(f"| cvxpy rebuilt each step (OSQP), whole step | {rb['whole_step']['n']} | {_f(rb['whole_step']['median_us'])} "
             f"| {_f(rb['whole_step']['p99_us'])} | {_f(rb['whole_step']['max_us'])} | | {_f(a['speedup_vs_cvxpy_rebuilt'])}x |")
    L.append("")
    L.append(f"OSQP direct: OSQP was called on {od['solver_called_steps']} of {od['whole_step']['n']} steps, "
             f"median {_f(od['iterations']['median'])} iterations when called (max {od['iterations']['max']}), "
             f"{od['uncertified_steps']} uncertified steps, {od['osqp_setups']} OSQP setups (one per new set of rows "
             f"that can bind); the replay reproduces "
             f"the recorded velocities to {_f(od['replay_max_abs_diff_from_record_m_s'])} m/s. Largest difference "
             f"from OSQP direct: cvxpy with parameters {_f(pr['max_abs_diff_from_osqp_m_s'])} m/s "
             f"({pr['failures']} failures; tolerances eps = {_f(pr['options']['eps_abs'])} like the filter), "
             f"cvxpy rebuilt {_f(rb['max_abs_diff_from_osqp_m_s'])} m/s ({rb['failures']} failures; cvxpy's default "
             f"OSQP tolerances).")
    L.append("")
    # b
    L.append(f"## b. Real-time factor of the whole loop ({b['scenario']})")
    L.append("")
    L.append("`simulate` (planner, filter, dynamics, recording; no files written), simulated seconds per wall second.")
    L.append("")
    L.append("| filter | real-time factor | simulated (s) | wall (s) | steps | arrival (s) | filter step median / p99 (us) "
             "| planner step median (us) | filter share | qp RTF / this |")
    L.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for kind, r in b["runs"].items():
        L.append(f"| {kind} | {_f(r['real_time_factor'])} | {_f(r['simulated_seconds'])} | {_f(r['wall_seconds'])} "
                 f"| {r['steps']} | {_f(r['arrival_time_s'])} | {_f(r['filter_step']['median_us'])} / "
                 f"{_f(r['filter_step']['p99_us'])} | {_f(r['planner_step']['median_us'])} "
                 f"| {_f(100 * r['filter_share_of_wall'], 2)} % | {_f(r.get('qp_rtf_over_this', 1.0))} |")
    L.append("")

    # c
    L.append("## c. Filter cost per step against the number of agents")
    L.append("")
    L.append(f"n agents on a horizontal grid (spacing {c['grid_spacing_m']} m, leader at the front corner, "
             f"grid-neighbour links, `range_pairs: edges`) heading for a goal {c['goal_distance_m']:g} m along +x, "
             f"among {c['rows'][0]['obstacles']} random spheres (radius {c['obstacle_radius_m']} m, seed "
             f"{c['seed']} + n) drawn in the corridor the formation flies into (from {c['corridor_side_m']:g} m "
             f"behind it to {c['corridor_ahead_m']:g} m ahead of the leader, {c['corridor_side_m']:g} m beyond it "
             f"sideways and vertically), none with its surface within 1 m of a start or a goal slot; "
             f"{c['simulated_seconds']:g} s simulated with the qp filter. The corridor grows with the formation, "
             f"so the field is densest for small n (see the obstacle density column). Ratios are to "
             f"n = {c['ratio_baseline_n']}.")
    L.append("")
    L.append("Filter step = the whole `QPFilter.step` call; on steps where no safety row can bind the "
             "filter may answer without calling OSQP, so the OSQP steps are also shown on their own.")
    L.append("")
    L.append("| n | obstacles per m^3 | rows | setups | OSQP called (steps) | filter median / p99 (us) | filter mean (us) "
             "| filter on OSQP steps median / p99 (us) | `solve_time` median / p99 (us) "
             "| planner median (us) | real-time factor | filter median ratio (all / OSQP steps) | uncertified |")
    L.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in c["rows"]:
        fo = r["filter_step_solver_called"]
        dens = r["obstacles"] / r["obstacle_box_m3"] if r.get("obstacle_box_m3") else math.nan
        L.append(f"| {r['n']} | {_f(dens, 2)} | {r['safety_rows']} | {r['osqp_setups']} | {r['solver_called_steps']} / {r['steps']} "
                 f"| {_f(r['filter_step']['median_us'])} / {_f(r['filter_step']['p99_us'])} "
                 f"| {_f(r['filter_mean_us_from_result'])} | {_f(fo['median_us'])} / {_f(fo['p99_us'])} "
                 f"| {_f(r['solve_time']['median_us'])} / {_f(r['solve_time']['p99_us'])} "
                 f"| {_f(r['planner_step']['median_us'])} | {_f(r['real_time_factor'])} "
                 f"| {_f(r['filter_median_ratio_to_first'])} / {_f(r['filter_osqp_median_ratio_to_first'])} "
                 f"| {r['uncertified_steps']} |")
    tc = c["targets"]["n100_filter_median_us"]
    if tc["met"] is not None:  # the all-steps figure is in the targets table; the OSQP-steps one only here
        L.append("")
        L.append(f"At n = 100 on the steps that called OSQP: {_f(tc['median_us_on_osqp_steps'])} us "
                 f"({_met(tc['met_on_osqp_steps'])} against the same target).")
    L.append("")

    if "d" in data:
        d = data["d"]
        when = d.get("machine", {}).get("date")
        L.extend(render_scaling_markdown(d, d.get("machine", {}).get("mode", h["mode"])))
        if when and when != h["date"]:
            kept = d.get("memory", {}).get("measured_on")
            L.insert(len(L) - 1, f"(section d measured separately, on {when}, with `safeform bench --scaling`"
                     + (f"; the long-flight memory rows were measured on {kept} and kept (`--keep-memory`)" if kept else "")
                     + ".)")
    if "e" in data:
        L.extend(render_validate_markdown(data["e"]))

    if "f" in data:
        L.extend(render_plans_markdown(data["f"], h["mode"]))
    if "g" in data:
        L.extend(render_artifacts_markdown(data["g"]))

    if "h" in data:
        L.extend(render_optimal_markdown(data["h"]))

    return "\n".join(L)


# ---- g: the optimal planner's cold solve, one subprocess per point -------------------------

#: Section h's points: eleven_spheres itself (n = 4, issue #13's target: <= 10 s cold), then
#: generated sphere worlds (density 20 per 1000 m^3, 20 m, seed 0) with n agents in a grid.
OPTIMAL_N = (4, 10, 30)
OPTIMAL_TARGET_S = 10.0


def optimal_point_scenario(n: int | None) -> Scenario:
    """Section h's scenario: ``eleven_spheres`` (n None) or a generated sphere world, 20 m,
    density 20 per 1000 m^3, seed 0, n agents in a grid 1 m apart."""
    if n is None:
        return load_scenario(SCENARIO_PATH)
    from safeform.world.generate import GenerateParams, generate_scenario

    gp = GenerateParams(kind="spheres", seed=0, density=20.0, agents=n, formation="grid", spacing=1.0, length=20.0)
    return scenario_from_dict(generate_scenario(gp))


def measure_optimal_solve(n: int | None) -> dict[str, Any]:
    """One cold solve of ``planners.optimal.plan_flight`` with the default ``OptimalParams``
    on :func:`optimal_point_scenario` in *this* process (no flight): casadi build and set-up
    time, IPOPT time (s), iterations, status, the plan's t_a and T (s), the rows by kind
    (after ``prune_distance`` pruning and the active-set rounds) and the candidate pairs
    and (agent, obstacle) couples they were pruned from. Meant for a fresh subprocess."""
    from planners.optimal import OptimalParams, World, plan_flight

    sc = optimal_point_scenario(n)
    prm = OptimalParams.model_validate({})  # the defaults (mypy does not read pydantic Field defaults)
    world = World.of(sc)
    t0 = time.perf_counter()
    sol = plan_flight(world, prm)
    wall = time.perf_counter() - t0
    nn = len(sc.agents)
    return {"scenario": sc.name, "n": nn, "obstacles": len(sc.obstacles), "success": bool(sol.success),
            "status": sol.status, "iterations": int(sol.iterations), "build_seconds": float(sol.build_time),
            "ipopt_seconds": float(sol.solve_time), "wall_seconds": wall, "t_a": float(sol.t_a), "T": float(sol.T),
            "rounds": int(sol.rounds), "rows": {k: int(v) for k, v in sol.rows.items()},
            "candidate_pairs": nn * (nn - 1) // 2, "candidate_agent_obstacle": nn * len(sc.obstacles),
            "knots": int(len(sol.plan.t)), "violated_distance_rows": sol.dense_check.get("violated_distance_rows"),
            "max_cpu_time": float(prm.max_cpu_time), "prune_distance": float(prm.prune_distance)}


def _optimal_main() -> None:  # pragma: no cover - the body of run_optimal_point's subprocess
    n = json.loads(sys.argv[1])["n"]
    print("SAFEFORM-POINT " + json.dumps(_jsonable(measure_optimal_solve(n))), flush=True)


def run_optimal_point(n: int | None, timeout: float | None = None) -> dict[str, Any]:
    """:func:`measure_optimal_solve` in a fresh Python subprocess (imports and casadi's
    start-up outside the timed part, a cold solve for each point); on failure ``error``."""
    code = "from safeform.workflows.bench import _optimal_main; _optimal_main()"
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", code, json.dumps({"n": n})], capture_output=True, text=True,
                              timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"n": n, "error": f"timed out after {timeout} s"}
    wall = time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("SAFEFORM-POINT "):
            out = json.loads(line[len("SAFEFORM-POINT "):])
            out["process_wall_seconds"] = wall
            return out
    err = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
    return {"n": n, "error": err, "process_wall_seconds": wall}


def bench_optimal_solves(ns: tuple[int, ...] = OPTIMAL_N, timeout: float = 900.0) -> dict[str, Any]:
    """Section h: the cold solve of eleven_spheres (target <= OPTIMAL_TARGET_S of IPOPT +
    build) and of generated sphere worlds with ``ns`` agents, one subprocess each."""
    points = [run_optimal_point(None, timeout)] + [run_optimal_point(n, timeout) for n in ns]
    ref = points[0]
    measured = None if "error" in ref else ref["build_seconds"] + ref["ipopt_seconds"]
    return {"points": points, "targets": {"eleven_spheres_cold_solve_s": {
        "target": f"cold solve of eleven_spheres (build + IPOPT) <= {OPTIMAL_TARGET_S:g} s", "measured": measured,
        "met": None if measured is None else bool(measured <= OPTIMAL_TARGET_S and ref["success"])}}}


def render_optimal_markdown(g: dict) -> list[str]:
    """The section h lines of bench.md."""
    L = ["## h. The optimal planner's cold solve", "",
         "`planners.optimal.plan_flight` with the default `OptimalParams`, one fresh Python subprocess per row (no "
         "flight, no cache): build = casadi's graph, derivatives and IPOPT set-up; IPOPT = the solves (the "
         "active-set rounds included). Rows after pruning: distance rows only where the initial guess comes within "
         "`prune_distance` of the constraint, pair distance rows not where the formation tube implies them "
         "after assembly (`tube_implied`), obstacle braking rows at the knots where the guess keeps them by less "
         "than `prune_brake_speed` or comes within `prune_distance`, pair "
         "braking rows only for pairs that can come close (every knot of assembly, then where the guess pair is "
         "within `prune_distance` or `prune_speed` of its row; `planners.optimal.select_rows`).", "",
         "| world | n | obstacles | build (s) | IPOPT (s) | iterations | status | plan ok | t_a / T (s) "
         "| pairs | separation / braking rows | obstacle / braking rows |", "|---|---:|---:|---:|---:|---:|---|---|---|---:|---|---|"]
    for p in g["points"]:
        if "error" in p:
            L.append(f"| n = {p.get('n')} | | | | | | error: {p['error']} | | | | | |")
            continue
        r = p["rows"]
        L.append(f"| {p['scenario']} | {p['n']} | {p['obstacles']} | {_f(p['build_seconds'])} | {_f(p['ipopt_seconds'])} "
                 f"| {p['iterations']} | {p['status']} | {'yes' if p['success'] else 'no'} | {_f(p['t_a'])} / {_f(p['T'])} "
                 f"| {p['candidate_pairs']} | {r.get('separation', 0)} / {r.get('separation_braking', 0)} "
                 f"| {r.get('obstacle', 0)} / {r.get('obstacle_braking', 0)} |")
    t = g["targets"]["eleven_spheres_cold_solve_s"]
    L += ["", f"Target: {t['target']}: measured {_f(t['measured'])} s, **{_met(t['met'])}**.", ""]
    return L


#: The sections of bench.md, in order.
SECTIONS = "abcdefgh"


def _measure_section(key: str, cfg: BenchConfig, sc: Scenario, scenario_path: Path) -> dict[str, Any]:
    """Measure section ``key`` (one of :data:`SECTIONS`) now."""
    quick = cfg.mode == "quick"
    if key == "a":
        return bench_filter_latency(sc, cfg)
    if key == "b":
        return bench_real_time(sc, cfg)
    if key == "c":
        return bench_scaling(sc, cfg)
    if key == "d":
        return bench_scaling_curve(cfg)
    if key == "e":
        return bench_validate_weight(scenario_path, repeats=3 if quick else 11)
    if key == "f":
        import tempfile

        with tempfile.TemporaryDirectory(prefix="safeform-bench-f-") as work:
            return bench_plans(cfg, Path(work))
    if key == "g":
        return bench_plan_artifacts(scenario_path, repeats=1 if quick else 3)
    if key == "h":
        return bench_optimal_solves()
    raise UsageError(f"no bench section {key!r}; the sections are {', '.join(SECTIONS)}")


def run_benchmarks(out_dir: Path, quick: bool = False, scenario_path: Path | None = None,
                   scaling: bool = True, only: str | None = None) -> Path:
    """Run the benchmarks; write ``out_dir/bench.md`` and ``out_dir/bench.json``.

    Args:
        out_dir: folder for the two files (created if missing).
        quick: fewer steps and only n = 4, 10 in section c (a smoke run).
        scenario_path: the reference scenario (default ``scenarios/eleven_spheres.yaml``).
        scaling: run sections d, f and h (the slow ones; h not in a quick run); False keeps
            them from an existing ``bench.json`` as they were measured.
        only: the sections to measure (e.g. ``"fg"``); every other section is kept from
            an existing ``bench.json`` as it was measured (a, b and c are measured when
            there is none to keep). Each section records the date it was measured
            (``measured_at``), and bench.md says which were kept.

    Returns:
        The path of ``bench.md``.
    """
    out_dir = Path(out_dir)
    cfg = BenchConfig.make(quick)
    start = time.perf_counter()
    info = machine_info(cfg.mode)
    path = scenario_path or SCENARIO_PATH
    sc = load_scenario(path)
    if only is not None:
        wanted = {k for k in only.replace(",", "") if k.strip()}
        unknown = sorted(wanted - set(SECTIONS))
        if unknown:
            raise UsageError(f"--only: no bench section {', '.join(unknown)}; the sections are {', '.join(SECTIONS)}")
    else:
        wanted = set("abceg") | (set("df") | (set() if quick else {"h"}) if scaling else set())
    prev: dict[str, Any] = {}
    try:
        prev = json.loads((out_dir / "bench.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        prev = {}
    was = prev.get("machine", {}) if isinstance(prev.get("machine"), dict) else {}
    if was and any(was.get(k) != info.get(k) for k in ("mode", "platform", "cpu_model", "cpu_count")):
        # a kept section would be shown under this run's mode and machine
        if only is not None:
            raise UsageError(f"{out_dir / 'bench.json'} was measured in {was.get('mode')} mode on "
                             f"{was.get('cpu_model')} ({was.get('cpu_count')} cores); --only keeps its other "
                             "sections, so it needs the same mode and machine")
        prev = {}  # a whole run keeps nothing from another mode or machine
    sections: dict[str, Any] = {}
    for key in SECTIONS:
        kept = prev.get(key) if isinstance(prev.get(key), dict) else None
        if key in wanted or (kept is None and key in "abc"):
            sections[key] = _measure_section(key, cfg, sc, path)
            sections[key]["measured_at"] = info["date"]
        elif kept is not None:
            kept.setdefault("measured_at", kept.get("machine", {}).get("date") or prev.get("machine", {}).get("date"))
            sections[key] = kept
    a, b, c = sections["a"], sections["b"], sections["c"]
    d_sec, e, f, g, h = (sections.get(k) for k in "defgh")
    targets = {}
    for sec in "abcdefgh":
        for k, t in (sections.get(sec) or {}).get("targets", {}).items():
            targets[f"{sec}.{k}"] = t
    data: dict[str, Any] = {
        "machine": info,
        "config": {"record_seconds": cfg.record_seconds, "record_lead_seconds": cfg.record_lead_seconds, "rebuilt_steps": cfg.rebuilt_steps,
                   "rtf_t_max": cfg.rtf_t_max, "scaling_n": list(cfg.scaling_n),
                   "scaling_seconds": cfg.scaling_seconds},
        "a": a,
        "b": b,
        "c": c,
        **({"d": d_sec} if d_sec is not None else {}),
        **({"e": e} if e is not None else {}),
        **({"f": f} if f is not None else {}),
        **({"g": g} if g is not None else {}),
        **({"h": h} if h is not None else {}),
        "targets": targets,
        "bench_wall_seconds": time.perf_counter() - start,
    }
    try:
        data["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        data["machine"]["load_average_at_end"] = []
    # rendered from what bench.json holds, so that a section kept later renders alike
    data = json.loads(json.dumps(_jsonable(data), allow_nan=True))
    md = render_markdown(data)
    json_path, md_path = out_dir / "bench.json", out_dir / "bench.md"
    atomic_write_text(json_path, json.dumps(_jsonable(data), indent=2, allow_nan=True) + "\n")
    atomic_write_text(md_path, md)
    return md_path


if __name__ == "__main__":  # pragma: no cover
    print(run_benchmarks(Path(sys.argv[1] if len(sys.argv) > 1 else "reports"), quick="--quick" in sys.argv))
