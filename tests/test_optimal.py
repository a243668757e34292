"""The whole-flight optimal planner (planners/optimal.py) and its tracking law (planners/tracking.py).

A small world (a leader, one follower, one sphere beside the path) keeps the solves to a
few seconds; the plan is judged by the audit's and the filter's own code, not by the
planner's claims.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from planners.base import Observation
from planners.optimal import OptimalParams, OptimalPlanner, World, build_problem, initial_guess, plan_flight
from planners.paper import PaperPlanner
from planners.tracking import TrackingLaw, delay_bound
from safeform.analysis.audit import audit_trajectory
from safeform.filter import STATUS_OK
from safeform.filter.qp.filter import QPFilter
from safeform.world.scenario import load_scenario, scenario_from_dict
from safeform.sim.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
FAST = dict(knots_assembly=6, knots_flight=18, max_cpu_time=20.0)


def small_world(goal=(4.0, 1.0, 0.5), obstacle=(2.0, 0.9, -0.2), radius=0.3, R_C=3.5):
    """Two agents: a leader flying 4 m and a follower assembling 1 m behind it, one sphere
    next to the straight line (a plan without the filter's braking rows makes the filter
    change it by 0.7 m/s; this one by nothing)."""
    data = load_scenario(ROOT / "scenarios" / "six_formation.yaml").model_dump(by_alias=True)
    data["name"] = "small"
    data["agents"] = [
        {"name": "F1", "role": "follower", "initial_position": [-0.5, 0.6, 0.0], "offset": [-1.0, 0.0, 0.0]},
        {"name": "L", "role": "leader", "initial_position": [0.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.0]},
    ]
    data["topology"] = {"edges": [["F1", "L"]]}
    data["goal"] = list(goal)
    data["obstacles"] = [{"type": "sphere", "center": list(obstacle), "radius": radius}]
    data["limits"]["range_pairs"] = "all"
    data["limits"]["R_C"] = R_C
    data["simulation"].update({"t_max": 8.0, "stop_at_arrival": False})
    data["paper_claims"] = []
    return scenario_from_dict(data)


@pytest.fixture(scope="module")
def small():
    sc = small_world()
    params = OptimalParams(**FAST)
    return sc, params, plan_flight(World.of(sc), params)


def sampled_trajectory(sc, plan, t_end: float) -> Trajectory:
    """The plan flown exactly at dt: p_k = p(k dt), v_k = (p_{k+1} - p_k) / dt."""
    dt = sc.simulation.dt
    steps = int(round(t_end / dt))
    P, V = plan.step_velocities(0.0, dt, steps)
    P = P[:-1]
    T = len(P)
    z = np.zeros(T)
    return Trajectory(t=dt * np.arange(T), p=P, v=V, v_nom=V.copy(), names=np.asarray(sc.names, dtype="U32"),
                      leader=sc.leader, offsets=sc.offsets, dt=dt, filter="none",
                      filter_status=np.zeros(T, np.int8), slack=z, active_rows=np.zeros(T, np.int32),
                      intervention=z, solver_iterations=np.zeros(T, np.int32), solve_time=z,
                      target=np.repeat(np.asarray(sc.goal, float)[None], T, axis=0), subgoal_t=np.zeros(0),
                      subgoals=np.zeros((0, 3)))


class _FastOptimal(OptimalPlanner):
    """The optimal planner with the small grid, for the contract checker (it resets 7 times)."""

    def __init__(self) -> None:
        super().__init__(OptimalParams(**FAST))



def _largest_filter_change(sc, tr) -> float:
    """A fresh QP filter stepped through the sampled plan ``tr``: every step certified
    (asserted), and the largest change it makes to the plan's velocity, m/s."""
    flt = QPFilter()
    flt.reset(sc)
    v_prev = np.zeros((tr.n, 3))
    worst = 0.0
    for k in range(tr.T):
        out = flt.step(tr.p[k], v_prev, tr.v[k])
        assert out.status == STATUS_OK, (k, out)
        worst = max(worst, float(np.abs(out.v - tr.v[k]).max()))
        v_prev = out.v
    return worst

def test_the_planner_keeps_the_nominal_planner_contract():
    from test_planner_contract import check_planner  # the checker every planner passes

    run = check_planner(_FastOptimal, small_world())
    assert np.abs(run.outputs).max() > 0  # it does move
    assert _FastOptimal.name == "optimal" and _FastOptimal.perturbs_leader is False


def test_build_problem_is_inspectable_and_groups_rows_by_kind():
    sc = small_world()
    params = OptimalParams(**FAST)
    w = World.of(sc)
    prob = build_problem(w, params, initial_guess(w, params))
    rows = prob.rows()
    for kind in ("dynamics", "boundary", "obstacle", "obstacle_braking", "separation_braking", "range_braking", "tube"):
        assert rows.get(kind, 0) > 0, kind
    assert prob.g.numel() == len(prob.lbg) == len(prob.ubg) == sum(rows.values())
    t_a, T, plan = prob.unpack(prob.x0)
    assert plan.P.shape == (prob.K + 1, 2, 3) and plan.A.shape == (prob.K, 2, 3)
    assert 0 < t_a < T


def test_the_sampled_plan_passes_the_audit_and_the_filters_own_rows(small):
    sc, params, sol = small
    assert sol.success, sol.to_dict()
    assert sol.T > sol.t_a > 0
    tr = sampled_trajectory(sc, sol.plan, sol.T + 0.5)
    report = audit_trajectory(tr, sc)
    assert report.passed, report.hard_violations()
    # boxes with the planner's margin, and the tube after t_a (the audit only reports it)
    assert np.abs(tr.v).max() <= params.box_margin * np.max(sc.limits.v_max) + 1e-9
    after = tr.t >= sol.t_a
    e = np.linalg.norm(tr.p[after, 0] - tr.p[after, 1] - (sc.offsets[0] - sc.offsets[1]), axis=1)
    assert e.max() <= params.eps_f + 2e-3
    # at rest at the goal
    assert np.linalg.norm(tr.p[-1, sc.leader] - np.asarray(sc.goal)) < 1e-3
    # the filter's own rows: a fresh QP filter passes every step of the plan unchanged
    assert _largest_filter_change(sc, tr) <= 1e-3


def shapes_world():
    """The small world with a rotated box and a cylinder beside the leader's line instead
    of the sphere (their braking rows are about the exact surface, as the filter's)."""
    data = small_world().model_dump(by_alias=True)
    data["name"] = "small_shapes"
    data["obstacles"] = [
        {"type": "box", "center": [1.6, 1.2, 0.4], "size": [0.6, 0.4, 1.2], "rpy": [0.1, 0.0, 0.6]},
        {"type": "cylinder", "center": [3.0, -0.3, 0.0], "radius": 0.2, "height": 2.0},
    ]
    return scenario_from_dict(data)


def test_box_and_cylinder_offsets_are_the_filters_distance_and_normal():
    import casadi as ca
    from planners.optimal import _surface_offset

    w = World.of(shapes_world())
    rng = np.random.default_rng(3)
    for k in range(2):
        P = w.obstacles.centers[k] + rng.uniform(-2.0, 2.0, (400, 3))
        sd, nrm, _ = w.obstacles.surface_distance(P, k)
        P, sd, nrm = P[sd > 0.05], sd[sd > 0.05], nrm[sd > 0.05]
        Q = ca.SX.sym("Q", 3, len(P))
        r = np.asarray(ca.Function("r", [Q], [_surface_offset(w, k, Q)])(P.T), float).T
        dist = np.linalg.norm(r, axis=1)
        np.testing.assert_allclose(dist, sd, atol=2e-3)
        np.testing.assert_allclose(r / dist[:, None], nrm, atol=2e-2)


def test_row_margins_are_the_filters_braking_rows():
    """row_margins' braking margin is braking_speed(h, a_n, dt) - c with the filter's
    barrier (h, n from ObstacleBarriers / SeparationBarriers), and its sign says whether a
    fresh QP filter changes that velocity."""
    from planners.optimal import row_margins
    from safeform.barriers import ObstacleBarriers, SeparationBarriers, braking_speed

    sc = shapes_world()
    w = World.of(sc)
    rng = np.random.default_rng(5)
    M = 600
    P0 = w.obstacles.centers[rng.integers(0, 2, M)] + rng.uniform(-2.5, 2.5, (M, 3))
    u = rng.normal(size=(M, 3))
    P = np.stack([P0, P0 + 1.5 * u / np.linalg.norm(u, axis=1, keepdims=True)], axis=1)  # a pair 1.5 m apart
    V0 = rng.uniform(-3.0, 3.0, (M, 3))
    V = np.clip(np.stack([V0, V0 + rng.uniform(-0.3, 0.3, (M, 3))], axis=1), -2.9, 2.9)
    m = row_margins(w, P, V)
    ob = ObstacleBarriers(w.obstacles, w.R_S)
    a_bf = w.braking_fraction
    for k in range(2):
        for i in range(2):
            bv = ob.evaluate(P[:, i], np.arange(len(P)), np.full(len(P), k))
            c = np.maximum(-np.einsum("mc,mc->m", bv.n, V[:, i]), 0.0)
            want = braking_speed(bv.h, a_bf * np.abs(bv.n) @ w.a_max, w.dt) - c
            np.testing.assert_allclose(m[("obstacle", i, k)][1], want, atol=1e-9)
            np.testing.assert_allclose(m[("obstacle", i, k)][0], bv.h, atol=1e-9)
    W = V[:, 0] - V[:, 1]
    sb = SeparationBarriers(w.R_S)
    for r in range(0, len(P), 37):
        b = sb.evaluate(P[r], np.array([0]), np.array([1]))
        c = max(-float(b.n[0] @ W[r]), 0.0)
        want = float(braking_speed(b.h, a_bf * np.abs(b.n[0]) @ w.a_max, w.dt)[0]) - c
        assert m[("separation", 0, 1)][1][r] == pytest.approx(want, abs=1e-9)
    # the filter agrees: where every row keeps a clear margin the nominal passes, where a
    # braking row is broken by a clear margin the filter changes it (or takes slack)
    flt = QPFilter()
    checked = {True: 0, False: 0}
    for r in range(len(P)):
        cl = min(m[("obstacle", i, k)][0][r] for i in range(2) for k in range(2))
        if cl < 0.05 or m[("separation", 0, 1)][0][r] < 0.05 or m[("range", 0, 1)][0][r] < 0.05:
            continue
        worst = min(min(m[("obstacle", i, k)][1][r] for i in range(2) for k in range(2)), m[("separation", 0, 1)][1][r])
        if abs(worst) < 0.05 or m[("range", 0, 1)][1][r] < 0.5:
            continue
        flt.reset(sc)  # a fresh broad phase for every state
        out = flt.step(P[r], V[r], V[r])  # one step's change is at most a_max dt: broken rows take slack
        changed = out.status != STATUS_OK or float(np.abs(out.v - V[r]).max()) > 1e-9
        assert changed == (worst < 0), (r, worst, out)
        checked[worst < 0] += 1
    assert checked[True] >= 5 and checked[False] >= 5, checked


def test_a_plan_past_a_box_and_a_cylinder_passes_the_filter_unchanged():
    sc = shapes_world()
    params = OptimalParams(**FAST)
    sol = plan_flight(World.of(sc), params)
    assert sol.success, sol.to_dict()
    assert sol.rows["obstacle_braking"] > 0 and sol.dense_check["violated_braking_rows"] == 0
    tr = sampled_trajectory(sc, sol.plan, sol.T + 0.5)
    report = audit_trajectory(tr, sc)
    assert report.passed, report.hard_violations()
    assert _largest_filter_change(sc, tr) <= 1e-3


def test_the_guess_sees_a_tall_tree_as_a_column_not_as_its_enclosing_sphere():
    from planners.optimal import _segment_sphere_clear, guess_obstacles, leader_path

    data = small_world(goal=(8.0, 0.0, 0.0)).model_dump(by_alias=True)
    # a 10 m tree 0.6 m beside the line: its enclosing sphere (radius ~5 m) would send
    # the guess metres around it, or over it
    data["obstacles"] = [{"type": "cylinder", "center": [4.0, 0.6, 3.0], "radius": 0.2, "height": 10.0}]
    w = World.of(scenario_from_dict(data))
    C, R, planar = guess_obstacles(w, (-1.0, 1.0))
    assert planar[0] and R[0] == pytest.approx(0.2) and w.obstacles.radii[0] > 4.9
    way = leader_path(w, w.p0[w.leader], w.goal, 0.3)
    assert len(way) > 2  # the straight line is not clear: the path goes round the trunk
    O = w.rel_offsets
    for i in range(w.n):  # every slot clears the column by the growth
        slot = way + O[i]
        ok = _segment_sphere_clear(slot[:-1], slot[1:], C, R + w.R_S + 0.3 - 1e-6, planar)
        assert ok.all()
    assert np.abs(way[:, 2]).max() < 1e-9 and np.abs(way[:, 1]).max() < 2.0  # round it, in the plane


def test_a_follower_behind_its_slot_reaches_it_in_the_guess():
    """(G1): a follower that starts 0.1 m behind its slot (as the generated worlds place
    them) cannot catch a leader accelerating at the same box; the guess still has it in
    its slot from t_a on, inside the boxes, and the knots keep the dynamics."""
    data = small_world(goal=(8.0, 0.0, 0.0), obstacle=(4.0, 3.0, 0.0)).model_dump(by_alias=True)
    data["agents"][0]["initial_position"] = [-1.1, 0.0, 0.0]  # 0.1 m behind its slot (-1, 0, 0)
    sc = scenario_from_dict(data)
    params = OptimalParams(**FAST)
    w = World.of(sc)
    g = initial_guess(w, params)
    plan, O = g.plan, w.rel_offsets
    after = plan.t >= g.t_a - 1e-9
    slot_err = np.linalg.norm(plan.P[after, 0] - plan.P[after, w.leader] - O[0], axis=1)
    assert slot_err.max() < 1e-6, slot_err.max()
    assert np.allclose(plan.P[0], w.p0) and np.allclose(plan.V[0], 0.0)
    assert (np.abs(plan.V) <= params.box_margin * w.v_max + 1e-9).all()
    assert (np.abs(plan.A) <= params.box_margin * w.a_max + 1e-6).all()
    h = np.diff(plan.t)[:, None, None]
    drift = plan.P[1:] - plan.P[:-1] - h * plan.V[:-1] - 0.5 * h * h * plan.A
    assert np.abs(drift).max() < 0.02, np.abs(drift).max()


def test_pair_braking_rows_are_pruned_to_pairs_that_can_come_close():
    from planners.optimal import select_rows

    data = small_world().model_dump(by_alias=True)
    data["agents"].append({"name": "F2", "role": "follower", "initial_position": [0.0, -2.5, 0.0],
                           "offset": [0.0, -2.5, 0.0]})
    data["topology"] = {"edges": [["F1", "L"], ["F2", "L"]]}
    sc = scenario_from_dict(data)
    params = OptimalParams(**FAST)
    w = World.of(sc)
    sel = select_rows(w, params, initial_guess(w, params).plan)
    N_a, K = params.knots_assembly, params.knots_assembly + params.knots_flight
    near = sel[("separation_braking", 0, 1)]  # F1 - L: 1 m apart in the formation, h = 0.5 m
    far = sel[("separation_braking", 1, 2)]  # L - F2: 2.5 m apart, h = 2 m, no relative motion
    assert near[:K + 1].all()
    assert far[:N_a + 1].all() and not far[N_a + 2:].any()
    # obstacles: a knot's row where the guess's braking margin is below prune_brake_speed
    # or it comes within prune_distance, and no other
    from planners.optimal import plan_samples, row_margins

    P, V = plan_samples(initial_guess(w, params).plan)
    margins = row_margins(w, P, V, params.brake_margin)
    for i in range(w.n):
        dm, bm = row_margins(w, P, V)[("obstacle", i, 0)][0], margins[("obstacle", i, 0)][1]
        want = (bm < params.prune_brake_speed) | (dm < params.prune_distance)
        got = sel.get(("obstacle_braking", i, 0), np.zeros(2 * K + 1, bool))
        assert (got[:K + 1] == want[:K + 1]).all() and not got[K + 1:].any(), i
    # a plan solved with the pruned rows still keeps every pair's braking row at 5 ms
    sol = plan_flight(w, params)
    assert sol.success and sol.dense_check["separation_braking"] >= 0, sol.to_dict()


def test_pruned_obstacle_braking_rows_still_hold_at_every_knot_of_the_plan():
    """Obstacle braking rows the guess keeps by more than prune_brake_speed are left out;
    with a threshold of 1 mm/s rows that bind are left out too: the plan breaks them at a
    knot, the check finds them and the next round adds them. Either way the plan keeps
    every (agent, obstacle) braking row at its knots as the problem writes it (h less
    brake_margin), and the tight plan is the full one."""
    from planners.optimal import row_margins

    sc = small_world(goal=(8.0, 0.0, 0.0), obstacle=(4.0, 0.8, 0.0), radius=0.3)
    w = World.of(sc)
    params = OptimalParams(**FAST)
    full = plan_flight(w, params)
    tight = plan_flight(w, OptimalParams(**(FAST | {"prune_brake_speed": 1e-3, "active_set_rounds": 3})))
    assert full.success and tight.success, (full.to_dict(), tight.to_dict())
    assert tight.rows["obstacle_braking"] < full.rows["obstacle_braking"]
    assert full.rounds == 1 and tight.rounds > 1  # the left-out rows bound: a round brought them back
    for sol in (full, tight):
        m = row_margins(w, sol.plan.P, sol.plan.V, params.brake_margin)
        worst = min(float(bm.min()) for key, (_, bm) in m.items() if key[0] == "obstacle")
        assert worst >= -1e-6, (sol.rounds, worst)
        assert sol.dense_check["pruned_braking_rows_broken"] == 0
    assert tight.T == pytest.approx(full.T, abs=1e-3)


def test_a_feasible_point_at_the_iteration_limit_is_flown_and_an_infeasible_one_is_not(small):
    # IPOPT stopped one iteration before it converges: a point that keeps every row is the
    # plan (converged False); stopped after 2 iterations, far from feasible: no plan
    from planners.optimal import FEASIBLE_VIOLATION

    sc, params, full = small
    assert full.success and full.converged and full.rounds == 1, full.to_dict()
    near = plan_flight(World.of(sc), OptimalParams(**(FAST | {"max_iter": full.iterations - 1})))
    assert near.status == "Maximum_Iterations_Exceeded" and not near.converged
    assert near.constraint_violation <= FEASIBLE_VIOLATION and near.success, near.to_dict()
    assert near.to_dict()["converged"] is False
    report = audit_trajectory(sampled_trajectory(sc, near.plan, near.T + 0.5), sc)
    assert report.passed, report.hard_violations()
    early = plan_flight(World.of(sc), OptimalParams(**(FAST | {"max_iter": 2})))
    assert early.status == "Maximum_Iterations_Exceeded" and early.constraint_violation > FEASIBLE_VIOLATION
    assert not early.success and not early.converged


def test_a_feasible_point_at_the_limit_whose_dense_check_fails_is_no_plan(small, monkeypatch):
    # the same point as above, but the dense check (between the samples) finds an obstacle
    # row violated: a point at a limit is a plan only if the dense check is clean too
    import planners.optimal as optimal

    sc, params, full = small
    real = optimal.dense_check

    def failing(world, params, plan, dt=None):
        out = real(world, params, plan, dt)
        out["violated"] = dict(out["violated"]) | {("obstacle", 0, 0): [3]}
        return out

    monkeypatch.setattr(optimal, "dense_check", failing)
    near = plan_flight(World.of(sc), OptimalParams(**(FAST | {"max_iter": full.iterations - 1})))
    assert near.constraint_violation <= optimal.FEASIBLE_VIOLATION and not near.converged
    assert not near.success


def test_a_nearly_feasible_point_at_the_limit_is_polished_into_a_plan(small):
    # (P): IPOPT stopped a few iterations before it converges, at a point that breaks a row
    # by more than FEASIBLE_VIOLATION but less than POLISH_VIOLATION: without the polish
    # no plan (a fallback), with it one more solve from that point and its multipliers
    # reaches the full solve's plan
    from planners.optimal import FEASIBLE_VIOLATION, POLISH_VIOLATION

    sc, params, full = small
    world = World.of(sc)
    for m in range(full.iterations - 1, max(full.iterations - 16, 1), -1):
        bare = plan_flight(world, OptimalParams(**(FAST | {"max_iter": m, "polish_cpu_time": 0.0})))
        if FEASIBLE_VIOLATION < bare.constraint_violation <= POLISH_VIOLATION:
            break
    else:
        pytest.fail("no stop of the small world's solve lands between the two violations")
    assert bare.status == "Maximum_Iterations_Exceeded" and not bare.success and bare.rounds == 1
    polished = plan_flight(world, OptimalParams(**(FAST | {"max_iter": m})))
    assert polished.success and polished.rounds == 2, polished.to_dict()
    assert polished.constraint_violation <= FEASIBLE_VIOLATION
    assert polished.T == pytest.approx(full.T, abs=1e-3)
    assert polished.iterations - m < m  # the warm start: fewer iterations than the stopped solve
    report = audit_trajectory(sampled_trajectory(sc, polished.plan, polished.T + 0.5), sc)
    assert report.passed, report.hard_violations()


def test_a_replan_is_not_polished(small, monkeypatch):
    # a re-plan that fails keeps the plan it would replace: (P) is for the cold solve only
    import planners.optimal as optimal
    from planners.optimal import FEASIBLE_VIOLATION, POLISH_VIOLATION

    sc, params, full = small
    world = World.of(sc)
    real = optimal.solve_problem
    warm: list[bool] = []

    def recording(prob, params, max_cpu_time=None, x0=None, duals=None):
        warm.append(duals is not None)
        return real(prob, params, max_cpu_time=max_cpu_time, x0=x0, duals=duals)

    monkeypatch.setattr(optimal, "solve_problem", recording)
    start = (world.p0.copy(), np.zeros_like(world.p0))  # the same flight, posed as a re-plan from its start
    for m in range(full.iterations - 1, max(full.iterations - 16, 1), -1):
        warm.clear()
        replan = plan_flight(world, OptimalParams(**(FAST | {"max_iter": m})), start=start)
        if FEASIBLE_VIOLATION < replan.constraint_violation <= POLISH_VIOLATION:
            break
    else:
        pytest.fail("no stop of the re-plan lands where a cold solve would be polished")
    assert replan.status == "Maximum_Iterations_Exceeded" and not replan.success
    assert warm == [False] and replan.rounds == 1, warm


def test_an_infeasible_world_falls_back_to_the_paper_planner_and_says_why():
    # an unreachable tube: the follower sits 1 m behind the leader, R_C = 1.01 m and the
    # planner keeps 0.1 m inside R_C, so the pair can never be within eps_f of its slot
    # (the start, 0.78 m apart, is in range; the scenario itself is valid)
    sc = small_world(R_C=1.01)
    pl = OptimalPlanner(OptimalParams(**(FAST | {"max_cpu_time": 3.0, "clearance_margin": 0.1})))
    with pytest.warns(RuntimeWarning, match="falls back"):
        pl.reset(sc, np.random.default_rng(0))
    assert pl.fallback_reason is not None and "IPOPT status" in pl.fallback_reason
    assert pl.plan_info["fallback_reason"] == pl.fallback_reason
    assert pl.plan_info["initial"]["success"] is False
    assert pl.perturbs_leader
    ref = PaperPlanner()
    ref.reset(sc, np.random.default_rng(0))
    p0 = sc.p0.copy()
    obs = Observation(k=0, t=0.0, p=p0, p_delayed=p0, v=np.zeros_like(p0))
    np.testing.assert_array_equal(pl.step(obs), ref.step(obs))
    np.testing.assert_array_equal(pl.target, ref.target)


def _fly(pl, sc, steps, push=None):
    """A small closed loop around the planner alone (no filter): delayed positions from a
    ring, p += dt u. ``push`` = (step, agent, displacement (3,)). Returns (P, U, observations)."""
    dt, D = sc.simulation.dt, sc.delay_steps
    p = sc.p0.copy()
    ring = np.repeat(p[None], D + 1, axis=0)
    v = np.zeros_like(p)
    P, U, seen = [], [], []
    for k in range(steps):
        if push is not None and k == push[0]:
            p = p.copy()
            p[push[1]] += push[2]
        ring[k % (D + 1)] = p
        obs = Observation(k=k, t=k * dt, p=p.copy(), p_delayed=ring[(k - D) % (D + 1)].copy(), v=v.copy())
        u = pl.step(obs)
        P.append(p.copy())
        U.append(u.copy())
        seen.append(obs)
        p = p + dt * u
        v = u
    return np.array(P), np.array(U), seen


def test_tracking_law_keeps_the_boxes_even_far_off_the_plan(small):
    sc, params, sol = small
    dt = sc.simulation.dt
    v_max, a_max = np.asarray(sc.limits.v_max), np.asarray(sc.limits.a_max)
    law = TrackingLaw(v_max, a_max, dt, sc.delay_steps, 50.0, 2)  # a high gain, to push the limits
    p = sc.p0 + np.array([[1.5, -2.0, 1.0], [0.0, 0.0, 0.0]])  # 2.7 m off the plan
    prev = np.zeros((2, 3))
    for k in range(3000):
        u = law.command(sol.plan, k * dt, p)
        assert np.all(np.abs(u - prev) <= a_max * dt * (1 + 1e-12))
        assert np.all(np.abs(u) <= v_max)
        prev = u
        p = p + dt * u


@pytest.mark.parametrize("feedback_brake, overshoots", [(0.5, False), (1e9, True)])
def test_tracking_feedback_on_the_braking_curve_closes_a_gap_without_overshoot(small, feedback_brake, overshoots):
    # The plan holds still at its end; the agents start 2 m beyond it along x, with the
    # scenario's delay. Capped (T1) they stop at the plan; with the cap out of reach the
    # linear law asks for 10 m/s, gets 3 m/s and overshoots by metres.
    sc, params, sol = small
    dt, D = sc.simulation.dt, sc.delay_steps
    end = sol.plan.P[-1]
    law = TrackingLaw(sc.limits.v_max, sc.limits.a_max, dt, D, params.k_p, 2, feedback_brake)
    p = end + np.array([2.0, 0.0, 0.0])
    ring = [p.copy()] * (D + 1)
    xs = []
    t0 = sol.T + 1.0
    for k in range(8000):
        u = law.command(sol.plan, t0 + k * dt, ring[0])
        p = p + dt * u
        ring = ring[1:] + [p.copy()]
        xs.append(p[:, 0] - end[:, 0])
    xs = np.array(xs)
    if overshoots:
        assert xs.min() < -0.5
    else:
        assert xs.min() > -0.02 and np.abs(xs[-1]).max() < 1e-3


def test_tracking_reads_only_delayed_positions_and_its_own_commands(small):
    sc, params, sol = small
    pl = OptimalPlanner(params)
    pl.reset(sc, np.random.default_rng(0))
    steps = 600
    _, U, seen = _fly(pl, sc, steps)
    assert np.isfinite(U).all()
    # the same observations with the present positions replaced by NaN: same commands
    pl.reset(sc, np.random.default_rng(0))
    nan = np.full_like(sc.p0, np.nan)
    U2 = np.array([pl.step(Observation(k=o.k, t=o.t, p=nan, p_delayed=o.p_delayed, v=o.v)) for o in seen])
    np.testing.assert_array_equal(U, U2)


def test_a_pushed_agent_triggers_a_replan_that_recovers_the_formation(small):
    sc, params, sol = small
    pl = OptimalPlanner(params)
    pl.reset(sc, np.random.default_rng(0))
    dt = sc.simulation.dt
    k_push = int(round(0.5 * (sol.t_a + sol.T) / dt))  # mid-flight, inside the tube
    steps = int(round((sol.T + 3.0) / dt))
    P, U, _ = _fly(pl, sc, steps, push=(k_push, 0, np.array([0.0, 0.0, 0.4])))
    assert len(pl.replans) >= 1, pl.plan_info
    first = pl.replans[0]
    assert first["success"], first
    assert abs(first["t"] - k_push * dt) < 0.05  # re-planned as the delayed data showed the push
    e = np.linalg.norm(P[:, 0] - P[:, 1] - (sc.offsets[0] - sc.offsets[1]), axis=1)
    assert e[k_push + 1] > 0.3  # the push did displace it
    assert e[-1] < 0.05 and np.linalg.norm(P[-1, sc.leader] - np.asarray(sc.goal)) < 0.05
    dv = np.abs(np.diff(U, axis=0))
    assert np.all(dv <= np.asarray(sc.limits.a_max) * dt * (1 + 1e-12))


@pytest.mark.parametrize("factor, stable", [(0.9, True), (1.1, False)])
def test_delay_bound_separates_stable_from_unstable(factor, stable):
    params = OptimalParams(k_p=5.0)
    tau_max = delay_bound(params)
    assert tau_max == pytest.approx(math.pi / (2 * 5.0))
    tau = factor * tau_max
    h = tau / 200
    D = 200
    e = np.ones(D + 1)  # history of e on [-tau, 0]
    hist = list(e)
    for _ in range(int(40.0 / h)):
        hist.append(hist[-1] - h * params.k_p * hist[-1 - D])
    tail = np.abs(np.array(hist[-int(5.0 / h):])).max()
    if stable:
        assert tail < 0.05
    else:
        assert tail > 1.0


def test_pair_distance_rows_the_tube_implies_are_left_out_and_still_hold(small):
    """After assembly the tube (at knots and midpoints) bounds a pair's distance and
    relative speed (tube_implied): those separation and range rows are not built, and
    the plan keeps them anyway, with the bounds the pruning relies on."""
    from planners.optimal import select_rows, tube_implied

    sc, params, sol = small
    w = World.of(sc)
    g = initial_guess(w, params)
    N_a, K = params.knots_assembly, params.knots_assembly + params.knots_flight
    implied = tube_implied(w, params, g.plan)
    flight = np.zeros(2 * K + 1, bool)
    flight[N_a:K + 1] = flight[K + 1 + N_a:] = True
    assert (implied[("separation", 0, 1)] == flight).all()  # 1 m apart, eps_f 0.03: all of the flight
    assert (implied[("range", 0, 1)] == flight).all()  # R_C 3.5 m
    sel = select_rows(w, params, g.plan)
    assert not (sel[("separation", 0, 1)] & flight).any() and sel[("separation", 0, 1)].any()
    assert sel[("separation_braking", 0, 1)][:K + 1].all()  # the braking rows stay
    # the plan: in the tube, so within e of the slots' distance, and the relative speed
    # at the flight's knots within 8 e / h; the dense check's separation margin is kept
    assert sol.success and sol.dense_check["separation"] >= 0 and sol.dense_check["range"] >= 0
    plan, e = sol.plan, params.eps_f  # the leader is one of the pair
    o = float(np.linalg.norm(w.rel_offsets[0] - w.rel_offsets[1]))
    ts = np.linspace(sol.t_a, sol.T, 2000)
    P, _ = plan.sample(ts)
    d = np.linalg.norm(P[:, 0] - P[:, 1], axis=1)
    h = np.diff(plan.t)[N_a:]
    W = np.linalg.norm(plan.V[N_a:-1, 0] - plan.V[N_a:-1, 1], axis=1)
    assert (W <= 8 * e / h + 1e-6).all()
    assert d.min() >= o - 2 * e - 1e-6 and d.max() <= o + 2 * e + 1e-6  # between samples too (loosely)


def test_the_rows_a_widened_or_squeezed_tube_implies_are_fewer(small):
    """tube_implied reads the widest tube the schedules (O5s) and (O5w) can give: with the
    squeeze or the widening on, the rows it leaves out are a subset of the rigid tube's,
    and a pair whose slots' margin the wider tube eats is built again."""
    from planners.optimal import tube_implied

    sc, params, _ = small
    w = World.of(sc)
    g = initial_guess(w, params)
    rigid = tube_implied(w, params, g.plan)
    for change in ({"squeeze": 0.5}, {"tube_widen": 0.5}):
        wide = tube_implied(w, params.model_copy(update=change), g.plan)
        assert all((wide[k] <= rigid[k]).all() for k in rigid)
        assert sum(int(v.sum()) for v in wide.values()) < sum(int(v.sum()) for v in rigid.values()), change


def test_solver_threads_pins_casadis_openblas():
    """IPOPT's CPU limit counts every thread: the BLAS under MUMPS is held to the threads
    asked for (casadi's own OpenBLAS, read back through its getter)."""
    import ctypes
    import glob
    import os

    import casadi as ca

    from planners.optimal import set_solver_threads

    libs = sorted(glob.glob(os.path.join(os.path.dirname(ca.__file__), "libcasadi-tp-openblas.so*")))
    if not libs:
        pytest.skip("this casadi build ships no OpenBLAS of its own")
    lib = ctypes.CDLL(libs[0])
    before = lib.openblas_get_num_threads()
    try:
        lib.openblas_set_num_threads(2)
        assert set_solver_threads(1)
        assert lib.openblas_get_num_threads() == 1
    finally:
        lib.openblas_set_num_threads(before)
