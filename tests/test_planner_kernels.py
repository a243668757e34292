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


def _campaign_planner(kind: str, seed: int, agents: int) -> PaperPlanner:
    from safeform.world.generate import GenerateParams, generate_scenario
    from safeform.world.scenario import scenario_from_dict

    sc = scenario_from_dict(generate_scenario(GenerateParams(kind=kind, seed=seed, density=12.0, agents=agents,
                                                             formation="grid", length=20.0)))
    sc = sc.with_overrides(planner={"limit_aware": True, "subgoal_clearance": 1.0})
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    return pl


@pytest.mark.parametrize("kind", ["forest", "urban", "spheres"])
def test_compiled_obstacle_braking_is_the_numpy_definition_to_the_bit(kind):
    """(A4): kernels.braking_table and kernels.obstacle_braking give the doubles of
    PaperPlanner._obstacle_braking_reference, at states near and among the obstacles."""
    pl = _campaign_planner(kind, seed=4, agents=12)
    obs = pl.obstacles
    rng = np.random.default_rng(11)
    braked = 0
    for _ in range(40):
        k = rng.integers(len(obs), size=pl.sc.n)
        p = obs.centers[k] + rng.normal(size=(pl.sc.n, 3)) * (obs.radii[k, None] + 0.8)
        p[:, 2] = np.where(rng.random(pl.sc.n) < 0.5, p[:, 2], 1.5)  # many at the flight altitude
        v = rng.uniform(-3, 3, (pl.sc.n, 3))
        v[rng.random((pl.sc.n, 3)) < 0.1] = 0.0
        h, nrm, reach = pl._braking_table(p)
        h_ref, nrm_ref, reach_ref = pl._braking_table_reference(p)
        assert reach == reach_ref
        np.testing.assert_array_equal(h.view(np.int64), h_ref.view(np.int64))
        np.testing.assert_array_equal(nrm.view(np.int64), nrm_ref.view(np.int64))
        got = pl._obstacle_braking(p, v)
        want = pl._obstacle_braking_reference(p, v)
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
        braked += int(np.any(got != v))
    assert braked >= 10  # the states must exercise the braking


@pytest.mark.parametrize("kind", ["forest", "urban"])
def test_compiled_exact_repulsion_table_is_numpy_to_the_bit(kind):
    """kernels.exact_table gives _exact_repulsion the doubles of its NumPy table
    (np.unique, ObstacleSet.surface_distance), so the repulsion is bit for bit the same."""
    pl = _campaign_planner(kind, seed=7, agents=10)
    obs = pl.obstacles
    rng = np.random.default_rng(12)
    pushed = 0
    for _ in range(30):
        k = rng.integers(len(obs), size=pl.sc.n)
        p = obs.centers[k] + rng.normal(size=(pl.sc.n, 3)) * (obs.radii[k, None] + 0.5)
        p[:, 2] = 1.5
        goals = p + rng.uniform(-10, 10, (pl.sc.n, 3))
        assert pl._compiled_shapes
        got = pl._exact_repulsion(p, goals)
        pl._compiled_shapes = False
        want = pl._exact_repulsion(p, goals)
        pl._compiled_shapes = True
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
        pushed += int(np.any(np.abs(want) > 1e-6))
    assert pushed >= 10


@pytest.mark.parametrize("kind", ["forest", "urban"])
def test_compiled_slide_is_the_numpy_definition_to_the_bit(kind):
    """(A12): kernels.slide gives the doubles of PaperPlanner._slide_reference, inside the
    route's grid and outside it (no direction there)."""
    pl = _campaign_planner(kind, seed=3, agents=10)
    assert pl._route is not None and pl._route.towards is not None
    obs = pl.obstacles
    rng = np.random.default_rng(13)
    slid = 0
    for t in range(30):
        k = rng.integers(len(obs), size=pl.sc.n)
        p = obs.centers[k] + rng.normal(size=(pl.sc.n, 3)) * (obs.radii[k, None] + 0.5)
        p[:, 2] = 1.5 if t % 3 else p[:, 2] + rng.normal(size=pl.sc.n) * 20.0  # some beyond the grid
        F = pl._repulsion(p, pl._target + pl.offsets, agents=False)
        F[rng.random(pl.sc.n) < 0.2] = 0.0
        got = pl._slide(p, F)
        want = pl._slide_reference(p, F)
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
        slid += int(np.any(np.abs(want) > 1e-6))
    assert slid >= 10
