"""The APF forces of planners.apf are minus the gradients of their potentials (12)-(16).

Gradients are taken by central differences, h = 1e-6, on random points. Obstacles are
spheres (centre c, surface radius R): d_obs(q) = ||q - c|| - R, so grad d_obs = n1, the
unit normal from the obstacle to q, as ``repulsion_force`` expects.
"""

from __future__ import annotations

import numpy as np
import pytest

from planners import apf
from planners.perturbation import perturbation

H = 1e-6
K_ATT, D0 = 2.0, 2.0
K_REP, D_MAX = 0.3, 1.0  # k_rep larger than the paper's 0.0002 so the forces are O(1)


def num_grad(f, q: np.ndarray, h: float = H) -> np.ndarray:
    """Central-difference gradient of the scalar function f at q (3,)."""
    g = np.zeros(3)
    for c in range(3):
        e = np.zeros(3)
        e[c] = h
        g[c] = (float(f(q + e)) - float(f(q - e))) / (2 * h)
    return g


def random_direction(rng) -> np.ndarray:
    u = rng.normal(size=3)
    return u / np.linalg.norm(u)


# ---- attraction (12)-(13) ----------------------------------------------------------------


@pytest.mark.parametrize("branch", ["inside_d0", "beyond_d0"])
def test_attraction_force_is_minus_gradient(branch):
    rng = np.random.default_rng(0 if branch == "inside_d0" else 1)
    goal = rng.normal(size=3) * 5
    for _ in range(8):
        r = rng.uniform(0.05, D0 - 0.05) if branch == "inside_d0" else rng.uniform(D0 + 0.05, 30.0)
        q = goal + r * random_direction(rng)
        F = apf.attraction_force(q, goal, K_ATT, D0)
        G = num_grad(lambda x: apf.attraction_potential(x, goal, K_ATT, D0), q)
        np.testing.assert_allclose(F, -G, rtol=1e-6, atol=1e-7)
        # (13) by hand: within d0 k_att (goal - q); beyond, scaled by d0/d_goal
        expect = K_ATT * (goal - q) * (1.0 if r <= D0 else D0 / r)
        np.testing.assert_allclose(F, expect, rtol=1e-12)


def test_attraction_is_bounded_beyond_d0_and_continuous_at_d0():
    goal = np.zeros(3)
    far = np.array([1000.0, 0, 0])
    assert np.linalg.norm(apf.attraction_force(far, goal, K_ATT, D0)) == pytest.approx(K_ATT * D0)
    at = np.array([D0, 0, 0])
    for eps in (1e-9, -1e-9):
        q = at + [eps, 0, 0]
        np.testing.assert_allclose(apf.attraction_force(q, goal, K_ATT, D0), [-K_ATT * D0, 0, 0], rtol=1e-8)
    # U(12) is continuous at d0: 1/2 k d0^2 on both sides
    u_in = apf.attraction_potential(at - [1e-12, 0, 0], goal, K_ATT, D0)
    u_out = apf.attraction_potential(at + [1e-12, 0, 0], goal, K_ATT, D0)
    assert u_in == pytest.approx(0.5 * K_ATT * D0**2) and u_out == pytest.approx(u_in)
    np.testing.assert_array_equal(apf.attraction_force(goal, goal, K_ATT, D0), 0.0)


def test_attraction_vectorised_over_points():
    rng = np.random.default_rng(2)
    goal = rng.normal(size=(6, 3))
    q = goal + rng.normal(size=(6, 3)) * 3
    F = apf.attraction_force(q, goal, K_ATT, D0)
    assert F.shape == (6, 3)
    for i in range(6):
        np.testing.assert_allclose(F[i], apf.attraction_force(q[i], goal[i], K_ATT, D0))


def test_traditional_attraction_is_minus_gradient():
    rng = np.random.default_rng(3)
    goal = rng.normal(size=3)
    for _ in range(5):
        q = goal + rng.normal(size=3) * 10
        F = apf.traditional_attraction_force(q, goal, K_ATT)
        G = num_grad(lambda x: apf.traditional_attraction_potential(x, goal, K_ATT), q)
        np.testing.assert_allclose(F, -G, rtol=1e-6, atol=1e-6)


# ---- repulsion (14)-(16) and the traditional one --------------------------------------------


def _sphere_table(q: np.ndarray, centers: np.ndarray, radii: np.ndarray):
    """d_obs (1, K) and n1 (1, K, 3) of point q to sphere surfaces."""
    diff = q[None, :] - centers
    dist = np.linalg.norm(diff, axis=1)
    return (dist - radii)[None, :], (diff / dist[:, None])[None, :, :]


def _improved_potential(q, goal, centers, radii):
    d_obs = np.linalg.norm(q - centers, axis=1) - radii
    d_goal = np.linalg.norm(q - goal)
    return float(np.sum(apf.improved_repulsion_potential(d_obs, d_goal, K_REP, D_MAX)))


def _traditional_potential(q, centers, radii):
    d_obs = np.linalg.norm(q - centers, axis=1) - radii
    return float(np.sum(apf.traditional_repulsion_potential(d_obs, K_REP, D_MAX)))


def _point_at_surface_distance(rng, c, R, lo, hi):
    return c + (R + rng.uniform(lo, hi)) * random_direction(rng)


@pytest.mark.parametrize("seed", range(4))
def test_improved_repulsion_is_minus_gradient_one_sphere(seed):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(1, 3)) * 3
    R = np.array([rng.uniform(0.3, 1.0)])
    goal = rng.normal(size=3) * 8
    for _ in range(5):
        q = _point_at_surface_distance(rng, c[0], R[0], 0.05, 0.95 * D_MAX)
        d_obs, n1 = _sphere_table(q, c, R)
        F = apf.repulsion_force(q[None], goal[None], d_obs, n1, K_REP, D_MAX, improved=True)[0]
        G = num_grad(lambda x: _improved_potential(x, goal, c, R), q)
        np.testing.assert_allclose(F, -G, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(G).max()))


def test_improved_repulsion_is_minus_gradient_two_spheres():
    # Two obstacles in range at once: the n2 component sums (1/d - 1/d_max)^2 over both.
    rng = np.random.default_rng(11)
    c = np.array([[0.0, 0.0, 0.0], [1.6, 0.0, 0.0]])
    R = np.array([0.5, 0.5])
    goal = np.array([5.0, 4.0, -2.0])
    for _ in range(5):
        q = np.array([0.8, rng.uniform(0.55, 0.9), rng.uniform(-0.2, 0.2)])
        d_obs, n1 = _sphere_table(q, c, R)
        assert np.all((d_obs > 0) & (d_obs < D_MAX))
        F = apf.repulsion_force(q[None], goal[None], d_obs, n1, K_REP, D_MAX, improved=True)[0]
        G = num_grad(lambda x: _improved_potential(x, goal, c, R), q)
        np.testing.assert_allclose(F, -G, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(G).max()))


@pytest.mark.parametrize("seed", range(3))
def test_improved_magnitudes_are_16_with_n_equal_2(seed):
    rng = np.random.default_rng(20 + seed)
    c = np.zeros((1, 3))
    R = np.array([0.5])
    goal = rng.normal(size=3) * 6
    q = _point_at_surface_distance(rng, c[0], R[0], 0.1, 0.9)
    d_obs, n1 = _sphere_table(q, c, R)
    d_goal = np.linalg.norm(goal - q)
    f1, f2 = apf.improved_repulsion_magnitudes(d_obs[0, 0], d_goal, K_REP, D_MAX)
    g = 1 / d_obs[0, 0] - 1 / D_MAX
    # (16): F_rep1 = k (1/d - 1/dmax) d_goal^2 / d^2, F_rep2 = (2/2) k (1/d - 1/dmax)^2 d_goal
    assert f1 == pytest.approx(K_REP * g * d_goal**2 / d_obs[0, 0] ** 2)
    assert f2 == pytest.approx(K_REP * g**2 * d_goal)
    # (15): F = F_rep1 n1 + F_rep2 n2, n2 from q to the goal
    n2 = (goal - q) / d_goal
    F = apf.repulsion_force(q[None], goal[None], d_obs, n1, K_REP, D_MAX, improved=True)[0]
    np.testing.assert_allclose(F, f1 * n1[0, 0] + f2 * n2, rtol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_traditional_repulsion_is_minus_gradient(seed):
    rng = np.random.default_rng(30 + seed)
    c = rng.normal(size=(2, 3)) * 4
    R = np.array([0.4, 0.7])
    goal = np.zeros(3)
    for _ in range(5):
        q = _point_at_surface_distance(rng, c[0], R[0], 0.05, 0.95)
        d_obs, n1 = _sphere_table(q, c, R)
        F = apf.repulsion_force(q[None], goal[None], d_obs, n1, K_REP, D_MAX, improved=False)[0]
        G = num_grad(lambda x: _traditional_potential(x, c, R), q)
        np.testing.assert_allclose(F, -G, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(G).max()))
        mag = apf.traditional_repulsion_magnitude(d_obs[0], K_REP, D_MAX)
        np.testing.assert_allclose(F, mag @ n1[0], rtol=1e-12)


@pytest.mark.parametrize("improved", [True, False])
def test_zero_force_beyond_d_max(improved):
    rng = np.random.default_rng(40)
    c = np.zeros((1, 3))
    R = np.array([0.5])
    goal = np.array([9.0, 9.0, 9.0])
    for s in (D_MAX, D_MAX + 1e-9, D_MAX + 0.5, 50.0):
        q = c[0] + (R[0] + s) * random_direction(rng)
        d_obs, n1 = _sphere_table(q, c, R)
        F = apf.repulsion_force(q[None], goal[None], d_obs, n1, K_REP, D_MAX, improved)
        np.testing.assert_allclose(F, 0.0, atol=1e-12)
    # an infinite distance (the planner's "own column") contributes nothing either
    q = np.array([[1.0, 2.0, 3.0]])
    F = apf.repulsion_force(q, goal[None], np.array([[np.inf]]), np.array([[[1.0, 0, 0]]]), K_REP, D_MAX, improved)
    np.testing.assert_array_equal(F, 0.0)
    assert apf.improved_repulsion_potential(np.array(D_MAX + 0.1), 3.0, K_REP, D_MAX) == 0.0
    f1, f2 = apf.improved_repulsion_magnitudes(np.array(D_MAX + 0.1), 3.0, K_REP, D_MAX)
    assert f1 == 0.0 and f2 == 0.0
    assert apf.traditional_repulsion_magnitude(np.array(D_MAX + 0.1), K_REP, D_MAX) == 0.0
    assert apf.traditional_repulsion_potential(np.array(D_MAX + 0.1), K_REP, D_MAX) == 0.0


@pytest.mark.parametrize("improved", [True, False])
@pytest.mark.parametrize("d_obs", [0.0, -1e-12, -0.1, -0.5])
def test_no_inf_or_nan_at_or_inside_the_surface(improved, d_obs):
    c = np.zeros((1, 3))
    R = np.array([0.5])
    goal = np.array([3.0, 0.0, 0.0])
    if d_obs == -0.5:
        # at the centre itself: no normal is defined; the planner's n1 is then 0
        q = c[0].copy()
        n1 = np.zeros((1, 1, 3))
    else:
        q = np.array([R[0] + d_obs, 0.0, 0.0])
        n1 = np.array([[[1.0, 0.0, 0.0]]])
    table = np.array([[d_obs]])
    F = apf.repulsion_force(q[None], goal[None], table, n1, K_REP, D_MAX, improved)
    assert np.all(np.isfinite(F))
    if d_obs != -0.5:
        assert F[0, 0] > 0  # still pushes outwards
    vals = [
        apf.improved_repulsion_potential(np.array(d_obs), 2.5, K_REP, D_MAX),
        *apf.improved_repulsion_magnitudes(np.array(d_obs), 2.5, K_REP, D_MAX),
        apf.traditional_repulsion_potential(np.array(d_obs), K_REP, D_MAX),
        apf.traditional_repulsion_magnitude(np.array(d_obs), K_REP, D_MAX),
    ]
    assert all(np.all(np.isfinite(v)) for v in vals)


def test_improved_repulsion_vanishes_at_the_goal():
    # (14) is multiplied by d_goal^2: a goal next to an obstacle stays reachable.
    c = np.zeros((1, 3))
    R = np.array([0.5])
    goal = np.array([0.8, 0.0, 0.0])
    d_obs, n1 = _sphere_table(goal, c, R)
    F = apf.repulsion_force(goal[None], goal[None], d_obs, n1, K_REP, D_MAX, improved=True)
    np.testing.assert_allclose(F, 0.0, atol=1e-15)


# ---- perturbation (19) ---------------------------------------------------------------------

V_MIN, LAM = 0.01, 0.05


@pytest.mark.parametrize(
    "u",
    [
        [0.02, 0.0, 0.0],
        [0.0, -0.02, 0.0],  # a large negative component is not small
        [0.0, 0.0, 5.0],
        [0.01, 0.0, 0.0],  # |u_c| == v_min: not strictly below
        [0.009, 0.009, -0.0100001],
    ],
)
def test_perturbation_not_triggered_when_a_component_is_large(u):
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    v = perturbation(np.array(u), V_MIN, LAM, rng)
    np.testing.assert_array_equal(v, 0.0)
    assert v.shape == (3,)
    assert rng.bit_generator.state == state  # no draw when not triggered


@pytest.mark.parametrize("u", [[0.0, 0.0, 0.0], [0.009, -0.009, 0.0], [-0.0099, 0.0099, -0.0099]])
def test_perturbation_triggered_when_all_components_small(u):
    rng = np.random.default_rng(1)
    v = perturbation(np.array(u), V_MIN, LAM, rng)
    assert v.shape == (3,)
    assert np.any(v != 0)
    assert np.all(np.abs(v) <= LAM)


def test_perturbation_amplitude_and_spread():
    rng = np.random.default_rng(2)
    V = np.array([perturbation(np.zeros(3), V_MIN, LAM, rng) for _ in range(2000)])
    assert np.all(np.abs(V) <= LAM)
    # lambda (2 rand - 1): uniform on [-lambda, lambda], both signs, mean about 0
    assert V.min() < -0.9 * LAM and V.max() > 0.9 * LAM
    assert abs(V.mean()) < 0.005


def test_perturbation_reproducible_from_seed():
    a = perturbation(np.zeros(3), V_MIN, LAM, np.random.default_rng(5))
    r1, r2, r3 = np.random.default_rng(5), np.random.default_rng(5), np.random.default_rng(6)
    s1 = np.array([perturbation(np.zeros(3), V_MIN, LAM, r1) for _ in range(20)])
    s2 = np.array([perturbation(np.zeros(3), V_MIN, LAM, r2) for _ in range(20)])
    s3 = np.array([perturbation(np.zeros(3), V_MIN, LAM, r3) for _ in range(20)])
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(s1[0], a)
    assert not np.array_equal(s1, s3)
    # exactly the paper's formula on the generator's stream
    np.testing.assert_array_equal(s1[0], LAM * (2 * np.random.default_rng(5).random(3) - 1))


@pytest.mark.parametrize("v_min, lam", [(0.0, 0.05), (0.01, 0.0)])
def test_perturbation_disabled(v_min, lam):
    v = perturbation(np.zeros(3), v_min, lam, np.random.default_rng(0))
    np.testing.assert_array_equal(v, 0.0)
