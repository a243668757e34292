"""The ``safeform`` command line.

    safeform plan FILE [--out DIR] [--planner NAME] [--filter NAME] [--seed N] [--no-artifacts]
    safeform validate FILE
    safeform audit RUN_DIR
    safeform play RUN_DIR [--port P]
    safeform export RUN_DIR --format crazyswarm2|cflib|px4|ros2 [--out DIR]
    safeform bench [--out DIR] [--quick] [--scaling | --no-scaling]
    safeform generate forest|urban|spheres --seed N -o FILE [--density D] [--agents N]
                      [--formation line|wedge|grid|ring] [--spacing S] [--length L] [--base FILE]
    safeform sweep SWEEP.yaml [--out DIR] [--scheduler tcp://HOST:PORT] [--workers N]
    safeform compare FILE [--variants a,b,...] [--out DIR] [--t-max T]
    safeform reproduce FILE [--out DIR] [--variants ...] [--taus ...] [--gammas ...]
    safeform fly RUN_DIR [--vehicle crazyflie|hummingbird] [--out DIR] [--delay S] [--force]

Exit codes: 0 clean; 1 the audit found a violation of a hard limit (a diverged, non-finite
trajectory is one); 2 bad input or usage; 3 an internal error (a bug: one line, and the
traceback saved to a log file under $XDG_STATE_HOME/safeform/, whose path is printed);
130 interrupted. Every error meant for the user is one line naming the file and the
field; no traceback. ``--planner`` and ``--filter`` take any registered name
(:mod:`safeform.registry`), built-in or added by an installed package.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import shlex
import sys
from typing import NoReturn
from pathlib import Path

from safeform.errors import SafeformError
from safeform.registry import FILTERS, PLANNERS

EXIT_OK, EXIT_VIOLATION, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's own exit code 2, our wording
        self.print_usage(sys.stderr)
        print(f"safeform: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


class _Names:
    """A registry's names as argparse ``choices``, listed (entry points scanned) only when
    help or an error shows them or a name is not a built-in, so that other commands pay nothing."""

    def __init__(self, registry):
        self.registry = registry

    def __contains__(self, name: object) -> bool:
        return name in self.registry

    def __iter__(self):
        return iter(self.registry.names())


def _port(text: str) -> int:
    """argparse type of ``--port``: a TCP port number 1-65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a TCP port number 1-65535 (got {text!r})") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be a TCP port number 1-65535 (got {port})")
    return port


#: The end of ``safeform --help``: examples and the exit codes.
HELP_EPILOG = """examples:
  safeform validate scenarios/eleven_spheres.yaml      check a scenario file, fly nothing
  safeform plan scenarios/eleven_spheres.yaml          fly it; run folder runs/eleven_spheres/
  safeform plan scenarios/eleven_spheres.yaml --filter clamp --no-artifacts
  safeform audit runs/eleven_spheres                   judge a run folder from its files alone
  safeform play runs/eleven_spheres --open             replay it in a browser
  safeform reproduce scenarios/eleven_spheres.yaml     the paper's claims; runs/eleven_spheres-reproduction/

exit codes:
  0    clean: no hard limit violated (or the command has no verdict)
  1    the audit found a violation of a hard limit (a diverged run is one)
  2    bad input or usage: one line naming the file and the field; nothing written
  3    internal error (a bug): one line, the traceback saved to a log file whose path is printed
  130  interrupted (Ctrl-C)
"""

_FORCE_HELP = "replace DIR even if it is not a run folder safeform wrote (a file, or a folder of other things)"
_MESH_HELP = "let mesh files lie outside the scenario's folder (only for scenario files you trust)"


_PLANNER_SELECT_HELP = ("fly only the variants of --variants whose planner is NAME (paper: every paper variant; "
                        "a planner no variant flies: one variant NAME, behind the qp filter); the studies of "
                        "reproduce keep their own variants")


def _parser() -> argparse.ArgumentParser:
    from safeform import __version__

    p = _Parser(prog="safeform", description="Formation planning with a certified safety filter.",
                epilog=HELP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"safeform {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    plan = sub.add_parser("plan", help="plan, filter, simulate, audit and record a scenario")
    plan.add_argument("scenario", help="scenario YAML file")
    plan.add_argument("--out", help="run folder (default runs/<scenario name>/)")
    plan.add_argument("--planner", choices=_Names(PLANNERS), help="override the scenario's planner (planner.kind)")
    plan.add_argument("--filter", choices=_Names(FILTERS), help="override the scenario's filter (filter.kind)")
    plan.add_argument("--seed", type=int, help="override planner.seed")
    plan.add_argument("--quiet", action="store_true", help="no progress bar")
    plan.add_argument("--no-artifacts", action="store_true", help="write trajectory, scenario and audit only (no figures, report or playback)")
    plan.add_argument("--force", action="store_true", help=_FORCE_HELP)
    plan.add_argument("--allow-outside-meshes", action="store_true", help=_MESH_HELP)

    val = sub.add_parser("validate", help="check a scenario file without running it")
    val.add_argument("scenario", help="scenario YAML file")
    val.add_argument("--allow-outside-meshes", action="store_true", help=_MESH_HELP)

    aud = sub.add_parser("audit", help="audit a run folder (exit 1 on a violation)")
    aud.add_argument("run_dir", help="a run folder written by safeform plan (trajectory.npz, scenario.yaml)")
    aud.add_argument("--allow-outside-meshes", action="store_true", help=_MESH_HELP)

    play = sub.add_parser("play", help="replay a run in a live meshcat viewer on 127.0.0.1")
    play.add_argument("run_dir", help="a run folder written by safeform plan")
    play.add_argument("--port", type=_port, default=None,
                      help="TCP port 1-65535 the viewer listens on, on 127.0.0.1 only (default: a free one, printed)")
    play.add_argument("--open", action="store_true", help="open a browser")
    play.add_argument("--allow-outside-meshes", action="store_true", help=_MESH_HELP)

    exp = sub.add_parser("export", help="write the files Crazyswarm2, cflib, PX4 or ROS 2 load (needs the flight extra)")
    exp.add_argument("run_dir")
    exp.add_argument("--format", required=True, choices=["crazyswarm2", "cflib", "px4", "ros2"])
    exp.add_argument("--out", help="export folder (default RUN_DIR/export-FORMAT/)")

    bench = sub.add_parser("bench", help="run the benchmarks and write reports/bench.md")
    bench.add_argument("--out", default="reports", help="folder for bench.md and bench.json")
    bench.add_argument("--quick", action="store_true", help="fewer steps (a smoke run, not for the record)")
    bench.add_argument("--scaling", action="store_true",
                       help="only the scaling curve (n up to 200, subprocess per point, peak memory) and the "
                            "long-flight memory check; merged into an existing bench.json")
    bench.add_argument("--keep-memory", action="store_true",
                       help="with --scaling: re-measure the curve only, keep the long-flight memory as measured")
    bench.add_argument("--no-scaling", action="store_true",
                       help="sections a-c, e and g; d, f and h are kept from an existing bench.json as they were measured")
    bench.add_argument("--only", metavar="SECTIONS",
                       help="measure only these sections (e.g. fg); the others are kept from an existing bench.json, "
                            "each with the date it was measured")

    gen = sub.add_parser("generate", help="write a random world and formation as a scenario file")
    gen.add_argument("kind", choices=["forest", "urban", "spheres"], help="vertical cylinders, a grid of boxes, or a sphere cloud")
    gen.add_argument("--seed", type=int, required=True, help="seed of the world (and planner.seed)")
    gen.add_argument("-o", "--out", required=True, help="scenario YAML file to write")
    gen.add_argument("--density", type=float, help="forest/urban: obstacles per 100 m^2 of ground; spheres: per 1000 m^3")
    gen.add_argument("--agents", type=int, default=4, help="number of QUAVs, leader included (default 4)")
    gen.add_argument("--formation", choices=["line", "wedge", "grid", "ring"], default="wedge")
    gen.add_argument("--spacing", type=float, default=1.0, help="distance between neighbouring slots, m")
    gen.add_argument("--length", type=float, default=30.0, help="start-to-goal distance along +x, m")
    gen.add_argument("--yaw-max", type=float, default=0.0, help="urban: buildings turned by up to this yaw, rad")
    gen.add_argument("--min-gap", type=float, default=1.0, help="least distance between obstacle surfaces, m")
    gen.add_argument("--t-max", type=float, help="simulated time, s (default: the base's)")
    gen.add_argument("--base", help="scenario whose limits, planner, simulation and filter sections to use (default: the paper's)")
    gen.add_argument("--name", help="scenario name (default from the parameters)")

    from safeform.workflows.variants import DEFAULT_VARIANTS, VARIANTS  # data only: --help stays light

    variants_help = "comma-separated variants (default all): " + ", ".join(VARIANTS)
    cmp_ = sub.add_parser("compare", help="fly several variants of one scenario and compare them side by side")
    cmp_.add_argument("scenario", help="scenario YAML file")
    cmp_.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=variants_help)
    cmp_.add_argument("--planner", choices=_Names(PLANNERS), help=_PLANNER_SELECT_HELP)
    cmp_.add_argument("--out", help="comparison folder (default runs/<scenario name>-compare/)")
    cmp_.add_argument("--t-max", type=float, help="override simulation.t_max, s")
    cmp_.add_argument("--no-figures", action="store_true", help="no per-variant figures (overlays only)")
    cmp_.add_argument("--force", action="store_true", help=_FORCE_HELP)
    cmp_.add_argument("--allow-outside-meshes", action="store_true", help=_MESH_HELP)

    rep = sub.add_parser("reproduce", help="the paper reproduced: variants, the paper's claims, sensitivity, REPORT.md")
    rep.add_argument("scenario", help="scenario YAML file")
    rep.add_argument("--out", help="report folder (default runs/<scenario name>-reproduction/)")
    rep.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=variants_help)
    rep.add_argument("--planner", choices=_Names(PLANNERS), help=_PLANNER_SELECT_HELP)
    rep.add_argument("--t-max", type=float, help="override simulation.t_max, s")
    rep.add_argument("--taus", help="comma-separated delays for the tau study, s (default: fractions of the delay bound validate checks, up to 10x)")
    rep.add_argument("--gammas", help="comma-separated gains for the gamma study (default 0.5,1,2,4,8)")
    rep.add_argument("--sensitivity-variants", default=",".join(("paper-literal", "paper")),
                     help="variants the studies fly (default paper-literal,paper); empty for none")
    rep.add_argument("--braking-fractions", help="comma-separated filter.braking_fraction values flown with paper-qp "
                     "(default 0.3,0.5,0.8,1); empty for none")
    rep.add_argument("--tradeoff-eps-f", help="comma-separated formation tubes eps_f (m) flown with the optimal variant "
                     "for tradeoff_eps_f.png (default 0.015,0.03,0.045,0.08,0.15 when optimal is among the variants; "
                     "'none' skips it)")
    rep.add_argument("--no-figures", action="store_true", help="no per-variant figures (overlays only)")
    rep.add_argument("--force", action="store_true", help=_FORCE_HELP)
    rep.add_argument("--allow-outside-meshes", action="store_true", help=_MESH_HELP)

    fly = sub.add_parser("fly", help="fly a run's plan on rotorpy's rigid-body quadrotor and audit the flight "
                                     "(needs the 'flight' extra)")
    fly.add_argument("run_dir", help="run folder of 'safeform plan' (record_every 1)")
    fly.add_argument("--vehicle", choices=["crazyflie", "hummingbird"], default="crazyflie")
    fly.add_argument("--out", help="fly folder (default RUN_DIR/fly-<vehicle>/)")
    fly.add_argument("--delay", type=float, help="how late the controller receives the reference, s "
                                                 "(default the scenario's planner.tau)")
    fly.add_argument("--force", action="store_true", help=_FORCE_HELP)

    sw = sub.add_parser("sweep", help="run a campaign of simulations on dask.distributed and tabulate it")
    sw.add_argument("sweep", help="sweep YAML file (see scenarios/sweeps/)")
    sw.add_argument("--out", help="campaign folder (default sweeps/<sweep name>/); rerunning resumes")
    sw.add_argument("--scheduler", help="address of an existing dask scheduler, e.g. tcp://host:8786")
    sw.add_argument("--workers", type=int, default=2, help="local worker processes (default 2; ignored with --scheduler)")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.add_argument("--retry-errors", action="store_true",
                    help="run again the runs recorded with status 'error' (otherwise every recorded run counts as done)")
    sw.add_argument("--summarize", action="store_true",
                    help="fly nothing: rewrite the table, summary and plots from the runs already recorded in --out "
                         "(e.g. after editing the sweep's targets)")
    sw.add_argument("--scenario", type=int, metavar="INDEX",
                    help="fly nothing: write the scenario file of run INDEX (its index in results.csv) to -o, "
                         "for 'safeform plan'")
    sw.add_argument("-o", dest="scenario_out", metavar="FILE", help="with --scenario: the scenario file to write")
    sw.add_argument("--force", action="store_true", help="with --scenario: replace an existing FILE")
    return p


def _fixed(x, decimals: int, unit: str, none: str = "n/a") -> str:
    """``x`` with a fixed number of decimals and its unit, so that a column's digits line up."""
    if x is None:
        return none
    x = float(x)
    if not math.isfinite(x):
        return f"{x} {unit}".strip()
    return f"{x:.{decimals}f} {unit}".strip()


def _axis_limit(values, decimals: int, unit: str) -> str:
    """One per-axis limit (all axes equal) or the three of them, e.g. ``3.00 m/s`` / ``(3, 3, 1) m/s``."""
    vals = [float(v) for v in values]
    if len(set(vals)) == 1:
        return _fixed(vals[0], decimals, unit)
    return "(" + ", ".join(f"{v:g}" for v in vals) + f") {unit}"


#: Verdict cells of the summary table: a symbol and a word, in colour (the word alone
#: carries it without colour).
_OK, _FAIL, _NOTE = "[green]\u2713 ok[/green]", "[bold red]\u2717 FAIL[/bold red]", "[yellow]! note[/yellow]"


def _verdict(audit, name: str) -> str:
    """The verdict cell of the audit's class ``name`` ('' when the audit has no such class)."""
    try:
        return _OK if audit.constraint(name).ok else _FAIL
    except KeyError:
        return ""


def result_line(audit) -> str:
    """The one-line verdict, e.g. ``FAILED: obstacle_clearance (F3 in O6 at 6.42 s), communication_range
    (F1-F2 at 3.10 s)``: each violated hard class with who and when it was first violated."""
    if audit.passed:
        return "PASSED: no hard limit violated"
    parts = []
    for c in audit.constraints:
        if not c.hard or c.ok:
            continue
        fv = c.first_violation or {}
        who = "-".join(fv.get("agents") or c.worst_agents or [])
        obstacle = fv.get("obstacle") or c.worst_obstacle
        when = c.first_violation_time
        if when is None:
            when = c.worst_time
        where = " ".join(x for x in (who, f"in {obstacle}" if obstacle else "",
                                     f"at {when:.2f} s" if when is not None else "") if x)
        parts.append(f"{c.name} ({where})" if where else c.name)
    if not parts:  # the classes hold but the record is inconsistent or a violation is proven between rows
        if not audit.consistency.get("ok", True):
            parts.append("record_consistency")
        if audit.coverage.get("proven_violations"):
            parts.append("between_rows")
    return "FAILED: " + ", ".join(parts)


def _sphere_limit(sc) -> str | None:
    """The centre-distance limit ``R_O + R_S`` of the scenario's spheres, with its value(s); None without spheres."""
    radii = sorted({float(o.radius) for o in sc.obstacles if getattr(o, "type", "") == "sphere"})
    if not radii:
        return None
    R_S = float(sc.limits.R_S)
    if len(radii) == 1:
        return f"> R_O + R_S = {radii[0] + R_S:.3f} m"
    return f"> R_O + R_S = {radii[0] + R_S:.3f}-{radii[-1] + R_S:.3f} m"


def summary_table(sc, summary, bounds, result, audit):
    """The table ``safeform plan`` prints: quantity, measured, bound or limit with its value, verdict.

    Times in s with 2 decimals, distances in m with 3, speeds and accelerations with 2.
    The verdict of a limit row is its audit class's (``ok`` / ``FAIL``); rows that do not
    apply are left out: the centre distance without sphere obstacles, the uncertified
    steps for a filter that certifies nothing (``clamp``, ``none``).
    """
    from rich.table import Table

    lim = sc.limits
    t = Table(title=f"{sc.name}: planner {sc.planner.kind}, filter {result.trajectory.filter}, seed {sc.planner.seed}")
    t.add_column("quantity")
    t.add_column("measured", justify="right")
    t.add_column("bound / limit")
    t.add_column("verdict")
    t.add_row("formation assembled (max e_i <= 0.05 m for 0.5 s)", _fixed(summary.assembly_time, 2, "s", "never"),
              f">= {bounds.assembly_leader_steady:.2f} s (leader steady), "
              f">= {bounds.assembly_leader_cooperating:.2f} s (leader cooperating)", "")
    t.add_row("leader arrival (within goal tolerance)", _fixed(summary.arrival_time, 2, "s", "never"),
              f">= {bounds.arrival_pass:.2f} s (passing)", "")
    t.add_row("leader settled (within the tolerance at <= 0.1 m/s per axis)",
              _fixed(summary.settled_time, 2, "s", "never"), f">= {bounds.arrival_stop:.2f} s (stopping)", "")
    centre = _sphere_limit(sc)
    if centre is not None and summary.min_obstacle_centre_distance is not None:
        t.add_row("min QUAV-sphere centre distance", _fixed(summary.min_obstacle_centre_distance, 3, "m"), centre,
                  _verdict(audit, "obstacle_clearance"))
    if sc.obstacles:
        t.add_row("min obstacle clearance (distance to the surface - R_S)",
                  _fixed(summary.min_obstacle_clearance, 3, "m"), "> 0 m", _verdict(audit, "obstacle_clearance"))
    if sc.n > 1:
        t.add_row("min pair distance", _fixed(summary.min_pair_distance, 3, "m"),
                  f">= 2 R_S = {2 * lim.R_S:.3f} m", _verdict(audit, "pair_separation"))
        import numpy as np

        every = bool(np.asarray(sc.range_pair_mask)[~np.eye(sc.n, dtype=bool)].all())
        if every:
            t.add_row("max pair distance", _fixed(summary.max_pair_distance, 3, "m"),
                      f"<= R_C = {lim.R_C:.3f} m", _verdict(audit, "communication_range"))
        else:  # R_C binds the communication links only: the largest of any pair is no limit
            t.add_row("max pair distance, communication links (all pairs)",
                      f"{_fixed(summary.max_range_pair_distance, 3, 'm', 'n/a')} "
                      f"({_fixed(summary.max_pair_distance, 3, 'm')})",
                      f"<= R_C = {lim.R_C:.3f} m (links)", _verdict(audit, "communication_range"))
    t.add_row("peak speed per axis", _fixed(summary.peak_axis_speed, 2, "m/s"),
              f"<= v_max = {_axis_limit(lim.v_max, 2, 'm/s')}", _verdict(audit, "velocity"))
    t.add_row("peak acceleration per axis", _fixed(summary.peak_axis_acceleration, 2, "m/s^2"),
              f"<= a_max = {_axis_limit(lim.a_max, 2, 'm/s^2')}", _verdict(audit, "acceleration"))
    if audit.filter_record.get("certifies", True):
        n_unc = summary.uncertified_steps
        t.add_row("steps the filter could not certify", str(n_unc), "0 (a note, not a hard limit)",
                  _OK if n_unc == 0 else _NOTE)
    from safeform.api import deadlock_line

    held = deadlock_line(result.filter_info)
    if held is not None:  # a filter that tracks deadlock (qp-distributed): reported, not hidden
        t.add_row("agents held still by the filter (deadlock)", held, "0 (a note, not a hard limit)",
                  _OK if held == "0" else _NOTE)
    t.add_row("real-time factor (simulated s per wall s)", f"{result.real_time_factor:.2f}", "", "")
    return t


def _print_summary(console, sc, summary, bounds, result, audit) -> None:
    console.print(summary_table(sc, summary, bounds, result, audit))


def _print_delay_warning(sc) -> None:
    """The one-line delay warning of ``world.validate.delay_warning``, on stderr, if any."""
    from safeform.world.validate import delay_warning

    line = delay_warning(sc)
    if line:
        print(line, file=sys.stderr)


class _PlanProgress:
    """The progress line of ``safeform plan``: the stage (planning, flying, auditing, writing
    figures), the simulated time against the run's end (``t_max``, or "arrived at" once the
    loop stops early) and, from the audit on, the hard limits found violated. Neutral
    colours; red is kept for violations."""

    def __init__(self, console, sc):
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.sc = sc
        self.bar = Progress(SpinnerColumn(style="cyan"), TextColumn("[bold]{task.fields[stage]:<16}"),
                            BarColumn(complete_style="cyan", finished_style="cyan", pulse_style="grey50"),
                            TextColumn("{task.fields[detail]}"), TimeElapsedColumn(),
                            console=console, transient=True)
        self.task = self.bar.add_task(sc.name, total=None, stage="planning", detail=f"{sc.name} ({sc.filter.kind})")
        self.t = 0.0

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def stage(self, name: str) -> None:
        """Enter the stage ``name`` (``flying``, ``auditing``, ``writing figures``, ...)."""
        t_max = self.sc.simulation.t_max
        if name == "flying":  # the planner and filter load first; the bar starts at the loop's first step
            self.bar.update(self.task, stage="planning", detail="loading the planner and the filter")
        elif name == "auditing":
            ended = "arrived, stopped" if self.t < t_max - 1e-9 else "ran to t_max"
            self.bar.update(self.task, stage="auditing", total=self.t or 1.0, completed=self.t or 1.0,
                            detail=f"{ended} at {self.t:.2f} s; checking every sample")
        else:
            self.bar.update(self.task, stage=name, total=None, completed=0)

    def flown(self, t: float, t_max: float) -> None:
        """The loop's progress callback: simulated time ``t`` of ``t_max`` (s)."""
        self.t = t
        self.bar.update(self.task, stage="flying", total=t_max, completed=t, detail=f"t = {t:.2f} of {t_max:g} s")

    def audited(self, audit) -> None:
        """Show the audit's verdict so far (the hard classes violated), for the stages after it."""
        bad = audit.hard_violations
        self.found = "[red]" + f"{len(bad)} violated: " + ", ".join(bad) + "[/red]" if bad else "no violation"
        self.bar.update(self.task, detail=f"audit: {self.found}")


def cmd_plan(args) -> int:
    """``safeform plan``: the whole pipeline on one scenario: :func:`safeform.api.plan`, then the run
    folder, staged before flying so that an unwritable ``--out`` fails first (as ``PlanResult.save``).

    The figures are drawn on two cores (:func:`safeform.present.figure_jobs.figure_workers`)."""
    from rich.console import Console

    from safeform.api import plan, prepare_scenario
    from safeform.sim.runfolder import RunFolder

    console = Console()
    sc = prepare_scenario(args.scenario, planner=args.planner, filter=args.filter, seed=args.seed,
                          allow_outside_meshes=args.allow_outside_meshes)
    _print_delay_warning(sc)
    out = Path(args.out) if args.out else Path("runs") / sc.name
    staging = RunFolder(out, force=args.force)  # fail on an unwritable or foreign --out before flying, not after

    from safeform.present.figure_jobs import FigureWorkers, figure_workers

    parallel = not args.no_artifacts and figure_workers() > 1
    with staging as folder, (FigureWorkers(folder.path) if parallel else contextlib.nullcontext()) as worker:
        # the two figure children were forked before the flight (and before the progress
        # bar's thread): they import matplotlib on the other core while the loop runs, and
        # draw the figures once the summary has measured the trajectory, while this
        # process audits and writes the playback page
        def measured(traj, scenario) -> None:
            if worker is not None and traj.T:
                worker.submit(traj, scenario)

        if args.quiet:
            res = plan(sc, source=args.scenario, on_measured=measured)
            res.write_into(folder.path, str(out), artifacts=not args.no_artifacts, figures=worker)
        else:
            with _PlanProgress(console, sc) as bar:
                res = plan(sc, source=args.scenario, progress=bar.flown, on_stage=bar.stage, on_measured=measured)
                bar.audited(res.audit)
                bar.stage("writing run folder" if args.no_artifacts else "writing figures")
                res.write_into(folder.path, str(out), artifacts=not args.no_artifacts, figures=worker)
    _print_summary(console, res.scenario, res.summary, res.bounds, res.result, res.audit)
    if res.result.planner_fallback:
        console.print(f"[bold red]planner {res.scenario.planner.kind} fell back to the paper planner:[/bold red] "
                      f"{res.result.planner_fallback}")
    if res.diverged_at is not None:
        console.print(f"[red]the state diverged (NaN, infinity or beyond 1e100) at t = {res.diverged_at:g} s[/red]")
    line = result_line(res.audit)
    console.print(f"[bold green]{line}[/bold green]" if res.audit.passed else f"[bold red]{line}[/bold red]",
                  highlight=False, soft_wrap=True)
    console.print(f"audit: {out}/audit.md", highlight=False)
    console.print(f"run folder: {out}", highlight=False)
    return EXIT_OK if res.audit.passed else EXIT_VIOLATION


def cmd_validate(args) -> int:
    """``safeform validate``: schema and semantic checks only."""
    from safeform.world.scenario import load_scenario

    from safeform.world.validate import delay_bound

    sc = load_scenario(args.scenario, allow_outside_meshes=args.allow_outside_meshes)
    b = delay_bound(sc)
    relation = "<" if sc.planner.tau < b.value else ">="
    print(f"{args.scenario}: ok ({sc.name}: {sc.n} agents, {len(sc.obstacles)} obstacles, "
          f"tau = {sc.planner.tau:g} s {relation} {b.formula} = {b.value:.4g} s of {b.protocol})")
    _print_delay_warning(sc)
    return EXIT_OK


def cmd_audit(args) -> int:
    """``safeform audit``: judge a run folder from its files alone."""
    from safeform.analysis import audit

    report = audit.audit_run(args.run_dir, allow_outside_meshes=args.allow_outside_meshes)
    audit.write_audit(report, args.run_dir)
    print(report.to_markdown())
    return EXIT_OK if report.passed else EXIT_VIOLATION


def cmd_play(args) -> int:
    """``safeform play``: a live meshcat viewer on loopback until Ctrl-C (or SIGTERM)."""
    import signal
    import threading
    import time

    from safeform.present.playback import serve_playback

    def _term(signum, frame):
        raise KeyboardInterrupt

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _term) if main_thread else None
    try:
        server = serve_playback(args.run_dir, port=args.port, open_browser=args.open,
                                allow_outside_meshes=args.allow_outside_meshes)
        print(f"meshcat viewer at {server.url} (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            server.close()
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return EXIT_OK


def cmd_bench(args) -> int:
    """``safeform bench``: the benchmarks, written to reports/bench.md and bench.json."""
    from safeform.errors import UsageError
    from safeform.workflows.bench import SECTIONS, run_benchmarks, run_scaling_only

    if getattr(args, "scaling", False):
        if args.only is not None:
            raise UsageError("--only and --scaling: give one (--scaling is --only d with its own options)")
        path = run_scaling_only(Path(args.out), quick=args.quick, keep_memory=args.keep_memory)
    else:
        if args.only is not None and (args.no_scaling or not args.only.replace(",", "").strip()
                                      or not set(args.only.replace(",", "")) <= set(SECTIONS)):
            raise UsageError(f"--only: one or more letters of {SECTIONS!r} (e.g. fg), without --no-scaling; "
                             f"got {args.only!r}")
        path = run_benchmarks(Path(args.out), quick=args.quick, scaling=not args.no_scaling, only=args.only)
    print(f"wrote {path}")
    return EXIT_OK


def cmd_export(args) -> int:
    """``safeform export``: the run as flight-stack files, read back and measured (export.json);
    exit 1 when the audit of the exported polynomials finds a violation."""
    from safeform.flight.export import export

    res = export(args.run_dir, args.format, args.out)
    for name, agent in res.manifest.get("readback", {}).get("agents", {}).items():
        err = agent.get("max_error", agent.get("max_position_error_m"))
        extra = f", {agent['pieces']} pieces" if "pieces" in agent else f", {agent['rate_hz']:.4g} Hz"
        print(f"{name}: max {err * 1000:.3g} mm from the record{extra}")
    audit = res.manifest.get("audit_of_sampled_polynomials")
    if audit is not None:
        print("audit of the sampled polynomials: " + ("passed" if audit["passed"] else f"violations {audit['violations']}"))
    if "warning" in res.manifest:
        print(f"warning: {res.manifest['warning']}", file=sys.stderr)
    print(f"wrote {res.out}: {', '.join(res.files)}")
    return EXIT_OK if res.audit_passed else EXIT_VIOLATION


COMMANDS = {"plan": cmd_plan, "validate": cmd_validate, "audit": cmd_audit, "play": cmd_play, "bench": cmd_bench,
            "export": cmd_export}


def cmd_generate(args) -> int:
    """``safeform generate``: a random world and formation, written as a scenario file.

    The file is validated before it is written (atomically) and loaded back after.
    """
    import yaml

    from safeform.world.generate import GenerateParams, generate_scenario, scenario_yaml_text
    from safeform.world.scenario import load_scenario, scenario_from_dict
    from safeform.sim.trajectory import atomic_write_text

    out = Path(args.out)
    if out.is_dir():
        from safeform.errors import UsageError

        raise UsageError(f"{out}: is a folder; -o names the scenario file to write, e.g. {out / 'world.yaml'}")
    base = load_scenario(args.base) if args.base else None
    gp = GenerateParams(kind=args.kind, seed=args.seed, density=args.density, agents=args.agents,
                        formation=args.formation, spacing=args.spacing, length=args.length,
                        yaw_max=args.yaw_max, min_gap=args.min_gap, t_max=args.t_max, name=args.name)
    data = generate_scenario(gp, base)
    text = scenario_yaml_text(data, gp)
    scenario_from_dict(yaml.safe_load(text), args.out)  # what is written is what was checked
    atomic_write_text(args.out, text)
    sc = load_scenario(args.out)
    print(f"wrote {args.out}: {sc.name}: {sc.n} agents ({args.formation}), {len(sc.obstacles)} obstacles, "
          f"range_pairs {sc.limits.range_pairs}, {len(sc.topology.edges)} links")
    return EXIT_OK


def cmd_sweep(args) -> int:
    """``safeform sweep``: a campaign on dask.distributed; exit 0 when every run completed
    (violations are results, not errors: they are in the table and the summary)."""
    from safeform.workflows.sweep import run_sweep_cli

    if args.scenario is not None or args.scenario_out is not None:
        return _sweep_scenario(args)
    return run_sweep_cli(args.sweep, out=args.out, scheduler=args.scheduler, workers=args.workers,
                         quiet=args.quiet, retry_errors=args.retry_errors, summarize_only=args.summarize)


def _sweep_scenario(args) -> int:
    """``safeform sweep SWEEP --scenario INDEX -o FILE``: one run's scenario, to re-fly it."""
    from safeform.errors import UsageError
    from safeform.sim.trajectory import atomic_write_text
    from safeform.workflows.sweep import run_scenario_text

    if args.scenario is None or args.scenario_out is None:
        raise UsageError("--scenario INDEX and -o FILE go together: the run's scenario is written to FILE")
    out = Path(args.scenario_out)
    if out.is_dir():
        raise UsageError(f"{out}: is a folder; -o names the scenario file to write, e.g. {out / 'run.yaml'}")
    if out.exists() and not args.force:
        raise UsageError(f"{out}: exists; give --force to replace it")
    text, run = run_scenario_text(args.sweep, args.scenario)
    atomic_write_text(out, text)
    print(f"wrote {out}: run {run.index} ({run.run_id}) of {args.sweep}; fly it with 'safeform plan {out}'")
    return EXIT_OK


def _floats(text: str | None, flag: str) -> list[float] | None:
    from safeform.errors import UsageError

    if text is None:
        return None
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise UsageError(f"{flag}: every value must be finite")
    return vals


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _load_for_compare(args):
    from safeform.errors import UsageError
    from safeform.world.scenario import load_scenario

    sc = load_scenario(args.scenario, allow_outside_meshes=args.allow_outside_meshes)
    if args.t_max is not None:
        if not (math.isfinite(args.t_max) and args.t_max > 0):
            raise UsageError("--t-max: must be a positive number of seconds")
        sc = sc.with_overrides(simulation={"t_max": args.t_max})
    return sc


def _selected_variants(args):
    from safeform.workflows.variants import get_variants, variants_for_planner

    variants = get_variants(_names(args.variants))
    return variants if args.planner is None else variants_for_planner(variants, args.planner)


def cmd_compare(args) -> int:
    """``safeform compare``: the variants of one scenario, side by side."""
    from rich.console import Console

    from safeform.workflows.compare import compare
    from safeform.workflows.reproduction import write_comparison
    from safeform.sim.runfolder import RunFolder

    console = Console(stderr=True)
    sc = _load_for_compare(args)
    variants = _selected_variants(args)
    out = Path(args.out) if args.out else Path("runs") / f"{sc.name}-compare"
    staging = RunFolder(out, force=args.force)  # fail on an unwritable or foreign --out before flying, not after
    with staging as folder:
        comp = compare(sc, variants, on_start=lambda v: console.print(f"[bold]{v.name}[/bold]: {v.description}"))
        write_comparison(comp, folder.path, per_run_figures=not args.no_figures)
    print((out / "compare.md").read_text())
    return EXIT_OK


def _tradeoff_values(text: str | None, variants) -> list[float]:
    """``--tradeoff-eps-f``: the eps_f values (m) of the trade-off study; by default
    ``EPS_F_VALUES`` when the optimal variant flies, none otherwise; ``none``: none."""
    from safeform.errors import UsageError
    from safeform.workflows.tradeoff import EPS_F_VALUES

    if text is None:
        return list(EPS_F_VALUES) if any(v.name == "optimal" for v in variants) else []
    if text.strip().lower() == "none":
        return []
    vals = _floats(text, "--tradeoff-eps-f") or []
    if not all(x > 0 for x in vals):
        raise UsageError("--tradeoff-eps-f: every eps_f must be > 0 m")
    return vals


def cmd_reproduce(args) -> int:
    """``safeform reproduce``: REPORT.md with the paper's claims, every variant and the studies."""
    from rich.console import Console

    from safeform.workflows.compare import get_variants
    from safeform.workflows.reproduction import BRAKING_FRACTIONS, GAMMA_VALUES, reproduce, tau_values, write_reproduction
    from safeform.sim.runfolder import RunFolder

    console = Console(stderr=True)
    sc = _load_for_compare(args)
    variants = _selected_variants(args)
    sens = get_variants(_names(args.sensitivity_variants))
    taus = _floats(args.taus, "--taus")
    gammas = _floats(args.gammas, "--gammas")
    taus = tau_values(sc) if taus is None else taus
    gammas = list(GAMMA_VALUES) if gammas is None else gammas
    braking = _floats(args.braking_fractions, "--braking-fractions")
    braking = list(BRAKING_FRACTIONS) if braking is None else braking
    tradeoff = _tradeoff_values(args.tradeoff_eps_f, variants)
    out = Path(args.out) if args.out else Path("runs") / f"{sc.name}-reproduction"  # never over the committed reports/
    command = "safeform " + " ".join(shlex.quote(a) for a in args.argv)
    staging = RunFolder(out, force=args.force)  # fail on an unwritable or foreign --out before flying, not after
    with staging as folder:
        rep = reproduce(sc, variants, taus, gammas, sens, braking, say=lambda s: console.print(s), tradeoff_eps_f=tradeoff)
        write_reproduction(rep, folder.path, command, per_run_figures=not args.no_figures)
    held = sum(1 for v in rep.verdicts if v.holds)
    console.print(f"{held} of {len(rep.verdicts)} paper claims hold; report: {out}/REPORT.md")
    return EXIT_OK


def cmd_fly(args) -> int:
    """``safeform fly``: the plan flown on rotorpy, judged, written to the fly folder; exit 1 when
    the flight breaks a physical limit, leaves the arena, or a vehicle could not follow."""
    from safeform.flight.run import default_out, fly_run, load_run, write_fly
    from safeform.present.flight_plots import write_flown_vs_plan
    from safeform.sim.runfolder import RunFolder

    traj, sc = load_run(args.run_dir)  # bad input fails here, before anything is written
    out = Path(args.out) if args.out else default_out(args.run_dir, args.vehicle)
    with RunFolder(out, force=args.force) as folder:  # a foreign --out is refused before flying
        res = fly_run(args.run_dir, args.vehicle, delay=args.delay, traj=traj, scenario=sc,
                      progress=lambda k, n: print(f"flown {k} of {n} vehicles", file=sys.stderr))
        write_fly(res, folder.path, str(out))
        write_flown_vs_plan(res, folder.path)
    print((out / "fly.md").read_text(encoding="utf-8"))
    print(f"fly folder: {out}")
    return EXIT_OK if res.passed else EXIT_VIOLATION


COMMANDS["fly"] = cmd_fly
COMMANDS["compare"] = cmd_compare
COMMANDS["reproduce"] = cmd_reproduce
COMMANDS["generate"] = cmd_generate
COMMANDS["sweep"] = cmd_sweep


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``safeform`` console script; returns the exit code."""
    words = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parser().parse_args(words)
        args.argv = words
        return COMMANDS[args.command](args)
    except SafeformError as exc:  # scenario, run folder or usage: one line, exit 2
        print(f"safeform: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:  # a file or folder that cannot be read or written
        where = exc.filename or "output"
        print(f"safeform: error: {where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("safeform: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - anything else is a bug: exit 3, never a traceback on screen
        log = _save_traceback(exc, words)
        where = f"traceback saved to {log}" if log else "the traceback could not be saved"
        text = str(exc).strip().splitlines()
        print(f"safeform: internal error: {type(exc).__name__}: {text[0] if text else ''}; {where}", file=sys.stderr)
        return EXIT_INTERNAL


def crash_log_dirs() -> list[Path]:
    """Folders tried, in order, for the traceback of an internal error: ``$XDG_STATE_HOME/safeform``
    (default ``~/.local/state/safeform``), then ``<temp dir>/safeform-<user id>``. Never a run folder."""
    import os
    import tempfile

    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return [Path(state) / "safeform", Path(tempfile.gettempdir()) / f"safeform-{uid}"]


def _save_traceback(exc: BaseException, argv: list[str]) -> Path | None:
    """Write ``exc``'s traceback to a new file in the first writable :func:`crash_log_dirs`; its path."""
    import os
    import tempfile
    import time
    import traceback

    from safeform import __version__

    stamp = time.strftime("%Y%m%d-%H%M%S")
    text = (f"safeform {__version__} internal error, {time.strftime('%Y-%m-%d %H:%M:%S %z')}\n"
            f"command: safeform {' '.join(shlex.quote(a) for a in argv)}\n"
            f"working directory: {os.getcwd()}\n\n" + "".join(traceback.format_exception(exc)))
    for folder in crash_log_dirs():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=f"crash-{stamp}-", suffix=".log", dir=folder)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            return Path(name)
        except OSError:
            continue
    return None


def _entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    _entry()
