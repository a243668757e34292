"""Lower bounds that the limits impose on the paper's two times.

Nothing can assemble or arrive faster than the per-axis acceleration and velocity limits
allow, whatever the planner. These bounds are printed beside the measured times.

``arrival_pass`` is a lower bound of ``arrival_time`` (first entry into the goal
tolerance, at any speed). ``arrival_stop`` (from rest to rest at the tolerance's edge) is
the lower bound of ``settled_time`` (``analysis.metrics``: from then on within the
tolerance at <= v_s = 0.1 m/s per axis). Strictly, settling ends at v_s, not at rest, and
a bang-bang axis that may end at v_s saves at most v_s / a - v_s^2 / (2 a v_max) on the
rest-to-rest time (0.098 s at a = 1 m/s^2, v_max = 3 m/s): settled_time >= arrival_stop
- v_s / a.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from safeform.analysis.metrics import ASSEMBLY_TOL
from safeform.barriers import rest_to_pass_time, rest_to_rest_time  # noqa: F401 - re-exported
from safeform.world.scenario import Scenario


@dataclass(frozen=True)
class LowerBounds:
    """Bounds in s, with the axis and agent that set them."""

    assembly_leader_steady: float
    assembly_leader_cooperating: float
    assembly_critical: str
    arrival_pass: float
    arrival_stop: float
    arrival_critical_axis: str

    def to_dict(self) -> dict:
        """Plain dict (JSON-ready)."""
        return asdict(self)


def lower_bounds(sc: Scenario) -> LowerBounds:
    """Assembly and arrival bounds for ``sc``.

    Assembly: follower i must change its position relative to the leader by
    Delta_i = (p_i(0) - p_0(0)) - o_i, per axis, to within the 0.05 m tolerance, starting
    and ending with equal velocities. The relative acceleration is at most a_max if the
    leader holds its velocity (``leader_steady``: 1 m at 1 m/s^2 takes 2 s), and at most
    2 a_max if the leader accelerates the opposite way and then brakes for the follower
    (``leader_cooperating``). Arrival: the leader's per-axis bang-bang profile from rest,
    either passing the goal (``pass``, a lower bound of ``arrival_time``) or stopping
    there (``stop``, the lower bound of ``settled_time``, to within v_s / a: see above).
    """
    a = np.asarray(sc.limits.a_max, float)
    vmax = np.asarray(sc.limits.v_max, float)
    P0, O, L = sc.p0, sc.offsets, sc.leader
    worst = (0.0, 0.0, "none")
    axes = "xyz"
    for i in range(sc.n):
        if i == L:
            continue
        delta = P0[i] - P0[L] - O[i]
        for c in range(3):
            d = max(abs(delta[c]) - ASSEMBLY_TOL, 0.0)
            t1 = rest_to_rest_time(d, a[c], 2 * vmax[c])
            t2 = rest_to_rest_time(d, 2 * a[c], 2 * vmax[c])
            if t1 > worst[0]:
                worst = (t1, t2, f"{sc.names[i]} along {axes[c]} ({abs(delta[c]):.3g} m)")
    D = np.abs(np.asarray(sc.goal, float) - P0[L])
    t_pass = [rest_to_pass_time(max(D[c] - sc.simulation.goal_tolerance, 0.0), a[c], vmax[c]) for c in range(3)]
    t_stop = [rest_to_rest_time(max(D[c] - sc.simulation.goal_tolerance, 0.0), a[c], vmax[c]) for c in range(3)]
    c_star = int(np.argmax(t_stop))
    return LowerBounds(
        assembly_leader_steady=worst[0],
        assembly_leader_cooperating=worst[1],
        assembly_critical=worst[2],
        arrival_pass=float(max(t_pass)),
        arrival_stop=float(max(t_stop)),
        arrival_critical_axis=f"{axes[c_star]} ({D[c_star]:.3g} m)",
    )
