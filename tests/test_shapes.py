"""Obstacle shapes beyond spheres: boxes, vertical cylinders and triangle meshes (issue #6).

Schema and semantic checks, the closed-form distances against python-fcl, the filter's
obstacle row against FCL's distance, a crafted violation the audit must catch per shape,
and the shipped shape scenarios planned with the QP filter and audited.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import fcl
import numpy as np
import pytest
import trimesh
import yaml

from safeform.analysis.audit import audit_trajectory
from safeform.cli import main
from safeform.errors import ScenarioError
from safeform.world.geometry import BOX, CYLINDER, MESH, POINT_RADIUS, ObstacleSet, rpy_matrix
from safeform.analysis.metrics import obstacle_clearances, summarize
from safeform.barriers import braking_speed
from safeform.filter.qp.filter import OBSTACLE, QPFilter
from safeform.world.scenario import BoxObstacle, CylinderObstacle, MeshObstacle, load_scenario, scenario_from_dict
from safeform.sim.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
TORUS = ROOT / "scenarios" / "meshes" / "torus.stl"
R_S = 0.25

BOX_OBS = {"type": "box", "name": "crate", "center": [3.0, 0.5, 0.2], "size": [1.0, 0.6, 1.4], "rpy": [0.3, -0.4, 0.7]}
CYL_OBS = {"type": "cylinder", "name": "pole", "center": [3.0, 0.4, 0.5], "radius": 0.4, "height": 2.0}
MESH_OBS = {"type": "mesh", "name": "ring", "file": str(TORUS), "position": [3.0, 0.3, 0.0],
            "rpy": [1.2, 0.1, 0.4], "scale": 1.2}
SHAPES = {"box": BOX_OBS, "cylinder": CYL_OBS, "mesh": MESH_OBS}


def scenario(obstacles, agents=None, dt=0.1, **extra):
    """A small valid scenario (L at the origin, F1 1 m to its -y side) with these obstacles."""
    if agents is None:
        agents = [
            {"name": "L", "role": "leader", "initial_position": [0, 0, 0], "offset": [0, 0, 0]},
            {"name": "F1", "role": "follower", "initial_position": [0, -1, 0], "offset": [0, -1, 0]},
        ]
    names = [a["name"] for a in agents]
    data = {
        "name": "shapes",
        "agents": agents,
        "topology": {"edges": [["L", nm] for nm in names if nm != "L"]},
        "goal": [10, 10, 10],
        "obstacles": list(obstacles),
        "limits": {"v_max": [20, 20, 20], "a_max": [1000, 1000, 1000], "R_S": R_S, "R_C": 3.5},
        "planner": {"alpha": 0.5, "gamma": 4, "beta": 4, "tau": 0.0, "k_att": 2, "k_rep": 0.0002, "d0": 2,
                    "d_max": 1, "v_min": 0.01, "lambda": 0.05, "subgoal_tolerance": 0.5},
        "simulation": {"dt": dt, "t_max": 10},
    }
    data.update(extra)
    return scenario_from_dict(data)


def one_agent(obstacle, position=(0.0, 0.0, 0.0)):
    """A one-QUAV scenario with the paper's limits (dt = 1 ms) and one obstacle."""
    return scenario_from_dict({
        "name": "one",
        "agents": [{"name": "L", "role": "leader", "initial_position": list(position), "offset": [0, 0, 0]}],
        "topology": {"edges": []},
        "goal": [50, 0, 0],
        "obstacles": [obstacle],
        "limits": {"v_max": [3, 3, 3], "a_max": [1, 1, 1], "R_S": R_S, "R_C": 3.5},
        "planner": {"alpha": 0.5, "gamma": 4, "beta": 4, "tau": 0.0, "k_att": 2, "k_rep": 0.0002,
                    "d0": 2, "d_max": 1, "v_min": 0.01, "lambda": 0.05, "subgoal_tolerance": 0.5},
        "simulation": {"dt": 0.001, "t_max": 1.0},
    })


def raw_fcl_distance(obs: ObstacleSet, k: int, p: np.ndarray) -> float:
    """FCL's own distance from a point to obstacle k (no wrapper of ours); valid outside."""
    probe = fcl.CollisionObject(fcl.Sphere(POINT_RADIUS), fcl.Transform(np.asarray(p, float)))
    return fcl.distance(probe, obs.fcl_objects()[k], fcl.DistanceRequest(), fcl.DistanceResult()) + POINT_RADIUS


def around(obs: ObstacleSet, k: int, m: int, rng, spread: float = 1.4) -> np.ndarray:
    """m random points in a cube about obstacle k's bounding sphere (inside and outside)."""
    return obs.centers[k] + rng.uniform(-1, 1, (m, 3)) * obs.radii[k] * spread


# ---- schema ------------------------------------------------------------------------------


def test_schema_accepts_every_shape_with_defaults():
    sc = scenario([{"type": "box", "center": [3, 3, 3], "size": [1, 2, 3]},
                   CYL_OBS, {"type": "mesh", "file": str(TORUS), "position": [-3, 3, 0]}])
    box, cyl, mesh = sc.obstacles
    assert isinstance(box, BoxObstacle) and box.rpy == (0.0, 0.0, 0.0)
    assert isinstance(cyl, CylinderObstacle) and cyl.height == 2.0
    assert isinstance(mesh, MeshObstacle) and mesh.scale == 1.0 and mesh.rpy == (0.0, 0.0, 0.0)
    obs = ObstacleSet.from_scenario(sc)
    assert list(obs.kind) == [BOX, CYLINDER, MESH]
    # bounding spheres: half diagonal, sqrt(r^2 + (h/2)^2), about the mesh's vertices
    assert obs.radii[0] == pytest.approx(0.5 * math.sqrt(1 + 4 + 9))
    assert obs.radii[1] == pytest.approx(math.hypot(0.4, 1.0))
    V = obs.shapes[2].vertices
    assert np.all(np.linalg.norm(V - obs.centers[2], axis=1) <= obs.radii[2] + 1e-12)
    # the torus of the file: ring radius 0.8, tube 0.3, so the farthest vertex is 1.1 from the centre
    assert obs.radii[2] == pytest.approx(1.1, abs=0.02)


@pytest.mark.parametrize("obstacle, field", [
    ({"type": "box", "center": [3, 3, 3], "size": [1, -2, 3]}, "obstacles[0].size[1]"),
    ({"type": "box", "center": [3, 3, 3], "size": [1, 2]}, "obstacles[0].size"),
    ({"type": "box", "center": [3, 3, 3], "size": [1, 2, 3], "yaw": 1.0}, "obstacles[0].yaw"),
    ({"type": "box", "center": [3, 3, 3], "size": [1, 2, 3], "rpy": [0, 0]}, "obstacles[0].rpy"),
    ({"type": "cylinder", "center": [3, 3, 3], "radius": 0.5}, "obstacles[0].height"),
    ({"type": "cylinder", "center": [3, 3, 3], "radius": 0.0, "height": 1}, "obstacles[0].radius"),
    ({"type": "mesh", "position": [3, 3, 3]}, "obstacles[0].file"),
    ({"type": "mesh", "file": str(TORUS), "scale": -1}, "obstacles[0].scale"),
    ({"type": "cone", "center": [3, 3, 3]}, "obstacles[0]"),
])
def test_schema_rejects(obstacle, field):
    with pytest.raises(ScenarioError) as exc:
        scenario([obstacle])
    assert exc.value.field == field, str(exc.value)


def _scenario_file(tmp_path: Path, mesh_entry: dict) -> Path:
    data = yaml.safe_load((ROOT / "scenarios" / "mesh_obstacle.yaml").read_text(encoding="utf-8"))
    data["obstacles"] = [{"type": "sphere", "center": [20, 0, 0], "radius": 0.3}, mesh_entry]
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


@pytest.mark.parametrize("make, needle", [
    (lambda d: "meshes/none.stl", "no such file"),
    (lambda d: (d / "garbage.stl").write_bytes(b"solid x\nthis is not an stl\n" * 3) and "garbage.stl", "mesh"),
    (lambda d: (d / "empty.obj").write_text("") or "empty.obj", "empty"),
    (lambda d: (d / "m.ply").write_text("ply\n") and "m.ply", "STL or OBJ"),
])
def test_bad_mesh_file_is_one_clean_line_naming_the_field(tmp_path, capsys, make, needle):
    name = make(tmp_path)
    path = _scenario_file(tmp_path, {"type": "mesh", "file": name, "position": [6, 6, 1]})
    rc = main(["validate", str(path)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert str(path) in err and "obstacles[1].file" in err and needle in err, err


def test_mesh_file_is_relative_to_the_scenario_file(tmp_path, monkeypatch):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "t.stl").write_bytes(TORUS.read_bytes())
    path = _scenario_file(tmp_path, {"type": "mesh", "file": "meshes/t.stl", "position": [6, 6, 1]})
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # not where the mesh is
    sc = load_scenario(path)
    assert Path(sc.obstacles[1].file) == (tmp_path / "meshes" / "t.stl").resolve()
    # a scenario given as a mapping resolves against the working directory
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    with pytest.raises(ScenarioError, match=r"obstacles\[1\]\.file"):
        scenario_from_dict(data)
    monkeypatch.chdir(tmp_path)
    assert Path(scenario_from_dict(data).obstacles[1].file) == (tmp_path / "meshes" / "t.stl").resolve()
    # and the resolved scenario survives a round trip (a run folder's copy finds the mesh)
    again = scenario_from_dict(sc.model_dump(by_alias=True, mode="json"))
    assert again.obstacles[1].file == sc.obstacles[1].file


@pytest.mark.parametrize("shape", ["box", "cylinder", "mesh"])
def test_starts_goal_and_slots_inside_an_inflated_shape_are_rejected(shape):
    ob = SHAPES[shape]
    obs = ObstacleSet.from_scenario(scenario([ob]))
    # a point outside the exact surface but within R_S of it, and one inside the shape;
    # for the goal slot test the goal itself (near + (0, 1, 0)) must be clear
    rng = np.random.default_rng(3)
    P = around(obs, 0, 4000, rng)
    d = obs.surface_distance(P, 0)[0]
    goal_clear = obs.surface_distance(P + [0, 1, 0], 0)[0] > R_S + 0.05
    near = P[(d > 0.05) & (d < 0.2) & goal_clear][0]
    inside = P[d < -0.02][0]
    for q in (near, inside):
        agents = [{"name": "L", "role": "leader", "initial_position": [0, 0, 0], "offset": [0, 0, 0]},
                  {"name": "F1", "role": "follower", "initial_position": [float(x) for x in q], "offset": [0, -1, 0]}]
        with pytest.raises(ScenarioError, match="obstacles\\[0\\] inflated by R_S") as exc:
            scenario([ob], agents=agents, limits={"v_max": [20] * 3, "a_max": [1000] * 3, "R_S": R_S, "R_C": 50})
        assert exc.value.field == "agents[1].initial_position"
    with pytest.raises(ScenarioError) as exc:
        scenario([ob], goal=[float(x) for x in near])
    assert exc.value.field == "goal"
    with pytest.raises(ScenarioError) as exc:
        scenario([ob], goal=[float(x) for x in near + [0, 1, 0]])  # F1's slot = goal + (0, -1, 0)
    assert exc.value.field == "agents[1].offset"


# ---- distances against python-fcl ----------------------------------------------------------


@pytest.mark.parametrize("shape", ["box", "cylinder", "mesh"])
def test_closed_forms_match_fcl(shape):
    obs = ObstacleSet.from_scenario(scenario([SHAPES[shape]]))
    rng = np.random.default_rng(11)
    P = around(obs, 0, 600, rng)
    d, n, q = obs.surface_distance(P, 0)
    assert 10 < (d < 0).sum() < 590  # both sides are tested
    out = d > 1e-6
    raw = np.array([raw_fcl_distance(obs, 0, p) for p in P[out]])
    np.testing.assert_allclose(d[out], raw, atol=1e-9)
    np.testing.assert_allclose(d, obs.fcl_distance(P, 0), atol=1e-9)  # inside too (contact depth / winding)
    # the nearest point is on the surface and |p - q| = |d|; the normal is the gradient
    np.testing.assert_allclose(np.abs(obs.surface_distance(q, 0)[0]), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(P - q, axis=1), np.abs(d), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    eps = 1e-6
    grad = np.stack([(obs.surface_distance(P + eps * e, 0)[0] - obs.surface_distance(P - eps * e, 0)[0]) / (2 * eps)
                     for e in np.eye(3)], axis=1)
    ok = np.linalg.norm(grad - n, axis=1) < 1e-4
    assert ok.mean() > 0.98  # a few points sit on a ridge of the distance (equidistant faces)


def test_box_rotation_is_rz_ry_rx():
    roll, pitch, yaw = 0.3, -0.4, 0.7
    R = rpy_matrix((roll, pitch, yaw))
    Rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    Ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-15)
    obs = ObstacleSet.from_scenario(scenario([BOX_OBS]))
    c = np.array(BOX_OBS["center"])
    # the face centre along the box's own x axis is at half its x size
    face = c + R[:, 0] * 0.5 + R[:, 0] * 0.3
    assert obs.surface_distance(face[None], 0)[0][0] == pytest.approx(0.3)


# ---- the filter's obstacle row against FCL ----------------------------------------------------


@pytest.mark.parametrize("shape", ["box", "cylinder", "mesh", "convex_mesh"])
def test_qp_row_matches_fcl_distance_and_bounds_the_next_step(shape, tmp_path):
    if shape == "convex_mesh":
        path = tmp_path / "ball.obj"
        trimesh.creation.icosphere(subdivisions=2, radius=0.6).export(path)
        ob = {"type": "mesh", "file": str(path), "position": [3.0, 0.3, 0.2], "rpy": [0.2, 0.3, 0.4], "scale": 1.0}
    else:
        ob = SHAPES[shape]
    sc = one_agent(ob)
    f = QPFilter()
    f.reset(sc)
    obs = f.obstacles
    rng = np.random.default_rng(5)
    P = around(obs, 0, 400, rng, spread=1.6)
    clear = obs.fcl_distance(P, 0)
    P = P[(clear > R_S + 0.01) & (clear < R_S + 0.8)][:40]
    assert len(P) >= 20
    checked = 0
    for p in P:
        v = rng.uniform(-3, 3, 3)
        rows = f.build(p[None], v[None], v[None]).rows
        cbf = np.flatnonzero((rows.layout.kind == OBSTACLE) & rows.active)
        assert len(cbf) == 1 and rows.obstacle[cbf[0]] == 0
        r = cbf[0]
        ref = obs.fcl_distance(p[None], 0)[0]
        assert rows.h[r] == pytest.approx(ref - R_S, abs=1e-9)  # h = FCL distance - R_S
        eps = 1e-6
        grad = np.array([(obs.fcl_distance((p + eps * e)[None], 0)[0] - obs.fcl_distance((p - eps * e)[None], 0)[0])
                         / (2 * eps) for e in np.eye(3)])
        if np.linalg.norm(grad) > 0.999:  # off a ridge of the distance
            np.testing.assert_allclose(rows.Ji[r], grad, atol=1e-4)  # Jacobian = FCL's normal
            checked += 1
        # one row carries the CBF bound and the braking bound (same normal): the larger
        a_n = f.limits.braking_fraction * (np.abs(rows.Ji[r]) @ f.limits.a_max)
        brake = -braking_speed(rows.h[r], a_n, sc.simulation.dt)
        assert rows.b[r] == pytest.approx(max(-f.limits.kappa * rows.h[r] / sc.simulation.dt, brake), abs=1e-12)
        # a velocity that keeps the row exactly: the next distance (FCL) is at least the row's promise
        n = rows.Ji[r]
        for _ in range(5):
            u = rng.uniform(-3, 3, 3)
            u += max(0.0, rows.b[r] - n @ u) * n  # project into the half-space n . u >= b
            nxt = obs.fcl_distance((p + sc.simulation.dt * u)[None], 0)[0] - R_S
            promise = rows.h[r] + sc.simulation.dt * (n @ u)
            if shape == "mesh":
                # non-convex: first order only, the error is second order in the step
                assert nxt >= promise - (3 * 3 * sc.simulation.dt) ** 2
            else:
                assert nxt >= promise - 1e-12  # convex: the linearisation is a lower bound
    assert checked >= 15


def test_sphere_rows_are_unchanged_by_the_shape_path():
    # spheres never go through the exact-shape query: a set of spheres gives the closed form
    sph = {"type": "sphere", "center": [1.0, 0.2, 0.0], "radius": 0.25}
    sc = one_agent(sph)
    f = QPFilter()
    f.reset(sc)
    p = np.array([[0.3, 0.0, 0.1]])
    rows = f.build(p, np.zeros((1, 3)), np.zeros((1, 3))).rows
    r = np.flatnonzero((rows.layout.kind == OBSTACLE) & rows.active)[0]
    d = p[0] - np.array(sph["center"])
    assert rows.h[r] == np.linalg.norm(d) - 0.5
    np.testing.assert_array_equal(rows.Ji[r], d / np.linalg.norm(d))


def test_a_large_box_joins_the_candidates_although_its_centre_is_far():
    # a 40 m wall: its centre is 20 m away, its face 0.6 m; six small spheres are nearer by centre
    wall = {"type": "box", "center": [0.6 + 0.5, 20.0, 0.0], "size": [1.0, 40.0, 4.0]}
    spheres = [{"type": "sphere", "center": [-3.0, float(y), 3.0], "radius": 0.2} for y in range(-3, 4)]
    sc = scenario([wall, *spheres], agents=[{"name": "L", "role": "leader", "initial_position": [0, 0, 0],
                                              "offset": [0, 0, 0]}], filter={"max_obstacle_rows": 1})
    f = QPFilter()
    f.reset(sc)
    rows = f.build(np.zeros((1, 3)), np.array([[2.0, 0.0, 0.0]]), np.zeros((1, 3))).rows
    r = np.flatnonzero((rows.layout.kind == OBSTACLE) & rows.active)
    assert list(rows.obstacle[r]) == [0]
    assert rows.h[r[0]] == pytest.approx(0.6 - R_S)


# ---- the audit on the exact shape ---------------------------------------------------------------


def _traj(sc, P: np.ndarray, dt: float) -> Trajectory:
    T = P.shape[0]
    V = np.empty_like(P)
    V[:-1] = (P[1:] - P[:-1]) / dt
    V[-1] = V[-2]
    z = np.zeros(T)
    return Trajectory(
        t=np.arange(T) * dt, p=P, v=V, v_nom=V.copy(), names=np.asarray(sc.names, dtype="U32"),
        leader=sc.leader, offsets=sc.offsets, dt=dt, filter="qp", filter_status=np.zeros(T, np.int8),
        slack=z.copy(), active_rows=np.zeros(T, np.int32), intervention=z.copy(),
        solver_iterations=np.zeros(T, np.int32), solve_time=z.copy(), target=np.zeros((T, 3)),
        subgoal_t=np.zeros(0), subgoals=np.zeros((0, 3)),
    )


def _line(sc, a, b, T, dt):
    """The leader from a to b in T samples, F1 1 m to its -y side."""
    s = np.linspace(0, 1, T)[:, None]
    L = np.asarray(a, float) + s * (np.asarray(b, float) - np.asarray(a, float))
    return _traj(sc, np.stack([L, L - [0, 1, 0]], axis=1), dt)


@pytest.mark.parametrize("shape", ["box", "cylinder", "mesh"])
def test_audit_catches_a_flight_through_each_shape(shape):
    sc = scenario([SHAPES[shape]], dt=0.01)
    obs = ObstacleSet.from_scenario(sc)
    # along x through a point 0.1 m inside the shape (for the ring: inside its tube)
    P = around(obs, 0, 4000, np.random.default_rng(8))
    deep = P[obs.surface_distance(P, 0)[0] < -0.1][0]
    tr = _line(sc, deep - [3, 0, 0], deep + [3, 0, 0], 301, 0.01)
    rep = audit_trajectory(tr, sc, "crafted")
    res = rep.constraint("obstacle_clearance")
    assert not rep.passed and not res.ok
    assert res.worst_obstacle == SHAPES[shape]["name"] and "L" in res.worst_agents
    exact = obstacle_clearances(tr, obs, R_S)
    assert res.worst_margin == pytest.approx(exact.min(), abs=1e-6)
    bad = (exact < 0).any(axis=(1, 2))
    assert res.violating_samples == int(bad.sum())
    first = int(np.flatnonzero(bad)[0])
    # the first violation lies in the step before the first violating sample
    assert tr.t[first - 1] <= res.first_violation_time <= tr.t[first]
    # the same flight 4 m higher is clear, with the exact margin
    tr2 = _line(sc, deep - [3, 0, -4], deep + [3, 0, 4], 301, 0.01)
    rep2 = audit_trajectory(tr2, sc, "crafted")
    res2 = rep2.constraint("obstacle_clearance")
    assert res2.ok and res2.worst_margin == pytest.approx(obstacle_clearances(tr2, obs, R_S).min(), abs=1e-6)


@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_audit_catches_a_corner_cut_between_clean_samples(shape):
    # two samples far apart, both clear; the straight step between them cuts through the shape
    ob = {"box": {"type": "box", "name": "crate", "center": [3, 0, 0], "size": [1, 1, 1]},
          "cylinder": {"type": "cylinder", "name": "pole", "center": [3, 0, 0], "radius": 0.5, "height": 1}}[shape]
    sc = scenario([ob], dt=1.0)
    tr = _line(sc, [1.5, 0.0, 0.0], [4.5, 0.0, 0.0], 2, 1.0)
    obs = ObstacleSet.from_scenario(sc)
    assert obstacle_clearances(tr, obs, R_S).min() > 0  # every sample is clear
    res = audit_trajectory(tr, sc, "crafted").constraint("obstacle_clearance")
    assert not res.ok and res.violating_samples == 0
    assert res.between_samples["steps_violating"] >= 1
    assert res.worst_margin > 0  # the samples' margin
    # through the centre: the swept capsule penetrates by 0.5 + R_S (FCL's contact depth)
    assert res.between_samples["worst_margin"] == pytest.approx(-0.5 - R_S, abs=0.02)
    assert res.between_samples["worst_obstacle"] == ob["name"]
    # the crossing time: the leader reaches x = 3 - 0.5 - R_S at s = 0.25 of the step
    assert res.first_violation_time == pytest.approx(0.25, abs=1e-6)


def test_audit_catches_samples_wholly_inside_a_mesh():
    # inside the ring's tube: FCL sees no triangle within R_S, only the inside test can tell
    sc = scenario([MESH_OBS], dt=0.01)
    obs = ObstacleSet.from_scenario(sc)
    rng = np.random.default_rng(2)
    P = around(obs, 0, 20000, rng)
    d = obs.surface_distance(P, 0)[0]
    deep = P[d < -R_S - 0.03][0]  # the tube's radius is 0.36 m: more than R_S from every triangle
    tube_depth = -obs.surface_distance(deep[None], 0)[0][0]
    probe = fcl.CollisionObject(fcl.Sphere(R_S), fcl.Transform(deep))
    assert fcl.distance(probe, obs.fcl_objects()[0], fcl.DistanceRequest(), fcl.DistanceResult()) > 0  # FCL alone: clear
    T = 20
    L = np.repeat(deep[None], T, axis=0)
    tr = _traj(sc, np.stack([L, np.repeat([[0.0, -1.0, 0.0]], T, axis=0)], axis=1), 0.01)
    res = audit_trajectory(tr, sc, "crafted").constraint("obstacle_clearance")
    assert not res.ok and res.violating_samples == T
    assert res.worst_margin == pytest.approx(-tube_depth - R_S, abs=1e-9)


# ---- metrics and the shipped scenarios --------------------------------------------------------------


def test_summary_clearance_is_exact_for_every_shape():
    sc = scenario([BOX_OBS, {"type": "sphere", "center": [-4, 0, 0], "radius": 0.5}], dt=0.01)
    tr = _line(sc, [0, -2.0, 0.1], [6, -2.0, 0.1], 301, 0.01)
    obs = ObstacleSet.from_scenario(sc)
    s = summarize(tr, sc)
    assert s.min_obstacle_clearance == pytest.approx(obstacle_clearances(tr, obs, R_S).min())
    P = tr.p.reshape(-1, 3)
    assert s.min_obstacle_clearance == pytest.approx(min(obs.fcl_distance(P, 0).min(), obs.fcl_distance(P, 1).min()) - R_S)
    # the centre distance is reported for the spheres only
    assert s.min_obstacle_centre_distance == pytest.approx(np.linalg.norm(P - [-4, 0, 0], axis=1).min())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["box_corridor", "cylinder_forest", "mesh_obstacle"])
def test_shipped_shape_scenario_plans_with_qp_and_passes_the_audit(name, tmp_path, capsys):
    path = ROOT / "scenarios" / f"{name}.yaml"
    sc = load_scenario(path)
    assert sc.filter.kind == "qp" and sc.n == 4
    kinds = {o.type for o in sc.obstacles}
    assert kinds - {"sphere"}, "a shape scenario must hold a shape other than a sphere"
    out = tmp_path / name
    rc = main(["plan", str(path), "--out", str(out)])
    capsys.readouterr()
    assert rc == 0
    audit = json.loads((out / "audit.json").read_text(encoding="utf-8"))
    assert audit["passed"] is True
    obstacle = next(c for c in audit["constraints"] if c["name"] == "obstacle_clearance")
    assert obstacle["worst_margin"] > 0
    # the audit's worst margin is the exact clearance of the recorded trajectory
    tr = Trajectory.load(out / "trajectory.npz")
    ex = obstacle_clearances(tr, ObstacleSet.from_scenario(sc), sc.limits.R_S).min()
    assert obstacle["worst_margin"] <= ex + 1e-9
    for fig in ("flight_3d.png", "obstacle_distance.png", "playback.html"):
        assert (out / fig).stat().st_size > 1000
