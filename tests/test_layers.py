"""The house rules: imports run one way, heavy dependencies stay in their rooms, no cycles.

The contracts are written down in pyproject.toml (``[tool.importlinter]``) and run here with
``lint-imports``; a copy of the packages with one upward import shows that they bite.
``safeform validate`` and ``safeform --help`` are checked to import none of the heavy
modules, and the cvxpy reference to carry its own constants, equal to the filter's.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "eleven_spheres.yaml"
#: Modules that ``validate`` and ``--help`` must not import (top-level names).
HEAVY = ("numba", "osqp", "casadi", "cvxpy", "meshcat", "matplotlib", "dask", "distributed", "rotorpy", "cflib", "mcap",
         "clarabel")


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    """Run import-linter on the packages and the pyproject.toml found in ``cwd``."""
    exe = Path(sys.executable).with_name("lint-imports")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c",
                                           "import sys; from importlinter.cli import lint_imports_command; "
                                           "sys.exit(lint_imports_command())"]
    env = {**os.environ, "COLUMNS": "400"}  # one contract per line in the report
    return subprocess.run([*cmd, "--no-cache", "--config", str(cwd / "pyproject.toml")], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_import_contracts_are_kept():
    res = _lint(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout
    # every contract of pyproject.toml was run: the layers, the world's order, nine rooms (rotorpy; cflib, mcap:
    # flight; daqp: the distributed filter)
    assert "11 kept" in res.stdout, res.stdout


@pytest.fixture(scope="module")
def broken_copy(tmp_path_factory):
    """A copy of the packages and pyproject.toml in which each test may break one rule."""
    root = tmp_path_factory.mktemp("house")
    for pkg in ("safeform", "planners"):
        shutil.copytree(ROOT / pkg, root / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    shutil.copy(ROOT / "pyproject.toml", root / "pyproject.toml")
    return root


@pytest.mark.parametrize("module, line, contract", [
    # a function-level import counts: the world must not reach up into the simulation
    ("safeform/world/scenario.py", "def _upward():\n    from safeform.sim.loop import simulate\n", "layers:"),
    # nor the analysis into the presentation
    ("safeform/analysis/metrics.py", "def _upward():\n    from safeform.present import figures\n", "layers:"),
    # a heavy dependency outside its room
    ("safeform/analysis/metrics.py", "def _plot():\n    import matplotlib\n", "matplotlib only in present"),
    ("safeform/sim/loop.py", "import numba\n", "numba only in the compiled kernels"),
])
def test_a_broken_rule_fails_the_lint(broken_copy, module, line, contract):
    path = broken_copy / module
    original = path.read_text(encoding="utf-8")
    path.write_text(original + "\n\n" + line, encoding="utf-8")
    try:
        res = _lint(broken_copy)
    finally:
        path.write_text(original, encoding="utf-8")
    assert res.returncode != 0, res.stdout
    broken = [ln for ln in res.stdout.splitlines() if " BROKEN" in ln]
    assert len(broken) == 1 and contract in broken[0], res.stdout


def _cycles(graph, modules: set[str]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for start in sorted(modules):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.find_modules_directly_imported_by(start) & modules)))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child) & modules))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        comp.append(m)
                        if m == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_no_import_cycle():
    """No two modules import each other, directly or around a loop (function-level
    imports included; imports under TYPE_CHECKING never run and are left out)."""
    import grimp

    graph = grimp.build_graph("safeform", "planners", exclude_type_checking_imports=True, cache_dir=None)
    modules = {m for m in graph.modules if m.split(".")[0] in ("safeform", "planners")}
    assert len(modules) > 40
    assert _cycles(graph, modules) == []


def test_the_cycle_finder_finds_a_cycle():
    class Graph:
        edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}

        def find_modules_directly_imported_by(self, m):
            return self.edges.get(m, set())

    assert _cycles(Graph(), {"a", "b", "c", "d"}) == [["a", "b", "c"]]


_PROBE = """
import json, runpy, sys
sys.argv = ["safeform", *sys.argv[1:]]
code = 0
try:
    runpy.run_module("safeform", run_name="__main__")
except SystemExit as exc:
    code = exc.code
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(%r))
print(json.dumps({"code": code, "heavy": heavy}))
""" % (HEAVY,)


@pytest.mark.parametrize("argv", [["validate", str(SCENARIO)], ["--help"], ["validate", "--help"]])
def test_validate_and_help_stay_light(argv):
    res = subprocess.run([sys.executable, "-c", _PROBE, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["code"] in (0, None), res.stderr
    assert out["heavy"] == [], f"safeform {' '.join(argv)} imported {out['heavy']}"


def test_the_light_check_sees_a_heavy_import():
    res = subprocess.run([sys.executable, "-c", _PROBE.replace("code = 0", "import osqp\ncode = 0"), "--help"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert json.loads(res.stdout.strip().splitlines()[-1])["heavy"] == ["osqp"]


def test_reference_is_independent_of_the_filter():
    """The cvxpy reference imports neither the filter's QP module nor its kernels (numba);
    cvxpy itself loads OSQP as one of its solvers."""
    code = ("import sys, safeform.filter.reference; "
            "print(sorted(m for m in ('safeform.filter.qp', 'safeform.filter.qp.kernels', 'numba') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_reference_constants_agree_with_the_filter():
    """The reference writes the formulation's constants down itself; they must not drift."""
    from safeform.filter import reference
    from safeform.filter.qp import filter as qp

    for name in ("Z_CAP", "MARGIN_Z", "COST_SCALE", "SLACK_QUAD"):
        assert getattr(reference, name) == getattr(qp, name), name
