"""The recorded run: a dataclass, and its ``trajectory.npz`` form on disk.

One row per control step from t = 0. Row k holds the state at t_k = k dt and the
velocity applied during [t_k, t_k + dt], so ``p[k + 1] = p[k] + dt * v[k]``. The agents
start at rest (the velocity before row 0 is zero). Everything loads with
``numpy.load(path, allow_pickle=False)``; another tool can judge a run from
``trajectory.npz`` and ``scenario.yaml`` alone.

Arrays (T rows, n agents):
    t (T,) s; p, v, v_nom (T, n, 3) m, m/s, m/s; names (n,) fixed-width str;
    leader () int; offsets (n, 3) m; dt () s; filter () str;
    filter_status (T,) int8 (0 ok, 1 slack, 2 fallback); slack (T,); active_rows (T,) int32;
    intervention (T,) m/s = max_i ||v_i - v_nom_i||; solver_iterations (T,) int32;
    solve_time (T,) s; target (T, 3) m (the leader's target);
    subgoal_t (S,) s, subgoals (S, 3) m (every target the leader was given, when);
    record_every () int: 1 = every control step is a row (the relation above holds);
    k > 1 = row j is control step j k (t_j = j k dt, dt still the control period), v[j]
    the velocity applied during [t_j, t_j + dt] only, and the filter arrays aggregate the
    k steps from row j to the next (worst status, max slack / active rows / iterations /
    solve time / intervention). Files written before this field existed load with 1;
    filter_reason (T,) int8: why the step fell back (safeform.filter.base.REASON_NAMES,
    0 when it did not; with record_every k the first reason among the row's k steps);
    files written before it existed load with zeros.
    steps, step_uncertified, step_fallbacks () int: control steps flown, and those the
    filter did not certify / fell back on, counted exactly over every step (with
    record_every > 1 the rows alone undercount them); -1 = not recorded (older files:
    count from the rows).
"""

from __future__ import annotations

import errno
import os
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from safeform.errors import RunDirError

SCHEMA_VERSION = 1
#: Arrays a trajectory file may lack (older files): their defaults apply.
_OPTIONAL = ("record_every", "filter_reason", "steps", "step_uncertified", "step_fallbacks")
#: A state component beyond this magnitude (m, m/s) counts as diverged, as NaN and infinity
#: do: squared distances between such points overflow float64 (near 1.3e154).
DIVERGED_ABOVE = 1e100
#: The arrays with one entry per row (first axis T).
ROW_ARRAYS = ("t", "p", "v", "v_nom", "filter_status", "slack", "active_rows", "intervention", "solver_iterations",
              "solve_time", "target", "filter_reason")


@dataclass
class Trajectory:
    """A recorded run (see the module docstring for units and shapes)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    v_nom: np.ndarray
    names: np.ndarray
    leader: int
    offsets: np.ndarray
    dt: float
    filter: str
    filter_status: np.ndarray
    slack: np.ndarray
    active_rows: np.ndarray
    intervention: np.ndarray
    solver_iterations: np.ndarray
    solve_time: np.ndarray
    target: np.ndarray
    subgoal_t: np.ndarray
    subgoals: np.ndarray
    record_every: int = 1
    steps: int = -1
    step_uncertified: int = -1
    step_fallbacks: int = -1
    filter_reason: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.filter_reason is None:
            self.filter_reason = np.zeros(len(self.t), dtype=np.int8)

    @property
    def n(self) -> int:
        """Number of agents."""
        return self.p.shape[1]

    @property
    def T(self) -> int:
        """Number of recorded steps."""
        return len(self.t)

    def v_before(self) -> np.ndarray:
        """Velocity applied before each row, (T, n, 3): zero before row 0, then v[k-1]
        (with record_every k > 1 that is the previous row's, k control steps earlier)."""
        out = np.empty_like(self.v)
        out[0] = 0.0
        out[1:] = self.v[:-1]
        return out

    def first_non_finite_row(self) -> int | None:
        """The first row where the state diverged, or None: a NaN, an infinity, or a
        component of p (m) or v (m/s) beyond :data:`DIVERGED_ABOVE` in magnitude."""
        p, v = np.asarray(self.p), np.asarray(self.v)
        if p.ndim != 3 or v.shape != p.shape or not len(p):
            return None
        with np.errstate(invalid="ignore"):
            ok = (np.abs(p) <= DIVERGED_ABOVE).all(axis=(1, 2)) & (np.abs(v) <= DIVERGED_ABOVE).all(axis=(1, 2))
        return int(np.argmin(ok)) if not ok.all() else None

    def head(self, rows: int) -> "Trajectory":
        """The record of the first ``rows`` rows (views of the arrays, not copies)."""
        heads: dict[str, Any] = {name: np.asarray(getattr(self, name))[:rows] for name in ROW_ARRAYS}
        return replace(self, **heads)

    def save(self, path: str | Path) -> None:
        """Write ``trajectory.npz`` atomically (a temporary file, then a rename)."""
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        arrays["names"] = np.asarray(self.names, dtype="U32")
        arrays["filter"] = np.asarray(self.filter, dtype="U16")
        arrays["schema_version"] = np.asarray(SCHEMA_VERSION)
        atomic_write(path, lambda fh: _savez_fast(fh, arrays))

    @classmethod
    def load(cls, path: str | Path) -> "Trajectory":
        """Read a ``trajectory.npz``.

        Raises:
            RunDirError: the file is missing, not an npz, or lacks an array.
        """
        path = Path(path)
        if not path.is_file():
            raise RunDirError(f"{path}: no such file (a run folder holds trajectory.npz; run 'safeform plan' first)")
        bad = f"{path}: not a readable trajectory file"
        try:
            with open(path, "rb") as fh:
                head = fh.read(4)
        except OSError as exc:
            raise RunDirError(f"{bad} ({exc.strerror or exc.__class__.__name__})") from None
        if head != b"PK\x03\x04":  # an npz is a zip archive; anything else would reach numpy's pickle path
            raise RunDirError(f"{bad} (not an npz archive; rerun 'safeform plan' to make it again)")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except ValueError as exc:
            why = ("an array of Python objects, which safeform never writes" if "pickle" in str(exc)
                   else "a damaged array header")
            raise RunDirError(f"{bad} ({why})") from None
        except (OSError, zipfile.BadZipFile, EOFError, zlib.error, KeyError, RuntimeError) as exc:
            raise RunDirError(f"{bad} (a damaged archive: {exc.__class__.__name__})") from None
        missing = [f.name for f in fields(cls) if f.name not in data and f.name not in _OPTIONAL]
        if missing:
            raise RunDirError(f"{path}: missing arrays {missing}")
        for name, arr in data.items():
            if arr.dtype.kind not in "biuf" and name not in ("names", "filter"):
                raise RunDirError(f"{path}: array {name} has dtype {arr.dtype}, expected numbers")
        for name in ("names", "filter"):
            if data[name].dtype.kind != "U":
                raise RunDirError(f"{path}: array {name} has dtype {data[name].dtype}, expected text")
        for name in ("leader", "dt", "filter", "record_every"):
            if name in data and data[name].shape != ():
                raise RunDirError(f"{path}: array {name} has shape {data[name].shape}, expected a single value")
        kw = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        try:
            kw["record_every"] = int(kw.get("record_every", 1))
            kw["leader"] = int(kw["leader"])
            kw["dt"] = float(kw["dt"])
        except (TypeError, ValueError, OverflowError):
            raise RunDirError(f"{path}: leader, dt or record_every is not a number") from None
        if kw["record_every"] < 1:
            raise RunDirError(f"{path}: record_every = {kw['record_every']} is not a positive whole number")
        for name in ("steps", "step_uncertified", "step_fallbacks"):
            kw[name] = int(kw.get(name, -1))
        kw["leader"] = int(kw["leader"])
        kw["dt"] = float(kw["dt"])
        kw["filter"] = str(kw["filter"])
        traj = cls(**kw)
        T, n = traj.p.shape[:2] if traj.p.ndim == 3 else (None, None)
        if T is None or traj.p.shape[2] != 3 or traj.v.shape != traj.p.shape or traj.t.shape != (T,):
            raise RunDirError(f"{path}: arrays have inconsistent shapes (p {traj.p.shape}, v {traj.v.shape}, t {traj.t.shape})")
        # NaN or infinity in p or v is a diverged run, which the audit judges (a violation)
        return traj


def _savez_fast(fh, arrays: dict[str, np.ndarray]) -> None:
    """What ``numpy.savez_compressed`` writes (a zip of .npy members, read back by
    ``numpy.load``), but the large members are stored, not deflated: float records
    shrink by only about a quarter, and deflating them was the slowest part of writing a
    big run (2.2 s against 0.1 s for a 400-agent, 1001-row record). Members under
    _DEFLATE_BELOW bytes are deflated."""
    with zipfile.ZipFile(fh, "w", allowZip64=True) as zf:
        for name, arr in arrays.items():
            arr = np.asanyarray(arr)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED if arr.nbytes < _DEFLATE_BELOW else zipfile.ZIP_STORED
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, arr, allow_pickle=False)


#: trajectory.npz members smaller than this (bytes) are deflated, larger ones stored.
_DEFLATE_BELOW = 1 << 20


def atomic_write(path: str | Path, write) -> None:
    """Write a file atomically: ``write(fh)`` fills a temporary file beside it, then rename.

    A crash or error leaves either the old file or none, never half a file. An OSError
    (a full disk, a folder in the way) names ``path``, never the temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.errno is not None:  # a full disk, say: name the file asked for, not tmp
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write a text file (UTF-8) atomically."""
    atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))
