"""Contract checkers for planners and filters, for safeform's tests and for yours.

A planner or filter that another package registers (see :mod:`safeform.registry`) can be
checked in that package's own CI::

    from safeform.testing import check_filter, check_planner
    from safeform.world import load_scenario

    sc = load_scenario("scenarios/six_formation.yaml")
    check_planner(MyPlanner, sc)        # raises AssertionError naming what is broken
    check_filter(MyFilter, sc)

Both are plain functions without pytest: a broken contract raises ``AssertionError``
(numpy's array comparisons raise it too), so they run under any test runner. Each gets
a fresh scenario per call: :func:`check_planner` makes the scenario's cached arrays
read-only to catch a planner that writes into them.

The planner contract (:class:`planners.base.NominalPlanner`): ``reset(scenario, rng)``
then ``step(obs) -> (n, 3)`` finite float velocities (m/s) that alias no input; a
``target`` of shape (3,) before and after every step; the same outputs from a fresh
instance and after ``reset`` with the same seed; outputs that depend on the observations
and the seed only; only the leader's perturbation (19), at most 2 lambda per axis, may
change with the seed; nothing it is given is modified.

The filter contract (:class:`safeform.filter.base.SafetyFilter`): a ``name``;
``reset(scenario)`` then ``step(p, v, v_nom) -> FilterStep`` with a finite (n, 3) float
velocity that aliases no input, a known status, non-negative slack, active rows,
iterations and solve time; the same outputs after reset and from a fresh instance.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from planners.base import NominalPlanner, Observation
from safeform.filter.base import STATUS_NAMES, FilterStep, SafetyFilter
from safeform.world.scenario import Scenario

__all__ = ["PLANNER_STEPS", "FILTER_STEPS", "PlannerRun", "check_filter", "check_planner", "closed_loop", "replay",
           "run_filter"]

#: Control steps each planner run of :func:`check_planner` takes.
PLANNER_STEPS = 50
#: Steps each filter run of :func:`check_filter` takes.
FILTER_STEPS = 60


def _frozen(a: Any) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


# ---- planners --------------------------------------------------------------------------------


@dataclass
class PlannerRun:
    """One checked planner run.

    Attributes:
        outputs: (steps, n, 3) nominal velocities, m/s.
        targets: (steps + 1, 3) the planner's target after reset, then after each step, m.
        observations: what the planner was given at each step.
    """

    outputs: np.ndarray
    targets: np.ndarray
    observations: list[Observation]


def _check_output(out: Any, n: int, k: int) -> None:
    assert isinstance(out, np.ndarray), f"step {k}: step() returned {type(out).__name__}"
    assert out.shape == (n, 3), f"step {k}: shape {out.shape}, expected {(n, 3)}"
    assert np.issubdtype(out.dtype, np.floating), f"step {k}: dtype {out.dtype}"
    assert np.all(np.isfinite(out)), f"step {k}: non-finite output {out}"


def _check_target(planner: Any, k: int) -> np.ndarray:
    tgt = np.asarray(planner.target)
    assert tgt.shape == (3,), f"step {k}: target shape {tgt.shape}"
    assert np.issubdtype(tgt.dtype, np.floating) and np.all(np.isfinite(tgt))
    return tgt.copy()


def closed_loop(planner: Any, sc: Scenario, seed: int, steps: int = PLANNER_STEPS) -> PlannerRun:
    """reset, then ``steps`` steps of a single-integrator loop with read-only inputs.

    The loop: p += dt * v_nom clipped per axis to v_max; the delayed positions come from a
    history of tau / dt steps (before t = 0 the agents sat at p0).
    """
    planner.reset(sc, np.random.default_rng(seed))
    n, dt, D = sc.n, sc.simulation.dt, sc.delay_steps
    v_max = np.asarray(sc.limits.v_max, dtype=float)
    p = _frozen(sc.p0)
    v = _frozen(np.zeros((n, 3)))
    history = [p]  # history[k] = p at step k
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
    return PlannerRun(np.array(outs), np.array(targets), observations)


def replay(planner: Any, sc: Scenario, seed: int, observations: list[Observation]) -> np.ndarray:
    """The same observations again (open loop), for comparing seeds; (steps, n, 3) m/s."""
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


def check_planner(planner_cls: Callable[[], Any], scenario: Scenario, seed: int = 0) -> PlannerRun:
    """Check one planner class against the contract on one scenario (see the module doc).

    Args:
        planner_cls: the class (or any callable that returns a new planner).
        scenario: a validated scenario; use a fresh one per call (its arrays are frozen).
        seed: the seed of the first runs (``seed + 1`` and ``seed + 7`` are also used).

    Returns:
        The first closed-loop run.

    Raises:
        AssertionError: the planner breaks the contract; the message says where.
    """
    sc = scenario
    planner = planner_cls()
    assert isinstance(planner.name, str) and planner.name, "the planner needs a non-empty str name"
    kept = _freeze_scenario_arrays(sc)
    dumped = sc.model_dump()

    run = closed_loop(planner, sc, seed)
    assert isinstance(planner, NominalPlanner), "the planner lacks a member of planners.base.NominalPlanner"
    assert run.outputs.shape == (PLANNER_STEPS, sc.n, 3)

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
    assert np.all(np.abs(other[:, sc.leader] - run.outputs[:, sc.leader]) <= 2 * lam + 1e-12), \
        "the seed changes the leader's output by more than the perturbation (19) allows"
    # without the perturbation the seed does not matter at all
    quiet = sc.with_overrides(planner={"lambda": 0.0})
    a = replay(planner_cls(), quiet, seed, run.observations)
    b = replay(planner_cls(), quiet, seed + 7, run.observations)
    np.testing.assert_array_equal(a, b)

    # nothing the planner was given has changed
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(sc, name), value, err_msg=f"scenario.{name} was modified")
    assert sc.model_dump() == dumped, "the scenario was modified"
    for obs in run.observations:
        assert not obs.p.flags.writeable and not obs.p_delayed.flags.writeable and not obs.v.flags.writeable
    return run


# ---- filters ---------------------------------------------------------------------------------


def _inputs(sc: Scenario, steps: int, seed: int = 0) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A deterministic sequence of read-only (p, v, v_nom) states near the scenario's start."""
    rng = np.random.default_rng(seed)
    p = sc.p0 + rng.normal(0.0, 0.05, sc.p0.shape)
    v = rng.uniform(-1.0, 1.0, (sc.n, 3))
    for _ in range(steps):
        v_nom = v + rng.normal(0.0, 0.5, v.shape)
        yield _frozen(p), _frozen(v), _frozen(v_nom)
        v = np.clip(v_nom, -1.0, 1.0)
        p = p + 1e-3 * v


def run_filter(flt: Any, sc: Scenario, steps: int = FILTER_STEPS) -> np.ndarray:
    """reset, then ``steps`` checked steps; the outputs, (steps, n, 3) m/s."""
    flt.reset(sc)
    outs = []
    for k, (p, v, v_nom) in enumerate(_inputs(sc, steps)):
        out = flt.step(p, v, v_nom)
        assert isinstance(out, FilterStep), f"step {k}: returned {type(out).__name__}"
        assert isinstance(out.v, np.ndarray) and out.v.shape == (sc.n, 3), f"step {k}: v shape"
        assert np.issubdtype(out.v.dtype, np.floating) and np.all(np.isfinite(out.v)), f"step {k}: v not finite"
        for given in (p, v, v_nom):
            assert not np.shares_memory(out.v, given), f"step {k}: output aliases an input"
        assert out.status in STATUS_NAMES, f"step {k}: unknown status {out.status}"
        assert out.slack >= 0 and out.iterations >= 0 and out.solve_time >= 0 and out.active >= 0
        outs.append(out.v.copy())
    return np.array(outs)


def check_filter(make_or_cls: Callable[[], Any], scenario: Scenario) -> np.ndarray:
    """Check a filter against the contract on one scenario (see the module doc).

    Args:
        make_or_cls: the filter class, or any callable that returns a new filter
            (e.g. ``lambda: make_filter("qp")``).
        scenario: a validated scenario (its ``filter`` section configures the filter).

    Returns:
        The first run's outputs, (FILTER_STEPS, n, 3) m/s.

    Raises:
        AssertionError: the filter breaks the contract; the message says where.
    """
    flt = make_or_cls()
    assert isinstance(flt, SafetyFilter) and isinstance(flt.name, str) and flt.name, \
        "the filter needs a non-empty str name, reset and step (safeform.filter.base.SafetyFilter)"
    first = run_filter(flt, scenario)
    np.testing.assert_array_equal(run_filter(flt, scenario), first, err_msg="reset does not restore the state")
    np.testing.assert_array_equal(run_filter(make_or_cls(), scenario), first, err_msg="a fresh instance differs")
    return first
