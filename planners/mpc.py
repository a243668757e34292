"""A receding-horizon MPC formation planner built with casadi (not in the paper).

The alternative a control engineer would pick: one centralised quadratic program over
all agents' velocities for the next N steps of h seconds, re-solved every
``replan_every`` seconds, with the scenario's limits as constraints:

    decision   V_1 .. V_N, (n, 3) velocities at the knots t0 + h, ..., t0 + N h
    model      V between knots is linear in time (so the acceleration is piecewise
               constant), P_t = P_{t-1} + h (V_{t-1} + V_t) / 2, P_0 and V_0 measured
    hard       |V_t| <= v_max and |V_t - V_{t-1}| <= a_max h, per axis (the leader
               plans with leader_speed_fraction v_max: a speed reserve for followers)
    soft       obstacle clearance (and the safety filter's braking rule: closing speed
               within the braking speed at the distance left), pair separation 2 R_S
               and range R_C, each linearised
               around the previous plan (sequential convex programming, one iteration
               per solve), violated only at an L1 price ``slack_weight`` per metre
    cost       w_goal |P_L,t - goal|^2 + w_formation sum_i |P_i,t - P_L,t - o_i|^2
               + w_smooth |V_t - V_{t-1}|^2 / (a_max h)^2, summed over t; a goal
               further than the horizon can reach is pulled in to that reach

Linearisations (h(p) >= 0 at the previous plan's point p_bar, unit normal u):
obstacle ``u.(p - q) >= R_S + margin`` with q the obstacle's nearest point to p_bar and
u the outward normal there (for a sphere q = c + R_O u, u = (p_bar - c)/|p_bar - c|):
the half-space lies outside the convex obstacle, so the row is conservative for convex
shapes. Separation ``u.(p_i - p_j) >= 2 R_S + margin``, u along p_bar_i - p_bar_j: also
conservative. Range ``u.(p_i - p_j) <= R_C - range_margin`` is only necessary for
|p_i - p_j| <= R_C (the ball is not a half-space): the safety filter behind the
planner enforces the exact limit, as it does for every planner.

Delay: the planner is centralised and sees what arrives over the network, positions
tau old. It predicts the present as p_delayed + tau v (v: the velocities applied during
the last step). Between solves it plays back the plan's velocity, interpolated in time,
so its command changes by at most a_max dt per control step. After a failed solve the
last plan plays on; once it has run out (N h after it was made) the command brakes to
rest at a_max per axis.

The QP is built once per run with ``casadi.qpsol`` (OSQP warm-started from the last plan
by default, HiGHS on request) and its row data are parameters, so each solve only
refills numbers. Rows for every pair: O(n^2) pair rows,
meant for formations of up to a few tens of agents.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field
from pydantic import Strict as PydanticStrict

from safeform.barriers import braking_speed
from safeform.world.geometry import ObstacleSet
from safeform.world.obstacles import NonNegative, Positive, Strict
from safeform.world.scenario import Scenario

from .base import Observation


class MPCParams(Strict):
    """The receding-horizon MPC planner (``planner.kind: mpc``; not in the paper).

    Given in a scenario as the section ``planner.mpc:`` (every field has a default).

    step (s): the MPC's time step h; horizon: number of steps N (N h s of look-ahead;
    N h >= v_max / a_max lets it plan a stop from full speed); replan_every (s): how
    often it re-solves (between solves the plan's velocities are interpolated);
    w_goal, w_formation, w_smooth: cost weights on the leader's squared distance to
    the goal (m^2), the followers' squared formation error (m^2) and the squared
    velocity change per step ((m/s)^2); obstacle_rows: nearest obstacles linearised
    per agent and step; margin (m): extra clearance the plan keeps beyond R_O + R_S and
    2 R_S; range_margin (m): the plan keeps linked pairs within R_C - range_margin (the
    filter's range rows brake relative motion well before R_C, and a plan that rides
    R_C is slowed by them); slack_weight: L1 price of violating a linearised row (per m); solver: the
    QP solver casadi calls. OSQP warm-started from the previous plan (the default)
    took a median ~50 ms per solve in flight on eleven_spheres, HiGHS ~250 ms (HiGHS
    wins only from a cold start: ~30 ms against OSQP's ~90 ms for the first solve);
    leader_speed_fraction: the leader plans with this fraction of v_max, so followers
    that lag have speed in reserve to close up (at v_max they never could).
    """

    step: Annotated[float, PydanticStrict(), Field(gt=0, le=1)] = 0.2
    horizon: Annotated[int, PydanticStrict(), Field(ge=2, le=200)] = 15
    replan_every: Annotated[float, PydanticStrict(), Field(gt=0, le=1)] = 0.1
    w_goal: Positive = 1.0
    w_formation: Positive = 100.0
    w_smooth: NonNegative = 1.0
    obstacle_rows: Annotated[int, PydanticStrict(), Field(ge=0, le=16)] = 3
    margin: NonNegative = 0.05
    range_margin: NonNegative = 0.5
    slack_weight: Positive = 1.0e4
    solver: Literal["osqp", "highs"] = "osqp"
    leader_speed_fraction: Annotated[float, PydanticStrict(), Field(gt=0, le=1)] = 0.8


#: Inactive rows get a zero normal and this offset: 0 >= -1 always holds.
_OFF = -1.0


def nearest_surfaces(obstacles: ObstacleSet, points: np.ndarray, K: int):
    """The ``K`` obstacles nearest to each point, by distance to the obstacle's exact surface.

    Returns dist (P, K) (m, negative inside), outward unit normal (P, K, 3), nearest
    surface point (P, K, 3) and obstacle index (P, K) (-1: no obstacle). Candidates are
    the 4 K nearest bounding spheres, ranked by ``ObstacleSet.surface_distance``.
    """
    P = len(points)
    kq = min(4 * K, len(obstacles))
    _, idx = obstacles.nearest(points, kq, np.inf)
    idx = np.where(idx < len(obstacles), idx, -1)
    safe = np.maximum(idx, 0)
    rep = np.repeat(points, kq, axis=0)
    d, u, q = obstacles.surface_distance(rep, safe.ravel())
    dist = np.where(idx >= 0, d.reshape(P, kq), np.inf)
    u, q = u.reshape(P, kq, 3), q.reshape(P, kq, 3)
    order = np.argsort(dist, axis=1, kind="stable")[:, :K]
    take = np.arange(P)[:, None]
    return dist[take, order], u[take, order], q[take, order], idx[take, order]


class MPCPlanner:
    """Centralised linear MPC over all agents (see the module docstring).

    After a run, ``solves`` is the number of QP solves, ``solver_failures`` how many did
    not return a solution (the previous plan is then played on, and braked to rest where
    it ends), ``slack_max`` the largest linearised-row violation any solve accepted (m).
    """

    name = "mpc"
    #: the planner's own parameters, the scenario's ``planner.mpc`` section
    Params = MPCParams
    #: no perturbation (19): the MPC's plan does not depend on the seed
    perturbs_leader = False

    def __init__(self) -> None:
        self._target = np.zeros(3)
        self.subgoals: list[tuple[float, np.ndarray]] = []

    # ---- set-up -----------------------------------------------------------------------

    def reset(self, scenario: Scenario, rng: np.random.Generator) -> None:
        """Build the parametric QP for ``scenario`` (the planner draws no random numbers)."""
        sc = scenario
        m = sc.planner.params(self.name)
        assert isinstance(m, MPCParams)  # the registry's schema of this class
        self.sc, self.m = sc, m
        self.n, self.N, self.h = sc.n, m.horizon, m.step
        self.dt = sc.simulation.dt
        self.tau = sc.planner.tau
        self.L = sc.leader
        self.goal = np.asarray(sc.goal, dtype=float)
        self._target = self.goal.copy()
        self.subgoals = [(0.0, self.goal.copy())]
        self.offsets = sc.offsets
        self.v_max = np.asarray(sc.limits.v_max, dtype=float)
        self.a_max = np.asarray(sc.limits.a_max, dtype=float)
        self.R_S, self.R_C = sc.limits.R_S, sc.limits.R_C
        self.braking_fraction = sc.filter.braking_fraction
        self.obstacles = ObstacleSet.from_scenario(sc)
        self.K = min(m.obstacle_rows, len(self.obstacles))
        iu, ju = np.triu_indices(self.n, 1)
        self.pairs = np.column_stack([iu, ju]).astype(int)
        mask = sc.range_pair_mask
        self.range_pairs = self.pairs[mask[iu, ju]] if len(iu) else self.pairs
        self.replan_steps = max(1, int(round(m.replan_every / self.dt)))
        self._build()
        self._plan_V: np.ndarray | None = None  # (N + 1, n, 3): V_0 .. V_N of the last plan
        self._plan_P: np.ndarray | None = None  # (N + 1, n, 3): P_0 .. P_N
        self._plan_k = 0
        self._solve_k = 0
        self._x0: np.ndarray | None = None
        self.solves = 0
        self.solver_failures = 0
        self.slack_max = 0.0

    def _build(self) -> None:
        """The QP in sparse form: velocities and positions are both variables, tied by
        the model's equality rows (a dense condensed Hessian made OSQP ~100x slower)."""
        import casadi as ca  # here, not at the top: validating a planner.mpc section imports this module

        n, N, h, K = self.n, self.N, self.h, self.K
        P, R = len(self.pairs), len(self.range_pairs)
        m = self.m
        V = ca.SX.sym("V", 3 * n, N)          # column t-1 holds V_t
        X = ca.SX.sym("X", 3 * n, N)          # column t-1 holds P_t
        s_obs = ca.SX.sym("s_obs", n, N)      # one slack per agent and step for its obstacle rows
        s_pair = ca.SX.sym("s_pair", max(P, 1), N)
        p0 = ca.SX.sym("p0", 3 * n)
        v0 = ca.SX.sym("v0", 3 * n)
        goal = ca.SX.sym("goal", 3)
        obs_u = ca.SX.sym("obs_u", 3, max(n * K * N, 1))
        obs_b = ca.SX.sym("obs_b", max(n * K * N, 1))
        obs_c = ca.SX.sym("obs_c", max(n * K * N, 1))
        sep_u = ca.SX.sym("sep_u", 3, max(P * N, 1))
        sep_b = ca.SX.sym("sep_b", max(P * N, 1))
        rng_u = ca.SX.sym("rng_u", 3, max(R * N, 1))
        rng_b = ca.SX.sym("rng_b", max(R * N, 1))

        amax_h = np.tile(self.a_max * h, n)
        O = self.offsets
        L = self.L
        index = {tuple(pq): q for q, pq in enumerate(self.pairs.tolist())}
        cost: Any = 0  # a casadi SX expression once the first term is added
        g: list = []
        lbg: list = []  # bounds, arrays or lists of floats; concatenated below
        ubg: list = []
        prev_v, prev_p = v0, p0
        for t in range(N):
            vt, pt = V[:, t], X[:, t]
            g.append(pt - prev_p - 0.5 * h * (prev_v + vt))
            lbg.append(np.zeros(3 * n))
            ubg.append(np.zeros(3 * n))
            g.append(vt - prev_v)
            lbg.append(-amax_h)
            ubg.append(amax_h)
            cost += m.w_smooth * ca.sumsqr((vt - prev_v) / amax_h)
            pl = pt[3 * L:3 * L + 3]
            cost += m.w_goal * ca.sumsqr(pl - goal)
            for i in range(n):
                if i != L:
                    cost += m.w_formation * ca.sumsqr(pt[3 * i:3 * i + 3] - pl - (O[i] - O[L]))
            for i in range(n):
                pi = pt[3 * i:3 * i + 3]
                for k in range(K):
                    c = (i * K + k) * N + t
                    g.append(ca.dot(obs_u[:, c], pi) - obs_b[c] + s_obs[i, t])
                    lbg.append([0.0])
                    ubg.append([ca.inf])
                    # closing speed within the filter's braking speed: -u.v <= c
                    g.append(ca.dot(obs_u[:, c], vt[3 * i:3 * i + 3]) + obs_c[c] + s_obs[i, t])
                    lbg.append([0.0])
                    ubg.append([ca.inf])
            # separation u.d >= b and range u.d <= b, both >= 0 with the pair's slack
            for sign, U, B, pairs in ((1.0, sep_u, sep_b, self.pairs), (-1.0, rng_u, rng_b, self.range_pairs)):
                for q, (i, j) in enumerate(pairs):
                    d = pt[3 * i:3 * i + 3] - pt[3 * j:3 * j + 3]
                    c = q * N + t
                    g.append(sign * (ca.dot(U[:, c], d) - B[c]) + s_pair[index[(int(i), int(j))], t])
                    lbg.append([0.0])
                    ubg.append([ca.inf])
            prev_v, prev_p = vt, pt
        cost += m.slack_weight * (ca.sum1(ca.vec(s_obs)) + ca.sum1(ca.vec(s_pair)))
        x = ca.vertcat(ca.vec(V), ca.vec(X), ca.vec(s_obs), ca.vec(s_pair))
        par = ca.vertcat(p0, v0, goal, ca.vec(obs_u), obs_b, obs_c, ca.vec(sep_u), sep_b, ca.vec(rng_u), rng_b)
        qp = {"x": x, "p": par, "f": cost, "g": ca.vertcat(*g)}
        opts: dict[str, Any]
        if m.solver == "osqp":
            opts = {"osqp": {"verbose": False, "eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 10000, "polishing": True},
                    "warm_start_primal": True}
        else:
            opts = {"highs": {"output_flag": False}}
        self._solver = ca.qpsol("mpc", m.solver, qp, opts | {"error_on_fail": False, "print_time": False})
        self._lbg = np.concatenate([np.ravel(np.asarray(b, dtype=float)) for b in lbg])
        self._ubg = np.concatenate([np.ravel(np.asarray(b, dtype=float)) for b in ubg])
        nV = 3 * n * N
        self._nV, self._nx = nV, x.numel()
        inf = np.full(nV, np.inf)
        vcap = np.tile(self.v_max, (n, 1))
        vcap[self.L] *= m.leader_speed_fraction
        vcap = np.tile(vcap.ravel(), N)
        self._lbx = np.concatenate([-vcap, -inf, np.zeros(self._nx - 2 * nV)])
        self._ubx = np.concatenate([vcap, inf, np.full(self._nx - 2 * nV, np.inf)])
        self._P, self._R = P, R

    # ---- linearisation ----------------------------------------------------------------

    def _obstacle_rows(self, Pbar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows for every (agent, slot, step) around ``Pbar`` (N, n, 3): the half-space
        u.p >= b and the closing-speed bound -u.v <= c, c the braking speed the safety
        filter allows at the linearisation point's distance (its braking rows, with the
        same fraction and direction-dependent deceleration; a plan that ignored them was
        braked by the filter on every approach and the formation lagged by ~0.2 m)."""
        n, N, K = self.n, self.N, self.K
        if K == 0:
            return np.zeros((3, 1)), np.full(1, _OFF), np.full(1, -_OFF)   # placeholder rows
        pts = Pbar.transpose(1, 0, 2).reshape(-1, 3)          # (n N, 3), agent-major
        dist, normal, nearest, index = nearest_surfaces(self.obstacles, pts, K)
        need = self.R_S + self.m.margin
        use = index >= 0
        b = np.einsum("pkc,pkc->pk", normal, nearest) + need
        a_dir = self.braking_fraction * (np.abs(normal) @ self.a_max)
        c = braking_speed(dist - need, a_dir, self.h)
        U = np.where(use[..., None], normal, 0.0).reshape(n, N, K, 3).transpose(0, 2, 1, 3)
        B = np.where(use, b, _OFF).reshape(n, N, K).transpose(0, 2, 1)
        C = np.where(use, c, -_OFF * 1e3).reshape(n, N, K).transpose(0, 2, 1)
        return U.reshape(-1, 3).T, B.reshape(-1), C.reshape(-1)

    def _pair_rows(self, Pbar: np.ndarray, pairs: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
        """Unit directions u (3, pairs N) along p_bar_i - p_bar_j and the bound for each."""
        if not len(pairs):
            return np.zeros((3, 1)), np.full(1, _OFF)
        d = Pbar[:, pairs[:, 0]] - Pbar[:, pairs[:, 1]]        # (N, P, 3)
        nrm = np.linalg.norm(d, axis=2, keepdims=True)
        u = np.where(nrm > 1e-9, d / np.maximum(nrm, 1e-9), np.array([1.0, 0.0, 0.0]))
        U = u.transpose(1, 0, 2).reshape(-1, 3).T                # pair-major, then step
        return U, np.full(U.shape[1], bound)

    # ---- the contract -----------------------------------------------------------------

    @property
    def target(self) -> np.ndarray:
        """The leader's target: always the goal (the MPC needs no sub-goals), (3,), m."""
        return self._target.copy()

    def _carrot(self, p_leader: np.ndarray) -> np.ndarray:
        """The goal, pulled in to the distance the leader can cover within the horizon:
        a far goal would make the quadratic cost (and OSQP's conditioning) scale with
        its distance without changing where the plan goes."""
        d = self.goal - p_leader
        reach = float(np.linalg.norm(self.v_max)) * self.N * self.h
        dist = float(np.linalg.norm(d))
        return self.goal if dist <= reach else p_leader + d * (reach / dist)

    def _solve(self, p_now: np.ndarray, v_now: np.ndarray) -> None:
        N = self.N
        if self._plan_P is None:
            Pbar = np.broadcast_to(p_now, (N, self.n, 3)).copy()
        else:
            # the last plan, advanced to now and held at its end
            shift = (self._k_now - self._plan_k) * self.dt / self.h
            idx = np.minimum(np.arange(1, N + 1) + int(round(shift)), N)
            Pbar = self._plan_P[idx] - self._plan_P[min(int(round(shift)), N)] + p_now
        ou, ob, oc = self._obstacle_rows(Pbar)
        su, sb = self._pair_rows(Pbar, self.pairs, 2 * self.R_S + self.m.margin)
        ru, rb = self._pair_rows(Pbar, self.range_pairs, self.R_C - self.m.range_margin)
        par = np.concatenate([p_now.ravel(), v_now.ravel(), self._carrot(p_now[self.L]), ou.ravel(order="F"), ob, oc,
                              su.ravel(order="F"), sb, ru.ravel(order="F"), rb])
        args = {"p": par, "lbg": self._lbg, "ubg": self._ubg, "lbx": self._lbx, "ubx": self._ubx}
        if self._x0 is not None:
            args["x0"] = self._x0
        sol = self._solver(**args)
        self.solves += 1
        ok = self._solver.stats().get("success", False)
        x = np.asarray(sol["x"], dtype=float).ravel()
        if not ok or not np.all(np.isfinite(x)):
            self.solver_failures += 1
            if self._plan_V is None:
                # nothing to play on: brake to rest at a_max, per axis
                ts = self.h * np.arange(N + 1)[:, None, None]
                self._plan_V = np.sign(v_now) * np.maximum(np.abs(v_now) - self.a_max * ts, 0.0)
                self._plan_P = p_now + np.concatenate([np.zeros((1, self.n, 3)), np.cumsum(
                    0.5 * self.h * (self._plan_V[1:] + self._plan_V[:-1]), axis=0)])
                self._plan_k = self._k_now
            return
        self._x0 = x
        Vt = x[:self._nV].reshape(N, self.n, 3)                    # casadi vec() is column-major: V[:, t]
        # clip to the boxes exactly (the solver's tolerance must not leak into the command)
        Vt = np.clip(Vt, -self.v_max, self.v_max)
        Vp = np.concatenate([v_now[None], Vt])
        for t in range(1, N + 1):
            Vp[t] = Vp[t - 1] + np.clip(Vp[t] - Vp[t - 1], -self.a_max * self.h, self.a_max * self.h)
        Pp = np.empty_like(Vp)
        Pp[0] = p_now
        for t in range(1, N + 1):
            Pp[t] = Pp[t - 1] + 0.5 * self.h * (Vp[t - 1] + Vp[t])
        self._plan_V, self._plan_P, self._plan_k = Vp, Pp, self._k_now
        slack = x[2 * self._nV:]
        self.slack_max = max(self.slack_max, float(slack.max()) if slack.size else 0.0)

    def step(self, obs: Observation) -> np.ndarray:
        """Nominal velocities (n, 3), m/s: the current plan, re-solved every ``replan_every``."""
        self._k_now = obs.k
        if self._plan_V is None or obs.k - self._solve_k >= self.replan_steps:
            self._solve_k = obs.k   # after a failed solve, the next try is a period later
            p_now = obs.p_delayed + self.tau * obs.v
            self._solve(p_now, obs.v.copy())
        assert self._plan_V is not None  # _solve always leaves a plan (a braking one when it fails)
        s = (obs.k - self._plan_k + 1) * self.dt / self.h
        if s >= self.N:
            # The plan has run out (every solve since has failed): brake to rest from its
            # last velocity at a_max per axis, never past zero. Holding that velocity flew
            # a leader on at 2.6 m/s for as long as the solver kept failing.
            V = self._plan_V[self.N]
            return np.sign(V) * np.maximum(np.abs(V) - self.a_max * (s - self.N) * self.h, 0.0)
        t = min(int(math.floor(s)), self.N - 1)
        frac = min(s - t, 1.0)
        return self._plan_V[t] + frac * (self._plan_V[t + 1] - self._plan_V[t])
