"""The O(neighbours) kernels equal their O(n^2) definitions, to the bit, on random swarms and on
agents placed exactly at the cell list's cube borders (issue 16, item 2)."""

from __future__ import annotations

import numpy as np
import pytest

from planners import apf, kernels


def dense(p, goals, centers, radii, r_agent, k_rep, d_max, improved):
    """The (n, K + n) table of the dense kernel: obstacles, then every agent (-inf on the diagonal)."""
    n = len(p)
    own = np.where(np.eye(n, dtype=bool), -np.inf, r_agent)
    R = np.ascontiguousarray(np.concatenate([radii, own], axis=1))
    C = np.ascontiguousarray(np.concatenate([centers, p]))
    return kernels.sphere_repulsion(p, goals, C, R, k_rep, d_max, improved, apf.D_OBS_FLOOR)


def swarms(rng):
    """Random states: a loose cloud, a tight cluster, a lattice, coincident agents."""
    yield rng.uniform(-20, 20, (300, 3))
    yield rng.normal(size=(200, 3)) * 0.7
    g = np.stack(np.meshgrid(np.arange(8), np.arange(8), np.arange(3), indexing="ij"), -1).reshape(-1, 3) * 1.0
    yield g + rng.normal(size=g.shape) * 0.05
    same = rng.normal(size=(40, 3))
    same[10:20] = same[0]
    yield same
    yield rng.uniform(-1e4, 1e4, (50, 3))  # far apart: no pair within reach


def borders(cutoff):
    """Pairs straddling cube faces, edges and corners at just inside, at and just beyond the
    cut-off; the cube side is 1.001 cutoff, so multiples of it are the cube borders."""
    h = 1.001 * cutoff
    pts = []
    for m in (-3, -1, 0, 1, 2, 7):
        base = np.array([m * h, m * h, 0.0])
        for scale in (1 - 1e-12, 1 - 1e-9, 1.0, 1 + 1e-9, 0.5):
            for axis in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([1.0, 1.0, 1.0]) / np.sqrt(3)):
                pts.append(base - 0.5 * scale * cutoff * axis)
                pts.append(base + 0.5 * scale * cutoff * axis)
    pts = np.array(pts)
    pts = np.concatenate([pts, pts[:20] + np.array([0, 0, h])])  # a second layer one cube up
    return pts


@pytest.mark.parametrize("improved", [True, False])
def test_cell_list_repulsion_equals_the_dense_kernel(improved):
    rng = np.random.default_rng(16)
    k_rep, d_max, r_agent = 2e-4, 1.0, 0.5
    states = list(swarms(rng)) + [borders(d_max + r_agent)]
    touched = 0
    for p in states:
        p = np.ascontiguousarray(p, dtype=float)
        n = len(p)
        K = 6
        centers = rng.uniform(p.min(0) - 1, p.max(0) + 1, (K, 3))
        radii = np.ascontiguousarray(np.broadcast_to(rng.uniform(0.2, 1.0, K), (n, K)).copy())
        radii[:, 1] = -np.inf  # a column left out (a non-sphere shape)
        goals = p + rng.uniform(-10, 10, (n, 3))
        goals[0] = p[0]  # one agent at its goal: d_goal = 0
        want = dense(p, goals, centers, radii, r_agent, k_rep, d_max, improved)
        got = kernels.sphere_repulsion_cells(p, goals, centers, radii, r_agent, k_rep, d_max, improved, apf.D_OBS_FLOOR)
        np.testing.assert_array_equal(got, want)
        no_obstacles = kernels.sphere_repulsion_cells(p, goals, np.zeros((0, 3)), np.zeros((n, 0)), r_agent, k_rep,
                                                      d_max, improved, apf.D_OBS_FLOOR)
        np.testing.assert_array_equal(no_obstacles, dense(p, goals, np.zeros((0, 3)), np.zeros((n, 0)), r_agent,
                                                          k_rep, d_max, improved))
        touched += int(np.count_nonzero(np.abs(no_obstacles).sum(axis=1)))
    assert touched > 300  # the states must put many agents in each other's field


def test_border_pairs_are_the_ones_the_field_sees():
    # the border state is built so that some pairs are just inside the cut-off across a cube
    # border: without them in the sum the kernels would differ
    cutoff = 1.5
    p = borders(cutoff)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    inside = (d > 0.999 * cutoff) & (d <= cutoff)
    cube = np.floor(p / (1.001 * cutoff)).astype(int)
    crossing = inside & (cube[:, None] != cube[None]).any(axis=2)
    assert crossing.sum() >= 10


def test_no_agent_field_without_repel_agents():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(30, 3)) * 0.5
    goals = p + 1.0
    centers = np.array([[0.0, 0.0, 0.0]])
    radii = np.full((30, 1), 0.6)
    got = kernels.sphere_repulsion_cells(p, goals, centers, radii, -np.inf, 2e-4, 1.0, True, apf.D_OBS_FLOOR)
    want = kernels.sphere_repulsion(p, goals, centers, radii, 2e-4, 1.0, True, apf.D_OBS_FLOOR)
    np.testing.assert_array_equal(got, want)


def test_non_finite_positions_do_not_break_the_cell_list():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(20, 3))
    p[3] = np.nan
    p[4, 0] = np.inf
    goals = p + 1.0
    empty_c, empty_r = np.zeros((0, 3)), np.zeros((20, 0))
    got = kernels.sphere_repulsion_cells(p, goals, empty_c, empty_r, 0.5, 2e-4, 1.0, False, apf.D_OBS_FLOOR)
    want = dense(p, goals, empty_c, empty_r, 0.5, 2e-4, 1.0, False)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("protocol", [(0.0, 1.0, False), (1.0, 0.0, False), (1.0, 4.0, False), (1.0, 4.0, True)])
def test_paired_consensus_equals_the_per_link_kernel(protocol):
    sig, lin, adaptive = protocol
    rng = np.random.default_rng(5)
    for n, density, symmetric in ((50, 0.1, True), (50, 0.1, False), (200, 0.03, True), (7, 1.0, True)):
        A = (rng.random((n, n)) < density) * rng.uniform(0.5, 2.0, (n, n))
        np.fill_diagonal(A, 0.0)
        if symmetric:
            A = np.triu(A) + np.triu(A).T
        ii, jj = np.nonzero(A)
        ei, ej = ii.astype(np.int64), jj.astype(np.int64)
        a = np.ascontiguousarray(A[ii, jj])
        rev = kernels.reverse_links(ei, ej, n)
        assert np.all(rev[rev >= 0] < len(ei)) and np.all(ei[rev[rev >= 0]] == ej[rev >= 0])
        assert symmetric == bool(np.all(rev >= 0))
        E = rng.normal(size=(n, 3)) * rng.choice([1e-6, 1.0, 30.0], size=(n, 1))
        E[1] = E[0]  # D = 0 on their link
        want = kernels.consensus(E, ei, ej, a, 0.5, sig, lin, adaptive)
        got = kernels.consensus_paired(E, ei, ej, rev, a, 0.5, sig, lin, adaptive)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", ["cylinder_forest", "box_corridor", "mesh_obstacle"])
def test_shape_prefilter_keeps_every_entry_within_d_max(name):
    # the lower bounds of kernels.bounding_pairs never exceed the exact d_obs: every pair
    # the dense table has within d_max is in the sparse set
    from planners.paper import PaperPlanner
    from safeform.world.scenario import load_scenario

    sc = load_scenario(f"scenarios/{name}.yaml")
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    obs, ns, d_max = pl.obstacles, pl.obstacles.non_spheres, pl.prm.d_max
    rng = np.random.default_rng(4)
    k = rng.choice(ns, size=400)
    p = obs.centers[k] + rng.normal(size=(400, 3)) * (obs.radii[k, None] * 0.7 + 0.5)
    p[:5] = obs.centers[k[:5]]  # inside: negative signed distance
    ii, jj = kernels.bounding_pairs(np.ascontiguousarray(p), *pl._shape_bounds, d_max)
    got = set(zip(ii.tolist(), jj.tolist()))
    want = set()
    for col, kk in enumerate(ns):
        sd = obs.surface_distance(p, np.full(len(p), kk))[0] - pl.R_S
        want |= {(int(i), col) for i in np.flatnonzero(sd <= d_max)}
    assert want and want <= got
    assert len(got) < len(p) * len(ns)  # and it is a filter


def test_hashed_and_dense_grid_paths_both_equal_the_dense_kernel():
    # a cluster alone bins into a dense grid; one far outlier makes the bounding box too
    # large for one, so the same cluster then goes through the hashed cell list
    rng = np.random.default_rng(9)
    cluster = rng.normal(size=(150, 3)) * 0.8
    k_rep, d_max, r_agent = 2e-4, 1.0, 0.5
    h = 1.001 * (d_max + r_agent)
    _, _, _, dims = kernels.dense_grid(np.ascontiguousarray(cluster), h)
    assert dims.prod() > 0
    far = np.concatenate([cluster, [[1e5, 0.0, 0.0]]])
    _, _, _, dims = kernels.dense_grid(far, h)
    assert dims.prod() == 0
    for p in (np.ascontiguousarray(cluster), far):
        goals = p + 3.0
        empty_c, empty_r = np.zeros((0, 3)), np.zeros((len(p), 0))
        got = kernels.sphere_repulsion_cells(p, goals, empty_c, empty_r, r_agent, k_rep, d_max, True, apf.D_OBS_FLOOR)
        want = dense(p, goals, empty_c, empty_r, r_agent, k_rep, d_max, True)
        np.testing.assert_array_equal(got, want)
        assert np.count_nonzero(np.abs(got).sum(axis=1)) > 100


def _bounding_pairs_by_definition(p, centers, radii, vertical, d_max):
    """Every (agent, column) pair whose lower bound is within d_max (or not finite), row-major."""
    bound = d_max + 1e-9 * (1.0 + abs(d_max))
    out = []
    for i in range(len(p)):
        for k in range(len(centers)):
            x = p[i] - centers[k]
            if vertical[k]:
                x = x.copy()
                x[2] = 0.0
            with np.errstate(all="ignore"):
                lower = np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]) - radii[k]
            if lower <= bound or not np.isfinite(lower):
                out.append((i, k))
    return out


def test_windowed_bounding_pairs_equal_the_full_scan():
    # the x-window search must keep every pair the n x K scan keeps, in the same order,
    # also for agents and columns with non-finite or huge coordinates
    rng = np.random.default_rng(12)
    K = 25
    centers = rng.uniform(-20, 20, (K, 3))
    radii = rng.uniform(0.3, 4.0, K)
    vertical = rng.random(K) < 0.5
    centers[3, 1] = np.nan
    radii[4] = np.inf
    centers[5, 0] = 1e200
    p = rng.uniform(-25, 25, (300, 3))
    p[:20] = centers[rng.integers(0, K, 20)] + rng.normal(size=(20, 3)) * 0.1  # on the axes
    p[20, 2] = np.nan
    p[21, 0] = -np.inf
    p[22] = 1e160
    for d_max in (0.0, 1.0, 5.0):
        ii, kk = kernels.bounding_pairs(np.ascontiguousarray(p), centers, radii, vertical, d_max)
        got = list(zip(ii.tolist(), kk.tolist()))
        assert got == _bounding_pairs_by_definition(p, centers, radii, vertical, d_max)
        assert len(got) > 40


def verlet_walk(rng, n_steps=120):
    """A jittered 1 m grid that drifts (a common shift, which the list ignores), deforms
    slowly, is pulled apart and squeezed now and then, and ends with a far outlier (no dense
    grid) and a NaN: (p, goals) per step."""
    g = np.stack(np.meshgrid(np.arange(10), np.arange(8), np.arange(2), indexing="ij"), -1).reshape(-1, 3) * 1.0
    p = g + rng.normal(size=g.shape) * 0.05
    goals = p + np.array([30.0, 0.0, 0.0])
    for k in range(n_steps):
        p = p + np.array([0.004, 0.0, 0.0]) + rng.normal(size=p.shape) * 0.004
        if k % 37 == 36:
            p = p * (1.1 if k % 2 else 0.92)  # a jump: the list must be rebuilt
        yield np.ascontiguousarray(p), goals
    far = p.copy()
    far[5] = [1e6, 0.0, 0.0]
    yield far, goals
    bad = p.copy()
    bad[7, 1] = np.nan
    yield bad, goals
    yield p, goals


@pytest.mark.parametrize("improved", [True, False])
def test_verlet_list_repulsion_equals_the_cell_list_kernel_step_by_step(improved):
    rng = np.random.default_rng(7)
    k_rep, d_max, r_agent = 2e-4, 1.0, 0.5
    rep = kernels.RepulsionCells()
    centers = np.array([[3.0, 3.0, 0.5], [6.0, 2.0, 0.0], [20.0, 0.0, 0.0]])
    radii = None
    steps = 0
    for p, goals in verlet_walk(rng):
        n = len(p)
        if radii is None:
            radii = np.ascontiguousarray(np.broadcast_to([0.8, 0.5, 1.0], (n, 3)).copy())
            radii[:, 1] = -np.inf  # a column left out (a non-sphere shape)
        want = kernels.sphere_repulsion_cells(p, goals, centers, radii, r_agent, k_rep, d_max, improved,
                                              apf.D_OBS_FLOOR)
        got = rep(p, goals, centers, radii, r_agent, k_rep, d_max, improved, apf.D_OBS_FLOOR)
        np.testing.assert_array_equal(got, want)
        steps += 1
    # the list is reused (most steps) and rebuilt after each jump and after the bad states
    assert 4 <= rep.builds < steps // 3
    # no agent part: the plain kernel
    p, goals = next(verlet_walk(np.random.default_rng(1)))
    np.testing.assert_array_equal(rep(p, goals, centers, radii, -np.inf, k_rep, d_max, improved, apf.D_OBS_FLOOR),
                                  kernels.sphere_repulsion_cells(p, goals, centers, radii, -np.inf, k_rep, d_max,
                                                                 improved, apf.D_OBS_FLOOR))


def test_verlet_holds_only_within_half_the_skin_of_relative_motion():
    rng = np.random.default_rng(3)
    p0 = rng.normal(size=(50, 3))
    assert kernels.verlet_holds(p0 + 100.0, p0, 0.3)  # a common shift moves no pair
    moved = p0.copy()
    moved[4] += [0.14, 0.0, 0.0]
    assert kernels.verlet_holds(moved, p0, 0.3)
    moved[4] += [0.02, 0.0, 0.0]
    assert not kernels.verlet_holds(moved, p0, 0.3)
    assert not kernels.verlet_holds(p0[:49], p0, 0.3)
    moved[2, 2] = np.nan
    assert not kernels.verlet_holds(moved, p0, 0.3)


def test_verlet_list_keeps_a_pair_that_starts_near_its_reach_and_closes_in():
    # a pair listed at cutoff + 0.296 m (skin 0.3) that closes 0.298 m without a rebuild
    # must be inside the cut-off and pushed, as the cell-list kernel pushes it; the other
    # agents are uniform at random (no lattice keeps them away from the cut-off)
    rng = np.random.default_rng(11)
    k_rep, d_max, r_agent = 2e-4, 1.0, 0.5
    cutoff = d_max + r_agent
    p = rng.uniform(0.0, 8.0, size=(60, 3))
    p[0] = [20.0, 20.0, 20.0]
    p[1] = p[0] + [cutoff + 0.296, 0.0, 0.0]
    goals = p + np.array([30.0, 0.0, 0.0])
    centers = np.array([[3.0, 3.0, 0.5]])
    radii = np.full((60, 1), 0.8)
    rep = kernels.RepulsionCells()
    np.testing.assert_array_equal(rep(p, goals, centers, radii, r_agent, k_rep, d_max, True, apf.D_OBS_FLOOR),
                                  kernels.sphere_repulsion_cells(p, goals, centers, radii, r_agent, k_rep, d_max,
                                                                 True, apf.D_OBS_FLOOR))
    moved = p.copy()
    moved[0] += [0.149, 0.0, 0.0]
    moved[1] -= [0.149, 0.0, 0.0]
    assert np.linalg.norm(moved[1] - moved[0]) < cutoff  # now within the cut-off
    builds = rep.builds
    got = rep(moved, goals, centers, radii, r_agent, k_rep, d_max, True, apf.D_OBS_FLOOR)
    assert rep.builds == builds  # reused, not rebuilt
    want = kernels.sphere_repulsion_cells(moved, goals, centers, radii, r_agent, k_rep, d_max, True,
                                          apf.D_OBS_FLOOR)
    np.testing.assert_array_equal(got, want)
    assert np.abs(want[0]).max() > 0 and want[0, 0] < 0  # the pair does push agent 0 away from agent 1


def test_paired_consensus_roots_are_pows_over_every_magnitude():
    # For alpha = 1/2 the paired kernel takes |D|^(1/2) from sqrt where that is pow's double
    # (kernels._sqrt_is_pow) and from pow elsewhere: over differences from 1e-300 to 1e300,
    # zeros, subnormals, powers of two and non-finite ones it must give the per-link
    # kernel's (pow's) bits. The agents are in disjoint pairs (2k, 2k + 1), so each u_i is
    # one link's term: the roots are compared one by one (~6 10^5 of them, about 1 in 10
    # through pow), not only their sums.
    rng = np.random.default_rng(17)
    n = 400_000
    E = np.exp(rng.uniform(-690, 690, (n, 3))) * rng.choice([-1.0, 1.0], (n, 3))
    E[:2000] = rng.normal(size=(2000, 3)) * 0.1  # the flights' magnitudes
    E[2000:2100] = 2.0 ** rng.integers(-1070, 1000, (100, 3))  # powers of two, subnormals
    E[2100:2110] = 0.0
    E[2110, 0], E[2111, 1], E[2112, 2] = np.inf, np.nan, -np.inf
    first = np.arange(0, n, 2, dtype=np.int64)
    ii = np.concatenate([first, first + 1])
    jj = np.concatenate([first + 1, first])
    rev = kernels.reverse_links(ii, jj, n)
    a = np.ones(len(ii))
    for sig, lin, adaptive in ((1.0, 0.0, False), (1.0, 4.0, True)):
        want = kernels.consensus(E, ii, jj, a, 0.5, sig, lin, adaptive)
        got = kernels.consensus_paired(E, ii, jj, rev, a, 0.5, sig, lin, adaptive)
        np.testing.assert_array_equal(got, want)
    D = np.abs(E[first + 1] - E[first])
    assert np.count_nonzero(np.isfinite(D) & (D > 0)) > 5 * 10**5
