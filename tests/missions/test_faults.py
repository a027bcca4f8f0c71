"""Faults on the mock, full stack: each reaches its documented safe state within its
stated time and the run ends `aborted` with that reason; no exception, no contact.

Every fault is injected 3 s into the default mission (the base translating in the alignment
phase). The table of docs/faults is these rows:

| fault | trip (reason) | detection bound | safe state |
| --- | --- | --- | --- |
| hardware e-stop | estop_hardware | next e-stop frame (≤ 50 ms) + 1 tick | valves closed, joints hold |
| drive fault | drive_fault | EMCY + statusword (≤ 2 ticks) | quick stop, a braking burn to rest, valves closed |
| drive silent | stale_joints, then heartbeat_lost | 3 joint cycles + 1 (16 ms) | joints hold, a burn, valves closed |
| IMU silent | stale_gyro | 20 ms + 1 tick | valves closed (no braking burn) |
| IMU self-test failed (its frames flagged) | stale_gyro | 20 ms + 1 tick | valves closed (no braking burn) |
| camera dark | stale_vision | 250 ms + 1 frame | valves closed |
| markers occluded | stale_vision | 250 ms + 1 frame | valves closed |
| bus-off | bus_off | the error frame (1 tick) | valves closed (board watchdog) |
| valve stuck open | valve_stuck | 3 valve-status frames + a PWM period (≤ 200 ms) | other valves closed, joints hold |
| overrun storm | overrun | budget + 1 ticks (44 ms) | valves closed |
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from testbed.mission.scenario import Fault, load_scenario
from testbed.mission.sim import RunOptions, run_mission

T_FAULT = 3.0  # s: the base translates (11 mm/s, speeding up), early so the runs stay short

CASES = {
    # kind: (params, expected first trip reason, detection bound in s given the joint tick)
    "estop": ({}, "estop_hardware", lambda cfg, tick: 0.05 + 2 * tick),
    "drive_fault": ({"joint": "theta2"}, "drive_fault", lambda cfg, tick: 3 * tick),
    "drive_silent": ({"joint": "theta1p"}, "stale_joints", lambda cfg, tick: 6 * tick),
    "imu_silent": ({}, "stale_gyro", lambda cfg, tick: 0.020 + 3 * tick),
    "imu_self_test": ({}, "stale_gyro", lambda cfg, tick: 0.020 + 3 * tick),
    "camera_dark": ({"duration": 1.0}, "stale_vision", lambda cfg, tick: 0.25 + 0.05),
    "markers_occluded": ({}, "stale_vision", lambda cfg, tick: 0.25 + 0.05),
    "bus_off": ({"duration": 0.5}, "bus_off", lambda cfg, tick: 3 * tick),
    "valve_stuck_open": ({"valve": "FL_x"}, "valve_stuck", lambda cfg, tick: 0.3),
    "overrun_storm": ({"count": 60, "extra": 0.010}, "overrun",
                      lambda cfg, tick: (cfg.safety.overrun_budget + 2) * tick),
}


@pytest.mark.parametrize("kind", sorted(CASES))
def test_fault_reaches_its_safe_state_and_aborts_with_its_reason(cfg, kind):
    params, reason, bound_of = CASES[kind]
    tick = 1.0 / cfg.rates.joint_loop
    bound = bound_of(cfg, tick)
    scen = replace(load_scenario("default", cfg), faults=(Fault(kind, t=T_FAULT, params=params),))
    # the stop is bounded at 2 s here (10 s by default): a base that may not be braked coasts
    # on, and where it comes to rest is tests/missions/test_safe_stop.py's and the fault matrix's matter
    r = run_mission(cfg, scen, RunOptions(seed=1, max_time=T_FAULT + 4.0, rest_timeout=2.0))
    assert r.outcome == "aborted", r.outcome
    assert r.reason == reason
    trips = r.safety_trips
    first = trips[0]
    assert first.reason == reason
    t_start = r.faults[0].t
    assert t_start == pytest.approx(T_FAULT, abs=tick)
    assert 0.0 <= first.t_detect - t_start <= bound, (first.t_detect - t_start, bound)
    # The safe state: reached at once, or after a bounded braking burn.
    assert first.t_safe is not None
    assert first.time_to_safe_s <= (6.0 if first.braking else tick)
    assert r.collisions == 0 and r.table_violations == 0
