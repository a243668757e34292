"""planner.limit_aware: the paper's planner inside the limits by itself ((A1)-(A12), planners/paper.py).

The paper as written stays the default (its trajectory is pinned in test_architecture).
Each equation has a test below that fails without it: the crafted-state tests read the
command before the clamp (A5) and the clamp's step from ``PaperPlanner._aware_command``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import pytest

from planners import paper as paper_module
from planners.base import Observation
from planners.paper import PaperPlanner
from safeform.analysis.audit import audit_trajectory
from safeform.barriers import braking_speed
from safeform.analysis.metrics import summarize
from safeform.sim.loop import simulate
from safeform.workflows.compare import VARIANTS, apply_variant
from safeform.world import load_scenario

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"
SIX = ROOT / "scenarios" / "six_formation.yaml"
X0 = np.array([2.0, 2.0, 0.0])  # eleven_spheres' leader start; the goal is (20, 20, 10)


def _aware_planner(sc=None, **planner):
    """A limit-aware paper planner on eleven_spheres without obstacles (unless ``sc`` is
    given) and without agent repulsion, so that only the equation under test acts."""
    if sc is None:
        sc = load_scenario(ELEVEN).with_overrides(
            obstacles=[], planner={"limit_aware": True, "repel_agents": False, **planner})
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    return pl, sc


def _slots(sc, x0, shift=None):
    """Every agent at its slot about a leader at x0, follower rows moved by ``shift``."""
    p = np.asarray(x0, float) + sc.offsets
    if shift is not None:
        p = p + shift
    return p


def _command(pl, p, p_before=None, v=None, k=1):
    """Step ``pl`` at positions p (one step at p_before first, for delayed velocities);
    returns (command before the clamp, the clamp's step, the nominal)."""
    seen = {}
    inner = pl._aware_command

    def spy(*args):
        seen["out"] = inner(*args)
        return seen["out"]

    pl._aware_command = spy
    dt = pl.dt
    v = np.zeros_like(p) if v is None else v
    if p_before is not None:
        pl.step(Observation(k=k - 1, t=(k - 1) * dt, p=p_before, p_delayed=p_before, v=v))
    nominal = pl.step(Observation(k=k, t=k * dt, p=p, p_delayed=p, v=v))
    command, step = seen["out"]
    return command, step, nominal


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
    # the paper's own claim for its planner: the leader at the goal at about 11.3 s
    assert s.settled_time is not None and s.settled_time <= 11.3
    assert np.mean(r.trajectory.intervention > 0.01) <= 0.02


def test_the_limit_aware_planner_keeps_the_planner_contract():
    from planners.paper import PaperPlanner
    from test_planner_contract import check_planner

    for segmentation in (True, False):
        sc = load_scenario(ELEVEN).with_overrides(planner={"limit_aware": True, "segmentation": segmentation})
        run = check_planner(PaperPlanner, sc)
        assert np.abs(run.outputs).max() > 0


def test_A1_consensus_follows_the_braking_curve_to_the_slot():
    pl, sc = _aware_planner()
    e = 0.02  # F1 (row 0) 2 cm behind its slot along x: (26) alone asks for ~0.44 m/s
    shift = np.zeros((sc.n, 3))
    shift[0, 0] = -e
    command, _, _ = _command(pl, _slots(sc, X0, shift))
    assert command[0, 0] == pytest.approx(np.sqrt(2 * paper_module.AWARE_RELATIVE_SHARE * sc.limits.a_max[0] * e))


def test_A2_the_leader_velocity_is_fed_forward_to_the_followers():
    pl, sc = _aware_planner()
    v0 = np.array([1.0, -0.5, 0.25])
    before = _slots(sc, X0)
    command, _, _ = _command(pl, before + v0 * pl.dt, p_before=before)  # everyone at its slot, moving with v0
    followers = [i for i in range(sc.n) if i != sc.leader]
    assert np.allclose(command[followers], v0, atol=1e-9)


def test_A3_the_leader_command_is_held_to_its_braking_curve_to_the_goal():
    pl, sc = _aware_planner()
    d = 0.5
    x0 = np.asarray(sc.goal) - d
    shift = np.zeros((sc.n, 3))
    shift[:, 0] = 1.0  # every follower 1 m ahead along x: (24)'s feedback pulls the leader at 3 m/s
    shift[sc.leader] = 0.0
    command, _, _ = _command(pl, _slots(sc, x0, shift))
    cap = np.sqrt(2 * paper_module.AWARE_GOAL_SHARE * np.asarray(sc.limits.a_max) * d)
    assert np.all(command[sc.leader] <= cap + 1e-12)
    assert command[sc.leader, 0] == pytest.approx(cap[0])


def test_A4_closing_speed_on_an_obstacle_stays_within_the_filter_braking_curve():
    R_O = 0.25
    sc = load_scenario(ELEVEN).with_overrides(
        obstacles=[{"type": "sphere", "center": (X0 + [3.0, 0.0, 0.0]).tolist(), "radius": R_O}],
        planner={"limit_aware": True, "repel_agents": False, "segmentation": False})
    pl, _ = _aware_planner(sc)
    command, _, _ = _command(pl, _slots(sc, X0))
    h = 3.0 - R_O - sc.limits.R_S
    a = paper_module.AWARE_OBSTACLE_SHARE * sc.filter.braking_fraction * sc.limits.a_max[0]
    c = braking_speed(h - paper_module.AWARE_OBSTACLE_MARGIN, a, pl.dt)
    L = sc.leader
    assert command[L, 0] == pytest.approx(float(c))  # the closing part, along the normal -x
    assert command[L, 1] == pytest.approx(sc.limits.v_max[1])  # the tangent is kept


def test_A6_only_a_follower_that_must_gain_on_the_leader_holds_back_its_acceleration():
    a_dt = 1.0 * 0.001
    share = paper_module.AWARE_RELATIVE_SHARE
    # F1 0.1 m behind its slot along x, at rest: it must gain on the leader speeding up along +x
    pl, sc = _aware_planner()
    shift = np.zeros((sc.n, 3))
    shift[0, 0] = -0.1
    _, step, nominal = _command(pl, _slots(sc, X0, shift))
    assert step[sc.leader, 0] == pytest.approx(a_dt * (1 - share))
    assert nominal[sc.leader, 0] == pytest.approx(a_dt * (1 - share))
    # F1 0.1 m ahead of its slot: it falls back, the leader keeps the whole box
    pl, sc = _aware_planner()
    shift[0, 0] = 0.1
    _, step, _ = _command(pl, _slots(sc, X0, shift))
    assert step[sc.leader, 0] == pytest.approx(a_dt)
    # F1 on its slot but moving back at 0.3 m/s relative: its stopping distance counts
    pl, sc = _aware_planner()
    before = _slots(sc, X0)
    now = before.copy()
    now[0, 0] -= 0.3 * pl.dt
    _, step, _ = _command(pl, now, p_before=before)
    assert step[sc.leader, 0] == pytest.approx(a_dt * (1 - share))


def test_A7_the_leader_drops_its_sub_goal_once_the_goal_is_in_sight(monkeypatch):
    monkeypatch.setattr(paper_module, "AWARE_ROUTE", False)  # section 5.4's sub-goals, not (A11)'s route
    sc = apply_variant(load_scenario(ELEVEN), VARIANTS["paper-aware"])
    pl, _ = _aware_planner(sc)
    goal = np.asarray(sc.goal, float)
    assert not np.allclose(pl.target, goal)  # the cluster is in the way from the start
    x0 = np.array([20.0, 20.0, 0.0])  # from below the goal the segment meets no sphere
    _command(pl, _slots(sc, x0), k=paper_module.AWARE_SIGHT_EVERY)
    assert np.allclose(pl.target, goal)


def test_A8_the_leader_is_attracted_at_the_speed_of_the_box_not_at_k_att_d0():
    pl, sc = _aware_planner()
    command, _, _ = _command(pl, _slots(sc, X0))
    # (13) would give k_att d0 = 4 m/s along (18, 18, 10): (2.64, 2.64, 1.47) m/s
    assert np.allclose(command[sc.leader], sc.limits.v_max)


def test_A8_on_a_sub_goal_the_leader_brakes_only_on_the_axes_where_the_route_turns(monkeypatch):
    monkeypatch.setattr(paper_module, "AWARE_ROUTE", False)  # section 5.4's sub-goals, not (A11)'s route
    sc = apply_variant(load_scenario(ELEVEN), VARIANTS["paper-aware"])
    pl, _ = _aware_planner(sc)
    T, S, g = pl.target, sc.p0[sc.leader], np.asarray(sc.goal, float)
    turns = (T - S) * (g - T) < 0
    assert turns.tolist() == [False, False, True]  # below the cluster: x and y go on, z turns back up
    x = T - 0.02 * np.sign(T - S)  # 2 cm short of the sub-goal on every axis
    att = pl._leader_attraction(x)
    assert att[0] == pytest.approx(sc.limits.v_max[0]) and att[1] == pytest.approx(sc.limits.v_max[1])
    assert att[2] == pytest.approx(np.sign(T[2] - S[2]) * np.sqrt(2 * paper_module.AWARE_GOAL_SHARE * 0.02))


def test_paper_aware_on_six_formation_assembles_without_violations():
    sc = apply_variant(load_scenario(SIX), VARIANTS["paper-aware"])
    r = simulate(sc)
    s = summarize(r.trajectory, sc)
    assert audit_trajectory(r.trajectory, sc, "paper-aware").passed
    assert r.uncertified_steps == 0
    assert s.assembly_time is not None and s.formation_error_after_assembly_max <= 0.1


def test_A10_lagging_followers_slow_the_leader_by_at_most_kappa_of_its_attraction():
    pl, sc = _aware_planner()
    shift = np.zeros((sc.n, 3))
    shift[:, 0] = -3.0  # every follower 3 m behind its slot: (24)'s feedback alone pulls back at ~3 m/s per link
    shift[sc.leader] = 0.0
    p = _slots(sc, X0, shift)
    command, _, _ = _command(pl, p)
    att = pl._leader_attraction(p[sc.leader])
    assert att[0] > 0
    assert command[sc.leader, 0] == pytest.approx((1 - paper_module.AWARE_FEEDBACK_SHARE) * att[0])


def _wall_with_gap(sc):
    """A wall of trees across the start-goal line of a generated forest scenario, with one gap at y = 2.5 m."""
    x = 8.0
    trees = [{"type": "cylinder", "center": [x, float(y), 5.0], "radius": 0.3, "height": 10.0}
             for y in np.arange(-8.0, 8.01, 0.6) if abs(y - 2.5) > 0.9]
    return sc.with_overrides(obstacles=trees)


def _forest_scenario(**planner):
    from safeform.world.generate import GenerateParams, generate_scenario
    from safeform.world.scenario import scenario_from_dict

    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="forest", seed=0, density=0.0, agents=4,
                                                             formation="wedge", length=16.0)))
    return _wall_with_gap(sc).with_overrides(planner={"limit_aware": True, "subgoal_clearance": 1.0, **planner})


def test_A11_the_route_replaces_section_5_4_only_among_columns():
    pl, _ = _aware_planner(apply_variant(load_scenario(ELEVEN), VARIANTS["paper-aware"]))
    assert pl._route is None and pl.spheres  # eleven_spheres: the paper's sub-goals
    pl = PaperPlanner()
    pl.reset(_forest_scenario(), np.random.default_rng(0))
    assert pl._route is not None
    assert np.allclose(pl.target, pl._route.waypoints[1])


def test_A11_the_route_threads_the_gap_and_keeps_its_clearance():
    from planners.segmentation import ROUTE_FREE, plan_route
    from safeform.world.geometry import ObstacleSet

    sc = _forest_scenario()
    obs = ObstacleSet.from_scenario(sc)
    route = plan_route(obs, sc.limits.R_S, sc.p0[sc.leader], sc.goal, (3.0, 3.0))
    assert route is not None
    W = route.waypoints
    assert np.allclose(W[0], sc.p0[sc.leader]) and np.allclose(W[-1], sc.goal)
    # the exact clearance (the audit's shapes) along every leg, sampled every 5 cm
    for a, b in zip(W[:-1], W[1:]):
        s = np.linspace(0, 1, int(np.linalg.norm(b - a) / 0.05) + 2)[:, None]
        assert obs.clearance(a + s * (b - a), sc.limits.R_S).min() > ROUTE_FREE - 0.5 * route.step
    # it crosses the wall (x = 8) through the gap
    k = int(np.argmax(W[:, 0] > 8.0))
    y = W[k - 1, 1] + (8.0 - W[k - 1, 0]) * (W[k, 1] - W[k - 1, 1]) / (W[k, 0] - W[k - 1, 0])
    assert abs(y - 2.5) < 0.6


def test_A11_the_leader_passes_the_wall_and_settles_where_section_5_4_stops_in_front_of_it():
    sc = _forest_scenario().with_overrides(filter={"kind": "qp"}, simulation={"t_max": 25.0})
    r = simulate(sc)
    assert r.settled_time is not None
    assert audit_trajectory(r.trajectory, sc, "wall").passed


def test_A12_the_slide_turns_the_repulsion_along_the_route_direction():
    sc = _forest_scenario()
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    assert pl._route is not None
    p = np.array([[7.3, 0.0, 3.0]])  # in front of the wall, the gap at y = 2.5 to its left
    F = np.array([[-2.0, 0.0, 0.0]])  # the wall pushes straight back
    s = pl._slide(p, F)[0]
    assert s @ F[0] == pytest.approx(0.0, abs=1e-12)  # across the repulsion
    assert np.linalg.norm(s) == pytest.approx(2.0)  # as strong as it
    assert s[1] > 1.0  # towards the gap
    assert np.allclose(pl._slide(p, np.zeros((1, 3))), 0.0)  # nothing without a repulsion




def _a13_positions(sc, f2_ahead):
    """F1 (row 0) 0.2 m ahead of its slot along x, F2 (row 1, F1's neighbour) ``f2_ahead`` m ahead of its own."""
    shift = np.zeros((sc.n, 3))
    shift[0, 0] = 0.2
    shift[1, 0] = f2_ahead
    return _slots(sc, X0, shift)


def test_A13_consensus_does_not_drive_a_follower_away_from_its_slot(monkeypatch):
    # F2 0.6 m ahead: (26) pulls F1 on towards it along x, away from F1's own slot
    monkeypatch.setattr(paper_module, "AWARE_TOWARD_SLOT", False)
    pl, sc = _aware_planner()
    p = _a13_positions(sc, 0.6)
    links = [np.linalg.norm(p[0] - p[j]) for j in np.flatnonzero(sc.adjacency[0])]
    assert max(links) < sc.limits.R_C - paper_module.AWARE_STRETCH_MARGIN  # no link stretched
    command, _, _ = _command(pl, p)
    assert command[0, 0] > 0.1  # the paper's consensus: F1 moves on, away from its slot
    monkeypatch.setattr(paper_module, "AWARE_TOWARD_SLOT", True)
    pl, sc = _aware_planner()
    command, _, _ = _command(pl, p)
    assert command[0, 0] == 0.0  # (A13): that axis of the consensus is dropped (at rest, nothing else acts)


def test_A13_a_stretched_link_keeps_the_consensus_two_sided(monkeypatch):
    monkeypatch.setattr(paper_module, "AWARE_TOWARD_SLOT", True)
    pl, sc = _aware_planner()
    p = _a13_positions(sc, 1.5)  # the F1-F2 link 2.5 m long, past R_C - m_s
    assert np.linalg.norm(p[0] - p[1]) > sc.limits.R_C - paper_module.AWARE_STRETCH_MARGIN
    command, _, _ = _command(pl, p)
    assert command[0, 0] > 0.1  # F1 is drawn on towards F2, keeping the range


def test_A13_keeps_the_consensus_that_drives_a_follower_towards_its_slot(monkeypatch):
    # F1 0.2 m behind its slot, F2 at its own: (26) pulls F1 forward, towards its slot,
    # and (A13) keeps that axis as the paper has it
    pl, sc = _aware_planner()
    shift = np.zeros((sc.n, 3))
    shift[0, 0] = -0.2
    p = _slots(sc, X0, shift)
    monkeypatch.setattr(paper_module, "AWARE_TOWARD_SLOT", False)
    off, _, _ = _command(pl, p)
    monkeypatch.setattr(paper_module, "AWARE_TOWARD_SLOT", True)
    pl, sc = _aware_planner()
    on, _, _ = _command(pl, p)
    assert off[0, 0] > 0.1
    assert on[0, 0] == off[0, 0]
