"""Trajectory segmentation, section 5.4 steps (1)-(6), eqs (22)-(23).

From the start S, draw the segment to the goal G. If it meets no (safety-inflated)
sphere, G is the target. Otherwise take the sphere met first from S, intersect the line
with it (points A, B, eq (22) in (23)), take the chord's midpoint M, intersect the line
through the centre C and M with the sphere (E, F) and fly to the one nearer S. On arrival
there, repeat from that point (step 6).

Decisions (also stated in the scenario files):
* Spheres whose inflated surfaces overlap are merged into one enclosing sphere first,
  as section 5.4 suggests for obstacles that are not single spheres. Otherwise a sub-goal
  E can fall inside the neighbour of the sphere it was built on: the paper's obstacles
  (11,8,5)/(11,9,5) and (11,11,6)/(12,11,6) are 1 m apart with R = 0.5 m, so they touch.
* The safe radius r_c is R = R_O + R_S plus an optional ``subgoal_clearance``.
* Whether the segment meets a sphere is asked of python-fcl (a capsule of zero width
  along S-G against the sphere); the points A, B, E, F then come from (22)-(23).
* Boxes, cylinders and meshes enter as their enclosing (bounding) spheres
  (``ObstacleSet.centers`` / ``radii``: box half diagonal, cylinder sqrt(r^2 + (h/2)^2),
  mesh the sphere about its vertices), as section 5.4 suggests for obstacles that are not
  spheres. ``segment_meets`` asks about that sphere too, not the exact shape: the
  construction of the sub-goal (A, B, M, E, F) is defined on the sphere, and a segment
  that passes the exact shape closely but inside its sphere would otherwise fly straight
  at a surface the sub-goals were meant to keep it away from. Only the planner's
  sub-goals are approximate: the repulsion, the safety filter and the audit use the
  exact shapes.
* Limit-aware planner only, departure (A9) (``columns_between``): a cylinder or an upright
  box that spans the whole flight band (from below the lowest start or goal altitude to
  above the highest, by the safe radius) is a *column*: the construction runs in the
  horizontal plane, on its footprint circle (cylinder radius r, box half diagonal
  sqrt(h_x^2 + h_y^2)) grown by the same safe radius:

      (A9)  for a column C:  (22)-(23) on the circle |x_xy - C_xy| = r_c, and
            E, F = C_xy +- r_c u_xy at the altitude of the chord's midpoint M

  The enclosing sphere of a tall building or tree is many metres wide and centred at
  half its height, so for a formation flying below that centre its E and F lie
  underground or high above, and the leader stops in front of the obstacle, where the
  repulsion balances the attraction (a generated urban world: the leader held at 1.2 m
  from a 1.9 x 1.4 x 7.9 m box for 13 s, never arriving). A column is passed at the
  side, as a pilot would. Columns that overlap merge among themselves (in the plane),
  as spheres do.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np

from safeform.world.geometry import fcl_intersects, fcl_segment


@dataclass(frozen=True)
class Sphere:
    """A segmentation obstacle: centre (3,) and safe radius r_c, m. A ``column`` (A9) is
    infinite in z: only its centre's x, y count, and r_c is its footprint's radius."""

    center: np.ndarray
    radius: float
    column: bool = False


def _rel(sphere: Sphere, x: np.ndarray) -> np.ndarray:
    """x - centre, with z dropped (zero) for a column."""
    r = np.asarray(x, dtype=float) - sphere.center
    if sphere.column:
        r = r.copy()
        r[..., 2] = 0.0
    return r


def _flat(d: np.ndarray, column: bool) -> np.ndarray:
    return np.array([d[0], d[1], 0.0]) if column else d


def segmentation_obstacles(obstacles, R_S: float, clearance: float = 0.0,
                           columns_between: tuple[float, float] | None = None) -> list[Sphere]:
    """Section 5.4's obstacles for an :class:`~safeform.world.geometry.ObstacleSet`: each
    obstacle's enclosing sphere grown by the safe radius R_S and the sub-goal
    ``clearance`` (m; radius + R_S + clearance, in that order), merged where they overlap.

    ``columns_between = (z_lo, z_hi)`` (the limit-aware planner, (A9)): cylinders and
    upright boxes whose vertical extent covers [z_lo - inflate, z_hi + inflate] become
    columns on their footprint circles instead; columns merge among themselves.
    """
    from safeform.world.geometry import BOX, CYLINDER

    inflate = R_S + clearance
    centers = np.asarray(obstacles.centers, dtype=float)
    radii = np.asarray(obstacles.radii, dtype=float) + R_S + clearance
    is_col = np.zeros(len(centers), dtype=bool)
    foot = np.zeros(len(centers))
    if columns_between is not None:
        z_lo, z_hi = float(min(columns_between)), float(max(columns_between))
        for k, sh in enumerate(obstacles.shapes):
            upright = sh.kind == CYLINDER or (sh.kind == BOX and abs(abs(float(sh.rotation[2, 2])) - 1.0) < 1e-9)
            if not upright:
                continue
            extent = float(sh.half[2]) if sh.kind == CYLINDER else float(np.abs(sh.rotation[2]) @ sh.half)
            if sh.center[2] - extent <= z_lo - inflate and sh.center[2] + extent >= z_hi + inflate:
                is_col[k] = True
                foot[k] = float(sh.half[0]) if sh.kind == CYLINDER else float(np.hypot(sh.half[0], sh.half[1]))
    spheres = merge_overlapping(centers[~is_col], radii[~is_col])
    if is_col.any():
        flat = centers[is_col].copy()
        flat[:, 2] = 0.0
        spheres += [Sphere(m.center, m.radius, column=True)
                    for m in merge_overlapping(flat, foot[is_col] + R_S + clearance)]
    return spheres


def merge_overlapping(centers: np.ndarray, radii: np.ndarray) -> list[Sphere]:
    """Merge spheres whose surfaces touch or overlap until no two of the results do.

    Each merged group is replaced by a sphere centred on the mean of the members' centres
    with the radius that contains every member (enclosing, not minimal). Because an
    enclosing sphere can reach a sphere that touched no member, merging repeats until
    the set is stable.
    """
    spheres = [Sphere(np.asarray(c, float).copy(), float(r)) for c, r in zip(centers, radii)]
    while True:
        merged = _merge_once(spheres)
        if len(merged) == len(spheres):
            return merged
        spheres = merged


def _merge_once(spheres: list[Sphere]) -> list[Sphere]:
    K = len(spheres)
    parent = list(range(K))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a in range(K):
        for b in range(a + 1, K):
            if np.linalg.norm(spheres[a].center - spheres[b].center) <= spheres[a].radius + spheres[b].radius + 1e-9:
                parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for a in range(K):
        groups.setdefault(find(a), []).append(a)
    out = []
    for members in groups.values():
        if len(members) == 1:
            out.append(spheres[members[0]])
            continue
        c = np.mean([spheres[m].center for m in members], axis=0)
        r = max(float(np.linalg.norm(spheres[m].center - c) + spheres[m].radius) for m in members)
        out.append(Sphere(c, r))
    return out


def line_sphere_parameters(S: np.ndarray, d: np.ndarray, sphere: Sphere) -> tuple[float, float] | None:
    """Parameters t_A <= t_B where S + t d meets the sphere ((22) in (23)); None if it misses.
    For a column, where the line's horizontal projection meets its footprint circle."""
    f = _rel(sphere, S)
    d = _flat(np.asarray(d, dtype=float), sphere.column)
    a = float(d @ d)
    b = 2.0 * float(f @ d)
    c = float(f @ f) - sphere.radius**2
    disc = b * b - 4 * a * c
    if a <= 0 or disc < 0:
        return None
    root = np.sqrt(disc)
    return (-b - root) / (2 * a), (-b + root) / (2 * a)


def segment_meets(S: np.ndarray, G: np.ndarray, sphere: Sphere) -> bool:
    """Does the segment S-G meet the sphere? Asked of python-fcl; for a column, the closed
    form distance in the plane from its centre to the segment's projection."""
    if sphere.column:
        a, b = _rel(sphere, S), _rel(sphere, G)
        d = b - a
        dd = float(d @ d)
        s = 0.0 if dd <= 0 else min(1.0, max(0.0, -float(a @ d) / dd))
        return bool(np.linalg.norm(a + s * d) <= sphere.radius)
    seg = fcl_segment(S, G)
    ball = fcl.CollisionObject(fcl.Sphere(float(sphere.radius)), fcl.Transform(np.asarray(sphere.center, float)))
    return fcl_intersects(seg, ball)


def next_subgoal(S: np.ndarray, G: np.ndarray, spheres: list[Sphere]) -> tuple[np.ndarray, int | None]:
    """Steps (1)-(5): the next target from S towards G, and which sphere made it (or None).

    Spheres that already contain S are ignored (the leader is passing them; the repulsion
    and the filter deal with them).
    """
    S = np.asarray(S, dtype=float)
    G = np.asarray(G, dtype=float)
    d = G - S
    best: tuple[float, int] | None = None
    for k, sp in enumerate(spheres):
        if np.linalg.norm(_rel(sp, S)) <= sp.radius:
            continue
        if not segment_meets(S, G, sp):
            continue
        ts = line_sphere_parameters(S, d, sp)
        if ts is None or ts[0] < 0 or ts[0] > 1:
            continue
        if best is None or ts[0] < best[0]:
            best = (ts[0], k)
    if best is None:
        return G.copy(), None
    k = best[1]
    sp = spheres[k]
    tA, tB = line_sphere_parameters(S, d, sp)
    A, B = S + tA * d, S + tB * d
    M = 0.5 * (A + B)
    u = _rel(sp, M)
    if sp.column:  # (A9): around it in the plane, at the altitude of M
        if np.linalg.norm(u) < 1e-9:
            u = np.array([-d[1], d[0], 0.0])
        u = u / np.linalg.norm(u)
        base = np.array([sp.center[0], sp.center[1], M[2]])
        E, F = base + sp.radius * u, base - sp.radius * u
        return (E if np.linalg.norm(E - S) <= np.linalg.norm(F - S) else F), k
    if np.linalg.norm(u) < 1e-9:
        # The line passes through the centre: any perpendicular is as good; take the one
        # closest to "up" for determinism.
        w = np.cross(d, [0.0, 0.0, 1.0])
        if np.linalg.norm(w) < 1e-9:
            w = np.cross(d, [1.0, 0.0, 0.0])
        u = np.cross(w, d)
    u = u / np.linalg.norm(u)
    E, F = sp.center + sp.radius * u, sp.center - sp.radius * u
    target = E if np.linalg.norm(E - S) <= np.linalg.norm(F - S) else F
    return target, k


# ---- (A11): the limit-aware leader's route ------------------------------------------------------

#: (A11) grid step of the route's search, m.
ROUTE_STEP = 0.25
#: (A11) the route's search box reaches this far beyond the start and the goal, m.
ROUTE_PAD = 5.0
#: (A11) a grid node is free when its clearance (distance to every obstacle surface, minus R_S) is above this, m.
ROUTE_FREE = 0.05
#: (A11) c_r: clearance below which a step of the route costs more, m.
ROUTE_COMFORT = 1.0
#: (A11) w_r: weight of the clearance penalty in a step's cost.
ROUTE_WEIGHT = 4.0
#: (A11) the route keeps this height above the ground (z = 0), m.
ROUTE_GROUND = 0.5
#: (A11) most grid nodes of the route's search: a larger box is searched with a coarser
#: step (the 0.25 m grid of a 20 m campaign world has ~0.35 M nodes; a 200 m city at
#: 0.25 m would need ~10^8, gigabytes of edges).
ROUTE_MAX_NODES = 1_500_000


@dataclass
class Route:
    """(A11): the leader's route, a clearance field on a grid and the waypoints through it;
    (A12): the direction of the shortest free path to the goal from every node.

    ``waypoints`` (W, 3) runs from the start to the goal (both included). ``clear(a, b)``
    tells whether the segment a-b keeps the clearance ``need`` (m) everywhere on the grid.
    """

    waypoints: np.ndarray
    origin: np.ndarray
    step: float
    field: np.ndarray
    #: (A12) unit direction of the shortest path to the goal at every grid node, (Nx, Ny, Nz, 3)
    towards: np.ndarray | None = None

    def direction(self, points: np.ndarray) -> np.ndarray:
        """(A12): the unit direction towards the goal along the grid's shortest paths at the
        node nearest to each point (P, 3); zero outside the grid."""
        P = np.atleast_2d(np.asarray(points, dtype=float))
        out = np.zeros((len(P), 3))
        if self.towards is None:
            return out
        ijk = np.rint((P - self.origin) / self.step).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.field.shape)), axis=1)
        ii = ijk[inside]
        out[inside] = self.towards[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out

    def clearance_at(self, points: np.ndarray) -> np.ndarray:
        """Clearance of the grid node nearest to each point (P, 3), m; -inf outside the grid."""
        P = np.atleast_2d(np.asarray(points, dtype=float))
        ijk = np.rint((P - self.origin) / self.step).astype(np.int64)
        shape = np.array(self.field.shape)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
        out = np.full(len(P), -np.inf)
        ii = ijk[inside]
        out[inside] = self.field[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out

    def clear(self, a: np.ndarray, b: np.ndarray, need: float) -> bool:
        """Does the segment a-b keep clearance >= need at every grid step along it?"""
        a, b = np.asarray(a, float), np.asarray(b, float)
        m = max(2, int(np.ceil(np.linalg.norm(b - a) / (0.5 * self.step))) + 1)
        s = np.linspace(0.0, 1.0, m)[:, None]
        return bool(np.all(self.clearance_at(a + s * (b - a)) >= need))


def clearance_field(obstacles, R_S: float, points: np.ndarray) -> np.ndarray:
    """min_k (distance from each point (P, 3) to obstacle k's surface) - R_S, (P,), m (+inf without obstacles)."""
    out = np.full(len(points), np.inf)
    for k in range(len(obstacles)):
        out = np.minimum(out, obstacles.signed_distance(points, np.full(len(points), k)) - R_S)
    return out


def plan_route(obstacles, R_S: float, start, goal, z_band: tuple[float, float]) -> Route | None:
    """(A11): the leader's route from start to goal, or None when the grid has no free path.

    A Dijkstra search (scipy.sparse.csgraph) on a 26-connected grid of step ``ROUTE_STEP``
    (coarser when the box would hold more than ``ROUTE_MAX_NODES`` nodes) over the box
    around start and goal (``ROUTE_PAD`` beyond them in x, y and z, at least
    ``ROUTE_GROUND`` above the ground), through the nodes whose clearance
    h(x) = min_k d_k(x) - R_S exceeds ``ROUTE_FREE``; a step from x to y costs

        |y - x| (1 + w_r max(0, c_r - min(h(x), h(y))) / c_r)

    so that the route keeps away from obstacles where it can and squeezes between them
    where it must. The grid path is then shortened: from each waypoint, the next is the
    farthest later node of the path that the straight segment reaches without losing
    clearance (min(c_r, the least clearance of the path between them)).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    start, goal = np.asarray(start, float), np.asarray(goal, float)
    lo = np.minimum(start, goal) - ROUTE_PAD
    hi = np.maximum(start, goal) + ROUTE_PAD
    lo[2] = max(lo[2], min(z_band) - ROUTE_PAD, ROUTE_GROUND)
    hi[2] = min(hi[2], max(z_band) + ROUTE_PAD)
    h = ROUTE_STEP
    # coarser than ROUTE_STEP where the box would hold more than ROUTE_MAX_NODES nodes
    h = max(h, float(np.prod(hi - lo) / ROUTE_MAX_NODES) ** (1.0 / 3.0))
    while np.prod(np.floor((hi - lo) / h) + 1) > ROUTE_MAX_NODES:  # the + 1 node per axis
        h *= 1.05
    shape = (np.floor((hi - lo) / h).astype(int) + 1)
    axes = [lo[c] + h * np.arange(shape[c]) for c in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    field = clearance_field(obstacles, R_S, X)
    free = field > ROUTE_FREE
    idx = np.arange(len(X)).reshape(shape)
    rows, cols, cost, length = [], [], [], []
    for off in [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                if (a, b, c) > (0, 0, 0)]:
        sl_a = tuple(slice(max(0, -o), s - max(0, o)) for o, s in zip(off, shape))
        sl_b = tuple(slice(max(0, o), s - max(0, -o)) for o, s in zip(off, shape))
        A, B = idx[sl_a].ravel(), idx[sl_b].ravel()
        ok = free[A] & free[B]
        A, B = A[ok], B[ok]
        worst = np.minimum(field[A], field[B])
        rows.append(A)
        cols.append(B)
        length.append(np.full(len(A), h * np.sqrt(sum(o * o for o in off))))
        cost.append(length[-1] * (1.0 + ROUTE_WEIGHT * np.maximum(0.0, ROUTE_COMFORT - worst) / ROUTE_COMFORT))
    ij = (np.concatenate(rows), np.concatenate(cols))
    G = coo_matrix((np.concatenate(cost), ij), shape=(len(X), len(X))).tocsr()

    def node(p: np.ndarray) -> int:
        d = np.sum((X - p) ** 2, axis=1)
        d[~free] = np.inf  # the nearest free node
        return int(np.argmin(d))

    s, g = node(start), node(goal)
    dist, pred = dijkstra(G, directed=False, indices=s, return_predecessors=True)
    if not np.isfinite(dist[g]):
        return None
    path = [g]
    while path[-1] != s:
        path.append(int(pred[path[-1]]))
    nodes = X[path[::-1]]
    clear_along = field[path[::-1]]
    # (A12): from every node, the step towards the goal along the shortest free path
    # (length only, so that it runs along an obstacle towards the way round it); a node
    # that is not free takes its nearest free node's step
    from scipy.ndimage import distance_transform_edt

    G_len = coo_matrix((np.concatenate(length), ij), shape=(len(X), len(X))).tocsr()
    _, pred_g = dijkstra(G_len, directed=False, indices=g, return_predecessors=True)
    ok = pred_g >= 0
    step_dir = np.zeros((len(X), 3))
    step_dir[ok] = X[pred_g[ok]] - X[ok]
    _, near = distance_transform_edt(~ok.reshape(shape), return_indices=True)
    nearest = idx[near[0], near[1], near[2]].ravel()
    step_dir = np.where(ok[:, None], step_dir, step_dir[nearest] + (X[nearest] - X) * (nearest != np.arange(len(X)))[:, None])
    norm = np.linalg.norm(step_dir, axis=1, keepdims=True)
    towards = np.where(norm > 0, step_dir / np.maximum(norm, 1e-12), 0.0).reshape(*shape, 3)
    route = Route(np.zeros((0, 3)), lo, h, field.reshape(shape), towards)
    pts = [start]
    i = 0
    while i < len(nodes) - 1:
        j = len(nodes) - 1
        while j > i + 1 and not route.clear(nodes[i], nodes[j], min(ROUTE_COMFORT, float(clear_along[i:j + 1].min()))):
            j -= 1
        pts.append(nodes[j])
        i = j
    pts[-1] = goal
    route.waypoints = np.array(pts)
    return route
