"""The run's figures rendered in worker processes, in parallel with the rest of ``plan``.

``safeform plan`` starts a small process pool before it flies (:func:`start_pool`): each
worker imports matplotlib and loads its fonts (:func:`warm`) while the parent simulates,
so that after the flight the six figures render on every core at once
(:func:`submit_figures`), the parent meanwhile writing the playback page. The figures are
the ones :func:`safeform.present.figures.render_figures` draws, byte for byte; only where
they are drawn changes.
"""

from __future__ import annotations

from concurrent.futures import Future, ProcessPoolExecutor
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from safeform.sim.trajectory import Trajectory
    from safeform.world.scenario import Scenario

#: Figures in the order they are handed out: the slowest first, so the load balances.
RENDER_ORDER = ("flight_3d.png", "velocity.png", "obstacle_distance.png", "formation_error.png",
                "positions.png", "pair_distance.png")


def warm() -> bool:
    """Import the figure code and load matplotlib's fonts (the first drawing's fixed cost); True."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    import safeform.present.figures  # noqa: F401 - imported for its cost, here rather than later

    fig = Figure(figsize=(1, 1), dpi=20)
    FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, "warm 0.5 m/s^2")
    fig.savefig(io.BytesIO(), format="png")
    return True


def render_one(name: str, traj: "Trajectory", scenario: "Scenario") -> bytes:
    """PNG bytes of the figure ``name`` (one of ``FIGURE_FILES``) of ``traj`` flown in ``scenario``."""
    from safeform.present.figures import render_figures

    return render_figures(traj, scenario, names=[name])[name]


def start_pool(workers: int = 2) -> ProcessPoolExecutor:
    """A pool of ``workers`` fresh (spawned) processes, each already warming up (:func:`warm`).

    Spawned, not forked: the parent may hold threads (a progress bar) and compiled kernels
    that a forked child must not inherit half-way. Close it with ``shutdown()``.
    """
    import multiprocessing

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=warm)
    for _ in range(workers):  # a pool starts its processes on demand: ask for all of them now
        pool.submit(int)
    return pool


def submit_figures(pool: ProcessPoolExecutor, traj: "Trajectory", scenario: "Scenario") -> dict[str, Future]:
    """Hand every figure to ``pool``; file name -> future of its PNG bytes."""
    return {name: pool.submit(render_one, name, traj, scenario) for name in RENDER_ORDER}
