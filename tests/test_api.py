"""The Python API (safeform.plan, PlanResult), the registered names in the schema, and the
CLI's exit codes 1 (a diverged run) and 3 (an internal error)."""

from __future__ import annotations

import doctest
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import safeform
from safeform.cli import main
from safeform.errors import ScenarioError
from safeform.registry import FILTERS, PLANNERS
from safeform.world.scenario import load_scenario, read_yaml, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
SIX = str(ROOT / "scenarios" / "six_formation.yaml")
SWAP = str(ROOT / "scenarios" / "head_on_swap.yaml")


def _readme_python_api() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python API", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```python\n(.*?)```", section, re.S)
    assert block, "README's Python API section has no python block"
    return block.group(1)


def test_readme_python_api_block_runs_as_a_doctest(monkeypatch):
    monkeypatch.chdir(ROOT)
    test = doctest.DocTestParser().get_doctest(_readme_python_api(), {}, "README.md: Python API", "README.md", 0)
    assert len(test.examples) >= 8
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} README examples failed (see the output above)"


def test_plan_result_holds_the_run_and_saves_what_the_cli_writes(tmp_path):
    r = safeform.plan(SWAP, seed=1)
    assert r.scenario.planner.seed == 1 and r.planner == "paper" and r.filter == "qp"
    assert r.trajectory is r.result.trajectory and r.trajectory.p.shape[1:] == (2, 3)
    assert r.audit.passed and r.diverged_at is None
    assert repr(r) == ("PlanResult(scenario='head_on_swap', planner='paper', filter='qp', assembly=never, "
                       "arrival=never, audit=PASSED)")
    out = r.save(tmp_path / "api")
    assert main(["plan", SWAP, "--seed", "1", "--out", str(tmp_path / "cli"), "--quiet"]) == 0
    names = sorted(f.name for f in (tmp_path / "cli").iterdir())
    assert sorted(f.name for f in out.iterdir()) == names and "playback.html" in names
    api_sum, cli_sum = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("api", "cli"))
    for key in ("scenario", "filter", "seed", "summary", "lower_bounds"):
        assert api_sum[key] == cli_sum[key], key
    api_audit, cli_audit = (json.loads((tmp_path / d / "audit.json").read_text()) for d in ("api", "cli"))
    assert api_audit["run_dir"] == str(out) and cli_audit["run_dir"] == str(tmp_path / "cli")
    assert api_audit["constraints"] == cli_audit["constraints"]
    assert not list(tmp_path.glob(".*")), "staging folders left behind"


def test_plan_takes_a_scenario_or_a_mapping_and_overrides_by_name():
    sc = load_scenario(SWAP).with_overrides(simulation={"t_max": 0.2})
    r = safeform.plan(sc, filter="clamp")
    assert r.filter == "clamp" and r.trajectory.filter == "clamp" and r.source is None
    data = read_yaml(SWAP)
    data["simulation"]["t_max"] = 0.2
    assert safeform.plan(data, filter="none").filter == "none"
    with pytest.raises(ScenarioError) as exc:
        safeform.plan(sc, filter="osqp")
    assert exc.value.field == "filter.kind" and "known: clamp, none, qp" in exc.value.message
    with pytest.raises(ScenarioError) as exc:
        safeform.plan(sc, planner="rrt")
    assert exc.value.field == "planner.kind" and "known: mpc, paper" in exc.value.message


# ---- registered names and each class's own parameters in the schema -----------------------


def _edit(mod) -> dict:
    data = read_yaml(SIX)
    mod(data)
    return data


@pytest.mark.parametrize("mod,field,words", [
    (lambda d: d["planner"].update(kind="rrt"), "planner.kind", "known: mpc, paper"),
    (lambda d: d["filter"].update(kind="cbf"), "filter.kind", "known: clamp, none, qp"),
    (lambda d: d["planner"].update(mpc={"horizon": 1}), "planner.mpc.horizon", "greater than or equal to 2"),
    (lambda d: d["planner"].update(mpc={"horizn": 20}), "planner.mpc.horizn", "unknown key"),
    (lambda d: d["planner"].update(paper={"gain": 1}), "planner.paper", "takes no parameters"),
    (lambda d: d["planner"].update(alpah=0.5), "planner.alpah", "unknown key"),
    (lambda d: d["filter"].update(qp={"kappa": 0.2}), "filter.qp", "takes no parameters"),
], ids=["planner_kind", "filter_kind", "mpc_param", "mpc_unknown", "paper_has_none", "typo", "qp_has_none"])
def test_kind_and_own_parameters_errors_name_the_field(mod, field, words):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(_edit(mod), "six.yaml")
    assert exc.value.field == field and words in exc.value.message, str(exc.value)
    assert str(exc.value).startswith(f"six.yaml: {field}: ")


def test_own_parameters_round_trip_and_default():
    from planners.mpc import MPCParams, MPCPlanner

    assert MPCPlanner.Params is MPCParams
    sc = scenario_from_dict(_edit(lambda d: d["planner"].update(kind="mpc", mpc={"horizon": 20})))
    assert sc.planner.params().horizon == 20 and sc.planner.params("paper") is None
    dumped = sc.model_dump(by_alias=True, mode="json")
    assert dumped["planner"]["mpc"]["horizon"] == 20
    assert scenario_from_dict(dumped).model_dump(by_alias=True, mode="json") == dumped
    plain = load_scenario(SIX).with_overrides(planner={"kind": "mpc"})
    assert plain.planner.params() == MPCParams()


def test_naming_a_planner_or_filter_imports_no_heavy_module():
    code = (
        "import sys\n"
        "from safeform.world.scenario import read_yaml, scenario_from_dict\n"
        f"d = read_yaml({SIX!r})\n"
        "d['planner'].update(kind='mpc', mpc={'horizon': 20}); d['filter']['kind'] = 'clamp'\n"
        "scenario_from_dict(d)\n"
        "print(sorted(m for m in ('numba', 'osqp', 'casadi', 'cvxpy', 'matplotlib', 'planners.paper',"
        " 'safeform.filter.qp') if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_pyproject_declares_the_registries_builtins():
    import tomllib

    eps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    assert eps["safeform.planners"] == PLANNERS.builtins
    assert eps["safeform.filters"] == FILTERS.builtins


def test_cli_choices_come_from_the_registries(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["plan", SIX, "--planner", "rrt"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'rrt'" in err and "'mpc', 'paper'" in err
    with pytest.raises(SystemExit):
        main(["plan", SIX, "--filter", "cbf"])
    assert "'clamp', 'none', 'qp'" in capsys.readouterr().err


# ---- exit codes: 1 for a diverged run, 3 for an internal error -------------------------------


def _diverging(tmp_path: Path) -> Path:
    """head_on_swap without a filter and with gamma = 1e9: the state passes 1e100 within ~20 ms."""
    data = yaml.safe_load(Path(SWAP).read_text())
    data["planner"]["gamma"] = 1e9  # the largest gain validate accepts: explicit Euler multiplies errors by ~1e6 a step
    data["planner"]["check_delay_bound"] = False  # (26)'s delay bound at this gain is 6e-10 s: diverging is the point
    data["filter"]["kind"] = "none"
    data["simulation"]["t_max"] = 0.2
    path = tmp_path / "diverging.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_diverged_run_is_a_violation_exit_1_not_bad_input(tmp_path, capsys):
    scen = _diverging(tmp_path)
    out = tmp_path / "run"
    assert main(["plan", str(scen), "--out", str(out), "--quiet"]) == 1
    assert "Traceback" not in capsys.readouterr().err
    audit = json.loads((out / "audit.json").read_text())
    assert not audit["passed"] and "finite_state" in audit["hard_violations"]
    finite = next(c for c in audit["constraints"] if c["name"] == "finite_state")
    assert 0 < finite["first_violation_time"] < 0.2
    assert (out / "flight_3d.png").is_file() and (out / "playback.html").is_file()  # of the finite rows
    # the folder alone gives the same verdict
    assert main(["audit", str(out)]) == 1
    r = safeform.plan(scen)
    assert r.diverged_at == finite["first_violation_time"] and not r.audit.passed
    assert r.finite_trajectory.T < r.trajectory.T


def test_an_internal_error_exits_3_with_one_line_and_the_traceback_in_a_log(tmp_path, capsys, monkeypatch):
    import safeform.sim.loop

    def boom(*args, **kwargs):
        raise RuntimeError("the loop broke\nsecond line")

    state = tmp_path / "state"
    monkeypatch.setenv("XDG_STATE_HOME", str(state))
    monkeypatch.setattr(safeform.sim.loop, "simulate", boom)
    out = tmp_path / "runs" / "six"
    assert main(["plan", SIX, "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    m = re.fullmatch(r"safeform: internal error: RuntimeError: the loop broke; traceback saved to (.+)", err[0])
    assert m, err[0]
    log = Path(m.group(1))
    assert log.parent == state / "safeform" and log.is_file()
    text = log.read_text()
    assert "Traceback" in text and "in boom" in text and "RuntimeError: the loop broke" in text
    assert f"plan {SIX}" in text
    assert not out.exists() and not list(out.parent.glob(".six.*")), "a run folder or its staging was left"


def test_the_traceback_goes_to_the_temp_dir_when_the_state_dir_is_unwritable(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_STATE_HOME", str(blocker))  # a folder below a file cannot be made
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    import safeform.cli

    monkeypatch.setitem(safeform.cli.COMMANDS, "validate", lambda args: 1 / 0)
    assert main(["validate", SIX]) == 3
    line = capsys.readouterr().err.strip()
    assert "ZeroDivisionError: division by zero; traceback saved to " in line
    assert Path(line.rsplit(" ", 1)[1]).parent.parent == tmp_path / "tmp"
