"""The compiled surface distances (safeform.world.shape_kernels) are NumPy's closed forms to the bit.

``ObstacleSet.surface_distance`` runs compiled; ``surface_distance_numpy`` is the readable
definition (geometry's sphere_distance, box_distance, cylinder_distance). Every double of the
distance, the normal and the nearest point must agree, also the sign of a zero: the planner's
and the filters' rows are built from them, and the campaign's flights must not change.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from safeform.world import geometry, shape_kernels  # noqa: F401 - loads numba: surface_distance runs compiled
from safeform.world.geometry import ObstacleSet, Shape
from safeform.world.scenario import load_scenario

pytestmark = pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="the compiled path is off")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float).reshape(len(a), -1).view(np.int64)


def _world(rng: np.random.Generator) -> ObstacleSet:
    shapes = []
    for k in range(60):
        c = rng.uniform(-3, 3, 3)
        if k % 3 == 0:
            shapes.append(Shape.cylinder(c, rng.uniform(0.1, 1.5), rng.uniform(0.5, 8)))
        elif k % 3 == 1:  # upright (yawed) and tilted boxes
            rpy = tuple(rng.uniform(-3, 3, 3)) if k % 2 else (0.0, 0.0, float(rng.uniform(-3, 3)))
            shapes.append(Shape.box(c, rng.uniform(0.2, 3, 3), rpy=rpy))
        else:
            shapes.append(Shape.sphere(c, rng.uniform(0.1, 2)))
    bounds = [s.bounding_sphere() for s in shapes]
    return ObstacleSet(np.array([c for c, _ in bounds]), np.array([r for _, r in bounds]), None, shapes)


def _points(obs: ObstacleSet, rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Points outside, inside, at the centre (a degenerate normal), on the axis and on a face or cap."""
    idx = rng.integers(0, len(obs), m)
    P = rng.uniform(-6, 6, (m, 3))
    c, half = obs._origin[idx], obs._half[idx]
    P[0::5] = c[0::5]  # at the centre
    P[1::5] = c[1::5] + rng.uniform(-1, 1, (len(P[1::5]), 3)) * 0.5 * half[1::5]  # inside
    P[2::5, :2] = c[2::5, :2]  # on a cylinder's axis
    P[3::5] = c[3::5] + np.array([0.0, 0.0, 1.0]) * half[3::5, 2:3]  # on the top face or cap
    return P, idx


def test_compiled_surface_distance_is_numpy_to_the_bit():
    assert geometry._compiled_shapes() is shape_kernels  # the compiled path is the one measured
    rng = np.random.default_rng(3)
    obs = _world(rng)
    for m in (1, 2, 3, 7, 64, 301):
        P, idx = _points(obs, rng, m)
        got = obs.surface_distance(P, idx)
        want = obs.surface_distance_numpy(P, idx)
        for g, w in zip(got, want):
            assert g.shape == w.shape and g.flags.c_contiguous
            np.testing.assert_array_equal(_bits(g), _bits(w))


def test_one_index_for_every_point_and_non_finite_points_match_numpy():
    obs = _world(np.random.default_rng(5))
    P = np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 2.0], [0.0, -np.inf, 0.0], [1e200, 1e200, 0.0]])
    for k in range(len(obs)):
        got = obs.surface_distance(P, k)
        with np.errstate(invalid="ignore"):  # NumPy's definition divides inf by inf
            want = obs.surface_distance_numpy(P, np.full(len(P), k))
        for g, w in zip(got, want):
            np.testing.assert_array_equal(_bits(g), _bits(w))


def test_out_of_range_indices_still_raise():
    obs = _world(np.random.default_rng(6))
    with pytest.raises(IndexError):
        obs.surface_distance(np.zeros((2, 3)), np.array([0, len(obs)]))


def test_meshes_are_still_measured_by_numpy():
    sc = load_scenario("scenarios/mesh_obstacle.yaml")
    obs = ObstacleSet.from_scenario(sc)
    assert obs.has_mesh
    rng = np.random.default_rng(2)
    P = obs.centers[rng.integers(len(obs), size=40)] + rng.normal(size=(40, 3))
    idx = rng.integers(len(obs), size=40)
    for g, w in zip(obs.surface_distance(P, idx), obs.surface_distance_numpy(P, idx)):
        np.testing.assert_array_equal(_bits(g), _bits(w))
