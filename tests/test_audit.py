"""Tests of the independent audit (safeform.analysis.audit) on small crafted trajectories."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from safeform.analysis.audit import (
    CONSTRAINT_NAMES,
    SCHEMA_VERSION,
    AuditReport,
    audit_run,
    audit_trajectory,
    write_audit,
)
from safeform.errors import RunDirError
from safeform.world.scenario import Scenario, load_scenario, scenario_from_dict
from safeform.sim.trajectory import Trajectory

DT = 0.1


def make_scenario(agents=None, obstacles=(), edges=None, **limits) -> Scenario:
    """A small valid scenario: by default L at the origin and F1 1 m to its -y side."""
    if agents is None:
        agents = [
            {"name": "L", "role": "leader", "initial_position": [0, 0, 0], "offset": [0, 0, 0]},
            {"name": "F1", "role": "follower", "initial_position": [0, -1, 0], "offset": [0, -1, 0]},
        ]
    names = [a["name"] for a in agents]
    leader = next(a["name"] for a in agents if a["role"] == "leader")
    if edges is None:
        edges = [[leader, nm] for nm in names if nm != leader]
    lim = {"v_max": [20, 20, 20], "a_max": [1000, 1000, 1000], "R_S": 0.25, "R_C": 3.5, "range_pairs": "all"}
    lim.update(limits)
    return scenario_from_dict({
        "name": "tiny",
        "agents": agents,
        "topology": {"edges": edges},
        "goal": [10, 10, 10],
        "obstacles": [{"type": "sphere", "center": list(c), "radius": r} for c, r in obstacles],
        "limits": lim,
        "planner": {"alpha": 0.5, "gamma": 4, "beta": 4, "tau": 0.0, "k_att": 2, "k_rep": 0.0002, "d0": 2,
                    "d_max": 1, "v_min": 0.01, "lambda": 0.05, "subgoal_tolerance": 0.5},
        "simulation": {"dt": DT, "t_max": 10},
    })


def traj_from_velocities(sc: Scenario, V: np.ndarray, status=None, filter_name="qp") -> Trajectory:
    """Integrate p[k+1] = p[k] + dt v[k] from the scenario's initial positions."""
    T = V.shape[0]
    P = np.empty_like(V)
    P[0] = sc.p0
    for k in range(T - 1):
        P[k + 1] = P[k] + DT * V[k]
    return _traj(sc, P, V, status, filter_name)


def traj_from_positions(sc: Scenario, P: np.ndarray, status=None) -> Trajectory:
    """Velocities from the positions (the last row repeats the previous velocity)."""
    V = np.empty_like(P)
    V[:-1] = (P[1:] - P[:-1]) / DT
    V[-1] = V[-2]
    return _traj(sc, P, V, status, "qp")


def _traj(sc, P, V, status, filter_name) -> Trajectory:
    T = P.shape[0]
    z = np.zeros(T)
    return Trajectory(
        t=np.arange(T) * DT, p=P, v=V, v_nom=V.copy(), names=np.asarray(sc.names, dtype="U32"),
        leader=sc.leader, offsets=sc.offsets, dt=DT, filter=filter_name,
        filter_status=np.zeros(T, dtype=np.int8) if status is None else np.asarray(status, dtype=np.int8),
        slack=z.copy(), active_rows=np.zeros(T, dtype=np.int32), intervention=z.copy(),
        solver_iterations=np.zeros(T, dtype=np.int32), solve_time=z.copy(), target=np.zeros((T, 3)),
        subgoal_t=np.zeros(0), subgoals=np.zeros((0, 3)),
    )


def cruise(sc: Scenario, T: int, vel=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Every agent at the same constant velocity from row 0."""
    V = np.zeros((T, sc.n, 3))
    V[:] = vel
    return V


def hard_failures(rep: AuditReport) -> set[str]:
    return {c.name for c in rep.constraints if c.hard and not c.ok}


# ---- clean run -------------------------------------------------------------------------


def test_clean_trajectory_passes():
    sc = make_scenario(obstacles=[((5, 3, 0), 0.25)])
    tr = traj_from_velocities(sc, cruise(sc, 80))
    rep = audit_trajectory(tr, sc, "somewhere")
    assert rep.passed
    assert [c.name for c in rep.constraints] == list(CONSTRAINT_NAMES)
    for c in rep.constraints:
        assert c.violating_samples == 0, c.name
        assert c.first_violation is None and c.first_violation_time is None, c.name
        assert c.ok, c.name
        assert c.worst_margin > 0, c.name
    obs = rep.constraint("obstacle_clearance")
    # L passes (5, 0, 0), 3 m from the centre: margin 3 - 0.25 - 0.25
    assert obs.worst_margin == pytest.approx(2.5, abs=1e-9)
    assert obs.worst_agents == ["L"] and obs.worst_obstacle == "O1"
    assert obs.worst_time == pytest.approx(5.0)
    assert obs.between_samples["steps_violating"] == 0
    assert rep.constraint("pair_separation").worst_margin == pytest.approx(0.5)
    form = rep.constraint("formation_error")
    assert not form.hard and form.metrics["assembly_time"] == 0.0
    assert form.metrics["max_error_after_assembly"] == pytest.approx(0.0, abs=1e-12)
    assert rep.filter_record["claims_vs_trajectory"]["false_claims"] == 0
    assert rep.consistency["ok"]
    doc = rep.to_json()
    assert doc["schema_version"] == SCHEMA_VERSION == 1 and doc["passed"] is True
    json.dumps(doc, allow_nan=False)
    md = rep.to_markdown()
    assert "PASSED" in md and "| constraint |" in md


# ---- obstacles -------------------------------------------------------------------------


def test_sample_inside_obstacle():
    # L flies along x at 1 m/s; the obstacle at x = 2.02 inflated by R_S reaches 1.52 .. 2.52
    sc = make_scenario(obstacles=[((5, 5, 5), 0.25), ((2.02, 0, 0), 0.25)])
    tr = traj_from_velocities(sc, cruise(sc, 40))
    rep = audit_trajectory(tr, sc)
    assert not rep.passed
    assert hard_failures(rep) == {"obstacle_clearance"}
    c = rep.constraint("obstacle_clearance")
    assert c.violating_samples == 10  # x = 1.6 .. 2.5
    assert c.worst_agents == ["L"] and c.worst_obstacle == "O2"
    assert c.worst_margin == pytest.approx(0.02 - 0.5, abs=1e-9)
    assert c.worst_time == pytest.approx(2.0)
    fv = c.first_violation
    assert fv["agents"] == ["L"] and fv["obstacle"] == "O2" and not fv["between_samples"]
    assert fv["sample_time"] == pytest.approx(1.6)
    # the motion enters the inflated sphere at x = 1.52, in the step before the sample
    assert c.first_violation_time == pytest.approx(1.52, abs=1e-9)
    assert c.between_samples["steps_violating_between_clean_samples"] == 0
    assert c.per_agent["L"]["violating_samples"] == 10 and c.per_agent["F1"]["violating_samples"] == 0
    assert c.per_obstacle["O2"]["violating_samples"] == 10 and c.per_obstacle["O1"]["violating_samples"] == 0


def test_step_tunnelling_through_obstacle_between_clean_samples():
    # L jumps from x = 0.9 to x = 2.1 in one step across the obstacle at x = 1.5 (R = 0.5)
    sc = make_scenario(obstacles=[((1.5, 0, 0), 0.25)])
    T = 12
    P = np.repeat(sc.p0[None], T, axis=0)
    xs = [0.0, 0.3, 0.6, 0.9, 2.1, 2.4, 2.7, 3.0, 3.3, 3.6, 3.9, 4.2]
    P[:, 0, 0] = xs
    P[:, 1, 0] = xs
    tr = traj_from_positions(sc, P)
    rep = audit_trajectory(tr, sc)
    c = rep.constraint("obstacle_clearance")
    assert c.violating_samples == 0  # every sample is 0.6 m or more from the centre
    assert c.worst_margin == pytest.approx(0.1, abs=1e-9)
    bs = c.between_samples
    assert bs["steps_violating"] == 1 and bs["steps_violating_between_clean_samples"] == 1
    assert bs["worst_margin"] == pytest.approx(-0.5, abs=1e-6)  # the segment passes the centre
    assert bs["worst_agents"] == ["L"] and bs["worst_obstacle"] == "O1"
    assert not c.ok and not rep.passed
    fv = c.first_violation
    assert fv["between_samples"] and fv["row"] == 3 and fv["agents"] == ["L"] and fv["obstacle"] == "O1"
    # contact at x = 1.0: 0.1 m into a 1.2 m step
    assert c.first_violation_time == pytest.approx(0.3 + DT / 12, abs=1e-9)
    assert 0.3 < c.first_violation_time < 0.4
    assert c.per_agent["L"]["steps_violating_between_clean_samples"] == 1
    assert c.per_agent["F1"]["steps_violating_between_clean_samples"] == 0
    # the certified step 3 is a false claim
    claims = rep.filter_record["claims_vs_trajectory"]
    assert claims["by_constraint"]["obstacle_clearance"] == 1 and claims["first_false_claim_rows"][0] == 3


# ---- pairs -----------------------------------------------------------------------------


def test_pair_passes_closer_than_2RS_between_samples():
    agents = [
        {"name": "L", "role": "leader", "initial_position": [-0.6, 0, 0], "offset": [0, 0, 0]},
        {"name": "F1", "role": "follower", "initial_position": [0.6, 0.1, 0], "offset": [1, 0, 0]},
    ]
    sc = make_scenario(agents=agents)
    T = 6
    P = np.repeat(sc.p0[None], T, axis=0)
    # step 2 -> 3: L goes from x = -0.6 to +0.6 while F1 goes from +0.6 to -0.6 (0.1 m aside)
    P[3:, 0, 0] = 0.6
    P[3:, 1, 0] = -0.6
    tr = traj_from_positions(sc, P)
    tr.v[-1] = 0.0
    rep = audit_trajectory(tr, sc)
    c = rep.constraint("pair_separation")
    assert c.violating_samples == 0
    assert c.worst_margin == pytest.approx(math.hypot(1.2, 0.1) - 0.5, abs=1e-9)
    bs = c.between_samples
    assert bs["steps_violating"] == 1 and bs["steps_violating_between_clean_samples"] == 1
    assert bs["worst_margin"] == pytest.approx(0.1 - 0.5, abs=1e-9)
    assert bs["worst_time"] == pytest.approx(0.25, abs=1e-9)  # closest at mid-step
    assert set(bs["worst_agents"]) == {"L", "F1"}
    fv = c.first_violation
    assert fv["between_samples"] and fv["row"] == 2 and set(fv["agents"]) == {"L", "F1"}
    # ||(-1.2 + 2.4 s, -0.1)|| = 0.5  ->  s = (1.2 - sqrt(0.24)) / 2.4
    assert c.first_violation_time == pytest.approx(0.2 + DT * (1.2 - math.sqrt(0.24)) / 2.4, abs=1e-9)
    assert not c.ok and not rep.passed and "pair_separation" in hard_failures(rep)


def test_pair_beyond_communication_range():
    sc = make_scenario(R_C=3.05)
    T = 30
    V = np.zeros((T, 2, 3))
    V[:, 1, 1] = -1.0  # F1 drifts away along -y: distance 1 + t
    rep = audit_trajectory(traj_from_velocities(sc, V), sc)
    assert hard_failures(rep) == {"communication_range"}
    c = rep.constraint("communication_range")
    assert c.violating_samples == 9  # rows 21 .. 29
    assert set(c.worst_agents) == {"L", "F1"}
    assert c.worst_margin == pytest.approx(3.05 - 3.9, abs=1e-9) and c.worst_time == pytest.approx(2.9)
    fv = c.first_violation
    assert set(fv["agents"]) == {"L", "F1"} and fv["sample_time"] == pytest.approx(2.1)
    assert c.first_violation_time == pytest.approx(2.05, abs=1e-9)
    assert "convex" in c.detail


def test_range_on_edges_only():
    agents = [
        {"name": "L", "role": "leader", "initial_position": [0, 0, 0], "offset": [0, 0, 0]},
        {"name": "F1", "role": "follower", "initial_position": [-2, 0, 0], "offset": [-2, 0, 0]},
        {"name": "F2", "role": "follower", "initial_position": [2, 0, 0], "offset": [2, 0, 0]},
    ]
    # F1 and F2 are 4 m apart, beyond R_C = 3.5, but they are not linked
    sc = make_scenario(agents=agents, range_pairs="edges")
    rep = audit_trajectory(traj_from_velocities(sc, cruise(sc, 10)), sc)
    assert rep.constraint("communication_range").ok and rep.passed
    sc_all = sc.with_overrides(limits={"range_pairs": "all", "R_C": 4.5})
    assert rep.constraint("communication_range").worst_margin == pytest.approx(1.5)
    rep = audit_trajectory(traj_from_velocities(sc_all, cruise(sc_all, 10)), sc_all)
    assert rep.constraint("communication_range").worst_margin == pytest.approx(0.5)
    assert set(rep.constraint("communication_range").worst_agents) == {"F1", "F2"}


# ---- velocity and acceleration ---------------------------------------------------------


def test_velocity_over_its_limit():
    sc = make_scenario(v_max=[3, 3, 1], a_max=[100, 100, 100])
    T = 20
    V = np.zeros((T, 2, 3))
    V[:, :, 0] = 3.0  # both exactly at the x limit all along: not a violation
    V[10:13, 0, 2] = 1.2  # L climbs too fast for three rows
    rep = audit_trajectory(traj_from_velocities(sc, V), sc)
    assert hard_failures(rep) == {"velocity"}
    c = rep.constraint("velocity")
    assert c.violating_samples == 3
    assert c.worst_agents == ["L"] and c.worst_margin == pytest.approx(-0.2)
    assert c.first_violation_time == pytest.approx(1.0)
    fv = c.first_violation
    assert fv["agents"] == ["L"] and fv["axis"] == "z" and fv["value"] == pytest.approx(1.2)
    assert c.per_agent["F1"]["violating_samples"] == 0 and c.per_agent["F1"]["worst_margin"] == 0.0
    assert c.limit == 3.0 and c.metrics["limit_per_axis"] == [3.0, 3.0, 1.0]


def test_acceleration_over_its_limit():
    sc = make_scenario(a_max=[1, 1, 1])
    T = 15
    V = np.zeros((T, 2, 3))
    # L speeds up at exactly a_max (0.1 m/s per 0.1 s step, from rest at row 0), then
    # jumps by 0.3 m/s at row 8 (3 m/s^2)
    vx = [0.1 * (k + 1) for k in range(8)]
    vx += [vx[-1] + 0.3] * (T - 8)
    V[:, 0, 0] = vx
    rep = audit_trajectory(traj_from_velocities(sc, V), sc)
    assert hard_failures(rep) == {"acceleration"}
    c = rep.constraint("acceleration")
    assert c.violating_samples == 1
    assert c.worst_agents == ["L"] and c.worst_margin == pytest.approx(-2.0)
    assert c.worst_time == pytest.approx(0.8) and c.first_violation_time == pytest.approx(0.8)
    assert c.first_violation["axis"] == "x" and c.first_violation["value"] == pytest.approx(3.0)


def test_jump_from_rest_at_row_zero_counts():
    sc = make_scenario(a_max=[1, 1, 1])
    rep = audit_trajectory(traj_from_velocities(sc, cruise(sc, 5)), sc)  # 0 -> 1 m/s in 0.1 s
    c = rep.constraint("acceleration")
    assert c.violating_samples == 1 and c.first_violation_time == 0.0
    assert set(c.first_violation["agents"]) <= {"L", "F1"}


# ---- the filter's claims ---------------------------------------------------------------


def test_false_claims_of_the_filter_are_counted():
    sc = make_scenario(obstacles=[((2.02, 0, 0), 0.25)])
    T = 40
    status = np.zeros(T, dtype=np.int8)
    tr = traj_from_velocities(sc, cruise(sc, T), status=status)
    rep = audit_trajectory(tr, sc)
    assert not rep.passed
    claims = rep.filter_record["claims_vs_trajectory"]
    # samples 16..25 are inside; the steps 15..25 touch them
    assert claims["certified_steps"] == T
    assert claims["false_claims"] == 11
    assert claims["by_constraint"]["obstacle_clearance"] == 11
    assert claims["first_false_claim_time"] == pytest.approx(1.5)
    assert rep.filter_record["steps_with_slack"] == 0 and rep.filter_record["fallback_steps"] == 0
    # the honest filter: the steps 20..25 admitted slack, the rest is still claimed certified
    status[20:26] = 1
    tr = traj_from_velocities(sc, cruise(sc, T), status=status)
    tr.slack[20:26] = 0.3
    rep = audit_trajectory(tr, sc)
    claims = rep.filter_record["claims_vs_trajectory"]
    assert claims["false_claims"] == 5 and claims["uncertified_steps_violating"] == 6
    assert rep.filter_record["steps_with_slack"] == 6
    assert "false claims" in rep.to_markdown()


def test_inconsistent_record_fails():
    sc = make_scenario()
    tr = traj_from_velocities(sc, cruise(sc, 10))
    tr.p[5:, 0, 0] += 0.5  # positions jump without a velocity to explain it
    rep = audit_trajectory(tr, sc)
    assert not rep.consistency["ok"] and rep.consistency["steps_inconsistent"] == 1
    assert not rep.passed and "inconsistent" in rep.to_markdown()


# ---- cross-check against brute force ---------------------------------------------------


def test_margins_match_brute_force_on_a_random_walk():
    rng = np.random.default_rng(3)
    n = 5
    agents = [{"name": f"A{i}", "role": "leader" if i == 0 else "follower",
               "initial_position": [float(i), 0.0, 0.0], "offset": [float(i), 0.0, 0.0]} for i in range(n)]
    obstacles = [((rng.uniform(-1, 5), rng.uniform(2, 4), rng.uniform(-1, 1)), 0.3) for _ in range(6)]
    sc = make_scenario(agents=agents, obstacles=obstacles, R_C=6.0)
    T = 80
    V = rng.normal(scale=1.5, size=(T, n, 3))
    tr = traj_from_velocities(sc, V)
    rep = audit_trajectory(tr, sc)
    P = tr.p
    # pairs, samples
    iu, ju = np.triu_indices(n, 1)
    d = np.linalg.norm(P[:, iu] - P[:, ju], axis=2)
    sep = rep.constraint("pair_separation")
    assert sep.worst_margin == pytest.approx(d.min() - 0.5, abs=1e-12)
    assert sep.violating_samples == int((d < 0.5).any(axis=1).sum())
    for i in range(n):
        cols = (iu == i) | (ju == i)
        assert sep.per_agent[f"A{i}"]["worst_margin"] == pytest.approx(d[:, cols].min() - 0.5, abs=1e-12)
    rng_c = rep.constraint("communication_range")
    assert rng_c.worst_margin == pytest.approx(6.0 - d.max(), abs=1e-12)
    # pairs between samples: dense closed form
    D0 = P[:-1, iu] - P[:-1, ju]
    W = (P[1:, iu] - P[1:, ju]) - D0
    s = np.clip(-np.einsum("tmc,tmc->tm", D0, W) / np.einsum("tmc,tmc->tm", W, W), 0, 1)
    dmin = np.linalg.norm(D0 + s[..., None] * W, axis=2)
    assert sep.between_samples["worst_margin"] == pytest.approx(dmin.min() - 0.5, abs=1e-12)
    assert sep.between_samples["steps_violating"] == int((dmin < 0.5).any(axis=1).sum())
    # obstacles (spheres: closed form)
    C = np.array([c for c, _ in obstacles])
    h = np.linalg.norm(P[:, :, None, :] - C[None, None], axis=3) - 0.3 - 0.25
    obs = rep.constraint("obstacle_clearance")
    assert obs.worst_margin == pytest.approx(h.min(), abs=1e-9)
    assert obs.violating_samples == int((h < 0).any(axis=(1, 2)).sum())
    for i in range(n):
        assert obs.per_agent[f"A{i}"]["worst_margin"] == pytest.approx(h[:, i].min(), abs=1e-9)
    # obstacles between samples: closest point of each step to each centre
    a, b = P[:-1], P[1:]
    w = b - a
    ss = np.clip(np.einsum("tnkc,tnc->tnk", C[None, None] - a[:, :, None], w) / np.einsum("tnc,tnc->tn", w, w)[..., None], 0, 1)
    q = a[:, :, None] + ss[..., None] * w[:, :, None]
    hs = np.linalg.norm(q - C[None, None], axis=3) - 0.55
    assert obs.between_samples["worst_margin"] == pytest.approx(hs.min(), abs=1e-9)
    assert obs.between_samples["steps_violating"] == int((hs < 0).any(axis=(1, 2)).sum())
    # formation
    E = np.linalg.norm(P - P[:, :1] - sc.offsets[None], axis=2)
    assert rep.constraint("formation_error").metrics["max_error_overall"] == pytest.approx(E.max())


def test_assembly_time_and_no_obstacles(tmp_path):
    sc = make_scenario(agents=[
        {"name": "L", "role": "leader", "initial_position": [0, 0, 0], "offset": [0, 0, 0]},
        {"name": "F1", "role": "follower", "initial_position": [0, -1.5, 0], "offset": [0, -1, 0]},
    ])
    T = 30
    V = np.zeros((T, 2, 3))
    V[:5, 1, 1] = 1.0  # F1 closes the 0.5 m gap in five steps, then holds its slot
    rep = audit_trajectory(traj_from_velocities(sc, V), sc)
    form = rep.constraint("formation_error")
    assert form.metrics["assembly_time"] == pytest.approx(0.5)
    assert form.metrics["max_error_after_assembly"] == pytest.approx(0.0, abs=1e-12)
    assert form.ok and rep.passed
    obs = rep.constraint("obstacle_clearance")
    assert obs.ok and math.isinf(obs.worst_margin)
    doc = rep.to_json()
    json.dumps(doc, allow_nan=False)
    assert next(c for c in doc["constraints"] if c["name"] == "obstacle_clearance")["worst_margin"] is None
    # a run that ends before the formation has held for 0.5 s never assembled
    rep = audit_trajectory(traj_from_velocities(sc, V[:8]), sc)
    assert rep.constraint("formation_error").metrics["assembly_time"] is None


# ---- the reference scenario and run folders --------------------------------------------


def _write_run(folder, sc: Scenario, tr: Trajectory) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tr.save(folder / "trajectory.npz")
    (folder / "scenario.yaml").write_text(yaml.safe_dump(sc.model_dump(by_alias=True, mode="json"), sort_keys=False))


def test_audit_run_round_trip_on_eleven_spheres(tmp_path):
    sc = load_scenario("scenarios/eleven_spheres.yaml").with_overrides(simulation={"dt": 0.1}, planner={"tau": 0.0})
    T = 30
    V = np.zeros((T, sc.n, 3))
    V[:, :, 0] = np.minimum(0.1 * (np.arange(T) + 1), 1.0)[:, None]  # 1 m/s^2 up to 1 m/s
    tr = traj_from_velocities(sc, V)
    run = tmp_path / "run"
    _write_run(run, sc, tr)
    rep = audit_run(run)
    assert rep.scenario == "eleven_spheres" and rep.T == T and rep.run_dir == str(run)
    assert rep.passed, rep.to_markdown()
    write_audit(rep, run)
    doc = json.loads((run / "audit.json").read_text())
    assert doc["schema_version"] == 1 and doc["passed"] is True
    assert [c["name"] for c in doc["constraints"]] == list(CONSTRAINT_NAMES)
    assert {"worst_margin", "worst_time", "first_violation", "between_samples", "ok"} <= set(doc["constraints"][0])
    assert "claims_vs_trajectory" in doc["filter_record"]
    md = (run / "audit.md").read_text()
    assert "Verdict: PASSED" in md and "obstacle_clearance" in md
    assert not list(run.glob(".*.tmp"))


def test_audit_run_missing_folder(tmp_path):
    with pytest.raises(RunDirError, match="no such run folder"):
        audit_run(tmp_path / "nope")


def test_audit_run_missing_trajectory(tmp_path):
    (tmp_path / "run").mkdir()
    with pytest.raises(RunDirError, match="trajectory.npz"):
        audit_run(tmp_path / "run")


def test_audit_run_corrupt_npz(tmp_path):
    sc = make_scenario()
    run = tmp_path / "run"
    _write_run(run, sc, traj_from_velocities(sc, cruise(sc, 5)))
    (run / "trajectory.npz").write_bytes(b"this is not a zip file at all")
    with pytest.raises(RunDirError, match="trajectory.npz.*not a readable trajectory"):
        audit_run(run)
    # a truncated archive
    good = tmp_path / "good.npz"
    traj_from_velocities(sc, cruise(sc, 5)).save(good)
    (run / "trajectory.npz").write_bytes(good.read_bytes()[:200])
    with pytest.raises(RunDirError, match="trajectory.npz"):
        audit_run(run)
    # damaged compressed data inside the archive (zlib or CRC errors)
    data = good.read_bytes()
    for pos in (len(data) // 3, len(data) // 2, 2 * len(data) // 3):
        bad = bytearray(data)
        bad[pos:pos + 40] = bytes(x ^ 0xFF for x in bad[pos:pos + 40])
        (run / "trajectory.npz").write_bytes(bytes(bad))
        with pytest.raises(RunDirError, match="trajectory.npz"):
            audit_run(run)
    # an archive that lacks arrays
    np.savez(run / "trajectory.npz", p=np.zeros((3, 2, 3)))
    with pytest.raises(RunDirError, match="missing arrays"):
        audit_run(run)


def test_audit_run_missing_or_bad_scenario(tmp_path):
    sc = make_scenario()
    run = tmp_path / "run"
    _write_run(run, sc, traj_from_velocities(sc, cruise(sc, 5)))
    (run / "scenario.yaml").unlink()
    with pytest.raises(RunDirError, match="scenario.yaml: no such file"):
        audit_run(run)
    (run / "scenario.yaml").write_text("name: [unclosed\n")
    with pytest.raises(RunDirError, match="scenario.yaml.*not valid YAML"):
        audit_run(run)


def test_trajectory_and_scenario_must_match(tmp_path):
    sc = make_scenario()
    other = make_scenario(agents=[
        {"name": "L", "role": "leader", "initial_position": [0, 0, 0], "offset": [0, 0, 0]},
        {"name": "F9", "role": "follower", "initial_position": [0, -1, 0], "offset": [0, -1, 0]},
    ])
    tr = traj_from_velocities(sc, cruise(sc, 5))
    with pytest.raises(RunDirError, match="differ"):
        audit_trajectory(tr, other)
    run = tmp_path / "run"
    _write_run(run, other, tr)
    with pytest.raises(RunDirError, match="differ"):
        audit_run(run)
