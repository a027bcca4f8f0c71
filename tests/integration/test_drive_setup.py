"""Start-up against a vendor's device description: the EDS, the plan checked before the bus,
read-backs, units, homing, orderly shutdown; the master against both mock drive profiles.

Lockstep on python-can's virtual bus (test_cia402.Rig); the vendor-style EDS is
tests/data/vendor_drive.eds, the file the master and the vendor-profile mock both load.
"""

from __future__ import annotations

import math

import can
import canopen
import numpy as np
import pytest
from drive_helpers import VENDOR_EDS, RigIO, vendor_config, vendor_doc
from test_cia402 import Rig

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.config import ConfigError, load_config, parse_config
from testbed.drivers import bringup
from testbed.drivers.cia402 import DriveStartError, dry_run_plans
from testbed.drivers.drive_setup import PDO_LAYOUT
from testbed.messages import JointCommand, JointMode

JOINTS = ("theta1", "theta2", "theta1p", "theta2p")
Q0 = np.array([1.0, 0.5, 2.0, -0.5])


def _rig(cfg, q0=Q0, **kw) -> Rig:
    rig = Rig(cfg, **kw)
    rig.plant.q[:] = q0
    return rig


def _homed_vendor_rig(cfg, **kw) -> tuple[Rig, RigIO]:
    """The vendor drives zeroed on their current pose (as `testbed home` does), then started."""
    rig = _rig(cfg, **kw)
    io = RigIO(rig)
    rig.start(require_homed=False, homing_offsets=dict(zip(JOINTS, Q0, strict=True)))
    assert bringup.wait_enabled(io)
    assert [r.state for r in bringup.home(io, list(JOINTS))] == ["done"] * 4
    rig.start()
    assert bringup.wait_enabled(io)
    return rig, io


@pytest.fixture
def vendor_cfg(default_doc):
    return vendor_config(default_doc)


# -- the device description ------------------------------------------------------------------
def test_the_vendor_eds_loads_as_a_vendor_writes_it():
    dic = od.load_dictionary(VENDOR_EDS, 3)
    assert dic[od.RATED_TORQUE].access_type == "ro" and dic[od.RATED_TORQUE].default == 60  # mN m
    assert dic[od.TORQUE_ACTUAL].name == "Torque actual value" and dic[od.TORQUE_ACTUAL].pdo_mappable
    assert dic[od.SI_UNIT_VELOCITY].default == 0x00B44700  # rpm
    assert all(len(dic[od.TPDO_MAP + n]) == 9 and len(dic[od.RPDO_MAP + n]) == 9 for n in range(4))  # 8 entries
    assert dic[od.TPDO_COM][1].default == od.PDO_NOT_VALID | 0x183  # $NODEID+0x80000180
    assert dic[od.ABORT_CONNECTION_OPTION].default == 0  # no reaction until written
    assert dic.device_information.vendor_number == 0xE5 and 1_000_000 in dic.device_information.allowed_baudrates
    assert od.pdo_struct(dic, PDO_LAYOUT["tpdo"][1]).format == "<Hih"


def test_a_device_description_that_cannot_be_used_is_named(tmp_path, default_doc):
    xdd = tmp_path / "drive.xdd"
    xdd.write_text("<ISO15745ProfileContainer/>")
    with pytest.raises(od.DictionaryError, match=r"drive\.xdd: an XDD/XDC device description; canopen reads "
                                                 r"EDS and DCF only"):
        od.load_dictionary(xdd, 1)
    bad = tmp_path / "broken.eds"
    bad.write_text("[1000sub1]\nParameterName=x\n")
    with pytest.raises(od.DictionaryError, match=r"broken\.eds: not a valid device description"):
        od.load_dictionary(bad, 1)
    doc = vendor_doc(default_doc)
    doc["drives"][2]["eds"] = "missing.eds"
    with pytest.raises(ConfigError, match=r"drives\[2\]\.eds: no such file: .*missing\.eds"):
        parse_config(doc, "lab.toml", tmp_path)


def test_a_relative_eds_is_taken_from_the_config_files_folder(tmp_path, default_doc):
    (tmp_path / "eds").mkdir()
    (tmp_path / "eds" / "em402.eds").write_text(VENDOR_EDS.read_text())
    doc = vendor_doc(default_doc)
    doc["drives"][0]["eds"] = "eds/em402.eds"
    import tomli_w

    (tmp_path / "lab.toml").write_text(tomli_w.dumps(doc))
    cfg = load_config(tmp_path / "lab.toml")
    assert cfg.drives[0].eds == str((tmp_path / "eds" / "em402.eds").resolve())


# -- the plan, before the bus ------------------------------------------------------------------
def test_a_missing_object_stops_start_up_before_any_write(tmp_path, default_doc):
    """The drive's description lacks 0x6085: start-up names drive, object and file and sends nothing."""
    eds = tmp_path / "no6085.eds"
    text = VENDOR_EDS.read_text()
    start = text.index("[6085]")
    eds.write_text(text[:start] + text[text.index("[", start + 1):])
    cfg = vendor_config(default_doc, theta2={"eds": str(eds)})
    log = tmp_path / "start.log"
    rig = _rig(cfg, log_path=log)
    try:
        with pytest.raises(DriveStartError) as e:
            rig.start()
        assert rig.bus.health().tx_frames == 0  # not even the NMT command
    finally:
        rig.close()
    msg = str(e.value)
    assert msg == (f"drive theta2 (node 2): write 0x6085:00 (drive_safety.quick_stop_deceleration): not in the "
                   f"dictionary in {eds}; if the drive has no such object, add 0x6085 to drives[1].skip")
    assert list(can.LogReader(str(log))) == []
    # the lab's fix: skip it; then that drive starts up (unhomed, so only that is left to say)
    cfg = vendor_config(default_doc, theta2={"eds": str(eds), "skip": [od.QUICK_STOP_DECELERATION]})
    rig = _rig(cfg)
    try:
        with pytest.raises(DriveStartError, match="not homed"):
            rig.start()
    finally:
        rig.close()


def test_writes_to_read_only_objects_and_out_of_range_values_are_refused_before_the_bus(default_doc):
    cfg = vendor_config(default_doc, theta1={"sdo": [[od.RATED_TORQUE, 0, 50]]},
                        theta1p={"sdo": [[od.QUICK_STOP_OPTION, 0, 9]]})
    problems = [p for _, _, ps in dry_run_plans(cfg) for p in ps]
    assert problems == [
        f"drive theta1 (node 1): write 0x6076:00 (drives[0].sdo): Motor rated torque is ro (read-only) in "
        f"{VENDOR_EDS}",
        f"drive theta1p (node 3): write 0x605A:00 (drives[2].sdo): Quick stop option code: value 9 outside [0, 8] "
        f"in {VENDOR_EDS}"]


def test_the_plan_has_every_standard_write_with_its_source_and_skip_and_extra_writes(default_doc):
    cfg = vendor_config(default_doc, theta2p={"skip": [od.ABORT_CONNECTION_OPTION, [od.SOFTWARE_POSITION_LIMIT, 2]],
                                              "sdo": [[0x6007, 0, 2]]})
    plans = {p.joint: (p, dic) for p, dic, problems in dry_run_plans(cfg) if not problems}
    plan, dic = plans["theta1"]
    writes = {(s.index, s.sub): s for s in plan.writes if s.source != "PDO mapping"}
    assert writes[(od.ABORT_CONNECTION_OPTION, 0)].value == 3  # quick stop on master loss
    assert (writes[(od.QUICK_STOP_OPTION, 0)].value, writes[(od.FAULT_REACTION_OPTION, 0)].value) == (6, 2)
    assert writes[(od.MAX_TORQUE, 0)].value == round(1000 * 10.0 / 6.0)  # of the drive's own 6 N m
    assert od.RATED_TORQUE not in {i for i, _ in writes}  # read, never written
    assert writes[(od.MAX_MOTOR_SPEED, 0)].value == round(3.0 * 100 * 60 / (2 * math.pi))  # rpm at the motor
    assert writes[(od.HOMING_METHOD, 0)].value == 37 and writes[(od.POLARITY, 0)].value == 0
    assert plan.name(dic, writes[(od.QUICK_STOP_DECELERATION, 0)]) == "Quick stop deceleration"
    standard = [s for s in plan.writes if s.source not in ("PDO mapping", "homing status")]
    assert (standard[-1].index, standard[-1].value) == (od.MODES_OF_OPERATION, 10)  # the mode last
    assert [(s.index, s.value) for s in plan.writes[-2:]] == [(od.MODES_OF_OPERATION, 6), (od.MODES_OF_OPERATION, 10)]
    p4, _ = plans["theta2p"]
    w4 = [(s.index, s.sub, s.value) for s in p4.writes if s.source != "PDO mapping"]
    assert (od.ABORT_CONNECTION_OPTION, 0, 3) not in w4 and w4[-3] == (0x6007, 0, 2)  # skipped; extra after
    assert (od.SOFTWARE_POSITION_LIMIT, 2) in {(s.index, s.sub) for s in p4.skipped}
    checks = {(s.index, s.sub): s.value for s in p4.steps if s.kind == "check"}
    assert checks[(od.ABORT_CONNECTION_OPTION, 0)] == 2 and checks[(od.SI_UNIT_VELOCITY, 0)] == 0x00B44700


# -- start-up on the vendor profile ----------------------------------------------------------------
def test_the_master_configures_the_vendor_drive_through_its_eds(vendor_cfg):
    rig, io = _homed_vendor_rig(vendor_cfg)
    try:
        for d in rig.mock.drives:
            assert type(d).__name__ == "VendorDrive" and d.nmt_state == "OPERATIONAL"
            assert d._raw(od.ABORT_CONNECTION_OPTION) == 3 and d._raw(od.CONSUMER_HEARTBEAT, 1) == 0x7F00FA
            assert d._raw(od.RATED_TORQUE) == 60  # never written
            assert [p.entries for p in (d.tpdos[1], d.tpdos[2])] == [PDO_LAYOUT["tpdo"][1], PDO_LAYOUT["tpdo"][2]]
        # per-mille of the drive's own 0x6076 x gear: 6 N m; velocity in rpm at the motor
        m = rig.run(0.5, lambda t, m: JointCommand(t, JointMode.TORQUE, np.array([0.12, 0, 0, 0])))
        assert rig.mock.drives[0].target_torque == 20 and rig.plant.tau[0] == pytest.approx(0.12)
        qd = rig.plant.qd[0]
        rpm = 100 * 60 / (2 * math.pi)  # motor rpm per joint rad/s
        assert abs(rig.mock.drives[0].velocity - qd * rpm) <= 0.12 / rig.plant.J[0] * 0.004 * rpm + 1  # its sample
        step = 2 * math.pi / 60 / 100 + 2 * 0.12 / rig.plant.J[0] * 0.004  # 1 rpm, the sample's age (2 ticks)
        assert m.joints.velocity[0] == pytest.approx(qd, abs=step)
        np.testing.assert_allclose(m.joints.position, rig.plant.q, atol=2 * qd * 0.004 + 1e-4)
    finally:
        rig.close()


def test_the_vendor_drive_refuses_a_write_to_its_read_only_rated_torque(vendor_cfg):
    rig, _ = _homed_vendor_rig(vendor_cfg)
    drives = rig.nodes.drives
    try:
        with drives.sdo_session(rig.mock.service), pytest.raises(canopen.SdoAbortedError) as e:
            drives.sdo_write(drives.drive("theta2"), od.RATED_TORQUE, 0, 50)
        assert e.value.code == od.ABORT_READ_ONLY and rig.mock.drives[1]._raw(od.RATED_TORQUE) == 60
    finally:
        rig.close()


def test_start_up_refuses_an_unhomed_incremental_axis_naming_it(vendor_cfg):
    rig = _rig(vendor_cfg)
    try:
        with pytest.raises(DriveStartError) as e:
            rig.start()
        assert str(e.value).startswith("drive theta1 (node 1): not homed (incremental encoder, homing mode manual): "
                                       "run `testbed home theta1`; drive theta2 (node 2): not homed")
        assert all(d.nmt_state == "PRE-OPERATIONAL" for d in rig.mock.drives)  # never started
    finally:
        rig.close()


@pytest.mark.parametrize(("override", "message"), [
    ({"velocity_unit": "counts/s"}, r"drive theta1 \(node 1\): check 0x60A9:00 SI unit velocity reads 11814656 "
                                    r"\(0xB44700\), expected 11862784 \(0xB50300\) for drives\[0\]\.velocity_unit"),
    ({"rated_torque": 5.0}, r"drive theta1 \(node 1\): 0x6076 motor rated torque 60 mN m x torque constant 100 = "
                            r"6 N m at the joint, the config's rated_torque is 5 N m"),
])
def test_a_drive_that_does_not_match_the_config_is_named(default_doc, override, message):
    rig = _rig(vendor_config(default_doc, theta1=override))
    try:
        with pytest.raises(DriveStartError, match=message):
            rig.start(require_homed=False)
    finally:
        rig.close()


def test_a_value_the_drive_does_not_keep_stops_start_up(vendor_cfg):
    rig = _rig(vendor_cfg)
    rig.mock.drives[3].node.add_read_callback(
        lambda index, subindex, od: 7 if index == 0x6085 else None)  # it reads back something else
    try:
        with pytest.raises(DriveStartError, match=r"drive theta2p \(node 4\): check 0x6085:00 Quick stop "
                                                  r"deceleration reads 7 \(0x7\), drive_safety\.quick_stop_deceleration"
                                                  r" wrote 19099: the drive did not keep it"):
            rig.start(require_homed=False)
    finally:
        rig.close()


def test_homing_with_a_method_the_drive_lacks_is_a_homing_error(default_doc):
    cfg = vendor_config(default_doc, theta2={"homing": {"mode": "drive", "method": 19}})
    rig = _rig(cfg)
    io = RigIO(rig)
    try:
        rig.start(require_homed=False)
        assert bringup.wait_enabled(io)
        [r] = bringup.home(io, ["theta2"])
        assert r.state == "error" and "homing error (method 19" in r.detail
        with pytest.raises(DriveStartError, match=r"drive theta2 \(node 2\): not homed"):
            rig.start(require_homed=True)
    finally:
        rig.close()


def test_polarity_and_offset_turn_position_velocity_and_torque_together(default_doc):
    cfg = vendor_config(default_doc, theta1={"polarity": -1, "position_offset": 0.25})
    rig, _ = _homed_vendor_rig(cfg)
    try:
        m = rig.run(0.3, lambda t, m: JointCommand(t, JointMode.TORQUE, np.array([0.12, 0, 0, 0])))
        assert rig.plant.tau[0] == pytest.approx(0.12)  # the joint turns the way it was told
        assert rig.mock.drives[0].target_torque == -20  # the drive's own sign
        assert m.joints.position[0] == pytest.approx(rig.plant.q[0], abs=2 * rig.plant.qd[0] * 0.004 + 1e-4)
        assert np.sign(m.joints.velocity[0]) == np.sign(rig.plant.qd[0]) == 1
        assert np.sign(rig.mock.drives[0].velocity) == -1
    finally:
        rig.close()


# -- orderly shutdown --------------------------------------------------------------------------------
@pytest.mark.parametrize("profile", ["builtin", "vendor"])
def test_orderly_shutdown_quick_stop_disable_pre_operational_and_the_next_start_finds_no_fault(
        tmp_path, default_doc, cfg, profile):
    """After the run: 0x0002, then 0x0000 per drive, NMT pre-operational; the master then goes
    silent for 1 s (the drives' consumer is off) and the next start-up finds no fault."""
    if profile == "vendor":
        c = vendor_config(default_doc, **{j: {"sdo": [[od.ABORT_CONNECTION_OPTION, 0, 1]]} for j in JOINTS})
        rig, io = _homed_vendor_rig(c, log_path=tmp_path / "run.log")
    else:
        rig = _rig(cfg, log_path=tmp_path / "run.log")
        io = RigIO(rig)
        rig.start()
        assert bringup.wait_enabled(io)
    try:
        rig.run(0.2, lambda t, m: JointCommand(t, JointMode.TORQUE, np.full(4, 0.05)))
        n_before = len(rig.nodes.drives.shutdown_log)
        log = bringup.shutdown(io, rig.mock.service)
        assert n_before == 0 and log == ["quick_stop: 4 of 4 drives followed", "disable: 4 of 4 drives followed",
                                         "NMT pre-operational"]
        assert [d.state for d in rig.mock.drives] == [State402.SWITCH_ON_DISABLED] * 4
        assert [d.nmt_state for d in rig.mock.drives] == ["PRE-OPERATIONAL"] * 4
        rig.run(1.0, send=False)  # the master silent for 4 heartbeat consumer times
        assert [d.state for d in rig.mock.drives] == [State402.SWITCH_ON_DISABLED] * 4
        assert [d.error_code for d in rig.mock.drives] == [0] * 4
        rig.start(require_homed=False)  # no FAULT found, no reset needed
        assert bringup.wait_enabled(io) and rig.nodes.drives.startup_resets == []
    finally:
        rig.close()
    frames = [f for f in can.LogReader(str(tmp_path / "run.log"))]
    for d in rig.mock.drives:
        cws = [int.from_bytes(bytes(f.data[:2]), "little") for f in frames
               if f.arbitration_id == od.RPDO_BASE[0] + d.node_id]
        i_qs = max(i for i, w in enumerate(cws[:len(cws) // 2 + 60]) if w == od.CW_QUICK_STOP)
        assert od.CW_QUICK_STOP in cws and cws[i_qs + 1] == od.CW_DISABLE_VOLTAGE
    nmt = [bytes(f.data) for f in frames if f.arbitration_id == od.NMT_ID]
    assert b"\x80\x00" in nmt  # NMT enter pre-operational, broadcast
    sdo_off = [bytes(f.data) for f in frames if od.SDO_RX_BASE < f.arbitration_id <= od.SDO_RX_BASE + 4
               and bytes(f.data) == bytes([0x23, 0x16, 0x10, 0x01, 0, 0, 0, 0])]  # download 0x1016:01 = 0
    assert len(sdo_off) == 4  # 0x1016:01 = 0 to each drive


def test_without_the_shutdown_a_vendor_drive_set_to_fault_is_found_faulted(default_doc):
    """The control: the master just stops (its process ends) with 0x6007 = fault: the next
    start-up finds the drives in FAULT 0x8130 and, without --reset-faults, stops naming it."""
    c = vendor_config(default_doc, **{j: {"sdo": [[od.ABORT_CONNECTION_OPTION, 0, 1]]} for j in JOINTS})
    rig, io = _homed_vendor_rig(c)
    try:
        rig.run(0.5, send=False)
        with pytest.raises(DriveStartError, match=r"drive theta1 \(node 1\): in FAULT at start-up: error 0x8130 "
                                                  r"heartbeat error: master heartbeat lost"):
            rig.start(require_homed=False)
    finally:
        rig.close()


# -- both profiles -------------------------------------------------------------------------------------
@pytest.mark.parametrize("profile", ["builtin", "vendor"])
def test_both_profiles_track_a_pd_law_and_quick_stop_holds(default_doc, cfg, profile):
    c = vendor_config(default_doc) if profile == "vendor" else cfg
    if profile == "vendor":
        rig, _ = _homed_vendor_rig(c)
    else:
        rig = _rig(c)
        rig.start()
    target = Q0 + np.array([0.2, -0.1, 0.15, -0.2])
    kp, kd = 4.0, 1.2

    def law(t, m):
        tau = kp * (target - m.joints.position) - kd * m.joints.velocity
        return JointCommand(t=t, mode=JointMode.TORQUE, torque=np.where(m.joints.valid, tau, 0))

    try:
        m = rig.run(4.0, law)
        assert np.abs(m.joints.position - target).max() < 3e-3
        assert np.abs(rig.plant.q - target).max() < 3e-3
        hold = lambda t, m: JointCommand(t, JointMode.HOLD, np.zeros(4))  # noqa: E731
        rig.until(lambda: set(rig.nodes.health().drives.states) == {"QUICK STOP ACTIVE"}, max_cycles=5,
                  command=hold)
        q = rig.plant.q.copy()
        rig.run(1.0, hold)
        assert np.abs(rig.plant.q - q).max() < 2e-3
    finally:
        rig.close()


@pytest.mark.parametrize("profile", ["builtin", "vendor"])
def test_csp_on_both_profiles(default_doc, cfg, profile):
    """A CSP ramp is followed; on the vendor drive a step beyond its following error window
    (0x6065) for longer than 0x6066 is its own fault, EMCY 0x8611."""
    if profile == "vendor":
        rig, _ = _homed_vendor_rig(vendor_config(default_doc))
        rig.start(Mode.CSP)
    else:
        rig = _rig(cfg)
        rig.start(Mode.CSP)
    try:
        t0 = rig.t

        def ramp(t, m):
            pos = Q0 + 0.1 * min(1.0, (t - t0) / 1.0)
            return JointCommand(t=t, mode=JointMode.POSITION, torque=np.zeros(4), position=pos)

        rig.run(1.5, ramp)
        assert np.abs(rig.plant.q - (Q0 + 0.1)).max() < 2e-3
        assert all(d.mode is Mode.CSP for d in rig.mock.drives)
        if profile == "vendor":
            step = lambda t, m: JointCommand(t=t, mode=JointMode.POSITION, torque=np.zeros(4),  # noqa: E731
                                             position=Q0 + [0.3, 0.1, 0.1, 0.1])
            rig.run(0.1, step)
            assert [(f.joint, f.code) for f in rig.nodes.new_faults()] == [("theta1", 0x8611)]
            assert rig.nodes.health().drives.states[0] == "FAULT"
    finally:
        rig.close()


def test_a_drive_that_runs_another_mode_than_commanded_is_a_fault(cfg):
    rig = _rig(cfg)
    try:
        rig.start()
        rig.until(lambda: rig.nodes.health().drives.all_enabled, max_cycles=10)
        d = rig.mock.drives[2]
        d.MODES = (Mode.NONE, Mode.CSP)  # it stops taking CST from the RPDO, and stays in CSP
        d.mode = Mode.CSP
        rig.run(0.06)
        [f] = rig.nodes.new_faults()
        assert str(f) == ("theta1p (node 3) mode 0x0000: modes of operation display 0x6061 = 8, commanded 10 "
                          "for 10 cycles")
    finally:
        rig.close()


def test_an_absolute_encoder_outside_its_window_stops_start_up(cfg):
    """θ1 at -10°: link 1 would be inside the base; the encoder's zero or sign is wrong."""
    rig = _rig(cfg, q0=np.array([-0.1745, 0.5, 2.0, -0.5]))
    try:
        with pytest.raises(DriveStartError, match=r"^drive theta1 \(node 1\): absolute encoder reads -10\.0° "
                                                  r"\(0x6064 = -11376\), outside its window \[-3\.0°, 183\.0°\]"):
            rig.start()
    finally:
        rig.close()
