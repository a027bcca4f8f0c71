"""Sigma-delta pulse modulation against a physical valve model with delays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.control.modulation import SigmaDeltaModulator
from testbed.messages import ValveCommand

N = 8  # the testbed's valves (the refusals below name 8 too); the `valves` fixture checks the config


@dataclass(frozen=True)
class Valves:
    """The default config's valve figures the checks below use."""

    force: np.ndarray  # N, full force of each valve
    period: float  # s, the PWM period
    res: float  # s, the on-time quantum
    min_on: float  # s, the shortest pulse
    open_delay: float
    close_delay: float


@pytest.fixture(scope="module")
def valves(cfg) -> Valves:
    th = cfg.thrusters
    assert len(th.valve) == N
    return Valves(np.array([v.force for v in th.valve]), th.pwm_period, th.resolution, th.min_on_time,
                  th.open_delay, th.close_delay)


def physical_impulse(valves: Valves, cmds: list[ValveCommand], force: np.ndarray | None = None) -> np.ndarray:
    """Impulse (N s) a real valve gives for a command sequence, independent of the modulator.

    Each pulse is commanded open over [t, t + on]; a pulse that ends where the
    next starts keeps the valve open (merged). The valve is physically open
    from open_delay after the commanded opening to close_delay after the
    commanded closing.
    """
    force = valves.force if force is None else force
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
        out[i] = force[i] * sum((b + valves.close_delay) - (a + valves.open_delay) for a, b in spans)
    return out


def run(valves: Valves, mod: SigmaDeltaModulator, thrusts: np.ndarray, t0: float = 0.0) -> list[ValveCommand]:
    return [mod.update(t0 + k * valves.period, th) for k, th in enumerate(thrusts)]


def assert_well_formed(valves: Valves, cmd: ValveCommand) -> None:
    ticks = cmd.on_times / valves.res
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-9)
    fired = cmd.on_times > 0
    assert np.all(cmd.on_times[fired] >= valves.min_on - 1e-12)
    assert np.all(cmd.on_times <= valves.period + 1e-12) and np.all(cmd.on_times >= 0)
    assert cmd.period == valves.period


def test_small_constant_thrust_keeps_its_average_impulse(cfg, valves):
    # 0.01 N for 100 ms is 1 mN s: a 4 ms pulse, below the 10 ms minimum.
    mod = SigmaDeltaModulator(cfg)
    n_periods = 300
    thrust = np.full(N, 0.01)
    cmds = run(valves, mod, np.tile(thrust, (n_periods, 1)))
    for c in cmds:
        assert_well_formed(valves, c)
    fired = np.array([c.on_times[0] > 0 for c in cmds])
    assert 0 < fired.sum() < n_periods  # occasional minimum pulses, not every period
    desired = thrust * valves.period * n_periods
    delivered = physical_impulse(valves, cmds)
    lo, hi = mod.remainder_bound()
    # Total error is what is still carried: at most one skipped pulse's impulse,
    assert np.all(desired - delivered <= hi + 1e-12) and np.all(desired - delivered >= lo - 1e-12)
    # so the average per period is within one quantum's impulse divided by the run.
    assert np.all(np.abs(delivered - desired) / n_periods <= valves.force * valves.res / 10)
    # Conservation: desired = delivered + carried.
    np.testing.assert_allclose(desired, delivered + mod.remainder, atol=1e-12)


def test_delays_are_compensated_for_a_single_pulse(cfg, valves):
    mod = SigmaDeltaModulator(cfg)
    thrust = np.zeros(N)
    thrust[0] = 0.25 * 0.030 / valves.period  # 30 ms of full force
    cmd = mod.update(0.0, thrust)
    # commanded 30 + open_delay - close_delay = 31 ms, physically open 30 ms
    assert cmd.on_times[0] == pytest.approx(0.031)
    assert physical_impulse(valves, [cmd])[0] == pytest.approx(0.25 * 0.030)
    assert mod.remainder[0] == pytest.approx(0.0, abs=1e-15)


def test_large_thrust_saturates_at_the_period_and_carries_nothing(cfg, valves):
    mod = SigmaDeltaModulator(cfg)
    for k in range(5):
        cmd = mod.update(k * valves.period, 2.0 * valves.force)
        np.testing.assert_array_equal(cmd.on_times, np.full(N, valves.period))
        np.testing.assert_array_equal(mod.remainder, np.zeros(N))


def test_a_continuing_pulse_has_no_delay_offset(cfg, valves):
    # Full, full, full, then half: the valve stays open across the boundaries,
    # so the fourth pulse is 50 ms commanded and 50 ms effective.
    mod = SigmaDeltaModulator(cfg)
    thrusts = np.array([valves.force, valves.force, valves.force, 0.5 * valves.force])
    cmds = run(valves, mod, thrusts)
    np.testing.assert_allclose(cmds[3].on_times, np.full(N, 0.050))
    # Only the first opening's delay is lost (1 ms at full force, saturated: not carried).
    desired = thrusts.sum(axis=0) * valves.period
    np.testing.assert_allclose(physical_impulse(valves, cmds), desired - valves.force * 0.001, atol=1e-12)


def test_a_gap_between_periods_breaks_continuity(cfg, valves):
    mod = SigmaDeltaModulator(cfg)
    mod.update(0.0, valves.force)
    cmd = mod.update(5 * valves.period, 0.5 * valves.force)  # not the next period: the valve closed in between
    np.testing.assert_allclose(cmd.on_times, np.full(N, 0.051))


thrust_fractions = st.lists(st.lists(st.floats(0.0, 0.9), min_size=N, max_size=N),
                            min_size=1, max_size=60)  # of each valve's full force


@settings(max_examples=80, deadline=None, derandomize=True)
@given(thrust_fractions)
def test_unsaturated_sequences_conserve_impulse_and_stay_bounded(cfg, valves, fractions):
    thrusts = np.array(fractions) * valves.force
    mod = SigmaDeltaModulator(cfg)
    lo, hi = mod.remainder_bound()
    cmds = []
    for k, th in enumerate(thrusts):
        cmds.append(mod.update(k * valves.period, th))
        assert_well_formed(valves, cmds[-1])
        assert np.all(mod.remainder >= lo - 1e-15) and np.all(mod.remainder <= hi + 1e-15)
    np.testing.assert_allclose(physical_impulse(valves, cmds) + mod.remainder,
                               thrusts.sum(axis=0) * valves.period, atol=1e-12)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.lists(st.floats(-1.0, 3.0), min_size=N, max_size=N),
                          st.floats(0.0, 1.5)), min_size=1, max_size=60))
def test_accumulator_is_bounded_for_any_input(cfg, valves, rows):
    # Negative and excessive thrusts, changing force scale: nothing winds up.
    mod = SigmaDeltaModulator(cfg)
    for k, (th, scale) in enumerate(rows):
        s = np.full(N, scale)
        cmd = mod.update(k * valves.period, np.array(th) * valves.force, force_scale=s)
        assert_well_formed(valves, cmd)
        lo, hi = mod.remainder_bound(s)
        assert np.all(mod.remainder >= lo - 1e-15) and np.all(mod.remainder <= hi + 1e-15)
        if scale == 0.0:
            np.testing.assert_array_equal(cmd.on_times, np.zeros(N))


def test_remainder_bound_of_the_default_valves(cfg):
    lo, hi = SigmaDeltaModulator(cfg).remainder_bound()
    np.testing.assert_allclose(lo, -0.25 * 0.0005)  # half a 1 ms quantum
    np.testing.assert_allclose(hi, 0.25 * 0.0095)  # just under a 10 ms minimum pulse


def test_force_scale_lengthens_the_pulse(cfg):
    mod = SigmaDeltaModulator(cfg)
    thrust = np.full(N, 0.25 * 0.2)  # 20 ms of nominal force
    cmd = mod.update(0.0, thrust, force_scale=np.full(N, 0.5))
    np.testing.assert_allclose(cmd.on_times, np.full(N, 0.041))  # 40 ms at half force, +1 ms


def test_reset_clears_the_accumulator_and_continuity(cfg, valves):
    mod = SigmaDeltaModulator(cfg)
    mod.update(0.0, np.full(N, 0.01))
    assert np.all(mod.remainder > 0)
    mod.reset()
    np.testing.assert_array_equal(mod.remainder, np.zeros(N))
    mod.update(0.0, valves.force)
    mod.reset()
    np.testing.assert_allclose(mod.update(valves.period, 0.5 * valves.force).on_times, np.full(N, 0.051))


def test_bad_inputs_are_named(cfg):
    mod = SigmaDeltaModulator(cfg)
    with pytest.raises(ValueError, match=r"^thrusts must be 8 finite numbers in N \(one per valve\)"):
        mod.update(0.0, np.zeros(3))
    with pytest.raises(ValueError, match=r"^thrusts must be 8 finite numbers"):
        mod.update(0.0, np.full(N, np.nan))
    with pytest.raises(ValueError, match=r"^force_scale must be 8 finite numbers >= 0"):
        mod.update(0.0, np.zeros(N), force_scale=-np.ones(N))
    with pytest.raises(ValueError, match=r"^t_start must be a finite time in s"):
        mod.update(float("inf"), np.zeros(N))
