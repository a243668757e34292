"""The optimal planner's trade-offs, measured: one of its parameters swept, each point flown.

The figure issue #13 asks for is the formation-tightness/arrival trade-off: the tube
radius ``eps_f`` of ``planners.optimal`` against the leader's ``settled_time``. Each point
is a full run of the ``optimal`` variant (a cold IPOPT solve at reset, the tracking law,
the QP filter, the audit) with ``planner.optimal.<parameter>`` set to the value; nothing
is interpolated or cached. No I/O here: :mod:`safeform.present.tradeoff` draws it and
:mod:`safeform.workflows.reproduction` writes it into REPORT.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from safeform.analysis.bounds import lower_bounds
from safeform.analysis.metrics import formation_errors
from safeform.workflows.compare import VARIANTS, Variant, apply_variant, measure
from safeform.world.scenario import Scenario
from safeform.sim.loop import simulate

#: The tube radii of the eps_f trade-off, m (0.05 m is the metrics' assembly tolerance).
EPS_F_VALUES = (0.015, 0.03, 0.045, 0.08, 0.15)
#: A filter change ||v - v_nom|| above this counts as the filter acting, m/s (issue #13).
ACTING = 0.01


@dataclass(frozen=True)
class TradeoffPoint:
    """One flown value (times in s from the start, errors in m, None = never / no plan).

    ``plan_t_a``/``plan_T`` are the initial plan's assembly and arrival times;
    ``error_after_plan_max``/``_rms`` the formation error (max over followers) from
    ``plan_t_a`` on, m: the metrics' assembly time is the first time from which that error
    stays within 0.05 m, so the error "after assembly" is below 0.05 m by definition and a
    tube wider than that never "assembles"; the error after the plan's t_a is the figure
    that shows what the tube allows;
    ``solve_time``/``build_time`` its IPOPT and casadi set-up wall times, s;
    ``acting_share`` the fraction of control steps on which the filter changed some
    agent's nominal velocity by more than ``ACTING``; ``fallback`` why the planner fell
    back to the paper planner (None: it did not).
    """

    value: float
    assembly_time: float | None
    settled_time: float | None
    formation_error_after_assembly_max: float | None
    formation_error_after_assembly_rms: float | None
    acting_share: float
    intervention_max: float
    uncertified_steps: int
    audit_passed: bool
    plan_t_a: float | None
    error_after_plan_max: float | None
    error_after_plan_rms: float | None
    plan_T: float | None
    solve_time: float | None
    build_time: float | None
    ipopt_status: str | None
    fallback: str | None


@dataclass
class TradeoffStudy:
    """``planner.optimal.<parameter>`` swept on one scenario, flown as ``variant``.

    ``stopping_bound`` is ``safeform.bounds``' arrival_stop for the scenario (s), the
    lower bound of every point's settled_time.
    """

    parameter: str
    variant: str
    stopping_bound: float
    points: list[TradeoffPoint] = field(default_factory=list)

    def to_json(self) -> dict:
        """JSON-ready: parameter, variant, bound and one dict per point."""
        return {"parameter": self.parameter, "variant": self.variant, "stopping_bound": self.stopping_bound,
                "points": [asdict(p) for p in self.points]}


def optimal_tradeoff(sc: Scenario, parameter: str, values: list[float] | tuple[float, ...],
                     variant: Variant | None = None, on_point: Callable[[float], Any] | None = None) -> TradeoffStudy:
    """Fly ``sc`` as ``variant`` (default the ``optimal`` variant) with
    ``planner.optimal.<parameter>`` (an ``OptimalParams`` field, e.g. ``eps_f`` in m or
    ``w_a``) set to each of ``values``, and measure every run.

    The scenario's own ``planner.optimal`` section is kept apart from ``parameter``.
    """
    variant = variant or VARIANTS["optimal"]
    base = apply_variant(sc, variant)
    study = TradeoffStudy(parameter, variant.name, float(lower_bounds(base).arrival_stop))
    for x in values:
        if on_point is not None:
            on_point(x)
        s = base.with_overrides(planner={"optimal": {parameter: float(x)}})
        o = measure(variant, simulate(s))
        tr, summ = o.result.trajectory, o.summary
        info = o.result.planner_info or {}
        init = info.get("initial") or {}
        e = formation_errors(tr).max(axis=1)
        after = e[tr.t >= init["t_a"]] if init.get("t_a") is not None else e[:0]
        study.points.append(TradeoffPoint(
            value=float(x), assembly_time=summ.assembly_time, settled_time=summ.settled_time,
            formation_error_after_assembly_max=summ.formation_error_after_assembly_max,
            formation_error_after_assembly_rms=summ.formation_error_after_assembly_rms,
            acting_share=float(np.mean(tr.intervention > ACTING)), intervention_max=float(tr.intervention.max()),
            uncertified_steps=int(summ.uncertified_steps), audit_passed=bool(o.audit.passed),
            plan_t_a=init.get("t_a"),
            error_after_plan_max=float(after.max()) if after.size else None,
            error_after_plan_rms=float(np.sqrt(np.mean(after ** 2))) if after.size else None,
            plan_T=init.get("T"), solve_time=init.get("solve_time"),
            build_time=init.get("build_time"), ipopt_status=init.get("status"),
            fallback=info.get("fallback_reason") or o.result.planner_fallback))
    return study


__all__ = ["ACTING", "EPS_F_VALUES", "TradeoffPoint", "TradeoffStudy", "optimal_tradeoff"]
