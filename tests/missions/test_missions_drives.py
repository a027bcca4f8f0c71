"""Missions and the drives: the end of a run in the CAN log, and a mission on the vendor profile."""

from __future__ import annotations

import can
import pytest
from drive_helpers import vendor_config
from mission_checks import assert_placed_within_limits

from testbed.canproto import od
from testbed.canproto.od import State402
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission


def _statusword_state(data: bytes) -> State402 | None:
    return od.state_from_statusword(int.from_bytes(data[:2], "little"))


def test_a_run_ends_with_quick_stop_disable_voltage_and_pre_operational_for_each_drive(tmp_path, cfg):
    log = tmp_path / "run.log"
    scen = load_scenario("default", cfg)
    r = run_mission(cfg, scen, RunOptions(seed=0, io="bus", estimator="truth", can_log=str(log), max_time=1.0))
    assert r.outcome == "timeout"
    frames = list(can.LogReader(str(log)))
    i_nmt = max(i for i, f in enumerate(frames) if f.arbitration_id == od.NMT_ID and bytes(f.data) == b"\x80\x00")
    for n in range(1, 5):
        cws = [(i, int.from_bytes(bytes(f.data[:2]), "little")) for i, f in enumerate(frames)
               if f.arbitration_id == od.RPDO_BASE[0] + n]
        tail = [w for _, w in cws[-4:]]
        assert od.CW_QUICK_STOP in tail and tail[-1] == od.CW_DISABLE_VOLTAGE, (n, tail)
        assert tail.index(od.CW_QUICK_STOP) < len(tail) - 1 - tail[::-1].index(od.CW_DISABLE_VOLTAGE)
        assert cws[-1][0] < i_nmt  # the NMT command after the last controlword
        states = [_statusword_state(bytes(f.data)) for f in frames if f.arbitration_id == od.TPDO_BASE[0] + n]
        assert State402.QUICK_STOP_ACTIVE in states[-4:] and states[-1] is State402.SWITCH_ON_DISABLED
        # the drive's heartbeat consumer off, over SDO, after the NMT command
        assert any(i > i_nmt and f.arbitration_id == od.SDO_RX_BASE + n
                   and bytes(f.data) == bytes([0x23, 0x16, 0x10, 0x01, 0, 0, 0, 0]) for i, f in enumerate(frames))
    # nothing but the drives' heartbeats (pre-operational, 0x7F) from them afterwards, no EMCY
    after = frames[i_nmt + 1:]
    assert not [f for f in after if od.EMCY_BASE < f.arbitration_id <= od.EMCY_BASE + 4]
    assert {bytes(f.data) for f in after if od.HEARTBEAT_BASE < f.arbitration_id <= od.HEARTBEAT_BASE + 4} \
        <= {b"\x7f"}


@pytest.mark.slow
def test_a_mission_on_the_vendor_profile_is_placed(default_doc):
    """The four drives as the vendor EDS describes them (rated torque from 0x6076, velocity in
    rpm, incremental encoders homed at start): the mission on the bus, truth poses."""
    cfg = vendor_config(default_doc)
    scen = load_scenario("case1", cfg)
    r = run_mission(cfg, scen, RunOptions(seed=scen.seed, io="bus", estimator="truth", imperfections=True))
    assert_placed_within_limits(r)
