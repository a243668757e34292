"""Random worlds and formations: ``safeform generate KIND --seed N -o FILE``.

Pure functions: :func:`generate_scenario` returns a scenario *dict* (what a YAML file
holds) that :func:`safeform.scenario.scenario_from_dict` accepts; the same parameters and
seed give the same dict, byte for byte once dumped. The CLI writes it atomically.

World (SI units, x forward, z up; the ground is z = 0):

* the leader starts at ``(0, 0, altitude)``, the followers at their formation slots
  ``offset`` plus a uniform jitter of +-``start_jitter`` m per axis, and the goal is
  ``(length, 0, altitude)``;
* obstacles fill the *zone*: x from ``clearance + 1`` m ahead of the formation's front to
  ``clearance + 1`` m before the rearmost goal slot, y over the formation's width plus
  ``margin`` m on each side; for ``spheres`` also z within ``altitude +- sphere_band`` m.
  ``length`` grows automatically when the zone would be shorter than ``MIN_ZONE`` m (a deep
  formation such as a 200-agent wedge).

Kinds and what ``density`` means:

``forest``
    vertical cylinders (trees) standing on the ground, radius 0.15-0.4 m, height 6-12 m:
    ``density`` = trees per 100 m^2 of ground in the zone (default 10).
``urban``
    a grid of boxes (buildings) on the ground, height 5-20 m, yaw in +-``yaw_max`` rad
    (0: axis-aligned): ``density`` = buildings per 100 m^2, i.e. a block pitch of
    10 / sqrt(density) m (default 2, a 7.1 m pitch). Each footprint fits in a circle small
    enough that the streets between buildings are at least ``min_gap`` m wide.
``spheres``
    a random cloud of spheres, radius 0.25-0.6 m: ``density`` = spheres per 1000 m^3 of
    the zone's volume (default 20).

Obstacles keep at least ``min_gap`` m between surfaces (forest and spheres: horizontal
distance between trunks, 3-D between spheres) and ``clearance`` m (plus R_S) from every
start position and goal slot.

Formations (horizontal, spacing ``spacing`` m between neighbours, leader's offset 0):

``line``  abreast, perpendicular to the flight direction, leader in the middle;
``wedge`` a filled triangle behind the leader at its tip (row r holds r + 1 slots);
``grid``  ceil(sqrt n) columns, the leader in the middle of the front row;
``ring``  the leader at the centre, followers on concentric rings of radius m * spacing
          (ring m holds floor(2 pi m) slots; the outermost may be partly filled).

Topology: every pair of slots within ``LINK_FACTOR * spacing`` m is linked (grid
neighbours and diagonals, row neighbours, ring neighbours and the next ring in); up to
``HUB_MAX`` agents every follower is also linked to the leader (the paper's style); a
minimum spanning tree of the slot distances is added so that the graph is connected
whatever the shape. ``limits.range_pairs`` is ``all`` when every pair of slots and of
start positions fits inside R_C, otherwise ``edges`` (only linked pairs must stay within
R_C, and each link is shorter than R_C by construction).

Limits, planner, simulation and filter come from ``base`` (a scenario dict or
:class:`~safeform.world.scenario.Scenario`), by default the paper's values (``PAPER_BASE``).
A draw the scenario's semantic checks reject is drawn again from the same generator
(deterministic); after ``MAX_DRAWS`` the error is raised.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np

from safeform.errors import SafeformError

Kind = Literal["forest", "urban", "spheres"]
Formation = Literal["line", "wedge", "grid", "ring"]
KINDS = ("forest", "urban", "spheres")
FORMATIONS = ("line", "wedge", "grid", "ring")

#: The most obstacles a generated world may have: rejection sampling costs O(count^2), and
#: a density of 1e6 would otherwise never end.
MAX_OBSTACLES = 5000
#: The most agents and the longest distances (m) a generated world may have.
MAX_AGENTS = 1000
MAX_LENGTH = 10_000.0

#: Default density per kind (see the module docstring for the unit of each).
DEFAULT_DENSITY = {"forest": 10.0, "urban": 2.0, "spheres": 20.0}
#: Slots closer than this many spacings are linked.
LINK_FACTOR = 1.5
#: Up to this many agents every follower is also linked to the leader.
HUB_MAX = 10
#: Shortest obstacle zone along x (m); ``length`` grows to keep it.
MIN_ZONE = 10.0
#: Draws tried before giving up on a layout the scenario's checks accept.
MAX_DRAWS = 20

TREE_RADIUS = (0.15, 0.4)
TREE_HEIGHT = (6.0, 12.0)
BUILDING_HEIGHT = (5.0, 20.0)
SPHERE_RADIUS = (0.25, 0.6)

#: The paper's limits, gains and time grid (section 7, as in scenarios/eleven_spheres.yaml).
PAPER_BASE: dict[str, Any] = {
    "limits": {"v_max": [3.0, 3.0, 3.0], "a_max": [1.0, 1.0, 1.0], "R_S": 0.25, "R_C": 3.5, "range_pairs": "all"},
    "planner": {"kind": "paper", "protocol": 26, "apf": "improved", "segmentation": True, "alpha": 0.5,
                "gamma": 4.0, "beta": 4.0, "tau": 0.01, "k_att": 2.0, "k_rep": 0.0002, "d0": 2.0, "d_max": 1.0,
                "v_min": 0.01, "lambda": 0.05, "subgoal_tolerance": 0.5, "subgoal_clearance": 0.0,
                "repel_agents": True, "follower_attraction": True, "seed": 0, "check_delay_bound": True},
    "simulation": {"dt": 0.001, "t_max": 30.0, "goal_tolerance": 0.1, "stop_at_arrival": True,
                   "hold_after_arrival": 0.0},
    "filter": {"kind": "qp"},
}


class GenerateError(SafeformError):
    """The generator's parameters cannot give a valid scenario; names the parameter."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"generate: {field}: {message}")


@dataclass(frozen=True)
class GenerateParams:
    """Everything a generated scenario depends on (with the seed, it fixes the world).

    Attributes:
        kind: ``forest``, ``urban`` or ``spheres``.
        seed: seed of the world (obstacles, start jitter); also ``planner.seed``.
        density: obstacles per 100 m^2 (forest, urban) or per 1000 m^3 (spheres); None =
            ``DEFAULT_DENSITY[kind]``.
        agents: number of QUAVs n (>= 1), leader included.
        formation: ``line``, ``wedge``, ``grid`` or ``ring``.
        spacing: distance between neighbouring slots (m); >= 2 R_S, links < R_C.
        length: leader's start-to-goal distance along +x (m).
        margin: obstacle zone beyond the formation's width on each side (m).
        altitude: flight height (m).
        start_jitter: start positions = slots + uniform(-j, j) per axis (m).
        clearance: obstacle surfaces stay this far (plus R_S) from starts and goal slots (m).
        min_gap: least distance between obstacle surfaces (m).
        yaw_max: urban buildings' yaw is uniform in [-yaw_max, yaw_max] (rad).
        sphere_band: spheres' centres within altitude +- sphere_band (m).
        t_max: simulated time (s); None = the base's.
        name: scenario name; None = derived from the parameters.
    """

    kind: Kind
    seed: int = 0
    density: float | None = None
    agents: int = 4
    formation: Formation = "wedge"
    spacing: float = 1.0
    length: float = 30.0
    margin: float = 3.0
    altitude: float = 3.0
    start_jitter: float = 0.1
    clearance: float = 1.0
    min_gap: float = 1.0
    yaw_max: float = 0.0
    sphere_band: float = 2.5
    t_max: float | None = None
    name: str | None = None

    def resolved_density(self) -> float:
        """``density``, or the kind's default."""
        return float(self.density if self.density is not None else DEFAULT_DENSITY[self.kind])

    def to_dict(self) -> dict:
        """Plain dict (JSON/YAML-ready)."""
        return asdict(self)


# ---- formations ------------------------------------------------------------------------


def formation_offsets(formation: str, n: int, spacing: float) -> np.ndarray:
    """Slots relative to the leader, shape (n, 3), m; row 0 is the leader's (0, 0, 0).

    Raises:
        GenerateError: unknown formation or n < 1.
    """
    if n < 1:
        raise GenerateError("agents", f"need at least 1 agent (got {n})")
    s = float(spacing)
    if formation == "line":
        ys = [0.0] + [s * ((k + 1) // 2) * (1 if k % 2 else -1) for k in range(1, n)]
        xy = [(0.0, y) for y in ys]
    elif formation == "wedge":
        xy = []
        r = 0
        while len(xy) < n:
            for j in range(r + 1):
                xy.append((-r * s * math.sqrt(3) / 2, (j - r / 2) * s))  # equilateral rows
            r += 1
        xy = xy[:n]
    elif formation == "grid":
        cols = int(math.ceil(math.sqrt(n)))
        lead = cols // 2
        cells = [(0, lead)] + [(k // cols, k % cols) for k in range(cols * cols + cols) if (k // cols, k % cols) != (0, lead)]
        xy = [(-r * s, (c - lead) * s) for r, c in cells[:n]]
    elif formation == "ring":
        xy = [(0.0, 0.0)]
        m = 1
        while len(xy) < n:
            cap = int(math.floor(2 * math.pi * m))
            take = min(cap, n - len(xy))
            rad = m * s
            phase = 0.0 if m % 2 else math.pi / cap
            for j in range(take):
                a = phase + 2 * math.pi * j / take
                xy.append((rad * math.cos(a), rad * math.sin(a)))
            m += 1
    else:
        raise GenerateError("formation", f"unknown formation {formation!r}; choose one of {list(FORMATIONS)}")
    out = np.zeros((n, 3))
    out[:, :2] = np.asarray(xy, float)
    out[0] = 0.0
    return out


def formation_edges(offsets: np.ndarray, spacing: float, R_C: float, hub: bool) -> list[tuple[int, int]]:
    """Links (i < j) between slots: neighbours within LINK_FACTOR * spacing and shorter
    than R_C, leader-to-every-follower when ``hub`` (and within R_C), plus a minimum
    spanning tree of the slot distances so that the graph is connected.

    Raises:
        GenerateError: a spanning-tree link would be R_C or longer (spacing too large).
    """
    n = len(offsets)
    D = np.linalg.norm(offsets[:, None, :] - offsets[None], axis=2)
    I, J = np.triu_indices(n, 1)
    d = D[I, J]
    edges = {(int(i), int(j)) for i, j, dd in zip(I, J, d) if dd <= LINK_FACTOR * spacing + 1e-9 and dd < R_C}
    if hub:
        edges |= {(0, j) for j in range(1, n) if D[0, j] < R_C}
    # Kruskal over all pairs (sorted by distance) for connectivity
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in edges:
        parent[find(i)] = find(j)
    for k in np.argsort(d, kind="stable"):
        i, j = int(I[k]), int(J[k])
        ri, rj = find(i), find(j)
        if ri != rj:
            if d[k] >= R_C:
                raise GenerateError("spacing", f"slots {i} and {j} are {d[k]:.3g} m apart: no link shorter than "
                                    f"R_C = {R_C:g} m joins the formation; use a smaller spacing")
            parent[ri] = rj
            edges.add((i, j))
    return sorted(edges)


# ---- obstacle geometry (exact point distances, used for the keep-out tests) ------------


def _rot_rpy(rpy) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) (fixed axes x, y, z)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def point_distance(points: np.ndarray, obstacle: dict) -> np.ndarray:
    """Signed distance from each point (P, 3) to an obstacle dict's surface, (P,), m
    (negative inside). Shapes: sphere, vertical cylinder, box with rpy."""
    P = np.asarray(points, float).reshape(-1, 3)
    c = np.asarray(obstacle["center"], float)
    t = obstacle["type"]
    if t == "sphere":
        return np.linalg.norm(P - c, axis=1) - obstacle["radius"]
    if t == "cylinder":
        radial = np.linalg.norm(P[:, :2] - c[:2], axis=1) - obstacle["radius"]
        axial = np.abs(P[:, 2] - c[2]) - obstacle["height"] / 2
        outside = np.hypot(np.maximum(radial, 0), np.maximum(axial, 0))
        return np.where((radial <= 0) & (axial <= 0), np.maximum(radial, axial), outside)
    if t == "box":
        q = (P - c) @ _rot_rpy(obstacle.get("rpy", (0, 0, 0)))  # rows: R^T (p - c)
        e = np.abs(q) - np.asarray(obstacle["size"], float) / 2
        outside = np.linalg.norm(np.maximum(e, 0), axis=1)
        return np.where((e <= 0).all(axis=1), e.max(axis=1), outside)
    raise ValueError(f"unknown obstacle type {t!r}")


# ---- worlds ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Zone:
    lo: np.ndarray  # (3,) m
    hi: np.ndarray  # (3,) m

    @property
    def ground_area(self) -> float:
        return float((self.hi[0] - self.lo[0]) * (self.hi[1] - self.lo[1]))

    @property
    def volume(self) -> float:
        return float(np.prod(self.hi - self.lo))


def _keep_out_ok(ob: dict, keep_out: np.ndarray, need: float) -> bool:
    return bool(point_distance(keep_out, ob).min() >= need)


def _scatter(rng, count: int, draw, keep_out, need, min_gap, what: str) -> list[dict]:
    """Rejection sampling: ``draw(rng) -> (centre, radius, obstacle)`` until ``count``
    obstacles keep ``min_gap`` between their (ground or 3-D) circles and clear the keep-out."""
    if count > MAX_OBSTACLES:
        raise GenerateError("density", f"{count} {what} in this zone is more than the {MAX_OBSTACLES} a generated "
                            "world may have; lower the density (or the length)")
    C: list[np.ndarray] = []
    rad: list[float] = []
    out: list[dict] = []
    attempts = 0
    while len(out) < count:
        attempts += 1
        if attempts > 50 * count + 2000:  # the zone is full: each draw costs O(count), so stop early
            raise GenerateError("density", f"could place only {len(out)} of {count} {what} with {min_gap:g} m "
                                "between them; lower the density or min_gap")
        c, r, ob = draw(rng)
        if rad and (np.linalg.norm(np.asarray(C) - c, axis=1) - np.asarray(rad) - r).min() < min_gap:
            continue
        if not _keep_out_ok(ob, keep_out, need):
            continue
        C.append(c)
        rad.append(r)
        out.append(ob)
    return out


def _forest(rng, zone: _Zone, density: float, keep_out, need, min_gap) -> list[dict]:
    def tree(rng):
        c = rng.uniform(zone.lo[:2], zone.hi[:2])
        r = float(rng.uniform(*TREE_RADIUS))
        h = float(rng.uniform(*TREE_HEIGHT))
        return c, r, {"type": "cylinder", "center": [float(c[0]), float(c[1]), h / 2], "radius": r, "height": h}

    return _scatter(rng, int(round(density * zone.ground_area / 100.0)), tree, keep_out, need, min_gap, "trees")


def _urban(rng, zone: _Zone, density: float, keep_out, need, min_gap, yaw_max) -> list[dict]:
    pitch = 10.0 / math.sqrt(density)
    jitter = 0.05 * pitch
    half_diag = (pitch - min_gap) / 2 - jitter  # footprint's circumscribed radius
    if half_diag < 0.5:
        raise GenerateError("density", f"a block pitch of {pitch:.3g} m leaves no room for buildings with "
                            f"{min_gap:g} m streets; lower the density or min_gap")
    nx = max(1, int(math.floor((zone.hi[0] - zone.lo[0]) / pitch)))
    ny = max(1, int(math.floor((zone.hi[1] - zone.lo[1]) / pitch)))
    x0 = 0.5 * (zone.lo[0] + zone.hi[0]) - 0.5 * (nx - 1) * pitch
    y0 = 0.5 * (zone.lo[1] + zone.hi[1]) - 0.5 * (ny - 1) * pitch
    out: list[dict] = []
    for ix in range(nx):
        for iy in range(ny):
            c = np.array([x0 + ix * pitch, y0 + iy * pitch]) + rng.uniform(-jitter, jitter, 2)
            # footprint sides with sqrt(sx^2 + sy^2) / 2 <= half_diag
            aspect = rng.uniform(0.6, 1.0)
            scale = rng.uniform(0.6, 1.0) * 2 * half_diag / math.sqrt(1 + aspect**2)
            sx, sy = scale, scale * aspect
            h = float(rng.uniform(*BUILDING_HEIGHT))
            yaw = float(rng.uniform(-yaw_max, yaw_max)) if yaw_max > 0 else 0.0
            ob = {"type": "box", "center": [float(c[0]), float(c[1]), h / 2], "size": [float(sx), float(sy), h],
                  "rpy": [0.0, 0.0, yaw]}
            if _keep_out_ok(ob, keep_out, need):
                out.append(ob)
    return out


def _spheres(rng, zone: _Zone, density: float, keep_out, need, min_gap) -> list[dict]:
    def ball(rng):
        c = rng.uniform(zone.lo, zone.hi)
        r = float(rng.uniform(*SPHERE_RADIUS))
        return c, r, {"type": "sphere", "center": [float(x) for x in c], "radius": r}

    return _scatter(rng, int(round(density * zone.volume / 1000.0)), ball, keep_out, need, min_gap, "spheres")


def _base_dict(base) -> dict:
    if base is None:
        return copy.deepcopy(PAPER_BASE)
    if hasattr(base, "model_dump"):
        base = base.model_dump(by_alias=True, mode="json")
    return {k: copy.deepcopy(base[k]) for k in ("limits", "planner", "simulation", "filter") if k in base}


def _check_params(gp: GenerateParams, R_S: float, R_C: float) -> None:
    if gp.kind not in KINDS:
        raise GenerateError("kind", f"unknown kind {gp.kind!r}; choose one of {list(KINDS)}")
    if gp.formation not in FORMATIONS:
        raise GenerateError("formation", f"unknown formation {gp.formation!r}; choose one of {list(FORMATIONS)}")
    if not isinstance(gp.agents, int) or not 1 <= gp.agents <= MAX_AGENTS:
        raise GenerateError("agents", f"must be a whole number from 1 to {MAX_AGENTS} (got {gp.agents!r})")
    dens = gp.resolved_density()
    if not (math.isfinite(dens) and dens >= 0):
        raise GenerateError("density", f"must be >= 0 (got {gp.density!r})")
    for name, top in (("length", MAX_LENGTH), ("spacing", MAX_LENGTH), ("min_gap", MAX_LENGTH)):
        if not getattr(gp, name) <= top:
            raise GenerateError(name, f"must be at most {top:g} m (got {getattr(gp, name)!r})")
    if gp.t_max is not None and not gp.t_max <= 1e6:
        raise GenerateError("t_max", f"must be at most 1e6 s (got {gp.t_max!r})")
    if gp.kind == "urban" and dens == 0:
        raise GenerateError("density", "urban needs a density > 0 (it sets the block pitch 10 / sqrt(density) m)")
    for name in ("length", "margin", "altitude", "sphere_band"):
        if not getattr(gp, name) > 0:
            raise GenerateError(name, f"must be > 0 (got {getattr(gp, name)!r})")
    for name in ("clearance", "min_gap", "yaw_max", "start_jitter"):
        if not getattr(gp, name) >= 0:
            raise GenerateError(name, f"must be >= 0 (got {getattr(gp, name)!r})")
    if gp.t_max is not None and not gp.t_max > 0:
        raise GenerateError("t_max", f"must be > 0 (got {gp.t_max!r})")
    if gp.agents > 1 and gp.spacing < 2 * R_S:
        raise GenerateError("spacing", f"{gp.spacing:g} m is below the minimum separation 2 R_S = {2 * R_S:g} m")
    # neighbours may be as close as ~spacing (ring chords slightly more): keep jittered starts apart
    if gp.agents > 1 and gp.spacing - 2 * math.sqrt(3) * gp.start_jitter < 2 * R_S:
        raise GenerateError("start_jitter", f"{gp.start_jitter:g} m can bring neighbours closer than 2 R_S = "
                            f"{2 * R_S:g} m at spacing {gp.spacing:g} m; lower it")


def default_name(gp: GenerateParams) -> str:
    """``<kind>_<formation><n>_d<density>_s<seed>`` (letters, digits, ``_.-`` only)."""
    return f"{gp.kind}_{gp.formation}{gp.agents}_d{gp.resolved_density():g}_s{gp.seed}".replace("+", "")


def generate_scenario(params: GenerateParams, base=None) -> dict:
    """A scenario dict for ``params`` (see the module docstring), reproducible from the seed.

    Args:
        params: the generator's parameters.
        base: scenario (dict or Scenario) whose limits, planner, simulation and filter
            sections are used; default ``PAPER_BASE``. ``planner.seed`` becomes
            ``params.seed``; ``simulation.t_max`` becomes ``params.t_max`` if given.

    Returns:
        A dict that ``scenario_from_dict`` validates (it has been validated once here).

    Raises:
        GenerateError: the parameters cannot give a valid scenario (names the parameter).
    """
    from pydantic import ValidationError

    from safeform.errors import ScenarioError
    from safeform.world.scenario import Scenario, _first_error
    from safeform.world.validate import check_semantics

    gp = params
    sections = _base_dict(base)
    lim = sections["limits"]
    R_S, R_C = float(lim["R_S"]), float(lim["R_C"])
    _check_params(gp, R_S, R_C)
    n = gp.agents
    dens = gp.resolved_density()
    rng = np.random.default_rng([int(gp.seed) & 0xFFFFFFFF, KINDS.index(gp.kind), n])

    offsets = formation_offsets(gp.formation, n, gp.spacing)
    edges = formation_edges(offsets, gp.spacing, R_C, hub=n <= HUB_MAX) if n > 1 else []
    # the delay bound of protocol (2): drop the hub if it makes tau too long
    tau = float(sections["planner"].get("tau", 0.0))
    if n > 1 and n <= HUB_MAX and sections["planner"].get("check_delay_bound", True):
        if tau >= _tau_bound(n, edges):
            edges = formation_edges(offsets, gp.spacing, R_C, hub=False)

    front = float(offsets[:, 0].max())
    rear = float(offsets[:, 0].min())
    pad = gp.clearance + R_S + 1.0
    length = max(gp.length, (front - rear) + 2 * pad + MIN_ZONE)
    start = np.array([0.0, 0.0, gp.altitude])
    goal = np.array([length, 0.0, gp.altitude])
    slots = goal + offsets
    y_lo = float(offsets[:, 1].min()) - gp.margin
    y_hi = float(offsets[:, 1].max()) + gp.margin
    zlo = max(0.0, gp.altitude - gp.sphere_band) if gp.kind == "spheres" else 0.0
    zhi = gp.altitude + gp.sphere_band if gp.kind == "spheres" else 0.0
    zone = _Zone(np.array([front + pad, y_lo, zlo]), np.array([length + rear - pad, y_hi, zhi]))
    need = gp.clearance + R_S

    planner = {**sections["planner"], "seed": int(gp.seed)}
    simulation = dict(sections["simulation"])
    if gp.t_max is not None:
        simulation["t_max"] = float(gp.t_max)
    names = ["L"] + [f"F{k}" for k in range(1, n)]
    name = gp.name or default_name(gp)

    last: Exception | None = None
    for _draw in range(MAX_DRAWS):
        jit = rng.uniform(-gp.start_jitter, gp.start_jitter, size=(n, 3)) if gp.start_jitter > 0 else np.zeros((n, 3))
        jit[0] = 0.0
        p0 = start + offsets + jit
        keep_out = np.vstack([p0, slots])
        if gp.kind == "forest":
            obstacles = _forest(rng, zone, dens, keep_out, need, gp.min_gap)
        elif gp.kind == "urban":
            obstacles = _urban(rng, zone, dens, keep_out, need, gp.min_gap, gp.yaw_max)
        else:
            obstacles = _spheres(rng, zone, dens, keep_out, need, gp.min_gap)
        all_pairs_fit = n == 1 or (_max_pair(offsets) < R_C and _max_pair(p0) <= R_C)
        data = {
            "name": name,
            "description": (f"generated by safeform generate: {gp.kind}, density {dens:g} "
                            f"({'per 1000 m^3' if gp.kind == 'spheres' else 'per 100 m^2'}), {n} agents in a "
                            f"{gp.formation} (spacing {gp.spacing:g} m), seed {gp.seed}"),
            "agents": [{"name": names[k], "role": "leader" if k == 0 else "follower",
                        "initial_position": [round(float(x), 9) for x in p0[k]],
                        "offset": [round(float(x), 9) for x in offsets[k]]} for k in range(n)],
            "topology": {"edges": [[names[i], names[j]] for i, j in edges]},
            "goal": [round(float(x), 9) for x in goal],
            "obstacles": [_rounded(o) for o in obstacles],
            "limits": {**lim, "range_pairs": "all" if all_pairs_fit else "edges"},
            "planner": planner,
            "simulation": simulation,
            "filter": dict(sections["filter"]),
        }
        try:
            sc = Scenario.model_validate(data)
        except ValidationError as exc:  # the schema: no redraw can help
            err = _first_error(exc, None)
            raise GenerateError(err.field or "base", err.message) from None
        try:
            check_semantics(sc)
        except ScenarioError as exc:
            if exc.field.startswith(("obstacles", "agents", "goal")):
                last = exc
                continue  # a layout the semantic checks reject: draw again
            raise GenerateError(exc.field or "base", exc.message) from None
        return data
    raise GenerateError("seed", f"no valid layout in {MAX_DRAWS} draws (last: {last}); lower the density")


def _rounded(o: dict) -> dict:
    out: dict[str, Any] = {}
    for k, v in o.items():
        if isinstance(v, list):
            out[k] = [round(float(x), 9) for x in v]
        elif isinstance(v, float):
            out[k] = round(v, 9)
        else:
            out[k] = v
    return out


def _max_pair(P: np.ndarray) -> float:
    if len(P) < 2:
        return 0.0
    from scipy.spatial.distance import pdist

    return float(pdist(P).max())


def _tau_bound(n: int, edges: list[tuple[int, int]]) -> float:
    A = np.zeros((n, n))
    for i, j in edges:
        A[i, j] = A[j, i] = 1.0
    lam = float(np.linalg.eigvalsh(np.diag(A.sum(1)) - A)[-1])
    return math.pi / (2 * lam) if lam > 0 else math.inf


def scenario_yaml_text(data: dict, params: GenerateParams) -> str:
    """YAML text of a generated scenario, with a header saying how to regenerate it."""
    import yaml

    args = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in params.to_dict().items()
                    if k not in ("kind", "seed") and v is not None and v != getattr(GenerateParams(kind=params.kind), k))
    head = (f"# Generated by: safeform generate {params.kind} --seed {params.seed} {args}".rstrip() + "\n"
            "# Reproducible: the same command writes the same file.\n")
    return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120)


def with_params(params: GenerateParams, **changes) -> GenerateParams:
    """A copy of ``params`` with some fields replaced."""
    return replace(params, **changes)
