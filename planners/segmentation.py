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
