"""The OSQP safety filter: pass-through, analytic projection, cvxpy reference, boxes, slack, fallback."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safeform.barriers import braking_speed
from safeform.filter import STATUS_FALLBACK, STATUS_OK, STATUS_SLACK
from safeform.filter.base import REASON_NOMINAL, REASON_SOLVER_STATUS
from safeform.filter.qp.filter import MARGIN_Z, QPFilter, braking_fallback
from safeform.filter.reference import ParametricReference, solve_reference
from safeform.world.scenario import load_scenario, scenario_from_dict

DT = 0.001


def one_agent(position, obstacles=(), **filter_kw) -> object:
    """A one-QUAV scenario (limits of the paper) with sphere obstacles of R_O = 0.25 m."""
    return scenario_from_dict({
        "name": "one",
        "agents": [{"name": "L", "role": "leader", "initial_position": list(position), "offset": [0, 0, 0]}],
        "topology": {"edges": []},
        "goal": [50, 0, 0],
        "obstacles": [{"type": "sphere", "center": list(c), "radius": 0.25} for c in obstacles],
        "limits": {"v_max": [3, 3, 3], "a_max": [1, 1, 1], "R_S": 0.25, "R_C": 3.5},
        "planner": {"alpha": 0.5, "gamma": 4, "beta": 4, "tau": 0.0, "k_att": 2, "k_rep": 0.0002,
                    "d0": 2, "d_max": 1, "v_min": 0.01, "lambda": 0.05, "subgoal_tolerance": 0.5},
        "simulation": {"dt": DT, "t_max": 1.0},
        "filter": {"kind": "qp", **filter_kw},
    })


def fresh(sc) -> QPFilter:
    f = QPFilter()
    f.reset(sc)
    return f


def test_safe_nominal_passes_unchanged():
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    f = fresh(sc)
    rng = np.random.default_rng(1)
    v = rng.uniform(-0.2, 0.2, (sc.n, 3))
    v_nom = v + rng.uniform(-0.9e-3, 0.9e-3, (sc.n, 3))  # inside the acceleration box
    out = f.step(sc.p0, v, v_nom)
    assert out.status == STATUS_OK
    np.testing.assert_allclose(out.v, v_nom, atol=1e-6)


def test_without_binding_rows_the_qp_is_the_paper_clamp():
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    f = fresh(sc)
    v = np.full((sc.n, 3), 0.5)
    v_nom = np.array([[3.0, -2.0, 0.5004], [10.0, 0.2, -7.0], [0.5, 0.5, 0.5], [-1.0, 4.0, 0.0]])
    out = f.step(sc.p0, v, v_nom)
    clamp = np.clip(v + np.clip(v_nom - v, -1e-3, 1e-3), -3, 3)
    np.testing.assert_allclose(out.v, clamp, atol=1e-7)


def test_single_active_row_gives_the_analytic_projection():
    # Obstacle at the origin, R = R_O + R_S = 0.5; the QUAV at x = 0.51 (h = 0.01 m)
    # approaches along -x just faster than braking at a_brake allows: v_x >= -c_max(h) (n = +x). The
    # nominal asks for a little more approach plus a sideways component; the projection
    # onto the half-space moves only v_x, to exactly -c_max(h) + margin.
    sc = one_agent([0.51, 0, 0], obstacles=[(0, 0, 0)])
    f = fresh(sc)
    c_max = float(braking_speed(np.array(0.01), f.limits.a_brake, DT))
    v = np.array([[-c_max - 0.0002, 0.0, 0.0]])
    v_nom = v + np.array([[-0.0003, 0.0004, -0.0002]])
    out = f.step(np.array([[0.51, 0, 0]]), v, v_nom)
    expected = v_nom.copy()
    expected[0, 0] = -c_max + MARGIN_Z * 1.0 * DT
    assert out.status == STATUS_OK
    np.testing.assert_allclose(out.v, expected, atol=1e-7)
    # the row that moved v_x is the obstacle's braking bound (the approach is too fast)
    assert f.binding_kinds(out.v, 0) == {"obstacle_braking"}
    assert f.binding_kinds(np.array([[0.5, 0.0, 0.0]]), 0) == set()  # moving away: nothing binds


def random_state(sc, rng, tight: float = 0.5):
    """A random, recoverable state of the scenario's agents among its obstacles.

    Positions clear of obstacles and of each other (pulled together by ``tight`` so that
    pair rows matter), a random nominal, and a random velocity scaled down until it keeps
    every safety row: then z = 0 is a slack-free feasible point and the QP's answer is
    unique and slack-free, so the two solvers must agree on it.
    """
    n = sc.n
    c = np.array([o.center for o in sc.obstacles])
    while True:
        p = rng.uniform([4, 4, 1], [9, 9, 5], (n, 3))
        p = p[0] + (p - p[0]) * tight
        clear = (np.linalg.norm(p[:, None] - c[None], axis=2) > 0.52).all()
        d = np.linalg.norm(p[:, None] - p[None], axis=2)[~np.eye(n, dtype=bool)]
        if clear and (d > 0.52).all() and (d < 3.4).all():
            break
    v_nom = rng.uniform(-6, 6, (n, 3))
    v_dir = rng.uniform(-3, 3, (n, 3))
    f = fresh(sc)
    for scale in (1.0, 0.5, 0.25, 0.1, 0.03, 0.0):
        v = v_dir * scale
        rows = f.build(p, v, v_nom).rows
        if np.all(rows.lhs_now[rows.active] >= rows.b[rows.active] + 1e-5):
            return p, v, v_nom
    raise AssertionError("no recoverable velocity found")


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_osqp_matches_cvxpy_reference(seed):
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    rng = np.random.default_rng(seed)
    p, v, v_nom = random_state(sc, rng)
    f = fresh(sc)
    out = f.step(p, v, v_nom)
    qp = f.build(p, v, v_nom)
    ref = solve_reference(v, v_nom, qp.rows, f.limits)
    assert out.status == STATUS_OK
    np.testing.assert_allclose(out.v, ref, atol=1e-5)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.floats(0.3, 1.0))
def test_output_always_in_the_boxes_and_finite(seed, spread):
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    rng = np.random.default_rng(seed)
    p = rng.uniform([4, 4, 1], [9, 9, 5], (sc.n, 3))
    p = p[0] + (p - p[0]) * spread  # may be unsafe: inside obstacles, too close
    v = rng.uniform(-3, 3, (sc.n, 3))
    v_nom = rng.normal(0, 50, (sc.n, 3))
    out = fresh(sc).step(p, v, v_nom)
    assert np.all(np.isfinite(out.v))
    assert np.all(np.abs(out.v) <= 3 + 1e-12)
    assert np.all(np.abs(out.v - v) <= 1e-3 * (1 + 1e-9))


def test_unrecoverable_approach_uses_slack_and_is_marked():
    # 3 m/s straight at an obstacle 1 cm away: no acceleration can stop in time.
    sc = one_agent([0.51, 0, 0], obstacles=[(0, 0, 0)])
    f = fresh(sc)
    v = np.array([[-3.0, 0.0, 0.0]])
    out = f.step(np.array([[0.51, 0, 0]]), v, np.array([[-3.0, 0, 0]]))
    assert out.status == STATUS_SLACK
    assert out.slack > 0
    np.testing.assert_allclose(out.v, [[-2.999, 0, 0]], atol=1e-9)  # strongest braking on x


def test_a_failing_solver_brakes_and_is_marked():
    # a solver stub in place of OSQP (QPFilter(solver=...)): the production code path
    import osqp

    class Infeasible:
        def __init__(self, *a, **k):
            pass

        def update(self, *a):
            pass

        def solve(self):
            return None, int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE), 7

    sc = one_agent([0.51, 0, 0], obstacles=[(0, 0, 0)])
    f = QPFilter(solver=Infeasible)
    f.reset(sc)
    c_max = float(braking_speed(np.array(0.01), f.limits.a_brake, DT))
    v = np.array([[-c_max - 0.0002, 0.0, 0.0005]])
    out = f.step(np.array([[0.51, 0, 0]]), v, v + np.array([[-0.0003, 0.0004, -0.0002]]))
    assert out.status == STATUS_FALLBACK and out.reason == REASON_SOLVER_STATUS and out.iterations == 7
    np.testing.assert_allclose(out.v, braking_fallback(v, f.limits))
    np.testing.assert_allclose(out.v, [[-c_max - 0.0002 + 0.001, 0.0, 0.0]])
    after = f.step(np.array([[0.6, 0, 0]]), np.zeros((1, 3)), np.zeros((1, 3)))  # no row binds: no solver
    assert after.status == STATUS_OK and after.reason == 0


def test_nan_nominal_never_leaks_out():
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    f = fresh(sc)
    v = np.zeros((sc.n, 3))
    v_nom = np.full((sc.n, 3), np.nan)
    out = f.step(sc.p0, v, v_nom)
    assert np.all(np.isfinite(out.v))
    assert out.status == STATUS_FALLBACK and out.reason == REASON_NOMINAL


def test_parametric_cvxpy_matches_too():
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    rng = np.random.default_rng(7)
    p, v, v_nom = random_state(sc, rng)
    f = fresh(sc)
    out = f.step(p, v, v_nom)
    qp = f.build(p, v, v_nom)
    ref = ParametricReference(sc.n, qp.rows.layout.M, solver="CLARABEL")
    np.testing.assert_allclose(ref.solve(v, v_nom, qp.rows, f.limits), out.v, atol=1e-5)


@pytest.mark.parametrize("kind", ["range", "separation"])
def test_pair_rows_hold_along_a_closed_loop(kind):
    # Two QUAVs pushed apart (range) or together (separation) by their nominal at full
    # speed: the filter must keep the pair inside [2 R_S, R_C] at every step.
    sc = load_scenario("scenarios/eleven_spheres.yaml").with_overrides(obstacles=[])
    f = fresh(sc)
    p = sc.p0.copy()
    v = np.zeros((sc.n, 3))
    direction = p[0] - p[2]
    direction /= np.linalg.norm(direction)
    push = 3.0 * direction if kind == "range" else -3.0 * direction
    worst_sep, worst_range = np.inf, -np.inf
    for _ in range(4000):
        v_nom = np.zeros((sc.n, 3))
        v_nom[0], v_nom[2] = push, -push
        out = f.step(p, v, v_nom)
        assert out.status == STATUS_OK
        p = p + DT * out.v
        v = out.v
        d = np.linalg.norm(p[0] - p[2])
        worst_sep, worst_range = min(worst_sep, d), max(worst_range, d)
    assert worst_sep > 0.5
    assert worst_range < 3.5


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_rows_are_built_from_the_barrier_functions(seed):
    # The hot path computes h and its Jacobian inline for speed; safeform.barriers is the
    # readable definition. Both must agree on every CBF row of a random state.
    from safeform.barriers import ObstacleBarriers, RangeBarriers, SeparationBarriers
    from safeform.filter.qp.filter import OBSTACLE, RANGE, SEPARATION, safety_rows

    sc = load_scenario("scenarios/eleven_spheres.yaml")
    rng = np.random.default_rng(seed)
    p, v, _ = random_state(sc, rng)
    f = fresh(sc)
    f.build(p, v, v)
    # every obstacle slot filled (the broad phase would leave far obstacles out)
    d = np.linalg.norm(p[:, None] - f.obstacles.centers[None], axis=2)
    cand = np.argsort(d, axis=1)[:, : f.layout.K_obs]
    rows = safety_rows(p, v, f.layout, f.limits, f.obstacles, candidates=cand)
    lay = rows.layout
    obs = (lay.kind == OBSTACLE) & rows.active
    assert obs.sum() == sc.n * f.layout.K_obs
    ob = ObstacleBarriers(f.obstacles, sc.limits.R_S).evaluate(p, lay.i[obs], rows.obstacle[obs])
    np.testing.assert_allclose(rows.h[obs], ob.h, atol=1e-12)
    np.testing.assert_allclose(rows.Ji[obs], ob.n, atol=1e-12)
    for kind, barrier, sign in ((SEPARATION, SeparationBarriers(sc.limits.R_S), 1.0),
                                (RANGE, RangeBarriers(sc.limits.R_C), -1.0)):
        m = lay.kind == kind
        bv = barrier.evaluate(p, lay.i[m], lay.j[m])
        np.testing.assert_allclose(rows.h[m], bv.h, atol=1e-12)
        if kind == SEPARATION:  # range CBF rows use SPEC's sufficient row, not -n
            np.testing.assert_allclose(rows.Ji[m], sign * bv.n, atol=1e-12)
            np.testing.assert_allclose(rows.Jj[m], -sign * bv.n, atol=1e-12)


def test_many_agents_pair_rows_come_in_time():
    # n > 30: pairs are searched every PAIR_REFRESH steps, not all laid out; the flight
    # must still keep every limit (the audit judges the trajectory) with few OSQP setups
    from safeform.analysis.audit import audit_trajectory
    from safeform.workflows.bench import scaling_scenario
    from safeform.filter.qp.filter import PAIR_REFRESH
    from safeform.sim.loop import simulate

    sc = scaling_scenario(40, load_scenario("scenarios/eleven_spheres.yaml"), 0.6)
    f = QPFilter()
    res = simulate(sc, safety_filter=f)
    assert not f._all_pairs and len(f.layout.pairs) < 40 * 39 // 2
    assert f.setups <= res.trajectory.T // PAIR_REFRESH + 1
    assert audit_trajectory(res.trajectory, sc).passed


@pytest.mark.slow
def test_a_fast_formation_in_dense_clutter_never_needs_slack():
    # 100 agents at up to 3.7 m/s into the bench's 200-sphere corridor: an obstacle ahead
    # must enter the rows while braking for it is still possible (with 6 rows from a pool
    # of the 4 K nearest centres, 474 of these 3000 steps needed slack on braking rows)
    from safeform.analysis.audit import audit_trajectory
    from safeform.workflows.bench import scaling_scenario
    from safeform.sim.loop import simulate

    sc = scaling_scenario(100, load_scenario("scenarios/eleven_spheres.yaml"), 3.0, n_obstacles=200)
    sc = sc.with_overrides(simulation={"stop_at_arrival": False})
    res = simulate(sc)
    assert res.trajectory.v.max() > 2.5  # fast enough that braking reach matters
    assert res.uncertified_steps == 0
    assert audit_trajectory(res.trajectory, sc).passed


@pytest.mark.parametrize("seed", range(5))
def test_range_braking_row_is_the_linearised_stopping_point(seed):
    # The compiled range braking row must be the first-order expansion, in the relative
    # velocity w, of ||s(w)|| <= R_C with s(w) = d + (1.5 dt + |w| / (2a)) w (the stopping
    # point), checked against finite differences of s itself.
    from safeform.filter.qp import kernels

    rng = np.random.default_rng(seed)
    a, dt, R_C, kappa = 0.5, DT, 3.5, 0.5
    d = rng.uniform(-2, 2, (1, 3))
    w = rng.uniform(-2, 2, (1, 3))
    dist = np.linalg.norm(d, axis=1)
    Ji, Jj, b, h, lhs, braking = kernels.row_values(
        d, dist, d / dist[:, None], w, np.array([0.5]), np.array([0]), np.array([1, 1, 1]), np.ones(3), 0.5, kappa,
        dt, a, R_C, 0.01)

    def g(wv):
        return np.linalg.norm(d[0] + (1.5 * dt + np.linalg.norm(wv) / (2 * a)) * wv)

    eps = 1e-6
    grad = np.array([(g(w[0] + eps * e) - g(w[0] - eps * e)) / (2 * eps) for e in np.eye(3)])
    r = 2  # slot row, range CBF row, range braking row
    assert braking[r] and not braking[1]
    np.testing.assert_allclose(-Ji[r], grad, atol=1e-7)
    np.testing.assert_allclose(Jj[r], -Ji[r])
    assert lhs[r] == pytest.approx(-grad @ w[0], abs=1e-7)
    assert b[r] == pytest.approx(g(w[0]) - grad @ w[0] - R_C, abs=1e-7)
    # the row at the previous velocity says exactly ||s(w0)|| <= R_C
    assert (lhs[r] >= b[r]) == (g(w[0]) <= R_C)


def test_certify_never_passes_a_non_finite_velocity():
    from safeform.filter.qp import kernels

    Ji = np.array([[1.0, 0.0, 0.0]])
    z = np.array([np.nan, 0.0, 0.0])
    v, slack, _ = kernels.certify(np.zeros(3), np.full(3, 1e-3), z, Ji, np.array([0]),
                                  np.array([-1]), np.array([-1.0]), np.array([0.0]), 1e-7)
    assert np.isnan(v[0]) and slack == np.inf


@pytest.mark.parametrize("name", ["eleven_spheres", "box_corridor", "cylinder_forest"])
def test_the_filters_compiled_step_evaluates_the_rows_safety_rows_defines(name):
    # QPFilter.step evaluates rows and QP vectors in one compiled call into its buffers;
    # they must equal the inspectable safety_rows / build_safety_qp of the same state
    from safeform.filter.qp.filter import build_safety_qp, safety_rows

    sc = load_scenario(f"scenarios/{name}.yaml")
    f = fresh(sc)
    rng = np.random.default_rng(11)
    checked = 0
    for k in range(40):
        i = rng.integers(len(f.obstacles))
        p = f.obstacles.centers[i] + rng.normal(size=(sc.n, 3)) * (f.obstacles.radii[i] + 1.0)
        v = rng.uniform(-3, 3, (sc.n, 3))
        v_nom = v + rng.uniform(-0.01, 0.01, (sc.n, 3))
        f.step(p, v, v_nom)
        rows = safety_rows(p, v, f.layout, f.limits, f.obstacles, table=f._table)
        vec = build_safety_qp(v, v_nom, rows, f.limits).vec
        ws = f._ws
        for got, want in ((ws.Ji, rows.Ji), (ws.Jj, rows.Jj), (ws.b, rows.b), (ws.h, rows.h), (ws.lhs, rows.lhs_now),
                          (ws.rhs, vec.rhs), (ws.l, vec.l), (ws.q, vec.q), (ws.A_values, vec.A_values)):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(ws.braking, rows.braking)
        checked += int(np.isfinite(vec.rhs).any())
    assert checked >= 10


def test_keep_slots_holds_the_new_candidates_and_keeps_the_old_ones_in_place():
    from safeform.filter.qp import kernels

    rng = np.random.default_rng(4)
    for _ in range(200):
        n, K = 3, 5
        prev = np.array([np.where(rng.random(K) < 0.3, -1, rng.permutation(12)[:K]) for _ in range(n)])
        new = np.array([np.where(rng.random(K) < 0.3, -1, rng.permutation(12)[:K]) for _ in range(n)])
        out = kernels.keep_slots(prev, new)
        for i in range(n):
            assert sorted(out[i][out[i] >= 0]) == sorted(new[i][new[i] >= 0])
            for k in range(K):
                if prev[i, k] >= 0 and prev[i, k] in new[i]:
                    assert out[i, k] == prev[i, k]


def test_the_public_osqp_api_gives_the_same_steps(monkeypatch):
    # _Solver calls OSQP's C object directly when osqp has one; with only the public
    # API (another osqp version) a closed loop must come out the same
    from safeform.filter.qp import filter as Q
    from safeform.sim.loop import simulate

    sc = load_scenario("scenarios/head_on_swap.yaml").with_overrides(simulation={"t_max": 3.0})
    fast = simulate(sc).trajectory
    assert np.sum(fast.solver_iterations > 0) >= 50  # OSQP was called
    init = Q._Solver.__init__

    def public_only(self, *a, **k):
        init(self, *a, **k)
        self._ext = None

    monkeypatch.setattr(Q._Solver, "__init__", public_only)
    np.testing.assert_array_equal(simulate(sc).trajectory.v, fast.v)
