"""The centralised QP split into its independent parts (issue 16, item 2): the union of the
parts' solutions is the whole QP's (cvxpy's reference and the unsplit OSQP solve), step
status included, and parts whose rows the clipped nominal keeps are not solved."""

from __future__ import annotations

import numpy as np

from safeform.filter.qp import filter as Q
from safeform.filter.qp import kernels
from safeform.filter.qp.filter import QPFilter
from safeform.filter.reference import solve_reference
from safeform.workflows.bench import scaling_scenario
from safeform.world.scenario import load_scenario


def test_the_split_qp_is_the_whole_qp(monkeypatch):
    sc = scaling_scenario(40, load_scenario("scenarios/eleven_spheres.yaml"), 0.6)
    assert sc.n > Q.SPLIT_ABOVE
    rng = np.random.default_rng(0)
    split_steps = 0
    for trial in range(8):
        p = np.asarray(sc.p0, float) + rng.normal(size=(sc.n, 3)) * 0.05
        v = rng.uniform(-1, 1, (sc.n, 3)) * rng.choice([0.2, 0.6, 1.0])
        v_nom = v + rng.normal(size=(sc.n, 3)) * 3
        f = QPFilter()
        f.reset(sc)
        out = f.step(p, v, v_nom)
        ref = solve_reference(v, v_nom, f.build(p, v, v_nom).rows, f.limits)
        with monkeypatch.context() as m:
            m.setattr(Q, "SPLIT_ABOVE", 10**9)
            g = QPFilter()
            g.reset(sc)
            whole = g.step(p, v, v_nom)
        assert out.status == whole.status and out.reason == whole.reason
        np.testing.assert_allclose(out.v, ref, atol=1e-6)
        np.testing.assert_allclose(out.v, whole.v, atol=1e-6)
        split_steps += len(f._reduced) >= 2  # more than one part was solved
    assert split_steps >= 4


def test_row_components_group_the_rows_by_shared_agents():
    # rows 0..5 over agents: 0-1 pair, 1 alone, 2-3 pair, 4 alone, 3-5 pair, 6 alone
    row_i = np.array([0, 1, 2, 4, 3, 6])
    row_j = np.array([1, -1, 3, -1, 5, -1])
    rows = np.array([0, 1, 2, 3, 4, 5])
    order, bounds = kernels.row_components(rows, row_i, row_j, 7)
    parts = [order[bounds[c]:bounds[c + 1]].tolist() for c in range(len(bounds) - 1)]
    assert parts == [[0, 1], [2, 4], [3], [5]]
    # a subset of the rows: the pair row 2-3 left out splits nothing more, 3-5 joins 3 and 5 only
    order, bounds = kernels.row_components(np.array([1, 3, 4]), row_i, row_j, 7)
    assert [order[bounds[c]:bounds[c + 1]].tolist() for c in range(len(bounds) - 1)] == [[1], [3], [4]]


def _brute_pairs(p, radius, laid):
    n = len(p)
    i, j = np.triu_indices(n, 1)
    d2 = ((p[i] - p[j]) ** 2).sum(axis=1)
    keep = d2 <= radius * radius
    if laid.shape[0] == n:
        keep &= ~laid[i, j]
    return np.sort(i[keep].astype(np.int64) * n + j[keep])


def test_near_pair_keys_finds_every_pair_within_the_radius_once():
    """The compiled grid search of the pair check is the brute-force pair set: clustered and
    spread-out clouds (the coarsened grid), coincident points, a laid-out mask, n < 2."""
    rng = np.random.default_rng(3)
    clouds = [rng.uniform(-5, 5, (300, 3)), rng.uniform(-500, 500, (200, 3)) * [1, 1, 0.01],
              np.repeat(rng.uniform(0, 2, (40, 3)), 3, axis=0), np.zeros((1, 3))]
    clouds.append(np.vstack([clouds[0][:100], clouds[1][:100]]))
    for p in clouds:
        for radius in (0.0, 0.7, 3.0, 40.0):
            empty = np.zeros((0, 0), dtype=bool)
            got = kernels.near_pair_keys(p, radius, empty)
            assert np.array_equal(got, _brute_pairs(p, radius, empty))
            laid = rng.random((len(p), len(p))) < 0.5
            assert np.array_equal(kernels.near_pair_keys(p, radius, laid), _brute_pairs(p, radius, laid))


def test_the_slot_table_kernel_matches_its_definition():
    """slot_table's compiled pass against the table written out in NumPy (forest: cylinders,
    exact slots with radius R_S; empty slots inactive)."""
    from safeform.workflows.bench import forest_scenario
    sc = forest_scenario(60, 1.0)
    f = QPFilter()
    f.reset(sc)
    p = np.asarray(sc.p0, float)
    f.step(p, np.zeros_like(p), np.zeros_like(p))
    lay, obs, lim = f.layout, f.obstacles, f.limits
    nO = lay.n * lay.K_obs
    cand = np.random.default_rng(0).integers(-1, len(obs), nO)
    assert (cand >= 0).any() and (cand < 0).any() and len(lay.pairs)
    tb = Q.slot_table(lay, cand.reshape(lay.n, lay.K_obs), obs, lim)
    safe = np.maximum(cand, 0)
    assert np.array_equal(tb.me, np.concatenate([np.repeat(np.arange(lay.n), lay.K_obs), lay.pairs[:, 0]]))
    assert np.array_equal(tb.other_agent, np.concatenate([np.full(nO, -1), lay.pairs[:, 1]]))
    assert np.array_equal(tb.fixed[:nO], obs.centers[safe]) and not tb.fixed[nO:].any()
    exact = (cand >= 0) & (obs.kind[safe] != Q.SPHERE)
    assert np.array_equal(tb.exact_slots, np.flatnonzero(exact)) and np.array_equal(tb.slot_obstacle, cand[exact])
    radius = np.where(exact, lim.R_S, obs.radii[safe] + lim.R_S)
    assert np.array_equal(tb.radius, np.concatenate([radius, np.full(len(lay.pairs), 2 * lim.R_S)]))
    is_obs = lay.slot < nO
    assert np.array_equal(tb.active[is_obs], cand[lay.slot[is_obs]] >= 0) and tb.active[~is_obs].all()
    assert np.array_equal(tb.obstacle[is_obs], cand[lay.slot[is_obs]]) and (tb.obstacle[~is_obs] == -1).all()
    changed = Q._changed_slots(tb, tb, lay.n_slots)
    assert not changed.any()
    moved = Q.SlotTable(tb.me, tb.fixed + (np.arange(len(tb.fixed)) == 5)[:, None], tb.other_agent, tb.radius,
                        tb.active, tb.obstacle, tb.pair_slots)
    assert np.array_equal(np.flatnonzero(Q._changed_slots(tb, moved, lay.n_slots)), [5])


def test_the_compiled_cylinder_distance_has_the_geometry_bits():
    """kernels.cylinder_surface against safeform.world.geometry.cylinder_distance to the bit
    (signs of zeros included): outside, inside near the wall and near a cap, on the axis."""
    from safeform.world.geometry import cylinder_distance
    rng = np.random.default_rng(1)
    K = 30
    origin = rng.uniform(-3, 3, (K, 3))
    half = np.column_stack([rng.uniform(0.2, 1, K), np.zeros(K), rng.uniform(0.5, 3, K)])
    p = rng.uniform(-5, 5, (5000, 3))
    ob = rng.integers(0, K, len(p))
    ob[:20] = np.arange(20)
    p[:10] = origin[:10]  # the centre: inside, on the axis
    p[10:20, :2] = origin[10:20, :2]  # on the axis, above or below
    p[20:40] = origin[ob[20:40]] + rng.uniform(-0.2, 0.2, (20, 3))  # inside
    ag = np.arange(len(p))
    d, nrm, _ = cylinder_distance(p, origin[ob], half[ob, 0], half[ob, 2])
    d2, nrm2 = kernels.cylinder_surface(p, ag, ob, origin, half)
    assert (d < 0).any() and (d > 0).any()
    assert np.array_equal(d, d2) and np.array_equal(nrm, nrm2) and np.array_equal(np.signbit(nrm), np.signbit(nrm2))


def test_exact_entries_are_the_broad_phase_mask():
    """kernels.exact_entries is np.nonzero of valid & non-sphere & (h + R_S <= reach)."""
    rng = np.random.default_rng(2)
    n, kq, K = 50, 12, 9
    idx = rng.integers(0, K + 1, (n, kq))
    valid = idx < K
    h = rng.uniform(-1, 5, (n, kq))
    reach = rng.uniform(0, 4, n)
    sphere = rng.random(K + 1) < 0.4
    ii, kk = kernels.exact_entries(idx, valid, h, reach, sphere, 0.2)
    want = valid & ~sphere[np.where(valid, idx, 0)] & (h + 0.2 <= reach[:, None])
    assert want.any() and (~want).any()
    wi, wk = np.nonzero(want)
    assert np.array_equal(ii, wi) and np.array_equal(kk, wk)
