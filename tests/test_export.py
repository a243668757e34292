"""``safeform export``: every format read back with its ecosystem's own reader and measured.

One small run folder (eleven_spheres, qp filter, t_max = 4 s) is planned once for the
module; each format is exported from it and checked here independently of the exporter's
own read-back: the CSV with Crazyswarm2's ``numpy.loadtxt`` call and a polynomial
evaluation of its own, the PX4 stream with the NED conversion reversed by hand, the MCAP
with the mcap reader decoding every message, the MAVSDK script against a mocked System.
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import shutil
import subprocess
import sys
import types
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import safeform
from safeform.flight import export as ex
from safeform.flight import polyfit
from safeform.sim.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "eleven_spheres.yaml"
CM = 0.01


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run folder of eleven_spheres (qp filter) cut to 4 s, with its record and scenario."""
    sc = safeform.prepare_scenario(SCENARIO).with_overrides(simulation={"t_max": 4.0})
    res = safeform.plan(sc)
    assert res.audit.passed
    folder = res.save(tmp_path_factory.mktemp("run") / "eleven", artifacts=False)
    return folder, res.trajectory, res.scenario


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory):
    """Each format exported once: format -> (out folder, ExportResult)."""
    folder = run[0]
    base = tmp_path_factory.mktemp("out")
    return {fmt: (base / fmt, ex.export(folder, fmt, base / fmt)) for fmt in ex.FORMATS}


def _eval_csv(rows: np.ndarray, t: np.ndarray, d: int = 0) -> np.ndarray:
    """Evaluate uav_trajectories rows (N, 33) at t (T,): the d-th derivative, (T, 3).
    Written apart from polyfit.PiecewisePoly, with numpy's polynomial class."""
    from numpy.polynomial import Polynomial

    ends = np.cumsum(rows[:, 0])
    idx = np.minimum(np.searchsorted(ends, t - 1e-12, side="left"), len(rows) - 1)
    start = ends - rows[:, 0]
    out = np.zeros((len(t), 3))
    for i in range(len(rows)):
        m = idx == i
        for ax in range(3):
            poly = Polynomial(rows[i, 1 + 8 * ax: 9 + 8 * ax]).deriv(d)
            out[m, ax] = poly(t[m] - start[i])
    return out


# ---- crazyswarm2 / cflib ---------------------------------------------------------------------


def test_crazyswarm2_csv_reads_back_within_1_cm_continuous_and_in_the_boxes(run, exported):
    _, traj, sc = run
    out, res = exported["crazyswarm2"]
    t = traj.t - traj.t[0]
    for i, name in enumerate(sc.names):
        path = out / f"{name}.csv"
        assert path.read_text().splitlines()[0] == (
            "duration," + ",".join(f"{a}^{j}" for a in ("x", "y", "z", "yaw") for j in range(8)))
        rows = np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)  # Crazyswarm2's call
        assert 1 <= len(rows) <= 31
        assert np.all(rows[:, 25:] == 0)  # yaw 0
        assert abs(rows[:, 0].sum() - t[-1]) < 1e-9
        err = np.abs(_eval_csv(rows, t) - traj.p[:, i]).max()
        assert err <= CM, (name, err)
        assert res.manifest["readback"]["agents"][name]["max_error"] == pytest.approx(err, abs=1e-9)
        v, a = _eval_csv(rows, t, 1), _eval_csv(rows, t, 2)
        assert (np.abs(v) <= np.asarray(sc.limits.v_max)).all()
        assert (np.abs(a) <= np.asarray(sc.limits.a_max)).all()
        knots = np.cumsum(rows[:-1, 0])
        for d in range(3):  # continuity of p, v, a at every knot
            left = _eval_csv(rows, knots - 1e-12, d)
            right = _eval_csv(rows, knots + 1e-12, d)
            assert np.abs(left - right).max() < 1e-6, (name, d)
        assert np.abs(v[0]).max() < 1e-9  # starts at rest, like the record


def test_sampled_crazyswarm2_polynomials_audit_clean(exported):
    out, res = exported["crazyswarm2"]
    audit = json.loads((out / "audit.json").read_text())
    assert audit["passed"] is True
    assert all(c["violating_samples"] == 0 for c in audit["constraints"] if c["hard"])
    assert res.audit_passed and res.manifest["audit_of_sampled_polynomials"]["violations"] == []


def test_crazyswarm2_script_and_yaml_fragment(run, exported):
    import yaml

    _, traj, sc = run
    out, _ = exported["crazyswarm2"]
    script = (out / "fly_crazyswarm2.py").read_text()
    compile(script, "fly_crazyswarm2.py", "exec")
    assert "uploadTrajectory(0, 0, traj)" in script and "startTrajectory(0, timescale=1.0, relative=False)" in script
    robots = yaml.safe_load((out / "crazyflies.yaml").read_text())["robots"]
    assert list(robots) == list(sc.names)
    for i, name in enumerate(sc.names):
        assert robots[name]["initial_position"] == pytest.approx([*traj.p[0, i, :2], 0.0], abs=1e-6)


def test_cflib_pieces_pack_with_cflibs_classes_into_4096_bytes(run, exported):
    from cflib.crazyflie.mem import Poly4D

    _, _, sc = run
    out, res = exported["cflib"]
    compile((out / "fly_cflib.py").read_text(), "fly_cflib.py", "exec")
    for name in sc.names:
        rows = np.loadtxt(out / f"{name}.csv", delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
        pieces = [Poly4D(r[0], Poly4D.Poly(list(r[1:9])), Poly4D.Poly(list(r[9:17])), Poly4D.Poly(list(r[17:25])),
                         Poly4D.Poly(list(r[25:33]))) for r in rows]
        size = sum(len(p.pack()) for p in pieces)
        assert size == 132 * len(rows) <= 4096
        # the firmware's float32 coefficients: still within 1 cm and the boxes at the samples
        _, traj, _ = run
        r32 = rows.astype(np.float32).astype(float)
        t = traj.t - traj.t[0]
        i = list(sc.names).index(name)
        assert np.abs(_eval_csv(r32, t) - traj.p[:, i]).max() <= CM
        assert (np.abs(_eval_csv(r32, t, 2)) <= np.asarray(sc.limits.a_max)).all()
        assert (np.abs(_eval_csv(r32, t, 1)) <= np.asarray(sc.limits.v_max)).all()
        assert res.manifest["agents"][name]["cflib_bytes"] == size
    # 31 pieces fill the memory, 32 do not fit
    assert 31 * 132 <= ex.TRAJECTORY_MEMORY < 32 * 132


def test_a_free_fit_overshoots_a_max_the_constrained_one_does_not():
    """A bang-bang record (a = +-1 m/s^2, switching every 0.6 s): fitted without the box, the
    pieces overshoot a_max at the switches; with it they stay inside and within 1 cm."""
    dt = 0.005
    t = np.arange(0, 3.6 + dt / 2, dt)
    a = np.where((t // 0.6) % 2 == 0, 1.0, -1.0)
    v = np.concatenate([[0.0], np.cumsum(a[:-1]) * dt])
    x = np.concatenate([[0.0], np.cumsum(v[:-1]) * dt])
    knots = polyfit.piece_layout(len(t), 12)
    tol = np.full(len(t), 0.005)
    free = polyfit.fit_axis(t, x, tol, 100.0, 100.0, knots)
    held = polyfit.fit_axis(t, x, tol, 100.0, 1.0, knots)
    peak = lambda c: np.abs(polyfit.PiecewisePoly(np.diff(t[knots]), np.repeat(c[:, None], 3, 1)).evaluate(t, 2)).max()
    assert peak(free) > 1.0 + 1e-3
    assert peak(held) <= 1.0
    err = np.abs(polyfit.PiecewisePoly(np.diff(t[knots]), np.repeat(held[:, None], 3, 1)).evaluate(t)[:, 0] - x).max()
    assert err <= 0.005 + 1e-9


def _synthetic(t_end: float, period: float, dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """A record at rest at first, bang-bang at +-0.9 m/s^2 per axis with the given period: t (T,), p (T, 3)."""
    t = np.arange(0, t_end + dt / 2, dt)
    a = 0.9 * np.where(((t + 1e-9) // (period / 2)) % 2 == 0, 1.0, -1.0)
    v = np.concatenate([[0.0], np.cumsum(a[:-1]) * dt])
    x = np.concatenate([[0.0], np.cumsum(v[:-1]) * dt])
    return t, np.stack([x, -x, 0.5 * x], axis=1)


def test_a_long_flight_gets_31_longer_pieces_within_the_tolerance():
    t, p = _synthetic(40.0, 4.0)  # 40 s, 20 switches per axis: 160 pieces at the preferred 0.25 s
    assert polyfit.default_pieces(40.0) == 31
    pp = polyfit.fit_agent(t, p, np.full(3, 3.0), np.full(3, 1.0), ex.FIT_TOLERANCE, 31)
    m = polyfit.measure(pp, t, p, np.full(3, 3.0), np.full(3, 1.0))
    assert pp.n_pieces == 31 and m.max_error <= ex.FIT_TOLERANCE + 1e-9 and m.acceleration_margin >= 0


def _long_run(run, tmp_path, t_end: float, period: float) -> Path:
    """A copy of the run folder whose record is a synthetic flight of every agent."""
    _, traj, sc = run
    t, p = _synthetic(t_end, period)
    T = len(t)
    P = np.asarray(traj.p[0])[None, :, :] + p[:, None, :]
    V = np.zeros_like(P)
    V[:-1] = np.diff(P, axis=0) / (t[1] - t[0])
    rows = {name: np.zeros((T,) + np.shape(getattr(traj, name))[1:], dtype=np.asarray(getattr(traj, name)).dtype)
            for name in ("filter_status", "slack", "active_rows", "intervention", "solver_iterations", "solve_time",
                         "target", "filter_reason")}
    long = replace(traj, t=t, p=P, v=V, v_nom=V.copy(), dt=float(t[1] - t[0]), **rows)
    folder = tmp_path / "long"
    folder.mkdir()
    long.save(folder / "trajectory.npz")
    shutil.copy(run[0] / "scenario.yaml", folder / "scenario.yaml")
    return folder


@pytest.mark.slow
def test_a_flight_that_does_not_fit_in_31_pieces_is_refused_plainly(run, tmp_path):
    folder = _long_run(run, tmp_path, 120.0, 1.3)  # 92 switches per axis in 2 minutes
    before = sorted(p.name for p in folder.iterdir())
    res = _cli("export", str(folder), "--format", "crazyswarm2", "--out", str(tmp_path / "cs2"))
    assert res.returncode == 2, res.stderr
    line = res.stderr.strip()
    assert "\n" not in line and "F1" in line and "31" in line and "does not fit" in line, line
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "cs2").exists()
    assert sorted(p.name for p in folder.iterdir()) == before


# ---- px4 --------------------------------------------------------------------------------------


def test_enu_to_ned_and_back():
    origin = np.array([2.0, 1.0, 0.0])
    p = np.array([[3.0, 5.0, 1.5], [2.0, 1.0, 0.0]])
    ned = ex.enu_to_ned(p, origin)
    assert ned.tolist() == [[4.0, 1.0, -1.5], [0.0, 0.0, -0.0]]  # north = y, east = x, down = -z
    assert np.allclose(ex.ned_to_enu(ned, origin), p)
    assert ex.enu_to_ned(np.array([1.0, 0.0, 0.0])).tolist() == [0.0, 1.0, -0.0]  # east stays east
    assert ex.enu_yaw_to_ned(0.0) == pytest.approx(np.pi / 2)  # facing east
    assert ex.enu_yaw_to_ned(np.pi / 2) == pytest.approx(0.0)  # facing north


def _read_px4(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {k: np.asarray(data[k]) for k in data.dtype.names}


def test_px4_stream_reads_back_in_enu_at_50_hz(run, exported):
    _, traj, sc = run
    out, res = exported["px4"]
    origins = res.manifest["local_origins_enu_m"]
    for i, name in enumerate(sc.names):
        d = _read_px4(out / f"{name}.px4.csv")
        assert list(d) == ["timestamp", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "yaw"]
        ts = d["timestamp"].astype(np.int64)
        assert (np.diff(ts) == 20000).all() and ts[0] == 0  # us, monotonic, 50 Hz
        o = np.asarray(origins[name])
        assert o.tolist() == pytest.approx([*traj.p[0, i, :2], 0.0], abs=1e-6)
        enu = np.stack([d["y"] + o[0], d["x"] + o[1], -d["z"] + o[2]], axis=1)  # NED reversed by hand
        rows = np.round(ts * 1e-6 / traj.dt).astype(int)
        assert np.abs(enu - traj.p[rows, i]).max() <= CM
        v_enu = np.stack([d["vy"], d["vx"], -d["vz"]], axis=1)
        dp = np.diff(enu, axis=0) / 0.02
        assert np.abs(dp - 0.5 * (v_enu[1:] + v_enu[:-1])).max() <= max(sc.limits.a_max) * 0.02
        a_enu = np.stack([d["ay"], d["ax"], -d["az"]], axis=1)
        assert (np.abs(a_enu) <= np.asarray(sc.limits.a_max) + 1e-9).all()
        assert np.allclose(d["yaw"], np.pi / 2)


class _Log:
    def __init__(self):
        self.calls: list[tuple] = []
        self.now = 0.0


def _fake_mavsdk(log: _Log):
    """A mavsdk package stand-in: System records every call with the fake clock's time."""
    from collections import namedtuple

    offboard = types.ModuleType("mavsdk.offboard")
    offboard.PositionNedYaw = namedtuple("PositionNedYaw", "north_m east_m down_m yaw_deg")
    offboard.VelocityNedYaw = namedtuple("VelocityNedYaw", "north_m_s east_m_s down_m_s yaw_deg")
    offboard.AccelerationNed = namedtuple("AccelerationNed", "north_m_s2 east_m_s2 down_m_s2")
    offboard.OffboardError = type("OffboardError", (Exception,), {})

    class Part:
        def __init__(self, port, part):
            self.port, self.part = port, part

        def __getattr__(self, name):
            async def call(*args, **kwargs):
                log.calls.append((self.port, f"{self.part}.{name}", args, log.now))
            return call

    class Core:
        async def _states(self):
            yield types.SimpleNamespace(is_connected=True)

        def connection_state(self):
            return self._states()

    class System:
        def __init__(self, port=50051):
            self.port = port
            self.action = Part(port, "action")
            self.offboard = Part(port, "offboard")
            self.core = Core()

        async def connect(self, system_address=None):
            log.calls.append((self.port, "connect", (system_address,), log.now))

    pkg = types.ModuleType("mavsdk")
    pkg.System = System
    pkg.offboard = offboard
    return pkg, offboard


def test_mavsdk_script_arms_prestreams_starts_streams_and_lands(run, exported, monkeypatch):
    _, _, sc = run
    out, _ = exported["px4"]
    log = _Log()
    pkg, offboard = _fake_mavsdk(log)
    monkeypatch.setitem(sys.modules, "mavsdk", pkg)
    monkeypatch.setitem(sys.modules, "mavsdk.offboard", offboard)
    spec = importlib.util.spec_from_file_location("fly_px4_mavsdk", out / "fly_px4_mavsdk.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    async def sleep(s):
        log.now += max(s, 0.0)
        await asyncio.sleep(0)

    addresses = dict(mod.ADDRESSES)
    assert list(addresses) == list(sc.names)
    for i, name in enumerate(sc.names):  # one vehicle at a time: the fake clock is one vehicle's
        monkeypatch.setattr(mod, "ADDRESSES", {name: addresses[name]})
        log.calls, log.now = [], 0.0
        asyncio.run(mod.main(System=pkg.System, sleep=sleep, clock=lambda: log.now))
        mine = [c for c in log.calls if c[0] == 50051]
        assert mine[0][2] == (addresses[name],)
        kinds = [c[1] for c in mine]
        assert kinds[0] == "connect" and kinds[1] == "action.arm"
        start = kinds.index("offboard.start")
        pre = [c for c in mine[:start] if c[1] == "offboard.set_position_velocity_acceleration_ned"]
        assert pre and mine[start][3] - pre[0][3] >= 1.0  # >= 1 s of setpoints before offboard start
        assert kinds[-2:] == ["offboard.stop", "action.land"]
        d = _read_px4(out / f"{name}.px4.csv")
        sent = [c for c in mine[start + 1:] if c[1] == "offboard.set_position_velocity_acceleration_ned"]
        streamed = sent[-len(d["x"]):]
        pos = np.array([[s[2][0].north_m, s[2][0].east_m, s[2][0].down_m] for s in streamed])
        vel = np.array([[s[2][1].north_m_s, s[2][1].east_m_s, s[2][1].down_m_s] for s in streamed])
        acc = np.array([[s[2][2].north_m_s2, s[2][2].east_m_s2, s[2][2].down_m_s2] for s in streamed])
        assert np.array_equal(pos, np.stack([d["x"], d["y"], d["z"]], 1))
        assert np.array_equal(vel, np.stack([d["vx"], d["vy"], d["vz"]], 1))
        assert np.array_equal(acc, np.stack([d["ax"], d["ay"], d["az"]], 1))
        assert all(s[2][0].yaw_deg == pytest.approx(90.0) for s in streamed)
        times = np.array([s[3] for s in streamed])
        assert np.allclose(np.diff(times), 0.02, atol=1e-9)  # streamed at the file's timestamps


# ---- ros2 -------------------------------------------------------------------------------------


def test_mcap_decodes_every_message_and_matches_the_record(run, exported):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    _, traj, sc = run
    out, _ = exported["ros2"]
    seen: dict[str, list] = {}
    with open(out / "trajectory.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, msg in reader.iter_decoded_messages():
            seen.setdefault(channel.topic, []).append((schema.name, message.log_time, msg))
    assert seen["/safeform/trajectory"][0][0] == "trajectory_msgs/msg/MultiDOFJointTrajectory"
    jt = seen["/safeform/trajectory"][0][2]
    assert list(jt.joint_names) == list(sc.names)
    tt = np.array([pt.time_from_start.sec + 1e-9 * pt.time_from_start.nanosec for pt in jt.points])
    assert np.allclose(np.diff(tt), 0.02, atol=1e-9)
    rows = np.round(tt / traj.dt).astype(int)
    for i, name in enumerate(sc.names):
        schema, _, path = seen[f"/safeform/{name}/path"][0]
        assert schema == "nav_msgs/msg/Path" and path.header.frame_id == "world"
        P = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z] for q in path.poses])
        assert np.abs(P - traj.p[rows, i]).max() <= CM
        V = np.array([[pt.velocities[i].linear.x, pt.velocities[i].linear.y, pt.velocities[i].linear.z]
                      for pt in jt.points])
        assert np.abs(np.diff(P, axis=0) / 0.02 - 0.5 * (V[1:] + V[:-1])).max() <= max(sc.limits.a_max) * 0.02
    schema, _, obstacles = seen["/safeform/obstacles"][0]
    assert schema == "visualization_msgs/msg/MarkerArray"
    spheres = [m for m in obstacles.markers if m.ns == "obstacles"]
    assert len(spheres) == len(sc.obstacles) and all(m.type == 2 for m in spheres)
    assert spheres[0].scale.x == pytest.approx(2 * sc.obstacles[0].radius)
    inflated = [m for m in obstacles.markers if m.ns == "obstacles_inflated"]
    assert inflated[0].scale.x == pytest.approx(2 * (sc.obstacles[0].radius + sc.limits.R_S))
    safety = seen["/safeform/safety_spheres"]
    times = [lt for _, lt, _ in safety]
    assert len(safety) == len(tt) and all(b > a for a, b in zip(times, times[1:]))
    assert safety[5][2].markers[1].scale.x == pytest.approx(2 * sc.limits.R_S)
    assert safety[5][2].markers[1].pose.position.x == pytest.approx(traj.p[rows[5], 1, 0])


# ---- bad input ---------------------------------------------------------------------------------


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "safeform", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def _bad_runs(run, base: Path) -> dict[str, Path]:
    good = run[0]
    bad = {"missing": base / "nothing-here"}
    empty = base / "empty"
    empty.mkdir()
    bad["no trajectory"] = empty
    corrupt = base / "corrupt"
    shutil.copytree(good, corrupt)
    (corrupt / "trajectory.npz").write_bytes(b"not a zip")
    bad["corrupt trajectory"] = corrupt
    noscen = base / "noscen"
    shutil.copytree(good, noscen)
    (noscen / "scenario.yaml").unlink()
    bad["no scenario"] = noscen
    thin = base / "thin"
    shutil.copytree(good, thin)
    traj = Trajectory.load(good / "trajectory.npz")
    replace(traj, record_every=10).save(thin / "trajectory.npz")
    bad["record_every 10"] = thin
    return bad


@pytest.mark.slow
def test_bad_run_dir_exits_2_with_one_line_and_writes_nothing(run, tmp_path):
    for what, folder in _bad_runs(run, tmp_path).items():
        before = sorted(p.name for p in folder.iterdir()) if folder.exists() else None
        out = tmp_path / f"out-{what.replace(' ', '-')}"
        res = _cli("export", str(folder), "--format", "px4", "--out", str(out))
        assert res.returncode == 2, (what, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and str(folder) in lines[0], (what, res.stderr)
        assert not out.exists(), what
        after = sorted(p.name for p in folder.iterdir()) if folder.exists() else None
        assert after == before, what
    assert "record_every" in _cli("export", str(tmp_path / "thin"), "--format", "ros2").stderr


def test_an_out_folder_safeform_did_not_write_is_left_alone(run, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(safeform.errors.UsageError, match="not written by 'safeform export'"):
        ex.export(run[0], "px4", mine)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    again = tmp_path / "again"
    ex.export(run[0], "px4", again)
    ex.export(run[0], "px4", again)  # its own earlier export is replaced
    (again / "edited.txt").write_text("mine")
    with pytest.raises(safeform.errors.UsageError, match="did not write"):
        ex.export(run[0], "px4", again)
    assert (again / "edited.txt").read_text() == "mine" and (again / "export.json").is_file()


def test_the_fit_tolerance_shrinks_where_the_record_grazes_a_limit(run):
    _, traj, sc = run
    tol = ex.sample_tolerances(traj, sc)
    assert tol.shape == (traj.T, sc.n) and tol.max() == ex.FIT_TOLERANCE
    p = np.array(traj.p, dtype=float)
    p[:, 1] = p[:, 0] + np.array([2 * sc.limits.R_S + 0.002, 0.0, 0.0])  # 1 mm of separation margin each
    close = ex.sample_tolerances(replace(traj, p=p), sc)
    assert close[:, :2].max() <= 0.9 * 0.001 / np.sqrt(3) + 1e-12
    assert close[:, :2].min() >= ex.MIN_TOLERANCE
