"""``safeform sweep --scheduler`` against a real ``dask scheduler`` and ``dask worker``, each its
own process on loopback, as on a cluster (issue 16, item 3): the runs go over TCP to a worker
this process did not start in-process, and the table says that worker ran them."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safeform.cli import main

pytest.importorskip("distributed")
pytestmark = pytest.mark.slow  # two interpreters start: ~12 s

ROOT = Path(__file__).resolve().parent.parent
HEAD_ON = ROOT / "scenarios" / "head_on_swap.yaml"

SWEEP = f"""
name: loopback
description: head_on_swap collides without the filter and keeps 2 R_S with it
base: {HEAD_ON}
grid:
  filter: [qp, none]
t_max: 1.0
"""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _wait_for_worker(address: str, procs: list[subprocess.Popen], timeout: float = 20.0) -> None:
    from distributed import Client

    deadline = time.monotonic() + timeout
    with Client(address, timeout=timeout) as c:
        while not c.scheduler_info()["workers"]:
            for p in procs:
                if p.poll() is not None:
                    raise RuntimeError(f"{p.args[3]} exited with {p.returncode}: {p.stdout.read()}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"no worker joined {address} in {timeout} s")
            time.sleep(0.1)


def test_sweep_through_a_loopback_scheduler_and_worker(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    common = dict(env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    scheduler = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                                  "--port", str(port), "--no-dashboard"], **common)
    procs = [scheduler]
    try:
        # --no-nanny: the worker is this very process, so its pid is the one the table must name
        worker = subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--host", "127.0.0.1",
                                   "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                   "--death-timeout", "20"], **common)
        procs.append(worker)
        _wait_for_worker(address, procs)

        path = tmp_path / "loopback.yaml"
        path.write_text(SWEEP)
        out = tmp_path / "out"
        assert main(["sweep", str(path), "--scheduler", address, "--out", str(out), "--quiet"]) == 0

        with open(out / "results.csv", newline="") as fh:
            rows = {r["filter"]: r for r in csv.DictReader(fh)}
        assert set(rows) == {"qp", "none"}
        assert {r["status"] for r in rows.values()} == {"ok"}
        assert {r["worker"] for r in rows.values()} == {f"{socket.gethostname()}:{worker.pid}"}
        assert worker.pid != os.getpid()
        qp, none = rows["qp"], rows["none"]
        assert qp["audit_passed"] == "True" and float(qp["viol_pair_separation"]) == 0
        assert none["audit_passed"] == "False" and float(none["viol_pair_separation"]) > 0
        assert float(qp["min_pair_distance"]) >= 0.5 > float(none["min_pair_distance"])
        assert (out / "summary.json").stat().st_size > 0
        # the sweep left the cluster it did not start running
        assert scheduler.poll() is None and worker.poll() is None
    finally:
        for p in reversed(procs):
            _stop(p)
    assert all(p.returncode is not None for p in procs)
