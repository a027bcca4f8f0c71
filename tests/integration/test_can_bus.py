"""The bus layer: CAN logs, ENOBUFS retry, bus-off and error-passive, notifier, load."""

from __future__ import annotations

import errno
import threading

import can
import cantools
import numpy as np
import pytest
from test_cia402 import DT, FakePlant, Rig

from testbed.canproto.dbc import load_dbc
from testbed.canproto.frames import frame_bits
from testbed.canproto.od import Mode
from testbed.config import with_overrides
from testbed.drivers.bus import (
    ACTIVE,
    BUS_OFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    FAILED,
    PASSIVE,
    CanBus,
    VirtualClock,
)
from testbed.drivers.canio import CanNodes
from testbed.messages import JointCommand, JointMode, ValveCommand
from testbed.mocksim.can_channel import LockstepBus
from testbed.mocksim.can_devices import MockCanNetwork


# -- CAN log ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc"])
def test_can_log_reads_back_with_logreader_and_decodes_with_the_dbc(cfg, tmp_path, suffix):
    path = tmp_path / f"run{suffix}"
    r = Rig(cfg, log_path=path)
    try:
        r.start()

        def valves(t, m):
            if round(t / DT) % 25 == 0:
                r.nodes.send_valves(ValveCommand(t=t, on_times=np.full(8, 0.02), period=0.1))

        r.run(0.5, extra=valves)
        syncs = r.nodes.health().drives.syncs
    finally:
        r.close()
    frames = list(can.LogReader(str(path)))
    db: cantools.database.can.Database = load_dbc(cfg)
    assert sum(1 for f in frames if f.arbitration_id == 0x080 and f.dlc == 0) == syncs == 125
    ts = np.array([f.timestamp for f in frames])
    assert ts.min() >= 0.0 and ts.max() <= 0.5 and np.all(np.diff(ts) >= -1e-6)  # run's clock
    imu = [db.decode_message(f.arbitration_id, f.data) for f in frames
           if f.arbitration_id == cfg.imu.can_id]
    assert len(imu) >= 95 and abs(np.mean([v["RATE_Z"] for v in imu]) - 0.01) < 0.002
    cmds = [db.decode_message(f.arbitration_id, f.data) for f in frames
            if f.arbitration_id == 0x210]
    assert len(cmds) == 5 and all(c["ON_TIME_3"] == 20 for c in cmds)
    assert [c["ALIVE"] for c in cmds] == [1, 2, 3, 4, 5]
    status = [db.decode_message(f.arbitration_id, f.data) for f in frames
              if f.arbitration_id == 0x290]
    assert status and status[-1]["SUPPLY_PRESSURE"] == pytest.approx(6.0e5, abs=20)


def test_one_seed_gives_one_run_bit_for_bit(cfg, tmp_path):
    """Lockstep on the virtual clock: two runs with one seed write identical CAN logs."""
    logs = []
    for run in range(2):
        path = tmp_path / f"run{run}.log"
        r = Rig(cfg, log_path=path, seed=11)
        try:
            r.start(Mode.CSP)
            r.run(0.3, lambda t, m: JointCommand(t=t, mode=JointMode.POSITION,
                                                 torque=np.zeros(4), position=np.full(4, 0.1)))
        finally:
            r.close()
        # (time) channel id#data direction: the channel name is the test's own
        logs.append([(f[0], f[2], f[3:]) for f in
                     (line.split() for line in path.read_text().splitlines())])
    assert len(logs[0]) > 1000 and logs[0] == logs[1]
    assert {f[2][0] for f in logs[0]} == {"T", "R"}  # master's frames logged as transmitted


def _frames(path) -> list[tuple]:
    return [(f.timestamp, f.arbitration_id, f.dlc, bytes(f.data), f.is_rx, f.is_error_frame,
             f.is_remote_frame, f.is_extended_id) for f in can.LogReader(str(path))]


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc"])
def test_the_mocks_channel_writes_the_virtual_interfaces_can_log(cfg, tmp_path, suffix):
    """The same run on python-can's virtual interface and on the mock's channel (no copy per
    frame): every frame, both ways, with its time, direction and bytes, the same."""
    paths = []
    for lockstep in (False, True):
        path = tmp_path / f"{'lockstep' if lockstep else 'virtual'}{suffix}"
        r = Rig(cfg, log_path=path, seed=3, lockstep=lockstep, channel=f"same-{suffix}")
        try:
            r.start(Mode.CSP)

            def extra(t, m, r=r):
                k = round(t / DT)
                if k % 25 == 0:
                    r.nodes.send_valves(ValveCommand(t=t, on_times=np.full(8, 0.01 * (k % 3)), period=0.1))
                if k == 40:
                    r.mock.faults.drive_fault(2)  # an EMCY and a latched fault on the wire
                    r.mock.faults.corrupt("truncate", ids=[cfg.imu.can_id])

            r.run(0.4, lambda t, m: JointCommand(t=t, mode=JointMode.POSITION, torque=np.zeros(4),
                                                 position=np.full(4, 0.05)), extra=extra)
        finally:
            r.close()
        paths.append(path)
    virtual, lockstep = (_frames(p) for p in paths)
    assert len(virtual) > 1000 and lockstep == virtual
    assert {f[4] for f in virtual} == {True, False}
    if suffix == ".log":  # candump text: byte for byte, the received frames' channel name too
        assert paths[1].read_bytes() == paths[0].read_bytes()


def test_the_mocks_channel_hands_each_frame_over_as_the_one_object():
    a, b, c = (LockstepBus("one-object") for _ in range(3))
    other = can.Bus(interface="virtual", channel="one-object")  # python-can's own: another bus
    try:
        m = can.Message(arbitration_id=0x181, data=b"\x01\x02", timestamp=1.25, is_rx=False)
        a.send(m)
        assert b.recv(timeout=0) is m and c.recv(timeout=0) is m  # no copy
        assert (m.is_rx, m.channel, m.timestamp) == (True, "one-object", 1.25)  # as virtual marks it
        assert a.recv(timeout=0) is None and other.recv(timeout=0) is None
        b.set_filters([{"can_id": 0x181, "can_mask": 0x7FF}])
        a.send(can.Message(arbitration_id=0x182))
        a.send(can.Message(arbitration_id=0x181, data=b"\x07"))
        assert bytes(b.recv(timeout=0).data) == b"\x07" and b.recv(timeout=0) is None
        assert [c.recv(timeout=0).arbitration_id for _ in range(2)] == [0x182, 0x181]
        # a responder thread's blocking receive: woken by a send from another thread
        got = []
        th = threading.Thread(target=lambda: got.append(c.recv(timeout=5.0)))
        th.start()
        a.send(can.Message(arbitration_id=0x700, data=b"\x05"))
        th.join(timeout=10.0)
        assert [x.arbitration_id for x in got] == [0x700] and c.recv(timeout=0.001) is None
        a.shutdown()
        with pytest.raises(can.CanOperationError, match="closed bus"):
            a.send(m)
    finally:
        for bus in (a, b, c, other):
            bus.shutdown()


def test_the_mocks_channel_echoes_a_bus_its_own_frames_only_when_asked():
    a, b = LockstepBus("echo", receive_own_messages=True), LockstepBus("echo")
    try:
        m = can.Message(arbitration_id=0x123, data=b"\x01", is_rx=False)
        a.send(m)
        own = a.recv(timeout=0)
        assert own is not m and own.is_rx is False and bytes(own.data) == b"\x01"
        assert b.recv(timeout=0) is m and m.is_rx is True
        b.send(can.Message(arbitration_id=0x124))
        assert b.recv(timeout=0) is None and a.recv(timeout=0).arbitration_id == 0x124
    finally:
        a.shutdown()
        b.shutdown()


def test_can_log_with_an_unsupported_suffix_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"CAN log '.*run\.mf4': unsupported suffix '\.mf4', "
                                         r"use one of \.log, \.blf, \.asc"):
        CanBus(can.Bus(interface="virtual", channel="unused"), 1_000_000, VirtualClock(),
               log_path=tmp_path / "run.mf4")


# -- send path ---------------------------------------------------------------------------------------
class FlakyBus(can.BusABC):
    """A bus whose transmit queue is full (ENOBUFS) for the first `full` sends."""

    def __init__(self, full: int):
        super().__init__(channel="flaky")
        self.full = full
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        if self.full > 0:
            self.full -= 1
            raise can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS)
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_enobufs_is_retried_a_bounded_number_of_times():
    slept: list[float] = []
    bus = CanBus(FlakyBus(full=2), 1_000_000, VirtualClock(1.5), retry_sleep=slept.append)
    assert bus.send_frame(0x123, b"\x01")
    h = bus.health()
    assert (h.tx_frames, h.tx_retries, h.tx_dropped) == (1, 2, 0)
    assert slept == [0.0002, 0.0004] and bus.bus.sent[0].timestamp == 1.5
    bus = CanBus(FlakyBus(full=100), 1_000_000, VirtualClock(), retry_sleep=slept.append)
    assert not bus.send_frame(0x123, b"\x01")  # never raises into the loop
    h = bus.health()
    assert (h.tx_frames, h.tx_retries, h.tx_dropped) == (0, 3, 1)
    assert h.last_error == "send 0x123: No buffer space available [Error Code 105]"


# -- bus health ----------------------------------------------------------------------------------------
def test_bus_off_is_detected_and_recovered(cfg):
    r = Rig(cfg)
    try:
        r.start()
        r.run(0.2)
        r.mock.faults.bus_off(0.05)
        r.cycle()
        h = r.bus.health()
        assert h.state == BUS_OFF and h.bus_off_count == 1
        assert h.last_error == "bus-off error frame"
        dropped = h.tx_dropped
        r.cycle()
        assert r.bus.health().tx_dropped > dropped  # no sends while off the bus
        r.run(0.12)
        h = r.bus.health()
        assert h.state == ACTIVE and h.recoveries == 1
        # the drives saw no command for > 3 cycles: their own watchdog faulted them; the
        # EMCYs were lost with the bus, the statusword (and 0x603F in TPDO2) tells
        faults = r.nodes.new_faults()
        assert {(f.kind, f.code) for f in faults} == {("statusword", 0x8250)}
        assert len(faults) == 4
        assert sum(r.nodes.health().drives.missed_tpdo) > 0
        r.nodes.fault_reset()
        r.until(lambda: r.nodes.health().drives.all_enabled, max_cycles=20)
        assert r.cycle().joints.valid.all()
        assert not any(r.nodes.health().drives.heartbeat_lost)
    finally:
        r.close()


def test_error_passive_and_back_from_error_frames():
    ch = "tb-passive"
    bus = CanBus(can.Bus(interface="virtual", channel=ch, preserve_timestamps=True), 1_000_000,
                 VirtualClock())
    peer = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    try:
        peer.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True,
                              data=bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0])))
        assert bus.receive() == []  # error frames are health, not data
        h = bus.health()
        assert (h.state, h.passive_count, h.error_frames) == (PASSIVE, 1, 1)
        assert bus.ok
        peer.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True,
                              data=bytes([0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 0, 0])))
        bus.receive()
        assert bus.health().state == ACTIVE
    finally:
        peer.shutdown()
        bus.close()


class DeadBus(can.BusABC):
    def __init__(self):
        super().__init__(channel="dead")

    def send(self, msg, timeout=None):
        pass

    def _recv_internal(self, timeout):
        raise can.CanOperationError("device unplugged")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_notifier_death_is_reported_then_recovered():
    made: list[DeadBus] = []

    def factory():
        made.append(DeadBus())
        return made[-1]

    clock = VirtualClock()
    bus = CanBus(factory, 1_000_000, clock, use_notifier=True, recovery_time=0.1)
    for th in bus._notifier._readers:  # the reader thread ends with the exception
        th.join(timeout=2.0)
    assert bus.receive() == []
    h = bus.health()
    assert h.state == FAILED and h.last_error == "notifier stopped: device unplugged"
    clock.t = 0.2
    bus.receive()
    assert bus.health().recoveries == 1 and len(made) == 2
    bus.close()


def test_notifier_hands_frames_to_a_direct_handler_during_start_up():
    ch = "tb-notifier"
    bus = CanBus(lambda: can.Bus(interface="virtual", channel=ch), 1_000_000, VirtualClock(3.0),
                 use_notifier=True)
    peer = can.Bus(interface="virtual", channel=ch)
    got: list[can.Message] = []
    seen = threading.Event()

    def handler(msg):
        got.append(msg)
        seen.set()

    try:
        bus.set_direct_handler(handler)
        peer.send(can.Message(arbitration_id=0x581, data=bytes(8)))
        assert seen.wait(timeout=2.0)
        assert got[0].arbitration_id == 0x581 and got[0].timestamp == 3.0  # run's clock
    finally:
        peer.shutdown()
        bus.close()


# -- load --------------------------------------------------------------------------------------------
def test_frame_bits_worst_case_stuffing():
    # Davis et al. (2007): worst case (55 + 10 n) bits for an 11-bit id and n data bytes
    assert [frame_bits(n) for n in range(9)] == [55 + 10 * n for n in range(9)]
    assert frame_bits(8, extended=True) == 160


def test_bus_load_at_250hz_with_four_drives(cfg):
    r = Rig(cfg)
    try:
        r.start()
        r.run(2.1)
        load = r.bus.health().load
    finally:
        r.close()
    per_cycle = frame_bits(0) + 4 * frame_bits(5) + 4 * (frame_bits(8) + frame_bits(7))
    per_s = (250 * per_cycle + 5 * 10 * frame_bits(1) + 200 * frame_bits(8)
             + 50 * frame_bits(6) + 20 * frame_bits(2) + 20 * frame_bits(2))
    assert load == pytest.approx(per_s / cfg.can.bitrate, rel=0.01)
    assert 0.40 < load < 0.43


def test_defaults_from_config_work_together(cfg, tmp_path):
    """CanNodes(cfg) and MockCanNetwork(cfg, None, plant) meet on cfg.can's virtual channel."""
    c = with_overrides(cfg, can={"channel": "tb-defaults"})
    plant = FakePlant(0.1)
    mock = MockCanNetwork(c, None, plant, seed=0)
    nodes = CanNodes(c, log_path=tmp_path / "run.asc")
    try:
        assert not nodes.bus.threaded  # virtual: lockstep
        nodes.start(0.0, peer=mock.service)
        for k in range(10):
            t = k * DT
            nodes.poll(t)
            nodes.send_joint(JointCommand(t=t, mode=JointMode.TORQUE, torque=np.zeros(4)))
            mock.step(t)
        assert nodes.health().drives.all_enabled
    finally:
        nodes.close()
        mock.close()
    assert sum(1 for f in can.LogReader(str(tmp_path / "run.asc")) if f.arbitration_id == 0x80) == 10
