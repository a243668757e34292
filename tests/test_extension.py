"""Extension points: a planner from an outside package, found by its entry point.

A tiny package (a pyproject and one module with a straight-to-slot planner that declares
its own ``Params``) is built in a temporary folder and installed with pip into an
isolated target folder, without network or build isolation. ``safeform plan`` then runs
it by name as a subprocess that has that folder on its PYTHONPATH: the planner must fly,
its section ``planner.straight`` must be validated by its ``Params`` (errors naming the
field), and the exit code must follow the audit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]

PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "safeform-straight"
version = "0.1"

[project.entry-points."safeform.planners"]
straight = "safeform_straight:StraightPlanner"

[tool.setuptools]
py-modules = ["safeform_straight"]
"""

MODULE = '''\
"""Straight to the slot: the leader flies at the goal, each follower at its slot."""

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class StraightParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gain: float = Field(1.0, gt=0)   # 1/s: velocity per metre of error


class StraightPlanner:
    name = "straight"
    perturbs_leader = False
    Params = StraightParams

    def __init__(self):
        self._target = np.zeros(3)

    def reset(self, scenario, rng):
        self.sc = scenario
        self.gain = scenario.planner.params(self.name).gain
        self.goal = np.asarray(scenario.goal, dtype=float)
        self._target = self.goal.copy()
        self.v_max = np.asarray(scenario.limits.v_max, dtype=float)

    def step(self, obs):
        L = self.sc.leader
        slots = obs.p[L] + self.sc.offsets - self.sc.offsets[L]
        slots[L] = self.goal
        return np.clip(self.gain * (slots - obs.p), -self.v_max, self.v_max)

    @property
    def target(self):
        return self._target
'''


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The outside package, installed by pip into its own target folder."""
    base = tmp_path_factory.mktemp("outside")
    pkg = base / "pkg"
    pkg.mkdir()
    (pkg / "pyproject.toml").write_text(PYPROJECT)
    (pkg / "safeform_straight.py").write_text(MODULE)
    target = base / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                           "--quiet", "--target", str(target), str(pkg)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (target / "safeform_straight-0.1.dist-info" / "entry_points.txt").is_file()
    return target


def _safeform(site: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT)]), PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "safeform", *args], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=600)


def _scenario(tmp_path: Path, planner: dict) -> Path:
    data = yaml.safe_load((ROOT / "scenarios" / "head_on_swap.yaml").read_text())
    data["planner"].update(planner)
    data["simulation"]["t_max"] = 2.0
    path = tmp_path / "straight.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_an_outside_planner_flies_from_the_cli_by_its_entry_point(site, tmp_path):
    scen = _scenario(tmp_path, {"kind": "straight", "straight": {"gain": 2.0}})
    out = tmp_path / "run"
    proc = _safeform(site, "plan", str(scen), "--out", str(out), "--quiet", "--no-artifacts")
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    audit = json.loads((out / "audit.json").read_text())
    assert proc.returncode == (0 if audit["passed"] else 1)
    ran = yaml.safe_load((out / "scenario.yaml").read_text())
    assert ran["planner"]["kind"] == "straight" and ran["planner"]["straight"] == {"gain": 2.0}
    import numpy as np

    with np.load(out / "trajectory.npz", allow_pickle=False) as z:
        p = z["p"]
    # it flew: the two QUAVs swap sides, so each moved by metres
    assert np.linalg.norm(p[-1] - p[0], axis=1).min() > 0.5
    # the folder audits alike on its own, with the planner's package on the path
    assert _safeform(site, "audit", str(out)).returncode == proc.returncode


def test_an_outside_planners_params_are_validated_by_its_model(site, tmp_path):
    scen = _scenario(tmp_path, {"kind": "straight", "straight": {"gain": -1}})
    proc = _safeform(site, "validate", str(scen))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "planner.straight.gain" in lines[0] and str(scen) in lines[0], proc.stderr


def test_the_cli_offers_the_outside_planner_by_name(site, tmp_path):
    proc = _safeform(site, "plan", "--help")
    assert proc.returncode == 0 and "straight" in proc.stdout
    # and --planner flies it on a shipped scenario (its Params all have defaults)
    out = tmp_path / "run"
    proc = _safeform(site, "plan", str(_scenario(tmp_path, {})), "--planner", "straight", "--out", str(out), "--quiet",
                     "--no-artifacts")
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr
    assert yaml.safe_load((out / "scenario.yaml").read_text())["planner"]["kind"] == "straight"


def test_without_the_package_the_name_is_unknown_with_the_known_names(tmp_path):
    from safeform.errors import ScenarioError
    from safeform.world.scenario import load_scenario

    with pytest.raises(ScenarioError) as exc:
        load_scenario(_scenario(tmp_path, {"kind": "straight"}))
    assert exc.value.field == "planner.kind"
    assert "known: mpc, optimal, paper" in exc.value.message


def test_the_shipped_checker_passes_the_outside_planner(site):
    code = textwrap.dedent("""
        from safeform.registry import PLANNERS
        from safeform.testing import check_planner
        from safeform.world.scenario import load_scenario
        run = check_planner(PLANNERS.load("straight"), load_scenario("scenarios/six_formation.yaml"))
        print(abs(run.outputs).max())
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT)]))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert float(proc.stdout.split()[-1]) > 0


# ---- a filter registered in-process, with its own parameters ---------------------------------


def test_a_registered_filter_with_params_is_validated_checked_and_flown(monkeypatch):
    import numpy as np
    from pydantic import BaseModel, ConfigDict, Field

    import safeform
    from safeform.errors import ScenarioError
    from safeform.filter import FILTERS, FilterStep
    from safeform.testing import check_filter
    from safeform.world.scenario import load_scenario, read_yaml, scenario_from_dict

    class ScaleParams(BaseModel):
        model_config = ConfigDict(extra="forbid")
        factor: float = Field(0.5, gt=0, le=1)

    class ScaleFilter:
        """v = factor * v_nom, clipped to v_max (no safety claim)."""

        name = "scale"
        Params = ScaleParams

        def reset(self, scenario):
            self.factor = scenario.filter.params(self.name).factor
            self.v_max = np.asarray(scenario.limits.v_max, dtype=float)

        def step(self, p, v, v_nom):
            return FilterStep(v=np.clip(self.factor * np.asarray(v_nom), -self.v_max, self.v_max))

    monkeypatch.setitem(FILTERS._targets, "scale", ScaleFilter)
    data = read_yaml(ROOT / "scenarios" / "head_on_swap.yaml")
    data["filter"] = {"kind": "scale", "scale": {"factor": 0.25}}
    data["simulation"]["t_max"] = 0.5
    sc = scenario_from_dict(data)
    assert sc.filter.params().factor == 0.25
    data["filter"]["scale"] = {"factor": 2}
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(data, "s.yaml")
    assert exc.value.field == "filter.scale.factor" and "less than or equal to 1" in exc.value.message
    check_filter(ScaleFilter, sc)
    r = safeform.plan(sc)
    assert r.filter == "scale" and r.trajectory.filter == "scale"
    np.testing.assert_allclose(r.trajectory.v, np.clip(0.25 * r.trajectory.v_nom, -3, 3))
    # the default applies when the scenario gives no section
    assert load_scenario(ROOT / "scenarios" / "six_formation.yaml").with_overrides(
        filter={"kind": "scale"}).filter.params().factor == 0.5
