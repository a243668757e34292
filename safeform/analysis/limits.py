"""The one per-sample limit checker: every hard limit of a scenario at every recorded row.

``check_limits(traj, scenario)`` evaluates, at each recorded sample (row k, agent i):

* velocity box: |v[k, i, c]| <= v_max[c] per axis, and the speed ||v|| <= ||v_max||;
* acceleration box: |v[k] - v_before[k]| / dt_row <= a_max[c] per axis (from rest before
  row 0; dt_row = dt * record_every, the time between rows);
* obstacle clearance on the exact shape (``ObstacleSet``): margin = distance from the QUAV
  centre to the obstacle surface - R_S (negative inside the inflated obstacle). A sphere
  is measured in closed form from its centre, the other shapes by the exact signed
  surface distance;
* pair separation: ||p_i - p_j|| >= 2 R_S for every pair;
* communication range: ||p_i - p_j|| <= R_C for the scenario's range pairs
  (``Scenario.range_pair_mask``: all pairs, or the communication edges).

A sample violates a limit when it is beyond it by more than ``REL_TOL`` of the limit (a
value at its limit within floating-point noise is not a violation). The summary
(:func:`safeform.analysis.metrics.summarize`), the figures, the playback and the audit's
per-sample pass all read this one result; the audit adds its own between-sample (swept)
and python-fcl checks as an independent second line.

Memory and time: nothing here is (T, n, K) or (T, n, n). The rows are streamed in chunks
of ``chunk_rows``; obstacles are pruned by a KD-tree on their enclosing spheres (a point
is at least ||p - c_k|| - r_k from obstacle k), pairs by the axis-aligned boxes the agents
sweep over a chunk (a pair is looked at only where it can be an agent's nearest or
farthest neighbour, or break a limit). What is kept is O(T n) per-agent series (the
nearest obstacle, the nearest and farthest other agent), O(T K) per-obstacle flags, and
the violating samples as sparse lists. ``limits_of`` computes the result once per
trajectory and scenario and keeps it on the trajectory, so that a plan's summary,
figures and playback share one pass.

Units: SI (m, s, m/s, m/s^2). Shapes: T rows, n agents, K obstacles, E range pairs.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from safeform.world.geometry import SPHERE, ObstacleSet
from safeform.world.scenario import Scenario
from safeform.sim.trajectory import Trajectory

#: Relative tolerance on comparisons with a limit: exactly-at-limit is not a violation.
REL_TOL = 1e-9
#: Rows per chunk of the streamed pass (bounded further so a chunk holds <= CHUNK_POINTS points).
CHUNK_ROWS = 32
#: Motion (m) of the fastest agent over a chunk, which sets the rows per chunk.
CHUNK_MOTION = 0.5
#: Most sample points (rows x agents) or pair distances held at once in a chunk.
CHUNK_POINTS = 1 << 18
#: Nearest enclosing spheres looked at first for each sample point.
_FIRST_NEIGHBOURS = 8
#: Slack added to broad-phase radii (m), far above rounding, far below any limit.
_PAD = 1e-9


@dataclass
class Violations:
    """Violating samples of one limit class, one entry per (row, entity): ``rows`` (V,)
    int, ``a`` (V,) int (agent), ``b`` (V,) int (the other agent, the obstacle, or the axis),
    ``value`` (V,) the measured quantity (m, m/s, m/s^2), ``margin`` (V,) < 0."""

    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    a: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    b: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    value: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.rows)

    @classmethod
    def concat(cls, parts: list["Violations"]) -> "Violations":
        """One list from several (in order)."""
        parts = [x for x in parts if len(x)]
        if not parts:
            return cls()
        return cls(*(np.concatenate([getattr(x, f) for x in parts]) for f in ("rows", "a", "b", "value", "margin")))

    @property
    def first_row(self) -> int | None:
        """The earliest violating row, or None."""
        return int(self.rows.min()) if len(self) else None

    def worst(self) -> int | None:
        """Index of the entry with the smallest margin (earliest row on ties), or None."""
        if not len(self):
            return None
        return int(np.lexsort((self.rows, self.margin))[0])


@dataclass
class Limits:
    """Every hard limit of a scenario checked at every recorded row of a trajectory.

    Attributes (T rows, n agents, K obstacles, E range pairs):
        T, n, K: sizes. dt_row: time between rows, s.
        v_max (3,) m/s, a_max (3,) m/s^2, speed_max = ||v_max|| m/s, R_S, R_C m.
        v_bad: (T, n, 3) |v_c| > v_max_c. speed: (T, n) ||v||, m/s. speed_bad: (T, n).
        a_bad: (T, n, 3) |dv_c| / dt_row > a_max_c.
        peak_axis_speed, peak_speed (m/s), peak_axis_acceleration (m/s^2): maxima over the run.
        velocity, acceleration: :class:`Violations` (b = axis), speed: (b = -1).
        obstacle_R: (K,) the limit of the obstacle distance in its stated form: R_O + R_S
            for a sphere (distance to the centre), R_S for the other shapes (distance to
            the surface).
        obstacle_margin: (T, n) clearance to the nearest obstacle (distance to the surface
            - R_S), m; +inf without obstacles. obstacle_nearest: (T, n) its index (-1 none).
        obstacle_dist: (T, n) the distance to that obstacle in its stated form
            (obstacle_margin + obstacle_R[nearest]), m.
        obstacle_bad: (T, n) the agent's safety sphere touches an obstacle.
        obstacle_rows_bad: (T, K) some agent touches obstacle k at row k.
        obstacle_worst: (K,) each obstacle's smallest clearance over agents and rows, m;
            obstacle_worst_row, obstacle_worst_agent: (K,) where it happens.
        min_sphere_centre_distance: smallest QUAV-centre to sphere-obstacle-centre distance,
            m (None without sphere obstacles).
        obstacles: :class:`Violations` (b = obstacle index, value = distance to the surface).
        pair_nn: (T, n) distance to the nearest other agent, m (+inf for a single agent);
            pair_nn_with: (T, n) that agent (-1 none).
        pair_far: (T, n) distance to the farthest other agent, m (0 for a single agent);
            pair_far_with: (T, n).
        close_bad: (T, n) the agent is closer than 2 R_S to another; close: :class:`Violations`
            (a < b the pair, value = distance).
        range_pairs: (E, 2) the pairs that must stay within R_C (i < j).
        range_max: (T,) the largest distance of a range pair at each row, m (0 if E = 0).
        range_far: (T, n) distance to the agent's farthest range partner, m (-inf if it
            has none); range_far_with: (T, n) that partner (-1 none).
        range_bad: (T, n) the agent is beyond R_C from a range partner; range:
            :class:`Violations` (a < b the pair, value = distance).
        agent_bad: (T, n) the agent breaks the velocity box, the speed, an obstacle, the
            separation or the range at that row (what the figures and the playback draw
            red; the acceleration is checked and reported, it has no figure).
        nonfinite: (T, n) the sample's position or velocity is NaN or infinite (a
            diverged run): it counts as breaking every limit, its distances are NaN and
            so are the run's extremes.
    """

    T: int
    n: int
    K: int
    dt_row: float
    v_max: np.ndarray
    a_max: np.ndarray
    speed_max: float
    R_S: float
    R_C: float
    v_bad: np.ndarray
    speed: np.ndarray
    speed_bad: np.ndarray
    a_bad: np.ndarray
    peak_axis_speed: float
    peak_speed: float
    peak_axis_acceleration: float
    velocity: Violations
    speed_violations: Violations
    acceleration: Violations
    obstacle_R: np.ndarray
    obstacle_margin: np.ndarray
    obstacle_nearest: np.ndarray
    obstacle_dist: np.ndarray
    obstacle_bad: np.ndarray
    obstacle_rows_bad: np.ndarray
    obstacle_worst: np.ndarray
    obstacle_worst_row: np.ndarray
    obstacle_worst_agent: np.ndarray
    min_sphere_centre_distance: float | None
    obstacles: Violations
    pair_nn: np.ndarray
    pair_nn_with: np.ndarray
    pair_far: np.ndarray
    pair_far_with: np.ndarray
    close_bad: np.ndarray
    close: Violations
    range_pairs: np.ndarray
    range_max: np.ndarray
    range_far: np.ndarray
    range_far_with: np.ndarray
    range_bad: np.ndarray
    range: Violations
    agent_bad: np.ndarray
    nonfinite: np.ndarray

    @property
    def min_obstacle_clearance(self) -> float | None:
        """Smallest clearance (surface distance - R_S) over rows, agents and obstacles, m."""
        return float(self.obstacle_margin.min()) if self.K and self.T else None

    @property
    def min_pair_distance(self) -> float | None:
        """Smallest distance between two agents over the run, m (None for one agent)."""
        return float(self.pair_nn.min()) if self.n > 1 and self.T else None

    @property
    def max_pair_distance(self) -> float | None:
        """Largest distance between two agents over the run, m (None for one agent)."""
        return float(self.pair_far.max()) if self.n > 1 and self.T else None

    @property
    def passed(self) -> bool:
        """No sample breaks a hard limit."""
        return not self.nonfinite.any() and not any(len(x) for x in (
            self.velocity, self.speed_violations, self.acceleration, self.obstacles, self.close, self.range))

    def pair_flags(self, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, P) flags of the pairs ``pairs`` (P, 2), i < j: too close, out of range."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        out = []
        for v in (self.close, self.range):
            flag = np.zeros((self.T, len(pairs)), dtype=bool)
            if len(v) and len(pairs):
                key = pairs[:, 0] * self.n + pairs[:, 1]
                order = np.argsort(key)
                vk = v.a * self.n + v.b
                pos = np.searchsorted(key[order], vk)
                pos = np.minimum(pos, len(key) - 1)
                hit = key[order][pos] == vk
                flag[v.rows[hit], order[pos[hit]]] = True
            out.append(flag)
        return out[0], out[1]

    def violating_pairs(self) -> np.ndarray:
        """(Q, 2) the pairs (i < j) that break the separation or the range at some row."""
        a = np.concatenate([self.close.a, self.range.a])
        b = np.concatenate([self.close.b, self.range.b])
        if not len(a):
            return np.zeros((0, 2), dtype=np.int64)
        return np.unique(np.column_stack([a, b]), axis=0)


# ---- helpers shared with the consumers ---------------------------------------------------


def obstacle_margins(obstacles: ObstacleSet, points: np.ndarray, ks: np.ndarray, R_S: float) -> np.ndarray:
    """Clearance (distance to the surface - R_S) of points (m, 3) to obstacles ks (m,), m.

    Spheres in closed form from the centre (||p - c|| - R_O - R_S), the other shapes by
    the exact signed surface distance (negative inside).
    """
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    ks = np.asarray(ks, dtype=np.int64).reshape(-1)
    out = np.empty(len(X))
    if not len(X):
        return out
    sph = obstacles.kind[ks] == SPHERE
    if sph.any():
        c = obstacles.centers[ks[sph]]
        out[sph] = np.linalg.norm(X[sph] - c, axis=1) - obstacles.radii[ks[sph]] - R_S
    if not sph.all():
        rest = ~sph
        out[rest] = obstacles.signed_distance(X[rest], ks[rest]) - R_S
    return out


def obstacle_limit(obstacles: ObstacleSet, R_S: float) -> np.ndarray:
    """(K,) the limit of the stated obstacle distance: R_O + R_S (sphere), R_S (others), m."""
    return np.where(obstacles.kind == SPHERE, obstacles.radii + R_S, R_S) if len(obstacles) else np.zeros(0)


def pair_distance_series(p: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(T, P) distances ||p_i - p_j|| of the pairs (P, 2) at every row, m (for a few pairs)."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return np.linalg.norm(p[:, pairs[:, 0]] - p[:, pairs[:, 1]], axis=2)


def obstacle_distance_series(p: np.ndarray, obstacles: ObstacleSet, agents: np.ndarray, ks: np.ndarray,
                             R_S: float) -> np.ndarray:
    """(T, M) stated distances (centre for a sphere, surface otherwise) of agent agents[m]
    to obstacle ks[m] at every row, m (for a few curves)."""
    T = p.shape[0]
    agents = np.asarray(agents, dtype=np.int64)
    ks = np.asarray(ks, dtype=np.int64)
    out = np.empty((T, len(ks)))
    R = obstacle_limit(obstacles, R_S)
    for m, (i, k) in enumerate(zip(agents, ks)):
        out[:, m] = obstacle_margins(obstacles, p[:, i], np.full(T, k), R_S) + R[k]
    return out


def _flatten(lists, n_lists: int) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate KD-tree ball lists: (item indices, list indices)."""
    lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=n_lists)
    if lens.sum() == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    items = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists if len(x)])
    return items, np.repeat(np.arange(n_lists), lens)


# ---- the passes ----------------------------------------------------------------------------


def _axis_pass(X: np.ndarray, lim: np.ndarray) -> tuple[np.ndarray, Violations]:
    """|X[k, i, c]| <= lim[c] over a chunk (R, n, 3): flags (R, n, 3) and the violations
    (rows relative to the chunk)."""
    A = np.abs(X)
    bad = A > lim * (1.0 + REL_TOL)
    r, i, c = np.nonzero(bad)
    return bad, Violations(r, i, c, A[r, i, c], lim[c] - A[r, i, c])


def obstacle_boxes(obs: ObstacleSet) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding boxes of the obstacles: lower and upper corners (K, 3), m."""
    cached = obs.__dict__.get("_limits_aabb")
    if cached is not None:
        return cached
    lo = np.empty((len(obs), 3))
    hi = np.empty((len(obs), 3))
    for k, sh in enumerate(obs.shapes):
        if sh.vertices is not None:
            lo[k], hi[k] = sh.vertices.min(axis=0), sh.vertices.max(axis=0)
        else:  # sphere, box (turned), cylinder: centre -/+ |R| half
            ext = np.abs(sh.rotation) @ sh.half
            lo[k], hi[k] = sh.center - ext, sh.center + ext
    obs.__dict__["_limits_aabb"] = (lo, hi)
    return lo, hi


def _lower_bound(obs: ObstacleSet, X: np.ndarray, ks: np.ndarray, R_S: float, d_centre: np.ndarray | None = None):
    """A lower bound (m,) of the clearance of points X (m, 3) to obstacles ks (m,): the
    larger of the enclosing sphere's and the bounding box's distance, minus R_S, m."""
    lo, hi = obstacle_boxes(obs)
    g = np.maximum(0.0, np.maximum(lo[ks] - X, X - hi[ks]))
    box = np.sqrt(np.einsum("mc,mc->m", g, g))
    if d_centre is None:
        d_centre = np.linalg.norm(X - obs.centers[ks], axis=1)
    return np.maximum(box, d_centre - obs.radii[ks]) - R_S


def _nearest_obstacle(obs: ObstacleSet, X: np.ndarray, R_S: float) -> tuple[np.ndarray, np.ndarray]:
    """Clearance to the nearest obstacle of each point X (m, 3) and its index, exact.

    The few nearest enclosing-sphere centres (KD-tree) first, measured in the order of
    their lower bound and only where that bound can beat the best so far; then every
    obstacle whose enclosing sphere is within reach of the best (a bounded KD-tree query,
    pruned by the bounding boxes), so the answer is exact.
    """
    K = len(obs)
    m = len(X)
    k0 = min(K, 4)
    tree = obs._tree  # the KD-tree on the enclosing spheres' centres (K > 0 here)
    assert tree is not None
    d, idx = tree.query(X, k=k0)
    d = np.asarray(d, dtype=float).reshape(m, k0)
    idx = np.asarray(idx, dtype=np.int64).reshape(m, k0)
    lbs = _lower_bound(obs, np.repeat(X, k0, axis=0), idx.ravel(), R_S, d.ravel()).reshape(m, k0)
    order = np.argsort(lbs, axis=1)
    rows = np.arange(m)
    best = np.full(m, np.inf)
    bk = np.full(m, -1, dtype=np.int64)
    for c in range(k0):
        col = order[:, c]
        ks = idx[rows, col]
        todo = np.flatnonzero(lbs[rows, col] <= best + _PAD)
        if not len(todo):
            break
        mm = obstacle_margins(obs, X[todo], ks[todo], R_S)
        b = mm < best[todo]
        best[todo[b]] = mm[b]
        bk[todo[b]] = ks[todo[b]]
    if k0 == K:
        return best, bk
    need = np.flatnonzero(d[:, -1] - obs.max_radius - R_S <= best + _PAD)
    if not len(need):
        return best, bk
    k1 = min(K, _FIRST_NEIGHBOURS * 4)
    reach = best[need] + R_S + obs.max_radius + _PAD
    d2, idx2 = tree.query(X[need], k=k1, distance_upper_bound=float(reach.max()))
    d2 = np.asarray(d2, dtype=float).reshape(len(need), k1)
    idx2 = np.asarray(idx2, dtype=np.int64).reshape(len(need), k1)
    idx2[d2 > reach[:, None]] = K  # beyond this point's own reach
    loc, col = np.nonzero(idx2[:, k0:] < K)
    col += k0
    cand_pt, cand_k, cand_d = need[loc], idx2[loc, col], d2[loc, col]
    if k1 < K:  # more enclosing spheres within reach than the bounded query returned
        full = np.flatnonzero(idx2[:, -1] < K)
        if len(full):
            lists = tree.query_ball_point(X[need[full]], reach[full])
            ks, where = _flatten(lists, len(full))
            cand_pt = np.concatenate([cand_pt, need[full[where]]])
            cand_k = np.concatenate([cand_k, ks])
            cand_d = np.concatenate([cand_d, np.linalg.norm(X[need[full[where]]] - obs.centers[ks], axis=1)])
    if len(cand_pt):
        keep = _lower_bound(obs, X[cand_pt], cand_k, R_S, cand_d) <= best[cand_pt] + _PAD
        cand_pt, cand_k = cand_pt[keep], cand_k[keep]
    if len(cand_pt):
        mm = obstacle_margins(obs, X[cand_pt], cand_k, R_S)
        order = np.lexsort((mm, cand_pt))
        first = order[np.r_[0, np.flatnonzero(np.diff(cand_pt[order])) + 1]]
        pts = cand_pt[first]
        better = mm[first] < best[pts]
        best[pts[better]] = mm[first][better]
        bk[pts[better]] = cand_k[first][better]
    return best, bk


def _box_lower_bound(obs: ObstacleSet, lo: np.ndarray, hi: np.ndarray, ai: np.ndarray, ks: np.ndarray,
                      R_S: float) -> np.ndarray:
    """Lower bound (C,) of the clearance to obstacle ks[c] of any point in the box
    [lo, hi][ai[c]]: the distance between the box and the obstacle's bounding box - R_S, m."""
    olo, ohi = obstacle_boxes(obs)
    g = np.maximum(0.0, np.maximum(olo[ks] - hi[ai], lo[ai] - ohi[ks]))
    return np.sqrt(np.einsum("cd,cd->c", g, g)) - R_S


def _obstacle_chunk(obs: ObstacleSet, Pc: np.ndarray, R_S: float):
    """Obstacle clearances of a chunk of rows Pc (R, n, 3), exact where they matter.

    Broad phase on the boxes the agents sweep over the chunk: clearance is 1-Lipschitz in
    the position, so an agent's nearest clearance over the chunk is at most its clearance
    at the first row plus its box diagonal, and likewise for each obstacle's closest agent.
    Only the (agent, obstacle) pairs whose box-to-box lower bound is within those bounds
    (or below zero) are measured, at every row of the chunk.

    Returns (candidate agents (C,), obstacles (C,), margins (R, C)).
    """
    R, n, _ = Pc.shape
    K = len(obs)
    lo, hi = Pc.min(axis=0), Pc.max(axis=0)
    centre = 0.5 * (lo + hi)
    h = 0.5 * np.linalg.norm(hi - lo, axis=1)  # (n,) half diagonals
    # per agent: its nearest obstacle at the chunk's first row bounds the chunk's nearest
    u, uk = _nearest_obstacle(obs, Pc[0], R_S)
    thr_a = np.maximum(u + 2.0 * h, 0.0) + _PAD
    assert obs._tree is not None
    lists = obs._tree.query_ball_point(centre, thr_a + R_S + h + obs.max_radius + _PAD)
    ks_a, ai_a = _flatten(lists, n)
    # per obstacle: the agent nearest to it at the first row bounds its closest approach
    from scipy.spatial import cKDTree

    tree = cKDTree(Pc[0])
    _, near = tree.query(obs.centers, k=1)
    near = np.asarray(near, dtype=np.int64).reshape(K)
    w = obstacle_margins(obs, Pc[0][near], np.arange(K), R_S)
    thr_o = np.maximum(w + 2.0 * h[near], 0.0) + _PAD
    lists = cKDTree(centre).query_ball_point(obs.centers, thr_o + R_S + obs.radii + h.max() + _PAD)
    ai_o, ks_o = _flatten(lists, K)
    ai = np.concatenate([ai_a, ai_o, np.arange(n), near])
    ks = np.concatenate([ks_a, ks_o, uk, np.arange(K)])
    key = np.unique(ai * K + ks)
    ai, ks = key // K, key % K
    lb = _box_lower_bound(obs, lo, hi, ai, ks, R_S)
    keep = (lb <= np.maximum(thr_a[ai], 0.0) + _PAD) | (lb <= thr_o[ks])
    keep[np.searchsorted(key, np.arange(n) * K + uk)] = True  # each agent keeps one obstacle
    keep[np.searchsorted(key, near * K + np.arange(K))] = True  # each obstacle keeps one agent
    ai, ks = ai[keep], ks[keep]
    M = np.empty((R, len(ai)))
    per = max(1, CHUNK_POINTS // max(R, 1))
    for c0 in range(0, len(ai), per):
        a_, k_ = ai[c0:c0 + per], ks[c0:c0 + per]
        M[:, c0:c0 + per] = obs.signed_distance_rows(Pc[:, a_], k_) - R_S
    return ai, ks, M


def _box_bounds(lo: np.ndarray, hi: np.ndarray, iu: np.ndarray, ju: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (P,) of ||p_i - p_j|| while p_i, p_j stay in their boxes."""
    gap = np.maximum(0.0, np.maximum(lo[ju] - hi[iu], lo[iu] - hi[ju]))
    span = np.maximum(np.abs(hi[ju] - lo[iu]), np.abs(hi[iu] - lo[ju]))
    return np.sqrt(np.einsum("pc,pc->p", gap, gap)), np.sqrt(np.einsum("pc,pc->p", span, span))


def _extreme_per_agent(D: np.ndarray, ic: np.ndarray, jc: np.ndarray, n: int, largest: bool,
                       one_sided: bool = False):
    """Per row and agent, the min (or max) of D (R, C) over the candidate pairs (ic, jc)
    touching the agent: values (R, n) (+inf / -inf where none) and the partner (R, n).
    ``one_sided``: only ic are agents (jc are obstacles, say).

    The columns are grouped by agent once and reduced with ``reduceat`` (no scattered
    ``ufunc.at``); on a tie the lowest partner index wins, as an argmin over a dense
    table would."""
    R = D.shape[0]
    fill = -np.inf if largest else np.inf
    val = np.full((R, n), fill)
    who = np.full((R, n), -1, dtype=np.int64)
    if not D.size:
        return val, who
    if one_sided:
        agents, partners = ic, jc
        cols = np.arange(D.shape[1])
    else:
        agents = np.concatenate([ic, jc])
        partners = np.concatenate([jc, ic])
        cols = np.concatenate([np.arange(D.shape[1])] * 2)
    order = np.argsort(agents, kind="stable")
    agents, partners, cols = agents[order], partners[order], cols[order]
    starts = np.r_[0, np.flatnonzero(np.diff(agents)) + 1]
    present = agents[starts]
    DD = D[:, cols]  # (R, C') grouped by agent
    red = np.maximum if largest else np.minimum
    ext = red.reduceat(DD, starts, axis=1)  # (R, groups)
    val[:, present] = ext
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(agents)]))
    big = np.iinfo(np.int64).max
    cand = np.where(DD == ext[:, group], partners[None, :], big)
    low = np.minimum.reduceat(cand, starts, axis=1)
    who[:, present] = np.where(low < big, low, -1)
    return val, who


def check_limits(traj: Trajectory, scenario: Scenario, obstacles: ObstacleSet | None = None,
                 chunk_rows: int = CHUNK_ROWS) -> Limits:
    """Check every recorded sample of ``traj`` against the hard limits of ``scenario``.

    Args:
        traj: the record: p, v (T, n, 3) m, m/s; dt s; record_every.
        scenario: the scenario that ran (limits, obstacles, range pairs).
        obstacles: its ObstacleSet, if already built.
        chunk_rows: rows per streamed chunk.

    Returns:
        The :class:`Limits`; see the module docstring for what is checked.
    """
    p = np.asarray(traj.p, dtype=float)
    v = np.asarray(traj.v, dtype=float)
    T, n = p.shape[:2]
    # a diverged record: its non-finite samples break every limit; the geometry runs on
    # far, finite stand-ins, and whatever they produce is replaced afterwards
    nonfinite = ~(np.isfinite(p).all(axis=2) & np.isfinite(v).all(axis=2))
    if nonfinite.any():
        stand_in = np.zeros((1, n, 3))
        stand_in[0, :, 0] = 1e12 * (1.0 + np.arange(n))
        p = np.where(nonfinite[..., None], stand_in, p)
        v = np.where(nonfinite[..., None], 0.0, v)
    lim = scenario.limits
    R_S, R_C = float(lim.R_S), float(lim.R_C)
    vmax = np.asarray(lim.v_max, dtype=float)
    amax = np.asarray(lim.a_max, dtype=float)
    smax = float(np.linalg.norm(vmax))
    dt_row = float(traj.dt) * int(getattr(traj, "record_every", 1))
    obs = obstacles if obstacles is not None else ObstacleSet.from_scenario(scenario)
    K = len(obs)
    tol_o, tol_s, tol_r = REL_TOL * R_S, REL_TOL * 2 * R_S, REL_TOL * R_C

    iu, ju = np.triu_indices(n, k=1)
    mask = np.asarray(scenario.range_pair_mask, dtype=bool) if scenario.n == n else ~np.eye(n, dtype=bool)
    rsel = np.flatnonzero(mask[iu, ju]) if len(iu) else np.zeros(0, np.int64)
    range_all = len(rsel) == len(iu)
    ri, rj = iu[rsel], ju[rsel]

    v_bad = np.zeros((T, n, 3), dtype=bool)
    a_bad = np.zeros((T, n, 3), dtype=bool)
    speed = np.empty((T, n))
    o_margin = np.full((T, n), np.inf)
    o_near = np.full((T, n), -1, dtype=np.int64)
    o_rows_bad = np.zeros((T, K), dtype=bool)
    o_worst = np.full(K, np.inf)
    o_worst_row = np.full(K, -1, dtype=np.int64)
    o_worst_agent = np.full(K, -1, dtype=np.int64)
    centre_min = np.full(K, np.inf)
    nn = np.full((T, n), np.inf)
    nn_with = np.full((T, n), -1, dtype=np.int64)
    far = np.full((T, n), 0.0 if n > 1 else 0.0)
    far_with = np.full((T, n), -1, dtype=np.int64)
    range_max = np.zeros(T)
    range_far = np.full((T, n), -np.inf)
    range_far_with = np.full((T, n), -1, dtype=np.int64)
    peak_acc = 0.0
    vl, sl, al, ol, cl, rl = [], [], [], [], [], []

    # rows per chunk: as many as keep the boxes the agents sweep small (CHUNK_MOTION at
    # the peak speed seen; the broad phases prune by those boxes), at least chunk_rows,
    # and never more than CHUNK_POINTS sample points
    peak = float(np.sqrt(np.einsum("tic,tic->ti", v, v).max())) if v.size else 0.0
    by_motion = int(CHUNK_MOTION / max(peak * dt_row, 1e-12))
    step = int(max(1, min(max(int(chunk_rows), by_motion), 4096, CHUNK_POINTS // max(n, 1))))
    for r0 in range(0, T, step):
        r1 = min(T, r0 + step)
        R = r1 - r0
        # velocity box and speed
        vc = v[r0:r1]
        bad, viol = _axis_pass(vc, vmax)
        v_bad[r0:r1] = bad
        viol.rows += r0
        vl.append(viol)
        sp = np.linalg.norm(vc, axis=2)
        speed[r0:r1] = sp
        rr, ii = np.nonzero(sp > smax * (1.0 + REL_TOL))
        sl.append(Violations(rr + r0, ii, np.full(len(rr), -1), sp[rr, ii], smax - sp[rr, ii]))
        # acceleration box: the jump from the velocity before the row (rest before row 0)
        vb = np.empty_like(vc)
        if r0 == 0:
            vb[0] = 0.0
            vb[1:] = vc[:-1]
        else:
            vb[:] = v[r0 - 1:r1 - 1]
        acc = np.abs(vc - vb) / dt_row
        peak_acc = max(peak_acc, float(acc.max()) if acc.size else 0.0)
        bad, viol = _axis_pass(acc, amax)
        a_bad[r0:r1] = bad
        viol.rows += r0
        al.append(viol)

        Pc = p[r0:r1]
        # obstacles: nearest per sample, every violated one, and each obstacle's worst
        if K:
            ai, ks, M = _obstacle_chunk(obs, Pc, R_S)
            val, who = _extreme_per_agent(M, ai, ks, n, largest=False, one_sided=True)
            o_margin[r0:r1] = val
            o_near[r0:r1] = who
            rr, cc = np.nonzero(M < -tol_o)
            if len(rr):
                ol.append(Violations(rr + r0, ai[cc], ks[cc], M[rr, cc] + R_S, M[rr, cc]))
                o_rows_bad[rr + r0, ks[cc]] = True
            # each obstacle's worst over the chunk
            j = np.argmin(M, axis=0)
            mj = M[j, np.arange(len(ai))]
            order = np.lexsort((j, mj, ks))
            first = order[np.r_[0, np.flatnonzero(np.diff(ks[order])) + 1]]
            kf = ks[first]
            b = mj[first] < o_worst[kf]
            o_worst[kf[b]] = mj[first][b]
            o_worst_row[kf[b]] = r0 + j[first][b]
            o_worst_agent[kf[b]] = ai[first][b]
        # pairs: box broad phase over the chunk's motion
        if n > 1:
            lo, hi = Pc.min(axis=0), Pc.max(axis=0)
            lb, ub = _box_bounds(lo, hi, iu, ju)
            ub_min = np.full(n, np.inf)
            np.minimum.at(ub_min, iu, ub)
            np.minimum.at(ub_min, ju, ub)
            lb_max = np.zeros(n)
            np.maximum.at(lb_max, iu, lb)
            np.maximum.at(lb_max, ju, lb)
            near_c = np.flatnonzero(lb <= np.maximum(np.maximum(ub_min[iu], ub_min[ju]), 2 * R_S) + _PAD)
            far_c = np.flatnonzero(ub >= np.minimum(lb_max[iu], lb_max[ju]) - _PAD)
            if range_all:
                far_c = np.union1d(far_c, np.flatnonzero(ub > R_C - _PAD))
            cand = np.union1d(near_c, far_c)
            for c0 in range(0, len(cand), max(1, CHUNK_POINTS // R)):
                cc = cand[c0:c0 + max(1, CHUNK_POINTS // R)]
                ic, jc = iu[cc], ju[cc]
                D = np.linalg.norm(Pc[:, ic] - Pc[:, jc], axis=2)  # (R, C)
                val, who = _extreme_per_agent(D, ic, jc, n, largest=False)
                b = val < nn[r0:r1]
                nn[r0:r1][b] = val[b]
                nn_with[r0:r1][b] = who[b]
                val, who = _extreme_per_agent(D, ic, jc, n, largest=True)
                b = val > far[r0:r1]
                far[r0:r1][b] = val[b]
                far_with[r0:r1][b] = who[b]
                rr, qq = np.nonzero(D < 2 * R_S - tol_s)
                cl.append(Violations(rr + r0, ic[qq], jc[qq], D[rr, qq], D[rr, qq] - 2 * R_S))
                if range_all:
                    range_max[r0:r1] = np.maximum(range_max[r0:r1], D.max(axis=1))
                    rr, qq = np.nonzero(D > R_C + tol_r)
                    rl.append(Violations(rr + r0, ic[qq], jc[qq], D[rr, qq], R_C - D[rr, qq]))
            if not range_all and len(rsel):
                D = np.linalg.norm(Pc[:, ri] - Pc[:, rj], axis=2)  # (R, E): E communication edges
                range_max[r0:r1] = D.max(axis=1)
                range_far[r0:r1], range_far_with[r0:r1] = _extreme_per_agent(D, ri, rj, n, largest=True)
                rr, qq = np.nonzero(D > R_C + tol_r)
                rl.append(Violations(rr + r0, ri[qq], rj[qq], D[rr, qq], R_C - D[rr, qq]))

    if K:
        sph_k = np.flatnonzero((obs.kind == SPHERE) & (o_worst_row >= 0))
        # a sphere's least centre distance is at its least clearance (measured afresh)
        centre_min[sph_k] = np.linalg.norm(p[o_worst_row[sph_k], o_worst_agent[sph_k]] - obs.centers[sph_k], axis=1)
    if range_all:
        range_far, range_far_with = far, far_with
    if nonfinite.any():
        # drop what the stand-ins produced; the samples themselves are violations
        def real(vv: Violations, pair: bool) -> Violations:
            keep = ~nonfinite[vv.rows, vv.a]
            if pair:
                keep &= ~nonfinite[vv.rows, vv.b]
            return Violations(vv.rows[keep], vv.a[keep], vv.b[keep], vv.value[keep], vv.margin[keep])

        ol = [real(Violations.concat(ol), False)]
        cl = [real(Violations.concat(cl), True)]
        rl = [real(Violations.concat(rl), True)]
        for arr in (o_margin, nn, far, speed, range_far):
            arr[nonfinite] = np.nan
        range_max[nonfinite.any(axis=1)] = np.nan
        v_bad[nonfinite] = True
        a_bad[nonfinite] = True
        peak_acc = float("nan")
    oR = obstacle_limit(obs, R_S)
    o_dist = np.where(o_near >= 0, o_margin + (oR[np.maximum(o_near, 0)] if K else 0.0), np.inf)
    obstacles_v = Violations.concat(ol)
    o_bad = np.zeros((T, n), dtype=bool)
    o_bad[obstacles_v.rows, obstacles_v.a] = True
    close_v = Violations.concat(cl)
    range_v = Violations.concat(rl)
    close_bad = np.zeros((T, n), dtype=bool)
    range_bad = np.zeros((T, n), dtype=bool)
    for flag, vv in ((close_bad, close_v), (range_bad, range_v)):
        flag[vv.rows, vv.a] = True
        flag[vv.rows, vv.b] = True
    speed_bad = (speed > smax * (1.0 + REL_TOL)) | nonfinite
    agent_bad = o_bad | v_bad.any(axis=2) | speed_bad | close_bad | range_bad | nonfinite
    o_bad |= nonfinite
    sph = obs.kind == SPHERE if K else np.zeros(0, bool)
    return Limits(
        T=T, n=n, K=K, dt_row=dt_row, v_max=vmax, a_max=amax, speed_max=smax, R_S=R_S, R_C=R_C,
        v_bad=v_bad, speed=speed, speed_bad=speed_bad, a_bad=a_bad,
        peak_axis_speed=(float(np.abs(v).max()) if not nonfinite.any() else float("nan")) if v.size else 0.0,
        peak_speed=float(speed.max()) if speed.size else 0.0,
        peak_axis_acceleration=peak_acc,
        velocity=Violations.concat(vl), speed_violations=Violations.concat(sl), acceleration=Violations.concat(al),
        obstacle_R=oR, obstacle_margin=o_margin, obstacle_nearest=o_near, obstacle_dist=o_dist,
        obstacle_bad=o_bad, obstacle_rows_bad=o_rows_bad, obstacle_worst=o_worst,
        obstacle_worst_row=o_worst_row, obstacle_worst_agent=o_worst_agent,
        min_sphere_centre_distance=float(centre_min[sph].min()) if sph.any() and T else None,
        obstacles=obstacles_v,
        pair_nn=nn, pair_nn_with=nn_with, pair_far=far, pair_far_with=far_with,
        close_bad=close_bad, close=close_v,
        range_pairs=np.column_stack([ri, rj]).astype(np.int64), range_max=range_max,
        range_far=range_far, range_far_with=range_far_with,
        range_bad=range_bad, range=range_v, agent_bad=agent_bad, nonfinite=nonfinite,
    )


def _fingerprint(traj: Trajectory) -> str:
    h = hashlib.blake2b(digest_size=16)
    for name in ("t", "p", "v"):
        a = np.ascontiguousarray(getattr(traj, name))
        h.update(str(a.shape).encode())
        h.update(a.data)
    h.update(f"{float(traj.dt)!r} {int(getattr(traj, 'record_every', 1))}".encode())
    return h.hexdigest()


def limits_of(traj: Trajectory, scenario: Scenario) -> Limits:
    """:func:`check_limits`, computed once per trajectory and scenario.

    The result is kept on the trajectory object with a digest of its t, p and v, so the
    summary, the figures and the playback of one plan share one pass; a trajectory whose
    arrays change (or another scenario) is checked afresh.
    """
    key = (id(scenario), _fingerprint(traj))
    cached = traj.__dict__.get("_limits_cache")
    if cached is not None and cached[0] == key and cached[1] is scenario:
        return cached[2]
    res = check_limits(traj, scenario)
    traj.__dict__["_limits_cache"] = (key, scenario, res)
    return res
