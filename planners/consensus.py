"""Consensus protocols (2), (3), (4), (5) and (26) of the paper, with formation offsets.

All protocols act per axis (the paper's model (1) is scalar and applied to x, y and z
independently). Formation keeping is written in error coordinates: with offsets o_i
relative to the leader, agent i's state in the protocol is ``x_i - o_i``, so consensus
means every follower sits at its slot. The leader is a neighbour like any other (the
a_i0 terms are the leader's column of the adjacency matrix).

Reading of the paper (decisions, see also scenarios/eleven_spheres.yaml):
* (4) prints ``sig^alpha(...)^alpha``: read as one power, ``sig(.)^alpha``.
* (26) puts w_ij outside a sum over j; it can only mean one weight per link, so w_ij
  multiplies each link's term inside the sum, w_ij = 2 - exp(-(e_j - e_i)^2) per axis.

Delay: the linear part of (26), gamma w_ij (e_j - e_i), bounds tau by
pi / (2 lambda_max(gamma W L)) with W = 2 + 2 exp(-3/2), the steepest slope of w(D) D;
the sig^alpha term gives only practical stability (``safeform.world.validate.delay_bound``,
which ``safeform validate`` checks).

Shapes: ``X`` (n, 3) positions, ``offsets`` (n, 3), ``A`` (n, n); result (n, 3), m/s.
Only the follower rows are meaningful: the leader uses protocol (24) (planners.leader).
"""

from __future__ import annotations

import numpy as np


def sig(x: np.ndarray, alpha: float) -> np.ndarray:
    """sig^alpha(x) = |x|^alpha sgn(x) (Definition 2), elementwise."""
    return np.sign(x) * np.abs(x) ** alpha


def link_differences(X: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(e_j - e_i) for every ordered pair, e = X - offsets; shape (n, n, 3), [i, j]."""
    E = X - offsets
    return E[None, :, :] - E[:, None, :]


def protocol_2(X: np.ndarray, offsets: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Linear consensus (2): u_i = sum_j a_ij (e_j - e_i), evaluated on delayed states."""
    D = link_differences(X, offsets)
    return np.einsum("ij,ijc->ic", A, D)


def protocol_3(X: np.ndarray, offsets: np.ndarray, A: np.ndarray, alpha: float) -> np.ndarray:
    """Finite-time consensus (3): u_i = sum_j a_ij sig^alpha(e_j - e_i) (no delay)."""
    D = link_differences(X, offsets)
    return np.einsum("ij,ijc->ic", A, sig(D, alpha))


def protocol_4(X_delayed: np.ndarray, offsets: np.ndarray, A: np.ndarray, alpha: float) -> np.ndarray:
    """Finite-time consensus with delay (4): protocol (3) on states at t - tau."""
    return protocol_3(X_delayed, offsets, A, alpha)


def protocol_5(X_delayed: np.ndarray, offsets: np.ndarray, A: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """Accelerated protocol (5): sig^alpha terms plus beta times the linear terms."""
    D = link_differences(X_delayed, offsets)
    return np.einsum("ij,ijc->ic", A, sig(D, alpha) + beta * D)


def adaptive_weight(D: np.ndarray) -> np.ndarray:
    """w_ij = 2 - exp(-(e_j - e_i)^2), elementwise on link differences (n, n, 3)."""
    return 2.0 - np.exp(-(D * D))


def protocol_26(X_delayed: np.ndarray, offsets: np.ndarray, A: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """The paper's protocol (26) without its APF term F_i (added by the planner).

    u_i = sum_j a_ij w_ij [sig^alpha(e_j - e_i) + gamma (e_j - e_i)], e at t - tau.
    """
    D = link_differences(X_delayed, offsets)
    return np.einsum("ij,ijc->ic", A, adaptive_weight(D) * (sig(D, alpha) + gamma * D))


def leader_feedback(X_delayed: np.ndarray, offsets: np.ndarray, A: np.ndarray, leader: int) -> np.ndarray:
    """Formation feedback of the leader protocol (24): sum_i a_i0 Delta x_i0, shape (3,).

    Delta x_i0 is read as follower i's formation error seen from the leader,
    (x_i - o_i) - x_0, at t - tau (it arrives over the network). Read as the raw relative
    position x_i - x_0 it would pull the leader towards the followers' slots forever
    (sum of offsets != 0) and the formation could never travel.
    """
    E = X_delayed - offsets
    return A[leader] @ (E - E[leader])
