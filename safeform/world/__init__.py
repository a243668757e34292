"""The world a formation flies in: the scenario schema, its checks, the geometry, generated worlds.

``load_scenario``, ``scenario_from_dict`` and ``Scenario`` are re-exported lazily, so that
``import safeform.world.obstacles`` does not pull in the rest.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Scenario", "load_scenario", "scenario_from_dict"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from safeform.world import scenario

        return getattr(scenario, name)
    raise AttributeError(f"module 'safeform.world' has no attribute {name!r}")
