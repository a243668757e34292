"""Nominal planners: they propose velocities, the safety filter decides.

``make_planner(scenario)`` returns the planner a scenario asks for (``planner.kind``),
looked up in ``PLANNERS`` (:data:`safeform.registry.PLANNERS`): the built-ins ``paper``
(the paper's method) and ``mpc``, and any that another package registers under the
``safeform.planners`` entry-point group. Each is imported only when asked for (``mpc``
needs casadi, and imports it only when it builds its QP).

Writing a planner: a class with ``name``, ``perturbs_leader``, ``reset(scenario, rng)``,
``step(obs) -> (n, 3)`` and ``target`` (see :class:`NominalPlanner`), optionally with its
own parameters as a pydantic model ``Params`` (given in the scenario as
``planner.<name>:``, read with ``scenario.planner.params(name)``).
:func:`safeform.testing.check_planner` checks a class against the contract.
"""

from __future__ import annotations

from safeform.registry import PLANNERS
from safeform.world.scenario import Scenario

from .base import NominalPlanner, Observation


def make_planner(scenario: Scenario) -> NominalPlanner:
    """Instantiate the planner named by ``scenario.planner.kind`` (not yet reset)."""
    return PLANNERS.load(scenario.planner.kind)()


def __getattr__(name: str):
    if name in ("PaperPlanner", "MPCPlanner"):
        return PLANNERS.load({"PaperPlanner": "paper", "MPCPlanner": "mpc"}[name])
    raise AttributeError(f"module 'planners' has no attribute {name!r}")


__all__ = ["MPCPlanner", "NominalPlanner", "Observation", "PaperPlanner", "PLANNERS", "make_planner"]
