"""Planners and filters by name: the built-in ones, and those other packages register.

An outside package adds its own with an entry point in its ``pyproject.toml``::

    [project.entry-points."safeform.planners"]
    my_planner = "my_package.module:MyPlanner"

Built-ins are named here as ``"module:attribute"`` strings and imported only when used,
so that naming a filter does not import OSQP and naming a planner does not import casadi.
"""

from __future__ import annotations

import importlib
from importlib import metadata
from typing import Any


class Registry:
    """Named classes of one kind (``group`` is also the entry-point group)."""

    def __init__(self, group: str, builtins: dict[str, str]):
        self.group = group
        self._targets: dict[str, Any] = dict(builtins)
        self._scanned = False

    def _scan(self) -> None:
        if self._scanned:
            return
        self._scanned = True
        for ep in metadata.entry_points(group=self.group):
            self._targets.setdefault(ep.name, ep)

    def register(self, name: str, target: Any) -> None:
        """Add ``name``: a class, or a ``"module:attribute"`` string imported when first used."""
        self._targets[name] = target

    def names(self) -> list[str]:
        """Every name known: built-ins, registered ones and installed entry points, sorted."""
        self._scan()
        return sorted(self._targets)

    def __contains__(self, name: object) -> bool:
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
        self._scan()
        if name not in self._targets:
            raise KeyError(f"unknown {self.group.rsplit('.', 1)[-1][:-1]} {name!r}; known: {', '.join(self.names())}")
        target = self._targets[name]
        if isinstance(target, metadata.EntryPoint):
            target = target.load()
        elif isinstance(target, str):
            module, _, attr = target.partition(":")
            target = getattr(importlib.import_module(module), attr)
        self._targets[name] = target
        return target
