"""qp-distributed with one-way message loss (``loss: one-way``, issue 16 item 1).

* The unilateral rows: an agent whose output keeps its hard rows stays 2 R_S from, and
  within R_C of, a neighbour that moves anywhere inside its boxes since the message the
  agent holds (simulated step by step, adversarially), hundreds of random cases; and
  inside the filter, on steps where the two sides' stamps differ.
* The reachable box is the discrete one: the continuous radius is too small.
* The exchange: each direction is lost on its own; a stale message brakes only its holder.
* Every shipped scenario flown with tau > 0 and 20 % of the messages lost one way passes
  the audit (shortened; the full flights are in README).
* ``loss: pair`` is today's filter, bit for bit (a digest of main's trajectories).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from safeform.analysis.audit import audit_trajectory
from safeform.filter import STATUS_OK
from safeform.filter.base import REASON_NAMES
from safeform.filter.distributed import DistributedFilter, DistributedParams
from safeform.filter.distributed import rows as R
from safeform.filter.distributed import unilateral as U
from safeform.sim.loop import simulate
from safeform.world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
ONE_WAY = DistributedParams(loss="one-way", drop_probability=0.2, seed=1)


def scenario(name: str, **over):
    sc = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
    return sc.with_overrides(**{"filter": {"kind": "qp-distributed"}, **over})


@pytest.fixture(scope="module")
def pair_filter():
    """A reset one-way filter of head_on_swap (two agents, range on): limits and _agent_step."""
    f = DistributedFilter(params=ONE_WAY)
    f.reset(scenario("head_on_swap"))
    return f


def _fly_neighbour(p_s, v_s, steps, delta):
    """j's position after ``steps`` steps of the loop p(t+1) = p(t) + dt u(t), from its
    message (p, v)(s), with velocity increments u(t) - u(t-1) = delta[t] (steps, 3)."""
    p, u = p_s.copy(), v_s.copy()
    for t in range(steps):
        u = u + delta[t]
        p = p + DT * u
    return p


DT = 0.001


def _adversary(mode, rng, p_i_next, c, beta, a_max, steps):
    """Per-step increments inside the acceleration box (|delta| <= a_max dt per axis):
    ``near`` ends at the point of j's reachable box nearest p_i(k+1) (constant increments,
    the fraction of the box per axis), ``far`` at the corner away from it, ``random``
    bang-bang with random signs."""
    if mode == "random":
        return rng.choice([-1.0, 1.0], size=(steps, 3)) * a_max * DT
    if mode == "near":
        target = np.clip(p_i_next, c - beta * a_max, c + beta * a_max)
        frac = np.clip((target - c) / (beta * a_max), -1.0, 1.0)
    else:
        frac = -np.sign(p_i_next - c)
        frac[frac == 0] = 1.0
    return np.tile(frac * a_max * DT, (steps, 1))


tally = {"kept": 0, "tight_sep": 0, "tight_range": 0}


def test_an_agent_that_keeps_its_unilateral_rows_is_safe_whatever_its_neighbour_does(pair_filter):
    f = pair_filter
    lim = f.limits
    assert lim.dt == DT
    a_max, v_max = np.asarray(lim.a_max), np.asarray(lim.v_max)
    rng = np.random.default_rng(16)
    worst_sep, worst_range = np.inf, np.inf
    for case in range(600):
        age = int(rng.integers(0, 80))
        s, k = 0, age
        beta = float(U.reach_beta(age, DT))
        p_s = rng.normal(0.0, 1.0, 3)
        v_s = rng.uniform(-1.0, 1.0, 3) * v_max * 0.6
        c_k = p_s + age * DT * v_s
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        far = case % 2 == 1
        # near the limit (gap m) and closing on it (moving away, for range) at up to 2 m/s
        # relative to the message's velocity: the soft rows cannot hold, the hard row binds
        gap = rng.uniform(0.0, 0.003)
        rho = beta * float(np.linalg.norm(a_max))
        dist = lim.R_C - rho - gap if far else 2 * lim.R_S + rho + gap
        p_i = c_k + dist * u
        closing = rng.uniform(0.0, 2.0) * (u if far else -u)
        v_i = np.clip(v_s + closing + rng.normal(0.0, 0.05, 3), -v_max, v_max)
        # the present: agent 0's own state; agent 1's is unknown to agent 0 (NaN)
        p = np.stack([p_i, np.full(3, np.nan)])
        v = np.stack([v_i, np.full(3, np.nan)])
        hist_p = np.zeros((1, 2, 3))
        hist_v = np.zeros((1, 2, 3))
        hist_p[0, 1], hist_v[0, 1] = p_s, v_s
        agent, G, bs, bh, kind, stale = U.unilateral_rows(
            p, v, np.array([[0, 1]]), np.array([s]), np.array([s]), np.array([True]), k, hist_p, hist_v, lim.R_S,
            lim.a_max, lim.braking_fraction, lim.kappa, DT, lim.R_C, lim.a_brake, 10_000)
        mine = agent == 0
        G, bs, bh = G[mine], bs[mine], bh[mine]
        assert np.isfinite(G).all() and np.isfinite(bs).all() and not stale.any()
        push = (c_k - p_i) * (-1.0 if far else 1.0)
        vi, reason, _, _ = f._agent_step(v_i, v_i + 5.0 * push + rng.normal(size=3), G, bs, bh)
        if reason:
            continue
        fin = np.isfinite(bh)
        assert (G[fin] @ vi >= bh[fin] - 1e-9).all()
        assert (np.abs(vi) <= v_max + 1e-12).all() and (np.abs(vi - v_i) <= a_max * DT + 1e-12).all()
        tally["kept"] += 1
        p_next = p_i + DT * vi
        c = c_k + DT * v_s
        for mode in ("near", "far", "random"):
            delta = _adversary(mode, rng, p_next, c, beta, a_max, age + 1)
            assert (np.abs(delta) <= a_max * DT + 1e-15).all()
            p_j = _fly_neighbour(p_s, v_s, age + 1, delta)
            d = float(np.linalg.norm(p_next - p_j))
            assert d >= 2 * lim.R_S - 1e-9, (case, mode, age, d)
            assert d <= lim.R_C + 1e-9, (case, mode, age, d)
            if mode == "near":
                worst_sep = min(worst_sep, d - 2 * lim.R_S)
                tally["tight_sep"] += d - 2 * lim.R_S < 1e-3
            if mode == "far":
                worst_range = min(worst_range, lim.R_C - d)
                tally["tight_range"] += lim.R_C - d < 1e-3
    # enough solvable cases, and the adversary came close to both limits (the test can fail)
    assert tally["kept"] >= 300 and tally["tight_sep"] >= 30 and tally["tight_range"] >= 30, tally
    assert worst_sep < 1e-4 and worst_range < 1e-4, (worst_sep, worst_range)


def test_the_reachable_box_is_the_discrete_one_not_the_continuous_ball():
    """Full acceleration on every axis since the stamp reaches the corner beta a_max, which
    lies beyond the continuous radius ||a_max|| ((a + 1) dt)^2 / 2."""
    a_max = np.array([1.0, 2.0, 0.5])
    for age in (0, 9, 40):
        steps = age + 1
        p = _fly_neighbour(np.zeros(3), np.zeros(3), steps, np.tile(a_max * DT, (steps, 1)))
        np.testing.assert_allclose(p, U.reach_beta(age, DT) * a_max, rtol=1e-12)
        assert np.linalg.norm(p) > np.linalg.norm(a_max) * (steps * DT) ** 2 / 2


def _closing_history(rng, lim, dt, L, R_S, gap, s_ij, s_ji):
    """Two agents' boxed histories (L + 1 states) that end ``gap`` beyond 2 R_S, closing at
    c (random, up to 4 m/s), with a common velocity b. Both accelerated at full a_max per
    axis, in one direction between the two stamps and in the other after the later one,
    chosen so that dead reckoning from agent 0's stamp s_ij puts the pair plane towards
    agent 1, and from agent 1's stamp s_ji towards agent 0: each side's plane gives it room
    taken from the other's."""
    a_max, v_max = np.asarray(lim.a_max), np.asarray(lim.v_max)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)  # from agent 1 to agent 0
    first, last = (1.0, -1.0) if s_ij < s_ji else (-1.0, 1.0)
    p = np.zeros((L + 1, 2, 3))
    v = np.zeros((L + 1, 2, 3))
    c = rng.uniform(0.0, 4.0)
    b = np.clip(rng.normal(0.0, 0.5, 3), -1.0, 1.0)
    p[L, 0] = rng.normal(0.0, 1.0, 3)
    p[L, 1] = p[L, 0] - (2 * R_S + gap) * u
    v[L, 0] = np.clip(b - 0.5 * c * u, -v_max + a_max * dt * L, v_max - a_max * dt * L)
    v[L, 1] = np.clip(b + 0.5 * c * u, -v_max + a_max * dt * L, v_max - a_max * dt * L)
    for t in range(L - 1, -1, -1):  # v(t + 1) = v(t) + the increment of step t
        sign = last if t >= max(s_ij, s_ji) else first
        v[t] = v[t + 1] - sign * np.sign(u) * a_max * dt
        p[t] = p[t + 1] - dt * v[t + 1]
    return p, v


def test_with_stamps_that_differ_the_halves_can_break_a_pair_and_the_unilateral_rows_cannot(pair_filter):
    """The departure is needed: the same closing pairs, each side holding a different stamp
    (i holds j's state at s_ij, j holds i's at s_ji), both sides' QPs solvable. The shared
    plane halves (rows.py, each side's frame from its own stamp) let some pair closer than
    2 R_S at the true next step; the unilateral rows never do."""
    f = pair_filter
    lim = f.limits
    dt = lim.dt
    rng = np.random.default_rng(21)
    L = 80
    broken = {"halves": 0, "unilateral": 0}
    solved = {"halves": 0, "unilateral": 0}
    for case in range(500):
        s_ij, s_ji = (int(x) for x in rng.choice(np.arange(L - 75, L - 9), size=2, replace=False))
        p, v = _closing_history(rng, lim, dt, L, lim.R_S, rng.uniform(0.0, 0.003), s_ij, s_ji)
        k = L
        nominal = v[k] + 5.0 * (p[k, ::-1] - p[k])
        view = R.LocalView(p=p[k], v=v[k], agent=np.array([0, 1]), other=np.array([1, 0]),
                           sigma=np.array([1.0, -1.0]), age=np.array([k - s_ij, k - s_ji]),
                           own_p=np.stack([p[s_ij, 0], p[s_ji, 1]]), own_v=np.stack([v[s_ij, 0], v[s_ji, 1]]),
                           msg_p=np.stack([p[s_ij, 1], p[s_ji, 0]]), msg_v=np.stack([v[s_ij, 1], v[s_ji, 0]]),
                           ranged=np.array([False, False]))
        halves = R.separation_rows(view, lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, dt)
        agent, G, bs, bh, _, _ = U.unilateral_rows(
            p[k], v[k], np.array([[0, 1]]), np.array([s_ij]), np.array([s_ji]), np.array([False]), k, p, v,
            lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, dt, lim.R_C, lim.a_brake, 10_000)
        for name, (ag, GG, bbs, bbh) in {"halves": (halves.agent, halves.G, halves.b_soft, halves.b_hard),
                                         "unilateral": (agent, G, bs, bh)}.items():
            out = []
            for i in (0, 1):
                m = ag == i
                vi, reason, _, _ = f._agent_step(v[k, i], nominal[i], GG[m], bbs[m], bbh[m])
                out.append(vi if not reason else None)
            if out[0] is None or out[1] is None:
                continue
            solved[name] += 1
            d = np.linalg.norm(p[k, 0] + dt * out[0] - p[k, 1] - dt * out[1])
            broken[name] += bool(d < 2 * lim.R_S - 1e-9)
    assert solved["halves"] >= 100 and solved["unilateral"] >= 40, (solved, broken)
    assert broken["halves"] >= 20 and broken["unilateral"] == 0, (broken, solved)


class Scripted:
    """Draws for the one-way exchange: the message to agent 0 (from 1) arrives while its
    stamp would be at most s_ij, the one to agent 1 while it would be at most s_ji."""

    def __init__(self, f, s_ij, s_ji):
        self.f, self.last = f, (s_ij, s_ji)

    def random(self, shape):
        fresh = self.f.k - self.f.D
        return np.array([[1.0 if fresh <= last else 0.0] * shape[1] for last in self.last])


@pytest.mark.slow
def test_inside_the_filter_stamps_that_differ_keep_every_certified_agent_safe():
    """head_on_swap, one-way loss, histories as in the test above, the two sides' last
    messages at different stamps: whatever velocity j applies inside its boxes at the last
    step, an agent of a certified step keeps 2 R_S (and R_C). (With rows.py's halves, each
    side's frame from its own stamp, in place of the unilateral rows, this test fails.)"""
    sc = scenario("head_on_swap")
    lim = sc.limits
    a_max, v_max, dt = np.asarray(lim.a_max), np.asarray(lim.v_max), sc.simulation.dt
    rng = np.random.default_rng(5)
    L = 80
    seen = {"certified": 0, "marked": 0}
    for case in range(300):
        s_ij, s_ji = (int(x) for x in rng.choice(np.arange(L - 70, L - 9), size=2, replace=False))
        p, v = _closing_history(rng, lim, dt, L, lim.R_S, rng.uniform(0.0, 0.003), s_ij, s_ji)
        f = DistributedFilter(params=DistributedParams(loss="one-way", drop_probability=0.5))
        f.reset(sc)
        f._rng = Scripted(f, s_ij, s_ji)
        for t in range(L + 1):
            out = f.step(p[t], v[t], v[t] + 5.0 * (p[t, ::-1] - p[t]))
        assert (f._stamp[0, 1], f._stamp[1, 0]) == (s_ij, s_ji)
        if out.status != STATUS_OK:
            seen["marked"] += 1
            assert REASON_NAMES[out.reason] != "none"
            continue
        seen["certified"] += 1
        for i in (0, 1):
            j = 1 - i
            q_i = p[L, i] + dt * out.v[i]
            # j's worst next velocity: the box point that brings it nearest q_i (furthest, for range)
            lo = np.maximum(v[L, j] - a_max * dt, -v_max)
            hi = np.minimum(v[L, j] + a_max * dt, v_max)
            near = np.clip((q_i - p[L, j]) / dt, lo, hi)
            far = np.where(q_i - p[L, j] > dt * (lo + hi) / 2, lo, hi)
            assert np.linalg.norm(q_i - (p[L, j] + dt * near)) >= 2 * lim.R_S - 1e-9, (case, i)
            assert np.linalg.norm(q_i - (p[L, j] + dt * far)) <= lim.R_C + 1e-9, (case, i)
    assert seen["certified"] >= 40 and seen["marked"] >= 20, seen


def test_one_way_loss_drops_each_direction_on_its_own_and_ages_the_holders_stamp():
    sc = scenario("six_formation")
    f = DistributedFilter(params=DistributedParams(loss="one-way", drop_probability=0.3, seed=4))
    f.reset(sc)
    p, v = sc.p0.copy(), np.zeros((sc.n, 3))
    differ = 0
    for _ in range(200):
        out = f.step(p, v, np.zeros((sc.n, 3)))
        p, v = p + sc.simulation.dt * out.v, out.v
        I, J = f._last_pairs[:, 0], f._last_pairs[:, 1]
        differ += int((f._stamp[I, J] != f._stamp[J, I]).sum())
    P = len(f._last_pairs)
    assert f.counts["exchanges"] == 2 * P * 200  # one per message
    assert 0.25 < f.counts["dropped"] / f.counts["exchanges"] < 0.35
    assert differ > 0.2 * P * 200  # the sides disagree often; with loss: pair they never do
    view = f.views(p, v, f._last_pairs)
    np.testing.assert_array_equal(view.age, f.k - np.concatenate([f._stamp[I, J], f._stamp[J, I]]))


def test_a_stale_message_brakes_its_holder_only():
    sc = scenario("head_on_swap")
    f = DistributedFilter(params=DistributedParams(loss="one-way", max_silence=3, drop_probability=0.5))
    f.reset(sc)

    class OneSided:
        """Draws that lose every message to agent 0 (the lower agent) and none to agent 1."""

        def random(self, shape):
            draw = np.ones(shape)
            draw[0] = 0.0
            return draw

    f._rng = OneSided()
    p, v = sc.p0.copy(), np.full((2, 3), 0.5)
    for _ in range(sc.delay_steps + 4):  # the start, tau, then 3 steps of silence to agent 0
        f.step(p, v, v)
    assert f.counts["stale"] == 0
    for _ in range(5):
        out = f.step(p, v, v)
    assert f.k - f._stamp[0, 1] > sc.delay_steps + 3 and f.k - f._stamp[1, 0] == sc.delay_steps
    assert REASON_NAMES[out.reason] == "stale_messages"
    dv = np.asarray(sc.limits.a_max) * sc.simulation.dt
    np.testing.assert_allclose(out.v[0], v[0] - np.clip(v[0], -dv, dv))  # 0 brakes
    assert not np.allclose(out.v[1], v[1] - np.clip(v[1], -dv, dv))  # 1 flies on its own row
    assert f.counts["stale"] == 5


def test_a_scenario_can_ask_for_one_way_loss():
    sc = scenario("six_formation", filter={"kind": "qp-distributed",
                                           "qp-distributed": {"loss": "one-way", "drop_probability": 0.2}})
    prm = sc.filter.params()
    assert prm.loss == "one-way" and DistributedParams().loss == "pair"
    with pytest.raises(ValueError):
        DistributedParams(loss="sometimes")


SHIPPED = sorted(p.stem for p in (ROOT / "scenarios").glob("*.yaml"))
# shortened so the suite stays short, each past the first pair or obstacle encounter
T_MAX = {"head_on_swap": 6.0, "six_formation": 2.0, "box_corridor": 6.0, "cylinder_forest": 6.0,
         "eleven_spheres": 1.5, "eleven_spheres_moved": 1.5, "mesh_obstacle": 2.5}


def test_every_shipped_scenario_is_in_the_one_way_flights():
    assert set(SHIPPED) == set(T_MAX)


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_fly_with_one_way_loss_and_pass_the_audit(name):
    _fly_one_way_and_audit(scenario(name, simulation={"t_max": T_MAX[name]}))


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_whole_shipped_flights_with_one_way_loss_pass_the_audit(name):
    _fly_one_way_and_audit(scenario(name))


def _fly_one_way_and_audit(sc):
    assert sc.delay_steps > 0
    f = DistributedFilter(params=ONE_WAY)
    res = simulate(sc, safety_filter=f)
    audit = audit_trajectory(res.trajectory, sc)
    assert audit.passed, [(c.name, c.worst_margin) for c in audit.constraints if c.hard]
    assert 0.15 < f.counts["dropped"] / f.counts["exchanges"] < 0.25
    assert f.counts["infeasible"] == 0


def _digest(traj) -> str:
    """sha256 of the trajectory rounded to 1e-9 m (robust to the last bit of a reordered sum)."""
    data = np.round(np.concatenate([traj.p.ravel(), traj.v.ravel()]), 9) + 0.0
    return hashlib.sha256(data.tobytes()).hexdigest()[:16]


# main at fdbf160 (before loss: one-way existed), eleven_spheres and six_formation for 0.4 s,
# drop_probability 0.2, seed 3: /work/main's DistributedFilter gave these digests
PAIR_DIGESTS = {"six_formation": "dba69a3aaefa6079", "eleven_spheres": "a430ebe1ab1611e1"}


@pytest.mark.parametrize("name", sorted(PAIR_DIGESTS))
def test_pair_loss_is_todays_filter_bit_for_bit(name):
    sc = scenario(name, simulation={"t_max": 0.4})
    runs = []
    for prm in (DistributedParams(drop_probability=0.2, seed=3),
                DistributedParams(drop_probability=0.2, seed=3, loss="pair")):
        runs.append(simulate(sc, safety_filter=DistributedFilter(params=prm)).trajectory)
    np.testing.assert_array_equal(runs[0].p, runs[1].p)
    assert _digest(runs[0]) == PAIR_DIGESTS[name]


def test_the_compiled_unilateral_rows_are_the_readable_ones():
    """unilateral.unilateral_rows (compiled, from the history) against unilateral.view_rows
    (numpy, from the filter's local views) on a flight's steps with one-way loss."""
    sc = scenario("six_formation")
    f = DistributedFilter(params=DistributedParams(loss="one-way", drop_probability=0.5, seed=7))
    f.reset(sc)
    lim = f.limits
    rng = np.random.default_rng(2)
    p, v = sc.p0.copy(), np.zeros((sc.n, 3))
    compared = ranged = 0
    for k in range(120):
        out = f.step(p, v, rng.normal(0.0, 2.0, (sc.n, 3)))
        p, v = p + sc.simulation.dt * out.v, out.v
        if k % 10:
            continue
        pairs = f._last_pairs
        I, J = pairs[:, 0], pairs[:, 1]
        q = p + rng.normal(0.0, 0.3, p.shape)  # any present state: not the one of the stamps
        got = U.unilateral_rows(q, v, pairs, f._stamp[I, J], f._stamp[J, I], f._ranged[I, J], f.k, f._hist_p,
                                f._hist_v, lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt, lim.R_C,
                                lim.a_brake, 10_000)
        ref = U.view_rows(f.views(q, v, pairs), lim.R_S, lim.R_C, lim.a_max, lim.braking_fraction, lim.kappa,
                          lim.a_brake, lim.dt)
        np.testing.assert_array_equal(got[0], ref.agent)
        np.testing.assert_array_equal(got[4], ref.kind)
        np.testing.assert_allclose(got[1], ref.G, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[2], ref.b_soft, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(got[3], ref.b_hard, rtol=1e-9, atol=1e-9)
        compared += len(ref.agent)
        ranged += int((ref.kind == R.RANGE).sum())
    assert compared > 500 and ranged > 50 and (f._stamp != f._stamp.T).any()


def test_one_way_sensing_reaches_as_far_as_one_agent_alone_must_brake():
    """With loss: one-way one agent's soft rows brake the relative velocity at a_brake, so the
    reach in the sensing radius is s^2 / (2 a_brake), not the halves' s^2 / (4 a_brake)."""
    sc = scenario("six_formation")
    radius = {}
    for loss in ("pair", "one-way"):
        f = DistributedFilter(params=DistributedParams(loss=loss))
        f.reset(sc)
        radius[loss] = f.sensing_radius(np.array([0.0, 1.0, 4.0]))
    a_brake = f.limits.a_brake
    np.testing.assert_allclose(radius["one-way"] - radius["pair"], np.array([0.0, 1.0, 16.0]) / (4 * a_brake))


@pytest.mark.slow
def test_deadlock_is_reported_with_one_way_loss_too():
    """Two agents told to fly straight through each other, 20 % of the messages lost one way:
    they stop face to face, each 2 R_S clear of the other, and both are reported stuck."""
    sc = scenario("head_on_swap")
    f = DistributedFilter(params=DistributedParams(loss="one-way", drop_probability=0.2, seed=3, deadlock_time=0.5))
    f.reset(sc)
    dt = sc.simulation.dt
    p = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    v = np.zeros((2, 3))
    closest = np.inf
    for _ in range(int(3.0 / dt)):
        v_nom = np.sign(p[::-1] - p) * np.array([1.0, 0.0, 0.0])
        out = f.step(p, v, v_nom)
        assert out.status == STATUS_OK
        p, v = p + dt * out.v, out.v
        closest = min(closest, float(np.linalg.norm(p[0] - p[1])))
    assert closest >= 2 * sc.limits.R_S
    summary = f.summary()
    assert summary["loss"] == "one-way" and sorted(summary["deadlocked_now"]) == [0, 1]
