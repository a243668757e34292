"""Issue #13 around the optimal planner: ``--planner`` on compare / reproduce, the eps_f
trade-off (measure, draw, tabulate), bench section h, and the moved world flown with
``optimal`` + qp against the issue's targets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safeform.cli import main
from safeform.errors import UsageError
from safeform.workflows.variants import VARIANTS, get_variants, variants_for_planner

ROOT = Path(__file__).resolve().parents[1]
SIX = ROOT / "scenarios" / "six_formation.yaml"
MOVED = ROOT / "scenarios" / "eleven_spheres_moved.yaml"


# ---- --planner on compare and reproduce -----------------------------------------------


def test_planner_selects_the_variants_that_fly_it():
    every = get_variants(list(VARIANTS))
    paper = [v.name for v in variants_for_planner(every, "paper")]
    assert "paper" in paper and "paper-aware" in paper and "paper-qp" in paper
    assert "optimal" not in paper and "mpc" not in paper
    assert [v.name for v in variants_for_planner(every, "optimal")] == ["optimal"]
    assert [v.name for v in variants_for_planner(get_variants(["mpc", "paper"]), "mpc")] == ["mpc"]


def test_planner_that_no_selected_variant_flies_is_a_usage_error():
    with pytest.raises(UsageError, match="--planner mpc"):
        variants_for_planner(get_variants(["paper", "optimal"]), "mpc")


def test_planner_without_a_variant_flies_one_of_its_own():
    (v,) = variants_for_planner(get_variants(["paper"]), "other-planner")
    assert v.name == "other-planner"
    assert v.overrides == {"planner": {"kind": "other-planner"}, "filter": {"kind": "qp"}}


def test_cli_planner_mismatch_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(SIX), "--variants", "paper,paper-qp", "--planner", "mpc", "--out", str(out)]) == 2
    assert not out.exists()
    assert "--planner mpc" in capsys.readouterr().err
    assert main(["reproduce", str(SIX), "--variants", "optimal", "--planner", "paper", "--out", str(out)]) == 2
    assert main(["reproduce", str(SIX), "--tradeoff-eps-f", "0.03,-1", "--out", str(out)]) == 2
    assert not out.exists()


def test_cli_compare_flies_only_the_planners_variants(tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", str(SIX), "--variants", "paper-qp,mpc", "--planner", "paper", "--t-max", "0.2",
                 "--no-figures", "--out", str(out)]) == 0
    names = [v["variant"] for v in json.loads((out / "compare.json").read_text())["variants"]]
    assert names == ["paper-qp"]


# ---- the trade-off: its figure and table (synthetic study), then measured ---------------


def _study():
    from safeform.workflows.tradeoff import TradeoffPoint, TradeoffStudy

    def pt(x, settled, fb=None):
        return TradeoffPoint(value=x, assembly_time=2.0, settled_time=settled, formation_error_after_assembly_max=x,
                             formation_error_after_assembly_rms=x / 2, acting_share=0.0125, intervention_max=0.02,
                             uncertified_steps=0, audit_passed=True, plan_t_a=1.9, error_after_plan_max=x, error_after_plan_rms=x / 3, plan_T=9.7, solve_time=5.0,
                             build_time=3.0, ipopt_status="Solve_Succeeded", fallback=fb)

    return TradeoffStudy("eps_f", "optimal", 8.97, [pt(0.015, 9.9), pt(0.08, 9.61), pt(0.15, None, "IPOPT timed out")])


def test_tradeoff_table_and_figure_show_the_measured_points():
    from safeform.present.tradeoff import tradeoff_png
    from safeform.workflows.reproduction import Reproduction, _tradeoff_section

    st = _study()
    lines = _tradeoff_section(Reproduction(None, [], None, tradeoff=st))
    text = "\n".join(lines)
    assert "tradeoff_eps_f.png" in text and "8.97 s" in text
    rows = [ln for ln in lines if ln.startswith("| 0.")]
    assert len(rows) == 3
    assert "| 9.9 |" in rows[0] and "1.25 %" in rows[0]
    assert "fell back: IPOPT timed out" in rows[2]
    assert tradeoff_png(st)[:8] == b"\x89PNG\r\n\x1a\n"
    assert _tradeoff_section(Reproduction(None, [], None)) == []


def test_bench_section_h_renders_every_point():
    from safeform.workflows.bench import optimal_point_scenario, render_optimal_markdown

    assert len(optimal_point_scenario(10).agents) == 10
    ok = {"scenario": "w", "n": 4, "obstacles": 10, "success": True, "status": "Solve_Succeeded", "iterations": 77,
          "build_seconds": 3.0, "ipopt_seconds": 6.5, "t_a": 2.0, "T": 9.8, "rows": {"separation": 12,
          "separation_braking": 294}, "candidate_pairs": 6}
    g = {"points": [ok, {"n": 30, "error": "timed out after 900 s"}],
         "targets": {"eleven_spheres_cold_solve_s": {"target": "<= 10 s", "measured": 9.5, "met": True}}}
    text = "\n".join(render_optimal_markdown(g))
    assert "| w | 4 | 10 | 3 | 6.5 | 77 | Solve_Succeeded | yes | 2 / 9.8 | 6 | 12 / 294 |" in text
    assert "timed out after 900 s" in text and "measured 9.5 s" in text


@pytest.mark.slow
def test_moved_world_with_optimal_meets_the_targets():
    """eleven_spheres with sphere (11, 9, 5) moved to (10, 10, 5), optimal + qp, measured
    through the trade-off function at the default eps_f (one cold solve, one flight).

    Every target of the issue is asserted, settled_time <= 1.1 x its own stopping bound
    included (measured 9.823 s against 1.1 x 8.967 = 9.863 s, 1.096 x, with w_a = 0.35),
    and the bound itself from below (a settled_time under it would be a bug)."""
    from safeform.world.scenario import load_scenario
    from safeform.workflows.tradeoff import optimal_tradeoff

    st = optimal_tradeoff(load_scenario(MOVED), "eps_f", [0.03])
    (p,) = st.points
    assert p.fallback is None and p.ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert p.audit_passed and p.uncertified_steps == 0
    assert p.assembly_time is not None and p.assembly_time <= 2.2
    assert p.formation_error_after_assembly_max <= 0.10 and p.formation_error_after_assembly_rms <= 0.05
    assert p.acting_share <= 0.02
    assert p.error_after_plan_max is not None and p.error_after_plan_max <= 0.10
    assert p.settled_time is not None and st.stopping_bound <= p.settled_time <= 1.1 * st.stopping_bound
