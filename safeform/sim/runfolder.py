"""The run folder of ``safeform plan``: what is written, and how (atomically, all or none).

Layout of ``DIR``:
    trajectory.npz   the record (safeform.sim.trajectory)
    scenario.yaml    the scenario that ran, overrides applied (loadable by load_scenario)
    summary.json     measured metrics and the limits' lower bounds
    audit.json, audit.md   the independent audit (safeform.analysis.audit)
    *.png            figures (safeform.present.figures)
    report.html      one self-contained page (safeform.present.report)
    playback.html    standalone meshcat animation (safeform.present.playback)

Every run folder holds a marker file, ``.safeform-run``: safeform only ever replaces a
folder that has it, or an empty one (``--force`` replaces anything at DIR).

Everything is first written into a staging folder ``.DIR.<id>`` beside ``DIR``, which
then replaces ``DIR`` in one step (``renameat2(RENAME_EXCHANGE)`` on Linux; where the file
system lacks it, two renames with the previous folder kept as ``.DIR.<id>.old`` until the
second is done). A failed or interrupted run (Ctrl-C or SIGTERM) leaves the previous
folder intact. The staging folder's owner holds an exclusive ``flock`` on
``.DIR.<id>.lock`` for as long as it runs; the next run at the same DIR removes the
staging folders whose lock nobody holds (their owner was killed) and puts back a
previous folder a kill left as ``.DIR.<id>.old``. A concurrent run's staging folder, whose
lock is held, is never touched.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import shutil
import signal
from typing import Any
import socket
import tempfile
import threading
from pathlib import Path

import yaml

from safeform.errors import OutputError, RunDirError, ScenarioError
from safeform.world.obstacles import MeshObstacle
from safeform.world.scenario import Scenario, load_scenario
from safeform.sim.loop import SimulationResult
from safeform.sim.trajectory import Trajectory, atomic_write_text

#: The file safeform writes into every run folder it makes; only such a folder (or an
#: empty one) is ever replaced without ``--force``.
MARKER = ".safeform-run"
_MARKER_TEXT = json.dumps({"written_by": "safeform", "what": "a run folder; safeform may replace it"}) + "\n"
_LOCK_SUFFIX = ".lock"
_OLD_SUFFIX = ".old"
MESH_DIR = "meshes"


def scenario_yaml(sc: Scenario, source: str | None = None) -> str:
    """The scenario as YAML text that ``load_scenario`` reads back to an equal scenario.

    Mesh files are named ``meshes/<k>_<file name>`` relative to the run folder (where
    :func:`write_core` copies them), never by an absolute path.
    """
    data = sc.model_dump(by_alias=True, mode="json")
    for k, (o, d) in enumerate(zip(sc.obstacles, data.get("obstacles", []))):
        if isinstance(o, MeshObstacle):
            d["file"] = f"{MESH_DIR}/{_mesh_name(k, o.file)}"
    head = "# The scenario as it ran (validated, overrides applied)"
    if source:
        head += f"; from {source}"
    return head + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def _mesh_name(k: int, file: str) -> str:
    return f"{k}_{Path(file).name}"


def is_run_folder(path: str | Path) -> bool:
    """True if ``path`` is a folder safeform wrote (it holds the marker file)."""
    p = Path(path)
    return p.is_dir() and not p.is_symlink() and (p / MARKER).is_file()


def check_replaceable(final: str | Path, force: bool = False) -> None:
    """Refuse to replace ``final`` unless it is absent, an empty folder, a run folder
    safeform wrote (:data:`MARKER`), or ``force``. A folder that holds the working
    directory or the home directory is refused even with ``force``.

    Raises:
        OutputError: naming the path and what is in the way.
    """
    final = Path(final)
    if not os.path.lexists(final):
        return
    real = os.path.realpath(final)
    if final.is_dir() and not final.is_symlink() and any(
            real == os.path.realpath(p) or os.path.realpath(p).startswith(real.rstrip(os.sep) + os.sep)
            for p in (os.getcwd(), os.path.expanduser("~"))):
        raise OutputError(f"{final}: holds the working directory or the home directory; safeform never replaces "
                          "it, not even with --force; choose another --out")
    if force:
        return
    if final.is_symlink():
        what = "a symbolic link"
    elif final.is_dir():
        try:
            if not any(os.scandir(final)) or (final / MARKER).is_file():
                return
        except OSError as exc:
            raise OutputError(f"{final}: cannot read the folder ({exc.strerror}); choose another --out") from None
        what = f"a folder safeform did not write (it has no {MARKER} marker) and is not empty"
    elif final.is_file():
        what = "a file"
    else:
        what = "not a folder"
    raise OutputError(f"{final}: is {what}; safeform only replaces its own run folders; choose another --out, "
                      "or pass --force to replace it")


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths ``a`` and ``b`` atomically (Linux renameat2 RENAME_EXCHANGE);
    False where the system or file system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP if hasattr(errno, "ENOTSUP") else -1):
        return False
    raise OSError(err, os.strerror(err), str(b))


#: The staging locks this process holds. A forked child (safeform plan's figure worker)
#: closes its copies at once: the lock belongs to the process that staged, and a child
#: that outlived it must not keep the folder locked from the next run's clean-up.
_HELD_LOCKS: set[int] = set()


def _forget_locks_in_child() -> None:
    for fd in list(_HELD_LOCKS):
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD_LOCKS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_locks_in_child)


def _try_lock(path: Path) -> int | None:
    """An fd holding an exclusive flock on ``path``, or None if another holds it."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def recover_stale(final: str | Path) -> list[str]:
    """Clean up after runs at ``final`` that were killed: for every ``.NAME.<id>.lock``
    nobody holds, put back the previous folder ``.NAME.<id>.old`` if ``final`` is missing
    (a kill between the two renames), then remove the staging folder, the old folder and
    the lock. Folders whose lock is held (a run in progress) are left alone.

    Returns:
        What was done, one phrase per item (for tests and messages).
    """
    final = Path(final)
    parent = final.parent
    prefix = f".{final.name}."
    done: list[str] = []
    try:
        entries = [e for e in os.listdir(parent) if e.startswith(prefix) and e.endswith((_LOCK_SUFFIX, ".making"))]
    except OSError:
        return done
    for lock_name in sorted(entries):
        lock = parent / lock_name
        fd = _try_lock(lock)
        if fd is None:
            continue
        try:
            stem = parent / lock_name.rsplit(".", 1)[0]
            old = Path(str(stem) + _OLD_SUFFIX)
            if old.is_dir() and not os.path.lexists(final):
                os.rename(old, final)
                done.append(f"restored {final} from {old.name}")
            for leftover in (stem, old):
                if leftover.is_dir() and not leftover.is_symlink():
                    shutil.rmtree(leftover, ignore_errors=True)
                    done.append(f"removed {leftover.name}")
            os.unlink(lock)
        finally:
            os.close(fd)
    return done


class _TermAsInterrupt:
    """While active (main thread only), SIGTERM raises KeyboardInterrupt like Ctrl-C, so
    the staging folder is removed and the previous run folder kept."""

    def __init__(self) -> None:
        self.previous: Any = None  # the handler signal.signal replaced

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread() or self.previous is not None:
            return
        try:
            self.previous = signal.signal(signal.SIGTERM, self._raise)
        except (ValueError, OSError):
            self.previous = None

    @staticmethod
    def _raise(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)
            self.previous = None


class RunFolder:
    """A run folder being written: use as a context manager around the writes.

    ``path`` is where files go while the block runs (a staging sibling of ``final``);
    on a clean exit it becomes ``final``; on an error or interrupt it is removed and the
    previous ``final`` stays. ``final`` must be absent, empty or a run folder safeform
    wrote, unless ``force`` (checked here, before anything is flown).

    Raises:
        OutputError: ``final`` is in the way (see :func:`check_replaceable`) or cannot be
            written; an OSError while writing (a full disk) also becomes one, at the exit.
    """

    def __init__(self, final: str | Path, force: bool = False):
        self.final = Path(final)
        self.force = force
        self._term = _TermAsInterrupt()
        self._lock_fd: int | None = None
        check_replaceable(self.final, force)
        try:
            self.final.parent.mkdir(parents=True, exist_ok=True)
            recover_stale(self.final)
            check_replaceable(self.final, force)  # a recovered folder is a run folder; anything else still refused
            self._term.install()
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", dir=self.final.parent))
            self.lock = Path(str(self.path) + _LOCK_SUFFIX)
            # locked under another name first, so that no one can see the lock unlocked
            making = Path(str(self.path) + ".making")
            self._lock_fd = os.open(making, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            _HELD_LOCKS.add(self._lock_fd)
            try:
                fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:  # a file system without locks: run unlocked; no one can then clean it up
                if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                    raise
            os.write(self._lock_fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode() + b"\n")
            os.rename(making, self.lock)
            (self.path / MARKER).write_text(_MARKER_TEXT, encoding="utf-8")
        except OSError as exc:
            self._cleanup()
            raise OutputError(f"{self.final}: cannot write the output folder here "
                              f"({exc.strerror or exc.__class__.__name__}); choose another --out") from None

    def __enter__(self) -> "RunFolder":
        return self

    def _cleanup(self) -> None:
        path = getattr(self, "path", None)
        if path is not None:
            shutil.rmtree(path, ignore_errors=True)
        self._release()

    def _release(self) -> None:
        if self._lock_fd is not None:
            try:
                os.unlink(self.lock)
            except OSError:
                pass
            _HELD_LOCKS.discard(self._lock_fd)
            os.close(self._lock_fd)
            self._lock_fd = None
        self._term.restore()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._cleanup()
            if issubclass(exc_type, OSError):
                raise _write_error(self.final, exc) from None
            return
        try:
            self._swap()
        except OSError as exc:
            self._cleanup()
            raise _write_error(self.final, exc) from None
        self._release()

    def _swap(self) -> None:
        os.chmod(self.path, 0o755)
        check_replaceable(self.final, self.force)  # what appeared at DIR while the run flew is not overwritten either
        if os.path.lexists(self.final) and not (self.final.is_dir() and not self.final.is_symlink()):
            os.unlink(self.final)  # a file or link, with --force
        if not os.path.lexists(self.final):
            os.rename(self.path, self.final)
            return
        if _exchange(self.path, self.final):  # self.path now holds the previous folder
            shutil.rmtree(self.path, ignore_errors=True)
            return
        old = Path(str(self.path) + _OLD_SUFFIX)
        os.rename(self.final, old)
        os.rename(self.path, self.final)  # a kill before this line: recover_stale puts old back
        shutil.rmtree(old, ignore_errors=True)


def _write_error(final: Path, exc: OSError) -> OutputError:
    if exc.errno == errno.ENOSPC:
        why = "no space left on the device"
    elif exc.errno == errno.EDQUOT:
        why = "disk quota exceeded"
    else:
        why = exc.strerror or exc.__class__.__name__
    return OutputError(f"{final}: cannot write the run folder ({why}); nothing was changed at {final}")


def write_core(folder: Path, result: SimulationResult, summary: dict, source: str | None) -> None:
    """Write trajectory.npz, scenario.yaml (its meshes copied to ``meshes/``) and
    summary.json into ``folder``."""
    result.trajectory.save(folder / "trajectory.npz")
    for k, o in enumerate(result.scenario.obstacles):
        if isinstance(o, MeshObstacle):
            (folder / MESH_DIR).mkdir(exist_ok=True)
            shutil.copyfile(o.file, folder / MESH_DIR / _mesh_name(k, o.file))
    atomic_write_text(folder / "scenario.yaml", scenario_yaml(result.scenario, source))
    atomic_write_text(folder / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")


def read_run_folder(run_dir: str | Path, allow_outside_meshes: bool = False) -> tuple[Trajectory, Scenario]:
    """The recorded trajectory and the scenario that ran, read from a run folder.

    Every reader of run folders (``safeform audit``, ``fly``, ``export``) starts here, so
    that a damaged folder gets the same one-line message whatever the command. The
    scenario is loaded without the record-memory check (``resources=False``): a run that
    was flown is read whatever this machine's memory; its meshes must lie inside the run
    folder (runs copy them to ``meshes/``) unless ``allow_outside_meshes``.

    Raises:
        RunDirError: the folder, ``trajectory.npz`` or ``scenario.yaml`` is missing or
            cannot be read; the message names the file.
    """
    folder = Path(run_dir)
    if not folder.exists():
        raise RunDirError(f"{folder}: no such run folder (create one with 'safeform plan SCENARIO --out {folder}')")
    if not folder.is_dir():
        raise RunDirError(f"{folder}: not a folder (give the run folder that holds trajectory.npz and scenario.yaml)")
    tpath, spath = folder / "trajectory.npz", folder / "scenario.yaml"
    try:
        traj = Trajectory.load(tpath)
    except RunDirError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure to decode the file means a corrupt record
        raise RunDirError(f"{tpath}: not a readable trajectory file ({exc.__class__.__name__})") from None
    if not spath.is_file():
        raise RunDirError(f"{spath}: no such file (a run folder holds the scenario that ran, scenario.yaml)")
    try:
        scenario = load_scenario(spath, resources=False, allow_outside_meshes=allow_outside_meshes)
    except ScenarioError as exc:
        raise RunDirError(f"{spath}: the run's scenario cannot be used: {exc}") from None
    return traj, scenario
