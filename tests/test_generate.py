"""``safeform generate``: valid, reproducible worlds and formations of any size."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from scipy.spatial.distance import pdist

from safeform.cli import main
from safeform.world.generate import (
    FORMATIONS,
    GenerateError,
    GenerateParams,
    formation_offsets,
    generate_scenario,
    point_distance,
)
from safeform.world.geometry import ObstacleSet
from safeform.world.scenario import load_scenario, scenario_from_dict


def _connected(n, edges):
    adj = {i: set() for i in range(n)}
    for u, v in edges:
        adj[u].add(v)
        adj[v].add(u)
    seen, stack = {0}, [0]
    while stack:
        for j in adj[stack.pop()] - seen:
            seen.add(j)
            stack.append(j)
    return len(seen) == n


@pytest.mark.parametrize("formation", FORMATIONS)
@pytest.mark.parametrize("n", [1, 2, 5, 30, 200])
def test_formations_are_valid_at_any_size(formation, n):
    data = generate_scenario(GenerateParams(kind="spheres", seed=3, agents=n, formation=formation, density=5))
    sc = scenario_from_dict(data)
    assert sc.n == n and sc.leader == 0 and np.allclose(sc.offsets[0], 0)
    R_S, R_C = sc.limits.R_S, sc.limits.R_C
    if n > 1:
        assert pdist(sc.offsets).min() >= 2 * R_S
        idx = {name: i for i, name in enumerate(sc.names)}
        edges = [(idx[u], idx[v]) for u, v in sc.topology.edges]
        assert _connected(n, edges)
        assert max(np.linalg.norm(sc.offsets[i] - sc.offsets[j]) for i, j in edges) < R_C
    if n >= 30:
        assert sc.limits.range_pairs == "edges"
        assert sc.tau_bound > sc.planner.tau


@pytest.mark.parametrize("kind", ["spheres", "forest", "urban"])
def test_reproducible_from_the_seed(kind):
    p = GenerateParams(kind=kind, seed=11, agents=6, formation="grid", yaw_max=0.4)
    a, b = generate_scenario(p), generate_scenario(p)
    assert a == b
    c = generate_scenario(GenerateParams(kind=kind, seed=12, agents=6, formation="grid", yaw_max=0.4))
    assert c["obstacles"] != a["obstacles"]


@pytest.mark.parametrize("kind,shape", [("spheres", "sphere"), ("forest", "cylinder"), ("urban", "box")])
@pytest.mark.parametrize("formation", ["line", "ring"])
def test_starts_goal_and_slots_are_clear(kind, shape, formation):
    p = GenerateParams(kind=kind, seed=5, agents=12, formation=formation, yaw_max=0.6, clearance=1.0)
    data = generate_scenario(p)
    sc = scenario_from_dict(data)
    assert sc.obstacles and {o["type"] for o in data["obstacles"]} == {shape}
    keep = np.vstack([sc.p0, np.asarray(sc.goal) + sc.offsets])
    # our own distance and the project's geometry agree that every obstacle keeps clear
    own = np.array([point_distance(keep, o) for o in data["obstacles"]]).T
    geo = ObstacleSet.from_scenario(sc).clearance(keep, 0.0)
    assert np.allclose(own, geo, atol=1e-6)
    assert own.min() >= p.clearance + sc.limits.R_S - 1e-9


def test_density_sets_the_obstacle_count():
    lo = generate_scenario(GenerateParams(kind="forest", seed=1, density=5))
    hi = generate_scenario(GenerateParams(kind="forest", seed=1, density=20))
    assert len(hi["obstacles"]) > 3 * len(lo["obstacles"]) > 0
    # trees per 100 m^2 of the zone's ground: the same zone for both
    ratio = len(hi["obstacles"]) / len(lo["obstacles"])
    assert ratio == pytest.approx(4, rel=0.15)
    for o in hi["obstacles"]:
        assert o["center"][2] == pytest.approx(o["height"] / 2)  # standing on the ground
    urban = generate_scenario(GenerateParams(kind="urban", seed=1, density=2, yaw_max=0.3))
    yaws = [o["rpy"][2] for o in urban["obstacles"]]
    assert all(abs(y) <= 0.3 for y in yaws) and len(set(yaws)) > 1
    assert all(o["rpy"][:2] == [0.0, 0.0] for o in urban["obstacles"])


def test_bad_parameters_name_the_parameter():
    with pytest.raises(GenerateError, match="density"):
        generate_scenario(GenerateParams(kind="urban", seed=0, density=80))
    with pytest.raises(GenerateError, match="spacing"):
        generate_scenario(GenerateParams(kind="spheres", seed=0, agents=3, spacing=0.3))
    with pytest.raises(GenerateError, match="formation"):
        formation_offsets("blob", 3, 1.0)


def test_cli_writes_a_loadable_reproducible_file(tmp_path, capsys):
    out = tmp_path / "w.yaml"
    args = ["generate", "forest", "--seed", "7", "-o", str(out), "--agents", "8", "--formation", "wedge",
            "--density", "8", "--t-max", "3"]
    assert main(args) == 0
    text = out.read_text()
    sc = load_scenario(out)
    assert sc.n == 8 and sc.simulation.t_max == 3 and sc.planner.seed == 7
    assert len(sc.obstacles) == len(yaml.safe_load(text)["obstacles"]) > 0
    assert main(args) == 0 and out.read_text() == text
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    out = tmp_path / "w.yaml"
    assert main(["generate", "urban", "--seed", "1", "-o", str(out), "--density", "100"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "density" in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_ring_offsets_keep_apart():
    off = formation_offsets("ring", 200, 1.0)
    assert pdist(off).min() >= 1.0 - 1e-9
    radii = np.linalg.norm(off[1:, :2], axis=1)
    assert math.isclose(radii.min(), 1.0)
