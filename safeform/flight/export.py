"""``safeform export``: a run folder as the files that Crazyswarm2, cflib, PX4 and ROS 2 load.

Frames and units. The run's world frame is ENU (x east, y north, z up), metres, seconds.
Crazyswarm2 and cflib take it unchanged (their world frame is the motion-capture frame,
z up). PX4 takes NED about each vehicle's own local origin (see :func:`enu_to_ned`).
ROS 2 takes it unchanged in frame ``world`` (REP 103 is ENU). Every export measures what
it wrote by reading it back with the ecosystem's own reader (:mod:`safeform.flight.readback`).

Formats (one folder ``OUT``, written all at once; ``export.json`` lists what was measured):

* crazyswarm2 / cflib: ``<agent>.csv`` per drone, uav_trajectories layout, pieces fitted by
  :mod:`safeform.flight.polyfit`; ``crazyflies.yaml`` (a fragment with the start positions),
  and the script (``fly_crazyswarm2.py`` or ``fly_cflib.py``); the polynomials sampled at
  dt are audited (``audit.json``, ``audit.md``).
* px4: ``<agent>.px4.csv`` per vehicle, TrajectorySetpoint fields at ``PX4_RATE`` Hz, and
  ``fly_px4_mavsdk.py``.
* ros2: ``trajectory.mcap``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from safeform.errors import RunDirError, UsageError
from safeform.flight import polyfit
from safeform.flight.formats import (CSV_HEADER, ENU_TO_NED, FIT_TOLERANCE, FORMATS, MANIFEST, MATCH_TOLERANCE,
                                     PX4_COLUMNS, PX4_RATE, TRAJECTORY_MEMORY, ExportError, enu_to_ned,
                                     enu_yaw_to_ned, ned_to_enu)
from safeform.sim.trajectory import Trajectory, atomic_write_text
from safeform.world.scenario import Scenario

__all__ = ["CSV_HEADER", "ENU_TO_NED", "FIT_TOLERANCE", "FORMATS", "MANIFEST", "MATCH_TOLERANCE", "PX4_COLUMNS",
           "PX4_RATE", "TRAJECTORY_MEMORY", "ExportError", "enu_to_ned", "enu_yaw_to_ned", "ned_to_enu", "export",
           "load_run", "fit_run", "sample_tolerances", "sampled_trajectory", "stream", "csv_text", "cflib_pack"]

# ---- input ------------------------------------------------------------------------------


def load_run(run_dir: str | Path) -> tuple[Trajectory, Scenario]:
    """The record and the scenario of a run folder, checked for export.

    Raises:
        RunDirError: the folder, trajectory.npz or scenario.yaml is missing or corrupt, they
            do not match, the state diverged, or the run was recorded with record_every > 1
            (its velocity and acceleration between rows are unknown).
    """
    from safeform.analysis.audit import _check_record

    from safeform.sim.runfolder import read_run_folder

    traj, sc = read_run_folder(run_dir)
    tpath = Path(run_dir) / "trajectory.npz"
    try:
        _check_record(traj, sc)
    except RunDirError as exc:
        raise RunDirError(f"{tpath}: {exc}") from None
    if traj.record_every != 1:
        raise RunDirError(f"{tpath}: record_every: {traj.record_every} (> 1): the velocity and acceleration "
                          "between rows are unknown; plan again with simulation.record_every: 1")
    if traj.T < 3:
        raise RunDirError(f"{tpath}: t: {traj.T} rows, too short a flight to export")
    return traj, sc


def check_out(out: Path) -> None:
    """Refuse an output folder that exists and was not written by ``safeform export``.

    Raises:
        UsageError: ``out`` is a file, or a folder without this exporter's manifest.
    """
    if not out.exists() or out.is_dir() and not any(out.iterdir()):
        return
    if not out.is_dir() or not (out / MANIFEST).is_file():
        raise UsageError(f"{out}: --out exists and was not written by 'safeform export' (no {MANIFEST}); "
                         "choose another --out")
    try:
        ours = set(json.loads((out / MANIFEST).read_text(encoding="utf-8")).get("files", []))
    except (OSError, ValueError, AttributeError):
        ours = set()
    others = sorted(p.name for p in out.iterdir() if p.name not in ours)
    if others:
        raise UsageError(f"{out}: --out holds files 'safeform export' did not write ({', '.join(others[:3])}); "
                         "choose another --out")


# ---- sampled streams (px4, ros2) ------------------------------------------------------------


@dataclass
class Stream:
    """The record sampled at ``rate`` Hz: t (M,) s, p, v, a (M, n, 3) ENU, m, m/s, m/s^2.

    p is the record's position at its rows; v the central difference over one record step
    (the mean of the velocities before and after the row), a the second difference over
    one stream period (the record's mean acceleration around the row; within a_max).
    """

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    rate: float
    rows: np.ndarray


def stream(traj: Trajectory, rate: float = PX4_RATE) -> Stream:
    """Sample the record at ``rate`` Hz (a whole number of record steps apart; >= rate)."""
    dt = float(traj.dt)
    m = max(1, int(math.floor(1.0 / (rate * dt) + 1e-9)))
    rows = np.arange(0, traj.T, m)
    p = np.asarray(traj.p, dtype=float)
    v_rec = np.concatenate([np.zeros_like(p[:1]), np.asarray(traj.v, dtype=float)])
    # at rest before the record (as its agents start), on at the last velocity after it
    after = p[-1] + dt * np.arange(1, m + 1)[:, None, None] * v_rec[-1][None]
    pad = np.concatenate([p[:1].repeat(m, 0), p, after])
    v = 0.5 * (v_rec[rows] + v_rec[rows + 1])
    k = rows + m
    a = (pad[k + m] - 2 * pad[k] + pad[k - m]) / (m * dt) ** 2
    return Stream(t=np.asarray(traj.t, dtype=float)[rows], p=p[rows], v=v, a=a, rate=1.0 / (m * dt), rows=rows)


# ---- crazyswarm2 / cflib ---------------------------------------------------------------------




def csv_text(pp: polyfit.PiecewisePoly) -> str:
    """The uav_trajectories CSV of ``pp``: one row per piece, yaw 0, full float64 precision."""
    lines = [CSV_HEADER]
    for i in range(pp.n_pieces):
        vals = [float(pp.durations[i])] + [float(c) for ax in range(3) for c in pp.coeffs[i, ax]] + [0.0] * 8
        lines.append(",".join(repr(v) for v in vals))
    return "\n".join(lines) + "\n"


@dataclass
class Fit:
    """One agent's exported pieces and what they measure."""

    name: str
    pieces: polyfit.PiecewisePoly
    measured: polyfit.FitMeasure
    min_tolerance: float  # m, the least per-sample tolerance (where the record's margins are small)


#: The least per-sample tolerance, m: below it the record's margin is taken as touching.
MIN_TOLERANCE = 1e-5


def sample_tolerances(traj: Trajectory, sc: Scenario, tol: float = FIT_TOLERANCE) -> np.ndarray:
    """Per agent and sample, the per-axis tolerance that keeps the record's safety margins: (T, n) m.

    An agent moved by at most e per axis moves by at most sqrt(3) e; an obstacle margin
    (clearance, m) may take all of it, a pair's (separation over 2 R_S, range under R_C)
    half, since both agents move. The tolerance is the least of ``tol`` and 0.9 of those
    shares, and at least :data:`MIN_TOLERANCE`.
    """
    from safeform.world.geometry import ObstacleSet

    p = np.asarray(traj.p, dtype=float)
    T, n = p.shape[:2]
    lim = sc.limits
    margin = np.full((T, n), np.inf)
    obs = ObstacleSet.from_scenario(sc)
    if len(obs):
        for i in range(n):
            dist, limit = obs.limit_distances(p[:, i], float(lim.R_S))
            margin[:, i] = (dist - limit[None, :]).min(axis=1)
    mask = sc.range_pair_mask
    for i in range(n):
        for j in range(i + 1, n):
            d = np.linalg.norm(p[:, i] - p[:, j], axis=1)
            share = (d - 2 * float(lim.R_S)) / 2
            if mask[i, j]:
                share = np.minimum(share, (float(lim.R_C) - d) / 2)
            margin[:, i] = np.minimum(margin[:, i], share)
            margin[:, j] = np.minimum(margin[:, j], share)
    return np.clip(0.9 * margin / np.sqrt(3.0), MIN_TOLERANCE, tol)


def fit_run(traj: Trajectory, sc: Scenario, tol: float = FIT_TOLERANCE, n_pieces: int | None = None) -> list[Fit]:
    """Fit every agent (see :mod:`safeform.flight.polyfit`) within ``tol`` per axis, less
    where the record's safety margins are smaller (:func:`sample_tolerances`).

    Raises:
        ExportError: an agent's flight does not fit in 31 pieces within ``tol`` and the
            limits; the message names the agent and how many pieces it would need.
    """
    t = np.asarray(traj.t, dtype=float) - float(traj.t[0])
    v_max, a_max = np.asarray(sc.limits.v_max, float), np.asarray(sc.limits.a_max, float)
    N = polyfit.default_pieces(float(t[-1])) if n_pieces is None else int(n_pieces)
    if N > polyfit.MAX_PIECES:
        raise UsageError(f"--pieces: {N} is more than the {polyfit.MAX_PIECES} the trajectory memory holds")
    fits = []
    tols = sample_tolerances(traj, sc, tol)
    for i, name in enumerate(sc.names):
        p = np.asarray(traj.p[:, i], dtype=float)
        try:
            pp = polyfit.fit_agent(t, p, v_max, a_max, tols[:, i], N)
        except polyfit.FitError as exc:
            need = _pieces_needed(t, p, v_max, a_max, tols[:, i], N)
            raise ExportError(
                f"agent {name}: its {t[-1]:.3g} s flight does not fit in {N} pieces within {tol * 1000:g} mm of the "
                f"record and the limits ({exc}); {need} and the Crazyflie holds at most {polyfit.MAX_PIECES}: "
                "export a shorter flight (a smaller simulation.t_max, or stop_at_arrival)") from None
        m = polyfit.measure(pp, t, p, v_max, a_max)
        over = float((np.abs(pp.evaluate(t) - p).max(axis=1) - tols[:, i]).max())
        if over > 1e-9 or m.velocity_margin < 0 or m.acceleration_margin < 0:
            raise ExportError(f"agent {name}: the fit misses: error {m.max_error:.3g} m (beyond its tolerance by "
                              f"{over:.3g} m), "
                              f"velocity margin {m.velocity_margin:.3g} m/s, acceleration margin "
                              f"{m.acceleration_margin:.3g} m/s^2")
        fits.append(Fit(name=name, pieces=pp, measured=m, min_tolerance=float(tols[:, i].min())))
    return fits


def _pieces_needed(t, p, v_max, a_max, tol, tried: int) -> str:
    """A measured statement of how many pieces the flight needs (doubling up to 8 times 31)."""
    n = tried
    while n < 8 * polyfit.MAX_PIECES and n * 2 < len(t) - 1:
        n *= 2
        try:
            polyfit.fit_agent(t, p, v_max, a_max, tol, n)
            return f"it fits in {n} pieces"
        except polyfit.FitError:
            continue
    return f"it does not fit in {n} pieces either"


def sampled_trajectory(pieces: list[polyfit.PiecewisePoly], traj: Trajectory) -> Trajectory:
    """The polynomials sampled at the record's times as a :class:`Trajectory` (for the audit).

    p[k] = pieces(t_k); v[k] = (p[k+1] - p[k]) / dt (the contract's p[k+1] = p[k] + dt v[k]),
    the last row's v the polynomials' velocity at the end.
    """
    t = np.asarray(traj.t, dtype=float)
    tl = t - t[0]
    P = np.stack([pp.evaluate(tl) for pp in pieces], axis=1)
    V = np.empty_like(P)
    V[:-1] = np.diff(P, axis=0) / float(traj.dt)
    V[-1] = np.stack([pp.evaluate(tl[-1:], 1)[0] for pp in pieces])
    return replace(traj, p=P, v=V, v_nom=V.copy())


def cflib_pack(pp: polyfit.PiecewisePoly) -> bytes:
    """The pieces packed with cflib's own ``Poly4D`` (float32, 132 bytes a piece)."""
    from cflib.crazyflie.mem import Poly4D

    data = bytearray()
    for i in range(pp.n_pieces):
        axes = [Poly4D.Poly([float(c) for c in pp.coeffs[i, k]]) for k in range(3)]
        data += Poly4D(float(pp.durations[i]), *axes, Poly4D.Poly([0.0] * 8)).pack()
    return bytes(data)


# ---- scripts --------------------------------------------------------------------------------

_CRAZYSWARM2 = '''#!/usr/bin/env python3
"""Fly the safeform export {run!r} on Crazyswarm2 (written by 'safeform export --format crazyswarm2').

Start the server with crazyflies.yaml's robots merged into your crazyflie/config/crazyflies.yaml
(each drone on the ground below its start), then run this file. World frame: the plan's ENU
frame = your motion-capture frame (z up), m.
Every drone takes off, goes to its start, and all start their trajectories at once
(one broadcast startTrajectory, relative=False); they land where the plan ends.
"""
from pathlib import Path

import numpy as np
from crazyflie_py import Crazyswarm
from crazyflie_py.uav_trajectory import Trajectory

HERE = Path(__file__).resolve().parent
DRONES = {drones!r}  # Crazyswarm2 name -> (trajectory CSV, start position m)
TAKEOFF_HEIGHT = 0.5  # m, below every start height or equal to it
DURATION = {duration!r}  # s, the longest trajectory


def main():
    swarm = Crazyswarm()
    time_helper = swarm.timeHelper
    cfs = swarm.allcfs.crazyfliesByName
    for name, (csv, _) in DRONES.items():
        traj = Trajectory()
        traj.loadcsv(str(HERE / csv))
        cfs[name].uploadTrajectory(0, 0, traj)
    swarm.allcfs.takeoff(targetHeight=TAKEOFF_HEIGHT, duration=3.0)
    time_helper.sleep(3.5)
    for name, (_, start) in DRONES.items():
        cfs[name].goTo(np.array(start), 0.0, 4.0)
    time_helper.sleep(4.5)
    swarm.allcfs.startTrajectory(0, timescale=1.0, relative=False)
    time_helper.sleep(DURATION + 1.0)
    swarm.allcfs.land(targetHeight=0.04, duration=4.0)
    time_helper.sleep(4.5)


if __name__ == "__main__":
    main()
'''

_CFLIB = '''#!/usr/bin/env python3
"""Fly the safeform export {run!r} with cflib's high-level commander (one radio, several URIs).

Written by 'safeform export --format cflib'. Set URIS to your Crazyflies; the world frame is
the plan's ENU frame = your positioning system's frame (z up), m. Each drone's pieces are
packed with cflib's Poly4D, written to trajectory memory, defined with define_trajectory and
started together with start_trajectory(relative_position=False).
"""
import time
from pathlib import Path

import numpy as np
import cflib.crtp
from cflib.crazyflie.mem import MemoryElement, Poly4D
from cflib.crazyflie.swarm import CachedCfFactory, Swarm

HERE = Path(__file__).resolve().parent
URIS = {uris!r}  # drone name -> URI: edit
DRONES = {drones!r}  # drone name -> (trajectory CSV, start position m)
DURATION = {duration!r}  # s
MEMORY = 4096  # bytes of trajectory memory


def load_pieces(csv):
    data = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
    return [Poly4D(row[0], Poly4D.Poly(list(row[1:9])), Poly4D.Poly(list(row[9:17])),
                   Poly4D.Poly(list(row[17:25])), Poly4D.Poly(list(row[25:33]))) for row in data]


def upload(scf, name):
    pieces = load_pieces(HERE / DRONES[name][0])
    size = sum(len(p.pack()) for p in pieces)
    assert size <= MEMORY, f"{{name}}: {{size}} bytes do not fit in {{MEMORY}}"
    mem = scf.cf.mem.get_mems(MemoryElement.TYPE_TRAJ)[0]
    mem.trajectory = pieces
    if not mem.write_data_sync():
        raise RuntimeError(f"{{name}}: trajectory upload failed")
    scf.cf.high_level_commander.define_trajectory(1, 0, len(pieces))


def go_to_start(scf, name):
    hlc = scf.cf.high_level_commander
    hlc.takeoff(0.5, 3.0)
    time.sleep(3.5)
    x, y, z = DRONES[name][1]
    hlc.go_to(x, y, z, 0.0, 4.0)
    time.sleep(4.5)


def start(scf, name):
    scf.cf.high_level_commander.start_trajectory(1, 1.0, relative_position=False)


def land(scf, name):
    scf.cf.high_level_commander.land(0.04, 4.0)
    time.sleep(4.5)


def main():
    cflib.crtp.init_drivers()
    names = {{uri: name for name, uri in URIS.items()}}
    with Swarm(list(URIS.values()), factory=CachedCfFactory(rw_cache="./cache")) as swarm:
        args = {{uri: [names[uri]] for uri in URIS.values()}}
        swarm.parallel_safe(upload, args_dict=args)
        swarm.parallel_safe(go_to_start, args_dict=args)
        swarm.parallel_safe(start, args_dict=args)
        time.sleep(DURATION + 1.0)
        swarm.parallel_safe(land, args_dict=args)


if __name__ == "__main__":
    main()
'''

_MAVSDK = '''#!/usr/bin/env python3
"""Fly the safeform export {run!r} on PX4 in offboard mode with MAVSDK-Python.

Written by 'safeform export --format px4'. One mavsdk_server per vehicle (System(port=...)),
each vehicle connected at ADDRESSES[name]. Per vehicle: arm; stream its first setpoint for
PRESTREAM s (PX4 needs setpoints before offboard starts); offboard start; at a common start
time stream <name>.px4.csv at its timestamps (TrajectorySetpoint fields, NED about the
vehicle's local origin, m, m/s, m/s^2, yaw rad); then land.
Frame: NED = (y, x, -z) of the plan's ENU minus the local origin (ORIGINS, ENU m: the ground
below each vehicle's start, where its estimator must start).
"""
import asyncio
import csv
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ADDRESSES = {addresses!r}  # vehicle -> MAVSDK address: edit
ORIGINS = {origins!r}  # vehicle -> local origin, ENU m (informative)
PRESTREAM = 1.5  # s of setpoints before offboard start (>= 1 s)
HOLD = 5.0  # s at the first setpoint before the common start


def load(name):
    with open(HERE / f"{{name}}.px4.csv", newline="") as fh:
        return [{{k: float(v) for k, v in row.items()}} for row in csv.DictReader(fh)]


def setpoint(row):
    from mavsdk.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

    yaw = math.degrees(row["yaw"])
    return (PositionNedYaw(row["x"], row["y"], row["z"], yaw), VelocityNedYaw(row["vx"], row["vy"], row["vz"], yaw),
            AccelerationNed(row["ax"], row["ay"], row["az"]))


async def fly(drone, rows, start_at, sleep, clock):
    first = setpoint(rows[0])
    await drone.action.arm()
    t_end = clock() + PRESTREAM
    while clock() < t_end:
        await drone.offboard.set_position_velocity_acceleration_ned(*first)
        await sleep(0.02)
    await drone.offboard.start()
    while clock() < start_at:
        await drone.offboard.set_position_velocity_acceleration_ned(*first)
        await sleep(min(0.02, start_at - clock()))
    t0 = rows[0]["timestamp"]
    for row in rows:
        due = start_at + (row["timestamp"] - t0) * 1e-6
        if due > clock():
            await sleep(due - clock())
        await drone.offboard.set_position_velocity_acceleration_ned(*setpoint(row))
    await drone.offboard.stop()
    await drone.action.land()


async def connect(name, index, System):
    drone = System(port=50051 + index)
    await drone.connect(system_address=ADDRESSES[name])
    async for state in drone.core.connection_state():
        if state.is_connected:
            break
    return drone


async def main(System=None, sleep=asyncio.sleep, clock=None):
    if System is None:
        from mavsdk import System
    clock = clock or asyncio.get_running_loop().time
    drones = [await connect(name, i, System) for i, name in enumerate(ADDRESSES)]
    start_at = clock() + PRESTREAM + HOLD
    await asyncio.gather(*(fly(d, load(n), start_at, sleep, clock) for d, n in zip(drones, ADDRESSES)))


if __name__ == "__main__":
    asyncio.run(main())
    sys.exit(0)
'''


# ---- the export -----------------------------------------------------------------------------


@dataclass
class ExportResult:
    """What one export wrote and measured (``export.json``)."""

    format: str
    out: Path
    files: list[str]
    manifest: dict = field(default_factory=dict)
    audit_passed: bool = True


def export(run_dir: str | Path, fmt: str, out: str | Path | None = None) -> ExportResult:
    """Export the run folder ``run_dir`` in format ``fmt`` into ``out`` (default
    ``RUN_DIR/export-<fmt>``), all files at once; measure it by reading it back.

    Raises:
        RunDirError: the run folder is bad (nothing is written).
        UsageError: unknown format, or ``out`` holds files this exporter did not write.
        ExportError: the run cannot be expressed in the format (e.g. too many pieces).
    """
    from safeform.sim.runfolder import RunFolder

    if fmt not in FORMATS:
        raise UsageError(f"--format: {fmt!r} is not one of {', '.join(FORMATS)}")
    traj, sc = load_run(run_dir)
    out = Path(out) if out is not None else Path(run_dir) / f"export-{fmt}"
    check_out(out)
    writers = {"crazyswarm2": _export_crazyflie, "cflib": _export_crazyflie, "px4": _export_px4, "ros2": _export_ros2}
    with RunFolder(out) as staging:
        result = writers[fmt](traj, sc, fmt, staging.path, str(run_dir))
        result.out = out
        result.files = sorted([p.name for p in staging.path.iterdir()] + [MANIFEST])
        result.manifest = {"safeform export": fmt, "run_dir": str(run_dir), "scenario": sc.name,
                           "files": result.files, **result.manifest}
        atomic_write_text(staging.path / MANIFEST, json.dumps(result.manifest, indent=2, default=float) + "\n")
    return result


def _starts(traj: Trajectory, sc: Scenario) -> dict[str, list[float]]:
    return {name: [round(float(x), 6) for x in traj.p[0, i]] for i, name in enumerate(sc.names)}


def _export_crazyflie(traj, sc, fmt, folder: Path, run: str) -> ExportResult:
    from safeform.analysis.audit import audit_trajectory, write_audit
    from safeform.flight import readback

    fits = fit_run(traj, sc)
    starts = _starts(traj, sc)
    packed = {}
    for f in fits:
        atomic_write_text(folder / f"{f.name}.csv", csv_text(f.pieces))
        if fmt == "cflib":
            size = len(cflib_pack(f.pieces))
            if size > TRAJECTORY_MEMORY:
                raise ExportError(f"agent {f.name}: {size} bytes of pieces do not fit in {TRAJECTORY_MEMORY}")
            packed[f.name] = size
    back = readback.read_crazyswarm2(folder, sc.names)
    check = readback.check_pieces(back, traj, sc)
    sampled = sampled_trajectory(back, traj)
    report = audit_trajectory(sampled, sc, run_dir=f"{run} ({fmt} export, polynomials sampled at dt)")
    write_audit(report, folder)
    duration = float(traj.t[-1] - traj.t[0])
    drones = {name: (f"{name}.csv", starts[name]) for name in sc.names}
    yaml_lines = ["# Crazyswarm2 crazyflies.yaml fragment (safeform export): merge into robots:, set the URIs.",
                  "# initial_position: on the ground below each drone's start (world frame = the plan's ENU, m).",
                  "robots:"]
    for i, name in enumerate(sc.names):
        x, y, _ = starts[name]
        yaml_lines += [f"  {name}:", "    enabled: true", f"    uri: radio://0/80/2M/E7E7E7E7{i:02X}",
                       f"    initial_position: [{x}, {y}, 0.0]", "    type: cf21"]
    atomic_write_text(folder / "crazyflies.yaml", "\n".join(yaml_lines) + "\n")
    if fmt == "crazyswarm2":
        atomic_write_text(folder / "fly_crazyswarm2.py", _CRAZYSWARM2.format(run=run, drones=drones, duration=duration))
    else:
        uris = {name: f"radio://0/80/2M/E7E7E7E7{i:02X}" for i, name in enumerate(sc.names)}
        atomic_write_text(folder / "fly_cflib.py", _CFLIB.format(run=run, drones=drones, uris=uris, duration=duration))
    low = [n for n in sc.names if starts[n][2] < 0.3]
    manifest = {
        "frame": "world = the plan's ENU frame (z up), m; yaw 0",
        "fit_tolerance_m": FIT_TOLERANCE,
        "agents": {f.name: {"pieces": f.pieces.n_pieces, "fit": f.measured.to_json(),
                            "least_sample_tolerance_m": f.min_tolerance,
                            **({"cflib_bytes": packed[f.name]} if f.name in packed else {})} for f in fits},
        "readback": check,
        "audit_of_sampled_polynomials": {"passed": report.passed, "violations": report.hard_violations},
        **({"warning": f"agents {low} start below 0.3 m: the takeoff height; raise the plan or fly from there"}
           if low else {}),
    }
    return ExportResult(format=fmt, out=folder, files=[], manifest=manifest, audit_passed=report.passed)




def _export_px4(traj, sc, fmt, folder: Path, run: str) -> ExportResult:
    from safeform.flight import readback

    s = stream(traj, PX4_RATE)
    starts = _starts(traj, sc)
    origins = {n: [starts[n][0], starts[n][1], 0.0] for n in sc.names}
    ts = np.round((s.t - s.t[0]) * 1e6).astype(np.int64)
    yaw = enu_yaw_to_ned(0.0)
    for i, name in enumerate(sc.names):
        P = enu_to_ned(s.p[:, i], np.asarray(origins[name]))
        V, A = enu_to_ned(s.v[:, i]), enu_to_ned(s.a[:, i])
        rows = [",".join(PX4_COLUMNS)]
        for k in range(len(ts)):
            rows.append(",".join([str(int(ts[k]))] + [repr(float(x)) for x in (*P[k], *V[k], *A[k])] + [repr(yaw)]))
        atomic_write_text(folder / f"{name}.px4.csv", "\n".join(rows) + "\n")
    addresses = {n: f"udp://:{14540 + i}" for i, n in enumerate(sc.names)}
    atomic_write_text(folder / "fly_px4_mavsdk.py", _MAVSDK.format(run=run, addresses=addresses, origins=origins))
    check = readback.check_px4(folder, traj, sc, origins)
    manifest = {"frame": "NED about each vehicle's local origin: (north, east, down) = (y, x, -z) of ENU minus origin",
                "local_origins_enu_m": origins, "rate_hz": s.rate, "yaw_ned_rad": yaw,
                "fields": "TrajectorySetpoint: timestamp (us from the start), position, velocity, acceleration, yaw",
                "readback": check}
    return ExportResult(format=fmt, out=folder, files=[], manifest=manifest)


def _export_ros2(traj, sc, fmt, folder: Path, run: str) -> ExportResult:
    from safeform.flight import readback, ros2

    s = stream(traj, PX4_RATE)
    path = folder / "trajectory.mcap"
    ros2.write_mcap(path, s, sc)
    check = readback.check_mcap(path, traj, sc)
    manifest = {"frame": "world (ENU, REP 103), m", "rate_hz": s.rate,
                "topics": ros2.TOPICS, "readback": check}
    return ExportResult(format=fmt, out=folder, files=[], manifest=manifest)
