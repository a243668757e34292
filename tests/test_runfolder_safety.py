"""Issue 12, data loss and atomicity: what ``plan --out DIR`` may replace, and how.

* only a folder safeform wrote (the marker) or an empty one is replaced, else exit 2
  unless ``--force``; a file at DIR likewise;
* SIGTERM is handled like Ctrl-C; a killed run's staging folder is cleaned on the next
  start, a live run's (lock held) never;
* a kill between the two renames of the fallback swap is recovered on the next start;
* a full disk (ENOSPC) is one clear line, exit 2, and the previous folder is intact.
"""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from safeform.cli import main
from safeform.errors import OutputError
from safeform.sim import runfolder
from safeform.sim.runfolder import MARKER, RunFolder, check_replaceable, recover_stale

ROOT = Path(__file__).resolve().parents[1]
SWAP = (ROOT / "scenarios" / "head_on_swap.yaml").read_text(encoding="utf-8")


@pytest.fixture()
def short(tmp_path) -> Path:
    """head_on_swap flown for 0.05 s (50 control steps): a real run folder in about a second."""
    path = tmp_path / "short.yaml"
    path.write_text(SWAP.replace("t_max: 6", "t_max: 0.05"), encoding="utf-8")
    return path


def _plan(scenario: Path, out: Path, *extra: str) -> int:
    return main(["plan", str(scenario), "--out", str(out), "--quiet", "--no-artifacts", *extra])


def _one_error_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("safeform: error: "), lines
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)


def test_plan_replaces_its_own_folder_and_marks_it(short, tmp_path, capsys):
    out = tmp_path / "run"
    assert _plan(short, out) == 0
    assert (out / MARKER).is_file() and (out / "trajectory.npz").is_file()
    (out / "note.txt").write_text("mine")  # a file added to a run folder goes with the folder
    assert _plan(short, out) == 0
    assert not (out / "note.txt").exists() and (out / MARKER).is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "short.yaml"]  # no staging, lock or .old left


def test_empty_folder_is_replaced(short, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    assert _plan(short, out) == 0
    assert (out / MARKER).is_file()


@pytest.mark.parametrize("command", ["plan", "compare", "reproduce"])
def test_foreign_folder_is_refused_without_force(short, tmp_path, capsys, command):
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"\xff\xd8 precious")
    argv = {"plan": ["plan", str(short), "--quiet", "--no-artifacts"],
            "compare": ["compare", str(short), "--variants", "paper"],
            "reproduce": ["reproduce", str(short), "--variants", "paper", "--sensitivity-variants", "",
                          "--braking-fractions", ""]}[command]
    assert main(argv + ["--out", str(out)]) == 2
    _one_error_line(capsys.readouterr().err, str(out), "--force", MARKER)
    assert [p.name for p in out.iterdir()] == ["holiday.jpg"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos", "short.yaml"]


def test_foreign_folder_is_replaced_with_force(short, tmp_path):
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"x")
    assert _plan(short, out, "--force") == 0
    assert (out / MARKER).is_file() and not (out / "holiday.jpg").exists()


def test_file_at_dir_is_refused_then_replaced_with_force(short, tmp_path, capsys):
    out = tmp_path / "thesis.tex"
    out.write_text("two years of work")
    assert _plan(short, out) == 2
    _one_error_line(capsys.readouterr().err, str(out), "a file")
    assert out.read_text() == "two years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.yaml", "thesis.tex"]  # not hidden as .NAME.old.*
    assert _plan(short, out, "--force") == 0
    assert out.is_dir() and (out / MARKER).is_file()


def test_symlink_at_dir_is_refused(short, tmp_path, capsys):
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / MARKER).write_text("{}")
    link = tmp_path / "link"
    link.symlink_to(target)
    assert _plan(short, link) == 2
    _one_error_line(capsys.readouterr().err, str(link), "symbolic link")
    assert link.is_symlink()


def test_check_replaceable_cases(tmp_path):
    check_replaceable(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    check_replaceable(tmp_path / "empty")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(OutputError, match="did not write"):
        check_replaceable(tmp_path / "full")
    check_replaceable(tmp_path / "full", force=True)
    (tmp_path / "full" / MARKER).write_text("{}")
    check_replaceable(tmp_path / "full")


def test_committed_report_folders_carry_the_marker():
    for d in ("reports/eleven_spheres", "reports/six_formation", "reports/sweeps/forest"):
        assert (ROOT / d / MARKER).is_file(), d


# ---- staging folders: owners, stale ones, a kill between the renames ---------------------


def _fake_staging(parent: Path, name: str, ident: str, held: bool):
    """A staging folder ``.name.ident`` with its lock; ``held``: an fd holding the flock."""
    stage = parent / f".{name}.{ident}"
    stage.mkdir()
    (stage / "trajectory.npz").write_bytes(b"half")
    lock = parent / f".{name}.{ident}.lock"
    lock.write_text('{"pid": 1}\n')
    if not held:
        return stage, None
    fd = os.open(lock, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return stage, fd


def test_stale_staging_is_cleaned_but_a_live_one_is_not(tmp_path):
    stale, _ = _fake_staging(tmp_path, "run", "dead0001", held=False)
    live, fd = _fake_staging(tmp_path, "run", "live0001", held=True)
    try:
        with RunFolder(tmp_path / "run") as f:
            assert f.path.is_dir()
        assert not stale.exists() and not (tmp_path / ".run.dead0001.lock").exists()
        assert live.is_dir() and (tmp_path / ".run.live0001.lock").exists()
        assert (live / "trajectory.npz").read_bytes() == b"half"
    finally:
        os.close(fd)
    # once its owner is gone, the next run cleans it too
    with RunFolder(tmp_path / "run"):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_kill_between_the_two_renames_is_recovered(tmp_path):
    """The fallback swap (no renameat2): final -> .old, then staging -> final. A kill after the
    first rename leaves no folder at DIR; the next start puts the previous folder back."""
    final = tmp_path / "run"
    final.mkdir()
    (final / MARKER).write_text("{}")
    (final / "audit.md").write_text("the previous run")
    stage, _ = _fake_staging(tmp_path, "run", "kill0001", held=False)
    os.rename(final, tmp_path / ".run.kill0001.old")  # the first rename, then the kill
    assert not final.exists()
    done = recover_stale(final)
    assert any("restored" in d for d in done)
    assert (final / "audit.md").read_text() == "the previous run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_fallback_swap_without_renameat2(short, tmp_path, monkeypatch):
    monkeypatch.setattr(runfolder, "_exchange", lambda a, b: False)
    out = tmp_path / "run"
    assert _plan(short, out) == 0
    assert _plan(short, out) == 0
    assert (out / MARKER).is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "short.yaml"]


def test_exchange_swaps_in_one_step(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("a")
    (b / "x").write_text("b")
    if not runfolder._exchange(a, b):
        pytest.skip("this file system has no renameat2(RENAME_EXCHANGE)")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"


def test_sigterm_keeps_the_previous_folder_and_leaves_no_staging(short, tmp_path):
    out = tmp_path / "run"
    assert _plan(short, out) == 0
    before = (out / "trajectory.npz").read_bytes()
    long = tmp_path / "long.yaml"
    long.write_text(SWAP.replace("t_max: 6", "t_max: 600").replace("stop_at_arrival: true", "stop_at_arrival: false"))
    # a child flies a long run into the same folder; SIGTERM once its staging folder exists.
    # It flies a short run first, so the kernels are compiled (or loaded) before the signal.
    warm = tmp_path / "warm"
    code = ("import sys; from safeform.cli import main; "
            f"main(['plan', {str(short)!r}, '--out', {str(warm)!r}, '--quiet', '--no-artifacts']); "
            f"sys.exit(main(['plan', {str(long)!r}, '--out', {str(out)!r}, '--quiet', '--no-artifacts']))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        for _ in range(1200):  # wait (up to ~120 s on a loaded machine) for the staging folder's lock
            if list(tmp_path.glob(".run.*.lock")):
                break
            if proc.poll() is not None:
                break
            subprocess.run(["sleep", "0.1"])
        assert list(tmp_path.glob(".run.*.lock")), proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (proc.returncode, err)
    assert "Traceback" not in err
    assert (out / "trajectory.npz").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.yaml", "run", "short.yaml", "warm"]


def test_full_disk_in_atomic_write_names_the_target_not_the_temp_file(tmp_path):
    from safeform.sim.trajectory import atomic_write

    def fill(fh):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as info:
        atomic_write(tmp_path / "audit.json", fill)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(tmp_path / "audit.json")
    assert list(tmp_path.iterdir()) == []


def test_full_disk_keeps_the_previous_folder(short, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert _plan(short, out) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "somewhere/.summary.json.x.tmp")

    monkeypatch.setattr(runfolder, "atomic_write_text", full)
    assert _plan(short, out) == 2
    err = capsys.readouterr().err
    _one_error_line(err, str(out), "no space left")
    assert ".tmp" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "short.yaml"]


def test_force_never_replaces_the_working_or_home_directory(tmp_path, monkeypatch):
    work = tmp_path / "project"
    (work / "sub").mkdir(parents=True)
    monkeypatch.chdir(work / "sub")
    for target in (work, work / "sub", Path(".")):
        with pytest.raises(OutputError, match="working directory"):
            check_replaceable(target, force=True)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    with pytest.raises(OutputError, match="home directory"):
        check_replaceable(tmp_path / "home", force=True)


def test_sigkill_leftovers_are_cleaned_by_the_next_run(short, tmp_path):
    """A real SIGKILL mid-run (no handler can run): the staging folder and its lock stay;
    the next run at the same DIR removes them, because the dead owner's flock is gone."""
    out = tmp_path / "run"
    long = tmp_path / "long.yaml"
    long.write_text(SWAP.replace("t_max: 6", "t_max: 600").replace("stop_at_arrival: true", "stop_at_arrival: false"))
    code = ("import sys; from safeform.cli import main; "
            f"sys.exit(main(['plan', {str(long)!r}, '--out', {str(out)!r}, '--quiet', '--no-artifacts']))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        for _ in range(1200):
            if list(tmp_path.glob(".run.*.lock")) or proc.poll() is not None:
                break
            subprocess.run(["sleep", "0.1"])
        assert list(tmp_path.glob(".run.*.lock")), proc.communicate()
    finally:
        proc.kill()
        proc.wait(60)
    left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".run."))
    assert any(n.endswith(".lock") for n in left) and any(not n.endswith(".lock") for n in left), left
    assert _plan(short, out) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.yaml", "run", "short.yaml"]
