"""The safety-filter QP written in cvxpy: the reference the OSQP path is checked against.

It is formulated independently of ``safeform.filter.qp.filter``'s scaling and sparse layout, in
velocity units, from the same inputs (the rows J . v >= b of :class:`SafetyRows`, the
limits and the nominal)::

    minimise   sum ||v - v_sat||^2 + w_s * sum(s) + w_q * sum(s^2)
    subject to max(-v_max, v(t) - a_max dt) <= v <= min(v_max, v(t) + a_max dt)
               (Ji . v_i + Jj . v_j) / |C| + s >= b / |C| + margin,  s >= 0   (active rows)

with v_sat the nominal capped at Z_CAP acceleration boxes per axis and w_s, w_q the slack
weights expressed in these units (rho a_min dt (1 + Z_CAP) and SLACK_QUAD (1 + Z_CAP)), and
|C| each row's length in units of the acceleration box (the OSQP path's normalisation,
which sets how slack is weighed). The minimiser is the same as the OSQP problem's: the
objectives differ by a positive factor only.

The formulation's constants (Z_CAP, MARGIN_Z, COST_SCALE, SLACK_QUAD) are written down here
again rather than imported from the filter, so that the reference does not lean on the
code it checks; ``tests/test_layers.py`` checks that the two sets agree. Importing this
module loads neither the QP filter nor its numba kernels: the rows and limits are only read.

Two forms: :func:`solve_reference` builds and solves a fresh problem (the "cvxpy
rebuilt each step" baseline of the benchmark) and :class:`ParametricReference` builds
one DPP problem with parameters and re-solves it (the "cvxpy with parameters" baseline).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cvxpy as cp
import numpy as np

if TYPE_CHECKING:
    from safeform.filter.qp.filter import FilterLimits, SafetyRows

#: The requested velocity change is capped at this many acceleration boxes per axis.
Z_CAP = 10.0
#: Margin added to every safety row, in units of a_min dt.
MARGIN_Z = 1e-3
#: The OSQP objective is divided by this (1 + Z_CAP); the slack weights carry it here.
COST_SCALE = 1.0 + Z_CAP
#: Quadratic weight on the slacks beside the L1 weight (z-units).
SLACK_QUAD = 1.0
#: What cvxpy raises when a solver fails; callers catch it without importing cvxpy.
SolverError = cp.error.SolverError

#: A bound that stands for "no row" in the parametric problem (parameters cannot be -inf).
_FAR = -1.0e6


def _data(v: np.ndarray, v_nom: np.ndarray, rows: SafetyRows, limits: FilterLimits):
    n = rows.layout.n
    dv = limits.a_max * limits.dt
    s_ref = limits.a_min * limits.dt
    v = np.asarray(v, float).reshape(n, 3)
    v_sat = v + np.clip(np.asarray(v_nom, float).reshape(n, 3) - v, -Z_CAP * dv, Z_CAP * dv)
    lo = np.maximum(-limits.v_max, v - dv)
    hi = np.minimum(limits.v_max, v + dv)
    # a start beyond v_max by more than a step: braking back towards the box at a_max,
    # the same on either side (the OSQP path's box, kernels.step_vectors)
    empty = lo > hi
    back = np.where(v > 0, v - dv, v + dv)
    lo, hi = np.where(empty, back, lo), np.where(empty, back, hi)
    G = np.zeros((rows.layout.M, 3 * n))
    lay = rows.layout
    for m in range(lay.M):
        G[m, 3 * lay.i[m] : 3 * lay.i[m] + 3] += rows.Ji[m]
        if lay.j[m] >= 0:
            G[m, 3 * lay.j[m] : 3 * lay.j[m] + 3] += rows.Jj[m]
    # the same row normalisation as the OSQP path: unit length in z-space
    coef = np.tile(dv / s_ref, n)
    norm = np.maximum(np.sqrt(((G * coef) ** 2).sum(axis=1)), 1e-12)
    b = (rows.b + MARGIN_Z * s_ref * norm) / norm
    G = G / norm[:, None]
    w_s = limits.slack_weight * s_ref * COST_SCALE
    return v_sat, lo, hi, G, b, w_s


def solve_reference(v, v_nom, rows: SafetyRows, limits: FilterLimits, solver: str = "CLARABEL") -> np.ndarray:
    """Solve the step's QP from scratch with cvxpy; returns v (n, 3)."""
    v_sat, lo, hi, G, b, w_s = _data(v, v_nom, rows, limits)
    n = rows.layout.n
    act = np.flatnonzero(rows.active)
    x = cp.Variable(3 * n)
    cons = [x >= lo.ravel(), x <= hi.ravel()]
    cost = cp.sum_squares(x - v_sat.ravel())
    if len(act):
        s = cp.Variable(len(act), nonneg=True)
        cons.append(G[act] @ x + s >= b[act])
        cost = cost + w_s * cp.sum(s) + SLACK_QUAD * COST_SCALE * cp.sum_squares(s)
    # The box is a_max dt = 1e-3 m/s wide, so a velocity error of 1e-5 m/s changes the cost
    # by ~1e-10: below Clarabel's default gap tolerance (1e-8), which let it stop 2e-5 m/s
    # short of the optimum. The reference is only a reference if it is solved tightly.
    opts = {"tol_gap_abs": 1e-13, "tol_gap_rel": 1e-13, "tol_feas": 1e-12} if solver == "CLARABEL" else {}
    cp.Problem(cp.Minimize(cost), cons).solve(solver=solver, **opts)
    return np.asarray(x.value).reshape(n, 3)


class ParametricReference:
    """One cvxpy problem with parameters for a fixed layout, re-solved every step."""

    def __init__(self, n: int, M: int, solver: str = "OSQP", **solver_options):
        self.n, self.M = n, M
        self.solver = solver
        self.options = solver_options
        self.v_sat = cp.Parameter(3 * n)
        self.lo = cp.Parameter(3 * n)
        self.hi = cp.Parameter(3 * n)
        self.G = cp.Parameter((M, 3 * n))
        self.b = cp.Parameter(M)
        self.w_s = cp.Parameter(nonneg=True)
        self.x = cp.Variable(3 * n)
        self.s = cp.Variable(M, nonneg=True)
        cost = (cp.sum_squares(self.x - self.v_sat) + self.w_s * cp.sum(self.s)
                + SLACK_QUAD * COST_SCALE * cp.sum_squares(self.s))
        cons = [self.x >= self.lo, self.x <= self.hi, self.G @ self.x + self.s >= self.b]
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def solve(self, v, v_nom, rows: SafetyRows, limits: FilterLimits) -> np.ndarray:
        """Set the parameters from this step's data, solve, return v (n, 3)."""
        v_sat, lo, hi, G, b, w_s = _data(v, v_nom, rows, limits)
        G = np.where(rows.active[:, None], G, 0.0)
        b = np.where(rows.active, b, _FAR)
        self.v_sat.value, self.lo.value, self.hi.value = v_sat.ravel(), lo.ravel(), hi.ravel()
        self.G.value, self.b.value, self.w_s.value = G, b, w_s
        self.problem.solve(solver=self.solver, warm_start=True, **self.options)
        return np.asarray(self.x.value).reshape(self.n, 3)
