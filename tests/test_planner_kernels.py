"""The planner's compiled repulsion and attraction equal the readable definitions in apf.

(The consensus kernel is checked against planners.consensus in test_consensus.py.)
"""

from __future__ import annotations

import numpy as np
import pytest

from planners import apf
from planners.paper import PaperPlanner
from safeform.world.scenario import load_scenario


def dense_repulsion(pl: PaperPlanner, p: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """The whole (n, K + n) table through apf.repulsion_force, exact surfaces for shapes."""
    obs, R_S, n = pl.obstacles, pl.R_S, len(p)
    C = np.concatenate([obs.centers, p])
    R = np.concatenate([np.broadcast_to(obs.radii + R_S, (n, len(obs))),
                        np.where(np.eye(n, dtype=bool), -np.inf, 2 * R_S)], axis=1)
    diff = p[:, None, :] - C[None]
    dist = np.linalg.norm(diff, axis=2)
    d_obs = dist - R
    n1 = diff / np.maximum(dist, 1e-12)[..., None]
    for k in obs.non_spheres:
        sd, normal, _ = obs.surface_distance(p, np.full(n, k))
        d_obs[:, k] = sd - R_S
        n1[:, k] = normal
    return apf.repulsion_force(p, goals, d_obs, n1, pl.prm.k_rep, pl.prm.d_max, pl.improved)


@pytest.mark.parametrize("name", ["eleven_spheres", "box_corridor", "cylinder_forest", "mesh_obstacle"])
@pytest.mark.parametrize("apf_kind", ["improved", "traditional"])
def test_repulsion_matches_the_dense_definition(name, apf_kind):
    sc = load_scenario(f"scenarios/{name}.yaml").with_overrides(planner={"apf": apf_kind})
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    rng = np.random.default_rng(3)
    obs = pl.obstacles
    nonzero = 0
    for _ in range(30):
        # agents scattered near obstacles (inside d_max of some) and near each other
        k = rng.integers(len(obs), size=sc.n)
        p = obs.centers[k] + rng.normal(size=(sc.n, 3)) * (obs.radii[k, None] + 0.6)
        p[1] = p[0] + rng.normal(size=3) * 0.4
        goals = p + rng.uniform(-10, 10, (sc.n, 3))
        got = pl._repulsion(p, goals)
        want = dense_repulsion(pl, p, goals)
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        nonzero += int(np.any(np.abs(want) > 1e-6))
    assert nonzero >= 10  # the states must exercise the field


@pytest.mark.parametrize("improved", [True, False])
def test_attraction_matches_the_definition(improved):
    from planners import kernels

    rng = np.random.default_rng(9)
    q = rng.uniform(-10, 10, (50, 3))
    goals = q + rng.normal(size=(50, 3)) * rng.choice([0.1, 1.0, 10.0], size=(50, 1))
    goals[0] = q[0]  # at the goal
    want = apf.attraction_force(q, goals, 2.0, 2.0) if improved else apf.traditional_attraction_force(q, goals, 2.0)
    np.testing.assert_array_equal(kernels.attraction(q, goals, 2.0, 2.0, improved), want)
