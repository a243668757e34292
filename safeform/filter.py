"""The filter stage between nominal planner and dynamics, and its simple members.

Contract (checked for every filter by ``tests/test_filter_contract.py``):
``reset(scenario)`` once, then ``step(p, v, v_nom) -> FilterStep`` every control period
with positions p (n, 3) m, the velocity applied in the previous step v (n, 3) m/s and the
nominal velocity v_nom (n, 3) m/s. The returned velocity is applied for the next dt.

Filters here: ``none`` (pass-through) and ``clamp`` (the paper's (20)-(21)). The OSQP
safety filter lives in :mod:`safeform.qp`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .scenario import Scenario

#: Filter status codes recorded per step.
STATUS_OK = 0  #: the output was certified (or the filter makes no claim: none, clamp)
STATUS_SLACK = 1  #: the QP needed slack: the step keeps the boxes but is not certified
STATUS_FALLBACK = 2  #: the solver failed; strongest braking inside the acceleration box
STATUS_NAMES = {STATUS_OK: "ok", STATUS_SLACK: "slack", STATUS_FALLBACK: "fallback"}


@dataclass(slots=True)
class FilterStep:
    """What a filter returns for one step.

    Attributes:
        v: (n, 3) velocity to apply, m/s.
        status: one of the STATUS_* codes.
        slack: total slack used (m, in the rows' units), 0 when certified.
        active: number of safety rows active (binding) at the solution.
        iterations: solver iterations (0 for filters without a solver).
        solve_time: solver time, s (0 for filters without a solver).
    """

    v: np.ndarray
    status: int = STATUS_OK
    slack: float = 0.0
    active: int = 0
    iterations: int = 0
    solve_time: float = 0.0


@runtime_checkable
class SafetyFilter(Protocol):
    """A per-step filter: nominal velocities in, applied velocities out."""

    name: str

    def reset(self, scenario: Scenario) -> None:
        """Prepare for a run of ``scenario``."""

    def step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """Return the velocities to apply for the next dt."""


class NoFilter:
    """Apply the nominal velocity as it is (no limits at all)."""

    name = "none"

    def reset(self, scenario: Scenario) -> None:
        """Nothing to prepare."""

    def step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """Return ``v_nom`` unchanged."""
        return FilterStep(v=np.array(v_nom, dtype=float))


class ClampFilter:
    """The paper's velocity and acceleration constraint, eqs (20)-(21), per axis.

    Two readings of (20) are offered (``filter.clamp_reading``):

    * ``physical``: Delta v = v_nom(t) - v(t-1), the change from the velocity actually
      applied; the applied velocity then moves by at most a_max dt per step. This is a
      true acceleration limit and the default.
    * ``literal``: v(t) and v(t-1) in (20) are the planner's commands at two samples, so
      the applied velocity is v_nom(t-1) + clip(v_nom(t) - v_nom(t-1), +-a dt). The limit
      then bounds only how fast the *command* changes, not the applied velocity: after
      the first step the applied velocity jumps to the command (from rest to several
      m/s in one millisecond) and follows it whenever the command is smooth.
    """

    name = "clamp"

    def reset(self, scenario: Scenario) -> None:
        """Read the limits and the reading of (20)."""
        lim = scenario.limits
        dt = scenario.simulation.dt
        self.v_max = np.asarray(lim.v_max, dtype=float)
        self.dv_max = np.asarray(lim.a_max, dtype=float) * dt
        self.literal = scenario.filter.clamp_reading == "literal"
        self._prev_cmd = np.zeros((scenario.n, 3))

    def step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """Rate-limit then saturate, per axis."""
        # (20): Delta v from the reference; (21): move by at most a dt, then clip to v_max.
        ref = self._prev_cmd if self.literal else v
        v0 = ref + np.clip(v_nom - ref, -self.dv_max, self.dv_max)
        if self.literal:
            self._prev_cmd = np.array(v_nom, dtype=float)
        return FilterStep(v=np.clip(v0, -self.v_max, self.v_max))


def make_filter(kind: str):
    """The filter named ``kind`` (``qp``, ``clamp`` or ``none``), not yet reset."""
    if kind == "none":
        return NoFilter()
    if kind == "clamp":
        return ClampFilter()
    if kind == "qp":
        from .qp import QPFilter

        return QPFilter()
    raise ValueError(f"unknown filter {kind!r}; choose qp, clamp or none")
