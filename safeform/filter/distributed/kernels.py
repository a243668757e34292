"""Compiled per-step kernels of the distributed filter (numba).

:meth:`safeform.filter.distributed.filter.DistributedFilter._agent_step` is the readable
definition of one agent's step; :func:`local_shortcut` runs its first branch (the nominal
clipped into the agent's boxes meets every soft row, so it is the local QP's solution and
no solver is called) for every agent in one call, so that only the agents whose rows
bind reach Python. ``tests/test_distributed_scale.py`` checks the two against each other.
With ``loss: pair`` the filter's step uses :func:`pair_shortcut`, the same test on each
agent's rows built where they are tested (no row table), and :func:`agent_rows` for the
agents that must solve; :func:`pair_rows` and :func:`local_shortcut` are the row table
they are tested against (and the ``loss: one-way`` path).

Compiled on first use and cached beside this file; ``NUMBA_DISABLE_JIT=1`` runs them as
plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from safeform.filter.qp.kernels import stable_groups


@njit(cache=True, inline="always")
def _boxed_nominal(v, v_nom, i, v_max, a_max, dt, z_cap):
    """Agent i's z_box: (finite, z0, z1, z2), its nominal's z (capped at +-z_cap) clipped into
    its velocity and acceleration boxes; finite False if the nominal is not finite."""
    finite = True
    z0 = z1 = z2 = 0.0
    for c in range(3):
        sc = a_max[c] * dt
        lo = max(-v_max[c], v[i, c] - a_max[c] * dt)
        hi = min(v_max[c], v[i, c] + a_max[c] * dt)
        z_lo = (lo - v[i, c]) / sc
        z_hi = (hi - v[i, c]) / sc
        zn = (v_nom[i, c] - v[i, c]) / sc
        if not math.isfinite(zn):
            finite = False
        zn = min(max(zn, -z_cap), z_cap)
        zb = min(max(zn, z_lo), z_hi)
        if c == 0:
            z0 = zb
        elif c == 1:
            z1 = zb
        else:
            z2 = zb
    return finite, z0, z1, z2


@njit(cache=True, inline="always")
def _row_ok(g0, g1, g2, b_soft, b_hard, v, i, sc, z0, z1, z2, margin):
    """Does z_box (z0, z1, z2) keep agent i's row g . v >= b_soft (m/s), scaled to a unit row
    in z (sc (3,) = a_max dt), by ``margin``, and is the row not a degenerate hard row
    (zero, asking for more than nothing)?"""
    nn = 0.0
    gv = 0.0
    az = 0.0
    a = g0 * sc[0]
    nn += a * a
    gv += g0 * v[i, 0]
    az += a * z0
    a = g1 * sc[1]
    nn += a * a
    gv += g1 * v[i, 1]
    az += a * z1
    a = g2 * sc[2]
    nn += a * a
    gv += g2 * v[i, 2]
    az += a * z2
    nrm = math.sqrt(nn)
    if nrm > 1e-12:
        return az / nrm >= (b_soft - gv) / nrm + margin
    return not b_hard - gv > 0.0  # degenerate hard row: the Python path reports it infeasible


@njit(cache=True)
def local_shortcut(v, v_nom, G, b_soft, b_hard, order, starts, v_max, a_max, dt, z_cap, margin):
    """Every agent's shortcut: (out (n, 3), done (n,) bool).

    Agent i's rows are ``order[starts[i]:starts[i + 1]]`` of G (m, 3), b_soft, b_hard (m,)
    (G v_i >= b, m/s). With z = (v_i - v_prev) / (a_max dt), z_box = the nominal's z
    (capped at +-z_cap) clipped into the velocity and acceleration boxes, and every row
    scaled to a unit vector in z, ``done[i]`` says that z_box keeps every soft row by
    ``margin`` (z-units) and no hard row is degenerate (a zero row that asks for more than
    nothing); ``out[i]`` is then v_prev + a_max dt z_box, the local QP's solution.
    Agents with a non-finite nominal are never done.
    """
    n = v.shape[0]
    out = np.zeros((n, 3))
    done = np.zeros(n, dtype=np.bool_)
    sc = np.empty(3)
    for c in range(3):
        sc[c] = a_max[c] * dt
    for i in range(n):
        finite, z0, z1, z2 = _boxed_nominal(v, v_nom, i, v_max, a_max, dt, z_cap)
        if not finite:
            continue
        ok_all = True
        for s in range(starts[i], starts[i + 1]):
            r = order[s]
            if not _row_ok(G[r, 0], G[r, 1], G[r, 2], b_soft[r], b_hard[r], v, i, sc, z0, z1, z2, margin):
                ok_all = False
                break
        if ok_all:
            done[i] = True
            out[i, 0] = v[i, 0] + sc[0] * z0
            out[i, 1] = v[i, 1] + sc[1] * z1
            out[i, 2] = v[i, 2] + sc[2] * z2
    return out, done


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _braking_speed(h, a, dt):
    k = 1.5 * a * dt
    return -k + math.sqrt(k * k + 2.0 * a * max(h, 0.0))


@njit(cache=True)
def half_row_arrays(P, ranged, n):
    """The arrays of P pairs' half rows, ``ranged`` (P,) of them range pairs: two separation
    halves per pair and four range rows per range pair, M = 2 P + 4 (range pairs) rows:
    (agent (M,), G (M, 3), b_soft (M,), b_hard (M,), kind (M,) int8, stale (n,) bool)."""
    Rn = 0
    for q in range(P):
        if ranged[q]:
            Rn += 1
    M = 2 * P + 4 * Rn
    return (np.empty(M, dtype=np.int64), np.empty((M, 3)), np.empty(M), np.empty(M), np.empty(M, dtype=np.int8),
            np.zeros(n, dtype=np.bool_))


@njit(cache=True)
def pair_frames(pairs, stamp, k, hist_p, hist_v, dt, stale_age, n):
    """Every pair's frame from its stamped states (rows.pair_frame, term for term): the unit
    normal (P, 3) from j to i, the plane point now pi_k (P, 3), the frame velocity vbar
    (P, 3) and the message age (P,) int64; and stale (n,) bool: the agent holds a message
    older than ``stale_age`` steps. pairs (P, 2) i < j, stamps ``stamp`` (P,), hist_p, hist_v
    (H, n, 3) the recorded states (stamp s in row s % H)."""
    P = pairs.shape[0]
    H = hist_p.shape[0]
    nrm = np.empty((P, 3))
    pi = np.empty((P, 3))
    vbar = np.empty((P, 3))
    ages = np.empty(P, dtype=np.int64)
    stale = np.zeros(n, dtype=np.bool_)
    d = np.empty(3)
    for q in range(P):
        i = pairs[q, 0]
        j = pairs[q, 1]
        s = stamp[q]
        age = k - s
        ages[q] = age
        if age > stale_age:
            stale[i] = True
            stale[j] = True
        row = s % H
        a = age * dt
        acc = 0.0
        for c in range(3):
            d[c] = (hist_p[row, i, c] - hist_p[row, j, c]) + a * (hist_v[row, i, c] - hist_v[row, j, c])
            acc += d[c] * d[c]
        dist = math.sqrt(acc)
        for c in range(3):
            nrm[q, c] = d[c] / max(dist, 1e-12)
            vbar[q, c] = 0.5 * (hist_v[row, i, c] + hist_v[row, j, c])
            pi[q, c] = 0.5 * (hist_p[row, i, c] + hist_p[row, j, c]) + a * vbar[q, c]
        if dist <= 1e-12:  # coincident: any common normal keeps the argument
            nrm[q, 0] = 0.0
            nrm[q, 1] = 0.0
            nrm[q, 2] = 1.0
    return nrm, pi, vbar, ages, stale


@njit(cache=True, inline="always")
def _separation_row(pm0, pm1, pm2, sg, nrm, pi, vbar, q, age, R_S, a_max, a_norm, braking_fraction, kappa, dt):
    """One half's separation row (rows.separation_rows): (G0, G1, G2, b_soft, b_hard). pm the
    agent's position now, sg its side (+1 lower, -1 upper), nrm, pi, vbar (P, 3) the pairs'
    frames (its pair: row q), age the message's age (steps). Scalars only; sums in the
    order of _dot."""
    G0 = sg * nrm[q, 0]
    G1 = sg * nrm[q, 1]
    G2 = sg * nrm[q, 2]
    g = (G0 * (pm0 - pi[q, 0]) + G1 * (pm1 - pi[q, 1]) + G2 * (pm2 - pi[q, 2])) - R_S
    nv = G0 * vbar[q, 0] + G1 * vbar[q, 1] + G2 * vbar[q, 2]
    a_n = 0.0
    a_n += abs(G0) * a_max[0]
    a_n += abs(G1) * a_max[1]
    a_n += abs(G2) * a_max[2]
    a_n *= 0.5 * braking_fraction
    mu = 3.0 * a_norm * ((age + 1.0) * dt) ** 2
    g_mu = max(g - mu, 0.0)
    hard = nv - g / dt
    return G0, G1, G2, max(max(hard, nv - kappa * g_mu / dt), nv - _braking_speed(g_mu, a_n, dt)), hard


@njit(cache=True, inline="always")
def _range_rows(pm0, pm1, pm2, vm0, vm1, vm2, pi, vbar, q, age, a_norm, kappa, dt, R_C, a_brake):
    """One ranged half's range row and range braking row (rows.range_rows): (Gr0, Gr1, Gr2,
    range b_soft, range b_hard, Gb0, Gb1, Gb2, braking b_soft); the braking row is soft only
    (b_hard -inf). pm, vm the agent's position and previous velocity, pi, vbar (P, 3) the
    pairs' frames (its pair: row q), age the message's age (steps). Scalars only (no
    allocation); sums in the order of _dot."""
    r = 0.5 * R_C
    eps2 = (a_norm * dt * dt) ** 2
    ab = 0.5 * a_brake
    mu = 3.0 * a_norm * ((age + 1.0) * dt) ** 2
    r_mu = max(r - mu, 0.0)
    vb0 = vbar[q, 0]
    vb1 = vbar[q, 1]
    vb2 = vbar[q, 2]
    x00 = pm0 - pi[q, 0]
    x01 = pm1 - pi[q, 1]
    x02 = pm2 - pi[q, 2]
    w00 = vm0 - vb0
    w01 = vm1 - vb1
    w02 = vm2 - vb2
    x10 = x00 + dt * w00
    x11 = x01 + dt * w01
    x12 = x02 + dt * w02
    xx0 = x00 * x00 + x01 * x01 + x02 * x02
    xx1 = x10 * x10 + x11 * x11 + x12 * x12
    base = xx1 + eps2 - 2.0 * dt * (x10 * vm0 + x11 * vm1 + x12 * vm2)
    hard = base - r * r
    soft = max(hard, base - (xx0 + kappa * (r_mu * r_mu - xx0)))
    speed = math.sqrt(w00 * w00 + w01 * w01 + w02 * w02)
    sv0 = x00 + 1.5 * dt * w00 + w00 * speed / (2 * ab)
    sv1 = x01 + 1.5 * dt * w01 + w01 * speed / (2 * ab)
    sv2 = x02 + 1.5 * dt * w02 + w02 * speed / (2 * ab)
    gs = math.sqrt(sv0 * sv0 + sv1 * sv1 + sv2 * sv2)
    s0 = sv0 / max(gs, 1e-12)
    s1 = sv1 / max(gs, 1e-12)
    s2 = sv2 / max(gs, 1e-12)
    h0 = w00 / max(speed, 1e-12)
    h1 = w01 / max(speed, 1e-12)
    h2 = w02 / max(speed, 1e-12)
    lead = 1.5 * dt + speed / (2 * ab)
    ws = (w00 * s0 + w01 * s1 + w02 * s2) / (2 * ab)
    g0 = lead * s0 + ws * h0
    g1 = lead * s1 + ws * h1
    g2 = lead * s2 + ws * h2
    b_brake = gs - r_mu - (g0 * (vb0 + w00) + g1 * (vb1 + w01) + g2 * (vb2 + w02))
    return -2.0 * dt * x10, -2.0 * dt * x11, -2.0 * dt * x12, soft, hard, -g0, -g1, -g2, b_brake


@njit(cache=True)
def pair_rows(p, v, pairs, stamp, ranged, k, hist_p, hist_v, R_S, a_max, braking_fraction, kappa, dt, R_C, a_brake,
              stale_age):
    """Every half's separation and range rows in one call: the same rows, in the same order,
    as ``rows.separation_rows`` and then ``rows.range_rows`` on the views of
    ``DistributedFilter.views`` (halves: the pairs' lower agents first, then their upper
    agents), built from the history instead of gathered views.

    pairs (P, 2) i < j with their message stamps ``stamp`` (P,) and ``ranged`` (P,) bool;
    hist_p, hist_v (H, n, 3) the recorded states (stamp s in row s % H). Returns (agent
    (M,), G (M, 3), b_soft (M,), b_hard (M,), kind (M,) int8, stale (n,) bool: the agent
    holds a message older than ``stale_age`` steps). Formulas: rows.py. The filter's own
    step builds the same rows per agent (:func:`pair_shortcut`, :func:`agent_rows`).
    """
    n = p.shape[0]
    P = pairs.shape[0]
    agent, G, b_soft, b_hard, kind, _ = half_row_arrays(P, ranged, n)
    Rn = (agent.shape[0] - 2 * P) // 4  # range pairs
    nrm, pi, vbar, ages, stale = pair_frames(pairs, stamp, k, hist_p, hist_v, dt, stale_age, n)
    a_norm = math.sqrt(a_max[0] ** 2 + a_max[1] ** 2 + a_max[2] ** 2)
    for h in range(2 * P):  # separation: one row per half
        q = h % P
        me = pairs[q, 0] if h < P else pairs[q, 1]
        sg = 1.0 if h < P else -1.0
        agent[h] = me
        G[h, 0], G[h, 1], G[h, 2], b_soft[h], b_hard[h] = _separation_row(
            p[me, 0], p[me, 1], p[me, 2], sg, nrm, pi, vbar, q, ages[q], R_S, a_max, a_norm, braking_fraction, kappa,
            dt)
        kind[h] = 0
    # range: the ranged halves in half order, a range row each, then a braking row each
    m = 2 * Rn
    t = 2 * P
    for h in range(2 * P):
        q = h % P
        if not ranged[q]:
            continue
        me = pairs[q, 0] if h < P else pairs[q, 1]
        tb = t + m
        (G[t, 0], G[t, 1], G[t, 2], b_soft[t], b_hard[t], G[tb, 0], G[tb, 1], G[tb, 2],
         b_soft[tb]) = _range_rows(p[me, 0], p[me, 1], p[me, 2], v[me, 0], v[me, 1], v[me, 2], pi, vbar, q, ages[q],
                                   a_norm, kappa, dt, R_C, a_brake)
        agent[t] = me
        kind[t] = 1
        agent[tb] = me
        b_hard[tb] = -np.inf
        kind[tb] = 2
        t += 1
    return agent, G, b_soft, b_hard, kind, stale


@njit(cache=True)
def pair_index(pairs, n):
    """Each agent's halves: (lo_idx, lo_starts, up_idx, up_starts), the pairs in which agent
    i is the lower agent are ``lo_idx[lo_starts[i]:lo_starts[i + 1]]``, those in which it is
    the upper one ``up_idx[up_starts[i]:up_starts[i + 1]]``, each in pair order (two
    counting sorts, as :func:`group_rows`)."""
    P = pairs.shape[0]
    lo_starts = np.zeros(n + 1, dtype=np.int64)
    up_starts = np.zeros(n + 1, dtype=np.int64)
    for q in range(P):
        lo_starts[pairs[q, 0] + 1] += 1
        up_starts[pairs[q, 1] + 1] += 1
    for g in range(n):
        lo_starts[g + 1] += lo_starts[g]
        up_starts[g + 1] += up_starts[g]
    lo_fill = lo_starts[:-1].copy()
    up_fill = up_starts[:-1].copy()
    lo_idx = np.empty(P, dtype=np.int64)
    up_idx = np.empty(P, dtype=np.int64)
    for q in range(P):
        i = pairs[q, 0]
        j = pairs[q, 1]
        lo_idx[lo_fill[i]] = q
        lo_fill[i] += 1
        up_idx[up_fill[j]] = q
        up_fill[j] += 1
    return lo_idx, lo_starts, up_idx, up_starts


@njit(cache=True)
def special_agents(v, v_nom, stale, v_over):
    """(overspeed (n,), special (n,)): agents whose previous velocity exceeds ``v_over`` (3,)
    on some axis, and those that brake without a QP (overspeed, stale, or a non-finite
    nominal); the NumPy ``(|v| > v_over).any(axis=1)`` and ``overspeed | stale |
    ~isfinite(v_nom).all(axis=1)``."""
    n = v.shape[0]
    over = np.zeros(n, dtype=np.bool_)
    special = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        o = False
        f = True
        for c in range(3):
            if abs(v[i, c]) > v_over[c]:
                o = True
            if not math.isfinite(v_nom[i, c]):
                f = False
        over[i] = o
        special[i] = o or stale[i] or not f
    return over, special


@njit(cache=True)
def pair_shortcut(p, v, v_nom, pairs, ranged, nrm, pi, vbar, ages, lo_idx, lo_starts, up_idx, up_starts, obs_G,
                  obs_soft, obs_hard, obs_order, obs_starts, R_S, a_max, braking_fraction, kappa, dt, R_C, a_brake,
                  v_max, z_cap, margin):
    """:func:`local_shortcut` on every agent's rows (its obstacle rows, then its separation,
    range and range braking halves of :func:`pair_rows`), each row built where it is
    tested, without the (M, 3) row table: (out (n, 3), done (n,) bool), the same numbers.

    ranged (P,) bool; nrm, pi, vbar, ages: :func:`pair_frames`; lo_*, up_*:
    :func:`pair_index`; obs_*: the obstacle rows (G v >= b) and their groups by agent
    (:func:`group_rows`). Whether every row holds does not depend on the order the rows are
    tested in, so each agent tests its halves pair by pair."""
    n = p.shape[0]
    out = np.zeros((n, 3))
    done = np.zeros(n, dtype=np.bool_)
    sc = np.empty(3)
    for c in range(3):
        sc[c] = a_max[c] * dt
    a_norm = math.sqrt(a_max[0] ** 2 + a_max[1] ** 2 + a_max[2] ** 2)
    for i in range(n):
        finite, z0, z1, z2 = _boxed_nominal(v, v_nom, i, v_max, a_max, dt, z_cap)
        if not finite:
            continue
        p0 = p[i, 0]
        p1 = p[i, 1]
        p2 = p[i, 2]
        ok_all = True
        for s in range(obs_starts[i], obs_starts[i + 1]):
            r = obs_order[s]
            if not _row_ok(obs_G[r, 0], obs_G[r, 1], obs_G[r, 2], obs_soft[r], obs_hard[r], v, i, sc, z0, z1, z2,
                           margin):
                ok_all = False
                break
        for side in range(2):
            if not ok_all:
                break
            sg = 1.0 if side == 0 else -1.0
            s0 = lo_starts[i] if side == 0 else up_starts[i]
            s1 = lo_starts[i + 1] if side == 0 else up_starts[i + 1]
            for s in range(s0, s1):
                q = lo_idx[s] if side == 0 else up_idx[s]
                g0, g1, g2, bs, bh = _separation_row(p0, p1, p2, sg, nrm, pi, vbar, q, ages[q], R_S, a_max, a_norm,
                                                     braking_fraction, kappa, dt)
                if not _row_ok(g0, g1, g2, bs, bh, v, i, sc, z0, z1, z2, margin):
                    ok_all = False
                    break
                if ranged[q]:
                    g0, g1, g2, bs, bh, b0, b1, b2, bsb = _range_rows(p0, p1, p2, v[i, 0], v[i, 1], v[i, 2], pi, vbar,
                                                                      q, ages[q], a_norm, kappa, dt, R_C, a_brake)
                    if not _row_ok(g0, g1, g2, bs, bh, v, i, sc, z0, z1, z2, margin):
                        ok_all = False
                        break
                    if not _row_ok(b0, b1, b2, bsb, -np.inf, v, i, sc, z0, z1, z2, margin):
                        ok_all = False
                        break
        if ok_all:
            done[i] = True
            out[i, 0] = v[i, 0] + sc[0] * z0
            out[i, 1] = v[i, 1] + sc[1] * z1
            out[i, 2] = v[i, 2] + sc[2] * z2
    return out, done


@njit(cache=True, parallel=True)
def pair_shortcut_parallel(p, v, v_nom, pairs, ranged, nrm, pi, vbar, ages, lo_idx, lo_starts, up_idx, up_starts,
                           obs_G, obs_soft, obs_hard, obs_order, obs_starts, R_S, a_max, braking_fraction, kappa, dt,
                           R_C, a_brake, v_max, z_cap, margin):
    """:func:`pair_shortcut` with the agents spread over numba's threads (``prange``), its
    loop body the same lines: each agent reads only shared inputs and writes only its own
    row of ``out`` and ``done``, so the outputs are the same bits whatever the threads and
    their schedule (tests/test_distributed_scale.py compares the two). (The body is
    repeated, not shared through an inlined helper: with the helper the serial kernel ran
    ~1.5x slower.)"""
    n = p.shape[0]
    out = np.zeros((n, 3))
    done = np.zeros(n, dtype=np.bool_)
    sc = np.empty(3)
    for c in range(3):
        sc[c] = a_max[c] * dt
    a_norm = math.sqrt(a_max[0] ** 2 + a_max[1] ** 2 + a_max[2] ** 2)
    for i in prange(n):
        finite, z0, z1, z2 = _boxed_nominal(v, v_nom, i, v_max, a_max, dt, z_cap)
        if not finite:
            continue
        p0 = p[i, 0]
        p1 = p[i, 1]
        p2 = p[i, 2]
        ok_all = True
        for s in range(obs_starts[i], obs_starts[i + 1]):
            r = obs_order[s]
            if not _row_ok(obs_G[r, 0], obs_G[r, 1], obs_G[r, 2], obs_soft[r], obs_hard[r], v, i, sc, z0, z1, z2,
                           margin):
                ok_all = False
                break
        for side in range(2):
            if not ok_all:
                break
            sg = 1.0 if side == 0 else -1.0
            s0 = lo_starts[i] if side == 0 else up_starts[i]
            s1 = lo_starts[i + 1] if side == 0 else up_starts[i + 1]
            for s in range(s0, s1):
                q = lo_idx[s] if side == 0 else up_idx[s]
                g0, g1, g2, bs, bh = _separation_row(p0, p1, p2, sg, nrm, pi, vbar, q, ages[q], R_S, a_max, a_norm,
                                                     braking_fraction, kappa, dt)
                if not _row_ok(g0, g1, g2, bs, bh, v, i, sc, z0, z1, z2, margin):
                    ok_all = False
                    break
                if ranged[q]:
                    g0, g1, g2, bs, bh, b0, b1, b2, bsb = _range_rows(p0, p1, p2, v[i, 0], v[i, 1], v[i, 2], pi, vbar,
                                                                      q, ages[q], a_norm, kappa, dt, R_C, a_brake)
                    if not _row_ok(g0, g1, g2, bs, bh, v, i, sc, z0, z1, z2, margin):
                        ok_all = False
                        break
                    if not _row_ok(b0, b1, b2, bsb, -np.inf, v, i, sc, z0, z1, z2, margin):
                        ok_all = False
                        break
        if ok_all:
            done[i] = True
            out[i, 0] = v[i, 0] + sc[0] * z0
            out[i, 1] = v[i, 1] + sc[1] * z1
            out[i, 2] = v[i, 2] + sc[2] * z2
    return out, done


@njit(cache=True)
def agent_rows(i, p, v, ranged, nrm, pi, vbar, ages, lo_idx, lo_starts, up_idx, up_starts, obs_G, obs_soft, obs_hard,
               obs_order, obs_starts, R_S, a_max, braking_fraction, kappa, dt, R_C, a_brake):
    """Agent i's rows (G (m, 3), b_soft, b_hard (m,), firm (m,) bool: an obstacle row) in the
    order of the filter's row table grouped by agent: its obstacle rows, its separation
    halves (those as the lower agent, then as the upper one, each in pair order), its range
    rows and its range braking rows in the same half order; the rows of
    :func:`pair_rows` (the arguments: :func:`pair_shortcut`)."""
    n_obs = obs_starts[i + 1] - obs_starts[i]
    n_lo = lo_starts[i + 1] - lo_starts[i]
    n_up = up_starts[i + 1] - up_starts[i]
    n_rng = 0
    for s in range(lo_starts[i], lo_starts[i + 1]):
        if ranged[lo_idx[s]]:
            n_rng += 1
    for s in range(up_starts[i], up_starts[i + 1]):
        if ranged[up_idx[s]]:
            n_rng += 1
    m = n_obs + n_lo + n_up + 2 * n_rng
    G = np.empty((m, 3))
    b_soft = np.empty(m)
    b_hard = np.empty(m)
    firm = np.zeros(m, dtype=np.bool_)
    a_norm = math.sqrt(a_max[0] ** 2 + a_max[1] ** 2 + a_max[2] ** 2)
    t = 0
    for s in range(obs_starts[i], obs_starts[i + 1]):
        r = obs_order[s]
        for c in range(3):
            G[t, c] = obs_G[r, c]
        b_soft[t] = obs_soft[r]
        b_hard[t] = obs_hard[r]
        firm[t] = True
        t += 1
    tr = t + n_lo + n_up
    tb = tr + n_rng
    for side in range(2):
        idx = lo_idx if side == 0 else up_idx
        st = lo_starts if side == 0 else up_starts
        sg = 1.0 if side == 0 else -1.0
        for s in range(st[i], st[i + 1]):
            q = idx[s]
            G[t, 0], G[t, 1], G[t, 2], b_soft[t], b_hard[t] = _separation_row(
                p[i, 0], p[i, 1], p[i, 2], sg, nrm, pi, vbar, q, ages[q], R_S, a_max, a_norm, braking_fraction, kappa,
                dt)
            t += 1
            if ranged[q]:
                (G[tr, 0], G[tr, 1], G[tr, 2], b_soft[tr], b_hard[tr], G[tb, 0], G[tb, 1], G[tb, 2],
                 b_soft[tb]) = _range_rows(p[i, 0], p[i, 1], p[i, 2], v[i, 0], v[i, 1], v[i, 2], pi, vbar, q, ages[q],
                                           a_norm, kappa, dt, R_C, a_brake)
                b_hard[tb] = -np.inf
                tr += 1
                tb += 1
    return G, b_soft, b_hard, firm


@njit(cache=True)
def carry_stamps(pairs, got, entering_ok, last_pairs, last_stamp, fresh, n):
    """One step's message exchange with ``loss: pair`` on per-pair stamps: (stamp (P,),
    dropped). pairs (P, 2) and last_pairs (L, 2) (the previous step's, stamps
    ``last_stamp``) sorted by i n + j; a pair's exchange arrives where ``got``; every pair
    is updated (stamp ``fresh``) during the first D steps (``entering_ok``) and when it was
    not a neighbour on the last step (it starts from the state at which it was sensed);
    the others keep their stamp. The same stamps as :func:`exchange_update` writes into
    the (n, n) table, read back at the pairs."""
    P = pairs.shape[0]
    L = last_pairs.shape[0]
    stamp = np.empty(P, dtype=np.int64)
    dropped = 0
    b = 0
    for q in range(P):
        key = pairs[q, 0] * n + pairs[q, 1]
        while b < L and last_pairs[b, 0] * n + last_pairs[b, 1] < key:
            b += 1
        was = b < L and last_pairs[b, 0] * n + last_pairs[b, 1] == key
        if got[q] or entering_ok or not was:
            stamp[q] = fresh
        else:
            stamp[q] = last_stamp[b]
            dropped += 1
    return stamp, dropped


@njit(cache=True)
def candidate_filter(near, P, Vel, fixed, n, R_S, V, tau, dt, a_brake, grow, period):
    """The candidates of ``DistributedFilter._candidate_pairs`` among the pairs ``near``
    (C, 2) (any order, either way round): each pair (i < j) that is not ``fixed`` (n, n)
    and is within its own radius over the search period,

        dist <= r(S_ij) + S_ij period,   S_ij = ||Vel_i - Vel_j|| + grow,

    r(s) = 2 R_S + s^2 / (2 (2 a_brake)) + 1.5 s dt + 2 V tau + 2 V dt + 1 (the sensing
    radius, as :func:`neighbour_pairs`). Returns (m, 2) int64 sorted by i n + j."""
    C = near.shape[0]
    keys = np.empty(C, dtype=np.int64)
    m = 0
    for q in range(C):
        i = min(near[q, 0], near[q, 1])
        j = max(near[q, 0], near[q, 1])
        if fixed[i, j]:
            continue
        dd = 0.0
        ww = 0.0
        for c in range(3):
            d = P[i, c] - P[j, c]
            w = Vel[i, c] - Vel[j, c]
            dd += d * d
            ww += w * w
        s = math.sqrt(ww) + grow
        r = 2 * R_S + s * s / (2.0 * 2.0 * a_brake) + 1.5 * s * dt + 2 * V * tau + 2 * V * dt + 1.0
        if math.sqrt(dd) <= r + s * period:
            keys[m] = i * n + j
            m += 1
    keys = np.sort(keys[:m])
    out = np.empty((m, 2), dtype=np.int64)
    for q in range(m):
        out[q, 0] = keys[q] // n
        out[q, 1] = keys[q] % n
    return out


@njit(cache=True)
def neighbour_pairs(cand, P, Vel, fixed_keys, n, R_S, V, tau, dt, a_brake, closing_extra):
    """The sorted union of the fixed pairs (keys i n + j, sorted, unique) and the candidate
    pairs ``cand`` (C, 2), i < j, sorted by key, that are within their own sensing radius

        dist <= 2 R_S + s^2 / (2 (2 a_brake)) + 1.5 s dt + 2 V tau + 2 V dt + 1,
        s = ||Vel_i - Vel_j|| + closing_extra

    on the stamped states P, Vel (n, 3) (``DistributedFilter.sensing_radius`` and
    ``_closing_bound``, term for term). Returns (pairs (m, 2) int64)."""
    C = cand.shape[0]
    F = fixed_keys.shape[0]
    keep = np.empty(C, dtype=np.int64)
    m = 0
    for q in range(C):
        i = cand[q, 0]
        j = cand[q, 1]
        dd = 0.0
        ww = 0.0
        for c in range(3):
            d = P[i, c] - P[j, c]
            w = Vel[i, c] - Vel[j, c]
            dd += d * d
            ww += w * w
        s = math.sqrt(ww) + closing_extra
        reach = s * s / (2.0 * 2.0 * a_brake) + 1.5 * s * dt
        r = 2 * R_S + reach + 2 * V * tau + 2 * V * dt + 1.0
        if math.sqrt(dd) <= r:
            keep[m] = i * n + j
            m += 1
    out = np.empty((m + F, 2), dtype=np.int64)
    a = 0
    b = 0
    t = 0
    last = -1
    while a < F or b < m:
        if b >= m or (a < F and fixed_keys[a] <= keep[b]):
            key = fixed_keys[a]
            a += 1
        else:
            key = keep[b]
            b += 1
        if key != last:
            out[t, 0] = key // n
            out[t, 1] = key % n
            t += 1
            last = key
    return out[:t].copy()


@njit(cache=True)
def group_rows(agent, n):
    """Rows grouped by agent: (order (M,), starts (n + 1,)), the rows of agent i are
    ``order[starts[i]:starts[i + 1]]`` in their original order (a counting sort: the same
    as a stable argsort of ``agent``, in O(M + n))."""
    return stable_groups(agent, np.arange(agent.shape[0]), n)


@njit(cache=True)
def exchange_update(pairs, got, entering_ok, was, last, stamp, fresh):
    """One step's message exchange on the (n, n) tables, in place; returns the number of
    pairs whose exchange was lost.

    pairs (P, 2) i < j; ``got`` (P,) bool: the exchange arrived; ``entering_ok``: every
    pair counts as updated (the first D steps). A pair that was not a neighbour on the last
    step (``was`` False) is updated too (it starts from the state at which it was sensed).
    Updated pairs get stamp ``fresh`` both ways; then ``was`` is cleared for the ``last``
    pairs and set for ``pairs``. The same as the NumPy statements it replaces in
    ``DistributedFilter._exchange``."""
    dropped = 0
    for q in range(pairs.shape[0]):
        i = pairs[q, 0]
        j = pairs[q, 1]
        if got[q] or entering_ok or not was[i, j]:
            stamp[i, j] = fresh
            stamp[j, i] = fresh
        else:
            dropped += 1
    for q in range(last.shape[0]):
        was[last[q, 0], last[q, 1]] = False
    for q in range(pairs.shape[0]):
        was[pairs[q, 0], pairs[q, 1]] = True
    return dropped


@njit(cache=True)
def deadlock_core(out, v, v_nom, v_max, a_max, dt, a_min, stuck_speed, stuck_share, stuck):
    """Per agent, does it stand although its nominal asks to move (``core``, (n,) bool)?
    And ``stuck`` (n,) updated in place: +1 where core and the rows move the output more
    than stuck_share a_min dt from the nominal clipped into the boxes, 0 where not core.
    The arithmetic of ``DistributedFilter._track_deadlock``'s NumPy form, term for term
    (norms summed over the axes in order)."""
    n = out.shape[0]
    core = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        sp = 0.0
        so = 0.0
        sh = 0.0
        for c in range(3):
            nom = v_nom[i, c] if math.isfinite(v_nom[i, c]) else 0.0
            dv = a_max[c] * dt
            boxed = min(max(min(max(nom, v[i, c] - dv), v[i, c] + dv), -v_max[c]), v_max[c])
            cl = min(max(nom, -v_max[c]), v_max[c])
            sp += cl * cl
            so += out[i, c] * out[i, c]
            e = out[i, c] - boxed
            sh += e * e
        is_core = math.sqrt(sp) > 2 * stuck_speed and math.sqrt(so) < stuck_speed
        held = math.sqrt(sh) > stuck_share * a_min * dt
        core[i] = is_core
        stuck[i] = stuck[i] + (1 if held else 0) if is_core else 0
    return core
