"""The paper reproduced side by side: run the variants and the sensitivity studies of one
scenario, then write the comparison folder and its REPORT.md.

    safeform compare FILE --variants paper,paper-qp,mpc --out DIR   # comparison only
    safeform reproduce FILE --out reports/<name>                   # + claims, sensitivity

Folder layout: ``compare.json`` / ``compare.md`` (the table), the overlaid figures of
``safeform.present.overlay``, ``variants/<name>/`` (that run's audit.json, audit.md and the six
per-run figures that correspond to the paper's Figs. 8, 9, 11, 12, 13, 15) and, for
``reproduce``, ``REPORT.md``, ``reproduction.json`` and ``sensitivity_*.png``. Every number
comes from the runs made by the command; nothing is typed in.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from safeform.analysis.bounds import LowerBounds, lower_bounds
from safeform.workflows.compare import (VARIANTS, ClaimVerdict, Comparison, SensitivityStudy, Variant, check_claims, compare,
                      get_variants, judge, sensitivity)
from safeform.formatting import fmt_number, jsonable, markdown_table
from safeform.world.scenario import Scenario
from safeform.sim.trajectory import atomic_write_text
from safeform.workflows.provenance import package_version, source_revision
from safeform.workflows.tradeoff import TradeoffStudy, optimal_tradeoff

#: Sensitivity of the delay: these fractions of the delay bound of the protocol that flies
#: (``world.validate.delay_bound``: pi/(2 lambda_max(gamma W L)) for (26)), on the dt
#: grid. Up to 10x, so that protocol (2)'s pi/(2 lambda_n), which the study used before
#: (~10x larger on eleven_spheres), is covered too.
TAU_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0, 1.1, 1.5, 2.0, 5.0, 10.0)
GAMMA_VALUES = (0.5, 1.0, 2.0, 4.0, 8.0)
SENSITIVITY_VARIANTS = ("paper-literal", "paper")
#: The QP filter's braking fraction (ours): the share of a_max its braking rows plan with.
BRAKING_FRACTIONS = (0.3, 0.5, 0.8, 1.0)
BRAKING_VARIANT = "paper-qp"


@dataclass
class Reproduction:
    """A comparison plus the paper's claims judged against it and the sensitivity studies."""

    comparison: Comparison
    verdicts: list[ClaimVerdict]
    bounds: LowerBounds
    tau: list[SensitivityStudy] = field(default_factory=list)
    gamma: list[SensitivityStudy] = field(default_factory=list)
    braking: list[SensitivityStudy] = field(default_factory=list)
    tradeoff: TradeoffStudy | None = None

    def to_json(self) -> dict:
        """JSON-ready: comparison, verdicts, bounds, studies."""
        return {
            "comparison": self.comparison.to_json(),
            "claims": [{"variant": v.claim.variant, "quantity": v.claim.quantity, "source": v.claim.source,
                        "claim": v.claim.model_dump(exclude_none=True), "measured": v.measured,
                        "holds": v.holds, "reason": v.reason} for v in self.verdicts],
            "lower_bounds": self.bounds.to_dict(),
            "tau_bound": study_bound(self.comparison.scenario).value,
            "tau_bound_formula": study_bound(self.comparison.scenario).formula,
            "tau_bound_protocol2": self.comparison.scenario.tau_bound,
            "sensitivity_tau": [s.to_json() for s in self.tau],
            "sensitivity_gamma": [s.to_json() for s in self.gamma],
            "sensitivity_braking_fraction": [s.to_json() for s in self.braking],
            "tradeoff_eps_f": self.tradeoff.to_json() if self.tradeoff is not None else None,
        }


def study_bound(sc: Scenario):
    """The delay bound the tau study is measured against: the one validate checks for the
    scenario's planner and protocol (:func:`safeform.world.validate.delay_bound`)."""
    from safeform.world.validate import delay_bound

    return delay_bound(sc)


def tau_values(sc: Scenario, fractions=TAU_FRACTIONS) -> list[float]:
    """The delays of the tau study: ``fractions`` of the bound and the scenario's own tau,
    rounded to whole control periods, sorted, without repeats (s)."""
    dt = sc.simulation.dt
    raw = [f * study_bound(sc).value for f in fractions] + [sc.planner.tau]
    return sorted({round(round(x / dt) * dt, 9) for x in raw})


def _progress(say: Callable[[str], Any], template: str) -> Callable[[float], Any]:
    """``say(template.format(x))`` for each point x of a sensitivity study."""
    return lambda x: say(template.format(x))


def reproduce(sc: Scenario, variants: list[Variant], taus: list[float], gammas: list[float],
              sensitivity_variants: list[Variant], braking_fractions: Sequence[float] = (),
              say: Callable[[str], Any] = lambda s: None, tradeoff_eps_f: Sequence[float] = ()) -> Reproduction:
    """Run everything ``REPORT.md`` shows for ``sc`` (no I/O; ``say`` reports progress).

    The braking-fraction study flies ``BRAKING_VARIANT`` (the paper's planner behind the
    QP filter) with ``filter.braking_fraction`` set to each of ``braking_fractions``.
    The trade-off study flies the ``optimal`` variant with ``planner.optimal.eps_f`` set to
    each of ``tradeoff_eps_f`` (m; :func:`safeform.workflows.tradeoff.optimal_tradeoff`).
    """
    comp = compare(sc, variants, on_start=lambda v: say(f"variant {v.name}"))
    verdicts = check_claims(sc, comp)
    rep = Reproduction(comp, verdicts, lower_bounds(sc))
    for v in sensitivity_variants:
        if taus:
            rep.tau.append(sensitivity(sc, v, "planner", "tau", taus, on_point=_progress(say, f"{v.name}: tau = {{:g}} s")))
        if gammas:
            rep.gamma.append(sensitivity(sc, v, "planner", "gamma", gammas, on_point=_progress(say, f"{v.name}: gamma = {{:g}}")))
    if braking_fractions:
        v = VARIANTS[BRAKING_VARIANT]
        rep.braking.append(sensitivity(sc, v, "filter", "braking_fraction", list(braking_fractions),
                                       on_point=lambda x: say(f"{v.name}: braking_fraction = {x:g}")))
    if tradeoff_eps_f:
        rep.tradeoff = optimal_tradeoff(sc, "eps_f", list(tradeoff_eps_f), on_point=lambda x: say(f"optimal: eps_f = {x:g} m"))
    return rep


# ---- writing ---------------------------------------------------------------------------


def _n(x: Any, digits: int = 3, none: str = "never") -> str:
    return fmt_number(x, digits, none=none, nan="n/a", inf=("n/a", "n/a"))  # the one formatter


def _starts_at_goal(sc: Scenario) -> bool:
    """The leader starts within the goal tolerance (an assembly test): its arrival time is 0 by definition."""
    import numpy as np

    d = np.asarray(sc.p0[sc.leader], dtype=float) - np.asarray(sc.goal, dtype=float)
    return float(np.linalg.norm(d)) <= sc.simulation.goal_tolerance


def _arrival(comp: Comparison, t: float | None) -> str:
    """The arrival cell: 'at start' for a leader that starts at its goal (nothing to measure)."""
    return "at start" if _starts_at_goal(comp.scenario) and t == 0 else _n(t)


def _audit_cell(a) -> str:
    """A run's audit in a table cell: ``passed`` or ``FAILED: class (samples), ...``."""
    return "passed" if a.passed else "FAILED: " + ", ".join(
        f"{c.name} ({c.violating_samples} samples)" for c in a.constraints if c.hard and not c.ok)


def _variant_definitions(comp: Comparison) -> list[str]:
    """One line per variant: its name and what it is."""
    return [f"- `{o.variant.name}`: {o.variant.description}." for o in comp.outcomes] + [""]


def _variant_rows(comp: Comparison, definitions: bool = True) -> list[str]:
    """The table of every variant, after the variants' definitions (unless ``definitions`` is False)."""
    header = ["variant", "assembled (s)", "arrival (s)", "settled (s)", "e after assembly max / RMS (m)", "formation kept",
              "min obstacle clearance (m)", "min / max pair (m)", "peak axis accel (m/s^2)", "audit",
              "path length leader / mean (m)", "filter interventions (steps, max m/s)",
              "planner / filter (us per step)", "compute per sim s (s)"]
    rows = []
    for o in comp.outcomes:
        s, a = o.summary, o.audit
        audit = _audit_cell(a)
        rows.append([
            f"`{o.variant.name}`", _n(s.assembly_time), _arrival(comp, s.arrival_time), _n(s.settled_time),
            f"{_n(s.formation_error_after_assembly_max, none='n/a')} / {_n(s.formation_error_after_assembly_rms, none='n/a')}",
            _n(o.formation_kept), _n(s.min_obstacle_clearance, 4, "n/a"),
            f"{_n(s.min_pair_distance, 4, 'n/a')} / {_n(s.max_pair_distance, 4, 'n/a')}",
            _n(s.peak_axis_acceleration), audit,
            f"{s.path_length_leader:.1f} / {o.path_length_mean:.1f}",
            f"{o.intervention_steps}, {o.intervention_max:.3g}",
            f"{o.planner_us_per_step:.0f} / {o.filter_us_per_step:.0f}",
            f"{o.planner_per_sim_s + o.filter_per_sim_s:.3g}",
        ])
    lines = (["The variants:", ""] + _variant_definitions(comp)) if definitions else []
    lines += markdown_table(header, rows)
    if _starts_at_goal(comp.scenario):
        lines += ["", "The leader starts at its goal (an assembly test), so arrival reads 'at start'."]
    return lines


def comparison_markdown(comp: Comparison) -> str:
    """compare.md: the table of every variant, with what each variant is."""
    sc = comp.scenario
    lines = [f"# {sc.name}: variants side by side", "",
             f"{sc.n} agents, {len(sc.obstacles)} obstacles, dt = {sc.simulation.dt:g} s, t_max = "
             f"{sc.simulation.t_max:g} s, tau = {sc.planner.tau:g} s. Times are the first moment the "
             "formation error of every follower stays <= 0.05 m for 0.5 s (assembled) and the leader "
             f"within {sc.simulation.goal_tolerance:g} m of the goal (arrival), and from then on within it at "
             "<= 0.1 m/s per axis (settled); 'never' = not within t_max. "
             "Distances are measured on the trajectory; the audit column is the run's own audit.", ""]
    lines += _variant_rows(comp)
    lines += ["", "Figures: " + ", ".join(f"[{f}]({f})" for f in ("compare_formation_error.png", "compare_z_error.png",
                                                                  "compare_leader_path.png", "compare_distances.png")),
              "; per variant under `variants/<name>/`.", ""]
    return "\n".join(lines)


def write_comparison(comp: Comparison, folder: str | Path, per_run_figures: bool = True) -> None:
    """compare.json, compare.md, the overlays and ``variants/<name>/`` into ``folder``."""
    from safeform.analysis.audit import write_audit
    from safeform.present.overlay import write_overlays

    folder = Path(folder)
    atomic_write_text(folder / "compare.json", json.dumps(jsonable(comp.to_json()), indent=1) + "\n")
    atomic_write_text(folder / "compare.md", comparison_markdown(comp))
    write_overlays(comp, folder)
    for o in comp.outcomes:
        vdir = folder / "variants" / o.variant.name
        vdir.mkdir(parents=True, exist_ok=True)
        write_audit(o.audit, vdir)
        if per_run_figures:
            from safeform.present.figures import write_figures

            write_figures(o.result.trajectory, o.result.scenario, vdir)


def _claims_section(rep: Reproduction) -> list[str]:
    if not rep.verdicts:
        return ["The scenario lists no `paper_claims`.", ""]
    comp = rep.comparison

    def audit_of(v) -> str:
        o = comp.outcome(v.claim.variant)
        return "-" if o is None else _audit_cell(o.audit)

    def measured(v) -> str:
        if v.holds is None:
            return "-"
        if v.claim.quantity == "arrival_time":
            return _arrival(comp, v.measured)
        return _n(v.measured)

    rows = [[v.claim.source, f"`{v.claim.variant}`", v.claim.quantity, measured(v),
             {True: "**holds**", False: "**does not hold**", None: "not run"}[v.holds], audit_of(v), v.reason]
            for v in rep.verdicts]
    lines = markdown_table(["the paper says", "variant", "quantity", "measured here", "verdict",
                            "audit of that run", "detail"], rows)
    hold = [v for v in rep.verdicts if v.holds]
    fail = [v for v in rep.verdicts if v.holds is False]
    unsafe = [v for v in hold if audit_of(v).startswith("FAILED")]
    lines += ["", f"**In plain words.** {len(hold)} of {len(rep.verdicts)} claims hold here, {len(fail)} do not"
              + (f"; {len(unsafe)} of those that hold come from a run whose audit FAILED (the claimed value is "
                 "reached by breaking a hard limit)." if unsafe else ".")]
    if hold:
        lines.append("Holds: " + "; ".join(f"{v.claim.source.split(':')[0]} {v.claim.quantity} ({v.claim.variant})" for v in hold) + ".")
    if fail:
        lines.append("Does not hold: " + "; ".join(f"{v.claim.source.split(':')[0]} {v.claim.quantity} ({v.claim.variant})" for v in fail) + ".")
    return lines + [""]


def _causes(rep: Reproduction) -> list[str]:
    """Every failed claim with the measured evidence of why (numbers from these runs)."""
    comp, b = rep.comparison, rep.bounds
    sc = comp.scenario
    amax = max(sc.limits.a_max)
    lines = []
    accel_said: set[str] = set()  # the peak acceleration of a run is said once, at its first failed claim
    said: set[str] = set()
    for v in rep.verdicts:
        if v.holds is not False:
            continue
        o = comp.outcome(v.claim.variant)
        if o is None:  # a claim is judged false only when its variant ran
            continue
        lit = comp.outcome(v.claim.variant + "-literal") if not v.claim.variant.endswith("-literal") else None
        q = v.claim.quantity
        why = [f"- **{v.claim.source.split(':')[0]}, {q} (`{v.claim.variant}`)**: {v.reason}."]
        if q == "assembly_time":
            why.append(f"No flight within the limits assembles before {b.assembly_leader_cooperating:.2f} s "
                       f"(leader cooperating) or {b.assembly_leader_steady:.2f} s (leader steady) (safeform.analysis.bounds).")
        if q == "arrival_time":
            why.append(f"No flight within the limits arrives before {b.arrival_pass:.2f} s (passing the goal) "
                       f"or {b.arrival_stop:.2f} s (stopping at it).")
        if o is not None and v.claim.variant not in accel_said and q in ("assembly_time", "arrival_time"):
            accel_said.add(v.claim.variant)
            why.append(f"The peak per-axis acceleration of `{v.claim.variant}` is "
                       f"{o.summary.peak_axis_acceleration:.3g} m/s^2 (limit {amax:g}).")
        if lit is not None:
            lv = judge(v.claim.model_copy(update={"variant": lit.variant.name}), comp)
            jumps = lit.summary.peak_axis_acceleration > 1.5 * amax
            if lv.holds:
                why.append(f"With the clamp read literally (`{lit.variant.name}`) it holds ({_n(lv.measured)})"
                           + (f", at a peak acceleration of {lit.summary.peak_axis_acceleration:.3g} m/s^2: the paper's "
                              "result needs the velocity to jump, which its own limit forbids." if jumps else "."))
            else:
                why.append(f"Read literally (`{lit.variant.name}`) the value is {_n(lv.measured)}: the claim does not "
                           "hold there either.")
        if q in ("min_obstacle_centre_distance", "min_obstacle_clearance", "min_pair_distance", "max_pair_distance"):
            name = {"min_obstacle_centre_distance": "obstacle_clearance", "min_obstacle_clearance": "obstacle_clearance",
                    "min_pair_distance": "pair_separation", "max_pair_distance": "communication_range"}[q]
            try:
                c = o.audit.constraint(name)
                why.append(f"The audit finds {c.violating_samples} violating samples of {name}, worst margin "
                           f"{c.worst_margin:.3g} {c.unit} at t = {_n(c.worst_time)} s ({', '.join(c.worst_agents)}"
                           f"{', ' + c.worst_obstacle if c.worst_obstacle else ''})."
                           + (" The clamp knows no obstacle, neighbour or range: only the APF and the consensus keep "
                              "them, and they cannot when the velocity may not change faster than a_max."
                              if o.result.trajectory.filter in ("clamp", "none") else ""))
            except KeyError:
                pass
        if q == "formation_kept":
            e = o.summary.formation_error_after_assembly_max
            why.append("The formation never assembled." if o.summary.assembly_time is None else
                       f"After assembly the largest follower error is {_n(e)} m (kept means <= 0.1 m).")
        head, rest = why[0], [w for w in why[1:] if w not in said]  # no sentence twice in the section
        said.update(rest)
        lines.append(" ".join([head] + rest))
    if not lines:
        lines.append("Every claim the scenario lists holds here.")
    return lines + [""]


def _leader_bound_text(o) -> str:
    """Which safety rows held the leader back, and how often (qp variants only)."""
    lb = o.leader_bound
    if not lb:
        return ""
    kinds = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in sorted(lb.items(), key=lambda kv: -kv[1])
                      if k != "any")
    T = o.result.trajectory.T
    return (f" A safety row bound the leader's velocity on {lb.get('any', 0)} of {T} steps "
            f"({100 * lb.get('any', 0) / T:.3g} %" + (f"; by kind: {kinds}" if kinds else "") + ").")


def _safety(comp: Comparison) -> list[str]:
    """Per variant: the filter, the audit's verdict and the uncertified steps, measured."""
    out = []
    for o in comp.outcomes:
        a = o.audit
        bad = ", ".join(f"{c.name} at {c.violating_samples} samples (worst margin {c.worst_margin:.3g} {c.unit})"
                        for c in a.constraints if c.hard and not c.ok)
        out.append(f"- `{o.variant.name}` (filter `{o.result.trajectory.filter}`): "
                   + ("the audit finds no violation" if a.passed else f"the audit finds {bad}")
                   + f"; {o.result.uncertified_steps} steps the filter could not certify; nominal commands changed "
                     f"on {o.intervention_steps} of {o.result.trajectory.T} steps (largest change {o.intervention_max:.3g} m/s)."
                   + _leader_bound_text(o))
    qp = [o for o in comp.outcomes if o.result.trajectory.filter == "qp"]
    other = [o for o in comp.outcomes if o.result.trajectory.filter != "qp"]
    if qp and other:
        out.append("")
        out.append(f"Behind the QP filter {sum(o.audit.passed for o in qp)} of {len(qp)} variants pass the audit; "
                   f"without it {sum(o.audit.passed for o in other)} of {len(other)} do. The filter keeps limits; it "
                   "does not make a planner converge: compare assembly and arrival in the table above.")
    return out + [""]


def _study_table(studies: list[SensitivityStudy], label: str, unit: str, bound: float | None = None) -> list[str]:
    out = []
    for s in studies:
        rows = [[_n(p.value, 4), _n(p.assembly_time), _n(p.arrival_time), _n(p.late_formation_error_max),
                 "yes" if p.diverged else "no", "passed" if p.audit_passed else "FAILED " + ", ".join(p.hard_violations),
                 p.uncertified_steps, p.error or ""] for p in s.points]
        out += [f"`{s.variant}`:", ""]
        out += markdown_table([f"{label} ({unit})" if unit else label, "assembled (s)", "arrival (s)",
                       "max e in last second (m)", "diverged (e > 2 m)", "audit", "steps the filter could not certify",
                       "error"], rows)
        broken = [p for p in s.points if p.diverged]
        never = [p for p in s.points if p.assembly_time is None and not p.error]
        note = []
        if broken:
            where = f"consensus breaks (errors grow past 2 m) from {label} = {_n(broken[0].value, 4)} {unit}".strip()
            if bound:
                where += f" ({broken[0].value / bound:.2g} of the delay bound)"
            note.append(where)
        failed = [p for p in s.points if not p.audit_passed and not p.error]
        if failed and len(failed) < len(s.points):
            note.append("the audit fails at " + ", ".join(_n(p.value, 4) for p in failed))
        if never and len(never) < len(s.points):
            note.append(f"no assembly at {label} = " + ", ".join(_n(p.value, 4) for p in never))
        elif never:
            note.append("no value assembles")
        out += ["", ("Measured: " + "; ".join(note) + ".") if note else "Measured: every value assembles and none diverges.", ""]
    return out


def key_findings(rep: Reproduction) -> list[str]:
    """The 3-5 lines REPORT.md opens with, every number from the runs: the claims, the
    audits, the fastest run that keeps every limit against the lower bounds, and where
    the delay breaks consensus."""
    comp, b = rep.comparison, rep.bounds
    out = []
    hold = [v for v in rep.verdicts if v.holds]
    if rep.verdicts:
        unsafe = [v for v in hold if (o := comp.outcome(v.claim.variant)) is not None and not o.audit.passed]
        out.append(f"- **{len(hold)} of {len(rep.verdicts)} of the paper's claims hold here**"
                   + (f"; {len(unsafe)} of them only on runs whose audit FAILED." if unsafe else "."))
    passed = [o for o in comp.outcomes if o.audit.passed]
    out.append(f"- {len(passed)} of {len(comp.outcomes)} variants keep every hard limit (audit passed)"
               + (": " + ", ".join(f"`{o.variant.name}`" for o in passed) if passed else "")
               + (f"; failed: {', '.join(f'`{o.variant.name}`' for o in comp.outcomes if not o.audit.passed)}."
                  if len(passed) < len(comp.outcomes) else "."))
    safe_assembled = [o for o in passed if o.summary.assembly_time is not None]
    if safe_assembled:
        best = min(safe_assembled, key=lambda o: float(o.summary.assembly_time))  # type: ignore[arg-type]  # filtered above
        out.append(f"- Fastest assembly that keeps every limit: `{best.variant.name}` at "
                   f"{_n(best.summary.assembly_time)} s (arrival {_arrival(comp, best.summary.arrival_time)}"
                   f"{' s' if best.summary.arrival_time not in (None, 0) else ''}); no flight within the limits "
                   f"assembles before {b.assembly_leader_cooperating:.2f} s or arrives before {b.arrival_pass:.2f} s.")
    else:
        out.append(f"- No variant that keeps every limit assembles the formation within t_max = "
                   f"{comp.scenario.simulation.t_max:g} s (no flight within the limits could before "
                   f"{b.assembly_leader_cooperating:.2f} s).")
    for st in rep.tau[:1]:
        broken = [p for p in st.points if p.diverged]
        db = study_bound(comp.scenario)
        if broken and db.value:
            out.append(f"- Delay: `{st.variant}` breaks consensus from tau = {_n(broken[0].value, 4)} s "
                       f"({broken[0].value / db.value:.2g}x the bound {db.formula}).")
        elif st.points:
            out.append(f"- Delay: `{st.variant}` keeps consensus at every tau studied (up to "
                       f"{_n(max(p.value for p in st.points), 4)} s).")
    return out[:5] + [""]


def report_markdown(rep: Reproduction, command: str) -> str:
    """REPORT.md: key findings, the variants defined, the claims (each with its run's audit), the table of
    every variant, causes, figures, sensitivity (see the module docstring)."""
    comp = rep.comparison
    sc = comp.scenario
    lines = [f"# Reproduction: {sc.name}", "",
             f"> {sc.description.strip()}" if sc.description else "", "",
             f"Regenerate with `{command}` (safeform {package_version()}, commit {source_revision('')}, "
             f"Python {platform.python_version()}). Every number below was measured by that command; the per-variant "
             "audits are under `variants/<name>/audit.json`. The readings of the paper's garbled equations and "
             f"every assumption are in the header of `scenarios/{sc.name}.yaml`.", ""]
    lines[4:4] = ["## Key findings", ""] + key_findings(rep)
    lines += ["## The variants", ""] + _variant_definitions(comp)
    lines += ["## The paper's claims beside ours", ""]
    lines += _claims_section(rep)
    lines += ["## Every variant", ""]
    lines += _variant_rows(comp, definitions=False)
    lines += ["", "## Differences and their causes", ""]
    lines += _causes(rep)
    lines += ["## What the safety filter changes", ""]
    lines += _safety(comp)
    lines += ["## Figures", "",
              "| paper | here |", "|---|---|",
              "| Fig. 8 (flight in 3-D) | `variants/<name>/flight_3d.png`; leader paths overlaid: [compare_leader_path.png](compare_leader_path.png) |",
              "| Fig. 9 (QUAV-obstacle distances) | `variants/<name>/obstacle_distance.png`; overlaid: [compare_distances.png](compare_distances.png) |",
              "| Fig. 10 (traditional APF) | `variants/traditional/formation_error.png`, [compare_formation_error.png](compare_formation_error.png) |",
              "| Fig. 11 (pair distances) | `variants/<name>/pair_distance.png` |",
              "| Fig. 12 (positions per axis) | `variants/<name>/positions.png` |",
              "| Fig. 13 (formation errors) | `variants/<name>/formation_error.png` |",
              "| Fig. 14 (z error, protocol (4) without segmentation) | [compare_z_error.png](compare_z_error.png) |",
              "| Fig. 15 (speeds) | `variants/<name>/velocity.png` |", "",
              "![formation error](compare_formation_error.png)", "", "![z error](compare_z_error.png)", "",
              "![leader paths](compare_leader_path.png)", "", "![distances](compare_distances.png)", ""]
    if rep.tau or rep.gamma:
        lines += ["## Sensitivity", ""]
    if rep.tau:
        db = study_bound(sc)
        lines += [f"### Delay tau (bound {db.describe()})", "",
                  f"The bound is the one validate checks ({db.protocol}); protocol (2)'s pi/(2 lambda_n) = "
                  f"{sc.tau_bound:.4g} s (lambda_n = {sc.lambda_n:.4g}) is shown for comparison. The planner's delay "
                  "check is switched off for this study so tau can pass the bound.", "",
                  "![tau](sensitivity_tau.png)", ""]
        lines += _study_table(rep.tau, "tau", "s", db.value)
    if rep.gamma:
        lines += [f"### Gain gamma of protocol (26) (the paper: {sc.planner.gamma:g})", "", "![gamma](sensitivity_gamma.png)", ""]
        lines += _study_table(rep.gamma, "gamma", "")
    if rep.braking:
        lines += ["### The QP filter's braking fraction (safeform's parameter, not the paper's)", "",
                  "The braking rows keep every closing speed within about sqrt(2 f a_n h) (h: the distance left to "
                  "the limit; a_n: the deceleration the per-axis box gives along the row's normal), f = "
                  "`filter.braking_fraction`. f = 1 leaves the filter no reserve for the other rows of the same "
                  "step; the steps it could not certify and the audit, which knows nothing of the filter, show what "
                  "each value costs.",
                  "", "![braking](sensitivity_braking.png)", ""]
        lines += _study_table(rep.braking, "braking_fraction", "")
    lines += _tradeoff_section(rep)
    return "\n".join(lines) + "\n"


def _tradeoff_section(rep: Reproduction) -> list[str]:
    """The optimal planner's formation-tightness/arrival trade-off (issue #13): its table."""
    st = rep.tradeoff
    if st is None:
        return []
    b = st.stopping_bound
    lines = ["## Formation tightness against arrival (the optimal planner)", "",
             f"Each row is one run of `{st.variant}` (a cold IPOPT solve, the tracking law, the QP filter, the audit) "
             f"with `planner.optimal.eps_f` set to the tube radius; the stopping bound (`safeform.bounds`, arrival at "
             f"rest) is {_n(b, 4)} s. \"filter acts\": the share of control steps on which the filter changed some "
             "agent's nominal velocity by more than 0.01 m/s. The error after assembly is below the 0.05 m assembly "
             "tolerance by definition (assembly is the time from which the error stays within it); the error after the "
             "plan's own t_a shows what each tube lets the formation do.", "", "![trade-off](tradeoff_eps_f.png)", ""]
    rows = []
    for p in st.points:
        rows.append([f"{p.value:g}", _n(p.assembly_time), _n(p.settled_time),
                     _n(None if p.settled_time is None or b <= 0 else p.settled_time / b, 4),
                     f"{_n(p.formation_error_after_assembly_max)} / {_n(p.formation_error_after_assembly_rms)}",
                     f"{_n(p.error_after_plan_max)} / {_n(p.error_after_plan_rms)}",
                     f"{100 * p.acting_share:.2f} %", str(p.uncertified_steps), "passes" if p.audit_passed else "FAILS",
                     f"{_n(p.plan_t_a)} / {_n(p.plan_T)}",
                     f"{_n(p.build_time, 2)} / {_n(p.solve_time, 2)}",
                     f"fell back: {p.fallback}" if p.fallback else (p.ipopt_status or "")])
    lines += markdown_table(["eps_f (m)", "assembled (s)", "settled (s)", "settled / bound",
                             "e after assembly max / RMS (m)", "e after plan t_a max / RMS (m)", "filter acts", "uncertified", "audit",
                             "plan t_a / T (s)", "build / IPOPT (s)", "solve"], rows)
    return lines + [""]


def write_reproduction(rep: Reproduction, folder: str | Path, command: str, per_run_figures: bool = True) -> None:
    """Everything of ``write_comparison`` plus REPORT.md, reproduction.json and the study figures."""
    from safeform.present.overlay import sensitivity_png
    from safeform.sim.trajectory import atomic_write

    folder = Path(folder)
    write_comparison(rep.comparison, folder, per_run_figures)
    sc = rep.comparison.scenario
    for name, studies, bound, label in (("sensitivity_tau.png", rep.tau, study_bound(sc).value, "tau (s)"),
                                        ("sensitivity_gamma.png", rep.gamma, None, "gamma"),
                                        ("sensitivity_braking.png", rep.braking, None, "filter.braking_fraction")):
        if studies:
            data = sensitivity_png(studies, bound, label)
            atomic_write(folder / name, lambda fh, data=data: fh.write(data))
    if rep.tradeoff is not None:
        from safeform.present.tradeoff import tradeoff_png

        data = tradeoff_png(rep.tradeoff)
        atomic_write(folder / "tradeoff_eps_f.png", lambda fh, data=data: fh.write(data))
    atomic_write_text(folder / "reproduction.json", json.dumps(jsonable(rep.to_json()), indent=1) + "\n")
    atomic_write_text(folder / "REPORT.md", report_markdown(rep, command))


__all__ = ["Reproduction", "reproduce", "tau_values", "write_comparison", "write_reproduction",
           "comparison_markdown", "report_markdown", "VARIANTS", "get_variants", "GAMMA_VALUES",
           "SENSITIVITY_VARIANTS"]
