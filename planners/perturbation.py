"""Random perturbation (19) against local minima of the potential field."""

from __future__ import annotations

import numpy as np


def perturbation(u: np.ndarray, v_min: float, lam: float, rng: np.random.Generator) -> np.ndarray:
    """v_rand of (19) for one QUAV's command ``u`` (3,), m/s.

    Triggered when every component satisfies |u_c| < v_min (the paper writes v_c < v_min;
    a negative velocity is not small, so magnitudes are meant). Each component is then
    lambda (2 rand - 1), uniform in [-lambda, lambda]. Returns zeros otherwise.
    """
    if v_min > 0 and lam > 0 and abs(u[0]) < v_min and abs(u[1]) < v_min and abs(u[2]) < v_min:
        return lam * (2.0 * rng.random(3) - 1.0)
    return np.zeros(3)
