"""The distributed safety filter (``filter: qp-distributed``): one tiny QP per agent and step.

Each agent decides from its *local view* only (:class:`~safeform.filter.distributed.rows.LocalView`):
its own position and previous velocity, its own history, and the last message it received
from each neighbour, tau old (``planner.tau``, ``Scenario.delay_steps`` control periods).
The filter simulates the network: it keeps every agent's history in a ring buffer, and a
pair's message exchange of a step is lost with probability ``drop_probability`` (``loss:
pair``, the default: both directions together, the pair then keeps its last exchange, which
ages). ``step(p, v, v_nom)`` builds the views from that buffer and solves each agent's QP

    minimise ||v_i - v_nom,i||^2  over its velocity and acceleration boxes and its rows:
    its obstacles (the centralised filter's rows and braking rule, safeform.filter.qp),
    and one separation half and one range half per neighbour (rows.py; README,
    "The distributed filter", has the argument that the halves keep every pair).

Departure for ``loss: one-way`` (each direction lost on its own): agent i holds j's state
at its own stamp s_ij, j holds i's at s_ji, and the two may differ, so the halves' shared
plane is gone. Every agent then takes the whole pair against its neighbour's reachable box
(unilateral.py): with a = k - s_ij, c = p_j(s_ij) + (a + 1) dt v_j(s_ij) and
beta = dt^2 (a + 1)(a + 2) / 2, p_j(k+1) lies in c +- beta a_max, and the rows

    n . (p_i(k) + dt v_i - c) >= 2 R_S + beta sum_c |n_c| a_max,c,   n = (p_i(k) - c_k) / ||p_i(k) - c_k||
    ||p_i(k) + dt v_i - c|| <= R_C - beta ||a_max||                  (linearised as in rows.range_rows)

keep ||p_i(k+1) - p_j(k+1)|| in [2 R_S, R_C] whatever j does inside its boxes. An agent
whose message is older than ``max_silence`` beyond tau brakes, marked; its neighbour's own
row still carries the pair.

Neighbours: the comm graph's links, the range pairs, and every agent within the sensing
radius (:meth:`DistributedFilter.sensing_radius`, at least the braking reach plus
2 ||v_max|| tau), decided on the stamped positions, so both sides agree.

Per agent: the nominal clipped into its box is used unsolved when it meets every soft
row; else the soft QP is solved (daqp, or OSQP for comparison); if it is infeasible the
hard rows alone (they carry the guarantee) are solved; if those are infeasible too the
agent brakes at a_max and the step is marked (``STATUS_FALLBACK``, reason
``local_qp_infeasible``). A step is certified (``STATUS_OK``) when every agent's output
keeps its hard rows, re-checked in m/s.

Deadlock is reported, not hidden: an agent whose applied velocity stays far from its
(box-clipped) nominal for ``deadlock_time`` seconds is counted as stuck; ``deadlocks``
lists the episodes and :meth:`DistributedFilter.summary` the totals.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from safeform.filter.base import (REASON_INFEASIBLE, REASON_NOMINAL, REASON_NONE, REASON_OVERSPEED, REASON_STALE,
                                  STATUS_FALLBACK, STATUS_OK, FilterInputError, FilterStep)
from safeform.filter.distributed import rows as R
from safeform.filter.distributed.solvers import SOLVED, SOLVERS
from safeform.world.geometry import ObstacleSet
from safeform.world.scenario import Scenario

#: The nominal cap of the centralised filter (safeform.filter.qp.filter.Z_CAP), in boxes:
#: the centralised filter's module (osqp, numba) is imported in ``reset``, so that a
#: scenario naming this filter validates without it.
Z_CAP = 10.0

#: Margin added to every row of a local QP, in units of a_min dt.
MARGIN_Z = 1e-7
#: An agent counts as stuck on a step when it stands (applied speed below STUCK_SPEED),
#: its nominal asks for more than 2 STUCK_SPEED, and its rows move its output further than
#: this share of a_min dt from the nominal clipped into its boxes.
STUCK_SHARE = 0.1
#: Nominal speeds (m/s) below this never count as stuck (an agent asked to hover).
STUCK_SPEED = 0.1
#: The pairs that may become neighbours, and the obstacles that may come within reach,
#: are searched every this many steps, for the whole period (see ``_candidate_pairs``).
REFRESH = 20
#: ``parallel_from``'s default: the agents' shortcut stays serial at every n (see
#: DistributedParams).
PARALLEL_FROM: int | None = None


class DistributedParams(BaseModel):
    """``filter.qp-distributed:`` settings.

    drop_probability: chance that a pair's exchange of a step is lost (0 <= p < 1).
    seed: the seed of the drops. solver: ``daqp`` (default) or ``osqp``.
    deadlock_time: seconds an agent may stay stuck before it is reported (s).
    max_silence: steps beyond tau a pair may go unheard (the history kept); longer, and
    both agents brake, marked ``stale_messages`` (with ``loss: one-way``: the agent that
    holds the old message).
    loss: ``pair`` (default) loses a pair's exchange in both directions together, the two
    sides share a stamp and split each pair by halves (rows.py); ``one-way`` loses each
    direction independently, and every agent holds each pair alone against its neighbour's
    reachable box (unilateral.py).
    parallel_from: from this many agents on, the agents' shortcut (every agent's row
    checks, ``loss: pair``) runs on numba's threads (kernels.pair_shortcut_parallel,
    ``prange`` over agents, the same bits); None (default, PARALLEL_FROM): always serial.
    On the shared 2-core machine (load 2.6-4) the threads lost: at n = 1000 the kernel's
    median fell 420 -> 215 us but its mean rose to 2.5 ms (OpenMP threads waiting on a
    busy core), and a whole 1 s flight took 5.7-17 s against 1.6 s serial.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    drop_probability: float = Field(default=0.0, ge=0.0, lt=1.0)
    seed: int = Field(default=0, ge=0)
    solver: Literal["daqp", "osqp"] = "daqp"
    deadlock_time: float = Field(default=2.0, gt=0.0, le=1e6)
    max_silence: int = Field(default=500, ge=1, le=100_000)
    loss: Literal["pair", "one-way"] = "pair"
    parallel_from: int | None = Field(default=PARALLEL_FROM, ge=1)


class DistributedFilter:
    """``filter: qp-distributed``: every agent filters its own velocity from its local view.

    After a run: ``counts`` (dict: steps, agent_steps, skipped, solved, relaxed (solved with
    some soft rows relaxed),
    infeasible, stale, overspeed, dropped, exchanges (per pair, or per message with
    ``loss: one-way``)), ``deadlocks`` (episodes: agent,
    start s, duration s, ongoing), ``agent_times`` (per agent-step wall time, s, when
    ``keep_times``) and, with ``record_qps``, the local QPs that needed a solve.
    """

    name = "qp-distributed"
    Params = DistributedParams

    def __init__(self, params: DistributedParams | None = None, record_qps: bool = False, keep_times: bool = False):
        self._params = params
        self.record_qps = record_qps
        self.keep_times = keep_times

    # ---- set-up -----------------------------------------------------------------------

    def reset(self, scenario: Scenario) -> None:
        """Read limits, parameters and the graph of ``scenario``; empty the history."""
        from safeform.filter.distributed import kernels, unilateral
        from safeform.filter.qp import filter as qp

        self._qp = qp
        self._kernels = kernels
        self._unilateral = unilateral
        sc = scenario
        self.scenario = sc
        given = self._params or sc.filter.params(self.name)
        prm = given if isinstance(given, DistributedParams) else DistributedParams()
        self.params = prm
        self._parallel = prm.parallel_from is not None and sc.n >= prm.parallel_from
        self.limits = qp.FilterLimits.from_scenario(sc)
        # the sensing radius's braking: 2 a_brake per pair (two halves), a_brake (one agent alone)
        self._a_sense = 0.5 * self.limits.a_brake if prm.loss == "one-way" else self.limits.a_brake
        self.obstacles = ObstacleSet.from_scenario(sc)
        self.n = sc.n
        self.D = sc.delay_steps
        self.H = self.D + prm.max_silence + 1
        self._solve = SOLVERS[prm.solver]
        self._rng = np.random.default_rng(prm.seed)
        self._hist_p = np.zeros((self.H, self.n, 3))
        self._hist_v = np.zeros((self.H, self.n, 3))
        self.k = -1
        if prm.loss == "one-way":  # stamps per direction: _stamp[i, j], the stamp of the message i holds from j
            self._stamp = np.zeros((self.n, self.n), dtype=np.int64)
            self._was_neighbour = np.zeros((self.n, self.n), dtype=bool)
        self._last_pairs = np.zeros((0, 2), dtype=np.int64)
        # loss: pair: both sides share a stamp; a pair's stamp matters only while it stays a
        # neighbour (one that enters starts fresh), so it is kept per pair of _last_pairs
        self._pair_stamp = np.zeros(0, dtype=np.int64)
        self._candidates = np.zeros((0, 2), dtype=np.int64)
        self._next_search = 0
        self._obstacle_cache: tuple | None = None
        self._next_obstacle_search = 0
        fixed = sc.range_pair_mask | (sc.adjacency > 0)
        self._fixed_mask = np.ascontiguousarray(fixed, dtype=bool)
        iu, ju = np.triu_indices(self.n, 1)
        keep = fixed[iu, ju]
        self._fixed_pairs = np.column_stack([iu[keep], ju[keep]]).reshape(-1, 2).astype(np.int64)
        self._all_fixed = bool(keep.all())
        self._fixed_keys = np.ascontiguousarray(self._fixed_pairs[:, 0] * self.n + self._fixed_pairs[:, 1])
        self._ranged = sc.range_pair_mask
        self._stuck = np.zeros(self.n, dtype=np.int64)
        self._stuck_steps = max(1, int(round(prm.deadlock_time / self.limits.dt)))
        self.deadlocks: list[dict] = []
        self._open: dict[int, dict] = {}
        self.counts = dict(steps=0, agent_steps=0, skipped=0, solved=0, relaxed=0, infeasible=0, stale=0,
                           overspeed=0, dropped=0, exchanges=0, certified_steps=0)
        self.agent_times: list[float] = []
        self.qps: list[tuple] = []
        lim = self.limits
        self._scale = lim.a_max * lim.dt
        self._s_ref = lim.a_min * lim.dt
        self._w = (self._scale / self._s_ref) ** 2 / (1.0 + Z_CAP)
        # compile (or load numba's cache) before the loop, so that the first step is not timed with the JIT
        one = np.zeros((1, 3))
        kernels.local_shortcut(one, one, one, np.zeros(1), np.zeros(1), np.zeros(1, np.int64), np.array([0, 1]),
                               lim.v_max, lim.a_max, lim.dt, Z_CAP, MARGIN_Z)
        kernels.pair_rows(np.zeros((2, 3)), np.zeros((2, 3)), np.array([[0, 1]]), np.zeros(1, np.int64),
                          np.ones(1, bool), 0, np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), lim.R_S, lim.a_max,
                          lim.braking_fraction, lim.kappa, lim.dt, lim.R_C, lim.a_brake, 1)
        kernels.group_rows(np.zeros(1, np.int64), 1)
        two = np.zeros((2, 2), dtype=bool)
        pair = np.array([[0, 1]], dtype=np.int64)
        if prm.loss == "one-way":
            kernels.exchange_update(pair, np.ones(1, bool), False, two, np.zeros((0, 2), np.int64),
                                    np.zeros((2, 2), np.int64), 0)
        else:
            kernels.carry_stamps(pair, np.ones(1, bool), False, pair, np.zeros(1, np.int64), 0, 2)
            frame = (np.ones(1, bool), *kernels.pair_frames(pair, np.zeros(1, np.int64), 0, np.zeros((1, 2, 3)),
                                                            np.zeros((1, 2, 3)), lim.dt, 1, 2)[:4],
                     *kernels.pair_index(pair, 2))
            obs = (np.zeros((1, 3)), np.zeros(1), np.zeros(1), *kernels.group_rows(np.zeros(1, np.int64), 2))
            consts = (lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt, lim.R_C, lim.a_brake)
            fused: Any = kernels  # the star-arguments hide the kernels' arity from mypy
            fused.pair_shortcut(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), pair, *frame, *obs, *consts,
                                lim.v_max, Z_CAP, MARGIN_Z)
            if self._parallel:
                fused.pair_shortcut_parallel(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), pair, *frame, *obs,
                                             *consts, lim.v_max, Z_CAP, MARGIN_Z)
            fused.agent_rows(0, np.zeros((2, 3)), np.zeros((2, 3)), *frame, *obs, *consts)
        kernels.special_agents(one, one, np.zeros(1, bool), lim.v_max)
        kernels.deadlock_core(one, one, one, lim.v_max, lim.a_max, lim.dt, lim.a_min, STUCK_SPEED, STUCK_SHARE,
                              np.zeros(1, np.int64))
        if prm.loss == "one-way":
            unilateral.unilateral_rows(np.zeros((2, 3)), np.zeros((2, 3)), np.array([[0, 1]]), np.zeros(1, np.int64),
                                       np.zeros(1, np.int64), np.ones(1, bool), 0, np.zeros((1, 2, 3)),
                                       np.zeros((1, 2, 3)), lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa,
                                       lim.dt, lim.R_C, lim.a_brake, 1)
        kernels.candidate_filter(np.zeros((0, 2), np.int64), np.zeros((1, 3)), np.zeros((1, 3)), two, 1, lim.R_S,
                                 1.0, 0.0, lim.dt, lim.a_brake, 0.0, 0.0)
        kernels.neighbour_pairs(np.zeros((0, 2), np.int64), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(0, np.int64),
                                1, lim.R_S, 1.0, 0.0, lim.dt, lim.a_brake, 0.0)
        if len(self.obstacles):
            self._warm_obstacle_rows()

    def _warm_obstacle_rows(self) -> None:
        """Load the centralised filter's broad phase and obstacle rows (qp.kernels) before the
        loop: one agent at rest at an obstacle's centre (within every reach), so that the
        candidate, exact-surface, slot and row kernels all run once (at n = 1000 in the forest
        their first use, numba loading them from its cache, cost ~0.16 s of the first step).
        Only numba's dispatchers keep anything; the filter's own state is untouched."""
        from safeform.filter.qp import kernels as qk

        qp, lim = self._qp, self.limits
        p = np.ascontiguousarray(self.obstacles.centers[:1], dtype=float)
        rest = np.zeros((1, 3))
        cand = qp.obstacle_candidates(p, rest, len(self.obstacles), self.obstacles, lim, REFRESH * lim.dt)
        used = max(int((cand >= 0).sum(axis=1).max(initial=0)), 1)
        cand = np.ascontiguousarray(-np.sort(-cand, axis=1)[:, :used])
        lay = qp.RowLayout.build(1, used, np.zeros((0, 2), int), np.zeros(0, bool))
        qp.safety_rows(p, rest, lay, lim, self.obstacles, table=qp.slot_table(lay, cand, self.obstacles, lim))
        one = np.zeros(1, dtype=np.int64)
        qk.cylinder_surface(np.zeros((1, 3)), one, one, np.zeros((1, 3)), np.ones((1, 3)))
        qk.exact_entries(np.zeros((1, 1), dtype=np.int64), np.ones((1, 1), dtype=bool), np.zeros((1, 1)),
                         np.ones(1), np.ones(1, dtype=bool), 0.1)

    def sensing_radius(self, closing: float | np.ndarray | None = None) -> float | np.ndarray:
        """Distance (m) within which two agents are neighbours, for a closing speed bound s:

            r(s) = 2 R_S + s^2 / (2 (2 a_brake)) + 1.5 s dt + 2 ||v_max|| tau + 2 ||v_max|| dt + 1 m,

        2 R_S plus the braking reach of s at a_brake per half (each half brakes at a_brake
        towards its plane, so the pair at 2 a_brake), plus 2 ||v_max|| tau (the most the
        stamped positions are off), plus 2 ||v_max|| dt and 1 m. Without ``closing`` it is
        r(2 ||v_max||), the radius for any two velocities of the box (an upper bound of
        every pair's radius). The filter uses each pair's own bound (``_neighbour_pairs``).
        With ``loss: one-way`` each agent alone brakes the relative velocity at a_brake
        (unilateral.py): the reach is s^2 / (2 a_brake), a_brake in place of 2 a_brake above.
        """
        lim = self.limits
        V = float(np.linalg.norm(lim.v_max))
        s = 2.0 * V if closing is None else closing
        tau = self.D * lim.dt
        reach = s * s / (2.0 * 2.0 * self._a_sense) + 1.5 * s * lim.dt
        r = 2 * lim.R_S + reach + 2 * V * tau + 2 * V * lim.dt + 1.0
        return float(r) if np.ndim(r) == 0 else r

    def _closing_bound(self, w: float | np.ndarray) -> float | np.ndarray:
        """Bound of a pair's closing speed now, from its stamped relative velocity w (m/s):
        ||w|| + 2 ||a_max|| (D + 1) dt (each velocity changes by at most ||a_max|| dt a step)."""
        lim = self.limits
        return w + 2.0 * float(np.linalg.norm(lim.a_max)) * (self.D + 1) * lim.dt

    def _candidate_pairs(self, P: np.ndarray, Vel: np.ndarray) -> np.ndarray:
        """Pairs (i < j), not fixed, that may be neighbours within the next REFRESH steps, from
        the stamped states P, Vel (n, 3), sorted by i n + j. With S_ij = ||v_i - v_j|| +
        2 ||a_max|| (D + 1 + REFRESH) dt, a bound of the pair's closing speed bound during
        the period, a pair further apart than r(S_ij) + S_ij REFRESH dt cannot come within its
        own r(s) <= r(S_ij) before the next search. The pairs within the largest such radius,
        S = 2 max_i ||v_i - vbar|| + 2 ||a_max|| (D + 1 + REFRESH) dt >= S_ij, are found by
        a k-d tree, then each is held to its own radius. The fixed pairs (links and range
        pairs) are neighbours anyway (``kernels.neighbour_pairs`` merges them in)."""
        from scipy.spatial import cKDTree

        lim = self.limits
        grow = 2.0 * float(np.linalg.norm(lim.a_max)) * (self.D + 1 + REFRESH) * lim.dt
        dev = Vel - Vel.mean(axis=0)
        S = 2.0 * float(np.sqrt(np.einsum("ic,ic->i", dev, dev)).max(initial=0.0)) + grow
        radius = float(self.sensing_radius(S)) + S * REFRESH * lim.dt
        near = cKDTree(P).query_pairs(radius, output_type="ndarray").reshape(-1, 2).astype(np.int64, copy=False)
        return self._kernels.candidate_filter(near, np.ascontiguousarray(P), np.ascontiguousarray(Vel),
                                              self._fixed_mask, self.n, lim.R_S, float(np.linalg.norm(lim.v_max)),
                                              self.D * lim.dt, lim.dt, self._a_sense, grow, REFRESH * lim.dt)

    def _neighbour_pairs(self, k: int, fresh: int) -> np.ndarray:
        """The fixed pairs and every candidate pair within its own sensing radius,
        r(closing bound of its stamped relative velocity), on the states stamped ``fresh``
        (the same numbers on both sides: sensing is symmetric). Sorted (i, j), i < j.

        Departure from a constant radius r(2 ||v_max||): a pair's radius follows its own
        relative speed, re-evaluated every step, so that a formation flying together is
        not all-to-all (r(2 ||v_max||) is 56 m at the paper's limits). A pair enters
        before it can no longer brake: between two steps its distance shrinks by at most
        s dt and its r(s) grows by at most r'(s) 2 ||a_max|| dt, both far below the 1 m of r.
        """
        if k >= self._next_search:
            self._next_search = k + REFRESH
            self._candidates = self._candidate_pairs(self._hist_p[fresh % self.H], self._hist_v[fresh % self.H])
        lim = self.limits
        return self._kernels.neighbour_pairs(
            self._candidates, self._hist_p[fresh % self.H], self._hist_v[fresh % self.H], self._fixed_keys, self.n,
            lim.R_S, float(np.linalg.norm(lim.v_max)), self.D * lim.dt, lim.dt, self._a_sense,
            float(self._closing_bound(0.0)))

    # ---- the network ------------------------------------------------------------------

    def _exchange(self, k: int) -> np.ndarray:
        """Neighbour pairs (P, 2), i < j, after this step's (lossy) exchange."""
        fresh = max(k - self.D, 0)
        if self._all_fixed:  # every pair is a range pair or a link: no search
            pairs = self._fixed_pairs
        else:
            pairs = self._neighbour_pairs(k, fresh)
        if not len(pairs):
            if self.params.loss == "one-way":
                self._was_neighbour[self._last_pairs[:, 0], self._last_pairs[:, 1]] = False
            self._last_pairs = pairs.reshape(0, 2)
            self._pair_stamp = np.zeros(0, dtype=np.int64)
            return pairs.reshape(0, 2)
        if self.params.loss == "one-way":
            I, J = pairs[:, 0], pairs[:, 1]
            entering = ~self._was_neighbour[I, J]
            self._exchange_one_way(I, J, entering, k, fresh)
            self._was_neighbour[self._last_pairs[:, 0], self._last_pairs[:, 1]] = False
            self._was_neighbour[I, J] = True
        else:
            got = self._rng.random(len(pairs)) >= self.params.drop_probability
            # a pair that comes into range starts from the state at which it was sensed; the
            # others keep their last stamp where the exchange was lost (kernels.carry_stamps)
            pairs = np.ascontiguousarray(pairs, dtype=np.int64)
            self._pair_stamp, dropped = self._kernels.carry_stamps(
                pairs, got, k <= self.D, np.ascontiguousarray(self._last_pairs, dtype=np.int64), self._pair_stamp,
                fresh, self.n)
            self.counts["exchanges"] += len(pairs)
            self.counts["dropped"] += int(dropped)
        self._last_pairs = pairs
        return pairs

    def _exchange_one_way(self, I: np.ndarray, J: np.ndarray, entering: np.ndarray, k: int, fresh: int) -> None:
        """``loss: one-way``: each direction of each pair is lost on its own, with
        ``drop_probability``; ``_stamp[i, j]`` is the stamp of the message i holds from j.
        Counts one exchange per message."""
        got = self._rng.random((2, len(I))) >= self.params.drop_probability
        for to, frm, g in ((I, J, got[0]), (J, I, got[1])):
            upd = g | entering | (k <= self.D)
            self._stamp[to[upd], frm[upd]] = fresh
            self.counts["exchanges"] += len(I)
            self.counts["dropped"] += int((~upd).sum())

    def pair_stamps(self, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s_ij, s_ji) (P,) of the pairs (P, 2), i < j: the stamps of the messages i holds
        from j and j from i. With ``loss: pair`` both are the pair's shared stamp, and the
        pairs must be this step's neighbours.

        Raises:
            KeyError: with ``loss: pair``, a pair that is not a neighbour now.
        """
        I, J = pairs[:, 0], pairs[:, 1]
        if self.params.loss == "one-way":
            return self._stamp[I, J], self._stamp[J, I]
        keys = self._last_pairs[:, 0] * self.n + self._last_pairs[:, 1]
        want = I * self.n + J
        at = np.minimum(np.searchsorted(keys, want), max(len(keys) - 1, 0))
        if len(want) and (not len(keys) or (keys[at] != want).any()):
            raise KeyError("qp-distributed: a pair that is not a neighbour now has no stamp")
        s = self._pair_stamp[at] if len(want) else np.zeros(0, dtype=np.int64)
        return s, s

    def views(self, p: np.ndarray, v: np.ndarray, pairs: np.ndarray,
              stamps: tuple[np.ndarray, np.ndarray] | None = None) -> R.LocalView:
        """The local views of this step: two halves per neighbour pair, from the history
        (half (i, j) with the stamp of the message i holds from j; ``stamps`` (s_ij, s_ji)
        in place of :meth:`pair_stamps`)."""
        I, J = pairs[:, 0], pairs[:, 1]
        agent = np.concatenate([I, J])
        other = np.concatenate([J, I])
        s_ij, s_ji = self.pair_stamps(pairs) if stamps is None else stamps
        stamp = np.concatenate([s_ij, s_ji])
        row = stamp % self.H
        return R.LocalView(
            p=p, v=v, agent=agent, other=other,
            sigma=np.where(agent < other, 1.0, -1.0), age=self.k - stamp,
            own_p=self._hist_p[row, agent], own_v=self._hist_v[row, agent],
            msg_p=self._hist_p[row, other], msg_v=self._hist_v[row, other],
            ranged=self._ranged[agent, other])

    def _obstacle_rows(self, p: np.ndarray, v: np.ndarray) -> R.HalfRows:
        """Each agent's obstacle rows, from its own state and the map: the centralised
        filter's rows (CBF and braking in one bound) for every obstacle within its reach.
        Hard bound: n . v >= -h / dt (the convex lower bound of the next clearance)."""
        K = len(self.obstacles)
        if not K:
            z = np.zeros(0)
            return R.HalfRows(np.zeros(0, int), np.zeros((0, 3)), z, z, np.zeros(0, np.int8))
        lim, qp = self.limits, self._qp
        if self._obstacle_cache is None or self.k >= self._next_obstacle_search:
            # every obstacle within reach for the next REFRESH steps (the broad phase's
            # horizon covers them, and with K slots per agent none is dropped), in as many
            # columns as the busiest agent needs; the layout is kept while that count is
            cand = qp.obstacle_candidates(p, v, K, self.obstacles, lim, REFRESH * lim.dt)
            used = int((cand >= 0).sum(axis=1).max(initial=0))
            cand = np.ascontiguousarray(-np.sort(-cand, axis=1)[:, :max(used, 1)])
            lay = self._obstacle_cache[0] if self._obstacle_cache is not None else None
            if lay is None or lay.K_obs != cand.shape[1]:
                lay = qp.RowLayout.build(self.n, cand.shape[1], np.zeros((0, 2), int), np.zeros(0, bool))
            self._obstacle_cache = (lay, qp.slot_table(lay, cand, self.obstacles, lim))
            self._next_obstacle_search = self.k + REFRESH
        lay, table = self._obstacle_cache
        if not table.active.any():  # no obstacle within any agent's reach: no rows to evaluate
            z = np.zeros(0)
            return R.HalfRows(np.zeros(0, int), np.zeros((0, 3)), z, z, np.zeros(0, np.int8))
        rows = qp.safety_rows(p, v, lay, lim, self.obstacles, table=table)
        a = np.flatnonzero(rows.active)
        hard = -rows.h[a] / lim.dt
        return R.HalfRows(lay.i[a], rows.Ji[a], np.maximum(rows.b[a], hard), hard,
                          np.full(len(a), R.OBSTACLE, np.int8))

    # ---- one step -----------------------------------------------------------------------

    def step(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> FilterStep:
        """Every agent's own QP from its local view; see the module docstring.

        p (n, 3) m, v (n, 3) previous applied velocity, v_nom (n, 3) m/s.

        Raises:
            FilterInputError: p or v is not finite.
        """
        t0 = time.perf_counter()
        p = np.array(p, dtype=float)
        v = np.array(v, dtype=float)
        v_nom = np.ascontiguousarray(v_nom, dtype=float)
        for what, x in (("position p", p), ("previous velocity v", v)):
            bad = ~np.isfinite(x).all(axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise FilterInputError(f"qp-distributed filter, step {self.k + 1}: the {what} of agent {i} is not "
                                       f"finite ({x[i].tolist()})")
        self.k += 1
        k, lim, n = self.k, self.limits, self.n
        if k == 0:  # before the start the agents were where they are now
            self._hist_p[:] = p
            self._hist_v[:] = v
        self._hist_p[k % self.H] = p
        self._hist_v[k % self.H] = v
        pairs = self._exchange(k)
        I, J = pairs[:, 0], pairs[:, 1]
        obstacles = self._obstacle_rows(p, v)
        if self.params.loss == "one-way":
            shared, out, done, stale, rows_of = self._one_way_part(p, v, v_nom, pairs, obstacles)
        else:
            shared, out, done, stale, rows_of = self._pair_part(p, v, v_nom, pairs, self._pair_stamp,
                                                                self._ranged[I, J], k, obstacles)
        stale_agents = np.flatnonzero(stale)
        shared = (shared - t0) / max(n, 1)

        reason = np.zeros(n, dtype=np.int64)
        active = iters = 0
        dv = lim.a_max * lim.dt
        ta = time.perf_counter()
        overspeed, special = self._kernels.special_agents(v, np.ascontiguousarray(v_nom), stale,
                                                          lim.v_max * (1 + self._qp.OVERSPEED_TOL))
        done &= ~special
        self.counts["skipped"] += int(done.sum())
        shortcut = (time.perf_counter() - ta) / max(n, 1)
        for ii in np.flatnonzero(~done):
            i = int(ii)
            ta = time.perf_counter()
            if special[i]:
                out[i] = v[i] - np.clip(v[i], -dv, dv)
                reason[i] = (REASON_OVERSPEED if overspeed[i] else REASON_STALE if stale[i] else REASON_NOMINAL)
            else:
                out[i], reason[i], a_i, it = self._agent_step(v[i], v_nom[i], *rows_of(i))
                active += a_i
                iters += it
            if self.keep_times:
                self.agent_times.append(shared + shortcut + time.perf_counter() - ta)
        if self.keep_times:
            self.agent_times.extend([shared + shortcut] * int(done.sum()))
        self.counts["steps"] += 1
        self.counts["agent_steps"] += n
        self.counts["overspeed"] += int(overspeed.sum())
        self.counts["stale"] += int(len(stale_agents))
        self._track_deadlock(out, v, v_nom)
        failed = reason != REASON_NONE
        if failed.any():
            return FilterStep(v=out, status=STATUS_FALLBACK, active=int(active), iterations=int(iters),
                              solve_time=time.perf_counter() - t0, reason=int(reason[np.flatnonzero(failed)[0]]))
        self.counts["certified_steps"] += 1
        return FilterStep(v=out, status=STATUS_OK, active=int(active), iterations=int(iters),
                          solve_time=time.perf_counter() - t0)

    def _pair_part(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray, pairs: np.ndarray, stamp: np.ndarray,
                   ranged: np.ndarray, k: int, obstacles: R.HalfRows) -> tuple:
        """``loss: pair``: every agent's shortcut on its obstacle rows and its halves (the rows
        of rows.separation_rows and rows.range_rows on ``views``), compiled and built where
        they are tested (kernels.pair_shortcut; tests/test_distributed_scale.py compares them
        with kernels.pair_rows and local_shortcut). Returns (time the rows' shared part ended,
        out (n, 3), done (n,), stale (n,), rows_of: agent -> its (G, b_soft, b_hard, firm) in
        the row table's order, for the agents that must solve)."""
        lim, K, n = self.limits, self._kernels, self.n
        nrm, pi, vbar, ages, stale = K.pair_frames(pairs, stamp, k, self._hist_p, self._hist_v, lim.dt,
                                                   self.D + self.params.max_silence, n)
        index = K.pair_index(pairs, n)
        obs_order, obs_starts = K.group_rows(obstacles.agent.astype(np.int64, copy=False), n)
        frame = (ranged, nrm, pi, vbar, ages, *index)
        obs = (np.ascontiguousarray(obstacles.G), obstacles.b_soft, obstacles.b_hard, obs_order, obs_starts)
        consts = (lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt, lim.R_C, lim.a_brake)
        shared = time.perf_counter()
        shortcut = K.pair_shortcut_parallel if self._parallel else K.pair_shortcut
        out, done = shortcut(p, v, np.ascontiguousarray(v_nom), pairs, *frame, *obs, *consts, lim.v_max, Z_CAP, MARGIN_Z)

        def rows_of(i: int) -> tuple:
            return K.agent_rows(i, p, v, *frame, *obs, *consts)

        return shared, out, done, stale, rows_of

    def _one_way_part(self, p: np.ndarray, v: np.ndarray, v_nom: np.ndarray, pairs: np.ndarray,
                      obstacles: R.HalfRows) -> tuple:
        """``loss: one-way``: the unilateral rows (stamps may differ: every agent holds each
        pair alone) and the obstacle rows in one table grouped by agent, and every agent's
        shortcut on it (kernels.local_shortcut). Returns what :meth:`_pair_part` returns."""
        lim, K, n, k = self.limits, self._kernels, self.n, self.k
        I, J = pairs[:, 0], pairs[:, 1]
        *pair_part, stale = self._unilateral.unilateral_rows(
            p, v, pairs, self._stamp[I, J], self._stamp[J, I], self._ranged[I, J], k, self._hist_p,
            self._hist_v, lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt, lim.R_C, lim.a_brake,
            self.D + self.params.max_silence)
        parts = [obstacles, R.HalfRows(*pair_part)]
        if not len(parts[0].agent):
            parts = parts[1:]  # no obstacle rows: the pair rows as they are, without copies
        if len(parts) == 1:
            only = parts[0]
            agent, G, b_soft, b_hard = only.agent.astype(np.int64, copy=False), only.G, only.b_soft, only.b_hard
            firm = only.kind == R.OBSTACLE
        else:
            agent = np.concatenate([x.agent for x in parts]).astype(np.int64)
            G = np.concatenate([x.G for x in parts])
            b_soft = np.concatenate([x.b_soft for x in parts])
            b_hard = np.concatenate([x.b_hard for x in parts])
            firm = np.concatenate([x.kind for x in parts]) == R.OBSTACLE
        order, starts = K.group_rows(agent, n)  # a stable argsort of agent, O(rows)
        shared = time.perf_counter()
        out, done = K.local_shortcut(v, v_nom, np.ascontiguousarray(G), b_soft, b_hard, order, starts, lim.v_max,
                                     lim.a_max, lim.dt, Z_CAP, MARGIN_Z)

        def rows_of(i: int) -> tuple:
            sel = order[starts[i]:starts[i + 1]]
            return G[sel], b_soft[sel], b_hard[sel], firm[sel]

        return shared, out, done, stale, rows_of

    def _agent_step(self, v: np.ndarray, v_nom: np.ndarray, G: np.ndarray, b_soft: np.ndarray,
                    b_hard: np.ndarray, firm: np.ndarray | None = None) -> tuple[np.ndarray, int, int, int]:
        """One agent's QP: (velocity (3,), reason, binding rows, iterations).

        Rows G v >= b (m/s) become, in z = (v - v_prev) / (a_max dt), unit rows in z-space
        with bounds in units of a_min dt; the box is the velocity box within the
        acceleration box. A hard row with no coefficient that requires more than nothing
        cannot be met by any velocity: infeasible. ``firm`` (default: none) marks rows whose
        soft bound stays hard on the second level (the obstacles' CBF and braking rows)."""
        lim, sc = self.limits, self._scale  # sc = a_max dt
        lo = np.maximum(-lim.v_max, v - sc)
        hi = np.minimum(lim.v_max, v + sc)
        z_lo, z_hi = (lo - v) / sc, (hi - v) / sc
        z_nom = np.clip((v_nom - v) / sc, -Z_CAP, Z_CAP)
        z_box = np.clip(z_nom, z_lo, z_hi)
        A = G * sc
        nrm = np.sqrt(np.einsum("mc,mc->m", A, A))
        Gv = G @ v
        ok = nrm > 1e-12
        den = np.where(ok, nrm, 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            l_soft = np.where(ok, (b_soft - Gv) / den, -np.inf)
            l_hard = np.where(ok, (b_hard - Gv) / den, -np.inf)
        degenerate_hard = (~ok) & (b_hard - Gv > 0)
        A = A / den[:, None]
        margin = MARGIN_Z
        if not degenerate_hard.any() and (A @ z_box >= l_soft + margin).all():
            self.counts["skipped"] += 1
            return v + sc * z_box, REASON_NONE, 0, 0
        z = None
        iters = 0
        # first every soft row; if that is infeasible, the obstacles' soft rows and every
        # hard row, the pairs' soft rows as least-violated soft constraints (daqp; OSQP drops
        # them); then the hard rows alone, every soft row soft
        fin_s, fin_h = np.isfinite(l_soft), np.isfinite(l_hard)

        def posed(level: int) -> tuple:
            """Level's (rows, bounds, soft mask), built only when the level before failed."""
            if level == 0:
                return A[fin_s], l_soft[fin_s] + margin, None
            l_base = (l_hard if firm is None else np.where(firm, l_soft, l_hard)) if level == 1 else l_hard
            loose = np.concatenate([np.isfinite(l_base), fin_s & (l_soft > l_base)])
            return (np.vstack([A, A])[loose], np.concatenate([l_base, l_soft])[loose] + margin,
                    np.concatenate([np.zeros(len(l_base), bool), np.ones(len(l_soft), bool)])[loose])

        for level in range(0 if degenerate_hard.any() else 3):
            Ak, lk, soft = posed(level)
            if self.record_qps:
                self.qps.append((self._w.copy(), z_nom.copy(), z_lo.copy(), z_hi.copy(), Ak.copy(), lk.copy(), soft))
            x, status, it = self._solve(self._w, z_nom, z_lo, z_hi, Ak, lk, soft)
            iters += it
            if status == SOLVED and x is not None and np.isfinite(x).all():
                zc = np.clip(x, z_lo, z_hi)
                if (A[fin_h] @ zc >= l_hard[fin_h]).all():
                    z = zc
                    self.counts["solved"] += 1
                    if level:
                        self.counts["relaxed"] += 1
                    break
        if z is None:
            self.counts["infeasible"] += 1
            dv = lim.a_max * lim.dt
            return v - np.clip(v, -dv, dv), REASON_INFEASIBLE, 0, iters
        binding = int((A[fin_s] @ z - l_soft[fin_s] <= 1e-6).sum())
        return v + sc * z, REASON_NONE, binding, iters

    # ---- deadlock -----------------------------------------------------------------------

    def _track_deadlock(self, out: np.ndarray, v: np.ndarray, v_nom: np.ndarray) -> None:
        """Count, per agent, the steps on which its rows hold it near standstill although its
        nominal asks to move (see STUCK_SHARE; the nominal clipped into the boxes is what it
        would fly without rows, so an agent only accelerating from rest is not stuck). An
        episode opens after ``deadlock_time`` and closes when the agent moves again or its
        nominal no longer asks it to."""
        lim = self.limits
        # compiled (kernels.deadlock_core), the same arithmetic as
        #   nom = where(isfinite(v_nom), v_nom, 0); boxed = clip(clip(nom, v - dv, v + dv), -v_max, v_max)
        #   core = (|clip(nom, -v_max, v_max)| > 2 STUCK_SPEED) & (|out| < STUCK_SPEED)
        #   held = |out - boxed| > STUCK_SHARE a_min dt; stuck = where(core, stuck + held, 0)
        # (a standing agent whose rows let it creep by less than the box for a step is still stuck)
        stuck = self._kernels.deadlock_core(np.ascontiguousarray(out, dtype=float), v, np.ascontiguousarray(v_nom),
                                            lim.v_max, lim.a_max, lim.dt, lim.a_min, STUCK_SPEED, STUCK_SHARE,
                                            self._stuck)
        t = self.k * lim.dt
        watch = stuck.copy()
        watch[list(self._open)] = True
        for ii in np.flatnonzero(watch):
            i = int(ii)
            ep = self._open.get(i)
            if self._stuck[i] >= self._stuck_steps:
                if ep is None:
                    ep = self._open[i] = dict(agent=i, name=self.scenario.names[i],
                                              start=float(t - (self._stuck[i] - 1) * lim.dt), duration=0.0,
                                              ongoing=True)
                    self.deadlocks.append(ep)
                ep["duration"] = float(t - ep["start"] + lim.dt)
            elif ep is not None and not stuck[i]:
                ep["ongoing"] = False
                del self._open[i]

    @property
    def deadlocked(self) -> list[int]:
        """Agents stuck right now (for at least ``deadlock_time``)."""
        return sorted(self._open)

    def summary(self) -> dict:
        """Counts of the run so far and the deadlock episodes (JSON-ready)."""
        return {**self.counts, "deadlocks": [dict(d) for d in self.deadlocks], "deadlocked_now": self.deadlocked,
                "solver": self.params.solver, "drop_probability": self.params.drop_probability,
                "loss": self.params.loss,
                "delay_steps": int(self.D), "sensing_radius": float(self.sensing_radius())}
