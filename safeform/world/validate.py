"""The semantic checks a run relies on: what the schema cannot see.

:func:`check_semantics` rejects scenarios that are well-formed but impossible: a
disconnected topology, a delay past the stability bound of the protocol that flies
(:func:`delay_bound`), an agent that starts inside an obstacle, a formation that does not
fit inside the communication range. :func:`delay_warning` is the one-line warning that
``safeform validate`` and ``plan`` print from 0.8 x the bound (or past it, when
``planner.check_delay_bound: false``).
It needs the exact shapes (:mod:`safeform.world.geometry`), so it sits between the
geometry and the scenario schema, which calls it on every validated scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
import os
from typing import TYPE_CHECKING

import numpy as np

from safeform.errors import ScenarioError
from safeform.world.geometry import ObstacleSet

if TYPE_CHECKING:
    from safeform.world.scenario import Scenario


#: The largest slope of w(D) D in protocol (26), w(D) = 2 - exp(-D^2): d/dD [w D] =
#: 2 - (1 - 2 D^2) exp(-D^2), largest at D^2 = 3/2.
W_SLOPE_MAX = 2.0 + 2.0 * math.exp(-1.5)
#: From this share of the delay bound on, validate and plan warn.
DELAY_WARN_FRACTION = 0.8


@dataclass(frozen=True)
class DelayBound:
    """The delay bound of the protocol that flies, in closed form.

    Attributes:
        value: the bound on tau, s (inf without links).
        formula: how it is written, e.g. ``pi/(2 lambda_max(gamma W L))``.
        protocol: whose bound it is, e.g. ``protocol (26)'s linear part``.
        detail: the numbers that enter it (gains, eigenvalue), for messages.
        practical: True when a sig^alpha term makes the bound one of practical stability
            only (the errors settle into a bounded oscillation, not to zero).
    """

    value: float
    formula: str
    protocol: str
    detail: str
    practical: bool

    def describe(self) -> str:
        """'pi/(2 lambda_max(gamma W L)) = 0.0401 s of protocol (26)'s linear part (...)'."""
        return f"{self.formula} = {self.value:.4g} s of {self.protocol} ({self.detail})"


def _lambda_max_closed_loop(sc: Scenario, follower_gain: float) -> float:
    """Largest eigenvalue of G L: L the graph Laplacian (n, n), G = diag(g), g = follower_gain
    on the followers' rows and 1 on the leader's (the unit-gain formation feedback of (24)).

    G L is similar to the symmetric G^(1/2) L G^(1/2), so its eigenvalues are real, >= 0.
    """
    g = np.full(sc.n, float(follower_gain))
    g[sc.leader] = 1.0
    r = np.sqrt(g)
    return float(np.linalg.eigvalsh(r[:, None] * sc.laplacian * r[None, :])[-1])


def delay_bound(sc: Scenario) -> DelayBound:
    """The delay bound of the consensus protocol ``sc`` flies (cheap: one eigenvalue).

    The linear part of each delayed protocol is x' = -M x(t - tau) per axis, with
    M = G L (:func:`_lambda_max_closed_loop`); each mode y' = -lambda y(t - tau) is stable
    iff lambda tau < pi/2, so tau < pi/(2 lambda_max(M)).

    * (26): the linear part is gamma w_ij (e_j - e_i) on every link, w = 2 - exp(-D^2) in
      [1, 2). Its slope in D ranges over [gamma, W gamma], W = 2 + 2 exp(-3/2) = 2.45
      (:data:`W_SLOPE_MAX`): tau < pi/(2 lambda_max(gamma W L)), with the followers' rows
      scaled by gamma W. At the formation (w = 1) the local bound is W times larger, but
      from errors near |D| = 1.2 m the loop is only as stable as the steepest slope
      (eleven_spheres without a filter: stable at 0.9 x this bound from every start
      tried; at 1.1 x a 1 m start swings into a 9 m oscillation). The sig^alpha term has
      unbounded slope at 0: it gives only practical stability (a residual oscillation
      that grows with tau, ~0.04 m at 0.9 x), not convergence to zero.
    * (5): the linear part is beta (e_j - e_i): tau < pi/(2 lambda_max(beta L)), practical
      for the same reason.
    * (2), (3), (4), and the MPC planner: the paper's condition of protocol (2),
      tau < pi/(2 lambda_n) (lambda_n: the Laplacian's largest eigenvalue). It is (2)'s
      own bound; (3) acts on present states and (4) has no linear part, for which the
      paper gives no other condition.
    """
    prm = sc.planner
    if prm.kind == "paper" and prm.protocol == 26:
        lam = _lambda_max_closed_loop(sc, prm.gamma * W_SLOPE_MAX)
        return DelayBound(math.pi / (2 * lam) if lam > 0 else math.inf, "pi/(2 lambda_max(gamma W L))",
                          "protocol (26)'s linear part",
                          f"gamma = {prm.gamma:g}, W = {W_SLOPE_MAX:.3f} the steepest slope of the weight's w(D) D, "
                          f"lambda_max = {lam:.4g}; the sig^alpha term gives only practical stability", True)
    if prm.kind == "paper" and prm.protocol == 5:
        lam = _lambda_max_closed_loop(sc, prm.beta)
        return DelayBound(math.pi / (2 * lam) if lam > 0 else math.inf, "pi/(2 lambda_max(beta L))",
                          "protocol (5)'s linear part",
                          f"beta = {prm.beta:g}, lambda_max = {lam:.4g}; the sig^alpha term gives only practical stability",
                          True)
    return DelayBound(sc.tau_bound, "pi/(2 lambda_n)", "protocol (2)", f"lambda_n = {sc.lambda_n:.4g}", False)


def delay_warning(sc: Scenario) -> str | None:
    """One line when tau is at least 0.8 x the delay bound (or past it with the check off),
    else None. Not an error: :func:`check_semantics` refuses tau >= the bound itself."""
    b = delay_bound(sc)
    tau = sc.planner.tau
    if not math.isfinite(b.value) or tau < DELAY_WARN_FRACTION * b.value:
        return None
    if tau >= b.value:
        return (f"warning: planner.tau: tau = {tau:g} s is past the delay bound {b.describe()} "
                "(planner.check_delay_bound: false): the formation may not converge")
    return (f"warning: planner.tau: tau = {tau:g} s is {tau / b.value:.2f} x the delay bound {b.describe()}; "
            "close to it the formation converges slowly, if at all")


def check_semantics(sc: Scenario, resources: bool = True) -> None:
    """Reject scenarios that are well-formed but cannot be flown as described.

    ``resources``: also refuse a flight whose record would not fit in the memory available
    now (:func:`check_record_memory`); off when judging a run that was already flown.

    Raises:
        ScenarioError: naming the field at fault and what to change.
    """
    seen_names: dict[str, int] = {}
    for i, a in enumerate(sc.agents):
        if a.name in seen_names:
            raise ScenarioError(f"agents[{i}].name", f"{a.name!r} is already the name of agents[{seen_names[a.name]}]; names must be unique")
        seen_names[a.name] = i
    leaders = [i for i, a in enumerate(sc.agents) if a.role == "leader"]
    if len(leaders) != 1:
        raise ScenarioError("agents", f"exactly one agent must have role 'leader' (found {len(leaders)})")
    li = leaders[0]
    if any(abs(c) > 0 for c in sc.agents[li].offset):
        raise ScenarioError(f"agents[{li}].offset", "the leader's offset must be [0, 0, 0]: offsets are relative to the leader")

    names = sc.names
    seen_edges: set[frozenset[str]] = set()
    for k, (u, v) in enumerate(sc.topology.edges):
        for w in (u, v):
            if w not in names:
                raise ScenarioError(f"topology.edges[{k}]", f"unknown agent {w!r}; agents are {names}")
        if u == v:
            raise ScenarioError(f"topology.edges[{k}]", f"self-loop on {u!r}; a link joins two different agents")
        e = frozenset((u, v))
        if e in seen_edges:
            raise ScenarioError(f"topology.edges[{k}]", f"link {u}-{v} is listed twice")
        seen_edges.add(e)

    if sc.n > 1:
        A = sc.adjacency
        reached = {li}
        frontier = [li]
        while frontier:
            i = frontier.pop()
            for j in np.flatnonzero(A[i]).tolist():
                if j not in reached:
                    reached.add(int(j))
                    frontier.append(int(j))
        if len(reached) < sc.n:
            lost = [names[i] for i in range(sc.n) if i not in reached]
            raise ScenarioError("topology.edges", f"the graph is not connected: {lost} cannot be reached from the leader")

    dt, tau = sc.simulation.dt, sc.planner.tau
    if sc.simulation.t_max < dt:
        raise ScenarioError("simulation.t_max", f"t_max ({sc.simulation.t_max}) is shorter than one step dt ({dt})")
    if abs(tau / dt - round(tau / dt)) > 1e-6:
        raise ScenarioError("planner.tau", f"the delay tau ({tau} s) must be a whole number of control periods dt ({dt} s)")
    bound = delay_bound(sc)
    if sc.planner.check_delay_bound and tau >= bound.value:
        raise ScenarioError(
            "planner.tau",
            f"delay tau = {tau} s is not below the stability bound {bound.describe()}; lower tau, or set "
            "planner.check_delay_bound: false to study the unstable regime on purpose",
        )

    if resources:
        check_record_memory(sc)

    lim = sc.limits
    if lim.R_C <= 2 * lim.R_S:
        raise ScenarioError("limits.R_C", f"R_C ({lim.R_C}) must exceed the minimum separation 2 R_S ({2 * lim.R_S})")

    # The exact shapes (spheres, boxes, cylinders, meshes), each inflated by R_S; building
    # them also reads the mesh files (an unreadable one is reported as obstacles[k].file).
    obstacles = ObstacleSet.from_scenario(sc)
    clear = obstacles.clearance(sc.p0, lim.R_S)
    for i in range(sc.n):
        if clear.shape[1] and clear[i].min() <= 0:
            k = int(clear[i].argmin())
            raise ScenarioError(
                f"agents[{i}].initial_position",
                f"{names[i]} starts inside obstacles[{k}] inflated by R_S (clearance {clear[i, k]:.3g} m)",
            )
    gclear = obstacles.clearance(np.array([sc.goal]), lim.R_S)
    if gclear.shape[1] and gclear.min() <= 0:
        raise ScenarioError("goal", f"the goal lies inside obstacles[{int(gclear.argmin())}] inflated by R_S")

    slots = obstacles.clearance(np.asarray(sc.goal, float) + sc.offsets, lim.R_S)
    for i in range(sc.n):
        if slots.shape[1] and slots[i].min() <= 0:
            raise ScenarioError(f"agents[{i}].offset", f"{names[i]}'s slot at the goal (goal + offset) lies inside obstacles[{int(slots[i].argmin())}] inflated by R_S")

    P, O, M = sc.p0, sc.offsets, sc.range_pair_mask
    for i in range(sc.n):
        for j in range(i + 1, sc.n):
            d_off = float(np.linalg.norm(O[i] - O[j]))
            if d_off < 2 * lim.R_S:
                raise ScenarioError(f"agents[{j}].offset", f"offsets of {names[i]} and {names[j]} are {d_off:.3g} m apart, less than 2 R_S = {2 * lim.R_S}")
            if M[i, j] and d_off >= lim.R_C:
                raise ScenarioError(f"agents[{j}].offset", f"offsets of {names[i]} and {names[j]} are {d_off:.3g} m apart: the formation does not fit inside R_C = {lim.R_C}")
            d0 = float(np.linalg.norm(P[i] - P[j]))
            if d0 < 2 * lim.R_S:
                raise ScenarioError(f"agents[{j}].initial_position", f"{names[i]} and {names[j]} start {d0:.3g} m apart, less than 2 R_S = {2 * lim.R_S}")
            if M[i, j] and d0 > lim.R_C:
                raise ScenarioError(f"agents[{j}].initial_position", f"{names[i]} and {names[j]} start {d0:.3g} m apart, beyond R_C = {lim.R_C}")


def record_bytes(sc: Scenario) -> float:
    """Estimated memory of a flight's record, bytes: the rows the loop preallocates
    (t, p, v, v_nom (n, 3) float64 each, target (3,) and the filter's per-row numbers: 72 n
    + 65 bytes a row) plus the delay ring of tau / dt + 1 positions (24 n bytes each).

    Computed in floating point, so a t_max / dt of 1e300 steps gives a number, not an
    overflow.
    """
    n = sc.n
    rows = math.floor(sc.simulation.t_max / sc.simulation.dt) / sc.simulation.record_every + 1.0
    delay = sc.planner.tau / sc.simulation.dt + 1.0
    return rows * (72.0 * n + 65.0) + delay * 24.0 * n


def available_memory() -> float | None:
    """Memory the kernel says a new allocation can have without swapping (``MemAvailable``
    of /proc/meminfo), bytes; None where that cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_record_memory(sc: Scenario, available: float | None = None) -> None:
    """Refuse a flight whose record (:func:`record_bytes`) exceeds the available memory
    (``available`` bytes, default :func:`available_memory`), suggesting ``record_every``.

    Raises:
        ScenarioError: on ``simulation.t_max`` (or ``planner.tau`` when the delay ring is
            what does not fit).
    """
    need = record_bytes(sc)
    have = available_memory() if available is None else available
    if have is None or need <= have:
        return
    steps = sc.simulation.t_max / sc.simulation.dt
    ring = (sc.planner.tau / sc.simulation.dt + 1.0) * 24.0 * sc.n
    if ring > have:
        raise ScenarioError("planner.tau", f"a delay of tau / dt = {sc.planner.tau / sc.simulation.dt:.3g} control "
                                           f"periods needs {ring / 2**30:.3g} GiB of history, more than the "
                                           f"{have / 2**30:.3g} GiB of memory available")
    k = sc.simulation.record_every * math.ceil(need / (0.5 * have))
    hint = (f"set simulation.record_every to {k} or more, or shorten t_max" if k <= 1_000_000 and steps / k < 1e12
            else "shorten t_max or lengthen dt")
    raise ScenarioError("simulation.t_max", f"t_max / dt = {steps:.3g} control steps need about {need / 2**30:.3g} GiB "
                                            f"for the record, more than the {have / 2**30:.3g} GiB of memory "
                                            f"available; {hint}")
