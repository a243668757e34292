"""The module paths before the subpackages (0.1), kept for one release with a warning.

``import safeform.qp`` (say) still works: a meta-path finder hands out the module at its
new path under the old name and warns with a DeprecationWarning.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from types import ModuleType

#: old module -> new module
MOVED = {
    "safeform.exceptions": "safeform.errors",
    "safeform.scenario": "safeform.world.scenario",
    "safeform.geometry": "safeform.world.geometry",
    "safeform.generate": "safeform.world.generate",
    "safeform.qp_reference": "safeform.filter.reference",
    "safeform.qp": "safeform.filter.qp.filter",
    "safeform.kernels": "safeform.filter.qp.kernels",
    "safeform.simulation": "safeform.sim.loop",
    "safeform.trajectory": "safeform.sim.trajectory",
    "safeform.runfolder": "safeform.sim.runfolder",
    "safeform.audit": "safeform.analysis.audit",
    "safeform.metrics": "safeform.analysis.metrics",
    "safeform.bounds": "safeform.analysis.bounds",
    "safeform.figures": "safeform.present.figures",
    "safeform.overlay": "safeform.present.overlay",
    "safeform.playback": "safeform.present.playback",
    "safeform.report": "safeform.present.report",
    "safeform.compare": "safeform.workflows.compare",
    "safeform.reproduction": "safeform.workflows.reproduction",
    "safeform.sweep": "safeform.workflows.sweep",
    "safeform.bench": "safeform.workflows.bench",
}


class _Alias(importlib.abc.Loader):
    def __init__(self, new: str):
        self.new = new

    def create_module(self, spec) -> ModuleType:  # noqa: ANN001 - importlib's signature
        warnings.warn(f"{spec.name} has moved to {self.new}; the old path will be removed in the next release",
                      DeprecationWarning, stacklevel=2)
        return importlib.import_module(self.new)

    def exec_module(self, module: ModuleType) -> None:
        """The module at the new path is already executed."""


class _MovedFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):  # noqa: ANN001 - importlib's signature
        new = MOVED.get(fullname)
        return None if new is None else importlib.util.spec_from_loader(fullname, _Alias(new))


def install() -> None:
    """Put the finder on ``sys.meta_path`` once."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
