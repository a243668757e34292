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
"""

from __future__ import annotations

import numpy as np

from safeform.world.geometry import ObstacleSet
from safeform.world.scenario import Scenario

from . import apf, consensus, kernels
from .base import Observation
from .perturbation import perturbation
from .segmentation import Sphere, merge_overlapping, next_subgoal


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
        self.spheres: list[Sphere] = []
        if self.prm.segmentation and len(self.obstacles):
            self.spheres = merge_overlapping(
                self.obstacles.centers, self.obstacles.radii + self.R_S + self.prm.subgoal_clearance
            )
        self._target = self.goal
        self._used: set[int] = set()
        self.subgoals: list[tuple[float, np.ndarray]] = []
        self._replan(0.0, sc.p0[sc.leader])
        # Surface radii for the repulsion table: obstacles grown by R_S, then (if the
        # QUAVs repel each other) one column per agent with radius 2 R_S, and -inf on the
        # agent's own column (d_obs = +inf) so that it never repels itself.
        self._obs_centers = self.obstacles.centers
        R = np.broadcast_to(self.obstacles.radii + self.R_S, (sc.n, len(self.obstacles)))
        if self.prm.repel_agents:
            own = np.where(np.eye(sc.n, dtype=bool), -np.inf, 2 * self.R_S)
            R = np.concatenate([R, own], axis=1)
        # Boxes, cylinders and meshes are measured to their exact surface (_exact_repulsion),
        # so the sphere kernel leaves their columns out.
        R = np.array(R, dtype=float)
        R[:, self.obstacles.non_spheres] = -np.inf
        self._sphere_radii = np.ascontiguousarray(R)
        ii, jj = np.nonzero(self.A)
        self._links = (ii.astype(np.int64), jj.astype(np.int64), np.ascontiguousarray(self.A[ii, jj], dtype=float))
        # The kernels are pure: one call here compiles them (or loads numba's cache) before
        # the loop, so the first control step is not timed with the JIT.
        p0 = np.ascontiguousarray(sc.p0, dtype=float)
        self._consensus(Observation(k=0, t=0.0, p=p0, p_delayed=p0, v=np.zeros_like(p0)))
        self._repulsion(p0, self._target + self.offsets)
        kernels.attraction(p0, self._target + self.offsets, self.prm.k_att, self.prm.d0, self.improved)

    @property
    def target(self) -> np.ndarray:
        """The leader's current target, (3,), m (a copy)."""
        return self._target.copy()

    def _replan(self, t: float, start: np.ndarray) -> None:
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

    def _consensus(self, obs: Observation) -> np.ndarray:
        """The followers' protocol (planners.consensus), summed over the links only."""
        prm = self.prm
        X = obs.p if prm.protocol == 3 else obs.p_delayed
        # (sig coefficient, linear coefficient, adaptive weight) of each protocol
        sig_coef, lin_coef, adaptive = {
            2: (0.0, 1.0, False), 3: (1.0, 0.0, False), 4: (1.0, 0.0, False), 5: (1.0, prm.beta, False),
        }.get(prm.protocol, (1.0, prm.gamma, True))
        ei, ej, a = self._links
        return kernels.consensus(X - self.offsets, ei, ej, a, prm.alpha, sig_coef, lin_coef, adaptive)

    def _repulsion(self, p: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """APF repulsion on every agent from the obstacles and (if enabled) the other QUAVs.

        The other QUAVs are spheres of radius R_S, so their inflated radius is 2 R_S;
        sphere obstacles and agents go through one compiled table (planners.kernels),
        other shapes through their exact surface distance.
        """
        C = np.concatenate([self._obs_centers, p]) if self.prm.repel_agents else self._obs_centers
        F = kernels.sphere_repulsion(p, goals, C, self._sphere_radii, self.prm.k_rep, self.prm.d_max, self.improved,
                                     apf.D_OBS_FLOOR)
        if len(self.obstacles.non_spheres):
            F += self._exact_repulsion(p, goals)
        return F

    def _exact_repulsion(self, p: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Repulsion from boxes, cylinders and meshes, d_obs measured to their exact surface
        inflated by R_S, along its outward normal at the nearest point.

        The bounding sphere gives a lower bound of d_obs, so only entries where it is
        within d_max need the exact query; the others are +inf (no repulsion).
        """
        ns = self.obstacles.non_spheres
        diff = p[:, None, :] - self._obs_centers[ns][None]
        lower = np.sqrt(np.einsum("pkc,pkc->pk", diff, diff)) - (self.obstacles.radii[ns] + self.R_S)
        d_obs = np.full(lower.shape, np.inf)
        n1 = np.zeros((*lower.shape, 3))
        ii, jj = np.nonzero(lower <= self.prm.d_max)
        if len(ii):
            sd, normal, _ = self.obstacles.surface_distance(p[ii], ns[jj])
            d_obs[ii, jj] = sd - self.R_S
            n1[ii, jj] = normal
        return apf.repulsion_force(p, goals, d_obs, n1, self.prm.k_rep, self.prm.d_max, self.improved)

    def step(self, obs: Observation) -> np.ndarray:
        """Nominal velocities (n, 3) at this step."""
        prm = self.prm
        L = self.leader
        p_lead = obs.p[L]
        if self.spheres and self._target is not self.goal:
            dl = p_lead - self._target
            if dl @ dl <= prm.subgoal_tolerance**2:
                self._replan(obs.t, p_lead)
        u = self._consensus(obs)
        goals = self._target + self.offsets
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
