"""The nominal-planner contract (planners/base.py), checked on every planner in PLANNERS.

``check_planner`` is in the spirit of Gymnasium's ``check_env``: it drives a planner with
a tiny single-integrator loop (p += dt * v_nom clipped per axis to v_max, the delayed
states read from a history of tau / dt steps) and checks the interface, the outputs, the
determinism and that the planner never writes into what it is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from planners import PLANNERS, NominalPlanner, Observation
from safeform.world.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {
    "eleven_spheres": ROOT / "scenarios" / "eleven_spheres.yaml",
    "six_formation": ROOT / "scenarios" / "six_formation.yaml",
}
STEPS = 50


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass
class Run:
    outputs: np.ndarray  # (STEPS, n, 3)
    targets: np.ndarray  # (STEPS + 1, 3): after reset, then after each step
    observations: list[Observation]


def _check_output(out, n: int, k: int) -> None:
    assert isinstance(out, np.ndarray), f"step {k}: step() returned {type(out).__name__}"
    assert out.shape == (n, 3), f"step {k}: shape {out.shape}, expected {(n, 3)}"
    assert np.issubdtype(out.dtype, np.floating), f"step {k}: dtype {out.dtype}"
    assert np.all(np.isfinite(out)), f"step {k}: non-finite output {out}"


def _check_target(planner, k: int) -> np.ndarray:
    tgt = np.asarray(planner.target)
    assert tgt.shape == (3,), f"step {k}: target shape {tgt.shape}"
    assert np.issubdtype(tgt.dtype, np.floating) and np.all(np.isfinite(tgt))
    return tgt.copy()


def closed_loop(planner, sc: Scenario, seed: int, steps: int = STEPS) -> Run:
    """reset, then ``steps`` steps of the single-integrator loop with read-only inputs."""
    planner.reset(sc, np.random.default_rng(seed))
    n, dt, D = sc.n, sc.simulation.dt, sc.delay_steps
    v_max = np.asarray(sc.limits.v_max, dtype=float)
    p = _frozen(sc.p0)
    v = _frozen(np.zeros((n, 3)))
    history = [p]  # history[k] = p at step k; before t = 0 the agents sat at p0
    outs, targets, observations = [], [_check_target(planner, -1)], []
    for k in range(steps):
        obs = Observation(k=k, t=k * dt, p=p, p_delayed=history[max(0, k - D)], v=v)
        out = planner.step(obs)
        _check_output(out, n, k)
        for given in (obs.p, obs.p_delayed, obs.v):
            assert not np.shares_memory(out, given), f"step {k}: the output aliases an input array"
        outs.append(np.array(out, copy=True))
        targets.append(_check_target(planner, k))
        observations.append(obs)
        v = _frozen(np.clip(out, -v_max, v_max))
        p = _frozen(p + dt * v)
        history.append(p)
    return Run(np.array(outs), np.array(targets), observations)


def replay(planner, sc: Scenario, seed: int, observations: list[Observation]) -> np.ndarray:
    """The same observations again (open loop), for comparing seeds."""
    planner.reset(sc, np.random.default_rng(seed))
    outs = []
    for obs in observations:
        out = planner.step(obs)
        _check_output(out, sc.n, obs.k)
        outs.append(np.array(out, copy=True))
    return np.array(outs)


def _freeze_scenario_arrays(sc: Scenario) -> dict[str, np.ndarray]:
    """Make the scenario's derived arrays read-only; return copies to compare later."""
    kept = {}
    for name in ("p0", "offsets", "adjacency", "laplacian"):
        arr = getattr(sc, name)
        kept[name] = arr.copy()
        arr.setflags(write=False)
    return kept


def check_planner(planner_cls, scenario: Scenario, seed: int = 0) -> Run:
    """Check one planner class against the contract on one scenario. Returns the run."""
    sc = scenario
    planner = planner_cls()
    assert isinstance(planner.name, str) and planner.name
    kept = _freeze_scenario_arrays(sc)
    dumped = sc.model_dump()

    run = closed_loop(planner, sc, seed)
    # (before reset, see test_target_exists_before_reset)
    assert isinstance(planner, NominalPlanner)
    assert run.outputs.shape == (STEPS, sc.n, 3)

    # same seed, same everything: a fresh instance, and the same instance after reset
    again = closed_loop(planner_cls(), sc, seed)
    np.testing.assert_array_equal(again.outputs, run.outputs)
    np.testing.assert_array_equal(again.targets, run.targets)
    reused = closed_loop(planner, sc, seed)
    np.testing.assert_array_equal(reused.outputs, run.outputs, err_msg="reset does not restore the state")
    # the outputs depend on the observations and the seed only (open loop = closed loop)
    np.testing.assert_array_equal(replay(planner_cls(), sc, seed, run.observations), run.outputs)

    # another seed: only the perturbation (19) may differ, i.e. the leader's row, by at
    # most 2 lambda per axis (each draw is in [-lambda, lambda])
    other = replay(planner_cls(), sc, seed + 1, run.observations)
    followers = [i for i in range(sc.n) if i != sc.leader]
    np.testing.assert_array_equal(other[:, followers], run.outputs[:, followers])
    lam = sc.planner.lambda_
    assert np.all(np.abs(other[:, sc.leader] - run.outputs[:, sc.leader]) <= 2 * lam + 1e-12)
    # without the perturbation the seed does not matter at all
    quiet = sc.with_overrides(planner={"lambda": 0.0})
    a = replay(planner_cls(), quiet, seed, run.observations)
    b = replay(planner_cls(), quiet, seed + 7, run.observations)
    np.testing.assert_array_equal(a, b)

    # nothing the planner was given has changed
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(sc, name), value, err_msg=f"scenario.{name} was modified")
    assert sc.model_dump() == dumped
    for obs in run.observations:
        assert not obs.p.flags.writeable and not obs.p_delayed.flags.writeable and not obs.v.flags.writeable
    return run


@pytest.fixture(params=sorted(SCENARIOS))
def scenario(request) -> Scenario:
    # a fresh Scenario per test: check_planner makes its cached arrays read-only
    return load_scenario(SCENARIOS[request.param])


@pytest.mark.parametrize("planner_name", sorted(PLANNERS))
def test_planner_contract(planner_name, scenario):
    run = check_planner(PLANNERS[planner_name], scenario)
    # the loop actually moved something (the checker is not vacuous)
    assert np.abs(run.outputs).max() > 0


@pytest.mark.parametrize("planner_name", sorted(n for n, c in PLANNERS.items() if c.perturbs_leader))
def test_seed_changes_only_the_perturbation(planner_name):
    # With v_min huge, (19) triggers on every step: two seeds must then differ, and only
    # in the leader's row.
    sc = load_scenario(SCENARIOS["eleven_spheres"]).with_overrides(planner={"v_min": 1e6})
    cls = PLANNERS[planner_name]
    run = check_planner(cls, sc, seed=3)
    other = replay(cls(), sc, 4, run.observations)
    diff = np.abs(other - run.outputs)
    assert diff[:, sc.leader].max() > 0
    assert diff[:, sc.leader].max() <= 2 * sc.planner.lambda_
    followers = [i for i in range(sc.n) if i != sc.leader]
    assert diff[:, followers].max() == 0


@pytest.mark.parametrize("planner_name", sorted(PLANNERS))
def test_make_planner_matches_registry(planner_name):
    from planners import make_planner

    sc = load_scenario(SCENARIOS["six_formation"])
    pl = make_planner(sc)
    assert isinstance(pl, PLANNERS[sc.planner.kind])
    pl.reset(sc, np.random.default_rng(0))
    assert isinstance(pl, NominalPlanner)


@pytest.mark.parametrize("planner_name", sorted(PLANNERS))
def test_target_exists_before_reset(planner_name):
    planner = PLANNERS[planner_name]()
    assert hasattr(planner, "target")
    assert isinstance(planner, NominalPlanner)


# ---- the checker itself catches broken planners --------------------------------------------


def _broken(kind: str):
    base = PLANNERS["paper"]

    class Broken(base):
        def reset(self, scenario, rng):
            super().reset(scenario, rng)
            if kind == "writes_scenario":
                self.offsets[1, 0] += 1.0

        def step(self, obs):
            out = super().step(obs)
            if kind == "writes_input":
                obs.p[0, 0] += 0.0
            elif kind == "aliases_input":
                return obs.p
            elif kind == "global_random":
                out[0, 0] += np.random.random() * 1e-9
            elif kind == "seeded_follower_noise":
                out[1] += 1e-6 * self.rng.random(3)
            elif kind == "int_output":
                return out.astype(int)
            elif kind == "nan_output":
                out[0, 0] = np.nan
            elif kind == "bad_shape":
                return out[:, :2]
            return out

    return Broken


@pytest.mark.parametrize(
    "kind",
    ["writes_scenario", "writes_input", "aliases_input", "global_random", "seeded_follower_noise",
     "int_output", "nan_output", "bad_shape"],
)
def test_checker_catches_broken_planners(kind):
    sc = load_scenario(SCENARIOS["six_formation"])
    with pytest.raises((AssertionError, ValueError)):
        check_planner(_broken(kind), sc)
