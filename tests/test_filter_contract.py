"""The filter contract (safeform/filter/base.py), checked on every filter kind.

The checker is :func:`safeform.testing.check_filter` (shipped for users' own filters):
reset once, then steps with read-only inputs; the output is a FilterStep with a finite
(n, 3) float velocity that aliases no input, a known status, and the same outputs after
reset and from a fresh instance. The checker is then shown to catch filters that break
the contract.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from safeform.filter import FILTERS, FilterStep, NoFilter, make_filter
from safeform.testing import check_filter
from safeform.world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
KINDS = [("none", "physical"), ("clamp", "physical"), ("clamp", "literal"), ("qp", "physical"),
         ("qp-distributed", "physical")]


def test_every_registered_filter_is_checked():
    assert {k for k, _ in KINDS} == set(FILTERS.names())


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
