"""Missions through CAN frames (CiA 402 drives, valve board, IMU, grippers).

The real drivers talk to the mock's devices on python-can's virtual bus; the
controller's state is the mock's truth (truth mode), so only the CAN path differs from
the truth missions.
"""

from __future__ import annotations

import can
import pytest
from mission_checks import assert_placed_within_limits, breadth
from paths import SHORT_MISSION

from testbed.canproto.dbc import load_dbc
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission


def _placed_through_the_bus(cfg, spec: str) -> None:
    scen = load_scenario(spec, cfg)
    r = run_mission(cfg, scen, RunOptions(seed=scen.seed, io="bus", estimator="truth", imperfections=True,
                                          model_error=0.1))
    assert r.io == "bus"
    assert_placed_within_limits(r)


def test_the_short_mission_is_placed_through_the_bus(cfg):
    _placed_through_the_bus(cfg, str(SHORT_MISSION))


# the bus adds nothing case-specific: CI places the short mission's three phases, the cases are breadth
@pytest.mark.parametrize("case", breadth("case1", "case2", "case3", "case4"))
def test_builtin_cases_placed_through_the_bus(cfg, case):
    _placed_through_the_bus(cfg, case)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_can_log_of_a_mission_reads_back_and_decodes(cfg, tmp_path, suffix):
    path = tmp_path / f"run{suffix}"
    scen = load_scenario("default", cfg)
    r = run_mission(cfg, scen, RunOptions(seed=0, io="bus", estimator="truth", can_log=str(path), max_time=3.0))
    assert r.can_log == str(path) and path.stat().st_size > 0
    db = load_dbc(cfg)
    dbc_ids = {m.frame_id: m for m in db.messages}
    frames = list(can.LogReader(str(path)))
    assert len(frames) > 3 * 250  # SYNC + PDOs at 250 Hz for 3 s at least
    sync = [f for f in frames if f.arbitration_id == 0x080]
    assert 0.9 * 3 * 250 <= len(sync) <= 3 * 250 + 10
    tpdo1 = {f.arbitration_id for f in frames if 0x181 <= f.arbitration_id <= 0x184}
    assert tpdo1 == {0x181, 0x182, 0x183, 0x184}  # every drive answered the SYNCs
    decoded = {}
    for f in frames:
        m = dbc_ids.get(f.arbitration_id)
        if m is not None:
            decoded.setdefault(m.name, m.decode(f.data))
    assert {"VALVE_CMD", "IMU_RATE"} <= set(decoded)
    # time stamps are on the run's (virtual) clock: from 0 to the mission's end
    ts = [f.timestamp for f in frames]
    assert min(ts) >= 0.0 and max(ts) <= r.sim_time_s + 0.01
    assert all(b >= a for a, b in zip(ts, ts[1:], strict=False))
