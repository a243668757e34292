"""End to end: the loop, the metrics, the paper's comparisons and the CLI's run folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safeform.analysis import audit
from safeform.analysis.bounds import lower_bounds, rest_to_pass_time, rest_to_rest_time
from safeform.cli import main
from safeform.analysis.metrics import assembly_time, first_sustained, summarize
from safeform.world.scenario import load_scenario
from safeform.sim.loop import simulate
from safeform.sim.trajectory import Trajectory


def test_bang_bang_bounds_by_hand():
    assert rest_to_rest_time(1.0, 1.0, 3.0) == pytest.approx(2.0)  # 1 m at 1 m/s^2: 2 s
    assert rest_to_rest_time(18.0, 1.0, 3.0) == pytest.approx(18 / 3 + 3)  # cruise at 3 m/s
    assert rest_to_pass_time(18.0, 1.0, 3.0) == pytest.approx(3 + (18 - 4.5) / 3)
    lb = lower_bounds(load_scenario("scenarios/eleven_spheres.yaml"))
    # F1 must move 1 m per axis relative to the leader (to within 0.05 m)
    assert lb.assembly_leader_steady == pytest.approx(2 * np.sqrt(0.95), rel=1e-9)
    assert lb.assembly_leader_cooperating == pytest.approx(2 * np.sqrt(0.95 / 2), rel=1e-9)
    assert lb.arrival_stop == pytest.approx((18 - 0.1) / 3 + 3, rel=1e-9)


def test_first_sustained_needs_the_whole_hold():
    t = np.arange(10) * 0.1
    mask = np.array([0, 1, 1, 0, 1, 1, 1, 1, 1, 1], bool)
    assert first_sustained(mask, t, 0.5) == pytest.approx(0.4)
    assert first_sustained(mask, t, 0.6) is None  # the run ends before the hold


def test_the_run_is_reproducible_from_its_seed():
    sc = load_scenario("scenarios/eleven_spheres.yaml").with_overrides(
        simulation={"t_max": 0.3}, planner={"v_min": 100.0}, filter={"kind": "clamp"})  # perturbation every step
    a, b = simulate(sc).trajectory, simulate(sc).trajectory
    np.testing.assert_array_equal(a.p, b.p)
    np.testing.assert_array_equal(a.v_nom, b.v_nom)
    c = simulate(sc.with_overrides(planner={"seed": 1})).trajectory
    assert not np.array_equal(a.v_nom, c.v_nom)  # the perturbation (19) draws differ


def test_delay_reaches_the_planner():
    # With tau = 10 ms the first 10 steps see the initial positions only.
    sc = load_scenario("scenarios/eleven_spheres.yaml").with_overrides(simulation={"t_max": 0.05}, filter={"kind": "none"})
    seen = []

    from planners import PaperPlanner

    class Spy(PaperPlanner):
        def step(self, obs):
            seen.append(obs.p_delayed.copy())
            return super().step(obs)

    tr = simulate(sc, planner=Spy()).trajectory
    D = sc.delay_steps
    assert D == 10
    for k in range(D + 1):
        np.testing.assert_array_equal(seen[k], tr.p[0])
    np.testing.assert_array_equal(seen[D + 5], tr.p[5])


def test_protocol_26_with_segmentation_assembles_before_protocol_4_without():
    # Paper Fig. 14. Under the literal reading of (20)-(21) (the one under which the paper's
    # fast assembly appears at all; see scenarios/eleven_spheres.yaml) protocol (26) with
    # segmentation assembles sooner than protocol (4) without it.
    base = load_scenario("scenarios/eleven_spheres.yaml").with_overrides(
        simulation={"t_max": 2.0, "stop_at_arrival": False}, filter={"kind": "clamp", "clamp_reading": "literal"})
    t26 = assembly_time(simulate(base).trajectory)
    t4 = assembly_time(simulate(base.with_overrides(planner={"protocol": 4, "segmentation": False})).trajectory)
    assert t26 is not None and t4 is not None
    assert t26 < t4


def test_six_formation_assembles_under_the_literal_reading_and_stays_safe_with_qp():
    sc = load_scenario("scenarios/six_formation.yaml").with_overrides(simulation={"t_max": 2.0})
    literal = simulate(sc.with_overrides(filter={"kind": "clamp", "clamp_reading": "literal"})).trajectory
    t = assembly_time(literal)
    assert t is not None and t < 1.6
    final = literal.p[-1] - literal.p[-1, literal.leader]
    np.testing.assert_allclose(final, sc.offsets, atol=0.05)
    qp = simulate(sc)
    assert audit.audit_trajectory(qp.trajectory, sc).passed
    assert qp.uncertified_steps == 0


def test_head_on_swap_collides_without_the_filter_and_not_with_it():
    sc = load_scenario("scenarios/head_on_swap.yaml")
    for kind, should_pass in (("none", False), ("clamp", False), ("qp", True)):
        run = simulate(sc.with_overrides(filter={"kind": kind}))
        rep = audit.audit_trajectory(run.trajectory, run.scenario)
        sep = rep.constraint("pair_separation")
        assert sep.ok is should_pass, (kind, sep.worst_margin)
        if kind == "qp":
            assert rep.passed and run.uncertified_steps == 0


@pytest.mark.slow
def test_reference_scenario_with_the_qp_filter_keeps_every_limit():
    sc = load_scenario("scenarios/eleven_spheres.yaml")
    run = simulate(sc)
    tr = run.trajectory
    rep = audit.audit_trajectory(tr, sc)
    assert rep.passed, rep.hard_violations
    # No fallback. Slack is allowed only where three rows meet: F3 passes through the
    # crevice between the touching spheres (11,11,6) and (12,11,6) while its range row to
    # the leader binds, and a handful of steps there need slack of ~1e-5 m/s. They are
    # recorded as uncertified, and the audit above still finds no violation.
    assert not np.any(tr.filter_status == 2)
    assert np.sum(tr.filter_status == 1) <= 5
    assert tr.slack.max() < 1e-3
    m = summarize(tr, sc)
    assert m.min_obstacle_centre_distance > 0.5
    assert 0.5 <= m.min_pair_distance and m.max_pair_distance <= 3.5
    assert m.peak_axis_speed <= 3.0 + 1e-12
    assert m.peak_axis_acceleration <= 1.0 * (1 + 1e-9)


@pytest.mark.slow
def test_plan_writes_a_complete_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["plan", "scenarios/head_on_swap.yaml", "--out", str(out), "--quiet"])
    assert rc == 0
    for name in ("trajectory.npz", "scenario.yaml", "summary.json", "audit.json", "audit.md", "report.html",
                 "playback.html", "flight_3d.png", "pair_distance.png", "velocity.png"):
        assert (out / name).is_file(), name
    tr = Trajectory.load(out / "trajectory.npz")
    with np.load(out / "trajectory.npz", allow_pickle=False) as z:
        assert z["names"].dtype.kind == "U" and z["p"].shape == (tr.T, 2, 3)
    assert load_scenario(out / "scenario.yaml").name == "head_on_swap"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["filter"] == "qp"
    # the audit command judges the folder alone, with the same verdict
    assert main(["audit", str(out)]) == 0
    assert not list(tmp_path.glob(".run.*")), "temporary folders left behind"


def test_plan_exits_1_when_the_audit_finds_a_violation(tmp_path):
    out = tmp_path / "run"
    rc = main(["plan", "scenarios/head_on_swap.yaml", "--out", str(out), "--filter", "none", "--quiet", "--no-artifacts"])
    assert rc == 1
    report = json.loads((out / "audit.json").read_text())
    assert "pair_separation" in report["hard_violations"]


@pytest.mark.slow
@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_play_command_serves_on_loopback_and_stops_on_ctrl_c(tmp_path, signame):
    import signal
    import subprocess
    import sys
    import time
    import urllib.request

    out = tmp_path / "run"
    assert main(["plan", "scenarios/head_on_swap.yaml", "--out", str(out), "--quiet", "--no-artifacts"]) == 0

    def default_sigint():
        # a suite started in the background of a non-interactive shell inherits SIGINT
        # ignored, and Python then raises no KeyboardInterrupt: give the child Ctrl-C back
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen([sys.executable, "-m", "safeform", "play", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    try:
        line = proc.stdout.readline()  # "meshcat viewer at http://127.0.0.1:PORT/static/ (Ctrl-C to stop)"
        assert "http://127.0.0.1:" in line, line + proc.stderr.read()
        url = line.split(" at ", 1)[1].split()[0]
        deadline = time.time() + 20
        while True:
            try:
                with urllib.request.urlopen(url, timeout=5) as r:
                    assert r.status == 200
                    break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)
    finally:
        proc.send_signal(getattr(signal, signame))
        rc = proc.wait(timeout=20)
    assert rc == 0
    assert "Traceback" not in proc.stderr.read()
