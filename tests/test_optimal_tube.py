"""The optimal planner's tube schedule and squeezed guess ((O5s), (O5w), (G2); issue 13).

A rigid formation that cannot thread a gap may be squeezed through it: the guess takes
the route of the formation scaled to sigma o_i, and the tube widens by (1 - sigma) ||o_i||
where that guess squeezes. Off by default (eps_f everywhere, the rigid guess).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planners.optimal import (OptimalParams, World, build_problem, exact_clearance, guess_from_plan, initial_guess,
                              plan_flight, sample_omega, tube_radii)
from safeform.world.scenario import load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
FAST = dict(knots_assembly=6, knots_flight=24, max_cpu_time=60.0, guess_buffer=0.3)


def gap_world():
    """A leader and two followers 1 m to its sides fly 12 m through a fence of trees
    (radius 0.3 m, 0.6 m apart: closed) with one gap, trunks at y = +-1.6 m: the rigid
    formation (2 m wide, each agent R_S = 0.25 m) does not fit the gap, the formation
    squeezed to 0.6 of its offsets does, with 0.45 m to spare on each side."""
    data = load_scenario(ROOT / "scenarios" / "six_formation.yaml").model_dump(by_alias=True)
    data["name"] = "gap"
    data["agents"] = [
        {"name": "L", "role": "leader", "initial_position": [0.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.0]},
        {"name": "F1", "role": "follower", "initial_position": [0.0, 1.0, 0.0], "offset": [0.0, 1.0, 0.0]},
        {"name": "F2", "role": "follower", "initial_position": [0.0, -1.0, 0.0], "offset": [0.0, -1.0, 0.0]},
    ]
    data["topology"] = {"edges": [["L", "F1"], ["L", "F2"]]}
    data["goal"] = [12.0, 0.0, 0.0]
    data["obstacles"] = [{"type": "cylinder", "center": [6.0, y, 0.0], "radius": 0.3, "height": 8.0}
                         for y in (1.6, -1.6, 2.2, -2.2, 2.8, -2.8, 3.4, -3.4)]
    data["limits"]["range_pairs"] = "all"
    data["simulation"].update({"t_max": 16.0, "stop_at_arrival": False})
    data["paper_claims"] = []
    return World.of(scenario_from_dict(data))


def test_by_default_the_tube_is_eps_f_and_the_guess_rigid():
    w = gap_world()
    params = OptimalParams(**FAST)
    g = initial_guess(w, params)
    assert g.omega is None
    K = len(g.plan.A)
    flight = list(range(params.knots_assembly, K + 1))
    assert np.array_equal(tube_radii(w, params, g, flight), np.full((len(flight), w.n), params.eps_f))
    dev = np.linalg.norm(g.plan.P - g.plan.P[:, :1] - w.rel_offsets[None], axis=2)
    assert dev[g.plan.t > g.t_a + 1e-9].max() < 1e-9  # in the slots after assembly


def test_exact_clearance_is_the_shapes_not_their_enclosing_spheres():
    w = gap_world()
    p = np.array([[6.0, 0.0, 0.0], [6.0, 0.0, 3.9]])  # the gap's centre; beside the trunks, near their top (4 m)
    d = exact_clearance(w, p)
    assert d[0] == pytest.approx(1.6 - 0.3 - w.R_S)
    assert d[1] == pytest.approx(1.6 - 0.3 - w.R_S)
    # the enclosing sphere of an 8 m trunk is ~4 m wide: its clearance here is negative
    assert (np.linalg.norm(p[:, None] - w.obstacles.centers, axis=2) - w.obstacles.radii - w.R_S).min() < 0


def test_sample_omega_spreads_each_knot_over_its_neighbours_and_midpoints():
    K = 8
    omega = np.zeros(K + 1)
    omega[4] = 0.7
    bar = sample_omega(omega, K, spread=2)
    assert bar.shape == (2 * K + 1,)
    assert np.allclose(bar[:K + 1], [0, 0, 0.7, 0.7, 0.7, 0.7, 0.7, 0, 0])
    assert np.allclose(bar[K + 1:], [0, 0.7, 0.7, 0.7, 0.7, 0.7, 0.7, 0])  # midpoint m: max of knots m, m+1


def test_the_squeezed_guess_takes_the_gap_and_its_tube_holds_the_guess():
    w = gap_world()
    sigma = 0.6
    params = OptimalParams(**FAST, squeeze=sigma)
    g = initial_guess(w, params)
    assert g.omega is not None and g.omega.max() > 0.9  # the rigid formation would hit the trunks
    assert np.abs(g.plan.P[:, w.leader, 1]).max() < 1e-6  # straight through the gap
    assert np.all(g.omega[:params.knots_assembly + 1] == 0.0)
    # the guess never squeezes more than (1 - sigma) ||o_i||, and the tube admits it
    O = w.rel_offsets
    dev = np.linalg.norm(g.plan.P - g.plan.P[:, :1] - O[None], axis=2)
    assert (dev <= (1 - sigma) * np.linalg.norm(O, axis=1)[None] + 1e-9).all()
    K = len(g.plan.A)
    flight = list(range(params.knots_assembly, K + 1))
    eps = tube_radii(w, params, g, flight)
    assert (dev[flight] <= eps + 1e-9).all()
    far = sample_omega(g.omega, K)[flight] == 0.0
    assert far.any() and np.allclose(eps[far], params.eps_f)  # eps_f away from the gap
    # and the guess's agents clear the exact trunks
    assert exact_clearance(w, g.plan.P).min() > 0.0
    prob = build_problem(w, params, g)
    assert prob.rows()["tube"] == (w.n - 1) * (2 * params.knots_flight + 1)


def test_a_replan_reads_the_squeeze_back_from_the_plan_it_replaces():
    w = gap_world()
    params = OptimalParams(**FAST, squeeze=0.6)
    g = initial_guess(w, params)
    t0 = 0.5 * (g.t_a + g.T)
    r = guess_from_plan(g.plan, t0, g.t_a, g.T, params, w)
    assert r.omega is not None and r.omega.shape == (len(r.plan.t),)
    O = w.rel_offsets
    dev = np.linalg.norm(r.plan.P - r.plan.P[:, :1] - O[None], axis=2)
    o = np.linalg.norm(O, axis=1)
    want = np.clip((dev[:, 1:] - params.eps_f) / (0.4 * o[1:]), 0, 1).max(axis=1)
    assert np.allclose(r.omega, want)
    assert guess_from_plan(g.plan, t0, g.t_a, g.T, OptimalParams(**FAST), w).omega is None


def test_squeezed_through_the_gap_the_plan_arrives_sooner_and_keeps_its_distance_rows():
    """The rigid formation goes round the fence; squeezed, it flies the gap: a shorter
    plan, every distance row clean in the dense check, separation 2 R_S still held."""
    w = gap_world()
    rigid = plan_flight(w, OptimalParams(**FAST))
    squeezed = plan_flight(w, OptimalParams(**FAST, squeeze=0.6))
    assert rigid.success and squeezed.success
    assert np.abs(rigid.plan.P[:, w.leader, 1]).max() > 2.0  # round the fence
    assert np.abs(squeezed.plan.P[:, w.leader, 1]).max() < 0.5  # through the gap
    assert squeezed.T < rigid.T - 0.5, (squeezed.T, rigid.T)
    d = squeezed.dense_check
    assert d["violated_distance_rows"] == 0 and d["obstacle"] >= 0 and d["separation"] >= 0
