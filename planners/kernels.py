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
from numba import config, njit, types
from numba.extending import intrinsic

from safeform.world.shape_kernels import CYLINDER, box_surface, cylinder_surface, np_max


@njit(cache=True)
def _link_term(D, alpha, sig_coef, lin_coef, adaptive):
    """One link's term on one axis: w(D) [sig_coef sig^alpha(D) + lin_coef D], D = e_j - e_i."""
    term = lin_coef * D
    if sig_coef != 0.0:
        s = abs(D) ** alpha
        term += sig_coef * (s if D > 0 else (-s if D < 0 else 0.0))
    if adaptive:
        term *= 2.0 - math.exp(-(D * D))
    return term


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
            u[i, c] += a[e] * _link_term(E[j, c] - E[i, c], alpha, sig_coef, lin_coef, adaptive)
    return u


@njit(cache=True)
def reverse_links(edge_i, edge_j, n):
    """For each link e = (i, j), the index of the link (j, i), or -1 if there is none (m,)."""
    m = edge_i.shape[0]
    key = edge_i * n + edge_j
    order = np.argsort(key)
    sorted_key = key[order]
    rev = np.full(m, -1, dtype=np.int64)
    for e in range(m):
        want = edge_j[e] * n + edge_i[e]
        k = np.searchsorted(sorted_key, want)
        if k < m and sorted_key[k] == want:
            rev[e] = order[k]
    return rev


# ---- |D|^(1/2) as pow computes it, through sqrt ---------------------------------------------

#: glibc's pow (since 2.28, the ARM optimized-routines one) is within 0.54 ULP of x^y; numba's
#: ``**`` on floats calls it. sqrt is correctly rounded. Where sqrt(x) is within 0.45 ULP of
#: the exact root, no other double is within 0.54 ULP of it, so pow(x, 0.5) must return that
#: same double (:func:`_sqrt_is_pow`); elsewhere (about 1 root in 10) pow itself is called.
POW_SQRT_GUARD_ULP = 0.45

if getattr(config, "DISABLE_JIT", False):  # plain Python: no LLVM intrinsics, every root through pow

    def _sqrt_is_pow(x, s):
        """False: without the JIT every root goes through pow."""
        return False

else:

    @intrinsic
    def _fma(typingctx, a, b, c):
        """a b + c with one rounding (LLVM's fma)."""
        sig = types.float64(types.float64, types.float64, types.float64)

        def codegen(context, builder, signature, args):
            return builder.fma(*args)

        return sig, codegen

    @intrinsic
    def _bits(typingctx, x):
        """The IEEE bits of a float64, as int64."""
        sig = types.int64(types.float64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], context.get_value_type(types.int64))

        return sig, codegen

    @intrinsic
    def _from_bits(typingctx, b):
        """The float64 of IEEE bits given as int64."""
        sig = types.float64(types.int64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], context.get_value_type(types.float64))

        return sig, codegen

    @njit(cache=True)
    def _sqrt_is_pow(x, s):
        """Is s = sqrt(x) (x >= 0) certainly what pow(x, 0.5) returns?

        s is normal, not a power of two (its two neighbours are one ULP away), and
        |s - sqrt(x)| = |s^2 - x| / (s + sqrt(x)) < POW_SQRT_GUARD_ULP ULP, with s^2 - x
        computed exactly by one fma (the residual of a correctly rounded square root is a
        double); then every other double is more than 0.54 ULP from the exact root.
        """
        b = _bits(s)
        e = b >> 52
        ulp = _from_bits((e - 52) << 52)
        r = _fma(s, s, -x)
        return ((b & 0xFFFFFFFFFFFFF) != 0) & (e > 60) & (e < 2000) & (abs(r) < 2.0 * POW_SQRT_GUARD_ULP * s * ulp)


@njit(cache=True)
def _link_term_root(D, s, sig_coef, lin_coef, adaptive):
    """:func:`_link_term` with s = |D|^alpha given: the same operations in the same order."""
    term = lin_coef * D
    if sig_coef != 0.0:
        term += sig_coef * (s if D > 0 else (-s if D < 0 else 0.0))
    if adaptive:
        term *= 2.0 - math.exp(-(D * D))
    return term


@njit(cache=True)
def consensus_paired(E, edge_i, edge_j, rev, a, alpha, sig_coef, lin_coef, adaptive):
    """:func:`consensus` with each link's term computed once per pair of opposite links.

    The term of (j, i) is the negative of the term of (i, j): D changes sign, sig^alpha and
    the linear part are odd and the weight 2 - exp(-D^2) is even, and IEEE arithmetic
    keeps these identities exactly. So the term of a link whose opposite ``rev[e]`` came
    earlier is that one's, negated; the sums run over the links in the same order as
    :func:`consensus`, and the two agree to the bit with half the powers and exponentials.
    For alpha = 1/2, |D|^alpha is sqrt(|D|) where :func:`_sqrt_is_pow` vouches that this
    is pow's double; the other terms (about 1 in 10) are computed with pow in a second pass
    (a pow inside the first loop would cost as much as before: LLVM may compute it on both
    sides of the branch). ``rev`` from :func:`reverse_links`. Returns (n, 3), m/s.
    """
    n = E.shape[0]
    m = edge_i.shape[0]
    u = np.zeros((n, 3))
    T = np.empty((m, 3))
    half = alpha == 0.5
    need = np.zeros((m, 3), dtype=np.bool_)  # the terms left to pow
    for e in range(m):
        r = rev[e]
        if 0 <= r < e:
            continue  # its opposite's term, negated (below)
        i = edge_i[e]
        j = edge_j[e]
        for c in range(3):
            D = E[j, c] - E[i, c]
            x = abs(D)
            s = math.sqrt(x)
            # a flag, not a branch or a list: which roots need pow is unpredictable
            by_sqrt = half & _sqrt_is_pow(x, s)
            need[e, c] = (sig_coef != 0.0) & (not by_sqrt)
            T[e, c] = _link_term_root(D, s, sig_coef, lin_coef, adaptive)
    for e in range(m):
        for c in range(3):
            if need[e, c]:
                T[e, c] = _link_term(E[edge_j[e], c] - E[edge_i[e], c], alpha, sig_coef, lin_coef, adaptive)
    for e in range(m):
        i = edge_i[e]
        r = rev[e]
        if 0 <= r < e:
            for c in range(3):
                T[e, c] = -T[r, c]
        for c in range(3):
            u[i, c] += a[e] * T[e, c]
    return u


@njit(cache=True)
def _surface_push(F, i, x0, x1, x2, rad, k_rep, d_max, d_floor, d_goal, improved):
    """One surface's n1 term of ``apf.repulsion_force`` on agent i, added into F[i]; x = p_i
    minus the surface's centre, rad its radius. Returns its g^2 (0 out of reach) for the
    improved APF's n2 term (:func:`_goal_push`)."""
    dist = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    d_obs = dist - rad
    if not d_obs <= d_max:
        return 0.0
    d = max(d_obs, d_floor)
    g = 1.0 / d - 1.0 / d_max
    if improved:
        f1 = k_rep * d_goal * d_goal * g / (d * d)
    else:
        f1 = k_rep * g / (d * d)
    inv = 1.0 / max(dist, 1e-12)
    F[i, 0] += f1 * x0 * inv
    F[i, 1] += f1 * x1 * inv
    F[i, 2] += f1 * x2 * inv
    return g * g if improved else 0.0


@njit(cache=True)
def _goal_push(F, i, g2, k_rep, d_goal, tg0, tg1, tg2, improved):
    """The improved APF's n2 term on agent i (towards its goal, tg = goal - p_i), from the
    summed g^2 of its surfaces, added into F[i]."""
    if improved and g2 != 0.0:
        f2 = k_rep * d_goal * g2 / max(d_goal, 1e-12)
        F[i, 0] += f2 * tg0
        F[i, 1] += f2 * tg1
        F[i, 2] += f2 * tg2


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
            g2 += _surface_push(F, i, x0, x1, x2, radii[i, k], k_rep, d_max, d_floor, d_goal, improved)
        _goal_push(F, i, g2, k_rep, d_goal, tg0, tg1, tg2, improved)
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


# ---- O(neighbours): the agents' repulsion through a cell list ---------------------------------


@njit(cache=True)
def _cell_hash(cx, cy, cz, mask):
    return ((cx * 73856093) ^ (cy * 19349663) ^ (cz * 83492791)) & mask


@njit(cache=True)
def cell_list(p, h):
    """Agents binned into cubes of side ``h`` (m) under a hash of the cube's integer coordinates.

    Returns (cells (n, 3) int64, the cube of each agent; order (n,) agents grouped by hash
    bucket, ascending within a bucket; starts (B + 1,) each bucket's range in ``order``;
    mask = B - 1, B a power of two >= 2 n). Two agents within ``h`` of each other sit in
    cubes whose coordinates differ by at most 1 per axis, so the 27 cubes around an
    agent's own hold every agent within ``h``; a bucket may also hold other cubes' agents
    (hash collisions), which the exact cube comparison of :func:`_near_agents` leaves out.
    """
    n = p.shape[0]
    B = 2
    while B < 2 * n:
        B *= 2
    mask = B - 1
    cells = np.empty((n, 3), dtype=np.int64)
    bucket = np.empty(n, dtype=np.int64)
    starts = np.zeros(B + 1, dtype=np.int64)
    for i in range(n):
        for c in range(3):
            x = p[i, c] / h
            # non-finite coordinates get a cube of their own; the distance test rejects them
            cells[i, c] = np.int64(math.floor(x)) if math.isfinite(x) and abs(x) < 4e18 else np.int64(-(2**62))
        b = _cell_hash(cells[i, 0], cells[i, 1], cells[i, 2], mask)
        bucket[i] = b
        starts[b + 1] += 1
    for b in range(B):
        starts[b + 1] += starts[b]
    fill = starts[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):  # ascending i: each bucket's agents in index order
        b = bucket[i]
        order[fill[b]] = i
        fill[b] += 1
    return cells, order, starts, mask


@njit(cache=True)
def _near_agents(i, cells, order, starts, mask, out, p, r_agent, d_max):
    """The agents j != i in the 27 cubes around agent i's, ascending, into ``out``; returns their count.

    Only those whose d_obs = ||p_i - p_j|| - r_agent is <= d_max
    (NaN fails), computed as :func:`_surface_push` computes it, so that the agents left
    out are exactly those whose term is nothing; the sort then runs over a handful.
    """
    m = 0
    ci0, ci1, ci2 = cells[i, 0], cells[i, 1], cells[i, 2]
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                c0, c1, c2 = ci0 + dx, ci1 + dy, ci2 + dz
                b = _cell_hash(c0, c1, c2, mask)
                for s in range(starts[b], starts[b + 1]):
                    j = order[s]
                    x0 = p[i, 0] - p[j, 0]
                    x1 = p[i, 1] - p[j, 1]
                    x2 = p[i, 2] - p[j, 2]
                    # without branches: which candidates pass is unpredictable
                    ok = ((j != i) & (cells[j, 0] == c0) & (cells[j, 1] == c1) & (cells[j, 2] == c2)
                          & (math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) - r_agent <= d_max))
                    out[m] = j
                    m += np.int64(ok)
    _sort_short(out, m)
    return m


@njit(cache=True)
def dense_grid(p, h):
    """Agents binned into a dense grid of cubes of side ``h`` over their bounding box, when
    that grid has at most 8 n + 64 cubes (else, or with a non-finite coordinate, dims = 0).

    Returns (cells (n, 3) the cube of each agent from the box's corner, order (n,) agents
    sorted by cube, ascending within one, starts (G + 1,) each cube's range in ``order``,
    dims (3,)). Cubes are numbered z fastest, so the 27 cubes around an agent's are 9 runs
    of 3 consecutive cubes, and no two cubes share a range (no hash collisions).
    """
    n = p.shape[0]
    lo = np.zeros(3, dtype=np.int64)
    dims = np.zeros(3, dtype=np.int64)
    none = (np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.int64), dims)
    cap = 8.0 * n + 64.0
    if n == 0:
        return none
    for c in range(3):
        mn = np.inf
        mx = -np.inf
        for i in range(n):
            x = p[i, c]
            if not math.isfinite(x):
                return none
            mn = min(mn, x)
            mx = max(mx, x)
        if not (mx - mn) / h <= cap:
            return none
        lo[c] = np.int64(math.floor(mn / h))
        dims[c] = np.int64(math.floor(mx / h)) - lo[c] + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) > cap:
        dims[:] = 0
        return none
    G = dims[0] * dims[1] * dims[2]
    cells = np.empty((n, 3), dtype=np.int64)
    key = np.empty(n, dtype=np.int64)
    starts = np.zeros(G + 1, dtype=np.int64)
    for i in range(n):
        for c in range(3):
            # the cube of floor(x / h), as cell_list bins it (monotone in x: inside the box)
            cells[i, c] = np.int64(math.floor(p[i, c] / h)) - lo[c]
        key[i] = (cells[i, 0] * dims[1] + cells[i, 1]) * dims[2] + cells[i, 2]
        starts[key[i] + 1] += 1
    for g in range(G):
        starts[g + 1] += starts[g]
    fill = starts[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):  # ascending i: each cube's agents in index order
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return cells, order, starts, dims


@njit(cache=True)
def _sort_short(a, m):
    """Insertion sort of a[:m] in place: the lists are short, and sums run in index order."""
    for q in range(1, m):
        x = a[q]
        k = q - 1
        while k >= 0 and a[k] > x:
            a[k + 1] = a[k]
            k -= 1
        a[k + 1] = x


@njit(cache=True)
def _forward_candidates(i, cells, order, starts, dims, p, lim2, near):
    """The agents j > i in the 27 cubes of a :func:`dense_grid` around agent i's with
    ||p_i - p_j||^2 <= lim2, in the grid's order (not sorted), into ``near``; returns
    their count."""
    m = 0
    c0, c1, c2 = cells[i, 0], cells[i, 1], cells[i, 2]
    z_lo = max(c2 - 1, 0)
    z_hi = min(c2 + 1, dims[2] - 1)
    for x in range(max(c0 - 1, 0), min(c0 + 1, dims[0] - 1) + 1):
        for y in range(max(c1 - 1, 0), min(c1 + 1, dims[1] - 1) + 1):
            base = (x * dims[1] + y) * dims[2]
            for s in range(starts[base + z_lo], starts[base + z_hi + 1]):
                j = order[s]
                x0 = p[i, 0] - p[j, 0]
                x1 = p[i, 1] - p[j, 1]
                x2 = p[i, 2] - p[j, 2]
                ok = (j > i) & (x0 * x0 + x1 * x1 + x2 * x2 <= lim2)
                near[m] = j
                m += np.int64(ok)
    return m


@njit(cache=True)
def _cutoff_sq(cutoff):
    """sqrt(x) - r <= d_max implies x <= (d_max + r)^2 up to rounding: the square of
    ``cutoff`` = d_max + r, a little larger; -1 (nothing passes) for a negative cut-off."""
    return (cutoff * (1.0 + 1e-9) + 1e-300) ** 2 if cutoff >= 0.0 else -1.0


@njit(cache=True)
def _pair_numbers(q, e, dist, r_agent, d_floor, inv_dmax):
    """Row ``e`` of a pair table: g = 1/d - 1/d_max, dd = d d, inv = 1 / max(dist, 1e-12),
    d = max(dist - r_agent, d_floor), as :func:`_surface_push` computes them."""
    d = max(dist - r_agent, d_floor)
    q[e, 0] = 1.0 / d - inv_dmax
    q[e, 1] = d * d
    q[e, 2] = 1.0 / max(dist, 1e-12)


@njit(cache=True)
def _forward_pairs(p, cells, order, starts, dims, r_agent, d_max, d_floor):
    """The pairs i < j within reach through a :func:`dense_grid`, with what their two terms
    share: forward lists (ptr (n + 1,), partner (E,), ascending per agent) and per pair
    g = 1/d - 1/d_max, dd = d d and inv = 1 / max(||x||, 1e-12), d = max(d_obs, d_floor),
    computed as :func:`_surface_push` computes them. x_ji = -x_ij exactly in IEEE
    arithmetic, so ||x||, d_obs, d, g, dd and inv are the same numbers from both sides."""
    n = p.shape[0]
    ptr = np.zeros(n + 1, dtype=np.int64)
    cap = 16 * n + 16
    partner = np.empty(cap, dtype=np.int64)
    q = np.empty((cap, 3))
    near = np.empty(n, dtype=np.int64)
    inv_dmax = 1.0 / d_max
    lim2 = _cutoff_sq(d_max + r_agent)
    E = 0
    for i in range(n):
        ptr[i] = E
        # a superset first, without sqrt: ||x||^2 within the cut-off and a hair
        m = _forward_candidates(i, cells, order, starts, dims, p, lim2, near)
        kept = 0
        for a in range(m):  # then the exact test of _surface_push
            j = near[a]
            x0 = p[i, 0] - p[j, 0]
            x1 = p[i, 1] - p[j, 1]
            x2 = p[i, 2] - p[j, 2]
            if math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) - r_agent <= d_max:
                near[kept] = j
                kept += 1
        m = kept
        _sort_short(near, m)
        if E + m > cap:
            cap = 2 * (E + m)
            partner = np.concatenate((partner[:E], np.empty(cap - E, dtype=np.int64)))
            q = np.concatenate((q[:E], np.empty((cap - E, 3))))
        for a in range(m):
            j = near[a]
            x0 = p[i, 0] - p[j, 0]
            x1 = p[i, 1] - p[j, 1]
            x2 = p[i, 2] - p[j, 2]
            partner[E] = j
            _pair_numbers(q, E, math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), r_agent, d_floor, inv_dmax)
            E += 1
    ptr[n] = E
    return ptr, partner[:E], q[:E]


@njit(cache=True)
def _reverse_lists(fptr, fpart, n):
    """From forward lists (i < j), each agent's partners below it, ascending: (rptr (n + 1,),
    rown (E,) the partner, rent (E,) the pair's index in the forward lists); a counting sort."""
    rptr = np.zeros(n + 1, dtype=np.int64)
    for e in range(fpart.shape[0]):
        rptr[fpart[e] + 1] += 1
    for i in range(n):
        rptr[i + 1] += rptr[i]
    fill = rptr[:-1].copy()
    rown = np.empty(fpart.shape[0], dtype=np.int64)
    rent = np.empty(fpart.shape[0], dtype=np.int64)
    for i in range(n):
        for e in range(fptr[i], fptr[i + 1]):
            j = fpart[e]
            rown[fill[j]] = i
            rent[fill[j]] = e
            fill[j] += 1
    return rptr, rown, rent

@njit(cache=True)
def _pair_push(F, i, j, g, dd, inv, p, k_rep, d_goal, improved):
    """:func:`_surface_push` of agent j on agent i from the shared g, dd, inv; returns g^2 (improved) or 0."""
    if improved:
        f1 = k_rep * d_goal * d_goal * g / dd
    else:
        f1 = k_rep * g / dd
    F[i, 0] += f1 * (p[i, 0] - p[j, 0]) * inv
    F[i, 1] += f1 * (p[i, 1] - p[j, 1]) * inv
    F[i, 2] += f1 * (p[i, 2] - p[j, 2]) * inv
    return g * g if improved else 0.0


@njit(cache=True)
def sphere_repulsion_cells(p, goals, centers, radii, r_agent, k_rep, d_max, improved, d_floor):
    """:func:`sphere_repulsion` on the table [obstacles | agents] without its (n, n) half.

    The same field, term for term in the same order, as ``sphere_repulsion(p, goals,
    [centers; p], [radii | R_agents])`` with R_agents[i, j] = ``r_agent`` (2 R_S) off the
    diagonal and -inf on it: the obstacle columns first, then the other agents in index
    order. An agent j enters agent i's sum only where d_obs = ||p_i - p_j|| - r_agent <=
    d_max, so only agents within d_max + r_agent matter, and those are found through a
    :func:`dense_grid` (or, for a bounding box too large for one, the hashed
    :func:`cell_list`) with cubes of side 1.001 (d_max + r_agent): O(n) per call for a
    bounded density instead of O(n^2). The agents left out contribute exactly nothing in
    the dense kernel (its ``continue``), so the two agree to the bit.

    p, goals (n, 3); centers (K, 3); radii (n, K) (-inf leaves an entry out). Returns (n, 3), m/s.
    """
    n = p.shape[0]
    K = centers.shape[0]
    F = np.zeros((n, 3))
    cutoff = d_max + r_agent
    use_agents = cutoff >= 0.0 and n > 1
    h = max(1.001 * cutoff, 1e-9)
    gcells, gorder, gstarts, dims = dense_grid(p, h) if use_agents else dense_grid(p[:0], h)
    grid = dims[0] > 0
    if use_agents and not grid:
        cells, order, starts, mask = cell_list(p, h)
    else:
        cells = np.zeros((0, 3), dtype=np.int64)
        order = np.zeros(0, dtype=np.int64)
        starts = np.zeros(1, dtype=np.int64)
        mask = 0
    near = np.empty(n, dtype=np.int64)
    if grid:
        # each pair's shared numbers once (_forward_pairs); agent i's partners below i come
        # from their forward lists, in ascending order (a counting sort by partner)
        fptr, fpart, fq = _forward_pairs(p, gcells, gorder, gstarts, dims, r_agent, d_max, d_floor)
        rptr, rown, rent = _reverse_lists(fptr, fpart, n)
    else:
        fptr = np.zeros(1, dtype=np.int64)
        fpart = np.zeros(0, dtype=np.int64)
        fq = np.zeros((0, 3))
        rptr = np.zeros(1, dtype=np.int64)
        rown = np.zeros(0, dtype=np.int64)
        rent = np.zeros(0, dtype=np.int64)
    for i in range(n):
        tg0 = goals[i, 0] - p[i, 0]
        tg1 = goals[i, 1] - p[i, 1]
        tg2 = goals[i, 2] - p[i, 2]
        d_goal = math.sqrt(tg0 * tg0 + tg1 * tg1 + tg2 * tg2)
        g2 = 0.0
        m = 0
        if use_agents and not grid:
            m = _near_agents(i, cells, order, starts, mask, near, p, r_agent, d_max)
        for kk in range(K):
            if radii[i, kk] == -np.inf:
                continue  # a column left out: d_obs = +inf (or NaN), no term
            x0 = p[i, 0] - centers[kk, 0]
            x1 = p[i, 1] - centers[kk, 1]
            x2 = p[i, 2] - centers[kk, 2]
            g2 += _surface_push(F, i, x0, x1, x2, radii[i, kk], k_rep, d_max, d_floor, d_goal, improved)
        if grid:  # the other agents in index order: those below i, then those above
            for t in range(rptr[i], rptr[i + 1]):
                e = rent[t]
                g2 += _pair_push(F, i, rown[t], fq[e, 0], fq[e, 1], fq[e, 2], p, k_rep, d_goal, improved)
            for e in range(fptr[i], fptr[i + 1]):
                g2 += _pair_push(F, i, fpart[e], fq[e, 0], fq[e, 1], fq[e, 2], p, k_rep, d_goal, improved)
        for kk in range(K, K + m):
            j = near[kk - K]
            x0 = p[i, 0] - p[j, 0]
            x1 = p[i, 1] - p[j, 1]
            x2 = p[i, 2] - p[j, 2]
            g2 += _surface_push(F, i, x0, x1, x2, r_agent, k_rep, d_max, d_floor, d_goal, improved)
        _goal_push(F, i, g2, k_rep, d_goal, tg0, tg1, tg2, improved)
    return F


# ---- the agents' pairs from a Verlet list kept between steps ---------------------------------

#: m: the skin of :class:`RepulsionCells`' Verlet list. The list holds the pairs within
#: d_max + 2 R_S + skin and stays exact while no agent has moved more than skin / 2 against
#: the agents' mean shift since it was built; on a 1 m grid the pairs at 1 m and sqrt(2) m
#: are in reach (1.5 m), the next at 2 m are not, so a skin below 0.5 m adds no pair.
VERLET_SKIN = 0.3


@njit(cache=True)
def verlet_build(p, cutoff, skin):
    """The pairs i < j with ||p_i - p_j|| <= cutoff + skin (and a hair), through a
    :func:`dense_grid` of cubes 1.001 (cutoff + skin) wide: forward lists (ok, ptr (n + 1,),
    partner (E,) ascending per agent). ok is False (and the lists empty) where the dense
    grid refuses (a bounding box too large for one, a non-finite coordinate)."""
    n = p.shape[0]
    reach = cutoff + skin
    cells, order, starts, dims = dense_grid(p, max(1.001 * reach, 1e-9))
    ptr = np.zeros(n + 1, dtype=np.int64)
    if dims[0] == 0:
        return False, ptr, np.zeros(0, dtype=np.int64)
    lim2 = (reach * (1.0 + 1e-9) + 1e-300) ** 2
    cap = 16 * n + 16
    partner = np.empty(cap, dtype=np.int64)
    near = np.empty(n, dtype=np.int64)
    E = 0
    for i in range(n):
        ptr[i] = E
        m = _forward_candidates(i, cells, order, starts, dims, p, lim2, near)
        _sort_short(near, m)
        if E + m > cap:
            cap = 2 * (E + m)
            partner = np.concatenate((partner[:E], np.empty(cap - E, dtype=np.int64)))
        for a in range(m):
            partner[E] = near[a]
            E += 1
    ptr[n] = E
    return True, ptr, partner[:E].copy()


@njit(cache=True)
def verlet_holds(p, p_built, skin):
    """Does a Verlet list built at ``p_built`` with ``skin`` still hold every pair within its
    cut-off at ``p``? With c the agents' mean displacement and delta_i = ||p_i - p_built,i - c||,
    a pair's distance changed by at most delta_i + delta_j since the build
    (x_ij - x_ij,built = (dp_i - c) - (dp_j - c)), so 2 max_i delta_i <= skin (with a hair
    against rounding) keeps it. False for a different n or a non-finite p."""
    n = p.shape[0]
    if p_built.shape[0] != n or n == 0:
        return False
    c0 = c1 = c2 = 0.0
    for i in range(n):
        c0 += p[i, 0] - p_built[i, 0]
        c1 += p[i, 1] - p_built[i, 1]
        c2 += p[i, 2] - p_built[i, 2]
    c0 /= n
    c1 /= n
    c2 /= n
    worst = 0.0
    for i in range(n):
        x0 = p[i, 0] - p_built[i, 0] - c0
        x1 = p[i, 1] - p_built[i, 1] - c1
        x2 = p[i, 2] - p_built[i, 2] - c2
        worst = max(worst, x0 * x0 + x1 * x1 + x2 * x2)
    if not math.isfinite(worst) or not math.isfinite(c0 + c1 + c2):
        return False
    return 2.0 * math.sqrt(worst) * (1.0 + 1e-6) + 1e-9 <= skin


@njit(cache=True)
def finite_columns(radii):
    """Per row of the (n, K) radius table, its columns that are not -inf (left out), ascending:
    (ptr (n + 1,), col (E,))."""
    n, K = radii.shape
    ptr = np.zeros(n + 1, dtype=np.int64)
    col = np.empty(n * K, dtype=np.int64)
    E = 0
    for i in range(n):
        ptr[i] = E
        for k in range(K):
            if radii[i, k] != -np.inf:
                col[E] = k
                E += 1
    ptr[n] = E
    return ptr, col[:E].copy()


@njit(cache=True)
def sphere_repulsion_verlet(p, goals, centers, radii, col_ptr, col_idx, vptr, vpart, rptr, rown, rent, r_agent, k_rep,
                            d_max, improved, d_floor):
    """:func:`sphere_repulsion_cells` (the agents' part on, ``r_agent`` >= -d_max) with the
    agents' candidate pairs from a Verlet list (:func:`verlet_build`, still holding by
    :func:`verlet_holds`) and each row's columns from :func:`finite_columns`: the same
    terms in the same order, so the same field to the bit. (rptr, rown, rent) are the
    candidates' reverse lists (:func:`_reverse_lists` of the Verlet list, built with it):
    each candidate is tested once, with :func:`_forward_pairs`' tests and numbers, and agent i walks
    its candidates below it in that list's (ascending) order and those above in the
    Verlet list's, skipping those out of reach, which is the order of the reverse and
    forward lists of the pairs within reach. Returns (n, 3), m/s."""
    n = p.shape[0]
    F = np.zeros((n, 3))
    E_max = vpart.shape[0]
    q = np.empty((E_max, 3))
    near = np.zeros(E_max, dtype=np.bool_)
    inv_dmax = 1.0 / d_max
    lim2 = _cutoff_sq(d_max + r_agent)
    for i in range(n):
        for t in range(vptr[i], vptr[i + 1]):
            j = vpart[t]
            x0 = p[i, 0] - p[j, 0]
            x1 = p[i, 1] - p[j, 1]
            x2 = p[i, 2] - p[j, 2]
            r2 = x0 * x0 + x1 * x1 + x2 * x2
            if not r2 <= lim2:
                continue
            dist = math.sqrt(r2)
            if dist - r_agent <= d_max:
                near[t] = True
                _pair_numbers(q, t, dist, r_agent, d_floor, inv_dmax)
    for i in range(n):
        tg0 = goals[i, 0] - p[i, 0]
        tg1 = goals[i, 1] - p[i, 1]
        tg2 = goals[i, 2] - p[i, 2]
        d_goal = math.sqrt(tg0 * tg0 + tg1 * tg1 + tg2 * tg2)
        g2 = 0.0
        for t in range(col_ptr[i], col_ptr[i + 1]):
            kk = col_idx[t]
            x0 = p[i, 0] - centers[kk, 0]
            x1 = p[i, 1] - centers[kk, 1]
            x2 = p[i, 2] - centers[kk, 2]
            g2 += _surface_push(F, i, x0, x1, x2, radii[i, kk], k_rep, d_max, d_floor, d_goal, improved)
        for w in range(rptr[i], rptr[i + 1]):
            t = rent[w]
            if near[t]:
                g2 += _pair_push(F, i, rown[w], q[t, 0], q[t, 1], q[t, 2], p, k_rep, d_goal, improved)
        for t in range(vptr[i], vptr[i + 1]):
            if near[t]:
                g2 += _pair_push(F, i, vpart[t], q[t, 0], q[t, 1], q[t, 2], p, k_rep, d_goal, improved)
        _goal_push(F, i, g2, k_rep, d_goal, tg0, tg1, tg2, improved)
    return F


class RepulsionCells:
    """:func:`sphere_repulsion_cells` as a callable that keeps the agents' pairs between calls.

    A planner calls it every step with slowly moving agents; rebuilding the grid and testing
    ~19 candidates per agent each step was most of the repulsion's cost at n = 1000. Here
    the pairs within d_max + r_agent + ``skin`` are listed once (:func:`verlet_build`) and
    reused while :func:`verlet_holds`; each call tests only the listed candidates, with
    the dense kernel's own tests, and sums in its order: the same field to the bit (also
    tested against it). Where the list cannot be built (no agent part, a bounding box too
    large for a dense grid, a non-finite coordinate) a call is :func:`sphere_repulsion_cells`
    itself. ``radii`` is read once per array object: pass a new array, not the same one
    changed in place. ``builds`` counts the lists built.
    """

    def __init__(self, skin: float = VERLET_SKIN) -> None:
        self.skin = float(skin)
        self.builds = 0
        self._key: tuple | None = None
        self._p_built = np.zeros((0, 3))
        self._vptr = np.zeros(1, dtype=np.int64)
        self._vpart = np.zeros(0, dtype=np.int64)
        self._vrev = (np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
        self._radii: np.ndarray | None = None
        self._cols = (np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))

    def __call__(self, p, goals, centers, radii, r_agent, k_rep, d_max, improved, d_floor):
        """The repulsion, (n, 3) m/s; the arguments of :func:`sphere_repulsion_cells`."""
        n = p.shape[0]
        cutoff = d_max + r_agent
        if not (n > 1 and cutoff >= 0.0 and math.isfinite(cutoff)):
            return sphere_repulsion_cells(p, goals, centers, radii, r_agent, k_rep, d_max, improved, d_floor)
        key = (n, float(r_agent), float(d_max))
        if key != self._key or not verlet_holds(p, self._p_built, self.skin):
            ok, vptr, vpart = verlet_build(p, cutoff, self.skin)
            if not ok:
                self._key = None
                return sphere_repulsion_cells(p, goals, centers, radii, r_agent, k_rep, d_max, improved, d_floor)
            self._key, self._p_built, self._vptr, self._vpart = key, np.array(p, dtype=float), vptr, vpart
            self._vrev = _reverse_lists(vptr, vpart, n)
            self.builds += 1
        if radii is not self._radii:
            self._cols = finite_columns(radii)
            self._radii = radii
        return sphere_repulsion_verlet(p, goals, centers, radii, *self._cols, self._vptr, self._vpart, *self._vrev,
                                       r_agent, k_rep, d_max, improved, d_floor)


@njit(cache=True)
def bounding_pairs(p, centers, radii, vertical, d_max):
    """(agent, column) pairs, row-major, whose lower bound of d_obs is within ``d_max``.

    The bound is ||p_i - centers[k]|| - radii[k] (a bounding sphere, radius + R_S), or for a
    ``vertical[k]`` column (a vertical cylinder: ``centers`` its axis point, ``radii`` its
    radius + R_S) the horizontal distance to the axis less radii[k], which the signed
    distance never undercuts and which, unlike a tall cylinder's bounding sphere, is
    tight. A hair is added to ``d_max``, so the set holds every entry the exact table
    has within d_max. p (n, 3), centers (K, 3), radii (K,). Returns (ii, kk) int64.
    """
    n = p.shape[0]
    K = centers.shape[0]
    bound = d_max + 1e-9 * (1.0 + abs(d_max))
    # A column passes only if |x_i - x_k| <= bound + radii[k] (the distance is at least
    # the x gap): with the columns sorted by centre x, agent i tests only those within
    # bound + max radius of its x (a window a little wider, against rounding), with the
    # exact test below. Columns and agents with a huge or non-finite coordinate test everything.
    finite_cols = np.zeros(K, dtype=np.bool_)
    r_max = 0.0
    for k in range(K):
        # |coordinates| < 1e150: no square overflows to inf (which the exact test keeps)
        finite_cols[k] = (abs(centers[k, 0]) < 1e150 and abs(centers[k, 1]) < 1e150 and abs(centers[k, 2]) < 1e150
                          and abs(radii[k]) < 1e150)
        if finite_cols[k]:
            r_max = max(r_max, radii[k])
    cols = np.flatnonzero(finite_cols)
    others = np.flatnonzero(~finite_cols)
    xs_order = cols[np.argsort(centers[cols, 0], kind="mergesort")]
    xs = centers[xs_order, 0].copy()
    half = (bound + r_max) * (1.0 + 1e-6) + 1e-6
    windowed = math.isfinite(half)
    cand = np.empty(K, dtype=np.int64)
    ii = np.empty(16, dtype=np.int64)
    kk = np.empty(16, dtype=np.int64)
    m = 0
    for i in range(n):
        c = 0
        if windowed and abs(p[i, 0]) < 1e150 and abs(p[i, 1]) < 1e150 and abs(p[i, 2]) < 1e150:
            a = np.searchsorted(xs, p[i, 0] - half, side="left")
            b = np.searchsorted(xs, p[i, 0] + half, side="right")
            for q in range(a, b):
                cand[c] = xs_order[q]
                c += 1
            for q in range(others.shape[0]):
                cand[c] = others[q]
                c += 1
            _sort_short(cand, c)
        else:
            for k in range(K):
                cand[k] = k
            c = K
        for q in range(c):
            k = cand[q]
            x0 = p[i, 0] - centers[k, 0]
            x1 = p[i, 1] - centers[k, 1]
            x2 = 0.0 if vertical[k] else p[i, 2] - centers[k, 2]
            lower = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) - radii[k]
            if lower <= bound or not math.isfinite(lower):
                if m == ii.shape[0]:
                    ii = np.concatenate((ii, np.empty(m, dtype=np.int64)))
                    kk = np.concatenate((kk, np.empty(m, dtype=np.int64)))
                ii[m] = i
                kk[m] = k
                m += 1
    return ii[:m].copy(), kk[:m].copy()


@njit(cache=True)
def obstacle_braking(v, h, nrm, scale, order, reach, share, margin, dt):
    """(A4) of planners/paper.py: the closing speed of each v_i (n, 3) on obstacle k beyond the
    braking curve removed along the normal, obstacle by obstacle in ``order``, in place.

    h (n, K) the clearances, nrm (n, K, 3) the outward normals, scale (K, n) the rows
    |n_ik| . a_max (computed by the caller with NumPy's matmul, whose BLAS rounding a loop
    here would not reproduce), ``order`` the obstacles by their least clearance over the
    agents; the loop stops at the first obstacle with no agent within ``reach``. For each
    agent, in the operations and order of the NumPy definition
    (``PaperPlanner._obstacle_braking_numpy``): a = share scale, c = braking_speed(h - margin, a, dt),
    closing = -(v . n) (summed as NumPy's einsum sums three terms: (x0 + x2) + x1, from +0), and
    v += max(closing - c, 0) n where h <= reach (0 n elsewhere, as NumPy adds it).
    """
    n = v.shape[0]
    for q in range(order.shape[0]):
        k = order[q]
        anyone = False
        for i in range(n):
            if h[i, k] <= reach:
                anyone = True
                break
        if not anyone:
            break
        for i in range(n):
            n0 = nrm[i, k, 0]
            n1 = nrm[i, k, 1]
            n2 = nrm[i, k, 2]
            a = share * scale[k, i]
            kk = 1.5 * a * dt
            x = h[i, k] - margin
            hp = x if (x >= 0.0 or x != x) else 0.0
            c = -kk + math.sqrt(kk * kk + 2.0 * a * hp)
            closing = -(((v[i, 0] * n0 + v[i, 2] * n2) + v[i, 1] * n1) + 0.0)
            excess = 0.0
            if h[i, k] <= reach:
                d = closing - c
                excess = d if (d >= 0.0 or d != d) else 0.0
            v[i, 0] = v[i, 0] + excess * n0
            v[i, 1] = v[i, 1] + excess * n1
            v[i, 2] = v[i, 2] + excess * n2
    return v


# ---- exact surfaces (safeform.world.shape_kernels' closed forms) -------------------------------

@njit(cache=True)
def braking_table(p, centers, inflated, exact, kind, origin, rot, half, R_S, reach):
    """(A4)'s table of planners/paper.py, bit for bit: for agents p (n, 3) and obstacles with
    bounding spheres ``centers`` (K, 3), ``inflated`` (K,) = radius + R_S, the clearance
    h (n, K) = ||p_i - c_k|| - inflated_k and the normal (p_i - c_k) / max(||.||, 1e-12)
    (n, K, 3); where ``exact[k]`` (a box or a vertical cylinder) and h <= ``reach``, the
    exact surface's signed distance - R_S and its outward normal (safeform.world.shape_kernels).
    The norm sums as NumPy's einsum does ((d0^2 + d2^2) + d1^2)."""
    n = p.shape[0]
    K = centers.shape[0]
    h = np.empty((n, K))
    nrm = np.empty((n, K, 3))
    one = np.empty((1, 7))
    for i in range(n):
        for k in range(K):
            d0 = p[i, 0] - centers[k, 0]
            d1 = p[i, 1] - centers[k, 1]
            d2 = p[i, 2] - centers[k, 2]
            dist = math.sqrt((d0 * d0 + d2 * d2) + d1 * d1)
            hk = dist - inflated[k]
            if exact[k] and hk <= reach:
                if kind[k] == CYLINDER:
                    cylinder_surface(p[i], origin[k], half[k, 0], half[k, 2], one, 0)
                else:
                    box_surface(p[i], origin[k], rot[k], half[k], one, 0)
                h[i, k] = one[0, 0] - R_S
                nrm[i, k, 0] = one[0, 1]
                nrm[i, k, 1] = one[0, 2]
                nrm[i, k, 2] = one[0, 3]
            else:
                s = np_max(dist, 1e-12)
                h[i, k] = hk
                nrm[i, k, 0] = d0 / s
                nrm[i, k, 1] = d1 / s
                nrm[i, k, 2] = d2 / s
    return h, nrm


@njit(cache=True)
def exact_table(p, ii, jj, ns, kind, origin, rot, half, R_S):
    """The table of PaperPlanner._exact_repulsion, compiled: for the (agent, column) pairs
    ``ii``, ``jj`` of :func:`bounding_pairs` (row-major: ii non-decreasing), the agents with an
    entry ``near`` (np.unique(ii)), d_obs (len(near), len(ns)) = the exact surface's signed
    distance - R_S (+inf elsewhere) and the outward normals n1 (len(near), len(ns), 3)
    (zero elsewhere). ``ns`` the non-sphere obstacles, boxes and vertical cylinders only."""
    m = ii.shape[0]
    count = 0
    for e in range(m):
        if e == 0 or ii[e] != ii[e - 1]:
            count += 1
    near = np.empty(count, dtype=np.int64)
    d_obs = np.full((count, ns.shape[0]), np.inf)
    n1 = np.zeros((count, ns.shape[0], 3))
    one = np.empty((1, 7))
    r = -1
    for e in range(m):
        if e == 0 or ii[e] != ii[e - 1]:
            r += 1
            near[r] = ii[e]
        k = ns[jj[e]]
        if kind[k] == CYLINDER:
            cylinder_surface(p[ii[e]], origin[k], half[k, 0], half[k, 2], one, 0)
        else:
            box_surface(p[ii[e]], origin[k], rot[k], half[k], one, 0)
        d_obs[r, jj[e]] = one[0, 0] - R_S
        n1[r, jj[e], 0] = one[0, 1]
        n1[r, jj[e], 1] = one[0, 2]
        n1[r, jj[e], 2] = one[0, 3]
    return near, d_obs, n1


@njit(cache=True)
def _norm_rows3(a0, a1, a2):
    """np.linalg.norm of one row of three along axis 1: sqrt((a0^2 + a1^2) + a2^2), in that order."""
    return math.sqrt((a0 * a0 + a1 * a1) + a2 * a2)


@njit(cache=True)
def slide(p, F, origin, step, towards):
    """(A12) of planners/paper.py, PaperPlanner._slide_reference's doubles: |F_i| times the
    route's direction d_i at the grid node nearest to p_i (zero outside the grid) with its
    component along b_i = F_i / max(|F_i|, 1e-12) removed and normalised, where that
    remainder is longer than 1e-6; else zero. p, F (n, 3); the grid's ``origin`` (3,),
    ``step`` and ``towards`` (Nx, Ny, Nz, 3). Norms sum as np.linalg.norm does, (x0^2 + x1^2)
    + x2^2; d . b as NumPy's einsum, (t0 + t2) + t1 from +0."""
    n = p.shape[0]
    out = np.empty((n, 3))
    Nx, Ny, Nz = towards.shape[0], towards.shape[1], towards.shape[2]
    for i in range(n):
        m = _norm_rows3(F[i, 0], F[i, 1], F[i, 2])
        s = np_max(m, 1e-12)
        b0 = F[i, 0] / s
        b1 = F[i, 1] / s
        b2 = F[i, 2] / s
        gi = np.int64(np.rint((p[i, 0] - origin[0]) / step))
        gj = np.int64(np.rint((p[i, 1] - origin[1]) / step))
        gk = np.int64(np.rint((p[i, 2] - origin[2]) / step))
        d0 = d1 = d2 = 0.0
        if 0 <= gi < Nx and 0 <= gj < Ny and 0 <= gk < Nz:
            d0 = towards[gi, gj, gk, 0]
            d1 = towards[gi, gj, gk, 1]
            d2 = towards[gi, gj, gk, 2]
        dot = ((d0 * b0 + d2 * b2) + d1 * b1) + 0.0
        s0 = d0 - dot * b0
        s1 = d1 - dot * b1
        s2 = d2 - dot * b2
        ns = _norm_rows3(s0, s1, s2)
        if ns > 1e-6:
            q = np_max(ns, 1e-12)
            out[i, 0] = m * s0 / q
            out[i, 1] = m * s1 / q
            out[i, 2] = m * s2 / q
        else:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 0.0
    return out
