"""planner.limit_aware: the paper's planner inside the limits by itself ((A1)-(A7), planners/paper.py).

The paper as written stays the default (its trajectory is pinned in test_architecture).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from safeform.analysis.audit import audit_trajectory
from safeform.analysis.metrics import summarize
from safeform.sim.loop import simulate
from safeform.workflows.compare import VARIANTS, apply_variant
from safeform.world import load_scenario

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"


def test_limit_aware_is_off_by_default():
    assert load_scenario(ELEVEN).planner.limit_aware is False


def test_the_command_keeps_the_box_and_the_leader_settles_instead_of_circling():
    sc = load_scenario(ELEVEN).with_overrides(obstacles=[], planner={"limit_aware": True, "segmentation": False},
                                              simulation={"t_max": 14.0})
    r = simulate(sc)
    tr = r.trajectory
    lim = sc.limits
    # (A5): the nominal itself is inside the velocity box and one acceleration step of the
    # velocity applied before it
    dv = np.abs(tr.v_nom[1:] - tr.v[:-1])
    assert (dv <= np.asarray(lim.a_max) * sc.simulation.dt + 1e-12).all()
    assert (np.abs(tr.v_nom) <= np.asarray(lim.v_max) + 1e-12).all()
    assert tr.intervention.max() < 0.01  # so the filter has nothing to change
    s = summarize(tr, sc)
    # (A3): at rest within a second of the first entry, not circling the goal
    assert s.arrival_time is not None and s.settled_time is not None
    assert s.settled_time - s.arrival_time < 1.0
    d = np.linalg.norm(tr.p[:, sc.leader] - np.asarray(sc.goal), axis=1)
    assert d[tr.t >= s.arrival_time].max() <= sc.simulation.goal_tolerance + 0.05


def test_paper_aware_on_eleven_spheres_assembles_keeps_formation_and_the_filter_rarely_acts():
    sc = apply_variant(load_scenario(ELEVEN), VARIANTS["paper-aware"])
    assert sc.planner.limit_aware and sc.filter.kind == "qp"
    r = simulate(sc)
    s = summarize(r.trajectory, sc)
    assert audit_trajectory(r.trajectory, sc, "paper-aware").passed
    assert r.uncertified_steps == 0
    assert s.assembly_time is not None and s.assembly_time <= 3.0
    assert s.formation_error_after_assembly_max <= 0.3
    assert s.settled_time is not None
    assert np.mean(r.trajectory.intervention > 0.01) <= 0.02


def test_the_limit_aware_planner_keeps_the_planner_contract():
    from planners.paper import PaperPlanner
    from test_planner_contract import check_planner

    for segmentation in (True, False):
        sc = load_scenario(ELEVEN).with_overrides(planner={"limit_aware": True, "segmentation": segmentation})
        run = check_planner(PaperPlanner, sc)
        assert np.abs(run.outputs).max() > 0
