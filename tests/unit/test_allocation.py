"""Thruster allocation: exact, within bounds, LP-optimal, and saturation that keeps the torque."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from testbed.config import ConfigError, with_overrides
from testbed.control.allocation import ThrusterAllocator


@pytest.fixture(scope="module")
def alloc(cfg) -> ThrusterAllocator:
    """The default layout's allocator."""
    return ThrusterAllocator(cfg)


@pytest.fixture(scope="module")
def idx(cfg) -> dict[str, int]:
    """A valve's index by its name."""
    return {v.name: i for i, v in enumerate(cfg.thrusters.valve)}


def lp_gas(B: np.ndarray, F: np.ndarray, w: np.ndarray) -> float | None:
    """Reference: HiGHS on min Σt, B t = w, 0 <= t <= F; None if infeasible."""
    res = linprog(np.ones(B.shape[1]), A_eq=B, b_eq=w, bounds=list(zip(0 * F, F, strict=True)),
                  method="highs")
    return float(res.fun) if res.status == 0 else None


def valves_with(cfg, **changes: dict) -> list[dict]:
    """The default valve list with some valves' keys changed, by name."""
    out = []
    for v in cfg.thrusters.valve:
        d = v.model_dump()
        d.update(changes.get(v.name, {}))
        out.append(d)
    return out


def test_effectiveness_matrix_of_the_default_layout(alloc):
    # Corners relative to the centroid (0.25, -0.20): FL (-0.3, 0.2), FR (0.3, 0.2),
    # RL (-0.3, -0.2), RR (0.3, -0.2); τ = r_x d_y - r_y d_x.
    expected = np.array([
        [1, 0, -1, 0, 1, 0, -1, 0],
        [0, -1, 0, -1, 0, 1, 0, 1],
        [-0.2, 0.3, 0.2, -0.3, 0.2, -0.3, -0.2, 0.3],
    ])
    np.testing.assert_allclose(alloc.effectiveness, expected, atol=1e-15)
    assert not alloc.effectiveness.flags.writeable


def test_centroid_argument_moves_the_torque_arms(cfg):
    a = ThrusterAllocator(cfg, centroid=(0.26, -0.19))
    B = a.effectiveness
    for i, v in enumerate(cfg.thrusters.valve):
        rx, ry = v.position[0] - 0.26, v.position[1] + 0.19
        assert B[2, i] == pytest.approx(rx * v.direction[1] - ry * v.direction[0], abs=1e-15)
    al = a.allocate(np.array([0.2, -0.1]), 0.0)
    np.testing.assert_allclose(B @ al.thrusts, [0.2, -0.1, 0.0], atol=1e-12)


thrust_fractions = st.lists(st.floats(0.0, 1.0), min_size=8, max_size=8)  # of each valve's force limit


@settings(max_examples=150, deadline=None, derandomize=True)
@given(thrust_fractions)
def test_feasible_wrench_is_met_exactly_within_bounds_at_lp_optimal_gas(alloc, u):
    B, F = alloc.effectiveness, alloc.force_limits
    t0 = np.array(u) * F
    w = B @ t0  # feasible by construction
    al = alloc.allocate(w[:2], w[2])
    assert not al.saturated and al.force_scale == 1.0 and al.torque_scale == 1.0
    np.testing.assert_allclose(B @ al.thrusts, w, atol=1e-12)
    np.testing.assert_allclose(al.achieved, w, atol=1e-12)
    assert np.all(al.thrusts >= 0.0) and np.all(al.thrusts <= F)
    ref = lp_gas(B, F, w)
    assert ref is not None
    assert al.total_thrust == pytest.approx(ref, abs=1e-9)
    assert al.total_thrust <= t0.sum() + 1e-12


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.floats(0.0, 2 * np.pi), st.floats(0.75, 3.0), st.floats(-0.24, 0.24))
def test_saturation_keeps_the_torque_and_scales_the_force_maximally(alloc, angle, mag, tau):
    B, F = alloc.effectiveness, alloc.force_limits
    f = mag * np.array([np.cos(angle), np.sin(angle)])  # the zero-torque slice is the square |fx|, |fy| <= 0.5: outside
    al = alloc.allocate(f, tau)
    assert al.saturated and al.torque_scale == 1.0 and 0.0 <= al.force_scale < 1.0
    np.testing.assert_allclose(al.achieved, [*(al.force_scale * f), tau], atol=1e-12)
    assert np.all(al.thrusts >= 0.0) and np.all(al.thrusts <= F)
    assert lp_gas(B, F, al.achieved) == pytest.approx(al.total_thrust, abs=1e-9)
    # Maximal: a little more force does not fit with that torque.
    more = np.array([*((al.force_scale + 1e-6) * f), tau])
    assert lp_gas(B, F, more) is None


def test_infeasible_torque_drops_the_force_and_scales_the_torque(alloc):
    al = alloc.allocate(np.array([0.1, 0.1]), -1.0)
    assert al.saturated and al.force_scale == 0.0
    assert al.torque_scale == pytest.approx(0.25)
    np.testing.assert_allclose(al.achieved, [0.0, 0.0, -0.25], atol=1e-12)
    np.testing.assert_allclose(al.thrusts, [0.25, 0, 0, 0.25, 0, 0.25, 0.25, 0], atol=1e-12)


def test_pure_torque_uses_couples_longest_arm_first(alloc, idx):
    # The y valves have a 0.3 m arm, the x valves 0.2 m: minimum gas fires the
    # y couple (FL_y with RR_y for +τ) until it saturates at 2 * 0.25 * 0.3.
    al = alloc.allocate(np.zeros(2), 0.1)
    t = al.thrusts
    np.testing.assert_allclose(al.achieved, [0, 0, 0.1], atol=1e-12)
    assert t[idx["FL_y"]] == pytest.approx(0.1 / 0.6) and t[idx["RR_y"]] == pytest.approx(0.1 / 0.6)
    assert np.count_nonzero(t > 1e-12) == 2
    al = alloc.allocate(np.zeros(2), 0.2)
    t = al.thrusts
    assert t[idx["FL_y"]] == pytest.approx(0.25) and t[idx["RR_y"]] == pytest.approx(0.25)
    assert t[idx["FR_x"]] == pytest.approx(0.05 / 0.4) and t[idx["RL_x"]] == pytest.approx(0.125)
    assert al.total_thrust == pytest.approx(0.75)
    np.testing.assert_allclose(al.achieved, [0, 0, 0.2], atol=1e-12)


def test_symmetric_ties_share_the_load(alloc, idx):
    # Pure +x: FL_x and RL_x have opposite arms, the optimum is unique and even.
    t = alloc.allocate(np.array([0.3, 0.0]), 0.0).thrusts
    assert t[idx["FL_x"]] == pytest.approx(0.15) and t[idx["RL_x"]] == pytest.approx(0.15)
    # (+x, +y): a one-parameter family of optima; the mean of its vertices is returned.
    al = alloc.allocate(np.array([0.2, 0.2]), 0.0)
    assert al.total_thrust == pytest.approx(0.4)
    assert np.all(al.thrusts < 0.25 - 1e-3)  # no valve pushed to its limit


def test_max_wrench_of_the_default_layout_against_the_lp(alloc):
    B, F = alloc.effectiveness, alloc.force_limits
    lim = alloc.max_wrench()
    assert (lim.fx_pos, lim.fx_neg, lim.fy_pos, lim.fy_neg) == pytest.approx((0.5,) * 4)
    assert (lim.torque_pos, lim.torque_neg) == pytest.approx((0.25, 0.25))
    assert lim.force_isotropic == pytest.approx(0.5)
    assert (lim.force_x, lim.force_y, lim.torque) == pytest.approx((0.5, 0.5, 0.25))
    for w in ([0.5, 0, 0], [0, -0.5, 0], [0, 0, 0.25]):
        w = np.array(w)
        assert lp_gas(B, F, w) is not None and lp_gas(B, F, 1.0001 * w) is None


def test_isotropic_force_at_a_torque_is_reachable_in_every_direction(alloc):
    B, F = alloc.effectiveness, alloc.force_limits
    tau = 0.1
    r = alloc.isotropic_force(tau)
    assert 0.0 < r < 0.5
    reach = []
    for a in np.linspace(0, 2 * np.pi, 24, endpoint=False):
        u = np.array([np.cos(a), np.sin(a)])
        assert lp_gas(B, F, np.array([*(r * u), tau])) is not None
        reach.append(lp_gas(B, F, np.array([*(1.01 * r * u), tau])) is not None)
    assert not all(reach)
    assert alloc.isotropic_force(0.3) == 0.0


def test_a_weaker_valve_changes_the_allocation_and_the_limits(cfg, idx):
    weak = ThrusterAllocator(with_overrides(cfg, thrusters={"valve": valves_with(cfg, FL_x={"force": 0.1})}))
    B, F = weak.effectiveness, weak.force_limits
    assert F[idx["FL_x"]] == 0.1
    al = weak.allocate(np.array([0.3, 0.0]), 0.0)
    assert not al.saturated and al.thrusts[idx["FL_x"]] <= 0.1 + 1e-15
    np.testing.assert_allclose(al.achieved, [0.3, 0, 0], atol=1e-12)
    assert al.total_thrust == pytest.approx(lp_gas(B, F, al.achieved), abs=1e-9)
    # The nominal allocation would ask 0.15 N of FL_x; now RL_x and a y couple make up for it.
    assert al.thrusts[idx["RL_x"]] == pytest.approx(0.2)
    # +x: 0.1 (FL_x) + 0.25 (RL_x); the torque 0.2 * 0.15 is cancelled by the FR_y/RL_y couple.
    lim = weak.max_wrench()
    assert lim.fx_pos == pytest.approx(0.35) and lim.fx_neg == pytest.approx(0.5)


def test_a_moved_valve_changes_the_effectiveness(cfg, idx):
    moved = ThrusterAllocator(with_overrides(
        cfg, thrusters={"valve": valves_with(cfg, FL_y={"position": (0.05, 0.0)})}))
    assert moved.effectiveness[2, idx["FL_y"]] == pytest.approx(0.2)  # arm 0.3 -> 0.2
    al = moved.allocate(np.zeros(2), 0.1)
    np.testing.assert_allclose(al.achieved, [0, 0, 0.1], atol=1e-12)
    assert al.total_thrust == pytest.approx(
        lp_gas(moved.effectiveness, moved.force_limits, al.achieved), abs=1e-9)


def test_force_scale_scales_the_limits(cfg):
    a = ThrusterAllocator(cfg)
    a.set_force_scale(np.full(8, 0.5))
    assert a.max_wrench().fx_pos == pytest.approx(0.25)
    al = a.allocate(np.array([0.4, 0.0]), 0.0)
    assert al.saturated and al.force_scale == pytest.approx(0.25 / 0.4)
    assert np.all(al.thrusts <= 0.125 + 1e-15)


def test_lp_fallback_gives_the_same_gas(cfg, alloc):
    a = ThrusterAllocator(cfg)
    a._P = None  # force the HiGHS path
    rng = np.random.default_rng(1)
    for _ in range(10):
        w = alloc.effectiveness @ (rng.uniform(0, 1, 8) * alloc.force_limits)
        assert a.allocate(w[:2], w[2]).total_thrust == pytest.approx(
            alloc.allocate(w[:2], w[2]).total_thrust, abs=1e-9)


def test_bad_inputs_are_named(cfg, alloc):
    with pytest.raises(ValueError, match=r"^force_body must be 2 finite numbers \(fx, fy\) in N"):
        alloc.allocate(np.array([1.0, 2.0, 3.0]), 0.0)
    with pytest.raises(ValueError, match=r"^torque must be a finite number in N m, got nan"):
        alloc.allocate(np.zeros(2), float("nan"))
    with pytest.raises(ValueError, match=r"^centroid must be two finite numbers"):
        ThrusterAllocator(cfg, centroid=(0.1,))
    with pytest.raises(ValueError, match=r"^force scale must be 8 finite numbers >= 0"):
        alloc.set_force_scale(np.ones(3))


def test_a_layout_that_cannot_turn_is_rejected_with_its_key(cfg):
    # Three valves at the centroid: forces but no torque arm (rank 2).
    at_c = {"position": (0.25, -0.20)}
    valves = [dict(v, **at_c) for v in valves_with(cfg)[:3]]
    valves[2]["direction"] = (0.0, 1.0)
    with pytest.raises(ConfigError) as e:
        ThrusterAllocator(with_overrides(cfg, thrusters={"valve": valves}))
    (p,) = e.value.problems
    assert p.key == "thrusters.valve"
    assert p.message.startswith("the valves span only 2 of the 3 wrench components (fx, fy, τz)")


def perturbed_allocator(cfg, seed: int) -> ThrusterAllocator:
    """The mock's imperfections as a lab would estimate them: centroid ±5 mm, forces ±10 %."""
    rng = np.random.default_rng(seed)
    forces = {v.name: {"force": v.force * rng.uniform(0.9, 1.1)} for v in cfg.thrusters.valve}
    c = np.array(cfg.robot.centroid) + rng.uniform(-0.005, 0.005, 2)
    return ThrusterAllocator(with_overrides(cfg, thrusters={"valve": valves_with(cfg, **forces)}),
                             centroid=tuple(c))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 2), st.lists(st.floats(0.0, 1.0), min_size=8, max_size=8),
       st.floats(0.0, 2 * np.pi), st.floats(0.0, 3.0), st.floats(-0.3, 0.3))
def test_perturbed_layouts_stay_exact_and_optimal(cfg, seed, u, angle, mag, tau):
    alloc = perturbed_allocator(cfg, seed)
    B, F = alloc.effectiveness, alloc.force_limits
    w = B @ (np.array(u) * F)
    al = alloc.allocate(w[:2], w[2])
    assert not al.saturated
    np.testing.assert_allclose(al.achieved, w, atol=1e-12)
    assert al.total_thrust == pytest.approx(lp_gas(B, F, w), abs=1e-9)
    f = mag * np.array([np.cos(angle), np.sin(angle)])
    al = alloc.allocate(f, tau)
    assert np.all(al.thrusts >= 0.0) and np.all(al.thrusts <= F)
    assert lp_gas(B, F, al.achieved) == pytest.approx(al.total_thrust, abs=1e-9)
    np.testing.assert_allclose(
        al.achieved, [*(al.force_scale * f), al.torque_scale * tau], atol=1e-12)
    if al.saturated:
        if al.torque_scale == 1.0:
            assert lp_gas(B, F, np.array([*((al.force_scale + 1e-6) * f), tau])) is None
        else:
            assert al.force_scale == 0.0
            assert lp_gas(B, F, np.array([0, 0, (al.torque_scale + 1e-6) * tau])) is None
