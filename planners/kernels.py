"""Compiled per-step kernels of the paper's planner (numba).

The readable definitions are :mod:`planners.consensus` (protocols (2)-(5), (26)) and
:func:`planners.apf.repulsion_force`; these loops compute the same sums without NumPy's
dense (n, n, 3) and (n, K + n) temporaries and its per-call dispatch, which made the
planner the larger cost of a step at n = 100 (~2 ms) and ~70 us at n = 4.
``tests/test_planner_kernels.py`` checks both against the definitions.

Compiled on first use and cached beside this file; ``NUMBA_DISABLE_JIT=1`` runs them as
plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def consensus(E, edge_i, edge_j, a, alpha, sig_coef, lin_coef, adaptive):
    """u_i = sum over links (i, j) of a_ij w_ij [sig_coef sig^alpha(D) + lin_coef D], per axis.

    E (n, 3) formation errors x - o; links ``edge_i``, ``edge_j``, weights ``a`` (m,)
    (the non-zeros of the adjacency row i); D = e_j - e_i; w_ij = 2 - exp(-D^2) when
    ``adaptive`` (protocol (26)), else 1. Protocol (2): sig_coef 0, lin_coef 1; (3)/(4):
    1, 0; (5): 1, beta; (26): 1, gamma, adaptive. Returns (n, 3), m/s.
    """
    n = E.shape[0]
    u = np.zeros((n, 3))
    for e in range(edge_i.shape[0]):
        i = edge_i[e]
        j = edge_j[e]
        for c in range(3):
            D = E[j, c] - E[i, c]
            term = lin_coef * D
            if sig_coef != 0.0:
                s = abs(D) ** alpha
                term += sig_coef * (s if D > 0 else (-s if D < 0 else 0.0))
            if adaptive:
                term *= 2.0 - math.exp(-(D * D))
            u[i, c] += a[e] * term
    return u


@njit(cache=True)
def sphere_repulsion(p, goals, centers, radii, k_rep, d_max, improved, d_floor):
    """APF repulsion on every agent from spheres: ``apf.repulsion_force`` on the table
    d_obs[i, k] = ||p_i - centers[k]|| - radii[i, k], n1 = the unit vector centre -> p_i.

    p, goals (n, 3); centers (K, 3); radii (n, K) surface radii (obstacle + R_S, or 2 R_S
    for another agent; -inf leaves an entry out: d_obs = +inf). Returns (n, 3), m/s.
    """
    n = p.shape[0]
    K = centers.shape[0]
    F = np.zeros((n, 3))
    for i in range(n):
        tg0 = goals[i, 0] - p[i, 0]
        tg1 = goals[i, 1] - p[i, 1]
        tg2 = goals[i, 2] - p[i, 2]
        d_goal = math.sqrt(tg0 * tg0 + tg1 * tg1 + tg2 * tg2)
        g2 = 0.0
        for k in range(K):
            x0 = p[i, 0] - centers[k, 0]
            x1 = p[i, 1] - centers[k, 1]
            x2 = p[i, 2] - centers[k, 2]
            dist = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            d_obs = dist - radii[i, k]
            if not d_obs <= d_max:
                continue
            d = max(d_obs, d_floor)
            g = 1.0 / d - 1.0 / d_max
            if improved:
                f1 = k_rep * d_goal * d_goal * g / (d * d)
                g2 += g * g
            else:
                f1 = k_rep * g / (d * d)
            inv = 1.0 / max(dist, 1e-12)
            F[i, 0] += f1 * x0 * inv
            F[i, 1] += f1 * x1 * inv
            F[i, 2] += f1 * x2 * inv
        if improved and g2 != 0.0:
            f2 = k_rep * d_goal * g2 / max(d_goal, 1e-12)
            F[i, 0] += f2 * tg0
            F[i, 1] += f2 * tg1
            F[i, 2] += f2 * tg2
    return F


@njit(cache=True)
def attraction(q, goals, k_att, d0, improved):
    """APF attraction on every agent: ``apf.attraction_force`` (improved, (13)) or
    ``apf.traditional_attraction_force``. q, goals (n, 3); returns (n, 3), m/s."""
    n = q.shape[0]
    F = np.empty((n, 3))
    for i in range(n):
        x0 = goals[i, 0] - q[i, 0]
        x1 = goals[i, 1] - q[i, 1]
        x2 = goals[i, 2] - q[i, 2]
        scale = 1.0
        if improved:
            d = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            if d > d0:
                scale = d0 / max(d, 1e-300)
        c = k_att * scale  # in apf's order of operations, so that the two agree to the bit
        F[i, 0] = c * x0
        F[i, 1] = c * x1
        F[i, 2] = c * x2
    return F
