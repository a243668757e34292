"""Planners and filters by name: the built-in ones, and those other packages register.

An outside package adds its own with an entry point in its ``pyproject.toml``::

    [project.entry-points."safeform.planners"]
    my_planner = "my_package.module:MyPlanner"

(and ``"safeform.filters"`` for a filter). Built-ins are named here as
``"module:attribute"`` strings and imported only when used, so that naming a filter does
not import OSQP and naming a planner does not import casadi: the scenario schema checks
``planner.kind`` and ``filter.kind`` against :data:`PLANNERS` and :data:`FILTERS` from the
names and the entry-point metadata alone.

A class may declare its own parameters as a pydantic model in a class attribute
``Params``; a scenario then gives them in the section named after it (``planner.<name>``
or ``filter.<name>``), and :meth:`Registry.params_schema` imports that one class's module
to validate them. Keep such a module's top-level imports light (import a solver in
``reset``), so that validating a scenario stays fast.

This module sits at the bottom of the layers (it imports nothing of safeform), so that
the schema in :mod:`safeform.world` can name planners and filters without importing them.
"""

from __future__ import annotations

import importlib
from typing import Any


class Registry:
    """Named classes of one kind (``group`` is also the entry-point group)."""

    def __init__(self, group: str, builtins: dict[str, str]):
        self.group = group
        self._targets: dict[str, Any] = dict(builtins)
        #: safeform's own names and their ``"module:attribute"`` targets
        self.builtins: dict[str, str] = dict(builtins)
        self._scanned = False

    def _scan(self) -> None:
        if self._scanned:
            return
        self._scanned = True
        from importlib import metadata  # ~30 ms to import: only when an entry point is looked up

        for ep in metadata.entry_points(group=self.group):
            self._targets.setdefault(ep.name, ep)

    def register(self, name: str, target: Any) -> None:
        """Add ``name``: a class, or a ``"module:attribute"`` string imported when first used."""
        self._targets[name] = target
        self.builtins.pop(name, None)

    def is_builtin(self, name: str) -> bool:
        """``name`` is one of safeform's own (its parameters need no import to be known valid)."""
        return name in self.builtins

    def names(self) -> list[str]:
        """Every name known: built-ins, registered ones and installed entry points, sorted."""
        self._scan()
        return sorted(self._targets)

    def __contains__(self, name: object) -> bool:
        if name in self._targets:  # a built-in or registered name: no scan of the installed packages
            return True
        self._scan()
        return name in self._targets

    def __iter__(self):
        return iter(self.names())

    def __getitem__(self, name: str) -> Any:
        return self.load(name)

    def items(self) -> list[tuple[str, Any]]:
        """(name, class) for every name, importing each."""
        return [(n, self.load(n)) for n in self.names()]

    def load(self, name: str) -> Any:
        """The class registered as ``name``, imported now if need be.

        Raises:
            KeyError: no such name (the message lists the known ones).
        """
        if name not in self._targets:  # built-in and registered names need no scan
            self._scan()
        if name not in self._targets:
            raise KeyError(f"unknown {self.group.rsplit('.', 1)[-1][:-1]} {name!r}; known: {', '.join(self.names())}")
        target = self._targets[name]
        if not isinstance(target, (str, type)) and hasattr(target, "load") and hasattr(target, "group"):
            # an importlib.metadata.EntryPoint (not imported here for its cost)
            target = target.load()
        elif isinstance(target, str):
            module, _, attr = target.partition(":")
            target = getattr(importlib.import_module(module), attr)
        self._targets[name] = target
        return target

    def params_schema(self, name: str) -> Any:
        """The pydantic model of ``name``'s own parameters (its class attribute ``Params``), or None.

        Imports the class's module (only that one).

        Raises:
            KeyError: no such name.
            TypeError: ``Params`` is not a pydantic model.
        """
        cls = self.load(name)
        schema = getattr(cls, "Params", None)
        if schema is None:
            return None
        from pydantic import BaseModel

        if not (isinstance(schema, type) and issubclass(schema, BaseModel)):
            raise TypeError(f"{self.group} {name!r}: Params must be a pydantic BaseModel subclass, not {schema!r}")
        return schema


#: The nominal planners: ``paper`` (the paper's method) and ``mpc`` (casadi), and any that
#: another package registers under the ``safeform.planners`` entry-point group.
PLANNERS = Registry("safeform.planners", {
    "paper": "planners.paper:PaperPlanner",
    "mpc": "planners.mpc:MPCPlanner",
    "optimal": "planners.optimal:OptimalPlanner",
})

#: The safety filters: ``qp`` (OSQP), ``qp-distributed`` (one QP per agent), ``clamp`` (the paper's (20)-(21)) and ``none``, and
#: any that another package registers under the ``safeform.filters`` entry-point group.
FILTERS = Registry("safeform.filters", {
    "qp": "safeform.filter.qp:QPFilter",
    "qp-distributed": "safeform.filter.distributed:DistributedFilter",
    "clamp": "safeform.filter.clamp:ClampFilter",
    "none": "safeform.filter.clamp:NoFilter",
})
