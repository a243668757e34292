"""``safeform sweep``: campaigns of runs on ``dask.distributed``, tabulated and summarised.

A sweep file (YAML, validated strictly: an unknown key is an error naming its field)::

    name: forest                      # letters, digits, _ . -
    description: ...
    base: ../head_on_swap.yaml        # a scenario file (relative to the sweep file), or
    generator:                        # a generated world (safeform.world.generate), one per run
      {kind: forest, density: 10, agents: 4, formation: wedge, spacing: 1.0, length: 30,
       yaw_max: 0, min_gap: 1.0, base: null}   # generator.base: sections to copy (default: the paper's)
    grid:                             # the cartesian product of the listed axes, or
      seeds: [0, 1]                   # planner.seed (and the world's seed when `worlds` is absent)
      worlds: [0, 1]                  # the generator's seed (generator only)
      filter: [qp, none]              # filter.kind
      protocol: [26, 2]               # planner.protocol
      tau: [0.01]                     # planner.tau, s
      gains: {gamma: [4, 8], k_rep: [0.0002]}  # planner gains: alpha gamma beta k_att k_rep d0 d_max v_min lambda
      agents: [4, 10]                 # n (generator only)
      density: [5, 10]                # generator density (generator only)
      formation: [wedge, grid]        # generator formation (generator only)
      kind: [forest, urban]           # generator kind (generator only)
      planner: [paper, optimal]       # planner.kind (any registered planner)
      t_max: [5]                      # simulation.t_max, s
      cases:                          # (grid only) axes that vary together: each case is
        - {kind: forest, density: 5}  # crossed with the other axes, e.g. 4 agents in a
        - {kind: spheres, density: 20, agents: 10, formation: grid}   # wedge, 10 in a grid
    random:                           # ... a random sample: `count` runs drawn with `seed`
      {count: 100, seed: 1, over: {<axis>: [values] | {low: a, high: b, log: false}, ...}}
    t_max: 5                          # simulation.t_max of every run (an axis t_max wins)
    overrides: {simulation: {record_every: 10}}   # sections merged into every run's scenario
    targets:                          # what the campaign must show, checked per run in the summary
      - {column: settled_over_bound, max: 1.25}          # every run: defined and <= 1.25
      - {column: planner_fallback, equals: ""}           # no fallback to another planner
      - {column: settled_time, filter: qp, rate: 0.95}   # >= 95 % of the qp runs settle

A target is a requirement on one column of the results table: a run passes it when the
column is defined (not None: ``settled_time`` None is a run that never settled) and, when
given, ``min <= value <= max`` and ``value == equals``. ``filter`` restricts it to the runs
of one filter kind; ``rate`` is the share of those runs that must pass (default 1: all).
The targets do not enter the run ids: adding or editing one re-summarises the same runs.

Each run gets an id hashed from its parameters and the sweep's fixed parts (base file
content, generator, overrides), so editing the sweep gives new ids and rerunning an
unchanged one skips the runs already done. A run builds its scenario
(``Scenario.with_overrides``), flies it (``simulate``), measures it (``summarize``) and
audits it (``audit_trajectory``; no figures); any exception is recorded in its row
(``status: error``, ``error``) and the campaign goes on.

Output folder ``DIR``: ``runs/<run_id>.json`` (one row each, written atomically as each
run completes, so a crash loses nothing), ``results.csv`` (one row per run, in plan order;
also ``results.parquet`` when pyarrow is installed), ``summary.json`` and ``summary.md``
(success rate, violation rate per filter kind and per constraint class, assembly and
arrival time quantiles), ``violation_rate.png``, ``times.png``, ``plan.json`` (every
run's id and parameters) and ``sweep.yaml`` (a copy of the file that ran).

Definitions used in the summary: a run *completed* when it raised nothing; it *violated*
when its audit found a hard violation (``audit_passed`` false); *success* = completed and
not violated. Violation rates are over completed runs, per filter kind.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import sys
import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, Union

import numpy as np
from pydantic import Field, ValidationError, model_validator

from safeform.errors import ScenarioError
from safeform.formatting import fmt_number
from safeform.world.obstacles import Strict as _Strict
from safeform.sim.trajectory import atomic_write, atomic_write_text

GainName = Literal["alpha", "gamma", "beta", "k_att", "k_rep", "d0", "d_max", "v_min", "lambda"]
GAIN_NAMES = ("alpha", "gamma", "beta", "k_att", "k_rep", "d0", "d_max", "v_min", "lambda")
HARD_CLASSES = ("velocity", "acceleration", "obstacle_clearance", "pair_separation", "communication_range")
QUANTILES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)
GENERATOR_AXES = ("worlds", "agents", "density", "formation", "kind")
#: Axes of a grid or a random sample, in the order of a run's parameters.
AXIS_NAMES = ("seeds", "worlds", "filter", "planner", "protocol", "tau", "tau_fraction", "agents", "density",
              "formation", "kind", "t_max")
NonNegative = Annotated[float, Field(ge=0)]
Positive = Annotated[float, Field(gt=0)]


class SweepError(ScenarioError):
    """A sweep file is malformed; ``str()`` is ``FILE: field: message``."""


# ---- the sweep file ---------------------------------------------------------------------


class GeneratorSpec(_Strict):
    """The generated world of every run (see :class:`safeform.world.generate.GenerateParams`)."""

    kind: Literal["forest", "urban", "spheres"]
    density: NonNegative | None = None
    agents: Annotated[int, Field(ge=1, le=1000)] = 4
    formation: Literal["line", "wedge", "grid", "ring"] = "wedge"
    spacing: Positive = 1.0
    length: Positive = 30.0
    yaw_max: NonNegative = 0.0
    min_gap: NonNegative = 1.0
    base: str | None = None


class Range(_Strict):
    """A continuous range to draw from (random sweeps): uniform, or log-uniform."""

    low: float
    high: float
    log: bool = False

    @model_validator(mode="after")
    def _ordered(self):
        if not self.high >= self.low:
            raise ValueError(f"high ({self.high}) must be >= low ({self.low})")
        if self.log and not self.low > 0:
            raise ValueError("a log range needs low > 0")
        return self


class IntRange(_Strict):
    """A range of integers to draw from, both ends included (random sweeps: seeds, worlds, agents)."""

    low: int
    high: int

    @model_validator(mode="after")
    def _ordered(self):
        if not self.high >= self.low:
            raise ValueError(f"high ({self.high}) must be >= low ({self.low})")
        return self


#: A fraction of the delay bound: validate refuses tau at or beyond it.
Fraction = Annotated[float, Field(ge=0, lt=1)]


_T = TypeVar("_T")
#: A list with at least one value (an axis).
NonEmpty = Annotated[list[_T], Field(min_length=1)]


class Case(_Strict):
    """One combination of generator axes that vary together in a grid's ``cases``."""

    agents: Annotated[int, Field(ge=1, le=1000)] | None = None
    density: NonNegative | None = None
    formation: Literal["line", "wedge", "grid", "ring"] | None = None
    kind: Literal["forest", "urban", "spheres"] | None = None


class Axes(_Strict):
    """The axes of a grid: each a non-empty list of values."""

    seeds: NonEmpty[int] | None = None
    worlds: NonEmpty[int] | None = None
    filter: NonEmpty[str] | None = None
    protocol: NonEmpty[Literal[2, 3, 4, 5, 26]] | None = None
    tau: NonEmpty[NonNegative] | None = None
    tau_fraction: NonEmpty[Fraction] | None = None
    gains: dict[GainName, NonEmpty[float]] | None = None
    agents: NonEmpty[Annotated[int, Field(ge=1, le=1000)]] | None = None
    density: NonEmpty[NonNegative] | None = None
    formation: NonEmpty[Literal["line", "wedge", "grid", "ring"]] | None = None
    kind: NonEmpty[Literal["forest", "urban", "spheres"]] | None = None
    planner: NonEmpty[str] | None = None
    t_max: NonEmpty[Positive] | None = None
    cases: NonEmpty[Case] | None = None


FloatAxis = Union[NonEmpty[float], Range]


class RandomAxes(_Strict):
    """The axes of a random sample: a list to choose from, or (floats) a Range."""

    seeds: NonEmpty[int] | IntRange | None = None
    worlds: NonEmpty[int] | IntRange | None = None
    filter: NonEmpty[str] | None = None
    protocol: NonEmpty[Literal[2, 3, 4, 5, 26]] | None = None
    tau: FloatAxis | None = None
    tau_fraction: NonEmpty[Fraction] | Range | None = None
    gains: dict[GainName, FloatAxis] | None = None
    agents: NonEmpty[Annotated[int, Field(ge=1, le=1000)]] | IntRange | None = None
    density: FloatAxis | None = None
    formation: NonEmpty[Literal["line", "wedge", "grid", "ring"]] | None = None
    kind: NonEmpty[Literal["forest", "urban", "spheres"]] | None = None
    planner: NonEmpty[str] | None = None
    t_max: FloatAxis | None = None


class RandomSpec(_Strict):
    """``count`` runs, each axis drawn independently with ``numpy.random.default_rng(seed)``."""

    count: Annotated[int, Field(ge=1, le=100_000)]
    seed: int = 0
    over: RandomAxes


class Target(_Strict):
    """A requirement on one column of the results table (see the module docstring)."""

    column: Annotated[str, Field(min_length=1)]
    min: float | None = None
    max: float | None = None
    equals: bool | float | str | None = None
    filter: str | None = None
    rate: Annotated[float, Field(gt=0, le=1)] = 1.0

    def passes(self, row: dict) -> bool:
        """Whether one completed run's row meets the target."""
        v = row.get(self.column)
        if v is None:
            return False
        if self.equals is not None:
            return bool(v == self.equals)
        try:
            x = float(v)
        except (TypeError, ValueError):
            return False
        return (self.min is None or x >= self.min) and (self.max is None or x <= self.max)

    def describe(self) -> str:
        """The target in words, e.g. ``settled_over_bound <= 1.25 (qp runs, all)``."""
        if self.equals is not None:
            cond = f"{self.column} == {self.equals!r}"
        elif self.min is not None and self.max is not None:
            cond = f"{self.min:g} <= {self.column} <= {self.max:g}"
        elif self.max is not None:
            cond = f"{self.column} <= {self.max:g}"
        elif self.min is not None:
            cond = f"{self.column} >= {self.min:g}"
        else:
            cond = f"{self.column} defined"
        share = "all" if self.rate >= 1 else f">= {self.rate:.0%}"
        return f"{cond} ({self.filter + ' runs' if self.filter else 'every run'}, {share})"


class SweepSpec(_Strict):
    """A whole sweep file (see the module docstring)."""

    name: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")]
    description: str = ""
    base: str | None = None
    generator: GeneratorSpec | None = None
    grid: Axes | None = None
    random: RandomSpec | None = None
    t_max: Positive | None = None
    t_max_over_bound: Positive | None = None
    overrides: dict[Literal["limits", "planner", "simulation", "filter"], dict[str, Any]] = {}
    targets: list[Target] = []


# ---- the plan -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One run, everything a worker needs (no file access: the base scenario travels as a dict).

    Attributes:
        run_id: stable id (hash of ``params`` and the sweep's fixed parts).
        index: position in the plan.
        params: the swept values of this run (axis name -> value; ``gains`` a dict).
        base: the base scenario as a dict (file sweeps), else None.
        generator: the generator spec as a dict (generator sweeps), else None.
        generator_base: sections the generator copies (dict), or None for the paper's.
        overrides: sections merged into the scenario before the axes.
        t_max: the sweep's t_max (an axis t_max wins), or None.
        t_max_over_bound: t_max as a multiple of the run's own stopping bound
            (``analysis.bounds``' arrival_stop), or None.
    """

    run_id: str
    index: int
    params: dict
    base: dict | None
    generator: dict | None
    generator_base: dict | None
    overrides: dict
    t_max: float | None
    t_max_over_bound: float | None = None


@dataclass
class Sweep:
    """A parsed sweep file and its plan."""

    path: Path
    spec: SweepSpec
    runs: list[RunSpec]
    text: str


def _field_of(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str) and (part.startswith(("list[", "function-", "Range", "tagged-union", "literal")) or "[" in part):
            continue  # union member names pydantic inserts
        else:
            out += ("." if out else "") + str(part)
    return out or "<top level>"


def _validation_error(exc: ValidationError, where: str) -> SweepError:
    rank = {"extra_forbidden": 0, "value_error": 1}  # a Range's own check beats "not a list"
    errors = sorted(exc.errors(), key=lambda e: rank.get(e["type"], 2))
    err = errors[0]
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key (see the keys in safeform/sweep.py's docstring or scenarios/sweeps/smoke.yaml)"
    elif err["type"] == "missing":
        msg = "required field is missing"
    elif "input" in err:
        msg = f"{msg.removeprefix('Value error, ')} (got {err['input']!r})"
    return SweepError(_field_of(err["loc"]), msg, where)


def _fingerprint(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def _grid_points(axes: Axes) -> list[dict]:
    names, values = [], []
    for name in AXIS_NAMES:
        v = getattr(axes, name)
        if v is not None:
            names.append(name)
            values.append(list(v))
    gains = axes.gains or {}
    for g, vals in gains.items():
        names.append(f"gains.{g}")
        values.append(list(vals))
    points = [dict(zip(names, combo)) for combo in itertools.product(*values)] if names else [{}]
    if axes.cases:
        cases = [c.model_dump(exclude_none=True) for c in axes.cases]
        # (load_sweep refuses a case key that is also an axis: which value would win?)
        points = [{**case, **pt} for case in cases for pt in points]
    return points


def _draw(rng: np.random.Generator, axis) -> Any:
    if isinstance(axis, IntRange):
        return int(rng.integers(axis.low, axis.high + 1))
    if isinstance(axis, Range):
        if axis.log:
            return float(math.exp(rng.uniform(math.log(axis.low), math.log(axis.high))))
        return float(rng.uniform(axis.low, axis.high))
    v = axis[int(rng.integers(len(axis)))]
    return v.item() if hasattr(v, "item") else v


def _random_points(spec: RandomSpec) -> list[dict]:
    rng = np.random.default_rng(spec.seed)
    over = spec.over
    out = []
    for _ in range(spec.count):
        pt = {}
        for name in AXIS_NAMES:
            axis = getattr(over, name)
            if axis is not None:
                pt[name] = _draw(rng, axis)
        for g, axis in (over.gains or {}).items():
            pt[f"gains.{g}"] = _draw(rng, axis)
        out.append(pt)
    return out


def _params(point: dict) -> dict:
    """Axis names (plural in the file) -> run parameters."""
    ren = {"seeds": "seed", "worlds": "world"}
    out: dict[str, Any] = {}
    gains = {}
    for k, v in point.items():
        if k.startswith("gains."):
            gains[k[6:]] = v
        else:
            out[ren.get(k, k)] = v
    if gains:
        out["gains"] = gains
    return out


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file and expand its plan.

    Raises:
        SweepError: ``FILE: field: message`` for a missing file, bad YAML, an unknown key,
            a bad value, or axes that do not fit the sweep's kind (e.g. ``grid.worlds``
            without a generator).
    """
    from safeform.world.scenario import load_scenario, read_yaml

    p = Path(path)
    where = str(path)
    data = read_yaml(p, SweepError)
    text = p.read_text(encoding="utf-8")  # kept verbatim beside the results
    if not isinstance(data, dict):
        raise SweepError("", "a sweep file is a YAML mapping (name, base or generator, grid or random, ...)", where)
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise _validation_error(exc, where) from None
    if (spec.base is None) == (spec.generator is None):
        raise SweepError("generator" if spec.base else "base", "give exactly one of 'base' (a scenario file) and "
                         "'generator' (a generated world)", where)
    if (spec.grid is None) == (spec.random is None):
        raise SweepError("random" if spec.grid else "grid", "give exactly one of 'grid' (a cartesian product) and "
                         "'random' (a sample)", where)
    axes_name = "grid" if spec.grid is not None else "random.over"
    axes: Axes | RandomAxes
    if spec.grid is not None:
        axes = spec.grid
    else:
        assert spec.random is not None  # exactly one of grid and random, checked above
        axes = spec.random.over
    if spec.base is not None:
        for a in GENERATOR_AXES + ("cases",):
            if getattr(axes, a, None) is not None:
                raise SweepError(f"{axes_name}.{a}", "needs a 'generator': a base scenario file is one fixed world "
                                 "with fixed agents", where)

    def resolve(rel: str, fieldname: str) -> dict:
        f = Path(rel)
        if not f.is_absolute():
            f = p.parent / f
        try:
            sc = load_scenario(f)
        except ScenarioError as exc:
            raise SweepError(fieldname, f"cannot use {rel!r}: {exc}", where) from None
        return sc.model_dump(by_alias=True, mode="json")

    base = resolve(spec.base, "base") if spec.base else None
    gen = spec.generator.model_dump(mode="json") if spec.generator else None
    gen_base = None
    if gen is not None and gen.get("base"):
        gen_base = resolve(gen["base"], "generator.base")
    for section, values in spec.overrides.items():
        if section == "simulation" and "t_max" in values and spec.t_max is not None:
            raise SweepError("overrides.simulation.t_max", "t_max is given twice (also at the top level)", where)
    if spec.t_max is not None and spec.t_max_over_bound is not None:
        raise SweepError("t_max_over_bound", "give t_max or t_max_over_bound, not both", where)
    if spec.t_max_over_bound is not None and getattr(axes, "t_max", None) is not None:
        raise SweepError(f"{axes_name}.t_max", "t_max is an axis and t_max_over_bound is set: which one wins?", where)
    from safeform.registry import FILTERS

    if axes.filter is not None:
        for k, name in enumerate(axes.filter):
            if name not in FILTERS:
                raise SweepError(f"{axes_name}.filter[{k}]", f"unknown filter {name!r}; registered: "
                                 f"{', '.join(FILTERS.names())}", where)
    for k, target in enumerate(spec.targets):
        known = set(ROW_COLUMNS) | {f"{pre}_{c}" for pre in ("viol", "margin") for c in HARD_CLASSES} | {"seed", "world"} | set(AXIS_NAMES)
        if target.column not in known and not target.column.startswith("gain_"):
            raise SweepError(f"targets[{k}].column", f"unknown column {target.column!r}; a target reads one column "
                             "of results.csv (e.g. settled_over_bound, settled_time, audit_passed, planner_fallback)",
                             where)
        if target.filter is not None and target.filter not in FILTERS:
            raise SweepError(f"targets[{k}].filter", f"unknown filter {target.filter!r}", where)
    if spec.t_max_over_bound is not None and "t_max" in spec.overrides.get("simulation", {}):
        raise SweepError("overrides.simulation.t_max", "t_max_over_bound sets every run's t_max: give one of them",
                         where)
    if axes.tau_fraction is not None and "tau" in spec.overrides.get("planner", {}):
        raise SweepError("overrides.planner.tau", f"{axes_name}.tau_fraction sets every run's tau: give one of them",
                         where)
    agents = getattr(axes, "agents", None)
    if isinstance(agents, IntRange) and not (1 <= agents.low and agents.high <= 1000):
        raise SweepError(f"{axes_name}.agents", "a range of agents lies within [1, 1000]", where)
    if axes.tau is not None and axes.tau_fraction is not None:
        raise SweepError(f"{axes_name}.tau_fraction", "give tau or tau_fraction (of the delay bound), not both", where)
    if isinstance(axes.tau_fraction, Range) and not (axes.tau_fraction.low >= 0 and axes.tau_fraction.high < 1):
        raise SweepError(f"{axes_name}.tau_fraction", "a fraction of the delay bound lies in [0, 1): validate refuses "
                         "tau at or beyond the bound", where)

    if spec.grid is not None and spec.grid.cases:
        for k, case in enumerate(spec.grid.cases):
            for key in case.model_dump(exclude_none=True):
                if getattr(spec.grid, key) is not None:
                    raise SweepError(f"grid.cases[{k}].{key}", f"{key} is also an axis of the grid; give it in one "
                                     "place", where)
    points = _grid_points(spec.grid) if spec.grid is not None else _random_points(spec.random)  # type: ignore[arg-type]
    fixed = (base, gen, gen_base, spec.overrides, spec.t_max) + (
        (spec.t_max_over_bound,) if spec.t_max_over_bound is not None else ())  # ids of older sweeps unchanged
    runs: list[RunSpec] = []
    seen: dict[str, int] = {}
    for i, pt in enumerate(points):
        params = _params(pt)
        rid = "r" + _fingerprint(params, fixed)[:12]
        if rid in seen:  # a random sample may draw the same point twice: run it once
            continue
        seen[rid] = i
        runs.append(RunSpec(rid, len(runs), params, base, gen, gen_base, copy.deepcopy(spec.overrides), spec.t_max,
                            spec.t_max_over_bound))
    return Sweep(p, spec, runs, text)


# ---- one run ----------------------------------------------------------------------------------

#: The columns of a run's row besides the swept parameters and the per-class ``viol_*`` /
#: ``margin_*`` (see :func:`run_one`).
ROW_COLUMNS = ("run_id", "index", "status", "error", "worker", "code", "scenario", "filter", "planner", "protocol",
               "tau", "seed", "world", "agents", "obstacles", "t_max", "record_every", "arrival_lower_bound",
               "tau_bound", "tau_over_bound", "assembly_time", "arrival_time", "settled_time", "stopping_bound",
               "settled_over_bound", "planner_fallback", "planner_converged", "duration", "min_obstacle_clearance",
               "min_pair_distance", "max_pair_distance", "peak_axis_speed", "peak_axis_acceleration", "deadlocks",
               "diverged", "audit_passed", "hard_violations", "uncertified_steps", "fallback_steps",
               "sim_wall_time", "rtf", "wall_time")


def build_scenario(run: RunSpec):
    """The scenario of one run: base (or generated world), then overrides, then the axes.

    Raises:
        ScenarioError, GenerateError: the run's parameters give no valid scenario.
    """
    from safeform.world.generate import GenerateParams, generate_scenario
    from safeform.world.scenario import scenario_from_dict

    p = run.params
    if run.generator is not None:
        g = run.generator
        gp = GenerateParams(kind=p.get("kind", g["kind"]), seed=int(p.get("world", p.get("seed", 0))),
                            density=p.get("density", g["density"]), agents=int(p.get("agents", g["agents"])),
                            formation=p.get("formation", g["formation"]), spacing=g["spacing"],
                            length=g["length"], yaw_max=g["yaw_max"], min_gap=g["min_gap"])
        sc = scenario_from_dict(generate_scenario(gp, run.generator_base))
    else:
        sc = scenario_from_dict(copy.deepcopy(run.base))
    over: dict[str, dict] = {k: dict(v) for k, v in run.overrides.items()}
    planner = over.setdefault("planner", {})
    if "planner" in p:
        planner["kind"] = str(p["planner"])
    if "seed" in p:
        planner["seed"] = int(p["seed"])
    if "protocol" in p:
        planner["protocol"] = int(p["protocol"])
    if "tau" in p:
        planner["tau"] = float(p["tau"])
    for g, v in p.get("gains", {}).items():
        planner[g] = float(v)
    if "filter" in p:
        over.setdefault("filter", {})["kind"] = p["filter"]
    t_max = p.get("t_max", run.t_max)
    if t_max is not None:
        over.setdefault("simulation", {})["t_max"] = float(t_max)
    over = {k: v for k, v in over.items() if v}
    sc = sc.with_overrides(**over) if over else sc
    # the axes defined relative to the run's own scenario: tau as a fraction of the delay
    # bound validate checks (of the gains, graph and planner above), t_max as a multiple
    # of the stopping bound (of its limits, start and goal)
    late: dict[str, dict] = {}
    if "tau_fraction" in p:
        from safeform.world.validate import delay_bound

        bound, dt = delay_bound(sc).value, float(sc.simulation.dt)
        # rounded down to whole control periods (the delay is a whole number of steps)
        steps = math.floor(float(p["tau_fraction"]) * bound / dt + 1e-9) if math.isfinite(bound) else 0
        late["planner"] = {"tau": steps * dt}
    if run.t_max_over_bound is not None:
        from safeform.analysis.bounds import lower_bounds

        late["simulation"] = {"t_max": float(run.t_max_over_bound) * float(lower_bounds(sc).arrival_stop)}
    return sc.with_overrides(**late) if late else sc


def run_scenario_text(path: str | Path, index: int) -> tuple[str, RunSpec]:
    """The scenario one run of a sweep flies, as scenario YAML (``safeform plan`` reads it),
    and the run: ``index`` is the run's position in the sweep's plan (``index`` in
    results.csv and plan.json). The file is the one the worker builds
    (:func:`build_scenario`: world, overrides, tau and t_max of that run).

    Raises:
        SweepError: the sweep file is malformed, or it has no run ``index``.
    """
    from safeform.sim.runfolder import scenario_yaml

    sweep = load_sweep(path)
    got = [r for r in sweep.runs if r.index == index]
    if not got:
        raise SweepError("--scenario", f"the sweep plans runs 0-{len(sweep.runs) - 1}; there is no run {index}",
                         str(path))
    run = got[0]
    sc = build_scenario(run)
    return scenario_yaml(sc, source=f"{path}, run {index} ({run.run_id})"), run


def _audited_clearance(rep, n_obstacles: int) -> float | None:
    """Least distance from a QUAV's safety sphere to an obstacle surface, m (the audit's
    exact python-fcl margin, at the samples and along the swept steps); None without obstacles."""
    if not n_obstacles:
        return None
    c = rep.constraint("obstacle_clearance")
    between = c.between_samples.get("worst_margin")
    return float(min(c.worst_margin, between if between is not None else math.inf))


def _one_line(exc: BaseException, limit: int = 500) -> str:
    text = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _param_columns(run: RunSpec) -> dict:
    row: dict[str, Any] = {}
    for k, v in run.params.items():
        if k == "gains":
            for g, x in v.items():
                row[f"gain_{g}"] = x
        else:
            row[k] = v
    return row


def planner_converged(planner: object) -> bool | None:
    """Did the planner's first solve converge? True or False for a planner that reports
    its solve (``plan_info['initial']['converged']``: the optimal planner; False for a
    feasible point taken at IPOPT's limit, a solve that failed or a problem that could not
    be built), None for one that solves nothing (the paper's, the MPC)."""
    info = getattr(planner, "plan_info", None)
    if not isinstance(info, dict) or "initial" not in info:
        return None
    first = info["initial"]
    if first is None:
        return False  # the problem could not be built: nothing converged
    return bool(first["converged"]) if isinstance(first, dict) and "converged" in first else None


def run_one(run: RunSpec) -> dict:
    """Build, simulate, summarise and audit one run; return its flat row (never raises).

    Row keys: run_id, index, status (``ok`` | ``error``), error, the swept parameters,
    the effective scenario values (scenario, filter, planner, protocol, tau, seed, agents,
    obstacles, t_max, record_every), assembly_time, arrival_time, settled_time (s, None =
    never), stopping_bound (s, ``analysis.bounds``' arrival_stop, a lower bound of
    settled_time), settled_over_bound, planner_fallback (why a planner fell back to
    another, e.g. ``optimal`` to the paper's; empty when it did not), planner_converged
    (see :func:`planner_converged`), duration (s), min_obstacle_clearance (the audit's: distance to the surface - R_S, also
    between samples), min_pair_distance, max_pair_distance (m, at the samples),
    peak_axis_speed (m/s), peak_axis_acceleration (m/s^2), viol_<class> (violating samples
    plus violating steps between samples, per hard class), margin_<class> (the audit's worst
    margin to that limit, at the samples and between them; negative = violated; None where
    the class has nothing to check), tau_bound (s, validate's delay bound of the protocol
    that flies), tau_over_bound, audit_passed, hard_violations
    (``;``-joined), uncertified_steps, fallback_steps, sim_wall_time, wall_time (s, the
    whole run with the audit), rtf (simulated s per wall s of the loop), worker,
    arrival_lower_bound (s, the earliest arrival the limits allow, ``bounds.arrival_pass``).
    """
    from planners import make_planner
    from safeform.analysis.audit import audit_trajectory
    from safeform.analysis.bounds import lower_bounds
    from safeform.analysis.metrics import summarize
    from safeform.sim.loop import simulate

    t0 = time.perf_counter()
    row: dict[str, Any] = {"run_id": run.run_id, "index": run.index, "status": "ok", "error": ""}
    row.update(_param_columns(run))
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    try:
        sc = build_scenario(run)
        row.update(scenario=sc.name, filter=sc.filter.kind, planner=sc.planner.kind, protocol=sc.planner.protocol,
                   tau=sc.planner.tau,
                   seed=sc.planner.seed, agents=sc.n, obstacles=len(sc.obstacles), t_max=sc.simulation.t_max,
                   record_every=int(getattr(sc.simulation, "record_every", 1)))
        row["arrival_lower_bound"] = float(lower_bounds(sc).arrival_pass)  # s: no flight within the limits arrives before
        from safeform.world.validate import delay_bound

        tb = float(delay_bound(sc).value)
        row.update(tau_bound=tb if math.isfinite(tb) else None,
                   tau_over_bound=sc.planner.tau / tb if math.isfinite(tb) and tb > 0 else None)
        planner = make_planner(sc)
        res = simulate(sc, planner=planner)
        summary = summarize(res.trajectory, sc)
        rep = audit_trajectory(res.trajectory, sc, run.run_id)
        bound = lower_bounds(sc).arrival_stop
        settled = summary.settled_time
        row.update(
            assembly_time=summary.assembly_time,
            arrival_time=res.arrival_time,  # the loop's own step, exact also with record_every > 1
            settled_time=settled,
            stopping_bound=bound,
            settled_over_bound=None if settled is None or bound <= 0 else settled / bound,
            planner_fallback=str(getattr(planner, "fallback_reason", None) or ""),
            planner_converged=planner_converged(planner),
            duration=summary.duration,
            min_obstacle_clearance=_audited_clearance(rep, len(sc.obstacles)),
            min_pair_distance=summary.min_pair_distance,
            max_pair_distance=summary.max_pair_distance,
            peak_axis_speed=summary.peak_axis_speed,
            peak_axis_acceleration=summary.peak_axis_acceleration,
            # episodes of an agent held still by its rows (qp-distributed reports them)
            deadlocks=_deadlock_count(res.filter_info),
        )
        for c in rep.constraints:
            if c.hard:
                row[f"viol_{c.name}"] = int(c.violating_samples) + int(c.between_samples.get("steps_violating", 0))
                margins = [float(m) for m in (c.worst_margin, c.between_samples.get("worst_margin")) if m is not None]
                worst = -math.inf if any(math.isnan(m) for m in margins) else min(margins)
                # +inf: nothing to check (no obstacle, no pair): None. -inf (a diverged
                # state) cannot be written as a number: the row's `diverged` says it
                row[f"margin_{c.name}"] = worst if math.isfinite(worst) else None
        row["diverged"] = "finite_state" in rep.hard_violations
        row.update(
            audit_passed=bool(rep.passed),
            hard_violations=";".join(rep.hard_violations),
            uncertified_steps=int(res.uncertified_steps),
            fallback_steps=int(res.fallback_steps),
            sim_wall_time=float(res.wall_time),
            rtf=float(res.real_time_factor),
        )
    except Exception as exc:  # noqa: BLE001 - a failed run is a result, recorded with its error
        row["status"] = "error"
        row["error"] = _one_line(exc)
    row["wall_time"] = time.perf_counter() - t0
    return _clean(row)


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# ---- the campaign -----------------------------------------------------------------------------


@dataclass
class SweepResult:
    """What ``run_sweep`` did.

    Attributes:
        out: the campaign folder.
        planned: runs in the plan.
        skipped: runs already done before this call (resumed).
        ran: runs executed in this call.
        failed: rows with status ``error`` in the whole table.
        rows: the whole table (plan order).
        summary: the summary.json content.
    """

    out: Path
    planned: int
    skipped: int
    ran: int
    failed: int
    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def _done_rows(runs_dir: Path, ids: set[str], retry_errors: bool = False) -> dict[str, dict]:
    """The rows already recorded under ``runs_dir`` for the runs ``ids``, by run id; with
    ``retry_errors`` the rows whose status is ``error`` (the run raised) are left out, so
    those runs are run again."""
    out = {}
    if runs_dir.is_dir():
        for f in runs_dir.glob("r*.json"):
            try:
                row = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue  # unreadable (cannot happen with atomic writes): run it again
            if row.get("run_id") in ids and not (retry_errors and row.get("status") == "error"):
                out[row["run_id"]] = row
    return out


def run_sweep(path: str | Path, out: str | Path | None = None, client=None, scheduler: str | None = None,
              workers: int = 2, progress: bool = True, retry_errors: bool = False,
              summarize_only: bool = False) -> SweepResult:
    """Run (or resume) a sweep and write its table, summary and plots.

    Args:
        path: the sweep YAML file.
        out: campaign folder (default ``sweeps/<name>``).
        client: an existing ``distributed.Client`` to submit to (tests); else one is made:
            connected to ``scheduler`` if given, otherwise on a ``LocalCluster`` of
            ``workers`` processes with one thread each. A client made here is closed here.
        progress: show a rich progress bar.
        retry_errors: run again the runs whose recorded row has status ``error``
            (otherwise every recorded row counts as done).
        summarize_only: run nothing; rewrite the outputs from the rows already recorded
            (``out`` must hold some).

    Raises:
        SweepError: the sweep file is malformed.
    """
    sweep = load_sweep(path)
    out = Path(out) if out else Path("sweeps") / sweep.spec.name
    runs_dir = out / "runs"
    if summarize_only:
        done = _done_rows(runs_dir, {r.run_id for r in sweep.runs})
        if not done:
            from safeform.errors import UsageError

            raise UsageError(f"--summarize: {runs_dir} holds no run of this sweep")
        rows = [done[r.run_id] for r in sweep.runs if r.run_id in done]
        atomic_write_text(out / "sweep.yaml", sweep.text)  # the targets summarised are this file's
        summary = write_outputs(out, sweep, rows)
        return SweepResult(out, len(sweep.runs), len(rows), 0, sum(r["status"] != "ok" for r in rows), rows, summary)
    runs_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "sweep.yaml", sweep.text)
    atomic_write_text(out / "plan.json", json.dumps(
        [{"run_id": r.run_id, "index": r.index, "params": r.params} for r in sweep.runs], indent=1) + "\n")
    ids = {r.run_id for r in sweep.runs}
    done = _done_rows(runs_dir, ids, retry_errors)
    todo = [r for r in sweep.runs if r.run_id not in done]
    skipped = len(sweep.runs) - len(todo)

    if todo:
        own = None
        if client is None:
            from distributed import Client, LocalCluster

            if scheduler:
                own = client = Client(scheduler)
            else:
                import logging

                cluster = _local_cluster(LocalCluster, workers, logging.ERROR)
                own = client = Client(cluster)
        from safeform.workflows.provenance import source_revision

        code = source_revision("+dirty")  # which code flew these runs, on every row
        try:
            _execute(client, todo, runs_dir, done, progress, sweep.spec.name, code)
        except KeyboardInterrupt:
            # the table and summary of the runs finished so far, marked partial
            write_outputs(out, sweep, [done[r.run_id] for r in sweep.runs if r.run_id in done])
            raise
        finally:
            if own is not None:
                cluster = getattr(own, "cluster", None)
                own.close()
                if cluster is not None:
                    cluster.close()
    rows = [done[r.run_id] for r in sweep.runs if r.run_id in done]
    summary = write_outputs(out, sweep, rows)
    return SweepResult(out, len(sweep.runs), skipped, len(todo), sum(r["status"] != "ok" for r in rows), rows, summary)


def _local_cluster(LocalCluster, workers: int, log_level: int):
    """A LocalCluster whose worker processes ignore SIGINT (the disposition is inherited
    when they are started): Ctrl-C then reaches this process alone, which closes the
    cluster, instead of printing a traceback from every worker."""
    import signal
    import threading

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        return LocalCluster(n_workers=max(1, int(workers)), threads_per_worker=1, processes=True,
                            dashboard_address=None, silence_logs=log_level)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)


def _execute(client, todo: list[RunSpec], runs_dir: Path, done: dict, progress: bool, name: str,
             code: str = "unknown") -> None:
    from distributed import as_completed
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    futures = {client.submit(run_one, r, key=f"safeform-{name}-{r.run_id}", pure=False): r for r in todo}
    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[failed]} failed, {task.fields[violated]} violated"),
                   TimeElapsedColumn(), TimeRemainingColumn(), disable=not progress, transient=False)
    failed = violated = 0
    with bar:
        task = bar.add_task(name, total=len(todo), failed=0, violated=0)
        for fut in as_completed(list(futures)):
            r = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - the worker died (killed, lost): record it
                row = {"run_id": r.run_id, "index": r.index, "status": "error", "error": _one_line(exc),
                       **_param_columns(r)}
            row["code"] = code
            atomic_write_text(runs_dir / f"{r.run_id}.json", json.dumps(row, indent=1) + "\n")
            done[r.run_id] = row
            failed += row["status"] != "ok"
            violated += row.get("audit_passed") is False
            bar.update(task, advance=1, failed=failed, violated=violated)
            fut.release()


# ---- outputs ------------------------------------------------------------------------------------


def _columns(rows: list[dict]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def write_table(out: Path, rows: list[dict]) -> list[Path]:
    """``results.csv`` (always) and ``results.parquet`` (when pyarrow is installed)."""
    cols = _columns(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    atomic_write_text(out / "results.csv", buf.getvalue())
    written = [out / "results.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    table = pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in rows])
    atomic_write(out / "results.parquet", lambda fh: pq.write_table(table, fh))
    written.append(out / "results.parquet")
    return written


def distribution(values) -> dict:
    """count (defined values), never (None values), mean and the QUANTILES of a list."""
    defined = np.array([v for v in values if v is not None], dtype=float)
    out: dict[str, Any] = {"count": int(defined.size), "never": int(sum(v is None for v in values))}
    if defined.size:
        out["mean"] = float(defined.mean())
        out["quantiles"] = {f"q{int(q * 100):02d}": float(np.quantile(defined, q)) for q in QUANTILES}
    else:
        out["mean"] = None
        out["quantiles"] = {f"q{int(q * 100):02d}": None for q in QUANTILES}
    return out


def check_targets(rows: list[dict], targets: list[Target], plan: list[dict] | None = None) -> list[dict]:
    """Each target against the rows: the runs it applies to (a run that raised fails every
    target), how many pass, how many must (``rate`` of the planned runs it applies to),
    whether it is met, and the failing runs (index, run_id, value).

    ``plan``: every planned run's parameters (default: the rows are the whole plan). While
    runs are missing, ``met`` is True once enough have passed, False once too many have
    failed for the rest to make up, and None (not yet known) in between.
    """
    out = []
    for t in targets:
        rs = [r for r in rows if t.filter is None or r.get("filter") == t.filter]
        ok = [r["status"] == "ok" and t.passes(r) for r in rs]
        planned = len(rs)
        if plan is not None:  # a plan entry without a filter parameter flies the base's filter: it matches
            planned = max(planned, sum(t.filter is None or p.get("filter", t.filter) == t.filter for p in plan))
        need = math.ceil(t.rate * planned - 1e-9)
        passed, remaining = int(sum(ok)), planned - len(rs)
        met = True if passed >= need else (False if passed + remaining < need else None)
        out.append({"target": t.describe(), "column": t.column, "filter": t.filter, "rate": t.rate,
                    "runs": len(rs), "planned": planned, "passed": passed, "required": need, "met": met,
                    "failing": [{"index": r.get("index"), "run_id": r.get("run_id"), "value": r.get(t.column)}
                                for r, good in zip(rs, ok) if not good]})
    return out


def summarize_rows(rows: list[dict]) -> dict:
    """The summary.json content (see the module docstring for the definitions)."""
    ok = [r for r in rows if r["status"] == "ok"]
    n = len(rows)

    def rate(num: int, den: int) -> float | None:
        return num / den if den else None

    per_filter = {kind: _group_summary([r for r in rows if r.get("filter") == kind])
                  for kind in sorted({f for f in (r.get("filter") for r in rows) if f})}
    split = {}
    for key in SPLIT_KEYS:
        values = sorted({v for v in (r.get(key) for r in rows) if v is not None})
        if 1 < len(values) <= MAX_SPLIT_VALUES:  # a random axis: every run its own value
            split[key] = {str(v): {kind: _group_summary([r for r in rows if r.get(key) == v and r.get("filter") == kind])
                                   for kind in per_filter} for v in values}
    t_max = sorted({v for v in (r.get("t_max") for r in ok) if v is not None})
    bounds = [v for v in (r.get("arrival_lower_bound") for r in ok) if v is not None]
    success = [r for r in ok if r.get("audit_passed") is True]
    return {
        "runs": n,
        "completed": len(ok),
        "failed": n - len(ok),
        "success": len(success),
        "success_rate": rate(len(success), n),
        "completion_rate": rate(len(ok), n),
        "violation_rate": rate(sum(r.get("audit_passed") is False for r in ok), len(ok)),
        "per_filter": per_filter,
        "split": split,
        "t_max_values": t_max,
        "arrival_lower_bound": {"min": min(bounds), "max": max(bounds)} if bounds else None,
        "assembly_time": distribution([r.get("assembly_time") for r in ok]),
        "arrival_time": distribution([r.get("arrival_time") for r in ok]),
        "settled_time": distribution([r.get("settled_time") for r in ok]),
        "settled_over_bound": distribution([r.get("settled_over_bound") for r in ok]),
        "wall_time_total_s": float(sum(r.get("wall_time") or 0.0 for r in rows)),
        "wall_time_per_run_s": distribution([r.get("wall_time") for r in rows]),
        "rtf": distribution([r.get("rtf") for r in ok]),
        # runs per revision of the code that flew them ("not recorded": rows of older sweeps)
        "code": {c: sum(str(r.get("code") or "not recorded") == c for r in rows)
                 for c in sorted({str(r.get("code") or "not recorded") for r in rows})},
        "errors": [{"run_id": r["run_id"], "error": r["error"]} for r in rows if r["status"] != "ok"][:50],
        "definitions": {
            "completed": "the run raised nothing",
            "violated": "the audit found a hard violation (audit_passed false)",
            "success": "completed and not violated",
            "violation_rate": "violated / completed (per filter kind in per_filter)",
            "times": "s; 'never' counts completed runs where the event did not happen within t_max",
            "uncertified steps": "control steps on which the filter could not certify every safety row at once "
                                 "(it used slack or fell back to braking); a note on the filter, not a violation: "
                                 "the audit judges the trajectory",
        },
    }


#: Swept parameters the summary splits its per-filter table by (when a sweep varies them
#: over at most MAX_SPLIT_VALUES values: a random sample's continuous axes are not split).
SPLIT_KEYS = ("density", "agents", "formation", "tau", "t_max", "kind")
MAX_SPLIT_VALUES = 12


def _group_summary(allk: list[dict]) -> dict:
    """The per-filter numbers of summary.json over the rows ``allk`` (one filter kind)."""

    def rate(num: int, den: int) -> float | None:
        return num / den if den else None

    rs = [r for r in allk if r["status"] == "ok"]
    viol = [r for r in rs if r.get("audit_passed") is False]
    return {
        "runs": len(allk),
        "completed": len(rs),
        "failed": len(allk) - len(rs),
        "violated": len(viol),
        "violation_rate": rate(len(viol), len(rs)),
        "violation_rate_per_class": {c: rate(sum((r.get(f"viol_{c}") or 0) > 0 for r in rs), len(rs))
                                     for c in HARD_CLASSES},
        "arrival_rate": rate(sum(r.get("arrival_time") is not None for r in rs), len(rs)),
        "settled": int(sum(r.get("settled_time") is not None for r in rs)),
        "settled_rate": rate(sum(r.get("settled_time") is not None for r in rs), len(rs)),
        "settled_time": distribution([r.get("settled_time") for r in rs]),
        "settled_over_bound": distribution([r.get("settled_over_bound") for r in rs]),
        "worst_margin": {c: _least([r.get(f"margin_{c}") for r in rs]) for c in HARD_CLASSES},
        "diverged": int(sum(bool(r.get("diverged")) for r in rs)),
        "assembly_time": distribution([r.get("assembly_time") for r in rs]),
        "arrival_time": distribution([r.get("arrival_time") for r in rs]),
        "min_obstacle_clearance": distribution([r.get("min_obstacle_clearance") for r in rs]),
        "min_pair_distance": distribution([r.get("min_pair_distance") for r in rs]),
        "uncertified_steps_total": int(sum(r.get("uncertified_steps") or 0 for r in rs)),
        "runs_with_uncertified_steps": int(sum((r.get("uncertified_steps") or 0) > 0 for r in rs)),
        "violated_among_uncertified_runs": int(sum((r.get("uncertified_steps") or 0) > 0
                                                   and r.get("audit_passed") is False for r in rs)),
        "arrived": int(sum(r.get("arrival_time") is not None for r in rs)),
        # runs whose filter tracks deadlock (qp-distributed), and those with an episode
        "deadlock_tracked": int(sum(r.get("deadlocks") is not None for r in rs)),
        "deadlocked": int(sum((r.get("deadlocks") or 0) > 0 for r in rs)),
        "deadlocked_unsettled": int(sum((r.get("deadlocks") or 0) > 0 and r.get("settled_time") is None for r in rs)),
    }


def _deadlock_count(info: dict | None) -> int | None:
    """Deadlock episodes a filter reported (``filter_info['deadlocks']``), None if it tracks none."""
    eps = (info or {}).get("deadlocks")
    return len(eps) if isinstance(eps, list) else None


def _least(values) -> dict | None:
    """The least of the defined values and how many there were (None: none defined)."""
    got = [float(v) for v in values if v is not None]
    return {"min": min(got), "runs": len(got)} if got else None


def _fmt(x, digits: int = 3) -> str:
    return fmt_number(x, digits, none="n/a", nan="nan")  # the one formatter


def _filter_table(per_filter: dict, first: str | None = None) -> list[str]:
    """The per-filter table rows (``first``: a leading column value, e.g. the density)."""
    head = ([first] if first else []) + ["filter", "runs", "completed", "violated", "violation rate"]
    L = ["| " + " | ".join(head + list(HARD_CLASSES) + ["arrived", "settled", "uncertified steps (runs)"]) + " |",
         "|" + "---|" * (1 if first else 0) + "---|" + "---:|" * (len(head) - 1 - (1 if first else 0))
         + "---:|" * len(HARD_CLASSES) + "---:|---:|---:|"]
    return L


def _filter_row(kind: str, f: dict, first: str | None = None) -> str:
    cells = ([first] if first is not None else []) + [kind, str(f["runs"]), str(f["completed"]), str(f["violated"]),
                                                     _fmt(f["violation_rate"])]
    cells += [_fmt(f["violation_rate_per_class"][c]) for c in HARD_CLASSES]
    cells += [f"{f.get('arrived', '-')} of {f['completed']}", f"{f.get('settled', '-')} of {f['completed']}",
              f"{f['uncertified_steps_total']} ({f.get('runs_with_uncertified_steps', '-')})"]
    return "| " + " | ".join(cells) + " |"


def _explanations(s: dict) -> list[str]:
    """Why the table reads as it does, from the measured numbers: the flights' length against
    the earliest arrival the limits allow, and what the uncertified steps are and cost."""
    L = []
    t_max, lb = s.get("t_max_values") or [], s.get("arrival_lower_bound")
    pf = s["per_filter"]
    arrived = {k: f.get("arrived") for k, f in pf.items()}
    if t_max:
        text = f"Every run flies t_max = {', '.join(f'{t:g}' for t in t_max)} s."
        if lb and lb["min"] > max(t_max):
            text += (f" No flight within the limits can arrive that soon: the earliest arrival they allow is "
                     f"{_fmt(lb['min'])} s (`safeform.analysis.bounds`, passing the goal at v_max after "
                     "accelerating at a_max), so an arrival rate of 0 for a filter that keeps the limits measures "
                     "the flight's length, not a failure; the sweep measures safety.")
        elif lb:
            text += f" The earliest arrival the limits allow is {_fmt(lb['min'])}-{_fmt(lb['max'])} s."
        if any(arrived.values()):
            text += " Arrived: " + ", ".join(f"{k} {v} of {pf[k]['completed']}" for k, v in arrived.items()) + "."
            if lb and lb["min"] > max(t_max):
                text += " Runs that arrive anyway break a limit on the way (see their violation rates)."
        L += [text, ""]
    for k, f in pf.items():
        if f.get("deadlock_tracked"):
            unsettled = f["completed"] - f["settled"]
            L += [f"Deadlock (`{k}`, which reports it): an agent held still by its rows, although its nominal "
                  f"asked it to move, for at least the filter's `deadlock_time`, in {f['deadlocked']} of "
                  f"{f['deadlock_tracked']} runs; {f['deadlocked_unsettled']} of the {unsettled} runs that did "
                  "not settle had such an episode.", ""]
    unc = {k: f for k, f in pf.items() if f["uncertified_steps_total"]}
    for k, f in unc.items():
        L += [f"Uncertified steps (`{k}`): {f['uncertified_steps_total']} control steps in "
              f"{f['runs_with_uncertified_steps']} of {f['completed']} runs on which the filter could not satisfy "
              "every safety row at once and used slack or braked; the audit, which judges the trajectory and not "
              f"the filter, finds a hard violation in {f['violated_among_uncertified_runs']} of those runs.", ""]
    return L


def _cell(value, width: int = 60) -> str:
    """A value for a table cell or a list: 4 digits for a float, a long text cut at ``width``."""
    if isinstance(value, float):
        return _fmt(value, 4)
    text = str(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def _targets_markdown(targets: list[dict]) -> list[str]:
    """The targets section: each target, met or not, and its failing runs."""
    if not targets:
        return []
    L = ["## Targets (declared in the sweep file)", "", "| target | runs (done of planned) | passed | required | met |",
         "|---|---:|---:|---:|---|"]
    for t in targets:
        met = "not yet known (partial)" if t["met"] is None else ("yes" if t["met"] else "**NO**")
        runs = f"{t['runs']} of {t['planned']}" if t.get("planned", t["runs"]) > t["runs"] else str(t["runs"])
        L.append(f"| {t['target']} | {runs} | {t['passed']} | {t['required']} | {met} |")
    L.append("")
    for t in targets:
        if t["failing"]:
            shown = ", ".join(f"{f['index']} ({_cell(f['value'])})" for f in t["failing"][:30])
            more = f" and {len(t['failing']) - 30} more" if len(t["failing"]) > 30 else ""
            L.append(f"- `{t['target']}` fails on runs (index, value): {shown}{more}.")
    L.append("")
    return L


#: Sweeps of at most this many runs get a per-run table in summary.md (results.csv has all).
RUN_TABLE_MAX = 200
RUN_TABLE_COLUMNS = ("settled_over_bound", "settled_time", "assembly_time", "planner_converged", "planner_fallback",
                     "audit_passed", "hard_violations", "uncertified_steps")


def run_table(rows: list[dict], params: list[str]) -> list[dict]:
    """The per-run table of summary.md: index, the swept parameters, the outcome columns
    (:data:`RUN_TABLE_COLUMNS`, those defined in some row). Empty past ``RUN_TABLE_MAX``."""
    if len(rows) > RUN_TABLE_MAX:
        return []
    cols = [c for c in RUN_TABLE_COLUMNS if any(r.get(c) not in (None, "") for r in rows)]
    return [{"index": r.get("index"), **{p: r.get(p) for p in params}, **{c: r.get(c) for c in cols}} for r in rows]


def _runs_markdown(table: list[dict]) -> list[str]:
    if not table:
        return []
    keys = list(table[0])
    L = ["## Runs", "", "| " + " | ".join(keys) + " |", "|" + "---:|" * len(keys)]
    for r in table:
        L.append("| " + " | ".join("" if v is None else _cell(v) for v in r.values()) + " |")
    L.append("")
    return L


def summary_markdown(name: str, s: dict) -> str:
    """summary.md from the summary dict: the headline, why it reads so, the per-filter table
    (and per value of each swept parameter in ``s["split"]``), the times, links to the plots."""
    L = [f"# Sweep `{name}`", ""]
    L.append(f"{s['runs']} runs: {s['completed']} completed, {s['failed']} failed (raised), "
             f"{s['success']} successful (completed, audit passed): success rate {_fmt(s['success_rate'])}, "
             f"violation rate {_fmt(s['violation_rate'])} over completed runs.")
    L.append("")
    if s.get("planned", s["runs"]) > s["runs"]:
        L.append(f"**Partial**: {s['runs']} of the {s['planned']} planned runs are done (the campaign was "
                 "interrupted); rerunning the same command resumes it.")
        L.append("")
    code = s.get("code") or {}
    if len(code) > 1:
        L.append("**Mixed code**: these rows were flown by " + ", ".join(f"{n} runs at `{c}`" for c, n in code.items())
                 + "; compare them only with that in mind (rerun in a fresh folder for one revision).")
        L.append("")
    elif code:
        L.append(f"Every run was flown by safeform at `{next(iter(code))}`.")
        L.append("")
    L += _targets_markdown(s.get("targets") or [])
    L += _explanations(s)
    L.append("Plots: [violation_rate.png](violation_rate.png) (violation rate per filter and class), "
             "[times.png](times.png) (assembly and arrival times).")
    L.append("")
    L.append("## Per filter kind")
    L.append("")
    L += _filter_table(s["per_filter"])
    for kind, f in s["per_filter"].items():
        L.append(_filter_row(kind, f))
    L.append("")
    for key, groups in (s.get("split") or {}).items():
        L.append(f"## Per {key} and filter kind")
        L.append("")
        L += _filter_table(s["per_filter"], key)
        for value, per in groups.items():
            for kind, f in per.items():
                L.append(_filter_row(kind, f, value))
        L.append("")
    L.append("## Times (s)")
    L.append("")
    qs = [f"q{int(q * 100):02d}" for q in QUANTILES]
    L.append("| quantity | filter | count | never | mean | " + " | ".join(qs) + " |")
    L.append("|---|---|---:|---:|---:|" + "---:|" * len(qs))
    for key in ("assembly_time", "arrival_time", "settled_time", "settled_over_bound"):
        if key not in s:  # a summary written before settled times were kept
            continue
        groups = [("all", s[key])] + [(k, f[key]) for k, f in s["per_filter"].items() if key in f]
        for kind, d in groups:
            L.append(f"| {key} | {kind} | {d['count']} | {d['never']} | {_fmt(d['mean'])} | "
                     + " | ".join(_fmt(d["quantiles"][q]) for q in qs) + " |")
    L.append("")
    if any("worst_margin" in f for f in s["per_filter"].values()):
        L.append("## Worst margins to the limits (the audit's, samples and between them; negative = violated)")
        L.append("")
        L.append("| filter | " + " | ".join(HARD_CLASSES) + " |")
        L.append("|---|" + "---:|" * len(HARD_CLASSES))
        for kind, f in s["per_filter"].items():
            wm = f.get("worst_margin") or {}
            if f.get("diverged"):  # a diverged state breaks every limit without bound
                L.append(f"| {kind} | " + " | ".join(f"-inf ({f['diverged']} diverged)" for _ in HARD_CLASSES) + " |")
                continue
            L.append(f"| {kind} | " + " | ".join("n/a" if wm.get(c) is None else _fmt(wm[c]["min"]) for c in HARD_CLASSES)
                     + " |")
        L.append("")
    L += _runs_markdown(s.get("run_table") or [])
    w = s["wall_time_per_run_s"]
    L.append(f"Wall time: {_fmt(s['wall_time_total_s'])} s of worker time in all, median "
             f"{_fmt(w['quantiles']['q50'])} s per run; real-time factor median {_fmt(s['rtf']['quantiles']['q50'])}.")
    if s["errors"]:
        L.append("")
        L.append("## Failed runs")
        L.append("")
        for e in s["errors"][:20]:
            L.append(f"- `{e['run_id']}`: {e['error']}")
    L.append("")
    L.append("Definitions: " + "; ".join(f"{k}: {v}" for k, v in s["definitions"].items()) + ".")
    L.append("")
    return "\n".join(L)


def write_outputs(out: Path, sweep: Sweep, rows: list[dict]) -> dict:
    """Table, summary (JSON and Markdown) and plots of the rows done so far."""
    write_table(out, rows)
    s = summarize_rows(rows)
    s["sweep"] = sweep.spec.name
    s["planned"] = len(sweep.runs)
    s["targets"] = check_targets(rows, sweep.spec.targets, plan=[r.params for r in sweep.runs])
    # the parameters that vary (an axis of one value is in the header, not in every row)
    params = sorted({k for r in sweep.runs for k in r.params
                     if k != "gains" and len({json.dumps(q.params.get(k)) for q in sweep.runs}) > 1},
                    key=lambda k: (k != "kind", k))
    s["run_table"] = run_table(rows, params)
    atomic_write_text(out / "summary.json", json.dumps(_clean(s), indent=2) + "\n")
    atomic_write_text(out / "summary.md", summary_markdown(sweep.spec.name, s))
    from safeform.present.sweep_plots import write_plots

    write_plots(out, s, rows)
    return s


def run_sweep_cli(path: str, out: str | None, scheduler: str | None, workers: int, quiet: bool,
                  retry_errors: bool = False, summarize_only: bool = False) -> int:
    """The ``safeform sweep`` command; returns the exit code (0: the table is complete,
    130: interrupted by Ctrl-C or SIGTERM, after one line saying how to resume)."""
    import signal
    import threading

    if workers < 1:
        from safeform.errors import UsageError

        raise UsageError(f"--workers must be >= 1 (got {workers})")

    def _term(signum, frame):
        raise KeyboardInterrupt

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _term) if main else None
    try:
        res = run_sweep(path, out, scheduler=scheduler, workers=workers, progress=not quiet,
                        retry_errors=retry_errors, summarize_only=summarize_only)
    except KeyboardInterrupt:
        where = out or "the campaign folder"
        print(f"safeform: sweep interrupted; the finished runs are kept in {where}/runs, "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
    s = res.summary
    print(f"{res.out}: {res.planned} runs ({res.skipped} already done, {res.ran} run now), "
          f"{res.failed} failed; success rate {_fmt(s['success_rate'])}; violation rate per filter: "
          + ", ".join(f"{k} {_fmt(f['violation_rate'])}" for k, f in s["per_filter"].items()))
    print(f"table {res.out / 'results.csv'}, summary {res.out / 'summary.md'}")
    return 0


__all__ = ["SweepSpec", "SweepError", "RunSpec", "Sweep", "SweepResult", "load_sweep", "build_scenario", "run_one",
           "run_sweep", "summarize_rows", "distribution", "check_targets", "Target"]
