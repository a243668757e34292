"""The independent audit: judge a recorded run from its trajectory alone.

The audit reads ``RUN_DIR/trajectory.npz`` and ``RUN_DIR/scenario.yaml`` and checks every
hard limit of the scenario against the recorded motion, never against the filter's own
bookkeeping (``filter_status``, ``slack``, ...). Those are only reported, and compared with
what the trajectory shows (``filter_record["claims_vs_trajectory"]``).

The recorded motion (see :mod:`safeform.sim.trajectory`): row k is the state at t_k; v[k] is
applied during [t_k, t_k + dt], so p[k+1] = p[k] + dt v[k] and the agents move on straight
segments between samples. The velocity before row 0 is zero.

Constraint classes (names as in the paper: R_S safety radius, R_C communication radius,
R_O obstacle radius):

``velocity`` (hard)
    |v[k, i, c]| <= v_max[c] per axis c, every row. margin = v_max[c] - |v| (m/s).
``acceleration`` (hard)
    |v[k] - v_before[k]| / dt <= a_max[c] per axis, every row, the jump from rest at row 0
    included. margin = a_max[c] - |dv| / dt (m/s^2).
``obstacle_clearance`` (hard)
    the QUAV's safety sphere (radius R_S) must not touch an obstacle: margin =
    distance(QUAV centre, obstacle surface) - R_S (m) on the exact shape. At the samples
    the margins come from the one per-sample checker (:mod:`safeform.analysis.limits`,
    shared with the summary, the figures and the playback: closed forms, exact signed
    distances for boxes, cylinders and meshes); python-fcl re-measures, independently,
    every violating sample, each agent's and each obstacle's closest approach and every
    sample within ``FCL_BAND`` of contact (``metrics["fcl_sample_check"]``), and a verdict
    the two disagree on fails the audit (``consistency``). Between samples: the capsule of
    radius R_S swept along p[k] -> p[k+1], by python-fcl. Spheres: an
    ``fcl.Sphere(R_S)``-radius capsule against the obstacle's sphere. Boxes, cylinders,
    meshes (which FCL cannot inflate by R_S): the capsule against the exact shape, capped
    by the margins of the step's two ends (a capsule wholly inside a mesh touches no
    triangle). A KD-tree broad phase over the obstacles' bounding spheres, then their
    bounding boxes, picks the few (step, obstacle) pairs FCL must look at: those within
    reach of a violation or of the worst sample margin.
``pair_separation`` (hard)
    ||p_i - p_j|| >= 2 R_S at every sample for every pair (the samples from the one
    per-sample checker); between samples the minimum distance of the two linear motions
    over the step (closed form) as well. margin =
    ||p_i - p_j|| - 2 R_S (m).
``communication_range`` (hard)
    ||p_i - p_j|| <= R_C for the pairs of ``Scenario.range_pair_mask``. The distance of two
    linear motions is convex in time, so its maximum over a step is at a sample: samples
    suffice. margin = R_C - ||p_i - p_j|| (m).
``formation_error`` (soft, reported, never fails the audit)
    e_i = ||p_i - p_leader - offset_i|| (m). Assembly time = the first t_k from which
    max_i e_i <= 0.05 m holds for at least 0.5 s (observed in the record); the result's
    ``metrics`` holds ``assembly_time`` (None if never), and the max and RMS error after
    assembly. limit = 0.05 m; margin = 0.05 - max_i e_i over the rows after assembly (the
    whole run if the formation never assembled).

Comparisons use a relative tolerance of 1e-9 of the limit (``REL_TOL``): a value exactly
at its limit (within floating-point noise) is not a violation, and its margin is reported
as 0. A negative margin always means a violation.

``value`` in ``first_violation`` and ``per_agent`` is the measured quantity: |v| on the axis
(velocity), |dv| / dt on the axis (acceleration), the distance from the QUAV centre to the
obstacle surface (obstacle_clearance), the distance between the two agents (pair_separation,
communication_range), e_i (formation_error).

Times: a worst or first violation at a sample is reported at t_k; one between samples at
t_k + s dt, s in [0, 1] being the fraction of the step (closest approach for the worst;
the moment the limit is crossed for the first violation). ``first_violation_time`` is the
first moment the piecewise-linear recorded motion violates the limit, so for a sample
inside an obstacle it lies in the step before that sample (``first_violation["sample_time"]``
gives the first violating sample itself).

The audit also checks that the record is self-consistent (``consistency``): p[k+1] =
p[k] + dt v[k] within 1e-9 m (+1e-12 relative), and t on the grid t_0 + k dt. An
inconsistent record fails the audit (its velocities cannot vouch for its positions).

audit.json (``AuditReport.to_json()``), schema_version 1. Non-finite numbers are written
as null (e.g. the worst obstacle margin of a scenario without obstacles)::

    {
      "schema_version": 1,
      "run_dir": str, "scenario": str, "filter": str,
      "T": int (rows), "dt": float (s), "duration": float (s, t[-1] - t[0]),
      "passed": bool,                      # no hard violation and a consistent record
      "hard_violations": [str],            # names of the hard classes that failed
      "constraints": [                     # one per class, in the order listed above
        {"name": str, "hard": bool, "ok": bool, "limit": float,
         "unit": "m/s" | "m/s^2" | "m",
         "worst_margin": float | null, "worst_time": float | null,
         "worst_agents": [str], "worst_obstacle": str | null,
         "violating_samples": int,         # rows with at least one violation at the sample
         "first_violation_time": float | null,
         "first_violation": null | {"time", "row", "between_samples": bool, "sample_time",
                                    "agents": [str], "obstacle": str | null,
                                    "value", "margin", "axis" (per-axis classes)},
         "between_samples": {"checked": bool, "method": str, ...; for obstacle_clearance and
                             pair_separation also "steps_checked", "steps_violating",
                             "steps_violating_between_clean_samples", "worst_margin",
                             "worst_time", "worst_agents", "worst_obstacle",
                             "first_between_clean_samples": null | {...}},
         "per_agent": {name: {"worst_margin", "worst_time", "worst_with",
                              "violating_samples", "first_violating_sample_time",
                              "steps_violating_between_clean_samples"}},
         "per_obstacle": {name: {...}},    # obstacle_clearance only
         "metrics": {...},                 # class-specific (formation: assembly_time, ...)
         "detail": str}
      ],
      "filter_record": {"filter", "certifies", "steps" (control steps, exact), "rows",
                        "uncertified_steps", "status_counts" (of rows),
                        "steps_with_slack", "fallback_steps", "slack_total", "slack_max",
                        "first_slack_time", "first_fallback_time",
                        "intervention_max", "intervention_median", "intervention_p99",
                        "steps_modified", "intervention_record_mismatch_steps",
                        "solve_time_median", "solve_time_p99", "solve_time_max",
                        "solve_time_total", "iterations_median", "iterations_max",
                        "iterations_mean", "active_rows_max", "active_rows_mean",
                        "claims_vs_trajectory": {"certified_steps", "false_claims",
                            "by_constraint": {name: int}, "first_false_claim_time",
                            "first_false_claim_rows": [int], "uncertified_steps_violating",
                            "definition"}},
      "consistency": {"ok", "position_residual_max", "position_residual_tolerance",
                      "steps_inconsistent", "first_inconsistent_time",
                      "time_grid_residual_max", "issues": [str], "warnings": [str]}
    }
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fcl
import numpy as np
from scipy.spatial import cKDTree

from safeform.errors import RunDirError, ScenarioError
from safeform.formatting import fmt_number as _num
from safeform.formatting import jsonable as _jsonable
from safeform.formatting import markdown_table as _table
from safeform.world.geometry import POINT_RADIUS, SPHERE, ObstacleSet, fcl_signed_distance
from safeform.analysis.limits import REL_TOL, Limits, _flatten, limits_of, obstacle_boxes, obstacle_margins
from safeform.analysis.metrics import ASSEMBLY_HOLD, ASSEMBLY_TOL, exact_step_counts, first_sustained_index
from safeform.world.scenario import Scenario, load_scenario
from safeform.sim.trajectory import DIVERGED_ABOVE, Trajectory, atomic_write_text

SCHEMA_VERSION = 1

#: Assembly: max_i e_i <= this (m) held for ASSEMBLY_HOLD s (safeform.analysis.metrics defines both).
ASSEMBLY_TOLERANCE = ASSEMBLY_TOL
#: Slack added to the broad-phase reach around FCL's own accuracy (m).
_FCL_PAD = 1e-6
#: Samples this close to contact (m) are re-measured with python-fcl as a second line.
FCL_BAND = 1e-4
#: Largest difference (m) of python-fcl and the closed form not counted as a disagreement.
FCL_AGREEMENT = 1e-6
#: Rows x pairs per chunk of the vectorised pair checks.
_CHUNK = 1_000_000

CONSTRAINT_NAMES = (
    "velocity",
    "acceleration",
    "obstacle_clearance",
    "pair_separation",
    "communication_range",
    "formation_error",
)
_UNITS = {
    "velocity": "m/s",
    "acceleration": "m/s^2",
    "obstacle_clearance": "m",
    "pair_separation": "m",
    "communication_range": "m",
    "formation_error": "m",
}
_AXES = "xyz"
_NONE = np.iinfo(np.int64).max


# ---- results ---------------------------------------------------------------------------


@dataclass
class ConstraintResult:
    """The audit of one constraint class.

    Attributes:
        name: one of ``CONSTRAINT_NAMES``.
        hard: a hard limit (a violation fails the audit); ``formation_error`` is soft.
        limit: the limit (per-axis classes: the largest over the axes; ``detail`` and
            ``metrics["limit_per_axis"]`` give each), in ``unit``.
        worst_margin: min over samples of the margin to the limit (negative = violated);
            ``inf`` when there is nothing to check (no obstacles, a single agent).
        worst_time: when (s), or None.
        worst_agents: the agent(s) of the worst margin.
        worst_obstacle: the obstacle of the worst margin (obstacle_clearance), else None.
        violating_samples: rows with at least one violation at the sample.
        first_violation_time: first moment the recorded motion violates the limit (s).
        first_violation: row, agents, obstacle, value and margin there (see the module doc).
        between_samples: what the swept/continuous check between samples found.
        detail: the definition checked, in words.
        per_agent: per-agent worst margin, when, against what, violating samples.
        per_obstacle: per-obstacle summary (obstacle_clearance only).
        metrics: class-specific numbers (formation_error: ``assembly_time``, ...).
    """

    name: str
    hard: bool
    limit: float
    worst_margin: float
    worst_time: float | None
    worst_agents: list[str]
    worst_obstacle: str | None
    violating_samples: int
    first_violation_time: float | None
    first_violation: dict | None
    between_samples: dict
    detail: str
    per_agent: dict = field(default_factory=dict)
    per_obstacle: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)

    @property
    def unit(self) -> str:
        """Unit of ``limit`` and the margins."""
        return _UNITS.get(self.name, "")

    @property
    def ok(self) -> bool:
        """No violation of this class, at the samples or between them."""
        return self.violating_samples == 0 and int(self.between_samples.get("steps_violating", 0)) == 0

    def to_json(self) -> dict:
        """A JSON-ready dict (non-finite numbers become None)."""
        d = {
            "name": self.name,
            "hard": self.hard,
            "ok": self.ok,
            "limit": self.limit,
            "unit": self.unit,
            "worst_margin": self.worst_margin,
            "worst_time": self.worst_time,
            "worst_agents": list(self.worst_agents),
            "worst_obstacle": self.worst_obstacle,
            "violating_samples": self.violating_samples,
            "first_violation_time": self.first_violation_time,
            "first_violation": self.first_violation,
            "between_samples": self.between_samples,
            "per_agent": self.per_agent,
            "per_obstacle": self.per_obstacle,
            "metrics": self.metrics,
            "detail": self.detail,
        }
        return _jsonable(d)


@dataclass
class AuditReport:
    """The whole audit of one run (see the module docstring for the JSON form)."""

    run_dir: str
    scenario: str
    filter: str
    T: int
    dt: float
    duration: float
    constraints: list[ConstraintResult]
    filter_record: dict
    consistency: dict = field(default_factory=lambda: {"ok": True, "issues": [], "warnings": []})
    coverage: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        """No hard limit violated (and the record is self-consistent; with record_every > 1
        also no violation that the rows prove between them, see ``coverage``)."""
        return (all(c.ok for c in self.constraints if c.hard) and bool(self.consistency.get("ok", True))
                and not self.coverage.get("proven_violations"))

    @property
    def hard_violations(self) -> list[str]:
        """Names of the hard classes with a violation."""
        return [c.name for c in self.constraints if c.hard and not c.ok]

    def constraint(self, name: str) -> ConstraintResult:
        """The result of the class called ``name``."""
        for c in self.constraints:
            if c.name == name:
                return c
        raise KeyError(f"no constraint class {name!r}; the audit has {[c.name for c in self.constraints]}")

    def to_json(self) -> dict:
        """The audit.json content (a dict with ``"schema_version": 1``)."""
        return _jsonable(
            {
                "schema_version": SCHEMA_VERSION,
                "run_dir": self.run_dir,
                "scenario": self.scenario,
                "filter": self.filter,
                "T": self.T,
                "dt": self.dt,
                "duration": self.duration,
                "passed": self.passed,
                "hard_violations": self.hard_violations,
                "constraints": [c.to_json() for c in self.constraints],
                "filter_record": self.filter_record,
                "consistency": self.consistency,
                "coverage": self.coverage,
            }
        )

    def to_markdown(self) -> str:
        """A readable audit.md: verdict, a summary table, a table per class, the filter record."""
        return _markdown(self)


# ---- entry points ----------------------------------------------------------------------


def audit_trajectory(traj: Trajectory, scenario: Scenario, run_dir: str = "") -> AuditReport:
    """Audit a recorded run against its scenario's limits (no I/O).

    Args:
        traj: the record; p, v (T, n, 3) in m, m/s, t (T,) s, dt s.
        scenario: the scenario that ran (limits, obstacles, offsets, leader, pairs).
        run_dir: only copied into the report.

    Returns:
        The :class:`AuditReport`; ``report.passed`` is False on any hard violation.

    A trajectory whose positions or velocities become NaN, infinite or larger than
    ``DIVERGED_ABOVE`` (1e100) in magnitude diverged: the rows
    before the first such row are audited as usual, and a failed hard constraint
    ``finite_state`` (:data:`DIVERGENCE`) is added, so the audit does not pass.

    Raises:
        RunDirError: the trajectory is empty, does not match the scenario's agents, or has
            arrays of inconsistent shapes or non-finite times.
    """
    diverged = traj.first_non_finite_row()
    if diverged is not None:
        return _audit_diverged(traj, scenario, run_dir, diverged)
    _check_record(traj, scenario, str(Path(run_dir) / "trajectory.npz") if run_dir else "trajectory")
    p = np.asarray(traj.p, dtype=float)
    v = np.asarray(traj.v, dtype=float)
    t = np.asarray(traj.t, dtype=float)
    k_rec = int(getattr(traj, "record_every", 1))
    dt = float(traj.dt) * k_rec  # time between rows: the control period when every step is a row
    T, n = p.shape[:2]
    names = list(scenario.names)
    lim = scenario.limits
    v_max = np.asarray(lim.v_max, dtype=float)
    a_max = np.asarray(lim.a_max, dtype=float)
    obstacles = ObstacleSet.from_scenario(scenario)

    chk = limits_of(traj, scenario)  # the one per-sample checker, shared with summary and figures
    vel, vel_rows = _check_velocity(v, t, names, v_max, chk.v_bad)
    v_before = np.zeros_like(v)
    v_before[1:] = v[:-1]
    acc, acc_rows = _check_acceleration(v, v_before, t, dt, names, a_max, chk.a_bad)
    obs, obs_rows = _check_obstacles(p, t, dt, names, obstacles, float(lim.R_S), chk)
    sep, sep_rows, rng, rng_rows = _check_pairs(p, t, dt, names, float(lim.R_S), float(lim.R_C),
                                                scenario.range_pair_mask, lim.range_pairs, chk)
    form = _check_formation(p, t, names, scenario.leader, scenario.offsets)
    if k_rec > 1:  # the segments between rows are chords of an unknown path
        reach = float(np.linalg.norm(v_max)) * dt / 2
        _chords_prove_nothing(obs, reach)
        _chords_prove_nothing(sep, 2 * reach)
    constraints = [vel, acc, obs, sep, rng, form]

    step_viol = {
        "velocity": vel_rows,
        "acceleration": acc_rows,
        "obstacle_clearance": obs_rows,
        "pair_separation": sep_rows,
        "communication_range": rng_rows,
    }
    record = _filter_record(traj, t, step_viol)
    consistency = _consistency(traj, scenario, p, v, t, dt)
    fc = obs.metrics.get("fcl_sample_check") or {}
    if fc.get("verdict_disagreements"):
        d = fc["first_disagreement"]
        consistency["issues"].append(
            f"python-fcl and the closed-form clearance disagree on {fc['verdict_disagreements']} samples "
            f"(first {d['agent']} at {d['obstacle']}, t = {d['time']:.6g} s: {d['closed_form_margin']:.3g} m vs "
            f"{d['fcl_margin']:.3g} m)")
        consistency["ok"] = False
    coverage = _coverage(k_rec, float(traj.dt), p, scenario, constraints)
    return AuditReport(
        run_dir=str(run_dir),
        scenario=scenario.name,
        filter=str(traj.filter),
        T=int(T),
        dt=dt,
        duration=float(t[-1] - t[0]),
        constraints=constraints,
        filter_record=record,
        consistency=consistency,
        coverage=coverage,
    )


def _chords_prove_nothing(c: ConstraintResult, loss: float) -> None:
    """With record_every > 1, a between-rows violation of ``c`` found along the straight
    segment p[j] -> p[j+1] proves one only if it is deeper than ``loss``.

    The flown path at fraction s of the row interval T lies within 2 s (1 - s) ||v_max|| T
    <= ||v_max|| T / 2 = reach of the chord's point (it is within ||v_max|| s T of p[j] and
    ||v_max|| (1 - s) T of p[j+1]; the velocity limit assumed between rows, as in
    ``coverage``), so a clearance (pair distance) on the path differs from the chord's by at
    most reach (2 reach). Shallower entries, e.g. chords of an arc that hugs a sphere, are
    kept as ``chord_steps_entering`` and leave the class not certified between rows
    (``coverage``), not violated.
    """
    b = c.between_samples
    n = int(b.get("steps_violating", 0))
    w = b.get("worst_margin")
    if not n or w is None or not (float(w) >= -loss):
        return
    b["chord_steps_entering"] = n
    b["steps_violating"] = 0
    if "steps_violating_between_clean_samples" in b:
        b["steps_violating_between_clean_samples"] = 0
    b["first_chord_entry"] = b.pop("first_between_clean_samples", None)
    for table in (c.per_agent, c.per_obstacle):  # the same counts per agent and per obstacle
        for row in table.values():
            if row.get("steps_violating_between_clean_samples"):
                row["chord_steps_entering"] = row["steps_violating_between_clean_samples"]
                row["steps_violating_between_clean_samples"] = 0
    b["chord_note"] = (f"record_every > 1: {n} straight segments between rows enter by at most {-float(w):.3g} m, "
                       f"less than the {loss:.3g} m the flown path may lie from them: no violation is proven "
                       "(not certified between rows; record every step to decide)")
    if c.violating_samples == 0:
        c.first_violation_time, c.first_violation = None, None


#: Name of the constraint a diverged run fails (positions and velocities stay finite).
DIVERGENCE = "finite_state"
def _audit_diverged(traj: Trajectory, scenario: Scenario, run_dir: str, row: int) -> AuditReport:
    """The audit of a run that diverged at ``row``: its finite rows, and ``finite_state`` failed."""
    t_row = float(np.asarray(traj.t, dtype=float)[row])
    agents = [str(x) for x in np.asarray(traj.names).reshape(-1)]
    with np.errstate(invalid="ignore"):
        bad = ~((np.abs(np.asarray(traj.p)[row]) <= DIVERGED_ABOVE).all(axis=1)
                & (np.abs(np.asarray(traj.v)[row]) <= DIVERGED_ABOVE).all(axis=1))
    who = [agents[i] for i in np.flatnonzero(bad)] if len(agents) == len(bad) else []
    T = int(np.shape(traj.p)[0])
    finite = ConstraintResult(
        name=DIVERGENCE, hard=True, limit=0.0, worst_margin=-math.inf, worst_time=t_row, worst_agents=who,
        worst_obstacle=None, violating_samples=T - row, first_violation_time=t_row,
        first_violation={"row": row, "time": t_row, "agents": who, "value": None, "margin": None},
        between_samples={"steps_violating": 0, "method": "none",
                         "reason": "not applicable: a non-finite state has no motion between samples"},
        detail=(f"positions and velocities stay finite (within {DIVERGED_ABOVE:g} m, m/s); from row {row} "
                f"(t = {t_row:g} s) on they are not"
                f": the state diverged, and only the {row} rows before are checked against the limits"))
    if row == 0:
        return AuditReport(run_dir=str(run_dir), scenario=scenario.name, filter=str(traj.filter), T=T,
                           dt=float(traj.dt) * int(getattr(traj, "record_every", 1)), duration=0.0,
                           constraints=[finite], filter_record={})
    report = audit_trajectory(traj.head(row), scenario, run_dir)
    report.constraints.append(finite)
    report.T = T
    return report


def audit_run(run_dir: str | Path, allow_outside_meshes: bool = False) -> AuditReport:
    """Load ``run_dir/trajectory.npz`` and ``run_dir/scenario.yaml`` and audit them.

    The scenario's meshes must lie inside ``run_dir`` (runs write them to ``meshes/``),
    unless ``allow_outside_meshes`` (older run folders named them by absolute path).

    Raises:
        RunDirError: the folder, the trajectory or the scenario is missing or corrupt, or
            they do not match; the message names the file and what is wrong.
    """
    from safeform.sim.runfolder import read_run_folder

    traj, scenario = read_run_folder(run_dir, allow_outside_meshes)
    return audit_trajectory(traj, scenario, str(run_dir))


def write_audit(report: AuditReport, run_dir: str | Path) -> None:
    """Write ``run_dir/audit.json`` and ``run_dir/audit.md``, each atomically."""
    folder = Path(run_dir)
    text = json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n"
    atomic_write_text(folder / "audit.json", text)
    atomic_write_text(folder / "audit.md", report.to_markdown())


# ---- input checks ----------------------------------------------------------------------


def _check_record(traj: Trajectory, sc: Scenario, where: str = "trajectory") -> None:
    """Refuse a record that is not a complete, finite run of ``sc``'s agents.

    ``where`` names the record in the messages (``DIR/trajectory.npz`` for a run folder).

    Raises:
        RunDirError: naming ``where`` and what is wrong.
    """
    p = np.asarray(traj.p)
    if p.ndim != 3 or p.shape[2] != 3:
        raise RunDirError(f"{where}: positions have shape {p.shape}, expected (T, n, 3)")
    T, n = p.shape[:2]
    if T == 0:
        raise RunDirError(f"{where}: the record is empty (no rows)")
    names = [str(x) for x in np.asarray(traj.names).reshape(-1)]
    if n != sc.n:
        raise RunDirError(f"{where}: the trajectory has {n} agents but scenario {sc.name!r} has {sc.n}: "
                          "they are not the same run")
    if names != list(sc.names):
        raise RunDirError(f"{where}: trajectory agents {names} differ from scenario {sc.name!r} agents {sc.names}")
    for name, shape in (("v", (T, n, 3)), ("v_nom", (T, n, 3)), ("t", (T,)), ("filter_status", (T,)),
                        ("slack", (T,)), ("active_rows", (T,)), ("intervention", (T,)),
                        ("solver_iterations", (T,)), ("solve_time", (T,))):
        got = np.shape(getattr(traj, name))
        if tuple(got) != shape:
            raise RunDirError(f"{where}: array {name} has shape {tuple(got)}, expected {shape}")
    if not (np.isfinite(p).all() and np.isfinite(np.asarray(traj.v, dtype=float)).all()):
        raise RunDirError(f"{where}: positions or velocities contain NaN or infinity")
    if not np.isfinite(np.asarray(traj.t, dtype=float)).all():
        raise RunDirError(f"{where}: times contain NaN or infinity")
    dt = float(traj.dt)
    if not (math.isfinite(dt) and dt > 0):
        raise RunDirError(f"{where}: dt = {dt} is not a positive time step")
    leader = int(traj.leader)
    if not 0 <= leader < n:
        raise RunDirError(f"{where}: leader index {leader} is out of range for {n} agents")
    if leader != sc.leader:
        raise RunDirError(f"{where}: leader index {leader} differs from scenario {sc.name!r}'s leader {sc.leader} "
                          f"({sc.names[sc.leader]}): they are not the same run")
    offs = np.asarray(traj.offsets)
    if offs.shape != (n, 3):
        raise RunDirError(f"{where}: array offsets has shape {offs.shape}, expected {(n, 3)}")
    if offs.dtype.kind not in "biuf" or not np.allclose(offs.astype(float), sc.offsets, rtol=0, atol=1e-9):
        raise RunDirError(f"{where}: offsets differ from scenario {sc.name!r}'s agents' offsets: "
                          "they are not the same run")


# ---- running reductions ----------------------------------------------------------------



def _first_of_each(order: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """From entries sorted by column (``order``), the first entry of each column."""
    cs = cols[order]
    return order[np.r_[0, np.flatnonzero(np.diff(cs)) + 1]]

class _Tracker:
    """Running reduction of a margin table: rows = samples or steps, columns = entities.

    Keeps, per column: the minimum margin (and its row, value and fraction of the step),
    the number of violating rows and the first one; per row: whether any column violates;
    per group (agents, obstacles): which rows have a violating column of the group.
    """

    def __init__(self, n_rows: int, n_cols: int, groups: dict[str, tuple[np.ndarray, int]]):
        self.n_rows, self.n_cols = n_rows, n_cols
        self.groups = groups
        self.min = np.full(n_cols, np.inf)
        self.min_row = np.full(n_cols, -1, dtype=np.int64)
        self.min_value = np.full(n_cols, np.nan)
        self.min_frac = np.zeros(n_cols)
        self.count = np.zeros(n_cols, dtype=np.int64)
        self.first_row = np.full(n_cols, _NONE, dtype=np.int64)
        self.first_margin = np.full(n_cols, np.nan)
        self.first_value = np.full(n_cols, np.nan)
        self.row_flag = np.zeros(n_rows, dtype=bool)
        self.group_rows = {g: np.zeros((n_rows, ng), dtype=bool) for g, (_, ng) in groups.items()}

    def _flag_groups(self, rows: np.ndarray, cols: np.ndarray) -> None:
        for g, (col_groups, _) in self.groups.items():
            for j in range(col_groups.shape[1]):
                gi = col_groups[cols, j]
                keep = gi >= 0
                self.group_rows[g][rows[keep], gi[keep]] = True

    def dense(self, r0: int, M: np.ndarray, V: np.ndarray, VAL: np.ndarray, F: np.ndarray | None = None,
              cols: np.ndarray | None = None) -> None:
        """Rows r0 .. r0 + len(M) - 1 of the columns ``cols`` (default all): margins M,
        violations V, values VAL, fractions of the step F, each (rows, len(cols))."""
        R = len(M)
        if cols is None:
            cols = np.arange(self.n_cols)
        if R == 0 or len(cols) == 0:
            return
        loc = np.arange(len(cols))
        a = np.argmin(M, axis=0)
        mm = M[a, loc]
        better = mm < self.min[cols]
        if better.any():
            cb = cols[better]
            self.min[cb] = mm[better]
            self.min_row[cb] = r0 + a[better]
            self.min_value[cb] = VAL[a, loc][better]
            self.min_frac[cb] = F[a, loc][better] if F is not None else 0.0
        if V.any():
            self.count[cols] += V.sum(axis=0)
            fr = np.argmax(V, axis=0)
            new = V.any(axis=0) & (r0 + fr < self.first_row[cols])
            cn = cols[new]
            self.first_row[cn] = r0 + fr[new]
            self.first_margin[cn] = M[fr, loc][new]
            self.first_value[cn] = VAL[fr, loc][new]
            rr, cc = np.nonzero(V)
            self.row_flag[r0 + rr] = True
            self._flag_groups(r0 + rr, cols[cc])

    def sparse(self, rows, cols, M, V, VAL, F=None) -> None:
        """Entries (rows[j], cols[j]) (each at most once): margins, violations, values."""
        rows = np.asarray(rows, dtype=np.int64)
        if len(rows) == 0:
            return
        cols = np.asarray(cols, dtype=np.int64)
        M, V, VAL = np.asarray(M, dtype=float), np.asarray(V, dtype=bool), np.asarray(VAL, dtype=float)
        F = np.zeros(len(rows)) if F is None else np.asarray(F, dtype=float)
        idx = _first_of_each(np.lexsort((rows, M, cols)), cols)
        c = cols[idx]
        better = M[idx] < self.min[c]
        ib, cb = idx[better], c[better]
        self.min[cb], self.min_row[cb], self.min_value[cb], self.min_frac[cb] = M[ib], rows[ib], VAL[ib], F[ib]
        vi = np.flatnonzero(V)
        if len(vi):
            np.add.at(self.count, cols[vi], 1)
            idx = _first_of_each(vi[np.lexsort((rows[vi], cols[vi]))], cols)
            c = cols[idx]
            new = rows[idx] < self.first_row[c]
            inew, cnew = idx[new], c[new]
            self.first_row[cnew], self.first_margin[cnew], self.first_value[cnew] = rows[inew], M[inew], VAL[inew]
            self.row_flag[rows[vi]] = True
            self._flag_groups(rows[vi], cols[vi])

    def worst(self) -> int | None:
        """Column of the smallest margin (earliest row on ties), or None if nothing seen."""
        if self.n_cols == 0 or not np.isfinite(self.min).any():
            return None
        return int(np.lexsort((self.min_row, self.min))[0])

    def first(self) -> int | None:
        """Column of the earliest violation (smallest margin on ties), or None."""
        if self.n_cols == 0 or not (self.first_row != _NONE).any():
            return None
        return int(np.lexsort((self.first_margin, self.first_row))[0])

    @property
    def violating_rows(self) -> int:
        return int(self.row_flag.sum())


def _group_cols(col_groups: np.ndarray, n_groups: int) -> list[np.ndarray]:
    """For each group, the columns that belong to it (sorted)."""
    cols = np.repeat(np.arange(len(col_groups)), col_groups.shape[1])
    g = np.asarray(col_groups).ravel()
    keep = (g >= 0) & (g < n_groups)
    cols, g = cols[keep], g[keep]
    order = np.lexsort((cols, g))
    cols, g = cols[order], g[order]
    bounds = np.searchsorted(g, np.arange(n_groups + 1))
    return [np.unique(cols[bounds[k]:bounds[k + 1]]) for k in range(n_groups)]


def _snap(margin: np.ndarray, viol: np.ndarray) -> np.ndarray:
    """Margins within tolerance below zero (not violations) are reported as 0."""
    return np.where((margin < 0) & ~viol, 0.0, margin)


def _f(x) -> float | None:
    """A float, or None for a missing value."""
    if x is None:
        return None
    return float(x)


# ---- velocity and acceleration ---------------------------------------------------------


def _per_axis_result(name: str, X: np.ndarray, lim: np.ndarray, t: np.ndarray, names: list[str],
                     value_label: str, detail: str, bad: np.ndarray) -> tuple[ConstraintResult, np.ndarray]:
    """|X[k, i, c]| <= lim[c]: the result, and the rows (T,) with a violation. ``bad``
    (T, n, 3): the violations, as the one per-sample checker found them."""
    T, n, _ = X.shape
    A = np.abs(X)
    V = np.asarray(bad, dtype=bool)
    M = _snap(lim - A, V)
    cols = np.arange(3 * n)
    groups = {"agent": ((cols // 3)[:, None], n)}
    tr = _Tracker(T, 3 * n, groups)
    tr.dense(0, M.reshape(T, 3 * n), V.reshape(T, 3 * n), A.reshape(T, 3 * n))
    w = tr.worst()
    assert w is not None  # 3 n >= 3 columns, each with a margin at every row
    first = tr.first()
    fv: dict[str, Any] | None = None
    if first is not None:
        k = int(tr.first_row[first])
        fv = {"time": float(t[k]), "row": k, "between_samples": False, "sample_time": float(t[k]),
              "agents": [names[first // 3]], "obstacle": None, "axis": _AXES[first % 3],
              "value": float(tr.first_value[first]), "margin": float(tr.first_margin[first])}
    per_agent = {}
    for i, cl in enumerate(_group_cols(*groups["agent"])):
        c = cl[np.lexsort((tr.min_row[cl], tr.min[cl]))[0]]
        fr = tr.first_row[cl].min()
        per_agent[names[i]] = {
            "worst_margin": float(tr.min[c]), "worst_time": float(t[tr.min_row[c]]),
            "worst_with": f"axis {_AXES[c % 3]}", value_label: float(tr.min_value[c]),
            "violating_samples": int(tr.group_rows["agent"][:, i].sum()),
            "first_violating_sample_time": float(t[fr]) if fr != _NONE else None,
        }
    res = ConstraintResult(
        name=name, hard=True, limit=float(lim.max()),
        worst_margin=float(tr.min[w]), worst_time=float(t[tr.min_row[w]]),
        worst_agents=[names[w // 3]], worst_obstacle=None,
        violating_samples=tr.violating_rows,
        first_violation_time=fv["time"] if fv else None, first_violation=fv,
        between_samples={"checked": False, "method": "not needed", "reason": (
            "the velocity is constant over each step (zero-order hold), so the samples are exact"
            if name == "velocity" else
            "the velocity changes only at the samples; the finite difference over dt is the step's acceleration")},
        detail=detail, per_agent=per_agent,
        metrics={"limit_per_axis": [float(x) for x in lim], "worst_axis": _AXES[w % 3],
                 f"worst_{value_label}": float(tr.min_value[w])},
    )
    return res, tr.row_flag.copy()


def _check_velocity(v, t, names, v_max, bad):
    detail = (f"per axis |v[k,i,c]| <= v_max[c] at every row, v_max = {list(map(float, v_max))} m/s; "
              f"limit = the largest axis limit; margin = v_max[c] - |v| (m/s); relative tolerance {REL_TOL:g}")
    return _per_axis_result("velocity", v, v_max, t, names, "speed_on_axis", detail, bad)


def _check_acceleration(v, v_before, t, dt, names, a_max, bad):
    detail = (f"per axis |v[k] - v[k-1]| / dt <= a_max[c] at every row (from rest before row 0), "
              f"a_max = {list(map(float, a_max))} m/s^2, dt = {dt:g} s; limit = the largest axis limit; "
              f"margin = a_max[c] - |dv|/dt (m/s^2); relative tolerance {REL_TOL:g}")
    return _per_axis_result("acceleration", (v - v_before) / dt, a_max, t, names, "acceleration_on_axis", detail, bad)


# ---- geometry helpers ------------------------------------------------------------------



def _capsules(a: np.ndarray, b: np.ndarray, radius: float) -> list[fcl.CollisionObject]:
    """FCL capsules of ``radius`` around the segments a[j] -> b[j] (as geometry.fcl_segment,
    with the rotations computed for all segments at once)."""
    d = b - a
    L = np.linalg.norm(d, axis=1)
    centre = 0.5 * (a + b)
    safe = np.where(L > 1e-12, L, 1.0)
    z = d / safe[:, None]
    # quaternion (w, x, y, z) taking the local z axis onto z: axis e_z x z, half angle
    q = np.column_stack([1.0 + z[:, 2], -z[:, 1], z[:, 0], np.zeros(len(z))])
    flip = q[:, 0] < 1e-9
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    q /= np.linalg.norm(q, axis=1)[:, None]
    r = float(max(radius, POINT_RADIUS))
    out = []
    for j in range(len(a)):
        tf = fcl.Transform(q[j], centre[j])
        if L[j] < 1e-12:
            out.append(fcl.CollisionObject(fcl.Sphere(r), tf))
        else:
            out.append(fcl.CollisionObject(fcl.Capsule(r, float(L[j])), tf))
    return out


def _closest_on_segments(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from c[j] to the segment a[j] -> b[j] and the fraction s in [0, 1] of its foot."""
    w = b - a
    ww = np.einsum("jc,jc->j", w, w)
    s = np.einsum("jc,jc->j", c - a, w) / np.where(ww > 0, ww, 1.0)
    s = np.where(ww > 0, np.clip(s, 0.0, 1.0), 0.0)
    q = a + s[:, None] * w
    return np.linalg.norm(c - q, axis=1), s


def _crossing_fraction(D0: np.ndarray, W: np.ndarray, r: float, inside: bool) -> float | None:
    """First s in [0, 1] at which ||D0 + s W|| reaches r: going below r (``inside``) or above.

    Returns 0 when the motion starts beyond the limit already, None when it never crosses.
    """
    D0 = np.asarray(D0, dtype=float)
    W = np.asarray(W, dtype=float)
    a = float(W @ W)
    b = float(D0 @ W)
    c = float(D0 @ D0) - r * r
    if (inside and c <= 0) or (not inside and c >= 0):
        return 0.0
    if a <= 0:
        return None
    disc = b * b - a * c
    if disc < 0:
        return None
    sq = math.sqrt(disc)
    s = (-b - sq) / a if inside else (-b + sq) / a
    if s < -1e-12 or s > 1 + 1e-12:
        return None
    return min(max(s, 0.0), 1.0)


def _segment_margin(obs: ObstacleSet, k: int, a: np.ndarray, b: np.ndarray, R_S: float,
                    samples: int = 32, iterations: int = 60) -> float:
    """min over s in [0, 1] of distance(a + s (b - a), obstacle k) - R_S, by python-fcl, m.

    The margin of the capsule of radius R_S along a -> b. The signed distance to a convex
    shape is convex along a line, so after sampling, a golden-section search on the
    bracket of the best sample finds the minimum (for a non-convex mesh: the minimum of
    the best sampled bracket, a local refinement).
    """
    d = b - a

    def f(x):
        return obs.fcl_distance(a + np.atleast_1d(x)[:, None] * d, k) - R_S

    s = np.linspace(0.0, 1.0, samples + 1)
    m = f(s)
    j = int(np.argmin(m))
    lo, hi = float(s[max(j - 1, 0)]), float(s[min(j + 1, samples)])
    g = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = f(x1)[0], f(x2)[0]
    for _ in range(iterations):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - g * (hi - lo)
            f1 = f(x1)[0]
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + g * (hi - lo)
            f2 = f(x2)[0]
    return float(min(m.min(), f1, f2))


def _crossing_fraction_shape(obs: ObstacleSet, k: int, a: np.ndarray, b: np.ndarray, R_S: float,
                             samples: int = 64, iterations: int = 40) -> float | None:
    """First s in [0, 1] at which a + s (b - a) comes within R_S of obstacle k's exact shape.

    Sampled at ``samples`` + 1 points, then bisected on the first bracket; None when no
    sample is within R_S (a graze between samples is reported by the swept margin, not
    timed here).
    """
    s = np.linspace(0.0, 1.0, samples + 1)
    m = obs.fcl_distance(a + s[:, None] * (b - a), k) - R_S
    bad = np.flatnonzero(m < 0)
    if not len(bad):
        return None
    j = int(bad[0])
    if j == 0:
        return 0.0
    lo, hi = float(s[j - 1]), float(s[j])
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if obs.fcl_distance((a + mid * (b - a))[None], k)[0] - R_S < 0:
            hi = mid
        else:
            lo = mid
    return hi


def _bounding_spheres(obs: ObstacleSet) -> tuple[np.ndarray, np.ndarray]:
    get = getattr(obs, "bounding_spheres", None)
    if callable(get):
        C, R = get()
        return np.asarray(C, dtype=float).reshape(-1, 3), np.asarray(R, dtype=float).reshape(-1)
    return obs.centers, obs.radii


# ---- obstacle clearance ----------------------------------------------------------------


def _check_obstacles(P, t, dt, names, obs: ObstacleSet, R_S: float, chk: Limits) -> tuple[ConstraintResult, np.ndarray]:
    """Obstacle clearance at the samples (from the one checker ``chk``, re-measured with
    python-fcl where it decides the verdict) and along the swept capsules (see module doc)."""
    T, n, _ = P.shape
    K = len(obs)
    detail = (f"distance(QUAV centre, obstacle surface) - R_S must stay > 0 (R_S = {R_S:g} m): the safety "
              "sphere must not touch an obstacle; python-fcl sphere(R_S) vs obstacle at every sample, "
              "capsule(R_S) along every step p[k] -> p[k+1] between samples; KD-tree broad phase on "
              f"bounding spheres; relative tolerance {REL_TOL:g} of R_S")
    if K == 0:
        res = ConstraintResult(
            name="obstacle_clearance", hard=True, limit=R_S, worst_margin=math.inf, worst_time=None,
            worst_agents=[], worst_obstacle=None, violating_samples=0, first_violation_time=None,
            first_violation=None, between_samples={"checked": True, "method": "no obstacles", "steps_violating": 0},
            detail=detail + " (the scenario has no obstacles)",
            per_agent={nm: {"worst_margin": math.inf, "violating_samples": 0} for nm in names},
        )
        return res, np.zeros(T, dtype=bool)

    C, Rb = _bounding_spheres(obs)
    objs = obs.fcl_objects()
    onames = list(obs.names)
    quav = fcl.CollisionObject(fcl.Sphere(float(R_S)), fcl.Transform())
    tol = REL_TOL * R_S
    m = n * K
    cols = np.arange(m)
    groups = {"agent": ((cols // K)[:, None], n), "obstacle": ((cols % K)[:, None], K)}
    samp = _Tracker(T, m, groups)
    sample_viol_keys: list[np.ndarray] = []  # per agent: row * K + k of violating samples
    fcl_calls = 0

    def point_margins(pts_rows: np.ndarray, ks: np.ndarray) -> np.ndarray:
        nonlocal fcl_calls
        if len(ks) == 0:
            return np.zeros(0)
        key = np.column_stack([ks.astype(float), pts_rows])
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        out = np.empty(len(uniq))
        uk = uniq[:, 0].astype(int)
        sph = obs.kind[uk] == SPHERE
        for j in np.flatnonzero(sph):
            quav.setTranslation(uniq[j, 1:])
            out[j] = fcl_signed_distance(quav, objs[uk[j]])
        # other shapes: the distance from the QUAV centre to the exact shape, minus R_S
        # (FCL cannot inflate a box, cylinder or mesh by R_S)
        for k in np.unique(uk[~sph]):
            sel = np.flatnonzero(uk == k)
            out[sel] = obs.fcl_distance(uniq[sel, 1:], int(k)) - R_S
        fcl_calls += len(uniq)
        return out[np.asarray(inv).reshape(-1)]

    # samples: the one per-sample checker (safeform.analysis.limits) measured every sample
    # on the exact shape (closed forms; pruned, exact where it matters). Its entries feed
    # the tracker: each (row, agent)'s nearest obstacle, each obstacle's closest approach,
    # and every violating sample.
    ov = chk.obstacles
    e_rows = np.concatenate([np.repeat(np.arange(T), n), chk.obstacle_worst_row, ov.rows]).astype(np.int64)
    e_agent = np.concatenate([np.tile(np.arange(n), T), chk.obstacle_worst_agent, ov.a]).astype(np.int64)
    e_k = np.concatenate([chk.obstacle_nearest.ravel(), np.arange(K), ov.b]).astype(np.int64)
    e_m = np.concatenate([chk.obstacle_margin.ravel(), chk.obstacle_worst, ov.margin])
    ok_e = (e_rows >= 0) & (e_k >= 0)
    e_rows, e_agent, e_k, e_m = e_rows[ok_e], e_agent[ok_e], e_k[ok_e], e_m[ok_e]
    _, first = np.unique(e_rows * m + e_agent * K + e_k, return_index=True)
    e_rows, e_agent, e_k, e_m = e_rows[first], e_agent[first], e_k[first], e_m[first]
    V = e_m < -tol
    M = _snap(e_m, V)
    samp.sparse(e_rows, e_agent * K + e_k, M, V, M + R_S)
    for i in range(n):
        sel = V & (e_agent == i)
        sample_viol_keys.append(e_rows[sel] * K + e_k[sel])

    # python-fcl, independently, at the samples that decide the verdict: every violating
    # sample, each agent's and each obstacle's closest approach, and every sample within
    # FCL_BAND of contact. A verdict they disagree on fails the audit (consistency).
    a_row = np.argmin(chk.obstacle_margin, axis=0)
    near_r, near_i = np.nonzero(chk.obstacle_margin < FCL_BAND)
    f_rows = np.concatenate([ov.rows, a_row, chk.obstacle_worst_row, near_r]).astype(np.int64)
    f_agent = np.concatenate([ov.a, np.arange(n), chk.obstacle_worst_agent, near_i]).astype(np.int64)
    f_k = np.concatenate([ov.b, chk.obstacle_nearest[a_row, np.arange(n)], np.arange(K),
                          chk.obstacle_nearest[near_r, near_i]]).astype(np.int64)
    okf = (f_rows >= 0) & (f_k >= 0)
    key = np.unique((f_rows[okf] * n + f_agent[okf]) * K + f_k[okf])
    f_k, f_ra = key % K, key // K
    f_rows, f_agent = f_ra // n, f_ra % n
    closed = obstacle_margins(obs, P[f_rows, f_agent], f_k, R_S)
    via_fcl = point_margins(P[f_rows, f_agent], f_k)
    differ = (closed < -tol) != (via_fcl < -tol)
    differ &= np.abs(closed - via_fcl) > FCL_AGREEMENT
    fcl_check = {
        "samples": int(len(key)),
        "max_difference": float(np.abs(closed - via_fcl).max()) if len(key) else 0.0,
        "verdict_disagreements": int(differ.sum()),
        "first_disagreement": None if not differ.any() else {
            "time": float(t[f_rows[differ][0]]), "agent": names[int(f_agent[differ][0])],
            "obstacle": onames[int(f_k[differ][0])], "closed_form_margin": float(closed[differ][0]),
            "fcl_margin": float(via_fcl[differ][0])},
    }

    # swept capsules between samples
    w_samp = samp.worst()
    tau_g = float(samp.min[w_samp]) if w_samp is not None else math.inf
    reach = max(tau_g, 0.0) + _FCL_PAD
    swept = _Tracker(max(T - 1, 0), m, groups)
    clean = _Tracker(max(T - 1, 0), m, groups)
    olo, ohi = obstacle_boxes(obs)
    cap_calls = 0
    if T >= 2:
        for i in range(n):
            a, b = P[:-1, i], P[1:, i]
            mid = 0.5 * (a + b)
            h = 0.5 * np.linalg.norm(b - a, axis=1)
            # long steps (rare) are checked against every obstacle; the rest via a KD-tree
            h_ref = max(float(np.percentile(h, 99)), 1e-12)
            long_steps = np.flatnonzero(h > h_ref)
            short = np.flatnonzero(h <= h_ref)
            segs_l = np.repeat(long_steps, K)
            ks_l = np.tile(np.arange(K), len(long_steps))
            segs_s = np.zeros(0, dtype=np.int64)
            ks_s = np.zeros(0, dtype=np.int64)
            if len(short):
                tree = cKDTree(mid[short])
                loc, ks_s = _flatten(tree.query_ball_point(C, Rb + R_S + h_ref + reach), K)
                segs_s = short[loc]
            segs = np.concatenate([segs_l, segs_s]).astype(np.int64)
            ks = np.concatenate([ks_l, ks_s]).astype(np.int64)
            if len(segs) == 0:
                continue
            dist, frac = _closest_on_segments(a[segs], b[segs], C[ks])
            keep = dist - Rb[ks] - R_S <= reach
            # and the step's own box against the obstacle's bounding box (tight where the
            # enclosing sphere is not: a tall cylinder, a long box)
            seg_lo, seg_hi = np.minimum(a[segs], b[segs]), np.maximum(a[segs], b[segs])
            gap = np.maximum(0.0, np.maximum(olo[ks] - seg_hi, seg_lo - ohi[ks]))
            keep &= np.sqrt(np.einsum("jc,jc->j", gap, gap)) - R_S <= reach
            segs, ks, frac = segs[keep], ks[keep], frac[keep]
            if len(segs) == 0:
                continue
            key = np.column_stack([ks.astype(float), a[segs], b[segs]])
            uniq, inv = np.unique(key, axis=0, return_inverse=True)
            caps = _capsules(uniq[:, 1:4], uniq[:, 4:7], R_S)
            um = np.array([fcl_signed_distance(cap, objs[int(u[0])]) for cap, u in zip(caps, uniq)])
            cap_calls += len(uniq)
            uk = uniq[:, 0].astype(int)
            other = np.flatnonzero(obs.kind[uk] != SPHERE)
            if len(other):
                # Boxes, cylinders, meshes: FCL's capsule distance is exact while the capsule
                # is clear; on contact its depth is not the margin (it can be along the
                # capsule's axis), and a capsule wholly inside a closed mesh touches no
                # triangle. There the margin is found along the segment itself.
                ends = np.minimum(obstacle_margins(obs, uniq[other, 1:4], uk[other], R_S),
                                  obstacle_margins(obs, uniq[other, 4:7], uk[other], R_S))
                for j in other[(um[other] <= 0) | (ends <= 0)]:
                    um[j] = _segment_margin(obs, int(uk[j]), uniq[j, 1:4], uniq[j, 4:7], R_S)
            M = um[np.asarray(inv).reshape(-1)]
            V = M < -tol
            M = _snap(M, V)
            swept.sparse(segs, i * K + ks, M, V, M + R_S, frac)
            keys = sample_viol_keys[i]
            ends_bad = np.isin(segs * K + ks, keys) | np.isin((segs + 1) * K + ks, keys)
            cl = V & ~ends_bad
            clean.sparse(segs[cl], i * K + ks[cl], M[cl], V[cl], M[cl] + R_S, frac[cl])

    def who(col: int) -> tuple[list[str], str]:
        return [names[col // K]], onames[col % K]

    def crossing(col: int, step: int) -> float | None:
        i, k = col // K, col % K
        if obs.kind[k] == SPHERE:
            return _crossing_fraction(P[step, i] - C[k], P[step + 1, i] - P[step, i], float(Rb[k] + R_S), inside=True)
        return _crossing_fraction_shape(obs, k, P[step, i], P[step + 1, i], R_S)

    res = _positional_result(
        "obstacle_clearance", R_S, t, dt, names, samp, swept, clean, who, crossing, detail,
        method=("python-fcl capsule of radius R_S along p[k] -> p[k+1] vs each obstacle near the step "
                "(KD-tree broad phase on bounding spheres)"),
        value_label="distance_to_surface",
    )
    # per obstacle
    per_obs = {}
    for k, cl in enumerate(_group_cols(*groups["obstacle"])):
        c = cl[np.lexsort((samp.min_row[cl], samp.min[cl]))[0]]
        fr = samp.first_row[cl].min()
        per_obs[onames[k]] = {
            "worst_margin": float(samp.min[c]), "worst_time": _f(t[samp.min_row[c]]) if samp.min_row[c] >= 0 else None,
            "worst_with": names[c // K], "violating_samples": int(samp.group_rows["obstacle"][:, k].sum()),
            "first_violating_sample_time": float(t[fr]) if fr != _NONE else None,
            "steps_violating_between_clean_samples": int(clean.group_rows["obstacle"][:, k].sum()) if T >= 2 else 0,
        }
    res.per_obstacle = per_obs
    res.metrics.update({"fcl_sphere_queries": int(fcl_calls), "fcl_capsule_queries": int(cap_calls),
                        "obstacles": K, "fcl_sample_check": fcl_check})
    step_rows = _step_rows(samp.row_flag, swept.row_flag, T)
    return res, step_rows


def _step_rows(sample_flag: np.ndarray, swept_flag: np.ndarray | None, T: int) -> np.ndarray:
    """Rows k whose motion over [t_k, t_k+1] (both ends included) violates: (T,) bool."""
    out = sample_flag.copy()
    if T >= 2:
        out[:-1] |= sample_flag[1:]
        if swept_flag is not None and len(swept_flag):
            out[:-1] |= swept_flag
    return out


def _positional_result(name, limit, t, dt, names, samp: _Tracker, swept: _Tracker | None,
                       clean: _Tracker | None, who, crossing, detail, method, value_label,
                       hard=True) -> ConstraintResult:
    """Assemble a ConstraintResult from sample / swept / between-clean-samples trackers.

    ``who(col) -> (agents, obstacle)``; ``crossing(col, step) -> fraction | None`` gives the
    moment within ``step`` at which column ``col`` crosses the limit.
    """
    T = len(t)
    w = samp.worst()
    worst_margin = float(samp.min[w]) if w is not None else math.inf
    worst_time = float(t[samp.min_row[w]]) if w is not None else None
    worst_agents, worst_obstacle = who(w) if w is not None else ([], None)

    def event(col: int, row: int, tr: _Tracker, between: bool) -> dict:
        agents, obstacle = who(col)
        if between:
            s = crossing(col, row)
            s = 0.5 if s is None else s
            time = float(t[row] + s * dt)
            sample_time = None
        else:
            time = float(t[row])
            if row > 0:
                s = crossing(col, row - 1)
                if s is not None:
                    time = float(t[row - 1] + s * dt)
            sample_time = float(t[row])
        return {"time": time, "row": int(row), "between_samples": between, "sample_time": sample_time,
                "agents": agents, "obstacle": obstacle, "value": float(tr.first_value[col]),
                "margin": float(tr.first_margin[col])}

    fs = samp.first()
    fb = clean.first() if clean is not None else None
    fv: dict[str, Any] | None = None
    if fb is not None and clean is not None and (fs is None or clean.first_row[fb] < samp.first_row[fs]):
        fv = event(fb, int(clean.first_row[fb]), clean, True)
        if fs is not None:
            fv["first_violating_sample_time"] = float(t[samp.first_row[fs]])
    elif fs is not None:
        fv = event(fs, int(samp.first_row[fs]), samp, False)

    if swept is not None:
        assert clean is not None  # the between-samples check keeps both trackers
        ws = swept.worst()
        fbe = event(fb, int(clean.first_row[fb]), clean, True) if fb is not None else None
        between = {
            "checked": True, "method": method, "steps_checked": max(T - 1, 0),
            "steps_violating": swept.violating_rows,
            "steps_violating_between_clean_samples": clean.violating_rows,
            "worst_margin": float(swept.min[ws]) if ws is not None else math.inf,
            "worst_time": float(t[swept.min_row[ws]] + swept.min_frac[ws] * dt) if ws is not None else None,
            "worst_agents": who(ws)[0] if ws is not None else [],
            "worst_obstacle": who(ws)[1] if ws is not None else None,
            "first_between_clean_samples": fbe,
        }
    else:
        between = {"checked": False, "method": method, "steps_violating": 0}

    per_agent = {}
    gcols = _group_cols(*samp.groups["agent"])
    for i, cl in enumerate(gcols):
        entry: dict[str, Any] = {"worst_margin": math.inf, "worst_time": None, "worst_with": None,
                                 "violating_samples": 0, "first_violating_sample_time": None}
        if len(cl):
            c = cl[np.lexsort((samp.min_row[cl], samp.min[cl]))[0]]
            if np.isfinite(samp.min[c]):
                agents, obstacle = who(c)
                other = obstacle if obstacle is not None else next((a for a in agents if a != names[i]), None)
                fr = samp.first_row[cl].min()
                entry.update({"worst_margin": float(samp.min[c]), "worst_time": float(t[samp.min_row[c]]),
                              "worst_with": other, value_label: float(samp.min_value[c]),
                              "violating_samples": int(samp.group_rows["agent"][:, i].sum()),
                              "first_violating_sample_time": float(t[fr]) if fr != _NONE else None})
        if clean is not None:
            entry["steps_violating_between_clean_samples"] = int(clean.group_rows["agent"][:, i].sum())
        per_agent[names[i]] = entry

    return ConstraintResult(
        name=name, hard=hard, limit=float(limit), worst_margin=worst_margin, worst_time=worst_time,
        worst_agents=list(worst_agents), worst_obstacle=worst_obstacle,
        violating_samples=samp.violating_rows,
        first_violation_time=fv["time"] if fv else None, first_violation=fv,
        between_samples=between, detail=detail, per_agent=per_agent,
        metrics={f"worst_{value_label}": float(samp.min_value[w]) if w is not None else None},
    )


# ---- pairs: separation and communication range -----------------------------------------


def _check_pairs(P, t, dt, names, R_S, R_C, mask, range_pairs, chk: Limits):
    """Pair separation (samples from the one checker ``chk``, closed form between samples)
    and communication range (samples suffice)."""
    T, n, _ = P.shape
    iu, ju = np.triu_indices(n, 1)
    m = len(iu)
    lim = 2.0 * R_S
    tol_s, tol_r = REL_TOL * lim, REL_TOL * R_C
    rc = np.flatnonzero(np.asarray(mask)[iu, ju]) if m else np.zeros(0, dtype=np.int64)
    pair_groups = {"agent": (np.column_stack([iu, ju]), n)}
    rng_groups = {"agent": (np.column_stack([iu[rc], ju[rc]]), n)}
    samp = _Tracker(T, m, pair_groups)
    swept = _Tracker(max(T - 1, 0), m, pair_groups)
    clean = _Tracker(max(T - 1, 0), m, pair_groups)
    rsamp = _Tracker(T, len(rc), rng_groups)
    step_len = np.linalg.norm(np.diff(P, axis=0), axis=2) if T >= 2 else np.zeros((0, n))  # (T-1, n)

    def col_of(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        i, j = np.minimum(a, b), np.maximum(a, b)
        return i * (2 * n - i - 1) // 2 + (j - i - 1)

    def feed(tr: _Tracker, rows, cols, d, viol_of, margin_of) -> None:
        ok = cols >= 0
        rows, cols, d = rows[ok], cols[ok], d[ok]
        _, first = np.unique(rows * max(tr.n_cols, 1) + cols, return_index=True)
        rows, cols, d = rows[first], cols[first], d[first]
        V = viol_of(d)
        tr.sparse(rows, cols, _snap(margin_of(d), V), V, d)

    if m:
        # samples: the one per-sample checker (safeform.analysis.limits); its entries are
        # each (row, agent)'s nearest (farthest range) partner and every violating pair
        rows_all = np.repeat(np.arange(T), n)
        agents_all = np.tile(np.arange(n), T)
        w = chk.pair_nn_with.ravel()
        cv = chk.close
        feed(samp, np.concatenate([rows_all[w >= 0], cv.rows]),
             np.concatenate([col_of(agents_all[w >= 0], w[w >= 0]), col_of(cv.a, cv.b)]),
             np.concatenate([chk.pair_nn.ravel()[w >= 0], cv.value]),
             lambda d: d < lim - tol_s, lambda d: d - lim)
        if len(rc):
            w = chk.range_far_with.ravel()
            rv = chk.range
            pc = np.concatenate([col_of(agents_all[w >= 0], w[w >= 0]), col_of(rv.a, rv.b)])
            pos = np.minimum(np.searchsorted(rc, pc), len(rc) - 1)
            rcol = np.where(rc[pos] == pc, pos, -1)
            feed(rsamp, np.concatenate([rows_all[w >= 0], rv.rows]), rcol,
                 np.concatenate([chk.range_far.ravel()[w >= 0], rv.value]),
                 lambda d: d > R_C + tol_r, lambda d: R_C - d)

    if m and T >= 2:
        # between samples: the pairs whose boxes over a chunk come within reach of the
        # worst sample margin (or of a violation), then the closed-form minimum of the two
        # linear motions over each step whose lower bound is within reach
        w0 = samp.worst()
        reach = max(float(samp.min[w0]), 0.0) + 1e-9 if w0 is not None else math.inf
        R = int(min(4096, max(64, _CHUNK // m)))
        for r0 in range(0, T - 1, R):
            r1 = min(T - 1, r0 + R)  # steps r0 .. r1 - 1
            Pc = P[r0:r1 + 1]
            lo, hi = Pc.min(axis=0), Pc.max(axis=0)  # (n, 3); each step stays in its box
            gap = np.maximum(0.0, np.maximum(lo[ju] - hi[iu], lo[iu] - hi[ju]))
            box_lb = np.sqrt(np.einsum("mc,mc->m", gap, gap))
            smax = 2.0 * float(step_len[r0:r1].max()) if r1 > r0 else 0.0
            sel = np.flatnonzero(box_lb - smax - lim <= reach)
            if len(sel) == 0:
                continue
            isel, jsel = iu[sel], ju[sel]
            D = Pc[:, isel] - Pc[:, jsel]  # (r1 - r0 + 1, len(sel), 3)
            d = np.linalg.norm(D, axis=2)
            bad = d < lim - tol_s
            ns = r1 - r0
            sl = step_len[r0:r1]
            lb = np.minimum(d[:ns], d[1:ns + 1]) - (sl[:, isel] + sl[:, jsel])
            rr, cc = np.nonzero(lb - lim <= reach)
            if len(rr) == 0:
                continue
            D0 = D[rr, cc]
            Wd = D[rr + 1, cc] - D0
            ww = np.einsum("jc,jc->j", Wd, Wd)
            s_ = -np.einsum("jc,jc->j", D0, Wd) / np.where(ww > 0, ww, 1.0)
            s_ = np.where(ww > 0, np.clip(s_, 0.0, 1.0), 0.0)
            dmin = np.linalg.norm(D0 + s_[:, None] * Wd, axis=1)
            V = dmin < lim - tol_s
            M = _snap(dmin - lim, V)
            swept.sparse(r0 + rr, sel[cc], M, V, dmin, s_)
            cl = V & ~bad[rr, cc] & ~bad[rr + 1, cc]
            clean.sparse(r0 + rr[cl], sel[cc[cl]], M[cl], V[cl], dmin[cl], s_[cl])

    def who(col: int) -> tuple[list[str], None]:
        return [names[iu[col]], names[ju[col]]], None

    def crossing(col: int, step: int) -> float | None:
        i, j = iu[col], ju[col]
        D0 = P[step, i] - P[step, j]
        return _crossing_fraction(D0, (P[step + 1, i] - P[step + 1, j]) - D0, lim, inside=True)

    sep_detail = (f"||p_i - p_j|| >= 2 R_S = {lim:g} m for every pair at every sample, and the minimum distance "
                  "of the two linear motions over each step (closed form) between samples; "
                  f"margin = ||p_i - p_j|| - 2 R_S (m); relative tolerance {REL_TOL:g}")
    if m == 0:
        sep_detail += " (a single agent: no pairs)"
    sep = _positional_result("pair_separation", lim, t, dt, names, samp, swept if T >= 2 else None,
                             clean if T >= 2 else None, who, crossing, sep_detail,
                             method="closed-form minimum distance of two linear motions over [t_k, t_k+1]",
                             value_label="distance")
    sep.metrics["pairs"] = int(m)

    def rwho(col: int) -> tuple[list[str], None]:
        return [names[iu[rc[col]]], names[ju[rc[col]]]], None

    def rcrossing(col: int, step: int) -> float | None:
        i, j = iu[rc[col]], ju[rc[col]]
        D0 = P[step, i] - P[step, j]
        return _crossing_fraction(D0, (P[step + 1, i] - P[step + 1, j]) - D0, R_C, inside=False)

    which = "all pairs" if range_pairs == "all" else "the communication edges"
    rng_detail = (f"||p_i - p_j|| <= R_C = {R_C:g} m for {which} ({len(rc)} pairs) at every sample; between "
                  "samples the distance of two linear motions is convex in time, so its maximum over a "
                  "step is at a sample and the samples suffice; margin = R_C - ||p_i - p_j|| (m); "
                  f"relative tolerance {REL_TOL:g}")
    rng = _positional_result("communication_range", R_C, t, dt, names, rsamp, None, None, rwho, rcrossing,
                             rng_detail, method="samples suffice (convexity of the distance over a step)",
                             value_label="distance")
    rng.between_samples = {"checked": True, "method": "samples suffice: ||d(s)|| is convex in s over a step, "
                           "so its maximum is at an endpoint", "steps_violating": 0}
    rng.metrics["pairs"] = int(len(rc))
    rng.metrics["range_pairs"] = range_pairs
    sep_rows = _step_rows(samp.row_flag, swept.row_flag if T >= 2 else None, T)
    rng_rows = _step_rows(rsamp.row_flag, None, T)
    return sep, sep_rows, rng, rng_rows


# ---- formation error (soft) ------------------------------------------------------------


def _check_formation(P, t, names, leader: int, offsets: np.ndarray) -> ConstraintResult:
    """Formation error e_i = ||p_i - p_leader - offset_i||, soft (see module doc)."""
    T, n, _ = P.shape
    E = np.linalg.norm(P - P[:, leader:leader + 1] - np.asarray(offsets)[None], axis=2)  # (T, n)
    emax = E.max(axis=1)
    lim = ASSEMBLY_TOLERANCE
    within = emax <= lim * (1.0 + REL_TOL)
    k0 = first_sustained_index(within, t, ASSEMBLY_HOLD)
    window = slice(k0, T) if k0 is not None else slice(0, T)
    Ew, ew, tw = E[window], emax[window], t[window]
    start = k0 if k0 is not None else 0
    kw = int(np.argmax(ew))
    worst_row = start + kw
    worst_agent = int(np.argmax(E[worst_row]))
    followers = [i for i in range(n) if i != leader]
    Ef = Ew[:, followers] if followers else np.zeros((len(Ew), 0))
    rms = float(np.sqrt(np.mean(Ef ** 2))) if Ef.size else 0.0
    viol = ew > lim * (1.0 + REL_TOL)
    fv: dict[str, Any] | None = None
    if viol.any():
        k = start + int(np.argmax(viol))
        a = int(np.argmax(E[k]))
        fv = {"time": float(t[k]), "row": k, "between_samples": False, "sample_time": float(t[k]),
              "agents": [names[a]], "obstacle": None, "value": float(E[k, a]), "margin": float(lim - E[k, a])}
    per_agent = {}
    for i in range(n):
        ki = int(np.argmax(Ew[:, i]))
        per_agent[names[i]] = {
            "worst_margin": float(lim - Ew[ki, i]), "worst_time": float(tw[ki]), "worst_with": None,
            "max_error": float(Ew[ki, i]), "rms_error": float(np.sqrt(np.mean(Ew[:, i] ** 2))),
            "final_error": float(E[-1, i]), "violating_samples": int((Ew[:, i] > lim * (1.0 + REL_TOL)).sum()),
        }
    metrics = {
        "assembly_time": float(t[k0]) if k0 is not None else None,
        "assembly_tolerance": lim, "assembly_hold": ASSEMBLY_HOLD,
        "window": "after assembly" if k0 is not None else "whole run (never assembled)",
        "max_error_after_assembly": float(ew.max()) if k0 is not None else None,
        "rms_error_after_assembly": rms if k0 is not None else None,
        "max_error_overall": float(emax.max()), "final_max_error": float(emax[-1]),
    }
    detail = (f"e_i = ||p_i - p_leader - offset_i|| (m); soft: reported, never fails the audit. Assembly time = "
              f"first t from which max_i e_i <= {lim:g} m holds for at least {ASSEMBLY_HOLD:g} s "
              "(metrics.assembly_time, None if never); max and RMS (over followers and rows) after assembly; "
              f"margin = {lim:g} - max_i e_i over the rows after assembly (the whole run if never assembled)")
    return ConstraintResult(
        name="formation_error", hard=False, limit=lim, worst_margin=float(lim - ew[kw]),
        worst_time=float(t[worst_row]), worst_agents=[names[worst_agent]], worst_obstacle=None,
        violating_samples=int(viol.sum()), first_violation_time=fv["time"] if fv else None, first_violation=fv,
        between_samples={"checked": False, "method": "samples only",
                         "reason": "a soft metric, evaluated at the samples"},
        detail=detail, per_agent=per_agent, metrics=metrics,
    )


# ---- the filter's own record, and the record's consistency -----------------------------


def _filter_record(traj: Trajectory, t: np.ndarray, step_viol: dict[str, np.ndarray]) -> dict:
    """Summarise the filter's bookkeeping and compare its claims with the trajectory."""
    st = np.asarray(traj.filter_status).astype(np.int64)
    slack = np.asarray(traj.slack, dtype=float)
    T = len(st)
    interv = np.linalg.norm(np.asarray(traj.v, dtype=float) - np.asarray(traj.v_nom, dtype=float), axis=2).max(axis=1)
    rec_interv = np.asarray(traj.intervention, dtype=float)
    if int(getattr(traj, "record_every", 1)) > 1:  # a row's record is the max over its k steps
        mismatch = int(np.sum(rec_interv < interv * (1 - 1e-6) - 1e-9))
    else:
        mismatch = int(np.sum(~np.isclose(rec_interv, interv, rtol=1e-6, atol=1e-9)))
    stime = np.asarray(traj.solve_time, dtype=float)
    iters = np.asarray(traj.solver_iterations, dtype=float)
    active = np.asarray(traj.active_rows, dtype=float)

    def first_time(mask):
        idx = np.flatnonzero(mask)
        return float(t[idx[0]]) if len(idx) else None

    def q(x, pct):
        x = x[np.isfinite(x)]
        return float(np.percentile(x, pct)) if len(x) else None

    any_viol = np.zeros(T, dtype=bool)
    for rows in step_viol.values():
        any_viol |= rows
    certified = st == 0
    false = certified & any_viol
    fname = str(traj.filter)
    certifies = fname not in ("none", "clamp")
    claims = {
        "certified_steps": int(certified.sum()),
        "false_claims": int(false.sum()),
        "by_constraint": {k: int((certified & rows).sum()) for k, rows in step_viol.items()},
        "first_false_claim_time": first_time(false),
        "first_false_claim_rows": [int(x) for x in np.flatnonzero(false)[:10]],
        "uncertified_steps_violating": int((~certified & any_viol).sum()),
        "definition": ("row k is a false claim when filter_status[k] == 0 (certified) and the trajectory violates "
                       "a hard limit in v[k], in the jump v[k] - v[k-1], or on the motion over [t_k, t_k+1] "
                       "(both samples included)"),
    }
    if not certifies:
        claims["note"] = (f"the {fname!r} filter makes no certification claim: status 0 there means "
                          "'no solver problem', so these counts describe the trajectory, not a false claim")
    # exact counts over every control step (the loop's); the rows undercount them when a
    # row aggregates record_every > 1 steps
    n_steps, n_unc, n_fb = exact_step_counts(traj)
    return {
        "filter": fname,
        "certifies": certifies,
        "steps": int(n_steps),
        "rows": int(T),
        "uncertified_steps": int(n_unc),
        "status_counts": {"ok": int((st == 0).sum()), "slack": int((st == 1).sum()),
                          "fallback": int((st == 2).sum()), "other": int((~np.isin(st, (0, 1, 2))).sum())},
        "status_counts_of": "rows",
        "steps_with_slack": int(n_unc - n_fb),
        "steps_with_positive_slack": int((slack > 0).sum()),
        "fallback_steps": int(n_fb),
        "slack_total": float(np.nansum(slack)),
        "slack_max": float(np.nanmax(slack)) if T else 0.0,
        "first_slack_time": first_time(st == 1),
        "first_fallback_time": first_time(st == 2),
        "intervention_max": q(interv, 100),
        "intervention_median": q(interv, 50),
        "intervention_p99": q(interv, 99),
        "steps_modified": int((interv > 1e-9).sum()),
        "intervention_record_mismatch_steps": mismatch,
        "solve_time_median": q(stime, 50),
        "solve_time_p99": q(stime, 99),
        "solve_time_max": q(stime, 100),
        "solve_time_total": float(np.nansum(stime)),
        "iterations_median": q(iters, 50),
        "iterations_max": q(iters, 100),
        "iterations_mean": float(np.nanmean(iters)) if T else None,
        "active_rows_max": q(active, 100),
        "active_rows_mean": float(np.nanmean(active)) if T else None,
        "units": "intervention m/s (max_i ||v_i - v_nom_i||, recomputed from v and v_nom); solve_time s",
        "claims_vs_trajectory": claims,
    }


def _consistency(traj: Trajectory, sc: Scenario, p, v, t, dt) -> dict:
    """Is the record self-consistent (p follows v, t on its grid), and does it match the scenario?"""
    T = len(t)
    issues: list[str] = []
    warnings: list[str] = []
    scale = float(np.abs(p).max()) if p.size else 0.0
    ptol = 1e-9 + 1e-12 * scale
    k_rec = int(getattr(traj, "record_every", 1))
    if k_rec > 1:  # v[j] is one step's velocity, rows are k_rec steps apart: nothing to compare
        bad = np.zeros(max(T - 1, 0), dtype=bool)
        rmax = 0.0
        warnings.append(f"record_every = {k_rec}: positions cannot be checked against velocities between rows "
                        "(see coverage)")
    elif T >= 2:
        res = np.linalg.norm(p[1:] - p[:-1] - dt * v[:-1], axis=2).max(axis=1)  # (T-1,)
        bad = res > ptol
        rmax = float(res.max())
    else:
        bad = np.zeros(0, dtype=bool)
        rmax = 0.0
    if bad.any():
        k = int(np.argmax(bad))
        issues.append(f"positions do not follow the velocities on {int(bad.sum())} steps: "
                      f"||p[k+1] - p[k] - dt v[k]|| up to {rmax:.3g} m (first at t = {t[k]:.6g} s)")
    grid = t[0] + np.arange(T) * dt
    gres = float(np.abs(t - grid).max())
    if gres > 1e-9 + 1e-12 * float(np.abs(t).max()):
        issues.append(f"times are not on the grid t_0 + k dt (dt = {dt:g} s): off by up to {gres:.3g} s")
    if abs(t[0]) > 1e-12:
        warnings.append(f"the record starts at t = {t[0]:g} s, not 0")
    if abs(dt / k_rec - sc.simulation.dt) > REL_TOL * sc.simulation.dt:
        warnings.append(f"trajectory dt = {dt / k_rec:g} s differs from the scenario's simulation.dt = {sc.simulation.dt:g} s; "
                        "the audit uses the trajectory's")
    if int(traj.leader) != sc.leader:
        warnings.append(f"trajectory leader index {int(traj.leader)} differs from the scenario's {sc.leader}; "
                        "the audit uses the scenario's")
    offs = np.asarray(traj.offsets, dtype=float)
    if offs.shape != sc.offsets.shape or not np.allclose(offs, sc.offsets, atol=1e-12):
        warnings.append("trajectory offsets differ from the scenario's; the audit uses the scenario's")
    if str(traj.filter) != sc.filter.kind:
        warnings.append(f"trajectory filter {str(traj.filter)!r} differs from the scenario's filter.kind "
                        f"{sc.filter.kind!r}")
    return {
        "ok": not issues,
        "position_residual_max": rmax,
        "position_residual_tolerance": ptol,
        "steps_inconsistent": int(bad.sum()),
        "first_inconsistent_time": float(t[int(np.argmax(bad))]) if bad.any() else None,
        "time_grid_residual_max": gres,
        "issues": issues,
        "warnings": warnings,
    }


# ---- coverage of a thinned record (record_every > 1) --------------------------------------


def _coverage(k_rec: int, dt_ctrl: float, p: np.ndarray, sc: Scenario, constraints: list) -> dict:
    """What the checks cover when only every ``k_rec``-th control step is a row.

    With every step recorded the checks are complete as each class describes. Otherwise,
    assuming the velocity limit holds between rows (checked only at the rows and on
    average), every point of the flown path lies within reach = ||v_max|| k dt / 2 of a
    row's position (a row before or after it), so at any moment between two rows an
    obstacle clearance is at least the worst row margin minus reach, a pair distance at
    least the worst row margin minus 2 reach, a range pair distance at most the worst row
    distance plus 2 reach (distances are 1-Lipschitz). Between-row checks then certify
    only if those bounds stay on the safe side. An average velocity above v_max between
    two rows proves a violation.
    """
    if k_rec <= 1:
        return {"record_every": 1, "complete": True, "proven_violations": [],
                "note": "every control step is a row: each class is checked as its detail says"}
    lim = sc.limits
    v_max = np.asarray(lim.v_max, dtype=float)
    T_rec = k_rec * dt_ctrl
    reach = float(np.linalg.norm(v_max)) * T_rec / 2
    by = {c.name: c for c in constraints}
    between = {}
    for name, loss in (("obstacle_clearance", reach), ("pair_separation", 2 * reach), ("communication_range", 2 * reach)):
        c = by.get(name)
        if c is None:
            continue
        wm = float(c.worst_margin)
        between[name] = {"worst_row_margin": wm, "reach_loss_m": loss, "guaranteed_margin": wm - loss,
                         "certified": bool(wm - loss >= 0)}
    avg_rows = 0
    avg_max = 0.0
    if len(p) >= 2:
        avg = np.abs(np.diff(p, axis=0)) / T_rec  # (T-1, n, 3) m/s
        over = avg > v_max * (1 + REL_TOL)
        avg_rows = int(over.any(axis=(1, 2)).sum())
        avg_max = float(avg.max())
    proven = ["velocity"] if avg_rows else []
    return {
        "record_every": k_rec,
        "complete": False,
        "control_dt": dt_ctrl,
        "row_interval": T_rec,
        "reach_m": reach,
        "checked": [
            "velocity and the jump from rest at row 0: at the rows, each row's own control step",
            "acceleration: the average between rows, (v[j] - v[j-1]) / (k dt) (a necessary condition only)",
            "average velocity between rows, |p[j+1] - p[j]| / (k dt) per axis (a violation proves one)",
            "obstacle clearance, pair separation, range: exactly at the rows, and swept along the straight "
            "segment between rows (which is not the flown path)",
            "between rows: the reach bounds in between_rows",
        ],
        "not_checked": [
            "velocity and acceleration of the k - 1 control steps between rows",
            "positions against velocities (the record's consistency)",
            "the exact flown path between rows; the reach bounds assume |v| <= v_max per axis there",
        ],
        "between_rows": between,
        "average_velocity": {"max_m_s": avg_max, "limit_m_s": [float(x) for x in v_max], "rows_violating": avg_rows},
        "proven_violations": proven,
        "certified_between_rows": bool(all(b["certified"] for b in between.values())) and not proven,
        "note": (f"record_every = {k_rec}: rows are {T_rec:g} s apart (dt = {dt_ctrl:g} s). Velocity is checked "
                 f"at the rows only and acceleration and velocity on average between rows; positional limits at the "
                 f"rows, and between rows with the reach bound ||v_max|| k dt / 2 = {reach:.3g} m per agent, "
                 "assuming the velocity limit held there. The filter's record aggregates each row's k steps "
                 "(worst status, max slack, max intervention)."),
    }


# ---- JSON and Markdown -----------------------------------------------------------------


_MAX_ROWS = 20


def _limited(items: list[tuple[str, dict]]) -> tuple[list[tuple[str, dict]], int]:
    """The rows to show: all, or the worst _MAX_ROWS by margin."""
    if len(items) <= _MAX_ROWS:
        return items, 0
    key = lambda kv: kv[1].get("worst_margin") if kv[1].get("worst_margin") is not None else math.inf  # noqa: E731
    return sorted(items, key=key)[:_MAX_ROWS], len(items) - _MAX_ROWS


def _coverage_markdown(cov: dict) -> list[str]:
    """The coverage note of a thinned record (nothing when every step is a row)."""
    if not cov or cov.get("complete", True):
        return []
    L = ["", "## Coverage (record_every > 1)", "", cov["note"], "",
         "Checked: " + "; ".join(cov["checked"]) + ".", "",
         "Not checked: " + "; ".join(cov["not_checked"]) + ".", ""]
    L.append("| between rows | worst margin at the rows (m) | reach loss (m) | guaranteed margin (m) | certified |")
    L.append("|---|---:|---:|---:|---|")
    for name, b in cov["between_rows"].items():
        L.append(f"| {name} | {_num(b['worst_row_margin'])} | {_num(b['reach_loss_m'])} | "
                 f"{_num(b['guaranteed_margin'])} | {'yes' if b['certified'] else 'NO'} |")
    av = cov["average_velocity"]
    L.append("")
    L.append(f"Average velocity between rows: max {_num(av['max_m_s'])} m/s per axis, {av['rows_violating']} "
             f"intervals above v_max" + (" (a proven velocity violation)." if av["rows_violating"] else "."))
    L.append("")
    L.append("**Between rows: " + ("certified** (under the velocity assumption)." if cov["certified_between_rows"]
                                   else "NOT certified** - the reach bounds do not exclude a violation between rows; "
                                   "record every step (record_every: 1) to decide."))
    return L


def _markdown(r: AuditReport) -> str:
    L: list[str] = []
    L.append(f"# Audit of run `{r.run_dir or '-'}`: scenario {r.scenario}, filter {r.filter}")
    L.append("")
    if r.passed:
        L.append("**Verdict: PASSED** - no hard limit is violated by the recorded trajectory"
                 " (at the samples or between them).")
    else:
        parts = []
        for c in r.constraints:
            if c.hard and not c.ok:
                tt = f", first at t = {c.first_violation_time:.6g} s" if c.first_violation_time is not None else ""
                steps = int(c.between_samples.get("steps_violating", 0))
                parts.append(f"{c.name} ({c.violating_samples} samples, {steps} steps{tt})")
        if not r.consistency.get("ok", True):
            parts.append("inconsistent record")
        L.append("**Verdict: FAILED** - " + "; ".join(parts) + ".")
    L.append("")
    L.append(f"Judged from the trajectory alone: {r.T} rows, dt = {r.dt:g} s, duration {r.duration:.6g} s. "
             f"Margins: negative = violated; relative tolerance {REL_TOL:g} on comparisons with a limit.")
    L.extend(_coverage_markdown(r.coverage))
    L.append("")
    L.append("## Summary")
    L.append("")
    rows = []
    for c in r.constraints:
        bs = c.between_samples
        between = (str(int(bs.get("steps_violating", 0))) + " (" +
                   str(int(bs.get("steps_violating_between_clean_samples", 0))) + " between clean samples)"
                   if "steps_violating_between_clean_samples" in bs else
                   ("n/a" if not bs.get("checked") else str(int(bs.get("steps_violating", 0)))))
        status = ("ok" if c.ok else "VIOLATED") if c.hard else ("ok" if c.ok else "outside tolerance (soft)")
        rows.append([c.name, "hard" if c.hard else "soft", f"{_num(c.limit)} {c.unit}", _num(c.worst_margin),
                     _num(c.worst_time), ", ".join(c.worst_agents) or "-", c.worst_obstacle or "-",
                     _num(c.violating_samples), between, _num(c.first_violation_time), status])
    L += _table(["constraint", "kind", "limit", "worst margin", "at t (s)", "agents", "obstacle",
                 "violating samples", "violating steps", "first violation (s)", "status"], rows)
    for c in r.constraints:
        L.append("")
        L.append(f"## {c.name} ({'hard' if c.hard else 'soft'}, limit {_num(c.limit)} {c.unit})")
        L.append("")
        L.append(c.detail + ".")
        L.append("")
        items, hidden = _limited(list(c.per_agent.items()))
        if c.name == "formation_error":
            L += _table(["agent", "max error (m)", "at t (s)", "RMS (m)", "final (m)", "samples > tolerance"],
                        [[a, e.get("max_error"), e.get("worst_time"), e.get("rms_error"), e.get("final_error"),
                          e.get("violating_samples")] for a, e in items])
            L.append("")
            mt = c.metrics
            L.append(f"Assembly time: {_num(mt.get('assembly_time'))} s (max_i e_i <= {mt.get('assembly_tolerance')} m "
                     f"for {mt.get('assembly_hold')} s); after assembly: max {_num(mt.get('max_error_after_assembly'))} m, "
                     f"RMS {_num(mt.get('rms_error_after_assembly'))} m; over the run: max "
                     f"{_num(mt.get('max_error_overall'))} m.")
        else:
            L += _table(["agent", "worst margin", "at t (s)", "against", "violating samples",
                         "first violating sample (s)", "steps violating between clean samples"],
                        [[a, e.get("worst_margin"), e.get("worst_time"), e.get("worst_with") or "-",
                          e.get("violating_samples"), e.get("first_violating_sample_time"),
                          e.get("steps_violating_between_clean_samples", "n/a")] for a, e in items])
        if hidden:
            L.append(f"\n({hidden} more agents in audit.json)")
        if c.per_obstacle:
            L.append("")
            items, hidden = _limited(list(c.per_obstacle.items()))
            L += _table(["obstacle", "worst margin (m)", "at t (s)", "agent", "violating samples",
                         "first violating sample (s)", "steps violating between clean samples"],
                        [[o, e.get("worst_margin"), e.get("worst_time"), e.get("worst_with") or "-",
                          e.get("violating_samples"), e.get("first_violating_sample_time"),
                          e.get("steps_violating_between_clean_samples")] for o, e in items])
            if hidden:
                L.append(f"\n({hidden} more obstacles in audit.json)")
        fv = c.first_violation
        if fv:
            obs = f" and {fv['obstacle']}" if fv.get("obstacle") else ""
            axis = f", axis {fv['axis']}" if fv.get("axis") else ""
            who = f"{', '.join(fv['agents'])}{obs}{axis}"
            L.append("")
            if fv.get("between_samples"):
                L.append(f"First violation: between two clean samples, in the step from row {fv['row']}, "
                         f"at t = {fv['time']:.6g} s, {who}; closest approach in that step: "
                         f"value {_num(fv['value'])}, margin {_num(fv['margin'])}.")
            elif fv.get("sample_time") is not None and abs(fv["sample_time"] - fv["time"]) > 0:
                L.append(f"First violation: the motion crosses the limit at t = {fv['time']:.6g} s; first violating "
                         f"sample t = {fv['sample_time']:.6g} s (row {fv['row']}), {who}: value {_num(fv['value'])}, "
                         f"margin {_num(fv['margin'])}.")
            else:
                L.append(f"First violation: t = {fv['time']:.6g} s (row {fv['row']}), {who}: "
                         f"value {_num(fv['value'])}, margin {_num(fv['margin'])}.")
        bs = c.between_samples
        L.append("")
        if "steps_violating_between_clean_samples" in bs:
            L.append(f"Between samples ({bs['method']}): {bs['steps_violating']} of {bs['steps_checked']} steps violate, "
                     f"{bs['steps_violating_between_clean_samples']} of them between two clean samples; "
                     f"worst swept margin {_num(bs.get('worst_margin'))} at t = {_num(bs.get('worst_time'))} s "
                     f"({', '.join(bs.get('worst_agents') or []) or '-'}"
                     f"{', ' + bs['worst_obstacle'] if bs.get('worst_obstacle') else ''}).")
        else:
            L.append(f"Between samples: {bs.get('reason') or bs.get('method')}.")
        if bs.get("chord_note"):
            L.append("")
            L.append(f"Between rows: {bs['chord_note']}.")
    fr = r.filter_record
    L.append("")
    L.append(f"## Filter record ({fr.get('filter')}; its own bookkeeping, reported, not trusted)")
    L.append("")
    cl = fr.get("claims_vs_trajectory", {})
    L += _table(["item", "value"], [
        ["steps", fr.get("steps")],
        ["steps with slack (status 1)", fr.get("steps_with_slack")],
        ["fallback steps (status 2)", fr.get("fallback_steps")],
        ["slack total / max", f"{_num(fr.get('slack_total'))} / {_num(fr.get('slack_max'))}"],
        ["intervention max / median / p99 (m/s)",
         f"{_num(fr.get('intervention_max'))} / {_num(fr.get('intervention_median'))} / {_num(fr.get('intervention_p99'))}"],
        ["steps modified by the filter", fr.get("steps_modified")],
        ["solve time median / p99 / max (s)",
         f"{_num(fr.get('solve_time_median'))} / {_num(fr.get('solve_time_p99'))} / {_num(fr.get('solve_time_max'))}"],
        ["iterations median / max", f"{_num(fr.get('iterations_median'))} / {_num(fr.get('iterations_max'))}"],
        *([["certified steps (status 0)", cl.get("certified_steps")],
           ["certified steps that violate a hard limit (false claims)", cl.get("false_claims")]]
          if fr.get("certifies", True) else
          [["status-0 steps (no claim: this filter certifies nothing)", cl.get("certified_steps")],
           ["status-0 steps that violate a hard limit", cl.get("false_claims")]]),
        ["uncertified steps that violate a hard limit", cl.get("uncertified_steps_violating")],
    ])
    L.append("")
    if cl.get("false_claims") and not fr.get("certifies", True):
        # status 0 of a filter that certifies nothing is no claim: count violations, not false claims
        by = ", ".join(f"{k} {v}" for k, v in cl.get("by_constraint", {}).items() if v)
        L.append(f"The {fr.get('filter')!r} filter makes no certification claim (its status 0 means 'no solver "
                 f"problem'); {cl['false_claims']} of its status-0 steps violate a hard limit ({by}), the first "
                 f"at t = {_num(cl.get('first_false_claim_time'))} s.")
    elif cl.get("false_claims"):
        by = ", ".join(f"{k} {v}" for k, v in cl.get("by_constraint", {}).items() if v)
        L.append(f"**The filter claimed {cl['false_claims']} steps certified that the trajectory shows violating** "
                 f"({by}); first at t = {_num(cl.get('first_false_claim_time'))} s.")
    else:
        L.append("No certified step violates a hard limit.")
    cs = r.consistency
    L.append("")
    L.append("## Record consistency")
    L.append("")
    L.append(f"p[k+1] = p[k] + dt v[k]: max residual {_num(cs.get('position_residual_max'))} m "
             f"(tolerance {_num(cs.get('position_residual_tolerance'))} m); time grid residual "
             f"{_num(cs.get('time_grid_residual_max'))} s.")
    for s in cs.get("issues", []):
        L.append(f"- ISSUE: {s}")
    for s in cs.get("warnings", []):
        L.append(f"- warning: {s}")
    L.append("")
    return "\n".join(L)
