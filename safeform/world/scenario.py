"""Scenario files: the schema and the YAML reader.

A scenario is a YAML mapping validated by pydantic models with ``extra="forbid"``
(an unknown key is an error) and no NaN or infinity anywhere. The checks that need the
geometry (and loading a file end to end) live in :mod:`safeform.world.validate`.

Units are SI throughout: metres, seconds, m/s, m/s^2. Positions are ``(x, y, z)``.
"""

from __future__ import annotations

import math
import os
import re
import stat
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from safeform.errors import ScenarioError
from safeform.registry import FILTERS, PLANNERS, Registry
from safeform.world.obstacles import (OBSTACLE_TYPES, BoxObstacle, Boolean, CylinderObstacle, MeshObstacle,
                                      NonNegative, Number, Obstacle, Positive, PositiveVec3, SphereObstacle, Strict,
                                      Vec3)
from pydantic import Strict as _StrictType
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
    equations (A1)-(A12)); false (default) flies the paper as written.
    """

    _registry = PLANNERS
    _what = "planner"

    kind: str = "paper"
    protocol: Literal[2, 3, 4, 5, 26] = 26
    apf: Literal["improved", "traditional"] = "improved"
    segmentation: Boolean = True
    alpha: Annotated[float, _StrictType(), Field(gt=0, lt=1)]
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
    repel_agents: Boolean = True
    follower_attraction: Boolean = True
    seed: Annotated[int, _StrictType(), Field(ge=0, le=2**32 - 1)] = 0
    check_delay_bound: Boolean = True
    limit_aware: Boolean = False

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
    stop_at_arrival: Boolean = True
    hold_after_arrival: NonNegative = 0.0
    record_every: Annotated[int, _StrictType(), Field(ge=1, le=1_000_000)] = 1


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
    kappa: Annotated[float, _StrictType(), Field(gt=0, le=1)] = 0.1
    slack_weight: Positive = 100.0
    max_obstacle_rows: Annotated[int, _StrictType(), Field(ge=1, le=64)] = 8
    eps: Annotated[float, _StrictType(), Field(gt=0, le=1e-2)] = 1.0e-4
    max_iter: Annotated[int, _StrictType(), Field(ge=10, le=1_000_000)] = 4000
    braking_fraction: Annotated[float, _StrictType(), Field(gt=0, le=1)] = 0.5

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
    about: Number | None = None
    rel_tol: Annotated[float, _StrictType(), Field(gt=0, le=1)] = 0.2
    above: Number | None = None
    below: Number | None = None
    equals: Boolean | None = None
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


#: Limits on a YAML file, checked before anything is built from it: its size in bytes,
#: how deep collections may nest, and how many nodes aliases may add when expanded (a
#: "billion laughs" file is a few hundred bytes whose aliases expand to 10^9 nodes).
MAX_FILE_BYTES = 4 * 1024 * 1024
MAX_DEPTH = 64
MAX_ALIAS_NODES = 100_000

if TYPE_CHECKING or not getattr(yaml, "__with_libyaml__", False):
    from yaml import SafeLoader as _CLoader
else:  # the C loader when PyYAML was built with libyaml
    from yaml import CSafeLoader as _CLoader


class _UniqueKeyLoader(_CLoader):
    """A YAML loader (libyaml's C parser) that refuses a key given twice in one mapping and
    reads ``1e-3`` as a number (YAML 1.2; PyYAML's 1.1 rules make it a string)."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    mapping = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            seen = key in mapping
        except TypeError:  # an unhashable key ([a, b]: or {a: b}:)
            raise yaml.constructor.ConstructorError(None, None, "a key must be a plain name, not a list or mapping",
                                                    key_node.start_mark) from None
        if seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} appears twice", key_node.start_mark
            )
        mapping[key] = loader.construct_object(value_node, deep=deep)
    return mapping


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?(?:[eE][-+]?[0-9]+)
                                |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?)$""", re.X),
    list("-+0123456789."),
)


def _at(mark) -> str:
    return f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""


_PLAIN_INT = re.compile(r"[-+]?(?:0|[1-9][0-9]*)\Z")
_PLAIN_FLOAT = re.compile(r"[-+]?(?:[0-9]+\.[0-9]*|\.[0-9]+|[0-9]+(?=[eE]))(?:[eE][-+]?[0-9]+)?\Z")
_SAFE = yaml.constructor.SafeConstructor()
_STANDARD_TAGS = {"tag:yaml.org,2002:" + t for t in ("str", "int", "float", "bool", "null", "seq", "map")}


def _scalar(ev: "yaml.ScalarEvent", cache: dict) -> Any:
    """The Python value of a scalar event, resolved as the safe loader does (YAML 1.1 plus
    ``1e-3`` as a number); only the standard tags are accepted."""
    tag = ev.tag
    if tag == "!" or (tag is None and not ev.implicit[0]):  # quoted, or the non-specific tag: a string
        return ev.value
    if tag is not None and tag not in _STANDARD_TAGS:
        raise ValueError(f"tag {_short(tag, 60)} is not supported (only plain values){_at(ev.start_mark)}")
    value = ev.value
    if tag is None:
        hit = cache.get(value, cache)
        if hit is not cache:
            return hit
        if _PLAIN_INT.match(value):
            out: Any = int(value)
        elif _PLAIN_FLOAT.match(value):
            out = float(value)
        else:
            tag = _UniqueKeyLoader.resolve(_UniqueKeyLoader, yaml.ScalarNode, value, (True, False))
            out = _construct(tag, value, ev)
        if len(value) < 64:
            cache[value] = out
        return out
    return _construct(tag, value, ev)


def _construct(tag: str, value: str, ev) -> Any:
    ctor = _SAFE.yaml_constructors.get(tag)
    if ctor is None:  # timestamps and other types a scenario never has: keep the text
        return value
    try:
        return ctor(_SAFE, yaml.ScalarNode(tag, value, ev.start_mark, ev.end_mark))
    except (ValueError, yaml.YAMLError):
        raise ValueError(f"{_short(value, 40)!r} is not a valid {tag.rsplit(':', 1)[-1]}{_at(ev.start_mark)}") from None


def _parse_limited(text: str) -> Any:
    """Parse one YAML document into dicts, lists and scalars from the C parser's events.

    Refuses (before building anything large) collections nested deeper than MAX_DEPTH,
    aliases that would add more than MAX_ALIAS_NODES nodes when expanded (counted as a
    copy would be, though the object is shared), an alias to an unfinished (recursive)
    anchor, a key given twice in a mapping, and explicit tags other than the standard
    ones. ``<<`` merge keys work as in the safe loader.

    Raises:
        ValueError: the message says what and where (line, column).
        yaml.YAMLError: the text is not YAML (from the parser).
    """
    cache: dict = {}
    anchors: dict[str, tuple[Any, int]] = {}  # anchor -> (object, expanded node count)
    count = added = 0
    # one frame per open collection: [container, anchor, count at start, pending key, key mark, merges]
    stack: list[list] = []
    root: Any = None
    docs = 0
    _NOKEY = object()

    def put(value: Any, ev) -> None:
        nonlocal root
        if not stack:
            root = value
            return
        frame = stack[-1]
        box = frame[0]
        if isinstance(box, list):
            box.append(value)
        elif frame[3] is _NOKEY:
            if isinstance(value, (dict, list)):
                frame[3] = ("<collection>", value)
            else:
                frame[3] = value
            frame[4] = ev.start_mark
        else:
            key = frame[3]
            frame[3] = _NOKEY
            if isinstance(key, tuple) and key and key[0] == "<collection>":
                raise ValueError(f"a key must be a plain name, not a list or mapping{_at(frame[4])}")
            if key == "<<" and frame[6]:
                frame[5].extend(value if isinstance(value, list) else [value])
                return
            if key in box:
                raise ValueError(f"key {_short(repr(key), 60)} appears twice{_at(frame[4])}")
            box[key] = value

    for ev in yaml.parse(text, Loader=_CLoader):
        cls = ev.__class__
        if cls is yaml.ScalarEvent:
            count += 1
            value = _scalar(ev, cache)
            if ev.anchor is not None:
                anchors[ev.anchor] = (value, 1)
            if stack and stack[-1][3] is _NOKEY and isinstance(stack[-1][0], dict):
                stack[-1][6] = value == "<<" and ev.implicit[0]
            put(value, ev)
        elif cls is yaml.MappingStartEvent or cls is yaml.SequenceStartEvent:
            if ev.tag is not None and ev.tag != "!" and ev.tag not in _STANDARD_TAGS:
                raise ValueError(f"tag {_short(ev.tag, 60)} is not supported (only plain values){_at(ev.start_mark)}")
            if len(stack) >= MAX_DEPTH:
                raise ValueError(f"collections nest deeper than {MAX_DEPTH} levels{_at(ev.start_mark)}")
            box: Any = {} if cls is yaml.MappingStartEvent else []
            stack.append([box, ev.anchor, count, _NOKEY, None, [], False])
            count += 1
        elif cls is yaml.MappingEndEvent or cls is yaml.SequenceEndEvent:
            box, anchor, start, _, _, merges, _ = stack.pop()
            for m in merges:
                if not isinstance(m, dict):
                    raise ValueError(f"a merge key '<<' takes a mapping or a list of mappings{_at(ev.start_mark)}")
                for k, v in m.items():
                    box.setdefault(k, v)
            if anchor is not None:
                anchors[anchor] = (box, count - start)
            put(box, ev)
        elif cls is yaml.AliasEvent:
            if ev.anchor not in anchors:
                raise ValueError(f"alias *{_short(ev.anchor, 40)} refers to an anchor that is not defined or not "
                                 f"complete (a recursive structure){_at(ev.start_mark)}")
            value, size = anchors[ev.anchor]
            added += size
            count += size
            if added > MAX_ALIAS_NODES:
                raise ValueError(f"aliases expand to more than {MAX_ALIAS_NODES} nodes (an alias bomb?); "
                                 f"write the values out{_at(ev.start_mark)}")
            if stack and stack[-1][3] is _NOKEY and isinstance(stack[-1][0], dict):
                stack[-1][6] = False
            put(value, ev)
        elif cls is yaml.DocumentStartEvent:
            docs += 1
            if docs > 1:
                raise ValueError(f"the file holds more than one YAML document (a second '---'){_at(ev.start_mark)}")
    return root


def read_yaml(path: str | os.PathLike[str], error: type[ScenarioError] = ScenarioError) -> Any:
    """Parse a YAML file with limits: at most MAX_FILE_BYTES, MAX_DEPTH levels of nesting
    and MAX_ALIAS_NODES nodes added by aliases; duplicate keys rejected.

    A missing, unreadable, oversized or malformed file raises ``error(field="", message,
    path)``; the message gives the line and column where the YAML is at fault and never
    quotes the file's content at length.
    """
    where = str(path)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
            raise error("", f"cannot read the file: it is {kind}", where)
        if st.st_size > MAX_FILE_BYTES:
            raise error("", f"the file is {st.st_size / 2**20:.1f} MiB; a scenario may have at most "
                            f"{MAX_FILE_BYTES // 2**20} MiB", where)
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
        if len(raw) > MAX_FILE_BYTES:
            raise error("", f"the file is larger than {MAX_FILE_BYTES // 2**20} MiB, the most a scenario may have", where)
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise error("", "file not found", where) from None
    except UnicodeDecodeError as exc:
        raise error("", f"cannot read the file: not UTF-8 text (byte {exc.start})", where) from None
    except OSError as exc:
        raise error("", f"cannot read the file ({exc.__class__.__name__}: {exc.strerror or exc})", where) from None
    try:
        return _parse_limited(text)
    except ValueError as exc:
        raise error("", f"not accepted as YAML: {exc}", where) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise error("", f"not valid YAML{_at(mark)}: {_short(str(problem), 200)}", where) from None


def _short(text: str, limit: int = 80) -> str:
    """``text`` cut to ``limit`` characters (an error message must not carry a whole input)."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
        msg = f"{msg.removeprefix('Value error, ')} (got {_short(repr(err['input']))})"
    return ScenarioError(_loc_to_field(loc), msg, path)


def scenario_from_dict(data: Any, path: str | None = None, *, resources: bool = True,
                       allow_outside_meshes: bool = False) -> Scenario:
    """Validate a mapping (as read from YAML) into a :class:`Scenario`.

    ``resources``: also refuse a flight whose record would not fit in the available memory
    (see :func:`safeform.world.validate.check_record_memory`); False for a run already flown.
    ``allow_outside_meshes``: a file's meshes may lie outside its folder (see
    :func:`_resolve_mesh_files`).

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
    sc = _resolve_mesh_files(sc, path, allow_outside_meshes)
    try:
        check_semantics(sc, resources=resources)
    except ScenarioError as exc:
        raise exc.with_path(path) if path else exc
    return sc


def _resolve_mesh_files(sc: Scenario, path: str | None, allow_outside_meshes: bool = False) -> Scenario:
    """The scenario with every mesh ``file`` made absolute.

    Relative names are taken relative to the folder of the scenario file ``path``, or to
    the working directory when the scenario came from a mapping without a file. A
    scenario read from a file may only name meshes inside its own folder (or below it):
    checked on the real path, so neither ``../``, an absolute name nor a symbolic link can
    reach a file elsewhere on the machine (its content would be embedded in
    playback.html), unless ``allow_outside_meshes`` (``--allow-outside-meshes``). Whether
    the file can be read is checked when the geometry is built (:func:`check_semantics`).

    Raises:
        ScenarioError: on ``obstacles[k].file`` when the file lies outside the folder.
    """
    if not any(isinstance(o, MeshObstacle) for o in sc.obstacles):
        return sc
    base = Path(path).resolve().parent if path else Path.cwd()
    root = os.path.realpath(base)
    obstacles = []
    for k, o in enumerate(sc.obstacles):
        if isinstance(o, MeshObstacle):
            f = Path(o.file).expanduser()
            full = (f if f.is_absolute() else base / f).resolve()
            if path and not allow_outside_meshes:
                real = os.path.realpath(full)
                if os.path.commonpath([root, real]) != root:
                    raise ScenarioError(f"obstacles[{k}].file",
                                        f"{_short(o.file, 120)!r} lies outside the scenario's folder {root}; "
                                        "put the mesh beside the scenario (or below it), or pass "
                                        "--allow-outside-meshes if you trust this file", path)
            o = o.model_copy(update={"file": str(full)})
        obstacles.append(o)
    return sc.model_copy(update={"obstacles": obstacles})


def load_scenario(path: str | os.PathLike[str], *, resources: bool = True, allow_outside_meshes: bool = False) -> Scenario:
    """Read, parse and check a scenario file (keywords as in :func:`scenario_from_dict`).

    Raises:
        ScenarioError: the file is missing, not YAML, fails the schema or a semantic check.
    """
    return scenario_from_dict(read_yaml(path), str(path), resources=resources,
                              allow_outside_meshes=allow_outside_meshes)


# ---- semantic checks ----------------------------------------------------------------
