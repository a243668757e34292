"""Trajectory segmentation, section 5.4 steps (1)-(5), and its use in PaperPlanner."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planners import PaperPlanner
from planners.segmentation import (
    Sphere,
    line_sphere_parameters,
    merge_overlapping,
    next_subgoal,
    segment_meets,
)
from safeform.world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
ELEVEN = ROOT / "scenarios" / "eleven_spheres.yaml"


def test_hand_worked_sphere_case():
    # S = (0,0,0), G = (10,0,0), C = (5, 0.3, 0), r = 1.
    # (22): x = 10 t, y = 0, z = 0. In (23): (10t - 5)^2 + 0.3^2 = 1
    #   -> 10 t - 5 = +-sqrt(0.91) = +-0.9539392...
    #   -> t_A = (5 - 0.9539392)/10 = 0.40460608, t_B = 0.59539392
    # A = (4.0460608, 0, 0), B = (5.9539392, 0, 0), M = (A + B)/2 = (5, 0, 0)
    # C -> M = (0, -0.3, 0), unit (0, -1, 0); the line C + s (0,-1,0) meets the sphere at
    # s = +-1: E = (5, -0.7, 0), F = (5, 1.3, 0)
    # |E - S|^2 = 25 + 0.49 = 25.49 < |F - S|^2 = 25 + 1.69 = 26.69 -> E is the sub-goal.
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    sp = Sphere(np.array([5.0, 0.3, 0.0]), 1.0)
    tA, tB = line_sphere_parameters(S, G - S, sp)
    r91 = math.sqrt(0.91)
    assert tA == pytest.approx((5 - r91) / 10, abs=1e-12)
    assert tB == pytest.approx((5 + r91) / 10, abs=1e-12)
    A, B = S + tA * (G - S), S + tB * (G - S)
    np.testing.assert_allclose(A, [5 - r91, 0, 0], atol=1e-12)
    np.testing.assert_allclose(B, [5 + r91, 0, 0], atol=1e-12)
    np.testing.assert_allclose((A + B) / 2, [5, 0, 0], atol=1e-12)

    far = Sphere(np.array([50.0, 50.0, 50.0]), 1.0)  # index 0, nowhere near the segment
    target, k = next_subgoal(S, G, [far, sp])
    assert k == 1
    np.testing.assert_allclose(target, [5.0, -0.7, 0.0], atol=1e-12)


def test_first_sphere_met_from_S_is_used():
    # Two spheres on the segment: the one entered first (smaller t_A) makes the sub-goal,
    # whatever its index.
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    near = Sphere(np.array([3.0, 0.2, 0.0]), 0.5)
    farther = Sphere(np.array([7.0, -0.2, 0.0]), 0.5)
    target, k = next_subgoal(S, G, [farther, near])
    assert k == 1
    # M = (3, 0, 0), C -> M = (0, -0.2, 0) -> E = (3, 0.2 - 0.5, 0) = (3, -0.3, 0)
    np.testing.assert_allclose(target, [3.0, -0.3, 0.0], atol=1e-12)


def _closed_form_meets(S, G, sphere):
    return _segment_point_distance(np.asarray(S, float), np.asarray(G, float), sphere.center) <= sphere.radius


def test_line_through_the_centre(monkeypatch):
    # M == C: any point on the sphere perpendicular to SG at distance r from C.
    # The FCL test of step (2) takes seconds on a segment through a sphere's centre (see
    # test_segment_meets_through_the_centre_is_fast below); this test is about steps
    # (3)-(5), so step (2) is answered by the closed form here.
    import planners.segmentation as seg

    monkeypatch.setattr(seg, "segment_meets", _closed_form_meets)
    S, G = np.array([0.0, 0, 0]), np.array([10.0, 0, 0])
    C, r = np.array([5.0, 0, 0]), 1.0
    target, k = next_subgoal(S, G, [Sphere(C, r)])
    assert k == 0
    assert np.linalg.norm(target - C) == pytest.approx(r, abs=1e-12)
    assert abs((target - C) @ (G - S)) < 1e-9
    # and for a vertical segment (the "up" reference is parallel to it)
    S2, G2 = np.array([1.0, 2.0, -5.0]), np.array([1.0, 2.0, 5.0])
    C2 = np.array([1.0, 2.0, 0.0])
    target, k = next_subgoal(S2, G2, [Sphere(C2, 0.7)])
    assert k == 0
    assert np.linalg.norm(target - C2) == pytest.approx(0.7, abs=1e-12)
    assert abs((target - C2) @ (G2 - S2)) < 1e-9
    # a skew line through the centre
    S3, G3 = np.array([-1.0, -2.0, -3.0]), np.array([4.0, 6.0, 9.0])
    C3 = S3 + 0.5 * (G3 - S3)
    target, k = next_subgoal(S3, G3, [Sphere(C3, 1.5)])
    assert np.linalg.norm(target - C3) == pytest.approx(1.5, abs=1e-12)
    assert abs((target - C3) @ (G3 - S3)) < 1e-9


def test_segment_that_misses_returns_G():
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    spheres = [Sphere(np.array([5.0, 2.0, 0.0]), 1.0), Sphere(np.array([5.0, 0.0, 3.0]), 2.5)]
    target, k = next_subgoal(S, G, spheres)
    assert k is None
    np.testing.assert_array_equal(target, G)
    # the line meets the sphere, but only beyond G: ignored
    target, k = next_subgoal(S, G, [Sphere(np.array([12.0, 0.0, 0.0]), 1.0)])
    assert k is None
    np.testing.assert_array_equal(target, G)
    # no spheres at all
    target, k = next_subgoal(S, G, [])
    assert k is None
    np.testing.assert_array_equal(target, G)


def test_sphere_behind_S_is_ignored():
    # The line SG meets this sphere at t < 0 (behind S), the segment does not.
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    behind = Sphere(np.array([-3.0, 0.1, 0.0]), 1.0)
    assert line_sphere_parameters(S, G - S, behind) is not None
    assert line_sphere_parameters(S, G - S, behind)[1] < 0
    target, k = next_subgoal(S, G, [behind])
    assert k is None
    np.testing.assert_array_equal(target, G)
    # with a real obstacle ahead, that one is used
    ahead = Sphere(np.array([5.0, 0.3, 0.0]), 1.0)
    target, k = next_subgoal(S, G, [behind, ahead])
    assert k == 1
    np.testing.assert_allclose(target, [5.0, -0.7, 0.0], atol=1e-12)


def test_sphere_containing_S_is_ignored():
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    target, k = next_subgoal(S, G, [Sphere(np.array([0.2, 0.0, 0.0]), 1.0)])
    assert k is None
    np.testing.assert_array_equal(target, G)


def test_next_subgoal_does_not_modify_its_inputs():
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    c = np.array([5.0, 0.3, 0.0])
    for a in (S, G, c):
        a.setflags(write=False)
    target, k = next_subgoal(S, G, [Sphere(c, 1.0)])
    target[0] = 99.0  # the result is the caller's to keep
    np.testing.assert_array_equal(c, [5.0, 0.3, 0.0])
    target, k = next_subgoal(S, G, [])
    assert target is not G


# ---- merging --------------------------------------------------------------------------------


def _encloses(big: Sphere, c: np.ndarray, r: float) -> bool:
    return np.linalg.norm(big.center - c) + r <= big.radius + 1e-9


def test_merge_touching_spheres():
    # centres 1 m apart, radii 0.5 + 0.5 = 1: they touch -> one sphere at the mean
    # (0.5, 0, 0) with radius 0.5 + 0.5 = 1, which encloses both.
    centers = np.array([[0.0, 0, 0], [1.0, 0, 0], [10.0, 0, 0]])
    radii = np.array([0.5, 0.5, 0.5])
    out = merge_overlapping(centers, radii)
    assert len(out) == 2
    merged = [s for s in out if s.radius > 0.75]
    single = [s for s in out if s.radius <= 0.75]
    assert len(merged) == 1 and len(single) == 1
    np.testing.assert_allclose(merged[0].center, [0.5, 0, 0])
    assert merged[0].radius == pytest.approx(1.0)
    for c, r in zip(centers[:2], radii[:2]):
        assert _encloses(merged[0], c, r)
    np.testing.assert_array_equal(single[0].center, [10.0, 0, 0])
    assert single[0].radius == 0.5


def test_merge_leaves_separate_spheres_alone():
    centers = np.array([[0.0, 0, 0], [1.01, 0, 0], [0.0, 3.0, 0]])
    radii = np.array([0.5, 0.5, 1.0])
    out = merge_overlapping(centers, radii)
    assert len(out) == 3
    for s, c, r in zip(out, centers, radii):
        np.testing.assert_array_equal(s.center, c)
        assert s.radius == r
    # the outputs are copies: changing them does not change the input
    out[0].center[0] = 42.0
    assert centers[0, 0] == 0.0


def test_merge_chain_and_random_groups_enclose_members():
    rng = np.random.default_rng(4)
    centers = rng.uniform(0, 6, size=(25, 3))
    radii = rng.uniform(0.2, 0.8, size=25)
    out = merge_overlapping(centers, radii)
    # every input sphere lies inside some output sphere
    for c, r in zip(centers, radii):
        assert any(_encloses(s, c, r) for s in out)
    # a chain 0-1-2 where 0 and 2 do not touch: still one group (transitive)
    chain = merge_overlapping(np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]), np.array([0.5, 0.5, 0.5]))
    assert len(chain) == 1
    np.testing.assert_allclose(chain[0].center, [1, 0, 0])
    assert chain[0].radius == pytest.approx(1.5)


def test_merged_spheres_do_not_overlap_each_other():
    # A = (0,0,0), B = (2,0,0), r = 1: they touch -> enclosing sphere centre (1,0,0),
    # radius 1 + 1 = 2. D = (1, 2.8, 0), r = 1: |D - A| = |D - B| = sqrt(1 + 7.84) = 2.97
    # > 1 + 1, so D touches neither A nor B, but |D - (1,0,0)| = 2.8 < 2 + 1: D overlaps
    # the merged sphere and is left as a separate sphere.
    centers = np.array([[0.0, 0, 0], [2.0, 0, 0], [1.0, 2.8, 0]])
    radii = np.array([1.0, 1.0, 1.0])
    out = merge_overlapping(centers, radii)
    for a in range(len(out)):
        for b in range(a + 1, len(out)):
            gap = np.linalg.norm(out[a].center - out[b].center) - out[a].radius - out[b].radius
            assert gap > 0, f"output spheres {a} and {b} overlap by {-gap:.3f} m"


# ---- FCL against the closed form ------------------------------------------------------------


def _segment_point_distance(S, G, c):
    d = G - S
    t = np.clip((c - S) @ d / (d @ d), 0.0, 1.0)
    return float(np.linalg.norm(S + t * d - c))


def test_segment_meets_agrees_with_closed_form():
    rng = np.random.default_rng(8)
    checked = hits = 0
    while checked < 150:
        S = rng.uniform(-5, 5, 3)
        G = rng.uniform(-5, 5, 3)
        # half the spheres centred near the segment, so that both outcomes are common
        if checked % 2:
            c = S + rng.uniform(-0.2, 1.2) * (G - S) + rng.normal(size=3)
        else:
            c = rng.uniform(-5, 5, 3)
        r = float(rng.uniform(0.1, 3.0))
        dist = _segment_point_distance(S, G, c)
        if abs(dist - r) < 1e-4:  # too close to the boundary to call
            continue
        if dist < 0.05:  # near the centre FCL's signed distance is pathologically slow
            continue
        checked += 1
        expect = dist <= r
        hits += expect
        assert segment_meets(S, G, Sphere(c, r)) == expect, (S, G, c, r, dist)
    assert 20 < hits < 130  # both outcomes exercised


def test_segment_meets_through_the_centre_returns():
    # FCL's signed distance never returned (about a minute at r = 20) on a segment through
    # a sphere's centre. Run in a child process so that a hang fails the test instead of
    # stalling the suite.
    code = (
        "import numpy as np\n"
        "from planners.segmentation import Sphere, segment_meets\n"
        "assert segment_meets(np.zeros(3), np.array([10.0, 0, 0]), Sphere(np.array([5.0, 0, 0]), 20.0))\n"
        "assert segment_meets(np.zeros(3), np.array([10.0, 0, 0]), Sphere(np.array([5.0, 0, 0]), 1.0))\n"
    )
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=40)
    except subprocess.TimeoutExpired:
        pytest.fail("segment_meets on a segment through the centre did not return (FCL signed distance?)")
    assert out.returncode == 0, out.stderr


def test_segment_meets_edge_cases():
    S, G = np.zeros(3), np.array([10.0, 0, 0])
    assert segment_meets(S, G, Sphere(np.array([5.0, 0.99, 0]), 1.0))
    assert not segment_meets(S, G, Sphere(np.array([5.0, 1.01, 0]), 1.0))
    assert not segment_meets(S, G, Sphere(np.array([11.5, 0, 0]), 1.0))  # beyond G
    assert segment_meets(S, G, Sphere(np.array([10.5, 0, 0]), 1.0))  # G inside
    assert segment_meets(S, G, Sphere(np.array([5.0, 0.5, 0]), 20.0))  # segment inside
    # a degenerate segment (S == G) is a point
    assert segment_meets(S, S, Sphere(np.array([0.5, 0, 0]), 1.0))
    assert not segment_meets(S, S, Sphere(np.array([1.5, 0, 0]), 1.0))


# ---- PaperPlanner on eleven_spheres -----------------------------------------------------------


@pytest.fixture(scope="module")
def eleven():
    return load_scenario(ELEVEN)


def test_planner_first_subgoal_on_a_merged_sphere(eleven):
    pl = PaperPlanner()
    pl.reset(eleven, np.random.default_rng(0))
    # the paper's touching pairs (11,8,5)/(11,9,5) and (11,11,6)/(12,11,6) are merged
    assert len(pl.spheres) == len(eleven.obstacles) - 2
    R = eleven.obstacles[0].radius + eleven.limits.R_S + eleven.planner.subgoal_clearance
    merged = [s for s in pl.spheres if s.radius > R + 1e-9]
    assert len(merged) == 2
    assert len(pl.subgoals) == 1
    t0, first = pl.subgoals[0]
    assert t0 == 0.0
    np.testing.assert_array_equal(first, pl.target)
    assert not np.allclose(first, eleven.goal)
    on = [k for k, s in enumerate(pl.spheres) if abs(np.linalg.norm(first - s.center) - s.radius) < 1e-9]
    assert len(on) == 1, "the first sub-goal lies on exactly one sphere's surface"
    assert pl.spheres[on[0]].radius > R + 1e-9, "here it is one of the merged spheres"
    # it is what steps (1)-(5) give from the leader's start
    target, k = next_subgoal(eleven.p0[eleven.leader], np.asarray(eleven.goal, float), pl.spheres)
    assert k == on[0]
    np.testing.assert_allclose(first, target)
    # and it lies outside every (other) sphere
    for s in pl.spheres:
        assert np.linalg.norm(first - s.center) >= s.radius - 1e-9


def test_planner_each_sphere_gives_at_most_one_subgoal(eleven):
    pl = PaperPlanner()
    pl.reset(eleven, np.random.default_rng(0))
    goal = np.asarray(eleven.goal, float)
    owners = []
    for t in range(1, 2 * len(pl.spheres) + 2):
        point = pl.target.copy()
        if np.allclose(point, goal):
            break
        on = [k for k, s in enumerate(pl.spheres) if abs(np.linalg.norm(point - s.center) - s.radius) < 1e-9]
        assert len(on) == 1
        owners.append(on[0])
        # step (6): on arrival, the sub-goal becomes the new start
        pl._replan(float(t), point)
    else:
        pytest.fail("segmentation never handed out the final goal")
    assert len(owners) == len(set(owners)), f"a sphere gave two sub-goals: {owners}"
    assert sorted(pl._used) == sorted(owners)
    np.testing.assert_array_equal(pl.target, goal)
    assert len(pl.subgoals) == len(owners) + 1
    # once at the goal, replanning keeps the goal
    pl._replan(99.0, goal)
    np.testing.assert_array_equal(pl.target, goal)


def test_planner_without_segmentation_targets_the_goal(eleven):
    sc = eleven.with_overrides(planner={"segmentation": False})
    pl = PaperPlanner()
    pl.reset(sc, np.random.default_rng(0))
    assert pl.spheres == []
    np.testing.assert_array_equal(pl.target, sc.goal)


# ---- (A9): columns for the limit-aware planner ---------------------------------------------


def _tall_box_world():
    """The generated urban world that stopped the limit-aware leader: three tall boxes on
    the line from (0, 0, 3) to (20, 0, 3)."""
    from safeform.world.geometry import ObstacleSet, Shape

    shapes = [Shape.box((5.2, -0.15, 3.96), (1.876, 1.438, 7.919)), Shape.box((9.29, -0.12, 4.78), (1.61, 1.33, 9.57)),
              Shape.box((13.11, -0.16, 3.09), (1.64, 1.36, 6.18))]
    bounds = [s.bounding_sphere() for s in shapes]
    return ObstacleSet(np.array([c for c, _ in bounds]), np.array([r for _, r in bounds]), None, shapes)


def test_a_column_is_passed_at_the_side_at_the_flight_altitude():
    from planners.segmentation import segmentation_obstacles

    obs = _tall_box_world()
    cols = segmentation_obstacles(obs, 0.5, 0.0, (3.0, 3.0))
    assert [c.column for c in cols] == [True, True, True]
    S, G = np.array([0.0, 0.0, 3.0]), np.array([20.0, 0.0, 3.0])
    target, k = next_subgoal(S, G, cols)
    c = cols[k]
    assert k == int(np.argmin([c.center[0] for c in cols]))  # the first met from S
    assert target[2] == pytest.approx(3.0)  # at the segment's altitude, not underground
    assert math.hypot(*(target - c.center)[:2]) == pytest.approx(c.radius)
    r_foot = math.hypot(1.876 / 2, 1.438 / 2)
    assert c.radius == pytest.approx(r_foot + 0.5)
    assert abs(target[1]) > r_foot  # beside the box, not over it
    # with the paper-aware clearance (R_S + 1 m) the footprints overlap: one column
    # encloses the three, in the plane
    (merged,) = segmentation_obstacles(obs, 0.25, 1.0, (3.0, 3.0))
    assert merged.column and merged.center[2] == 0.0
    for sh in obs.shapes:
        assert math.hypot(*(sh.center - merged.center)[:2]) + math.hypot(*sh.half[:2]) + 1.25 <= merged.radius + 1e-9
    # the paper's enclosing spheres (the reference): the same box yields a sub-goal far
    # below the flight altitude
    ref = segmentation_obstacles(obs, 0.25, 1.0, None)
    assert not any(s.column for s in ref)
    t_ref, _ = next_subgoal(S, G, segmentation_obstacles(obs, 0.5, 0.0, None))
    assert t_ref[2] < 0.0


def test_only_what_spans_the_flight_band_is_a_column_and_the_reference_is_unchanged():
    from planners.segmentation import segmentation_obstacles
    from safeform.world.geometry import ObstacleSet

    obs = _tall_box_world()
    low = segmentation_obstacles(obs, 0.25, 0.0, (3.0, 6.0))  # 6 + 0.25 m is above the third box's top (6.18 m)
    assert sorted(s.column for s in low) == [False, True, True]
    ref = segmentation_obstacles(obs, 0.25, 0.3, None)
    want = merge_overlapping(obs.centers, obs.radii + 0.25 + 0.3)  # the reference's sum, in its order
    assert len(ref) == len(want)
    for a, b in zip(ref, want):
        assert np.array_equal(a.center, b.center) and a.radius == b.radius and not a.column
    sc = load_scenario(ROOT / "scenarios" / "cylinder_forest.yaml")
    trees = segmentation_obstacles(ObstacleSet.from_scenario(sc), 0.25, 0.0, (1.0, 1.0))
    assert all(s.column for s in trees)


def test_a_column_beside_the_segment_is_not_met():
    from planners.segmentation import Sphere, segment_meets

    col = Sphere(np.array([5.0, 2.0, 0.0]), 1.5, column=True)
    assert not segment_meets(np.array([0.0, 0.0, 3.0]), np.array([10.0, 0.0, 40.0]), col)
    assert segment_meets(np.array([0.0, 1.0, 3.0]), np.array([10.0, 1.0, 40.0]), col)
    assert next_subgoal(np.array([0.0, 0.0, 3.0]), np.array([10.0, 0.0, 3.0]), [col])[1] is None


@pytest.mark.slow
@pytest.mark.parametrize("route", [False, pytest.param(True, marks=pytest.mark.xfail(
    strict=True, reason="known regression of (A11): with the route this world does not settle in 19 s"))])
def test_the_limit_aware_leader_passes_tall_buildings_and_settles(monkeypatch, route):
    """The generated urban world where the limit-aware leader stopped in front of a 7.9 m
    box (enclosing-sphere sub-goals underground): with (A9) it goes round and settles
    within 1.3x its stopping bound (without it the leader never arrived in 19 s). With
    (A11)'s route instead of section 5.4's sub-goals it does not settle within 19 s
    (formation error RMS 0.66 m after assembly): a known regression, kept visible."""
    import safeform
    from planners import paper

    monkeypatch.setattr(paper, "AWARE_ROUTE", route)
    from safeform.world.generate import GenerateParams, generate_scenario
    from safeform.world.scenario import scenario_from_dict

    gp = GenerateParams(kind="urban", seed=11, density=6.0, agents=6, formation="wedge", spacing=1.0, length=20.0,
                        yaw_max=0.0, min_gap=1.0)
    sc = scenario_from_dict(generate_scenario(gp, None)).with_overrides(simulation={"t_max": 19.0})
    assert any(o.type == "box" and o.size[2] > 7 for o in sc.obstacles)
    aware = safeform.plan(sc.with_overrides(planner={"limit_aware": True, "subgoal_clearance": 1.0}))
    assert aware.audit.passed
    assert aware.summary.settled_time is not None
    assert aware.summary.settled_time <= 1.3 * aware.bounds.arrival_stop


def test_the_route_of_a_large_world_is_searched_on_a_bounded_grid(monkeypatch):
    """(A11)'s grid is capped at ROUTE_MAX_NODES: a 200 m city is searched with a coarser
    step (not ~10^8 nodes), and the route still goes round the column in the way."""
    import planners.segmentation as seg
    from safeform.world.geometry import ObstacleSet, Shape

    monkeypatch.setattr(seg, "ROUTE_MAX_NODES", 20_000)  # the same rule, at a size a test can afford
    trunk = Shape.cylinder(np.array([100.0, 0.0, 5.0]), 3.0, 10.0)
    c, r = trunk.bounding_sphere()
    obs = ObstacleSet(np.array([c]), np.array([r]), ["trunk"], [trunk])
    route = seg.plan_route(obs, 0.25, [0.0, 0.0, 1.0], [200.0, 0.0, 1.0], (1.0, 1.0))
    assert route is not None and route.field.size <= 20_000 and route.step > seg.ROUTE_STEP
    W = route.waypoints
    assert np.allclose(W[0], [0, 0, 1]) and np.allclose(W[-1], [200, 0, 1])
    s = np.linspace(0, 1, 2000)[:, None]
    path = np.concatenate([a + s * (b - a) for a, b in zip(W[:-1], W[1:])])
    assert np.hypot(path[:, 0] - 100.0, path[:, 1]).min() > 3.0  # round the trunk, not through it
