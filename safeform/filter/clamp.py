"""The filters that make no safety claim: ``none`` (pass-through) and ``clamp`` (the paper's (20)-(21))."""

from __future__ import annotations

import numpy as np

from safeform.filter.base import FilterStep
from safeform.world.scenario import Scenario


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
