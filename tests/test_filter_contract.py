"""The filter contract (safeform/filter.py), checked on every filter kind.

One checker, like the planner contract's: reset once, then steps with read-only inputs;
the output is a FilterStep with a finite (n, 3) float velocity that aliases no input,
a known status, and the same outputs after reset and from a fresh instance. The checker
is then shown to catch filters that break the contract.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from safeform.filter import STATUS_NAMES, FilterStep, NoFilter, SafetyFilter, make_filter
from safeform.world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
KINDS = [("none", "physical"), ("clamp", "physical"), ("clamp", "literal"), ("qp", "physical")]
STEPS = 60


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def _inputs(sc, steps: int, seed: int = 0):
    """A deterministic sequence of (p, v, v_nom) states near the scenario's start."""
    rng = np.random.default_rng(seed)
    p = sc.p0 + rng.normal(0.0, 0.05, sc.p0.shape)
    v = rng.uniform(-1.0, 1.0, (sc.n, 3))
    for _ in range(steps):
        v_nom = v + rng.normal(0.0, 0.5, v.shape)
        yield _ro(p), _ro(v), _ro(v_nom)
        v = np.clip(v_nom, -1.0, 1.0)
        p = p + 1e-3 * v


def run_filter(flt, sc, steps: int = STEPS) -> np.ndarray:
    flt.reset(sc)
    outs = []
    for k, (p, v, v_nom) in enumerate(_inputs(sc, steps)):
        out = flt.step(p, v, v_nom)
        assert isinstance(out, FilterStep), f"step {k}: returned {type(out).__name__}"
        assert isinstance(out.v, np.ndarray) and out.v.shape == (sc.n, 3), f"step {k}: v shape"
        assert np.issubdtype(out.v.dtype, np.floating) and np.all(np.isfinite(out.v)), f"step {k}: v not finite"
        for given in (p, v, v_nom):
            assert not np.shares_memory(out.v, given), f"step {k}: output aliases an input"
        assert out.status in STATUS_NAMES, f"step {k}: unknown status {out.status}"
        assert out.slack >= 0 and out.iterations >= 0 and out.solve_time >= 0 and out.active >= 0
        outs.append(out.v.copy())
    return np.array(outs)


def check_filter(make, sc) -> np.ndarray:
    flt = make()
    assert isinstance(flt, SafetyFilter) and isinstance(flt.name, str) and flt.name
    first = run_filter(flt, sc)
    np.testing.assert_array_equal(run_filter(flt, sc), first, err_msg="reset does not restore the state")
    np.testing.assert_array_equal(run_filter(make(), sc), first, err_msg="a fresh instance differs")
    return first


@pytest.mark.parametrize("kind,reading", [pytest.param(k, r, marks=[pytest.mark.slow] if k == "qp" else [])
                                          for k, r in KINDS], ids=[f"{k}-{r}" for k, r in KINDS])
def test_filter_contract(kind, reading):
    sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml").with_overrides(
        filter={"kind": kind, "clamp_reading": reading})
    outs = check_filter(lambda: make_filter(kind), sc)
    if kind != "none":
        # a filter that limits acceleration does: no output leaves the step's box
        v_max = np.asarray(sc.limits.v_max)
        assert np.all(np.abs(outs) <= v_max + 1e-12)


class _Aliasing(NoFilter):
    def step(self, p, v, v_nom):
        return FilterStep(v=v_nom)


class _Stateful(NoFilter):
    def reset(self, scenario):
        super().reset(scenario)
        if not hasattr(self, "calls"):
            self.calls = 0

    def step(self, p, v, v_nom):
        self.calls += 1
        return FilterStep(v=np.array(v_nom) * (1 + 1e-3 * self.calls))


class _NaN(NoFilter):
    def step(self, p, v, v_nom):
        out = np.array(v_nom)
        out[0, 0] = np.nan
        return FilterStep(v=out)


@pytest.mark.parametrize("broken", [_Aliasing, _Stateful, _NaN])
def test_checker_catches_broken_filters(broken):
    sc = load_scenario(ROOT / "scenarios" / "six_formation.yaml")
    with pytest.raises(AssertionError):
        check_filter(broken, sc)
