"""Compiled closed forms of :meth:`ObstacleSet.surface_distance` for spheres, boxes and vertical
cylinders (numba), the same doubles as the NumPy definitions in :mod:`safeform.world.geometry`.

``sphere_distance``, ``box_distance`` and ``cylinder_distance`` there are the readable
definitions; these loops do the same operations on one point at a time, in the same order,
without NumPy's per-call dispatch and per-kind masks (~0.15 ms a call, which the planner and
the filters pay every control step). Where NumPy reduces three terms, the sum is written as
its einsum sums them on this build: 'pc,pc->p' and 'mij,mj->mi' as (t0 + t2) + t1 (its
vectorised pairwise lanes), 'mji,mj->mi' in order (t0 + t1) + t2, each from +0 (so a zero
sum is +0: the ``+ 0.0``). ``tests/test_shape_kernels.py`` checks every double against the
definitions, inside, outside and on the surfaces; a NumPy that summed otherwise fails there.

Compiled on first use and cached beside this file; ``NUMBA_DISABLE_JIT=1`` runs them as
plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import config, njit

#: False under NUMBA_DISABLE_JIT=1: then geometry keeps NumPy's vectorised closed forms (these
#: loops as plain Python would be slow on a trajectory's points).
COMPILED = not bool(getattr(config, "DISABLE_JIT", False))
#: shape codes, as geometry's SPHERE, BOX, CYLINDER, MESH
SPHERE, BOX, CYLINDER, MESH = range(4)


@njit(cache=True)
def _unit3(w0, w1, w2, f0, f1, f2):
    """geometry._unit_rows of one row: the norm and the unit vector, (f0, f1, f2) where the
    norm is <= 1e-12."""
    norm = math.sqrt((w0 * w0 + w2 * w2) + w1 * w1)
    if norm <= 1e-12:
        return norm, f0, f1, f2
    s = norm if norm >= 1e-300 or norm != norm else 1e-300
    return norm, w0 / s, w1 / s, w2 / s


@njit(cache=True)
def np_min(a, b):
    """np.minimum of two floats (a NaN propagates)."""
    if a != a:
        return a
    return a if a <= b else b


@njit(cache=True)
def np_max(a, b):
    """np.maximum of two floats (a NaN propagates)."""
    if a != a:
        return a
    return a if a >= b else b


@njit(cache=True)
def _np_clip(x, lo, hi):
    """np.clip(x, lo, hi) of floats: minimum(maximum(x, lo), hi)."""
    return np_min(np_max(x, lo), hi)


@njit(cache=True)
def _sphere(P, c, r, out, row):
    """geometry.sphere_distance of one point P (3,) to the sphere (c (3,), r)."""
    dist, n0, n1, n2 = _unit3(P[0] - c[0], P[1] - c[1], P[2] - c[2], 0.0, 0.0, 1.0)
    out[row, 0] = dist - r
    out[row, 1] = n0
    out[row, 2] = n1
    out[row, 3] = n2
    out[row, 4] = c[0] + r * n0
    out[row, 5] = c[1] + r * n1
    out[row, 6] = c[2] + r * n2


@njit(cache=True)
def cylinder_surface(P, c, r, hz, out, row):
    """geometry.cylinder_distance of one point P (3,) to the vertical cylinder (axis midpoint
    c (3,), radius r, half height hz): out[row] = (distance, normal (3), nearest point (3))."""
    x0 = P[0] - c[0]
    x1 = P[1] - c[1]
    x2 = P[2] - c[2]
    rho, u0, u1, u2 = _unit3(x0, x1, 0.0, 1.0, 0.0, 0.0)
    dr = rho - r
    dz = abs(x2) - hz
    sz = 1.0 if x2 >= 0 else -1.0
    m = np_min(rho, r)
    q0 = m * u0
    q1 = m * u1
    q2 = _np_clip(x2, -hz, hz)
    out_d, o0, o1, o2 = _unit3(x0 - q0, x1 - q1, x2 - q2, 0.0, 0.0, 1.0)
    if (dr > 0) or (dz > 0):
        out[row, 0] = out_d
        out[row, 1] = o0
        out[row, 2] = o1
        out[row, 3] = o2
    else:
        out[row, 0] = np_max(dr, dz)
        if dr >= dz:  # the wall is nearer than a cap
            out[row, 1] = u0
            out[row, 2] = u1
            out[row, 3] = u2
            q0 = r * u0
            q1 = r * u1
            q2 = x2
        else:
            out[row, 1] = sz * 0.0
            out[row, 2] = sz * 0.0
            out[row, 3] = sz * 1.0
            q0 = x0
            q1 = x1
            q2 = sz * hz
    out[row, 4] = c[0] + q0
    out[row, 5] = c[1] + q1
    out[row, 6] = c[2] + q2


@njit(cache=True)
def box_surface(P, c, R, half, out, row):
    """geometry.box_distance of one point P (3,) to the box (centre c (3,), rotation R (3, 3),
    half extents (3,)): out[row] = (distance, normal (3), nearest point (3))."""
    w0 = P[0] - c[0]
    w1 = P[1] - c[1]
    w2 = P[2] - c[2]
    # local coordinates R^T (P - c)
    x0 = ((R[0, 0] * w0 + R[1, 0] * w1) + R[2, 0] * w2) + 0.0
    x1 = ((R[0, 1] * w0 + R[1, 1] * w1) + R[2, 1] * w2) + 0.0
    x2 = ((R[0, 2] * w0 + R[1, 2] * w1) + R[2, 2] * w2) + 0.0
    h0, h1, h2 = half[0], half[1], half[2]
    q0 = _np_clip(x0, -h0, h0)
    q1 = _np_clip(x1, -h1, h1)
    q2 = _np_clip(x2, -h2, h2)
    gap0 = h0 - abs(x0)
    gap1 = h1 - abs(x1)
    gap2 = h2 - abs(x2)
    if gap0 < 0 or gap1 < 0 or gap2 < 0:
        d, l0, l1, l2 = _unit3(x0 - q0, x1 - q1, x2 - q2, 0.0, 0.0, 1.0)
    else:
        # np.argmin: the first least gap (the first NaN, if any)
        a = 0
        best = gap0
        if best == best:
            if gap1 != gap1 or gap1 < best:
                a = 1
                best = gap1
            if best == best and (gap2 != gap2 or gap2 < best):
                a = 2
                best = gap2
        d = -best
        q0, q1, q2 = x0, x1, x2
        if a == 0:
            sgn = 1.0 if x0 >= 0 else -1.0
            q0 = sgn * h0
            l0, l1, l2 = sgn, 0.0, 0.0
        elif a == 1:
            sgn = 1.0 if x1 >= 0 else -1.0
            q1 = sgn * h1
            l0, l1, l2 = 0.0, sgn, 0.0
        else:
            sgn = 1.0 if x2 >= 0 else -1.0
            q2 = sgn * h2
            l0, l1, l2 = 0.0, 0.0, sgn
    out[row, 0] = d
    for i in range(3):
        out[row, 1 + i] = ((R[i, 0] * l0 + R[i, 2] * l2) + R[i, 1] * l1) + 0.0
        out[row, 4 + i] = c[i] + (((R[i, 0] * q0 + R[i, 2] * q2) + R[i, 1] * q1) + 0.0)


@njit(cache=True)
def surface_distance(points, index, kind, origin, rot, half):
    """ObstacleSet.surface_distance of points (P, 3) to obstacles index (P,): (P, 7), the signed
    distance, the outward normal (3) and the nearest surface point (3); ``kind``, ``origin``,
    ``rot``, ``half`` the set's per-obstacle arrays. Returns the distance (P,), the normal (P, 3)
    and the nearest point (P, 3); a mesh's rows are NaN (NumPy measures them)."""
    P = points.shape[0]
    out = np.empty((P, 7))
    for r in range(P):
        k = index[r]
        code = kind[k]
        if code == SPHERE:
            _sphere(points[r], origin[k], half[k, 0], out, r)
        elif code == BOX:
            box_surface(points[r], origin[k], rot[k], half[k], out, r)
        elif code == CYLINDER:
            cylinder_surface(points[r], origin[k], half[k, 0], half[k, 2], out, r)
        else:
            for j in range(7):
                out[r, j] = np.nan
    return out[:, 0].copy(), out[:, 1:4].copy(), out[:, 4:7].copy()
