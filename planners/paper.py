"""The paper's formation planner: consensus + improved APF + segmentation (section 6).

Followers run the selected consensus protocol ((26) by default) on delayed states plus
the APF force F_i; the leader runs protocol (24): formation feedback + F_0 (attraction
to its current target, repulsion) + the perturbation (19). With segmentation the leader's
target is the current sub-goal of section 5.4.

Obstacle shapes: the repulsion measures d_obs to the exact surface of every obstacle
inflated by R_S (closed form about the centre for spheres; ``ObstacleSet.surface_distance``
minus R_S, along its outward normal, for boxes, cylinders and meshes). Segmentation works
on spheres, as the paper's construction needs: a sphere obstacle is its own sphere,
another shape its enclosing (bounding) sphere, as section 5.4 suggests for obstacles that
are not spheres.

Reading of F_i in (26): "the combined force of the artificial potential field on QUAV
i", and (17)-(18) define the combined force as attraction + repulsion. Each follower is
attracted to its own slot at the leader's target (target + o_i), so a formation in place
feels equal attractions and moves as one; the consensus terms correct the errors. The
intermediate protocol (25) has only F_rep(i): ``follower_attraction: false`` selects that
reading, under which position-only consensus must lag a moving leader (at 2.6 m/s per
axis the steady lag of (26) is about 0.15 m).

Limit-aware variant (``planner.limit_aware: true``; default false = the paper as written,
bit-identical). The paper's laws stay; twelve departures: (A1)-(A8) keep the command
inside the per-axis limits a = a_max, v_max and the safety filter's braking rows, so that
the filter has little left to do, (A9) keeps the sub-goals reachable around tall
obstacles, and (A10)-(A12) let the formation get through generated forests and cities
(where section 5.4's merged spheres and the APF's balance points held it back); a
thirteenth, (A13), is built and tested but off (``AWARE_TOWARD_SLOT = False``). Per
axis c, with e_i = x_0 + o_i - x_i the follower's error to its slot (at t - tau, as (26)
sees it), u_i^c the consensus sum of (26), w_i = v_i - v_0 the follower's velocity
relative to the leader's (from positions at t - tau) and dt the period:

    (A1)  u_i^c <- sat(u_i^c, sqrt(2 rho_r a^c |e_i^c|))
          the relative velocity that consensus commands follows the braking curve of a
          double integrator with relative acceleration rho_r a: the finite-time law that
          stops at the slot instead of overshooting it;
    (A2)  v_i = v_0(t - tau) + u_i + F_rep(i)
          the leader's velocity, from its delayed positions, is fed forward; it replaces
          the attraction to the follower's own slot (the "combined force" reading of F_i,
          which was a feed-forward of the leader's attraction);
    (A3)  v_0^c <- sat(v_0^c, sqrt(2 rho_g a^c |g^c - x_0^c|))  when v_0^c heads for g^c
          the leader's command of (24) is limited by its braking distance to the goal g,
          so it settles there instead of circling it;
    (A4)  n_ik . v_i >= -c_brake(h_ik - m_o; rho_o a_ik)  for every obstacle k
          every agent's closing speed on an obstacle stays within the filter's braking
          curve (barriers.braking_speed), with rho_o times the filter's deceleration
          a_ik = braking_fraction sum_c a^c |n_ik^c| and a margin m_o on the clearance
          h_ik; the excess is removed along the normal n_ik, the tangent is kept;
    (A5)  v_i <- sat(v_i(t - dt) + sat(v_i - v_i(t - dt), a dt), v_max)
          the paper's own clamp (20)-(21), read physically, on the command: the planner
          asks for no more than the acceleration box gives;
    (A6)  a_0^c = a^c (1 - rho_r sigma^c)  in (A5) for the leader's axes that speed up, in
          the direction s^c = sgn(v_0^c - v_0^c(t - dt)) of its command v_0, with
              sigma^c = min(1, max_{i in G^c} max(|e_i^c|, (w_i^c)^2 / (2 rho_r a^c)) / e_ref),
              G^c = { followers i : s^c (u_i^c - w_i^c) > 0 }:
          only a follower whose consensus asks to gain on the leader along s^c (to catch
          up, or to brake a motion back towards its slot) needs acceleration beyond the
          leader's, and it needs it while its error or its relative stopping distance is
          above e_ref; for it the leader speeds up at most at (1 - rho_r) a, so that
          (A1)'s relative acceleration rho_r a is there on top of the fed-forward (A2).
          A follower that falls back leaves the leader the whole box, and the leader
          always brakes with the whole box (which (A3) and (A4) count on);
    (A7)  target <- g  as soon as the segment x_0 -> g meets none of section 5.4's spheres
          the leader drops a sub-goal once the goal is in sight (checked every
          ``AWARE_SIGHT_EVERY`` steps) instead of flying on to within
          ``subgoal_tolerance`` of a point on an inflated sphere;
    (A8)  F_att,0^c = sgn(q^c - x_0^c) min(v_max^c, sqrt(2 rho_g a^c |q^c - x_0^c|)),
              q^c = g^c  if the target T is g or (T^c - S^c)(g^c - T^c) >= 0, else T^c
          the leader's attraction in (24) is the speed of its braking curve, up to the
          velocity box on each axis, instead of (13)'s k_att min(d, d0) (at most
          k_att d0 = 4 m/s in norm, 2.6 m/s per axis along eleven_spheres' start-goal
          line, where the box gives 3 m/s per axis); S is the point the sub-goal T was built from. On an axis where
          the route S -> T -> g does not turn, the leader flies on towards the goal's
          coordinate instead of slowing for the sub-goal's; on an axis where it turns, it
          brakes to the sub-goal's coordinate. The sub-goal thus steers the axes it turns
          (below the sphere cluster of eleven_spheres: z), and (A7) releases it. A
          sub-goal on which the route turns on no axis steers only through the
          repulsion's n2 (which points at the target) until it is reached or released.
    (A9)  a cylinder or upright box that spans the flight band is a column: section 5.4's
          construction (22)-(23) runs in the horizontal plane on its footprint circle,
          E, F = C_xy +- r_c u_xy at the altitude of the chord's midpoint
          (planners/segmentation.py); the enclosing sphere of a tall obstacle puts E and F
          underground or far above, and the leader stops in front of it.
    (A10) f_0^c <- sat(f_0^c, kappa |F_att,0^c|)
          the formation feedback f_0 = sum_i a_i0 Delta x_i0 of (24) slows (or speeds) the
          leader by at most kappa of its attraction (A8) on each axis: followers held up
          behind obstacles no longer stop it (a generated city: 21 followers 2-5 m behind
          pulled back at 2.4 m/s against the 3 m/s attraction, and the leader crawled); it
          still waits for them at (1 - kappa) of its speed, and near the goal, where
          F_att,0 -> 0, the feedback vanishes with it, so the leader settles. kappa =
          0.6, and 0.3 among columns (with (A11)'s route): on eleven_spheres (24)'s
          feedback holds the leader back while the followers assemble (kappa 0.3:
          assembled at 3.10 s, 0.6: 2.62 s), in a forest it holds it back behind the
          trunks (kappa 0.6: 2 of the first 5 forest rows of the campaign unsettled);
    (A11) with segmentation on and a column of (A9) in the world, the leader's targets
          are the waypoints of a route (planners/segmentation.py ``plan_route``) instead
          of section 5.4's sub-goals: the cheapest path on a grid through the free space,
              cost(x -> y) = |y - x| (1 + w_r max(0, c_r - min(h(x), h(y))) / c_r),
          h the clearance (distance to the nearest obstacle surface minus R_S), over
          nodes with h > h_free, shortened to the farthest node in sight that keeps its
          clearance. The leader takes the next waypoint within ``subgoal_tolerance`` of
          its target, and every ``AWARE_ROUTE_EVERY`` steps the farthest waypoint it
          sees with clearance min(c_r / 2, h(x_0)); (A8) aims as with a sub-goal, the
          next waypoint in the place of g. In a forest the merged enclosing circles
          of (A9) contain the start or each other, (22)-(23) then give no sub-goal or
          one far off, and (A7) released the leader straight into the trees, where it
          stopped at a trunk (the repulsion balancing the attraction). Among spheres
          section 5.4 stays (its own case: on eleven_spheres the route, closer to the
          cluster, left the formation error after assembly at 0.125 m against 0.050 m
          and settled 0.5 s later), and so it does when the grid has no free path (and
          with ``AWARE_ROUTE = False``);
    (A12) v_i += |F_obs(i)| (d_i - (d_i . b_i) b_i) / |d_i - (d_i . b_i) b_i|,
              b_i = F_obs(i) / |F_obs(i)|,  d_i the route grid's direction of the
              shortest free path to the goal at x_i (length only), F_obs(i) the
              obstacles' part of F_rep(i) (the other agents' repulsion does not slide:
              in a crowded formation it would send agents sideways into each other)
          an agent that the repulsion holds back slides across it, as fast as it is
          pushed, the way round the obstacle: where the repulsion balances the command
          (a follower flat against a wall, a leader in front of a trunk) the APF has a
          local minimum; far from obstacles F_rep = 0 and nothing changes. The
          leader's slide enters (24) beside F_rep(0), before (A3); (A4) and (A5) bound
          the sum.
    (A13) (off by default) u_i^c <- 0  where u_i^c e_i^c < 0, unless a link (i, j) of i
              is stretched, ||x_i - x_j|| > R_C - m_s  (positions at t - tau)
          after (A1): the consensus never drives a follower away from its own slot on
          an axis while its links keep m_s of the communication range. (26) sums the
          follower's disagreement with its neighbours, so among followers held up
          behind buildings it pulls the ones that got through back towards the ones
          that did not (a generated city, campaign row 16: (26) asked -12.7 m/s along x
          of a follower 5.4 m behind its slot, (A1) made it -2.5 m/s, and the sign
          flipped about once a second); the leader, held by the filter's range rows to
          a follower that drew back, drew back with it (row 16: from 4 m short of the
          goal to 6 m). On, it settles 16 of the 26 rows of the sample against 14
          (README), but the followers that now press on to their slots split round
          buildings from the neighbours held up at a wall, and the filters meet range
          and obstacle rows that no velocity in the box keeps: audits fail on 6 rows
          against 2 (row 99 behind qp; 17, 33, 37, 96 behind qp-distributed), so it
          stays off until the filters' rows are jointly viable there.

The shares rho_r, rho_g, rho_o, kappa and the margins m_o, m_s are ``AWARE_*`` below; w_r, c_r
and h_free are segmentation's ``ROUTE_WEIGHT``, ``ROUTE_COMFORT`` and ``ROUTE_FREE``.
"""

from __future__ import annotations

import numpy as np

from safeform.barriers import braking_speed
from safeform.world.geometry import CYLINDER, MESH, SPHERE, ObstacleSet
from safeform.world.scenario import Scenario

from . import apf, consensus, kernels
from .base import Observation
from .perturbation import perturbation
from .segmentation import ROUTE_COMFORT, Route, Sphere, next_subgoal, plan_route, segmentation_obstacles


#: (A7): every this many steps the leader looks for a free segment to the goal.
AWARE_SIGHT_EVERY = 100
#: rho_r of (A1): share of a_max the consensus' relative motion brakes with.
AWARE_RELATIVE_SHARE = 0.6
#: e_ref of (A6), m: from this error (or relative stopping distance) of a follower that must gain on
#: the leader, the leader leaves it rho_r of a_max.
AWARE_ASSEMBLED_ERROR = 0.05
#: rho_g of (A3) and (A8): share of a_max the leader brakes for the goal (and a turning sub-goal) with.
AWARE_GOAL_SHARE = 0.9
#: rho_o of (A4): share of the filter's obstacle deceleration the planner brakes with.
AWARE_OBSTACLE_SHARE = 1.0
#: m_o of (A4), m: clearance kept back from the filter's braking curve.
AWARE_OBSTACLE_MARGIN = 0.02
#: (A11): the limit-aware leader flies a route (False: section 5.4's sub-goals with (A7), (A9)).
AWARE_ROUTE = True
#: (A12): agents held back by the obstacles' repulsion slide across it along the route grid's way round.
AWARE_SLIDE = True
#: (A11): every this many steps the leader looks for the farthest waypoint of its route in sight.
AWARE_ROUTE_EVERY = 20
#: (A13), off: the consensus of (26) moves a follower only towards its own slot, axis by axis (on, it
#: settled 16 of the 26 sample rows against 14 but failed 6 audits against 2; README).
AWARE_TOWARD_SLOT = False
#: m_s of (A13), m: a link longer than R_C - m_s is stretched, and its follower's consensus stays two-sided.
AWARE_STRETCH_MARGIN = 1.5
#: kappa of (A10): the leader's formation feedback is at most this share of its attraction (A8), per axis.
AWARE_FEEDBACK_SHARE = 0.6
#: kappa of (A10) among columns (with (A11)'s route), where followers are held up behind trunks and walls.
AWARE_FEEDBACK_SHARE_COLUMNS = 0.3


class PaperPlanner:
    """Protocol (24) for the leader, protocol (2)/(3)/(4)/(5)/(26) for the followers.

    After a run, ``subgoals`` lists ``(t, point)`` for every target the leader was given.
    """

    name = "paper"
    #: the leader's command carries the seeded perturbation (19)
    perturbs_leader = True

    def __init__(self) -> None:
        self._target = np.zeros(3)
        self.subgoals: list[tuple[float, np.ndarray]] = []

    def reset(self, scenario: Scenario, rng: np.random.Generator) -> None:
        """Read the scenario's parameters and compute the first sub-goal."""
        sc = scenario
        self.sc = sc
        self.prm = sc.planner
        self.rng = rng
        self.A = sc.adjacency
        self.offsets = sc.offsets
        self.leader = sc.leader
        self.followers = np.array([i for i in range(sc.n) if i != sc.leader], dtype=int)
        self.goal = np.asarray(sc.goal, dtype=float)
        self.R_S = sc.limits.R_S
        self.obstacles = ObstacleSet.from_scenario(sc)
        self.improved = self.prm.apf == "improved"
        self.aware = bool(getattr(self.prm, "limit_aware", False))
        self.spheres: list[Sphere] = []
        if self.prm.segmentation and len(self.obstacles):
            # (A9): limit-aware, obstacles that span the flight band are columns
            z = np.concatenate([np.asarray(sc.p0, float)[:, 2], np.asarray(sc.goal, float)[None, 2]])
            self.spheres = segmentation_obstacles(self.obstacles, self.R_S, self.prm.subgoal_clearance,
                                                  (float(z.min()), float(z.max())) if self.aware else None)
        self.dt = sc.simulation.dt
        self.a_max = np.asarray(sc.limits.a_max, dtype=float)
        self.v_max = np.asarray(sc.limits.v_max, dtype=float)
        self.braking_fraction = sc.filter.braking_fraction
        self._delayed_prev: np.ndarray | None = None
        self._target = self.goal
        self._used: set[int] = set()
        self.subgoals: list[tuple[float, np.ndarray]] = []
        self._next = self.goal
        self._route: Route | None = None
        if self.aware and AWARE_ROUTE and any(sp.column for sp in self.spheres):
            # (A11): among columns the leader flies a route through the free space instead of
            # section 5.4's sub-goals
            zs = np.concatenate([np.asarray(sc.p0, float)[:, 2], self.goal[None, 2]])
            self._route = plan_route(self.obstacles, self.R_S, sc.p0[sc.leader], self.goal,
                                     (float(zs.min()), float(zs.max())))
        if self._route is not None:
            self._waypoint = 0
            self._advance(0.0, 1)
        else:
            self._replan(0.0, sc.p0[sc.leader])
        # Surface radii for the repulsion table: obstacles grown by R_S; (if the QUAVs
        # repel each other) every other agent has radius 2 R_S, found through the
        # kernel's cell list (kernels.sphere_repulsion_cells, its pairs kept between steps in
        # a Verlet list by kernels.RepulsionCells), never itself.
        self._repel_cells = kernels.RepulsionCells()
        # (A4)'s table is compiled (kernels.braking_table) unless a mesh needs NumPy's query
        self._kind = self.obstacles.kind.astype(np.int64)
        self._compiled_shapes = bool(len(self.obstacles)) and not bool(np.any(self.obstacles.kind == MESH))
        self._obs_centers = self.obstacles.centers
        R = np.broadcast_to(self.obstacles.radii + self.R_S, (sc.n, len(self.obstacles)))
        # Boxes, cylinders and meshes are measured to their exact surface (_exact_repulsion),
        # so the sphere kernel leaves their columns out.
        R = np.array(R, dtype=float)
        R[:, self.obstacles.non_spheres] = -np.inf
        self._sphere_radii = np.ascontiguousarray(R)
        # lower bounds of the non-spheres' d_obs (kernels.bounding_pairs): a vertical
        # cylinder by its distance to the axis, the other shapes by their bounding sphere
        ns = self.obstacles.non_spheres
        vertical = np.array([self.obstacles.shapes[k].kind == CYLINDER for k in ns], dtype=bool)
        axis = np.array([self.obstacles.shapes[k].center for k in ns], dtype=float).reshape(-1, 3)
        radius = np.array([self.obstacles.shapes[k].half[0] for k in ns], dtype=float)
        self._shape_bounds = (np.where(vertical[:, None], axis, self._obs_centers[ns]),
                              np.where(vertical, radius, self.obstacles.radii[ns]) + self.R_S, vertical)
        ii, jj = np.nonzero(self.A)
        ei, ej = ii.astype(np.int64), jj.astype(np.int64)
        self._links = (ei, ej, kernels.reverse_links(ei, ej, sc.n), np.ascontiguousarray(self.A[ii, jj], dtype=float))
        # The kernels are pure: one call here compiles them (or loads numba's cache) before
        # the loop, so the first control step is not timed with the JIT.
        p0 = np.ascontiguousarray(sc.p0, dtype=float)
        self._consensus(Observation(k=0, t=0.0, p=p0, p_delayed=p0, v=np.zeros_like(p0)))
        self._repulsion(p0, self._target + self.offsets)
        kernels.attraction(p0, self._target + self.offsets, self.prm.k_att, self.prm.d0, self.improved)
        if self.aware:
            self._obstacle_braking(p0, np.zeros_like(p0))
            self._slide(p0, np.zeros_like(p0))

    @property
    def target(self) -> np.ndarray:
        """The leader's current target, (3,), m (a copy)."""
        return self._target.copy()

    def _replan(self, t: float, start: np.ndarray) -> None:
        self._segment_start = np.array(start, dtype=float)
        if self.spheres:
            # Each sphere yields at most one sub-goal: from a sub-goal E on a sphere the
            # segment to G enters that same sphere again, and step (6) taken literally
            # would creep around it forever.
            free = [sp for k, sp in enumerate(self.spheres) if k not in self._used]
            index = [k for k in range(len(self.spheres)) if k not in self._used]
            target, hit = next_subgoal(start, self.goal, free)
            if hit is not None:
                self._used.add(index[hit])
                self._target = target
            else:
                self._target = self.goal
        else:
            self._target = self.goal
        self.subgoals.append((t, self._target.copy()))

    def _advance(self, t: float, k: int) -> None:
        """(A11): make waypoint k of the route the leader's target."""
        assert self._route is not None
        W = self._route.waypoints
        k = min(k, len(W) - 1)
        if k == self._waypoint:
            return
        self._waypoint = k
        self._segment_start = W[k - 1].copy()
        self._target = self.goal if k == len(W) - 1 else W[k].copy()
        self._next = self.goal if k >= len(W) - 2 else W[k + 1].copy()
        self.subgoals.append((t, self._target.copy()))

    def _follow_route(self, obs: Observation) -> None:
        """(A11): the next waypoint once the leader is within ``subgoal_tolerance`` of its
        target; every ``AWARE_ROUTE_EVERY`` steps the farthest waypoint in sight."""
        assert self._route is not None
        W, k, p = self._route.waypoints, self._waypoint, obs.p[self.leader]
        if k == len(W) - 1:
            return
        if np.sum((p - W[k]) ** 2) <= self.prm.subgoal_tolerance**2:
            self._advance(obs.t, k + 1)
        elif obs.k % AWARE_ROUTE_EVERY == 0:
            need = min(0.5 * ROUTE_COMFORT, float(self._route.clearance_at(p)[0]))
            for j in range(len(W) - 1, k, -1):
                if self._route.clear(p, W[j], need):
                    self._advance(obs.t, j)
                    break

    def _consensus(self, obs: Observation) -> np.ndarray:
        """The followers' protocol (planners.consensus), summed over the links only."""
        prm = self.prm
        X = obs.p if prm.protocol == 3 else obs.p_delayed
        # (sig coefficient, linear coefficient, adaptive weight) of each protocol
        sig_coef, lin_coef, adaptive = {
            2: (0.0, 1.0, False), 3: (1.0, 0.0, False), 4: (1.0, 0.0, False), 5: (1.0, prm.beta, False),
        }.get(prm.protocol, (1.0, prm.gamma, True))
        ei, ej, rev, a = self._links
        return kernels.consensus_paired(X - self.offsets, ei, ej, rev, a, prm.alpha, sig_coef, lin_coef, adaptive)

    def _repulsion(self, p: np.ndarray, goals: np.ndarray, agents: bool = True,
                   exact: np.ndarray | None = None) -> np.ndarray:
        """APF repulsion on every agent from the obstacles and (if enabled) the other QUAVs.

        The other QUAVs are spheres of radius R_S, so their inflated radius is 2 R_S;
        sphere obstacles and agents go through one compiled table (planners.kernels),
        other shapes through their exact surface distance (``exact``: that part, (n, 3),
        already computed for these p and goals by :meth:`_exact_repulsion`).
        """
        # r_agent = -inf: no agent column (d_obs = +inf), as with repel_agents off
        r_agent = 2 * self.R_S if self.prm.repel_agents and agents else -np.inf
        F = self._repel_cells(p, goals, self._obs_centers, self._sphere_radii, r_agent, self.prm.k_rep,
                              self.prm.d_max, self.improved, apf.D_OBS_FLOOR)
        if len(self.obstacles.non_spheres):
            F += self._exact_repulsion(p, goals) if exact is None else exact
        return F

    def _exact_repulsion(self, p: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Repulsion from boxes, cylinders and meshes, d_obs measured to their exact surface
        inflated by R_S, along its outward normal at the nearest point.

        A lower bound of d_obs (a vertical cylinder's distance to its axis, another shape's
        bounding sphere; kernels.bounding_pairs) decides which entries need the exact
        query: only those within d_max; the others are +inf (no repulsion), and so are
        the rows of agents without any such entry.
        """
        ns = self.obstacles.non_spheres
        ii, jj = kernels.bounding_pairs(p, *self._shape_bounds, self.prm.d_max)
        F = np.zeros_like(p)
        if not len(ii):
            return F  # every entry +inf: no repulsion
        if self._compiled_shapes:  # the same table, compiled (kernels.exact_table)
            o = self.obstacles
            near, d_obs, n1 = kernels.exact_table(np.ascontiguousarray(p, dtype=float), ii, jj, ns, self._kind,
                                                  o._origin, o._rot, o._half, self.R_S)
            F[near] = apf.repulsion_force(p[near], goals[near], d_obs, n1, self.prm.k_rep, self.prm.d_max,
                                          self.improved)
            return F
        # only the agents with an entry: the others' rows of the table are all +inf
        near, row = np.unique(ii, return_inverse=True)
        d_obs = np.full((len(near), len(ns)), np.inf)
        n1 = np.zeros((len(near), len(ns), 3))
        sd, normal, _ = self.obstacles.surface_distance(p[ii], ns[jj])
        d_obs[row, jj] = sd - self.R_S
        n1[row, jj] = normal
        F[near] = apf.repulsion_force(p[near], goals[near], d_obs, n1, self.prm.k_rep, self.prm.d_max, self.improved)
        return F

    def step(self, obs: Observation) -> np.ndarray:
        """Nominal velocities (n, 3) at this step."""
        prm = self.prm
        L = self.leader
        p_lead = obs.p[L]
        if self._route is not None:
            self._follow_route(obs)
        elif self.spheres and self._target is not self.goal:
            dl = p_lead - self._target
            if dl @ dl <= prm.subgoal_tolerance**2:
                self._replan(obs.t, p_lead)
            elif self.aware and obs.k % AWARE_SIGHT_EVERY == 0 and next_subgoal(p_lead, self.goal, self.spheres)[1] is None:
                self._target = self.goal  # (A7): the goal is in sight
                self.subgoals.append((obs.t, self.goal.copy()))
        u = self._consensus(obs)
        goals = self._target + self.offsets
        if self.aware:
            # the exact shapes' part once for both of (A12)'s repulsions (with and without the agents)
            exact = self._exact_repulsion(obs.p, goals) if len(self.obstacles.non_spheres) else None
            return self._limit_aware(obs, u, self._repulsion(obs.p, goals, exact=exact), exact)
        F_att = kernels.attraction(obs.p, goals, prm.k_att, prm.d0, self.improved)  # apf's (13) or traditional
        F = self._repulsion(obs.p, goals)
        F_lead = F_att[L] + F[L]
        if prm.follower_attraction:
            F += F_att
        u += F
        u0 = consensus.leader_feedback(obs.p_delayed, self.offsets, self.A, L) + F_lead
        dg = p_lead - self.goal
        if dg @ dg > self.sc.simulation.goal_tolerance**2:
            u0 = u0 + perturbation(u0, prm.v_min, prm.lambda_, self.rng)
        u[L] = u0
        return u

    def _leader_attraction(self, p_lead: np.ndarray) -> np.ndarray:
        """(A8): the leader's attraction, (3,) m/s: per axis the braking curve to the aim q of
        the module docstring, at most v_max (the paper's (13) is at most k_att d0 in norm)."""
        T, g = self._target, self._next
        q = T if T is self.goal else np.where((T - self._segment_start) * (g - T) >= 0.0, g, T)
        r = q - p_lead
        return np.sign(r) * np.minimum(self.v_max, np.sqrt(2.0 * AWARE_GOAL_SHARE * self.a_max * np.abs(r)))

    def _limit_aware(self, obs: Observation, u: np.ndarray, F_rep: np.ndarray,
                     exact: np.ndarray | None = None) -> np.ndarray:
        """(A1)-(A8) of the module docstring on the paper's terms: u the consensus of (26)
        (n, 3), F_rep the repulsion (n, 3); m/s. ``exact``: the exact shapes' part of F_rep
        (:meth:`_repulsion`), or None to compute it again."""
        command, step = self._aware_command(obs, u, F_rep, exact)
        # (A5) the clamp (20)-(21), with (A6)'s step for the leader
        return np.clip(obs.v + np.clip(command - obs.v, -step, step), -self.v_max, self.v_max)

    def _aware_command(self, obs: Observation, u: np.ndarray, F_rep: np.ndarray,
                       exact: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The command of (A1)-(A4) and (A8) before the clamp (A5), (n, 3) m/s, and the clamp's
        largest velocity change per step with (A6) on the leader, (n, 3) m/s; ``exact`` as
        in :meth:`_limit_aware`."""
        prm, L, dt = self.prm, self.leader, self.dt
        pd = obs.p_delayed
        # (A1) the braking curve on the consensus' relative velocity
        e = pd[L] + self.offsets - pd
        cap = np.sqrt(2.0 * AWARE_RELATIVE_SHARE * self.a_max * np.abs(e))
        u = np.clip(u, -cap, cap)
        if AWARE_TOWARD_SLOT:
            # (A13) no axis of the consensus drives a follower away from its own slot,
            # unless one of its links is stretched (then it keeps the range)
            ei, ej = self._links[0], self._links[1]
            d = np.linalg.norm(pd[ei] - pd[ej], axis=1)
            stretched = np.zeros(self.sc.n, dtype=bool)
            np.logical_or.at(stretched, ei, d > self.sc.limits.R_C - AWARE_STRETCH_MARGIN)
            u = np.where((u * e < 0.0) & ~stretched[:, None], 0.0, u)
        # (A2) the leader's delayed velocity fed forward: x_0(t - tau) - x_0(t - tau - dt) = dt v_0
        prev = self._delayed_prev
        vd = np.zeros_like(pd) if prev is None else (pd - prev) / dt
        self._delayed_prev = pd.copy()
        v0 = vd[L]
        u_rel = u
        # (A12) the slide across the obstacles' repulsion (not the other agents')
        slide = np.zeros_like(pd) if self._route is None or not AWARE_SLIDE else self._slide(
            obs.p, self._repulsion(obs.p, self._target + self.offsets, agents=False, exact=exact))
        u = u + v0 + F_rep + slide
        # the leader: (24) with the perturbation (19), then (A3)
        p_lead = obs.p[L]
        # (A10) the formation feedback of (24), at most kappa |F_att,0| per axis
        att = self._leader_attraction(p_lead)
        cap_f = (AWARE_FEEDBACK_SHARE if self._route is None else AWARE_FEEDBACK_SHARE_COLUMNS) * np.abs(att)
        fb = np.clip(consensus.leader_feedback(pd, self.offsets, self.A, L), -cap_f, cap_f)
        u0 = fb + att + F_rep[L] + slide[L]
        dg = self.goal - p_lead
        if dg @ dg > self.sc.simulation.goal_tolerance**2:
            u0 = u0 + perturbation(u0, prm.v_min, prm.lambda_, self.rng)
        cap_g = np.sqrt(2.0 * AWARE_GOAL_SHARE * self.a_max * np.abs(dg))
        u0 = np.where(u0 * dg > 0, np.clip(u0, -cap_g, cap_g), u0)
        u[L] = u0
        # (A4) obstacle braking
        u = self._obstacle_braking(obs.p, u)
        # (A6) the leader's share of the box, on the axes it speeds up on
        step = np.repeat(self.a_max[None] * dt, self.sc.n, axis=0)
        speeding_up = np.abs(u[L]) > np.abs(obs.v[L])
        w = vd - v0  # the followers' velocities relative to the leader's, at t - tau
        gains = np.sign(u[L] - obs.v[L])[None] * (u_rel - w) > 0.0  # G^c of (A6)
        gains[L] = False
        need = np.maximum(np.abs(e), w * w / (2.0 * AWARE_RELATIVE_SHARE * self.a_max))
        sigma = np.minimum(1.0, np.where(gains, need, 0.0).max(axis=0) / AWARE_ASSEMBLED_ERROR)
        step[L] = np.where(speeding_up, step[L] * (1.0 - AWARE_RELATIVE_SHARE * sigma), step[L])
        return u, step

    def _slide(self, p: np.ndarray, F_rep: np.ndarray) -> np.ndarray:
        """(A12): |F_rep| along the route's direction to the goal, with its component along
        F_rep removed, (n, 3) m/s; zero without a route. ``F_rep`` (n, 3): the repulsion
        of the obstacles alone."""
        if self._route is None:
            return np.zeros_like(p)
        r = self._route
        if r.towards is not None:  # compiled (kernels.slide), the doubles of _slide_reference
            return kernels.slide(np.ascontiguousarray(p, dtype=float), np.ascontiguousarray(F_rep, dtype=float),
                                 r.origin, float(r.step), r.towards)
        return self._slide_reference(p, F_rep)

    def _slide_reference(self, p: np.ndarray, F_rep: np.ndarray) -> np.ndarray:
        """(A12) in NumPy, the definition :meth:`_slide` computes (tests compare them)."""
        assert self._route is not None
        m = np.linalg.norm(F_rep, axis=1, keepdims=True)
        b = F_rep / np.maximum(m, 1e-12)
        d = self._route.direction(p)
        s = d - np.einsum("pc,pc->p", d, b)[:, None] * b
        ns = np.linalg.norm(s, axis=1, keepdims=True)
        return np.where(ns > 1e-6, m * s / np.maximum(ns, 1e-12), 0.0)

    def _braking_table(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(A4)'s clearances h (n, K), outward normals (n, K, 3) and reach, m: the exact
        surface of the non-spheres within reach, the bounding sphere elsewhere (compiled,
        kernels.braking_table, without meshes; :meth:`_braking_table_reference` with them)."""
        reach = float(np.sum(self.v_max**2 / (2 * AWARE_OBSTACLE_SHARE * self.braking_fraction * self.a_max.min())))
        if self._compiled_shapes:
            o = self.obstacles
            h, nrm = kernels.braking_table(np.ascontiguousarray(p, dtype=float), self._obs_centers,
                                           o.radii + self.R_S, self._kind != SPHERE, self._kind, o._origin, o._rot,
                                           o._half, self.R_S, reach)
            return h, nrm, reach
        return self._braking_table_reference(p)

    def _braking_table_reference(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """:meth:`_braking_table` in NumPy (any shape, meshes too)."""
        diff = p[:, None, :] - self._obs_centers[None]
        dist = np.sqrt(np.einsum("pkc,pkc->pk", diff, diff))
        h = dist - (self.obstacles.radii + self.R_S)[None]  # exact for spheres, a lower bound otherwise
        nrm = diff / np.maximum(dist, 1e-12)[..., None]
        ns = self.obstacles.non_spheres
        reach = float(np.sum(self.v_max**2 / (2 * AWARE_OBSTACLE_SHARE * self.braking_fraction * self.a_max.min())))
        if len(ns):
            ii, jj = np.nonzero(h[:, ns] <= reach)
            if len(ii):
                sd, normal, _ = self.obstacles.surface_distance(p[ii], ns[jj])
                h[ii, ns[jj]] = sd - self.R_S
                nrm[ii, ns[jj]] = normal
        return h, nrm, reach

    def _obstacle_braking(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(A4): remove from each v_i (n, 3) the closing speed on every obstacle beyond the
        braking curve, along the obstacle's outward normal; nearest obstacles first.

        The loop over obstacles runs compiled (kernels.obstacle_braking), bit for bit
        :meth:`_obstacle_braking_reference`: only the rows |n_ik| . a_max are NumPy's
        (one matmul per obstacle, as the reference computes them, stacked)."""
        K = len(self.obstacles)
        if not K:
            return v
        h, nrm, reach = self._braking_table(p)
        order = np.argsort(h.min(axis=0))
        near = (h <= reach).any(axis=0)[order]
        stop = int(np.argmin(near)) if not near.all() else K  # the reference's break
        order = order[:stop]
        scale = np.matmul(np.ascontiguousarray(np.abs(nrm[:, order]).transpose(1, 0, 2)), self.a_max)
        full = np.zeros((K, len(p)))
        full[order] = scale
        return kernels.obstacle_braking(np.array(v, dtype=float), h, nrm, full, order.astype(np.int64), reach,
                                        AWARE_OBSTACLE_SHARE * self.braking_fraction, AWARE_OBSTACLE_MARGIN, self.dt)

    def _obstacle_braking_reference(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(A4) in NumPy, the definition :meth:`_obstacle_braking` computes (tests compare them)."""
        K = len(self.obstacles)
        if not K:
            return v
        v = v.copy()
        h, nrm, reach = self._braking_table_reference(p)
        for k in np.argsort(h.min(axis=0)):
            near = h[:, k] <= reach
            if not near.any():
                break
            n = nrm[:, k]
            a = AWARE_OBSTACLE_SHARE * self.braking_fraction * (np.abs(n) @ self.a_max)
            c = braking_speed(h[:, k] - AWARE_OBSTACLE_MARGIN, a, self.dt)
            closing = -np.einsum("pc,pc->p", v, n)
            excess = np.where(near, np.maximum(closing - c, 0.0), 0.0)
            v += excess[:, None] * n
        return v
