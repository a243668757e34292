"""Nominal planners: they propose velocities, the safety filter decides.

``make_planner(scenario)`` returns the planner a scenario asks for.
"""

from __future__ import annotations

from safeform.scenario import Scenario

from .base import NominalPlanner, Observation
from .mpc import MPCPlanner
from .paper import PaperPlanner

PLANNERS = {"paper": PaperPlanner, "mpc": MPCPlanner}


def make_planner(scenario: Scenario) -> NominalPlanner:
    """Instantiate the planner named by ``scenario.planner.kind`` (not yet reset)."""
    return PLANNERS[scenario.planner.kind]()


__all__ = ["MPCPlanner", "NominalPlanner", "Observation", "PaperPlanner", "PLANNERS", "make_planner"]
