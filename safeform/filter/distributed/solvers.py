"""Tiny dense QPs: one agent's step, 3 unknowns and a few rows.

minimise sum_c w_c (z_c - z_nom,c)^2 subject to lo <= z <= hi and A z >= l, in the scaled
unknown z = (v - v_prev) / (a_max dt). ``daqp`` (a dual active-set solver for small dense
QPs) is the default; ``osqp`` solves the same problem, for the comparison of
:func:`safeform.filter.distributed.filter.bench_local_solvers`. Solvers are imported when
first used, so that naming the filter imports neither.
"""

from __future__ import annotations

import numpy as np

#: status of a local solve
SOLVED, INFEASIBLE, FAILED = range(3)


def solve_daqp(w: np.ndarray, z_nom: np.ndarray, lo: np.ndarray, hi: np.ndarray, A: np.ndarray,
               l: np.ndarray, soft: np.ndarray | None = None) -> tuple[np.ndarray | None, int, int]:
    """(z (3,), status, iterations) of the local QP with daqp; rows where ``soft`` is True
    may be violated if nothing else is feasible (daqp's soft constraints, least violation)."""
    import daqp

    H = np.diag(2.0 * w)
    f = -2.0 * w * z_nom
    m = len(l)
    bu = np.concatenate([hi, np.full(m, 1e30)])
    bl = np.concatenate([lo, l])
    sense = np.zeros(3 + m, dtype=np.int32)
    if soft is not None:
        sense[3:][soft] = 8
    x, _, flag, info = daqp.solve(H, f, np.ascontiguousarray(A, dtype=float), bu, bl, sense)
    iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
    if flag == 1 or flag == 2:
        return np.asarray(x, float), SOLVED, iters
    if flag in (-1,):
        return None, INFEASIBLE, iters
    return None, FAILED, iters


def solve_osqp(w: np.ndarray, z_nom: np.ndarray, lo: np.ndarray, hi: np.ndarray, A: np.ndarray,
               l: np.ndarray, soft: np.ndarray | None = None) -> tuple[np.ndarray | None, int, int]:
    """(z (3,), status, iterations) of the local QP with OSQP (set up per solve). Rows
    marked ``soft`` are left out (OSQP has no soft rows; the hard ones remain)."""
    if soft is not None:
        A, l = A[~soft], l[~soft]
    import osqp
    import scipy.sparse as sp

    m = len(l)
    P = sp.csc_matrix(np.diag(2.0 * w))
    q = -2.0 * w * z_nom
    Af = sp.csc_matrix(np.vstack([np.eye(3), A]))
    lb = np.concatenate([lo, l])
    ub = np.concatenate([hi, np.full(m, np.inf)])
    solver = osqp.OSQP()
    solver.setup(P, q, Af, lb, ub, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polishing=True, verbose=False)
    res = solver.solve(raise_error=False)
    status = res.info.status_val
    if status in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) and res.x is not None:
        return np.asarray(res.x, float), SOLVED, int(res.info.iter)
    if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
        return None, INFEASIBLE, int(res.info.iter)
    return None, FAILED, int(res.info.iter)


SOLVERS = {"daqp": solve_daqp, "osqp": solve_osqp}
