"""Rows that stay open are evaluated only when their agents have moved enough (issue 16,
item 2; ``kernels.prepare_step_skip``): the filter builds the same QP, to the bit, as when
it evaluates every row every step: the same open rows, the same finite rows and bounds, the
same output; and no assumption on how the states passed to it move."""

from __future__ import annotations

import numpy as np
import pytest

from safeform.filter.qp import filter as Q
from safeform.filter.qp.filter import QPFilter
from safeform.sim.loop import simulate
from safeform.workflows.bench import forest_scenario, scaling_scenario
from safeform.world.scenario import load_scenario


class _Twin:
    """Steps a skipping and a full filter on the same states; every step compares their
    QP vectors on the safety rows and their outputs."""

    name = "qp"

    def __init__(self):
        self.skip, self.full = QPFilter(skip_open_rows=True), QPFilter(skip_open_rows=False)
        self.steps = self.finite_steps = self.skipped = 0

    def reset(self, sc):
        self.skip.reset(sc)
        self.full.reset(sc)

    def step(self, p, v, v_nom):
        a = self.skip.step(p, v, v_nom)
        b = self.full.step(p, v, v_nom)
        compare(self.skip, self.full, a, b)
        self.steps += 1
        ws = self.skip._ws
        self.finite_steps += bool(np.isfinite(ws.rhs).any())
        self.skipped += skipped_slots(self.skip)
        return a


def skipped_slots(f):
    """Slots the last step did not evaluate: their motion measure within their budget."""
    ws, tb = f._ws, f._table
    other = tb.other_agent
    mu = np.where(other >= 0, ws.mu_rel[tb.me] + ws.mu_rel[np.maximum(other, 0)], ws.mu_abs[tb.me])
    return int(np.count_nonzero(tb.active[:len(mu)] & (mu <= ws.budget)))


def compare(f, g, a, b):
    ws, wg = f._ws, g._ws
    M, N = ws.M, ws.N
    np.testing.assert_array_equal(ws.rhs, wg.rhs)
    np.testing.assert_array_equal(ws.l[N + M:], wg.l[N + M:])
    np.testing.assert_array_equal(ws.l[:N], wg.l[:N])
    np.testing.assert_array_equal(ws.q, wg.q)
    fin = np.flatnonzero(np.isfinite(ws.rhs))
    for x, y in ((ws.Ji, wg.Ji), (ws.b, wg.b), (ws.lhs, wg.lhs)):
        np.testing.assert_array_equal(x[fin], y[fin])
    A = ws.A_values[ws.a0:ws.a0 + 3 * M].reshape(M, 3)
    B = wg.A_values[wg.a0:wg.a0 + 3 * M].reshape(M, 3)
    np.testing.assert_array_equal(A[fin], B[fin])
    np.testing.assert_array_equal(a.v, b.v)
    assert (a.status, a.reason, a.iterations) == (b.status, b.reason, b.iterations)


@pytest.mark.parametrize("world", ["forest", "spheres"])
def test_a_flight_builds_the_same_qp_with_and_without_skipping(world):
    if world == "forest":
        sc = forest_scenario(60, 0.8)
    else:
        sc = scaling_scenario(40, load_scenario("scenarios/eleven_spheres.yaml"), 1.5, n_obstacles=11)
    assert sc.n > Q.SPLIT_ABOVE
    twin = _Twin()
    r = simulate(sc, safety_filter=twin)
    assert twin.steps == r.steps
    assert twin.skipped > 10 * twin.steps  # many slots were not evaluated


def test_states_that_jump_and_jitter_are_covered_too():
    # the filter measures how far each agent moved from its anchor; it assumes no dynamics:
    # states that jitter by up to 5 cm and 1 m/s per step, and jump now and then, give the same QP
    sc = scaling_scenario(40, load_scenario("scenarios/eleven_spheres.yaml"), 0.6, n_obstacles=11)
    rng = np.random.default_rng(3)
    f, g = QPFilter(skip_open_rows=True), QPFilter(skip_open_rows=False)
    f.reset(sc)
    g.reset(sc)
    p = np.asarray(sc.p0, float).copy()
    v = rng.uniform(-1, 1, (sc.n, 3))
    finite = skipped = 0
    for k in range(400):
        if k % 97 == 50:
            p = p + rng.normal(size=p.shape) * 0.5  # a jump
        calm = k % 50 < 25  # stretches of small motion, where slots are skipped, and of large
        p = p + rng.normal(size=p.shape) * (0.001 if calm else 0.05) * rng.random((sc.n, 1))
        v = np.clip(v + rng.normal(size=v.shape) * rng.choice([0.001, 0.05] if calm else [0.01, 1.0]), -2.9, 2.9)
        v_nom = v + rng.normal(size=v.shape) * 2.0
        a = f.step(p, v, v_nom)
        b = g.step(p, v, v_nom)
        compare(f, g, a, b)
        finite += bool(np.isfinite(f._ws.rhs).any())
        skipped += skipped_slots(f)
    assert finite >= 30  # rows that bind were part of it
    assert skipped > 20000


def test_a_skipped_slot_row_stays_open_under_its_budget():
    # the bound behind a budget: moving d and w anywhere within it keeps every row open
    from safeform.filter.qp import kernels

    rng = np.random.default_rng(5)
    dt, kappa, a_max, bf, R_C, R_S = 1e-3, 0.1, np.ones(3), 0.5, 3.5, 0.25
    a_brake = bf * a_max.min()
    delta = 2 * np.linalg.norm(3.0 * np.ones(3)) * dt
    coef = a_max / a_max.min()
    s_ref = a_max.min() * dt
    cn, cm = np.linalg.norm(coef), coef.max()
    T_obs, T_pair = s_ref * (cn + Q.OPEN_BELOW * cm), s_ref * (2 * cn + Q.OPEN_BELOW * np.sqrt(2) * cm)
    tried = 0
    for _ in range(3000):
        d0 = rng.normal(size=3) * rng.uniform(0.3, 3.0)
        w0 = rng.normal(size=3) * rng.uniform(0, 3.0)
        dist0 = np.linalg.norm(d0)
        hs0 = dist0 - 2 * R_S
        if hs0 <= 0:
            continue
        rate0 = (d0 / dist0) @ w0
        s_b = kernels._slot_budget(dist0, hs0, rate0, np.linalg.norm(w0), True, 0, bf * a_max.min() * (1 - 1e-12),
                                   kappa, dt, a_brake, R_C, delta, T_obs, T_pair, T_pair)
        if s_b <= 0:
            continue
        tried += 1
        for _ in range(5):
            dd = rng.normal(size=3)
            dw = rng.normal(size=3)
            d = d0 + dd / np.linalg.norm(dd) * s_b * rng.random()
            w = w0 + dw / np.linalg.norm(dw) * kernels.SKIP_VELOCITY_RATIO * s_b * rng.random()
            assert _pair_rows_open(d, w, R_S, R_C, kappa, dt, a_max, bf, a_brake, delta, coef, s_ref)
    assert tried > 300


def _pair_rows_open(d, w, R_S, R_C, kappa, dt, a_max, bf, a_brake, delta, coef, s_ref):
    """The three rows of a range pair at relative position d and velocity w, opened as
    kernels.step_vectors opens them (x < -reach - OPEN_BELOW)."""
    from safeform.filter.qp import kernels

    dist = np.linalg.norm(d)
    n = d / dist
    hs = dist - 2 * R_S
    rows = []
    b = max(-kappa * hs / dt, -kernels.braking_speed(hs, bf * (a_max @ np.abs(n)), dt))
    rows.append((n, b, n @ w))
    b_r = (delta**2 - kappa * (R_C**2 - dist**2)) / (2 * dt * dist)
    rows.append((-n, b_r, -(n @ w)))
    speed = np.linalg.norm(w)
    lead = 1.5 * dt + speed / (2 * a_brake)
    g = d + lead * w
    g0 = np.linalg.norm(g)
    ws = w @ g / g0
    grad = lead * g / g0 + ws / (2 * a_brake) * w / max(speed, 1e-12)
    rows.append((-grad, g0 - grad @ w - R_C, -(grad @ w)))
    for J, b, lhs in rows:
        c = J * coef
        norm = np.sqrt(2 * (c @ c))
        reach = 2 * np.abs(c / norm).sum()
        if not (b - lhs) / (s_ref * norm) < -reach - Q.OPEN_BELOW:
            return False
    return True
