"""The QP filter's guarantee: what a certified step (STATUS_OK) means, and what is marked.

* Hypothesis drives the filter with batches of states (>= 2000 in all), hostile ones
  included: agents inside obstacles, pairs at distance 0, |v_prev| > v_max, wild or
  non-finite nominals. Every output is finite and inside both boxes, or marked; a step is
  certified wherever the cvxpy reference finds a solution without slack; and every
  certified step's rows hold when recomputed here from geometry (every obstacle, every
  pair), not read from the filter's buffers. Stub filters that mark every step, or
  certify every step, fail the same check.
* The broad phase with more obstacles within reach than rows; OSQP's failures through a
  solver stub (``QPFilter(solver=...)``); a bug is not a solver failure; v_prev outside
  the velocity box; non-finite states; the fallback reason in the record.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import osqp
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safeform.barriers import braking_speed
from safeform.filter import STATUS_FALLBACK, STATUS_OK, FilterInputError, FilterStep
from safeform.filter.base import (REASON_NOMINAL, REASON_NON_FINITE, REASON_OVERSPEED, REASON_SOLVER_ERROR,
                                  REASON_SOLVER_STATUS)
from safeform.filter.qp import FilterLimits, QPFilter, RowLayout, braking_fallback, safety_rows
from safeform.filter.qp.filter import CANDIDATE_REFRESH, obstacle_candidates
from safeform.filter.reference import ParametricReference
from safeform.sim.loop import simulate
from safeform.sim.trajectory import Trajectory
from safeform.world.scenario import load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
DT = 0.001
R = 0.5  # R_O + R_S of the one-agent scenarios


def one_agent(position, obstacles=(), **filter_kw):
    """A one-QUAV scenario (the paper's limits) among spheres of R_O = 0.25 m."""
    return scenario_from_dict({
        "name": "one",
        "agents": [{"name": "L", "role": "leader", "initial_position": list(position), "offset": [0, 0, 0]}],
        "topology": {"edges": []},
        "goal": [50, 0, 0],
        "obstacles": [{"type": "sphere", "center": [float(x) for x in c], "radius": 0.25} for c in obstacles],
        "limits": {"v_max": [3, 3, 3], "a_max": [1, 1, 1], "R_S": 0.25, "R_C": 3.5},
        "planner": {"alpha": 0.5, "gamma": 4, "beta": 4, "tau": 0.0, "k_att": 2, "k_rep": 0.0002,
                    "d0": 2, "d_max": 1, "v_min": 0.01, "lambda": 0.05, "subgoal_tolerance": 0.5},
        "simulation": {"dt": DT, "t_max": 0.05},
        "filter": {"kind": "qp", **filter_kw},
    })


# ---- the independent re-check ---------------------------------------------------------


def row_residuals(sc, p, v_prev, v) -> np.ndarray:
    """Residuals (m/s) of every safety row of SPEC.md at output v, from geometry alone.

    p, v_prev, v (n, 3). Every (agent, sphere obstacle) row and every pair's separation
    row: n . w >= max(-kappa h / dt, -braking_speed(h, braking_fraction sum_c a_max,c |n_c|));
    every range pair's CBF row -n . w >= (delta^2 - kappa (R_C^2 - |d|^2)) / (2 dt |d|) and
    its braking row: the stopping point s(w) = d + (1.5 dt + |w| / (2 a_brake)) w,
    linearised at the previous relative velocity w0, stays within R_C. >= 0 means kept.
    """
    lim, f = sc.limits, sc.filter
    dt, kappa, frac = sc.simulation.dt, f.kappa, f.braking_fraction
    a_max, v_max = np.asarray(lim.a_max, float), np.asarray(lim.v_max, float)
    a_brake = frac * a_max.min()

    def slot_rows(d, w, radius):
        dist = np.linalg.norm(d, axis=-1)
        nrm = d / np.maximum(dist, 1e-12)[..., None]
        h = dist - radius
        a_n = frac * (np.abs(nrm) @ a_max)
        b = np.maximum(-kappa * h / dt, -braking_speed(h, a_n, dt))
        return np.einsum("...c,...c->...", nrm, w) - b

    out = []
    if sc.obstacles:
        C = np.array([o.center for o in sc.obstacles], float)
        r = np.array([o.radius for o in sc.obstacles], float)
        d = p[:, None, :] - C[None]
        out.append(slot_rows(d, np.broadcast_to(v[:, None, :], d.shape), r[None] + lim.R_S).ravel())
    iu, ju = np.triu_indices(sc.n, 1)
    d, w, w0 = p[iu] - p[ju], v[iu] - v[ju], v_prev[iu] - v_prev[ju]
    out.append(slot_rows(d, w, 2 * lim.R_S))
    rp = sc.range_pair_mask[iu, ju]
    d, w, w0 = d[rp], w[rp], w0[rp]
    dist = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    delta = 2 * np.linalg.norm(v_max) * dt
    nrm = d / dist[:, None]
    out.append(-np.einsum("mc,mc->m", nrm, w) - (delta**2 - kappa * (lim.R_C**2 - dist**2)) / (2 * dt * dist))
    speed = np.linalg.norm(w0, axis=1)
    lead = 1.5 * dt + speed / (2 * a_brake)
    s0 = d + lead[:, None] * w0
    g0 = np.linalg.norm(s0, axis=1)
    s_hat = s0 / np.maximum(g0, 1e-12)[:, None]
    w_hat = w0 / np.maximum(speed, 1e-12)[:, None]
    grad = lead[:, None] * s_hat + (np.einsum("mc,mc->m", w0, s_hat) / (2 * a_brake))[:, None] * w_hat
    out.append(lim.R_C - g0 - np.einsum("mc,mc->m", grad, w - w0))
    return np.concatenate(out)


# ---- hostile and ordinary states --------------------------------------------------------

KINDS = ("recoverable", "recoverable", "recoverable", "brink", "brink", "brink", "brink", "brink", "fast", "inside",
         "coincident", "overspeed", "wild_nominal", "nan_nominal")


#: kinds whose reference QP may be beyond Clarabel's accuracy (bounds of 1e13 m/s)
HOSTILE = ("fast", "inside", "coincident", "wild_nominal")


def make_state(sc, rng, kind):
    """(p, v_prev, v_nom) of a state of ``kind`` among eleven_spheres' obstacles."""
    n = sc.n
    C = np.array([o.center for o in sc.obstacles], float)
    v_max = np.asarray(sc.limits.v_max, float)
    for _ in range(200):
        anchor = C[rng.integers(len(C))] + rng.normal(0, 0.8, 3)
        p = anchor + rng.normal(0, 0.9, (n, 3))
        d_pairs = np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(n, 1)]
        clear = (np.linalg.norm(p[:, None] - C[None], axis=2) > 0.51).all() and (d_pairs > 0.51).all()
        if clear and (d_pairs < 3.4).all():
            break
    v_nom = rng.normal(0, 4, (n, 3))
    if kind in ("recoverable", "brink"):
        # a velocity that keeps every row at the start (scaled down until it does); "brink"
        # then pushes it towards the nearest obstacle until the rows just hold
        direction = rng.uniform(-3, 3, (n, 3))
        for scale in (1.0, 0.5, 0.25, 0.1, 0.03, 0.0):
            v = direction * scale
            if row_residuals(sc, p, v, v).min() >= 1e-5:
                break
        if kind == "brink":
            # push one agent towards its nearest obstacle, towards or away from another
            # agent, or anywhere, until a row is about to break; then past it by up to
            # three acceleration boxes: within one box the step may still be saved, or not
            i = rng.integers(n)
            j = (i + 1 + rng.integers(n - 1)) % n
            towards = (C[np.argmin(np.linalg.norm(C - p[i], axis=1))] - p[i], p[j] - p[i], p[i] - p[j],
                       rng.normal(size=3))[rng.integers(4)]
            towards /= np.linalg.norm(towards)
            step = 0.1
            for _ in range(60):
                trial = v.copy()
                trial[i] = np.clip(trial[i] + step * towards, -v_max, v_max)
                if row_residuals(sc, p, trial, trial).min() < 0.0:
                    step /= 2
                    continue
                v = trial
            v[i] = np.clip(v[i] + rng.uniform(0, 3e-3) * towards, -v_max, v_max)
            v_nom = v + rng.uniform(0, 0.02) * towards + rng.normal(0, 0.002, (n, 3))
        return p, v, v_nom
    v = rng.uniform(-v_max, v_max, (n, 3))
    if kind == "inside":
        i = rng.integers(n)
        p[i] = C[rng.integers(len(C))] + rng.uniform(-0.3, 0.3, 3)
    elif kind == "coincident":
        i, j = rng.choice(n, 2, replace=False)
        p[j] = p[i]
        if rng.random() < 0.5:
            v[j] = v[i]
    elif kind == "overspeed":
        axes = rng.random((n, 3)) < 0.3
        axes[rng.integers(n), rng.integers(3)] = True
        sign = np.where(rng.random((n, 3)) < 0.5, -1.0, 1.0)
        v = np.where(axes, sign * v_max * rng.uniform(1.0 + 1e-6, 3.0, (n, 3)), v)
    elif kind == "wild_nominal":
        v_nom = rng.normal(0, 1e4, (n, 3))
    elif kind == "nan_nominal":
        v_nom[rng.integers(n), rng.integers(3)] = np.nan
    return p, v, v_nom


class Reference:
    """The cvxpy reference (Clarabel) on every row: all obstacles for every agent, all pairs."""

    def __init__(self, sc):
        self.sc = sc
        f = QPFilter()
        f.reset(sc)
        self.limits, self.obstacles = f.limits, f.obstacles
        K = len(f.obstacles)
        pairs = np.column_stack(np.triu_indices(sc.n, 1))
        self.layout = RowLayout.build(sc.n, K, pairs, sc.range_pair_mask[pairs[:, 0], pairs[:, 1]])
        self.cand = np.tile(np.arange(K), (sc.n, 1))
        self.ref = ParametricReference(sc.n, self.layout.M, solver="CLARABEL", tol_gap_abs=1e-13,
                                       tol_gap_rel=1e-13, tol_feas=1e-12)

    def slack_free(self, p, v, v_nom) -> bool | None:
        """Does the reference QP of this state have a solution without slack? None: Clarabel
        found no accurate solution (hostile states: rows with bounds of 1e13 m/s)."""
        import warnings

        import cvxpy as cp

        rows = safety_rows(p, v, self.layout, self.limits, self.obstacles, candidates=self.cand)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "solution may be inaccurate": judged below
                self.ref.solve(v, v_nom, rows, self.limits)
        except (cp.error.SolverError, ValueError):  # Clarabel gave up (x is None)
            return None
        if self.ref.problem.status != cp.OPTIMAL:
            return None
        return float(np.max(self.ref.s.value)) <= 1e-9


def check_states(make, sc, ref, states) -> dict:
    """Run a fresh filter from ``make()`` on every state and assert the guarantee.

    Returns counts: certified, slack-free uncertified (must be 0), marked, ...
    """
    dv = np.asarray(sc.limits.a_max, float) * sc.simulation.dt
    v_max = np.asarray(sc.limits.v_max, float)
    counts = {"states": 0, "certified": 0, "marked": 0, "reference_calls": 0, "slack_free": 0, "dropped": 0,
              "grown": 0}
    for kind, (p, v, v_nom) in states:
        f = make()
        f.reset(sc)
        out = f.step(p, v, v_nom)
        counts["states"] += 1
        counts["dropped"] += getattr(f, "dropped_steps", 0)  # obstacles within reach without a row
        counts["grown"] += getattr(f, "overflow_steps", 0)  # ... one of which bound: rows enlarged
        assert isinstance(out, FilterStep)
        assert np.all(np.isfinite(out.v)), kind
        assert np.all(np.abs(out.v - v) <= dv * (1 + 1e-9)), kind  # the acceleration box, always
        inside = np.all(np.abs(out.v) <= v_max * (1 + 1e-9))
        overspeed = np.any(np.abs(v) > v_max)
        if overspeed:
            # braked back towards the velocity box, the same on either side, and marked
            assert out.status == STATUS_FALLBACK and out.reason == REASON_OVERSPEED, kind
            assert np.all(np.abs(out.v) <= np.maximum(np.abs(v), v_max)), kind
            np.testing.assert_allclose(out.v, v - np.clip(v, -dv, dv), rtol=0, atol=1e-12)
        else:
            assert inside, kind
        if out.status == STATUS_OK:
            counts["certified"] += 1
            worst = row_residuals(sc, p, v, out.v).min()
            assert worst >= -1e-9, f"{kind}: a certified step breaks a row by {-worst} m/s"
            continue
        counts["marked"] += 1
        if overspeed or not np.all(np.isfinite(v_nom)):
            continue  # no point inside both boxes / nothing to project
        counts["reference_calls"] += 1
        free = ref.slack_free(p, v, v_nom)
        assert free is not None or kind in HOSTILE, f"{kind}: the reference found no accurate solution"
        if free:
            counts["slack_free"] += 1
            raise AssertionError(f"{kind}: the reference finds a solution without slack, the filter marked the "
                                 f"step (status {out.status}, reason {out.reason})")
    return counts


def make_crowd_state(sc, rng, kind):
    """(p, v_prev, v_nom) of one agent in the middle of ``crowd()``: at the brink of some
    obstacle's row in a random direction (and past it by up to three boxes), or hostile."""
    C = np.array([o.center for o in sc.obstacles], float)
    p = rng.normal(0, 0.02, (1, 3))
    if kind == "inside":
        return C[rng.integers(len(C))] + rng.normal(0, 0.1, (1, 3)), rng.uniform(-3, 3, (1, 3)), rng.normal(0, 4, (1, 3))
    if kind == "overspeed":
        return p, np.array([[3.5, -1.0, -4.0]]) * rng.uniform(0.9, 2.0), rng.normal(0, 4, (1, 3))
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    v, step = np.zeros((1, 3)), 0.1
    for _ in range(60):
        trial = v + step * d
        if row_residuals(sc, p, trial, trial).min() < 0.0:
            step /= 2
            continue
        v = trial
    v = v + rng.uniform(0, 3e-3) * d
    return p, v, v + rng.uniform(0, 0.02) * d


def crowd():
    """One agent at the origin amid 16 spheres 0.06-0.7 m from its surface, one obstacle
    row (K = 1): almost every state has obstacles within reach and no row for them."""
    rng = np.random.default_rng(123)
    dirs = rng.normal(size=(16, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    return one_agent([0, 0, 0], obstacles=dirs * rng.uniform(0.56, 1.2, (16, 1)), max_obstacle_rows=1)


SCENARIOS = {}


def world(name: str):
    """(scenario, reference, state maker, kinds) of a named world of the property test:
    eleven_spheres with K = 8 or K = 2 obstacle rows (K = 2: more obstacles within reach
    than rows), or ``crowd()``."""
    if name not in SCENARIOS:
        if name == "crowd":
            sc, make, kinds = crowd(), make_crowd_state, ("crowd",) * 4 + ("inside", "overspeed")
        else:
            K = 2 if name.endswith("K2") else 8
            sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml").with_overrides(
                filter={"max_obstacle_rows": K})
            make, kinds = make_state, KINDS
        SCENARIOS[name] = (sc, Reference(sc), make, kinds)
    return SCENARIOS[name]


def batch(name: str, seed: int, size: int = 20):
    """``size`` states of world ``name``, cycling through its kinds, from ``seed``."""
    sc, ref, make, kinds = world(name)
    rng = np.random.default_rng(seed)
    return sc, ref, [(k, make(sc, rng, k)) for k in (kinds[i % len(kinds)] for i in range(size))]


TOTALS = {"states": 0, "certified": 0, "marked": 0, "reference_calls": 0, "dropped": 0, "grown": 0}


@settings(max_examples=105, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(["eleven_spheres", "eleven_spheres_K2", "crowd"]))
def test_certified_means_every_row_holds_and_slack_free_means_certified(seed, name):
    sc, ref, states = batch(name, seed)
    counts = check_states(QPFilter, sc, ref, states)
    for key in TOTALS:
        TOTALS[key] += counts[key]


def test_the_property_ran_on_enough_states_of_every_kind():
    # the property above, run first (file order; alone, this runs it): >= 2000 states, most
    # certified, some marked and judged by the reference, obstacles without rows, rows enlarged
    if not TOTALS["states"]:
        test_certified_means_every_row_holds_and_slack_free_means_certified()
    assert TOTALS["states"] >= 2000, TOTALS
    assert TOTALS["certified"] >= 0.4 * TOTALS["states"], TOTALS
    assert TOTALS["marked"] >= 0.1 * TOTALS["states"], TOTALS
    assert TOTALS["reference_calls"] >= 0.1 * TOTALS["states"], TOTALS
    assert TOTALS["dropped"] >= 0.1 * TOTALS["states"], TOTALS
    assert TOTALS["grown"] >= 20, TOTALS


class MarksEverything:
    """A filter that brakes and marks every step: safe, and useless."""

    name = "marks_everything"

    def reset(self, scenario):
        self.limits = FilterLimits.from_scenario(scenario)

    def step(self, p, v, v_nom):
        return FilterStep(v=braking_fallback(np.asarray(v, float), self.limits), status=STATUS_FALLBACK,
                          reason=REASON_SOLVER_STATUS)


class CertifiesEverything:
    """A filter that clips the nominal into the boxes and calls it certified."""

    name = "certifies_everything"

    def reset(self, scenario):
        self.dv = np.asarray(scenario.limits.a_max, float) * scenario.simulation.dt
        self.v_max = np.asarray(scenario.limits.v_max, float)

    def step(self, p, v, v_nom):
        v_nom = np.nan_to_num(np.asarray(v_nom, float))
        return FilterStep(v=np.clip(v + np.clip(v_nom - v, -self.dv, self.dv), -self.v_max, self.v_max))


@pytest.mark.parametrize("stub", [MarksEverything, CertifiesEverything])
def test_a_filter_that_marks_or_certifies_everything_fails_the_check(stub):
    sc, ref, states = batch("eleven_spheres", 5)
    with pytest.raises(AssertionError, match="reference finds a solution without slack|certified step breaks"):
        check_states(stub, sc, ref, states)


def test_a_filter_that_ignores_obstacles_without_rows_fails_the_check(monkeypatch):
    # the filter before the fix: the obstacles the broad phase had no slot for were not checked
    monkeypatch.setattr(QPFilter, "_dropped_violations", lambda self, p, v: np.zeros(len(p), dtype=int))
    sc, ref, states = batch("crowd", 0, 60)
    with pytest.raises(AssertionError, match="certified step breaks"):
        check_states(QPFilter, sc, ref, states)


# ---- the broad phase: more obstacles within reach than rows ------------------------------


def test_an_obstacle_without_a_slot_is_still_checked_and_its_row_kept():
    # One row per agent (K = 1) and two obstacles within reach: A, diagonal and close (the
    # most urgent), takes the slot; B, straight ahead, is approached at just under its
    # braking speed, and the nominal asks for more. Its row binds, though it has no slot:
    # the filter used to certify an output that broke it.
    hA, hB = 0.035, 0.12
    dA = np.ones(3) / np.sqrt(3)
    A, B = dA * (R + hA), np.array([0.0, R + hB, 0.0])
    sc = one_agent([0, 0, 0], obstacles=[A, B], max_obstacle_rows=1)
    f = QPFilter()
    f.reset(sc)
    c_B = float(braking_speed(np.array(hB), f.limits.a_brake, DT))
    p = np.zeros((1, 3))
    v = np.array([[0.0, c_B - 0.0002, 0.0]])
    v_nom = v + np.array([[0.0, 0.0008, 0.0]])
    kept, dropped = obstacle_candidates(p, v, 1, f.obstacles, f.limits, CANDIDATE_REFRESH * DT, with_dropped=True)
    assert kept.tolist() == [[0]] and dropped.tolist() == [[1]]  # B has no slot
    out = f.step(p, v, v_nom)
    assert out.status == STATUS_OK
    assert f.overflow_steps == 1 and f.K_rows == 2  # the rows were enlarged and the step solved again
    assert out.v[0, 1] <= c_B  # B's braking row: -v_y >= -braking_speed(h_B)
    assert row_residuals(sc, p, v, out.v).min() >= 0.0


def test_a_flight_with_one_row_per_agent_among_eleven_spheres_keeps_every_row():
    # K = 1: almost always more obstacles within reach than rows; the audit judges the flight
    from safeform.analysis.audit import audit_trajectory

    sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml").with_overrides(
        filter={"max_obstacle_rows": 1}, simulation={"t_max": 6.0})
    f = QPFilter()
    res = simulate(sc, safety_filter=f)
    assert f.dropped_steps > 1000  # the dropped obstacles were checked on many steps
    assert audit_trajectory(res.trajectory, sc).passed


@pytest.mark.parametrize("name", ["box_corridor", "cylinder_forest"])
def test_boxes_and_cylinders_without_a_row_are_checked_at_their_exact_surface(name):
    from safeform.analysis.audit import audit_trajectory

    sc = load_scenario(ROOT / "scenarios" / f"{name}.yaml").with_overrides(
        filter={"max_obstacle_rows": 1})
    f = QPFilter()
    res = simulate(sc, safety_filter=f)
    assert f.dropped_steps > 500
    assert audit_trajectory(res.trajectory, sc).passed


# ---- solver failures, bugs, hostile inputs -----------------------------------------------


def binding_state():
    """One agent 1 cm from an obstacle, approaching just too fast: one row binds, OSQP is called."""
    sc = one_agent([0.51, 0, 0], obstacles=[(0, 0, 0)])
    c_max = float(braking_speed(np.array(0.01), 0.5, DT))
    v = np.array([[-c_max - 0.0002, 0.0, 0.0005]])
    return sc, np.array([[0.51, 0, 0]]), v, v + np.array([[-0.0003, 0.0004, -0.0002]])


def stub(solve=None, setup_error=None):
    """A stand-in for the filter's OSQP wrapper: its set-up raises ``setup_error``, its
    solve returns ``solve()`` as (x, status, iterations)."""

    class Stub:
        def __init__(self, P, q, A, l, u, limits):
            if setup_error is not None:
                raise setup_error
            self.n = P.shape[0]

        def update(self, q, l, u, Ax):
            pass

        def solve(self):
            return solve(self.n)

    return Stub


@pytest.mark.parametrize("solver, reason", [
    (stub(lambda n: (None, int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE), 9)), REASON_SOLVER_STATUS),
    (stub(lambda n: (np.full(n, np.nan), int(osqp.SolverStatus.OSQP_SOLVED), 9)), REASON_NON_FINITE),
    (stub(setup_error=osqp.OSQPException(7)), REASON_SOLVER_ERROR),
], ids=["infeasible", "nan_iterate", "setup_error"])
def test_solver_failures_brake_with_the_reason_recorded(solver, reason):
    sc, p, v, v_nom = binding_state()
    f = QPFilter(solver=solver)
    f.reset(sc)
    out = f.step(p, v, v_nom)
    assert out.status == STATUS_FALLBACK and out.reason == reason
    np.testing.assert_allclose(out.v, braking_fallback(v, f.limits))


@pytest.mark.parametrize("error", [ValueError, FloatingPointError, np.linalg.LinAlgError])
def test_a_bug_is_not_a_solver_failure(error):
    # the errors the filter used to turn into a silent fallback, raised by something
    # other than OSQP, propagate (the command line reports them as internal errors)
    def broken(n):
        raise error("a bug")

    sc, p, v, v_nom = binding_state()
    f = QPFilter(solver=stub(broken))
    f.reset(sc)
    with pytest.raises(error, match="a bug"):
        f.step(p, v, v_nom)


def test_osqp_error_codes_from_its_c_calls_become_its_exception():
    from safeform.filter.qp.filter import _Solver

    sc, p, v, v_nom = binding_state()
    f = QPFilter()
    f.reset(sc)
    f.step(p, v, v_nom)
    red = next(iter(f._reduced.values()))
    solver = red.solver
    assert isinstance(solver, _Solver) and solver._ext is not None  # osqp 1.x: the C object is called

    class Refuses:
        def __getattr__(self, name):
            def call(*a, **k):
                raise ValueError(3)
            return call

    solver._ext = Refuses()
    with pytest.raises(osqp.OSQPException):
        solver.solve()
    with pytest.raises(osqp.OSQPException):
        solver.update(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_start_beyond_v_max_brakes_back_symmetrically_and_is_marked(sign):
    # used to jump 6 m/s into the box on one side and stay 5.98 m/s outside on the other
    sc = one_agent([0, 0, 0])
    f = QPFilter()
    f.reset(sc)
    v = sign * np.array([[9.0, 1.0, 3.0000001]])
    out = f.step(np.zeros((1, 3)), v, np.zeros((1, 3)))
    assert out.status == STATUS_FALLBACK and out.reason == REASON_OVERSPEED
    np.testing.assert_allclose(out.v, sign * np.array([[8.999, 0.999, 2.9990001]]), rtol=0, atol=1e-12)
    # within rounding of v_max is inside the box (the filter's own clipped outputs)
    out = f.step(np.zeros((1, 3)), sign * np.array([[3.0 * (1 + 1e-12), 0.0, 0.0]]), np.zeros((1, 3)))
    assert out.status == STATUS_OK


@pytest.mark.parametrize("which", ["p", "v"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_state_is_refused(which, bad):
    sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml")
    f = QPFilter()
    f.reset(sc)
    p, v = sc.p0.copy(), np.zeros((sc.n, 3))
    (p if which == "p" else v)[2, 1] = bad
    with pytest.raises(FilterInputError, match="agent 2 is not finite"):
        f.step(p, v, np.zeros((sc.n, 3)))


def test_the_fallback_reason_is_recorded_and_saved(tmp_path):
    sc, p, v, v_nom = binding_state()
    sc = sc.with_overrides(simulation={"t_max": 0.02})
    solver = stub(lambda n: (None, int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE), 3))
    res = simulate(sc, safety_filter=QPFilter(solver=solver))
    tr = res.trajectory
    fell = tr.filter_status == STATUS_FALLBACK
    assert tr.filter_reason.dtype == np.int8
    np.testing.assert_array_equal(tr.filter_reason[fell], REASON_SOLVER_STATUS)
    np.testing.assert_array_equal(tr.filter_reason[~fell], 0)
    tr.save(tmp_path / "trajectory.npz")
    np.testing.assert_array_equal(Trajectory.load(tmp_path / "trajectory.npz").filter_reason, tr.filter_reason)


def test_a_nan_nominal_is_a_marked_fallback():
    sc, p, v, v_nom = binding_state()
    f = QPFilter()
    f.reset(sc)
    out = f.step(p, v, np.full((1, 3), np.nan))
    assert out.status == STATUS_FALLBACK and out.reason == REASON_NOMINAL


def test_warm_up_is_explicit_and_there_is_no_module_flag():
    import safeform.filter.qp.filter as Q

    assert not hasattr(Q, "_warmed") and not hasattr(QPFilter(), "inject_failure")
    sc = one_agent([0, 0, 0])
    f = QPFilter()
    f.reset(sc)
    f.warm_up()  # idempotent; the filter's own state is untouched
    assert f.k == 0
