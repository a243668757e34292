"""safeform fly: the plan flown on rotorpy's rigid-body quadrotor, judged from the flown record.

One short eleven_spheres plan (qp filter, t_max 1.5 s) is flown once on the crazyflie model
and shared; a crafted one-agent run asks for more acceleration than the airframe has.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

import safeform
from safeform.cli import main
from safeform.sim.runfolder import scenario_yaml
from safeform.sim.trajectory import Trajectory
from safeform.world.scenario import load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"

rotorpy = pytest.importorskip("rotorpy", reason="the 'flight' extra (rotorpy) is not installed")

from safeform.flight import fly as F  # noqa: E402 - after the skip
from safeform.flight.run import FlyResult, load_run  # noqa: E402


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A 1.5 s eleven_spheres plan with the qp filter, saved as a run folder (core files)."""
    sc = load_scenario(ELEVEN).with_overrides(simulation={"t_max": 1.5})
    out = tmp_path_factory.mktemp("plan") / "eleven"
    safeform.plan(sc, filter="qp").save(out, artifacts=False)
    return out


@pytest.fixture(scope="module")
def flown(run_dir) -> tuple[int, Path, str, FlyResult]:
    """``safeform fly RUN_DIR`` on the crazyflie: exit code, fly folder, stdout, and the
    result (kept from the command's own call, so that the suite flies it once)."""
    import contextlib
    import io

    import safeform.flight.run as run_mod

    kept = []
    real = run_mod.judge

    def keep(*args, **kw):
        kept.append(real(*args, **kw))
        return kept[-1]

    buf = io.StringIO()
    run_mod.judge = keep
    try:
        with contextlib.redirect_stdout(buf):
            rc = main(["fly", str(run_dir)])
    finally:
        run_mod.judge = real
    return rc, run_dir / "fly-crazyflie", buf.getvalue(), kept[0]


# ---- the reference (no flight) -----------------------------------------------------------


def test_schedule_takes_off_below_the_start_waits_for_one_start_and_lands(run_dir):
    traj, sc = load_run(run_dir)
    sch = F.build_schedule(traj, sc)
    h = 1.0 / F.RATE
    assert sch.ground == pytest.approx(min(0.0, traj.p[..., 2].min() - sc.limits.R_S))
    np.testing.assert_allclose(sch.p[0, :, :2], traj.p[0, :, :2])          # below the start ...
    np.testing.assert_allclose(sch.p[0, :, 2], sch.ground)                 # ... on the ground
    np.testing.assert_allclose(sch.p[-1, :, 2], sch.ground, atol=1e-12)   # landed
    np.testing.assert_allclose(sch.v[-1], 0.0, atol=1e-12)
    k0 = int(round(sch.t_start / h))
    assert sch.plan_rows[k0] and not sch.plan_rows[k0 - 1]
    np.testing.assert_allclose(sch.p[k0], traj.p[0])                       # one start time for all
    np.testing.assert_allclose(sch.v[k0 - 1], 0.0, atol=1e-12)            # at rest before it
    # on the plan's span the reference is the record: p, v and Delta v / dt of the row
    k = k0 + 37
    row = int(round((sch.t[k] - sch.t_start) / traj.dt))
    np.testing.assert_allclose(sch.p[k], traj.p[row], atol=1e-12)
    np.testing.assert_allclose(sch.v[k], traj.v[row])
    np.testing.assert_allclose(sch.a[k], (traj.v[row] - traj.v[row - 1]) / traj.dt)
    # nothing in the flight asks for more than the plan's limits, braking and landing included
    assert np.abs(sch.a).max() <= max(sc.limits.a_max) + 1e-9
    assert np.abs(sch.v).max() <= max(sc.limits.v_max) + 1e-9


def test_predictor_extrapolates_the_late_reference_to_now():
    """With tau late data p, v, a the controller aims at p + v tau + a tau^2 / 2."""
    from safeform.flight.vehicles import VEHICLES

    veh = VEHICLES["crazyflie"]
    params = veh.quad_params()
    state = {"x": np.zeros(3), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
             "wind": np.zeros(3), "rotor_speeds": np.full(4, 1788.55)}
    p, v, a, tau = np.array([1.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]), 0.04
    late = F.TrackingController(veh, params, predict=True).update(0.0, state, p, v, a, tau)
    now = F.TrackingController(veh, params, predict=False).update(0.0, state, p + v * tau + 0.5 * a * tau**2,
                                                                   v + a * tau, a, 0.0)
    np.testing.assert_allclose(late["cmd_motor_speeds"], now["cmd_motor_speeds"])
    off = F.TrackingController(veh, params, predict=False).update(0.0, state, p, v, a, tau)
    assert np.abs(off["cmd_motor_speeds"] - now["cmd_motor_speeds"]).max() > 1.0


# ---- bad input: exit 2, one line, nothing written --------------------------------------------


def _bad_record_every(tmp: Path, run_dir: Path) -> Path:
    folder = tmp / "coarse"
    folder.mkdir()
    traj = Trajectory.load(run_dir / "trajectory.npz")
    traj.record_every = 2
    traj.save(folder / "trajectory.npz")
    (folder / "scenario.yaml").write_text((run_dir / "scenario.yaml").read_text())
    return folder


@pytest.mark.parametrize("case, needle", [
    ("missing", "no such run folder"),
    ("file", "not a folder"),
    ("empty", "trajectory.npz: no such file"),
    ("corrupt", "trajectory.npz: not a readable trajectory file"),
    ("no_scenario", "scenario.yaml: no such file"),
    ("record_every", "record_every = 2"),
    ("foreign_out", "is a folder safeform did not write"),
    ("unwritable_out", "a_file"),
])
def test_bad_run_dir_is_exit_2_and_nothing_written(tmp_path, capsys, run_dir, case, needle):
    argv = ["fly"]
    if case == "missing":
        argv.append(str(tmp_path / "nowhere"))
    elif case == "file":
        (tmp_path / "a_file").write_text("x")
        argv.append(str(tmp_path / "a_file"))
    elif case == "empty":
        (tmp_path / "run").mkdir()
        argv.append(str(tmp_path / "run"))
    elif case == "corrupt":
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / "trajectory.npz").write_bytes(b"not a zip")
        argv.append(str(tmp_path / "run"))
    elif case == "no_scenario":
        (tmp_path / "run").mkdir()
        Trajectory.load(run_dir / "trajectory.npz").save(tmp_path / "run" / "trajectory.npz")
        argv.append(str(tmp_path / "run"))
    elif case == "record_every":
        argv.append(str(_bad_record_every(tmp_path, run_dir)))
    elif case == "foreign_out":
        (tmp_path / "mine").mkdir()
        (tmp_path / "mine" / "notes.txt").write_text("keep me")
        argv += [str(run_dir), "--out", str(tmp_path / "mine")]
    elif case == "unwritable_out":
        (tmp_path / "a_file").write_text("x")
        argv += [str(run_dir), "--out", str(tmp_path / "a_file" / "out")]
    before = _listing(tmp_path)
    run_before = _listing(run_dir)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert needle in err, err
    assert _listing(tmp_path) == before
    assert _listing(run_dir) == run_before
    if case == "foreign_out":
        assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_the_cli_vehicles_are_the_flight_vehicles():
    from safeform.cli import _parser
    from safeform.flight.vehicles import VEHICLES

    fly = _parser()._subparsers._group_actions[0].choices["fly"]
    choices = next(a.choices for a in fly._actions if a.dest == "vehicle")
    assert list(choices) == list(VEHICLES)


# ---- the flight --------------------------------------------------------------------------------


@pytest.mark.slow
def test_crazyflie_tracks_the_plan_within_5_cm_and_keeps_its_physical_radius_clear(flown):
    rc, out, stdout, _ = flown
    assert rc == 0, stdout
    assert {"flown.npz", "trajectory.npz", "scenario.yaml", "audit.json", "audit.md", "fly.json", "fly.md",
            "flown_vs_plan.png"} <= {p.name for p in out.iterdir()}
    rep = json.loads((out / "fly.json").read_text())
    assert rep["passed"] and rep["vehicles_follow"] and rep["arena_ok"]
    assert rep["tracking"]["max_error"] <= 0.05
    for a in rep["tracking"]["agents"].values():
        assert 0 < a["rms_error"] <= a["max_error"] <= 0.05
        assert a["peak_thrust"] < rep["vehicle"]["thrust_max"]
        assert a["peak_tilt_deg"] < rep["vehicle"]["tilt_max_deg"]
    # the flight scenario keeps the physical radius, and the flown record clears it
    fsc = load_scenario(out / "scenario.yaml")
    assert fsc.limits.R_S == pytest.approx(rep["vehicle"]["physical_radius"]) and fsc.limits.R_S < 0.1
    assert rep["physical_audit"]["obstacle_clearance"]["ok"] and rep["physical_audit"]["pair_separation"]["ok"]
    # margins over the plan's limits are reported, each with its excess
    m = rep["margins_over_plan_limits"]
    assert set(m) == {"obstacle_clearance", "pair_separation", "velocity", "acceleration"}
    for v in m.values():
        assert v["excess"] == pytest.approx(max(0.0, -v["margin"]))
    # the error is measured: recomputed from the files it matches
    flown_traj = Trajectory.load(out / "flown.npz")
    plan = Trajectory.load(out.parent / "trajectory.npz")
    t0 = rep["clock"]["t_start"]
    k = int(round(t0 / flown_traj.dt)) + np.arange(0, int(round(plan.t[-1] / flown_traj.dt)) + 1)
    rows = np.round((flown_traj.t[k] - t0) / plan.dt).astype(int)
    err = np.linalg.norm(flown_traj.p[k] - plan.p[rows], axis=2).max()
    assert err == pytest.approx(rep["tracking"]["max_error"], rel=1e-9)


@pytest.mark.slow
def test_the_flown_npz_passes_safeform_audit_unchanged(flown, capsys):
    rc, out, _, _ = flown
    a = Trajectory.load(out / "flown.npz")
    b = Trajectory.load(out / "trajectory.npz")
    np.testing.assert_array_equal(a.p, b.p)
    assert a.record_every == 1 and a.filter == "fly:crazyflie"
    np.testing.assert_allclose(a.p[1:], a.p[:-1] + a.dt * a.v[:-1], atol=1e-12)  # the contract's relation
    before = json.loads((out / "audit.json").read_text())
    assert main(["audit", str(out)]) == 0
    after = json.loads((out / "audit.json").read_text())
    assert after["passed"] and after["constraints"] == before["constraints"]


@pytest.mark.slow
def test_a_tighter_tracking_margin_is_reported_interval_by_interval(flown):
    """The plan's limits.tracking_margin is the tolerance: 2 mm is less than this flight keeps."""
    from safeform.flight.run import judge

    res = flown[3]
    sc = res.scenario.with_overrides(limits={"tracking_margin": 0.002})
    tight = judge(res.flight, res.plan, sc)
    assert res.tolerance == F.DEFAULT_TOLERANCE and res.passed
    assert tight.tolerance == 0.002 and not tight.passed
    bad = [e for e in tight.cannot_follow if e["kind"] == "tracking_error"]
    assert bad and all(e["peak"] > 0.002 and e["phase"] == "plan" for e in bad)
    assert max(e["peak"] for e in bad) == pytest.approx(tight.tracking["max_error"])
    assert {e["agent"] for e in bad} <= set(sc.names)


@pytest.mark.slow
def test_a_diverged_vehicle_fails_the_flight_and_is_named(flown):
    """A state that turns NaN is reported (agent, when), out of the arena, and the audit's finite_state."""
    import dataclasses

    from safeform.flight.run import judge

    res = flown[3]
    fl = res.flight
    k = int(round((fl.schedule.t_start + 0.5) * fl.rate))
    p = fl.p.copy()
    p[k:, 2] = np.nan
    broken = dataclasses.replace(fl, p=p, diverged={"F3": float(fl.schedule.t[k])})
    bad = judge(broken, res.plan, res.scenario)
    assert not bad.passed and not bad.arena["ok"] and "finite_state" in bad.audit.hard_violations
    ev = [e for e in bad.cannot_follow if e["kind"] == "diverged"]
    assert len(ev) == 1 and ev[0]["agent"] == "F3" and ev[0]["start"] == pytest.approx(0.5)
    json.dumps(bad.to_json(), allow_nan=False)
    assert "diverged" in bad.to_markdown()


def _aggressive_run(tmp: Path) -> Path:
    """One crazyflie asked for 20 m/s^2 along x for 0.15 s and back: m sqrt(20^2 + g^2) = 0.67 N
    of thrust and more against T_max = 0.575 N."""
    d = yaml.safe_load(ELEVEN.read_text())
    d.update(agents=[{"name": "L", "role": "leader", "initial_position": [0, 0, 1], "offset": [0, 0, 0]}],
             topology={"edges": []}, obstacles=[], paper_claims=[], goal=[5, 0, 1])
    d["limits"].update(v_max=[5, 5, 5], a_max=[25, 25, 25])
    sc = scenario_from_dict(d)
    dt, T = 0.001, 601
    t = np.arange(T) * dt
    acc = np.where(t < 0.15, 20.0, np.where(t < 0.30, -20.0, 0.0))
    v = np.zeros((T, 1, 3))
    v[:, 0, 0] = np.concatenate([[0.0], np.cumsum(acc[1:] * dt)])
    v[:, 0, 0] = np.round(v[:, 0, 0], 12)
    p = np.zeros((T, 1, 3))
    p[0, 0] = [0, 0, 1]
    p[1:, 0] = p[0, 0] + np.cumsum(v[:-1, 0] * dt, axis=0)
    z = np.zeros(T)
    traj = Trajectory(t=t, p=p, v=v, v_nom=v.copy(), names=np.array(["L"]), leader=0, offsets=np.zeros((1, 3)),
                      dt=dt, filter="none", filter_status=np.zeros(T, np.int8), slack=z, active_rows=np.zeros(T, np.int32),
                      intervention=z, solver_iterations=np.zeros(T, np.int32), solve_time=z,
                      target=np.repeat([[5.0, 0.0, 1.0]], T, 0), subgoal_t=np.array([0.0]), subgoals=np.array([[5.0, 0, 1]]))
    folder = tmp / "aggressive"
    folder.mkdir()
    traj.save(folder / "trajectory.npz")
    (folder / "scenario.yaml").write_text(scenario_yaml(sc))
    return folder


@pytest.mark.slow
def test_a_vehicle_that_cannot_follow_is_reported_which_agent_when_and_by_how_much(tmp_path, capsys):
    run = _aggressive_run(tmp_path)
    assert main(["fly", str(run)]) == 1
    stdout = capsys.readouterr().out
    rep = json.loads((run / "fly-crazyflie" / "fly.json").read_text())
    assert not rep["passed"] and not rep["vehicles_follow"]
    beyond = [e for e in rep["events"] if e["kind"] == "reference_beyond_airframe"]
    assert len(beyond) == 1
    e = beyond[0]
    T_max = rep["vehicle"]["thrust_max"]
    # at the end of the 20 m/s^2 push (3 m/s) the rotor drag adds drag_rate * 3 m/s^2
    need = 0.03 * math.hypot(20.0 + rep["vehicle"]["drag_rate"] * 3.0, 9.81)
    assert e["agent"] == "L" and e["phase"] == "plan"
    assert e["start"] == pytest.approx(0.0, abs=0.011) and e["end"] == pytest.approx(0.30, abs=0.011)
    assert e["peak"] == pytest.approx(need, rel=0.02) and e["thrust_fraction"] > 1.1
    assert abs(e["reference_acceleration"][0]) == pytest.approx(20.0)
    kinds = {x["kind"] for x in rep["events"]}
    assert {"thrust_saturated", "tracking_error"} <= kinds
    sat = [x for x in rep["events"] if x["kind"] == "thrust_saturated" and "above omega_max" in x["sides"]]
    assert sat and sat[0]["agent"] == "L" and -0.01 <= sat[0]["start"] <= 0.30 and sat[0]["peak"] > 0
    worst = max(x["peak"] for x in rep["events"] if x["kind"] == "tracking_error")
    assert worst == pytest.approx(rep["tracking"]["max_error"]) and worst > 0.05
    assert "reference_beyond_airframe" in stdout and "FAILED" in stdout
