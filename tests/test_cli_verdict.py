"""What ``safeform plan`` and ``--help`` show: the verdict column, the one-line result, the
bounds with their values, the rows that apply, the exit codes and ``--version``; the audit's
clamp sentence; the figures drawn in a forked child are those drawn in one process; the
written summaries of bench and sweep."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pytest

import safeform
from safeform.cli import main, result_line, summary_table

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"


def _short_scenario(tmp_path: Path, t_max: float) -> Path:
    """eleven_spheres flown for ``t_max`` s only, as a file the CLI can read."""
    text = ELEVEN.read_text()
    assert "  t_max: 25" in text
    path = tmp_path / "eleven_short.yaml"
    path.write_text(text.replace("  t_max: 25", f"  t_max: {t_max:g}", 1))
    return path


def _table_text(res) -> str:
    from rich.console import Console

    console = Console(file=io.StringIO(), width=220, color_system=None)
    console.print(summary_table(res.scenario, res.summary, res.bounds, res.result, res.audit))
    return console.file.getvalue()


def _row(text: str, label: str) -> str:
    lines = [ln for ln in text.splitlines() if label in ln]
    assert len(lines) == 1, (label, text)
    return lines[0]


@pytest.fixture(scope="module")
def clamp_run():
    """eleven_spheres behind the clamp for 2 s: the pair F1-F3 leaves R_C at 1.28 s."""
    return safeform.plan(safeform.prepare_scenario(ELEVEN, filter="clamp").with_overrides(simulation={"t_max": 2.0}))


def test_with_range_pairs_on_the_links_the_table_holds_r_c_against_the_links_only():
    """R_C binds the communication links only (range_pairs: edges): the row compares the
    largest link distance with R_C and shows the largest of all pairs beside it, not as
    a distance that kept R_C."""
    sc = safeform.prepare_scenario(ELEVEN).with_overrides(limits={"range_pairs": "edges"},
                                                          simulation={"t_max": 1.0})
    res = safeform.plan(sc)
    s = res.summary
    assert s.max_range_pair_distance is not None and s.max_range_pair_distance <= s.max_pair_distance
    mask = np.asarray(res.scenario.range_pair_mask)
    iu, ju = np.nonzero(np.triu(mask, 1))
    d = np.linalg.norm(res.trajectory.p[:, iu] - res.trajectory.p[:, ju], axis=2)
    assert s.max_range_pair_distance == pytest.approx(float(d.max()), abs=1e-12)
    row = _row(_table_text(res), "communication links")
    assert f"{s.max_range_pair_distance:.3f} m ({s.max_pair_distance:.3f} m)" in row and "(links)" in row


def test_a_deadlock_the_distributed_filter_saw_reaches_the_table_and_summary_json(tmp_path):
    """head_on_swap behind qp-distributed: F1 stands face to face with the leader for
    ~0.3 s at t = 2.3 s. With deadlock_time 0.2 s that is an episode, and plan reports it
    (table, summary.json, report), not only the filter object; with the default 2 s it
    is not one, and the row says 0."""
    from safeform.api import deadlock_line

    hos = ROOT / "scenarios" / "head_on_swap.yaml"
    sc = safeform.prepare_scenario(hos, filter="qp-distributed").with_overrides(
        filter={"qp-distributed": {"deadlock_time": 0.2}})
    res = safeform.plan(sc)
    eps = res.result.filter_info["deadlocks"]
    assert [e["name"] for e in eps] == ["F1"] and 2.0 < eps[0]["start"] < 2.6
    row = _row(_table_text(res), "held still by the filter")
    assert "1 agent (F1 from" in row and "note" in row
    assert res.record()["filter_info"]["deadlocks"] == eps
    assert "held still by the filter (deadlock)" in res.report_table()
    calm = safeform.plan(safeform.prepare_scenario(hos, filter="qp-distributed"))
    assert deadlock_line(calm.result.filter_info) == "0" and "ok" in _row(_table_text(calm), "held still")
    assert deadlock_line(None) is None and "held still" not in _table_text(res_qp := safeform.plan(
        safeform.prepare_scenario(hos).with_overrides(simulation={"t_max": 0.5})))
    assert res_qp.result.filter_info is None


@pytest.fixture(scope="module")
def qp_run():
    return safeform.plan(safeform.prepare_scenario(ELEVEN).with_overrides(simulation={"t_max": 1.0}))


def test_verdict_column_marks_the_violated_limit_fail_and_the_kept_ones_ok(clamp_run):
    text = _table_text(clamp_run)
    assert "verdict" in text
    assert "FAIL" in _row(text, "max pair distance") and "\u2717" in _row(text, "max pair distance")
    for label in ("min pair distance", "peak speed per axis", "peak acceleration per axis",
                  "min obstacle clearance"):
        assert "\u2713 ok" in _row(text, label), label
    assert not clamp_run.audit.passed and clamp_run.audit.hard_violations == ["communication_range"]
    # every bound carries its number
    assert "<= R_C = 3.500 m" in text and ">= 2 R_S = 0.500 m" in text and "> R_O + R_S = 0.500 m" in text
    assert "<= v_max = 3.00 m/s" in text and "<= a_max = 1.00 m/s^2" in text
    # clamp certifies nothing: no row of uncertified steps
    assert "could not certify" not in text


def test_qp_run_keeps_the_uncertified_row_and_passes(qp_run):
    text = _table_text(qp_run)
    assert "could not certify" in text
    assert "FAIL" not in text
    assert result_line(qp_run.audit) == "PASSED: no hard limit violated"


def test_centre_distance_row_only_with_spheres(qp_run):
    sc = qp_run.scenario.with_overrides(obstacles=[{"type": "box", "center": [10, 10, 5], "size": [1, 1, 1]}])
    res = safeform.plan(sc.with_overrides(simulation={"t_max": 0.2}))
    text = _table_text(res)
    assert "centre distance" not in text and "min obstacle clearance" in text
    assert "centre distance" in _table_text(qp_run)


def test_result_line_names_the_class_who_and_when(clamp_run):
    c = clamp_run.audit.constraint("communication_range")
    who = "-".join(c.first_violation["agents"])
    assert result_line(clamp_run.audit) == f"FAILED: communication_range ({who} at {c.first_violation_time:.2f} s)"


def test_plan_on_a_violating_run_prints_the_one_line_result_and_exits_1(tmp_path, capsys):
    scenario = _short_scenario(tmp_path, 2.0)
    code = main(["plan", str(scenario), "--filter", "clamp", "--no-artifacts", "--quiet", "--out", str(tmp_path / "run")])
    out = capsys.readouterr().out
    assert code == 1
    lines = [ln for ln in out.splitlines() if ln.startswith("FAILED: ")]
    assert len(lines) == 1 and re.fullmatch(r"FAILED: communication_range \(F\d-F\d at 1\.\d\d s\)", lines[0]), out
    md = (tmp_path / "run" / "audit.md").read_text()
    assert "makes no certification claim" in md and "The filter claimed" not in md  # said right, once


def test_help_shows_examples_and_every_exit_code(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "safeform plan scenarios/eleven_spheres.yaml" in out
    block = out[out.index("exit codes:"):]
    for code, words in (("0", "clean"), ("1", "violation"), ("2", "bad input"), ("3", "internal error"),
                        ("130", "interrupted")):
        assert re.search(rf"^\s+{code}\s+.*{words}", block, re.M), code
    assert "--version" in out


def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"safeform {safeform.__version__}"


def test_play_and_audit_arguments_have_help(capsys):
    for cmd in ("play", "audit"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        out = " ".join(capsys.readouterr().out.split())
        assert "run_dir a run folder written by safeform plan" in out, out
    with pytest.raises(SystemExit):
        main(["play", "--help"])
    assert "127.0.0.1" in capsys.readouterr().out


def test_reproduce_defaults_to_runs_not_the_committed_reports(capsys):
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "(default runs/<scenario name>-reproduction/)" in out.replace("- reproduction", "-reproduction")
    assert "reports/" not in out


def test_progress_says_arrived_and_counts_violations(clamp_run):
    from rich.console import Console

    from safeform.cli import _PlanProgress

    sc = clamp_run.scenario
    bar = _PlanProgress(Console(file=io.StringIO(), width=120), sc)
    task = bar.bar.tasks[0]
    assert task.fields["stage"] == "planning"
    bar.flown(0.5, sc.simulation.t_max)
    assert task.fields["stage"] == "flying" and task.total == sc.simulation.t_max
    bar.flown(1.5, sc.simulation.t_max)
    bar.stage("auditing")
    assert task.fields["stage"] == "auditing" and "arrived, stopped at 1.50 s" in task.fields["detail"]
    assert task.total == task.completed  # the bar ends full, sized to the end of the run
    bar.audited(clamp_run.audit)
    assert "1 violated: communication_range" in task.fields["detail"]


@pytest.mark.slow
def test_figures_drawn_in_a_forked_child_are_the_same_files(tmp_path, qp_run):
    from safeform.present.figure_jobs import write_figures_parallel
    from safeform.present.figures import write_figures

    called = []
    par = write_figures_parallel(qp_run.trajectory, qp_run.scenario, tmp_path / "par", also=lambda: called.append(1))
    ser = write_figures(qp_run.trajectory, qp_run.scenario, tmp_path / "ser")
    assert called == [1]
    assert [p.name for p in par] == [p.name for p in ser]
    for a, b in zip(par, ser):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_sweep_summary_explains_arrival_and_uncertified_steps_and_splits_by_density():
    from safeform.workflows.sweep import summarize_rows, summary_markdown

    def row(i, filt, density, arrival, unc, passed):
        return {"run_id": f"r{i}", "status": "ok", "error": "", "filter": filt, "density": density, "t_max": 6.0,
                "arrival_lower_bound": 8.13, "arrival_time": arrival, "assembly_time": None,
                "uncertified_steps": unc, "audit_passed": passed, "wall_time": 1.0, "rtf": 2.0,
                "viol_velocity": 0 if passed else 3}

    rows = [row(0, "qp", 10.0, None, 207, True), row(1, "qp", 20.0, None, 0, True),
            row(2, "none", 10.0, 5.9, 0, False), row(3, "none", 20.0, None, 0, False)]
    md = summary_markdown("t", summarize_rows(rows))
    assert "t_max = 6 s" in md and "8.13 s" in md
    assert "207 control steps in 1 of 2 runs" in md
    assert "## Per density and filter kind" in md
    assert re.search(r"^\| 10\.0 \| qp \|", md, re.M) and re.search(r"^\| 20\.0 \| none \|", md, re.M)
    assert "[times.png](times.png)" in md and "[violation_rate.png](violation_rate.png)" in md


def test_bench_markdown_puts_the_summary_first_and_the_targets_table_once():
    import json

    from safeform.workflows.bench import render_markdown

    data = json.loads((ROOT / "reports" / "bench.json").read_text())
    data["g"] = {"scenario": "eleven_spheres.yaml", "repeats": 3, "median_s": {"no_artifacts": 4.0, "all_artifacts": 5.0},
                 "samples_s": {"no_artifacts": [4.0], "all_artifacts": [5.0]}, "artifacts_over_core": 1.25,
                 "targets": {"artifacts_over_core": {"target": "t", "measured": 1.25, "met": True}}}
    data["targets"]["g.artifacts_over_core"] = data["g"]["targets"]["artifacts_over_core"]
    md = render_markdown(data)
    assert md.count("| target | measured |") == 1
    assert md.index("## In short") < md.index("## Targets") < md.index("## a.")
    assert "5 s with every artefact, 4 s without (1.25x)" in md
    assert "## g. What the artefacts cost" in md


@pytest.mark.slow
def test_a_worker_forked_before_the_flight_draws_the_same_files(tmp_path, qp_run):
    from safeform.present.figure_jobs import FigureWorker
    from safeform.present.figures import write_figures

    ser = write_figures(qp_run.trajectory, qp_run.scenario, tmp_path / "ser")
    (tmp_path / "pre").mkdir()
    with FigureWorker(tmp_path / "pre") as worker:
        assert worker.started
        worker.submit(qp_run.trajectory, qp_run.scenario)
        pre = worker.collect()
    assert [p.name for p in pre] == [p.name for p in ser]
    for a, b in zip(pre, ser):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_a_worker_whose_child_died_draws_here(tmp_path, qp_run):
    import os
    import signal

    from safeform.present.figure_jobs import FigureWorker

    (tmp_path / "w").mkdir()
    with FigureWorker(tmp_path / "w", preload=False) as worker:
        assert worker.started
        os.kill(worker._proc.pid, signal.SIGKILL)
        worker._proc.join()
        worker.submit(qp_run.trajectory, qp_run.scenario, names=["positions.png"])
        paths = worker.collect()
    assert [p.name for p in paths] == ["positions.png"] and paths[0].stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "w").iterdir()) == ["positions.png"]


def test_a_worker_stops_its_child_when_nothing_was_sent(tmp_path):
    from safeform.present.figure_jobs import FigureWorker

    with FigureWorker(tmp_path) as worker:
        proc = worker._proc
    assert proc is not None and not proc.is_alive() and worker._proc is None
    with pytest.raises(RuntimeError, match="before submit"):
        worker.collect()


@pytest.mark.slow
def test_plan_draws_the_figures_in_the_child_and_never_imports_matplotlib_itself(tmp_path):
    """The overlap the bench's section g measures: with two figure workers, `safeform plan`
    forks before the flight, a child writes the playback page, and the parent writes the
    report and the audit without ever importing matplotlib or meshcat; every figure is
    still there."""
    import json
    import subprocess
    import sys

    scenario = _short_scenario(tmp_path, 1.0)
    out = tmp_path / "run"
    code = ("import sys, json\n"
            "from safeform.cli import main\n"
            f"rc = main(['plan', {str(scenario)!r}, '--out', {str(out)!r}, '--quiet'])\n"
            "print('RESULT ' + json.dumps([rc, 'matplotlib' in sys.modules, 'meshcat' in sys.modules]))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False,
                          env={**__import__("os").environ, "SAFEFORM_FIGURE_WORKERS": "2"}, timeout=300)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stdout + proc.stderr
    rc, imported, meshcat = json.loads(line[0][len("RESULT "):])
    assert rc == 0 and imported is False and meshcat is False  # a child wrote the playback page too
    assert (out / "playback.html").stat().st_size > 0
    from safeform.present.common import FIGURE_FILES

    for name in FIGURE_FILES:
        assert (out / name).stat().st_size > 0, name
    assert "flight_3d.png" in (out / "report.html").read_text()


def test_a_worker_ends_by_itself_when_the_parent_closes_its_end(tmp_path):
    from safeform.present.figure_jobs import FigureWorker

    with FigureWorker(tmp_path, preload=False) as worker:
        proc = worker._proc
        worker._conn.close()  # as a parent that dies before submit() would
        worker._conn = None
        proc.join(20)
        assert not proc.is_alive() and proc.exitcode == 0


def _exited(pid: int) -> bool:
    import os

    try:
        with open(f"/proc/{pid}/status") as fh:
            return any(line.startswith("State:") and "Z" in line.split()[1] for line in fh)
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_a_worker_neither_holds_the_staging_lock_nor_outlives_a_killed_parent(tmp_path):
    """plan killed hard mid-flight (SIGKILL, the OOM killer): its figure child must not
    keep the staging folder locked, and must end with it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = ("import sys, time\n"
            "from safeform.sim.runfolder import RunFolder\n"
            "from safeform.present.figure_jobs import FigureWorker\n"
            f"rf = RunFolder({str(tmp_path / 'out')!r})\n"
            "w = FigureWorker(rf.path, preload=False)\n"
            "print(w._proc.pid, rf.lock, flush=True)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child_pid, lock = parent.stdout.readline().split()
        child_pid = int(child_pid)

        def child_holds_the_lock() -> bool:
            fds = os.listdir(f"/proc/{child_pid}/fd")
            return os.path.realpath(lock) in {os.path.realpath(f"/proc/{child_pid}/fd/{fd}") for fd in fds}

        # the child closes its copy in its at-fork handler, the moment it first runs (on a
        # loaded machine that can be after the parent has printed its pid)
        deadline = time.monotonic() + 10
        while child_holds_the_lock() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not child_holds_the_lock()
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 15
        while not _exited(child_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _exited(child_pid)
    finally:
        if parent.poll() is None:
            parent.kill()


@pytest.mark.slow
def test_two_workers_share_the_figures_and_draw_the_same_files(tmp_path, qp_run):
    from safeform.present.common import FIGURE_FILES
    from safeform.present.figure_jobs import PLAN_SPLIT, PLAYBACK, FigureWorkers
    from safeform.present.figures import write_figures
    from safeform.present.playback import render_playback_html

    assert sorted(n for part in PLAN_SPLIT for n in part) == sorted(FIGURE_FILES + (PLAYBACK,))
    ser = write_figures(qp_run.trajectory, qp_run.scenario, tmp_path / "ser")
    (tmp_path / "two").mkdir()
    with FigureWorkers(tmp_path / "two") as group:
        assert len(group.workers) == 2 and all(w.started for w in group.workers)
        group.submit(qp_run.trajectory, qp_run.scenario)
        assert group.playback
        two = group.collect()
        assert all(w._proc is None for w in group.workers)  # collected: both children ended
    assert [p.name for p in two] == [p.name for p in ser]
    for a, b in zip(two, ser):
        assert a.read_bytes() == b.read_bytes(), a.name
    # the playback page, written by a child: the serial page but for meshcat's uuid1 names
    page = (tmp_path / "two" / PLAYBACK).read_text()
    assert len(page) == len(render_playback_html(qp_run.trajectory, qp_run.scenario))
    assert qp_run.scenario.name in page


def test_a_worker_whose_child_died_writes_the_playback_page_here(tmp_path, qp_run):
    import os
    import signal

    from safeform.present.figure_jobs import PLAYBACK, FigureWorker

    (tmp_path / "w").mkdir()
    with FigureWorker(tmp_path / "w", preload=False) as worker:
        os.kill(worker._proc.pid, signal.SIGKILL)
        worker._proc.join()
        worker.submit(qp_run.trajectory, qp_run.scenario, names=[PLAYBACK])
        assert worker.collect() == []
    assert (tmp_path / "w" / PLAYBACK).stat().st_size > 0
