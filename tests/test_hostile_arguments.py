"""Issue 12: arguments and inputs that hung, crashed or misled (besides the corpus).

generate --density 1e6 (hung), generate -o DIR (named a temp file), play --port 99999
(bound another port), the record's memory estimate, the YAML limits, the sweep's Ctrl-C
(a traceback per dask worker) and --retry-errors.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest

from safeform.cli import main
from safeform.errors import ScenarioError
from safeform.world.scenario import load_scenario, read_yaml

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"


def _one_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("safeform: error: "), lines
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.parametrize("kind", ["forest", "spheres", "urban"])
def test_generate_huge_density_is_refused_at_once(tmp_path, capsys, kind):
    out = tmp_path / "w.yaml"
    assert main(["generate", kind, "--seed", "1", "-o", str(out), "--density", "1e6"]) == 2
    _one_line(capsys.readouterr().err, "density")
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("flag, value", [("--agents", "100000"), ("--length", "1e9"), ("--spacing", "1e300")])
def test_generate_other_unbounded_arguments(tmp_path, capsys, flag, value):
    assert main(["generate", "forest", "--seed", "1", "-o", str(tmp_path / "w.yaml"), flag, value]) == 2
    _one_line(capsys.readouterr().err, flag.lstrip("-"))
    assert list(tmp_path.iterdir()) == []


def test_generate_into_a_folder_names_the_folder_not_a_temp_file(tmp_path, capsys):
    target = tmp_path / "worlds"
    target.mkdir()
    assert main(["generate", "spheres", "--seed", "1", "-o", str(target)]) == 2
    err = capsys.readouterr().err
    _one_line(err, str(target), "folder")
    assert ".tmp" not in err
    assert list(target.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["worlds"]


def test_atomic_write_onto_a_folder_names_the_target(tmp_path):
    from safeform.sim.trajectory import atomic_write_text

    (tmp_path / "x").mkdir()
    with pytest.raises(OSError) as info:
        atomic_write_text(tmp_path / "x", "text")
    assert info.value.filename == str(tmp_path / "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]


@pytest.mark.parametrize("port", ["99999", "0", "-1", "http"])
def test_play_port_out_of_range_is_usage_error(tmp_path, capsys, port):
    with pytest.raises(SystemExit) as info:
        main(["play", str(tmp_path), "--port", port])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--port" in err and "1-65535" in err and "Traceback" not in err


def test_play_refuses_a_taken_port_instead_of_moving_on(monkeypatch):
    from safeform.present import playback

    class FakeApp:
        bound_port = 7001

    class FakeBridge:
        def __init__(self, zmq_url, host, port):
            self.app = FakeApp()
            self.ioloop = None

    monkeypatch.setattr(playback, "_make_bridge_class", lambda: FakeBridge)
    with pytest.raises(OSError, match="port 7000 is taken"):
        playback.start_viewer(port=7000)


# ---- the record's memory ----------------------------------------------------------------------


def test_record_memory_is_refused_with_a_record_every_hint():
    from safeform.world.validate import check_record_memory, record_bytes

    sc = load_scenario(ELEVEN)
    need = record_bytes(sc)
    assert need == 25_001 * (72 * 4 + 65) + 11 * 24 * 4  # 25 s at 1 ms preallocated, 4 agents; tau = 10 dt
    check_record_memory(sc, available=2 * need)
    with pytest.raises(ScenarioError, match="record_every to 3 or more") as info:
        check_record_memory(sc, available=need / 1.5)
    assert info.value.field == "simulation.t_max"


def test_a_run_already_flown_is_audited_whatever_the_memory(tmp_path, monkeypatch):
    from safeform.world import validate

    monkeypatch.setattr(validate, "available_memory", lambda: 1.0)
    with pytest.raises(ScenarioError, match="GiB"):
        load_scenario(ELEVEN)
    assert load_scenario(ELEVEN, resources=False).name == "eleven_spheres"


# ---- YAML limits (beyond the corpus) -----------------------------------------------------------


def test_alias_expansion_is_counted_before_anything_is_built(tmp_path):
    path = tmp_path / "a.yaml"
    path.write_text("a: &a [1, 2, 3]\nb: [*a, *a]\n")
    assert read_yaml(path) == {"a": [1, 2, 3], "b": [[1, 2, 3], [1, 2, 3]]}
    bomb = ["x0: &x0 [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]"]
    bomb += [f"x{i}: &x{i} [" + ", ".join([f"*x{i - 1}"] * 10) + "]" for i in range(1, 7)]
    path.write_text("\n".join(bomb) + "\n")
    with pytest.raises(ScenarioError) as info:
        read_yaml(path)
    assert "alias" in str(info.value) and "line 5, column" in str(info.value) and len(str(info.value)) < 300


def test_yaml_numbers_and_merges():
    from safeform.world.scenario import _parse_limited

    assert _parse_limited("a: 1e-3\nb: 3\nc: 010\nd: .5\ne: '1e3'\nf: ~\ng: yes\n") == {
        "a": 0.001, "b": 3, "c": 8, "d": 0.5, "e": "1e3", "f": None, "g": True}
    assert _parse_limited("base: &b {x: 1, y: 2}\nc: {<<: *b, y: 3}\n")["c"] == {"x": 1, "y": 3}


def test_dt_true_names_dt(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(ELEVEN.read_text().replace("  dt: 0.001 ", "  dt: true "))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == "simulation.dt"


# ---- the sweep ------------------------------------------------------------------------------------


def test_sweep_workers_start_with_sigint_ignored():
    from safeform.workflows.sweep import _local_cluster

    seen = {}

    class FakeCluster:
        def __init__(self, **kwargs):
            seen["sigint"] = signal.getsignal(signal.SIGINT)
            seen["kwargs"] = kwargs

    before = signal.getsignal(signal.SIGINT)
    _local_cluster(FakeCluster, 3, 40)
    assert seen["sigint"] is signal.SIG_IGN and seen["kwargs"]["n_workers"] == 3
    assert signal.getsignal(signal.SIGINT) is before


def test_sweep_interrupt_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    from safeform.workflows import sweep

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_sweep", interrupted)
    rc = main(["sweep", str(ROOT / "scenarios" / "sweeps" / "smoke.yaml"), "--out", str(tmp_path / "s"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 130
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0] and "resume" in lines[0], lines
    assert "Traceback" not in err


def test_sweep_retry_errors_reruns_only_the_error_rows(tmp_path):
    from safeform.workflows.sweep import _done_rows

    runs = tmp_path / "runs"
    runs.mkdir()
    rows = {"r1": "ok", "r2": "error", "r3": "ok"}
    for rid, status in rows.items():
        (runs / f"{rid}.json").write_text(json.dumps({"run_id": rid, "status": status}))
    assert sorted(_done_rows(runs, set(rows))) == ["r1", "r2", "r3"]
    assert sorted(_done_rows(runs, set(rows), retry_errors=True)) == ["r1", "r3"]


def test_sweep_cli_passes_retry_errors(tmp_path, monkeypatch, capsys):
    from safeform.workflows import sweep

    seen = {}

    def fake(path, out, **kwargs):
        seen.update(kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_sweep", fake)
    main(["sweep", str(ROOT / "scenarios" / "sweeps" / "smoke.yaml"), "--out", str(tmp_path), "--retry-errors"])
    capsys.readouterr()
    assert seen["retry_errors"] is True
