"""Obstacle geometry: clearances, outward normals, broad phase and exact FCL objects.

Two views of the same obstacles:

* a vectorised closed form for spheres, used on the per-step hot path (planner and
  filter run every millisecond and cannot afford a Python call per pair); and
* python-fcl collision objects, the exact reference used by segmentation and the audit.
  ``tests/test_geometry.py`` checks that both agree.

Shapes: (n, 3) for points, (K,) for obstacles, (n, K) for point-obstacle tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
from scipy.spatial import cKDTree

from .scenario import Scenario

# A sphere of radius 0 makes FCL's GJK return wrong distances against boxes; points are
# represented by spheres this small instead.
POINT_RADIUS = 1e-9


@dataclass(frozen=True)
class Clearance:
    """Signed clearance of points to obstacle surfaces.

    Attributes:
        h: (P, K) distance from each point to each obstacle's surface minus ``inflate``
           (negative inside), m.
        normal: (P, K, 3) unit vectors pointing from the obstacle towards the point
           (the gradient of h with respect to the point).
    """

    h: np.ndarray
    normal: np.ndarray


class ObstacleSet:
    """The static obstacles of a scenario (spheres of radius R_O)."""

    def __init__(self, centers: np.ndarray, radii: np.ndarray, names: list[str] | None = None):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 3)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        self.names = names or [f"O{k + 1}" for k in range(len(self.radii))]
        self._tree = cKDTree(self.centers) if len(self.radii) else None
        self.max_radius = float(self.radii.max()) if len(self.radii) else 0.0

    @classmethod
    def from_scenario(cls, sc: Scenario) -> "ObstacleSet":
        """Build the set from a scenario's ``obstacles`` list."""
        if not sc.obstacles:
            return cls(np.zeros((0, 3)), np.zeros(0), [])
        return cls(
            np.array([o.center for o in sc.obstacles]),
            np.array([o.radius for o in sc.obstacles]),
            [o.name or f"O{k + 1}" for k, o in enumerate(sc.obstacles)],
        )

    def __len__(self) -> int:
        return len(self.radii)

    def clearance(self, points: np.ndarray, inflate: float = 0.0, index: np.ndarray | None = None) -> Clearance:
        """Clearance of ``points`` (P, 3) to every obstacle (or to ``index`` only)."""
        C = self.centers if index is None else self.centers[index]
        R = self.radii if index is None else self.radii[index]
        diff = points[:, None, :] - C[None, :, :]
        dist = np.sqrt(np.einsum("pkc,pkc->pk", diff, diff))
        safe = np.where(dist > 1e-12, dist, 1.0)
        normal = diff / safe[..., None]
        normal[dist <= 1e-12] = (0.0, 0.0, 1.0)
        return Clearance(h=dist - R[None, :] - inflate, normal=normal)

    def within(self, points: np.ndarray, reach: float) -> np.ndarray | None:
        """Indices of obstacles whose surface is within ``reach`` of any point, or None.

        A cheap, vectorised test over all obstacles for a few points (the planner's hot
        path); use :meth:`near` for per-point lists with many points.
        """
        if not len(self.radii):
            return None
        diff = points[:, None, :] - self.centers[None, :, :]
        d2 = np.einsum("pkc,pkc->pk", diff, diff)
        lim = (self.radii + reach) ** 2
        hit = (d2 <= lim[None, :]).any(axis=0)
        idx = np.flatnonzero(hit)
        return idx if len(idx) else None

    def nearest(self, points: np.ndarray, k: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest obstacle centres to each point within ``reach`` + max radius.

        Returns (dist (P, k), index (P, k)); missing neighbours have index ``len(self)``.
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        d, idx = self._tree.query(P, k=k, distance_upper_bound=reach + self.max_radius)
        return np.asarray(d).reshape(len(P), k), np.asarray(idx).reshape(len(P), k)

    def near(self, points: np.ndarray, reach: np.ndarray | float) -> list[np.ndarray]:
        """Indices of the obstacles whose surface is within ``reach`` of each point.

        ``reach`` is a scalar or one value per point (m). The broad phase queries a KD-tree
        over the centres with ``reach + max radius`` and is exact after the radius filter.
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(reach, dtype=float), (len(P),))
        if self._tree is None:
            return [np.zeros(0, dtype=int) for _ in P]
        lists = self._tree.query_ball_point(P, r + self.max_radius)
        out = []
        for p, rr, idx in zip(P, r, lists):
            idx = np.asarray(idx, dtype=int)
            if len(idx):
                d = np.linalg.norm(self.centers[idx] - p, axis=1) - self.radii[idx]
                idx = idx[d <= rr]
            out.append(idx)
        return out

    # ---- exact geometry through python-fcl -------------------------------------------

    def fcl_objects(self, inflate: float = 0.0) -> list[fcl.CollisionObject]:
        """One FCL collision object per obstacle, each grown by ``inflate`` (m)."""
        return [
            fcl.CollisionObject(fcl.Sphere(float(r + inflate)), fcl.Transform(np.asarray(c, dtype=float)))
            for c, r in zip(self.centers, self.radii)
        ]


def fcl_point(p: np.ndarray, radius: float = POINT_RADIUS) -> fcl.CollisionObject:
    """An FCL object for a point (or a ball of ``radius``) at ``p``."""
    return fcl.CollisionObject(fcl.Sphere(float(max(radius, POINT_RADIUS))), fcl.Transform(np.asarray(p, dtype=float)))


def fcl_segment(a: np.ndarray, b: np.ndarray, radius: float = POINT_RADIUS) -> fcl.CollisionObject:
    """An FCL capsule of ``radius`` around the segment from ``a`` to ``b``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    d = b - a
    length = float(np.linalg.norm(d))
    centre = 0.5 * (a + b)
    if length < 1e-12:
        return fcl_point(centre, radius)
    z = d / length
    # rotation taking the capsule's local z axis onto the segment direction
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return fcl.CollisionObject(fcl.Capsule(float(max(radius, POINT_RADIUS)), length), fcl.Transform(R, centre))


def fcl_distance(o1: fcl.CollisionObject, o2: fcl.CollisionObject) -> tuple[float, np.ndarray, np.ndarray]:
    """Distance between two FCL objects and the nearest points on each.

    Overlapping objects give the negative penetration depth from ``fcl.collide`` (and
    the contact position for both points). FCL's signed-distance mode is not used: it
    hangs on concentric spheres and its depths are approximate.
    """
    req = fcl.DistanceRequest(enable_nearest_points=True)
    res = fcl.DistanceResult()
    d = float(fcl.distance(o1, o2, req, res))
    if d > 0:
        return d, np.asarray(res.nearest_points[0]), np.asarray(res.nearest_points[1])
    creq = fcl.CollisionRequest(enable_contact=True, num_max_contacts=1)
    cres = fcl.CollisionResult()
    fcl.collide(o1, o2, creq, cres)
    if not cres.contacts:
        return 0.0, np.asarray(res.nearest_points[0]), np.asarray(res.nearest_points[1])
    c = cres.contacts[0]
    pos = np.asarray(c.pos, dtype=float)
    return -float(c.penetration_depth), pos, pos


def fcl_intersects(o1: fcl.CollisionObject, o2: fcl.CollisionObject) -> bool:
    """Do two FCL objects touch or overlap?"""
    return fcl.collide(o1, o2, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
