"""Barrier functions of the safety filter: h and its Jacobian, batched.

Each class evaluates many barriers at once and returns ``h`` (m,) and a unit direction
``n`` (m, 3) with the convention of the rows the filter builds:

* ObstacleBarriers, h = distance(p_i, obstacle k) - R_S, dh/dp_i = n: for a sphere
  ||p_i - c_k|| - R_O - R_S (closed form), for a box, cylinder or mesh the signed distance
  to the exact surface (``ObstacleSet.surface_distance``) with n the outward normal at the
  nearest point q, so the row is the half-space n . (p + dp - q) >= ... about q. The
  (signed) distance to a convex set is convex, so h(p + dp) >= h(p) + n . dp: the linear
  row is a lower bound and a step that satisfies it cannot enter the obstacle. That holds
  for spheres, boxes, cylinders and convex meshes; for a non-convex mesh the row is only
  the local first-order barrier (the audit still checks the exact shape).
* SeparationBarriers, h = ||p_i - p_j|| - 2 R_S, dh/dp_i = n, dh/dp_j = -n (n from j to i);
  the norm is convex, so the same lower-bound argument holds.
* RangeBarriers, h = R_C - ||p_i - p_j||, dh/dp_i = -n, dh/dp_j = n. Here the linearisation
  is not a bound (||.|| is convex, R_C - ||.|| concave); the filter uses the sufficient row
  of SPEC.md built on R_C^2 - ||d||^2 instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safeform.world.geometry import SPHERE, ObstacleSet


@dataclass(frozen=True)
class BarrierValues:
    """h (m,) in metres and unit directions n (m, 3); ``dist`` (m,) is the raw distance."""

    h: np.ndarray
    n: np.ndarray
    dist: np.ndarray


def _unit(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dist = np.sqrt(np.einsum("mc,mc->m", d, d))
    n = d / np.maximum(dist, 1e-12)[:, None]
    n[dist <= 1e-12] = (0.0, 0.0, 1.0)
    return dist, n


class ObstacleBarriers:
    """Agent-versus-obstacle clearance h = distance(p_i, obstacle k) - R_S, any shape.

    ``dist`` is the distance to the sphere's centre for spheres (h = dist - R_O - R_S) and
    the signed distance to the exact surface for the other shapes (h = dist - R_S).
    """

    def __init__(self, obstacles: ObstacleSet, R_S: float):
        self.obstacles = obstacles
        self.R_S = R_S

    def evaluate(self, p: np.ndarray, agent: np.ndarray, obstacle: np.ndarray) -> BarrierValues:
        """Barriers for the (agent, obstacle) index pairs (m,); p is (n, 3)."""
        agent = np.asarray(agent, dtype=int)
        obstacle = np.asarray(obstacle, dtype=int)
        obs = self.obstacles
        dist, n = _unit(p[agent] - obs.centers[obstacle])
        h = dist - obs.radii[obstacle] - self.R_S
        ex = np.flatnonzero(obs.kind[obstacle] != SPHERE)
        if len(ex):
            sd, n[ex], _ = obs.surface_distance(p[agent[ex]], obstacle[ex])
            dist[ex] = sd
            h[ex] = sd - self.R_S
        return BarrierValues(h=h, n=n, dist=dist)


class SeparationBarriers:
    """Pair separation h = ||p_i - p_j|| - 2 R_S; n points from j to i."""

    def __init__(self, R_S: float):
        self.R_S = R_S

    def evaluate(self, p: np.ndarray, i: np.ndarray, j: np.ndarray) -> BarrierValues:
        """Barriers for the pairs (i, j); p is (n, 3)."""
        dist, n = _unit(p[i] - p[j])
        return BarrierValues(h=dist - 2 * self.R_S, n=n, dist=dist)


class RangeBarriers:
    """Communication range h = R_C - ||p_i - p_j||; n points from j to i."""

    def __init__(self, R_C: float):
        self.R_C = R_C

    def evaluate(self, p: np.ndarray, i: np.ndarray, j: np.ndarray) -> BarrierValues:
        """Barriers for the pairs (i, j); p is (n, 3)."""
        dist, n = _unit(p[i] - p[j])
        return BarrierValues(h=self.R_C - dist, n=n, dist=dist)


def braking_speed(h: np.ndarray, a: float, dt: float) -> np.ndarray:
    """Largest closing speed (m/s) from which braking at ``a`` stops within ``h`` (m).

    With one more step at speed c and then a deceleration of a per step of dt, the
    distance covered is about c dt + c^2 / (2a) + c dt / 2; solving for c gives
    c = -1.5 a dt + sqrt((1.5 a dt)^2 + 2 a h). Zero for h <= 0.
    """
    k = 1.5 * a * dt
    return -k + np.sqrt(k * k + 2.0 * a * np.maximum(h, 0.0))


# ---- bang-bang kinematics (the lower bounds, and planners' initial guesses) ------------


def rest_to_rest_time(d: float, a: float, v: float) -> float:
    """Shortest time to move ``d`` (m) from rest to rest with |acc| <= a, |vel| <= v."""
    d = abs(d)
    if d <= v * v / a:
        return 2.0 * math.sqrt(d / a)
    return d / v + v / a


def rest_to_pass_time(d: float, a: float, v: float) -> float:
    """Shortest time to cover ``d`` (m) from rest, not stopping at the end."""
    d = abs(d)
    if d <= v * v / (2 * a):
        return math.sqrt(2.0 * d / a)
    return v / a + (d - v * v / (2 * a)) / v
