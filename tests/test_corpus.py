"""Issue 12's corpus: malformed scenarios, damaged run folders and a mutation fuzzer.

* ``tests/corpus/scenarios/`` (written by ``tests/corpus/make_corpus.py``, committed): every
  file exits 2 from ``validate`` and from ``plan`` with one line naming the file and the
  field of ``tests/corpus/manifest.yaml``; no traceback, nothing written.
* damaged run folders (the manifest's ``runs``), each applied to a copy of one real short
  run: ``audit`` exits 2 (cannot be judged; one line naming the file, the folder left as it
  was) or 1 (judged, a limit broken).
* a derandomised mutation fuzzer over the shipped scenarios: each mutant is refused with
  one clean line, or accepted, and then a short flight, its summary, bounds and audit do
  not raise (validate catches what plan would die on).

Everything runs in-process (``safeform.cli.main``); no wall-time assertions.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
import pickle
import random
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from safeform.cli import main

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "tests" / "corpus"
MANIFEST = yaml.safe_load((CORPUS / "manifest.yaml").read_text(encoding="utf-8"))
SCENARIO_CASES = MANIFEST["scenarios"]
RUN_CASES = MANIFEST["runs"]


def _load_maker():
    spec = importlib.util.spec_from_file_location("make_corpus", CORPUS / "make_corpus.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _clean_failure(rc, captured, path: Path, needles) -> None:
    err = captured.err
    assert rc == 2, f"exit {rc}: {err!r}"
    assert "Traceback" not in err and "Traceback" not in captured.out
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("safeform: error: "), lines
    assert str(path) in err, f"the file is not named: {err!r}"
    for needle in needles:
        assert needle in err, f"{needle!r} missing from {err!r}"
    assert len(err) < 1000, "the message carries the input"


# ---- the committed scenario corpus -------------------------------------------------------------


def test_corpus_is_committed_as_make_corpus_writes_it():
    files = _load_maker().build()
    on_disk = {p.name: p.read_text(encoding="utf-8") for p in (CORPUS / "scenarios").glob("*.yaml")}
    on_disk["manifest.yaml"] = (CORPUS / "manifest.yaml").read_text(encoding="utf-8")
    assert on_disk == files, "rerun python tests/corpus/make_corpus.py and commit"
    assert len(SCENARIO_CASES) >= 100 and len(RUN_CASES) >= 40


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=[c["file"] for c in SCENARIO_CASES])
def test_malformed_scenario_is_refused_by_validate_and_plan(tmp_path, capsys, case):
    path = CORPUS / "scenarios" / case["file"]
    needles = [case["field"], *case["needles"]] if case["field"] else case["needles"]
    rc = main(["validate", str(path)])
    _clean_failure(rc, capsys.readouterr(), path, needles)
    out = tmp_path / "out"
    rc = main(["plan", str(path), "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    _clean_failure(rc, captured, path, needles)
    assert captured.out == ""
    assert list(tmp_path.iterdir()) == [], "plan wrote something"


def test_file_over_the_size_cap_is_refused_unread(tmp_path, capsys):
    from safeform.world.scenario import MAX_FILE_BYTES

    path = tmp_path / "huge.yaml"
    with open(path, "wb") as fh:
        fh.seek(MAX_FILE_BYTES)
        fh.write(b"\n")
    rc = main(["validate", str(path)])
    _clean_failure(rc, capsys.readouterr(), path, ["MiB"])


def test_file_just_under_the_cap_parses_with_the_c_parser(tmp_path):
    """A scenario of ~4 MiB (60,000+ obstacles) is read; the reader is built on libyaml's
    events (3 s here where CSafeLoader's construction took 8x longer), keeping the
    duplicate-key check."""
    import yaml as _yaml

    from safeform.world.scenario import MAX_FILE_BYTES, _CLoader, read_yaml

    assert _CLoader is _yaml.CSafeLoader
    head = (ROOT / "scenarios" / "eleven_spheres.yaml").read_text(encoding="utf-8")
    line = "  - {type: sphere, center: [%d.5, %d.25, 50.0], radius: 0.1}\n"
    room = MAX_FILE_BYTES - len(head) - 200
    body = "".join(line % (100 + i % 1000, i // 1000) for i in range(room // len(line % (1000, 99))))
    path = tmp_path / "big.yaml"
    path.write_text(head.replace("obstacles:\n", "obstacles:\n" + body, 1), encoding="utf-8")
    assert MAX_FILE_BYTES * 0.9 < path.stat().st_size <= MAX_FILE_BYTES
    data = read_yaml(path)
    assert len(data["obstacles"]) > 11 + 50_000
    assert data["obstacles"][0]["radius"] == 0.1 and data["obstacles"][-1]["radius"] == 0.25
    path.write_text(head + "\nobstacles: []\n" + body[:1000], encoding="utf-8")
    with pytest.raises(Exception, match="twice"):
        read_yaml(path)


def test_mesh_symlink_out_of_the_folder_is_refused_unless_allowed(tmp_path, capsys):
    src = (ROOT / "scenarios" / "mesh_obstacle.yaml").read_text(encoding="utf-8")
    secret = tmp_path / "outside" / "secret.stl"
    secret.parent.mkdir()
    shutil.copyfile(ROOT / "scenarios" / "meshes" / "torus.stl", secret)
    world = tmp_path / "world"
    (world / "meshes").mkdir(parents=True)
    (world / "meshes" / "torus.stl").symlink_to(secret)  # looks local, is not
    path = world / "scenario.yaml"
    path.write_text(src, encoding="utf-8")
    rc = main(["validate", str(path)])
    _clean_failure(rc, capsys.readouterr(), path, ["obstacles[0].file", "outside", "--allow-outside-meshes"])
    assert main(["validate", str(path), "--allow-outside-meshes"]) == 0
    capsys.readouterr()


def test_run_folder_scenario_names_meshes_relative_to_the_folder(tmp_path, capsys):
    """The run's scenario.yaml holds no absolute path: its meshes are copied into it."""
    src = (ROOT / "scenarios" / "mesh_obstacle.yaml").read_text(encoding="utf-8")
    path = tmp_path / "mesh.yaml"
    (tmp_path / "meshes").mkdir()
    shutil.copyfile(ROOT / "scenarios" / "meshes" / "torus.stl", tmp_path / "meshes" / "torus.stl")
    import re

    path.write_text(re.sub(r"t_max: [0-9.]+", "t_max: 0.02", src, count=1), encoding="utf-8")
    out = tmp_path / "run"
    assert main(["plan", str(path), "--out", str(out), "--quiet", "--no-artifacts"]) in (0, 1)
    capsys.readouterr()
    text = (out / "scenario.yaml").read_text(encoding="utf-8")
    body = "\n".join(ln for ln in text.splitlines() if not ln.startswith("#"))
    assert str(tmp_path) not in body and "file: meshes/0_torus.stl" in body
    assert (out / "meshes" / "0_torus.stl").read_bytes() == (tmp_path / "meshes" / "torus.stl").read_bytes()
    assert main(["audit", str(out)]) in (0, 1)


# ---- damaged run folders ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """eleven_spheres flown for 0.05 s: a real run folder (no figures)."""
    d = tmp_path_factory.mktemp("base")
    src = (ROOT / "scenarios" / "eleven_spheres.yaml").read_text(encoding="utf-8")
    path = d / "short.yaml"
    path.write_text(src.replace("  t_max: 25 ", "  t_max: 0.05 "), encoding="utf-8")
    assert main(["plan", str(path), "--out", str(d / "run"), "--quiet", "--no-artifacts"]) == 0
    return d / "run"


def _arrays(run: Path) -> dict:
    with np.load(run / "trajectory.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _save(run: Path, arrays: dict) -> None:
    with open(run / "trajectory.npz", "wb") as fh:
        np.savez(fh, **arrays)


def _edit(fn):
    def damage(run: Path) -> None:
        a = _arrays(run)
        fn(a)
        _save(run, a)

    return damage


def _scenario_edit(fn):
    def damage(run: Path) -> None:
        text = (run / "scenario.yaml").read_text(encoding="utf-8")
        (run / "scenario.yaml").write_text(fn(text), encoding="utf-8")

    return damage


def _drop(name):
    return _edit(lambda a: a.pop(name))


def _set(name, value):
    def fn(a):
        a[name] = value(a) if callable(value) else value

    return _edit(fn)


def _rm(name):
    def damage(run: Path) -> None:
        (run / name).unlink()

    return damage


def _flip(run: Path) -> None:
    data = bytearray((run / "trajectory.npz").read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    (run / "trajectory.npz").write_bytes(bytes(data))


def _zip_of_text(run: Path) -> None:
    with zipfile.ZipFile(run / "trajectory.npz", "w") as z:
        z.writestr("readme.txt", "hello")


def _object_array(run: Path) -> None:
    a = _arrays(run)
    a["p"] = np.array([{"evil": 1}], dtype=object)
    with open(run / "trajectory.npz", "wb") as fh:
        np.savez(fh, **a)


def _teleport(a):
    a["p"] = a["p"].copy()
    a["p"][20:, 0, 0] += 1.0


def _speeding(a):
    a["v"] = a["v"].copy()
    a["v"][30, 1, 2] = 10.0


def _into_obstacle(a):
    a["p"] = a["p"].copy()
    a["p"][25:, 0] = [6.0, 8.0, 3.0]  # obstacles[0]'s centre


def _collide(a):
    a["p"] = a["p"].copy()
    a["p"][25:, 1] = a["p"][25:, 0]


def _mesh_outside(text: str) -> str:
    return text.replace("obstacles:\n", "obstacles:\n- {type: mesh, file: /etc/hosts.stl, position: [50, 50, 50]}\n", 1)


DAMAGES = {
    "no_folder": lambda run: shutil.rmtree(run),
    "folder_is_file": lambda run: (shutil.rmtree(run), run.write_text("x")),
    "no_trajectory": _rm("trajectory.npz"),
    "no_scenario": _rm("scenario.yaml"),
    "trajectory_is_folder": lambda run: (_rm("trajectory.npz")(run), (run / "trajectory.npz").mkdir()),
    "trajectory_empty_file": lambda run: (run / "trajectory.npz").write_bytes(b""),
    "trajectory_random_bytes": lambda run: (run / "trajectory.npz").write_bytes(random.Random(7).randbytes(4096)),
    "trajectory_pickle": lambda run: (run / "trajectory.npz").write_bytes(pickle.dumps({"p": [1, 2, 3]})),
    "trajectory_truncated": lambda run: (run / "trajectory.npz").write_bytes((run / "trajectory.npz").read_bytes()[:300]),
    "trajectory_flipped_bytes": _flip,
    "trajectory_zip_of_text": _zip_of_text,
    "trajectory_object_array": _object_array,
    "missing_p": _drop("p"),
    "missing_names": _drop("names"),
    "p_wrong_ndim": _set("p", lambda a: a["p"][:, :, 0]),
    "p_two_columns": _set("p", lambda a: a["p"][:, :, :2]),
    "v_shorter": _set("v", lambda a: a["v"][:-1]),
    "t_shorter": _set("t", lambda a: a["t"][:-1]),
    "slack_wrong_shape": _set("slack", lambda a: a["slack"][:, None]),
    "empty_record": _edit(lambda a: a.update({k: a[k][:0] for k in ("t", "p", "v", "v_nom", "filter_status", "slack",
                                                                     "active_rows", "intervention", "solver_iterations",
                                                                     "solve_time", "target")})),
    "p_nan": _set("p", lambda a: np.where(np.arange(a["p"].size).reshape(a["p"].shape) == 40, np.nan, a["p"])),
    "v_inf": _set("v", lambda a: np.where(np.arange(a["v"].size).reshape(a["v"].shape) == 40, np.inf, a["v"])),
    "t_nan": _set("t", lambda a: np.where(np.arange(len(a["t"])) == 5, np.nan, a["t"])),
    "dt_zero": _set("dt", np.asarray(0.0)),
    "dt_array": _set("dt", np.asarray([0.001, 0.001])),
    "record_every_zero": _set("record_every", np.asarray(0)),
    "leader_out_of_range": _set("leader", np.asarray(7)),
    "leader_negative": _set("leader", np.asarray(-1)),
    "leader_other_agent": _set("leader", np.asarray(0)),
    "offsets_wrong_shape": _set("offsets", lambda a: a["offsets"][:2]),
    "offsets_changed": _set("offsets", lambda a: a["offsets"] + 1.0),
    "names_changed": _set("names", lambda a: np.asarray(["A", "B", "C", "D"], dtype="U32")),
    "agents_dropped": _edit(lambda a: a.update({k: a[k][:, :3] for k in ("p", "v", "v_nom")},
                                               names=a["names"][:3], offsets=a["offsets"][:3])),
    "p_string_dtype": _set("p", lambda a: a["p"].astype("U8")),
    "scenario_not_yaml": _scenario_edit(lambda t: "name: [unclosed\n"),
    "scenario_invalid": _scenario_edit(lambda t: t.replace("goal:", "goal_:", 1)),
    "scenario_alias_bomb": _scenario_edit(lambda t: _load_maker().alias_bomb()),
    "scenario_mesh_outside": _scenario_edit(_mesh_outside),
    "teleport": _edit(_teleport),
    "speeding": _edit(_speeding),
    "through_obstacle": _edit(_into_obstacle),
    "pair_collision": _edit(_collide),
}


def _snapshot(path: Path) -> dict:
    if not path.exists():
        return {}
    if path.is_file():
        return {".": path.read_bytes()}
    return {str(p.relative_to(path)): (p.read_bytes() if p.is_file() else None) for p in sorted(path.rglob("*"))}


def test_every_damage_has_a_function():
    assert sorted(DAMAGES) == sorted(c["damage"] for c in RUN_CASES)


@pytest.mark.parametrize("case", RUN_CASES, ids=[c["damage"] for c in RUN_CASES])
def test_damaged_run_folder(base_run, tmp_path, capsys, case):
    run = tmp_path / "run"
    shutil.copytree(base_run, run)
    for leftover in ("audit.json", "audit.md"):
        (run / leftover).unlink()
    DAMAGES[case["damage"]](run)
    before = _snapshot(run)
    rc = main(["audit", str(run)])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    assert rc == case["exit"], (rc, captured.err)
    if rc == 2:
        lines = [ln for ln in captured.err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("safeform: error: "), lines
        assert str(run) in captured.err and case["needle"] in captured.err, captured.err
        assert "allow_pickle" not in captured.err and "pickle.load" not in captured.err
        assert captured.out == ""
        assert _snapshot(run) == before, "a refused audit wrote into the folder"
    else:
        assert "audit found" in captured.out or "FAILED" in captured.out
        assert json.loads((run / "audit.json").read_text())["passed"] is False


# ---- the mutation fuzzer ----------------------------------------------------------------------

SHIPPED = sorted((ROOT / "scenarios").glob("*.yaml"))
HOSTILE = [None, True, False, -1, 0, 1, -1e308, 1e308, 1e-300, 2**64, -(2**64), "x", "", [], {}, [1, 2], [[]],
           {"a": 1}, 0.5, -0.5, 1e9, 3.0, [0, 0, 0], [1e308, 0, 0], "1e-3", ".nan"]
N_MUTANTS = 240


def _leaves(node, path=()):
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))


def _mutate(data, rng: random.Random):
    d = copy.deepcopy(data)
    paths = [p for p in _leaves(d) if p]
    path = rng.choice(paths)
    parent = d
    for part in path[:-1]:
        parent = parent[part]
    op = rng.random()
    if op < 0.12 and isinstance(parent, dict):
        del parent[path[-1]]
        return d, f"del {path}"
    if op < 0.2 and isinstance(parent, dict):
        parent[f"{path[-1]}_x"] = 1
        return d, f"extra key beside {path}"
    if op < 0.3:
        old = parent[path[-1]]
        if isinstance(old, (int, float)) and not isinstance(old, bool):
            parent[path[-1]] = old * rng.choice([-1, 0, 1e6, 1e-9, 1e300])
            return d, f"scale {path}"
    value = rng.choice(HOSTILE)
    parent[path[-1]] = copy.deepcopy(value)
    return d, f"{path} = {value!r}"


def _mutants():
    rng = random.Random(20261217)
    bases = [(p, yaml.safe_load(p.read_text(encoding="utf-8"))) for p in SHIPPED]
    for i in range(N_MUTANTS):
        src, data = bases[i % len(bases)]
        yield i, src, *_mutate(data, rng)


def test_mutation_fuzzer_over_the_shipped_scenarios(tmp_path, capsys):
    """Every mutant: exit 2 with one clean line naming the file, or accepted; an accepted
    mutant then flies 20 control steps and is summarised, bounded and audited without
    raising (a crash there would be a value validate should have refused)."""
    from safeform.analysis.audit import audit_trajectory
    from safeform.analysis.bounds import lower_bounds
    from safeform.analysis.metrics import summarize
    from safeform.errors import SafeformError
    from safeform.sim.loop import simulate
    from safeform.world.scenario import load_scenario

    world = tmp_path / "world"
    shutil.copytree(ROOT / "scenarios" / "meshes", world / "meshes")
    refused = accepted = 0
    for i, src, data, what in _mutants():
        path = world / f"m{i:03d}_{src.stem}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
        rc = main(["validate", str(path)])
        captured = capsys.readouterr()
        assert rc in (0, 2), (what, rc, captured.err)
        assert "Traceback" not in captured.err, (what, captured.err)
        if rc == 2:
            refused += 1
            lines = [ln for ln in captured.err.splitlines() if ln.strip()]
            assert len(lines) == 1 and str(path) in lines[0], (what, lines)
            continue
        accepted += 1
        sc = load_scenario(path)
        try:
            sc = sc.with_overrides(simulation={"t_max": min(sc.simulation.t_max, 20 * sc.simulation.dt)})
        except SafeformError:
            continue
        result = simulate(sc)
        summarize(result.trajectory, sc)
        lower_bounds(sc)
        audit_trajectory(result.trajectory, sc)
    assert refused > N_MUTANTS // 3 and accepted > 10, (refused, accepted)
    assert not [p for p in tmp_path.rglob("*") if p.suffix not in (".yaml", ".stl", "") and p.is_file()]


def test_old_run_folder_with_an_absolute_mesh_path_needs_the_flag(base_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(base_run, run)
    mesh = ROOT / "scenarios" / "meshes" / "torus.stl"
    text = (run / "scenario.yaml").read_text(encoding="utf-8")
    (run / "scenario.yaml").write_text(text.replace(
        "obstacles:\n", f"obstacles:\n- {{type: mesh, file: {mesh}, position: [50, 50, 50]}}\n", 1), encoding="utf-8")
    assert main(["audit", str(run)]) == 2
    err = capsys.readouterr().err
    assert "outside" in err and "--allow-outside-meshes" in err
    assert main(["audit", str(run), "--allow-outside-meshes"]) == 0
    capsys.readouterr()
