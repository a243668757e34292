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
import math
from dataclasses import dataclass, field

import numpy as np

from safeform.world.geometry import SPHERE, ObstacleSet
from safeform.world.scenario import Scenario
from safeform.sim.trajectory import Trajectory

#: Relative tolerance on comparisons with a limit: exactly-at-limit is not a violation.
REL_TOL = 1e-9
#: Rows per chunk of the streamed pass (bounded further so a chunk holds <= CHUNK_POINTS points).
CHUNK_ROWS = 32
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
        range_bad: (T, n) the agent is beyond R_C from a range partner; range:
            :class:`Violations` (a < b the pair, value = distance).
        agent_bad: (T, n) the agent breaks the velocity box, the speed, an obstacle, the
            separation or the range at that row (what the figures and the playback draw
            red; the acceleration is checked and reported, it has no figure).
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
    range_bad: np.ndarray
    range: Violations
    agent_bad: np.ndarray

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
        return not any(len(x) for x in (self.velocity, self.speed_violations, self.acceleration,
                                        self.obstacles, self.close, self.range))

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
        out[rest] = obstacles.surface_distance(X[rest], ks[rest])[0] - R_S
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


def _nearest_obstacle(obs: ObstacleSet, X: np.ndarray, R_S: float) -> tuple[np.ndarray, np.ndarray]:
    """Clearance to the nearest obstacle of each point X (m, 3) and its index, exact.

    The ``_FIRST_NEIGHBOURS`` nearest enclosing spheres first; a point whose best
    clearance is above the lower bound of the rest (centre distance - largest radius)
    asks the KD-tree for every enclosing sphere within reach.
    """
    K = len(obs)
    m = len(X)
    k0 = min(K, _FIRST_NEIGHBOURS)
    d, idx = obs._tree.query(X, k=k0)
    d = np.asarray(d, dtype=float).reshape(m, k0)
    idx = np.asarray(idx, dtype=np.int64).reshape(m, k0)
    # exact margins in order of the enclosing-sphere lower bound, each only where it can win
    lbs = d - obs.radii[idx] - R_S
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
    if k0 < K:
        lb_rest = d[:, -1] - obs.max_radius - R_S
        need = np.flatnonzero(lb_rest <= best + _PAD)
        if len(need):
            lists = obs._tree.query_ball_point(X[need], best[need] + R_S + obs.max_radius + _PAD)
            ks, loc = _flatten(lists, len(need))
            if len(ks):
                mm = obstacle_margins(obs, X[need[loc]], ks, R_S)
                order = np.lexsort((mm, loc))
                first = order[np.r_[0, np.flatnonzero(np.diff(loc[order])) + 1]]
                pts = need[loc[first]]
                better = mm[first] < best[pts]
                best[pts[better]] = mm[first][better]
                bk[pts[better]] = ks[first][better]
    return best, bk


def _obstacle_violations(obs: ObstacleSet, X: np.ndarray, pts: np.ndarray, R_S: float, tol: float):
    """Every obstacle the points X[pts] (already known to violate one) violate:
    (point, obstacle, margin) of each entry with margin < -tol."""
    lists = obs._tree.query_ball_point(X[pts], R_S + obs.max_radius + _PAD)
    ks, loc = _flatten(lists, len(pts))
    mm = obstacle_margins(obs, X[pts[loc]], ks, R_S)
    bad = mm < -tol
    return pts[loc[bad]], ks[bad], mm[bad]


def _obstacle_worst_update(obs: ObstacleSet, X: np.ndarray, R_S: float, worst: np.ndarray,
                           worst_pt: np.ndarray, centre_min: np.ndarray) -> None:
    """Fold a chunk's points X (m, 3) into each obstacle's smallest clearance (in place).

    The nearest point to each enclosing-sphere centre bounds the obstacle's worst margin
    from above (exact for a sphere); the points within that bound of the enclosing sphere
    are then measured exactly. ``worst_pt`` gets the chunk-local point index (-1 if not
    improved); ``centre_min`` (K,) the least centre distance (spheres).
    """
    from scipy.spatial import cKDTree

    K = len(obs)
    tree = cKDTree(X)
    _, near = tree.query(obs.centers, k=1)
    near = np.asarray(near, dtype=np.int64)
    tau = obstacle_margins(obs, X[near], np.arange(K), R_S)
    sph = obs.kind == SPHERE
    cd = np.linalg.norm(X[near] - obs.centers, axis=1)
    centre_min[sph] = np.minimum(centre_min[sph], cd[sph])
    worst_pt[:] = -1
    better = tau < worst
    worst[better] = tau[better]
    worst_pt[better] = near[better]
    other = np.flatnonzero(~sph)
    if len(other):
        bound = np.minimum(worst[other], tau[other])
        lists = tree.query_ball_point(obs.centers[other], obs.radii[other] + R_S + np.maximum(bound, 0.0) + _PAD)
        pts, loc = _flatten(lists, len(other))
        if len(pts):
            ks = other[loc]
            mm = obstacle_margins(obs, X[pts], ks, R_S)
            order = np.lexsort((mm, ks))
            first = order[np.r_[0, np.flatnonzero(np.diff(ks[order])) + 1]]
            k1 = ks[first]
            b = mm[first] < worst[k1]
            worst[k1[b]] = mm[first][b]
            worst_pt[k1[b]] = pts[first][b]


def _box_bounds(lo: np.ndarray, hi: np.ndarray, iu: np.ndarray, ju: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (P,) of ||p_i - p_j|| while p_i, p_j stay in their boxes."""
    gap = np.maximum(0.0, np.maximum(lo[ju] - hi[iu], lo[iu] - hi[ju]))
    span = np.maximum(np.abs(hi[ju] - lo[iu]), np.abs(hi[iu] - lo[ju]))
    return np.sqrt(np.einsum("pc,pc->p", gap, gap)), np.sqrt(np.einsum("pc,pc->p", span, span))


def _extreme_per_agent(D: np.ndarray, ic: np.ndarray, jc: np.ndarray, n: int, largest: bool):
    """Per row and agent, the min (or max) of D (R, C) over the candidate pairs (ic, jc)
    touching the agent: values (R, n) (+inf / -inf where none) and the partner (R, n)."""
    R = D.shape[0]
    fill = -np.inf if largest else np.inf
    val = np.full((R, n), fill)
    who = np.full((R, n), -1, dtype=np.int64)
    if not D.size:
        return val, who
    agents = np.concatenate([ic, jc])
    partners = np.concatenate([jc, ic])
    DD = np.concatenate([D, D], axis=1)  # (R, 2C)
    flat = (np.arange(R)[:, None] * n + agents[None, :]).ravel()
    v = DD.ravel()
    (np.maximum if largest else np.minimum).at(val.reshape(-1), flat, v)
    hit = v == val.reshape(-1)[flat]
    who.reshape(-1)[flat[hit]] = np.broadcast_to(partners, DD.shape).ravel()[hit]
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
    peak_acc = 0.0
    vl, sl, al, ol, cl, rl = [], [], [], [], [], []

    # rows per chunk: few when there are many agents (tight boxes for the pair broad phase),
    # many for a small swarm (fewer passes); never more than CHUNK_POINTS sample points
    per_row = n * (n - 1) // 2 + n * min(K, _FIRST_NEIGHBOURS) + n
    step = int(min(max(int(chunk_rows), CHUNK_POINTS // max(per_row, 1)), 4096, max(1, CHUNK_POINTS // max(n, 1))))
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
        X = Pc.reshape(-1, 3)
        # obstacles: nearest per sample, every violated one, and each obstacle's worst
        if K:
            best, bk = _nearest_obstacle(obs, X, R_S)
            o_margin[r0:r1] = best.reshape(R, n)
            o_near[r0:r1] = bk.reshape(R, n)
            badp = np.flatnonzero(best < -tol_o)
            if len(badp):
                pt, ks, mm = _obstacle_violations(obs, X, badp, R_S, tol_o)
                rows = r0 + pt // n
                ol.append(Violations(rows, pt % n, ks, mm + R_S, mm))
                o_rows_bad[rows, ks] = True
            wpt = np.full(K, -1, dtype=np.int64)
            _obstacle_worst_update(obs, X, R_S, o_worst, wpt, centre_min)
            upd = wpt >= 0
            o_worst_row[upd] = r0 + wpt[upd] // n
            o_worst_agent[upd] = wpt[upd] % n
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
                rr, qq = np.nonzero(D > R_C + tol_r)
                rl.append(Violations(rr + r0, ri[qq], rj[qq], D[rr, qq], R_C - D[rr, qq]))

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
    speed_bad = speed > smax * (1.0 + REL_TOL)
    agent_bad = o_bad | v_bad.any(axis=2) | speed_bad | close_bad | range_bad
    sph = obs.kind == SPHERE if K else np.zeros(0, bool)
    return Limits(
        T=T, n=n, K=K, dt_row=dt_row, v_max=vmax, a_max=amax, speed_max=smax, R_S=R_S, R_C=R_C,
        v_bad=v_bad, speed=speed, speed_bad=speed_bad, a_bad=a_bad,
        peak_axis_speed=float(np.abs(v).max()) if v.size else 0.0,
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
        range_bad=range_bad, range=range_v, agent_bad=agent_bad,
    )


def _fingerprint(traj: Trajectory) -> str:
    h = hashlib.blake2b(digest_size=16)
    for name in ("t", "p", "v"):
        a = np.ascontiguousarray(getattr(traj, name))
        h.update(str(a.shape).encode())
        h.update(memoryview(a).cast("B"))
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
