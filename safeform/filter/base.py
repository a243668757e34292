"""The filter stage between nominal planner and dynamics: its contract and statuses.

Contract (checked for every filter by ``tests/test_filter_contract.py``):
``reset(scenario)`` once, then ``step(p, v, v_nom) -> FilterStep`` every control period
with positions p (n, 3) m, the velocity applied in the previous step v (n, 3) m/s and the
nominal velocity v_nom (n, 3) m/s. The returned velocity is applied for the next dt.

The members are registered by name (:mod:`safeform.filter`): ``none`` and ``clamp`` (the
paper's (20)-(21)) in :mod:`safeform.filter.clamp`, ``qp`` (the OSQP safety filter) in
:mod:`safeform.filter.qp`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safeform.world.scenario import Scenario

#: Filter status codes recorded per step.
STATUS_OK = 0  #: the output was certified (or the filter makes no claim: none, clamp)
STATUS_SLACK = 1  #: the QP needed slack: the step keeps the boxes but is not certified
STATUS_FALLBACK = 2  #: the solver failed; strongest braking inside the acceleration box
STATUS_NAMES = {STATUS_OK: "ok", STATUS_SLACK: "slack", STATUS_FALLBACK: "fallback"}

#: Why a step fell back (``FilterStep.reason``, the record's ``filter_reason``); 0 on
#: every other step.
REASON_NONE = 0
REASON_SOLVER_STATUS = 1  #: OSQP stopped with a status that is not a usable solution
REASON_SOLVER_ERROR = 2  #: OSQP refused the problem (setup, update or solve raised its error)
REASON_NON_FINITE = 3  #: OSQP returned a non-finite iterate
REASON_UNFINISHED = 4  #: OSQP stopped early and the exact re-check did not certify its iterate
REASON_NOMINAL = 5  #: the nominal velocity was not finite
REASON_OVERSPEED = 6  #: |v_prev| > v_max on some axis: braking back towards the box at a_max
REASON_INFEASIBLE = 7  #: qp-distributed: an agent's local QP had no solution even with its hard rows alone
REASON_STALE = 8  #: qp-distributed: a pair heard nothing for longer than the filter keeps history
REASON_NAMES = {REASON_NONE: "", REASON_SOLVER_STATUS: "solver_status", REASON_SOLVER_ERROR: "solver_error",
                REASON_NON_FINITE: "non_finite_solution", REASON_UNFINISHED: "unfinished_solve",
                REASON_NOMINAL: "non_finite_nominal", REASON_OVERSPEED: "overspeed",
                REASON_INFEASIBLE: "local_qp_infeasible", REASON_STALE: "stale_messages"}


class FilterInputError(RuntimeError):
    """A filter was given a state it cannot filter (a non-finite position or velocity).

    The closed loop never makes one, so this is an internal error, not bad input: it is
    not a :class:`safeform.errors.SafeformError` and the command line reports it as one.
    """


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
        reason: why the step fell back, one of the REASON_* codes (REASON_NONE unless
            ``status`` is STATUS_FALLBACK).
    """

    v: np.ndarray
    status: int = STATUS_OK
    slack: float = 0.0
    active: int = 0
    iterations: int = 0
    solve_time: float = 0.0
    reason: int = REASON_NONE


@runtime_checkable
class SafetyFilter(Protocol):
    """A per-step filter: nominal velocities in, applied velocities out."""

    name: str

    def reset(self, scenario: Scenario) -> None:
        """Prepare for a run of ``scenario``."""

    def step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """Return the velocities to apply for the next dt."""
