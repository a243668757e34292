"""Read the exported files back with each ecosystem's own reader and measure them against the record.

Every check returns a JSON-ready dict of measured numbers and raises
:class:`safeform.flight.formats.ExportError` when a promise does not hold: positions within
:data:`~safeform.flight.formats.MATCH_TOLERANCE` (1 cm) of the record at every sample,
timestamps strictly increasing at the stated rate, velocities that agree with the change
of position (within max(a_max) times the sample period: the most the velocity can change
between two samples), and for the pieces, continuity at the knots and the piece budget.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from safeform.flight import polyfit
from safeform.flight.formats import (CSV_HEADER, MATCH_TOLERANCE, PX4_COLUMNS, PX4_RATE, ExportError,
                                     ned_to_enu)
from safeform.sim.trajectory import Trajectory
from safeform.world.scenario import Scenario


def _fail(msg: str):
    raise ExportError(msg)


def load_crazyswarm2_csv(path: str | Path) -> np.ndarray:
    """The rows of a uav_trajectories CSV, read with Crazyswarm2's own call
    (``crazyflie_py.uav_trajectory.Trajectory.loadcsv``): (N, 33)."""
    return np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)


def read_crazyswarm2(folder: Path, names: list[str]) -> list[polyfit.PiecewisePoly]:
    """Every drone's ``<name>.csv`` as pieces (checks the header line too)."""

    out = []
    for name in names:
        path = Path(folder) / f"{name}.csv"
        with open(path, encoding="utf-8") as fh:
            head = fh.readline().strip()
        if head != CSV_HEADER:
            _fail(f"{path}: header {head[:60]!r}... is not the uav_trajectories header")
        data = load_crazyswarm2_csv(path)
        if np.any(data[:, 25:33] != 0):
            _fail(f"{path}: yaw is not 0")
        out.append(polyfit.PiecewisePoly(durations=data[:, 0].copy(), coeffs=data[:, 1:25].reshape(-1, 3, 8).copy()))
    return out


def check_pieces(pieces: list[polyfit.PiecewisePoly], traj: Trajectory, sc: Scenario) -> dict:
    """Measure read-back pieces against the record at every recorded sample."""

    t = np.asarray(traj.t, dtype=float) - float(traj.t[0])
    v_max, a_max = np.asarray(sc.limits.v_max, float), np.asarray(sc.limits.a_max, float)
    out = {}
    for i, (name, pp) in enumerate(zip(sc.names, pieces)):
        m = polyfit.measure(pp, t, np.asarray(traj.p[:, i], float), v_max, a_max)
        if pp.n_pieces > polyfit.MAX_PIECES:
            _fail(f"{name}.csv: {pp.n_pieces} pieces, more than {polyfit.MAX_PIECES}")
        if abs(pp.duration - t[-1]) > 1e-9:
            _fail(f"{name}.csv: the pieces last {pp.duration} s, the record {t[-1]} s")
        if m.max_error > MATCH_TOLERANCE:
            _fail(f"{name}.csv: {m.max_error:.4g} m from the record (more than {MATCH_TOLERANCE} m)")
        if max(m.knot_jump) > 1e-6:
            _fail(f"{name}.csv: p, v or a jump at a knot by up to {max(m.knot_jump):.3g}")
        if m.velocity_margin < 0 or m.acceleration_margin < 0:
            _fail(f"{name}.csv: a limit is exceeded at a sample (margins {m.velocity_margin:.3g} m/s, "
                  f"{m.acceleration_margin:.3g} m/s^2)")
        out[name] = {"pieces": pp.n_pieces, **m.to_json()}
    return {"reader": "numpy.loadtxt(delimiter=',', skiprows=1, usecols=range(33), ndmin=2) (Crazyswarm2's)",
            "samples": int(len(t)), "agents": out}


def _check_stream(name: str, t: np.ndarray, p: np.ndarray, v: np.ndarray, traj: Trajectory, sc: Scenario,
                  rate: float) -> dict:
    """A sampled stream of one agent, t (M,) s, p and v (M, 3) ENU, against record agent ``name``."""

    i = list(sc.names).index(name)
    dt = float(traj.dt)
    rows = np.round(t / dt).astype(int)
    if np.abs(rows * dt - t).max() > 1e-6 or rows.min() < 0 or rows.max() >= traj.T:
        _fail(f"{name}: stream times are not record times")
    dts = np.diff(t)
    if not (dts > 0).all():
        _fail(f"{name}: timestamps are not strictly increasing")
    period = 1.0 / rate
    if np.abs(dts - period).max() > 1e-6:
        _fail(f"{name}: sample period {dts.min():.6g}..{dts.max():.6g} s is not the stated 1/{rate:g} Hz")
    err = float(np.abs(p - np.asarray(traj.p[rows, i], float)).max())
    if err > MATCH_TOLERANCE:
        _fail(f"{name}: positions {err:.4g} m from the record (more than {MATCH_TOLERANCE} m)")
    dp = np.diff(p, axis=0) / dts[:, None]
    mismatch = float(np.abs(dp - 0.5 * (v[1:] + v[:-1])).max())
    bound = float(max(sc.limits.a_max)) * period
    if mismatch > bound:
        _fail(f"{name}: velocity disagrees with the change of position by {mismatch:.3g} m/s (> {bound:.3g})")
    return {"samples": int(len(t)), "max_position_error_m": err, "rate_hz": float(1.0 / dts.mean()),
            "max_velocity_vs_dp_mps": mismatch, "velocity_vs_dp_bound_mps": bound}


def check_px4(folder: Path, traj: Trajectory, sc: Scenario, origins: dict) -> dict:
    """Read every ``<name>.px4.csv`` (csv module), reverse NED -> ENU, and check it."""

    out = {}
    for name in sc.names:
        path = Path(folder) / f"{name}.px4.csv"
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if tuple(reader.fieldnames or ()) != PX4_COLUMNS:
                _fail(f"{path}: columns {reader.fieldnames} are not {PX4_COLUMNS}")
            rows = list(reader)
        ts = np.array([int(r["timestamp"]) for r in rows], dtype=np.int64)
        P = ned_to_enu(np.array([[float(r[k]) for k in "xyz"] for r in rows]), np.asarray(origins[name]))
        V = ned_to_enu(np.array([[float(r[k]) for k in ("vx", "vy", "vz")] for r in rows]))
        out[name] = _check_stream(name, ts * 1e-6 + float(traj.t[0]), P, V, traj, sc, PX4_RATE)
    return {"reader": "csv.DictReader, NED -> ENU reversed about each local origin", "agents": out}


def check_mcap(path: Path, traj: Trajectory, sc: Scenario) -> dict:
    """Decode every message of the MCAP file with the mcap reader and check paths and trajectory."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from safeform.flight.ros2 import TOPICS

    counts: dict[str, int] = {}
    last: dict[str, int] = {}
    paths: dict[str, Any] = {}
    traj_msg: Any = None
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            if topic in last and message.log_time <= last[topic]:
                _fail(f"{path}: {topic}: log times not strictly increasing")
            last[topic] = message.log_time
            if topic == TOPICS["trajectory"]:
                traj_msg = decoded
            elif topic.endswith("/path"):
                paths[topic] = decoded
    t0 = float(traj.t[0])
    out = {}
    if traj_msg is None or list(traj_msg.joint_names) != list(sc.names):
        _fail(f"{path}: no {TOPICS['trajectory']} message naming the agents {sc.names}")
    tt = np.array([pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9 for pt in traj_msg.points]) + t0
    for i, name in enumerate(sc.names):
        msg: Any = paths.get(TOPICS["path"].format(agent=name))
        if msg is None:
            _fail(f"{path}: no path of {name}")
        tp = np.array([ps.header.stamp.sec + ps.header.stamp.nanosec * 1e-9 for ps in msg.poses])
        pp = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in msg.poses])
        P = np.array([[pt.transforms[i].translation.x, pt.transforms[i].translation.y, pt.transforms[i].translation.z]
                      for pt in traj_msg.points])
        V = np.array([[pt.velocities[i].linear.x, pt.velocities[i].linear.y, pt.velocities[i].linear.z]
                      for pt in traj_msg.points])
        if not (np.allclose(tp, tt, rtol=0, atol=1e-9) and np.array_equal(pp, P)):
            _fail(f"{path}: the path of {name} differs from its joint in the trajectory")
        out[name] = _check_stream(name, tt, P, V, traj, sc, PX4_RATE)
    return {"reader": "mcap.reader.make_reader + mcap_ros2 DecoderFactory, every message decoded",
            "messages": counts, "agents": out}
