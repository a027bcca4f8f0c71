"""The §4.1 retreat planner: each case solved with no contact along the path, (5) met."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from testbed.control.retreat import (
    RetreatPlan,
    classify_case,
    plan_retreat,
    projection_ok,
    retreat_distance,
    swept_rod,
)
from testbed.mission.scenario import builtin, random_scenario
from testbed.model.geometry import HullEdge, RobotGeometry

D = math.radians


@pytest.fixture(scope="module")
def plans(cfg, geom):
    out = {}
    for name in ("default", "case1", "case2", "case3", "case4", "case4_infeasible"):
        s = builtin(name, cfg)
        out[name] = (s, plan_retreat(geom, s.q0(), s.object_pose, cfg.control.eps_A,
                                     cfg.control.boundary_layer))
    return out


def replay(geom: RobotGeometry, q0: np.ndarray, rod, plan: RetreatPlan, layer: float, eps_A: float):
    """Independently sample the plan: joint moves (0.25° steps), then the translation (1 mm).

    Returns the least robot-rod gap on the joint moves and on the translation, and the
    final dist(Γ, Σ_O)."""
    q = q0.copy()
    joint_gap = math.inf
    for target in plan.joint_targets:
        t = np.array(target)
        n = int(math.ceil(np.max(np.abs(t - q[:4])) / D(0.25))) + 1
        for s in np.linspace(0.0, 1.0, n):
            qq = q.copy()
            qq[:4] = q[:4] + s * (t - q[:4])
            c = geom.clearances(qq, rod)
            joint_gap = min(joint_gap, c.robot_object)
            assert c.arm_arm > 0.0 and min(c.link_base) > 0.0
            assert geom.c2_bounds(0.0).contains(qq[:4])
        q[:4] = t
    d = np.array(plan.direction)
    trans_gap = math.inf
    n = int(math.ceil(plan.distance / 0.001)) + 1
    for a in np.linspace(0.0, plan.distance, n):
        qq = q.copy()
        qq[5:7] += a * d
        trans_gap = min(trans_gap, geom.clearances(qq, rod).robot_object)
    end = q.copy()
    end[5:7] += plan.distance * d
    assert np.allclose(end, plan.final_q)
    return joint_gap, trans_gap, geom.swept_region(end, layer).distance(geom.object_polygon(rod))


@pytest.mark.parametrize("name, case", [("case1", 1), ("case2", 2), ("case3", 3), ("case4", 4)])
def test_builtin_cases_are_solved_without_contact(cfg, geom, plans, name, case):
    scn, plan = plans[name]
    layer, eps = cfg.control.boundary_layer, cfg.control.eps_A
    assert plan.feasible and plan.case == case, plan.reason
    assert math.hypot(*plan.direction) == pytest.approx(1.0)
    d0 = geom.clearances(scn.q0(), scn.object_pose).robot_object
    jg, tg, end = replay(geom, scn.q0(), scn.object_pose, plan, layer, eps)
    assert jg >= layer - 1e-9  # arm moves keep the full boundary layer
    assert tg >= min(layer, d0) - 1e-9  # the translation never closer than the layer (or start)
    assert end == pytest.approx(eps, abs=1e-6)  # (5): dist(Γ(r_co*), Σ_O) = ε_A
    assert (len(plan.joint_targets) > 0) == (case == 4)
    assert plan.reason.startswith(f"Case {case}")


def test_case1_moves_along_a_separating_normal(geom, plans):
    scn, plan = plans["case1"]
    d = np.array(plan.direction)
    hull = np.asarray(geom.convex_hull(scn.q0()).polygon.exterior.coords)
    rod = geom.object_vertices(scn.object_pose)
    # A line with normal d separates the rod (below) from the hull (above): the robot moves away.
    assert (hull @ d).min() >= (rod @ d).max()


@pytest.mark.parametrize("name", ["case2", "case3"])
def test_the_rod_leaves_through_the_exit_edge(geom, plans, name):
    scn, plan = plans[name]
    e = plan.exit_edge
    assert e is not None and e.kind == "exit"
    v = -np.array(plan.direction)  # the rod's motion relative to the robot
    t = np.array(e.end) - np.array(e.start)
    assert v @ np.array([t[1], -t[0]]) > 0.0  # outward through E (the hull is CCW)
    rod = geom.object_vertices(scn.object_pose)
    if name == "case2":
        inside = Polygon(rod).intersection(geom.convex_hull(scn.q0()).polygon)
        pts = np.asarray(inside.exterior.coords)
    else:
        pts = rod
    assert projection_ok(pts, e, v[None])[0]  # (6) / (7)
    # (8) with the layer: the rod swept to L(E) and beyond clears every member by the layer.
    sweep = swept_rod(rod, 3.0 * v)
    assert geom.polygon_clearance(scn.q0(), sweep)[0] >= 0.02 - 1e-9


def test_case4_joint_change_grows_the_pocket_and_stays_in_c2(cfg, geom, plans):
    scn, plan = plans["case4"]
    q = scn.q0()
    assert classify_case(geom, q, scn.object_pose, cfg.control.boundary_layer) == 4
    qf = np.array(plan.final_q)
    qj = q.copy()
    qj[:4] = qf[:4]
    # After the joint moves the rod can leave straight: Case 3 (or outside the hull).
    assert classify_case(geom, qj, scn.object_pose, cfg.control.boundary_layer) in (1, 2, 3)
    assert geom.c2_bounds(0.0).contains(qf[:4])
    # Only the joints changed during the joint moves: the base is where it was.
    assert np.allclose(qf[4], q[4])


def test_case4_infeasible_is_refused_with_a_reason(cfg, geom, plans):
    scn, plan = plans["case4_infeasible"]
    assert classify_case(geom, scn.q0(), scn.object_pose, cfg.control.boundary_layer) == 4
    assert not plan.feasible and plan.case == 4
    assert plan.distance == 0.0 and plan.joint_targets == () and plan.direction == (0.0, 0.0)
    assert "no admissible joint change exists" in plan.reason
    assert "inside the 20 mm boundary layer" in plan.reason


def test_no_retreat_when_gamma_is_clear(cfg, geom, plans):
    scn, plan = plans["default"]
    assert plan.case == 0 and plan.feasible and plan.distance == 0.0
    assert geom.swept_region(scn.q0(), cfg.control.boundary_layer).distance(
        geom.object_polygon(scn.object_pose)) >= cfg.control.eps_A


def test_contact_at_the_start_is_infeasible(geom):
    q = np.array([D(90), 0.0, D(90), 0.0, 0.0, 0.0, 0.0])
    plan = plan_retreat(geom, q, (0.2, 0.4, 0.0), 0.05, 0.02)  # across link 2 of arm 1
    assert not plan.feasible and "touches the robot" in plan.reason


def test_retreat_distance_solves_condition_5(geom):
    q = np.array([D(90), 0.0, D(90), 0.0, 0.3, 0.1, -0.2])
    rod = geom.object_vertices((0.2, 0.6, 0.4))
    for ang in np.linspace(0, 2 * np.pi, 7):
        d = np.array([math.cos(ang), math.sin(ang)])
        a = retreat_distance(geom, q, rod, d, 0.05, 0.02)
        qq = q.copy()
        qq[5:7] += a * d
        assert geom.swept_region(qq, 0.02).distance(Polygon(rod)) == pytest.approx(0.05, abs=1e-8)


def test_projection_condition_on_a_simple_edge():
    e = HullEdge((1.0, 0.0), (0.0, 0.0), "exit", "")  # CCW hull below it: outward is +y
    pts = np.array([[0.4, -0.5], [0.6, -0.5], [0.6, -0.4], [0.4, -0.4]])
    v = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 1.0], [-0.5, 1.0], [1.0, 0.0]])
    assert projection_ok(pts, e, v).tolist() == [True, False, False, True, False]


@settings(derandomize=True, database=None, deadline=None, max_examples=10)
@given(st.integers(0, 10_000))
def test_random_scenarios_are_feasible_and_solved(cfg, geom, seed):
    scn = random_scenario(seed, cfg)
    assert scn.kind == seed % 4 + 1
    layer, eps = cfg.control.boundary_layer, cfg.control.eps_A
    assert classify_case(geom, scn.q0(), scn.object_pose, layer) == scn.kind
    plan = plan_retreat(geom, scn.q0(), scn.object_pose, eps, layer)
    assert plan.feasible, plan.reason
    d0 = geom.clearances(scn.q0(), scn.object_pose).robot_object
    jg, tg, end = replay(geom, scn.q0(), scn.object_pose, plan, layer, eps)
    assert jg >= layer - 1e-9 and tg >= min(layer, d0) - 1e-9
    assert end >= eps - 1e-3
