"""The OSQP safety filter: one QP per control step for all agents' next velocities.

Problem (SPEC.md, "The safety-filter QP"), decision v (n, 3) and slacks s >= 0::

    minimise   sum_i ||v_i - v_nom_i||^2 + rho * sum(s)
    subject to |v_i,c| <= v_max,c                          velocity box, per axis
               |v_i,c - v_i,c(t)| <= a_max,c dt            acceleration box, per axis
               J_i . v_i + J_j . v_j + s_r >= b_r          safety rows r (below)

Safety rows, each one written J . v >= b in m/s (see safeform.barriers for h and n):

* obstacle / pair separation, discrete CBF: h + dt n.(dv) >= (1 - kappa) h, so
  n . v >= -kappa h / dt; exact lower bound of the next h for convex sets. Sphere
  obstacles use the closed form about their centre; a box, cylinder or mesh is
  linearised every step at the nearest point q of its exact surface (signed distance and
  outward normal from ``ObstacleSet.surface_distance``), which makes the row the
  half-space n . (p + dt v - q) - R_S >= (1 - kappa) h about q. That is an exact
  lower bound for convex shapes (boxes, cylinders, convex meshes); for a non-convex mesh
  it is the local first-order barrier, and the audit checks the exact shape anyway.
* communication range, the sufficient row of SPEC.md: with d = p_i - p_j, e = dt (v_i - v_j)
  and ||e|| <= delta = 2 sqrt(3) v_max dt, 2 d.e <= kappa (R_C^2 - ||d||^2) - delta^2.
* braking awareness for all three: the closing (or, for range, opening) speed stays within
  what braking along the row's normal n can still stop before the surface,
  c <= braking_speed(h) ~ sqrt(2 a_n h), a_n = braking_fraction * sum_c a_max,c |n_c| (the
  per-axis box decelerates along n by up to sum_c a_max,c |n_c|: a_min head-on to an axis,
  sqrt(3) a_max on a diagonal; planning with a_min everywhere braked diagonal flight
  towards every obstacle from ~5 m away). For range the opening speed is not enough:
  a pair turning about itself opens even at constant velocity (its tangential speed
  turns into opening speed), and a bound on the opening speed needed slack when agents
  swung past each other at 2 m/s. The range braking row keeps the pair's stopping point
  d + 1.5 dt w + w |w| / (2 a_brake) inside R_C instead (see ``safety_rows``). Without
  these rows a hard QP discovers a wall too late and goes infeasible within a few hundred
  steps. For an obstacle or a pair the braking row and the CBF row bound the same
  n . v, so they are one row with the larger bound (SafetyRows.braking says which);
  as two rows they doubled the KKT system OSQP refactors every step for nothing.

Formulation choices (improvements on SPEC.md, also in README "Design"):

* Scaling. The decision is the velocity change in units of the acceleration box,
  z = (v - v(t)) / (a_max dt), so the box is |z| <= 1 and OSQP's tolerances are relative
  to the box, not to 3 m/s. Safety rows are divided by a_min dt as well. The objective is
  divided by 1 + Z_CAP, so its gradient is at most about 2 per unit of z, and the slack
  weight ``slack_weight`` (default 100) in that scaled objective exceeds the multiplier of
  any normalised row: the L1 penalty is exact (slack only when no feasible point
  exists) without a weight so large that it ruins the conditioning.
* Row normalisation. Every safety row is scaled to a unit coefficient vector in z-space:
  multipliers are then bounded by the objective's gradient (at most about 2 per unit of
  z), so one modest slack weight (100) keeps the penalty exact for all rows, and OSQP is
  not slowed by a weight of 1e3 against a quadratic of 0.2.
* Rows that cannot bind anywhere in the acceleration box are opened (l = -inf), so the
  only finite row bounds are O(1) in z-units and OSQP's relative tolerance stays meaningful;
  this is also the exact narrow phase of the broad phase.
* A margin (``MARGIN_Z``, in z-units) is added to every safety row to absorb OSQP's
  inexactness; after solving, z is clipped back into the boxes exactly and every row is
  re-checked with the clipped value: a step is certified only if all rows hold without
  slack.
* Fixed layout: one slot of rows per (agent, obstacle rank) and per pair of a pair
  set; an unused slot is opened to (-inf, +inf). The pair set is all range pairs plus
  the pairs a broad phase finds close enough to matter; it changes only when a new
  pair becomes relevant.
* Reduced solve: OSQP is given only the finite rows, their slacks and the agents they
  involve; every other agent takes its clipped nominal. That is the whole QP's
  solution (see ``_Reduced``), with a KKT system of a few rows instead of all of them.
  The reduced problem is a sub-matrix of the fixed pattern, set up when its row set
  first appears and then updated (q, l, u, A values) and warm-started while it lasts.
* Nominal cap. The objective uses the requested change clipped per axis to +-Z_CAP
  boxes. The feasible change is within +-1 box, so a request beyond Z_CAP can only mean
  "as far as possible this way"; without the cap an APF nominal of 1000 m/s (the
  repulsion grows without bound near a surface) turns the QP into an ill-conditioned,
  nearly linear program that OSQP does not finish in 4000 iterations. The cap is per axis,
  so with no safety row active the QP still returns exactly the paper's clamp.
* Shortcut. When the nominal clipped into the box keeps every row (margin included),
  it is the QP's exact solution; the solver is then not called (iterations recorded as 0).
* Split (n > ``SPLIT_ABOVE``). The reduced QP falls apart into parts that share no agent
  (the connected components of the agents joined by their finite pair and range rows):
  its cost is a sum over agents and each row involves one part only, so its solution is
  the union of the parts' solutions. Each part is its own small OSQP problem, set up and
  warm-started while its row set lasts (one new row no longer sets up the whole swarm's
  problem again), and a part whose rows the clipped nominal keeps is the shortcut itself.
  The step's iteration count is the largest part's.
* The per-step arithmetic runs in compiled kernels (``safeform.filter.qp.kernels``); the NumPy
  functions here (``safety_rows``, ``build_safety_qp``) build the same rows and QP for
  inspection and tests.
* Broad phase without silent drops: an agent gets K_obs obstacle slots, the most urgent
  of the obstacles within reach (``obstacle_candidates``); the others within reach are
  kept aside, and a step is certified only if their rows hold at the output too (then
  the output also solves the QP with those rows). If one does not, the agents get more
  obstacle rows (``QPFilter.K_rows``) and the step is solved again.
* Failure: a solve stopped early (max_iter, inaccurate) is used only if the exact
  re-check of every row certifies it; any other status, OSQP's own exception, or a
  non-finite answer gives the strongest braking the acceleration box allows, and the
  step is marked with the reason (``FilterStep.reason``). Every other exception is a bug
  and propagates. A previous velocity outside the velocity box is braked back towards
  it the same way (reason ``overspeed``); a non-finite position or previous velocity is
  refused (``FilterInputError``).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import osqp
import scipy.sparse as sp

from safeform.filter.qp import kernels
from safeform.filter.base import (REASON_NOMINAL, REASON_NON_FINITE, REASON_OVERSPEED, REASON_SOLVER_ERROR,
                                  REASON_SOLVER_STATUS, REASON_UNFINISHED, STATUS_FALLBACK, STATUS_OK, STATUS_SLACK,
                                  FilterInputError, FilterStep)
from safeform.world.geometry import CYLINDER, SPHERE, ObstacleSet
from safeform.world.scenario import Scenario

#: Row kinds (the ``kind`` array of a layout). An obstacle or separation row carries both
#: its CBF bound and its braking bound (they share the normal, see "Safety rows"); a range
#: pair has two rows, the range CBF row and the range braking row.
OBSTACLE, SEPARATION, RANGE, RANGE_BRAKE = range(4)
ROW_KIND_NAMES = ("obstacle", "separation", "range", "range_braking")

#: Solver outcomes whose iterate is worth checking: solved, or stopped early (the rows
#: then decide, after clipping, whether the step is certified).
_USABLE = {
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
}
#: Margin added to every safety row, in units of a_min dt (1e-3 of the acceleration box).
MARGIN_Z = 1e-3
#: A row counts as active (binding) when its residual is below this, in z-units.
ACTIVE_TOL = 1e-4
#: Requested velocity changes are capped at this many acceleration boxes per axis in the
#: objective (see "Nominal cap" in the module docstring).
Z_CAP = 10.0
#: The objective is divided by this (1 + Z_CAP), so its gradient is O(1) in z-units; a
#: constant keeps P fixed, and OSQP need not refactor for it.
COST_SCALE = 1.0 + Z_CAP
#: Quadratic weight on the slacks (z-units) beside the L1 weight: it leaves the penalty
#: exact (the L1 weight alone decides whether slack is used) but makes the problem
#: strongly convex in the slacks; without it OSQP needed its 4000 iterations on steps
#: that need slack.
SLACK_QUAD = 1.0
#: Pairs that may need rows are searched every this many steps (n > 30), with the
#: distance two agents can close in that time added to the search radius.
PAIR_REFRESH = 20

#: Obstacle candidates are searched every this many steps, with the reach an agent can
#: cover in that time added (temporal coherence of the broad phase).
CANDIDATE_REFRESH = 20
#: The broad phase scores this many times K_obs nearest obstacles and keeps the K_obs
#: most urgent ones. (4 was too few in the bench's dense corridor: the nearest centres,
#: beside and behind an agent at speed, crowded out the obstacle ahead.)
CANDIDATE_POOL = 8
#: Rows whose bound is this far below the reachable range (z-units) are opened.
OPEN_BELOW = 1.0


@dataclass(frozen=True)
class FilterLimits:
    """What the filter enforces, read from a scenario. Vectors are per axis (3,)."""

    v_max: np.ndarray
    a_max: np.ndarray
    R_S: float
    R_C: float
    dt: float
    kappa: float
    slack_weight: float
    K_obs: int
    eps: float
    max_iter: int
    braking_fraction: float = 0.5

    @classmethod
    def from_scenario(cls, sc: Scenario) -> "FilterLimits":
        """Limits and filter settings of ``sc``."""
        f = sc.filter
        return cls(
            v_max=np.asarray(sc.limits.v_max, float),
            a_max=np.asarray(sc.limits.a_max, float),
            R_S=sc.limits.R_S,
            R_C=sc.limits.R_C,
            dt=sc.simulation.dt,
            kappa=f.kappa,
            slack_weight=f.slack_weight,
            K_obs=f.max_obstacle_rows,
            eps=f.eps,
            max_iter=f.max_iter,
            braking_fraction=f.braking_fraction,
        )

    @cached_property
    def a_min(self) -> float:
        """Smallest per-axis acceleration: a deceleration available in every direction."""
        return float(self.a_max.min())

    @cached_property
    def a_brake(self) -> float:
        """Deceleration the braking rows plan with: a fraction of a_min, m/s^2.

        Braking at the full a_min is feasible for one row alone, but an agent caught
        between two rows (an obstacle ahead, the range to a neighbour behind) has to
        brake for both at once; planning with a fraction leaves the rest of the box for
        resolving such conflicts.
        """
        return self.braking_fraction * self.a_min

    @cached_property
    def delta(self) -> float:
        """Bound on ||dt (v_i - v_j)||: 2 ||v_max|| dt, m."""
        return float(2.0 * np.linalg.norm(self.v_max) * self.dt)


@dataclass(frozen=True)
class RowLayout:
    """The fixed sparsity pattern: which agents each safety row involves.

    Rows hang off *slots*. Slots 0 .. n K_obs - 1 are obstacle slots (agent
    ``s // K_obs``, its nearest-obstacle rank ``s % K_obs``); the next P slots are the
    pairs of ``pairs``. Each slot has one row (its CBF and braking bounds together), and
    row r < n_slots is slot r; each range pair has two more (range CBF, range braking).
    Per row: ``kind``, agents ``i`` and ``j`` (``j = -1`` for obstacle rows; a pair row's
    Jacobian on j is the opposite of its Jacobian on i) and ``slot``.
    """

    n: int
    K_obs: int
    pairs: np.ndarray  # (P, 2)
    range_pair: np.ndarray  # (P,) bool
    kind: np.ndarray
    i: np.ndarray
    j: np.ndarray
    slot: np.ndarray

    @property
    def M(self) -> int:
        """Number of safety rows."""
        return len(self.kind)

    @property
    def range_slots(self) -> np.ndarray:
        """Slots of the range pairs, in the order of their range rows."""
        S = self.n_slots
        return self.slot[S : S + int(self.range_pair.sum())]

    @property
    def n_slots(self) -> int:
        """Number of slots: n K_obs obstacle slots, then one per pair."""
        return self.n * self.K_obs + len(self.pairs)

    @classmethod
    def build(cls, n: int, K_obs: int, pairs: np.ndarray, range_pair: np.ndarray) -> "RowLayout":
        """Lay out the rows for ``n`` agents, ``K_obs`` obstacle slots and ``pairs``."""
        pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
        range_pair = np.asarray(range_pair, bool)
        nO, P = n * K_obs, len(pairs)
        obs_slots = np.arange(nO)
        pair_slots = nO + np.arange(P)
        range_slots = pair_slots[range_pair]
        agent_of_obs = obs_slots // max(K_obs, 1)
        parts = [
            (OBSTACLE, obs_slots, agent_of_obs, -np.ones(nO, int)),
            (SEPARATION, pair_slots, pairs[:, 0], pairs[:, 1]),
            (RANGE, range_slots, pairs[range_pair, 0], pairs[range_pair, 1]),
            (RANGE_BRAKE, range_slots, pairs[range_pair, 0], pairs[range_pair, 1]),
        ]
        return cls(
            n=n,
            K_obs=K_obs,
            pairs=pairs,
            range_pair=range_pair,
            kind=np.concatenate([np.full(len(sl), kd) for kd, sl, _, _ in parts]).astype(np.int8),
            i=np.concatenate([ii for _, _, ii, _ in parts]).astype(int),
            j=np.concatenate([jj for _, _, _, jj in parts]).astype(int),
            slot=np.concatenate([sl for _, sl, _, _ in parts]).astype(int),
        )


@dataclass(frozen=True)
class SafetyRows:
    """Per-step values of every row of a layout: Ji . v_i + Jj . v_j >= b (m/s).

    ``Ji``, ``Jj`` (M, 3) (Jj is zero for obstacle rows); ``b`` (M,); ``active`` (M,)
    False for unused slots; ``obstacle`` (M,) the obstacle index of obstacle rows, else -1;
    ``h`` (M,) the barrier value (m) the row was built from; ``lhs_now`` (M,) the row's
    left side at the velocity of the previous step; ``braking`` (M,) True where ``b`` is
    a braking bound (for an obstacle or separation row: the braking bound exceeds the
    CBF bound).
    """

    layout: RowLayout
    Ji: np.ndarray
    Jj: np.ndarray
    b: np.ndarray
    active: np.ndarray
    obstacle: np.ndarray
    h: np.ndarray
    lhs_now: np.ndarray
    braking: np.ndarray


def braking_reach(speed: np.ndarray, limits: FilterLimits, horizon: float) -> np.ndarray:
    """Distance (n,) within which an obstacle's surface may matter in the next ``horizon`` s, m.

    ``speed`` (n,) is |v| in m/s. The usual reach is |v|^2 / (2 a_brake) + ||v_max|| horizon
    + 1 m + R_S. It is never less than the bound that makes it a guarantee: a slot row can
    bind only where some velocity of the acceleration box breaks it, i.e. where
    h < max(s^2 / (2 a_brake) + 1.5 s dt, s dt / kappa) with s the largest closing speed
    the agent reaches within the horizon, |v| + ||a_max|| (horizon + dt) (braking and CBF
    bounds of ``safety_rows``), after travelling up to ||v_max|| horizon. (With the default
    dt the 1 m dominates; with a coarse dt or a small kappa it would not.)
    """
    vnorm = float(np.linalg.norm(limits.v_max))
    usual = speed**2 / (2 * limits.a_brake) + vnorm * horizon + 1.0 + limits.R_S
    s = speed + float(np.linalg.norm(limits.a_max)) * (horizon + limits.dt)
    strict = np.maximum(s**2 / (2 * limits.a_brake) + 1.5 * s * limits.dt, s * limits.dt / limits.kappa)
    return np.maximum(usual, strict + vnorm * horizon + limits.R_S)


def exact_surface(obstacles: ObstacleSet, p: np.ndarray, agents: np.ndarray,
                  index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (E,) and outward normal (E, 3) of agents ``agents`` (E,) at ``p`` to
    obstacles ``index`` (E,): ``ObstacleSet.surface_distance``, in one compiled pass when
    they are all cylinders (kernels.cylinder_surface, the same bits)."""
    index = np.asarray(index, dtype=np.int64)
    if len(index) and (obstacles.kind[index] == CYLINDER).all():
        # the set's own cylinder arrays (axis midpoints; radius, -, half height)
        return kernels.cylinder_surface(p, np.asarray(agents, dtype=np.int64), index, obstacles._origin,
                                        obstacles._half)
    d, n, _ = obstacles.surface_distance(p[agents], index)
    return d, n


def obstacle_candidates(p: np.ndarray, v: np.ndarray, K: int, obstacles: ObstacleSet, limits: FilterLimits,
                        horizon: float, with_dropped: bool = False):
    """Broad phase: for each agent, up to K obstacles that may matter within ``horizon`` s.

    An obstacle matters when its surface is within braking reach (:func:`braking_reach`:
    |v|^2 / (2 a_brake), plus what the agent can cover in ``horizon`` at up to ||v_max||,
    plus 1 m). Of the obstacles that matter, the K most urgent are kept: the smallest
    margin left after braking, h - c^2 / (2 a_brake) - ||v_max|| horizon, with c the
    closing speed. (Nearest-centre order alone let an obstacle straight ahead enter the
    rows too late in clutter, while closer ones beside the path held the slots.) They are
    searched among the ``CANDIDATE_POOL * K`` nearest centres, a pool that is enlarged
    until it holds every obstacle within reach. Boxes, cylinders and meshes always join
    the pool (a large shape's centre can be far while its surface is near) and are ranked
    by their exact distance and normal.

    Returns (n, K) obstacle indices, -1 where a slot stays empty; with ``with_dropped``
    also (n, D) the obstacles that matter but did not fit into the K slots (-1 after the
    last, D >= 0): the filter checks their rows at its output instead.
    """
    p = np.ascontiguousarray(p, dtype=float)
    v = np.ascontiguousarray(v, dtype=float)
    n = len(p)
    if not len(obstacles) or K == 0:
        empty = np.full((n, K), -1, dtype=np.int64)
        return (empty, np.full((n, 0), -1, dtype=np.int64)) if with_dropped else empty
    speed = np.sqrt(np.einsum("ic,ic->i", v, v))
    vnorm = float(np.linalg.norm(limits.v_max))
    reach = braking_reach(speed, limits, horizon)
    kq = min(CANDIDATE_POOL * K, len(obstacles))
    if len(obstacles.non_spheres) == len(obstacles):
        # no spheres: every pool entry would be replaced below, so skip the search (the
        # same candidates in the same order)
        idx = np.full((n, 0), len(obstacles), dtype=np.int64)
    else:
        while True:
            _, idx = obstacles.nearest(p, kq, float(reach.max()))
            # a pool whose last neighbour is within the search bound may have left some out
            if kq == len(obstacles) or not (idx[:, -1] < len(obstacles)).any():
                break
            kq = min(2 * kq, len(obstacles))
    if len(obstacles.non_spheres):
        # A shape's bounding sphere can be much larger than the shape, so the nearest
        # centres may miss a wall the agent is about to touch: every non-sphere joins the
        # pool, with its exact distance.
        if idx.shape[1]:
            idx = np.where(np.isin(idx, obstacles.non_spheres), len(obstacles), idx)
        idx = np.concatenate([idx, np.broadcast_to(obstacles.non_spheres, (n, len(obstacles.non_spheres)))], axis=1)
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    h, closing, valid = kernels.candidate_geometry(p, v, idx, obstacles.centers, obstacles.radii, limits.R_S)
    if len(obstacles.non_spheres):
        # bounding-sphere lower bound first; the exact query only where it may matter
        ii, kk = kernels.exact_entries(idx, valid, h, reach, obstacles.kind == SPHERE, limits.R_S)
        if len(ii):
            sd, sn = exact_surface(obstacles, p, ii, idx[ii, kk])
            h[ii, kk] = sd - limits.R_S
            closing[ii, kk] = np.maximum(-np.einsum("mc,mc->m", sn, v[ii]), 0.0)
    kept, dropped = kernels.most_urgent(idx, h, closing, valid, reach, limits.R_S, limits.a_brake, vnorm * horizon, K)
    if not with_dropped:
        return kept
    D = int((dropped >= 0).sum(axis=1).max(initial=0))
    return kept, np.ascontiguousarray(dropped[:, :D])


@dataclass(frozen=True)
class SlotTable:
    """What stays fixed between broad-phase refreshes: who each slot compares.

    Slot s compares agent ``me[s]`` with either a fixed point ``fixed[s]`` (a sphere
    obstacle's centre) or agent ``other_agent[s]`` (``-1`` for obstacles), at ``radius[s]``
    (R_O + R_S, or 2 R_S). A slot holding a box, cylinder or mesh (``exact_slots``, with
    its obstacle in ``slot_obstacle``) has no fixed centre: every step it is evaluated at
    the nearest point of the exact shape (radius R_S), see :func:`safety_rows`. Per row:
    ``active`` and ``obstacle`` (index or -1).
    """

    me: np.ndarray
    fixed: np.ndarray
    other_agent: np.ndarray
    radius: np.ndarray
    active: np.ndarray
    obstacle: np.ndarray
    pair_slots: slice
    exact_slots: np.ndarray | None = None
    slot_obstacle: np.ndarray | None = None


def slot_table(layout: RowLayout, candidates: np.ndarray, obstacles: ObstacleSet, limits: FilterLimits) -> SlotTable:
    """The slot table of ``layout`` with obstacle slots filled by ``candidates`` (n, K_obs)."""
    lay = layout
    n, K = lay.n, lay.K_obs
    nO = n * K
    cand = np.asarray(candidates, dtype=np.int64).reshape(-1)[:nO] if nO else np.zeros(0, np.int64)
    exact_shapes = bool(nO) and not obstacles.all_spheres
    centers = obstacles.centers if len(obstacles) else np.zeros((1, 3))
    radii = obstacles.radii if len(obstacles) else np.zeros(1)
    sphere = obstacles.kind == SPHERE if len(obstacles) else np.ones(1, bool)
    me, fixed, other_agent, radius, active, obstacle, exact = kernels.slot_table_arrays(
        np.ascontiguousarray(cand), n, K, np.ascontiguousarray(lay.pairs, dtype=np.int64), centers, radii, sphere,
        float(limits.R_S), exact_shapes, np.ascontiguousarray(lay.slot, dtype=np.int64))
    return SlotTable(me, fixed, other_agent, radius, active, obstacle, slice(nO, nO + len(lay.pairs)),
                     exact_slots=exact, slot_obstacle=cand[exact])


def safety_rows(
    p: np.ndarray,
    v: np.ndarray,
    layout: RowLayout,
    limits: FilterLimits,
    obstacles: ObstacleSet,
    candidates: np.ndarray | None = None,
    table: SlotTable | None = None,
) -> SafetyRows:
    """Evaluate every row of ``layout`` at positions p (n, 3) and velocities v (n, 3).

    ``candidates`` (n, K_obs) are the obstacle slots' obstacles (-1: empty); by default
    they come from :func:`obstacle_candidates` with a horizon of one step. A precomputed
    ``table`` (from :func:`slot_table`) replaces both.
    """
    lay = layout
    dt, kappa = limits.dt, limits.kappa
    a = limits.a_brake
    if table is None:
        if candidates is None:
            candidates = obstacle_candidates(p, v, lay.K_obs, obstacles, limits, dt)
        table = slot_table(lay, candidates, obstacles, limits)
    d, dist, nrm, rel = kernels.slot_geometry(p, v, table.me, table.other_agent, table.fixed)
    ex = table.exact_slots
    if ex is not None and len(ex):
        # Boxes, cylinders, meshes: signed distance to the exact surface and its outward
        # normal at the nearest point. The row n . v >= -kappa (dist - R_S) / dt is then
        # the half-space n . (p + dt v - q) >= (1 - kappa) (dist - R_S) + R_S about the
        # nearest point q: an exact lower bound for a convex shape (the signed distance is
        # convex), the local first-order barrier for a non-convex mesh.
        dist[ex], nrm[ex] = exact_surface(obstacles, p, table.me[ex], table.slot_obstacle)
    # Slot rows (obstacle, separation): the CBF bound -kappa h / dt and the braking bound
    # -braking_speed(h, a_n) constrain the same n . v (the braking row's normal is the CBF
    # row's), so one row takes the larger. Braking along n can use the whole per-axis box:
    # a_n = braking_fraction sum_c a_max[c] |n_c| (>= a_min, sqrt(3) a_max on a diagonal).
    # Range pairs: SPEC's sufficient CBF row, then the range braking row (below).
    #
    # Range braking, linearised at the previous relative velocity: with d = p_i - p_j and
    # w = v_i - v_j, braking the relative motion in a straight line at a_brake (after one
    # more step) ends at the stopping point s(w) = d + 1.5 dt w + w |w| / (2 a_brake).
    # The segment from d to s lies in the ball ||.|| <= R_C if s does, and braking keeps s
    # where it is, so ||s(w)|| <= R_C is the braking condition; unlike a bound on the
    # opening speed it also covers a pair that turns about itself (the tangential speed
    # becomes opening speed). Linearised at w0: g0 + grad . (w - w0) <= R_C with
    # grad = lead s_hat + (w0 . s_hat) / (2 a_brake) w0_hat, lead = 1.5 dt + |w0| / (2 a_brake),
    # i.e. the row -grad . v_i + grad . v_j >= g0 - grad . w0 - R_C.
    Ji, Jj, b, h_row, lhs_now, braking = kernels.row_values(
        d, dist, nrm, rel, table.radius, lay.range_slots, lay.j, limits.a_max, limits.braking_fraction, kappa, dt,
        a, limits.R_C, limits.delta)
    return SafetyRows(lay, Ji, Jj, b, table.active, table.obstacle, h_row, lhs_now, braking)


@dataclass(frozen=True)
class StepVectors:
    """The per-step numbers of a QP (everything but the sparsity pattern).

    Attributes:
        q, l, u: OSQP's cost vector and bounds; Px, A_values: the values of P and A in
            their fixed pattern (A's in the COO order of ``_A_pattern``).
        v0: (3n,) velocity before the step; v = v0 + scale * z (scale = a_max dt per axis).
        s_ref: a_min dt, the unit of the slacks and of the safety rows.
        z_lo, z_hi: (3n,) the exact box (velocity and acceleration limits together).
        rhs: (M,) safety-row bounds in z-units without the margin (-inf when open), each
            row normalised to a unit coefficient vector in z-space.
        z_nom: (3n,) the requested change, capped at Z_CAP.
    """

    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    Px: np.ndarray
    A_values: np.ndarray
    v0: np.ndarray
    scale: np.ndarray
    s_ref: float
    z_lo: np.ndarray
    z_hi: np.ndarray
    rhs: np.ndarray
    z_nom: np.ndarray


@dataclass(frozen=True)
class SafetyQP:
    """One step's QP in OSQP form: minimise 1/2 x'Px + q'x subject to l <= Ax <= u.

    x = [z (3n), sigma (M)]: z the velocity change in units of a_max dt (per axis,
    repeated per agent), sigma the slacks in units of a_min dt. Row blocks of A: the z
    box (3n), the slack box (M), the safety rows (M). ``Az`` (M, 3n) is the safety-row
    block on z; ``vec`` holds the step's numbers, ``rows`` what they were built from.
    """

    P: sp.csc_matrix
    A: sp.csc_matrix
    Az: sp.csr_matrix
    vec: StepVectors
    rows: SafetyRows

    @property
    def q(self) -> np.ndarray:
        """OSQP's linear cost."""
        return self.vec.q

    @property
    def l(self) -> np.ndarray:
        """OSQP's lower bounds."""
        return self.vec.l

    @property
    def u(self) -> np.ndarray:
        """OSQP's upper bounds."""
        return self.vec.u

    @property
    def n(self) -> int:
        """Number of agents."""
        return self.rows.layout.n

    def velocities(self, x: np.ndarray) -> np.ndarray:
        """Velocities (n, 3) from a solution x, after clipping z into the exact box."""
        z = np.clip(x[: 3 * self.n], self.vec.z_lo, self.vec.z_hi)
        return (self.vec.v0 + self.vec.scale * z).reshape(self.n, 3)

    def z_of(self, v: np.ndarray) -> np.ndarray:
        """The z (3n,) of velocities v (n, 3)."""
        return (np.asarray(v, float).ravel() - self.vec.v0) / self.vec.scale

    def residuals(self, v: np.ndarray) -> np.ndarray:
        """Safety-row residuals (M,) in m/s at velocities v (n, 3); >= 0 means kept.

        Open rows give +inf.
        """
        rhs = self.vec.rhs
        r = (self.Az @ self.z_of(v) - rhs) * self.vec.s_ref
        return np.where(np.isfinite(rhs), r, np.inf)


def _A_pattern(lay: RowLayout) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of A's non-zeros in a fixed (COO) order.

    Blocks: z box (identity, 3n), slack box (identity, M), safety rows (3 coefficients on
    agent i, 3 on agent j for pair rows, 1 on the row's own slack).
    """
    n, M = lay.n, lay.M
    N = 3 * n
    r = np.arange(M)
    has_j = lay.j >= 0
    rows = [np.arange(N), N + r, np.repeat(N + M + r, 3), np.repeat(N + M + r[has_j], 3), N + M + r]
    cols = [
        np.arange(N),
        N + r,
        (3 * lay.i[:, None] + np.arange(3)).ravel(),
        (3 * lay.j[has_j][:, None] + np.arange(3)).ravel(),
        N + r,
    ]
    return np.concatenate(rows), np.concatenate(cols)


class _Workspace:
    """Arrays of one layout that do not change from step to step, and output buffers."""

    def __init__(self, lay: RowLayout, limits: FilterLimits):
        n, M = lay.n, lay.M
        N = 3 * n
        self.scale3 = limits.a_max * limits.dt
        self.s_ref = limits.a_min * limits.dt
        self.scale = np.tile(self.scale3, n)
        self.vmax = np.tile(limits.v_max, n)
        self.w = (self.scale / self.s_ref) ** 2 / COST_SCALE
        self.Px = np.concatenate([2.0 * self.w, np.full(M, 2.0 * SLACK_QUAD)])
        self.coef = self.scale3 / self.s_ref
        self.has_j = lay.j >= 0
        self.N, self.M = N, M
        self.q = np.concatenate([np.zeros(N), np.full(M, limits.slack_weight)])
        self.l = np.zeros(N + 2 * M)
        self.u = np.concatenate([np.zeros(N), np.full(2 * M, OSQP_INFTY)])
        n_j = int(self.has_j.sum())
        self.A_values = np.ones(N + M + 3 * M + 3 * n_j + M)
        self.a0, self.a1, self.a2 = N + M, N + M + 3 * M, N + M + 3 * M + 3 * n_j
        self.j_rank = np.cumsum(self.has_j) - 1  # a pair row's place among the pair rows
        # the filter's hot path (kernels.prepare_step) writes each step into these
        S = lay.n_slots
        self.range_slots = np.ascontiguousarray(lay.range_slots)
        self.d, self.nrm, self.rel = np.empty((S, 3)), np.empty((S, 3)), np.empty((S, 3))
        self.dist = np.empty(S)
        self.Ji, self.Jj = np.empty((M, 3)), np.empty((M, 3))
        self.b, self.h, self.lhs = np.empty(M), np.empty(M), np.empty(M)
        self.braking = np.empty(M, dtype=bool)
        self.z_lo, self.z_hi, self.z_nom, self.z_box = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
        self.rhs = np.empty(M)
        self.finite = np.empty(M, dtype=np.int64)
        self.no_exact = (np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3)))
        # kernels.prepare_step_skip's state: per slot its range index (-1: none) and budget,
        # the anchor state and the per-agent motion measures
        self.slot_range = np.full(S, -1, dtype=np.int64)
        self.slot_range[self.range_slots] = np.arange(len(self.range_slots))
        self.j_rank64 = np.ascontiguousarray(self.j_rank, dtype=np.int64)
        self.budget = np.full(S, -1.0)
        self.P_a, self.V_a = np.zeros((n, 3)), np.zeros((n, 3))
        self.mu_abs, self.mu_rel = np.zeros(n), np.zeros(n)
        self.n_finite = np.zeros(1, dtype=np.int64)


def _vectors(v: np.ndarray, v_nom: np.ndarray, rows: SafetyRows, limits: FilterLimits,
             ws: _Workspace | None = None) -> StepVectors:
    lay = rows.layout
    ws = ws or _Workspace(lay, limits)
    v0 = np.asarray(v, float).reshape(-1)
    # Rows are normalised to unit length in z-space, so that every multiplier is bounded
    # by the objective's gradient and one slack weight fits all rows; rows that cannot
    # bind anywhere in the box are opened (see the module docstring).
    z_lo, z_hi, z_nom, rhs = kernels.step_vectors(
        v0, np.asarray(v_nom, float).reshape(-1), ws.vmax, ws.scale, ws.w, rows.Ji, rows.b, rows.lhs_now,
        rows.active, ws.has_j, ws.coef, ws.s_ref, Z_CAP, OPEN_BELOW, MARGIN_Z, OSQP_INFTY, ws.q, ws.l, ws.u,
        ws.A_values, ws.a0, ws.a1)
    return StepVectors(ws.q, ws.l, ws.u, ws.Px, ws.A_values, v0, ws.scale, ws.s_ref, z_lo, z_hi, rhs, z_nom)


def build_safety_qp(v: np.ndarray, v_nom: np.ndarray, rows: SafetyRows, limits: FilterLimits) -> SafetyQP:
    """Build the (inspectable) QP of one step; solving is a separate call.

    Args:
        v: (n, 3) velocity applied in the previous step, m/s.
        v_nom: (n, 3) nominal velocity, m/s.
        rows: the safety rows evaluated at this step's positions.
        limits: the filter's limits and settings.
    """
    lay = rows.layout
    n, M = lay.n, lay.M
    N = 3 * n
    vec = _vectors(v, v_nom, rows, limits)
    r, c = _A_pattern(lay)
    A = sp.csc_matrix((vec.A_values, (r, c)), shape=(N + 2 * M, N + M))
    P = sp.csc_matrix((vec.Px, (np.arange(N + M), np.arange(N + M))), shape=(N + M, N + M))
    Az = A[N + M :, :N].tocsr()
    return SafetyQP(P, A, Az, vec, rows)


#: OSQP's infinity: bounds beyond it are clipped to it before they reach the solver.
OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))


class _Solver:
    """One OSQP problem with a fixed pattern: set up once, then updated and solved.

    ``osqp.OSQP.update`` and ``solve`` spend ~60 us per step in Python around the C calls
    (clipping bounds, a derivative cache, an info namespace rebuilt per solve), more
    than OSQP's own solve of the 4-agent QP. The C extension object behind them
    (``OSQP._solver``, osqp >= 1.0) is called directly when it is there; with any other
    osqp the public calls are used (pyproject pins osqp < 2, and
    ``tests/test_qp.py::test_the_public_osqp_api_gives_the_same_steps`` checks that both
    paths fly the same). OSQP's own errors surface as ``osqp.OSQPException``; the filter
    turns only those into a fallback.
    """

    def __init__(self, P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray,
                 limits: FilterLimits):
        self.osqp = osqp.OSQP()
        self.osqp.setup(
            P, q, A, l, u,
            eps_abs=limits.eps, eps_rel=limits.eps, max_iter=limits.max_iter,
            # Polishing factors a second, smaller KKT system per solve, but without it
            # the answer is off by up to 6 % of the acceleration box (the relative
            # tolerance scales with the slack weight in q), and tightening eps instead
            # costs more iterations than polishing takes.
            polishing=True, warm_starting=True, verbose=False, check_termination=5, check_dualgap=False,
        )
        ext = getattr(self.osqp, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve")) else None

    def update(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, Ax: np.ndarray) -> None:
        """New cost, bounds (already within +-OSQP_INFTY) and A values in OSQP's CSC order.

        Raises:
            osqp.OSQPException: OSQP refused the update (its C code returned an error).
        """
        # OSQP's C calls report an error code as a ValueError; the public API turns some of
        # them into OSQPException. Only those calls are wrapped: a ValueError anywhere else
        # is a bug, not a solver failure.
        try:
            if self._ext is None:
                self.osqp.update(q=q, l=l, u=u, Ax=Ax)
                return
            self._ext.update_data_vec(q=q, l=l, u=u)
            self._ext.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None)
        except ValueError as exc:
            raise osqp.OSQPException(exc.args[0] if exc.args else None) from exc

    def solve(self) -> tuple[np.ndarray | None, int, int]:
        """Solve from the warm start: (x, status value, iterations).

        Raises:
            osqp.OSQPException: OSQP's solve returned an error code.
        """
        try:
            if self._ext is None:
                res = self.osqp.solve(raise_error=False)
                return res.x, int(res.info.status_val), int(res.info.iter)
            self._ext.solve()
        except ValueError as exc:
            raise osqp.OSQPException(exc.args[0] if exc.args else None) from exc
        info = self._ext.info
        return self._ext.solution.x, int(info.status_val), int(info.iter)


class _Reduced:
    """The step's QP restricted to its finite rows F and the agents they involve.

    A row with l = -inf never binds and its slack is zero at the optimum, and an agent
    that no finite row involves has a separable cost over its box, minimised by the
    clipped nominal. So the QP over all agents equals this one over the agents of F
    (their z), the slacks of F and the rows of F, with every other agent at its clipped
    nominal: exact, not an approximation. Its matrices are a sub-matrix of the full
    fixed pattern, so every value is read from the full layout's arrays (``cols`` index
    x, ``rows`` index l and u, ``src`` indexes the full A values in COO order, in the
    reduced CSC order). The OSQP problem is set up when F first appears and is then
    updated and warm-started while F stays the same.
    """

    def __init__(self, lay: RowLayout, F: np.ndarray, ws: "_Workspace", limits: FilterLimits,
                 solver: type["_Solver"] | None = None):
        N, M = ws.N, ws.M
        iF, jF = lay.i[F], lay.j[F]
        pair = jF >= 0
        agents = np.unique(np.concatenate([iF, jF[pair]]))
        self.coords = (3 * agents[:, None] + np.arange(3)).ravel()
        self.cols = np.concatenate([self.coords, N + F])
        self.rows = np.concatenate([self.coords, N + F, N + M + F])
        # The reduced A in COO form, each entry with its index in the full A's values
        # (the block order of _A_pattern): z box, slack box, then the safety rows'
        # coefficients on agent i, on agent j (pair rows) and on their own slack.
        nz, nF = len(self.coords), len(F)
        local = np.full(N, -1)
        local[self.coords] = np.arange(nz)
        three = np.arange(3)
        safety = nz + nF + np.arange(nF)
        r = [np.arange(nz), nz + np.arange(nF), np.repeat(safety, 3), np.repeat(safety[pair], 3), safety]
        c = [np.arange(nz), nz + np.arange(nF), local[3 * iF[:, None] + three].ravel(),
             local[3 * jF[pair][:, None] + three].ravel(), nz + np.arange(nF)]
        src = [self.coords, N + F, (ws.a0 + 3 * F[:, None] + three).ravel(),
               (ws.a1 + 3 * ws.j_rank[F[pair]][:, None] + three).ravel(), ws.a2 + F]
        r, c, src = np.concatenate(r), np.concatenate(c), np.concatenate(src)
        shape = (nz + 2 * nF, nz + nF)
        order = np.lexsort((r, c))  # CSC order: by column, then row (entries are distinct)
        self.src = src[order]  # full-A index of each reduced CSC value
        indptr = np.concatenate([[0], np.cumsum(np.bincount(c, minlength=shape[1]))])
        A = sp.csc_matrix((ws.A_values[self.src], r[order], indptr), shape=shape)
        m = len(self.cols)
        P = sp.csc_matrix((ws.Px[self.cols], np.arange(m), np.arange(m + 1)), shape=(m, m))
        self.solver = (solver or _Solver)(P, ws.q[self.cols], A, ws.l[self.rows], ws.u[self.rows], limits)
        self.fresh = True

    def solve(self, ws: "_Workspace") -> tuple[np.ndarray | None, int, int]:
        """Solve with the workspace's current values: (x of the reduced QP, status, iterations)."""
        if not self.fresh:
            self.solver.update(ws.q[self.cols], ws.l[self.rows], ws.u[self.rows], ws.A_values[self.src])
        self.fresh = False
        return self.solver.solve()


#: Reduced problems kept per filter (by finite-row set): flickering between a few sets
#: reuses their OSQP setups. With the QP split into parts, at least two per part.
REDUCED_CACHE = 8
#: Above this many agents the reduced QP is split into its independent parts
#: (``kernels.row_components``), one OSQP problem each; up to it one problem is cheaper
#: than several calls, and the reference runs (n = 4) keep their numbers to the bit.
SPLIT_ABOVE = 30


#: kernels.prepare_step_skip moves its anchor to the current state every this many steps.
SKIP_ANCHOR_EVERY = 20


def _changed_slots(old: "SlotTable", new: "SlotTable", S: int) -> np.ndarray:
    """Slots (bool, (S,)) whose comparison differs between two tables of one layout: agent,
    other agent, fixed point, radius, obstacle or active flag (rows 0 .. S - 1 are the slots')."""
    return kernels.changed_slots(old.me, old.other_agent, old.fixed, old.radius, old.obstacle, old.active,
                                 new.me, new.other_agent, new.fixed, new.radius, new.obstacle, new.active, S)

def _carry_budgets(old_ws: "_Workspace", old_lay: "RowLayout", old_tb: "SlotTable", ws: "_Workspace",
                   lay: "RowLayout", tb: "SlotTable") -> bool:
    """Move kernels.prepare_step_skip's budgets and anchor to a new layout that keeps the old
    one's pairs (``QPFilter._ensure_layout`` only adds pairs) and obstacle slots per agent:
    an obstacle slot keeps its budget if its table entry is the same, a pair slot follows
    its pair; new slots are evaluated. Every row starts open (rhs = -inf, l = -OSQP_INFTY),
    as a skipped slot's rows are. False (nothing moved) if the slot counts differ."""
    if old_lay is None or old_lay.K_obs != lay.K_obs or old_lay.n != lay.n:
        return False
    n, nO = lay.n, lay.n * lay.K_obs
    old_keys = old_lay.pairs[:, 0].astype(np.int64) * n + old_lay.pairs[:, 1]
    new_keys = lay.pairs[:, 0].astype(np.int64) * n + lay.pairs[:, 1]
    at = np.searchsorted(new_keys, old_keys)
    if len(old_keys) and (at.max() >= len(new_keys) or not np.array_equal(new_keys[at], old_keys)):
        return False
    ws.budget[:] = -1.0
    same = ~_changed_slots(old_tb, tb, nO)
    ws.budget[:nO][same] = old_ws.budget[:nO][same]
    ws.budget[nO + at] = old_ws.budget[nO + np.arange(len(old_keys))]
    ws.rhs[:] = -np.inf
    ws.l[ws.N + ws.M:] = -OSQP_INFTY
    ws.P_a[:] = old_ws.P_a
    ws.V_a[:] = old_ws.V_a
    return True


def braking_fallback(v: np.ndarray, limits: FilterLimits) -> np.ndarray:
    """The strongest braking inside the acceleration box: each axis towards zero by a_max dt.

    v (n, 3) m/s. Never past zero, and the same on either side of it; an axis beyond
    v_max is braked by a_max dt as well (it comes back towards the velocity box, it does
    not jump into it).
    """
    dv = limits.a_max * limits.dt
    return v - np.clip(v, -dv, dv)


#: A previous velocity counts as outside the velocity box when |v_c| > v_max,c (1 + this):
#: the clipped output v0 + scale z may exceed v_max by a rounding error.
OVERSPEED_TOL = 1e-9


#: An empty slot list (kernels.prepare_step_skip's ``inactive_slots`` on most steps).
_NO_SLOTS = np.zeros(0, dtype=np.int64)


class QPFilter:
    """The per-step OSQP safety filter (``filter: qp``).

    ``build(p, v, v_nom)`` returns a step's whole QP, for inspection; ``step`` solves its
    exact reduction. ``solver`` is the class that wraps one OSQP problem (default
    ``_Solver``; tests pass a stub with the same ``__init__``, ``update`` and ``solve`` to
    make OSQP fail). After a run: ``setups`` OSQP set-ups, ``dropped_steps`` steps on which
    the broad phase had more obstacles within reach than slots (their rows were then
    checked at the output), ``overflow_steps`` steps on which such a row was broken and the
    rows were enlarged (``K_rows`` obstacle rows per agent now).
    """

    name = "qp"

    def __init__(self, solver: type | None = None, skip_open_rows: bool = True) -> None:
        self._solver_cls = solver or _Solver
        #: n > SPLIT_ABOVE: evaluate a slot's rows only when they may have stopped being open
        #: (kernels.prepare_step_skip; the same QP to the bit). False: every row, every step.
        self.skip_open_rows = skip_open_rows
        self._fresh_rows = True
        self._anchor_until = 0
        self._finite_known = False
        self._prev_layout: RowLayout | None = None
        #: the table's active slots and the inactive ones still to be written closed
        self._slot_lists = (_NO_SLOTS, _NO_SLOTS)
        self._ex_of = _NO_SLOTS

    def reset(self, scenario: Scenario) -> None:
        """Read limits, lay out the rows and set OSQP up for this scenario; then ``warm_up``."""
        self._setup(scenario)
        self.warm_up()

    def _setup(self, scenario: Scenario) -> None:
        sc = scenario
        self.scenario = sc
        self.limits = FilterLimits.from_scenario(sc)
        self.obstacles = ObstacleSet.from_scenario(sc)
        self.n = sc.n
        self.range_mask = sc.range_pair_mask
        self._reduced: OrderedDict[bytes, _Reduced] = OrderedDict()
        self._cache_size = REDUCED_CACHE
        self.layout: RowLayout | None = None
        self.setups = 0
        #: safety rows in the problem OSQP solved on the last step (0: no solve)
        self.solved_rows = 0
        self.k = 0
        self._next_refresh = 0
        self._table: SlotTable | None = None
        self._cand: np.ndarray | None = None
        self._dropped = np.full((self.n, 0), -1, dtype=np.int64)
        self._args: tuple[tuple, tuple] | None = None
        self._ws: _Workspace | None = None
        self.K_rows = self.limits.K_obs if len(self.obstacles) else 0
        self.dropped_steps = 0
        self.overflow_steps = 0
        self._sphere = self.obstacles.kind == SPHERE if len(self.obstacles) else np.zeros(0, bool)
        iu, ju = np.triu_indices(self.n, 1)
        keep = self.range_mask[iu, ju]
        self._pairs_fixed = np.column_stack([iu[keep], ju[keep]]).astype(int).reshape(-1, 2)
        self._all_pairs = self.n <= 30
        self._next_pair_check = 0

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the filter's kernels before a run's loop.

        Two steps of a throwaway filter at the scenario's start, so that the first compile
        (~4 s in a fresh install) is not timed as the first control step, and a real-time
        factor measures the loop, not the JIT. Nothing to do once numba holds the kernels
        in this process.
        """
        compiled = (kernels.prepare_step, kernels.check_state, kernels.keep_slots, kernels.place,
                    kernels.dropped_violations, kernels.row_components, kernels.parts_hold,
                    kernels.slot_table_arrays, kernels.changed_slots, kernels.near_pair_keys,
                    kernels.cylinder_surface, kernels.exact_entries)
        if self.skip_open_rows and self.scenario.n > SPLIT_ABOVE:
            compiled += (kernels.prepare_step_skip, kernels.certify_rows)
        if all(k.signatures for k in compiled):
            return
        f = QPFilter()
        f._setup(self.scenario)
        p = np.asarray(self.scenario.p0, float)
        rest = np.zeros_like(p)
        f.step(p, rest, rest)
        f.step(p, rest, np.full_like(p, 3.0))
        # the kernels those two steps may not reach: a refresh that keeps slots, a solved
        # step, a broad phase with more obstacles than slots
        slots = np.full((1, 2), -1, dtype=np.int64)
        kernels.keep_slots(slots, slots)
        kernels.near_pair_keys(np.zeros((2, 3)), 1.0, np.zeros((0, 0), dtype=bool))
        if f._table is not None:
            _changed_slots(f._table, f._table, f.layout.n_slots)
        kernels.place(np.zeros(3), np.arange(3, dtype=np.int64), -np.ones(3), np.ones(3), np.zeros(3))
        one = np.zeros(1, dtype=np.int64)
        kernels.cylinder_surface(np.zeros((1, 3)), one, one, np.zeros((1, 3)), np.ones((1, 3)))
        kernels.exact_entries(np.zeros((1, 1), dtype=np.int64), np.ones((1, 1), dtype=bool), np.zeros((1, 1)),
                              np.ones(1), np.ones(1, dtype=bool), 0.1)
        order, bounds = kernels.row_components(one, one, -np.ones(1, dtype=np.int64), 1)
        kernels.parts_hold(np.zeros(3), 0, one, -np.ones(1, dtype=np.int64), np.zeros(3), np.zeros(1), 0.0, order,
                           bounds)
        kernels.dropped_violations(np.zeros((1, 3)), np.zeros((1, 3)), slots, np.zeros((1, 3)), np.ones(1),
                                   np.ones(1, dtype=bool), np.zeros((1, 2)), np.zeros((1, 2, 3)), 0.1,
                                   np.ones(3), 0.5, 0.1, 1e-3)

    # ---- the pair set and the layout -------------------------------------------------

    def _pair_radius(self, v: np.ndarray) -> float:
        """Distance (m) within which a pair may need rows before the next check (n > 30): braking
        reach plus the distance two agents can close until then (PAIR_REFRESH steps). A pair
        further apart has no row that any velocity of the acceleration box could break before
        then, so leaving it out drops nothing."""
        lim = self.limits
        v_dev = float(np.sqrt(np.einsum("ic,ic->i", v - v.mean(0), v - v.mean(0))).max(initial=0.0))
        rel = 2 * v_dev + 2 * lim.a_min * lim.dt
        closing = 2 * float(np.linalg.norm(lim.v_max)) * PAIR_REFRESH * lim.dt
        radius = 2 * lim.R_S + rel**2 / (2 * lim.a_brake) + 2 * rel * lim.dt + closing + 1.0
        # never below the bound that makes it a guarantee (see braking_reach): the largest
        # closing speed s within the period, both agents accelerating
        s = 2 * v_dev + 2 * float(np.linalg.norm(lim.a_max)) * (PAIR_REFRESH + 1) * lim.dt
        strict = max(s**2 / (2 * lim.a_brake) + 1.5 * s * lim.dt, s * lim.dt / lim.kappa)
        return max(radius, 2 * lim.R_S + strict + closing)

    def _wanted_pairs(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pairs (P, 2), i < j, that may need rows before the next check: every pair for
        n <= 30; else the range pairs and the pairs within ``_pair_radius``."""
        if self._all_pairs:
            return np.column_stack(np.triu_indices(self.n, 1))
        keys = kernels.near_pair_keys(p, self._pair_radius(v), np.zeros((0, 0), dtype=bool))
        return np.concatenate([self._pairs_fixed, np.column_stack([keys // self.n, keys % self.n])])

    def _ensure_layout(self, p: np.ndarray, v: np.ndarray) -> bool:
        if self.layout is not None and (self._all_pairs or self.k < self._next_pair_check):
            return False  # every pair has its slot already, or the last check still covers now
        self._next_pair_check = self.k + PAIR_REFRESH
        if self.layout is not None:
            # Keep the pairs already laid out (their rows just open when not needed):
            # dropping them made pairs leave and come back, each time a new OSQP setup.
            # The range pairs are laid out from the first layout on, so only pairs within
            # the radius that have no slot yet are new (found in one compiled pass).
            new = kernels.near_pair_keys(p, self._pair_radius(v), self._laid)
            if not len(new):
                return False
            keys = np.sort(np.concatenate([self._laid_keys, new]))  # disjoint, both unique
        else:
            wanted = self._wanted_pairs(p, v)
            wanted = wanted[wanted[:, 0] < wanted[:, 1]]
            self._laid = np.zeros((self.n, self.n), dtype=bool)
            new = keys = np.unique(wanted[:, 0].astype(np.int64) * self.n + wanted[:, 1])
        # the pairs as sorted keys i n + j, i < j (row-major); the (n, n) table only answers
        # membership (its triu and nonzero cost ~4 ms per new layout at n = 1000)
        self._laid_keys = keys
        self._laid[new // self.n, new % self.n] = True
        pairs = np.column_stack([keys // self.n, keys % self.n]).astype(int).reshape(-1, 2)
        rp = self.range_mask[pairs[:, 0], pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
        self.layout = RowLayout.build(self.n, self.K_rows, pairs, rp)
        return True

    # ---- one step ----------------------------------------------------------------------

    def build(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> SafetyQP:
        """The whole QP of a step at (p, v, v_nom), for inspection, without solving it.

        ``step`` solves its exact reduction to the rows that can bind (``_Reduced``)."""
        self._ensure_layout(p, v)
        rows = safety_rows(p, v, self.layout, self.limits, self.obstacles)
        return build_safety_qp(v, v_nom, rows, self.limits)

    def _reduced_for(self, F: np.ndarray) -> _Reduced:
        """The reduced problem of finite rows F (set up on first sight, then reused)."""
        key = F.tobytes()
        red = self._reduced.get(key)
        if red is not None:
            self._reduced.move_to_end(key)
            return red
        red = self._reduced[key] = _Reduced(self.layout, F, self._ws, self.limits, self._solver_cls)
        while len(self._reduced) > self._cache_size:
            self._reduced.popitem(last=False)
        self.setups += 1
        return red

    def step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """Filter one step: solve, check, clip; brake if the solver fails.

        p (n, 3) m, v (n, 3) the velocity applied in the previous step, v_nom (n, 3), m/s.
        A step is certified (STATUS_OK) only if every row that could bind holds at the
        output: the rows of the slots, and the rows of the obstacles within reach that
        the broad phase had no slot for (checked at the output; if one is broken, the
        agents get more obstacle rows and the step is solved again).

        Raises:
            FilterInputError: p or v is not finite.
        """
        self.k += 1
        p = np.ascontiguousarray(p, dtype=float)
        v = np.ascontiguousarray(v, dtype=float)
        state = kernels.check_state(p, v, self.limits.v_max, OVERSPEED_TOL)
        if state in (1, 2):
            bad = p if state == 1 else v
            agent = int(np.flatnonzero(~np.isfinite(bad).all(axis=1))[0])
            what = "position p" if state == 1 else "previous velocity v"
            raise FilterInputError(f"qp filter, step {self.k}: the {what} of agent {agent} is not finite "
                                   f"({bad[agent].tolist()})")
        if state == 3:
            return self._fallback(v, 0, 0.0, REASON_OVERSPEED)
        while True:
            out = self._solve_step(p, v, v_nom)
            if out.status != STATUS_OK or not self._dropped.shape[1]:
                return out
            self.dropped_steps += 1
            need = self._dropped_violations(p, out.v)
            if not need.any():
                return out
            self.overflow_steps += 1
            self._grow_rows(int(need.max()))

    def _dropped_violations(self, p: np.ndarray, v_out: np.ndarray) -> np.ndarray:
        """Per agent (n,), how many rows of obstacles without a slot ``v_out`` breaks."""
        dropped = self._dropped
        lim = self.limits
        if self.obstacles.all_spheres:  # the kernel reads the exact distances of non-spheres only
            ex_dist, ex_nrm = np.zeros((0, 0)), np.zeros((0, 0, 3))
        else:
            ex_dist, ex_nrm = np.zeros(dropped.shape), np.zeros(dropped.shape + (3,))
            ii, mm = np.nonzero((dropped >= 0) & ~self._sphere[np.maximum(dropped, 0)])
            if len(ii):
                ex_dist[ii, mm], ex_nrm[ii, mm] = exact_surface(self.obstacles, p, ii, dropped[ii, mm])
        return kernels.dropped_violations(p, v_out, dropped, self.obstacles.centers, self.obstacles.radii,
                                          self._sphere, ex_dist, ex_nrm, lim.R_S, lim.a_max, lim.braking_fraction,
                                          lim.kappa, lim.dt)

    def _grow_rows(self, extra: int) -> None:
        """Give every agent ``extra`` (at least K_obs) more obstacle rows and refresh the broad
        phase on the next solve: the same pairs, a new layout, workspace and OSQP set-ups."""
        self.K_rows = min(self.K_rows + max(extra, self.limits.K_obs), len(self.obstacles))
        lay = self.layout
        self.layout = RowLayout.build(self.n, self.K_rows, lay.pairs, lay.range_pair)
        self._ws = None
        self._cand = None
        self._next_refresh = 0

    def _solve_step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """One step's QP at a finite state with v inside the velocity box: solve, check, clip.

        Only OSQP's own failures (its exception, an unusable status, a non-finite
        iterate) become a fallback; any other exception is a bug and propagates.
        """
        lim = self.limits
        self._prev_layout = self.layout
        new_layout = self._ensure_layout(p, v)
        old_table = None
        if new_layout or self._ws is None or self.k >= self._next_refresh:
            cand, self._dropped = obstacle_candidates(p, v, self.layout.K_obs, self.obstacles, lim,
                                                      CANDIDATE_REFRESH * lim.dt, with_dropped=True)
            if self._cand is not None and self._cand.shape == cand.shape:
                cand = kernels.keep_slots(self._cand, cand)
            self._cand = cand
            old_table, self._table = self._table, slot_table(self.layout, cand, self.obstacles, lim)
            self._next_refresh = self.k + CANDIDATE_REFRESH
            self._args = None
            if not new_layout and self._ws is not None and old_table is not None:
                # the same layout: only the slots whose entries changed lose their budget
                self._ws.budget[_changed_slots(old_table, self._table, self.layout.n_slots)] = -1.0
        t0 = time.perf_counter()
        if new_layout or self._ws is None:
            old_ws, self._ws = self._ws, _Workspace(self.layout, lim)
            self._reduced.clear()
            self._args = None
            # a new workspace: anchor and evaluate every slot, unless the budgets carry over
            self._fresh_rows = not (self.skip_open_rows and self.n > SPLIT_ABOVE and new_layout
                                    and old_ws is not None and old_table is not None and not self._fresh_rows
                                    and _carry_budgets(old_ws, self._prev_layout, old_table, self._ws, self.layout,
                                                       self._table))
        ws, tb = self._ws, self._table
        if self._args is None:
            self._args = self._kernel_arguments()
        # re-anchor now and then, so that the motion measures stay small
        rebase = self.k >= self._anchor_until
        if self._fresh_rows or rebase:
            self._anchor_until = self.k + SKIP_ANCHOR_EVERY
        v0 = v.reshape(-1)
        ex = tb.exact_slots
        if ex is not None and len(ex):
            # Boxes, cylinders, meshes: the exact surface's signed distance and normal
            # (see safety_rows), evaluated before the compiled call.
            ex_dist, ex_nrm = exact_surface(self.obstacles, p, tb.me[ex], tb.slot_obstacle)
            exact = (ex.astype(np.int64), ex_dist, np.ascontiguousarray(ex_nrm))
        else:
            exact = ws.no_exact
        # safety_rows and _vectors in one compiled call into the workspace, then the
        # nominal clipped into the box: if every row holds there (margin included) it
        # minimises the cost over the box and is the QP's exact solution, and no
        # solver call is needed (steps where the filter only clips end here).
        head, tail = self._args
        vn = np.ascontiguousarray(v_nom, dtype=float).reshape(-1)
        if self.skip_open_rows and self.n > SPLIT_ABOVE:
            # the same rows, but a slot is evaluated only when its agents have moved enough
            # that its rows may no longer be open (kernels.prepare_step_skip)
            active_slots, inactive_slots = self._slot_lists
            F = kernels.prepare_step_skip(p, v0, vn, *head, *exact, *tail, ws.slot_range, ws.j_rank64, ws.budget,
                                          ws.P_a, ws.V_a, self._fresh_rows, rebase, ws.mu_abs,
                                          ws.mu_rel, ws.n_finite, active_slots, inactive_slots, self._ex_of)
            # the inactive slots' closed rows stay written until the table or workspace changes
            self._slot_lists = (active_slots, _NO_SLOTS)
            self._finite_known = True
            self._fresh_rows = False
        else:
            F = kernels.prepare_step(p, v0, vn, *head, *exact, *tail)
            self._finite_known = False
        if F < 0:
            return self._fallback(v, 0, time.perf_counter() - t0, REASON_NOMINAL)
        z = ws.z_box.copy()
        self.solved_rows = F
        if F == 0:
            return self._certify(v0, z, 0, time.perf_counter() - t0)
        finite = ws.finite[:F]
        if self.n > SPLIT_ABOVE:
            # the independent parts (no row shares an agent with another part's): each
            # is its own small OSQP problem, and a part whose rows z_box already keeps is
            # solved by z_box itself (the shortcut above, per part)
            lay = self.layout
            order, bounds = kernels.row_components(finite, lay.i, lay.j, self.n)
            held = kernels.parts_hold(ws.A_values, ws.a0, lay.i, lay.j, z, ws.rhs, MARGIN_Z, order, bounds)
            parts = [order[bounds[c]:bounds[c + 1]] for c in np.flatnonzero(~held)]
            self._cache_size = max(REDUCED_CACHE, 2 * len(parts))
        else:
            parts = [finite]
        self.solved_rows = int(sum(len(part) for part in parts))
        iters, unfinished = 0, False
        for part in parts:
            try:
                red = self._reduced_for(part)
                x, status, it = red.solve(ws)
            except osqp.OSQPException:
                return self._fallback(v, iters, time.perf_counter() - t0, REASON_SOLVER_ERROR)
            iters = max(iters, it)
            if status not in _USABLE:
                return self._fallback(v, iters, time.perf_counter() - t0, REASON_SOLVER_STATUS)
            # agents no finite row involves keep their clipped nominal
            if x is None or not kernels.place(x, red.coords, ws.z_lo, ws.z_hi, z):
                return self._fallback(v, iters, time.perf_counter() - t0, REASON_NON_FINITE)
            unfinished |= status != osqp.SolverStatus.OSQP_SOLVED
        solve_time = time.perf_counter() - t0
        out = self._certify(v0, z, iters, solve_time)
        if unfinished and out.status != STATUS_OK:
            # An unfinished solve is used only if the rows themselves certify it.
            return self._fallback(v, iters, solve_time, REASON_UNFINISHED)
        return out

    def _kernel_arguments(self) -> tuple[tuple, tuple]:
        """The arguments of kernels.prepare_step before and after the exact-shape ones
        that stay fixed until the next broad-phase refresh or layout change."""
        ws, tb, lay, lim = self._ws, self._table, self.layout, self.limits
        active = np.asarray(tb.active[:lay.n_slots], dtype=bool)  # per row: the slots' rows come first
        # kernels.prepare_step_skip scans the active slots and writes the others once
        self._slot_lists = (np.flatnonzero(active).astype(np.int64), np.flatnonzero(~active).astype(np.int64))
        ex = tb.exact_slots if tb.exact_slots is not None else _NO_SLOTS
        self._ex_of = kernels.exact_slot_index(ex, lay.n_slots)
        head = (tb.me, tb.other_agent, tb.fixed, tb.radius)
        tail = (ws.range_slots, lay.i, lay.j, tb.active, ws.has_j, lim.a_max, lim.braking_fraction, lim.kappa,
                lim.dt, lim.a_brake, lim.R_C, lim.delta, ws.vmax, ws.scale, ws.w, ws.coef, ws.s_ref, Z_CAP,
                OPEN_BELOW, MARGIN_Z, OSQP_INFTY, ws.d, ws.dist, ws.nrm, ws.rel, ws.Ji, ws.Jj, ws.b, ws.h, ws.lhs,
                ws.braking, ws.q, ws.l, ws.u, ws.A_values, ws.a0, ws.a1, ws.z_lo, ws.z_hi, ws.z_nom, ws.rhs,
                ws.z_box, ws.finite)
        return head, tail

    def binding_kinds(self, v: np.ndarray, agent: int) -> set[str]:
        """Which kinds of safety row bind ``agent``'s velocity in the step just filtered.

        ``v`` (n, 3) is that step's output. A row binds when its residual is at most the
        margin plus ACTIVE_TOL (at its bound, or beyond it on a step that needed slack). Kinds: ``obstacle`` / ``separation`` (their CBF
        bound), ``obstacle_braking`` / ``separation_braking`` (their braking bound is
        the larger), ``range``, ``range_braking``. Empty before the first step. For
        reports; the filter itself never needs it.
        """
        ws, lay = self._ws, self.layout
        if ws is None or lay is None:
            return set()
        v = np.asarray(v, float)
        rows = np.flatnonzero(np.isfinite(ws.rhs) & ((lay.i == agent) | (lay.j == agent)))
        if not len(rows):
            return set()
        lhs = np.einsum("mc,mc->m", ws.Ji[rows], v[lay.i[rows]])
        pair = lay.j[rows] >= 0
        lhs[pair] += np.einsum("mc,mc->m", ws.Jj[rows[pair]], v[lay.j[rows[pair]]])
        bound = rows[lhs - ws.b[rows] <= (ACTIVE_TOL + MARGIN_Z) * ws.s_ref]
        out = set()
        for r in bound:
            kind = ROW_KIND_NAMES[lay.kind[r]]
            if kind in ("obstacle", "separation") and ws.braking[r]:
                kind += "_braking"
            out.add(kind)
        return out

    def _certify(self, v0: np.ndarray, z: np.ndarray, iters: int, solve_time: float) -> FilterStep:
        """Velocities from z (already inside the box), every row re-checked in m/s."""
        ws, lay = self._ws, self.layout
        tol = (ACTIVE_TOL + MARGIN_Z) * ws.s_ref
        if self._finite_known:  # the skipping kernel listed the finite rows
            v_new, slack, active = kernels.certify_rows(v0, ws.scale, z, ws.Ji, lay.i, lay.j, ws.b,
                                                        ws.finite[:int(ws.n_finite[0])], tol)
        else:
            v_new, slack, active = kernels.certify(v0, ws.scale, z, ws.Ji, lay.i, lay.j, ws.b, ws.rhs, tol)
        status = STATUS_OK if slack <= 0.0 else STATUS_SLACK
        return FilterStep(v=v_new.reshape(self.n, 3), status=status, slack=float(slack), active=int(active),
                          iterations=iters, solve_time=solve_time)

    def _fallback(self, v: np.ndarray, iters: int, solve_time: float, reason: int) -> FilterStep:
        self._reduced.clear()  # set up afresh on the next step
        return FilterStep(
            v=braking_fallback(np.asarray(v, float), self.limits),
            status=STATUS_FALLBACK,
            slack=0.0,
            active=0,
            iterations=iters,
            solve_time=solve_time,
            reason=reason,
        )
