"""``safeform fly RUN_DIR``: load a run folder, fly it (:mod:`safeform.flight.fly`), judge it, write it.

The fly folder (default ``RUN_DIR/fly-<vehicle>/``), written all or nothing:

    flown.npz        the flight in the trajectory contract (dt = 1 / 100 s, ENU)
    trajectory.npz   the same file (a hard link, or a copy where links fail), so that the
                     folder is a run folder: ``safeform audit FLY_DIR`` judges the flight
    scenario.yaml    what the flight is judged against: the plan's scenario with R_S = the
                     vehicle's physical radius, a_max = the airframe's acceleration per axis,
                     v_max = the model's top speed, the agents starting where they took off
    audit.json, audit.md   the audit of the flown record against that scenario
    fly.json, fly.md       the tracking summary, the events in which a vehicle could not
                     follow, the arena, the margins over the plan's R_S, v_max and a_max
    flown_vs_plan.png      written by the command (:mod:`safeform.present.flight_plots`)

The fly folder is a run folder (:class:`safeform.sim.runfolder.RunFolder`): it holds the
marker, and an existing ``--out`` that safeform did not write is refused unless ``--force``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from safeform.errors import RunDirError, UsageError
from safeform.flight import fly as F
from safeform.flight.vehicles import VEHICLES
from safeform.formatting import fmt_number as fmt
from safeform.formatting import jsonable
from safeform.formatting import markdown_table as table
from safeform.sim.runfolder import read_run_folder
from safeform.sim.trajectory import Trajectory, atomic_write_text
from safeform.world.scenario import Scenario

if TYPE_CHECKING:
    from safeform.analysis.audit import AuditReport

#: fly.json's "kind".
MARKER_KIND = "safeform-fly"
#: Events of these kinds mean the vehicle could not follow (``motor_command_clipped`` is
#: reported but does not: the control law's own demand was within the rotor limits).
CANNOT_FOLLOW = ("reference_beyond_airframe", "reference_needs_negative_thrust", "thrust_saturated", "tracking_error",
                 "diverged")


def load_run(run_dir: str | Path) -> tuple[Trajectory, Scenario]:
    """The plan's record and scenario, checked to be flyable.

    Raises:
        RunDirError: the folder, trajectory.npz or scenario.yaml is missing or corrupt, they
            do not match, or the record cannot be flown (``record_every`` > 1, diverged).
    """
    traj, sc = read_run_folder(run_dir)
    tpath = Path(run_dir) / "trajectory.npz"
    names = [str(x) for x in np.asarray(traj.names).reshape(-1)]
    if traj.p.ndim != 3 or names != list(sc.names):
        raise RunDirError(f"{tpath}: names: the trajectory's agents {names} are not the scenario's {sc.names}")
    F.check_flyable(traj, str(tpath))
    if traj.T < 2:
        raise RunDirError(f"{tpath}: t: the record has {traj.T} row(s); there is nothing to fly")
    return traj, sc


def default_out(run_dir: str | Path, vehicle: str) -> Path:
    """``RUN_DIR/fly-<vehicle>``."""
    return Path(run_dir) / f"fly-{vehicle}"


@dataclass
class FlyResult:
    """A flown and judged plan (see the module docstring for the files).

    Attributes:
        run_dir: the plan's run folder; plan, scenario: its record and scenario.
        flight: the rotorpy flight; flown: it in the trajectory contract.
        flight_scenario: what ``flown`` is audited against; audit: that audit.
        tracking: :func:`safeform.flight.fly.tracking_summary`; events:
            :func:`safeform.flight.fly.follow_events`; arena: :func:`~safeform.flight.fly.arena_check`;
            margins: :func:`~safeform.flight.fly.plan_margins`; tolerance: m.
    """

    run_dir: str
    plan: Trajectory
    scenario: Scenario
    flight: F.Flight
    flown: Trajectory
    flight_scenario: Scenario
    audit: "AuditReport"
    tracking: dict
    events: list
    arena: dict
    margins: dict
    tolerance: float

    @property
    def cannot_follow(self) -> list[dict]:
        """The events in which a vehicle could not follow (kinds :data:`CANNOT_FOLLOW`)."""
        return [e for e in self.events if e["kind"] in CANNOT_FOLLOW]

    @property
    def passed(self) -> bool:
        """The flown record passed its audit (physical radius clear, range kept, within the
        airframe), stayed in the arena, and every vehicle followed."""
        return bool(self.audit.passed and self.arena["ok"] and not self.cannot_follow)

    def event_summary(self) -> list[dict]:
        """Per agent and kind: intervals, steps, the worst peak and when, first start."""
        groups: dict[tuple[str, str], dict] = {}
        for e in self.events:
            g = groups.setdefault((e["agent"], e["kind"]), {"agent": e["agent"], "kind": e["kind"], "intervals": 0,
                                                             "steps": 0, "first_start": e["start"], "peak": e["peak"],
                                                             "peak_time": e["peak_time"], "unit": e["unit_detail"]})
            g["intervals"] += 1
            g["steps"] += e["steps"]
            if e["peak"] > g["peak"]:
                g["peak"], g["peak_time"] = e["peak"], e["peak_time"]
        return list(groups.values())

    def to_json(self) -> dict:
        """The content of fly.json."""
        fl, env, sch = self.flight, self.flight.envelope, self.flight.schedule
        lim = self.scenario.limits
        physical = {}
        for name in ("obstacle_clearance", "pair_separation", "communication_range", "velocity", "acceleration"):
            c = self.audit.constraint(name)
            physical[name] = {"ok": c.ok, "worst_margin": c.worst_margin if math.isfinite(c.worst_margin) else None,
                              "limit": c.limit, "worst_time": None if c.worst_time is None else c.worst_time - sch.t_start,
                              "worst_agents": list(c.worst_agents), "worst_obstacle": c.worst_obstacle}
        veh = fl.vehicle
        return jsonable({
            "kind": MARKER_KIND, "schema_version": 1, "run_dir": self.run_dir, "scenario": self.scenario.name,
            "passed": self.passed, "audit_passed": bool(self.audit.passed), "arena_ok": bool(self.arena["ok"]),
            "vehicles_follow": not self.cannot_follow,
            "vehicle": {"name": veh.name, "rotorpy_params": veh.params_module, "physical_radius": env.radius,
                        "mass": env.mass, "thrust_max": env.thrust_max, "tilt_max_deg": math.degrees(env.tilt_max),
                        "a_max": env.a_max, "v_top": env.v_top, "drag_rate": env.drag_rate,
                        "kp_pos": veh.kp_pos, "kd_pos": veh.kd_pos, "kp_att": veh.kp_att, "kd_att": veh.kd_att,
                        "motor_lead": veh.motor_lead, "source": veh.source},
            "settings": {"rate_hz": fl.rate, "delay": fl.delay, "predictor": fl.predict, "frame": "ENU",
                         "integrator": "rotorpy Multirotor.step (solve_ivp RK45 per step), aero on"},
            "clock": {"t_start": sch.t_start, "plan_duration": float(self.plan.t[-1] - self.plan.t[0]),
                      "flight_duration": float(sch.t[-1]), "rows": int(len(sch.t)), "ground": sch.ground,
                      "note": "times in events, margins and tracking are on the plan's clock (0 = the common start)"},
            "tracking": self.tracking,
            "tracking_margin": {"plan_tracking_margin": lim.tracking_margin, "tolerance": self.tolerance,
                                "R_S": lim.R_S, "physical_radius": env.radius,
                                "radius_plus_tolerance_fits_R_S": bool(env.radius + self.tolerance <= lim.R_S)},
            "physical_audit": physical,
            "margins_over_plan_limits": self.margins,
            "arena": self.arena,
            "events_summary": self.event_summary(),
            "events": self.events,
            "wall_time": fl.wall_time,
            "real_time_factor": float(sch.t[-1]) / fl.wall_time if fl.wall_time > 0 else None,
            "vehicle_steps_per_second": len(sch.t) * self.plan.n / fl.wall_time if fl.wall_time > 0 else None,
        })

    def to_markdown(self) -> str:
        """fly.md: the verdict, per-agent tracking, the physical audit, margins, events."""
        j = self.to_json()
        tr, v, st, ck = j["tracking"], j["vehicle"], j["settings"], j["clock"]
        follow = ("every vehicle followed" if not self.cannot_follow
                  else f"{len(self.cannot_follow)} intervals in which a vehicle could not follow")
        audit = "passed" if self.audit.passed else f"failed {self.audit.hard_violations}"
        out = [f"# safeform fly: {self.scenario.name} on {v['name']}", "",
               f"**{'PASSED' if self.passed else 'FAILED'}**: audit of the flown record {audit}; arena "
               f"{'kept' if self.arena['ok'] else 'left'}; {follow}.", "",
               f"rotorpy {v['rotorpy_params']} at {fmt(st['rate_hz'])} Hz, reference {fmt(st['delay'])} s late "
               f"(predictor {'on' if st['predictor'] else 'off'}); physical radius {fmt(v['physical_radius'])} m, "
               f"T_max {fmt(v['thrust_max'])} N, tilt limit {fmt(v['tilt_max_deg'], 3)} deg; the plan starts at "
               f"t = {fmt(ck['t_start'])} s of a {fmt(ck['flight_duration'])} s flight; ground at z = {fmt(ck['ground'])} m.",
               "", f"## Tracking over the plan's span (tolerance {fmt(tr['tolerance'])} m)", ""]
        out += table(["agent", "max error (m)", "at (s)", "RMS (m)", "peak tilt (deg)", "peak thrust (N)", "of T_max"],
                     [[name, a["max_error"], a["max_error_time"], a["rms_error"], a["peak_tilt_deg"], a["peak_thrust"],
                       a["peak_thrust_fraction"]] for name, a in tr["agents"].items()])
        out += ["", "## The flown record against the physical limits (hard; audit.md has the detail)", ""]
        rows = [[name, c["ok"], c["worst_margin"], c["limit"], c["worst_time"],
                 ", ".join(c["worst_agents"]) + (f" / {c['worst_obstacle']}" if c["worst_obstacle"] else "")]
                for name, c in j["physical_audit"].items()]
        ar = j["arena"]
        rows.append(["arena", ar["ok"], ar["worst_margin"], f"box {[round(x, 3) for x in ar['box_min']]} .. "
                     f"{[round(x, 3) for x in ar['box_max']]}", ar["worst_time"], ar["worst_agent"]])
        out += table(["constraint", "ok", "worst margin", "limit", "at (s)", "who"], rows)
        out += ["", "## Margins over the plan's limits (negative: the flight went beyond the plan's limit)", ""]
        out += table(["limit", "value", "margin", "excess", "at (s)", "who"],
                     [[name, m["limit"], m["margin"], m["excess"], m["time"], ", ".join(m["agents"])]
                      for name, m in j["margins_over_plan_limits"].items()])
        out += ["", "## Events (every interval is in fly.json)", ""]
        if not j["events_summary"]:
            out.append("none")
        else:
            out += table(["agent", "kind", "intervals", "steps", "first (s)", "peak", "at (s)", "unit"],
                         [[g["agent"], g["kind"], g["intervals"], g["steps"], g["first_start"],
                           math.inf if g["peak"] is None else g["peak"], g["peak_time"], g["unit"]]
                          for g in j["events_summary"]])
        tm = j["tracking_margin"]
        fits = "fits" if tm["radius_plus_tolerance_fits_R_S"] else "does not fit"
        out += ["", f"Tracking margin: the plan carries {fmt(tm['plan_tracking_margin'])} m; tolerance "
                f"{fmt(tm['tolerance'])} m; physical radius + tolerance {fits} inside R_S = {fmt(tm['R_S'])} m.", ""]
        return "\n".join(out)


def fly_run(run_dir: str | Path, vehicle: str = "crazyflie", *, delay: float | None = None, predict: bool = True,
            progress=None, traj: Trajectory | None = None, scenario: Scenario | None = None) -> FlyResult:
    """Load (unless given), fly and judge a run folder's plan; nothing is written.

    Raises:
        RunDirError: the run folder cannot be flown (:func:`load_run`).
        UsageError: an unknown vehicle or a bad delay.
    """
    from safeform.analysis.audit import audit_trajectory

    if vehicle not in VEHICLES:
        raise UsageError(f"--vehicle: unknown vehicle {vehicle!r}; known: {', '.join(VEHICLES)}")
    if traj is None or scenario is None:
        traj, scenario = load_run(run_dir)
    flight = F.fly(traj, scenario, vehicle, delay=delay, predict=predict, progress=progress)
    return judge(flight, traj, scenario, str(run_dir))


def judge(flight: F.Flight, traj: Trajectory, scenario: Scenario, run_dir: str = "") -> FlyResult:
    """Judge a flight of ``traj`` against ``scenario`` (its ``limits.tracking_margin`` is the
    tracking tolerance when positive, else :data:`safeform.flight.fly.DEFAULT_TOLERANCE`)."""
    from safeform.analysis.audit import audit_trajectory

    margin = float(scenario.limits.tracking_margin)
    tol = margin if margin > 0 else F.DEFAULT_TOLERANCE
    flown = F.flown_trajectory(flight, traj)
    fsc = flight.scenario
    return FlyResult(run_dir=str(run_dir), plan=traj, scenario=scenario, flight=flight, flown=flown,
                     flight_scenario=fsc, audit=audit_trajectory(flown, fsc, str(run_dir)),
                     tracking=F.tracking_summary(flight, traj, tol), events=F.follow_events(flight, traj, tol),
                     arena=F.arena_check(flight, scenario, traj),
                     margins=F.plan_margins(flown, scenario, flight.schedule.t_start), tolerance=tol)


def write_fly(result: FlyResult, folder: str | Path, name: str | None = None) -> None:
    """Write the fly folder's files (all but the figure) into the existing ``folder``, each atomically."""
    from safeform.analysis.audit import write_audit
    from safeform.sim.runfolder import scenario_yaml

    folder = Path(folder)
    result.flown.save(folder / "flown.npz")
    link = folder / "trajectory.npz"
    try:
        os.link(folder / "flown.npz", link)
    except OSError:
        shutil.copyfile(folder / "flown.npz", link)
    atomic_write_text(folder / "scenario.yaml",
                      scenario_yaml(result.flight_scenario, f"safeform fly {result.run_dir} --vehicle "
                                                            f"{result.flight.vehicle.name}"))
    import dataclasses

    write_audit(dataclasses.replace(result.audit, run_dir=str(name or folder)), folder)
    atomic_write_text(folder / "fly.md", result.to_markdown())
    atomic_write_text(folder / "fly.json", json.dumps(result.to_json(), indent=2, allow_nan=False) + "\n")
