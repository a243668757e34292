"""Piecewise degree-7 polynomials fitted to a recorded trajectory, within the limits.

The Crazyflie's high-level commander flies a trajectory of up to 31 uncompressed pieces
(4096 bytes of trajectory memory, 132 bytes a piece); each piece holds, per axis x, y, z
and yaw, eight coefficients of ascending powers of the local time tau in [0, duration]
(the uav_trajectories CSV layout). :func:`fit_agent` fits such pieces to one agent's
recorded positions with one quadratic program per axis (Clarabel, an interior-point solver;
OSQP at the accuracy this needs, 1e-9, ran out of iterations on the 25 s eleven_spheres record):

* p, v and a are continuous at the knots; the fit starts at the record's first position,
  at rest (v = 0: the record's agents start at rest);
* at every recorded sample t_k: |p(t_k) - p_k| <= tol_k per axis, |v(t_k)| <= v_max and
  |a(t_k)| <= a_max per axis, each limit shrunk by :data:`V_SHRINK`, :data:`A_SHRINK` so that the
  samples at dt, their finite differences and float32 coefficients stay inside the box;
* the objective is the squared position error at the samples plus a small penalty on the
  jerk, which keeps the pieces smooth where the tolerance leaves room.

Nothing here is assumed to hold: :func:`measure` evaluates the fitted pieces at every
sample and reports the errors and peaks, and the exporter refuses a fit that misses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Degree of every piece (the firmware's: 8 coefficients per axis).
DEGREE = 7
#: The firmware's trajectory memory holds at most this many uncompressed pieces.
MAX_PIECES = 31
#: The boxes are enforced at (1 - V_SHRINK) v_max and (1 - A_SHRINK) a_max: room for the
#: motion between samples (the audited finite differences average v and a over a step)
#: and for float32 coefficients. Larger shrinks cost tolerance: a record riding v_max for
#: 10 s falls 10 V_SHRINK v_max behind (3e-5 m at 3 m/s).
V_SHRINK = 1e-6
A_SHRINK = 1e-4
#: Jerk penalty of the objective, relative to the position error's weight (s^6).
JERK_WEIGHT = 1e-9


class FitError(Exception):
    """No fit within the tolerance and the limits with the pieces allowed."""


@dataclass
class PiecewisePoly:
    """Pieces of 3-D polynomials in the local time of each piece.

    Attributes:
        durations: (N,) s, every piece's duration (a whole number of record steps).
        coeffs: (N, 3, 8), coefficient of tau^j of axis x, y, z (m / s^j), ascending powers.
    """

    durations: np.ndarray
    coeffs: np.ndarray

    @property
    def n_pieces(self) -> int:
        """Number of pieces N."""
        return len(self.durations)

    @property
    def duration(self) -> float:
        """Total duration, s."""
        return float(np.sum(self.durations))

    def evaluate(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """The ``derivative``-th time derivative at times t (T,) s in [0, duration]: (T, 3)."""
        t = np.asarray(t, dtype=float)
        starts = np.concatenate([[0.0], np.cumsum(self.durations)[:-1]])
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, self.n_pieces - 1)
        tau = t - starts[idx]
        c = self.coeffs[idx]  # (T, 3, 8)
        out = np.zeros((len(t), 3))
        for j in range(derivative, DEGREE + 1):
            k = math.perm(j, derivative)
            out += k * c[:, :, j] * (tau ** (j - derivative))[:, None]
        return out


def _basis(s: np.ndarray, h: float, derivative: int) -> np.ndarray:
    """Rows d^r/dt^r of [s^0 .. s^7] at s = tau / h: (len(s), 8)."""
    out = np.zeros((len(s), DEGREE + 1))
    for j in range(derivative, DEGREE + 1):
        out[:, j] = math.perm(j, derivative) * s ** (j - derivative) / h ** derivative
    return out


def piece_layout(T: int, n_pieces: int) -> np.ndarray:
    """Knot rows: (N + 1,) ints from 0 to T - 1, pieces of (nearly) equal whole numbers of steps."""
    steps = T - 1
    if n_pieces < 1 or steps < n_pieces:
        raise FitError(f"{steps} steps cannot make {n_pieces} pieces")
    return np.round(np.linspace(0, steps, n_pieces + 1)).astype(int)


def fit_axis(t: np.ndarray, x: np.ndarray, tol: np.ndarray, v_max: float, a_max: float,
             knots: np.ndarray, stride: int = 10, rounds: int = 6) -> np.ndarray:
    """Fit one axis. t (T,) s on a uniform grid, x (T,) m, tol (T,) m, limits m/s, m/s^2;
    knots (N + 1,) row indices. Returns coefficients (N, 8) in ascending powers of tau (s).

    The tolerance and the boxes are first imposed at every ``stride``-th sample; every
    sample where the solution breaks one is then added, up to ``rounds`` times, so that
    in the end they hold at every sample (the caller measures that).

    Raises:
        FitError: the QP is infeasible, or a sample still breaks a bound after the rounds.
    """
    import clarabel
    from scipy import sparse

    N = len(knots) - 1
    T = len(t)
    nv = N * (DEGREE + 1)
    h = t[knots[1:]] - t[knots[:-1]]
    piece = np.clip(np.searchsorted(knots, np.arange(T), side="right") - 1, 0, N - 1)
    s = (t - t[knots[piece]]) / h[piece]
    cols = piece[:, None] * (DEGREE + 1) + np.arange(DEGREE + 1)[None, :]

    def sample_rows(derivative: int) -> sparse.csr_matrix:
        vals = np.zeros((T, DEGREE + 1))
        for j in range(derivative, DEGREE + 1):
            vals[:, j] = math.perm(j, derivative) * s ** (j - derivative) / h[piece] ** derivative
        rows = np.repeat(np.arange(T), DEGREE + 1)
        return sparse.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(T, nv))

    Ap, Av, Aa, Aj = (sample_rows(r) for r in range(4))
    x0 = float(x[0])
    xr = x - x0  # fit about the first position: smaller numbers for the solver
    # continuity of p, v, a at the interior knots; p(0) = x0 and v(0) = 0
    eq_r, eq_c, eq_v = [], [], []
    r = 0
    for i in range(N - 1):
        for d in range(3):
            end = _basis(np.array([1.0]), h[i], d)[0]
            beg = _basis(np.array([0.0]), h[i + 1], d)[0]
            for j in range(DEGREE + 1):
                if end[j]:
                    eq_r.append(r); eq_c.append(i * 8 + j); eq_v.append(end[j])
                if beg[j]:
                    eq_r.append(r); eq_c.append((i + 1) * 8 + j); eq_v.append(-beg[j])
            r += 1
    eq_r += [r, r + 1]; eq_c += [0, 1]; eq_v += [1.0, 1.0]
    r += 2
    Aeq = sparse.csc_matrix((eq_v, (eq_r, eq_c)), shape=(r, nv))
    vm = v_max * (1 - V_SHRINK)
    am = a_max * (1 - A_SHRINK)
    P = sparse.triu((Ap.T @ Ap + JERK_WEIGHT * (Aj.T @ Aj)) / T, format="csc")
    q = -(Ap.T @ xr) / T
    active = np.zeros(T, dtype=bool)
    active[::stride] = True
    active[knots] = True
    active[-1] = True
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_threads = 1
    for _ in range(rounds):
        idx = np.flatnonzero(active)
        # every row scaled so that its bound is +-1 about its centre: the solver sees no
        # mix of 5 mm and 100 m/s^2 in one matrix
        w = 1.0 / tol[idx]
        G = sparse.vstack([sparse.diags(w) @ Ap[idx], Av[idx] / vm, Aa[idx] / am], format="csc")
        mid = np.concatenate([xr[idx] * w, np.zeros(2 * len(idx))])
        hi, lo = mid + 1.0, mid - 1.0
        A = sparse.vstack([Aeq, G, -G], format="csc")
        b = np.concatenate([np.zeros(r), hi, -lo])
        sol = clarabel.DefaultSolver(P, q, A, b, [clarabel.ZeroConeT(r), clarabel.NonnegativeConeT(2 * G.shape[0])],
                                     settings).solve()
        status = str(sol.status)
        if status not in ("Solved", "AlmostSolved"):
            raise FitError(f"no fit within the tolerance and the limits (the solver says {status})")
        c = np.asarray(sol.x)
        broken = ((np.abs(Ap @ c - xr) > tol) | (np.abs(Av @ c) > v_max * (1 - V_SHRINK / 2))
                  | (np.abs(Aa @ c) > a_max * (1 - A_SHRINK / 2))) & ~active
        if not broken.any():
            break
        active |= broken
    else:
        raise FitError(f"the fit still breaks the tolerance or a limit at {int(broken.sum())} samples")
    coeffs = c.reshape(N, DEGREE + 1) / h[:, None] ** np.arange(DEGREE + 1)[None, :]
    coeffs[:, 0] += x0
    return coeffs


def fit_agent(t: np.ndarray, p: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, tol: float | np.ndarray,
              n_pieces: int) -> PiecewisePoly:
    """Fit one agent: t (T,) s from 0 on a uniform grid, p (T, 3) m, per-axis limits (3,)
    m/s and m/s^2, tolerance m per axis at every sample (a number, or (T,) per sample),
    ``n_pieces`` pieces of (nearly) equal duration. Raises :class:`FitError` when no such
    fit exists."""
    T = len(t)
    knots = piece_layout(T, n_pieces)
    tols = np.broadcast_to(np.asarray(tol, dtype=float), (T,)).copy()
    coeffs = np.stack([fit_axis(t, p[:, k], tols, float(v_max[k]), float(a_max[k]), knots) for k in range(3)], axis=1)
    return PiecewisePoly(durations=np.diff(t[knots]), coeffs=coeffs)


def default_pieces(duration: float) -> int:
    """Pieces for a flight of ``duration`` s: one per :data:`PIECE_SECONDS`, at most 31."""
    return int(min(MAX_PIECES, max(1, math.ceil(duration / PIECE_SECONDS))))


#: Preferred piece duration, s; a longer flight gets longer pieces (at most 31 of them).
PIECE_SECONDS = 0.25


@dataclass
class FitMeasure:
    """What a fit does at the recorded samples, measured: per-axis maxima over the samples."""

    max_error: float        # m, max over samples and axes of |p(t_k) - p_k|
    peak_velocity: float    # m/s, max |v(t_k)| over samples and axes
    peak_acceleration: float  # m/s^2
    velocity_margin: float  # min over samples and axes of v_max - |v(t_k)|, m/s
    acceleration_margin: float  # m/s^2
    knot_jump: list[float]  # max jump of p (m), v (m/s), a (m/s^2) across the knots

    def to_json(self) -> dict:
        """A JSON-ready dict."""
        return dict(self.__dict__)


def measure(pp: PiecewisePoly, t: np.ndarray, p: np.ndarray, v_max: np.ndarray, a_max: np.ndarray) -> FitMeasure:
    """Evaluate ``pp`` at every sample t (T,) and compare with p (T, 3) and the limits."""
    pos, vel, acc = (pp.evaluate(t, d) for d in range(3))
    jumps = []
    ends = np.cumsum(pp.durations)[:-1]
    for d in range(3):
        if not len(ends):
            jumps.append(0.0)
            continue
        idx = np.arange(len(ends))
        left = np.zeros((len(ends), 3))
        right = np.zeros((len(ends), 3))
        for j in range(d, DEGREE + 1):
            left += math.perm(j, d) * pp.coeffs[idx, :, j] * (pp.durations[idx] ** (j - d))[:, None]
        right += math.perm(d, d) * pp.coeffs[idx + 1, :, d]
        jumps.append(float(np.abs(left - right).max()))
    return FitMeasure(max_error=float(np.abs(pos - p).max()), peak_velocity=float(np.abs(vel).max()),
                      peak_acceleration=float(np.abs(acc).max()),
                      velocity_margin=float((np.asarray(v_max) - np.abs(vel)).min()),
                      acceleration_margin=float((np.asarray(a_max) - np.abs(acc)).min()), knot_jump=jumps)
