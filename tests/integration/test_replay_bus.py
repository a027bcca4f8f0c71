"""Replay: a recorded CAN stream replayed into the real drivers in lockstep.

Synthetic streams check the delivery rule and the comparison of the sends; the end-to-end
test records the mock testbed's traffic as the master saw it and replays it through a
fresh `CanNodes` on a `ReplayBus`, with no mock and no plant.
"""

from __future__ import annotations

import itertools
import os

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_cia402 import DT, FakePlant

from testbed.backends.replay_bus import RecordedFrame, ReplayBus, ReplayReport, TxDifference
from testbed.canproto.od import Mode
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanMeasurements, CanNodes
from testbed.json_payload import plain
from testbed.messages import GripperCommand, JointCommand, JointMode, ValveCommand
from testbed.mocksim.can_devices import MockCanNetwork
from testbed.mocksim.cia402_device import effective_joint_inertia
from testbed.telemetry.payloads import can_frame_payload

_channels = itertools.count()


def rx(t: float, fid: int, data: str = "") -> RecordedFrame:
    return RecordedFrame(t, fid, bytes.fromhex(data), False, True)


def tx(t: float, fid: int, data: str = "") -> RecordedFrame:
    return RecordedFrame(t, fid, bytes.fromhex(data), False, False)


def msg(fid: int, data: str = "") -> can.Message:
    return can.Message(arbitration_id=fid, data=bytes.fromhex(data), is_extended_id=False)


def drain(bus: can.BusABC) -> list[tuple[float, int, str]]:
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        assert m.is_rx
        out.append((m.timestamp, m.arbitration_id, bytes(m.data).hex()))
    return out


T = [0.0, 0.004, 0.008]


def three_ticks(receive_stamped: bool) -> list[RecordedFrame]:
    """Per tick: the master drains what came in, then sends RPDO1 + SYNC. The frames
    answering tick k's SYNC are stamped by their sender at t_k (the mock's convention) or
    with the master's receive time t_{k+1} (a listener stamping with the run clock)."""
    s: list[RecordedFrame] = []
    for k, t in enumerate(T):
        if k:
            ts = t if receive_stamped else T[k - 1]
            s += [rx(ts, 0x181, f"{k:02x}00"), rx(ts, 0x190, f"{k:02x}")]
        s += [tx(t, 0x201, f"0f00{k:02x}"), tx(t, 0x080)]
    return s


@pytest.mark.parametrize("receive_stamped", [False, True])
def test_identical_sends_replay_identically_tick_by_tick(receive_stamped):
    stream = three_ticks(receive_stamped)
    clock = VirtualClock()
    bus = ReplayBus(stream, clock)
    got = []
    for k, t in enumerate(T):
        clock.t = t
        got.append(drain(bus))
        bus.send(msg(0x201, f"0f00{k:02x}"))
        bus.send(msg(0x080))
    expected = [[], *([(f.t, f.arbitration_id, f.data.hex()) for f in stream[4 * k - 2:4 * k]]
                      for k in (1, 2))]
    assert got == expected
    assert [g[0][0] for g in got[1:]] == ([0.004, 0.008] if receive_stamped else [0.0, 0.004])
    r = bus.report()
    assert r == ReplayReport(t=0.008, rx_total=4, rx_delivered=4, tx_total=6, tx_matched=6,
                             tx_differing=0, tx_missing=0, tx_extra=0, tx_pending=0,
                             differences=(), identical=True)
    assert bus.remaining_rx() == [] and bus.end_time == 0.008
    assert str(bus) == "replay"
    bus.shutdown()


def test_startup_exchange_at_one_instant_answers_after_each_request():
    stream = [tx(0, 0x000, "8001"),
              tx(0, 0x601, "4000100000000000"), rx(0, 0x581, "4300100092010200"),
              tx(0, 0x601, "2b17100064000000"), rx(0, 0x581, "6017100000000000"),
              rx(0, 0x701, "7f"), tx(0, 0x000, "0100")]
    clock = VirtualClock(0.0)
    bus = ReplayBus(stream, clock)
    assert drain(bus) == []  # nothing before the first request
    bus.send(msg(0x000, "8001"))
    assert drain(bus) == []
    bus.send(msg(0x601, "4000100000000000"))
    assert drain(bus) == [(0.0, 0x581, "4300100092010200")]
    assert drain(bus) == []  # the second answer waits for the second request
    bus.send(msg(0x601, "2b17100064000000"))
    assert drain(bus) == [(0.0, 0x581, "6017100000000000"), (0.0, 0x701, "7f")]
    assert bus.report().tx_pending == 1 and not bus.report().identical
    bus.send(msg(0x000, "0100"))
    assert bus.report().identical


def test_an_unsent_request_is_missing_once_time_moves_and_its_answer_then_comes():
    stream = [tx(0, 0x601, "40"), rx(0, 0x581, "43"), tx(0.004, 0x080), rx(0.004, 0x181, "01")]
    clock = VirtualClock(0.0)
    bus = ReplayBus(stream, clock)
    assert drain(bus) == []
    clock.t = 0.004
    assert drain(bus) == [(0.0, 0x581, "43")]  # request skipped: counted missing
    bus.send(msg(0x080))
    assert drain(bus) == [(0.004, 0x181, "01")]
    r = bus.report()
    assert (r.tx_matched, r.tx_missing, r.rx_delivered) == (1, 1, 2)
    assert r.differences == (TxDifference(0.0, "missing", 0, 0x601, "40", None, None),)


def test_a_changed_payload_is_reported_and_the_rest_still_matches():
    stream = three_ticks(False)
    clock = VirtualClock()
    bus = ReplayBus(stream, clock)
    for k, t in enumerate(T):
        clock.t = t
        drain(bus)
        bus.send(msg(0x201, "ff00ff" if k == 1 else f"0f00{k:02x}"))
        bus.send(msg(0x080))
    r = bus.report()
    assert (r.tx_matched, r.tx_differing, r.tx_missing, r.tx_extra) == (5, 1, 0, 0)
    assert r.rx_delivered == 4 and not r.identical
    d = r.differences[0]
    assert d == TxDifference(0.004, "changed", 4, 0x201, "0f0001", 0x201, "ff00ff")
    assert str(d) == "t=0.004000 changed: recorded 0x201 [0f0001], replayed 0x201 [ff00ff]"
    assert r.summary().splitlines() == [
        "replay at t=0.008000: rx 4/4 delivered, tx 5/6 matched, 1 changed, 0 missing, 0 extra",
        "  t=0.004000 changed: recorded 0x201 [0f0001], replayed 0x201 [ff00ff]"]


def test_missing_and_extra_sends_are_counted_and_later_frames_match():
    t = [0.0, 0.004, 0.008, 0.012]
    stream = []
    for k, tk in enumerate(t):
        if k:
            stream.append(rx(t[k - 1], 0x181, f"{k:02x}"))
        stream += [tx(tk, 0x201, "01"), tx(tk, 0x202, "02"), tx(tk, 0x080)]
    clock = VirtualClock()
    bus = ReplayBus(stream, clock, max_differences=3)
    got = []
    for k, tk in enumerate(t):
        clock.t = tk
        got += drain(bus)
        if k == 1:
            bus.send(msg(0x202, "02"))  # 0x201 skipped: missing (found 0x202 a frame ahead)
            bus.send(msg(0x7E5, "aa"))  # nothing like it recorded: extra
            bus.send(msg(0x080))
        elif k == 2:
            bus.send(msg(0x201, "01"))
            bus.send(msg(0x202, "02"))  # no SYNC: missing once the next tick comes
        else:
            for fid, data in ((0x201, "01"), (0x202, "02"), (0x080, "")):
                bus.send(msg(fid, data))
    bus.send(msg(0x080))  # after everything recorded: extra
    assert got == [(0.0, 0x181, "01"), (0.004, 0x181, "02"), (0.008, 0x181, "03")]
    r = bus.report()
    assert (r.tx_total, r.tx_matched, r.tx_differing, r.tx_missing, r.tx_extra) == (12, 10, 0, 2, 2)
    assert r.differences == (  # the first three only
        TxDifference(0.004, "missing", 4, 0x201, "01", None, None),
        TxDifference(0.004, "extra", 6, 0x080, "", 0x7E5, "aa"),
        TxDifference(0.008, "missing", 10, 0x080, "", None, None))
    assert not r.identical and r.rx_delivered == r.rx_total == 3


def test_an_extended_id_is_another_frame():
    bus = ReplayBus([tx(0, 0x201, "01")], VirtualClock())
    bus.send(can.Message(arbitration_id=0x201, data=b"\x01"))  # python-can's default: extended
    (d,) = bus.report().differences
    assert str(d) == "t=0.000000 extra: recorded 0x201 [01], replayed 0x00000201 (extended) [01]"
    bus.send(msg(0x201, "01"))
    assert bus.report().tx_matched == 1


def test_recorded_frames_not_reached_are_reported():
    clock = VirtualClock(0.004)
    bus = ReplayBus(three_ticks(False), clock)
    assert [t for t, _, _ in drain(bus)] == [0.0, 0.0]  # tick 0's sends missing: theirs come
    assert [f.t for f in bus.remaining_rx()] == [0.004, 0.004]  # wait for tick 1's sends
    r = bus.report()
    assert (r.tx_missing, r.tx_pending, r.rx_delivered) == (2, 4, 2)


def test_payloads_of_the_recording_become_frames_and_bad_ones_say_what_is_wrong():
    p = can_frame_payload(0.25, 0x1ABCDEF0, b"\x01\x02", is_extended=True, is_rx=False)
    assert RecordedFrame.from_payload(p) == \
        RecordedFrame(0.25, 0x1ABCDEF0, b"\x01\x02", True, False)
    err = RecordedFrame.from_payload(can_frame_payload(1.0, 0x081, bytes(8)) | {"is_error": True})
    assert err.is_error_frame and err.is_rx
    good = can_frame_payload(0.5, 0x181, b"\x00")
    cases = [
        ({k: v for k, v in good.items() if k != "data"}, "CAN frame payload: missing field 'data'"),
        (good | {"t": float("nan")},
         "CAN frame payload: field 't' must be a finite number, got nan"),
        (good | {"id": 0x800},
         "CAN frame payload at t=0.5: field 'id' must be an integer in [0, 0x7FF], got 2048"),
        (good | {"data": "zz"},
         "CAN frame payload at t=0.5: field 'data' must be hex digits, got 'zz'"),
        (good | {"data": "00" * 65}, "CAN frame payload at t=0.5: 65 data bytes, at most 64"),
        ([1, 2], "CAN frame payload: expected a mapping, got list"),
    ]
    for payload, text in cases:
        with pytest.raises(ValueError) as e:
            RecordedFrame.from_payload(payload)
        assert str(e.value) == text
    with pytest.raises(ValueError, match=r"^replay frame 1 \(id 0x181\): time inf is not finite$"):
        ReplayBus([tx(0, 0x080), rx(float("inf"), 0x181)], VirtualClock())


def test_filters_and_timeouts_never_block():
    clock = VirtualClock(0.0)
    bus = ReplayBus([rx(0, 0x181, "01"), rx(0, 0x701, "05"), rx(0, 0x182, "02")], clock,
                    can_filters=[{"can_id": 0x180, "can_mask": 0x780}])
    assert bus.recv(timeout=None).arbitration_id == 0x181  # None: would wait forever on BusABC
    assert bus.recv(timeout=5.0).arbitration_id == 0x182  # 0x701 filtered out
    assert bus.recv(timeout=5.0) is None


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.integers(0, 3), st.booleans(), st.sampled_from([0x080, 0x181, 0x201]),
                          st.binary(max_size=2)), max_size=25).map(sorted),
       st.lists(st.one_of(st.just("tick"), st.just("recv"),
                          st.tuples(st.sampled_from([0x080, 0x181, 0x201]), st.binary(max_size=2))),
                max_size=40))
def test_any_replay_never_raises_and_every_frame_is_accounted_for(frames, ops):
    stream = [RecordedFrame(k * DT, fid, data, False, is_rx) for k, is_rx, fid, data in frames]
    clock = VirtualClock()
    bus = ReplayBus(stream, clock, lookahead=2)
    delivered = []
    for op in ops:
        if op == "tick":
            clock.t += DT
        elif op == "recv":
            delivered += drain(bus)
        else:
            bus.send(msg(op[0], op[1].hex()))
    r = bus.report()
    assert r.tx_matched + r.tx_differing + r.tx_missing + r.tx_pending == r.tx_total
    assert r.rx_delivered == len(delivered) == r.rx_total - len(bus.remaining_rx())
    assert [d[0] for d in delivered] == sorted(d[0] for d in delivered)
    assert all(t <= clock.t + 1e-9 for t, _, _ in delivered)
    assert len(r.differences) == min(50, r.tx_differing + r.tx_missing + r.tx_extra)


# -- end to end: the real drivers, recorded against the mock, replayed without it -----------
class Tap(can.BusABC):
    """The master's bus, keeping every frame it sends and receives twice: with the
    message's time stamp (what the drivers see) and with the run clock when the master
    saw it (what a listener stamping with the clock records)."""

    channel_info = "tap"

    def __init__(self, bus: can.BusABC, clock: VirtualClock):
        self.bus, self.clock = bus, clock
        self.by_stamp: list[RecordedFrame] = []
        self.by_clock: list[RecordedFrame] = []
        super().__init__(channel="tap")

    def _keep(self, m: can.Message, is_rx: bool) -> None:
        self.by_stamp.append(RecordedFrame.from_message(m, is_rx=is_rx))
        self.by_clock.append(RecordedFrame.from_message(m, t=self.clock(), is_rx=is_rx))

    def _recv_internal(self, timeout):
        m = self.bus.recv(timeout)
        if m is not None:
            self._keep(m, True)
        return m, False

    def send(self, m: can.Message, timeout=None) -> None:
        self.bus.send(m, timeout)
        self._keep(m, False)

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


TICKS = 80  # 0.32 s: start-up, the enable sequence, then torques, valves and grippers


def drive(nodes: CanNodes, clock: VirtualClock, peer, after_tick=None, nudge: int | None = None
          ) -> list[CanMeasurements]:
    """Start-up at t = 0, then TICKS control ticks of a PD law on the measured joints."""
    nodes.start(0.0, mode=Mode.CST, peer=peer)
    out = []
    for k in range(TICKS):
        t = k * DT
        clock.t = t
        m = nodes.poll(t)
        out.append(m)
        tau = 0.8 * (0.1 - m.joints.position) - 0.2 * m.joints.velocity
        if k == nudge:
            tau[1] += 0.5
        nodes.send_joint(JointCommand(t=t, mode=JointMode.TORQUE, torque=tau))
        if k % 25 == 0:
            on = np.full(8, 0.01 * (1 + k // 25))
            nodes.send_valves(ValveCommand(t=t, on_times=on, period=0.1))
        if k == 30:
            nodes.send_grippers(GripperCommand(t=t, close=(True, False)))
        if after_tick is not None:
            after_tick(t)
    return out


@pytest.fixture(scope="module")
def recorded(cfg):
    ch = f"replay-{os.getpid()}-{next(_channels)}"

    def factory() -> can.BusABC:
        return can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)

    plant = FakePlant(effective_joint_inertia(cfg))
    mock = MockCanNetwork(cfg, factory, plant, seed=5)
    clock = VirtualClock()
    tap = Tap(factory(), clock)
    nodes = CanNodes(cfg, CanBus(tap, cfg.can.bitrate, clock))

    def step(t: float) -> None:
        mock.step(t)
        plant.advance(DT)

    meas = drive(nodes, clock, mock.service, step)
    nodes.close()
    mock.close()
    return tap, meas


def replay(cfg, frames: list[RecordedFrame], nudge: int | None = None):
    clock = VirtualClock()
    bus = ReplayBus(frames, clock)
    nodes = CanNodes(cfg, CanBus(bus, cfg.can.bitrate, clock))
    meas = drive(nodes, clock, bus.service, nudge=nudge)
    report = bus.report()
    nodes.close()
    return report, meas, bus


def joints(m: CanMeasurements) -> tuple:
    j = m.joints
    return j.t, tuple(j.position), tuple(j.velocity), tuple(j.torque), tuple(j.valid)


def test_mock_run_replays_identically_through_the_real_drivers(cfg, recorded):
    tap, original = recorded
    assert original[-1].joints.valid.all() and abs(original[-1].joints.position).max() > 1e-3
    n_sdo = sum(f.arbitration_id == 0x581 for f in tap.by_stamp)
    assert n_sdo > 20 and len(tap.by_stamp) > 10 * TICKS
    # through the recording's JSON payloads (`can/frames`) and back: nothing lost
    again = [RecordedFrame.from_payload(plain(can_frame_payload(
        f.t, f.arbitration_id, f.data, is_extended=f.is_extended, is_rx=f.is_rx)))
        for f in tap.by_stamp]
    assert again == tap.by_stamp
    report, meas, bus = replay(cfg, again)
    assert report.identical, report.summary()
    assert report.tx_matched == report.tx_total and report.rx_delivered == report.rx_total
    assert bus.remaining_rx() == []
    assert [joints(m) for m in meas] == [joints(m) for m in original]
    assert [m.gyro for m in meas] == [m.gyro for m in original]
    assert [(m.valves, m.grippers, m.estop) for m in meas] == \
           [(m.valves, m.grippers, m.estop) for m in original]


def test_a_changed_command_in_the_replay_is_reported_at_its_tick(cfg, recorded):
    tap, original = recorded
    report, meas, _ = replay(cfg, tap.by_stamp, nudge=60)
    assert (report.tx_differing, report.tx_missing, report.tx_extra) == (1, 0, 0)
    (d,) = report.differences
    assert (d.t, d.kind, d.recorded_id, d.replayed_id) == (60 * DT, "changed", 0x202, 0x202)
    assert d.recorded_data != d.replayed_data
    # the measurements are the recorded ones: the replay does not simulate the change
    assert [joints(m) for m in meas] == [joints(m) for m in original]


def test_frames_stamped_when_the_master_saw_them_replay_one_tick_later_in_time(cfg, recorded):
    """With the run clock as the RX frames' time (not the time stamp the drivers saw), the
    sends still replay identically, but every sample's time is its receive tick."""
    tap, original = recorded
    report, meas, _ = replay(cfg, tap.by_clock)
    assert report.identical, report.summary()
    assert [joints(m)[1:] for m in meas] == [joints(m)[1:] for m in original]
    shift = {round(a.joints.t - b.joints.t, 9) for a, b in zip(meas, original, strict=True)}
    assert shift == {0.0, DT}  # 0 before the first TPDO (the sample time is then the tick's)
