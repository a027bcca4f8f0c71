"""The DBC nodes (valve board, IMU, grippers, e-stop) and bad input, on the virtual bus."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_cia402 import DT, Rig

from testbed.canproto import od
from testbed.config import with_overrides
from testbed.drivers.bus import BadFrames
from testbed.drivers.canio import CanCodec, CanNodes, EstopState
from testbed.loop.can_io import ValveWatch, device_safety_inputs
from testbed.messages import GripperCommand, GripperState, GyroMeasurement, ValveCommand, ValveState


@pytest.fixture
def rig(cfg):
    r = Rig(cfg, seed=7)
    r.start()
    yield r
    r.close()


def valves_every_period(on: float, until: float):
    def send(t, m):
        k = round(t / DT)
        if t < until - 1e-9 and k % 25 == 0:  # 100 ms PWM period at 4 ms cycles
            send.rig.nodes.send_valves(ValveCommand(t=t, on_times=np.full(8, on), period=0.1))
    return send


# -- valve board ---------------------------------------------------------------------------------
def test_valve_board_watchdog_closes_all_valves_after_three_missed_periods(rig):
    send = valves_every_period(0.05, until=0.2)  # commands at 0.0 and 0.1, then nothing
    send.rig = rig
    rig.run(0.6, extra=send)
    calls = [(round(t, 3), float(on.max())) for t, on in rig.plant.valve_calls]
    # 0.0, 0.1 commanded; 0.2, 0.3 repeated by the board (missed 1, 2); 0.4 missed 3: closed
    assert calls[:5] == [(0.0, 0.05), (0.1, 0.05), (0.2, 0.05), (0.3, 0.05), (0.4, 0.0)]
    assert all(on == 0.0 for _, on in calls[4:])
    v = rig.meas.valves
    assert isinstance(v, ValveState) and v.watchdog_tripped and v.open_mask == 0
    assert v.supply_pressure == pytest.approx(6.0e5, abs=20)
    # a fresh command re-arms the board
    rig.nodes.send_valves(ValveCommand(t=rig.t, on_times=np.full(8, 0.03), period=0.1))
    rig.run(0.05)
    assert not rig.meas.valves.watchdog_tripped
    assert float(rig.plant.valve_calls[-1][1].max()) == pytest.approx(0.03)


def test_valve_board_ignoring_commands_trips_its_watchdog(rig):
    send = valves_every_period(0.05, until=10.0)
    send.rig = rig
    rig.run(0.25, extra=send)
    rig.mock.faults.valve_ignore()
    rig.run(0.4, extra=send)
    assert rig.meas.valves.watchdog_tripped
    assert float(rig.plant.valve_calls[-1][1].max()) == 0.0


def test_valve_command_encoding_clips_and_counts(rig, cfg):
    codec = rig.nodes.codec
    msg = codec.encode_valves(ValveCommand(t=0, period=0.1, on_times=np.array(
        [0.0, 0.0104, 0.05, 0.1, 0.2, -0.01, np.nan, 0.0996])))
    v = codec.db.decode_message(msg.arbitration_id, msg.data)
    assert [v[f"ON_TIME_{k}"] for k in range(8)] == [0, 10, 50, 100, 100, 0, 0, 100]
    assert codec.clipped_commands == 1
    assert codec.encode_valves(ValveCommand(t=0, period=0.1, on_times=np.zeros(8))).data[7] == \
        (v["ALIVE"] + 1) & 0xFF


def test_valve_board_rejects_a_repeated_alive_counter(rig):
    msg = rig.nodes.codec.encode_valves(ValveCommand(t=0, on_times=np.full(8, 0.02), period=0.1))
    rig.bus.send(msg)
    rig.bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data))
    rig.cycle()
    assert rig.mock.valves.rejected == 1 and len(rig.plant.valve_calls) == 1


# -- IMU -----------------------------------------------------------------------------------------
def _gyro_run(cfg, seed: int, seconds: float = 2.0) -> list[GyroMeasurement]:
    r = Rig(cfg, seed=seed)
    try:
        r.start()
        out: list[GyroMeasurement] = []
        for _ in range(int(round(seconds / DT))):
            out += r.cycle().gyro
        return out
    finally:
        r.close()


def test_imu_rate_noise_and_bias_from_config_seeded(cfg):
    g = _gyro_run(cfg, seed=3)
    assert len(g) in (399, 400)  # 200 Hz for 2 s (the last one may still be on the wire)
    t = np.array([s.t for s in g])
    np.testing.assert_allclose(np.diff(t), 0.005, atol=DT)
    assert np.mean(np.diff(t)) == pytest.approx(0.005, rel=0.01)
    assert [s.counter for s in g[:3]] == [1, 2, 3]
    rates = np.array([s.rate for s in g])
    sigma = math.radians(cfg.imu.noise_density_deg) * math.sqrt(cfg.imu.rate)
    assert np.std(rates) == pytest.approx(sigma, rel=0.15)
    assert np.mean(rates) == pytest.approx(0.01, abs=4 * sigma / math.sqrt(len(g)) + 1e-5)
    # one seed, one run; another seed, other noise
    again = [s.rate for s in _gyro_run(cfg, seed=3, seconds=0.1)]
    assert again == list(rates[:len(again)])
    assert _gyro_run(cfg, seed=4, seconds=0.1)[0].rate != g[0].rate


def test_silent_imu_is_reported_by_age(rig):
    rig.run(0.1)
    rig.mock.faults.imu_silent()
    got = [s for _ in range(25) for s in rig.cycle().gyro]
    assert len(got) <= 1
    assert rig.nodes.health().ages["gyro"] > 0.09


def test_an_imu_failing_its_self_test_is_flagged_on_the_wire_and_not_fresh_for_safety(rig, cfg):
    """STATUS bit 0 on every frame, the rate frozen: the frames still arrive (the IMU is not
    silent), but no sample refreshes the gyro for the stale check. The IMU sends every 5 ms
    and the loop polls every 4 ms: only the polls that carry a sample say anything."""
    watch = ValveWatch(cfg)

    def polls(n: int) -> list[tuple[list, dict]]:
        out = []
        for _ in range(n):
            m = rig.cycle()
            if m.gyro:
                out.append((m.gyro, device_safety_inputs(m, rig.nodes.device_health(), watch, rig.t)))
        return out

    before = polls(25)
    assert len(before) >= 18 and all(d.gyro_valid and d.t_gyro == g[-1].t for g, d in before)
    rig.mock.faults.imu_self_test_failed()
    during = polls(25)[1:]  # the first poll may still carry a sample sent before the fault
    flagged = [s for g, _ in during for s in g]
    assert len(during) >= 18 and all(s.status & 0x01 and not s.usable for s in flagged)
    assert len({s.rate for s in flagged}) == 1  # frozen
    assert all(d.t_gyro is not None and not d.gyro_valid for _, d in during)
    assert rig.nodes.health().ages["gyro"] < 0.01  # by frame age alone the IMU looks alive
    rig.mock.faults.imu_self_test_failed(False)
    after = polls(25)[1:]
    assert len(after) >= 18 and all(d.gyro_valid for _, d in after)


# -- grippers and e-stop --------------------------------------------------------------------------
def test_gripper_command_and_status(rig):
    rig.nodes.send_grippers(GripperCommand(t=rig.t, close=(False, True)))
    rig.run(0.12)
    assert rig.plant.grippers == [False, True]
    g = rig.meas.grippers
    assert isinstance(g, GripperState) and g.closed == (False, True) and g.holding == (False, False)
    rig.nodes.send_grippers(GripperCommand(t=rig.t, close=(True, True)))
    rig.run(0.12)
    assert rig.meas.grippers.closed == (True, True) and rig.meas.grippers.holding == (True, False)


def test_hardware_estop_state(rig):
    rig.run(0.06)
    assert rig.meas.estop == EstopState(t=rig.meas.estop.t, pressed=False,
                                        counter=rig.meas.estop.counter)
    rig.mock.faults.estop(True)
    rig.cycle()
    assert rig.cycle().estop.pressed
    assert not rig.nodes.health().estop_stale
    rig.mock.faults.drop(ids=[0x010], count=10)
    rig.run(0.3)
    assert rig.nodes.health().estop_stale


# -- bad input --------------------------------------------------------------------------------------
def test_bad_frames_are_counted_and_never_become_data(rig, cfg):
    rig.run(0.1)
    imu = cfg.imu.can_id
    evil = rig.factory()
    n_gyro_before = len(rig.meas.gyro)
    good_imu = bytes.fromhex("40420f00c4090003")
    frames = [
        (can.Message(arbitration_id=0x7E5, data=b"\x01\x02"), "unknown_id"),
        (can.Message(arbitration_id=imu, data=good_imu[:7]), "short_frame"),
        (can.Message(arbitration_id=imu, data=good_imu[:7], dlc=8), "wrong_dlc"),
        (can.Message(arbitration_id=0x010, data=b"\x00\x01\x00"), "wrong_dlc"),
        (can.Message(arbitration_id=imu, data=b"\xff\xff\xff\x7f\xc4\x09\x00\x03"), "out_of_range"),
        (can.Message(arbitration_id=imu, data=b"\x00\x00\x00\x00\xff\x7f\x00\x03"), "out_of_range"),
        (can.Message(arbitration_id=imu, is_remote_frame=True, dlc=8), "remote_frame"),
        (can.Message(arbitration_id=0x181, data=bytes(7)), "short_frame"),
        (can.Message(arbitration_id=0x181, data=od.pdo_struct(
            od.drive_object_dictionary(1), [(0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16)])
            .pack(0x0001, 0, 0)), "out_of_range"),
        (can.Message(arbitration_id=0x282, data=bytes(8)), "wrong_dlc"),
        (can.Message(arbitration_id=0x701, data=b""), "short_frame"),
        (can.Message(arbitration_id=0x083, data=b"\x10\x23\x01"), "short_frame"),
    ]
    for msg, _ in frames:
        msg.timestamp = rig.t
        evil.send(msg)
    m = rig.cycle()
    evil.shutdown()
    h = rig.nodes.health()
    expected: dict[str, int] = {}
    for _, reason in frames:
        expected[reason] = expected.get(reason, 0) + 1
    assert {k: v for k, v in h.bad_frames.items() if v} == expected
    assert h.bad_total == len(frames) and len(h.recent_bad) == len(frames)
    assert "IMU_RATE.RATE_Z = 214.748 outside [-10, 10]" in "\n".join(h.recent_bad)
    assert "theta1 TPDO1: 7 bytes, expected 8" in "\n".join(h.recent_bad)
    # none of it reached the caller: the gyro samples are the genuine ones only
    assert len(m.gyro) <= n_gyro_before + 1 and all(abs(g.rate) < 0.1 for g in m.gyro)
    assert rig.nodes.health().drives.active_faults == [None] * 4  # no EMCY from the short one
    for _ in range(5):
        m = rig.cycle()
    assert m.joints.valid.all() and np.abs(m.joints.position).max() < 1e-3


def test_wire_corruption_from_the_fault_injector(rig, cfg):
    rig.run(0.05)
    f = rig.mock.faults
    f.corrupt("truncate", ids=[cfg.imu.can_id], count=3)
    f.corrupt("id", ids=[0x290], count=1)
    f.corrupt("range", ids=[cfg.imu.can_id], count=2)
    f.drop(ids=[0x182], count=1)
    gyro = [s for _ in range(50) for s in rig.cycle().gyro]
    h = rig.nodes.health()
    assert h.bad_frames["short_frame"] == 3 and h.bad_frames["out_of_range"] == 2
    assert h.bad_frames["unknown_id"] == 1
    assert h.drives.missed_tpdo == [0, 1, 0, 0]
    assert h.sequence_gaps.get("IMU_RATE", 0) >= 1
    assert all(abs(g.rate) < 0.1 for g in gyro)
    assert rig.meas.joints.valid.all()


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(
    st.sampled_from([0x010, 0x180, 0x290, 0x2A0, 0x181, 0x281, 0x701, 0x081, 0x581, 0x7E5])
    | st.integers(0, 0x7FF),
    st.binary(max_size=8), st.booleans()), max_size=20))
def test_random_frames_never_raise_and_only_valid_data_gets_through(cfg, frames):
    codec = CanCodec(cfg, BadFrames())
    n_ok = 0
    for can_id, data, bad_dlc in frames:
        msg = can.Message(arbitration_id=can_id, data=data,
                          dlc=(len(data) + 1) % 9 if bad_dlc else None)
        rec = codec.decode(msg)
        if rec is None:
            continue
        n_ok += 1
        if isinstance(rec, GyroMeasurement):
            assert abs(rec.rate) <= 10.0 + 1e-6 and -40.01 <= rec.temperature <= 125.01
        elif isinstance(rec, ValveState):
            assert 0 <= rec.supply_pressure <= 1e6 + 10
    assert n_ok + codec.bad.total == len(frames)


def test_an_imu_id_on_a_drive_cob_id_is_refused(cfg):
    bad = with_overrides(cfg, imu={"can_id": 0x182})
    with pytest.raises(ValueError, match=r"can ids used twice: 0x182 \(theta2 TPDO1 and a DBC "
                                         r"frame\); change imu.can_id"):
        CanNodes(bad, bus=None)


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(
    st.sampled_from([0x181, 0x182, 0x281, 0x283, 0x701, 0x084, 0x581, 0x180, 0x290, 0x010])
    | st.integers(0, 0x7FF),
    st.binary(max_size=8)), min_size=1, max_size=12))
def test_random_frames_on_a_running_bus_never_crash_the_loop(cfg, frames):
    r = Rig(cfg)
    try:
        r.start()
        r.run(0.02)
        evil = r.factory()
        for can_id, data in frames:
            evil.send(can.Message(arbitration_id=can_id, data=data, timestamp=r.t))
        evil.shutdown()
        for _ in range(3):
            m = r.cycle()
            assert np.all(np.abs(m.joints.torque) <= 15.0)
            assert all(abs(g.rate) <= 10.0 for g in m.gyro)
        h = r.nodes.health()
        assert h.bus.state == "active"
    finally:
        r.close()
