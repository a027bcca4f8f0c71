"""Robot geometry: exact distances, requirement (a) predicates, hull labels, Γ, and C2."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon

from testbed.model.frames import rot
from testbed.model.geometry import (
    Shape,
    elbow_bound,
    paper_c2_angles,
    segment_distance,
    shape_distance,
)

D = math.radians
UPRIGHT = [D(90), 0.0, D(90), 0.0]
DET = settings(derandomize=True, database=None, deadline=None)  # deterministic runs


def q_of(joints, th0=0.0, X=0.0, Y=0.0) -> np.ndarray:
    return np.array([*joints, th0, X, Y], float)


angle = st.floats(-math.pi, math.pi, allow_nan=False, allow_subnormal=False)
coord = st.floats(-1.0, 1.0, allow_nan=False, allow_subnormal=False)


# -- distances ------------------------------------------------------------------------
def test_segment_distance_cases():
    z = np.zeros(2)
    # crossing, parallel, point-segment, point-point, collinear gap
    assert segment_distance(np.array([-1, 0.0]), np.array([1, 0.0]), np.array([0, -1.0]), np.array([0, 1.0])) == 0
    assert segment_distance(z, np.array([1, 0.0]), np.array([0, 0.3]), np.array([1, 0.3])) == pytest.approx(0.3)
    assert segment_distance(np.array([0.5, 0.2]), np.array([0.5, 0.2]), z, np.array([1, 0.0])) \
        == pytest.approx(0.2)
    assert segment_distance(z, z, np.array([3, 4.0]), np.array([3, 4.0])) == pytest.approx(5.0)
    assert segment_distance(z, np.array([1, 0.0]), np.array([1.5, 0]), np.array([3, 0.0])) == pytest.approx(0.5)


@settings(DET, max_examples=200)
@given(st.lists(coord, min_size=8, max_size=8))
def test_segment_distance_matches_shapely_and_is_symmetric(c):
    p1, q1, p2, q2 = (np.array(c[i:i + 2]) for i in range(0, 8, 2))
    d = float(segment_distance(p1, q1, p2, q2))
    assert d == float(segment_distance(p2, q2, p1, q1))
    if np.linalg.norm(q1 - p1) > 1e-6 and np.linalg.norm(q2 - p2) > 1e-6:
        ref = LineString([p1, q1]).distance(LineString([p2, q2]))
        assert d == pytest.approx(ref, abs=1e-12)


shape = st.builds(
    lambda n, pts, r, a: Shape(
        np.array(pts[:n]) if n < 3 else (np.array([[0, 0], [0.3, 0], [0.3, 0.1], [0, 0.1]]) @ rot(a).T
                                        + np.array(pts[0])), r),
    st.sampled_from([1, 2, 4]), st.lists(st.tuples(coord, coord), min_size=2, max_size=2),
    st.floats(0.0, 0.1), angle)


@settings(DET, max_examples=200)
@given(shape, shape)
def test_shape_distance_is_symmetric(a, b):
    assert shape_distance(a, b) == shape_distance(b, a) >= 0.0


@settings(DET)
@given(st.floats(0.001, 0.1), st.floats(0.001, 0.1), angle, st.floats(-0.5, 0.5))
def test_touching_capsules_are_zero_and_apart_is_the_gap(r1, r2, a, shift):
    R = rot(a)
    a1 = Shape(np.array([[0, 0], [1, 0]]) @ R.T, r1)
    base = np.array([[shift, r1 + r2], [shift + 1, r1 + r2]])
    assert shape_distance(a1, Shape(base @ R.T, r2)) <= 1e-12
    assert shape_distance(a1, Shape((base + [0, 1e-4]) @ R.T, r2)) == pytest.approx(1e-4, abs=1e-12)
    assert shape_distance(a1, Shape((base - [0, 1e-3]) @ R.T, r2)) == 0.0


def test_rod_touching_link2_gives_zero_clearance(geom):
    q = q_of(UPRIGHT)
    rl = geom.link_radius
    hl = 0.5 * geom.cfg.object.length
    # The rod's short left edge exactly on the outside of link 2 of arm 1 (x = rl).
    touching = (rl + hl, 0.40, 0.0)
    c = geom.clearances(q, touching)
    assert c.robot_object <= 1e-12 and c.closest == "link2"
    assert geom.robot_object_collision(q, touching)
    apart = (rl + hl + 1e-4, 0.40, 0.0)
    assert geom.clearances(q, apart).robot_object == pytest.approx(1e-4, abs=1e-12)
    assert not geom.robot_object_collision(q, apart)
    # With a layer the same gap is layer smaller; contact comes at gap = layer.
    assert geom.clearances(q, (rl + hl + 0.03, 0.40, 0.0), layer=0.02).robot_object == pytest.approx(0.01)
    assert geom.robot_object_collision(q, (rl + hl + 0.015, 0.40, 0.0), layer=0.02)


def test_jaws_are_excluded_only_with_exclude_tips(geom):
    q = q_of(UPRIGHT)
    ee = geom.model.end_effectors(q)[0]
    # The rod's gripping face just touches the tip of link 2 of arm 1 from above.
    pose = (ee[0] + 0.1, ee[1] + 0.5 * geom.cfg.object.width, 0.0)
    assert geom.clearances(q, pose).robot_object <= 1e-12
    c = geom.clearances(q, pose, exclude_tips=True)
    assert c.robot_object > 0.0


def _parts_distance(geom, q, a, b, layer=0.0) -> float:
    parts = geom.parts(q, layer)
    return min(parts[x].distance(parts[y]) for x in a for y in b)


@settings(DET, max_examples=60)
@given(st.lists(angle, min_size=4, max_size=4), angle, st.tuples(coord, coord), angle,
       st.sampled_from([0.0, 0.004, 0.02, 0.03]))
def test_clearances_match_shapely_parts(geom, joints, th0, obj_xy, obj_th, layer):
    q = q_of(joints, th0)
    obj = (obj_xy[0], obj_xy[1], obj_th)
    c = geom.clearances(q, obj, layer)
    parts = geom.parts(q, layer)
    rod = geom.object_polygon(obj)
    ref_ro = min(p.distance(rod) for p in parts.values())
    # shapely's arcs are inscribed polygons, short of the true radius by r (1 − cos(π/128))
    tol = 2.5 * (geom.joint_radius + layer) * (1.0 - math.cos(math.pi / 128))
    assert c.robot_object == pytest.approx(ref_ro, abs=tol)
    a1, a2 = ("link1", "link2", "joint1", "joint2"), ("link1p", "link2p", "joint1p", "joint2p")
    assert c.arm_arm == pytest.approx(max(0.0, _parts_distance(geom, q, a1, a2, layer)), abs=tol)
    P = geom.model.joint_points(q)
    base = Polygon(geom.base_vertices(q))
    for arm, (l2, el, i0, i1) in enumerate((("link2", "joint2", 0, 1), ("link2p", "joint2p", 3, 4))):
        link1 = LineString([P[i0] + (P[i1] - P[i0]) * geom.joint_radius / geom.params.l1, P[i1]])
        if link1.distance(base) < 1e-9 and not link1.intersects(base.buffer(-1e-9)):
            continue  # along the base edge to rounding: either answer is right
        link1_in = link1.intersects(base)
        ref = 0.0 if link1_in else max(0.0, min(parts[l2].distance(parts["base"]),
                                                parts[el].distance(parts["base"])))
        assert c.link_base[arm] == pytest.approx(ref, abs=tol)
    assert c.min == min(c.robot_object, c.arm_arm, *c.link_base)


def test_predicates_ii_and_iii(geom):
    # Links 2 horizontal and toward each other, tips 2.8 mm apart: the capsules overlap.
    crossed = q_of([D(80), D(-80), D(100), D(80)])
    assert geom.arm_arm_collision(crossed)
    assert not geom.arm_arm_collision(q_of(UPRIGHT))
    # Arm 1 low over the front edge with link 2 pointing down into the base.
    folded = q_of([D(40), D(-120), D(90), 0.0])
    assert geom.link_base_collision(folded)
    assert not geom.link_base_collision(q_of(UPRIGHT))
    # Link 2 folded back along link 1: its tip is 80 mm above the front edge, a 65 mm
    # gap for its capsule; a layer grows link 2 AND the base, so contact comes at 2 layer = 65 mm.
    low = q_of([D(90), D(180 - 2.5), D(90), 0.0])
    gap = geom.clearances(low, (0.0, 2.0, 0.0)).link_base[0]
    assert gap == pytest.approx(0.28 - 0.2 * math.cos(D(2.5)) - geom.link_radius, abs=1e-12)
    assert not geom.link_base_collision(low, layer=0.5 * gap - 1e-6)
    assert geom.link_base_collision(low, layer=0.5 * gap)


# -- hull ---------------------------------------------------------------------------
@st.composite
def admissible_q(draw, geom_bounds):
    b = geom_bounds
    t1 = draw(st.floats(b.theta1[0], b.theta1[1]))
    t1p = draw(st.floats(b.theta1p[0], b.theta1p[1]))
    t2 = draw(st.floats(-b.theta2_max, b.theta2_max))
    t2p = draw(st.floats(-b.theta2_max, b.theta2_max))
    return q_of([t1, t2, t1p, t2p], draw(angle), draw(coord), draw(coord))


@settings(DET, max_examples=80)
@given(st.data())
def test_hull_edges_are_labelled_correctly(geom, data):
    q = data.draw(admissible_q(geom.c2_bounds(0.0)))
    if geom.arm_arm_collision(q):
        return
    hull = geom.convex_hull(q)
    base, (a1, a2) = geom.skeleton(q)
    P = geom.model.joint_points(q)
    links = {"link1": (P[0], P[1]), "link2": (P[1], P[2]), "link1p": (P[3], P[4]), "link2p": (P[4], P[5])}
    assert sum(e.length for e in hull.edges) == pytest.approx(hull.polygon.length, rel=1e-9)
    for e in hull.edges:
        a, b = np.array(e.start), np.array(e.end)
        if e.kind == "link":
            s, t = links[e.member]
            assert float(segment_distance(a, a, s, t)) < 1e-9 and float(segment_distance(b, b, s, t)) < 1e-9
        elif e.kind == "base":
            assert base.exterior.distance(Point(a)) < 1e-9 and base.exterior.distance(Point(b)) < 1e-9
            assert base.exterior.distance(Point(0.5 * (a + b))) < 1e-9
        else:
            # The interior of an exit edge touches neither a link nor the base.
            inner = LineString([a + 1e-6 * (b - a), b - 1e-6 * (b - a)])
            assert inner.distance(a1) > 1e-12 and inner.distance(a2) > 1e-12
            assert inner.distance(base) > 1e-12


def test_upright_arms_hull_and_domains(geom):
    q = q_of(UPRIGHT)
    hull = geom.convex_hull(q)
    kinds = [e.kind for e in hull.edges]
    assert kinds.count("base") == 3 and kinds.count("exit") == 3
    top = [e for e in hull.exit_edges() if abs(e.start[1] - e.end[1]) < 1e-12]
    assert len(top) == 1 and top[0].length == pytest.approx(geom.params.w)
    areas = sorted(f.area for f in geom.domains(q, hull))
    assert areas[-1] == pytest.approx(0.5 * 0.48)  # the pocket between the arms


def test_collinear_tips_split_the_top_edge(geom):
    # Links 2 horizontal and inward: elbows and tips all on y = l1, one hull side;
    # it splits into link 2, the 0.1 m gap between the tips (the exit) and link 2'.
    hull = geom.convex_hull(q_of([D(90), D(-90), D(90), D(90)]))
    top = [e for e in hull.edges if min(e.start[1], e.end[1]) > 0.27]
    assert [(e.kind, e.member) for e in top] == [("link", "link2p"), ("exit", ""), ("link", "link2")]
    assert top[1].length == pytest.approx(0.1)


# -- Γ ------------------------------------------------------------------------------
@settings(DET, max_examples=100)
@given(st.lists(angle, min_size=5, max_size=5), st.floats(0.0, 0.05, allow_subnormal=False))
def test_swept_region_contains_every_part(geom, angles, layer):
    # Rotate about the base centroid: pick θ0, then place O so the centroid stays at (0.3, -0.2).
    c = np.array([0.3, -0.2])
    th0 = angles[4]
    O = c - rot(th0) @ geom.centroid_body
    q = q_of(angles[:4], th0, *O)
    gamma = geom.swept_region(q, layer)
    assert np.allclose(gamma.centre, c)
    for s in geom.shapes(q, layer).values():
        far = float(np.max(np.linalg.norm(s.core - c, axis=1))) + s.radius
        assert far <= gamma.radius + 1e-12
    assert geom.locked_radius(q, layer) <= gamma.radius + 1e-12
    assert gamma.polygon().contains(geom.robot_union(q, layer))


# -- C2 -----------------------------------------------------------------------------
@settings(DET, max_examples=300)
@given(*[st.floats(1e-6, 1.0 - 1e-6)] * 4, st.sampled_from([0.0, 0.01, 0.02, 0.03]))
def test_c2_closed_form_never_admits_a_base_contact(geom, u1, u2, u3, u4, layer):
    b = geom.c2_bounds(layer)
    t1 = b.theta1[0] + u1 * (b.theta1[1] - b.theta1[0])
    t1p = b.theta1p[0] + u3 * (b.theta1p[1] - b.theta1p[0])
    t2 = (2 * u2 - 1) * b.theta2_max * (1 - 1e-9)
    t2p = (2 * u4 - 1) * b.theta2_max * (1 - 1e-9)
    q = q_of([t1, t2, t1p, t2p], 0.7, 0.1, -0.2)
    assert b.contains(q[:4])
    assert geom.arm_admissible(q, layer)
    assert not geom.link_base_collision(q, layer)


@pytest.mark.parametrize("layer", [0.0, 0.02])
def test_c2_bounds_are_tight(geom, layer):
    """Just outside the closed-form range (without ε̄) some θ2 brings link 2 onto the base."""
    b = geom.c2_bounds(layer)
    eps = geom.angle_margin
    t2s = np.linspace(-b.theta2_max, b.theta2_max, 721)
    lo = b.theta1[0] - eps - D(0.5)
    assert any(not geom.arm_admissible(q_of([lo, t2, D(90), 0.0]), layer) for t2 in t2s)
    hi = b.theta1p[1] + eps + D(0.5)
    assert any(not geom.arm_admissible(q_of([D(90), 0.0, hi, t2]), layer) for t2 in t2s)
    # the outer sides (the corner 0.05 m from the joint): link 1 or link 2's tip at the corner
    hi1 = b.theta1[1] + eps + D(0.5)
    assert any(not geom.arm_admissible(q_of([hi1, t2, D(90), 0.0]), layer) for t2 in t2s)
    lo2 = b.theta1p[0] - eps - D(0.5)
    assert any(not geom.arm_admissible(q_of([D(90), 0.0, lo2, t2]), layer) for t2 in t2s)


def test_c2_values_and_mirror(geom):
    b0, b2 = geom.c2_bounds(0.0), geom.c2_bounds(0.02)
    # layer 0: the elbow height bound toward O' (asin(0.215/0.28)) and link 1 at the front edge
    assert math.degrees(b0.theta1[0]) == pytest.approx(math.degrees(math.asin(0.215 / 0.28)) + 2.0)
    assert math.degrees(b0.theta1[1]) == pytest.approx(178.0)
    # the arms are mirror images about x = w/2
    assert b0.theta1[0] == pytest.approx(math.pi - b0.theta1p[1])
    assert b2.theta1[1] == pytest.approx(math.pi - b2.theta1p[0])
    assert b2.theta1[0] > b0.theta1[0] and b2.theta1[1] < b0.theta1[1]


@settings(DET)
@given(st.floats(0.2, 0.5), st.floats(0.3, 0.95), st.floats(0.0, 1.0))
def test_paper_closed_forms_are_the_corner_regime(l1, f2, fh):
    l2 = f2 * l1
    h_lo, h_hi = max(1e-3, l1 - l2), math.sqrt(l1 * l1 - l2 * l2)  # l1 − h ≤ l2 ≤ sqrt(l1² − h²)
    if h_hi <= h_lo:
        return
    h = h_lo + fh * (h_hi - h_lo)
    hat, check = paper_c2_angles(l1, l2, h)
    assert hat == pytest.approx(math.acos(l2 / l1))
    assert math.cos(check) == pytest.approx((l1 * l1 + h * h - l2 * l2) / (2 * l1 * h), abs=1e-9)
    assert elbow_bound(l1, l2, h) == pytest.approx(check, abs=1e-7)
    # h = 0 (joint at the corner): the elbow may go θ̂ below the edge line, the paper's π + θ̂1.
    assert elbow_bound(l1, l2, 0.0) == pytest.approx(-hat)


def test_default_layer_uses_the_paper_triangle(geom):
    p = geom.params
    reach = p.l2 + geom.link_radius + 2 * 0.02
    _, check = paper_c2_angles(p.l1, reach, 0.05)
    b = geom.c2_bounds(0.02)
    assert b.theta1[1] == pytest.approx(math.pi - check - geom.angle_margin)
    assert b.theta1p[0] == pytest.approx(check + geom.angle_margin)


def test_joint_bounds_problems_name_the_joint(geom):
    b = geom.c2_bounds(0.0)
    msgs = b.problems([D(30), D(179), D(90), 0.0])
    assert msgs == ["θ1 = 30.0° outside C2 (52.2°, 178.0°)", "|θ2| = 179.0° must be < 178.0° (C2 (4))"]
    assert b.problems(UPRIGHT) == []
