"""Mission metrics measured on a recorded trajectory (never on the filter's claims).

Definitions used throughout safeform (code, tests and reports):

* formation error e_i(t) = ||p_i - p_leader - offset_i||, m;
* assembly time: the first t from which max_i e_i <= 0.05 m holds for at least 0.5 s;
* arrival time: the first t at which the leader is within the goal tolerance of the goal;
* settled time: the first t from which, to the end of the run, the leader stays within the
  goal tolerance with every axis speed <= SETTLE_SPEED (arrival that means arrival: a
  leader crossing the goal at speed has arrived but not settled).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from safeform.world.geometry import ObstacleSet
from safeform.world.scenario import Scenario
from safeform.sim.loop import SETTLE_SPEED
from safeform.sim.trajectory import Trajectory

ASSEMBLY_TOL = 0.05  #: m
ASSEMBLY_HOLD = 0.5  #: s


def formation_errors(traj: Trajectory) -> np.ndarray:
    """e_i(t), shape (T, n), m (the leader's column is zero)."""
    return np.linalg.norm(traj.p - traj.p[:, [traj.leader]] - traj.offsets[None], axis=2)


def first_sustained_index(mask: np.ndarray, t: np.ndarray, hold: float) -> int | None:
    """First row k from which ``mask`` stays True for at least ``hold`` seconds, or None.

    A run that ends while the mask is still True counts only if the hold was reached.
    """
    if not mask.any():
        return None
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    starts = np.flatnonzero(np.diff(m) == 1)
    ends = np.flatnonzero(np.diff(m) == -1) - 1  # last index of each True run
    for s, e in zip(starts, ends):
        if t[e] - t[s] >= hold - 1e-9:
            return int(s)
    return None


def first_sustained(mask: np.ndarray, t: np.ndarray, hold: float) -> float | None:
    """First t[k] from which ``mask`` stays True for at least ``hold`` seconds, or None."""
    k = first_sustained_index(mask, t, hold)
    return None if k is None else float(t[k])


def assembly_time(traj: Trajectory, tol: float = ASSEMBLY_TOL, hold: float = ASSEMBLY_HOLD) -> float | None:
    """First t from which max_i e_i <= tol holds for ``hold`` s, or None."""
    return first_sustained(formation_errors(traj).max(axis=1) <= tol, traj.t, hold)


def arrival_time(traj: Trajectory, goal, tol: float) -> float | None:
    """First t with the leader within ``tol`` of ``goal``, or None."""
    d = np.linalg.norm(traj.p[:, traj.leader] - np.asarray(goal, float), axis=1)
    hit = np.flatnonzero(d <= tol)
    return float(traj.t[hit[0]]) if len(hit) else None


def settled_mask(p_leader: np.ndarray, v_leader: np.ndarray, goal, tol: float,
                 speed: float = SETTLE_SPEED) -> np.ndarray:
    """Rows (T,) where the leader is within ``tol`` (m) of ``goal`` with every axis of its
    applied velocity at most ``speed`` (m/s). p_leader, v_leader: (T, 3)."""
    d = p_leader - np.asarray(goal, float)
    return (np.einsum("tc,tc->t", d, d) <= tol * tol) & (np.abs(v_leader).max(axis=1) <= speed)


def settled_time(traj: Trajectory, goal, tol: float, speed: float = SETTLE_SPEED) -> float | None:
    """First t from which the leader stays settled (:func:`settled_mask`) to the end of
    the run, or None (not settled at the last row)."""
    m = settled_mask(traj.p[:, traj.leader], traj.v[:, traj.leader], goal, tol, speed)
    if not len(m) or not m[-1]:
        return None
    out = np.flatnonzero(~m)
    return float(traj.t[out[-1] + 1 if len(out) else 0])


def pair_distances(traj: Trajectory) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Distances of every pair, (T, P), and the pair list [(i, j), ...] with i < j.

    Dense, T n^2 / 2 values: for small swarms and tests; the limits and the summary use
    the streamed :mod:`safeform.analysis.limits`.
    """
    n = traj.n
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if not pairs:
        return np.zeros((traj.T, 0)), pairs
    I = np.array([a for a, _ in pairs])
    J = np.array([b for _, b in pairs])
    return np.linalg.norm(traj.p[:, I] - traj.p[:, J], axis=2), pairs


def centre_distances(traj: Trajectory, obstacles: ObstacleSet) -> np.ndarray:
    """Distance of every QUAV centre to every obstacle centre, (T, n, K), m (dense: for
    small runs and tests; the summary uses :mod:`safeform.analysis.limits`).

    Meaningful for spheres (the paper's Fig. 9); for a box, cylinder or mesh the column
    holds the distance to the centre of its bounding sphere. Use :func:`obstacle_clearances`
    for a measure valid for every shape.
    """
    if not len(obstacles):
        return np.full((traj.T, traj.n, 0), np.inf)
    out = np.empty((traj.T, traj.n, len(obstacles)))
    for k, c in enumerate(obstacles.centers):
        out[:, :, k] = np.linalg.norm(traj.p - c, axis=2)
    return out


def obstacle_clearances(traj: Trajectory, obstacles: ObstacleSet, R_S: float,
                        centre: np.ndarray | None = None) -> np.ndarray:
    """Clearance of every QUAV to every obstacle, (T, n, K), m: surface distance - R_S.

    Spheres in closed form (centre distance - R_O - R_S, from ``centre`` if given, the
    output of :func:`centre_distances`); other shapes from the exact signed distance to
    their surface (negative inside). Negative means the safety sphere touches the obstacle.
    """
    if not len(obstacles):
        return np.full((traj.T, traj.n, 0), np.inf)
    cd = centre_distances(traj, obstacles) if centre is None else centre
    out = cd - obstacles.radii[None, None, :] - R_S
    pts = traj.p.reshape(-1, 3)
    for k in obstacles.non_spheres:
        out[:, :, k] = (obstacles.surface_distance(pts, int(k))[0] - R_S).reshape(traj.T, traj.n)
    return out


@dataclass(frozen=True)
class RunSummary:
    """The numbers ``safeform plan`` prints after a run (SI units; None = never).

    ``uncertified_steps`` counts control steps (exact also with record_every > 1).
    """

    assembly_time: float | None
    arrival_time: float | None
    settled_time: float | None  #: from here on within the tolerance at <= SETTLE_SPEED per axis
    duration: float
    min_obstacle_centre_distance: float | None  #: over sphere obstacles only (None without spheres)
    min_obstacle_clearance: float | None  #: surface distance - R_S, every shape
    min_pair_distance: float | None
    max_pair_distance: float | None  #: over every pair
    #: over the pairs that must keep R_C (``Scenario.range_pair_mask``: every pair, or the
    #: communication links); None where no pair must
    max_range_pair_distance: float | None
    peak_axis_speed: float
    peak_speed: float
    peak_axis_acceleration: float
    formation_error_after_assembly_max: float | None
    formation_error_after_assembly_rms: float | None
    path_length_leader: float
    uncertified_steps: int

    def to_dict(self) -> dict:
        """Plain dict (JSON-ready)."""
        return asdict(self)


def exact_step_counts(traj: Trajectory) -> tuple[int, int, int]:
    """(steps, uncertified, fallbacks): control steps flown, and those the filter could not
    certify / fell back on, counted over every control step.

    The loop counts them exactly (``Trajectory.steps`` etc.); a record without them (an
    older file) is counted from its rows, which with record_every k > 1 undercounts (a row
    aggregates k steps).
    """
    from safeform.filter.base import STATUS_FALLBACK, STATUS_OK

    status = np.asarray(traj.filter_status)
    steps = int(getattr(traj, "steps", -1))
    unc = int(getattr(traj, "step_uncertified", -1))
    fb = int(getattr(traj, "step_fallbacks", -1))
    return (steps if steps >= 0 else int(len(status)),
            unc if unc >= 0 else int(np.sum(status != STATUS_OK)),
            fb if fb >= 0 else int(np.sum(status == STATUS_FALLBACK)))


def summarize(traj: Trajectory, sc: Scenario) -> RunSummary:
    """Measure a run's mission metrics from its trajectory.

    The limit quantities (clearances, pair distances, peak speed and acceleration) come
    from the one per-sample checker, :func:`safeform.analysis.limits.limits_of` (computed
    once per trajectory and shared with the figures and the playback).
    """
    from safeform.analysis.limits import limits_of

    lim = limits_of(traj, sc)
    e = formation_errors(traj)
    t_asm = first_sustained(e.max(axis=1) <= ASSEMBLY_TOL, traj.t, ASSEMBLY_HOLD)
    after = e[traj.t >= t_asm] if t_asm is not None else None
    steps = np.diff(traj.p[:, traj.leader], axis=0)
    return RunSummary(
        assembly_time=t_asm,
        arrival_time=arrival_time(traj, sc.goal, sc.simulation.goal_tolerance),
        settled_time=settled_time(traj, sc.goal, sc.simulation.goal_tolerance),
        duration=float(traj.t[-1]),
        min_obstacle_centre_distance=lim.min_sphere_centre_distance,
        min_obstacle_clearance=lim.min_obstacle_clearance,
        min_pair_distance=lim.min_pair_distance,
        max_pair_distance=lim.max_pair_distance,
        max_range_pair_distance=float(lim.range_max.max()) if len(lim.range_pairs) and lim.T else None,
        peak_axis_speed=lim.peak_axis_speed,
        peak_speed=lim.peak_speed,
        peak_axis_acceleration=lim.peak_axis_acceleration,
        formation_error_after_assembly_max=float(after.max()) if after is not None else None,
        formation_error_after_assembly_rms=float(np.sqrt(np.mean(after**2))) if after is not None else None,
        path_length_leader=float(np.linalg.norm(steps, axis=1).sum()),
        uncertified_steps=exact_step_counts(traj)[1],
    )
