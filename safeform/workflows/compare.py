"""Side-by-side runs of one scenario: the paper's variants, ours, and sensitivity studies.

A :class:`Variant` is a named set of scenario overrides (planner, filter). ``compare``
flies each on the same scenario and measures it with the same code the ``plan`` command
uses (``metrics.summarize`` and ``audit.audit_trajectory``), so a number in a comparison
is the number the run's own audit gives. ``check_claims`` puts the paper's claims (the
scenario's ``paper_claims``) beside the measurements; ``sensitivity`` sweeps one
parameter (tau, gamma, ...) over a list of values.

No I/O here: ``safeform.workflows.reproduction`` writes the folders, ``safeform.present.overlay`` draws.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from safeform.analysis.audit import AuditReport, audit_trajectory
from safeform.errors import UsageError
from safeform.formatting import fmt_number
from safeform.analysis.metrics import RunSummary, formation_errors, summarize
from safeform.filter.qp.filter import QPFilter
from safeform.world.scenario import Claim, Scenario
from safeform.sim.loop import SimulationResult, simulate
from safeform.workflows.variants import DEFAULT_VARIANTS, VARIANTS, Variant, get_variants  # noqa: F401 - re-exported

#: A formation counts as kept when, after assembly, no follower's error exceeds this (m):
#: twice the assembly tolerance (metrics.ASSEMBLY_TOL).
FORMATION_KEPT_TOL = 0.1


def apply_variant(sc: Scenario, variant: Variant) -> Scenario:
    """``sc`` flown as ``variant`` (validated again, so an impossible mix fails loudly)."""
    return sc.with_overrides(**variant.overrides)


@dataclass
class Outcome:
    """One variant's run, measured.

    Attributes:
        variant: what flew.
        summary: the mission metrics (``metrics.summarize``).
        audit: the audit of the trajectory.
        result: the simulation itself (trajectory included; not serialised).
        formation_kept: assembled, and after assembly no error above FORMATION_KEPT_TOL.
        path_length_mean: mean over agents of the path length, m.
        intervention_steps: steps where the filter changed a nominal velocity by > 1e-6 m/s.
        intervention_max: largest ||v - v_nom|| of one agent in one step, m/s.
        planner_per_sim_s, filter_per_sim_s: compute seconds per simulated second.
        planner_us_per_step, filter_us_per_step: mean compute per control step, us.
        leader_bound: with the qp filter, on how many steps each kind of safety row bound
            the leader's velocity (:func:`leader_binding`; a step can count for several
            kinds), and ``any`` for steps with at least one; None otherwise.
    """

    variant: Variant
    summary: RunSummary
    audit: AuditReport
    result: SimulationResult
    formation_kept: bool
    path_length_mean: float
    intervention_steps: int
    intervention_max: float
    planner_per_sim_s: float
    filter_per_sim_s: float
    planner_us_per_step: float
    filter_us_per_step: float
    leader_bound: dict[str, int] | None = None

    def metric(self, quantity: str) -> Any:
        """The measured value of a claim's ``quantity`` (None = never / not defined)."""
        if quantity == "formation_kept":
            return self.formation_kept
        return getattr(self.summary, quantity)

    def to_json(self) -> dict:
        """JSON-ready numbers (the trajectory is not included)."""
        a = self.audit
        return {
            "variant": self.variant.name,
            "description": self.variant.description,
            "overrides": self.variant.overrides,
            "summary": self.summary.to_dict(),
            "formation_kept": self.formation_kept,
            "path_length_mean": self.path_length_mean,
            "audit_passed": a.passed,
            "hard_violations": a.hard_violations,
            "violating_samples": {c.name: c.violating_samples for c in a.constraints},
            "intervention_steps": self.intervention_steps,
            "intervention_max": self.intervention_max,
            "uncertified_steps": self.result.uncertified_steps,
            "leader_bound_steps": self.leader_bound,
            "compute": {
                "planner_s_per_sim_s": self.planner_per_sim_s,
                "filter_s_per_sim_s": self.filter_per_sim_s,
                "planner_us_per_step": self.planner_us_per_step,
                "filter_us_per_step": self.filter_us_per_step,
                "real_time_factor": self.result.real_time_factor,
            },
        }


def leader_binding(result: SimulationResult) -> dict[str, int] | None:
    """On how many steps each kind of safety row bound the leader's velocity (qp runs).

    The recorded steps (p, the velocity before the step, v_nom) are replayed through a
    fresh QPFilter and ``QPFilter.binding_kinds`` is read after each: the filter is
    deterministic, so the replay gives the run's own steps (``safeform bench`` checks
    the same replay reproduces the recorded velocities) without timing the count into
    the run. ``any`` counts the steps with at least one kind. None when the run did not
    use the qp filter or did not record every step.
    """
    traj, sc = result.trajectory, result.scenario
    if traj.filter != "qp" or traj.record_every != 1:
        return None
    f = QPFilter()
    f.reset(sc)
    counts: Counter[str] = Counter()
    v_before = traj.v_before()
    for k in range(traj.T):
        out = f.step(traj.p[k], v_before[k], traj.v_nom[k])
        kinds = f.binding_kinds(out.v, sc.leader)
        counts.update(kinds)
        counts["any"] += bool(kinds)
    return dict(sorted(counts.items()))


def measure(variant: Variant, result: SimulationResult) -> Outcome:
    """Measure a finished run of ``variant``."""
    sc, traj = result.scenario, result.trajectory
    summary = summarize(traj, sc)
    report = audit_trajectory(traj, sc, variant.name)
    kept = summary.assembly_time is not None and (summary.formation_error_after_assembly_max or 0.0) <= FORMATION_KEPT_TOL
    steps = np.linalg.norm(np.diff(traj.p, axis=0), axis=2).sum(axis=0)
    sim_s = traj.T * traj.dt
    return Outcome(
        variant=variant, summary=summary, audit=report, result=result, formation_kept=bool(kept),
        path_length_mean=float(steps.mean()),
        intervention_steps=int(np.sum(traj.intervention > 1e-6)),
        intervention_max=float(traj.intervention.max()),
        planner_per_sim_s=result.planner_time / sim_s, filter_per_sim_s=result.filter_time / sim_s,
        planner_us_per_step=1e6 * result.planner_time / traj.T, filter_us_per_step=1e6 * result.filter_time / traj.T,
        leader_bound=leader_binding(result),
    )


def run_variant(sc: Scenario, variant: Variant, progress: Callable[[float, float], None] | None = None) -> Outcome:
    """Fly ``sc`` as ``variant`` and measure it."""
    return measure(variant, simulate(apply_variant(sc, variant), progress=progress))


@dataclass
class Comparison:
    """Every variant of one scenario, in the order run."""

    scenario: Scenario
    outcomes: list[Outcome]

    def outcome(self, name: str) -> Outcome | None:
        """The outcome of the variant called ``name``, if it ran."""
        return next((o for o in self.outcomes if o.variant.name == name), None)

    def to_json(self) -> dict:
        """JSON-ready: scenario name and one entry per variant."""
        return {"scenario": self.scenario.name, "variants": [o.to_json() for o in self.outcomes]}


def compare(sc: Scenario, variants: list[Variant], on_start: Callable[[Variant], Any] | None = None,
            progress: Callable[[float, float], None] | None = None) -> Comparison:
    """Fly ``sc`` as each of ``variants``; ``on_start(variant)`` is called before each run."""
    out = []
    for v in variants:
        if on_start is not None:
            on_start(v)
        out.append(run_variant(sc, v, progress))
    return Comparison(sc, out)


# ---- the paper's claims ----------------------------------------------------------------


@dataclass(frozen=True)
class ClaimVerdict:
    """A paper claim beside our measurement.

    ``holds`` is None when the claim's variant did not run; ``measured`` is the value
    (None: never happened, e.g. the formation never assembled).
    """

    claim: Claim
    measured: Any
    holds: bool | None
    reason: str


_fmt = functools.partial(fmt_number, digits=3, none="never", nan="nan")


def judge(claim: Claim, comparison: Comparison) -> ClaimVerdict:
    """Does ``claim`` hold in ``comparison``?"""
    o = comparison.outcome(claim.variant)
    if o is None:
        return ClaimVerdict(claim, None, None, f"variant {claim.variant} did not run")
    x = o.metric(claim.quantity)
    if claim.about is not None:
        if x is None:
            return ClaimVerdict(claim, x, False, f"paper about {claim.about:g}; here never")
        ok = abs(x - claim.about) <= claim.rel_tol * abs(claim.about)
        return ClaimVerdict(claim, x, ok, f"paper about {claim.about:g}, here {_fmt(x)} "
                            f"({'within' if ok else 'outside'} ±{100 * claim.rel_tol:.0f} %)")
    if claim.above is not None:
        ok = x is not None and x > claim.above
        return ClaimVerdict(claim, x, ok, f"paper > {claim.above:g}, here {_fmt(x)}")
    if claim.below is not None:
        ok = x is not None and x < claim.below
        return ClaimVerdict(claim, x, ok, f"paper < {claim.below:g}, here {_fmt(x)}")
    if claim.equals is not None:
        ok = x == claim.equals
        return ClaimVerdict(claim, x, ok, f"paper {_fmt(claim.equals)}, here {_fmt(x)}")
    if claim.earlier_than is None:
        raise ValueError(f"claim on {claim.variant}.{claim.quantity} states no test (about, above, below, equals or "
                         "earlier_than)")
    other = comparison.outcome(claim.earlier_than)
    if other is None:
        return ClaimVerdict(claim, x, None, f"variant {claim.earlier_than} did not run")
    y = other.metric(claim.quantity)
    ok = x is not None and (y is None or x < y)
    return ClaimVerdict(claim, x, ok, f"paper earlier than {claim.earlier_than}; here {_fmt(x)} vs {_fmt(y)}")


def check_claims(sc: Scenario, comparison: Comparison) -> list[ClaimVerdict]:
    """Every ``paper_claims`` entry of ``sc`` judged against ``comparison``."""
    for k, c in enumerate(sc.paper_claims):
        for name in (c.variant, c.earlier_than):
            if name is not None and name not in VARIANTS:
                raise UsageError(f"paper_claims[{k}].variant: unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    return [judge(c, comparison) for c in sc.paper_claims]


# ---- sensitivity -----------------------------------------------------------------------


@dataclass(frozen=True)
class SensitivityPoint:
    """One run of a sensitivity study (times in s, errors in m; None = never)."""

    value: float
    assembly_time: float | None
    arrival_time: float | None
    final_formation_error_max: float
    late_formation_error_max: float
    audit_passed: bool
    hard_violations: tuple[str, ...]
    uncertified_steps: int
    diverged: bool
    error: str | None = None


@dataclass
class SensitivityStudy:
    """``parameter`` of ``section`` swept over values, flown as ``variant``."""

    section: str
    parameter: str
    variant: str
    points: list[SensitivityPoint] = field(default_factory=list)
    note: str = ""

    def to_json(self) -> dict:
        """JSON-ready."""
        return {"section": self.section, "parameter": self.parameter, "variant": self.variant, "note": self.note,
                "points": [p.__dict__ | {"hard_violations": list(p.hard_violations)} for p in self.points]}


#: A run "diverges" when a formation error grows beyond this (m) in its last second:
#: consensus has broken (the errors of a working run shrink to centimetres).
DIVERGED_ERROR = 2.0


def sensitivity(sc: Scenario, variant: Variant, section: str, parameter: str, values: list[float],
                on_point: Callable[[float], Any] | None = None) -> SensitivityStudy:
    """Fly ``sc`` as ``variant`` with ``section.parameter`` set to each of ``values``.

    The delay bound check is switched off (``planner.check_delay_bound: false``) so that
    tau can go past pi/(2 lambda_n) on purpose. A value the scenario rejects is recorded
    with its error and the study goes on.
    """
    from safeform.errors import ScenarioError

    base = apply_variant(sc, variant)
    study = SensitivityStudy(section, parameter, variant.name)
    for x in values:
        if on_point is not None:
            on_point(x)
        over = {section: {parameter: x}}
        if section == "planner":
            over["planner"]["check_delay_bound"] = False
        else:
            over["planner"] = {"check_delay_bound": False}
        try:
            s = base.with_overrides(**over)
        except ScenarioError as exc:
            study.points.append(SensitivityPoint(x, None, None, math.nan, math.nan, False, (), 0, False, str(exc)))
            continue
        o = measure(variant, simulate(s))
        tr = o.result.trajectory
        e = formation_errors(tr)
        late = e[tr.t >= tr.t[-1] - 1.0]
        study.points.append(SensitivityPoint(
            value=float(x), assembly_time=o.summary.assembly_time, arrival_time=o.summary.arrival_time,
            final_formation_error_max=float(e[-1].max()), late_formation_error_max=float(late.max()),
            audit_passed=o.audit.passed, hard_violations=tuple(o.audit.hard_violations),
            uncertified_steps=o.result.uncertified_steps,
            diverged=bool(not np.isfinite(late).all() or late.max() > DIVERGED_ERROR)))
    return study
