"""The run's figures drawn by forked child processes, on the other core.

``safeform plan`` spends most of its artefact time drawing the six figures (matplotlib's
axes and ticks, in Python) and importing matplotlib. A :class:`FigureWorker` forks one
child early, before the flight: the child imports the figure code on the other core while
the loop runs, then waits (``safeform plan`` forks two, :class:`FigureWorkers`, each
drawing about half of the figures: one child alone drew for ~1.7 s on eleven_spheres
while the parent sat idle after 0.4 s of audit and playback). Once the trajectory is
measured, :meth:`FigureWorker.submit` sends it (with its limit checks, computed once by the summary) through a pipe; the child
draws its figures and writes the PNG files atomically into the run folder, while this
process audits, writes the core files and the playback page. :meth:`FigureWorker.collect`
waits for the child and draws here whatever it did not write. A child that fails, a
platform without ``fork``, or no process left to fork cost nothing but time. The files are
those of :func:`safeform.present.figures.write_figures`, byte for byte.

:func:`write_figures_parallel` is the same, for a worker forked on the spot (library use:
``PlanResult.write_into(parallel=True)``): the child draws :data:`CHILD_FIGURES` while this
process draws the rest.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from safeform.analysis.limits import Limits
    from safeform.sim.trajectory import Trajectory
    from safeform.world.scenario import Scenario

#: Longest wait (s) for the child's figures before :meth:`FigureWorker.collect` stops it and
#: draws them here (a 1000-agent flight's figures take ~10 s).
COLLECT_TIMEOUT = 600.0

#: The child's share of the figures when it is forked on the spot (about half of the
#: drawing time on eleven_spheres); this process draws the others and the ``also`` work.
CHILD_FIGURES = ("flight_3d.png", "velocity.png")

#: The job name of the run's playback page: a worker sent it among its names writes
#: ``playback.html`` (:func:`safeform.present.playback.write_playback_html`) after its figures.
PLAYBACK = "playback.html"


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


def _run_job(folder: Path, traj: "Trajectory", scenario: "Scenario", chk: "Limits", names: list[str]) -> None:
    """Write the files ``names`` of a job into ``folder``: figures, then the playback page."""
    figures = [n for n in names if n != PLAYBACK]
    if figures:
        from safeform.present.figures import render_figures

        _write(folder, render_figures(traj, scenario, limits=chk, names=figures))
    if PLAYBACK in names:
        from safeform.present.playback import write_playback_html

        write_playback_html(traj, scenario, folder / PLAYBACK, limits=chk)


class FigureWorker:
    """A forked child that draws figures into ``folder`` once it is sent a trajectory.

    Use as a context manager (leaving it stops a child that was never collected)::

        with FigureWorker(folder) as worker:       # fork now: the child imports matplotlib
            ...fly...
            worker.submit(traj, scenario, limits)  # the child starts drawing
            ...audit, write other files...
            paths = worker.collect()               # wait; draw here what the child did not

    ``started`` is False where no child could be forked; :meth:`collect` then draws
    everything in this process.
    """

    def __init__(self, folder: str | Path, preload: bool = True):
        import multiprocessing

        self.folder = Path(folder)
        self._job: tuple[Any, Any, Any, list[str]] | None = None
        self._proc = None
        self._conn = None
        self._sender: Any = None
        if "fork" not in multiprocessing.get_all_start_methods():
            return
        import signal

        ctx = multiprocessing.get_context("fork")
        here, there = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child_main, args=(here, there, self.folder, preload), daemon=True)
        # Ctrl-C and SIGTERM wait until the child has its own handlers (it unblocks them)
        blocked = {signal.SIGINT, signal.SIGTERM}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, blocked) if hasattr(signal, "pthread_sigmask") else None
        try:
            proc.start()
        except OSError:  # no process left to fork: everything is drawn here
            here.close()
            there.close()
            return
        finally:
            if old is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
        here.close()
        self._proc, self._conn = proc, there

    @property
    def started(self) -> bool:
        """Whether a child process runs (or ran) for this worker."""
        return self._proc is not None

    @property
    def submitted(self) -> bool:
        """Whether :meth:`submit` was called (and :meth:`collect` may be)."""
        return self._job is not None

    @property
    def playback(self) -> bool:
        """Whether the submitted job writes the playback page (:data:`PLAYBACK`)."""
        return self._job is not None and PLAYBACK in self._job[3]

    def submit(self, traj: "Trajectory", scenario: "Scenario", limits: "Limits | None" = None,
               names: Iterable[str] | None = None, payload: bytes | None = None) -> None:
        """Send the child the figures ``names`` (default: all figures; :data:`PLAYBACK`
        among them: the playback page too) of ``traj`` to draw, with the limit checks
        ``limits`` (computed here when None, once: the child reuses them).
        ``payload``: :func:`job_payload` of the same three, pickled once for several workers."""
        from safeform.analysis.limits import limits_of
        from safeform.present.common import FIGURE_FILES

        chk = limits if limits is not None else limits_of(traj, scenario)
        wanted = list(FIGURE_FILES if names is None else names)
        self._job = (traj, scenario, chk, wanted)
        if self._conn is None:
            return
        import pickle
        import threading

        try:
            data = payload if payload is not None else job_payload(traj, scenario, chk)
            header = pickle.dumps(wanted)
        except Exception:  # noqa: BLE001 - e.g. MemoryError: collect() draws everything here
            self._stop()
            return
        conn, self._conn = self._conn, None

        def send() -> None:  # the pipe takes the bytes as fast as the child reads them
            try:
                conn.send_bytes(header)
                conn.send_bytes(data)
            except (OSError, EOFError, ValueError):  # the child is gone: collect draws here
                pass
            finally:
                conn.close()

        self._sender = threading.Thread(target=send, name="safeform-figure-job", daemon=True)
        self._sender.start()

    def collect(self) -> list[Path]:
        """Wait for the child; write in this process every file of the job it did not. Return
        the paths of the submitted figures, in ``FIGURE_FILES`` order (not the playback page)."""
        from safeform.present.common import FIGURE_FILES

        if self._job is None:
            raise RuntimeError("FigureWorker.collect() before submit()")
        traj, scenario, chk, wanted = self._job
        ok = False
        if self._proc is not None:
            self._proc.join(COLLECT_TIMEOUT)
            if self._proc.is_alive():  # hung: stop it, draw here
                self._proc.terminate()
                self._proc.join()
            ok = self._proc.exitcode == 0
            self._proc = None
        if self._sender is not None:  # its pipe is closed or drained now
            self._sender.join()
            self._sender = None
        missing = [n for n in wanted if not ok or not (self.folder / n).is_file()]
        if missing:
            _run_job(self.folder, traj, scenario, chk, missing)
        return [self.folder / n for n in FIGURE_FILES if n in wanted]

    def _stop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.terminate()
            self._proc.join()
            self._proc = None
        if self._sender is not None:  # its pipe is broken now, so it ends
            self._sender.join()
            self._sender = None

    def __enter__(self) -> "FigureWorker":
        return self

    def __exit__(self, *exc) -> None:
        self._stop()


def job_payload(traj: "Trajectory", scenario: "Scenario", limits: "Limits") -> bytes:
    """The trajectory, scenario and limit checks a worker draws from, pickled."""
    import pickle

    return pickle.dumps((traj, scenario, limits), protocol=pickle.HIGHEST_PROTOCOL)


#: How ``safeform plan`` shares the figures and the playback page between its two
#: children: about equal times (a 400-agent forest: 0.9 / 1.0 s of CPU), while the parent
#: audits and writes the core files.
PLAN_SPLIT = (("flight_3d.png", "formation_error.png"),
              ("obstacle_distance.png", "pair_distance.png", "positions.png", "velocity.png", PLAYBACK))


class FigureWorkers:
    """Several :class:`FigureWorker` children forked at once, each drawing its part of the
    figures (``parts``, default :data:`PLAN_SPLIT`); the same interface as one worker."""

    def __init__(self, folder: str | Path, parts: "tuple[tuple[str, ...], ...]" = PLAN_SPLIT, preload: bool = True):
        self.folder = Path(folder)
        self.parts = parts
        self.workers: list[FigureWorker] = []
        for _ in parts:
            self.workers.append(FigureWorker(folder, preload=preload))

    @property
    def submitted(self) -> bool:
        """Whether :meth:`submit` was called."""
        return bool(self.workers) and all(w.submitted for w in self.workers)

    @property
    def playback(self) -> bool:
        """Whether one of the submitted jobs writes the playback page."""
        return any(w.playback for w in self.workers)

    def submit(self, traj: "Trajectory", scenario: "Scenario", limits: "Limits | None" = None) -> None:
        """Send every child its part of the figures of ``traj`` (one pickle for all)."""
        from safeform.analysis.limits import limits_of

        chk = limits if limits is not None else limits_of(traj, scenario)
        try:
            payload: bytes | None = job_payload(traj, scenario, chk)
        except Exception:  # noqa: BLE001 - each worker then draws its part here, in collect()
            payload = None
        for w, names in zip(self.workers, self.parts):
            if payload is None:
                w._stop()
            w.submit(traj, scenario, chk, names=names, payload=payload)

    def collect(self) -> list[Path]:
        """Wait for every child (drawing here what one did not); the paths in ``FIGURE_FILES`` order."""
        from safeform.present.common import FIGURE_FILES

        done = {p.name for w in self.workers for p in w.collect()}
        return [self.folder / n for n in FIGURE_FILES if n in done]

    def __enter__(self) -> "FigureWorkers":
        return self

    def __exit__(self, *exc) -> None:
        for w in self.workers:
            w._stop()


def write_figures_parallel(traj: "Trajectory", scenario: "Scenario", folder: str | Path,
                           also: Callable[[], object] | None = None) -> list[Path]:
    """Write every figure of ``traj`` into ``folder``, :data:`CHILD_FIGURES` in a child forked
    now; draw the others and run ``also()`` here meanwhile. Return the paths in
    ``FIGURE_FILES`` order."""
    from safeform.analysis.limits import limits_of
    from safeform.present.figures import FIGURE_FILES, render_figures

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    chk = limits_of(traj, scenario)  # once, before the fork: both processes read it
    here_names = [n for n in FIGURE_FILES if n not in CHILD_FIGURES]
    with FigureWorker(folder, preload=False) as worker:
        worker.submit(traj, scenario, chk, names=CHILD_FIGURES)
        _write(folder, render_figures(traj, scenario, limits=chk, names=here_names))
        if also is not None:
            also()
        worker.collect()
    return [folder / n for n in FIGURE_FILES]


def _die_with_parent() -> None:  # pragma: no cover - runs in the fork
    """Linux: SIGTERM to this process when its parent dies (prctl PR_SET_PDEATHSIG)."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))
    except (OSError, AttributeError):
        pass


def _child_main(conn, parents_end, folder: Path, preload: bool) -> None:  # pragma: no cover - runs in the fork
    """The forked child: import the figure code (``preload``), wait for one job, draw it.

    Ctrl-C and SIGTERM belong to the parent, which stops this child itself; the parent's
    handlers (which clean its staging folder) must not run here, so they are replaced
    before the signals the parent blocked around the fork are let in. The child ends with
    its parent: it closes its copy of the parent's end of the pipe (a parent that closes
    its own without a job is end-of-file, exit 0), waits on the parent's sentinel too,
    and on Linux is sent SIGTERM when the parent dies. Any failure is exit code 1 (the
    parent then draws the figures), never a traceback on the terminal."""
    import signal

    code = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if hasattr(signal, "pthread_sigmask"):
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
        parents_end.close()
        _die_with_parent()
        import multiprocessing
        from multiprocessing.connection import wait

        parent = multiprocessing.parent_process()
        if preload:  # matplotlib and meshcat, while the parent flies
            import safeform.present.figures  # noqa: F401
            from safeform.present.playback import _import_meshcat

            _import_meshcat()
        ready = wait([conn] + ([parent.sentinel] if parent is not None else []))
        try:
            if conn not in ready:  # the parent is gone
                raise EOFError
            import pickle

            names = pickle.loads(conn.recv_bytes())
            traj, scenario, chk = pickle.loads(conn.recv_bytes())
        except EOFError:
            code = 0
        else:
            _run_job(folder, traj, scenario, chk, names)
            code = 0
    except BaseException:  # noqa: BLE001 - reported by the exit code alone
        code = 1
    finally:
        os._exit(code)
