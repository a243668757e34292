"""safeform compare / reproduce: variants, the paper's claims, sensitivity, the report.

The reproduction test regenerates a small report (short flights, few variants) and checks
every number of compare.json against the audit.json each variant's run wrote itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from safeform.cli import main
from safeform.workflows.compare import (VARIANTS, Comparison, check_claims, get_variants, judge, run_variant,
                              sensitivity)
from safeform.errors import ScenarioError, UsageError
from safeform.world.scenario import Claim, load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"
SIX = ROOT / "scenarios" / "six_formation.yaml"


@pytest.fixture(scope="module")
def small_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "eleven"
    code = main(["reproduce", str(ELEVEN), "--out", str(out), "--t-max", "1.5",
                 "--variants", "paper,paper-literal,protocol4,mpc", "--taus", "0.01,0.5", "--gammas", "4",
                 "--sensitivity-variants", "paper-literal", "--braking-fractions", "0.5", "--no-figures"])
    assert code == 0
    return out


@pytest.mark.slow
def test_report_folder_is_complete(small_report):
    for name in ("REPORT.md", "compare.md", "compare.json", "reproduction.json", "sensitivity_tau.png",
                 "sensitivity_gamma.png", "sensitivity_braking.png", "compare_formation_error.png", "compare_z_error.png",
                 "compare_leader_path.png", "compare_distances.png"):
        assert (small_report / name).stat().st_size > 0, name
    for v in ("paper", "paper-literal", "protocol4", "mpc"):
        assert (small_report / "variants" / v / "audit.json").exists()
    # built in a temporary sibling, renamed into place: nothing left over
    assert [p.name for p in small_report.parent.iterdir()] == [small_report.name]


@pytest.mark.slow
def test_compare_numbers_are_the_audits_numbers(small_report):
    comp = json.loads((small_report / "compare.json").read_text())
    sc = load_scenario(ELEVEN)
    lim = sc.limits
    assert [v["variant"] for v in comp["variants"]] == ["paper", "paper-literal", "protocol4", "mpc"]
    for v in comp["variants"]:
        audit = json.loads((small_report / "variants" / v["variant"] / "audit.json").read_text())
        c = {x["name"]: x for x in audit["constraints"]}
        s = v["summary"]
        assert v["audit_passed"] == audit["passed"]
        assert v["hard_violations"] == audit["hard_violations"]
        assert v["violating_samples"] == {k: x["violating_samples"] for k, x in c.items()}
        assert s["assembly_time"] == c["formation_error"]["metrics"]["assembly_time"]
        assert s["min_obstacle_clearance"] == pytest.approx(c["obstacle_clearance"]["worst_margin"], abs=1e-9)
        assert s["min_pair_distance"] == pytest.approx(c["pair_separation"]["worst_margin"] + 2 * lim.R_S, abs=1e-9)
        assert s["max_pair_distance"] == pytest.approx(lim.R_C - c["communication_range"]["worst_margin"], abs=1e-9)
        assert s["peak_axis_acceleration"] == pytest.approx(max(lim.a_max) - c["acceleration"]["worst_margin"], rel=1e-9)
        assert v["intervention_steps"] == audit["filter_record"]["steps_modified"]
    by = {v["variant"]: v for v in comp["variants"]}
    # the literal reading's velocity jumps show up as acceleration violations, the MPC's do not
    assert "acceleration" in by["paper-literal"]["hard_violations"]
    assert by["mpc"]["audit_passed"]
    assert by["mpc"]["compute"]["planner_us_per_step"] > 0
    # which rows held the leader: counted for the qp variant (mpc) only, within the run
    assert by["paper"]["leader_bound_steps"] is None
    lb = by["mpc"]["leader_bound_steps"]
    steps = by["mpc"]["summary"]["duration"] / sc.simulation.dt
    assert set(lb) <= {"any", "obstacle", "obstacle_braking", "separation", "separation_braking", "range",
                       "range_braking"}
    assert all(0 <= lb[k] <= lb.get("any", 0) for k in lb)
    assert lb.get("any", 0) <= steps + 1


@pytest.mark.slow
def test_report_states_every_claim_with_a_verdict(small_report):
    rep = json.loads((small_report / "reproduction.json").read_text())
    text = (small_report / "REPORT.md").read_text()
    sc = load_scenario(ELEVEN)
    assert len(rep["claims"]) == len(sc.paper_claims)
    comp = {v["variant"]: v for v in rep["comparison"]["variants"]}
    for c in rep["claims"]:
        assert c["source"] in text
        if c["variant"] not in comp:
            assert c["holds"] is None
            continue
        measured = comp[c["variant"]]["formation_kept"] if c["quantity"] == "formation_kept" \
            else comp[c["variant"]]["summary"][c["quantity"]]
        assert c["measured"] == measured
        assert isinstance(c["holds"], bool)
    assert "In plain words" in text and "Differences and their causes" in text
    # the tau study went past the delay bound (0.5 s > pi/(2 lambda_n) = 0.39 s)
    taus = [p["value"] for p in rep["sensitivity_tau"][0]["points"]]
    assert max(taus) > rep["tau_bound"]
    (braking,) = rep["sensitivity_braking_fraction"]
    assert braking["variant"] == "paper-qp" and [p["value"] for p in braking["points"]] == [0.5]
    assert "What the safety filter changes" in text


def _claim(**kw) -> Claim:
    return Claim(**({"variant": "paper", "quantity": "assembly_time", "source": "test"} | kw))


@pytest.fixture(scope="module")
def short_runs():
    sc = load_scenario(ELEVEN).with_overrides(simulation={"t_max": 1.2})
    return sc, Comparison(sc, [run_variant(sc, VARIANTS["paper-literal"]), run_variant(sc, VARIANTS["paper"])])


def test_judge_each_kind_of_claim(short_runs):
    sc, comp = short_runs
    lit = comp.outcome("paper-literal").summary.assembly_time
    assert lit is not None and comp.outcome("paper").summary.assembly_time is None
    assert judge(_claim(variant="paper-literal", about=lit * 1.1), comp).holds
    assert not judge(_claim(variant="paper-literal", about=lit * 2), comp).holds
    assert not judge(_claim(about=1.0), comp).holds                      # never assembled
    assert judge(_claim(variant="paper-literal", earlier_than="paper"), comp).holds   # vs never
    assert not judge(_claim(earlier_than="paper-literal"), comp).holds
    assert judge(_claim(quantity="min_pair_distance", above=0.5), comp).holds
    assert not judge(_claim(quantity="min_pair_distance", below=0.5), comp).holds
    assert judge(_claim(variant="paper-literal", quantity="formation_kept", equals=True), comp).holds
    assert judge(_claim(quantity="formation_kept", equals=False), comp).holds
    assert judge(_claim(variant="mpc", above=0.0), comp).holds is None   # did not run


def test_claims_need_exactly_one_test_and_known_variants(tmp_path):
    with pytest.raises(ValueError):
        _claim(about=1.0, above=0.5)
    with pytest.raises(ValueError):
        _claim()
    data = load_scenario(SIX).model_dump(by_alias=True)
    data["paper_claims"] = [{"variant": "paper", "quantity": "assembly_time", "about": 1, "below": 2, "source": "x"}]
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(data)
    assert "paper_claims[0]" in str(e.value)
    data["paper_claims"] = [{"variant": "nonsense", "quantity": "assembly_time", "about": 1, "source": "x"}]
    sc = scenario_from_dict(data)
    with pytest.raises(UsageError, match=r"paper_claims\[0\].variant"):
        check_claims(sc, Comparison(sc, []))


def test_unknown_variant_is_a_usage_error(capsys):
    with pytest.raises(UsageError, match="known:"):
        get_variants(["paper", "nope"])
    assert main(["compare", str(SIX), "--variants", "paper,nope", "--out", "/nonexistent/x"]) == 2
    err = capsys.readouterr().err
    assert "unknown variant 'nope'" in err and "Traceback" not in err
    assert main(["reproduce", str(SIX), "--taus", "0.1,abc"]) == 2
    assert "--taus" in capsys.readouterr().err


def test_compare_command_writes_the_table(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(SIX), "--variants", "paper-literal,paper-qp", "--t-max", "1", "--out", str(out),
                 "--no-figures"]) == 0
    md = (out / "compare.md").read_text()
    assert "`paper-literal`" in md and "`paper-qp`" in md
    assert md in capsys.readouterr().out


def test_sensitivity_past_the_bound_and_rejected_values():
    sc = load_scenario(SIX).with_overrides(simulation={"t_max": 2.5})
    bound = sc.tau_bound
    study = sensitivity(sc, VARIANTS["paper-literal"], "planner", "tau", [0.01, round(1.2 * bound, 3), -1.0])
    ok, past, bad = study.points
    assert ok.error is None and past.error is None
    assert past.value > bound
    assert bad.error is not None and "tau" in bad.error
    assert np.isfinite(ok.late_formation_error_max)
    # consensus at tau = 0.01 s shrinks the errors; far past the bound it does not
    assert ok.final_formation_error_max < 0.05 < past.final_formation_error_max


@pytest.mark.slow
def test_report_opens_with_key_findings_and_puts_the_audit_beside_each_claim(small_report):
    text = (small_report / "REPORT.md").read_text()
    rep = json.loads((small_report / "reproduction.json").read_text())
    # 3-5 key findings first, the variants defined before the big table
    head = text.index("## Key findings")
    block = text[head:text.index("##", head + 3)]
    assert 3 <= sum(ln.startswith("- ") for ln in block.splitlines()) <= 5
    assert head < text.index("## The variants") < text.index("## The paper's claims") < text.index("## Every variant")
    # every claim's row shows the audit of the run it was measured on
    assert "| audit of that run |" in text
    audits = {v["variant"]: v["audit_passed"] for v in rep["comparison"]["variants"]}
    for c in rep["claims"]:
        if c["variant"] in audits:
            row = next(ln for ln in text.splitlines() if ln.startswith(f"| {c['source']} | `{c['variant']}`"))
            assert ("| passed |" in row) == audits[c["variant"]], row
    # no sentence twice outside the tables
    prose = [ln for ln in text.splitlines() if ln and not ln.startswith("|")]
    sentences = [s.strip() for ln in prose for s in ln.split(". ") if len(s.strip()) > 30]
    assert len(sentences) == len(set(sentences)), [s for s in sentences if sentences.count(s) > 1][:3]
