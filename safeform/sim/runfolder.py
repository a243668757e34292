"""The run folder of ``safeform plan``: what is written, and how (atomically, all or none).

Layout of ``DIR``:
    trajectory.npz   the record (safeform.sim.trajectory)
    scenario.yaml    the scenario that ran, overrides applied (loadable by load_scenario)
    summary.json     measured metrics and the limits' lower bounds
    audit.json, audit.md   the independent audit (safeform.analysis.audit)
    *.png            figures (safeform.present.figures)
    report.html      one self-contained page (safeform.present.report)
    playback.html    standalone meshcat animation (safeform.present.playback)

Everything is first written into a temporary folder beside ``DIR``, which then replaces
``DIR`` in one rename, so a failed or interrupted run leaves the previous folder intact.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import yaml

from safeform.errors import OutputError
from safeform.world.scenario import Scenario
from safeform.sim.loop import SimulationResult
from safeform.sim.trajectory import atomic_write_text


def scenario_yaml(sc: Scenario, source: str | None = None) -> str:
    """The scenario as YAML text that ``load_scenario`` reads back to an equal scenario."""
    data = sc.model_dump(by_alias=True, mode="json")
    head = "# The scenario as it ran (validated, overrides applied)"
    if source:
        head += f"; from {source}"
    return head + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


class RunFolder:
    """A run folder being written: use as a context manager around the writes.

    ``path`` is where files go while the block runs (a temporary sibling of ``final``);
    on a clean exit it becomes ``final``; on an error it is removed.
    """

    def __init__(self, final: str | Path):
        self.final = Path(final)
        try:
            self.final.parent.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", dir=self.final.parent))
        except OSError as exc:
            raise OutputError(f"{self.final}: cannot write the output folder here "
                              f"({exc.strerror or exc.__class__.__name__}); choose another --out") from None

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            shutil.rmtree(self.path, ignore_errors=True)
            return
        os.chmod(self.path, 0o755)
        old = None
        if self.final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.old.", dir=self.final.parent))
            os.rmdir(old)
            os.rename(self.final, old)
        os.rename(self.path, self.final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def write_core(folder: Path, result: SimulationResult, summary: dict, source: str | None) -> None:
    """Write trajectory.npz, scenario.yaml and summary.json into ``folder``."""
    result.trajectory.save(folder / "trajectory.npz")
    atomic_write_text(folder / "scenario.yaml", scenario_yaml(result.scenario, source))
    atomic_write_text(folder / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
