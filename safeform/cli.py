"""The ``safeform`` command line.

    safeform plan FILE [--out DIR] [--filter qp|clamp|none] [--seed N]
    safeform validate FILE
    safeform audit RUN_DIR
    safeform play RUN_DIR [--port P]
    safeform bench [--out DIR] [--quick]

Exit codes: 0 clean, 1 the audit found a violation of a hard limit, 2 bad input or usage.
Every error meant for the user is one line naming the file and the field; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .exceptions import SafeformError

EXIT_OK, EXIT_VIOLATION, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own exit code 2, our wording
        self.print_usage(sys.stderr)
        print(f"safeform: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="safeform", description="Formation planning with a certified safety filter.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    plan = sub.add_parser("plan", help="plan, filter, simulate, audit and record a scenario")
    plan.add_argument("scenario", help="scenario YAML file")
    plan.add_argument("--out", help="run folder (default runs/<scenario name>/)")
    plan.add_argument("--filter", choices=["qp", "clamp", "none"], help="override the scenario's filter")
    plan.add_argument("--seed", type=int, help="override planner.seed")
    plan.add_argument("--quiet", action="store_true", help="no progress bar")
    plan.add_argument("--no-artifacts", action="store_true", help="write trajectory, scenario and audit only (no figures, report or playback)")

    val = sub.add_parser("validate", help="check a scenario file without running it")
    val.add_argument("scenario")

    aud = sub.add_parser("audit", help="audit a run folder (exit 1 on a violation)")
    aud.add_argument("run_dir")

    play = sub.add_parser("play", help="replay a run in a live meshcat viewer on 127.0.0.1")
    play.add_argument("run_dir")
    play.add_argument("--port", type=int, default=None)
    play.add_argument("--open", action="store_true", help="open a browser")

    bench = sub.add_parser("bench", help="run the benchmarks and write reports/bench.md")
    bench.add_argument("--out", default="reports", help="folder for bench.md and bench.json")
    bench.add_argument("--quick", action="store_true", help="fewer steps (a smoke run, not for the record)")
    return p


def _fmt(x, unit: str = "", digits: int = 3, none: str = "never") -> str:
    if x is None:
        return none
    return f"{x:.{digits}g} {unit}".strip()


def _print_summary(console, sc, summary, bounds, result) -> None:
    from rich.table import Table

    lim = sc.limits
    t = Table(title=f"{sc.name}: filter {result.trajectory.filter}, seed {sc.planner.seed}")
    t.add_column("quantity")
    t.add_column("measured", justify="right")
    t.add_column("bound / limit", justify="right")
    t.add_row("formation assembled (max e_i <= 0.05 m for 0.5 s)", _fmt(summary.assembly_time, "s"),
              f">= {bounds.assembly_leader_steady:.2f} s (leader steady), >= {bounds.assembly_leader_cooperating:.2f} s (leader cooperating)")
    t.add_row("leader arrival (within goal tolerance)", _fmt(summary.arrival_time, "s"),
              f">= {bounds.arrival_pass:.2f} s (passing), >= {bounds.arrival_stop:.2f} s (stopping)")
    t.add_row("min QUAV-obstacle centre distance", _fmt(summary.min_obstacle_centre_distance, "m", 6, "n/a"),
              "> R_O + R_S")
    t.add_row("min obstacle clearance (centre distance - R_O - R_S)", _fmt(summary.min_obstacle_clearance, "m", none="n/a"), "> 0")
    t.add_row("min pair distance", _fmt(summary.min_pair_distance, "m", 6, "n/a"), f">= 2 R_S = {2 * lim.R_S:g} m")
    t.add_row("max pair distance", _fmt(summary.max_pair_distance, "m", 6, "n/a"), f"<= R_C = {lim.R_C:g} m")
    t.add_row("peak speed per axis", _fmt(summary.peak_axis_speed, "m/s"), f"<= {max(lim.v_max):g} m/s")
    t.add_row("peak acceleration per axis", _fmt(summary.peak_axis_acceleration, "m/s^2"), f"<= {max(lim.a_max):g} m/s^2")
    t.add_row("steps the filter could not certify", str(summary.uncertified_steps), "0")
    t.add_row("real-time factor", f"{result.real_time_factor:.2f}", "")
    console.print(t)


def cmd_plan(args) -> int:
    """``safeform plan``: the whole pipeline on one scenario."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from .bounds import lower_bounds
    from .metrics import summarize
    from .runfolder import RunFolder, write_core
    from .scenario import load_scenario
    from .simulation import simulate

    console = Console()
    sc = load_scenario(args.scenario)
    overrides: dict = {}
    if args.filter:
        overrides["filter"] = {"kind": args.filter}
    if args.seed is not None:
        overrides["planner"] = {"seed": args.seed}
    if overrides:
        sc = sc.with_overrides(**overrides)
    out = Path(args.out) if args.out else Path("runs") / sc.name

    if args.quiet:
        result = simulate(sc)
    else:
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("t = {task.completed:.2f} s"),
                      TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task(f"{sc.name} ({sc.filter.kind})", total=sc.simulation.t_max)
            result = simulate(sc, progress=lambda t, tmax: bar.update(task, completed=t))

    summary = summarize(result.trajectory, sc)
    bounds = lower_bounds(sc)
    record = {"scenario": sc.name, "filter": sc.filter.kind, "seed": sc.planner.seed,
              "summary": summary.to_dict(), "lower_bounds": bounds.to_dict(),
              "real_time_factor": result.real_time_factor, "wall_time": result.wall_time}
    with RunFolder(out) as folder:
        write_core(folder.path, result, record, args.scenario)
        report = _audit_and_artifacts(folder.path, str(out), result, summary, bounds, with_artifacts=not args.no_artifacts)
    _print_summary(console, sc, summary, bounds, result)
    verdict = "[green]audit passed[/green]" if report.passed else "[red]audit found violations[/red]"
    console.print(f"{verdict}: {out}/audit.md")
    console.print(f"run folder: {out}")
    return EXIT_OK if report.passed else EXIT_VIOLATION


def _audit_and_artifacts(folder: Path, name: str, result, summary, bounds, with_artifacts: bool):
    """Audit the run and write audit, figures, report and playback into ``folder``.

    ``name`` is the run folder's final path, which the reports show.
    """
    from . import audit

    report = audit.audit_trajectory(result.trajectory, result.scenario, name)
    audit.write_audit(report, folder)
    if with_artifacts:
        from .figures import write_figures
        from .playback import write_playback_html
        from .report import write_report_html

        figs = write_figures(result.trajectory, result.scenario, folder)
        table = {
            "scenario": result.scenario.name,
            "filter": result.trajectory.filter,
            "formation assembled (s)": summary.assembly_time,
            "leader arrival (s)": summary.arrival_time,
            "assembly lower bound, leader steady (s)": round(bounds.assembly_leader_steady, 3),
            "assembly lower bound, leader cooperating (s)": round(bounds.assembly_leader_cooperating, 3),
            "arrival lower bound, passing / stopping (s)": f"{bounds.arrival_pass:.2f} / {bounds.arrival_stop:.2f}",
            "min QUAV-obstacle centre distance (m)": summary.min_obstacle_centre_distance,
            "min obstacle clearance, centre distance - R_O - R_S (m)": summary.min_obstacle_clearance,
            "min / max pair distance (m)": f"{summary.min_pair_distance:.3f} / {summary.max_pair_distance:.3f}" if summary.min_pair_distance is not None else "n/a",
            "peak speed per axis (m/s)": summary.peak_axis_speed,
            "peak acceleration per axis (m/s^2)": summary.peak_axis_acceleration,
            "real-time factor": round(result.real_time_factor, 2),
        }
        write_report_html(folder, table, report.to_json(), figs, title=f"safeform run report: {Path(name).name}")
        write_playback_html(result.trajectory, result.scenario, folder / "playback.html")
    return report


def cmd_validate(args) -> int:
    """``safeform validate``: schema and semantic checks only."""
    from .scenario import load_scenario

    sc = load_scenario(args.scenario)
    print(f"{args.scenario}: ok ({sc.name}: {sc.n} agents, {len(sc.obstacles)} obstacles, "
          f"tau = {sc.planner.tau:g} s < pi/(2 lambda_n) = {sc.tau_bound:.4g} s)")
    return EXIT_OK


def cmd_audit(args) -> int:
    """``safeform audit``: judge a run folder from its files alone."""
    from . import audit

    report = audit.audit_run(args.run_dir)
    audit.write_audit(report, args.run_dir)
    print(report.to_markdown())
    return EXIT_OK if report.passed else EXIT_VIOLATION


def cmd_play(args) -> int:
    """``safeform play``: a live meshcat viewer on loopback until Ctrl-C."""
    import time

    from .playback import serve_playback

    server = serve_playback(args.run_dir, port=args.port, open_browser=args.open)
    print(f"meshcat viewer at {server.url} (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return EXIT_OK


def cmd_bench(args) -> int:
    """``safeform bench``: the benchmarks, written to reports/bench.md and bench.json."""
    from .bench import run_benchmarks

    path = run_benchmarks(Path(args.out), quick=args.quick)
    print(f"wrote {path}")
    return EXIT_OK


COMMANDS = {"plan": cmd_plan, "validate": cmd_validate, "audit": cmd_audit, "play": cmd_play, "bench": cmd_bench}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``safeform`` console script; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except SafeformError as exc:  # scenario, run folder or usage: one line, exit 2
        print(f"safeform: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("safeform: interrupted", file=sys.stderr)
        return 130


def _entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    _entry()
