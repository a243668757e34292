"""The distributed filter's costs, measured in one run: per-agent step and local solvers.

:func:`bench_distributed` flies a scenario with ``qp-distributed`` (every local QP that
needed a solve recorded), then the same scenario with the centralised ``qp`` filter, and
solves the recorded local QPs again with daqp and with OSQP, so that both solvers see the
same problems in the same process.
"""

from __future__ import annotations

import time

import numpy as np

from safeform.filter.distributed import DistributedFilter
from safeform.filter.distributed.solvers import SOLVERS
from safeform.filter.qp import QPFilter
from safeform.sim.loop import simulate
from safeform.world.scenario import Scenario


class _Timed:
    """A filter wrapper that times each ``step`` (s per call)."""

    def __init__(self, inner):
        self.inner, self.name, self.times = inner, inner.name, []

    def reset(self, scenario):
        self.inner.reset(scenario)
        self.times = []

    def step(self, p, v, v_nom):
        t = time.perf_counter()
        out = self.inner.step(p, v, v_nom)
        self.times.append(time.perf_counter() - t)
        return out


def bench_distributed(scenario: Scenario, max_qps: int = 400) -> dict:
    """Per-agent step medians of both filters and daqp against OSQP on the same local QPs.

    Returns a dict (times in microseconds): ``agent_step_us`` (median wall time of one
    agent's step in qp-distributed: its share of the vectorised row building plus its own
    check and solve), ``central_step_per_agent_us`` (median of the qp filter's whole step
    divided by n), ``central_step_us``, ``distributed_step_us`` (whole steps), ``solves``
    (local QPs re-solved), ``daqp_us`` and ``osqp_us`` (median per local solve),
    ``max_abs_diff`` (largest difference between the two solvers' answers, z-units),
    ``n``, ``steps``, and ``skipped_share`` (agent-steps that needed no solve).
    """
    sc = scenario.with_overrides(filter={"kind": "qp-distributed"})
    dist = DistributedFilter(record_qps=True, keep_times=True)
    timed_d = _Timed(dist)
    res_d = simulate(sc, safety_filter=timed_d)  # type: ignore[arg-type]
    timed_c = _Timed(QPFilter())
    simulate(scenario.with_overrides(filter={"kind": "qp"}), safety_filter=timed_c)  # type: ignore[arg-type]
    qps = dist.qps[:: max(1, len(dist.qps) // max_qps)][:max_qps]
    per = {}
    answers = {}
    for name, solve in SOLVERS.items():
        solve(*qps[0]) if qps else None  # import and warm the solver once
        ts, xs = [], []
        for qp in qps:
            t = time.perf_counter()
            x, _, _ = solve(*qp)
            ts.append(time.perf_counter() - t)
            xs.append(x)
        per[name] = float(np.median(ts) * 1e6) if ts else float("nan")
        answers[name] = xs
    diffs = [float(np.abs(a - b).max()) for a, b in zip(answers["daqp"], answers["osqp"])
             if a is not None and b is not None]
    c = dist.counts
    return {
        "n": sc.n,
        "steps": int(res_d.steps or 0),
        "agent_step_us": float(np.median(dist.agent_times) * 1e6),
        "distributed_step_us": float(np.median(timed_d.times) * 1e6),
        "central_step_us": float(np.median(timed_c.times) * 1e6),
        "central_step_per_agent_us": float(np.median(timed_c.times) * 1e6 / sc.n),
        "solves": len(qps),
        "daqp_us": per["daqp"],
        "osqp_us": per["osqp"],
        "max_abs_diff": max(diffs) if diffs else float("nan"),
        "skipped_share": c["skipped"] / max(c["agent_steps"], 1),
    }
