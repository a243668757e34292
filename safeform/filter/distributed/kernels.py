"""Compiled per-step kernels of the distributed filter (numba).

:meth:`safeform.filter.distributed.filter.DistributedFilter._agent_step` is the readable
definition of one agent's step; :func:`local_shortcut` runs its first branch (the nominal
clipped into the agent's boxes meets every soft row, so it is the local QP's solution and
no solver is called) for every agent in one call, so that only the agents whose rows
bind reach Python. ``tests/test_distributed.py`` checks the two against each other.

Compiled on first use and cached beside this file; ``NUMBA_DISABLE_JIT=1`` runs them as
plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from safeform.filter.qp.kernels import stable_groups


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
    zb = np.empty(3)
    for c in range(3):
        sc[c] = a_max[c] * dt
    for i in range(n):
        finite = True
        for c in range(3):
            lo = max(-v_max[c], v[i, c] - a_max[c] * dt)
            hi = min(v_max[c], v[i, c] + a_max[c] * dt)
            z_lo = (lo - v[i, c]) / sc[c]
            z_hi = (hi - v[i, c]) / sc[c]
            zn = (v_nom[i, c] - v[i, c]) / sc[c]
            if not math.isfinite(zn):
                finite = False
            zn = min(max(zn, -z_cap), z_cap)
            zb[c] = min(max(zn, z_lo), z_hi)
        if not finite:
            continue
        ok_all = True
        for s in range(starts[i], starts[i + 1]):
            r = order[s]
            nn = 0.0
            gv = 0.0
            az = 0.0
            for c in range(3):
                a = G[r, c] * sc[c]
                nn += a * a
                gv += G[r, c] * v[i, c]
                az += a * zb[c]
            nrm = math.sqrt(nn)
            if nrm > 1e-12:
                if not az / nrm >= (b_soft[r] - gv) / nrm + margin:
                    ok_all = False
                    break
            elif b_hard[r] - gv > 0.0:
                ok_all = False  # degenerate hard row: the Python path reports it infeasible
                break
        if ok_all:
            done[i] = True
            for c in range(3):
                out[i, c] = v[i, c] + sc[c] * zb[c]
    return out, done


@njit(cache=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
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
def pair_rows(p, v, pairs, stamp, ranged, k, hist_p, hist_v, R_S, a_max, braking_fraction, kappa, dt, R_C, a_brake,
              stale_age):
    """Every half's separation and range rows in one call: the same rows, in the same order,
    as ``rows.separation_rows`` and then ``rows.range_rows`` on the views of
    ``DistributedFilter.views`` (halves: the pairs' lower agents first, then their upper
    agents), built from the history instead of gathered views.

    pairs (P, 2) i < j with their message stamps ``stamp`` (P,) and ``ranged`` (P,) bool;
    hist_p, hist_v (H, n, 3) the recorded states (stamp s in row s % H). Returns (agent
    (M,), G (M, 3), b_soft (M,), b_hard (M,), kind (M,) int8, stale (n,) bool: the agent
    holds a message older than ``stale_age`` steps). Formulas: rows.py.
    """
    n = p.shape[0]
    P = pairs.shape[0]
    H = hist_p.shape[0]
    agent, G, b_soft, b_hard, kind, stale = half_row_arrays(P, ranged, n)
    Rn = (agent.shape[0] - 2 * P) // 4  # range pairs
    # per pair: normal n (from j to i), plane point pi, frame velocity vbar, age
    nrm = np.empty((P, 3))
    pi = np.empty((P, 3))
    vbar = np.empty((P, 3))
    ages = np.empty(P, dtype=np.int64)
    a_norm = math.sqrt(a_max[0] ** 2 + a_max[1] ** 2 + a_max[2] ** 2)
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
    # separation: one row per half
    x = np.empty(3)
    for h in range(2 * P):
        q = h % P
        me = pairs[q, 0] if h < P else pairs[q, 1]
        sg = 1.0 if h < P else -1.0
        g = 0.0
        nv = 0.0
        a_n = 0.0
        for c in range(3):
            G[h, c] = sg * nrm[q, c]
        for c in range(3):
            x[c] = p[me, c] - pi[q, c]
        g = _dot(G[h], x) - R_S
        nv = _dot(G[h], vbar[q])
        for c in range(3):
            a_n += abs(G[h, c]) * a_max[c]
        a_n *= 0.5 * braking_fraction
        mu = 3.0 * a_norm * ((ages[q] + 1.0) * dt) ** 2
        g_mu = max(g - mu, 0.0)
        hard = nv - g / dt
        agent[h] = me
        b_hard[h] = hard
        b_soft[h] = max(max(hard, nv - kappa * g_mu / dt), nv - _braking_speed(g_mu, a_n, dt))
        kind[h] = 0
    # range: the ranged halves in half order, a range row each, then a braking row each
    r = 0.5 * R_C
    eps2 = (a_norm * dt * dt) ** 2
    ab = 0.5 * a_brake
    m = 2 * Rn
    t = 2 * P
    x0 = np.empty(3)
    w0 = np.empty(3)
    x1 = np.empty(3)
    sv = np.empty(3)
    s_hat = np.empty(3)
    w_hat = np.empty(3)
    grad = np.empty(3)
    vw = np.empty(3)
    for h in range(2 * P):
        q = h % P
        if not ranged[q]:
            continue
        me = pairs[q, 0] if h < P else pairs[q, 1]
        mu = 3.0 * a_norm * ((ages[q] + 1.0) * dt) ** 2
        r_mu = max(r - mu, 0.0)
        for c in range(3):
            x0[c] = p[me, c] - pi[q, c]
            w0[c] = v[me, c] - vbar[q, c]
            x1[c] = x0[c] + dt * w0[c]
        xx0 = _dot(x0, x0)
        xx1 = _dot(x1, x1)
        base = xx1 + eps2 - 2.0 * dt * _dot(x1, v[me])
        hard = base - r * r
        agent[t] = me
        for c in range(3):
            G[t, c] = -2.0 * dt * x1[c]
        b_hard[t] = hard
        b_soft[t] = max(hard, base - (xx0 + kappa * (r_mu * r_mu - xx0)))
        kind[t] = 1
        speed = math.sqrt(_dot(w0, w0))
        for c in range(3):
            sv[c] = x0[c] + 1.5 * dt * w0[c] + w0[c] * speed / (2 * ab)
        gs = math.sqrt(_dot(sv, sv))
        for c in range(3):
            s_hat[c] = sv[c] / max(gs, 1e-12)
            w_hat[c] = w0[c] / max(speed, 1e-12)
        lead = 1.5 * dt + speed / (2 * ab)
        ws = _dot(w0, s_hat) / (2 * ab)
        for c in range(3):
            grad[c] = lead * s_hat[c] + ws * w_hat[c]
            vw[c] = vbar[q, c] + w0[c]
        tb = t + m
        agent[tb] = me
        for c in range(3):
            G[tb, c] = -grad[c]
        b_soft[tb] = gs - r_mu - _dot(grad, vw)
        b_hard[tb] = -np.inf
        kind[tb] = 2
        t += 1
    return agent, G, b_soft, b_hard, kind, stale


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
