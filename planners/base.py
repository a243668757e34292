"""The nominal-planner contract: a small reset/step interface every planner keeps.

A planner proposes velocities; it never integrates, filters, logs or plots. The loop in
``safeform.sim.loop`` calls ``reset`` once and ``step`` every control period.
``tests/test_planner_contract.py`` runs one checker against every planner.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safeform.world.scenario import Scenario


@dataclass(frozen=True)
class Observation:
    """What a planner sees at one control step.

    Attributes:
        k: step index (t = k dt).
        t: time, s.
        p: (n, 3) positions now, m (local sensing: each QUAV knows where it is).
        p_delayed: (n, 3) positions at t - tau, m (what arrives over the network, and
            what the delayed protocols act on).
        v: (n, 3) velocities applied during the previous step, m/s.
    """

    k: int
    t: float
    p: np.ndarray
    p_delayed: np.ndarray
    v: np.ndarray


@runtime_checkable
class NominalPlanner(Protocol):
    """A formation planner: scenario in at reset, nominal velocities out at each step."""

    name: str
    #: True if the leader's command carries the seeded perturbation (19); a planner
    #: without it must give the same outputs for every seed.
    perturbs_leader: bool

    def reset(self, scenario: Scenario, rng: np.random.Generator) -> None:
        """Prepare for a new run of ``scenario``; all randomness comes from ``rng``."""

    def step(self, obs: Observation) -> np.ndarray:
        """Return the nominal velocities, shape (n, 3), m/s, for this step."""

    @property
    def target(self) -> np.ndarray:
        """The point the leader is heading for now (sub-goal or final goal), shape (3,)."""
