"""safeform: multi-quadrotor formation planning with proof that it kept its limits.

The Python API (see README, "Python API")::

    import safeform
    result = safeform.plan("scenarios/eleven_spheres.yaml")
    result.audit.passed

Names are loaded on first use, so ``import safeform`` stays light (no numba, OSQP,
casadi, matplotlib or meshcat until a plan needs them). ``PLANNERS`` and ``FILTERS`` are
the registries of names (:mod:`safeform.registry`); :mod:`safeform.testing` has the
contract checkers for your own planners and filters.
"""

from __future__ import annotations

from typing import Any

from safeform import _compat

_compat.install()


#: public name -> module that defines it
_EXPORTS = {
    "plan": "safeform.api",
    "PlanResult": "safeform.api",
    "prepare_scenario": "safeform.api",
    "PLANNERS": "safeform.registry",
    "FILTERS": "safeform.registry",
    "Scenario": "safeform.world.scenario",
    "load_scenario": "safeform.world.scenario",
    "scenario_from_dict": "safeform.world.scenario",
    "simulate": "safeform.sim.loop",
    "SimulationResult": "safeform.sim.loop",
    "Trajectory": "safeform.sim.trajectory",
    "audit_trajectory": "safeform.analysis.audit",
    "AuditReport": "safeform.analysis.audit",
    "make_filter": "safeform.filter",
    "SafeformError": "safeform.errors",
    "ScenarioError": "safeform.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def _version() -> str:
    # importlib.metadata costs ~30 ms to import (email, zipfile, ...): only when asked
    from importlib import metadata

    try:
        return metadata.version("safeform")
    except metadata.PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        value = globals()["__version__"] = _version()
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'safeform' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
