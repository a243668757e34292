"""qp-distributed (issue 16): one QP per agent from its local view, pairs shared by halves.

* The union argument of README ("The distributed filter"), checked by hypothesis: random
  stamped pair states, ages (delay and lost messages) and present states; wherever both
  agents' local QPs are solvable, the *true* next-step distance keeps 2 R_S and R_C.
* Locality: an agent's output does not move when another agent's present state (which no
  message carries yet) does.
* Lost messages: ages grow past tau, the cushion grows with the age, a flight with drops
  keeps every limit. An infeasible local QP brakes, marked. Deadlock is reported.
* The filter contract checker; hostile states (the QP filter's suite's kinds) and shipped
  scenarios flown with tau > 0; daqp measured against OSQP on the same local QPs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safeform.analysis.audit import audit_trajectory
from safeform.filter import STATUS_FALLBACK, STATUS_OK, make_filter
from safeform.filter.base import REASON_INFEASIBLE, REASON_NAMES
from safeform.filter.distributed import DistributedFilter, DistributedParams
from safeform.filter.distributed import rows as R
from safeform.sim.loop import simulate
from safeform.testing import check_filter
from safeform.world.geometry import ObstacleSet
from safeform.world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def scenario(name: str, **over):
    sc = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
    return sc.with_overrides(**{"filter": {"kind": "qp-distributed"}, **over})


@pytest.fixture(scope="module")
def pair_filter():
    """A reset filter of head_on_swap (two agents, range on): its limits and _agent_step."""
    f = DistributedFilter()
    f.reset(scenario("head_on_swap"))
    return f


def _view(p, v, own_p, own_v, msg_p, msg_v, age):
    """The two halves of the pair (0, 1) from stamped states (p_s, v_s) of both agents."""
    return R.LocalView(p=p, v=v, agent=np.array([0, 1]), other=np.array([1, 0]), sigma=np.array([1.0, -1.0]),
                       age=np.array([age, age]), own_p=own_p, own_v=own_v, msg_p=msg_p, msg_v=msg_v,
                       ranged=np.array([True, True]))


vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array)
tally = {"feasible": 0, "tight": 0}


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(gap=st.floats(0.0, 0.01), far=st.booleans(), direction=vec, vs=st.tuples(vec, vec),
       drift=st.tuples(vec, vec), vp=st.tuples(vec, vec), nom=st.tuples(vec, vec), age=st.integers(0, 60),
       centre=vec)
def test_the_union_of_the_halves_keeps_every_pair_at_the_true_next_step(pair_filter, gap, far, direction, vs, drift,
                                                                        vp, nom, age, centre):
    """Pairs near 2 R_S (or near R_C, ``far``) at the stamp, nominals that push them over."""
    f = pair_filter
    lim = f.limits
    d = lim.R_C - gap if far else 2 * lim.R_S + gap
    u = direction / max(np.linalg.norm(direction), 1e-9) if np.linalg.norm(direction) > 1e-6 else np.array([1., 0, 0])
    # the present near the limit; the stamped states, shared by both sides, a = age steps
    # before it: anything the boxes allow (dead reckoning plus drift)
    p = np.stack([centre + 0.5 * d * u, centre - 0.5 * d * u])
    t = age * lim.dt
    v = np.clip(3.0 * np.stack(vs), -lim.v_max, lim.v_max)
    vs = np.clip(v + np.stack(vp) * lim.a_max * t, -lim.v_max, lim.v_max)
    ps = p - t * vs - np.stack(drift) * np.minimum(2 * lim.v_max * t, lim.a_max * t * t)
    view = _view(p, v, ps, vs, ps[::-1], vs[::-1], age)
    sep = R.separation_rows(view, lim.R_S, lim.a_max, lim.braking_fraction, lim.kappa, lim.dt)
    rng = R.range_rows(view, lim.R_C, lim.a_max, lim.a_brake, lim.kappa, lim.dt)
    out = []
    for i in (0, 1):
        G = np.concatenate([sep.G[sep.agent == i], rng.G[rng.agent == i]])
        bs = np.concatenate([sep.b_soft[sep.agent == i], rng.b_soft[rng.agent == i]])
        bh = np.concatenate([sep.b_hard[sep.agent == i], rng.b_hard[rng.agent == i]])
        push = (p[1 - i] - p[i]) * (-1.0 if far else 1.0)  # towards the other (away, for range)
        vi, reason, _, _ = f._agent_step(v[i], v[i] + 5.0 * push + np.asarray(nom[i]), G, bs, bh)
        if reason:
            return  # that agent brakes, marked: no claim for this step
        # the output keeps the agent's hard rows, and both boxes
        assert (G[np.isfinite(bh)] @ vi >= bh[np.isfinite(bh)] - 1e-9).all()
        assert (np.abs(vi) <= lim.v_max + 1e-12).all() and (np.abs(vi - v[i]) <= lim.a_max * lim.dt + 1e-12).all()
        out.append(vi)
    tally["feasible"] += 1
    nxt = np.linalg.norm((p[0] + lim.dt * out[0]) - (p[1] + lim.dt * out[1]))
    now = np.linalg.norm(p[0] - p[1])
    tally["tight"] += bool(abs(nxt - (lim.R_C if far else 2 * lim.R_S)) < 0.01)
    assert nxt >= 2 * lim.R_S - 1e-9, (nxt, age)
    assert nxt <= lim.R_C + 1e-9, (nxt, age)


def test_the_union_property_ran_on_enough_solvable_pairs():
    assert tally["feasible"] >= 100 and tally["tight"] >= 20, tally


def test_the_halves_of_a_pair_share_one_plane():
    rs = np.random.default_rng(3)
    ps, vs = rs.normal(size=(2, 3)), rs.normal(size=(2, 3))
    view = _view(rs.normal(size=(2, 3)), rs.normal(size=(2, 3)), ps, vs, ps[::-1], vs[::-1], 7)
    n, pi, vbar = R.pair_frame(view, 0.01)
    np.testing.assert_allclose(n[0], -n[1])
    np.testing.assert_allclose(pi[0], pi[1])
    np.testing.assert_allclose(vbar[0], vbar[1])


def test_the_cushion_grows_with_the_age():
    mu = R.cushion(np.arange(0, 50), np.array([1.0, 1.0, 1.0]), 0.001)
    assert (np.diff(mu) > 0).all() and mu[0] > 0


def test_an_agent_decides_from_its_own_state_and_its_messages_only():
    sc = scenario("six_formation")
    rs = np.random.default_rng(0)
    n = sc.n
    runs = []
    for moved in (False, True):
        f = DistributedFilter()
        f.reset(sc)
        p, v = sc.p0.copy(), np.zeros((n, 3))
        rs = np.random.default_rng(0)
        for k in range(30):
            v_nom = rs.normal(0, 2, (n, 3))
            q = p.copy()
            if moved and k == 29:
                q[2] += np.array([0.3, -0.2, 0.1])  # agent 2 now: in no message yet (tau = 10 steps)
            out = f.step(q, v, v_nom)
            p, v = p + sc.simulation.dt * out.v, out.v
        runs.append(out.v)
    others = np.arange(n) != 2
    np.testing.assert_array_equal(runs[0][others], runs[1][others])


@pytest.mark.slow
def test_lost_messages_age_and_the_flight_still_keeps_every_limit():
    sc = scenario("six_formation", simulation={"t_max": 1.5})
    f = DistributedFilter(params=DistributedParams(drop_probability=0.4, seed=2))
    res = simulate(sc, safety_filter=f)
    assert f.counts["dropped"] > 0.3 * f.counts["exchanges"]
    ages = f.views(res.trajectory.p[-1], res.trajectory.v[-1], f._fixed_pairs).age
    assert ages.max() > sc.delay_steps  # the last exchange of some pair was lost: older than tau
    audit = audit_trajectory(res.trajectory, sc)
    assert audit.passed, [(c.name, c.worst_margin) for c in audit.constraints if c.hard]


def test_a_pair_unheard_for_longer_than_the_history_brakes_marked():
    sc = scenario("six_formation")
    f = DistributedFilter(params=DistributedParams(drop_probability=0.999, seed=0, max_silence=3))
    f.reset(sc)
    p, v = sc.p0.copy(), np.zeros((sc.n, 3))
    reasons = set()
    for _ in range(40):
        out = f.step(p, v, np.ones((sc.n, 3)))
        reasons.add(REASON_NAMES[out.reason])
        p, v = p + sc.simulation.dt * out.v, out.v
    assert "stale_messages" in reasons and f.counts["stale"] > 0


def test_an_infeasible_local_qp_brakes_and_is_marked():
    sc = scenario("eleven_spheres")
    f = DistributedFilter()
    f.reset(sc)
    obs = ObstacleSet.from_scenario(sc)
    p = sc.p0.copy()
    p[1] = obs.centers[0] + np.array([0.05, 0.0, 0.0])  # inside obstacle 0: no velocity clears it in a step
    v = np.zeros_like(p)
    v[1] = [0.5, 0.2, 0.0]
    out = f.step(p, v, np.zeros_like(p))
    assert out.status == STATUS_FALLBACK and out.reason == REASON_INFEASIBLE
    dv = f.limits.a_max * f.limits.dt
    np.testing.assert_allclose(out.v[1], v[1] - np.clip(v[1], -dv, dv))
    assert f.counts["infeasible"] >= 1


@pytest.mark.slow
def test_deadlock_is_reported_not_hidden():
    """Two agents told to fly straight through each other stop face to face: reported."""
    sc = scenario("head_on_swap", filter={"kind": "qp-distributed", "qp-distributed": {"deadlock_time": 0.5}})
    f = DistributedFilter()
    f.reset(sc)
    dt = sc.simulation.dt
    p = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    v = np.zeros((2, 3))
    for _ in range(int(3.0 / dt)):
        v_nom = np.sign(p[::-1] - p) * np.array([1.0, 0.0, 0.0])  # each towards the other's place
        out = f.step(p, v, v_nom)
        p, v = p + dt * out.v, out.v
    assert np.linalg.norm(p[0] - p[1]) >= 2 * sc.limits.R_S
    summary = f.summary()
    assert sorted(summary["deadlocked_now"]) == [0, 1]
    assert {d["agent"] for d in summary["deadlocks"]} == {0, 1} and all(d["duration"] >= 0.5 for d in summary["deadlocks"])


def test_the_filter_contract_holds():
    check_filter(DistributedFilter, scenario("eleven_spheres"))
    check_filter(lambda: make_filter("qp-distributed"), scenario("six_formation"))


def _hostile_states(sc, count, seed):
    from test_filter_guarantee import make_state

    rng = np.random.default_rng(seed)
    kinds = ["recoverable", "brink", "inside", "coincident", "overspeed", "wild_nominal", "nan_nominal"]
    for k in range(count):
        yield kinds[k % len(kinds)], make_state(sc, rng, kinds[k % len(kinds)])


@pytest.mark.slow
def test_hostile_states_give_certified_steps_that_keep_every_limit_or_a_marked_brake():
    """The QP filter suite's hostile states, each held for tau (the history then agrees
    with it), then one step: a certified output keeps every pair, the range, every
    obstacle and both boxes at the true next positions; anything else is marked."""
    sc = scenario("eleven_spheres")
    obs = ObstacleSet.from_scenario(sc)
    lim_R_S, R_C = sc.limits.R_S, sc.limits.R_C
    v_max, a_max, dt = np.asarray(sc.limits.v_max), np.asarray(sc.limits.a_max), sc.simulation.dt
    seen = {"certified": 0, "marked": 0}
    for kind, (p, v, v_nom) in _hostile_states(sc, 105, 11):
        f = DistributedFilter()
        f.reset(sc)
        for _ in range(sc.delay_steps + 1):
            out = f.step(p, v, v_nom)
        assert np.isfinite(out.v).all()
        if out.status != STATUS_OK:
            assert out.reason != 0
            seen["marked"] += 1
            continue
        seen["certified"] += 1
        assert (np.abs(out.v) <= v_max + 1e-9).all() and (np.abs(out.v - v) <= a_max * dt + 1e-9).all(), kind
        q = p + dt * out.v
        before = p
        dq = np.linalg.norm(q[:, None] - q[None], axis=2)[np.triu_indices(sc.n, 1)]
        dp = np.linalg.norm(before[:, None] - before[None], axis=2)[np.triu_indices(sc.n, 1)]
        assert (dq >= 2 * lim_R_S - 1e-9)[dp >= 2 * lim_R_S].all(), kind
        assert (dq <= R_C + 1e-9)[dp <= R_C].all(), kind
        h = np.array([[obs.surface_distance(q[i:i + 1], m)[0][0] for m in range(len(obs))] for i in range(sc.n)])
        h0 = np.array([[obs.surface_distance(p[i:i + 1], m)[0][0] for m in range(len(obs))] for i in range(sc.n)])
        assert (h >= lim_R_S - 1e-9)[h0 >= lim_R_S].all(), kind
    assert seen["certified"] >= 30 and seen["marked"] >= 15, seen


@pytest.mark.slow
@pytest.mark.parametrize("name, t_max", [("head_on_swap", 2.2), ("mesh_obstacle", 2.5), ("box_corridor", 1.5)])
def test_shipped_scenarios_fly_with_tau_and_pass_the_audit(name, t_max):
    sc = scenario(name, simulation={"t_max": t_max})
    assert sc.delay_steps > 0
    f = DistributedFilter()
    res = simulate(sc, safety_filter=f)
    audit = audit_trajectory(res.trajectory, sc)
    assert audit.passed, [(c.name, c.worst_margin) for c in audit.constraints if c.hard]
    assert f.counts["solved"] > 0 and f.counts["skipped"] > 0


@pytest.mark.slow
def test_daqp_and_osqp_solve_the_same_local_qps_and_both_are_timed():
    from safeform.workflows.distributed_bench import bench_distributed

    sc = load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml").with_overrides(simulation={"t_max": 1.0})
    b = bench_distributed(sc, max_qps=60)
    assert b["solves"] >= 20
    assert b["max_abs_diff"] < 1e-4  # the same problems, the same answers
    for key in ("agent_step_us", "central_step_per_agent_us", "daqp_us", "osqp_us"):
        assert np.isfinite(b[key]) and b[key] > 0, (key, b)


def test_the_nominal_cap_is_the_centralised_filters_and_validation_imports_no_solver():
    import subprocess
    import sys

    from safeform.filter.distributed import filter as dist
    from safeform.filter.qp import filter as qp

    assert dist.Z_CAP == qp.Z_CAP
    code = ("import sys; from safeform.world import load_scenario; "
            "sc = load_scenario('scenarios/six_formation.yaml').with_overrides("
            "filter={'kind': 'qp-distributed', 'qp-distributed': {'drop_probability': 0.1}}); "
            "assert sc.filter.params().drop_probability == 0.1; "
            "print(sorted(m for m in ('daqp', 'osqp', 'numba') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
