"""Obstacle geometry: the obstacle set, its broad phase and exact FCL objects.

Two views of the same obstacles: centres and radii (arrays the per-step hot path of the
planner and the filter evaluates in closed form, as a Python call per pair would cost too
much every millisecond), and python-fcl collision objects, the exact reference used by
segmentation and the audit (``tests/test_audit.py`` compares both on random walks).

Shapes: (n, 3) for points, (K,) for obstacles, (n, K) for point-obstacle tables.
"""

from __future__ import annotations

import fcl
import numpy as np
from scipy.spatial import cKDTree

from .scenario import Scenario

# A sphere of radius 0 makes FCL's GJK return wrong distances against boxes; points are
# represented by spheres this small instead.
POINT_RADIUS = 1e-9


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

    def nearest(self, points: np.ndarray, k: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest obstacle centres to each point within ``reach`` + max radius.

        Returns (dist (P, k), index (P, k)); missing neighbours have index ``len(self)``.
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        d, idx = self._tree.query(P, k=k, distance_upper_bound=reach + self.max_radius)
        return np.asarray(d).reshape(len(P), k), np.asarray(idx).reshape(len(P), k)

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


def fcl_intersects(o1: fcl.CollisionObject, o2: fcl.CollisionObject) -> bool:
    """Do two FCL objects touch or overlap?"""
    return fcl.collide(o1, o2, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
