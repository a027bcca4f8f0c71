"""Sigma-delta pulse modulation against a physical valve model with delays."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.config import default_config
from testbed.control.modulation import SigmaDeltaModulator
from testbed.messages import ValveCommand

CFG = default_config()
TH = CFG.thrusters
F = np.array([v.force for v in TH.valve])
T, RES, MIN_ON = TH.pwm_period, TH.resolution, TH.min_on_time
N = len(F)


def physical_impulse(cmds: list[ValveCommand], force: np.ndarray = F) -> np.ndarray:
    """Impulse (N s) a real valve gives for a command sequence, independent of the modulator.

    Each pulse is commanded open over [t, t + on]; a pulse that ends where the
    next starts keeps the valve open (merged). The valve is physically open
    from open_delay after the commanded opening to close_delay after the
    commanded closing.
    """
    out = np.zeros(N)
    for i in range(N):
        spans: list[list[float]] = []
        for c in cmds:
            on = c.on_times[i]
            if on <= 0:
                continue
            if spans and abs(spans[-1][1] - c.t) < 1e-9:
                spans[-1][1] = c.t + on
            else:
                spans.append([c.t, c.t + on])
        out[i] = force[i] * sum((b + TH.close_delay) - (a + TH.open_delay) for a, b in spans)
    return out


def run(mod: SigmaDeltaModulator, thrusts: np.ndarray, t0: float = 0.0) -> list[ValveCommand]:
    return [mod.update(t0 + k * T, th) for k, th in enumerate(thrusts)]


def assert_well_formed(cmd: ValveCommand) -> None:
    ticks = cmd.on_times / RES
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-9)
    fired = cmd.on_times > 0
    assert np.all(cmd.on_times[fired] >= MIN_ON - 1e-12)
    assert np.all(cmd.on_times <= T + 1e-12) and np.all(cmd.on_times >= 0)
    assert cmd.period == T


def test_small_constant_thrust_keeps_its_average_impulse():
    # 0.01 N for 100 ms is 1 mN s: a 4 ms pulse, below the 10 ms minimum.
    mod = SigmaDeltaModulator(CFG)
    n_periods = 300
    thrust = np.full(N, 0.01)
    cmds = run(mod, np.tile(thrust, (n_periods, 1)))
    for c in cmds:
        assert_well_formed(c)
    fired = np.array([c.on_times[0] > 0 for c in cmds])
    assert 0 < fired.sum() < n_periods  # occasional minimum pulses, not every period
    desired = thrust * T * n_periods
    delivered = physical_impulse(cmds)
    lo, hi = mod.remainder_bound()
    # Total error is what is still carried: at most one skipped pulse's impulse,
    assert np.all(desired - delivered <= hi + 1e-12) and np.all(desired - delivered >= lo - 1e-12)
    # so the average per period is within one quantum's impulse divided by the run.
    assert np.all(np.abs(delivered - desired) / n_periods <= F * RES / 10)
    # Conservation: desired = delivered + carried.
    np.testing.assert_allclose(desired, delivered + mod.remainder, atol=1e-12)


def test_delays_are_compensated_for_a_single_pulse():
    mod = SigmaDeltaModulator(CFG)
    thrust = np.zeros(N)
    thrust[0] = 0.25 * 0.030 / T  # 30 ms of full force
    cmd = mod.update(0.0, thrust)
    # commanded 30 + open_delay - close_delay = 31 ms, physically open 30 ms
    assert cmd.on_times[0] == pytest.approx(0.031)
    assert physical_impulse([cmd])[0] == pytest.approx(0.25 * 0.030)
    assert mod.remainder[0] == pytest.approx(0.0, abs=1e-15)


def test_large_thrust_saturates_at_the_period_and_carries_nothing():
    mod = SigmaDeltaModulator(CFG)
    for k in range(5):
        cmd = mod.update(k * T, 2.0 * F)
        np.testing.assert_array_equal(cmd.on_times, np.full(N, T))
        np.testing.assert_array_equal(mod.remainder, np.zeros(N))


def test_a_continuing_pulse_has_no_delay_offset():
    # Full, full, full, then half: the valve stays open across the boundaries,
    # so the fourth pulse is 50 ms commanded and 50 ms effective.
    mod = SigmaDeltaModulator(CFG)
    thrusts = np.array([F, F, F, 0.5 * F])
    cmds = run(mod, thrusts)
    np.testing.assert_allclose(cmds[3].on_times, np.full(N, 0.050))
    # Only the first opening's delay is lost (1 ms at full force, saturated: not carried).
    desired = thrusts.sum(axis=0) * T
    np.testing.assert_allclose(physical_impulse(cmds), desired - F * 0.001, atol=1e-12)


def test_a_gap_between_periods_breaks_continuity():
    mod = SigmaDeltaModulator(CFG)
    mod.update(0.0, F)
    cmd = mod.update(5 * T, 0.5 * F)  # not the next period: the valve closed in between
    np.testing.assert_allclose(cmd.on_times, np.full(N, 0.051))


thrust_seqs = st.lists(st.lists(st.floats(0.0, 0.9), min_size=N, max_size=N),
                       min_size=1, max_size=60).map(lambda rows: np.array(rows) * F)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(thrust_seqs)
def test_unsaturated_sequences_conserve_impulse_and_stay_bounded(thrusts):
    mod = SigmaDeltaModulator(CFG)
    lo, hi = mod.remainder_bound()
    cmds = []
    for k, th in enumerate(thrusts):
        cmds.append(mod.update(k * T, th))
        assert_well_formed(cmds[-1])
        assert np.all(mod.remainder >= lo - 1e-15) and np.all(mod.remainder <= hi + 1e-15)
    np.testing.assert_allclose(physical_impulse(cmds) + mod.remainder,
                               thrusts.sum(axis=0) * T, atol=1e-12)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.lists(st.floats(-1.0, 3.0), min_size=N, max_size=N),
                          st.floats(0.0, 1.5)), min_size=1, max_size=60))
def test_accumulator_is_bounded_for_any_input(rows):
    # Negative and excessive thrusts, changing force scale: nothing winds up.
    mod = SigmaDeltaModulator(CFG)
    for k, (th, scale) in enumerate(rows):
        s = np.full(N, scale)
        cmd = mod.update(k * T, np.array(th) * F, force_scale=s)
        assert_well_formed(cmd)
        lo, hi = mod.remainder_bound(s)
        assert np.all(mod.remainder >= lo - 1e-15) and np.all(mod.remainder <= hi + 1e-15)
        if scale == 0.0:
            np.testing.assert_array_equal(cmd.on_times, np.zeros(N))


def test_remainder_bound_of_the_default_valves():
    lo, hi = SigmaDeltaModulator(CFG).remainder_bound()
    np.testing.assert_allclose(lo, -0.25 * 0.0005)  # half a 1 ms quantum
    np.testing.assert_allclose(hi, 0.25 * 0.0095)  # just under a 10 ms minimum pulse


def test_force_scale_lengthens_the_pulse():
    mod = SigmaDeltaModulator(CFG)
    thrust = np.full(N, 0.25 * 0.2)  # 20 ms of nominal force
    cmd = mod.update(0.0, thrust, force_scale=np.full(N, 0.5))
    np.testing.assert_allclose(cmd.on_times, np.full(N, 0.041))  # 40 ms at half force, +1 ms


def test_reset_clears_the_accumulator_and_continuity():
    mod = SigmaDeltaModulator(CFG)
    mod.update(0.0, np.full(N, 0.01))
    assert np.all(mod.remainder > 0)
    mod.reset()
    np.testing.assert_array_equal(mod.remainder, np.zeros(N))
    mod.update(0.0, F)
    mod.reset()
    np.testing.assert_allclose(mod.update(T, 0.5 * F).on_times, np.full(N, 0.051))


def test_bad_inputs_are_named():
    mod = SigmaDeltaModulator(CFG)
    with pytest.raises(ValueError, match=r"^thrusts must be 8 finite numbers in N \(one per valve\)"):
        mod.update(0.0, np.zeros(3))
    with pytest.raises(ValueError, match=r"^thrusts must be 8 finite numbers"):
        mod.update(0.0, np.full(N, np.nan))
    with pytest.raises(ValueError, match=r"^force_scale must be 8 finite numbers >= 0"):
        mod.update(0.0, np.zeros(N), force_scale=-np.ones(N))
    with pytest.raises(ValueError, match=r"^t_start must be a finite time in s"):
        mod.update(float("inf"), np.zeros(N))
