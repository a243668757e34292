"""A whole-flight minimum-time formation plan for all agents together (casadi + IPOPT).

Not in the paper: the planner a control engineer would write when the whole mission is
known in advance (issue #13, "formation at the limits"). It plans once, at ``reset``,
and is then tracked (``planners.tracking``) with delay compensation.

Model (per agent i, per axis): a double integrator with piecewise-constant acceleration
a_k on interval k of length h, exact discretisation

    p_{k+1} = p_k + h v_k + h^2 / 2 a_k,      v_{k+1} = v_k + h a_k.

Two phases on one grid: N_a intervals of h_a = t_a / N_a (assembly), then N_f intervals
of h_f = (T - t_a) / N_f (the flight). t_a and T are decision variables; the objective
is T + w_a t_a (+ a tiny acceleration regulariser, see ``OptimalParams.w_reg``).

Hard constraints (all smooth; eps-smoothed norms and maxima are chosen on the safe side):

* boxes, per axis: |v| <= box_margin v_max at knots (v is linear between knots, so the
  knots bound every time), |a| <= box_margin a_max on every interval (the plan sampled
  at dt changes its step-average velocity by at most a dt per step);
* clearance between knots: every interval is checked at its two knots and its midpoint
  (p + h/2 v + h^2/8 a); any time of the interval is within h/4 of one of them, where
  the agent has moved at most ||v_s|| h/4 + ||a_max|| (h/4)^2 / 2 from the sample s.
  Every distance row is inflated by that travel (for pairs: the relative travel, twice
  the acceleration term). Spheres exactly: ||p - c|| >= R_O + R_S + margin + travel.
  Boxes and cylinders: the shape grown by r = R_S + margin + travel along each half-size
  (a box that contains the shape's Minkowski sum with the r-ball), then enclosed by a
  superellipsoid of exponent 2m = 8 scaled by 3^(1/8) (box) / 2^(1/8) (cylinder), so that
  it contains the grown shape's corners: F(p) >= 1 outside it. Meshes: their enclosing
  sphere (``ObstacleSet`` bounding spheres).
* pairs: ||p_i - p_j|| >= 2 R_S + margin + relative travel; range pairs of the scenario
  (``Scenario.range_pair_mask``, the filter's too): ||p_i - p_j|| <= R_C - margin - travel;
* the safety filter's own braking rows (``safeform.filter.qp.filter.safety_rows``, ``kernels.row_values``)
  at every knot (midpoints join through the active-set loop when the dense check finds
  them violated), so that the filter has nothing to brake:
  - obstacle / separation: closing speed c = -n . v (relative for pairs) within
    braking_speed(h, a_n, dt), h the filter's barrier (||p - c|| - R_O - R_S, or
    ||d|| - 2 R_S) less ``brake_margin``, a_n = braking_fraction sum_c a_max,c |n_c|
    exactly as the filter has it, with |x| smoothed from below (sqrt(x^2 + e^2) - e).
    With k = 1.5 a_n dt, c <= braking_speed is c^2 + 2 k c <= 2 a_n h for c >= 0;
    written with c+ = smooth max(c, 0) >= max(c, 0): c+^2 + 2 k c+ <= 2 a_n h. The
    filter's CBF bound kappa h / dt is larger than the braking bound once
    h > 2 a_n dt^2 / kappa^2 (2e-4 m at the defaults), which the clearance rows
    guarantee, so the braking row is the binding one and the only one written.
    These rows bind far from the obstacles: closing at 4 m/s, braking at a_n ~ 0.5-0.9
    m/s^2 must start ~9-16 m away. They shape the whole flight (see the report).
    ``brake_margin`` (0.15 m) covers the rows between knots, the smoothing and the
    tracking error: with 0.01 m the filter acted on 10 % of the steps of eleven_spheres
    (by up to 0.026 m/s), with 0.15 m on none.
    Boxes and cylinders get the filter's own row about their exact surface: h =
    ||r|| - R_S with r = p - q(p) the offset from the nearest surface point, n = r / ||r||
    (``_surface_offset``: each clamp smoothed as smax0(x - b) - smax0(-x - b), within
    e/2 of the exact one). Departure: meshes get the row about their enclosing sphere
    (the filter's is about the exact mesh); the filter may act near them.
    A re-plan drops every row at its knot 0: that is the present state, fixed, which
    the filter has certified; the margins could only make it infeasible there (a state
    braking on the filter's own row sits inside brake_margin).
  - range braking: the stopping point of the relative motion stays in the ball,
    ||d + (1.5 dt + |w| / (2 a_b)) w|| <= R_C - margin, a_b = braking_fraction a_min,
    |w| smoothed from above (a longer stopping distance).
* the formation tube ||p_i - p_L - o_i|| <= eps_{i,s} at every knot and midpoint s of the
  flight phase, arrival at rest: v(T) = 0 for all, p_L(T) = goal. Start at the given
  state (rest at p0 for ``reset``). eps_{i,s} = eps_f by default; two schedules may widen
  it near obstacles, both fixed before the solve from the guess (:func:`tube_radii`):

      eps_{i,s} = eps_f + (1 - sigma) ||o_i - o_L|| omega_bar_s                       (O5s)
                        + w_t max(0, 1 - min(d_{i,s}, d_{L,s}) / D_w),                (O5w)

  (O5s) where the squeezed guess (G2) squeezes (omega_bar: its weight, spread over +-2
  knots), (O5w) where the guess's agent i or its leader comes within D_w of an obstacle's
  exact surface (d_{j,s} = min_k sd_k(g_{j,s}) - R_S). Sound because the tube is not a
  safety row: widening it only admits more formation shapes, while the clearance,
  separation (2 R_S + margin) and range (R_C - margin) rows and the braking rows stay
  hard at their samples, the dense check still runs on every row, and the audit checks
  2 R_S and R_C on the flown trajectory.

Row pruning and the active-set loop (``select_rows``): distance rows (obstacle,
separation, range) are built only at the samples where the initial guess comes within
``prune_distance`` of the constraint, and pair distance rows not on the flight phase's
samples where the tube implies them (``tube_implied``: |o_i - o_j| -+ 3 e_ij -+
||a_max|| (h/4)^2 beyond the row, e_ij the pair's two tube radii); obstacle braking rows
at the knots where the guess's braking margin braking_speed(h - brake_margin) - c is
below ``prune_brake_speed`` (3 m/s) or it comes within ``prune_distance`` (they bind at
any distance when the closing speed is high, so no distance alone prunes them;
eleven_spheres keeps 933 of 2,156, and none of the pruned ones comes within 0.5 m/s of
binding at the solution); pair braking rows at every knot of assembly and then only
where the guess pair can come close (``select_rows``: n = 10 in a grid keeps 1,318 of
2,205 separation braking rows). After each solve the plan is checked every ``check_dt``
and at its knots against every row in its exact form (``dense_check``), and at its knots
against the obstacle braking rows left out, as the problem writes them
(``pruned_breaks``); the samples around any violation join the problem, re-solved
warm-started, for up to ``active_set_rounds`` rounds. A plan that still violates a
distance row is a failure; one that violates only a braking row between samples is
accepted and the count is reported (``PlanSolution.dense_check``).

Initial guess: a collision-free leader path in configuration space (each obstacle
mirrored through every formation slot, grown by R_S + margin + a buffer; spheres and
meshes as their enclosing spheres, a box or cylinder spanning the flight's height band
as a vertical column, ``guess_obstacles``), the straight line if clear, else a shortest
path on a visibility graph of points around them; time-scaled with toppra at the plan's
boxes. Followers go from their starts to
their slots with ruckig (arriving at the leader's state at t_a), then ride the slots.
Where that chase cannot settle (a follower behind its slot cannot catch a leader that
accelerates at the same box: every generated world starts its followers within 0.1 m of
their slots, and the guess then had them 1-2 m off their slots at t_a), the guess is
(G1) instead: the leader at (1 - rho) of the boxes and each follower on it with its start
offset blended away by a quintic, p_i = p_L + o_i + delta_i beta(t / t_a)
(:func:`_blended_assembly`).

(G2), the squeezed guess (``squeeze`` sigma < 1; off by default): where the rigid
formation cannot thread a gap it has to go round it (IPOPT stays in that detour's
basin). The leader's route is then also found for the formation scaled to sigma o_i
(every slot still clear by the growth); if it is shorter by more than ``squeeze_gain``,
the guess takes it, with each follower on the flight phase at

    g_i = p_L + (1 - (1 - sigma) omega_k) o_i,   omega_k = clip(1 - d_F,k / D_s, 0, 1),

d_F,k = min_i min_k' sd_k'(p_L,k + o_i) - R_S the exact clearance the *rigid* formation
would have at that knot (D_s = ``squeeze_distance``): squeezed to sigma where the rigid
formation would not fit, in its slots from D_s clear on; the tube (O5s) admits it.

If IPOPT stops at its CPU-time limit ``max_cpu_time`` (or its iteration or wall-time limit) at a point
that keeps every row and bound within ``FEASIBLE_VIOLATION`` and passes the dense check,
that point is the plan: feasible, not proved minimal (``PlanSolution.converged`` is False,
and the summary's solve line says so). (P), the polish: if it stops at a limit at a point x*
whose largest row or bound violation is above ``FEASIBLE_VIOLATION`` but at most
``POLISH_VIOLATION`` (1e-3), the same problem is solved once more from x* with its
multipliers (lam_g*, lam_x*) warm-started (``warm_start_init_point``, mu_0 = 1e-6),
within ``polish_cpu_time`` t_P = 20 s of CPU:

    x_P = IPOPT(problem; x_0 = x*, lambda_0 = lambda*, mu_0 = 1e-6, CPU <= t_P),        (P)

for the cold solve only (a re-plan that fails keeps the plan it would replace, which
flies; with (P) on re-plans too, run 28 of the optimal sweep adopted a polished re-plan
at 11.65 s that ended 1.7 s later than the plan it replaced: settled 13.90 s = 1.443 x
against 12.18 s),

and x_P is judged by the same rule (converged, or a limit within FEASIBLE_VIOLATION, and
the dense check). Not a looser acceptance: x_P is held to the same violation and dense
check as any point; only the budget of such a solve grows, to at most max_cpu_time +
polish_cpu_time (140 s), and only when the first stop was within 1e-3 of feasibility.
Near the end of a solve the multipliers are what IPOPT lacks after a restart: on the
small test world a stop 6-12 iterations before convergence (violation 1e-6 .. 1e-3)
polishes to Solve_Succeeded in 6-12 iterations, from x* alone in 16-32; far from the end
(violation 3e-4 after 4-15 of 44 iterations) mu_0 = 1e-6 is too small and the polish
does not help (it is then only the fallback, later). Otherwise (infeasible, a limit at
an infeasible point, any other failure) the planner says so (``fallback_reason``) and
flies ``planners.paper.PaperPlanner``.
Nothing is cached: every reset solves cold.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from safeform.world.geometry import BOX, CYLINDER, SPHERE, ObstacleSet
from safeform.world.scenario import Scenario

from .base import Observation

if TYPE_CHECKING:
    import casadi as ca

#: After a failed re-plan the old plan is tracked for this long before the next try, s.
REPLAN_COOLDOWN = 0.5
#: Smoothing of norms, |.| and max(., 0) in the constraints (m, m/s or 1).
_EPS = 1e-3


class OptimalParams(BaseModel):
    """Settings of the optimal planner (its own schema; SI units).

    Attributes:
        eps_f: formation tube radius on [t_a, T], m. The metrics' assembly tolerance is
            0.05 m; the rest is room for tracking error.
        w_a: weight of t_a in the objective T + w_a t_a (dimensionless): 1 s of assembly
            is worth w_a s of arrival. Assembling before the leader-steady bound needs
            the leader's help, and a formation assembled early must then clear the
            filter's braking rows as a rigid body, so t_a costs T. Measured on
            eleven_spheres (t_a, T in s; guess_buffer 0.3): w_a 0.2 -> (2.86, 9.79),
            0.3 -> (2.45, 9.85), 0.4 -> (1.89, 10.01), 0.5 -> (1.73, 10.09), 1.0 ->
            (1.54, 10.22). With guess_buffer 1.0: 0.4 -> (2.11, 9.93) but on
            eleven_spheres_moved (1.90, 10.01), settled 9.91 s = 1.105 x its bound;
            0.35 -> (2.12, 9.92) and moved (2.12, 9.93), settled 9.82 s on both, assembled
            at 2.08 s (0.3 -> (2.40, 9.86): too late). A hard cap t_a <= 2.15 s with
            w_a 0.05 gave T = 9.92 on both but twice the IPOPT iterations, and w_a 0.15
            with it a T = 32 s local optimum on moved: the weight is kept. eps_f barely
            matters: at w_a 0.5, eps_f 0.015 / 0.03 / 0.045 gave T = 10.06 / 10.08 / 10.06.
        w_reg: weight of the acceleration regulariser w_reg sum_k h_k ||a_k||^2 / a_max^2
            (s); it makes the singular arcs of a min-time problem (non-critical axes,
            followers inside the tube) unique and smooth, at a cost of about w_reg T.
        knots_assembly, knots_flight: intervals N_a and N_f of the two phases. 8 / 40
            (h_f ~ 0.2 s on eleven_spheres) solved in 4.2 s to T = 9.93 s; 10 / 50 took
            7.9 s to T = 9.95 s, 10 / 60 gave T = 10.01 s: the braking rows, not the grid,
            set T, and the dense check found no row violated between the knots.
        box_margin: fraction of v_max and a_max the plan may use (the rest is for the
            tracking law's feedback).
        clearance_margin: added to every clearance and separation row and subtracted
            from R_C, m.
        brake_margin: subtracted from the barrier h of the braking rows, m.
        braking_scale: the plan's obstacle and separation braking rows assume this
            multiple g of the filter's deceleration a_n (c^2 + 3 g a_n dt c <= 2 g a_n h;
            g = 1 is the filter's own row). Only for measuring the trade-off the issue asks
            about (settled_time <= 9.5 s against the filter acting on <= 2 % of the steps):
            on eleven_spheres g = 1 gives plan T = 9.92 s, settled 9.82 s, filter acting
            on 0 % of the steps; g = 1.15: plan T = 9.78 s, but the filter acts on 32 % (by
            up to 0.58 m/s), the formation error reaches 0.76 m and re-plans follow:
            settled 12.73 s; g = 1.3: T = 9.72 s, 30 %, settled 13.78 s. A plan outside
            the filter's safe set loses more than it gains.
        prune_distance: rows are built only where the guess comes this close, m.
        prune_speed: after assembly a pair's separation braking row is built only where
            the guess's braking margin braking_speed(h) - c is below this, m/s (or it
            comes within prune_distance; see :func:`select_rows`).
        prune_brake_speed: an obstacle braking row is built only at the knots where the
            guess's braking margin braking_speed(h - brake_margin) - c is below this, m/s,
            or its clearance is within prune_distance (see :func:`select_rows`).
        braking_rows: plan inside the filter's braking rows (True). False drops them,
            for comparison only: on eleven_spheres that plan has T = 9.38 s (solved in
            1.9 s), but the filter then changes the nominal on 79 % of the steps (by up
            to 3.8 m/s), the formation error reaches 2.3 m, 21 re-plans follow and the
            leader has not arrived at 12 s.
        active_set_rounds: maximal re-solves adding rows the dense check found violated.
        check_dt: sampling period of the dense check, s.
        guess_buffer: extra radius of the configuration-space spheres of the guess, m
            (the plan ends up ~2 m from the obstacles, held off by the braking rows; a
            guess 1 m off them converged to a better plan than one 0.3 m off).
        tube_widen: w_t of schedule (O5w), m (0: off): the tube of agent i widened by
            w_t max(0, 1 - d / widen_distance), d the exact clearance of the guess's
            agent i or leader (the nearer). Measured on run 22 of the optimal sweep
            (w_t 0.5, widen_distance 2): IPOPT's CPU limit at an infeasible point, T 12.42 s
            (rigid: 12.39 s); w_t 1.0, widen_distance 3, a 240 s limit: a feasible point at
            the limit, T 12.18 s; run 25: Solve_Succeeded in 98 s, T 11.92 s (rigid settled
            12.14 s). It widens the tube but mostly leaves the plan in the detour's basin.
            (Before session 8 it read enclosing-sphere clearances, negative near every tree.)
        widen_distance: D_w of (O5w), m.
        squeeze: sigma of the squeezed guess (G2) and of schedule (O5s), 0 < sigma <= 1
            (1: off, the rigid guess and eps_f). sigma o_i keeps neighbours 1 m apart at
            >= 2 R_S + brake_margin + margin for sigma >= 0.67. Measured (sweep runs,
            sigma 0.7, one cold solve each): run 22 T 12.08 s at the 120 s limit, infeasible
            (rigid 12.39 s); run 26 T 12.96 s (rigid ~13.55 s) but 200 s of IPOPT; run 28
            T 12.49 s, later than rigid (README, optimal planner). Off in the sweep.
        squeeze_distance: D_s of (G2), m: the rigid formation's exact clearance from which
            on the guess holds the slots.
        squeeze_gain: (G2) is taken only when its route is this much shorter than the rigid
            formation's, m.
        max_cpu_time: IPOPT's CPU time limit per solve (all active-set rounds), s;
            beyond it: fallback (wall time: ``WALL_FACTOR`` x this, a backstop), unless
            the polish (P) repairs the point it stopped at.
        polish_cpu_time: the CPU limit of the polish (P) of the cold solve, s (module
            docstring; re-plans are not polished); 0: no polish. Run 24 of the optimal sweep
            (forest 10, seed 0, n = 10) stopped at the 120 s limit after 955
            iterations at a violation of 1.4e-5 (a fallback); with the polish
            (``plan_flight`` alone): 1,026 iterations in 2 rounds, 130.7 s of CPU,
            violation 3.3e-8, T 11.164 s; flown, 3 rounds (the first converged, the
            active-set round stopped at the limit, then the polish), 1,032 iterations,
            164.5 s of CPU, the same T, settled 11.06 s = 1.148 x.
        solver_threads: threads of the BLAS under IPOPT's MUMPS (:func:`set_solver_threads`);
            1 by default, because ``max_cpu_time`` counts every thread's CPU and a second
            thread only spins; 0 leaves the library's own setting.
        max_iter: IPOPT's iteration limit.
        tol: IPOPT's tolerance.
        hessian: IPOPT's Hessian: exact (casadi's symbolic second derivatives; their
            construction is part of the build), limited-memory (L-BFGS), or auto: exact
            when every obstacle is a sphere and n <= 6, else limited-memory. Measured
            (CPU s / iterations): eleven_spheres exact 3.6 / 126, L-BFGS 16.7 / 491 (same
            T); a generated urban world (8 boxes, 4 agents) exact 47.9 / 222, L-BFGS
            13.3 / 442 (T 10.56 / 10.61 s); a forest with 10 agents exact 217 / 74 (not
            converged; 3 s per iteration), L-BFGS 68 / 428.
        lbfgs_history: IPOPT's ``limited_memory_max_history`` when the Hessian is
            limited-memory (IPOPT's default 6).
        k_p: the tracking law's position gain, 1/s (stable for k_p tau < pi/2 even
            without the delay compensation, see ``tracking.delay_bound``).
        feedback_brake: the tracking feedback is capped by the braking curve
            sqrt(2 feedback_brake a_max |e|) per axis (``tracking`` (T1)); dimensionless.
        replan_threshold: a predicted tracking error beyond this re-plans, m.
        replan_max_cpu_time: IPOPT's CPU limit for a re-plan, s (a failed re-plan keeps
            the old plan; a feasible point at the limit is adopted, as for the first solve).
    """

    model_config = ConfigDict(extra="forbid")

    eps_f: float = Field(0.03, gt=0)
    w_a: float = Field(0.35, ge=0)
    w_reg: float = Field(1e-3, ge=0)
    knots_assembly: int = Field(8, ge=2)
    knots_flight: int = Field(40, ge=2)
    box_margin: float = Field(0.98, gt=0, le=1)
    clearance_margin: float = Field(0.02, ge=0)
    brake_margin: float = Field(0.15, ge=0)
    braking_scale: float = Field(1.0, ge=1)
    prune_distance: float = Field(1.5, gt=0)
    prune_speed: float = Field(1.0, gt=0)
    prune_brake_speed: float = Field(3.0, gt=0)
    braking_rows: bool = True
    active_set_rounds: int = Field(1, ge=0)
    check_dt: float = Field(0.005, gt=0)
    guess_buffer: float = Field(1.0, ge=0)
    tube_widen: float = Field(0.0, ge=0)
    widen_distance: float = Field(1.0, gt=0)
    squeeze: float = Field(1.0, gt=0, le=1)
    squeeze_distance: float = Field(2.0, gt=0)
    squeeze_gain: float = Field(0.5, ge=0)
    max_cpu_time: float = Field(120.0, gt=0)
    solver_threads: int = Field(1, ge=0)
    polish_cpu_time: float = Field(20.0, ge=0)
    max_iter: int = Field(3000, ge=1)
    tol: float = Field(1e-4, gt=0)
    hessian: Literal["auto", "exact", "limited-memory"] = "auto"
    lbfgs_history: int = Field(6, ge=1)
    k_p: float = Field(5.0, ge=0)
    feedback_brake: float = Field(0.5, gt=0)
    replan_threshold: float = Field(0.15, gt=0)
    replan_max_cpu_time: float = Field(20.0, gt=0)


# ---- the plan ---------------------------------------------------------------------------


@dataclass
class Plan:
    """A piecewise-quadratic trajectory of all agents.

    ``t`` (K+1,) knot times from t0, s; ``P``, ``V`` (K+1, n, 3) positions and velocities
    at the knots, m, m/s; ``A`` (K, n, 3) the constant acceleration of each interval,
    m/s^2. Before t[0] and after t[-1] the plan holds its end states (at rest).
    """

    t: np.ndarray
    P: np.ndarray
    V: np.ndarray
    A: np.ndarray

    def sample(self, times) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities at ``times`` (m,) s: two (m, n, 3) arrays (exact)."""
        ts = np.atleast_1d(np.asarray(times, float))
        k = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.A) - 1)
        s = np.clip(ts - self.t[k], 0.0, self.t[k + 1] - self.t[k])[:, None, None]
        s = np.where((ts < self.t[0])[:, None, None], 0.0, s)
        a = self.A[k]
        p = self.P[k] + s * self.V[k] + 0.5 * s * s * a
        v = self.V[k] + s * a
        after = ts >= self.t[-1]
        p[after], v[after] = self.P[-1], self.V[-1]
        return p, v

    def step_velocities(self, t0: float, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The plan sampled at dt: positions p_k = p(t0 + k dt), (steps+1, n, 3), and the
        step-average velocities (p_{k+1} - p_k) / dt, (steps, n, 3), that fly it exactly."""
        p, _ = self.sample(t0 + dt * np.arange(steps + 1))
        return p, np.diff(p, axis=0) / dt


@dataclass
class PlanSolution:
    """An IPOPT solve of the whole-flight problem, and the plan it gives.

    Attributes:
        success: the plan is flown: IPOPT converged (``Solve_Succeeded`` or
            ``Solved_To_Acceptable_Level``), or stopped at a limit (CPU time, iterations) at
            a point that keeps every row and bound within ``FEASIBLE_VIOLATION``; and the
            dense check found no violated distance row (obstacle, separation, range);
            braking rows violated between samples are only counted in ``dense_check``
            (the filter acts there).
        status: IPOPT's return status.
        converged: IPOPT converged; False for a feasible point taken at a limit (a plan
            that keeps its rows but is not proved minimal in time).
        iterations: IPOPT iterations, summed over the active-set rounds.
        constraint_violation: largest violation of the NLP's rows and bounds at the
            returned point (in the rows' units: m, m/s, m^2 ...).
        solve_time: wall time of the solves (not the build), s.
        build_time: wall time of building the problems and setting up the solvers
            (casadi's derivatives), s.
        t_a, T: assembly and arrival times of the plan (from its start), s.
        plan: the knot arrays (see :class:`Plan`), t from 0 (or the re-plan's start).
        rounds: solves done (1 + active-set rounds used).
        rows: rows by kind in the last problem.
        solve_cpu_time: this process's CPU time in the solves, s (what the limit counts).
        dense_check: worst margins of the dense check (m; < 0 is a violation), by kind.
    """

    success: bool
    status: str
    converged: bool
    iterations: int
    constraint_violation: float
    solve_time: float
    build_time: float
    t_a: float
    T: float
    plan: Plan
    rounds: int = 1
    rows: dict[str, int] = field(default_factory=dict)
    solve_cpu_time: float = 0.0
    dense_check: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Scalar summary for a run's report (JSON-ready)."""
        return {
            "success": bool(self.success), "status": self.status, "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "constraint_violation": float(self.constraint_violation), "solve_time": float(self.solve_time),
            "solve_cpu_time": float(self.solve_cpu_time),
            "build_time": float(self.build_time), "t_a": float(self.t_a), "T": float(self.T),
            "rounds": int(self.rounds), "knots": int(len(self.plan.t)), "rows": dict(self.rows),
            "dense_check": {k: float(v) for k, v in self.dense_check.items()},
        }


# ---- the world, as the problem sees it --------------------------------------------------


@dataclass(frozen=True)
class World:
    """What the problem needs from a scenario (vectors per axis (3,), SI units)."""

    n: int
    leader: int
    p0: np.ndarray  # (n, 3)
    goal: np.ndarray  # (3,)
    offsets: np.ndarray  # (n, 3)
    v_max: np.ndarray
    a_max: np.ndarray
    R_S: float
    R_C: float
    dt: float
    braking_fraction: float
    range_mask: np.ndarray  # (n, n) bool
    obstacles: ObstacleSet

    @classmethod
    def of(cls, sc: Scenario) -> "World":
        """Read ``sc``."""
        return cls(sc.n, sc.leader, np.asarray(sc.p0, float), np.asarray(sc.goal, float), np.asarray(sc.offsets, float),
                   np.asarray(sc.limits.v_max, float), np.asarray(sc.limits.a_max, float), float(sc.limits.R_S),
                   float(sc.limits.R_C), float(sc.simulation.dt), float(sc.filter.braking_fraction),
                   np.asarray(sc.range_pair_mask, bool), ObstacleSet.from_scenario(sc))

    @property
    def rel_offsets(self) -> np.ndarray:
        """o_i - o_L, (n, 3), m: where each agent sits relative to the leader."""
        return self.offsets - self.offsets[self.leader]


def exact_clearance(world: World, P: np.ndarray) -> np.ndarray:
    """Clearance of points (..., 3) to the nearest obstacle's exact surface less R_S, (...), m:
    min_k sd_k(p) - R_S, sd_k the signed distance of shape k (``ObstacleSet.signed_distance``,
    what the audit checks; a sphere's, box's, cylinder's in closed form, a mesh's exact).
    +inf without obstacles."""
    obs = world.obstacles
    P = np.asarray(P, float)
    if not len(obs):
        return np.full(P.shape[:-1], np.inf)
    flat = P.reshape(-1, 3)
    d = obs.signed_distance_rows(np.repeat(flat[:, None], len(obs), axis=1), np.arange(len(obs)))
    return (d.min(axis=1) - world.R_S).reshape(P.shape[:-1])


def sample_omega(omega: np.ndarray, K: int, spread: int = 2) -> np.ndarray:
    """(G2)'s squeeze weight at every sample (2K+1,) from its knot values omega (K+1,):
    omega_bar_k = max(omega_{k-spread .. k+spread}) at knot k (the plan's knots shift
    along the route against the guess's), a midpoint the larger of its two knots'."""
    w = np.asarray(omega, float)
    pad = np.concatenate([np.zeros(spread), w, np.zeros(spread)])
    bar = np.max(np.stack([pad[j:j + K + 1] for j in range(2 * spread + 1)]), axis=0)
    return np.concatenate([bar, np.maximum(bar[:-1], bar[1:])])


def tube_radii(world: World, params: OptimalParams, guess: Guess, flight: list[int]) -> np.ndarray:
    """The tube's radius eps_{i,s} of each agent at the flight samples ``flight`` (sample
    indices, see :class:`OptimalProblem`), (S, n), m (schedules (O5s) and (O5w), README):

        eps_{i,s} = eps_f + (1 - sigma) ||o_i - o_L|| omega_bar_s                     (O5s)
                          + w_t max(0, 1 - min(d_{i,s}, d_{L,s}) / D_w),              (O5w)
        d_{j,s} = min_k sd_k(g_{j,s}) - R_S,

    sigma = ``squeeze`` and omega_bar the guess's squeeze weight (:func:`sample_omega`;
    0 without (G2)), w_t = ``tube_widen``, D_w = ``widen_distance``, g the guess's
    positions and sd_k the exact signed distance of obstacle k (:func:`exact_clearance`).
    eps_f everywhere by default (sigma = 1, w_t = 0)."""
    gS, _ = plan_samples(guess.plan)
    G = gS[flight]
    eps = np.full(G.shape[:2], params.eps_f)
    if guess.omega is not None and params.squeeze < 1:
        K = len(guess.plan.A)
        wbar = sample_omega(guess.omega, K)[flight]
        o = np.linalg.norm(world.rel_offsets, axis=1)
        eps = eps + (1.0 - params.squeeze) * wbar[:, None] * o[None]
    if params.tube_widen > 0 and len(world.obstacles):
        d = exact_clearance(world, G)
        d = np.minimum(d, d[:, world.leader:world.leader + 1])
        eps = eps + params.tube_widen * np.maximum(0.0, 1.0 - d / params.widen_distance)
    return eps


# ---- initial guess ----------------------------------------------------------------------


@dataclass
class Guess:
    """An initial guess on the problem's grid: t_a, T (s) and a :class:`Plan` on the
    two-phase knot grid (N_a + N_f intervals)."""

    t_a: float
    T: float
    plan: Plan
    #: (G2)'s squeeze weight omega_k in [0, 1] at each knot (K+1,), or None (no squeeze).
    omega: np.ndarray | None = None


def knot_times(t_a: float, T: float, N_a: int, N_f: int) -> np.ndarray:
    """Knot times (N_a + N_f + 1,) of the two-phase grid, s."""
    return np.concatenate([np.linspace(0.0, t_a, N_a + 1), np.linspace(t_a, T, N_f + 1)[1:]])


def _segment_sphere_clear(a: np.ndarray, b: np.ndarray, C: np.ndarray, R: np.ndarray,
                          planar: np.ndarray | None = None) -> np.ndarray:
    """For segments a[m] -> b[m] (m, 3): True where no sphere (C (K, 3), R (K,)) is hit.
    ``planar`` (K,) bool marks vertical columns instead: infinite in z, of radius R about
    the vertical line through C (the distance is taken in x, y only)."""
    out = np.ones(len(a), bool)
    flat = np.array([1.0, 1.0, 0.0])
    for k, (c, r) in enumerate(zip(C, R)):
        w = flat if planar is not None and planar[k] else np.ones(3)
        aa, bb, cc = a * w, b * w, c * w
        d = bb - aa
        L2 = np.maximum(np.einsum("mc,mc->m", d, d), 1e-12)
        t = np.clip(np.einsum("mc,mc->m", cc - aa, d) / L2, 0.0, 1.0)
        q = aa + t[:, None] * d
        out &= np.einsum("mc,mc->m", q - cc, q - cc) > r * r
    return out


def guess_obstacles(world: World, z_band: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The obstacles as the guess sees them: centres (K, 3), radii (K,), planar (K,).

    A box or cylinder that spans the whole height band ``z_band`` (m) of the flight is a
    vertical column (planar) of its horizontal enclosing radius: a tree or a building,
    whose enclosing sphere (radius about half its height) would wall off the forest. Any
    other obstacle is its enclosing sphere.
    """
    obs = world.obstacles
    C, R = obs.centers.astype(float).copy(), obs.radii.astype(float).copy()
    planar = np.zeros(len(obs), bool)
    signs = np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    for k, sh in enumerate(obs.shapes):
        if sh.kind not in (BOX, CYLINDER):
            continue
        half = np.asarray(sh.half, float)
        if sh.kind == BOX:
            corners = (signs * half) @ np.asarray(sh.rotation, float).T
            r_xy = float(np.linalg.norm(corners[:, :2], axis=1).max())
            z_lo, z_hi = corners[:, 2].min(), corners[:, 2].max()
        else:
            r_xy, z_lo, z_hi = float(half[0]), -float(half[2]), float(half[2])
        c = np.asarray(sh.center, float)
        if c[2] + z_lo <= z_band[0] and c[2] + z_hi >= z_band[1]:
            C[k], R[k], planar[k] = c, r_xy, True
    return C, R, planar


def leader_path(world: World, start: np.ndarray, goal: np.ndarray, grow: float) -> np.ndarray:
    """A collision-free polyline for the leader such that every slot start + o_i clears
    every obstacle (as :func:`guess_obstacles` sees it) by ``grow``: waypoints (W, 3), m.

    Configuration space: obstacle k seen from slot i is the sphere (or vertical column)
    at c_k - o_i of radius R_k + R_S + grow. The straight line if it is clear; else the
    shortest path on a visibility graph of 26 points around each sphere (at 1.15 its
    radius) and 16 around each column (in the planes of the start and the goal),
    shortcut. Returns the straight line if no path is found (the solver then has to
    find one).
    """
    obs = world.obstacles
    if not len(obs) or np.linalg.norm(goal - start) < 1e-9:
        return np.array([start, goal])
    O = world.rel_offsets
    zs = np.concatenate([start[2] + O[:, 2], goal[2] + O[:, 2]])
    C0, R0, planar0 = guess_obstacles(world, (float(zs.min()) - 1.0, float(zs.max()) + 1.0))
    C = (C0[None] - O[:, None]).reshape(-1, 3)
    R = np.tile(R0 + world.R_S + grow, world.n)
    planar = np.tile(planar0, world.n)
    if _segment_sphere_clear(start[None], goal[None], C, R, planar)[0]:
        return np.array([start, goal])
    dirs = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                    float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(16)])
    parts = [(C[~planar, None] + 1.15 * R[~planar, None, None] * dirs[None]).reshape(-1, 3)]
    for z in sorted({float(start[2]), float(goal[2])}):
        cz = C[planar].copy()
        cz[:, 2] = z
        parts.append((cz[:, None] + 1.15 * R[planar, None, None] * ring[None]).reshape(-1, 3))
    nodes = np.concatenate(parts)
    D = nodes[:, None] - C[None]
    D[:, planar, 2] = 0.0
    inside = (np.linalg.norm(D, axis=2) <= R).any(axis=1)
    nodes = np.concatenate([[start], [goal], nodes[~inside]])
    m = len(nodes)
    iu, ju = np.triu_indices(m, 1)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra
    ok = np.zeros(len(iu), bool)
    for s in range(0, len(iu), 20000):
        sl = slice(s, s + 20000)
        ok[sl] = _segment_sphere_clear(nodes[iu[sl]], nodes[ju[sl]], C, R, planar)
    w = np.linalg.norm(nodes[iu[ok]] - nodes[ju[ok]], axis=1)
    G = csr_matrix((w, (iu[ok], ju[ok])), shape=(m, m))
    dist, pred = dijkstra(G, directed=False, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        return np.array([start, goal])
    path = [1]
    while path[-1] != 0:
        path.append(int(pred[path[-1]]))
    pts = nodes[path[::-1]]
    # shortcut: from each waypoint jump to the farthest one still visible
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not _segment_sphere_clear(pts[i][None], pts[j][None], C, R, planar)[0]:
            j -= 1
        out.append(pts[j])
        i = j
    return np.array(out)


def _toppra_scale(way: np.ndarray, v: np.ndarray, a: np.ndarray):
    """Time-optimal scaling of a spline through ``way`` (W, 3) under per-axis boxes:
    returns (duration s, callable t -> (p (m, 3), v (m, 3)))."""
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    seg = np.linalg.norm(np.diff(way, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if len(way) == 2:
            way = np.array([way[0], 0.5 * (way[0] + way[1]), way[1]])
            s = np.array([0.0, 0.5, 1.0])
        path = ta.SplineInterpolator(s, way, bc_type="clamped")
        inst = algo.TOPPRA([constraint.JointVelocityConstraint(np.column_stack([-v, v])),
                            constraint.JointAccelerationConstraint(np.column_stack([-a, a]))],
                           path, parametrizer="ParametrizeConstAccel", gridpt_min_nb_points=200)
        traj = inst.compute_trajectory(0, 0)
    if traj is None:
        raise RuntimeError("toppra found no time scaling")

    def f(t):
        t = np.clip(np.atleast_1d(t), 0.0, traj.duration)
        return traj(t), traj(t, 1)

    return float(traj.duration), f


def _ruckig_to(p0, v0, p1, v1, v, a, t_min: float):
    """Per-axis time-synchronised move from (p0, v0) to (p1, v1) with ruckig, at least
    ``t_min`` s long: returns (duration, callable t -> (p, v))."""
    import ruckig

    inp = ruckig.InputParameter(3)
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p0), list(v0), [0.0] * 3
    v1 = np.clip(v1, -0.999 * np.asarray(v), 0.999 * np.asarray(v))
    inp.target_position, inp.target_velocity, inp.target_acceleration = list(p1), list(v1), [0.0] * 3
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(v), list(a), [50.0] * 3
    inp.minimum_duration = t_min
    tr = ruckig.Trajectory(3)
    res = ruckig.Ruckig(3).calculate(inp, tr)
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise RuntimeError(f"ruckig: {res}")

    def f(t):
        P, V = [], []
        for s in np.atleast_1d(t):
            p, vv, _ = tr.at_time(float(min(max(s, 0.0), tr.duration)))
            P.append(p)
            V.append(vv)
        return np.array(P), np.array(V)

    return float(tr.duration), f


def initial_guess(world: World, params: OptimalParams, t_a: float | None = None) -> Guess:
    """A collision-free, time-scaled guess from rest at ``world.p0`` (see the module
    docstring): leader by toppra on :func:`leader_path`, followers by ruckig to their
    slots at t_a, then in their slots."""
    L, n = world.leader, world.n
    v = params.box_margin * world.v_max
    a = params.box_margin * world.a_max
    O = world.rel_offsets
    start = world.p0[L]
    grow = params.clearance_margin + params.guess_buffer
    way = leader_path(world, start, world.goal, grow)
    squeezed = False
    if params.squeeze < 1 and n > 1 and len(world.obstacles) and np.linalg.norm(world.goal - start) > 1e-6:
        # (G2): the route of the formation squeezed to sigma o_i, taken if it is shorter
        way_s = leader_path(replace(world, offsets=world.offsets * params.squeeze), start, world.goal, grow)
        if _length(way_s) < _length(way) - params.squeeze_gain:
            way, squeezed = way_s, True
    if np.linalg.norm(world.goal - start) > 1e-6:
        T_L, lead = _toppra_scale(way, v, a)
    else:
        T_L, lead = 0.0, (lambda t: (np.broadcast_to(start, (len(np.atleast_1d(t)), 3)).copy(),
                                     np.zeros((len(np.atleast_1d(t)), 3))))
    if t_a is None:
        from safeform.barriers import rest_to_rest_time

        delta = np.abs(world.p0 - world.p0[L] - O)
        t_a = max(max(rest_to_rest_time(d, float(a.min()), float(v.min())) for d in delta.ravel()), 0.3)
    followers: dict = {}
    settled = False
    for _ in range(3):  # the slot moves with the leader: settle t_a in a few passes
        t_need = t_a
        pL, vL = lead(t_a)
        for i in range(n):
            if i == L:
                continue
            dur, f = _ruckig_to(world.p0[i], np.zeros(3), pL[0] + O[i], vL[0], v, a, t_a)
            followers[i] = f
            t_need = max(t_need, dur)
        if t_need <= t_a + 1e-9:
            settled = True
            break
        t_a = t_need
    if not settled and n > 1 and np.linalg.norm(world.goal - start) > 1e-6:
        # A follower behind its slot (in the direction of travel) cannot catch a leader
        # that accelerates at the same box: the chase never settles, and the last
        # followers aimed at a slot the leader had already left. Instead: the leader at
        # (1 - rho) of the box, each follower on it with its offset blended away (G1).
        t_a, T_L, lead, followers = _blended_assembly(world, way, v, a, t_a)
    T = max(T_L, t_a) + 0.5
    t = knot_times(t_a, T, params.knots_assembly, params.knots_flight)
    pL, vL = lead(t)
    P = np.repeat(pL[:, None], n, axis=1) + O[None]
    V = np.repeat(vL[:, None], n, axis=1)
    asm = t <= t_a
    for i, f in followers.items():
        p, vv = f(t[asm])
        P[asm, i], V[asm, i] = p, vv
    omega = None
    if squeezed:
        omega = _squeeze_weight(world, params, pL, t > t_a)
        scale = 1.0 - (1.0 - params.squeeze) * omega
        dscale = np.gradient(scale, t)
        fl = ~asm
        P[fl] = pL[fl, None] + scale[fl, None, None] * O[None]
        V[fl] = vL[fl, None] + dscale[fl, None, None] * O[None]
    V[-1] = 0.0
    A = np.diff(V, axis=0) / np.diff(t)[:, None, None]
    return Guess(t_a, T, Plan(t, P, V, A), omega)


def _length(way: np.ndarray) -> float:
    """Length of a polyline (W, 3), m."""
    return float(np.linalg.norm(np.diff(way, axis=0), axis=1).sum())


def _squeeze_weight(world: World, params: OptimalParams, pL: np.ndarray, flight: np.ndarray) -> np.ndarray:
    """(G2)'s squeeze weight at the knots (K+1,): omega_k = clip(1 - d_F,k / D_s, 0, 1) on the
    flight phase (``flight`` (K+1,) bool), 0 in assembly, where d_F,k = min_i min_k' sd_k'(p_L,k
    + o_i) - R_S is the exact clearance of the *unsqueezed* formation's slots about the
    guess's leader p_L,k (K+1, 3) and D_s = ``squeeze_distance``: 1 where the rigid
    formation would not fit, 0 from D_s clear on."""
    d = exact_clearance(world, pL[:, None, :] + world.rel_offsets[None]).min(axis=1)
    return np.where(flight, np.clip(1.0 - d / params.squeeze_distance, 0.0, 1.0), 0.0)


#: (G1): the share of the box the guess's leader leaves to the followers' blend.
_BLEND_SHARE = 0.15


def _blended_assembly(world: World, way: np.ndarray, v: np.ndarray, a: np.ndarray, t_a: float):
    """(G1), the guess's assembly when the ruckig chase does not settle: the leader
    time-scaled by toppra at (1 - rho) of the boxes (v, a), rho = ``_BLEND_SHARE``, and
    follower i on it with its start offset delta_i = p0_i - p0_L - o_i blended away,

        p_i(t) = p_L(t) + o_i + delta_i beta(t / t_a),   beta(s) = 1 - (10 s^3 - 15 s^4 + 6 s^5),

    beta = 1 at 0, 0 from 1 on, with zero slope and curvature at both ends. Its extra
    velocity and acceleration are at most 1.875 |delta| / t_a and 5.774 |delta| / t_a^2
    per axis, so t_a = max(t_a, 1.875 |delta| / (rho v), sqrt(5.774 |delta| / (rho a)))
    keeps each follower inside the boxes. Returns (t_a, T_L, leader callable, followers
    {i: callable t -> (p, v)})."""
    L, O = world.leader, world.rel_offsets
    rho = _BLEND_SHARE
    T_L, lead = _toppra_scale(way, (1 - rho) * v, (1 - rho) * a)
    delta = world.p0 - world.p0[L] - O
    d = np.abs(delta).max(axis=0)
    t_a = float(max(t_a, np.max(1.875 * d / (rho * v)), np.max(np.sqrt(5.774 * d / (rho * a)))))

    def follower(i):
        def f(t):
            s = np.clip(np.atleast_1d(np.asarray(t, float)) / t_a, 0.0, 1.0)
            beta = 1.0 - (10 * s**3 - 15 * s**4 + 6 * s**5)
            dbeta = -(30 * s**2 - 60 * s**3 + 30 * s**4) / t_a
            pL, vL = lead(np.atleast_1d(t))
            return pL + O[i] + beta[:, None] * delta[i], vL + dbeta[:, None] * delta[i]
        return f

    return t_a, T_L, lead, {i: follower(i) for i in range(world.n) if i != L}


def guess_from_plan(plan: Plan, t0: float, t_a_abs: float, T_abs: float, params: OptimalParams,
                    world: World | None = None) -> Guess:
    """A re-plan's guess: the remaining plan from ``t0`` on a new two-phase grid, with a
    re-assembly phase up to max(t_a_abs, t0 + 0.5 s) (all times absolute, s). With (G2)
    on (``squeeze`` < 1) and ``world`` given, the squeeze weight is read back from the
    remaining plan, omega_k = max_i clip((||e_i,k|| - eps_f) / ((1 - sigma) ||o_i - o_L||), 0, 1),
    e_i = p_i - p_L - o_i + o_L, so that the re-plan keeps the tube the plan it replaces
    used."""
    t_a = max(t_a_abs - t0, 0.5)
    T = max(T_abs - t0, t_a + 0.5)
    t = knot_times(t_a, T, params.knots_assembly, params.knots_flight)
    P, V = plan.sample(t0 + t)
    A = np.diff(V, axis=0) / np.diff(t)[:, None, None]
    omega = None
    if world is not None and params.squeeze < 1 and world.n > 1:
        O = world.rel_offsets
        o = np.linalg.norm(O, axis=1)
        e = np.linalg.norm(P - P[:, world.leader:world.leader + 1] - O[None], axis=2)
        has = o > 0
        omega = np.clip((e[:, has] - params.eps_f) / ((1.0 - params.squeeze) * o[has]), 0.0, 1.0).max(axis=1)
    return Guess(t_a, T, Plan(t, P, V, A), omega)


# ---- the problem ------------------------------------------------------------------------


@dataclass
class OptimalProblem:
    """The whole-flight NLP, built but not solved (inspect it, then :func:`solve_problem`).

    Attributes:
        x: the decision vector (casadi SX): [t_a, t_f, h (K), P, V, A], h the step of
            each interval (tied to t_a / N_a or t_f / N_f), P, V of agent i as
            3 x (K+1) blocks and A as 3 x K blocks (column k = knot / interval k).
        f: the objective T + w_a t_a + regulariser.
        groups: rows by kind, each (g (SX column), lbg, ubg); kinds: ``dynamics``,
            ``boundary``, ``obstacle``, ``separation``, ``range``, ``obstacle_braking``,
            ``separation_braking``, ``range_braking``, ``tube``.
        lbx, ubx, x0: bounds and start point of x.
        K, N_a, N_f, n: intervals, phase intervals, agents.
        selection: the samples that have rows (see :func:`select_rows`); sample s < K+1
            is knot s, sample K+1+m the midpoint of interval m.
        hessian: IPOPT's hessian_approximation for it (``OptimalParams.hessian`` resolved).
    """

    x: ca.SX
    f: ca.SX
    groups: dict[str, tuple[ca.SX, np.ndarray, np.ndarray]]
    lbx: np.ndarray
    ubx: np.ndarray
    x0: np.ndarray
    K: int
    N_a: int
    N_f: int
    n: int
    selection: dict[tuple[str, int, int], np.ndarray]
    hessian: str = "exact"

    @property
    def g(self) -> ca.SX:
        """All rows, in the order of ``groups``."""
        import casadi as ca
        return ca.vertcat(*[g for g, _, _ in self.groups.values()])

    @property
    def lbg(self) -> np.ndarray:
        """Lower bounds of ``g``."""
        return np.concatenate([lb for _, lb, _ in self.groups.values()])

    @property
    def ubg(self) -> np.ndarray:
        """Upper bounds of ``g``."""
        return np.concatenate([ub for _, _, ub in self.groups.values()])

    def rows(self) -> dict[str, int]:
        """Number of rows per kind."""
        return {k: int(g.numel()) for k, (g, _, _) in self.groups.items()}

    def pack(self, t_a: float, T: float, plan: Plan) -> np.ndarray:
        """x from times (s) and knot arrays (P, V (K+1, n, 3), A (K, n, 3))."""
        parts = [np.array([t_a, T - t_a]), np.diff(knot_times(t_a, T, self.N_a, self.N_f))]
        for X in (plan.P, plan.V, plan.A):
            parts.append(np.concatenate([X[:, i, :].T.ravel(order="F") for i in range(self.n)]))
        return np.concatenate(parts)

    def unpack(self, x: np.ndarray) -> tuple[float, float, Plan]:
        """(t_a, T, plan) from a solution x."""
        x = np.asarray(x, float).ravel()
        n, K = self.n, self.K
        t_a, t_f = float(x[0]), float(x[1])
        o = 2 + K
        out = []
        for cols in (K + 1, K + 1, K):
            X = x[o:o + 3 * cols * n].reshape(n, cols, 3)  # per agent, column-major 3 x cols
            out.append(X.transpose(1, 0, 2).copy())
            o += 3 * cols * n
        t = knot_times(t_a, t_a + t_f, self.N_a, self.N_f)
        return t_a, t_a + t_f, Plan(t, *out)


def _snorm(x: ca.SX) -> ca.SX:
    """Row-wise smooth norm of a 3 x m block, from above: sqrt(|x|^2 + e^2), (1, m)."""
    import casadi as ca
    return ca.sqrt(ca.sum1(x * x) + _EPS**2)


def _sabs_below(x: ca.SX) -> ca.SX:
    """Smooth |x| from below: sqrt(x^2 + e^2) - e <= |x|."""
    import casadi as ca
    return ca.sqrt(x * x + _EPS**2) - _EPS


def _smax0(x: ca.SX) -> ca.SX:
    """Smooth max(x, 0) from above."""
    import casadi as ca
    return 0.5 * (x + ca.sqrt(x * x + _EPS**2))


def _superellipsoid(world: World, k: int, Q: ca.SX, r: ca.SX) -> ca.SX | None:
    """F(q) >= 1 outside an enclosing superellipsoid of box/cylinder k grown by r (1, m);
    Q (3, m). None for other shapes."""
    import casadi as ca
    sh = world.obstacles.shapes[k]
    m = 4
    if sh.kind == BOX:
        Rt = np.asarray(sh.rotation, float).T
        local = ca.mtimes(ca.DM(Rt), Q - ca.repmat(ca.DM(np.asarray(sh.center, float)), 1, Q.shape[1]))
        s = 3.0 ** (1.0 / (2 * m))
        F = 0
        for c in range(3):
            F = F + (local[c, :] / (s * (float(sh.half[c]) + r))) ** (2 * m)
        return F
    if sh.kind == CYLINDER:
        local = Q - ca.repmat(ca.DM(np.asarray(sh.center, float)), 1, Q.shape[1])
        s = 2.0 ** (1.0 / (2 * m))
        rad = (local[0, :] ** 2 + local[1, :] ** 2) / (s * (float(sh.half[0]) + r)) ** 2
        return rad**m + (local[2, :] / (s * (float(sh.half[2]) + r))) ** (2 * m)
    return None


def _surface_offset(world: World, k: int, Q: ca.SX) -> ca.SX | None:
    """r = p - q(p) (3, m) for box or cylinder k at points Q (3, m): the vector from the
    nearest point q of the exact surface to p, outside the shape, in world axes (its
    norm is the filter's signed distance, r / ||r|| its normal n). Smooth: each clamp
    p_c - clip(p_c, -b_c, b_c) is written smax0(p_c - b_c) - smax0(-p_c - b_c) (local
    axes; the cylinder's radial part with rho = sqrt(x^2 + y^2 + e^2)), which is within
    e/2 of the exact clamp. None for other shapes."""
    import casadi as ca
    sh = world.obstacles.shapes[k]
    local = Q - ca.repmat(ca.DM(np.asarray(sh.center, float)), 1, Q.shape[1])

    def clamp_off(x, b):
        return _smax0(x - b) - _smax0(-x - b)

    if sh.kind == BOX:
        Rm = np.asarray(sh.rotation, float)
        local = ca.mtimes(ca.DM(Rm.T), local)
        off = ca.vertcat(*[clamp_off(local[c, :], float(sh.half[c])) for c in range(3)])
        return ca.mtimes(ca.DM(Rm), off)
    if sh.kind == CYLINDER:
        rho = ca.sqrt(local[0, :] ** 2 + local[1, :] ** 2 + _EPS**2)
        e_r = _smax0(rho - float(sh.half[0]))
        return ca.vertcat(e_r * local[0, :] / rho, e_r * local[1, :] / rho, clamp_off(local[2, :], float(sh.half[2])))
    return None


def build_problem(scenario: Scenario | World, params: OptimalParams, guess: Guess,
                  start: tuple[np.ndarray, np.ndarray] | None = None,
                  selection: dict[tuple[str, int, int], np.ndarray] | None = None) -> OptimalProblem:
    """Build the whole-flight NLP (pure: no solve). See the module docstring for the rows.

    Args:
        scenario: the scenario (or its :class:`World`).
        params: settings.
        guess: the start point (its grid fixes N_a, N_f) and the source of row pruning.
        start: (p, v), two (n, 3) arrays, the initial state (default: rest at p0).
        selection: which samples get rows, {(kind, a, b): (2K+1,) bool} with kind
            ``obstacle`` (a agent, b obstacle), ``separation`` or ``range`` (a < b agents);
            default: :func:`select_rows` on the guess.
    """
    import casadi as ca
    world = scenario if isinstance(scenario, World) else World.of(scenario)
    prm = params
    n, L = world.n, world.leader
    N_a, N_f = prm.knots_assembly, prm.knots_flight
    K = N_a + N_f
    p_start, v_start = (world.p0, np.zeros((n, 3))) if start is None else (np.asarray(start[0], float),
                                                                           np.asarray(start[1], float))
    O = world.rel_offsets
    vb = prm.box_margin * world.v_max
    ab = prm.box_margin * world.a_max
    a_norm = float(np.linalg.norm(ab))
    obs = world.obstacles

    t_a = ca.SX.sym("t_a")
    t_f = ca.SX.sym("t_f")
    Ps = [ca.SX.sym(f"P{i}", 3, K + 1) for i in range(n)]
    Vs = [ca.SX.sym(f"V{i}", 3, K + 1) for i in range(n)]
    As = [ca.SX.sym(f"A{i}", 3, K) for i in range(n)]
    # one step length per interval, tied to its phase's duration by a linear row: the
    # nonlinear rows then couple h only with their own interval, which keeps the Hessian
    # local (with t_a, t_f in every row its colouring, set-up and evaluation grew ~10x)
    hk = ca.SX.sym("h", 1, K)
    x = ca.vertcat(t_a, t_f, hk.T, *[ca.vec(X) for X in Ps], *[ca.vec(X) for X in Vs], *[ca.vec(X) for X in As])

    groups: dict[str, list] = {k: [] for k in ("dynamics", "boundary", "obstacle", "separation", "range",
                                               "obstacle_braking", "separation_braking", "range_braking", "tube")}

    def add(kind, g, lb, ub):
        g = ca.vec(g)
        m = g.numel()
        groups[kind].append((g, np.broadcast_to(np.asarray(lb, float), (m,)).copy(),
                             np.broadcast_to(np.asarray(ub, float), (m,)).copy()))

    add("dynamics", hk[:, :N_a] - t_a / N_a, 0.0, 0.0)
    add("dynamics", hk[:, N_a:] - t_f / N_f, 0.0, 0.0)
    H = ca.repmat(hk, 3, 1)
    for i in range(n):
        P, V, A = Ps[i], Vs[i], As[i]
        add("dynamics", P[:, 1:] - P[:, :-1] - H * V[:, :-1] - 0.5 * H * H * A, 0.0, 0.0)
        add("dynamics", V[:, 1:] - V[:, :-1] - H * A, 0.0, 0.0)
        add("boundary", P[:, 0] - p_start[i], 0.0, 0.0)
        add("boundary", V[:, 0] - v_start[i], 0.0, 0.0)
        add("boundary", V[:, K], 0.0, 0.0)
    add("boundary", Ps[L][:, K] - world.goal, 0.0, 0.0)

    # samples: knots 0..K, then midpoints 0..K-1, with the h of their window
    def samples(i):
        P, V, A = Ps[i], Vs[i], As[i]
        Pm = P[:, :-1] + 0.5 * H * V[:, :-1] + 0.125 * H * H * A
        Vm = V[:, :-1] + 0.5 * H * A
        return ca.horzcat(P, Pm), ca.horzcat(V, Vm)

    h_knot = ca.horzcat(hk[:, :1], ca.fmax(hk[:, :-1], hk[:, 1:]), hk[:, -1:])
    h_s = ca.horzcat(h_knot, hk)  # (1, 2K+1)
    S = [samples(i) for i in range(n)]
    q = 0.25 * h_s  # the window half-width
    travel = [_snorm(S[i][1]) * q + 0.5 * a_norm * q * q for i in range(n)]

    # rows only at the selected samples (pruning, see select_rows)
    gS, _ = plan_samples(guess.plan)
    if selection is None:
        selection = select_rows(world, params, guess.plan)

    a_bf = world.braking_fraction
    dt = world.dt
    a_b = a_bf * float(world.a_max.min())
    for (kind, i, j), mask in selection.items():
        # a re-plan starts at the present state (the filter certified it): rows on the
        # fixed knot 0 cannot be helped, only made infeasible by the margins
        idx = [int(c) for c in np.flatnonzero(mask) if start is None or c != 0]
        if not idx:
            continue
        qq = q[:, idx]
        base = kind.replace("_braking", "")
        if base == "obstacle":
            Q, W = S[i][0][:, idx], S[i][1][:, idx]
            D = Q - ca.repmat(ca.DM(np.asarray(obs.centers[j], float)), 1, len(idx))
            R_k = float(obs.radii[j])
            radius = R_k + world.R_S
            boxy = int(obs.kind[j]) in (BOX, CYLINDER)
        else:
            D = S[i][0][:, idx] - S[j][0][:, idx]
            W = S[i][1][:, idx] - S[j][1][:, idx]
            radius = 2 * world.R_S
        dist = ca.sqrt(ca.sum1(D * D) + 1e-9)
        if kind == "obstacle":
            tr = travel[i][:, idx]
            if boxy:
                add("obstacle", _superellipsoid(world, j, Q, world.R_S + prm.clearance_margin + tr), 1.0, np.inf)
            else:
                add("obstacle", dist - tr, radius + prm.clearance_margin, np.inf)
        elif kind == "separation":
            add("separation", dist - _snorm(W) * qq - a_norm * qq * qq, radius + prm.clearance_margin, np.inf)
        elif kind == "range":
            add("range", dist + _snorm(W) * qq + a_norm * qq * qq, -np.inf, world.R_C - prm.clearance_margin)
        elif kind == "range_braking":
            lead = 1.5 * dt + _snorm(W) / (2 * a_b)
            stop = D + ca.repmat(lead, 3, 1) * W
            add("range_braking", ca.sum1(stop * stop), -np.inf, (world.R_C - prm.clearance_margin) ** 2)
        else:  # obstacle_braking, separation_braking: the filter's row (module docstring)
            if base == "obstacle" and boxy:
                # the filter's row is about the exact surface: its normal and distance
                D = _surface_offset(world, j, Q)
                dist = ca.sqrt(ca.sum1(D * D) + 1e-9)
                radius = world.R_S
            nvec = D / ca.repmat(dist, 3, 1)
            cp = _smax0(-ca.sum1(nvec * W))
            a_n = prm.braking_scale * a_bf * sum(float(world.a_max[cc]) * _sabs_below(nvec[cc, :]) for cc in range(3))
            add(kind, cp * cp + 3.0 * a_n * dt * cp - 2 * a_n * (dist - radius - prm.brake_margin), -np.inf, 0.0)
    # the formation tube on the flight phase: knots N_a..K and midpoints N_a..K-1
    flight = list(range(N_a, K + 1)) + [K + 1 + m for m in range(N_a, K)]
    eps = tube_radii(world, prm, guess, flight)
    for i in range(n):
        if i == L:
            continue
        E = S[i][0][:, flight] - S[L][0][:, flight] - ca.repmat(ca.DM(O[i]), 1, len(flight))
        add("tube", ca.sum1(E * E) - ca.DM(eps[:, i] ** 2).T, -np.inf, 0.0)

    reg = 0
    for i in range(n):
        reg = reg + ca.sum2(hk * ca.sum1((As[i] / ca.repmat(ca.DM(world.a_max), 1, K)) ** 2))
    f = t_a + t_f + prm.w_a * t_a + prm.w_reg * reg

    # bounds: times, then P (free), V (box), A (box)
    lbx = [np.array([0.05, 0.1]), np.full(K, 1e-3)]
    ubx = [np.array([60.0, 120.0]), np.full(K, 10.0)]
    for _ in range(n):
        lbx.append(np.full(3 * (K + 1), -np.inf))
        ubx.append(np.full(3 * (K + 1), np.inf))
    for _ in range(n):
        lbx.append(np.tile(-vb, K + 1))
        ubx.append(np.tile(vb, K + 1))
    for _ in range(n):
        lbx.append(np.tile(-ab, K))
        ubx.append(np.tile(ab, K))
    lbx, ubx = np.concatenate(lbx), np.concatenate(ubx)
    merged = {}
    for kind, parts in groups.items():
        if parts:
            merged[kind] = (ca.vertcat(*[g for g, _, _ in parts]), np.concatenate([lb for _, lb, _ in parts]),
                            np.concatenate([ub for _, _, ub in parts]))
    hess = prm.hessian
    if hess == "auto":
        hess = "exact" if bool(np.all(obs.kind == SPHERE)) and n <= 6 else "limited-memory"
    prob = OptimalProblem(x, f, merged, lbx, ubx, np.zeros(x.numel()), K, N_a, N_f, n, selection, hess)
    gp = Plan(guess.plan.t, guess.plan.P.copy(), guess.plan.V.copy(), guess.plan.A.copy())
    gp.V = np.clip(gp.V, -vb, vb)
    gp.A = np.clip(gp.A, -ab, ab)
    prob.x0 = np.clip(prob.pack(guess.t_a, guess.T, gp), lbx, ubx)
    return prob


# ---- solving ----------------------------------------------------------------------------

_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
#: IPOPT's limits: a point it stopped at may still be feasible (see solve_problem's ``feasible``).
_LIMITS = {"Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded", "Maximum_Iterations_Exceeded"}
#: the largest row or bound violation of a point accepted at a limit (IPOPT's
#: ``acceptable_constr_viol_tol`` below, in the rows' units).
FEASIBLE_VIOLATION = 1e-6
#: the largest violation of a point at a limit that the polish (P) of plan_flight tries to repair.
POLISH_VIOLATION = 1e-3
#: IPOPT's wall-time backstop as a multiple of its CPU-time limit (see solve_problem).
WALL_FACTOR = 4.0


def set_solver_threads(threads: int) -> bool:
    """Set the threads of the OpenBLAS that casadi ships for IPOPT's MUMPS
    (``libcasadi-tp-openblas``, not NumPy's), through its own ``openblas_set_num_threads``.
    Returns whether the library was found and set.

    Why: IPOPT's ``max_cpu_time`` counts the process's CPU time, every thread's. On this
    project's 2-core machine MUMPS' BLAS calls are too small to gain from a second thread,
    which spins: run 22 of the optimal sweep (n = 10), the same 470 iterations, took 40.1 s
    of wall and 79.8 s of CPU with OpenBLAS' default threads, 37.3 s and 37.3 s with one.
    So with its default a solve had half the iterations its CPU limit names, and where a
    solve stopped at the limit depended on how many threads the process got."""
    import ctypes
    import glob
    import os

    import casadi as ca
    libs = sorted(glob.glob(os.path.join(os.path.dirname(ca.__file__), "libcasadi-tp-openblas.so*")))
    if not libs:
        return False
    try:
        ctypes.CDLL(libs[0]).openblas_set_num_threads(int(threads))
    except (OSError, AttributeError):
        return False
    return True


def solve_problem(prob: OptimalProblem, params: OptimalParams, max_cpu_time: float | None = None,
                  x0: np.ndarray | None = None, duals: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, dict]:
    """Solve ``prob`` with IPOPT from ``x0`` (default its own). Returns (x, info) with
    info: status, iterations, solve_time (s, IPOPT's run, wall), cpu_time (s, this
    process's CPU time in it), setup_time (s, casadi's nlpsol set-up: derivatives and
    sparsity), constraint_violation, success (converged), feasible (stopped at a limit, at a
    point within ``FEASIBLE_VIOLATION`` of every row and bound).

    The limit is IPOPT's CPU time, ``max_cpu_time``; its wall time may run to
    ``WALL_FACTOR`` times that (only a backstop): on a shared machine the wall clock of
    the same solve varied 3x with the load, and a fallback must not depend on the load.

    ``duals`` (lam_g, lam_x) warm-start IPOPT's multipliers too (``warm_start_init_point``,
    a small mu_init): the polish of :func:`plan_flight`. info carries the returned
    multipliers as ``lam_g``, ``lam_x``."""
    import casadi as ca
    if params.solver_threads:
        set_solver_threads(params.solver_threads)
    nlp = {"x": prob.x, "f": prob.f, "g": prob.g}
    opts = {
        "ipopt": {"max_cpu_time": float(max_cpu_time or params.max_cpu_time),
                  "max_wall_time": WALL_FACTOR * float(max_cpu_time or params.max_cpu_time),
                  "max_iter": params.max_iter,
                  "tol": params.tol, "acceptable_tol": 1e-4, "acceptable_iter": 10, "print_level": 0,
                  "mu_strategy": "adaptive", "constr_viol_tol": 1e-7, "acceptable_constr_viol_tol": 1e-6,
                  "nlp_scaling_method": "gradient-based", "sb": "yes",
                  "hessian_approximation": prob.hessian,
                  **({"limited_memory_max_history": params.lbfgs_history} if prob.hessian == "limited-memory" else {})},
        "print_time": False, "error_on_fail": False,
    }
    if duals is not None:
        opts["ipopt"].update({"warm_start_init_point": "yes", "mu_init": 1e-6, "warm_start_bound_push": 1e-9,
                              "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9,
                              "warm_start_slack_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9})
    t_setup = time.perf_counter()
    solver = ca.nlpsol("optimal", "ipopt", nlp, opts)
    setup = time.perf_counter() - t_setup
    lbg, ubg = prob.lbg, prob.ubg
    t0, c0 = time.perf_counter(), time.process_time()
    warm = {} if duals is None else {"lam_g0": duals[0], "lam_x0": duals[1]}
    sol = solver(x0=prob.x0 if x0 is None else x0, lbx=prob.lbx, ubx=prob.ubx, lbg=lbg, ubg=ubg, **warm)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    st = solver.stats()
    x = np.asarray(sol["x"], float).ravel()
    g = np.asarray(sol["g"], float).ravel()
    viol = max(float(np.max(np.maximum(lbg - g, 0.0), initial=0.0)),
               float(np.max(np.maximum(g - ubg, 0.0), initial=0.0)),
               float(np.max(np.maximum(prob.lbx - x, 0.0))), float(np.max(np.maximum(x - prob.ubx, 0.0))))
    status = str(st.get("return_status", "unknown"))
    finite = bool(np.all(np.isfinite(x)))
    return x, {"status": status, "iterations": int(st.get("iter_count", 0)), "solve_time": wall, "cpu_time": cpu,
               "setup_time": setup, "constraint_violation": viol,
               "success": status in _SUCCESS and finite,
               "feasible": status in _LIMITS and finite and bool(np.all(np.isfinite(g))) and viol <= FEASIBLE_VIOLATION,
               "lam_g": np.asarray(sol["lam_g"], float).ravel(), "lam_x": np.asarray(sol["lam_x"], float).ravel()}


def plan_samples(plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    """The problem's samples of a plan on its grid: knots 0..K then midpoints 0..K-1;
    positions and velocities, two (2K+1, n, 3) arrays."""
    h = np.diff(plan.t)[:, None, None]
    Pm = plan.P[:-1] + 0.5 * h * plan.V[:-1] + 0.125 * h * h * plan.A
    Vm = plan.V[:-1] + 0.5 * h * plan.A
    return np.concatenate([plan.P, Pm]), np.concatenate([plan.V, Vm])


def row_margins(world: World, P: np.ndarray, V: np.ndarray, brake_margin: float = 0.0) -> dict:
    """Margins of every candidate row at samples P, V (m, n, 3), no inflation or margin.

    Returns {(kind, a, b): (distance margin (m,) m, braking margin (m,))}:
    ``obstacle`` (agent a, obstacle b): clearance h (exact surface for non-spheres) and
    the filter's braking row braking_speed(h, a_n, dt) - c in m/s (>= 0 kept), with
    ``safeform.barriers.braking_speed``, c = max(-n . v, 0) and a_n = braking_fraction
    sum_c a_max,c |n_c|, n the filter's normal: from the centre for spheres, the
    outward normal at the nearest point of the exact surface for boxes, cylinders and
    meshes (``ObstacleSet.surface_distance``, as ``QPFilter`` builds the row);
    ``separation`` (a < b): ||d|| - 2 R_S and its braking margin (m/s);
    ``range`` (a < b, range pairs): R_C - ||d|| and R_C^2 - ||stopping point||^2 (m^2).
    ``brake_margin`` (m) is taken off h in the braking margins.
    """
    from safeform.barriers import braking_speed

    obs = world.obstacles
    out = {}
    a_bf, dt = world.braking_fraction, world.dt

    def brake(nvec, W, h):
        c = np.maximum(-np.einsum("...c,...c->...", nvec, W), 0.0)
        a_n = a_bf * np.abs(nvec) @ world.a_max
        return braking_speed(h, a_n, dt) - c

    def unit(D):
        return D / np.maximum(np.linalg.norm(D, axis=-1), 1e-12)[..., None]

    for k in range(len(obs)):
        D = P - obs.centers[k]
        if obs.kind[k] == SPHERE:
            cl = np.linalg.norm(D, axis=-1) - obs.radii[k] - world.R_S
            nvec = unit(D)
        else:
            sd, nrm, _ = obs.surface_distance(P.reshape(-1, 3), k)
            cl = (sd - world.R_S).reshape(P.shape[:2])
            nvec = nrm.reshape(P.shape)
        bm = brake(nvec, V, cl - brake_margin)
        for i in range(world.n):
            out[("obstacle", i, k)] = (cl[:, i], bm[:, i])
    a_b = a_bf * float(world.a_max.min())
    for i, j in zip(*np.triu_indices(world.n, 1)):
        i, j = int(i), int(j)
        D, W = P[:, i] - P[:, j], V[:, i] - V[:, j]
        dist = np.linalg.norm(D, axis=-1)
        out[("separation", i, j)] = (dist - 2 * world.R_S, brake(unit(D), W, dist - 2 * world.R_S - brake_margin))
        if world.range_mask[i, j]:
            w = np.linalg.norm(W, axis=-1)
            stop = D + (1.5 * dt + w / (2 * a_b))[:, None] * W
            out[("range", i, j)] = (world.R_C - dist, world.R_C**2 - np.einsum("mc,mc->m", stop, stop))
    return out


def select_rows(world: World, params: OptimalParams, plan: Plan) -> dict[tuple[str, int, int], np.ndarray]:
    """Pruning: which samples (2K+1,) of each candidate row get a row.

    Distance rows (``obstacle``, ``separation``, ``range``): the samples where ``plan``
    (the guess) comes within ``prune_distance`` of the constraint (range: of R_C, or
    where the pair's relative speed exceeds 0.3 m/s, as in assembly), less, for pairs,
    the flight samples where the tube implies the row (:func:`tube_implied`). Obstacle
    braking rows: the knots where the guess's braking margin braking_speed(h - brake_margin) - c
    (m/s, c its closing speed) is below ``prune_brake_speed``, or its clearance is within
    ``prune_distance``. The filter's braking rows bind at any distance when the closing
    speed is high (at 4 m/s it brakes from ~9 m away), so no distance alone prunes them;
    a row the guess keeps by more than 3 m/s would need the plan to close 3 m/s faster
    than the guess, or to come that much nearer: measured on eleven_spheres and the
    sphere grids with 4 and 10 agents, no pruned row came within 0.5 m/s of binding at
    the solution (2.5 m/s left out 2 rows within 0.1 m/s of binding on eleven_spheres,
    2 m/s 13). Pair braking rows (``separation_braking``, ``range_braking``), pairs that
    can come close: every knot of the assembly phase (the plan assembles faster than the
    guess, relative speeds are its own there), and after it only the knots where the
    guess pair is within ``prune_distance`` of the constraint or its braking margin is
    below ``prune_speed`` (separation), or its stopping point is within
    ``prune_distance`` of R_C (range): a formation flying in its tube (relative
    positions within 2 eps_f of the slots') keeps the rest far from binding. Midpoints
    are left to the dense check, and the active-set loop adds any sample the solution
    violates, of any pair.
    """
    P, V = plan_samples(plan)
    K = len(plan.A)
    implied = tube_implied(world, params, plan)
    sel = {}
    knots = np.zeros(2 * K + 1, bool)
    knots[:K + 1] = True
    assembly = np.zeros(2 * K + 1, bool)
    assembly[:params.knots_assembly + 2] = True  # knots 0 .. N_a + 1 (the guess has the problem's grid)
    bm_o = {key: bm for key, (_, bm) in row_margins(world, P, V, params.brake_margin).items() if key[0] == "obstacle"}
    for key, (dm, bm) in row_margins(world, P, V).items():
        mask = dm < params.prune_distance
        if key[0] == "range":
            w = np.linalg.norm(V[:, key[1]] - V[:, key[2]], axis=-1)
            mask |= w > 0.3
        near = mask
        if key in implied:
            mask = mask & ~implied[key]
        if mask.any():
            sel[key] = mask
        if not params.braking_rows:
            continue
        if key[0] == "obstacle":
            brake = knots & (mask | (bm_o[key] < params.prune_brake_speed))
        elif key[0] == "separation":
            brake = knots & (assembly | near | (bm < params.prune_speed))
        else:  # range: bm = R_C^2 - ||stop||^2 < R_C^2 - (R_C - prune_distance)^2
            near = bm < world.R_C**2 - max(world.R_C - params.prune_distance, 0.0) ** 2
            brake = knots & (assembly | near)
        if brake.any():
            sel[(key[0] + "_braking",) + key[1:]] = brake
    return sel


def tube_implied(world: World, params: OptimalParams, plan: Plan) -> dict[tuple[str, int, int], np.ndarray]:
    """The pair distance rows that the formation tube implies, by sample (2K+1,) bool:
    {(``separation`` or ``range``, i, j): mask}, on the flight phase's samples (knots
    N_a..K, midpoints N_a..K-1) of ``plan``'s grid.

    On a flight interval both agents fly constant accelerations, so e_i(t) = p_i - p_L - o_i
    is a quadratic in t, and the tube holds it within eps at the interval's two knots and
    its midpoint. A quadratic within eps at 0, h/2 and h has |e'| <= 8 eps / h at the
    ends and 2 eps / h at the midpoint; for the pair, with e_ij = eps_i + eps_j (eps_L =
    0, eps_i = eps_f + (1 - sigma) ||o_i - o_L|| + w_t, the widest :func:`tube_radii`
    gets, since omega_bar <= 1 and max(0, 1 - d / D_w) <= 1):

        ||p_i - p_j|| in [|o_i - o_j| - e_ij, |o_i - o_j| + e_ij],   ||v_i - v_j|| <= 8 e_ij / h,

    so the row's relative travel ||w|| h/4 + ||a_max|| (h/4)^2 is at most
    2 e_ij + ||a_max|| (h/4)^2, and the separation row holds wherever
    |o_i - o_j| - 3 e_ij - ||a_max|| (h/4)^2 >= 2 R_S + clearance_margin, the range row
    wherever |o_i - o_j| + 3 e_ij + ||a_max|| (h/4)^2 <= R_C - clearance_margin.
    h is taken as twice the guess's step (the solve does not double it: T stays within
    a few % of the guess's); the dense check would find any row broken all the same.
    """
    K, N_a = len(plan.A), params.knots_assembly
    if K <= N_a:
        return {}
    flight = np.zeros(2 * K + 1, bool)
    flight[N_a:K + 1] = True
    flight[K + 1 + N_a:] = True
    h = np.diff(plan.t)
    h_s = np.concatenate([np.maximum(np.r_[h[:1], h], np.r_[h, h[-1:]]), h])  # a sample's window, as built
    acc = float(np.linalg.norm(params.box_margin * world.a_max)) * (2 * h_s / 4) ** 2
    O = world.rel_offsets
    eps = params.eps_f + (1.0 - params.squeeze) * np.linalg.norm(O, axis=1) + params.tube_widen
    eps[world.leader] = 0.0
    out = {}
    for i, j in zip(*np.triu_indices(world.n, 1)):
        i, j = int(i), int(j)
        e = float(eps[i] + eps[j])
        o = float(np.linalg.norm(O[i] - O[j]))
        out[("separation", i, j)] = flight & (o - 3 * e - acc >= 2 * world.R_S + params.clearance_margin)
        if world.range_mask[i, j]:
            out[("range", i, j)] = flight & (o + 3 * e + acc <= world.R_C - params.clearance_margin)
    return out


def dense_check(world: World, params: OptimalParams, plan: Plan, dt: float | None = None) -> dict[str, Any]:
    """Check a plan every ``dt`` (default ``params.check_dt``) and at its knots against
    every candidate row in its exact form (no inflation, no margins; see :func:`row_margins`).

    Returns the worst distance margin of each kind (``obstacle``, ``separation``,
    ``range``; m, < 0 violated), the worst braking margin of each (``*_braking``:
    m/s for obstacles and separation, m^2 for range), and ``violated``: {(kind, a, b): sorted interval indices} where a
    distance margin (kind) or braking margin (kind + ``_braking``) is negative.
    """
    dt = dt or params.check_dt
    # the knots themselves too: the braking rows are the plan's rows there, pruned or not
    ts = np.union1d(np.arange(plan.t[0], plan.t[-1] + dt, dt), plan.t)
    P, V = plan.sample(ts)
    m = row_margins(world, P, V)
    out: dict[str, Any] = {}
    violated = {}
    interval = np.clip(np.searchsorted(plan.t, ts, side="right") - 1, 0, len(plan.A) - 1)
    for key, (dm, bm) in m.items():
        kind = key[0]
        out[kind] = min(out.get(kind, math.inf), float(dm.min()))
        bk = kind + "_braking"
        out[bk] = min(out.get(bk, math.inf), float(bm.min()))
        for kk, bad in ((key, dm < 0), ((bk,) + key[1:], bm < 0)):
            if bad.any():
                violated[kk] = sorted(set(interval[bad].tolist()))
    out["violated"] = violated
    return out


def pruned_breaks(world: World, params: OptimalParams, plan: Plan, selection: dict, replan: bool = False
                  ) -> dict[tuple[str, int, int], list[int]]:
    """The obstacle braking rows that :func:`select_rows` left out and that ``plan`` breaks
    at a knot, as the problem would have written them (h less ``brake_margin``):
    {(``obstacle_braking``, agent, obstacle): the intervals of those knots}. Knot 0 of a
    re-plan (``replan``) is the present state and has no rows. Empty without braking rows."""
    if not params.braking_rows or not len(world.obstacles):
        return {}
    K = len(plan.A)
    out: dict[tuple[str, int, int], list[int]] = {}
    for key, (_, bm) in row_margins(world, plan.P, plan.V, params.brake_margin).items():
        if key[0] != "obstacle":
            continue
        kept = selection.get(("obstacle_braking",) + key[1:], np.zeros(2 * K + 1, bool))[:K + 1]
        bad = (bm < 0) & ~kept
        if replan:
            bad[0] = False
        if bad.any():
            out[("obstacle_braking",) + key[1:]] = sorted({min(int(k), K - 1) for k in np.flatnonzero(bad)})
    return out


def _widen(selection: dict, violated: dict, K: int) -> bool:
    """Add to ``selection`` the samples of the violated intervals and their neighbours
    (knots m-1 .. m+2, midpoints m-1 .. m+1); True if anything was new."""
    new = False
    for key, intervals in violated.items():
        mask = selection.setdefault(key, np.zeros(2 * K + 1, bool))
        before = mask.copy()
        for m in intervals:
            for mm in range(max(m - 1, 0), min(m + 2, K)):
                mask[mm] = mask[mm + 1] = mask[K + 1 + mm] = True
        new |= bool((mask != before).any())
    return new


def plan_flight(scenario: Scenario | World, params: OptimalParams, guess: Guess | None = None,
                start: tuple[np.ndarray, np.ndarray] | None = None, max_cpu_time: float | None = None,
                t0: float = 0.0) -> PlanSolution:
    """Build and solve the whole-flight problem, with the active-set loop (module
    docstring). ``t0`` shifts the returned plan's times (a re-plan's start), s."""
    world = scenario if isinstance(scenario, World) else World.of(scenario)
    guess = guess or initial_guess(world, params)
    tb = time.perf_counter()
    prob = build_problem(world, params, guess, start)
    build = time.perf_counter() - tb
    x0 = None
    iters = 0
    solve_time = cpu_time = 0.0
    rounds = 0
    budget = float(max_cpu_time or params.max_cpu_time)

    def round_of(**solve_kw):
        # one solve of ``prob``: its cost added to the totals, its plan checked
        nonlocal rounds, iters, solve_time, cpu_time, build
        x, info = solve_problem(prob, params, **solve_kw)
        rounds += 1
        iters += info["iterations"]
        solve_time += info["solve_time"]
        cpu_time += info["cpu_time"]
        build += info["setup_time"]
        t_a, T, plan = prob.unpack(x)
        check = dense_check(world, params, plan)
        pruned = pruned_breaks(world, params, plan, prob.selection, start is not None)
        return x, info, t_a, T, plan, check, pruned

    while True:
        x, info, t_a, T, plan, check, pruned = round_of(max_cpu_time=max(budget - cpu_time, 1.0), x0=x0)
        if not info["success"] or rounds > params.active_set_rounds:
            break  # a point taken at a limit gets no further round (by choice: one rule for every limit)
        selection = {k: v.copy() for k, v in prob.selection.items()}
        violated = {k: v for k, v in check["violated"].items() if params.braking_rows or not k[0].endswith("_braking")}
        for k, v in pruned.items():
            violated[k] = sorted(set(violated.get(k, [])) | set(v))
        if not _widen(selection, violated, prob.K):
            break
        tb = time.perf_counter()
        x0 = x
        prob = build_problem(world, params, guess, start, selection)
        build += time.perf_counter() - tb
    if (start is None and info["status"] in _LIMITS and not info["feasible"] and params.polish_cpu_time > 0
            and info["constraint_violation"] <= POLISH_VIOLATION and np.all(np.isfinite(x))):
        # (P), the cold solve only: a limit reached at a point within POLISH_VIOLATION of
        # feasibility: one more solve of the same problem from it, its multipliers
        # warm-started (a failed re-plan keeps a plan that flies; a failed cold solve is
        # a fallback)
        x, info, t_a, T, plan, check, pruned = round_of(max_cpu_time=params.polish_cpu_time, x0=x,
                                                        duals=(info["lam_g"], info["lam_x"]))
    # A violated distance row is a plan that is not safe: a failure. A braking row
    # violated between samples only means that the filter will act there (a few steps,
    # by about the violation): reported, not a failure. A point where IPOPT stopped at its
    # CPU limit is a plan when it keeps every row (within FEASIBLE_VIOLATION) and the
    # dense check: feasible, only not proved minimal; ``converged`` says which.
    clean = not any(kind in ("obstacle", "separation", "range") for kind, _, _ in check["violated"])
    plan.t = plan.t + t0
    dense = {k: v for k, v in check.items() if isinstance(v, float)}
    dense["violated_distance_rows"] = float(sum(k[0] in ("obstacle", "separation", "range") for k in check["violated"]))
    dense["violated_braking_rows"] = float(sum(k[0].endswith("_braking") for k in check["violated"]))
    dense["pruned_braking_rows_broken"] = float(len(pruned))
    return PlanSolution(success=bool((info["success"] or info["feasible"]) and clean), status=info["status"],
                        converged=bool(info["success"]), iterations=iters,
                        constraint_violation=info["constraint_violation"], solve_time=solve_time,
                        solve_cpu_time=cpu_time, build_time=build,
                        t_a=t_a, T=T, plan=plan, rounds=rounds, rows=prob.rows(), dense_check=dense)


# ---- the planner ------------------------------------------------------------------------


class OptimalPlanner:
    """The whole-flight min-time plan, tracked with delay compensation (NominalPlanner).

    ``reset`` solves (cold); ``step`` runs :class:`planners.tracking.TrackingLaw` on the
    plan and re-plans when the predicted tracking error exceeds
    ``params.replan_threshold``. If the first solve fails, ``fallback_reason`` says why
    and the paper's planner flies instead (``perturbs_leader`` then becomes True).
    ``solution`` is the last :class:`PlanSolution`; ``plan_info`` the summary for the
    report (the first solve, and every re-plan).
    """

    name = "optimal"
    perturbs_leader = False
    #: Its own parameter schema: a scenario gives them as ``planner.optimal: {...}``.
    Params = OptimalParams

    def __init__(self, params: OptimalParams | None = None) -> None:
        self._given = params
        self.params = params or OptimalParams()
        self.fallback_reason: str | None = None
        self.plan_info: dict = {}
        self.solution: PlanSolution | None = None
        self._fallback = None
        self._target = np.zeros(3)
        self.subgoals: list[tuple[float, np.ndarray]] = []

    @property
    def target(self) -> np.ndarray:
        """The leader's plan goal, (3,), m (the fallback's target if it flies)."""
        if self._fallback is not None:
            return self._fallback.target
        return self._target.copy()

    def reset(self, scenario: Scenario, rng: np.random.Generator) -> None:
        """Solve the whole flight from rest at the scenario's start (no cache)."""
        from .tracking import TrackingLaw

        if self._given is None:  # built by name (make_planner): the scenario's planner.optimal section
            own = scenario.planner.params("optimal")
            self.params = own if isinstance(own, OptimalParams) else OptimalParams()
        self.sc = scenario
        self.world = World.of(scenario)
        self._target = self.world.goal.copy()
        self.subgoals = [(0.0, self._target.copy())]
        self.fallback_reason = None
        self._fallback = None
        self.perturbs_leader = False
        self.replans: list[dict] = []
        try:
            sol = plan_flight(self.world, self.params)
        except Exception as exc:  # a guess or build that cannot be made is a failed solve too
            sol = None
            reason = f"optimal plan could not be built: {type(exc).__name__}: {exc}"
        else:
            reason = None if sol.success else (
                f"IPOPT status {sol.status} after {sol.iterations} iterations, {sol.solve_time:.1f} s "
                f"(constraint violation {sol.constraint_violation:.2g}, dense check {sol.dense_check})")
        self.solution = sol
        self.plan_info = {"initial": sol.to_dict() if sol is not None else None, "replans": self.replans}
        if reason is not None:
            from .paper import PaperPlanner

            warnings.warn(f"optimal planner falls back to the paper planner: {reason}", RuntimeWarning, stacklevel=2)
            self.fallback_reason = reason
            self.plan_info["fallback_reason"] = reason
            self._fallback = PaperPlanner()
            self._fallback.reset(scenario, rng)
            self.perturbs_leader = True
            self.subgoals = self._fallback.subgoals
            return
        self.law = TrackingLaw(self.world.v_max, self.world.a_max, self.world.dt, scenario.delay_steps,
                               self.params.k_p, self.world.n, self.params.feedback_brake)
        self._t_a_abs, self._T_abs = sol.t_a, sol.T
        self._next_replan = 0.0

    def step(self, obs: Observation) -> np.ndarray:
        """Nominal velocities (n, 3), m/s: the tracking law on the plan (see tracking)."""
        if self._fallback is not None:
            return self._fallback.step(obs)
        plan = self.solution.plan
        p_hat = self.law.predict(obs.p_delayed)
        p_ref, _ = plan.sample(obs.t)
        err = float(np.linalg.norm(p_ref[0] - p_hat, axis=1).max())
        if err > self.params.replan_threshold and obs.t < self._T_abs and obs.t >= self._next_replan:
            self._replan(obs.t, p_hat)
            plan = self.solution.plan
        return self.law.command(plan, obs.t, obs.p_delayed)

    def _replan(self, t: float, p_hat: np.ndarray) -> None:
        """Re-plan from the predicted state (p_hat, the last command), warm-started from
        the remaining plan; a failed re-plan keeps the old plan (and is recorded). A re-plan
        that stops at its limit at a feasible point is adopted like the first solve (its
        record says ``converged: False``)."""
        v_now = self.law.last_command()
        guess = guess_from_plan(self.solution.plan, t, self._t_a_abs, self._T_abs, self.params, self.world)
        guess.plan.P[0], guess.plan.V[0] = p_hat, v_now
        try:
            sol = plan_flight(self.world, self.params, guess, start=(p_hat, v_now),
                              max_cpu_time=self.params.replan_max_cpu_time, t0=t)
        except Exception as exc:
            self.replans.append({"t": t, "success": False, "status": f"{type(exc).__name__}: {exc}"})
            self._next_replan = t + REPLAN_COOLDOWN
            return
        rec = {"t": t} | sol.to_dict()
        self.replans.append(rec)
        if sol.success:
            self.solution = sol
            self._t_a_abs, self._T_abs = t + sol.t_a, t + sol.T
        else:
            self._next_replan = t + REPLAN_COOLDOWN
