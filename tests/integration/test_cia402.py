"""Wire-level tests of the CiA 402 master against the mock drives on python-can's virtual bus.

Everything runs in lockstep on a virtual clock (no sleeps, no threads) except
the independent-master test, where canopen's own Notifier thread and the
mock's responder thread are the point. `Rig` and `FakePlant` are shared by
test_can_nodes.py and test_can_bus.py.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import struct

import can
import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.canproto.units import DriveScaling
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanMeasurements, CanNodes
from testbed.drivers.cia402 import PDO_LAYOUT, DriveFault, DriveStartError
from testbed.messages import JointCommand, JointMode
from testbed.mocksim.can_channel import LockstepBus
from testbed.mocksim.can_devices import MockCanNetwork
from testbed.mocksim.cia402_device import effective_joint_inertia

DT = 0.004
_channels = itertools.count()


class FakePlant:
    """Four independent joints, each a double integrator J θ'' = τ; records the other calls."""

    def __init__(self, inertia: np.ndarray | float, base_rate: float = 0.01):
        self.t = 0.0
        self.J = np.broadcast_to(np.asarray(inertia, dtype=float), (4,)).copy()
        self.q = np.zeros(4)
        self.qd = np.zeros(4)
        self.tau = np.zeros(4)
        self.rate = base_rate
        self.valve_calls: list[tuple[float, np.ndarray]] = []
        self.grippers = [False, False]
        self.pressure = 6.0e5

    def joint_state(self):
        return self.q.copy(), self.qd.copy()

    def set_joint_torques(self, tau):
        self.tau = np.array(tau, dtype=float)

    def base_rate(self):
        return self.rate

    def set_valve_command(self, t_start, on_times):
        self.valve_calls.append((t_start, np.array(on_times)))

    def valve_open_mask(self):
        if not self.valve_calls:
            return 0
        t0, on = self.valve_calls[-1]
        return sum(1 << k for k, x in enumerate(on) if self.t - t0 < x)

    def supply_pressure(self):
        return self.pressure

    def set_gripper(self, arm, close):
        self.grippers[arm] = close

    def gripper_state(self):
        """((closed1, closed2), (holding1, holding2)): arm 1 holds what it closes on."""
        return (self.grippers[0], self.grippers[1]), (self.grippers[0], False)

    def advance(self, dt: float, substeps: int = 4) -> None:
        h = dt / substeps
        for _ in range(substeps):  # semi-implicit Euler at 1 kHz
            self.qd += self.tau / self.J * h
            self.q += self.qd * h
        self.t += dt


def zero_torque(t: float, meas: CanMeasurements) -> JointCommand:
    return JointCommand(t=t, mode=JointMode.TORQUE, torque=np.zeros(4))


class Rig:
    """Master (`CanNodes`) + mock (`MockCanNetwork`) + fake plant on a fresh virtual channel."""

    def __init__(self, cfg, *, log_path=None, seed: int = 0, inertia=None, lockstep: bool = False,
                 channel: str | None = None):
        """python-can's virtual interface, or with `lockstep` the mock's own channel (what
        `testbed sim` runs on); `channel` names it (by default a fresh name)."""
        self.cfg = cfg
        ch = channel or f"tb-{os.getpid()}-{next(_channels)}"
        self.factory = (lambda: LockstepBus(ch)) if lockstep else \
            (lambda: can.Bus(interface="virtual", channel=ch, preserve_timestamps=True))
        self.channel = ch
        # by default the inertias the mock drives are tuned on (free-floating, nominal pose)
        self.plant = FakePlant(effective_joint_inertia(cfg) if inertia is None else inertia)
        self.mock = MockCanNetwork(cfg, self.factory, self.plant, seed)
        self.clock = VirtualClock()
        self.bus = CanBus(self.factory, cfg.can.bitrate, self.clock, log_path=log_path)
        self.nodes = CanNodes(cfg, self.bus)
        self.k = 0
        self.meas: CanMeasurements | None = None

    @property
    def t(self) -> float:
        return self.k * DT

    def start(self, mode: Mode = Mode.CST, enable: bool = True, **kw) -> None:
        self.nodes.start(self.t, mode=mode, peer=self.mock.service, enable=enable, **kw)

    def cycle(self, command=zero_torque, send: bool = True, extra=None) -> CanMeasurements:
        t = self.t
        self.clock.t = t
        self.meas = self.nodes.poll(t)
        if send:
            self.nodes.send_joint(command(t, self.meas))
        if extra is not None:
            extra(t, self.meas)
        self.mock.step(t)
        self.plant.advance(DT)
        self.k += 1
        return self.meas

    def run(self, seconds: float, command=zero_torque, **kw) -> CanMeasurements:
        for _ in range(int(round(seconds / DT))):
            self.cycle(command, **kw)
        return self.meas

    def until(self, pred, max_cycles: int = 100, command=zero_torque, **kw) -> int:
        for n in range(max_cycles):
            self.cycle(command, **kw)
            if pred():
                return n + 1
        raise AssertionError("condition not reached")

    def close(self) -> None:
        self.nodes.close()
        self.mock.close()


@pytest.fixture
def rig(cfg):
    r = Rig(cfg)
    yield r
    r.close()


def states(rig: Rig) -> list[str]:
    return rig.nodes.health().drives.states


# -- start-up ----------------------------------------------------------------------------------
def test_startup_maps_pdos_and_enables_four_drives(rig, cfg):
    rig.start(Mode.CST)
    for d in rig.mock.drives:
        assert d.nmt_state == "OPERATIONAL"
        assert [p.entries for p in (d.tpdos[1], d.tpdos[2])] == [PDO_LAYOUT["tpdo"][1],
                                                                 PDO_LAYOUT["tpdo"][2]]
        assert [p.entries for p in (d.rpdos[1], d.rpdos[2])] == [PDO_LAYOUT["rpdo"][1],
                                                                 PDO_LAYOUT["rpdo"][2]]
        assert set(d.tpdos) == {1, 2} and set(d.rpdos) == {1, 2}  # 3 and 4 left invalid
        assert d._raw(od.PRODUCER_HEARTBEAT) == 100
        assert d._raw(od.CONSUMER_HEARTBEAT, 1) == (od.MASTER_NODE_ID << 16) | 250
        assert (d._raw(od.INTERPOLATION_PERIOD, 1), d._raw(od.INTERPOLATION_PERIOD, 2)) == (4, -3)
        assert d._raw(od.COMM_CYCLE_PERIOD) == 4000
        assert d._raw(od.MAX_TORQUE) == 2000
        assert d.mode is Mode.CST
    # shutdown -> switch on -> enable operation, one SYNC each, watched on the TPDOs
    n = rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=10)
    assert n <= 5
    assert all(d.state is State402.OPERATION_ENABLED for d in rig.mock.drives)
    assert rig.meas.joints.valid.all()


def test_startup_names_a_drive_that_does_not_answer(rig):
    rig.mock.faults.drive_silent("theta2")
    with pytest.raises(DriveStartError, match=r"drive theta2 \(node 2\): read device type "
                                              r"0x1000: No SDO response received"):
        rig.start()


# -- cyclic exchange -----------------------------------------------------------------------------
def _cyclic(rig: Rig, seconds: float) -> None:
    rig.start(Mode.CST)
    rig.run(seconds)
    h = rig.nodes.health()
    n = int(round(seconds / DT))
    assert h.drives.syncs == n
    assert h.drives.missed_tpdo == [0, 0, 0, 0]
    assert h.drives.all_enabled and not any(h.drives.heartbeat_lost)
    assert h.bad_total == 0 and h.bus.tx_dropped == 0
    assert max(h.drives.sample_age) <= DT + 1e-9
    assert h.drives.fault_log == []


def test_cyclic_exchange_60s_at_250hz_zero_missed_tpdos(rig):
    """15,000 cycles of simulated time; about 6 s of wall time here, so it stays in CI."""
    _cyclic(rig, 60.0)


def test_cst_tracks_with_a_pd_law(rig, cfg):
    """CST: the test's PD law on the measured joints drives the fake plant to the targets."""
    rig.start(Mode.CST)
    target = np.array([0.3, -0.2, 0.5, -0.4])
    kp, kd = 4.0, 1.2

    def law(t, m):
        tau = kp * (target - m.joints.position) - kd * m.joints.velocity
        return JointCommand(t=t, mode=JointMode.TORQUE, torque=np.where(m.joints.valid, tau, 0))

    m = rig.run(4.0, law)
    assert np.abs(m.joints.position - target).max() < 2e-3
    assert np.abs(rig.plant.q - target).max() < 2e-3
    # torque actual (0x6077) is what the drive applied, in the master's units
    np.testing.assert_allclose(m.joints.torque, rig.plant.tau, atol=5e-3)


def test_csp_tracks_with_torque_feed_forward(rig):
    """CSP: the drive's own loop follows a sinusoid, the feed-forward J θ'' via 0x60B2."""
    rig.start(Mode.CSP)
    J, w, a = rig.plant.J, 2.0, 0.3
    errs = []

    def ref(t, m):
        pos = a * np.sin(w * t + np.arange(4))
        ff = -J * w * w * pos
        errs.append(np.abs(m.joints.position - a * np.sin(w * m.joints.t + np.arange(4))).max())
        return JointCommand(t=t, mode=JointMode.POSITION, torque=ff, position=pos)

    rig.run(4.0, ref)
    assert [d.mode for d in rig.mock.drives] == [Mode.CSP] * 4
    assert max(errs[-250:]) < 0.01  # rad, after the transient
    # without the feed-forward the same loop lags more
    assert max(errs[-250:]) < 0.5 * _csp_error_without_ff(rig.cfg)


def _csp_error_without_ff(cfg) -> float:
    r = Rig(cfg)
    try:
        r.start(Mode.CSP)
        w, a = 2.0, 0.3
        errs = []

        def ref(t, m):
            errs.append(np.abs(m.joints.position - a * np.sin(w * m.joints.t + np.arange(4))).max())
            return JointCommand(t=t, mode=JointMode.POSITION, torque=np.zeros(4),
                                position=a * np.sin(w * t + np.arange(4)))

        r.run(4.0, ref)
        return max(errs[-250:])
    finally:
        r.close()


def test_torque_is_limited_and_quantised(rig, cfg):
    rig.start(Mode.CST)
    rig.run(0.04)
    big = JointCommand(t=0, mode=JointMode.TORQUE, torque=np.array([50.0, -50.0, 1e-4, np.nan]))
    rig.cycle(lambda t, m: JointCommand(t=t, mode=big.mode, torque=big.torque))
    rig.cycle()
    # max 10 N m at the joint; 0.1 mN m is below one per-mille step; NaN never reaches the wire
    np.testing.assert_allclose(rig.plant.tau, 0.0)  # zero command in the last cycle
    rig.cycle(lambda t, m: JointCommand(t=t, mode=big.mode, torque=big.torque))
    rig.cycle(lambda t, m: JointCommand(t=t, mode=big.mode, torque=big.torque))
    np.testing.assert_allclose(rig.plant.tau, [10.0, -10.0, 0.0, 0.0])
    # encoder: counts at the motor, 409600 per joint revolution
    rig.plant.q[:] = [1e-6, 2 * math.pi / 409600 * 0.6, 1.0, -1.0]
    rig.cycle(lambda t, m: JointCommand(t=t, mode=JointMode.TORQUE, torque=np.zeros(4)))
    m = rig.cycle()
    step = 2 * math.pi / (100 * 4096)
    assert m.joints.position[0] == 0.0 and m.joints.position[1] == pytest.approx(step)
    assert np.abs(m.joints.position[2:] - rig.plant.q[2:]).max() <= step / 2


# -- supervision and faults ----------------------------------------------------------------------
def test_heartbeat_loss_detected_within_two_periods(rig, cfg):
    rig.start()
    rig.run(1.03)
    period = cfg.drive_timing.heartbeat_period
    t_last = rig.nodes.drives.drives[2].hb_t
    rig.mock.faults.drive_silent("theta1p")
    t_silent = rig.t
    while not rig.nodes.health().drives.heartbeat_lost[2]:
        rig.cycle()
        assert rig.t - t_silent < 1.0
    t_detect = rig.t - DT  # the poll of the previous cycle saw it
    faults = rig.nodes.new_faults()
    assert [(f.joint, f.kind) for f in faults] == [("theta1p", "heartbeat")]
    # the first heartbeat missed was due at t_last + period
    assert t_detect - (t_last + period) <= 2 * period
    assert t_detect - t_silent <= 2 * period + period
    m = rig.cycle()
    assert list(m.joints.valid) == [True, True, False, True]
    assert rig.nodes.health().drives.heartbeat_lost == [False, False, True, False]


def test_emcy_gives_a_typed_fault_and_fault_reset_brings_the_drive_back(rig):
    rig.start()
    rig.run(0.1)
    rig.mock.faults.drive_fault("theta2", 0x2310)
    rig.cycle()
    m = rig.cycle()
    faults = rig.nodes.new_faults()
    assert len(faults) == 1
    f = faults[0]
    assert isinstance(f, DriveFault)
    assert (f.joint, f.node_id, f.kind, f.code) == ("theta2", 2, "emcy", 0x2310)
    assert f.register & od.ERR_REG_CURRENT and f.text == "continuous over-current"
    assert str(f) == "theta2 (node 2) emcy 0x2310: continuous over-current"
    assert states(rig)[1] == "FAULT"
    assert list(m.joints.valid) == [True, False, True, True]
    assert rig.mock.drives[1].torque == 0.0
    assert rig.nodes.health().drives.active_faults[1] == f
    # fault reset: 0x0000, then the 0x0080 edge, then the enable sequence again
    rig.nodes.fault_reset("theta2")
    n = rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=20)
    assert n <= 8
    h = rig.nodes.health().drives
    assert h.active_faults == [None] * 4 and h.fault_log == [f]
    assert rig.mock.drives[1].error_code == 0
    assert rig.cycle().joints.valid.all()



def test_a_drive_faulted_before_start_up_is_named_and_not_reset(rig):
    """A fault latched before this run is shown with its error code; start-up stops, nothing reset."""
    rig.mock.faults.drive_fault("theta2", 0x2310)
    with pytest.raises(DriveStartError, match=r"^drive theta2 \(node 2\): in FAULT at start-up: error 0x2310 "
                                              r"continuous over-current \(0x603F\); reset it with --reset-faults"):
        rig.start()
    assert rig.mock.drives[1].state is State402.FAULT and rig.mock.drives[1].error_code == 0x2310
    assert rig.nodes.drives.startup_resets == []


def test_the_operators_fault_reset_ends_in_an_outcome_cleared(rig):
    rig.start()
    rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=20)
    rig.mock.faults.drive_fault("theta2", 0x2310)
    rig.run(0.02)
    assert rig.nodes.reset_fault(rig.t) == ("theta2",)  # the drive in fault, no other
    n = rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=20)
    assert n <= 8
    rig.cycle()
    (o,) = rig.nodes.drives.new_reset_outcomes()
    assert o.cleared and (o.joint, o.node_id) == ("theta2", 2) and o.fault.code == 0x2310
    assert str(o) == "theta2 (node 2): fault reset cleared (theta2 (node 2) emcy 0x2310: continuous over-current)"
    assert rig.nodes.health().drives.active_faults == [None] * 4
    assert rig.nodes.reset_fault(rig.t) == ()  # nothing left to reset


def test_a_fault_reset_that_leaves_the_drive_in_fault_says_so_and_stops_resetting(rig):
    """The cause persists (the drive refuses transition 15): within the reset timeout the
    outcome names the drive and its EMCY, the fault stays latched, and the master stops sending
    reset edges (no silent retry)."""
    rig.start()
    rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=20)
    rig.mock.faults.drive_fault("theta1p", 0x2310, persistent=True)
    rig.run(0.02)
    rig.nodes.new_faults()
    t0 = rig.t
    assert rig.nodes.reset_fault(t0, "theta1p") == ("theta1p",)
    outcomes = []
    rig.until(lambda: bool(outcomes.extend(rig.nodes.drives.new_reset_outcomes()) or outcomes), max_cycles=60)
    (o,) = outcomes
    assert not o.cleared and rig.t - t0 <= rig.nodes.drives.reset_timeout + 2 * DT
    assert str(o) == ("theta1p (node 3): fault reset still in FAULT "
                      "(theta1p (node 3) emcy 0x2310: continuous over-current)")
    assert str(rig.nodes.health().drives.active_faults[2]) == "theta1p (node 3) emcy 0x2310: continuous over-current"
    edges = rig.mock.drives[2]
    rig.run(0.2)
    assert states(rig)[2] == "FAULT" and edges.controlword & od.CW_FAULT_RESET == 0
    assert rig.nodes.drives.new_reset_outcomes() == []


def test_a_drive_faulted_before_start_up_gets_one_reset_and_enables(rig):
    """A fault latched before this run (e.g. the last run's) is reset once when asked (--reset-faults)."""
    rig.mock.faults.drive_fault("theta2", 0x2310)  # the cause is gone: the fault is only latched
    assert rig.mock.drives[1].state is State402.FAULT
    rig.start(reset_faults=True)
    n = rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=40)
    assert n <= 16
    drives = rig.nodes.drives
    assert [(f.joint, f.node_id) for f in drives.startup_resets] == [("theta2", 2)]
    assert drives.startup_resets[0] in rig.nodes.health().drives.fault_log  # the operator still sees it
    assert rig.nodes.health().drives.active_faults == [None] * 4
    assert rig.mock.drives[1].error_code == 0


def test_a_fault_that_comes_back_at_start_up_stays_latched(rig):
    """One reset only: a drive that faults again (its cause persists) stays in FAULT, named."""
    rig.mock.faults.drive_fault("theta2", 0x2310)

    def cause_persists(t, meas):
        if rig.mock.drives[1].state is not State402.FAULT:
            rig.mock.faults.drive_fault("theta2", 0x2310)

    rig.start(reset_faults=True)
    rig.run(0.5, extra=cause_persists)
    h = rig.nodes.health().drives
    assert len(rig.nodes.drives.startup_resets) == 1
    assert states(rig)[1] == "FAULT" and not h.all_enabled
    assert str(h.active_faults[1]) == "theta2 (node 2) emcy 0x2310: continuous over-current"


def test_a_fault_after_the_first_enable_is_not_reset_by_the_master(rig):
    rig.start()
    rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=20)
    rig.mock.faults.drive_fault("theta1", 0x2310)
    rig.run(0.5)
    assert states(rig)[0] == "FAULT"
    assert rig.nodes.drives.startup_resets == []
    assert rig.nodes.health().drives.active_faults[0] is not None

def test_quick_stop_holds_position_and_re_enables(rig):
    rig.start()
    rig.run(0.1)
    push = lambda t, m: JointCommand(t=t, mode=JointMode.TORQUE, torque=np.full(4, 0.5))  # noqa: E731
    rig.run(0.2, push)
    hold = lambda t, m: JointCommand(t=t, mode=JointMode.HOLD, torque=np.zeros(4))  # noqa: E731
    rig.until(lambda: set(states(rig)) == {"QUICK STOP ACTIVE"}, max_cycles=5, command=hold)
    rig.run(1.5, hold)
    q_hold = rig.plant.q.copy()
    rig.run(0.5, hold)
    assert np.abs(rig.plant.q - q_hold).max() < 1e-3 and np.abs(rig.plant.qd).max() < 1e-2
    rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=5, command=push)
    # quick_stop() latches: torque commands stay held until enable()
    rig.nodes.quick_stop()
    rig.run(0.1, push)
    assert set(states(rig)) == {"QUICK STOP ACTIVE"}
    rig.nodes.drives.enable()
    rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=5, command=push)


def test_drive_watchdogs_fault_when_the_master_stops(rig):
    rig.start()
    rig.run(0.1)
    rig.run(0.02, send=False)  # no RPDO, no SYNC, no master heartbeat for 5 cycles
    codes = {d.error_code for d in rig.mock.drives}
    assert codes == {0x8250}  # RPDO timeout after 3 communication cycles
    assert all(d.torque == 0.0 for d in rig.mock.drives)
    rig.cycle()
    assert {f.code for f in rig.nodes.new_faults()} == {0x8250}
    assert {f.text for f in rig.nodes.health().drives.active_faults} == {
        "RPDO timeout: no command from the master"}


def test_master_heartbeat_consumed_by_the_drives(rig, cfg):
    rig.start()
    rig.run(0.2)
    # keep the RPDOs and SYNC, but lose the master's heartbeat frames
    rig.nodes.drives.heartbeat.next_due = math.inf
    rig.run(cfg.drive_timing.heartbeat_consumer + 0.1)
    assert {d.error_code for d in rig.mock.drives} == {0x8130}


def test_bootup_after_a_drive_reset_is_a_fault(rig):
    rig.start()
    rig.run(0.05)
    rig.nodes.drives.network.nmt.send_command(0x81)  # reset node (all): drives boot again
    rig.run(0.02)
    assert {f.kind for f in rig.nodes.new_faults()} == {"bootup"}
    assert not rig.meas.joints.valid.any()


def test_mock_rejects_bad_pdo_mapping_over_sdo(rig):
    """The mock drive honours CiA 301: PDO must be invalid to remap; unmappable objects abort."""
    rig.start(enable=False)
    sdo = rig.nodes.drives.drives[0].node.sdo
    rig.nodes.drives.network.after_send = rig.mock.service
    rig.nodes.drives.bus.set_direct_handler(None)
    try:
        def pump():
            rig.mock.service()
            for msg in rig.bus.receive():
                rig.nodes.drives.feed(msg)
        rig.nodes.drives.network.after_send = pump
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[od.TPDO_MAP][1].raw = od.mapping_entry(od.STATUSWORD, 0, 16)  # PDO is valid
        assert e.value.code == od.ABORT_STATE
        sdo[od.TPDO_COM + 2][1].raw = od.PDO_NOT_VALID | 0x381
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[od.TPDO_MAP + 2][1].raw = od.mapping_entry(od.QUICK_STOP_OPTION, 0, 16)
        assert e.value.code == od.ABORT_CANNOT_MAP
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[od.MODES_OF_OPERATION].raw = 3
        assert e.value.code == od.ABORT_VALUE_RANGE
    finally:
        rig.nodes.drives.network.after_send = None


# -- an independent master: canopen's own RemoteNode / BaseNode402 ----------------------------
def test_mock_answers_canopens_own_basenode402(cfg, caplog):
    caplog.set_level(logging.ERROR, logger="canopen")  # its "fallback to SDO" warnings
    plant = FakePlant(0.1)
    ch = f"tb-ind-{os.getpid()}-{next(_channels)}"
    mock = MockCanNetwork(cfg, lambda: can.Bus(interface="virtual", channel=ch,
                                               preserve_timestamps=True), plant, seed=0)
    network = canopen.Network()
    network.connect(interface="virtual", channel=ch)
    try:
        node = BaseNode402(1, od.drive_object_dictionary(1))
        network.add_node(node)
        with mock.serve():
            # SDO reads and writes
            assert node.sdo[od.DEVICE_TYPE].raw & 0xFFFF == 402
            assert node.sdo[od.IDENTITY][4].raw == 1
            node.sdo[od.MODES_OF_OPERATION].raw = int(Mode.CSP)
            assert node.sdo[od.MODES_DISPLAY].raw == int(Mode.CSP)
            node.sdo[od.PRODUCER_HEARTBEAT].raw = 50
            assert node.sdo[od.PRODUCER_HEARTBEAT].raw == 50
            with pytest.raises(canopen.SdoAbortedError) as e:
                node.sdo.upload(0x2345, 0)
            assert e.value.code == 0x06020000
            # PDO configuration read back by the library's own PDO code
            node.tpdo.read()
            assert not any(m.enabled for m in node.tpdo.values())
            # NMT: the heartbeat (50 ms) reports the state the library commanded
            node.nmt.state = "PRE-OPERATIONAL"
            assert node.nmt.wait_for_heartbeat(timeout=2.0) == "PRE-OPERATIONAL"
            node.nmt.state = "OPERATIONAL"
            node.nmt.wait_for_heartbeat(timeout=2.0)
            assert node.nmt.wait_for_heartbeat(timeout=2.0) == "OPERATIONAL"
            assert mock.drives[0].nmt_state == "OPERATIONAL"
            # the 402 state machine through the library's transitions (statusword over SDO)
            node.setup_402_state_machine(read_pdos=False)
            assert node.state == "SWITCH ON DISABLED"
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
            assert mock.drives[0].state is State402.OPERATION_ENABLED
            node.state = "QUICK STOP ACTIVE"
            assert mock.drives[0].state is State402.QUICK_STOP_ACTIVE
            node.state = "SWITCH ON DISABLED"
            assert mock.drives[0].state is State402.SWITCH_ON_DISABLED
            with mock._lock:  # the responder thread owns the mock meanwhile
                mock.faults.drive_fault(0, 0x4310)
            assert node.is_faulted()  # the SDO answer comes after the EMCY on the wire
            emcy = node.emcy.active[-1]
            assert emcy.code == 0x4310 and emcy.register & od.ERR_REG_TEMPERATURE
            node.reset_from_fault()
            assert node.state == "OPERATION ENABLED"
    finally:
        network.disconnect()
        mock.close()


def test_pdo_struct_checks_the_mapping(cfg):
    dic = od.drive_object_dictionary(1)
    s = od.pdo_struct(dic, PDO_LAYOUT["tpdo"][1])
    assert s.size == 8 and s.format == "<Hih"
    with pytest.raises(ValueError, match=r"object 0x605A:00 \(Quick stop option code\) cannot "
                                         r"be mapped"):
        od.pdo_struct(dic, [(od.QUICK_STOP_OPTION, 0, 16)])
    with pytest.raises(ValueError, match="PDO of 72 bits exceeds 64"):
        od.pdo_struct(dic, [(od.POSITION_ACTUAL, 0, 32)] * 2 + [(od.MODES_DISPLAY, 0, 8)])
    with pytest.raises(ValueError, match=r"0x6064:00 \(Position actual value\) mapped with 16 "
                                         r"bits, its type has 32"):
        od.pdo_struct(dic, [(od.POSITION_ACTUAL, 0, 16)])
    assert struct.calcsize(s.format) == 8


def test_dictionary_exports_as_an_eds_that_reads_back(tmp_path):
    path = str(tmp_path / "drive.eds")
    od.write_eds(path, node_id=3)
    back = canopen.objectdictionary.import_od(path, node_id=3)
    assert back[od.STATUSWORD].name == "Statusword" and back[od.POSITION_ACTUAL].pdo_mappable
    assert back[od.TPDO_COM][1].default == od.PDO_NOT_VALID | 0x183
    assert od.pdo_struct(back, PDO_LAYOUT["tpdo"][1]).format == "<Hih"


def test_drive_scaling_from_config(cfg):
    sc = DriveScaling.from_config(cfg.drives[0])
    assert sc.counts(2 * math.pi) == 409600
    assert sc.angle(409600) == pytest.approx(2 * math.pi)
    assert sc.permille(5.0) == 1000 and sc.permille(-12.0) == -2000
    assert sc.torque(2000) == pytest.approx(10.0)
    assert sc.rate(sc.velocity(0.5)) == pytest.approx(0.5, abs=1e-4)


def test_startup_on_a_notifier_bus_as_on_hardware(cfg):
    """Hardware path: no peer; the notifier thread hands SDO answers straight to canopen."""
    plant = FakePlant(0.1)
    ch = f"tb-hw-{os.getpid()}-{next(_channels)}"

    def factory():
        return can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)

    mock = MockCanNetwork(cfg, factory, plant, seed=0)
    bus = CanBus(factory, cfg.can.bitrate, VirtualClock(), use_notifier=True)
    nodes = CanNodes(cfg, bus)
    try:
        assert bus.threaded
        with mock.serve():
            nodes.start(0.0, mode=Mode.CSP)
        assert all(d.nmt_state == "OPERATIONAL" and d.mode is Mode.CSP for d in mock.drives)
        assert [d.tpdos[1].entries for d in mock.drives] == [PDO_LAYOUT["tpdo"][1]] * 4
    finally:
        nodes.close()
        mock.close()


def test_startup_on_a_lockstep_bus_needs_a_peer(rig):
    with pytest.raises(ValueError, match="start-up on a lockstep bus needs a peer"):
        rig.nodes.start(0.0)
