"""Consensus protocols (2), (3), (4), (5), (26) and the leader feedback of (24).

Every expected value below is worked by hand on one small case:

3 agents on a line graph 0 - 1 - 2 (a_01 = a_10 = a_12 = a_21 = 1, others 0), with
formation offsets o_i, and formation errors e_i = x_i - o_i chosen so that the link
differences have exact square roots (alpha = 1/2):

    o_0 = ( 0, 0, 0)   e_0 = (0,  0, 0)   x_0 = e_0 + o_0 = ( 0,  0, 0)
    o_1 = (-1, 0, 0)   e_1 = (4, -1, 0)   x_1 = e_1 + o_1 = ( 3, -1, 0)
    o_2 = (-2, 0, 1)   e_2 = (5,  3, 4)   x_2 = e_2 + o_2 = ( 3,  3, 5)

Link differences D_ij = e_j - e_i (per axis x, y, z):

    D_01 = ( 4, -1,  0)    D_10 = (-4,  1,  0)
    D_12 = ( 1,  4,  4)    D_21 = (-1, -4, -4)

sig^(1/2)(r) = sqrt|r| sgn r:  sig(4) = 2, sig(-4) = -2, sig(1) = 1, sig(-1) = -1, sig(0) = 0

    sig(D_01) = ( 2, -1,  0)   sig(D_10) = (-2,  1,  0)
    sig(D_12) = ( 1,  2,  2)   sig(D_21) = (-1, -2, -2)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from planners import PaperPlanner
from planners import consensus as C
from planners.base import Observation
from safeform.world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"

A_LINE = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
OFFSETS = np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-2.0, 0.0, 1.0]])
X = np.array([[0.0, 0.0, 0.0], [3.0, -1.0, 0.0], [3.0, 3.0, 5.0]])
ALPHA = 0.5


def test_hand_case_is_what_the_docstring_says():
    E = X - OFFSETS
    np.testing.assert_array_equal(E, [[0, 0, 0], [4, -1, 0], [5, 3, 4]])
    D = C.link_differences(X, OFFSETS)
    assert D.shape == (3, 3, 3)
    np.testing.assert_array_equal(D[0, 1], [4, -1, 0])
    np.testing.assert_array_equal(D[1, 0], [-4, 1, 0])
    np.testing.assert_array_equal(D[1, 2], [1, 4, 4])
    np.testing.assert_array_equal(D[2, 1], [-1, -4, -4])
    np.testing.assert_array_equal(D[np.arange(3), np.arange(3)], np.zeros((3, 3)))


# ---- sig ------------------------------------------------------------------------------


def test_sig_signs_and_zero():
    x = np.array([-8.0, -1.0, -0.0, 0.0, 1.0, 8.0, 9.0])
    # |-8|^(1/3) = 2 with the sign of -8; sig(0) = 0 (Definition 2: sgn(0) = 0)
    np.testing.assert_allclose(C.sig(x, 1.0 / 3.0), [-2.0, -1.0, 0.0, 0.0, 1.0, 2.0, 9 ** (1 / 3)])
    np.testing.assert_array_equal(C.sig(np.array([0.0]), 0.5), [0.0])
    # alpha = 1/2: sig(9) = 3, sig(-9) = -3, sig(0.25) = 0.5
    np.testing.assert_allclose(C.sig(np.array([9.0, -9.0, 0.25, -0.25]), 0.5), [3.0, -3.0, 0.5, -0.5])


@pytest.mark.parametrize("alpha", [0.1, 0.5, 0.9])
def test_sig_is_odd_and_keeps_the_sign(alpha):
    x = np.random.default_rng(1).normal(size=50) * 5
    s = C.sig(x, alpha)
    np.testing.assert_allclose(C.sig(-x, alpha), -s)
    assert np.all(np.sign(s) == np.sign(x))
    np.testing.assert_allclose(np.abs(s), np.abs(x) ** alpha)
    assert np.all(np.isfinite(C.sig(np.zeros(3), alpha)))


# ---- protocols against the hand case ----------------------------------------------------


def test_protocol_2_hand_values():
    # u_i = sum_j a_ij D_ij
    # u_0 = D_01 = (4, -1, 0)
    # u_1 = D_10 + D_12 = (-4 + 1, 1 + 4, 0 + 4) = (-3, 5, 4)
    # u_2 = D_21 = (-1, -4, -4)
    u = C.protocol_2(X, OFFSETS, A_LINE)
    np.testing.assert_allclose(u, [[4, -1, 0], [-3, 5, 4], [-1, -4, -4]])


def test_protocol_3_hand_values():
    # u_i = sum_j a_ij sig^(1/2)(D_ij)
    # u_0 = sig(D_01) = (2, -1, 0)
    # u_1 = sig(D_10) + sig(D_12) = (-2 + 1, 1 + 2, 0 + 2) = (-1, 3, 2)
    # u_2 = sig(D_21) = (-1, -2, -2)
    u = C.protocol_3(X, OFFSETS, A_LINE, ALPHA)
    np.testing.assert_allclose(u, [[2, -1, 0], [-1, 3, 2], [-1, -2, -2]])


def test_protocol_4_hand_values_on_the_delayed_states():
    # (4) is (3) applied to x(t - tau): the same numbers as protocol 3 for the same input
    u = C.protocol_4(X, OFFSETS, A_LINE, ALPHA)
    np.testing.assert_allclose(u, [[2, -1, 0], [-1, 3, 2], [-1, -2, -2]])


def test_protocol_5_hand_values():
    # beta = 3: u_i = sum_j a_ij [sig(D_ij) + 3 D_ij]
    # u_0 = (2 + 12, -1 - 3, 0 + 0)                           = (14, -4, 0)
    # u_1 = (-1, 3, 2) + 3 (-3, 5, 4) = (-1 - 9, 3 + 15, 2 + 12) = (-10, 18, 14)
    # u_2 = (-1, -2, -2) + 3 (-1, -4, -4) = (-4, -14, -14)
    u = C.protocol_5(X, OFFSETS, A_LINE, ALPHA, 3.0)
    np.testing.assert_allclose(u, [[14, -4, 0], [-10, 18, 14], [-4, -14, -14]])


def test_adaptive_weight_per_link_and_per_axis():
    # w_ij = 2 - exp(-(e_j - e_i)^2) on each axis separately:
    # w(0) = 2 - 1 = 1,  w(+-1) = 2 - e^-1,  w(+-4) = 2 - e^-16
    D = C.link_differences(X, OFFSETS)
    W = C.adaptive_weight(D)
    w1, w4 = 2 - math.exp(-1), 2 - math.exp(-16)
    np.testing.assert_allclose(W[0, 1], [w4, w1, 1.0])
    np.testing.assert_allclose(W[1, 2], [w1, w4, w4])
    np.testing.assert_allclose(W[1, 0], W[0, 1])  # symmetric in the pair
    np.testing.assert_allclose(W[np.arange(3), np.arange(3)], np.ones((3, 3)))  # e_i - e_i = 0
    assert np.all((W >= 1.0) & (W <= 2.0))


def test_protocol_26_hand_values():
    # gamma = 3: u_i = sum_j a_ij w_ij [sig(D_ij) + 3 D_ij], one weight per link and axis.
    # Per link, sig(D) + 3 D:  D = 4 -> 14,  D = -4 -> -14,  D = 1 -> 4,  D = -1 -> -4,  0 -> 0
    # u_0 = w(D_01) * (14, -4, 0)           = (14 w4, -4 w1, 0)
    # u_1 = w(D_10) * (-14, 4, 0) + w(D_12) * (4, 14, 14)
    #     = (-14 w4 + 4 w1, 4 w1 + 14 w4, 0 + 14 w4)
    # u_2 = w(D_21) * (-4, -14, -14)        = (-4 w1, -14 w4, -14 w4)
    # with w1 = 2 - e^-1 = 1.63212..., w4 = 2 - e^-16 = 1.99999989...
    w1, w4 = 2 - math.exp(-1), 2 - math.exp(-16)
    expected = [
        [14 * w4, -4 * w1, 0.0],
        [-14 * w4 + 4 * w1, 4 * w1 + 14 * w4, 14 * w4],
        [-4 * w1, -14 * w4, -14 * w4],
    ]
    u = C.protocol_26(X, OFFSETS, A_LINE, ALPHA, 3.0)
    np.testing.assert_allclose(u, expected, rtol=1e-12)


def test_protocol_26_weight_is_not_one_weight_per_agent():
    # Follower 1's x row mixes two links with different weights (w4 on link 1-0, w1 on
    # link 1-2). A single weight for the whole sum (the printed form of (26)) would give
    # w * (-14 + 4); no single w in [1, 2] gives -14 w4 + 4 w1 for both rows at once.
    u = C.protocol_26(X, OFFSETS, A_LINE, ALPHA, 3.0)
    w1, w4 = 2 - math.exp(-1), 2 - math.exp(-16)
    assert u[1, 0] == pytest.approx(-14 * w4 + 4 * w1)
    assert u[1, 0] != pytest.approx(w4 * (-10)) and u[1, 0] != pytest.approx(w1 * (-10))


def test_leader_feedback_hand_values():
    # sum_i a_i0 [(x_i - o_i) - x_0] = sum_i a_i0 (e_i - e_0) at t - tau
    # leader 0: only neighbour 1: e_1 - e_0 = (4, -1, 0)
    np.testing.assert_allclose(C.leader_feedback(X, OFFSETS, A_LINE, 0), [4, -1, 0])
    # leader 1 (offset of agent 1 is then not the leader's 0, but the formula is the same):
    # (e_0 - e_1) + (e_2 - e_1) = (-4, 1, 0) + (1, 4, 4) = (-3, 5, 4)
    np.testing.assert_allclose(C.leader_feedback(X, OFFSETS, A_LINE, 1), [-3, 5, 4])
    # leader 2: e_1 - e_2 = (-1, -4, -4)
    np.testing.assert_allclose(C.leader_feedback(X, OFFSETS, A_LINE, 2), [-1, -4, -4])
    assert C.leader_feedback(X, OFFSETS, A_LINE, 0).shape == (3,)


# ---- invariance: offsets satisfied exactly -----------------------------------------------


PROTOCOLS = {
    "2": lambda X, O, A: C.protocol_2(X, O, A),
    "3": lambda X, O, A: C.protocol_3(X, O, A, 0.5),
    "4": lambda X, O, A: C.protocol_4(X, O, A, 0.3),
    "5": lambda X, O, A: C.protocol_5(X, O, A, 0.7, 4.0),
    "26": lambda X, O, A: C.protocol_26(X, O, A, 0.5, 4.0),
}


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_consensus_invariance_formation_in_place(name, seed):
    rng = np.random.default_rng(seed)
    n = 5
    A = (rng.random((n, n)) < 0.6).astype(float)
    A = np.triu(A, 1)
    A = A + A.T
    # Dyadic numbers (multiples of 1/4, small) so that (base + o_i) - o_i == base exactly:
    # sig^alpha is not Lipschitz at 0 and would blow a 1e-16 rounding error up to 1e-5.
    O = rng.integers(-16, 17, size=(n, 3)) / 4.0
    O[0] = 0.0
    base = rng.integers(-40, 41, size=3) / 4.0  # the leader anywhere: x_i = base + o_i
    Xf = base + O
    np.testing.assert_array_equal(Xf - O, np.broadcast_to(base, (n, 3)))
    u = PROTOCOLS[name](Xf, O, A)
    assert u.shape == (n, 3)
    np.testing.assert_array_equal(u, 0.0)
    np.testing.assert_array_equal(C.leader_feedback(Xf, O, A, 0), 0.0)


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_consensus_invariance_with_rounding(name):
    # Arbitrary floats: the residual is only rounding, amplified at most to eps^alpha.
    rng = np.random.default_rng(3)
    n = 4
    A = np.ones((n, n)) - np.eye(n)
    O = rng.normal(size=(n, 3)) * 3
    O[0] = 0.0
    Xf = rng.normal(size=3) * 10 + O
    u = PROTOCOLS[name](Xf, O, A)
    assert np.all(np.abs(u) < n * 4 * (1e-14) ** 0.3)


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_protocols_are_zero_sum_on_an_undirected_graph(name):
    # Every link term is odd in D_ij and a_ij = a_ji (and w_ij = w_ji): the sum over all
    # agents of u_i vanishes (the average error is preserved by (2)-(5) and (26)).
    u = PROTOCOLS[name](X, OFFSETS, A_LINE)
    np.testing.assert_allclose(u.sum(axis=0), 0.0, atol=1e-12)


# ---- the planner feeds the right states to each protocol --------------------------------


def _planner_with_protocol(protocol: int) -> PaperPlanner:
    sc = load_scenario(ELEVEN).with_overrides(planner={"protocol": protocol})
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    return pl


@pytest.mark.parametrize("protocol", [2, 3, 4, 5, 26])
def test_planner_uses_current_states_for_3_and_delayed_for_the_others(protocol):
    pl = _planner_with_protocol(protocol)
    sc = pl.sc
    rng = np.random.default_rng(7)
    p = sc.p0 + rng.normal(size=sc.p0.shape) * 0.3
    p_delayed = sc.p0 + rng.normal(size=sc.p0.shape) * 0.3
    obs = Observation(k=10, t=0.01, p=p, p_delayed=p_delayed, v=np.zeros_like(p))
    got = pl._consensus(obs)
    prm = sc.planner
    O, A = sc.offsets, sc.adjacency

    def expected(states):
        return {
            2: lambda: C.protocol_2(states, O, A),
            3: lambda: C.protocol_3(states, O, A, prm.alpha),
            4: lambda: C.protocol_4(states, O, A, prm.alpha),
            5: lambda: C.protocol_5(states, O, A, prm.alpha, prm.beta),
            26: lambda: C.protocol_26(states, O, A, prm.alpha, prm.gamma),
        }[protocol]()

    right, wrong = (p, p_delayed) if protocol == 3 else (p_delayed, p)
    np.testing.assert_allclose(got, expected(right), rtol=1e-12, atol=1e-12)
    assert not np.allclose(got, expected(wrong)), "the test must tell current from delayed states"
