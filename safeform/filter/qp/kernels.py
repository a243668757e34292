"""Compiled per-step kernels of the QP safety filter (numba).

At n = 4 the QP filter's arithmetic is ~40 rows of 3-vectors: NumPy spends far longer
dispatching its ~150 small array operations per step (~1 us each) than computing them.
These loops do the same arithmetic in one compiled call each. They are the hot path of
:mod:`safeform.filter.qp.filter`, which documents the formulas (module docstring, ``safety_rows``);
:mod:`safeform.barriers` holds the readable definitions of h and its Jacobians, and
``tests/test_qp.py`` checks the rows against them, the range braking row against finite
differences and the filter's compiled step against ``safety_rows``.

Compiled on first use and cached beside this file (``cache=True``); set
``NUMBA_DISABLE_JIT=1`` to run them as plain Python when debugging.
Shapes: n agents, S slots, M rows, N = 3 n decision variables.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def braking_speed(h: float, a: float, dt: float) -> float:
    """Scalar :func:`safeform.barriers.braking_speed`: largest closing speed (m/s) that
    braking at ``a`` (m/s^2) stops within ``h`` (m), one more step of dt included."""
    k = 1.5 * a * dt
    return -k + math.sqrt(k * k + 2.0 * a * max(h, 0.0))


@njit(cache=True)
def slot_geometry(p, v, me, other_agent, fixed):
    """Relative position, distance, unit normal and relative velocity of every slot.

    p, v (n, 3); me, other_agent (S,) (other_agent -1: compare with fixed[s] (3,), a
    sphere obstacle's centre, at zero velocity). Returns d (S, 3) = p_me - other,
    dist (S,), nrm (S, 3) = d / dist, rel (S, 3) = v_me - v_other.
    """
    S = me.shape[0]
    d = np.empty((S, 3))
    nrm = np.empty((S, 3))
    rel = np.empty((S, 3))
    dist = np.empty(S)
    _slot_geometry_into(p, v, me, other_agent, fixed, d, dist, nrm, rel)
    return d, dist, nrm, rel


@njit(cache=True)
def _slot_geometry_into(p, v, me, other_agent, fixed, d, dist, nrm, rel):
    S = me.shape[0]
    for s in range(S):
        _slot_geometry_one(s, me[s], other_agent[s], p, v, fixed, d, dist, nrm, rel)


@njit(cache=True)
def _slot_geometry_one(s, i, j, p, v, fixed, d, dist, nrm, rel):
    """Slot s's offset d, distance, unit normal and relative velocity: agent i against agent
    j (j >= 0) or against the fixed point ``fixed[s]``."""
    acc = 0.0
    for c in range(3):
        if j >= 0:
            dc = p[i, c] - p[j, c]
            rel[s, c] = v[i, c] - v[j, c]
        else:
            dc = p[i, c] - fixed[s, c]
            rel[s, c] = v[i, c]
        d[s, c] = dc
        acc += dc * dc
    r = math.sqrt(acc)
    dist[s] = r
    r = max(r, 1e-12)
    for c in range(3):
        nrm[s, c] = d[s, c] / r


@njit(cache=True)
def row_values(d, dist, nrm, rel, radius, range_slots, row_j, a_max, braking_fraction, kappa, dt, a_brake,
               R_C, delta):
    """Every row's Ji, Jj (M, 3), b, h, lhs_now (M,) and braking (M,) from the slot geometry.

    Rows 0 .. S-1 are the slots' rows (obstacle or separation: b = max(CBF bound,
    braking bound), same normal); then one range CBF row and one range braking row per
    entry of ``range_slots``. ``row_j`` (M,) the second agent of each row (-1: none).
    Formulas: the comments of ``safeform.filter.qp.filter.safety_rows``.
    """
    M = dist.shape[0] + 2 * range_slots.shape[0]
    Ji = np.empty((M, 3))
    Jj = np.empty((M, 3))
    b = np.empty(M)
    h = np.empty(M)
    lhs = np.empty(M)
    braking = np.empty(M, dtype=np.bool_)
    _row_values_into(d, dist, nrm, rel, radius, range_slots, row_j, a_max, braking_fraction, kappa, dt, a_brake,
                     R_C, delta, Ji, Jj, b, h, lhs, braking)
    return Ji, Jj, b, h, lhs, braking


@njit(cache=True)
def _separation_row(s, dist, nrm, rel, radius, a_max, braking_fraction, kappa, dt, Ji, b, h, lhs, braking):
    """Slot s's separation (or obstacle) row: CBF and braking in one bound (see the module doc).
    Returns (n . rel, the slot's h)."""
    rate = 0.0
    a_n = 0.0
    for c in range(3):
        Ji[s, c] = nrm[s, c]
        rate += nrm[s, c] * rel[s, c]
        a_n += a_max[c] * abs(nrm[s, c])
    hs = dist[s] - radius[s]
    cbf = -kappa * hs / dt
    brake = -braking_speed(hs, braking_fraction * a_n, dt)
    b[s] = max(cbf, brake)
    braking[s] = brake > cbf
    h[s] = hs
    lhs[s] = rate
    return rate, hs


@njit(cache=True)
def _range_rows(s, r_cbf, r_brk, d, dist, nrm, rel, kappa, dt, a_brake, R_C, delta, Ji, b, h, lhs, braking):
    """Range slot s's two rows: the CBF row r_cbf and the braking row r_brk."""
    dr = dist[s]
    rate = 0.0
    for c in range(3):
        Ji[r_cbf, c] = -nrm[s, c]
        rate += nrm[s, c] * rel[s, c]
    b[r_cbf] = (delta * delta - kappa * (R_C * R_C - dr * dr)) / (2.0 * dt * max(dr, 1e-9))
    h[r_cbf] = R_C - dr
    lhs[r_cbf] = -rate
    braking[r_cbf] = False
    # stopping point of the relative motion braked at a_brake, linearised at w = rel
    speed = math.sqrt(rel[s, 0] ** 2 + rel[s, 1] ** 2 + rel[s, 2] ** 2)
    lead = 1.5 * dt + speed / (2.0 * a_brake)
    g0 = 0.0
    for c in range(3):
        g0 += (d[s, c] + lead * rel[s, c]) ** 2
    g0 = math.sqrt(g0)
    inv_g = 1.0 / max(g0, 1e-12)
    inv_w = 1.0 / max(speed, 1e-12)
    ws = 0.0
    for c in range(3):
        ws += rel[s, c] * (d[s, c] + lead * rel[s, c]) * inv_g
    gw0 = 0.0
    for c in range(3):
        grad = lead * (d[s, c] + lead * rel[s, c]) * inv_g + ws / (2.0 * a_brake) * rel[s, c] * inv_w
        Ji[r_brk, c] = -grad
        gw0 += grad * rel[s, c]
    b[r_brk] = g0 - gw0 - R_C
    h[r_brk] = R_C - dr
    lhs[r_brk] = -gw0
    braking[r_brk] = True


@njit(cache=True)
def _row_values_into(d, dist, nrm, rel, radius, range_slots, row_j, a_max, braking_fraction, kappa, dt, a_brake,
                     R_C, delta, Ji, Jj, b, h, lhs, braking):
    S = dist.shape[0]
    R = range_slots.shape[0]
    M = S + 2 * R
    for s in range(S):
        _separation_row(s, dist, nrm, rel, radius, a_max, braking_fraction, kappa, dt, Ji, b, h, lhs, braking)
    for k in range(R):
        _range_rows(range_slots[k], S + k, S + R + k, d, dist, nrm, rel, kappa, dt, a_brake, R_C, delta,
                    Ji, b, h, lhs, braking)
    for r in range(M):
        sign = -1.0 if row_j[r] >= 0 else 0.0
        for c in range(3):
            Jj[r, c] = sign * Ji[r, c]


@njit(cache=True)
def step_vectors(v0, v_nom, vmax, scale, w, Ji, b, lhs_now, active, has_j, coef, s_ref, z_cap, open_below,
                 margin, osqp_infty, q, l, u, A_values, a0, a1):
    """Fill OSQP's q, l, u and A values (in place) for one step; return z_lo, z_hi, z_nom, rhs.

    v0, v_nom, vmax, scale, w (N,); Ji (M, 3); b, lhs_now (M,); active, has_j (M,) bool;
    coef (3,) = a_max dt / (a_min dt). Rows are normalised to unit length in z-space
    (pair rows have the same coefficients on both agents, opposite in sign); a row that
    is inactive or cannot bind anywhere in the box (bound below -reach - open_below) is
    opened: rhs = -inf, l = -osqp_infty. See ``safeform.filter.qp.filter._vectors``.
    """
    N = v0.shape[0]
    z_lo = np.empty(N)
    z_hi = np.empty(N)
    z_nom = np.empty(N)
    rhs = np.empty(b.shape[0])
    _step_vectors_into(v0, v_nom, vmax, scale, w, Ji, b, lhs_now, active, has_j, coef, s_ref, z_cap, open_below,
                       margin, osqp_infty, q, l, u, A_values, a0, a1, z_lo, z_hi, z_nom, rhs)
    return z_lo, z_hi, z_nom, rhs


@njit(cache=True)
def _step_vectors_into(v0, v_nom, vmax, scale, w, Ji, b, lhs_now, active, has_j, coef, s_ref, z_cap, open_below,
                       margin, osqp_infty, q, l, u, A_values, a0, a1, z_lo, z_hi, z_nom, rhs):
    N = v0.shape[0]
    M = b.shape[0]
    for k in range(N):
        lo = max(-1.0, (-vmax[k] - v0[k]) / scale[k])
        hi = min(1.0, (vmax[k] - v0[k]) / scale[k])
        if lo > hi:
            # a start outside the velocity box by more than a step: brake back towards it
            # at a_max on that axis, the same way on either side (the filter marks it)
            lo = hi = -1.0 if v0[k] > 0.0 else 1.0
        zn = (v_nom[k] - v0[k]) / scale[k]  # a NaN stays NaN: the caller checks
        if zn > z_cap:
            zn = z_cap
        elif zn < -z_cap:
            zn = -z_cap
        z_lo[k] = lo
        z_hi[k] = hi
        z_nom[k] = zn
        q[k] = -2.0 * w[k] * zn
        l[k] = lo
        u[k] = hi
    t = a1
    for r in range(M):
        factor = 2.0 if has_j[r] else 1.0
        nn = 0.0
        for c in range(3):
            nn += (Ji[r, c] * coef[c]) ** 2
        norm = max(math.sqrt(nn * factor), 1e-12)
        reach = 0.0
        for c in range(3):
            ci = Ji[r, c] * coef[c] / norm
            A_values[a0 + 3 * r + c] = ci
            reach += abs(ci)
            if has_j[r]:
                A_values[t + c] = -ci
        if has_j[r]:
            t += 3
        reach *= factor
        x = (b[r] - lhs_now[r]) / (s_ref * norm)
        if not active[r] or x < -reach - open_below:
            rhs[r] = -np.inf
            l[N + M + r] = -osqp_infty
        else:
            rhs[r] = x
            l[N + M + r] = max(x + margin, -osqp_infty)


@njit(cache=True)
def _row_lhs(C, r, x, i, j):
    """Row r's left side C[r] . x_i - C[r] . x_j (the second term only for j >= 0: a
    pair row's Jacobian on j is the opposite of its Jacobian on i); x (N,) per agent."""
    lhs = 0.0
    for c in range(3):
        lhs += C[r, c] * x[3 * i + c]
        if j >= 0:
            lhs -= C[r, c] * x[3 * j + c]
    return lhs


@njit(cache=True)
def rows_hold(A_values, a0, row_i, row_j, z, rhs, margin):
    """Does z (N,) keep every finite row of the normalised QP, margin included?

    The rows' coefficients on agent i are A_values[a0 : a0 + 3 M] (see step_vectors).
    """
    M = rhs.shape[0]
    C = A_values[a0 : a0 + 3 * M].reshape((M, 3))
    for r in range(M):
        if math.isfinite(rhs[r]) and _row_lhs(C, r, z, row_i[r], row_j[r]) < rhs[r] + margin:
            return False
    return True


@njit(cache=True)
def certify(v0, scale, z, Ji, row_i, row_j, b, rhs, active_tol):
    """Velocities v = v0 + scale z (N,) and every finite row re-checked in m/s.

    Ji (M, 3): the rows' Jacobians on agent i (on j it is -Ji). Returns (v (N,), total
    slack (m/s), rows within ``active_tol`` (m/s) of binding).
    """
    N = v0.shape[0]
    v = np.empty(N)
    for k in range(N):
        v[k] = v0[k] + scale[k] * z[k]
    slack = 0.0
    active = 0
    for r in range(b.shape[0]):
        if not math.isfinite(rhs[r]):
            continue
        res = _row_lhs(Ji, r, v, row_i[r], row_j[r]) - b[r]
        if not math.isfinite(res):
            slack = np.inf  # never certify a non-finite velocity
        elif res < 0.0:
            slack -= res
        if res <= active_tol:
            active += 1
    return v, slack, active


@njit(cache=True)
def prepare_step(p, v0, v_nom, me, other_agent, fixed, radius, ex_slots, ex_dist, ex_nrm, range_slots, row_i, row_j,
                 active, has_j, a_max, braking_fraction, kappa, dt, a_brake, R_C, delta, vmax, scale, w, coef, s_ref,
                 z_cap, open_below, margin, osqp_infty, d, dist, nrm, rel, Ji, Jj, b, h, lhs, braking, q, l, u,
                 A_values, a0, a1, z_lo, z_hi, z_nom, rhs, z_box, finite):
    """One step's rows and QP vectors into the filter's buffers, in one call.

    The same arithmetic as :func:`slot_geometry`, :func:`row_values` and
    :func:`step_vectors` in sequence (exact-shape slots ``ex_slots`` take the given
    ``ex_dist`` and ``ex_nrm`` after the geometry), then z_box = the nominal clipped into
    the box. Returns -1 if the nominal is not finite, 0 if z_box keeps every row (the
    QP's exact solution), else the number F of finite rows, whose indices are then
    ``finite[:F]`` (the rows of the reduced QP).
    """
    n = p.shape[0]
    p3 = p.reshape((n, 3))
    v3 = v0.reshape((n, 3))
    _slot_geometry_into(p3, v3, me, other_agent, fixed, d, dist, nrm, rel)
    for e in range(ex_slots.shape[0]):
        s = ex_slots[e]
        dist[s] = ex_dist[e]
        for c in range(3):
            nrm[s, c] = ex_nrm[e, c]
    _row_values_into(d, dist, nrm, rel, radius, range_slots, row_j, a_max, braking_fraction, kappa, dt, a_brake,
                     R_C, delta, Ji, Jj, b, h, lhs, braking)
    _step_vectors_into(v0, v_nom, vmax, scale, w, Ji, b, lhs, active, has_j, coef, s_ref, z_cap, open_below,
                       margin, osqp_infty, q, l, u, A_values, a0, a1, z_lo, z_hi, z_nom, rhs)
    for k in range(z_nom.shape[0]):
        if not math.isfinite(z_nom[k]):
            return -1
        z_box[k] = min(max(z_nom[k], z_lo[k]), z_hi[k])
    if rows_hold(A_values, a0, row_i, row_j, z_box, rhs, margin):
        return 0
    count = 0
    for r in range(rhs.shape[0]):
        if math.isfinite(rhs[r]):
            finite[count] = r
            count += 1
    return count


@njit(cache=True)
def place(x, coords, z_lo, z_hi, z):
    """z[coords] = x[:len(coords)] clipped into [z_lo, z_hi]; False if x is not all finite."""
    for k in range(x.shape[0]):
        if not math.isfinite(x[k]):
            return False
    for m in range(coords.shape[0]):
        c = coords[m]
        z[c] = min(max(x[m], z_lo[c]), z_hi[c])
    return True


@njit(cache=True)
def keep_slots(prev, new):
    """Obstacle slots (n, K) holding the candidates ``new``, each kept in its ``prev`` slot.

    Rows are agents, entries obstacle indices (-1: empty). A candidate that was already
    in a slot stays there; the others fill the free slots in their order in ``new``.
    The QP is the same for any order, but a row index that follows its obstacle keeps
    the set of finite rows, and with it the OSQP problem set up for it, across a
    broad-phase refresh.
    """
    n, K = new.shape
    out = np.full((n, K), -1, dtype=np.int64)
    for i in range(n):
        placed = np.zeros(K, dtype=np.bool_)
        for k in range(K):
            o = prev[i, k]
            if o < 0:
                continue
            for m in range(K):
                if new[i, m] == o:
                    out[i, k] = o
                    placed[m] = True
                    break
        slot = 0
        for m in range(K):
            if new[i, m] < 0 or placed[m]:
                continue
            while out[i, slot] >= 0:
                slot += 1
            out[i, slot] = new[i, m]
    return out


@njit(cache=True)
def candidate_geometry(p, v, idx, centers, radii, R_S):
    """Barrier value and closing speed of every (agent, pooled obstacle) pair, about the
    obstacles' (bounding) spheres.

    idx (n, k) obstacle indices, ``len(centers)`` for a missing neighbour. Returns
    h (n, k) = ||p - c|| - r - R_S (m), closing (n, k) = max(-n . v, 0) (m/s) and
    valid (n, k).
    """
    n, kq = idx.shape
    K = centers.shape[0]
    h = np.full((n, kq), np.inf)
    closing = np.zeros((n, kq))
    valid = np.zeros((n, kq), dtype=np.bool_)
    for i in range(n):
        for m in range(kq):
            o = idx[i, m]
            if o >= K:
                continue
            valid[i, m] = True
            d0 = p[i, 0] - centers[o, 0]
            d1 = p[i, 1] - centers[o, 1]
            d2 = p[i, 2] - centers[o, 2]
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            h[i, m] = dist - radii[o] - R_S
            closing[i, m] = max(-(d0 * v[i, 0] + d1 * v[i, 1] + d2 * v[i, 2]) / max(dist, 1e-12), 0.0)
    return h, closing, valid


@njit(cache=True)
def most_urgent(idx, h, closing, valid, reach, R_S, a_brake, travel, K):
    """For each agent the K pooled obstacles with the smallest margin after braking,
    h - closing^2 / (2 a_brake) - travel, among those whose surface is within ``reach``
    (n,) (h + R_S <= reach); most urgent first, -1 where fewer qualify.

    Returns (kept (n, K), dropped (n, kq)): ``dropped`` holds, per agent, the pooled
    obstacles that qualify but did not fit into the K slots (-1 after the last one).
    """
    n, kq = idx.shape
    out = np.full((n, K), -1, dtype=np.int64)
    dropped = np.full((n, kq), -1, dtype=np.int64)
    urgency = np.empty(kq)
    for i in range(n):
        for m in range(kq):
            ok = valid[i, m] and h[i, m] + R_S <= reach[i]
            urgency[m] = h[i, m] - closing[i, m] ** 2 / (2.0 * a_brake) - travel if ok else np.inf
        for slot in range(K):
            best = -1
            for m in range(kq):
                if math.isfinite(urgency[m]) and (best < 0 or urgency[m] < urgency[best]):
                    best = m
            if best < 0:
                break
            out[i, slot] = idx[i, best]
            urgency[best] = np.inf
        rest = 0
        for m in range(kq):
            if math.isfinite(urgency[m]):
                dropped[i, rest] = idx[i, m]
                rest += 1
    return out, dropped


@njit(cache=True)
def check_state(p, v, v_max, tol):
    """0 if positions p and velocities v (n, 3) are finite and |v| <= v_max (3,) (1 + tol)
    per axis; 1 if p is not finite, 2 if v is not finite, 3 if v is outside the box."""
    n = p.shape[0]
    over = False
    for i in range(n):
        for c in range(3):
            if not math.isfinite(p[i, c]):
                return 1
            if not math.isfinite(v[i, c]):
                return 2
            if abs(v[i, c]) > v_max[c] * (1.0 + tol):
                over = True
    return 3 if over else 0


@njit(cache=True)
def dropped_violations(p, v, dropped, centers, radii, sphere, ex_dist, ex_nrm, R_S, a_max, braking_fraction, kappa,
                       dt):
    """How many of each agent's dropped obstacles' rows velocities v (n, 3) break, (n,).

    ``dropped`` (n, D): obstacles the broad phase found within reach but could not give a
    slot (-1 after the last). Each row is the one an obstacle slot would carry (see
    :func:`row_values`): n . v >= max(-kappa h / dt, -braking_speed(h, a_n)) with
    a_n = braking_fraction sum_c a_max,c |n_c|, evaluated from geometry: about the centre
    for a sphere (``sphere`` (K,) bool, ``centers`` (K, 3), ``radii`` (K,)), from the
    exact signed distance ``ex_dist`` (n, D) and normal ``ex_nrm`` (n, D, 3) otherwise.
    """
    n, D = dropped.shape
    bad = np.zeros(n, dtype=np.int64)
    nrm = np.empty(3)
    for i in range(n):
        for m in range(D):
            o = dropped[i, m]
            if o < 0:
                break
            if sphere[o]:
                acc = 0.0
                for c in range(3):
                    nrm[c] = p[i, c] - centers[o, c]
                    acc += nrm[c] * nrm[c]
                dist = math.sqrt(acc)
                r = max(dist, 1e-12)
                for c in range(3):
                    nrm[c] /= r
                hs = dist - radii[o] - R_S
            else:
                for c in range(3):
                    nrm[c] = ex_nrm[i, m, c]
                hs = ex_dist[i, m] - R_S
            rate = 0.0
            a_n = 0.0
            for c in range(3):
                rate += nrm[c] * v[i, c]
                a_n += a_max[c] * abs(nrm[c])
            b = max(-kappa * hs / dt, -braking_speed(hs, braking_fraction * a_n, dt))
            if not rate >= b:  # a NaN breaks the row too
                bad[i] += 1
    return bad


@njit(cache=True)
def _root(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True)
def row_components(rows, row_i, row_j, n):
    """The independent parts of a QP over the rows ``rows`` (F,): two rows are in one part
    when they share an agent (pair rows join their two agents). Returns (order (F,), the
    rows grouped by part, each group ascending; bounds (C + 1,), part c is
    ``order[bounds[c]:bounds[c + 1]]``), parts ordered by their first row."""
    F = rows.shape[0]
    parent = np.arange(n)
    for m in range(F):
        r = rows[m]
        j = row_j[r]
        if j >= 0:
            a = _root(parent, row_i[r])
            b = _root(parent, j)
            if a != b:
                parent[max(a, b)] = min(a, b)
    label = np.full(n, -1, dtype=np.int64)
    comp = np.empty(F, dtype=np.int64)
    C = 0
    for m in range(F):
        a = _root(parent, row_i[rows[m]])
        if label[a] < 0:
            label[a] = C
            C += 1
        comp[m] = label[a]
    # each part's rows in their order in ``rows``
    return stable_groups(comp, rows, C)


@njit(cache=True)
def stable_groups(keys, values, n_groups):
    """A counting sort: (order (M,), starts (n_groups + 1,)), ``order[starts[g]:starts[g + 1]]``
    the ``values`` whose key is g, in their original order (a stable argsort of ``keys``
    applied to ``values``, in O(M + n_groups))."""
    M = keys.shape[0]
    starts = np.zeros(n_groups + 1, dtype=np.int64)
    for m in range(M):
        starts[keys[m] + 1] += 1
    for g in range(n_groups):
        starts[g + 1] += starts[g]
    fill = starts[:-1].copy()
    order = np.empty(M, dtype=np.int64)
    for m in range(M):
        g = keys[m]
        order[fill[g]] = values[m]
        fill[g] += 1
    return order, starts


@njit(cache=True)
def parts_hold(A_values, a0, row_i, row_j, z, rhs, margin, order, bounds):
    """Per part of :func:`row_components`, does z (N,) keep every one of its rows (finite,
    margin included; see :func:`rows_hold`)? Returns (C,) bool."""
    M = rhs.shape[0]
    C = A_values[a0 : a0 + 3 * M].reshape((M, 3))
    P = bounds.shape[0] - 1
    out = np.ones(P, dtype=np.bool_)
    for c in range(P):
        for m in range(bounds[c], bounds[c + 1]):
            r = order[m]
            if math.isfinite(rhs[r]) and _row_lhs(C, r, z, row_i[r], row_j[r]) < rhs[r] + margin:
                out[c] = False
                break
    return out


# ---- rows that stay open: evaluated only when their agents have moved enough ----------------

#: m/s of relative velocity change per m of displacement in the combined motion measure
#: mu = ||dp|| + ||dv|| / SKIP_VELOCITY_RATIO (see :func:`prepare_step_skip`). Any positive
#: value is exact; it only sets how a budget splits between displacement and velocity change
#: (n = 1000 forest replay, filter CPU per step: 545 us at 20, 456 at 5, 449 at 2, 471 at 1).
SKIP_VELOCITY_RATIO = 2.0


@njit(cache=True)
def _open_margin_ok(g_lo, T):
    """g_lo > T with a margin against rounding (relative 1e-6, absolute 1e-9 m/s)."""
    return g_lo > T * (1.0 + 1e-6) + 1e-6 * abs(g_lo) + 1e-9


@njit(cache=True)
def _slot_open_for(s_b, dist0, hs0, rate0, w0, is_pair, rk, a_lo, kappa, dt, a_brake, R_C, delta, T_obs, T_pair,
                   T_brk_unit):
    """Do all rows of a slot stay open while ||d - d0|| <= s_b and ||w - w0|| <= SKIP_VELOCITY_RATIO s_b?

    d the slot's relative position (distance dist0, barrier hs0 = dist0 - radius), w its
    relative velocity (||w0|| = w0, n0 . w0 = rate0), rk >= 0 for a range slot (its range
    CBF and range braking rows too). Lower bounds of each row's g = lhs - b (m/s) over
    that set against upper bounds of its opening threshold (see :func:`prepare_step_skip`).
    """
    e_d = s_b
    e_v = SKIP_VELOCITY_RATIO * s_b
    if not (e_d < hs0 and e_d < dist0 and dist0 - e_d > 1e-6):
        return False
    turn = min(2.0, 2.0 * e_d / dist0) * w0  # ||n - n0|| <= 2 ||d - d0|| / ||d0||
    rate_lo = rate0 - turn - e_v
    h_lo = hs0 - e_d
    g = rate_lo + min(kappa * h_lo / dt, braking_speed(h_lo, a_lo, dt))
    if not _open_margin_ok(g, T_pair if is_pair else T_obs):
        return False
    if rk < 0:
        return True
    # range CBF row: lhs = -n . w, b(dr) = (delta^2 - kappa R_C^2) / (2 dt dr) + kappa dr / (2 dt),
    # convex or increasing in dr: largest at an end of [dr0 - e_d, dr0 + e_d]
    lo = dist0 - e_d
    hi = dist0 + e_d
    A = (delta * delta - kappa * R_C * R_C) / (2.0 * dt)
    B = kappa / (2.0 * dt)
    b_hi = max(A / lo + B * lo, A / hi + B * hi)
    if not _open_margin_ok(-rate0 - turn - e_v - b_hi, T_pair):
        return False
    # range braking row: b - lhs = ||d + lead w|| - R_C <= dr + lead ||w|| - R_C, and its
    # coefficients ||grad|| <= lead + ||w|| / (2 a_brake)
    w_hi = w0 + e_v
    lead_hi = 1.5 * dt + w_hi / (2.0 * a_brake)
    g0_hi = hi + lead_hi * w_hi
    return _open_margin_ok(R_C - g0_hi, T_brk_unit * (lead_hi + w_hi / (2.0 * a_brake)))


@njit(cache=True)
def _slot_budget(dist0, hs0, rate0, w0, is_pair, rk, a_lo, kappa, dt, a_brake, R_C, delta, T_obs, T_pair,
                 T_brk_unit):
    """The largest s_b of 1 m, 1/2, 1/4, ... 1/256 m for which :func:`_slot_open_for`
    holds, or -1."""
    s_b = min(1.0, 0.5 * hs0)
    for _ in range(9):
        if s_b > 0.0 and _slot_open_for(s_b, dist0, hs0, rate0, w0, is_pair, rk, a_lo, kappa, dt, a_brake, R_C,
                                        delta, T_obs, T_pair, T_brk_unit):
            return s_b
        s_b *= 0.5
    return -1.0


@njit(cache=True)
def _motion(p3, v3, P_a, V_a, mu_abs, mu_rel):
    """Per agent the motion measure against the anchor (P_a, V_a), absolute (mu_abs) and
    less the mean shift (mu_rel), see :func:`prepare_step_skip`; NaN or inf gives inf."""
    n = p3.shape[0]
    cp = np.zeros(3)
    cv = np.zeros(3)
    for i in range(n):
        for c in range(3):
            cp[c] += p3[i, c] - P_a[i, c]
            cv[c] += v3[i, c] - V_a[i, c]
    for c in range(3):
        cp[c] /= max(n, 1)
        cv[c] /= max(n, 1)
    for i in range(n):
        a_p = a_v = r_p = r_v = 0.0
        for c in range(3):
            x = p3[i, c] - P_a[i, c]
            y = v3[i, c] - V_a[i, c]
            a_p += x * x
            a_v += y * y
            r_p += (x - cp[c]) ** 2
            r_v += (y - cv[c]) ** 2
        # a hair more, against the rounding of these sums
        mu_abs[i] = (math.sqrt(a_p) + math.sqrt(a_v) / SKIP_VELOCITY_RATIO) * (1.0 + 1e-9) + 1e-12
        mu_rel[i] = (math.sqrt(r_p) + math.sqrt(r_v) / SKIP_VELOCITY_RATIO) * (1.0 + 1e-9) + 1e-12
        if not (math.isfinite(mu_abs[i]) and math.isfinite(mu_rel[i])):
            mu_abs[i] = np.inf
            mu_rel[i] = np.inf


@njit(cache=True)
def prepare_step_skip(p, v0, v_nom, me, other_agent, fixed, radius, ex_slots, ex_dist, ex_nrm, range_slots, row_i,
                      row_j, active, has_j, a_max, braking_fraction, kappa, dt, a_brake, R_C, delta, vmax, scale, w,
                      coef, s_ref, z_cap, open_below, margin, osqp_infty, d, dist, nrm, rel, Ji, Jj, b, h, lhs,
                      braking, q, l, u, A_values, a0, a1, z_lo, z_hi, z_nom, rhs, z_box, finite,
                      slot_range, j_rank, budget, P_a, V_a, fresh, rebase, mu_abs, mu_rel, n_finite, active_slots,
                      inactive_slots, ex_of):
    """:func:`prepare_step` that evaluates a slot's rows only when they may have stopped
    being open; the same rhs, l and finite rows, to the bit.

    A slot whose rows were all open when last evaluated gets a budget: a distance s_b such
    that its rows stay open (x < -reach - open_below, so rhs = -inf and l = -osqp_infty,
    exactly what evaluating them gives) while its relative position d moves by at most
    s_b and its relative velocity w by at most SKIP_VELOCITY_RATIO s_b (``_slot_open_for``: the distance
    and barrier move by at most ||d - d0||, the normal turns by at most 2 ||d - d0|| /
    ||d0||, the closing speed by at most that times ||w0|| plus ||w - w0||; braking_speed
    grows with h and with a_n >= braking_fraction a_min; the range rows' bounds likewise).
    Each step measures, per agent, mu_i = ||p_i - P_a,i - c_p|| + ||v_i - V_a,i - c_v|| / SKIP_VELOCITY_RATIO
    against the anchor state (P_a, V_a) (c the mean shift for pair slots, whose d and w it
    cancels; c = 0 for obstacle slots), and a slot is skipped while mu_i (+ mu_j) <= its
    budget, which holds s_b less the motion already made when it was set (triangle
    inequality). No assumption on the dynamics: whatever p and v the caller passes, the
    measure covers it. ``fresh``: anchor now and evaluate every slot (a new layout);
    ``rebase``: anchor now and keep the budgets, less the motion made since the old anchor. Slots at exact shapes (``is_exact``) are always evaluated. Skipped
    rows keep stale Ji, b, h, A values: only finite rows are ever read (rows_hold,
    certify, the reduced QP). The finite rows are ``finite[:n_finite[0]]``, ascending, also
    when 0 is returned (for :func:`certify_rows`).

    ``active_slots``: the slots with ``active`` set, ascending (only these are scanned);
    ``inactive_slots``: the slots whose rows are to be written closed (rhs = -inf, l =
    -osqp_infty) by this call. An inactive slot's rows are written by no one else, so the
    caller passes them once after ``active`` or the workspace changed and an empty array
    on the other steps: the same rhs and l as writing them every step. ``ex_of`` (S,): per
    slot its place in ``ex_slots`` or -1 (:func:`exact_slot_index`; empty when there are
    no exact slots), fixed with the table.
    """
    n = p.shape[0]
    N = v0.shape[0]
    M = b.shape[0]
    S = dist.shape[0]
    R = range_slots.shape[0]
    p3 = p.reshape((n, 3))
    v3 = v0.reshape((n, 3))
    if fresh:
        for s in range(S):
            budget[s] = -1.0
    else:
        _motion(p3, v3, P_a, V_a, mu_abs, mu_rel)
    if rebase and not fresh:
        # a new anchor at the current state: ||d - d_old|| <= mu_new + mu_old(now), so a
        # budget held against the old anchor holds against the new one less mu_old(now)
        for s in range(S):
            j = other_agent[s]
            budget[s] -= mu_rel[me[s]] + mu_rel[j] if j >= 0 else mu_abs[me[s]]
    if fresh or rebase:
        for i in range(n):
            for c in range(3):
                P_a[i, c] = p3[i, c]
                V_a[i, c] = v3[i, c]
        _motion(p3, v3, P_a, V_a, mu_abs, mu_rel)
    # the box part of _step_vectors_into
    for k in range(N):
        lo = max(-1.0, (-vmax[k] - v0[k]) / scale[k])
        hi = min(1.0, (vmax[k] - v0[k]) / scale[k])
        if lo > hi:
            lo = hi = -1.0 if v0[k] > 0.0 else 1.0
        zn = (v_nom[k] - v0[k]) / scale[k]
        if zn > z_cap:
            zn = z_cap
        elif zn < -z_cap:
            zn = -z_cap
        z_lo[k] = lo
        z_hi[k] = hi
        z_nom[k] = zn
        q[k] = -2.0 * w[k] * zn
        l[k] = lo
        u[k] = hi
    a_lo = braking_fraction * a_max.min() * (1.0 - 1e-12)
    cn = math.sqrt(coef[0] ** 2 + coef[1] ** 2 + coef[2] ** 2)
    cm = max(coef[0], max(coef[1], coef[2]))
    T_obs = s_ref * (cn + open_below * cm)
    T_pair = s_ref * (2.0 * cn + open_below * math.sqrt(2.0) * cm)
    T_brk_unit = T_pair
    # the finite rows, ascending: a skipped slot's rows are all open, so they are among the
    # rows evaluated now (slot rows, then range CBF rows, then range braking rows)
    f_slot = 0
    f_cbf = np.empty(R, dtype=np.int64)
    f_brk = np.empty(R, dtype=np.int64)
    n_cbf = 0
    n_brk = 0
    for t in range(inactive_slots.shape[0]):
        s = inactive_slots[t]
        rhs[s] = -np.inf
        l[N + M + s] = -osqp_infty
    for t in range(active_slots.shape[0]):
        s = active_slots[t]
        i = me[s]
        j = other_agent[s]
        mu = mu_rel[i] + mu_rel[j] if j >= 0 else mu_abs[i]
        if mu <= budget[s]:
            continue  # its rows are still open, as written when it was last evaluated
        # evaluate the slot: _slot_geometry_into, _row_values_into and the row part of
        # _step_vectors_into, restricted to its rows, with the same arithmetic
        _slot_geometry_one(s, i, j, p3, v3, fixed, d, dist, nrm, rel)
        if ex_of.shape[0] and ex_of[s] >= 0:
            e = ex_of[s]
            dist[s] = ex_dist[e]
            for c in range(3):
                nrm[s, c] = ex_nrm[e, c]
        rate, hs = _separation_row(s, dist, nrm, rel, radius, a_max, braking_fraction, kappa, dt, Ji, b, h, lhs,
                                   braking)
        sign = -1.0 if row_j[s] >= 0 else 0.0
        for c in range(3):
            Jj[s, c] = sign * Ji[s, c]
        all_open = _row_vector(s, v0, Ji, Jj, b, lhs, active, has_j, row_j, coef, s_ref, open_below, margin,
                               osqp_infty, l, A_values, a0, a1, j_rank, rhs, N, M)
        if not all_open:
            finite[f_slot] = s
            f_slot += 1
        k = slot_range[s]
        if k >= 0:
            r_cbf = S + k
            r_brk = S + R + k
            _range_rows(s, r_cbf, r_brk, d, dist, nrm, rel, kappa, dt, a_brake, R_C, delta, Ji, b, h, lhs, braking)
            for r in (r_cbf, r_brk):
                sign = -1.0 if row_j[r] >= 0 else 0.0
                for c in range(3):
                    Jj[r, c] = sign * Ji[r, c]
                opened = _row_vector(r, v0, Ji, Jj, b, lhs, active, has_j, row_j, coef, s_ref, open_below,
                                     margin, osqp_infty, l, A_values, a0, a1, j_rank, rhs, N, M)
                if not opened:
                    if r == r_cbf:
                        f_cbf[n_cbf] = r
                        n_cbf += 1
                    else:
                        f_brk[n_brk] = r
                        n_brk += 1
                all_open &= opened
        budget[s] = -1.0
        if all_open and not (ex_of.shape[0] and ex_of[s] >= 0):
            w0 = math.sqrt(rel[s, 0] ** 2 + rel[s, 1] ** 2 + rel[s, 2] ** 2)
            s_b = _slot_budget(dist[s], hs, rate, w0, j >= 0, k, a_lo, kappa, dt, a_brake, R_C, delta, T_obs, T_pair,
                               T_brk_unit)
            if s_b > 0.0:
                budget[s] = s_b - mu  # the motion made since the anchor counts against it
    count = f_slot
    for m in range(n_cbf):
        finite[count] = f_cbf[m]
        count += 1
    for m in range(n_brk):
        finite[count] = f_brk[m]
        count += 1
    n_finite[0] = count
    for k in range(N):
        if not math.isfinite(z_nom[k]):
            return -1
        z_box[k] = min(max(z_nom[k], z_lo[k]), z_hi[k])
    C = A_values[a0 : a0 + 3 * M].reshape((M, 3))
    for m in range(count):
        r = finite[m]
        if _row_lhs(C, r, z_box, row_i[r], row_j[r]) < rhs[r] + margin:
            return count
    return 0


def exact_slot_index(ex_slots: np.ndarray, S: int) -> np.ndarray:
    """Per slot (S,) its place in ``ex_slots`` or -1; empty (0,) when ``ex_slots`` is
    (:func:`prepare_step_skip`'s ``ex_of``)."""
    if not len(ex_slots):
        return np.zeros(0, dtype=np.int64)
    out = np.full(S, -1, dtype=np.int64)
    out[np.asarray(ex_slots, dtype=np.int64)] = np.arange(len(ex_slots), dtype=np.int64)
    return out


@njit(cache=True)
def _row_vector(r, v0, Ji, Jj, b, lhs_now, active, has_j, row_j, coef, s_ref, open_below, margin, osqp_infty, l,
                A_values, a0, a1, j_rank, rhs, N, M):
    """Row r's part of :func:`_step_vectors_into` (Jj of row r already set); True if it is open."""
    factor = 2.0 if has_j[r] else 1.0
    nn = 0.0
    for c in range(3):
        nn += (Ji[r, c] * coef[c]) ** 2
    norm = max(math.sqrt(nn * factor), 1e-12)
    reach = 0.0
    t = a1 + 3 * j_rank[r]
    for c in range(3):
        ci = Ji[r, c] * coef[c] / norm
        A_values[a0 + 3 * r + c] = ci
        reach += abs(ci)
        if has_j[r]:
            A_values[t + c] = -ci
    reach *= factor
    x = (b[r] - lhs_now[r]) / (s_ref * norm)
    if not active[r] or x < -reach - open_below:
        rhs[r] = -np.inf
        l[N + M + r] = -osqp_infty
        return True
    rhs[r] = x
    l[N + M + r] = max(x + margin, -osqp_infty)
    return False


@njit(cache=True)
def certify_rows(v0, scale, z, Ji, row_i, row_j, b, rows, active_tol):
    """:func:`certify` over the given finite rows only (ascending, so the slack sums in the
    same order and to the same bits): every other row is open."""
    N = v0.shape[0]
    v = np.empty(N)
    for k in range(N):
        v[k] = v0[k] + scale[k] * z[k]
    slack = 0.0
    active = 0
    for m in range(rows.shape[0]):
        r = rows[m]
        res = _row_lhs(Ji, r, v, row_i[r], row_j[r]) - b[r]
        if not math.isfinite(res):
            slack = np.inf  # never certify a non-finite velocity
        elif res < 0.0:
            slack -= res
        if res <= active_tol:
            active += 1
    return v, slack, active


@njit(cache=True)
def near_pair_keys(p, radius, laid):
    """Keys i n + j (i < j, ascending) of the agent pairs within ``radius`` (m) of each other,
    |p_i - p_j|^2 <= radius^2, that ``laid`` (n, n) does not mark (an empty (0, 0) ``laid``
    marks none).

    A uniform grid of cells at least ``radius`` wide (coarser when the cloud is spread out,
    at most ~2 n cells): a pair within ``radius`` lies in the same or neighbouring cells,
    so every such pair is found, each once, at O(n + pairs) cost.
    """
    n = p.shape[0]
    if n < 2:
        return np.zeros(0, dtype=np.int64)
    check = laid.shape[0] == n
    lo = np.empty(3)
    span = np.empty(3)
    for c in range(3):
        lo[c] = p[:, c].min()
        span[c] = p[:, c].max() - lo[c]
    cell = max(radius, 1e-9)
    while True:
        total = 1.0
        for c in range(3):
            total *= math.floor(span[c] / cell) + 1.0
        if total <= 2.0 * n + 8.0:
            break
        cell *= 1.5
    dims = np.empty(3, dtype=np.int64)
    for c in range(3):
        dims[c] = int(math.floor(span[c] / cell)) + 1
    ncell = dims[0] * dims[1] * dims[2]
    cx = np.empty((n, 3), dtype=np.int64)  # cell coordinates
    cid = np.empty(n, dtype=np.int64)
    count = np.zeros(ncell + 1, dtype=np.int64)
    for i in range(n):
        for c in range(3):
            cx[i, c] = min(int((p[i, c] - lo[c]) / cell), dims[c] - 1)
        cid[i] = (cx[i, 0] * dims[1] + cx[i, 1]) * dims[2] + cx[i, 2]
        count[cid[i] + 1] += 1
    for k in range(ncell):
        count[k + 1] += count[k]
    fill = count[:ncell].copy()
    members = np.empty(n, dtype=np.int64)
    for i in range(n):  # ascending agent order within each cell
        members[fill[cid[i]]] = i
        fill[cid[i]] += 1
    ps = np.empty((n, 3))
    for t in range(n):
        ps[t] = p[members[t]]
    r2 = radius * radius
    out = np.empty(max(16, 4 * n), dtype=np.int64)
    m = 0
    # each cell against itself and its 13 neighbours that follow it (da, db, de) > 0 in
    # lexicographic order: every neighbouring pair of cells once
    for ca in range(dims[0]):
        for cb in range(dims[1]):
            for ce in range(dims[2]):
                q = (ca * dims[1] + cb) * dims[2] + ce
                if count[q] == count[q + 1]:
                    continue
                for da in range(0, 2):
                    a = ca + da
                    if a >= dims[0]:
                        continue
                    for db in range(-1 if da else 0, 2):
                        b = cb + db
                        if b < 0 or b >= dims[1]:
                            continue
                        for de in range(-1 if (da or db) else 0, 2):
                            e = ce + de
                            if e < 0 or e >= dims[2]:
                                continue
                            q2 = (a * dims[1] + b) * dims[2] + e
                            same = q2 == q
                            for t in range(count[q], count[q + 1]):
                                i = members[t]
                                for u in range(t + 1 if same else count[q2], count[q2 + 1]):
                                    d0 = ps[t, 0] - ps[u, 0]
                                    d1 = ps[t, 1] - ps[u, 1]
                                    d2 = ps[t, 2] - ps[u, 2]
                                    if d0 * d0 + d1 * d1 + d2 * d2 > r2:
                                        continue
                                    j = members[u]
                                    lo_, hi_ = (i, j) if i < j else (j, i)
                                    if check and laid[lo_, hi_]:
                                        continue
                                    if m == out.shape[0]:
                                        grown = np.empty(2 * m, dtype=np.int64)
                                        grown[:m] = out
                                        out = grown
                                    out[m] = lo_ * n + hi_
                                    m += 1
    return np.sort(out[:m])


@njit(cache=True)
def slot_table_arrays(cand, n, K, pairs, centers, radii, is_sphere, R_S, exact_shapes, lay_slot):
    """The arrays of :func:`safeform.filter.qp.filter.slot_table` in one pass.

    cand (n K,) obstacle per obstacle slot (-1: empty), pairs (P, 2), lay_slot (M,) the
    slot of each row. Returns me, fixed, other_agent, radius (per slot), active, obstacle
    (per row) and the exact slots (non-sphere obstacles, radius R_S; only when
    ``exact_shapes``).
    """
    nO = n * K
    P = pairs.shape[0]
    S = nO + P
    me = np.empty(S, dtype=np.int64)
    other = np.empty(S, dtype=np.int64)
    fixed = np.zeros((S, 3))
    radius = np.empty(S)
    n_exact = 0
    for s in range(nO):
        o = cand[s]
        safe = o if o >= 0 else 0
        me[s] = s // K
        other[s] = -1
        for c in range(3):
            fixed[s, c] = centers[safe, c]
        radius[s] = radii[safe] + R_S
        if exact_shapes and o >= 0 and not is_sphere[safe]:
            radius[s] = R_S
            n_exact += 1
    for k in range(P):
        me[nO + k] = pairs[k, 0]
        other[nO + k] = pairs[k, 1]
        radius[nO + k] = 2.0 * R_S
    M = lay_slot.shape[0]
    active = np.ones(M, dtype=np.bool_)
    obstacle = np.full(M, -1, dtype=np.int64)
    for r in range(M):
        s = lay_slot[r]
        if s < nO:
            active[r] = cand[s] >= 0
            obstacle[r] = cand[s]
    exact = np.empty(n_exact, dtype=np.int64)
    m = 0
    if n_exact:
        for s in range(nO):
            o = cand[s]
            if o >= 0 and not is_sphere[o]:
                exact[m] = s
                m += 1
    return me, fixed, other, radius, active, obstacle, exact


@njit(cache=True)
def changed_slots(me0, other0, fixed0, radius0, obstacle0, active0, me1, other1, fixed1, radius1, obstacle1,
                  active1, S):
    """Slots (bool, (S,)) whose comparison differs between two slot tables: agent, other
    agent, fixed point, radius, obstacle or active flag (rows 0 .. S - 1 are the slots')."""
    out = np.zeros(S, dtype=np.bool_)
    for s in range(S):
        out[s] = (me0[s] != me1[s] or other0[s] != other1[s] or radius0[s] != radius1[s]
                  or fixed0[s, 0] != fixed1[s, 0] or fixed0[s, 1] != fixed1[s, 1] or fixed0[s, 2] != fixed1[s, 2]
                  or obstacle0[s] != obstacle1[s] or active0[s] != active1[s])
    return out


@njit(cache=True)
def cylinder_surface(p, agent, obstacle, origin, half):
    """Signed distance (E,) and outward normal (E, 3) of agents ``agent`` (E,) to vertical
    cylinders ``obstacle`` (E,): :func:`safeform.world.geometry.cylinder_distance` in one
    compiled pass, the same operations in the same order, so the same bits. (NumPy's
    einsum "pc,pc->p" over three columns sums (a0 b0 + a2 b2) + a1 b1 in this build; the
    norms here do too. tests/test_qp_split.py compares the bits.)

    origin (K, 3) axis midpoints, half (K, 3) with the radius in column 0 and the half
    height in column 2.
    """
    E = agent.shape[0]
    dist = np.empty(E)
    nrm = np.empty((E, 3))
    for e in range(E):
        i, o = agent[e], obstacle[e]
        x0 = p[i, 0] - origin[o, 0]
        x1 = p[i, 1] - origin[o, 1]
        x2 = p[i, 2] - origin[o, 2]
        r, hz = half[o, 0], half[o, 2]
        rho = math.sqrt(x0 * x0 + x1 * x1 + 0.0 * 0.0)
        m = max(rho, 1e-300)
        if rho <= 1e-12:
            u0, u1, u2 = 1.0, 0.0, 0.0
        else:
            u0, u1, u2 = x0 / m, x1 / m, 0.0 / m
        dr = rho - r
        dz = abs(x2) - hz
        sz = 1.0 if x2 >= 0 else -1.0
        if dr > 0 or dz > 0:
            k = min(rho, r)
            g0 = x0 - k * u0
            g1 = x1 - k * u1
            g2 = x2 - min(max(x2, -hz), hz)
            nd = math.sqrt((g0 * g0 + g2 * g2) + g1 * g1)
            md = max(nd, 1e-300)
            dist[e] = nd
            if nd <= 1e-12:
                nrm[e, 0], nrm[e, 1], nrm[e, 2] = 0.0, 0.0, 1.0
            else:
                nrm[e, 0], nrm[e, 1], nrm[e, 2] = g0 / md, g1 / md, g2 / md
        else:
            dist[e] = max(dr, dz)
            if dr >= dz:
                nrm[e, 0], nrm[e, 1], nrm[e, 2] = u0, u1, u2
            else:
                nrm[e, 0], nrm[e, 1], nrm[e, 2] = sz * 0.0, sz * 0.0, sz * 1.0
    return dist, nrm


@njit(cache=True)
def exact_entries(idx, valid, h, reach, is_sphere, R_S):
    """The pool entries (ii, kk), in row-major order, whose exact distance the broad phase
    needs: valid, not a sphere, and the bounding sphere's surface within reach
    (h + R_S <= reach[i])."""
    n, kq = idx.shape
    m = 0
    for i in range(n):
        for k in range(kq):
            if valid[i, k] and not is_sphere[idx[i, k]] and h[i, k] + R_S <= reach[i]:
                m += 1
    ii = np.empty(m, dtype=np.int64)
    kk = np.empty(m, dtype=np.int64)
    m = 0
    for i in range(n):
        for k in range(kq):
            if valid[i, k] and not is_sphere[idx[i, k]] and h[i, k] + R_S <= reach[i]:
                ii[m] = i
                kk[m] = k
                m += 1
    return ii, kk
