"""Artificial potential fields: the traditional one and the paper's improved one (12)-(16).

Distances to obstacles are measured to the obstacle surface inflated by R_S (the paper's
Fig. 2 moves the QUAV's safety radius onto the obstacle and treats the QUAV as a point),
so the repulsion grows without bound as a QUAV approaches R = R_O + R_S (for a box,
cylinder or mesh: d_obs = distance to its exact surface - R_S, n1 its outward normal at
the nearest point; the planner gets both from ``ObstacleSet.surface_distance``). Measured to the
centre instead, the repulsion of k_rep = 0.0002 would be about 0.3 m/s at the safety
surface and could not keep the paper's "distance > 0.5 m".

Shapes: q (3,) or (P, 3) positions; the force functions return the same shape, in m/s
(the single-integrator model makes a force a velocity command).
"""

from __future__ import annotations

import numpy as np

# Surface distances below this are clipped: the field is singular at d_obs = 0 and a point
# that has reached it (possible without a safety filter) must not produce inf or NaN.
D_OBS_FLOOR = 1e-3


def attraction_potential(q: np.ndarray, goal: np.ndarray, k_att: float, d0: float) -> np.ndarray:
    """U_att of (12): quadratic within d0 of the goal, conical beyond it."""
    d = np.linalg.norm(q - goal, axis=-1)
    return np.where(d <= d0, 0.5 * k_att * d**2, d0 * k_att * d - 0.5 * k_att * d0**2)


def attraction_force(q: np.ndarray, goal: np.ndarray, k_att: float, d0: float) -> np.ndarray:
    """F_att of (13): k_att (q_goal - q), scaled by d0 / d_goal beyond d0."""
    diff = goal - q
    d = np.sqrt(np.sum(diff * diff, axis=-1, keepdims=True))
    scale = np.where(d <= d0, 1.0, d0 / np.maximum(d, 1e-300))
    return k_att * scale * diff


def traditional_attraction_potential(q: np.ndarray, goal: np.ndarray, k_att: float) -> np.ndarray:
    """Quadratic attraction 1/2 k_att d_goal^2 everywhere (the traditional APF)."""
    return 0.5 * k_att * np.sum((q - goal) ** 2, axis=-1)


def traditional_attraction_force(q: np.ndarray, goal: np.ndarray, k_att: float) -> np.ndarray:
    """k_att (q_goal - q): grows without bound far from the goal (shortcoming (1))."""
    return k_att * (goal - q)


def improved_repulsion_potential(d_obs: np.ndarray, d_goal: np.ndarray, k_rep: float, d_max: float) -> np.ndarray:
    """U_rep of (14): 1/2 k_rep (1/d_obs - 1/d_max)^2 d_goal^2 inside d_max, else 0."""
    d = np.maximum(d_obs, D_OBS_FLOOR)
    return np.where(d_obs <= d_max, 0.5 * k_rep * (1.0 / d - 1.0 / d_max) ** 2 * d_goal**2, 0.0)


def improved_repulsion_magnitudes(d_obs: np.ndarray, d_goal: np.ndarray, k_rep: float, d_max: float):
    """(F_rep1, F_rep2) of (16) with n = 2, zero outside d_max.

    F_rep1 acts along n1 (obstacle -> QUAV), F_rep2 along n2 (QUAV -> goal).
    """
    d = np.maximum(d_obs, D_OBS_FLOOR)
    inside = d_obs <= d_max
    g = 1.0 / d - 1.0 / d_max
    f1 = np.where(inside, k_rep * g * d_goal**2 / d**2, 0.0)
    f2 = np.where(inside, k_rep * g**2 * d_goal, 0.0)
    return f1, f2


def traditional_repulsion_potential(d_obs: np.ndarray, k_rep: float, d_max: float) -> np.ndarray:
    """Khatib's repulsion 1/2 k_rep (1/d_obs - 1/d_max)^2 inside d_max."""
    d = np.maximum(d_obs, D_OBS_FLOOR)
    return np.where(d_obs <= d_max, 0.5 * k_rep * (1.0 / d - 1.0 / d_max) ** 2, 0.0)


def traditional_repulsion_magnitude(d_obs: np.ndarray, k_rep: float, d_max: float) -> np.ndarray:
    """k_rep (1/d_obs - 1/d_max) / d_obs^2 along n1, zero outside d_max."""
    d = np.maximum(d_obs, D_OBS_FLOOR)
    return np.where(d_obs <= d_max, k_rep * (1.0 / d - 1.0 / d_max) / d**2, 0.0)


def repulsion_force(
    q: np.ndarray,
    goal: np.ndarray,
    d_obs: np.ndarray,
    n1: np.ndarray,
    k_rep: float,
    d_max: float,
    improved: bool,
) -> np.ndarray:
    """Total repulsion on P points from K obstacles.

    Args:
        q: (P, 3) positions; goal: (P, 3) each point's target.
        d_obs: (P, K) surface distances; n1: (P, K, 3) unit normals obstacle -> point.
        improved: the paper's (15)-(16) if True, else the traditional field.
    Returns:
        (P, 3) force, m/s. Entries beyond d_max (or +inf) contribute nothing.
    """
    inside = d_obs <= d_max
    d = np.maximum(d_obs, D_OBS_FLOOR)
    g = np.where(inside, 1.0 / d - 1.0 / d_max, 0.0)
    if not improved:
        return np.einsum("pk,pkc->pc", k_rep * g / d**2, n1)
    to_goal = goal - q
    d_goal = np.sqrt(np.einsum("pc,pc->p", to_goal, to_goal))
    n2 = to_goal / np.maximum(d_goal, 1e-12)[:, None]
    f1 = (k_rep * d_goal**2)[:, None] * g / d**2
    f2 = k_rep * d_goal * np.einsum("pk,pk->p", g, g)
    return np.einsum("pk,pkc->pc", f1, n1) + f2[:, None] * n2
