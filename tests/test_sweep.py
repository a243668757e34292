"""``safeform sweep`` on a small dask LocalCluster: table, summary, resume, failures, bad files."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from safeform.cli import main
from safeform.workflows.sweep import build_scenario, load_sweep, run_one, run_sweep

ROOT = Path(__file__).resolve().parent.parent
HEAD_ON = ROOT / "scenarios" / "head_on_swap.yaml"

SWEEP = f"""
name: tiny
description: head_on_swap collides without the filter and keeps 2 R_S with it
base: {HEAD_ON}
grid:
  filter: [qp, none]
  gains: {{alpha: [0.5, 1.5]}}   # alpha = 1.5 is outside (0, 1): that run must fail
t_max: 1.0
"""


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                       dashboard_address=None)
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def test_sweep_table_summary_resume(tmp_path, client):
    path = tmp_path / "tiny.yaml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    res = run_sweep(path, out, client=client, progress=False)
    assert (res.planned, res.skipped, res.ran, res.failed) == (4, 0, 4, 2)

    rows = {(r["filter"], r["gain_alpha"]): r for r in res.rows}
    qp, none = rows[("qp", 0.5)], rows[("none", 0.5)]
    assert qp["status"] == "ok" and qp["audit_passed"] is True and qp["viol_pair_separation"] == 0
    assert none["status"] == "ok" and none["audit_passed"] is False and none["viol_pair_separation"] > 0
    assert qp["min_pair_distance"] >= 0.5 > none["min_pair_distance"]
    for kind in ("qp", "none"):
        bad = rows[(kind, 1.5)]
        assert bad["status"] == "error" and "alpha" in bad["error"] and bad.get("audit_passed") is None

    s = json.loads((out / "summary.json").read_text())
    assert s["per_filter"]["qp"]["violation_rate"] == 0
    assert s["per_filter"]["none"]["violation_rate"] > 0
    assert s["per_filter"]["none"]["violation_rate_per_class"]["pair_separation"] == 1.0
    assert s["failed"] == 2 and s["success"] == 1 and s["success_rate"] == 0.25
    assert len(s["errors"]) == 2
    with open(out / "results.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 4 and {t["run_id"] for t in table} == {r["run_id"] for r in res.rows}
    for name in ("summary.md", "violation_rate.png", "times.png", "plan.json", "sweep.yaml"):
        assert (out / name).stat().st_size > 0, name
    assert "violation rate" in (out / "summary.md").read_text()
    assert len(list((out / "runs").glob("r*.json"))) == 4
    from safeform.workflows.provenance import source_revision

    code = source_revision("+dirty")  # every row says which code flew it
    assert {r["code"] for r in res.rows} == {code} and s["code"] == {code: 4}
    assert f"Every run was flown by safeform at `{code}`." in (out / "summary.md").read_text()

    # resume: nothing left to run
    again = run_sweep(path, out, client=client, progress=False)
    assert (again.skipped, again.ran) == (4, 0)
    assert [r["run_id"] for r in again.rows] == [r["run_id"] for r in res.rows]

    # a lost run (as after a crash) is run again, the others are kept
    (out / "runs" / f"{qp['run_id']}.json").unlink()
    third = run_sweep(path, out, client=client, progress=False)
    assert (third.skipped, third.ran) == (3, 1)

    # editing a fixed part of the sweep gives new run ids
    path.write_text(SWEEP.replace("t_max: 1.0", "t_max: 0.5"))
    fourth = run_sweep(path, out, client=client, progress=False)
    assert fourth.ran == 4


def test_generator_sweep_builds_its_worlds(tmp_path):
    path = tmp_path / "g.yaml"
    path.write_text("""
name: g
generator: {kind: spheres, density: 10, formation: grid}
grid: {worlds: [1, 2], agents: [3, 6], seeds: [4]}
t_max: 0.05
""")
    sw = load_sweep(path)
    assert len(sw.runs) == 4
    scs = [build_scenario(r) for r in sw.runs]
    assert sorted(sc.n for sc in scs) == [3, 3, 6, 6]
    assert all(sc.planner.seed == 4 and sc.simulation.t_max == 0.05 for sc in scs)
    assert scs[0].obstacles != scs[2].obstacles  # world 1 vs world 2
    row = run_one(sw.runs[0])
    assert row["status"] == "ok", row["error"]
    assert row["agents"] == sw.runs[0].params["agents"] and row["audit_passed"] in (True, False)


def test_random_sweep_is_reproducible(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text(f"""
name: r
base: {HEAD_ON}
random: {{count: 5, seed: 9, over: {{filter: [qp, none], gains: {{gamma: {{low: 2, high: 8}}}}}}}}
""")
    a = [r.params for r in load_sweep(path).runs]
    b = [r.params for r in load_sweep(path).runs]
    assert a == b and len(a) == 5 and all(2 <= p["gains"]["gamma"] <= 8 for p in a)


@pytest.mark.parametrize("body,field", [
    (f"name: x\nbase: {HEAD_ON}\ngrid: {{filters: [qp]}}\n", "grid.filters"),
    (f"name: x\nbase: {HEAD_ON}\ngrid: {{filter: [qp, bogus]}}\n", "grid.filter[1]"),
    (f"name: x\nbase: {HEAD_ON}\ngrid: {{worlds: [1]}}\n", "grid.worlds"),
    (f"name: x\nbase: {HEAD_ON}\n", "grid"),
    ("name: x\nbase: nowhere.yaml\ngrid: {filter: [qp]}\n", "base"),
    (f"name: x\nbase: {HEAD_ON}\nrandom: {{count: 0, over: {{}}}}\n", "random.count"),
    (f"name: x\nbase: {HEAD_ON}\ngrid: {{filter: [qp]}}\ntargets: [{{column: setled_time}}]\n", "targets[0].column"),
    (f"name: x\nbase: {HEAD_ON}\ngrid: {{filter: [qp]}}\ntargets: [{{column: settled_time, filter: qq}}]\n",
     "targets[0].filter"),
    (f"name: x\nbase: {HEAD_ON}\ngrid: {{filter: [qp]}}\ntargets: [{{column: settled_time, rate: 1.5}}]\n",
     "targets[0].rate"),
])
def test_malformed_sweep_exits_2_naming_the_field(tmp_path, capsys, body, field):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}: {field}:" in err[0], err
    assert not (tmp_path / "o").exists()


def test_sweep_on_an_existing_scheduler(tmp_path):
    # --scheduler: the campaign goes to a cluster it did not start (and leaves it running)
    distributed = pytest.importorskip("distributed")
    from safeform.cli import main

    path = tmp_path / "two.yaml"
    path.write_text(SWEEP.replace("gains: {alpha: [0.5, 1.5]}   # alpha = 1.5 is outside (0, 1): that run must fail",
                                  "gains: {alpha: [0.5]}"))
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        workers = set(cluster.scheduler_info["workers"])
        assert main(["sweep", str(path), "--scheduler", cluster.scheduler_address,
                     "--out", str(tmp_path / "out"), "--quiet"]) == 0
        rows = list(csv.DictReader(open(tmp_path / "out" / "results.csv", newline="")))
        # the in-process cluster's worker ran them (a LocalCluster of its own would use
        # worker processes with other pids)
        import os
        import socket

        assert len(rows) == 2 and {r["worker"] for r in rows} == {f"{socket.gethostname()}:{os.getpid()}"}
        assert set(cluster.scheduler_info["workers"]) == workers  # still up


CASES = """
name: cases
description: generator kinds and fleets that vary together, crossed with worlds and planners
generator: {kind: forest, density: 5, agents: 4, formation: wedge, length: 12}
grid:
  worlds: [0, 1]
  planner: [paper]
  cases:
    - {kind: forest, density: 5}
    - {kind: spheres, density: 20, agents: 3, formation: line}
t_max: 0.05
"""


def test_cases_vary_together_and_cross_the_other_axes(tmp_path):
    path = tmp_path / "cases.yaml"
    path.write_text(CASES)
    sw = load_sweep(path)
    got = sorted((r.params["kind"], r.params.get("agents", 4), r.params["world"]) for r in sw.runs)
    assert got == [("forest", 4, 0), ("forest", 4, 1), ("spheres", 3, 0), ("spheres", 3, 1)]
    spheres = next(r for r in sw.runs if r.params["kind"] == "spheres")
    sc = build_scenario(spheres)
    assert sc.n == 3 and sc.planner.kind == "paper" and sc.obstacles
    assert {o.type for o in sc.obstacles} == {"sphere"}
    row = run_one(spheres)
    assert row["status"] == "ok", row["error"]
    assert row["planner"] == "paper" and row["stopping_bound"] > 0 and row["planner_fallback"] == ""
    assert row["planner_converged"] is None  # the paper's planner solves nothing
    assert "settled_time" in row


def test_planner_converged_reads_the_first_solve():
    from types import SimpleNamespace

    from safeform.workflows.sweep import planner_converged

    at_limit = {"initial": {"success": True, "converged": False}, "replans": []}
    assert planner_converged(SimpleNamespace(plan_info=at_limit)) is False
    assert planner_converged(SimpleNamespace(plan_info={"initial": {"converged": True}})) is True
    assert planner_converged(SimpleNamespace(plan_info={"initial": None})) is False  # a build that failed
    assert planner_converged(object()) is None


def test_a_case_key_that_is_also_an_axis_is_refused(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(CASES.replace("  worlds: [0, 1]\n", "  worlds: [0, 1]\n  density: [5]\n"))
    with pytest.raises(Exception) as exc:
        load_sweep(path)
    assert "grid.cases[0].density" in str(exc.value) and "also an axis" in str(exc.value)


CAMPAIGN = """
name: camp
generator: {kind: forest, density: 5, agents: 4, formation: wedge, length: 12}
random:
  count: 6
  seed: 3
  over:
    worlds: {low: 0, high: 99999}
    agents: {low: 4, high: 12}
    kind: [forest, urban, spheres]
    filter: [qp, qp-distributed, clamp, none]
    tau_fraction: {low: 0.0, high: 0.99}
t_max_over_bound: 2.0
"""


def test_campaign_axes_are_relative_to_each_runs_own_bounds(tmp_path):
    """tau as a fraction of the delay bound validate checks, t_max as a multiple of the
    stopping bound, integer ranges and any registered filter: what the campaign of issue 16
    needs, each measured against the run's own scenario."""
    from safeform.analysis.bounds import lower_bounds
    from safeform.world.validate import delay_bound

    path = tmp_path / "camp.yaml"
    path.write_text(CAMPAIGN)
    runs = load_sweep(path).runs
    assert len(runs) == 6 and [r.params for r in runs] == [r.params for r in load_sweep(path).runs]
    assert all(4 <= r.params["agents"] <= 12 and isinstance(r.params["agents"], int) for r in runs)
    assert all(0 <= r.params["world"] <= 99999 for r in runs)
    for run in runs[:3]:
        sc = build_scenario(run)
        bound = delay_bound(sc).value
        assert sc.n == run.params["agents"] and sc.filter.kind == run.params["filter"]
        dt = sc.simulation.dt
        # whole control periods, rounded down
        assert sc.planner.tau <= run.params["tau_fraction"] * bound + 1e-12
        assert sc.planner.tau > run.params["tau_fraction"] * bound - dt - 1e-12
        assert abs(sc.planner.tau / dt - round(sc.planner.tau / dt)) < 1e-9 and sc.planner.tau < bound
        assert sc.simulation.t_max == pytest.approx(2.0 * lower_bounds(sc).arrival_stop, rel=1e-12)


@pytest.mark.parametrize("extra,field", [
    ("t_max: 5\n", "t_max_over_bound"),
    ("", "random.over.tau_fraction"),
])
def test_campaign_axes_refuse_what_cannot_hold(tmp_path, capsys, extra, field):
    body = CAMPAIGN + extra
    if not extra:
        body = body.replace("tau_fraction: {low: 0.0, high: 0.99}", "tau_fraction: {low: 0.5, high: 1.0}")
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}: {field}:" in err[0], err


def test_summary_keeps_settled_rates_and_the_worst_margins_per_filter():
    from safeform.workflows.sweep import summarize_rows, summary_markdown

    def row(i, filt, settled, pair_margin):
        return {"run_id": f"r{i}", "status": "ok", "error": "", "filter": filt, "arrival_time": 5.0,
                "settled_time": settled, "settled_over_bound": None if settled is None else settled / 4.0,
                "audit_passed": pair_margin >= 0, "uncertified_steps": 0, "wall_time": 1.0, "rtf": 1.0,
                "margin_pair_separation": pair_margin, "margin_velocity": 0.01, "margin_communication_range": None}

    s = summarize_rows([row(0, "qp", 6.0, 0.02), row(1, "qp", None, 0.05), row(2, "none", 5.0, -0.3)])
    qp = s["per_filter"]["qp"]
    assert qp["settled"] == 1 and qp["settled_rate"] == 0.5
    assert qp["worst_margin"]["pair_separation"] == {"min": 0.02, "runs": 2}
    assert qp["worst_margin"]["communication_range"] is None
    assert s["per_filter"]["none"]["worst_margin"]["pair_separation"]["min"] == -0.3
    md = summary_markdown("t", s)
    assert "## Worst margins" in md and "| none | 0.01 | n/a | n/a | -0.3 | n/a |" in md
    assert "| settled_over_bound | qp | 1 | 1 |" in md


def test_summary_counts_the_deadlocks_the_distributed_filter_reported():
    from safeform.workflows.sweep import summarize_rows, summary_markdown

    def row(i, filt, settled, deadlocks):
        return {"run_id": f"r{i}", "status": "ok", "error": "", "filter": filt, "arrival_time": 5.0,
                "settled_time": settled, "audit_passed": True, "uncertified_steps": 0, "wall_time": 1.0,
                "rtf": 1.0, "deadlocks": deadlocks}

    s = summarize_rows([row(0, "qp-distributed", None, 2), row(1, "qp-distributed", 6.0, 1),
                        row(2, "qp-distributed", None, 0), row(3, "qp", None, None)])
    d, q = s["per_filter"]["qp-distributed"], s["per_filter"]["qp"]
    assert (d["deadlock_tracked"], d["deadlocked"], d["deadlocked_unsettled"]) == (3, 2, 1)
    assert (q["deadlock_tracked"], q["deadlocked"]) == (0, 0)
    md = summary_markdown("t", s)
    assert s["code"] == {"not recorded": 4} and "**Mixed code**" not in md
    mixed = summarize_rows([dict(row(0, "qp", 6.0, None), code="abc1234"), dict(row(1, "qp", 6.0, None), code="def5678")])
    assert "**Mixed code**: these rows were flown by 1 runs at `abc1234`, 1 runs at `def5678`" in summary_markdown("t", mixed)
    assert "Deadlock (`qp-distributed`" in md and "in 2 of 3 runs; 1 of the 2 runs that did not settle" in md
    assert "Deadlock (`qp`" not in md


@pytest.mark.parametrize("change,field", [
    ({"overrides": {"simulation": {"t_max": 3.0}}}, "overrides.simulation.t_max"),
    ({"overrides": {"planner": {"tau": 0.05}}}, "overrides.planner.tau"),
    ({"agents": {"low": -5, "high": 0}}, "random.over.agents"),
])
def test_campaign_axes_refuse_settings_they_would_silently_override(tmp_path, change, field):
    import yaml

    from safeform.workflows.sweep import SweepError

    data = yaml.safe_load(CAMPAIGN)
    if "overrides" in change:
        data["overrides"] = change["overrides"]
    else:
        data["random"]["over"].update(change)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(SweepError, match=field.replace(".", r"\.")):
        load_sweep(path)


def test_summary_does_not_split_a_random_axis_into_a_group_per_run():
    from safeform.workflows.sweep import summarize_rows, summary_markdown

    rows = [{"run_id": f"r{i}", "status": "ok", "error": "", "filter": "qp", "density": 3 + i * 0.01,
             "kind": ["forest", "urban"][i % 2], "audit_passed": True, "uncertified_steps": 0, "wall_time": 1.0,
             "rtf": 1.0} for i in range(40)]
    s = summarize_rows(rows)
    assert "density" not in s["split"] and set(s["split"]["kind"]) == {"forest", "urban"}
    assert len(summary_markdown("t", s).splitlines()) < 120


def test_a_diverged_run_is_the_worst_margin_not_a_missing_one():
    from safeform.workflows.sweep import summarize_rows, summary_markdown

    rows = [{"run_id": "r0", "status": "ok", "error": "", "filter": "none", "audit_passed": False, "diverged": True,
             "uncertified_steps": 0, "wall_time": 1.0, "rtf": 1.0, "margin_velocity": None},
            {"run_id": "r1", "status": "ok", "error": "", "filter": "none", "audit_passed": True, "diverged": False,
             "uncertified_steps": 0, "wall_time": 1.0, "rtf": 1.0, "margin_velocity": 0.2}]
    s = summarize_rows(rows)
    assert s["per_filter"]["none"]["diverged"] == 1
    assert "-inf (1 diverged)" in summary_markdown("t", s)


def test_an_interrupted_sweep_writes_the_table_of_its_finished_runs(tmp_path, monkeypatch):
    import safeform.workflows.sweep as sw

    path = tmp_path / "tiny.yaml"
    path.write_text(SWEEP.replace("gains: {alpha: [0.5, 1.5]}   # alpha = 1.5 is outside (0, 1): that run must fail",
                                  "gains: {alpha: [0.5]}").replace("t_max: 1.0", "t_max: 0.05"))

    def one_then_ctrl_c(client, todo, runs_dir, done, progress, name, code):
        row = sw.run_one(todo[0])
        (runs_dir / f"{todo[0].run_id}.json").write_text(json.dumps(row))
        done[todo[0].run_id] = row
        raise KeyboardInterrupt

    monkeypatch.setattr(sw, "_execute", one_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(path, tmp_path / "out", client=object(), progress=False)
    rows = list(csv.DictReader(open(tmp_path / "out" / "results.csv", newline="")))
    assert len(rows) == 1
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "**Partial**: 1 of the 2 planned runs are done" in md


def test_a_runs_scenario_is_written_for_plan_and_flies_as_the_sweep_flew_it(tmp_path, capsys):
    """`safeform sweep FILE --scenario INDEX -o OUT` writes the scenario the worker builds
    for that run (the campaign's generated world, its tau fraction and t_max multiple);
    `safeform plan OUT` then flies what the sweep flew. Nothing is overwritten without --force."""
    import safeform
    from safeform.world.scenario import load_scenario

    campaign = ROOT / "scenarios" / "sweeps" / "campaign.yaml"
    out = tmp_path / "row3.yaml"
    assert main(["sweep", str(campaign), "--scenario", "3", "-o", str(out)]) == 0
    run = next(r for r in load_sweep(campaign).runs if r.index == 3)
    built = build_scenario(run)
    written = load_scenario(out)
    assert written.name == built.name and written.planner.tau == built.planner.tau
    assert written.simulation.t_max == built.simulation.t_max and written.filter.kind == built.filter.kind
    assert [o.model_dump() for o in written.obstacles] == [o.model_dump() for o in built.obstacles]
    short = {"simulation": {"t_max": 0.3}}
    a = safeform.plan(written.with_overrides(**short)).trajectory
    b = safeform.plan(built.with_overrides(**short)).trajectory
    assert (a.p == b.p).all()
    before = out.read_text()
    assert main(["sweep", str(campaign), "--scenario", "4", "-o", str(out)]) == 2
    assert out.read_text() == before and "exists" in capsys.readouterr().err
    assert main(["sweep", str(campaign), "--scenario", "100000", "-o", str(tmp_path / "x.yaml")]) == 2
    assert not (tmp_path / "x.yaml").exists()
    assert main(["sweep", str(campaign), "--scenario", "4"]) == 2


def test_targets_count_passing_runs_per_filter_and_name_the_failing_ones():
    from safeform.workflows.sweep import Target, check_targets, summary_markdown, summarize_rows

    def row(i, filt, settled, status="ok", fallback=""):
        return {"run_id": f"r{i}", "index": i, "status": status, "error": "", "filter": filt, "arrival_time": 5.0,
                "settled_time": settled, "settled_over_bound": None if settled is None else settled / 4.0,
                "planner_fallback": fallback, "audit_passed": True, "uncertified_steps": 0, "wall_time": 1.0,
                "rtf": 1.0}

    rows = [row(0, "qp", 4.8), row(1, "qp", 5.2), row(2, "qp", None), row(3, "none", 4.1, fallback="ipopt"),
            row(4, "qp", 4.0, status="error")]
    bound = Target(column="settled_over_bound", max=1.25)
    settle_95 = Target(column="settled_time", filter="qp", rate=0.5)
    no_fallback = Target(column="planner_fallback", equals="")
    t = check_targets(rows, [bound, settle_95, no_fallback])
    # 1.2 passes, 1.3 and None fail, and a run that raised fails every target
    assert (t[0]["runs"], t[0]["passed"], t[0]["met"]) == (5, 2, False)
    assert [f["index"] for f in t[0]["failing"]] == [1, 2, 4]
    # qp runs only: 2 of 4 settled, half required
    assert (t[1]["runs"], t[1]["passed"], t[1]["required"], t[1]["met"]) == (4, 2, 2, True)
    assert [f["index"] for f in t[2]["failing"]] == [3, 4]
    # a partial sweep: 5 more qp runs planned. settled >= 50 % of 9 qp runs needs 5: not yet known;
    # every run <= 1.25 x is already failed; settled >= 20 % needs 2 of 9: already met
    plan = [{"filter": "qp"}] * 9 + [{"filter": "none"}]
    partial = check_targets(rows, [settle_95, bound, Target(column="settled_time", filter="qp", rate=0.2)], plan=plan)
    assert [p["met"] for p in partial] == [None, False, True]
    assert (partial[0]["planned"], partial[0]["required"]) == (9, 5)
    s = summarize_rows(rows)
    s["targets"] = t
    md = summary_markdown("t", s)
    assert "| settled_over_bound <= 1.25 (every run, all) | 5 | 2 | 5 | **NO** |" in md, md
    assert "fails on runs (index, value): 1 (1.3), 2 (None), 4 (1)" in md


def test_summarize_rewrites_the_summary_from_recorded_runs_without_flying(tmp_path, capsys):
    path = tmp_path / "tiny.yaml"
    path.write_text(SWEEP + "targets:\n  - {column: audit_passed, equals: true, filter: qp}\n")
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--summarize", "--quiet"]) == 2  # nothing recorded yet
    assert "holds no run" in capsys.readouterr().err
    runs = load_sweep(path).runs
    (out / "runs").mkdir(parents=True)
    for r in (runs[0], runs[2]):  # (qp, 0.5) and (none, 0.5): two of four, as a sweep stopped early leaves them
        row = {"run_id": r.run_id, "index": r.index, "status": "ok", "error": "", "filter": r.params["filter"],
               "gain_alpha": r.params["gains"]["alpha"], "audit_passed": r.params["filter"] == "qp",
               "arrival_time": 1.0, "settled_time": None, "uncertified_steps": 0, "wall_time": 1.0, "rtf": 1.0}
        (out / "runs" / f"{r.run_id}.json").write_text(json.dumps(row))
    assert main(["sweep", str(path), "--out", str(out), "--summarize", "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 2 and s["planned"] == 4 and len(list((out / "runs").iterdir())) == 2
    (t,) = s["targets"]
    assert (t["runs"], t["planned"], t["passed"], t["met"]) == (1, 2, 1, None)
    assert "## Targets" in (out / "summary.md").read_text()
