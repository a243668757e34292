"""The Python API: one call flies a scenario and judges it, as ``safeform plan`` does.

>>> import safeform
>>> r = safeform.plan("scenarios/head_on_swap.yaml")      # doctest: +SKIP
>>> r.audit.passed, r.summary.arrival_time                # doctest: +SKIP
>>> r.save("runs/head_on_swap")                           # doctest: +SKIP

:func:`plan` loads (or takes) a scenario, applies the overrides, runs the closed loop
(:func:`safeform.sim.loop.simulate`) and measures the run three ways: the summary
(:func:`safeform.analysis.metrics.summarize`), the limits' lower bounds
(:func:`safeform.analysis.bounds.lower_bounds`) and the independent audit of the recorded
trajectory (:func:`safeform.analysis.audit.audit_trajectory`). Nothing is written until
:meth:`PlanResult.save`; the figures and the playback page are made only when asked for.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safeform.world.scenario import Scenario, load_scenario, scenario_from_dict

if TYPE_CHECKING:  # the heavy modules are imported by plan() and the methods that need them
    from matplotlib.figure import Figure

    from safeform.analysis.audit import AuditReport
    from safeform.analysis.bounds import LowerBounds
    from safeform.analysis.metrics import RunSummary
    from safeform.present.figure_jobs import FigureWorker, FigureWorkers
    from safeform.sim.loop import SimulationResult
    from safeform.sim.trajectory import Trajectory

__all__ = ["PlanResult", "plan", "prepare_scenario"]


def prepare_scenario(scenario_or_path: Scenario | str | os.PathLike | Mapping[str, Any], *,
                     planner: str | None = None, filter: str | None = None,  # noqa: A002 - the CLI's word
                     seed: int | None = None, allow_outside_meshes: bool = False) -> Scenario:
    """The validated scenario that :func:`plan` flies, overrides applied.

    Args:
        scenario_or_path: a :class:`Scenario`, a scenario YAML file, or a mapping as read
            from one.
        planner: a registered planner name, replaces ``planner.kind``.
        filter: a registered filter name, replaces ``filter.kind``.
        seed: replaces ``planner.seed``.
        allow_outside_meshes: let a scenario file's meshes lie outside its folder (only for
            files you trust; see :func:`safeform.world.scenario.scenario_from_dict`).

    Raises:
        ScenarioError: the file or mapping is not a valid scenario, or an override is not
            (e.g. an unknown planner name); the message names the file and the field.
    """
    if isinstance(scenario_or_path, Scenario):
        sc = scenario_or_path
    elif isinstance(scenario_or_path, Mapping):
        sc = scenario_from_dict(dict(scenario_or_path))
    else:
        sc = load_scenario(scenario_or_path, allow_outside_meshes=allow_outside_meshes)
    overrides: dict[str, dict[str, Any]] = {}
    if planner is not None:
        overrides.setdefault("planner", {})["kind"] = planner
    if seed is not None:
        overrides.setdefault("planner", {})["seed"] = seed
    if filter is not None:
        overrides["filter"] = {"kind": filter}
    return sc.with_overrides(**overrides) if overrides else sc


def plan(scenario_or_path: Scenario | str | os.PathLike | Mapping[str, Any], *, planner: str | None = None,
         filter: str | None = None, seed: int | None = None,  # noqa: A002 - the CLI's word
         progress: Callable[[float, float], None] | None = None, source: str | None = None,
         on_stage: Callable[[str], None] | None = None,
         on_measured: Callable[["Trajectory", Scenario], None] | None = None) -> "PlanResult":
    """Fly a scenario through planner, filter and dynamics, then summarise and audit it.

    Args:
        scenario_or_path: a :class:`Scenario`, a scenario YAML file, or a mapping.
        planner: override ``planner.kind`` (a name of ``safeform.registry.PLANNERS``).
        filter: override ``filter.kind`` (a name of ``safeform.registry.FILTERS``).
        seed: override ``planner.seed``.
        progress: called as ``progress(t, t_max)`` (s) while the loop runs.
        source: the file named in the run folder's ``scenario.yaml`` header (default: the
            path given, if one was).
        on_stage: called with ``"flying"`` before the loop and ``"auditing"`` after it.
        on_measured: called as ``on_measured(trajectory, scenario)`` once the summary has
            measured the record (its limit checks are cached on ``trajectory``, the part
            before any divergence), before the audit: e.g. to start drawing the figures on
            another core (:class:`safeform.present.figure_jobs.FigureWorker`).

    Returns:
        The :class:`PlanResult`. ``result.audit.passed`` is the verdict on the recorded
        trajectory. A run whose state diverged (NaN or infinity in p or v) fails the audit
        (constraint ``finite_state``); its summary, figures and playback show the rows
        before the divergence.

    Raises:
        ScenarioError: the scenario or an override is invalid (nothing was flown).
    """
    import numpy as np

    from safeform.analysis.audit import audit_trajectory
    from safeform.analysis.bounds import lower_bounds
    from safeform.analysis.metrics import summarize
    from safeform.sim.loop import simulate

    sc = prepare_scenario(scenario_or_path, planner=planner, filter=filter, seed=seed)
    if source is None and isinstance(scenario_or_path, (str, os.PathLike)):
        source = os.fspath(scenario_or_path)
    if on_stage is not None:
        on_stage("flying")
    result = simulate(sc, progress=progress)
    if on_stage is not None:
        on_stage("auditing")
    traj = result.trajectory
    row = traj.first_non_finite_row()
    shown = traj if row is None else traj.head(row)  # as PlanResult.finite_trajectory
    measured = shown if shown.T else traj
    with np.errstate(all="ignore"):  # a diverged run at row 0 has nothing finite to measure
        summary = summarize(measured, result.scenario)
    if on_measured is not None:
        on_measured(shown, result.scenario)
    return PlanResult(scenario=result.scenario, result=result, summary=summary, bounds=lower_bounds(result.scenario),
                      audit=audit_trajectory(traj, result.scenario), source=source)


def _fmt_time(x: float | None) -> str:
    return "never" if x is None else f"{x:.3g} s"


def _solve_line(info: dict | None) -> str | None:
    """'Solve_Succeeded, 103 iterations, 4.2 s, constraint violation 1.8e-08' for a planner
    that reports its first solve (``plan_info['initial']``, e.g. the optimal planner)."""
    first = (info or {}).get("initial") if isinstance(info, dict) else None
    if not isinstance(first, dict) or "status" not in first:
        return None
    parts = [str(first["status"])]
    if first.get("iterations") is not None:
        parts.append(f"{first['iterations']} iterations")
    if first.get("solve_time") is not None:
        parts.append(f"{float(first['solve_time']):.1f} s")
    if first.get("constraint_violation") is not None:
        parts.append(f"constraint violation {float(first['constraint_violation']):.2g}")
    if first.get("success") and first.get("converged") is False:
        parts.append("a feasible point taken at the limit (not proved minimal)")
    return ", ".join(parts)


def deadlock_line(info: dict | None) -> str | None:
    """'2 agents (F1 from 1.23 s, ongoing; F2 ...)' for a filter that reports deadlock
    episodes (``filter_info['deadlocks']``: qp-distributed), '0' when it reports none, or
    None for a filter that does not track deadlock."""
    eps = (info or {}).get("deadlocks") if isinstance(info, dict) else None
    if not isinstance(eps, list):
        return None
    if not eps:
        return "0"
    agents = sorted({str(e.get("name", e.get("agent"))) for e in eps})
    parts = [f"{e.get('name', e.get('agent'))} from {float(e['start']):.2f} s for {float(e['duration']):.2f} s"
             + (", ongoing at the end" if e.get("ongoing") else "") for e in eps[:4]]
    more = f"; {len(eps) - 4} more" if len(eps) > 4 else ""
    return f"{len(agents)} agent{'s' if len(agents) != 1 else ''} ({'; '.join(parts)}{more})"


@dataclass
class PlanResult:
    """A flown and judged scenario: what :func:`plan` returns.

    Attributes:
        scenario: the scenario that ran, overrides applied.
        result: the simulation result (trajectory, arrival, timings, exact step counts).
        summary: the measured mission metrics (s, m, m/s, m/s^2).
        bounds: the lower bounds on assembly and arrival the limits allow, s.
        audit: the independent audit of the trajectory; ``audit.passed`` is the verdict.
        source: the scenario file it came from, or None.
    """

    scenario: Scenario
    result: "SimulationResult"
    summary: "RunSummary"
    bounds: "LowerBounds"
    audit: "AuditReport"
    source: str | None = None

    @property
    def trajectory(self) -> "Trajectory":
        """The record: t (T,) s, p and v (T, n, 3) m and m/s, the filter's record per row."""
        return self.result.trajectory

    @property
    def diverged_at(self) -> float | None:
        """Time (s) of the first recorded row whose state is NaN or infinite, or None."""
        row = self.trajectory.first_non_finite_row()
        return None if row is None else float(self.trajectory.t[row])

    @property
    def finite_trajectory(self) -> "Trajectory":
        """The record up to its first non-finite row (all of it unless the run diverged)."""
        row = self.trajectory.first_non_finite_row()
        return self.trajectory if row is None else self.trajectory.head(row)

    @property
    def planner(self) -> str:
        """The planner's registered name (``planner.kind``)."""
        return self.scenario.planner.kind

    @property
    def filter(self) -> str:
        """The filter's registered name (``filter.kind``)."""
        return self.scenario.filter.kind

    def __repr__(self) -> str:
        verdict = "PASSED" if self.audit.passed else "FAILED"
        return (f"PlanResult(scenario={self.scenario.name!r}, planner={self.planner!r}, filter={self.filter!r}, "
                f"assembly={_fmt_time(self.summary.assembly_time)}, arrival={_fmt_time(self.summary.arrival_time)}, "
                f"audit={verdict})")

    def record(self) -> dict:
        """The content of ``summary.json``: the metrics, the bounds and the run's timings."""
        sc, result = self.scenario, self.result
        out = {"scenario": sc.name, "planner": sc.planner.kind, "filter": sc.filter.kind, "seed": sc.planner.seed,
               "summary": self.summary.to_dict(), "lower_bounds": self.bounds.to_dict(),
               "real_time_factor": result.real_time_factor, "wall_time": result.wall_time}
        if result.planner_fallback:
            out["planner_fallback"] = result.planner_fallback
        if result.planner_info:
            out["planner_info"] = result.planner_info
        if result.filter_info:
            out["filter_info"] = result.filter_info
        return out

    def report_table(self) -> dict:
        """The key numbers shown at the top of ``report.html``."""
        s, b, result = self.summary, self.bounds, self.result
        return {
            "scenario": self.scenario.name,
            "planner": self.scenario.planner.kind,
            **({"PLANNER FELL BACK": f"to the paper planner: {result.planner_fallback}"}
               if result.planner_fallback else {}),
            **({"plan solve (IPOPT)": _solve_line(result.planner_info)} if _solve_line(result.planner_info) else {}),
            "filter": result.trajectory.filter,
            **({"held still by the filter (deadlock)": deadlock_line(result.filter_info)}
               if deadlock_line(result.filter_info) not in (None, "0") else {}),
            "formation assembled (s)": s.assembly_time,
            "leader arrival (s)": s.arrival_time,
            "leader settled, <= 0.1 m/s per axis (s)": s.settled_time,
            "assembly lower bound, leader steady (s)": round(b.assembly_leader_steady, 3),
            "assembly lower bound, leader cooperating (s)": round(b.assembly_leader_cooperating, 3),
            "arrival lower bound, passing / stopping (s)": f"{b.arrival_pass:.2f} / {b.arrival_stop:.2f}",
            "min QUAV-obstacle centre distance (m)": s.min_obstacle_centre_distance,
            "min obstacle clearance, distance to the surface - R_S (m)": s.min_obstacle_clearance,
            "min / max pair distance (m)": (f"{s.min_pair_distance:.3f} / {s.max_pair_distance:.3f}"
                                            if s.min_pair_distance is not None else "n/a"),
            "peak speed per axis (m/s)": s.peak_axis_speed,
            "peak acceleration per axis (m/s^2)": s.peak_axis_acceleration,
            "real-time factor": round(result.real_time_factor, 2),
            **({"state diverged (NaN, infinity or beyond 1e100) at (s)": self.diverged_at} if self.diverged_at is not None else {}),
        }

    def figures(self) -> "dict[str, Figure]":
        """The run's matplotlib figures, keyed by the file name ``save`` gives them (not written)."""
        from safeform.present.figures import build_figures

        return build_figures(self.finite_trajectory, self.scenario)

    def playback_html(self) -> str:
        """The standalone meshcat playback page, as an HTML string (not written)."""
        from safeform.present.playback import render_playback_html

        return render_playback_html(self.finite_trajectory, self.scenario)

    def write_into(self, folder: str | Path, name: str | None = None, artifacts: bool = True, *,
                   parallel: bool = False, on_stage: Callable[[str], None] | None = None,
                   figures: "FigureWorker | FigureWorkers | None" = None) -> None:
        """Write the run folder's files into the existing folder ``folder`` (not atomic as a whole).

        ``name`` is the run folder's final path, which audit and report show (default
        ``folder``). Use :meth:`save` unless you manage the folder yourself.

        With ``parallel`` the figures are drawn on two cores, part of them in a forked child
        process (:func:`safeform.present.figure_jobs.write_figures_parallel`), while this
        process draws the rest and writes the playback page; otherwise here, one after the
        other. With ``figures``, a :class:`~safeform.present.figure_jobs.FigureWorker` (or
        ``FigureWorkers``) that
        was already sent this run's trajectory (``plan(on_measured=...)``), its child draws
        them (and writes the playback page when its job holds
        :data:`~safeform.present.figure_jobs.PLAYBACK`; otherwise this process writes it
        meanwhile), and matplotlib is never imported here. The files are the same either way.
        ``on_stage`` is called with ``"writing figures"`` before the artefacts.
        """
        from safeform.analysis.audit import write_audit
        from safeform.sim.runfolder import write_core

        folder = Path(folder)
        name = str(folder) if name is None else str(name)
        write_core(folder, self.result, self.record(), self.source)
        report = dataclasses.replace(self.audit, run_dir=name)
        write_audit(report, folder)
        if not artifacts:
            return
        if on_stage is not None:
            on_stage("writing figures")
        from safeform.present.playback import write_playback_html
        from safeform.present.report import write_report_html

        shown = self.finite_trajectory
        figs: list[Path] = []
        if shown.T and figures is not None and figures.submitted:
            if not figures.playback:
                write_playback_html(shown, self.scenario, folder / "playback.html")
            figs = figures.collect()
        elif shown.T and parallel:
            from safeform.present.figure_jobs import write_figures_parallel

            def playback() -> None:
                write_playback_html(shown, self.scenario, folder / "playback.html")

            figs = write_figures_parallel(shown, self.scenario, folder, also=playback)
        elif shown.T:
            from safeform.present.figures import write_figures

            figs = write_figures(shown, self.scenario, folder)
            write_playback_html(shown, self.scenario, folder / "playback.html")
        write_report_html(folder, self.report_table(), report.to_json(), figs,
                          title=f"safeform run report: {Path(name).name}")

    def save(self, out: str | Path, *, artifacts: bool = True, force: bool = False) -> Path:
        """Write the run folder ``out`` as ``safeform plan --out`` does, all or nothing; return it.

        Files: trajectory.npz, scenario.yaml, summary.json, audit.json, audit.md and, with
        ``artifacts`` (the default), the figures (*.png), report.html and playback.html.
        Everything is written into a staging folder beside ``out`` that then replaces it
        (:class:`safeform.sim.runfolder.RunFolder`). Only a folder that safeform wrote (its
        marker file) or an empty one is replaced, unless ``force``.

        Raises:
            OutputError: ``out`` cannot be written, or holds something safeform did not write.
        """
        from safeform.sim.runfolder import RunFolder

        out = Path(out)
        with RunFolder(out, force=force) as staging:
            self.write_into(staging.path, str(out), artifacts=artifacts)
        return out
