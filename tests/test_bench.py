"""``safeform bench --quick``: both files are written, with sections a, b, c and targets.

No assertion on wall times: the machine may be loaded; only the shape of the record.
"""

from __future__ import annotations

import json
import math

import pytest

from safeform.workflows.bench import SCENARIO_PATH, bench_validate_weight, render_validate_markdown, run_benchmarks


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_quick_bench_writes_both_files(tmp_path):
    md_path = run_benchmarks(tmp_path, quick=True)
    assert md_path == tmp_path / "bench.md"
    json_path = tmp_path / "bench.json"
    assert md_path.is_file() and json_path.is_file()
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary files

    data = json.loads(json_path.read_text(encoding="utf-8"))
    assert data["machine"]["mode"] == "quick"
    for key in ("platform", "cpu_model", "cpu_count", "python", "numpy", "osqp", "cvxpy", "date"):
        assert data["machine"][key] not in (None, "")

    a, b, c = data["a"], data["b"], data["c"]
    for form in ("osqp_direct", "cvxpy_parametric", "cvxpy_rebuilt"):
        assert _positive(a[form]["whole_step"]["median_us"]), form
        assert a[form]["whole_step"]["n"] > 0
    assert _positive(a["osqp_direct"]["solve_time"]["median_us"])
    assert _positive(a["speedup_vs_cvxpy_parametric"]) and _positive(a["speedup_vs_cvxpy_rebuilt"])
    assert set(b["runs"]) == {"qp", "clamp", "none"}
    for run in b["runs"].values():
        assert _positive(run["real_time_factor"])
        assert _positive(run["filter_step"]["median_us"]) and _positive(run["planner_step"]["median_us"])
    assert [r["n"] for r in c["rows"]] == [4, 10]
    for r in c["rows"]:
        assert _positive(r["filter_step"]["median_us"]) and _positive(r["planner_step"]["median_us"])
        assert _positive(r["real_time_factor"])
        assert r["uncertified_steps"] >= 0
    for t in data["targets"].values():
        assert t["met"] in (True, False, None)

    e = data["e"]  # validate's start-up weight
    assert e["heavy_modules_loaded_by_validate"] == []
    assert "e.validate_over_floor" in data["targets"]

    d = data["d"]  # scaling curve and long-flight memory, one subprocess per point
    assert [p["n"] for p in d["curve"]["points"]] == [4, 10]
    for p in d["curve"]["points"]:
        assert "error" not in p, p.get("error")
        assert _positive(p["filter_step"]["median_us"]) and _positive(p["real_time_factor"])
        assert p["peak_rss_mib"] >= p["peak_rss_mib_before_flight"] > 0
    assert set(d["curves"]) == {"qp", "qp-distributed"} and d["curves"]["qp"] == d["curve"]
    for cv in d["curves"].values():  # issue 16's forest, both filters
        assert [p["n"] for p in cv["points"]] == [4, 10] and "generate forest --seed 5" in cv["world"]
        assert all("error" not in p and p["world"] == "forest" and p["uncertified_steps"] == 0 for p in cv["points"])
        assert all(_positive(p["wall_per_simulated_second"]) for p in cv["points"])
    assert {"d.qp_rtf_n10", "d.qp-distributed_rtf_n10"} <= set(data["targets"])
    runs = {r["record_every"]: r for r in d["memory"]["runs"]}
    assert set(runs) == {1, 10} and all("error" not in r for r in runs.values())
    assert runs[1]["steps"] == runs[10]["steps"] == round(d["memory"]["seconds"] / 0.001) + 1
    assert runs[10]["rows"] == (runs[1]["rows"] - 1) // 10 + 1
    assert runs[10]["record_mib"] < runs[1]["record_mib"]

    f = data["f"]  # whole plans with every artefact, one subprocess each
    for key in ("forest", "long", "swarm"):
        r = f[key]
        assert "error" not in r, r.get("error")
        assert r["exit_code"] == 0
        assert _positive(r["loop_seconds"]) and _positive(r["post_seconds"])
        assert r["peak_rss_mib"] >= r["peak_rss_mib_after_loop"] > 0
    assert f["forest"]["agents"] == 40 and f["long"]["record_every"] == 10
    assert f["long"]["rows"] == (f["long"]["steps"] - 1) // 10 + 1
    assert f["forest"]["core_only"]["exit_code"] == 0 and _positive(f["forest"]["core_only"]["post_seconds"])
    assert f["swarm"]["agents"] == 60 and f["swarm"]["record_every"] == 10
    assert f["swarm"]["rows"] == (f["swarm"]["steps"] - 1) // 10 + 1
    assert set(f["targets"]) == {"forest_peak_rss", "forest_post_ratio", "long_peak_rss", "swarm_peak_rss"}
    assert all(f"f.{k}" in data["targets"] for k in f["targets"])

    md = md_path.read_text(encoding="utf-8")
    assert "quick" in md
    for section in ("## a.", "## b.", "## c.", "## d.", "## e.", "## f.", "## What the numbers mean"):
        assert section in md
    for target in ("<= 50 us", "<= 500 us", ">= 20x", ">= 10", "< 1000 us median filter step at n = 100"):
        assert target in md, target
    assert "NOT met" in md or "| met |" in md

    # --only: one section measured again, every other kept as it was, with its date
    import time

    time.sleep(1.1)  # the dates are to the second
    run_benchmarks(tmp_path, quick=True, only="e")
    again = json.loads(json_path.read_text(encoding="utf-8"))
    first = data["machine"]["date"]
    assert again["e"]["measured_at"] == again["machine"]["date"] != first
    for key in "abcdfg":
        assert key in again and again[key]["measured_at"] == first, key
        assert {k: v for k, v in again[key].items() if k != "measured_at"} == \
            {k: v for k, v in data[key].items() if k != "measured_at"}, key
    assert set(again["targets"]) == set(data["targets"])
    md2 = md_path.read_text(encoding="utf-8")
    assert "Sections e were measured in this run" in md2 and f"a on {first}" in md2


@pytest.mark.slow
def test_validate_weight_section():
    """Section e times the floor and validate in subprocesses and finds no heavy module."""
    e = bench_validate_weight(SCENARIO_PATH, repeats=1)
    assert set(e["median_s"]) == {"floor", "floor_with_a_model", "validate", "help"}
    assert all(_positive(t) for t in e["median_s"].values())
    assert _positive(e["validate_over_floor"]) and _positive(e["validate_over_floor_with_a_model"])
    assert e["heavy_modules_loaded_by_validate"] == []
    assert e["targets"]["validate_over_floor"]["met"] in (True, False)
    md = "\n".join(render_validate_markdown(e))
    assert "## e. Start-up weight of `safeform validate`" in md and "import numpy, yaml, pydantic" in md


def test_bench_only_refuses_an_unknown_section(tmp_path, capsys):
    from safeform.cli import main

    assert main(["bench", "--quick", "--out", str(tmp_path), "--only", "fz"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--only" in err[0]
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("args", [["--only", ""], ["--only", "g", "--no-scaling"], ["--only", "g", "--scaling"]])
def test_bench_only_refuses_what_it_would_ignore(tmp_path, capsys, args):
    from safeform.cli import main

    assert main(["bench", "--quick", "--out", str(tmp_path), *args]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_bench_only_refuses_to_keep_sections_of_another_mode(tmp_path):
    from safeform.errors import UsageError

    (tmp_path / "bench.json").write_text(json.dumps({"machine": {"mode": "full", "platform": "x", "cpu_model": "y",
                                                                 "cpu_count": 2}, "a": {}}))
    with pytest.raises(UsageError, match="same mode and machine"):
        run_benchmarks(tmp_path, quick=True, only="e")
