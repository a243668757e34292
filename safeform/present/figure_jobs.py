"""The run's figures drawn on two cores: half in a forked child process, half here.

``safeform plan`` spends most of its artefact time drawing the six figures (matplotlib's
axes and ticks, in Python). :func:`write_figures_parallel` forks one child after the
figure code is imported: the child inherits the trajectory and the imports for free
(copy-on-write; nothing is pickled, no interpreter starts), draws its share and writes
those PNG files atomically into the run folder, while this process draws the rest and
calls ``also`` (e.g. writing the playback page). A child that fails, or a platform
without ``fork``, costs nothing but time: its figures are then drawn here. The files are
those of :func:`safeform.present.figures.write_figures`, byte for byte.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from safeform.sim.trajectory import Trajectory
    from safeform.world.scenario import Scenario

#: The child's share of the figures (about half of the drawing time on eleven_spheres);
#: this process draws the others and the ``also`` work.
CHILD_FIGURES = ("flight_3d.png", "velocity.png")


def figure_workers() -> int:
    """Processes ``safeform plan`` draws its figures with: ``$SAFEFORM_FIGURE_WORKERS`` if
    set (1: all in the main process), else 2 on a machine with 2 cores or more, else 1."""
    text = os.environ.get("SAFEFORM_FIGURE_WORKERS", "").strip()
    if text.isdigit():
        return max(1, int(text))
    return 2 if (os.cpu_count() or 1) >= 2 else 1


def _write(folder: Path, rendered: dict[str, bytes]) -> None:
    from safeform.sim.trajectory import atomic_write

    for name, data in rendered.items():
        atomic_write(folder / name, lambda fh, data=data: fh.write(data))


def write_figures_parallel(traj: "Trajectory", scenario: "Scenario", folder: str | Path,
                           also: Callable[[], object] | None = None) -> list[Path]:
    """Write every figure of ``traj`` into ``folder``, :data:`CHILD_FIGURES` in a forked child;
    run ``also()`` here meanwhile. Return the paths in ``FIGURE_FILES`` order."""
    import multiprocessing

    from safeform.analysis.limits import limits_of
    from safeform.present.figures import FIGURE_FILES, render_figures

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    chk = limits_of(traj, scenario)  # once, before the fork: both processes read it
    child_names = [n for n in FIGURE_FILES if n in CHILD_FIGURES]
    here_names = [n for n in FIGURE_FILES if n not in CHILD_FIGURES]
    child = None
    if "fork" in multiprocessing.get_all_start_methods():
        child = multiprocessing.get_context("fork").Process(
            target=_child, args=(traj, scenario, folder, child_names, chk), daemon=True)
        try:
            child.start()
        except OSError:  # no process left to fork: draw everything here
            child = None
    _write(folder, render_figures(traj, scenario, limits=chk, names=here_names))
    if also is not None:
        also()
    if child is not None:
        child.join()
    if child is None or child.exitcode != 0 or not all((folder / n).is_file() for n in child_names):
        _write(folder, render_figures(traj, scenario, limits=chk, names=child_names))
    return [folder / n for n in FIGURE_FILES]


def _child(traj, scenario, folder: Path, names: list[str], chk) -> None:  # pragma: no cover - runs in the fork
    """The forked child's work; any failure is its exit code 1 (the parent then draws its
    figures), never a traceback on the terminal."""
    try:
        from safeform.present.figures import render_figures

        _write(folder, render_figures(traj, scenario, limits=chk, names=names))
    except BaseException:  # noqa: BLE001 - reported by the exit code alone
        raise SystemExit(1) from None
