"""Scenario files: the schema and the YAML reader.

A scenario is a YAML mapping validated by pydantic models with ``extra="forbid"``
(an unknown key is an error) and no NaN or infinity anywhere. The checks that need the
geometry (and loading a file end to end) live in :mod:`safeform.world.validate`.

Units are SI throughout: metres, seconds, m/s, m/s^2. Positions are ``(x, y, z)``.
"""

from __future__ import annotations

import math
import os
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from safeform.errors import ScenarioError
from safeform.registry import FILTERS, PLANNERS, Registry
from safeform.world.obstacles import (OBSTACLE_TYPES, BoxObstacle, CylinderObstacle, MeshObstacle, NonNegative, Obstacle,
                                      Positive, PositiveVec3, SphereObstacle, Strict, Vec3)
from safeform.world.validate import check_semantics

class Agent(Strict):
    """One QUAV: its role, where it starts and its slot in the formation.

    ``offset`` is the paper's "desired position": the agent's place relative to the leader
    (Table 1/Table 2). The leader's offset is (0, 0, 0).
    """

    name: Annotated[str, Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.-]+$")]
    role: Literal["leader", "follower"]
    initial_position: Vec3
    offset: Vec3


class Topology(Strict):
    """Undirected communication graph: a list of ``[name, name]`` links (a_ij = 1)."""

    edges: list[tuple[str, str]]


class Limits(Strict):
    """Hard limits the plan must keep (and the audit checks).

    ``v_max`` and ``a_max`` are per axis (m/s, m/s^2). ``R_S`` is the QUAV safety radius
    (pairs keep 2 R_S apart; obstacles are inflated by R_S). ``R_C`` is the communication
    radius. ``range_pairs`` says which pairs must stay within R_C: ``all`` (the paper: "any
    two QUAVs") or only the communication ``edges``. ``tracking_margin`` (m, below R_S) is
    how far a vehicle flying the plan may stray from it: ``safeform fly`` fails a flight
    whose position error exceeds it (0: the default tolerance of 0.05 m applies), and
    reports whether the vehicle's physical radius plus the margin fits inside R_S.
    """

    v_max: PositiveVec3
    a_max: PositiveVec3
    R_S: Positive
    R_C: Positive
    range_pairs: Literal["all", "edges"] = "all"
    tracking_margin: NonNegative = 0.0

    @model_validator(mode="after")
    def _margin_below_R_S(self) -> "Limits":
        if self.tracking_margin >= self.R_S:
            raise ValueError(f"tracking_margin = {self.tracking_margin} m must be below R_S = {self.R_S} m")
        return self


class _Registered(Strict):
    """A section whose ``kind`` names a registered class, with each class's own parameters.

    ``kind`` must be a name in ``_registry`` (checked from the names and the entry-point
    metadata alone: nothing is imported). Besides its own fields the section may hold one
    sub-section per registered class that declares a pydantic ``Params`` model, named after
    it (``planner.mpc:``, ``filter.<name>:``); that sub-section is validated by the model,
    which imports that class's module only. A registered class without ``Params`` takes no
    sub-section; any other key is an unknown key. Read the values with :meth:`params`.
    """

    model_config = ConfigDict(extra="allow", allow_inf_nan=False, frozen=True, populate_by_name=True)
    _registry: ClassVar[Registry]
    _what: ClassVar[str]

    @model_validator(mode="before")
    @classmethod
    def _own_sections(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        own = set(cls.model_fields) | {f.alias for f in cls.model_fields.values() if f.alias}
        extra = [k for k in data if k not in own]
        if not extra:
            return data
        data = dict(data)
        for key in extra:
            if not isinstance(key, str) or key not in cls._registry:
                raise ValidationError.from_exception_data(cls.__name__, [
                    {"type": "extra_forbidden", "loc": (key,), "input": data[key]}])
            schema = cls._registry.params_schema(key)
            if schema is None:
                raise ValidationError.from_exception_data(cls.__name__, [{
                    "type": PydanticCustomError("no_params", f"the {cls._what} {key!r} takes no parameters of its own"),
                    "loc": (key,), "input": data[key]}])
            if not isinstance(data[key], schema):
                data[key] = _validate_section(schema, key, data[key])
        return data

    @model_validator(mode="after")
    def _required_section(self) -> "_Registered":
        kind: str = getattr(self, "kind")  # every subclass declares it, with its own default
        if kind not in (self.__pydantic_extra__ or {}) and not self._registry.is_builtin(kind):
            schema = self._registry.params_schema(kind)  # an outside class: its module is light by contract
            if schema is not None and any(f.is_required() for f in schema.model_fields.values()):
                raise ValidationError.from_exception_data(type(self).__name__, [{
                    "type": "missing", "loc": (kind,), "input": None}])
        return self

    def params(self, name: str | None = None) -> BaseModel | None:
        """The own parameters of the class registered as ``name`` (default ``kind``).

        Returns the validated sub-section ``<section>.<name>``, or the defaults of the
        class's ``Params`` when the scenario gives none, or None when it declares none.
        """
        name = getattr(self, "kind") if name is None else name
        extra = self.__pydantic_extra__ or {}
        if name in extra:
            return extra[name]
        schema = self._registry.params_schema(name)
        return None if schema is None else schema()


def _validate_section(schema: type[BaseModel], key: str, value: Any) -> BaseModel:
    """``schema`` validated from ``value``; its errors are located under ``key``."""
    wrapper = _wrappers.get((schema, key))
    if wrapper is None:
        from pydantic import create_model

        fields: dict[str, Any] = {key: (schema, ...)}
        wrapper = _wrappers[(schema, key)] = create_model(f"{key}_section", __config__=ConfigDict(extra="forbid"),
                                                           **fields)
    return getattr(wrapper.model_validate({key: value}), key)


_wrappers: dict[tuple[type, str], type[BaseModel]] = {}


def _known(registry: Registry, what: str, value: str) -> str:
    if value not in registry:
        raise ValueError(f"not a registered {what}; known: {', '.join(registry.names())}")
    return value


class PlannerParams(_Registered):
    """The nominal planner and its parameters, named as in the paper.

    kind: the planner, a name registered in :data:`safeform.registry.PLANNERS` (``paper``,
    ``mpc``, or one an installed package adds). The fields below are the paper's: the
    ``paper`` planner's parameters, which the loop (tau, seed), the bounds and the checks
    also read, so every planner is given them. A planner's own parameters go in the
    sub-section named after it, validated by its ``Params`` model: ``planner.mpc:`` (see
    :class:`planners.mpc.MPCParams`); read them with ``scenario.planner.params()``.
    protocol: which consensus law drives the followers: 2, 3, 4, 5 or 26.
    apf: ``improved`` (eqs 12-16) or ``traditional`` (Khatib's).
    segmentation: trajectory segmentation of section 5.4 for the leader.
    alpha (0 < alpha < 1), gamma, beta: protocol gains; tau: delay (s);
    k_att, k_rep, d0 (m), d_max (m): APF; v_min (m/s), lambda (m/s): perturbation (19).
    subgoal_tolerance (m): when the leader counts as having reached a sub-goal.
    repel_agents: followers treat the other QUAVs as dynamic obstacles (section 5.2).
    follower_attraction: F_i of (26) includes the attraction to the follower's slot
    (true: "combined force", (17)-(18)) or only the repulsion (false: as in (25)).
    limit_aware: the paper planner stays inside the limits by itself (planners/paper.py,
    equations (A1)-(A7)); false (default) flies the paper as written.
    """

    _registry = PLANNERS
    _what = "planner"

    kind: str = "paper"
    protocol: Literal[2, 3, 4, 5, 26] = 26
    apf: Literal["improved", "traditional"] = "improved"
    segmentation: bool = True
    alpha: Annotated[float, Field(gt=0, lt=1)]
    gamma: Positive
    beta: Positive
    tau: NonNegative
    k_att: Positive
    k_rep: NonNegative
    d0: Positive
    d_max: Positive
    v_min: NonNegative
    lambda_: NonNegative = Field(alias="lambda")
    subgoal_tolerance: Positive
    subgoal_clearance: NonNegative = 0.0
    repel_agents: bool = True
    follower_attraction: bool = True
    seed: int = 0
    check_delay_bound: bool = True
    limit_aware: bool = False

    @field_validator("kind")
    @classmethod
    def _kind(cls, value: str) -> str:
        return _known(PLANNERS, "planner", value)


class SimulationParams(Strict):
    """Time grid and stopping rule. dt is the control period (s).

    record_every: keep every k-th control step in the trajectory (1 = every step). The
    filter record of a kept row aggregates the steps up to the next kept row (worst status,
    max slack, ...); the audit says what it can and cannot check between rows.
    """

    dt: Positive
    t_max: Positive
    goal_tolerance: Positive = 0.1
    stop_at_arrival: bool = True
    hold_after_arrival: NonNegative = 0.0
    record_every: Annotated[int, Field(ge=1, le=1_000_000)] = 1


class FilterParams(_Registered):
    """Which safety filter runs between planner and dynamics, and its settings.

    kind: ``qp`` (OSQP safety filter), ``clamp`` (the paper's (20)-(21)), ``none``, or a
    filter an installed package registers (:data:`safeform.registry.FILTERS`); such a
    filter's own parameters go in the sub-section ``filter.<kind>:``, validated by its
    ``Params`` model (see :class:`PlannerParams`). The fields below are the built-ins'.
    clamp_reading: ``physical`` (rate limit against the applied velocity) or ``literal``
    (rate limit on the change of the command, as (20) can also be read).
    kappa: discrete CBF rate, h_{k+1} >= (1 - kappa) h_k. slack_weight: L1 weight rho.
    max_obstacle_rows: obstacle rows per agent (the most urgent candidates of the broad
    phase). 8: in the 200-sphere bench corridor at n = 100 (3 s), 6 rows left obstacles
    ahead out until braking for them needed slack on 474 of 3000 steps; 8 needed none.
    A row that cannot bind costs the QP nothing (it is not in the solved problem).
    braking_fraction: share of a_max the braking rows plan with (the rest resolves
    conflicts between rows).
    """

    _registry = FILTERS
    _what = "filter"

    kind: str = "qp"
    clamp_reading: Literal["physical", "literal"] = "physical"
    kappa: Annotated[float, Field(gt=0, le=1)] = 0.1
    slack_weight: Positive = 100.0
    max_obstacle_rows: Annotated[int, Field(ge=1, le=64)] = 8
    eps: Annotated[float, Field(gt=0, le=1e-2)] = 1.0e-4
    max_iter: Annotated[int, Field(ge=10)] = 4000
    braking_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5

    @field_validator("kind")
    @classmethod
    def _kind(cls, value: str) -> str:
        return _known(FILTERS, "filter", value)


ClaimQuantity = Literal[
    "assembly_time", "arrival_time", "min_obstacle_centre_distance", "min_obstacle_clearance",
    "min_pair_distance", "max_pair_distance", "formation_error_after_assembly_max", "formation_kept",
]


class Claim(Strict):
    """One thing the paper reports for a variant of this scenario (``safeform reproduce``).

    Exactly one test: ``about`` (within ``rel_tol`` of the value), ``above``, ``below``,
    ``equals`` (for ``formation_kept``) or ``earlier_than`` (another variant's value is
    larger, or never happens). ``source`` quotes where the paper says it.
    """

    variant: str
    quantity: ClaimQuantity
    about: float | None = None
    rel_tol: Annotated[float, Field(gt=0, le=1)] = 0.2
    above: float | None = None
    below: float | None = None
    equals: bool | None = None
    earlier_than: str | None = None
    source: Annotated[str, Field(min_length=1)]

    @model_validator(mode="after")
    def _one_test(self) -> "Claim":
        tests = [self.about, self.above, self.below, self.equals, self.earlier_than]
        if sum(t is not None for t in tests) != 1:
            raise ValueError("give exactly one of about, above, below, equals, earlier_than")
        return self


class Scenario(Strict):
    """A whole scenario file. See ``scenarios/eleven_spheres.yaml`` for a documented one."""

    name: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")]
    description: str = ""
    agents: Annotated[list[Agent], Field(min_length=1)]
    topology: Topology
    goal: Vec3
    obstacles: list[Obstacle] = []
    limits: Limits
    planner: PlannerParams
    simulation: SimulationParams
    filter: FilterParams = FilterParams()
    paper_claims: list[Claim] = []

    # ---- derived quantities (arrays the algorithms take) ---------------------------

    @property
    def n(self) -> int:
        """Number of agents."""
        return len(self.agents)

    @cached_property
    def names(self) -> list[str]:
        return [a.name for a in self.agents]

    @cached_property
    def leader(self) -> int:
        """Index of the leader in ``agents``."""
        return next(i for i, a in enumerate(self.agents) if a.role == "leader")

    @cached_property
    def p0(self) -> np.ndarray:
        """Initial positions, shape (n, 3), m."""
        return np.array([a.initial_position for a in self.agents], dtype=float)

    @cached_property
    def offsets(self) -> np.ndarray:
        """Formation offsets relative to the leader, shape (n, 3), m."""
        return np.array([a.offset for a in self.agents], dtype=float)

    @cached_property
    def adjacency(self) -> np.ndarray:
        """Symmetric 0/1 adjacency a_ij over all agents (leader included), shape (n, n)."""
        index = {name: i for i, name in enumerate(self.names)}
        A = np.zeros((self.n, self.n))
        for u, v in self.topology.edges:
            A[index[u], index[v]] = A[index[v], index[u]] = 1.0
        return A

    @cached_property
    def laplacian(self) -> np.ndarray:
        """Graph Laplacian L = D - A, shape (n, n)."""
        A = self.adjacency
        return np.diag(A.sum(axis=1)) - A

    @cached_property
    def lambda_n(self) -> float:
        """Largest eigenvalue of the Laplacian (the delay bound of protocol (2) uses it)."""
        return float(np.linalg.eigvalsh(self.laplacian)[-1])

    @property
    def tau_bound(self) -> float:
        """Delay bound pi / (2 lambda_n) of protocol (2), s."""
        return math.pi / (2.0 * self.lambda_n) if self.lambda_n > 0 else math.inf

    @property
    def delay_steps(self) -> int:
        """The delay tau in control periods."""
        return int(round(self.planner.tau / self.simulation.dt))

    @cached_property
    def range_pair_mask(self) -> np.ndarray:
        """Boolean (n, n), True where the pair must stay within R_C."""
        if self.limits.range_pairs == "all":
            M = ~np.eye(self.n, dtype=bool)
        else:
            M = self.adjacency > 0
        return M

    def with_overrides(self, **sections: dict[str, Any]) -> "Scenario":
        """Return a validated copy with some fields of some sections replaced.

        Example: ``sc.with_overrides(filter={"kind": "clamp"}, planner={"seed": 3})``.
        """
        data = self.model_dump(by_alias=True)
        for section, values in sections.items():
            if section not in data:
                raise ScenarioError(section, "no such section in a scenario")
            if isinstance(data[section], dict):
                data[section].update(values)
            else:
                data[section] = values
        return scenario_from_dict(data)


# ---- loading ------------------------------------------------------------------------


if TYPE_CHECKING or not getattr(yaml, "__with_libyaml__", False):
    from yaml import SafeLoader as _SafeLoader
else:  # libyaml's parser, when PyYAML was built with it: 4x faster on eleven_spheres
    from yaml import CSafeLoader as _SafeLoader


class _UniqueKeyLoader(_SafeLoader):
    """A YAML loader that refuses a key given twice in one mapping."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    mapping = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in mapping:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} appears twice", key_node.start_mark
            )
        mapping[key] = loader.construct_object(value_node, deep=deep)
    return mapping


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _loc_to_field(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in OBSTACLE_TYPES:  # discriminator tags pydantic inserts
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "<top level>"


_PRIORITY = {"extra_forbidden": 0, "union_tag_invalid": 1, "union_tag_not_found": 1}


def _first_error(exc: ValidationError, path: str | None) -> ScenarioError:
    """The most telling of pydantic's errors, as one ScenarioError.

    An unknown key comes first: a misspelt required key also shows as "missing", and
    the spelling is what the user must fix.
    """
    errors = sorted(exc.errors(), key=lambda e: _PRIORITY.get(e["type"], 2))
    err = errors[0]
    loc = tuple(err["loc"])
    kind = err["type"]
    msg = err["msg"]
    if kind == "extra_forbidden":
        msg = "unknown key (check its spelling against scenarios/eleven_spheres.yaml)"
    elif kind == "missing" and loc and isinstance(loc[-1], int):
        loc, msg = loc[:-1], "must have exactly 3 components [x, y, z]"
    elif kind in ("too_long", "too_short") and "tuple" in msg.lower():
        msg = "must have exactly 3 components [x, y, z]"
    elif kind == "missing":
        msg = "required field is missing"
    elif kind == "union_tag_invalid":
        tag = err.get("input", {}).get("type") if isinstance(err.get("input"), dict) else None
        msg = f"unsupported obstacle type {tag!r}; supported: {', '.join(OBSTACLE_TYPES)}"
    elif kind == "union_tag_not_found":
        msg = f"an obstacle needs a 'type' (supported: {', '.join(OBSTACLE_TYPES)})"
    elif "input" in err and kind != "model_type":
        msg = f"{msg.removeprefix('Value error, ')} (got {err['input']!r})"
    return ScenarioError(_loc_to_field(loc), msg, path)


def read_yaml(path: str | os.PathLike[str], error: type[ScenarioError] = ScenarioError) -> Any:
    """Parse a YAML file (duplicate keys rejected); a missing, unreadable or malformed file
    raises ``error(field="", message, path)``."""
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error("", "file not found", where) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error("", f"cannot read the file ({exc.__class__.__name__}: {exc})", where) from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        line = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise error("", f"not valid YAML{line}: {problem}", where) from None


def scenario_from_dict(data: Any, path: str | None = None) -> Scenario:
    """Validate a mapping (as read from YAML) into a :class:`Scenario`.

    Raises:
        ScenarioError: naming the first offending field.
    """
    if data is None:
        raise ScenarioError("", "the file is empty; a scenario is a YAML mapping (see scenarios/eleven_spheres.yaml)", path)
    if not isinstance(data, dict):
        raise ScenarioError("", f"a scenario must be a YAML mapping of sections (name, agents, ...), not a {type(data).__name__}", path)
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise _first_error(exc, path) from None
    sc = _resolve_mesh_files(sc, path)
    try:
        check_semantics(sc)
    except ScenarioError as exc:
        raise exc.with_path(path) if path else exc
    return sc


def _resolve_mesh_files(sc: Scenario, path: str | None) -> Scenario:
    """The scenario with every mesh ``file`` made absolute.

    Relative names are taken relative to the folder of the scenario file ``path``, or to
    the working directory when the scenario came from a mapping without a file. Whether
    the file can be read is checked when the geometry is built (:func:`check_semantics`).
    """
    if not any(isinstance(o, MeshObstacle) for o in sc.obstacles):
        return sc
    base = Path(path).resolve().parent if path else Path.cwd()
    obstacles = []
    for o in sc.obstacles:
        if isinstance(o, MeshObstacle):
            f = Path(o.file).expanduser()
            o = o.model_copy(update={"file": str((f if f.is_absolute() else base / f).resolve())})
        obstacles.append(o)
    return sc.model_copy(update={"obstacles": obstacles})


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read, parse and check a scenario file.

    Raises:
        ScenarioError: the file is missing, not YAML, fails the schema or a semantic check.
    """
    return scenario_from_dict(read_yaml(path), str(path))


# ---- semantic checks ----------------------------------------------------------------
