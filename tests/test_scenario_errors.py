"""Bad scenario files: ``safeform validate`` / ``safeform plan`` exit 2 with one clear line.

Every case is eleven_spheres.yaml with one defect, made either on its text (YAML-level
defects, and a few one-value edits) or on its parsed dict (dumped back with safe_dump).
The checks: exit code 2, stderr names the file and the field, no traceback, nothing on
stdout, and ``plan`` writes nothing into its --out folder.
"""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Callable

import pytest
import yaml

from safeform.cli import main

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"
SIX = ROOT / "scenarios" / "six_formation.yaml"
TEXT = ELEVEN.read_text(encoding="utf-8")
DATA = yaml.safe_load(TEXT)
A_MAX_LINE = next(i for i, ln in enumerate(TEXT.splitlines(), 1) if ln.startswith("  a_max:"))


def edit_text(old: str, new: str) -> Callable[[], str]:
    """A defect made on the text: ``old`` must occur exactly once."""

    def make() -> str:
        assert TEXT.count(old) == 1, f"{old!r} is not unique in eleven_spheres.yaml"
        return TEXT.replace(old, new)

    return make


def edit_dict(fn: Callable[[dict], None]) -> Callable[[], str]:
    """A defect made on the parsed mapping, dumped back to YAML."""

    def make() -> str:
        d = copy.deepcopy(DATA)
        fn(d)
        return yaml.safe_dump(d, sort_keys=False)

    return make


def _set(path: str, value):
    def fn(d):
        *head, last = path.split(".")
        node = d
        for part in head:
            node = node[int(part)] if part.isdigit() else node[part]
        if last.isdigit():
            node[int(last)] = value
        else:
            node[last] = value

    return fn


def _pop(path: str):
    def fn(d):
        *head, last = path.split(".")
        node = d
        for part in head:
            node = node[int(part)] if part.isdigit() else node[part]
        node.pop(last)

    return fn


def _rename_limits_key(old: str, new: str):
    def fn(d):
        d["limits"][new] = d["limits"].pop(old)

    return fn


def _two_leaders(d):
    d["agents"][0]["role"] = "leader"


def _no_leader(d):
    d["agents"][3]["role"] = "follower"


def _dup_name(d):
    d["agents"][1]["name"] = "F1"


def _add_edge(u, v):
    def fn(d):
        d["topology"]["edges"].append([u, v])

    return fn


# (id, file text maker, substrings that must appear on stderr besides the file name)
CASES: list[tuple[str, Callable[[], str], list[str]]] = [
    ("unknown_top_level_key", edit_dict(_set("colour", "red")), ["colour", "unknown key"]),
    ("unknown_nested_key", edit_dict(_set("limits.range_pair", "all")), ["limits.range_pair", "unknown key"]),
    ("typo_in_limits_key", edit_dict(_rename_limits_key("v_max", "v_maxx")), ["limits.v_max"]),
    ("missing_required_field", edit_dict(_pop("goal")), ["goal", "missing"]),
    ("missing_nested_field", edit_dict(_pop("planner.alpha")), ["planner.alpha", "missing"]),
    ("nan_value", edit_text("v_max: [3, 3, 3]", "v_max: [.nan, 3, 3]"), ["limits.v_max[0]", "finite"]),
    ("infinity", edit_text("k_att: 2", "k_att: .inf"), ["planner.k_att", "finite"]),
    ("negative_v_max", edit_text("v_max: [3, 3, 3]", "v_max: [3, -3, 3]"), ["limits.v_max[1]", "greater than 0"]),
    ("zero_a_max", edit_text("a_max: [1, 1, 1]", "a_max: [1, 1, 0]"), ["limits.a_max[2]", "greater than 0"]),
    ("vector_too_long", edit_text("initial_position: [1, 1, 0.7]", "initial_position: [1, 1, 0.7, 2]"),
     ["agents[1].initial_position"]),
    ("vector_too_short", edit_text("initial_position: [1, 1, 0.7]", "initial_position: [1, 1]"),
     ["agents[1].initial_position"]),
    ("string_for_number", edit_text("gamma: 4", "gamma: fast"), ["planner.gamma", "fast"]),
    ("string_for_vector", edit_dict(_set("limits.v_max", "fast")), ["limits.v_max", "fast"]),
    ("alpha_is_one", edit_text("alpha: 0.5", "alpha: 1.0"), ["planner.alpha", "less than 1"]),
    ("alpha_is_zero", edit_text("alpha: 0.5", "alpha: 0"), ["planner.alpha", "greater than 0"]),
    ("two_leaders", edit_dict(_two_leaders), ["agents", "leader", "found 2"]),
    ("no_leader", edit_dict(_no_leader), ["agents", "leader", "found 0"]),
    ("leader_offset_not_zero", edit_text("offset: [0, 0, 0]", "offset: [0, 0, 1]"), ["agents[3].offset"]),
    ("duplicate_agent_name", edit_dict(_dup_name), ["agents[1].name", "F1", "unique"]),
    ("edge_unknown_agent", edit_dict(_add_edge("F1", "F9")), ["topology.edges[5]", "F9"]),
    ("self_loop", edit_dict(_add_edge("F2", "F2")), ["topology.edges[5]", "self-loop"]),
    ("duplicate_edge", edit_dict(_add_edge("L", "F1")), ["topology.edges[5]", "twice"]),
    ("disconnected", edit_dict(_set("topology.edges", [["F1", "L"], ["F2", "L"]])), ["topology.edges", "F3", "connected"]),
    # protocol (26)'s linear part on the shipped graph: pi/(2 lambda_max(gamma W L)) = 0.0401 s
    ("tau_past_bound", edit_text("tau: 0.01 ", "tau: 0.041 "), ["planner.tau", "pi/(2 lambda_max(gamma W L))", "practical"]),
    # protocol (2) keeps the paper's pi/(2 lambda_n) = 0.3927 s (lambda_n = 4)
    ("tau_past_bound_protocol_2", edit_dict(_set("planner", {**DATA["planner"], "protocol": 2, "tau": 0.4})),
     ["planner.tau", "pi/(2 lambda_n)", "protocol (2)"]),
    ("tau_not_multiple_of_dt", edit_text("tau: 0.01 ", "tau: 0.0105 "), ["planner.tau", "dt"]),
    ("negative_tau", edit_text("tau: 0.01 ", "tau: -0.01 "), ["planner.tau"]),
    ("t_max_below_dt", edit_text("t_max: 25", "t_max: 0.0001"), ["simulation.t_max"]),
    ("agent_inside_obstacle", edit_dict(_set("agents.1.initial_position", [6, 8, 3.1])),
     ["agents[1].initial_position", "obstacles[0]"]),
    # F2's slot 0.3 m from F1's, below 2 R_S = 0.5 m
    ("offsets_too_close", edit_dict(_set("agents.1.offset", [-2, 0.3, 0])), ["agents[1].offset", "2 R_S"]),
    # F1 at (-3.5,0,0) and F3 at (0,-2,0): sqrt(12.25 + 4) = 4.03 m > R_C = 3.5 m
    ("formation_exceeds_R_C", edit_dict(_set("agents.0.offset", [-3.5, 0, 0])), ["agents[2].offset", "R_C"]),
    # F1 (1,2,1) and F2 (1,1.8,1): 0.2 m apart
    ("agents_start_too_close", edit_dict(_set("agents.1.initial_position", [1, 1.8, 1])),
     ["agents[1].initial_position", "2 R_S"]),
    ("R_C_not_above_2_R_S", edit_text("R_C: 3.5", "R_C: 0.5"), ["limits.R_C", "2 R_S"]),
    ("goal_inside_obstacle", edit_dict(_set("goal", [12, 13, 7.2])), ["goal", "obstacles[8]"]),
    ("unsupported_obstacle_type", edit_dict(_set("obstacles.0", {"type": "cone", "center": [6, 8, 3], "size": [1, 1, 1]})),
     ["obstacles[0]", "cone"]),
    ("obstacle_without_type", edit_text("{type: sphere, center: [6, 8, 3],", "{center: [6, 8, 3],"), ["obstacles[0]"]),
    ("negative_obstacle_radius", edit_text("center: [6, 8, 3],   radius: 0.25", "center: [6, 8, 3],   radius: -0.25"),
     ["obstacles[0].radius"]),
    ("unknown_protocol", edit_text("protocol: 26", "protocol: 7"), ["planner.protocol"]),
    ("bad_indentation", edit_text("  a_max: [1, 1, 1]", "   a_max: [1, 1, 1]"), ["not valid YAML", f"line {A_MAX_LINE}"]),
    ("unclosed_flow_mapping", lambda: "name: x\nagents:\n  - {name: a\n", ["not valid YAML", "line"]),
    ("list_not_mapping", lambda: "- name: eleven_spheres\n- agents: []\n", ["mapping"]),
    ("scalar_not_mapping", lambda: "just a string\n", ["mapping"]),
    ("duplicate_key", lambda: TEXT + "\ngoal: [1, 2, 3]\n", ["goal", "twice", "line"]),
    ("empty_file", lambda: "", []),
]

IDS = [c[0] for c in CASES]
assert len(set(IDS)) == len(IDS)


def _write(tmp_path: Path, case_id: str, text: str) -> Path:
    path = tmp_path / f"{case_id}.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _assert_clean_failure(rc, captured, path, needles):
    err = captured.err
    assert rc == 2, f"exit code {rc}, stderr: {err}"
    assert "Traceback" not in err and "Traceback" not in captured.out
    assert str(path) in err, f"the file is not named: {err!r}"
    for needle in needles:
        assert needle in err, f"{needle!r} missing from {err!r}"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines}"
    assert lines[0].startswith("safeform: error: ")
    assert captured.out == ""


@pytest.mark.parametrize("case_id, make, needles", CASES, ids=IDS)
def test_validate_rejects(tmp_path, capsys, case_id, make, needles):
    path = _write(tmp_path, case_id, make())
    rc = main(["validate", str(path)])
    _assert_clean_failure(rc, capsys.readouterr(), path, needles)


def test_there_are_enough_distinct_bad_files():
    texts = {make() for _, make, _ in CASES}
    assert len(texts) == len(CASES) >= 18
    assert TEXT not in texts


def test_missing_file(tmp_path, capsys):
    path = tmp_path / "no_such_scenario.yaml"
    rc = main(["validate", str(path)])
    _assert_clean_failure(rc, capsys.readouterr(), path, ["file not found"])


def test_directory_instead_of_file(tmp_path, capsys):
    rc = main(["validate", str(tmp_path)])
    _assert_clean_failure(rc, capsys.readouterr(), tmp_path, ["cannot read"])


def test_binary_file(tmp_path, capsys):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xff\xfe\x00garbage")
    rc = main(["validate", str(path)])
    _assert_clean_failure(rc, capsys.readouterr(), path, ["cannot read"])


PLAN_CASES = ["nan_value", "tau_past_bound", "unsupported_obstacle_type", "agent_inside_obstacle",
              "bad_indentation", "empty_file"]


@pytest.mark.parametrize("case_id", PLAN_CASES)
def test_plan_rejects_and_writes_nothing(tmp_path, capsys, case_id):
    make, needles = next((m, n) for c, m, n in CASES if c == case_id)
    path = _write(tmp_path, case_id, make())
    out = tmp_path / "out"
    rc = main(["plan", str(path), "--out", str(out), "--quiet"])
    _assert_clean_failure(rc, capsys.readouterr(), path, needles)
    assert not out.exists() or not any(out.iterdir()), f"plan wrote {list(out.iterdir())}"


def test_plan_missing_file_writes_nothing(tmp_path, capsys):
    path = tmp_path / "nothing_here.yaml"
    out = tmp_path / "out"
    rc = main(["plan", str(path), "--out", str(out)])
    _assert_clean_failure(rc, capsys.readouterr(), path, ["file not found"])
    assert not out.exists()


def test_console_entry_in_subprocess(tmp_path):
    bad = _write(tmp_path, "nan_value", edit_text("v_max: [3, 3, 3]", "v_max: [.nan, 3, 3]")())
    proc = subprocess.run([sys.executable, "-m", "safeform", "validate", str(bad)],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert str(bad) in proc.stderr and "limits.v_max[0]" in proc.stderr
    assert proc.stdout == ""


@pytest.mark.parametrize("path", [ELEVEN, SIX], ids=["eleven_spheres", "six_formation"])
def test_shipped_scenarios_validate(capsys, path):
    rc = main(["validate", str(path)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert captured.err == ""
    assert f"{path}: ok" in captured.out


# ---- messages that name the wrong thing (reported, not fixed here) --------------------------


def test_typo_names_the_misspelt_key(tmp_path, capsys):
    path = _write(tmp_path, "typo", edit_dict(_rename_limits_key("v_max", "v_maxx"))())
    rc = main(["validate", str(path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "v_maxx" in err


def test_duplicate_name_message_is_short_and_precise(tmp_path, capsys):
    path = _write(tmp_path, "dup", edit_dict(_dup_name)())
    rc = main(["validate", str(path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "agents[1].name" in err
    assert "initial_position" not in err and len(err) < 300
