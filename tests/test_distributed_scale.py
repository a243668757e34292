"""qp-distributed at scale (issue 16, item 2): the compiled shortcut is _agent_step's first
branch, and the per-pair sensing radius never misses a pair that a brute-force search over
all pairs finds within its radius."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from safeform.filter.distributed import DistributedFilter
from safeform.filter.distributed import kernels as DK
from safeform.filter.distributed.filter import MARGIN_Z, REFRESH, Z_CAP
from safeform.world.generate import GenerateParams, generate_scenario
from safeform.world.scenario import load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def head_on():
    f = DistributedFilter()
    f.reset(load_scenario(ROOT / "scenarios" / "head_on_swap.yaml").with_overrides(filter={"kind": "qp-distributed"}))
    return f


def test_the_compiled_shortcut_is_the_agent_steps_first_branch(head_on):
    f, lim = head_on, head_on.limits
    rng = np.random.default_rng(7)
    n, rows_per = 300, 4
    v = rng.uniform(-1, 1, (n, 3)) * lim.v_max * rng.choice([0.2, 1.0], size=(n, 1))
    v_nom = v + rng.normal(size=(n, 3)) * rng.choice([1e-4, 1e-2, 1.0], size=(n, 1))
    v_nom[5] = np.nan
    agent = np.repeat(np.arange(n), rows_per)
    G = rng.normal(size=(len(agent), 3))
    G[::17] = 0.0  # degenerate rows
    b_soft = np.einsum("mc,mc->m", G, v[agent]) + rng.normal(size=len(agent)) * 0.02
    b_hard = b_soft - np.abs(rng.normal(size=len(agent))) * 0.01
    b_hard[::34] = 1.0  # a degenerate hard row asking for more than nothing
    order = np.argsort(agent, kind="stable")
    starts = np.searchsorted(agent[order], np.arange(n + 1))
    out, done = DK.local_shortcut(v, v_nom, G, b_soft, b_hard, order, starts, lim.v_max, lim.a_max, lim.dt, Z_CAP,
                                  MARGIN_Z)
    assert 0 < done.sum() < n - 1 and not done[5]
    for i in range(n):
        if i == 5:
            continue
        sel = order[starts[i]:starts[i + 1]]
        before = f.counts["skipped"]
        vi, reason, _, iters = f._agent_step(v[i], v_nom[i], G[sel], b_soft[sel], b_hard[sel])
        took_shortcut = f.counts["skipped"] == before + 1
        assert took_shortcut == done[i], i
        if done[i]:
            np.testing.assert_array_equal(out[i], vi)


def _brute_force(f, P, Vel):
    """Every pair within its own sensing radius, over all n (n - 1) / 2 pairs."""
    I, J = np.triu_indices(len(P), 1)
    dist = np.linalg.norm(P[I] - P[J], axis=1)
    s = f._closing_bound(np.linalg.norm(Vel[I] - Vel[J], axis=1))
    keep = dist <= f.sensing_radius(s)
    return set(zip(I[keep].tolist(), J[keep].tolist()))


def test_the_neighbour_search_finds_every_pair_within_its_radius():
    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="spheres", seed=3, agents=120, formation="grid",
                                                             density=0.0)))
    sc = sc.with_overrides(filter={"kind": "qp-distributed"})
    f = DistributedFilter()
    f.reset(sc)
    rng = np.random.default_rng(11)
    lim = f.limits
    # a swarm that spreads apart at various speeds, some agents much faster: pairs enter and
    # leave their radii during a search period
    P = rng.uniform(-40, 40, (sc.n, 3))
    Vel = rng.normal(size=(sc.n, 3)) * rng.choice([0.05, 0.5, 2.5], size=(sc.n, 1))
    Vel = np.clip(Vel, -lim.v_max, lim.v_max)
    acc = rng.uniform(-1, 1, (sc.n, 3)) * lim.a_max
    found = 0
    f._hist_p[:] = P
    f._hist_v[:] = Vel
    for k in range(3 * REFRESH):
        f._hist_p[k % f.H] = P
        f._hist_v[k % f.H] = Vel
        got = f._neighbour_pairs(k, k)
        want = _brute_force(f, P, Vel)
        fixed = set(map(tuple, f._fixed_pairs.tolist()))
        assert want <= set(map(tuple, got.tolist()))
        assert set(map(tuple, got.tolist())) <= want | fixed
        found += len(want - fixed)
        Vel = np.clip(Vel + acc * lim.dt, -lim.v_max, lim.v_max)
        P = P + Vel * lim.dt
    assert found > 100
    # far fewer than all pairs at the constant radius r(2 ||v_max||)
    assert len(got) < sc.n * (sc.n - 1) / 2 / 3


def test_the_compiled_pair_rows_are_the_rows_of_rows_py():
    from safeform.filter.distributed import rows as R

    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="spheres", seed=2, agents=60, formation="grid",
                                                             density=0.0)))
    f = DistributedFilter()
    f.reset(sc.with_overrides(filter={"kind": "qp-distributed"}))
    lim = f.limits
    rng = np.random.default_rng(5)
    n = sc.n
    f._hist_p[:] = rng.normal(size=f._hist_p.shape) * 3
    f._hist_v[:] = rng.uniform(-1, 1, f._hist_v.shape) * lim.v_max
    f._hist_p[7, 3] = f._hist_p[7, 4]  # a coincident stamped pair
    f._hist_v[7, 3] = f._hist_v[7, 4]
    f.k = 60
    I, J = np.triu_indices(n, 1)
    pairs = np.column_stack([I, J])[rng.random(len(I)) < 0.2].astype(np.int64)
    pairs = np.concatenate([np.array([[3, 4]]), pairs[~((pairs[:, 0] == 3) & (pairs[:, 1] == 4))]])
    stamps = rng.integers(0, 61, len(pairs))
    stamps[0] = 7
    ranged = rng.random(len(pairs)) < 0.5
    f._ranged = np.zeros((n, n), bool)
    f._ranged[pairs[ranged, 0], pairs[ranged, 1]] = True
    f._ranged[pairs[ranged, 1], pairs[ranged, 0]] = True
    p = rng.normal(size=(n, 3)) * 3
    v = rng.uniform(-1, 1, (n, 3)) * lim.v_max
    view = f.views(p, v, pairs, stamps=(stamps, stamps))
    sep = R.separation_rows(view, lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt)
    rng_rows = R.range_rows(view, lim.R_C, lim.a_max, lim.a_brake, lim.kappa, lim.dt)
    want = [np.concatenate([getattr(sep, a), getattr(rng_rows, a)]) for a in ("agent", "G", "b_soft", "b_hard", "kind")]
    got = DK.pair_rows(p, v, pairs, stamps.astype(np.int64), ranged, f.k, f._hist_p, f._hist_v, lim.R_S, lim.a_max,
                       lim.braking_fraction, lim.kappa, lim.dt, lim.R_C, lim.a_brake, 40)
    assert rng_rows.agent.size and ranged.sum() >= 10
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[4], want[4])
    for g, w in zip(got[1:4], want[1:4]):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
    stale = np.zeros(n, bool)
    stale[np.unique(view.agent[view.age > 40])] = True
    np.testing.assert_array_equal(got[5], stale)


def test_group_rows_is_a_stable_argsort():
    rng = np.random.default_rng(3)
    for n, M in ((1, 0), (5, 40), (200, 3000)):
        agent = rng.integers(0, n, M).astype(np.int64)
        order, starts = DK.group_rows(agent, n)
        want = np.argsort(agent, kind="stable")
        np.testing.assert_array_equal(order, want)
        np.testing.assert_array_equal(starts, np.searchsorted(agent[want], np.arange(n + 1)))


def _random_rows_world(seed: int):
    """A reset 60-agent filter with a random history, neighbour pairs (sorted, some not
    ranged, one coincident), stamps, obstacle rows (some degenerate) and states."""
    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="spheres", seed=2, agents=60, formation="grid",
                                                             density=0.0)))
    f = DistributedFilter()
    f.reset(sc.with_overrides(filter={"kind": "qp-distributed"}))
    lim = f.limits
    rng = np.random.default_rng(seed)
    n = sc.n
    # slow agents in a 2.4 m cube (range rows within reach, some pairs too close), their
    # stamped states near the present ones
    P0 = rng.uniform(-1.2, 1.2, (n, 3))
    f._hist_p[:] = P0 + rng.normal(size=f._hist_p.shape) * 1e-3
    f._hist_v[:] = rng.uniform(-1, 1, f._hist_v.shape) * 0.05
    f._hist_p[7, 3] = f._hist_p[7, 4]  # a coincident stamped pair
    f._hist_v[7, 3] = f._hist_v[7, 4]
    I, J = np.triu_indices(n, 1)
    pairs = np.column_stack([I, J])[rng.random(len(I)) < 0.08].astype(np.int64)
    pairs = np.unique(np.concatenate([np.array([[3, 4]]), pairs]), axis=0)  # sorted by i n + j
    stamps = rng.integers(0, 61, len(pairs)).astype(np.int64)
    stamps[(pairs[:, 0] == 3) & (pairs[:, 1] == 4)] = 7
    ranged = rng.random(len(pairs)) < 0.7
    p = P0 + rng.normal(size=(n, 3)) * 1e-3
    v = rng.uniform(-1, 1, (n, 3)) * 0.05
    # nominals: most a small push (many agents keep every row), some far, one not finite
    v_nom = v + rng.normal(size=(n, 3)) * rng.choice([1e-6, 1e-3, 1.0], size=(n, 1))
    v_nom[11] = np.nan
    m_obs = 40
    obs_agent = np.sort(rng.integers(0, n, m_obs)).astype(np.int64)
    obs_G = rng.normal(size=(m_obs, 3))
    obs_G[::13] = 0.0
    obs_hard = np.einsum("mc,mc->m", obs_G, v[obs_agent]) - np.abs(rng.normal(size=m_obs))
    obs_hard[::26] = 1.0  # degenerate and asking for more than nothing
    obs_soft = obs_hard + np.abs(rng.normal(size=m_obs)) * 0.01
    return f, lim, n, pairs, stamps, ranged, p, v, v_nom, (obs_agent, obs_G, obs_soft, obs_hard)


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_the_fused_shortcut_and_agent_rows_are_the_row_table(seed):
    """kernels.pair_shortcut and kernels.agent_rows (the filter's step with loss: pair) give,
    to the bit, what the row table of kernels.pair_rows and the obstacle rows, grouped by
    kernels.group_rows, gives to local_shortcut and to each agent's slice; so does the
    threaded kernels.pair_shortcut_parallel."""
    f, lim, n, pairs, stamps, ranged, p, v, v_nom, (oa, oG, os, oh) = _random_rows_world(seed)
    k, age_max = 60, 40
    consts = (lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt, lim.R_C, lim.a_brake)
    # the row table: obstacle rows first, then the pair rows
    agent, G, b_soft, b_hard, kind, stale = DK.pair_rows(p, v, pairs, stamps, ranged, k, f._hist_p, f._hist_v,
                                                         lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt,
                                                         lim.R_C, lim.a_brake, age_max)
    agent = np.concatenate([oa, agent])
    G, b_soft, b_hard = np.concatenate([oG, G]), np.concatenate([os, b_soft]), np.concatenate([oh, b_hard])
    firm = np.concatenate([np.ones(len(oa), bool), np.zeros(len(kind), bool)])
    order, starts = DK.group_rows(agent, n)
    want_out, want_done = DK.local_shortcut(v, v_nom, G, b_soft, b_hard, order, starts, lim.v_max, lim.a_max, lim.dt,
                                            Z_CAP, MARGIN_Z)
    # the fused path
    nrm, pi, vbar, ages, stale2 = DK.pair_frames(pairs, stamps, k, f._hist_p, f._hist_v, lim.dt, age_max, n)
    frame = (ranged, nrm, pi, vbar, ages, *DK.pair_index(pairs, n))
    obs = (oG, os, oh, *DK.group_rows(oa, n))
    out, done = DK.pair_shortcut(p, v, v_nom, pairs, *frame, *obs, *consts, lim.v_max, Z_CAP, MARGIN_Z)
    assert 5 < want_done.sum() < n - 5 and not want_done[11]
    np.testing.assert_array_equal(done, want_done)
    np.testing.assert_array_equal(out, want_out)
    # the threaded shortcut (n >= PARALLEL_FROM) is the same bits
    out_par, done_par = DK.pair_shortcut_parallel(p, v, v_nom, pairs, *frame, *obs, *consts, lim.v_max, Z_CAP,
                                                  MARGIN_Z)
    np.testing.assert_array_equal(done_par, want_done)
    np.testing.assert_array_equal(out_par, want_out)
    np.testing.assert_array_equal(stale2, stale)
    assert stale.any()
    for i in range(n):
        sel = order[starts[i]:starts[i + 1]]
        got = DK.agent_rows(i, p, v, *frame, *obs, *consts)
        for g, w in zip(got, (G[sel], b_soft[sel], b_hard[sel], firm[sel])):
            np.testing.assert_array_equal(g, w)


def test_carried_stamps_are_the_exchange_table():
    """kernels.carry_stamps (per-pair stamps, loss: pair) gives the stamps and drop counts that
    kernels.exchange_update writes into the (n, n) tables, over steps on which pairs enter,
    stay, leave and come back, with lost exchanges and the first D steps."""
    rng = np.random.default_rng(4)
    n, D = 30, 3
    was = np.zeros((n, n), bool)
    table = np.zeros((n, n), np.int64)
    last = np.zeros((0, 2), np.int64)
    last_stamp = np.zeros(0, np.int64)
    I, J = np.triu_indices(n, 1)
    keep = rng.random(len(I)) < 0.3
    kept = dropped_total = 0
    for k in range(80):
        keep = np.where(rng.random(len(I)) < 0.1, ~keep, keep)  # a tenth of the pairs flip
        pairs = np.ascontiguousarray(np.column_stack([I[keep], J[keep]]), dtype=np.int64)
        got = rng.random(len(pairs)) >= 0.4
        fresh = max(k - D, 0)
        want_dropped = DK.exchange_update(pairs, got, k <= D, was, last, table, fresh)
        stamp, dropped = DK.carry_stamps(pairs, got, k <= D, last, last_stamp, fresh, n)
        np.testing.assert_array_equal(stamp, table[pairs[:, 0], pairs[:, 1]])
        assert dropped == want_dropped
        kept += int((stamp < fresh).sum())
        dropped_total += dropped
        last, last_stamp = pairs, stamp
    assert kept > 100 and dropped_total > 100


def test_pair_stamps_are_the_neighbours_stamps():
    """With loss: pair, views read each pair's shared stamp; a pair that is not a neighbour
    now has none."""
    f = DistributedFilter()
    f.reset(load_scenario(ROOT / "scenarios" / "six_formation.yaml").with_overrides(filter={"kind": "qp-distributed"}))
    f._last_pairs = np.array([[0, 1], [0, 3], [2, 5]], dtype=np.int64)
    f._pair_stamp = np.array([4, 9, 2], dtype=np.int64)
    s_ij, s_ji = f.pair_stamps(np.array([[0, 3], [2, 5]]))
    np.testing.assert_array_equal(s_ij, [9, 2])
    np.testing.assert_array_equal(s_ji, [9, 2])
    with pytest.raises(KeyError):
        f.pair_stamps(np.array([[0, 2]]))


def test_a_large_swarm_takes_the_threaded_shortcut_and_the_same_steps(monkeypatch):
    """From ``parallel_from`` agents on the filter's step calls kernels.pair_shortcut_parallel,
    and the flight it gives is the serial kernel's to the bit (a 16-agent forest, so that the
    test stays small; a 17-agent threshold keeps it serial)."""
    from safeform.filter.distributed import DistributedParams
    from safeform.sim.loop import simulate

    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="forest", seed=5, agents=16, formation="grid",
                                                             t_max=0.3)))
    sc = sc.with_overrides(filter={"kind": "qp-distributed"})
    serial = simulate(sc, safety_filter=DistributedFilter()).trajectory
    calls = []
    threaded = DK.pair_shortcut_parallel

    def counted(*args):
        calls.append(1)
        return threaded(*args)

    monkeypatch.setattr(DK, "pair_shortcut_parallel", counted)
    simulate(sc, safety_filter=DistributedFilter(DistributedParams(parallel_from=17)))
    assert not calls
    par = simulate(sc, safety_filter=DistributedFilter(DistributedParams(parallel_from=16))).trajectory
    assert len(calls) >= par.T - 1
    for name in ("p", "v", "filter_status"):
        np.testing.assert_array_equal(getattr(par, name), getattr(serial, name))
