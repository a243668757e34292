"""Compiled per-step kernels of the distributed filter (numba).

:meth:`safeform.filter.distributed.filter.DistributedFilter._agent_step` is the readable
definition of one agent's step; :func:`local_shortcut` runs its first branch (the nominal
clipped into the agent's boxes meets every soft row, so it is the local QP's solution and
no solver is called) for every agent in one call, so that only the agents whose rows
bind reach Python. ``tests/test_distributed.py`` checks the two against each other.

Compiled on first use and cached beside this file; ``NUMBA_DISABLE_JIT=1`` runs them as
plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def local_shortcut(v, v_nom, G, b_soft, b_hard, order, starts, v_max, a_max, dt, z_cap, margin):
    """Every agent's shortcut: (out (n, 3), done (n,) bool).

    Agent i's rows are ``order[starts[i]:starts[i + 1]]`` of G (m, 3), b_soft, b_hard (m,)
    (G v_i >= b, m/s). With z = (v_i - v_prev) / (a_max dt), z_box = the nominal's z
    (capped at +-z_cap) clipped into the velocity and acceleration boxes, and every row
    scaled to a unit vector in z, ``done[i]`` says that z_box keeps every soft row by
    ``margin`` (z-units) and no hard row is degenerate (a zero row that asks for more than
    nothing); ``out[i]`` is then v_prev + a_max dt z_box, the local QP's solution.
    Agents with a non-finite nominal are never done.
    """
    n = v.shape[0]
    out = np.zeros((n, 3))
    done = np.zeros(n, dtype=np.bool_)
    sc = np.empty(3)
    zb = np.empty(3)
    for c in range(3):
        sc[c] = a_max[c] * dt
    for i in range(n):
        finite = True
        for c in range(3):
            lo = max(-v_max[c], v[i, c] - a_max[c] * dt)
            hi = min(v_max[c], v[i, c] + a_max[c] * dt)
            z_lo = (lo - v[i, c]) / sc[c]
            z_hi = (hi - v[i, c]) / sc[c]
            zn = (v_nom[i, c] - v[i, c]) / sc[c]
            if not math.isfinite(zn):
                finite = False
            zn = min(max(zn, -z_cap), z_cap)
            zb[c] = min(max(zn, z_lo), z_hi)
        if not finite:
            continue
        ok_all = True
        for s in range(starts[i], starts[i + 1]):
            r = order[s]
            nn = 0.0
            gv = 0.0
            az = 0.0
            for c in range(3):
                a = G[r, c] * sc[c]
                nn += a * a
                gv += G[r, c] * v[i, c]
                az += a * zb[c]
            nrm = math.sqrt(nn)
            if nrm > 1e-12:
                if not az / nrm >= (b_soft[r] - gv) / nrm + margin:
                    ok_all = False
                    break
            elif b_hard[r] - gv > 0.0:
                ok_all = False  # degenerate hard row: the Python path reports it infeasible
                break
        if ok_all:
            done[i] = True
            for c in range(3):
                out[i, c] = v[i, c] + sc[c] * zb[c]
    return out, done
