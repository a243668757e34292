"""The centralised QP split into its independent parts (issue 16, item 2): the union of the
parts' solutions is the whole QP's (cvxpy's reference and the unsplit OSQP solve), step
status included, and parts whose rows the clipped nominal keeps are not solved."""

from __future__ import annotations

import numpy as np

from safeform.filter.qp import filter as Q
from safeform.filter.qp import kernels
from safeform.filter.qp.filter import QPFilter
from safeform.filter.reference import solve_reference
from safeform.workflows.bench import scaling_scenario
from safeform.world.scenario import load_scenario


def test_the_split_qp_is_the_whole_qp(monkeypatch):
    sc = scaling_scenario(40, load_scenario("scenarios/eleven_spheres.yaml"), 0.6)
    assert sc.n > Q.SPLIT_ABOVE
    rng = np.random.default_rng(0)
    split_steps = 0
    for trial in range(8):
        p = np.asarray(sc.p0, float) + rng.normal(size=(sc.n, 3)) * 0.05
        v = rng.uniform(-1, 1, (sc.n, 3)) * rng.choice([0.2, 0.6, 1.0])
        v_nom = v + rng.normal(size=(sc.n, 3)) * 3
        f = QPFilter()
        f.reset(sc)
        out = f.step(p, v, v_nom)
        ref = solve_reference(v, v_nom, f.build(p, v, v_nom).rows, f.limits)
        with monkeypatch.context() as m:
            m.setattr(Q, "SPLIT_ABOVE", 10**9)
            g = QPFilter()
            g.reset(sc)
            whole = g.step(p, v, v_nom)
        assert out.status == whole.status and out.reason == whole.reason
        np.testing.assert_allclose(out.v, ref, atol=1e-6)
        np.testing.assert_allclose(out.v, whole.v, atol=1e-6)
        split_steps += len(f._reduced) >= 2  # more than one part was solved
    assert split_steps >= 4


def test_row_components_group_the_rows_by_shared_agents():
    # rows 0..5 over agents: 0-1 pair, 1 alone, 2-3 pair, 4 alone, 3-5 pair, 6 alone
    row_i = np.array([0, 1, 2, 4, 3, 6])
    row_j = np.array([1, -1, 3, -1, 5, -1])
    rows = np.array([0, 1, 2, 3, 4, 5])
    order, bounds = kernels.row_components(rows, row_i, row_j, 7)
    parts = [order[bounds[c]:bounds[c + 1]].tolist() for c in range(len(bounds) - 1)]
    assert parts == [[0, 1], [2, 4], [3], [5]]
    # a subset of the rows: the pair row 2-3 left out splits nothing more, 3-5 joins 3 and 5 only
    order, bounds = kernels.row_components(np.array([1, 3, 4]), row_i, row_j, 7)
    assert [order[bounds[c]:bounds[c + 1]].tolist() for c in range(len(bounds) - 1)] == [[1], [3], [4]]
