"""Obstacle geometry: the obstacle set, its broad phase and its exact distance queries.

``ObstacleSet`` is the one place that knows obstacle shapes (spheres, boxes with any
rotation, vertical cylinders, triangle meshes from STL or OBJ files). Three views of the
same obstacles:

* bounding spheres, ``centers`` (K, 3) and ``radii`` (K,): the broad phase (a KD-tree on
  the centres; a point p is at least ||p - c_k|| - r_k from obstacle k) and the spheres the
  paper's segmentation (section 5.4) works on. For a sphere obstacle it is the sphere
  itself, and the planner and the filter keep their closed-form sphere path on it;
* exact surface queries, :meth:`ObstacleSet.surface_distance`: signed distance to the
  obstacle's surface (negative inside), the unit outward normal (the gradient of the
  signed distance) and the nearest surface point. Closed forms, vectorised, for spheres,
  boxes and cylinders; python-fcl (BVH nearest triangle) plus a winding-number inside
  test for meshes. This is what the filter's rows, the APF and the metrics use;
* python-fcl, the independent reference used by the audit:
  :meth:`ObstacleSet.fcl_objects` (exact FCL objects) and
  :meth:`ObstacleSet.fcl_distance` (signed distance of points, computed with FCL alone
  apart from the mesh inside test). ``tests/test_shapes.py`` compares the closed forms
  with it.

Penetration: FCL's own signed-distance mode hangs on some inputs, and its unsigned
distance is 0 or negative (and its nearest points meaningless) for a point inside a
primitive, and positive for a point inside a closed mesh (a BVH is only triangles). So a
penetrating point is handled explicitly: an FCL contact query gives the depth for a
primitive, the winding number tells inside from outside for a mesh.

Convexity: the signed distance to a convex set is convex, so its linearisation at the
nearest point is a lower bound (the filter's obstacle rows rely on it). That holds for
spheres, boxes, cylinders and convex meshes; for a non-convex mesh the linearisation is
only the local first-order barrier (the audit checks the exact shape regardless).

Units: m. Shapes: (P, 3) for points, (K,) for obstacles, (P, K) for point-obstacle tables.

python-fcl and scipy.spatial are imported where they are first needed, not with the module:
``safeform validate`` builds an ObstacleSet of spheres and needs neither (together they
weigh ~0.3 s of import, more than the rest of validate).
"""

from __future__ import annotations

import functools
import math
import os
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING
from pathlib import Path

import numpy as np

from safeform.errors import ScenarioError
from safeform.world.obstacles import BoxObstacle, CylinderObstacle, MeshObstacle, SphereObstacle

if TYPE_CHECKING:
    import fcl
    from scipy.spatial import cKDTree

    from safeform.world.scenario import Scenario

# A sphere of radius 0 makes FCL's GJK return wrong distances against boxes; points are
# represented by spheres this small instead.
POINT_RADIUS = 1e-9

#: Shape codes of ``ObstacleSet.kind``.
SPHERE, BOX, CYLINDER, MESH = range(4)
#: surface_distance asks the compiled closed forms (safeform.world.shape_kernels) for at most
#: this many points, where NumPy's dispatch costs more than the arithmetic (a control step's
#: queries); a trajectory's points go through NumPy's vectorised forms. The doubles are the same.
COMPILED_QUERY_POINTS = 4096
KIND_NAMES = ("sphere", "box", "cylinder", "mesh")
#: Mesh file types read (by suffix).
MESH_SUFFIXES = (".stl", ".obj")



@functools.cache
def _fcl_requests() -> tuple[fcl.DistanceRequest, fcl.DistanceRequest, fcl.CollisionRequest]:
    """FCL's query settings, made once: distance with nearest points, plain distance, one contact."""
    import fcl

    return (fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=False),
            fcl.DistanceRequest(enable_nearest_points=False, enable_signed_distance=False),
            fcl.CollisionRequest(num_max_contacts=1, enable_contact=True))


def rpy_matrix(rpy) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for rpy = (roll, pitch, yaw) in radians, (3, 3)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


# ---- mesh files --------------------------------------------------------------------------


class MeshFileError(ValueError):
    """A mesh file cannot be used: missing, unreadable, of an unknown type or empty."""


@functools.lru_cache(maxsize=32)
def _load_mesh_cached(path: str, mtime_ns: int, size: int) -> tuple[np.ndarray, np.ndarray, bool]:
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # noqa: BLE001 - trimesh's parsers raise many types; all mean "unreadable"
        raise MeshFileError(f"cannot read the mesh ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshFileError("the mesh file holds no triangles")
    V = np.asarray(mesh.vertices, dtype=float)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if not np.all(np.isfinite(V)):
        raise MeshFileError("the mesh has non-finite vertex coordinates")
    V.setflags(write=False)
    F.setflags(write=False)
    return V, F, bool(mesh.is_watertight)


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, bool]:
    """Read an STL or OBJ file: vertices (V, 3) in the file's units, faces (F, 3), watertight?

    Raises:
        MeshFileError: the file is missing, not STL/OBJ, unreadable or holds no triangles.
    """
    p = Path(path)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise MeshFileError(f"{p.name}: a mesh file must be STL or OBJ (suffix .stl or .obj)")
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise MeshFileError(f"{p}: no such file") from None
    except OSError as exc:
        raise MeshFileError(f"{p}: cannot read the file ({exc})") from None
    if not p.is_file():
        raise MeshFileError(f"{p}: not a file")
    if st.st_size == 0:
        raise MeshFileError(f"{p}: the file is empty")
    return _load_mesh_cached(str(p), st.st_mtime_ns, st.st_size)


# ---- shapes -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Shape:
    """One obstacle's exact geometry, in world coordinates (m).

    ``center`` (3,): the sphere's, box's or cylinder's centre, or a mesh's ``position``;
    ``rotation`` (3, 3): world from local axes (identity for spheres and cylinders);
    ``half`` (3,): half extents along the local axes (sphere (r, r, r), box size / 2,
    cylinder (r, r, h / 2)); ``vertices`` (V, 3) world and ``faces`` (F, 3) for meshes;
    ``watertight``: a closed mesh (inside is defined; an open one is a thin shell).
    """

    kind: int
    center: np.ndarray
    rotation: np.ndarray
    half: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    watertight: bool = True

    @staticmethod
    def sphere(center, radius: float) -> "Shape":
        """A sphere of ``radius`` at ``center``."""
        return Shape(SPHERE, np.asarray(center, float), np.eye(3), np.full(3, float(radius)))

    @staticmethod
    def box(center, size, rpy=(0.0, 0.0, 0.0)) -> "Shape":
        """A box of full edge lengths ``size`` at ``center``, turned by ``rpy``."""
        return Shape(BOX, np.asarray(center, float), rpy_matrix(rpy), 0.5 * np.asarray(size, float))

    @staticmethod
    def cylinder(center, radius: float, height: float) -> "Shape":
        """A vertical cylinder (axis z) of ``radius`` and ``height`` centred at ``center``."""
        return Shape(CYLINDER, np.asarray(center, float), np.eye(3), np.array([radius, radius, 0.5 * height], float))

    @staticmethod
    def mesh(vertices, faces, position=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), scale: float = 1.0,
             watertight: bool = True) -> "Shape":
        """A triangle mesh; file vertex x lands at position + R(rpy) (scale x)."""
        R = rpy_matrix(rpy)
        pos = np.asarray(position, float)
        V = (float(scale) * np.asarray(vertices, float)) @ R.T + pos
        F = np.asarray(faces, np.int64)
        if watertight:
            # orient the faces outwards (positive enclosed volume): the sign test relies on it
            a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
            if np.einsum("fc,fc->f", a, np.cross(b, c)).sum() < 0:
                F = F[:, ::-1].copy()
        lo, hi = V.min(axis=0), V.max(axis=0)
        return Shape(MESH, pos, R, 0.5 * (hi - lo), V, F, bool(watertight))

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """An enclosing sphere (centre (3,), radius): exact for a sphere; box: half diagonal;
        cylinder: sqrt(r^2 + (h/2)^2); mesh: about the middle of its vertices' bounding box."""
        if self.kind == SPHERE:
            return self.center, float(self.half[0])
        if self.kind == BOX:
            return self.center, float(np.linalg.norm(self.half))
        if self.kind == CYLINDER:
            return self.center, math.hypot(float(self.half[0]), float(self.half[2]))
        V, _ = self.mesh_arrays()
        c = 0.5 * (V.min(axis=0) + V.max(axis=0))
        return c, float(np.sqrt(((V - c) ** 2).sum(axis=1)).max())

    def mesh_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """A mesh's vertices (V, 3), m, and faces (F, 3); only meshes have them."""
        if self.vertices is None or self.faces is None:
            raise ValueError(f"a {KIND_NAMES[self.kind]} has no vertices or faces")
        return self.vertices, self.faces

    def fcl_geometry(self) -> tuple[fcl.CollisionGeometry, fcl.Transform]:
        """The FCL geometry and its world transform (mesh vertices are already in world)."""
        import fcl

        if self.kind == SPHERE:
            return fcl.Sphere(float(self.half[0])), fcl.Transform(self.center)
        if self.kind == BOX:
            return fcl.Box(*(2.0 * self.half)), fcl.Transform(self.rotation, self.center)
        if self.kind == CYLINDER:
            return fcl.Cylinder(float(self.half[0]), float(2.0 * self.half[2])), fcl.Transform(self.center)
        V, F = self.mesh_arrays()
        m = fcl.BVHModel()
        m.beginModel(len(V), len(F))
        m.addSubModel(V, F)
        m.endModel()
        return m, fcl.Transform()


def shape_of(o, index: int = 0) -> Shape:
    """The :class:`Shape` of a scenario obstacle model (``index`` names it in errors).

    Raises:
        ScenarioError: a mesh file that cannot be used, as ``obstacles[index].file``.
    """
    if isinstance(o, SphereObstacle):
        return Shape.sphere(o.center, o.radius)
    if isinstance(o, BoxObstacle):
        return Shape.box(o.center, o.size, o.rpy)
    if isinstance(o, CylinderObstacle):
        return Shape.cylinder(o.center, o.radius, o.height)
    if isinstance(o, MeshObstacle):
        try:
            V, F, closed = load_mesh(o.file)
        except MeshFileError as exc:
            raise ScenarioError(f"obstacles[{index}].file", str(exc)) from None
        return Shape.mesh(V, F, o.position, o.rpy, o.scale, closed)
    raise TypeError(f"unknown obstacle model {type(o).__name__}")


# ---- closed-form signed distances ---------------------------------------------------------


def _compiled_shapes():
    """safeform.world.shape_kernels once numba is loaded (the planners' and the filters' kernels
    load it), else None: validating or naming a scenario stays without numba (~0.5 s to import).
    The doubles are the same either way."""
    if "numba" not in sys.modules:
        return None
    from safeform.world import shape_kernels

    return shape_kernels if shape_kernels.COMPILED else None


def _unit_rows(d: np.ndarray, fallback=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    norm = np.sqrt(np.einsum("pc,pc->p", d, d))
    u = d / np.maximum(norm, 1e-300)[:, None]
    u[norm <= 1e-12] = fallback
    return norm, u


def sphere_distance(P: np.ndarray, c: np.ndarray, r: np.ndarray):
    """Signed distance, outward normal and nearest point of points P (m, 3) to spheres (c (m, 3), r (m,))."""
    dist, n = _unit_rows(P - c)
    return dist - r, n, c + r[:, None] * n


def box_distance(P: np.ndarray, c: np.ndarray, R: np.ndarray, half: np.ndarray):
    """Signed distance, outward normal and nearest point of P (m, 3) to boxes.

    Boxes: centres c (m, 3), rotations R (m, 3, 3) (world from local), half extents (m, 3).
    Outside: the distance to the clamped point. Inside: minus the distance to the nearest
    face, normal that face's outward normal.
    """
    x = np.einsum("mji,mj->mi", R, P - c)  # local coordinates R^T (p - c)
    q = np.clip(x, -half, half)
    out_d, out_n = _unit_rows(x - q)
    gap = half - np.abs(x)  # distance to each face pair, > 0 inside
    outside = (gap < 0).any(axis=1)
    a = np.argmin(gap, axis=1)
    rows = np.arange(len(x))
    sgn = np.where(x[rows, a] >= 0, 1.0, -1.0)
    in_n = np.zeros_like(x)
    in_n[rows, a] = sgn
    in_q = x.copy()
    in_q[rows, a] = sgn * half[rows, a]
    d = np.where(outside, out_d, -gap[rows, a])
    n_loc = np.where(outside[:, None], out_n, in_n)
    q_loc = np.where(outside[:, None], q, in_q)
    return d, np.einsum("mij,mj->mi", R, n_loc), c + np.einsum("mij,mj->mi", R, q_loc)


def cylinder_distance(P: np.ndarray, c: np.ndarray, r: np.ndarray, hz: np.ndarray):
    """Signed distance, outward normal and nearest point of P (m, 3) to vertical cylinders.

    Cylinders: centres c (m, 3) (axis midpoints), radii r (m,), half heights hz (m,).
    """
    x = P - c
    rho, u = _unit_rows(np.column_stack([x[:, 0], x[:, 1], np.zeros(len(x))]), fallback=(1.0, 0.0, 0.0))
    dr = rho - r
    dz = np.abs(x[:, 2]) - hz
    sz = np.where(x[:, 2] >= 0, 1.0, -1.0)
    # outside: nearest point clamps the radial and axial coordinates
    q_out = np.minimum(rho, r)[:, None] * u
    q_out[:, 2] = np.clip(x[:, 2], -hz, hz)
    out_d, out_n = _unit_rows(x - q_out)
    outside = (dr > 0) | (dz > 0)
    side = dr >= dz  # inside: the wall is nearer than a cap
    in_n = np.where(side[:, None], u, sz[:, None] * np.array([0.0, 0.0, 1.0]))
    q_in = x.copy()
    q_in[side, :2] = r[side, None] * u[side, :2]
    q_in[~side, 2] = sz[~side] * hz[~side]
    d = np.where(outside, out_d, np.maximum(dr, dz))
    n = np.where(outside[:, None], out_n, in_n)
    q = np.where(outside[:, None], q_out, q_in)
    return d, n, c + q


def box_signed_distance(P: np.ndarray, c: np.ndarray, R: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The distance of :func:`box_distance` alone, (...) m: no normal, no nearest point.

    P (..., m, 3) against boxes c (m, 3), R (m, 3, 3), half (m, 3): leading axes of P
    (rows of a trajectory, say) broadcast over the same m boxes.
    """
    g = np.abs(np.einsum("mji,...mj->...mi", R, P - c)) - half  # > 0 beyond a face pair
    out = np.maximum(g, 0.0)
    return np.where((g > 0).any(axis=-1), np.sqrt(np.einsum("...c,...c->...", out, out)), g.max(axis=-1))


def cylinder_signed_distance(P: np.ndarray, c: np.ndarray, r: np.ndarray, hz: np.ndarray) -> np.ndarray:
    """The distance of :func:`cylinder_distance` alone, (...) m: no normal, no nearest point.

    Outside, sqrt(max(rho - r, 0)^2 + max(|z| - h, 0)^2); inside, max(rho - r, |z| - h).
    P (..., m, 3) against cylinders c (m, 3), r (m,), hz (m,), as :func:`box_signed_distance`.
    """
    x = P - c
    dr = np.hypot(x[..., 0], x[..., 1]) - r
    dz = np.abs(x[..., 2]) - hz
    return np.where((dr > 0) | (dz > 0), np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0)), np.maximum(dr, dz))


def closest_on_triangles(P: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Nearest point of triangle (A, B, C)[m] to P[m] (Ericson, Real-Time Collision Detection 5.1.5), (m, 3)."""
    ab, ac, ap = B - A, C - A, P - A
    d1, d2 = np.einsum("mc,mc->m", ab, ap), np.einsum("mc,mc->m", ac, ap)
    bp = P - B
    d3, d4 = np.einsum("mc,mc->m", ab, bp), np.einsum("mc,mc->m", ac, bp)
    cp = P - C
    d5, d6 = np.einsum("mc,mc->m", ab, cp), np.einsum("mc,mc->m", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    safe = np.where(np.abs(denom) > 1e-300, denom, 1.0)
    v = vb / safe
    w = vc / safe
    # Ericson's regions are tested in the order A, B, AB, C, AC, BC, face; assigning in the
    # reverse order lets the first one that holds win.
    out = A + v[:, None] * ab + w[:, None] * ac

    def edge(mask, X, Y, num, den):
        t = num / np.where(np.abs(den) > 1e-300, den, 1.0)
        out[mask] = X[mask] + np.clip(t[mask], 0.0, 1.0)[:, None] * (Y - X)[mask]

    m_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    edge(m_bc, B, C, d4 - d3, (d4 - d3) + (d5 - d6))
    m_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    edge(m_ac, A, C, d2, d2 - d6)
    m_c = (d6 >= 0) & (d5 <= d6)
    out[m_c] = C[m_c]
    m_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    edge(m_ab, A, B, d1, d1 - d3)
    m_b = (d3 >= 0) & (d4 <= d3)
    out[m_b] = B[m_b]
    m_a = (d1 <= 0) & (d2 <= 0)
    out[m_a] = A[m_a]
    return out


def _barycentric(Q: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (m, 3) of points Q[m] in the planes of triangles (A, B, C)[m]."""
    v0, v1, v2 = B - A, C - A, Q - A
    d00, d01, d11 = (np.einsum("mc,mc->m", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("mc,mc->m", v2, v0), np.einsum("mc,mc->m", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.column_stack([1.0 - v - w, v, w])


def winding_numbers(P: np.ndarray, V: np.ndarray, F: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Generalised winding number of a closed triangle mesh at P (m, 3): about 1 inside, 0 outside.

    Sum of the solid angles of the triangles seen from each point (Van Oosterom and
    Strackee), divided by 4 pi.
    """
    out = np.empty(len(P))
    T = V[F]  # (F, 3 corners, 3 axes)
    per = max(1, chunk * 64 // max(len(F), 1))
    for s in range(0, len(P), per):
        X = T[None] - P[s : s + per, None, None, :]  # (p, F, 3, 3)
        ax, ay, az = X[..., 0, 0], X[..., 0, 1], X[..., 0, 2]
        bx, by, bz = X[..., 1, 0], X[..., 1, 1], X[..., 1, 2]
        cx, cy, cz = X[..., 2, 0], X[..., 2, 1], X[..., 2, 2]
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        num = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb
               + (bx * cx + by * cy + bz * cz) * la)
        out[s : s + per] = np.arctan2(num, den).sum(axis=1) / (2.0 * math.pi)
    return out


# ---- the obstacle set ---------------------------------------------------------------------


class ObstacleSet:
    """The static obstacles of a scenario: bounding spheres, exact queries, FCL objects.

    Built from a scenario (:meth:`from_scenario`) or, for spheres only, from centres and
    radii. ``centers`` (K, 3) and ``radii`` (K,) are the bounding spheres (the obstacles
    themselves when all are spheres), ``kind`` (K,) the shape codes, ``shapes`` the exact
    geometry.
    """

    def __init__(self, centers: np.ndarray, radii: np.ndarray, names: list[str] | None = None,
                 shapes: list[Shape] | None = None):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 3)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        K = len(self.radii)
        self.names = names or [f"O{k + 1}" for k in range(K)]
        self.shapes = shapes if shapes is not None else [Shape.sphere(c, r) for c, r in zip(self.centers, self.radii)]
        self.kind = np.array([s.kind for s in self.shapes], dtype=np.int8).reshape(K)
        self.all_spheres = bool(np.all(self.kind == SPHERE))
        self.non_spheres = np.flatnonzero(self.kind != SPHERE)
        self.max_radius = float(self.radii.max()) if K else 0.0
        # per-obstacle arrays the vectorised closed forms gather from
        self._origin = np.array([s.center for s in self.shapes], dtype=float).reshape(K, 3)
        self._rot = np.array([s.rotation for s in self.shapes], dtype=float).reshape(K, 3, 3)
        self._half = np.array([s.half for s in self.shapes], dtype=float).reshape(K, 3)
        self._kind64 = self.kind.astype(np.int64)
        self.has_mesh = bool(np.any(self.kind == MESH))
        self._fcl: dict[int, fcl.CollisionObject] = {}

    @functools.cached_property
    def _tree(self) -> cKDTree | None:
        """The KD-tree on the bounding-sphere centres (None without obstacles), built on first use."""
        from scipy.spatial import cKDTree

        return cKDTree(self.centers) if len(self.radii) else None

    @functools.cached_property
    def _probe(self) -> fcl.CollisionObject:
        """A point-sized FCL sphere that the mesh queries move around."""
        import fcl

        return fcl.CollisionObject(fcl.Sphere(POINT_RADIUS), fcl.Transform())

    @classmethod
    def from_scenario(cls, sc: Scenario) -> "ObstacleSet":
        """Build the set from a scenario's ``obstacles`` list (reads mesh files).

        Raises:
            ScenarioError: a mesh file that cannot be used (``obstacles[k].file``).
        """
        if not sc.obstacles:
            return cls(np.zeros((0, 3)), np.zeros(0), [])
        shapes = [shape_of(o, k) for k, o in enumerate(sc.obstacles)]
        bounds = [s.bounding_sphere() for s in shapes]
        return cls(
            np.array([c for c, _ in bounds]),
            np.array([r for _, r in bounds]),
            [o.name or f"O{k + 1}" for k, o in enumerate(sc.obstacles)],
            shapes,
        )

    def __len__(self) -> int:
        return len(self.radii)

    def nearest(self, points: np.ndarray, k: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest bounding-sphere centres to each point within ``reach`` + max radius.

        Returns (dist (P, k), index (P, k)); missing neighbours have index ``len(self)``.
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        tree = self._tree
        if tree is None:  # no obstacles: every neighbour is missing
            return np.full((len(P), k), np.inf), np.full((len(P), k), len(self), dtype=np.int64)
        d, idx = tree.query(P, k=k, distance_upper_bound=reach + self.max_radius)
        return np.asarray(d).reshape(len(P), k), np.asarray(idx).reshape(len(P), k)

    def bounding_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """Enclosing spheres of the obstacles: centres (K, 3), radii (K,), m."""
        return self.centers, self.radii

    # ---- exact queries ---------------------------------------------------------------------

    def surface_distance(self, points: np.ndarray, index) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance from points to obstacle surfaces, with normal and nearest point.

        Args:
            points: (P, 3) m.
            index: one obstacle index, or (P,) indices (one per point).
        Returns:
            distance (P,) (negative inside), unit outward normal (P, 3) (the gradient of the
            signed distance; at a point on the surface or inside, the normal of the nearest
            face), nearest surface point (P, 3).
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = np.broadcast_to(np.asarray(index, dtype=np.int64), (len(P),))
        shape_kernels = _compiled_shapes()
        if (shape_kernels is not None and len(P) <= COMPILED_QUERY_POINTS
                and (not len(idx) or (0 <= idx.min() and idx.max() < len(self.radii)))):
            # the closed forms below, compiled (the same doubles); meshes still go to FCL
            d, n, q = shape_kernels.surface_distance(np.ascontiguousarray(P), np.ascontiguousarray(idx),
                                                     self._kind64, self._origin, self._rot, self._half)
            if self.has_mesh:
                m = self.kind[idx] == MESH
                if m.any():
                    d[m], n[m], q[m] = self._mesh_distance(P[m], idx[m])
            return d, n, q
        return self.surface_distance_numpy(P, idx)

    def surface_distance_numpy(self, P: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`surface_distance` by NumPy's vectorised closed forms (P (P, 3) float, idx
        (P,) int64): the definition the compiled one (safeform.world.shape_kernels) follows
        to the bit, and the path under NUMBA_DISABLE_JIT=1."""
        d = np.empty(len(P))
        n = np.empty((len(P), 3))
        q = np.empty((len(P), 3))
        kind = self.kind[idx]
        for code in (SPHERE, BOX, CYLINDER, MESH):  # not np.unique: it imports numpy.ma (~7 ms)
            m = kind == code
            if not m.any():
                continue
            k = idx[m]
            if code == SPHERE:
                out = sphere_distance(P[m], self._origin[k], self._half[k, 0])
            elif code == BOX:
                out = box_distance(P[m], self._origin[k], self._rot[k], self._half[k])
            elif code == CYLINDER:
                out = cylinder_distance(P[m], self._origin[k], self._half[k, 0], self._half[k, 2])
            else:
                out = self._mesh_distance(P[m], k)
            d[m], n[m], q[m] = out
        return d, n, q

    def signed_distance(self, points: np.ndarray, index) -> np.ndarray:
        """The distance of :meth:`surface_distance` alone, (P,) m (negative inside).

        The same closed forms without the normal and the nearest point, which the limit
        checks do not need (about a third of the work for boxes and cylinders).
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = np.broadcast_to(np.asarray(index, dtype=np.int64), (len(P),))
        d = np.empty(len(P))
        kind = self.kind[idx]
        for code in (SPHERE, BOX, CYLINDER, MESH):
            m = kind == code
            if not m.any():
                continue
            k = idx[m]
            if code == SPHERE:
                d[m] = np.linalg.norm(P[m] - self._origin[k], axis=1) - self._half[k, 0]
            elif code == BOX:
                d[m] = box_signed_distance(P[m], self._origin[k], self._rot[k], self._half[k])
            elif code == CYLINDER:
                d[m] = cylinder_signed_distance(P[m], self._origin[k], self._half[k, 0], self._half[k, 2])
            else:
                d[m] = self._mesh_distance(P[m], k)[0]
        return d

    def signed_distance_rows(self, points: np.ndarray, index: np.ndarray) -> np.ndarray:
        """:meth:`signed_distance` of points (R, C, 3) to obstacles index (C,), (R, C) m.

        Column c holds R positions measured against the one obstacle index[c] (an agent's
        rows against an obstacle): the obstacle's parameters are gathered once per column,
        not once per point.
        """
        P = np.asarray(points, dtype=float)
        idx = np.asarray(index, dtype=np.int64).reshape(-1)
        R = P.shape[0]
        d = np.empty((R, len(idx)))
        kind = self.kind[idx]
        for code in (SPHERE, BOX, CYLINDER, MESH):
            m = np.flatnonzero(kind == code)
            if not len(m):
                continue
            k = idx[m]
            X = P[:, m]
            if code == SPHERE:
                d[:, m] = np.linalg.norm(X - self._origin[k], axis=2) - self._half[k, 0]
            elif code == BOX:
                d[:, m] = box_signed_distance(X, self._origin[k], self._rot[k], self._half[k])
            elif code == CYLINDER:
                d[:, m] = cylinder_signed_distance(X, self._origin[k], self._half[k, 0], self._half[k, 2])
            else:
                d[:, m] = self._mesh_distance(X.reshape(-1, 3), np.tile(k, R))[0].reshape(R, len(m))
        return d

    def clearance(self, points: np.ndarray, R_S: float) -> np.ndarray:
        """Distance from each point to each obstacle surface inflated by R_S, (P, K), m."""
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.empty((len(P), len(self)))
        for k in range(len(self)):
            out[:, k] = self.surface_distance(P, k)[0] - R_S
        return out

    def limit_distances(self, points: np.ndarray, R_S: float) -> tuple[np.ndarray, np.ndarray]:
        """The distance each obstacle's limit is stated in, (P, K), and that limit, (K,), m.

        Spheres: distance to the centre, limit R = R_O + R_S (the paper's Fig. 9 form, in
        closed form). Boxes, cylinders, meshes: signed distance to the exact surface,
        limit R_S. Either way distance - limit is the clearance.
        """
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        diff = P[:, None, :] - self.centers[None]
        dist = np.sqrt(np.einsum("pkc,pkc->pk", diff, diff))
        limit = np.where(self.kind == SPHERE, self.radii + R_S, R_S)
        for k in self.non_spheres:
            dist[:, k] = self.surface_distance(P, int(k))[0]
        return dist, limit

    def inside_mesh(self, points: np.ndarray, k: int) -> np.ndarray:
        """(P,) True where a point lies inside closed mesh obstacle k (winding number > 1/2).

        An open mesh has no inside: it is treated as a thin shell (all False).
        """
        s = self.shapes[k]
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.zeros(len(P), dtype=bool)
        if not s.watertight:
            return out
        V, F = s.mesh_arrays()
        near = np.all((P >= V.min(axis=0)) & (P <= V.max(axis=0)), axis=1)
        if near.any():  # outside the vertices' bounding box is outside
            out[near] = winding_numbers(P[near], V, F) > 0.5
        return out

    def _mesh_distance(self, P: np.ndarray, ks: np.ndarray):
        """Mesh rows of :meth:`surface_distance`: FCL finds the nearest triangle, the closed
        form gives the point on it, the winding number the sign."""
        import fcl

        dreq_nearest = _fcl_requests()[0]
        d = np.empty(len(P))
        n = np.empty((len(P), 3))
        q = np.empty((len(P), 3))
        for k in np.unique(ks):
            m = np.flatnonzero(ks == k)
            s = self.shapes[int(k)]
            obj = self._fcl_object(int(k))
            tri = np.empty(len(m), dtype=np.int64)
            for j, row in enumerate(m):
                self._probe.setTranslation(P[row])
                res = fcl.DistanceResult()
                fcl.distance(obj, self._probe, dreq_nearest, res)
                tri[j] = res.b1 if res.b1 >= 0 else res.b2
            V, F = s.mesh_arrays()
            A, B, C = (V[F[tri, c]] for c in range(3))
            qm = closest_on_triangles(P[m], A, B, C)
            dist, away = _unit_rows(P[m] - qm)
            face_n = np.cross(B - A, C - A)
            _, face_n = _unit_rows(face_n)
            # Sign: where the nearest point is inside a face (not on an edge or a vertex),
            # p - q is along that face's outward normal for a closed, outward-oriented mesh;
            # elsewhere the winding number decides.
            inside = np.zeros(len(m), dtype=bool)
            if s.watertight:
                bary = _barycentric(qm, A, B, C)
                interior = np.all(bary > 1e-9, axis=1) & (dist > 1e-12)
                inside[interior] = np.einsum("mc,mc->m", away[interior], face_n[interior]) < 0
                rest = ~interior
                if rest.any():
                    inside[rest] = self.inside_mesh(P[m][rest], int(k))
            # on the surface the direction p - q is undefined: use the face's normal
            away = np.where((dist <= 1e-12)[:, None], face_n, away)
            d[m] = np.where(inside, -dist, dist)
            n[m] = np.where(inside[:, None], -away, away)
            q[m] = qm
        return d, n, q

    # ---- exact geometry through python-fcl -------------------------------------------------

    def _fcl_object(self, k: int) -> fcl.CollisionObject:
        obj = self._fcl.get(k)
        if obj is None:
            import fcl

            obj = self._fcl[k] = fcl.CollisionObject(*self.shapes[k].fcl_geometry())
        return obj

    def fcl_objects(self, inflate: float = 0.0) -> list[fcl.CollisionObject]:
        """One FCL collision object per obstacle, the exact shape.

        ``inflate`` (m) grows spheres only: FCL has no Minkowski sum for boxes, cylinders
        or meshes, so for them compare a distance with R_S instead (``inflate`` must be 0).

        Raises:
            ValueError: ``inflate`` > 0 with a shape that is not a sphere.
        """
        import fcl

        if inflate and not self.all_spheres:
            raise ValueError("only spheres can be inflated in FCL; compare the distance to the exact shape with R_S")
        if inflate:
            return [fcl.CollisionObject(fcl.Sphere(float(r + inflate)), fcl.Transform(np.asarray(c, dtype=float)))
                    for c, r in zip(self.centers, self.radii)]
        return [self._fcl_object(k) for k in range(len(self))]

    def fcl_distance(self, points: np.ndarray, k: int) -> np.ndarray:
        """Signed distance (P,) from points to obstacle k computed with python-fcl, m.

        The independent reference of :meth:`surface_distance`: FCL's distance outside;
        inside a primitive, minus the penetration depth of FCL's contact; inside a closed
        mesh (winding number), minus the distance to the nearest triangle.
        """
        import fcl

        P = np.asarray(points, dtype=float).reshape(-1, 3)
        obj = self._fcl_object(k)
        probe = fcl.CollisionObject(fcl.Sphere(POINT_RADIUS), fcl.Transform())
        out = np.empty(len(P))
        for j, p in enumerate(P):
            probe.setTranslation(p)
            out[j] = fcl_signed_distance(probe, obj) + POINT_RADIUS
        if self.kind[k] == MESH:
            inside = self.inside_mesh(P, k)
            out[inside] = -np.abs(out[inside])
        return out


def fcl_signed_distance(o1: fcl.CollisionObject, o2: fcl.CollisionObject) -> float:
    """Distance between two FCL objects, negative (minus the penetration depth) on overlap.

    FCL's signed-distance mode is avoided (it hangs on some inputs); the unsigned
    distance plus a contact query is used instead. A body wholly inside a mesh does not
    touch its triangles: callers decide inside-ness of meshes themselves.
    """
    import fcl

    _, dreq, creq = _fcl_requests()
    d = fcl.distance(o1, o2, dreq, fcl.DistanceResult())
    if d > 0.0:
        return float(d)
    res = fcl.CollisionResult()
    if fcl.collide(o1, o2, creq, res):
        return -max((float(c.penetration_depth) for c in res.contacts), default=0.0)
    return max(float(d), 0.0)


def fcl_point(p: np.ndarray, radius: float = POINT_RADIUS) -> fcl.CollisionObject:
    """An FCL object for a point (or a ball of ``radius``) at ``p``."""
    import fcl

    return fcl.CollisionObject(fcl.Sphere(float(max(radius, POINT_RADIUS))), fcl.Transform(np.asarray(p, dtype=float)))


def fcl_segment(a: np.ndarray, b: np.ndarray, radius: float = POINT_RADIUS) -> fcl.CollisionObject:
    """An FCL capsule of ``radius`` around the segment from ``a`` to ``b``."""
    import fcl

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
    import fcl

    return fcl.collide(o1, o2, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
