"""The stop of the base after a trip or an abort, end to end: the real loop on the mock, the
devices on the CAN bus (truth mode: the poses from the mock's truth, so the runs are short),
the valve commands read back from the CAN log as they were sent, the stop scored from the
mock's truth (the result's `rest`).

- a trip that allows a burn: valve commands after the trip open the valves opposing the
  motion, the base comes to rest within the burn's bound, and covers the stopping distance
  v² / (2 a) of the safety stage's braking acceleration;
- a reason that forbids a burn: the valves close at once and stay closed;
- a requirements-monitor abort (a clearance violation forced by a push toward the rod) ends at
  rest, without contact, with its trip and rest figures in the result;
- a non-monotone approach (a push back during the final approach) trips the safety stage.
"""

from __future__ import annotations

from dataclasses import replace

import can
import numpy as np
import pytest

from testbed.canproto.dbc import load_dbc
from testbed.loop.safety import SafetySupervisor
from testbed.mission.result import MissionResult
from testbed.mission.scenario import Fault, load_scenario, parse_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.model import rot
from testbed.recording.mcap_file import read_recording

T_FAULT = 6.0  # s: the default mission translates at ~31 mm/s (alignment, first leg)


@pytest.fixture
def safety(cfg) -> SafetySupervisor:
    """The safety stage's figures: braking acceleration, stop speed and rate, the centroid."""
    return SafetySupervisor(cfg)


def _dirs(cfg) -> np.ndarray:
    return np.array([v.direction for v in cfg.thrusters.valve], float)  # body frame


def _run(cfg, tmp_path, scenario, fault: Fault, **opts) -> tuple[MissionResult, list[tuple[float, np.ndarray]]]:
    """The mission with one fault, truth mode on the bus: its result and the VALVE_CMD frames
    the master sent (time, on-times in s)."""
    log = tmp_path / "run.log"
    scen = replace(scenario, faults=(fault,))
    r = run_mission(cfg, scen, RunOptions(seed=1, io="bus", estimator="truth", can_log=str(log),
                                          record=str(tmp_path / "run.mcap"), **opts))
    msg = load_dbc(cfg).get_message_by_name("VALVE_CMD")
    sent = []
    for f in can.LogReader(str(log)):
        if f.arbitration_id == msg.frame_id and not f.is_rx:
            d = msg.decode(f.data)
            sent.append((f.timestamp, np.array([d[f"ON_TIME_{k}"] for k in range(len(cfg.thrusters.valve))]) * 1e-3))
    return r, sent


def _truth_at(path, t: float):
    """The mock's truth (recorded `truth` topic) at the last sample at or before t."""
    best = None
    for m in read_recording(path).messages("truth"):
        if m.data["t"] <= t + 1e-9:
            best = m.data
    return np.array(best["q"]), np.array(best["qd"])


SHUTDOWN_ALLOWANCE = 0.05  # s


def _centroid_velocity(safety, q, qd) -> np.ndarray:
    r = rot(q[4]) @ safety.c_body
    return qd[5:7] + qd[4] * np.array([-r[1], r[0]])


def test_a_braking_trip_fires_the_valves_against_the_motion_and_stops_the_base(cfg, safety, tmp_path):
    tick = 1.0 / cfg.rates.joint_loop
    scen = load_scenario("default", cfg)
    r, sent = _run(cfg, tmp_path, scen, Fault("drive_fault", t=T_FAULT, params={"joint": "theta2"}))
    trip = r.safety_trips[0]
    t0 = trip.t_detect
    q, qd = _truth_at(tmp_path / "run.mcap", t0)
    v = _centroid_velocity(safety, q, qd)
    speed = float(np.hypot(*v))
    assert speed > 0.02  # the base was translating at the trip
    after = [(t, on) for t, on in sent if t >= t0 - 1e-9]
    fired = [(t, on) for t, on in after if np.any(on > 0)]
    assert fired, "no VALVE_CMD after the trip opened a valve"
    assert fired[0][0] - t0 <= tick  # the burn's first command replaced the period under way
    for t, on in fired:  # every valve that fired opposes the motion as it was then
        qt, qdt = _truth_at(tmp_path / "run.mcap", t)
        pushes = (rot(qt[4]) @ _dirs(cfg)[on > 0].T).T @ _centroid_velocity(safety, qt, qdt)
        assert np.all(pushes < 0), (t, on)
    # what was actuated is what the result says
    assert trip.braking and r.stop["braking"] and r.stop["pulses"] == len(fired)
    assert r.stop["valve_on_time_s"] == pytest.approx(sum(float(on.sum()) for _, on in fired), abs=1e-3)
    # at rest within the burn's bound, having covered the stopping distance
    rest, a = r.rest, safety.brake_accel(grasped=False)
    assert rest["reached"] and rest["contacts"] == 0 and r.collisions == 0
    assert rest["t_s"] - t0 <= safety.brake_time_factor * speed / a + cfg.thrusters.pwm_period
    assert rest["speed_m_s"] <= safety.stop_speed and abs(rest["rate_deg_s"]) <= np.degrees(safety.stop_rate)
    assert rest["travel_m"] == pytest.approx(speed**2 / (2 * a), rel=0.2)
    # the valves closed after the burn and stayed closed
    t_last = fired[-1][0]
    assert all(np.all(on == 0) for t, on in after if t > t_last)
    assert trip.t_safe == pytest.approx(r.stop["t_safe_s"]) and trip.t_safe > t_last


def test_a_no_brake_trip_closes_the_valves_at_once_and_they_stay_closed(cfg, tmp_path):
    tick = 1.0 / cfg.rates.joint_loop
    scen = load_scenario("default", cfg)
    r, sent = _run(cfg, tmp_path, scen, Fault("imu_silent", t=T_FAULT), rest_timeout=2.0)
    trip = r.safety_trips[0]
    assert trip.reason == "stale_gyro"
    t0 = trip.t_detect
    after = [(t, on) for t, on in sent if t >= t0 - 1e-9]
    assert after and after[0][0] - t0 <= tick  # closed at once, off the PWM schedule
    assert all(np.all(on == 0) for _, on in after)
    assert not trip.braking and not r.stop["braking"] and r.stop["pulses"] == 0
    assert trip.time_to_safe_s == 0.0
    # no burn: the base coasts on at its speed, and the run ends at the stop's bound
    rest = r.rest
    assert not rest["reached"] and rest["speed_m_s"] > 0.02
    # the loop ends at the bound; the plant then steps on through the drives' orderly shutdown
    # on the wire (quick stop, disable, pre-operational: a few SDO round trips, not a tick's work)
    assert t0 + 2.0 - 2 * tick <= r.sim_time_s <= t0 + 2.0 + 2 * tick + SHUTDOWN_ALLOWANCE


def test_a_monitor_abort_ends_at_rest_without_contact(cfg, safety, tmp_path):
    """case2 retreats with an arm 35 mm from the rod's end; a push sideways toward it drives
    the clearance below the monitor's floor (17 mm) at about 20 mm/s."""
    r, sent = _run(cfg, tmp_path, load_scenario("case2", cfg),
                   Fault("base_push", t=1.0, params={"force": [-0.9, 0.0], "duration": 1.0}))
    assert (r.outcome, r.reason) == ("aborted", "clearance_violation")
    # the monitor's abort, and the safety stage's own trip on the same floor
    assert [t.reason for t in r.safety_trips] == ["clearance"]
    trip, stop, rest = r.safety_trips[0], r.stop, r.rest
    assert stop["cause"] == "clearance_violation" and not stop["tripped"]
    assert trip.t_detect == pytest.approx(stop["t_start_s"]) and trip.braking
    assert any(np.any(on > 0) for t, on in sent if t >= trip.t_detect - 1e-9)
    assert rest["reached"] and rest["t_s"] - stop["t_start_s"] < safety.max_brake_time
    assert rest["contacts"] == 0 and r.collisions == 0
    assert 0.0 < rest["min_clearance_m"] < trip.detail["layer_m"]
    assert rest["travel_m"] < trip.detail["clearance_m"]  # it stopped short of the rod


NEAR_APPROACH = {  # the default rod, the robot at its pre-approach point, arms preset
    "name": "near-approach", "seed": 1,
    "robot": {"pose": [-0.585, 0.25, -1.5707963267948966], "joints": [1.088, 0.4828, 2.0536, -0.4828]},
    "object": {"pose": [0.2, 0.0, -1.5707963267948966]},
    "target": {"pose": [0.8, -0.35, 3.141592653589793]},
}


def test_a_non_monotone_approach_trips_the_safety_stage(cfg, tmp_path):
    """A push back during the final approach: ‖Δp‖ grows, the monitor aborts and the safety
    stage trips on the same finding (approach_monotone), then the base comes to rest."""
    scen = parse_scenario(NEAR_APPROACH, cfg)
    r, _ = _run(cfg, tmp_path, scen, Fault("base_push", phase="P2", after=3.0,
                                      params={"force": [0.0, -2.0], "duration": 0.5}))
    assert (r.outcome, r.reason) == ("aborted", "non_monotone_approach")
    assert [t.reason for t in r.safety_trips] == ["non_monotone"]
    rest = r.rest
    assert rest["reached"] and rest["contacts"] == 0 and r.collisions == 0
