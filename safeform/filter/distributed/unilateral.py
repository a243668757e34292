"""Unilateral pair rows (``loss: one-way``): each agent against its neighbour's reachable ball.

With independent one-way losses the two sides of a pair may hold different stamps
(agent i holds j's state at s_ij, j holds i's at s_ji), so they no longer share the
pair plane of :mod:`~safeform.filter.distributed.rows` and the halves lose their
argument. No agent can know the other side's stamp (the two generals), so with
``loss: one-way`` every agent takes *full* responsibility for each pair, against the set
its neighbour can reach, from its own message only.

Reachable set. The loop integrates p(t+1) = p(t) + dt u(t), and every applied velocity
stays within a_max dt per axis of the previous one, u(t-1) = v(t) (the previous velocity,
which the message carries with p). From j's message (p_j, v_j)(s), age a = k - s, and
with c = p_j(s) + (a + 1) dt v_j(s):

    p_j(k+1) - c = dt sum_{t=s}^{k} (u_j(t) - u_j(s-1)),  |u_j(t) - u_j(s-1)|_c <= (t - s + 1) a_max,c dt
    =>  |p_j(k+1) - c|_c <= beta a_max,c,   beta = dt^2 (a + 1)(a + 2) / 2      (per axis)

so p_j(k+1) lies in the box B(c, beta a_max), inside the ball of radius
rho = beta ||a_max||. (The continuous bound ||a_max|| ((a + 1) dt)^2 / 2 is too small for
the discrete loop by the factor (a + 2) / (a + 1).)

Separation (hard row of i). For any unit n, n . (p_j(k+1) - c) <= rho_n = beta sum_c
|n_c| a_max,c (the box's support, <= rho). With n = (p_i(k) - c_k) / ||p_i(k) - c_k||,
c_k = c - dt v_j(s):

    n . (p_i(k) + dt v_i - c) >= 2 R_S + rho_n
    =>  ||p_i(k+1) - p_j(k+1)|| >= n . (p_i(k+1) - p_j(k+1)) >= n . (p_i(k+1) - c) - rho_n >= 2 R_S

whatever j does inside its boxes. As a row in v_i, with g = n . (p_i(k) - c_k) - 2 R_S - rho_n:
n . v_i >= n . v_j(s) - g / dt.

Range (hard row of i). ||p_i(k+1) - p_j(k+1)|| <= ||p_i(k+1) - c|| + rho, so keeping
x = p_i(k+1) - c within R_C - rho keeps the pair within R_C. With x0 = p_i(k) - c_k,
x1 = x0 + dt (v_i(k) - v_j(s)) and e = dt (v_i - v_i(k)), ||e|| <= eps = ||a_max|| dt^2,
||x||^2 <= ||x1||^2 + 2 x1 . e + eps^2 (the linearisation of rows.range_rows, with the
ball centre c for the plane point and v_j(s) for the frame velocity):

    -2 dt x1 . v_i >= ||x1||^2 + eps^2 - (R_C - rho)^2 - 2 dt x1 . v_i(k)

Soft rows (feasibility of the next step, not the guarantee): with g_mu = g - mu(a)
(``rows.cushion``, >= 3 rho; a fresher message moves the centre by at most 2 rho, both
centres being within their rho of the true p_j(k+1)),
the discrete CBF n . (v_i - v_j(s)) >= -kappa g_mu / dt and the centralised filter's
braking rule on the relative velocity, n . (v_i - v_j(s)) >= -braking_speed(g_mu,
braking_fraction sum_c a_max,c |n_c|); the range CBF and the braking row of the stopping
point x0 + 1.5 dt w + w |w| / (2 a_brake), w = v_i - v_j(s), within R_C - rho - mu(a).

:func:`view_rows` writes these rows in numpy on the filter's local views (the readable
definition); :func:`unilateral_rows` builds the same from the history in one compiled call
(the filter's path).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from safeform.barriers import braking_speed
from safeform.filter.distributed.kernels import half_row_arrays
from safeform.filter.distributed.rows import RANGE, RANGE_BRAKE, SEPARATION, HalfRows, LocalView, cushion


def reach_beta(age: np.ndarray | int, dt: float) -> np.ndarray:
    """beta(a) = dt^2 (a + 1)(a + 2) / 2 (s^2): the reachable box of a neighbour at the next
    step, a steps after its message, is c +- beta a_max per axis (see the module)."""
    a = np.asarray(age, dtype=float)
    return dt * dt * (a + 1.0) * (a + 2.0) / 2.0


def view_rows(view: LocalView, R_S: float, R_C: float, a_max: np.ndarray, braking_fraction: float, kappa: float,
              a_brake: float, dt: float) -> HalfRows:
    """The unilateral rows of every half of ``view`` (rows.LocalView, each half with the stamp
    of the message its agent holds), in numpy: the readable definition of
    :func:`unilateral_rows` (the same rows in the same order; a test compares them).
    Only ``msg_p``, ``msg_v``, ``age`` and the agent's present ``p``, ``v`` are read: the
    agent's own stamped state plays no part."""
    a_max = np.asarray(a_max, float)
    age = view.age.astype(float)
    me = view.agent
    beta = reach_beta(age, dt)
    mu = cushion(age, a_max, dt)
    c_k = view.msg_p + (age * dt)[:, None] * view.msg_v
    x0 = view.p[me] - c_k
    dist = np.sqrt(np.einsum("hc,hc->h", x0, x0))
    n = x0 / np.maximum(dist, 1e-12)[:, None]
    n[dist <= 1e-12] = (0.0, 0.0, 1.0)  # on the centre: any unit normal keeps the argument
    support = np.abs(n) @ a_max
    g = np.einsum("hc,hc->h", n, x0) - 2.0 * R_S - beta * support
    g_mu = np.maximum(g - mu, 0.0)
    nv = np.einsum("hc,hc->h", n, view.msg_v)
    hard = nv - g / dt
    soft = np.maximum.reduce([hard, nv - kappa * g_mu / dt, nv - braking_speed(g_mu, braking_fraction * support, dt)])
    sel = np.flatnonzero(view.ranged)
    r = np.maximum(R_C - beta[sel] * float(np.linalg.norm(a_max)), 0.0)
    r_mu = np.maximum(r - mu[sel], 0.0)
    vp = view.v[me[sel]]
    w0 = vp - view.msg_v[sel]
    x0r = x0[sel]
    x1 = x0r + dt * w0
    xx0 = np.einsum("hc,hc->h", x0r, x0r)
    base = np.einsum("hc,hc->h", x1, x1) + (float(np.linalg.norm(a_max)) * dt * dt) ** 2 \
        - 2.0 * dt * np.einsum("hc,hc->h", x1, vp)
    hard_r = base - r * r
    soft_r = np.maximum(hard_r, base - (xx0 + kappa * (r_mu**2 - xx0)))
    speed = np.sqrt(np.einsum("hc,hc->h", w0, w0))
    stop = x0r + 1.5 * dt * w0 + w0 * speed[:, None] / (2.0 * a_brake)
    gs = np.sqrt(np.einsum("hc,hc->h", stop, stop))
    s_hat = stop / np.maximum(gs, 1e-12)[:, None]
    w_hat = w0 / np.maximum(speed, 1e-12)[:, None]
    grad = (1.5 * dt + speed / (2.0 * a_brake))[:, None] * s_hat \
        + (np.einsum("hc,hc->h", w0, s_hat) / (2.0 * a_brake))[:, None] * w_hat
    b_brake = gs - r_mu - np.einsum("hc,hc->h", grad, vp)  # gs + grad . (v_i - v_i(k)) <= r_mu
    m = len(sel)
    return HalfRows(np.concatenate([me, me[sel], me[sel]]), np.concatenate([n, -2.0 * dt * x1, -grad]),
                    np.concatenate([soft, soft_r, b_brake]), np.concatenate([hard, hard_r, np.full(m, -np.inf)]),
                    np.concatenate([np.full(len(me), SEPARATION, np.int8), np.full(m, RANGE, np.int8),
                                    np.full(m, RANGE_BRAKE, np.int8)]))


@njit(cache=True)
def _braking_speed(h, a, dt):
    k = 1.5 * a * dt
    return -k + math.sqrt(k * k + 2.0 * a * max(h, 0.0))


@njit(cache=True)
def unilateral_rows(p, v, pairs, stamp_ij, stamp_ji, ranged, k, hist_p, hist_v, R_S, a_max, braking_fraction, kappa,
                    dt, R_C, a_brake, stale_age):
    """Every half's unilateral separation and range rows (module docstring), in the order of
    ``kernels.pair_rows``: separation of the lower agents, then of the upper agents, then
    the ranged halves' range rows, then their braking rows.

    pairs (P, 2) i < j; ``stamp_ij[q]`` the stamp of the message i holds from j,
    ``stamp_ji[q]`` the one j holds from i; hist_p, hist_v (H, n, 3) the recorded states
    (stamp s in row s % H). Returns (agent (M,), G (M, 3), b_soft (M,), b_hard (M,), kind
    (M,) int8, stale (n,) bool: the agent holds a message older than ``stale_age`` steps;
    only that agent brakes, its neighbour's own row carries the pair).
    """
    n = p.shape[0]
    P = pairs.shape[0]
    H = hist_p.shape[0]
    agent, G, b_soft, b_hard, kind, stale = half_row_arrays(P, ranged, n)
    Rn = (agent.shape[0] - 2 * P) // 4  # range pairs
    a_norm = math.sqrt(a_max[0] ** 2 + a_max[1] ** 2 + a_max[2] ** 2)
    eps2 = (a_norm * dt * dt) ** 2
    ck = np.empty(3)
    vj = np.empty(3)
    x0 = np.empty(3)
    w0 = np.empty(3)
    x1 = np.empty(3)
    sv = np.empty(3)
    s_hat = np.empty(3)
    w_hat = np.empty(3)
    grad = np.empty(3)
    m = 2 * Rn
    t = 2 * P
    for h in range(2 * P):
        q = h % P
        if h < P:
            me = pairs[q, 0]
            other = pairs[q, 1]
            s = stamp_ij[q]
        else:
            me = pairs[q, 1]
            other = pairs[q, 0]
            s = stamp_ji[q]
        age = k - s
        if age > stale_age:
            stale[me] = True
        row = s % H
        beta = dt * dt * (age + 1.0) * (age + 2.0) / 2.0
        mu = 3.0 * a_norm * ((age + 1.0) * dt) ** 2
        dd = 0.0
        for c in range(3):
            vj[c] = hist_v[row, other, c]
            ck[c] = hist_p[row, other, c] + age * dt * vj[c]
            x0[c] = p[me, c] - ck[c]
            dd += x0[c] * x0[c]
        dist = math.sqrt(dd)
        if dist > 1e-12:
            for c in range(3):
                G[h, c] = x0[c] / dist
        else:  # on the centre: any unit normal keeps the argument
            G[h, 0] = 0.0
            G[h, 1] = 0.0
            G[h, 2] = 1.0
        rho_n = 0.0
        a_n = 0.0
        nx = 0.0
        nv = 0.0
        for c in range(3):
            rho_n += abs(G[h, c]) * a_max[c]
            nx += G[h, c] * x0[c]
            nv += G[h, c] * vj[c]
        a_n = braking_fraction * rho_n
        rho_n *= beta
        g = nx - 2.0 * R_S - rho_n
        g_mu = max(g - mu, 0.0)
        hard = nv - g / dt
        agent[h] = me
        b_hard[h] = hard
        b_soft[h] = max(max(hard, nv - kappa * g_mu / dt), nv - _braking_speed(g_mu, a_n, dt))
        kind[h] = 0
        if not ranged[q]:
            continue
        # range: within R_C - rho of the centre, rho = beta ||a_max||
        r = max(R_C - beta * a_norm, 0.0)
        r_mu = max(r - mu, 0.0)
        for c in range(3):
            w0[c] = v[me, c] - vj[c]
            x1[c] = x0[c] + dt * w0[c]
        xx0 = 0.0
        xx1 = 0.0
        x1v = 0.0
        for c in range(3):
            xx0 += x0[c] * x0[c]
            xx1 += x1[c] * x1[c]
            x1v += x1[c] * v[me, c]
        base = xx1 + eps2 - 2.0 * dt * x1v
        hard_r = base - r * r
        agent[t] = me
        for c in range(3):
            G[t, c] = -2.0 * dt * x1[c]
        b_hard[t] = hard_r
        b_soft[t] = max(hard_r, base - (xx0 + kappa * (r_mu * r_mu - xx0)))
        kind[t] = 1
        speed = math.sqrt(w0[0] ** 2 + w0[1] ** 2 + w0[2] ** 2)
        for c in range(3):
            sv[c] = x0[c] + 1.5 * dt * w0[c] + w0[c] * speed / (2.0 * a_brake)
        gs = math.sqrt(sv[0] ** 2 + sv[1] ** 2 + sv[2] ** 2)
        ws = 0.0
        for c in range(3):
            s_hat[c] = sv[c] / max(gs, 1e-12)
            w_hat[c] = w0[c] / max(speed, 1e-12)
            ws += w0[c] * s_hat[c]
        lead = 1.5 * dt + speed / (2.0 * a_brake)
        gvw = 0.0
        for c in range(3):
            grad[c] = lead * s_hat[c] + ws / (2.0 * a_brake) * w_hat[c]
            gvw += grad[c] * (vj[c] + w0[c])
        tb = t + m
        agent[tb] = me
        for c in range(3):
            G[tb, c] = -grad[c]
        # gs + grad . (v_i - v_j(s) - w0) <= r_mu
        b_soft[tb] = gs - r_mu - gvw
        b_hard[tb] = -np.inf
        kind[tb] = 2
        t += 1
    return agent, G, b_soft, b_hard, kind, stale
