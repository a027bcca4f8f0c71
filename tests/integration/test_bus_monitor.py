"""`testbed bus monitor` names every frame of a mission's first second (the master and the mock's
devices on the bus: start-up SDO, NMT, SYNC, PDOs, heartbeats, the DBC nodes), with per-id rates
and the bus load; and it decodes live frames from the mock's devices."""

from __future__ import annotations

import json

import can
import pytest
from typer.testing import CliRunner

import testbed.cli.commands  # noqa: F401  registers every sub-command
from testbed.cli.main import app
from testbed.drivers.can_names import FrameNamer

runner = CliRunner()


def test_the_monitor_names_every_frame_of_a_missions_first_second(cfg, tmp_path):
    log = tmp_path / "first.log"
    r = runner.invoke(app, ["sim", "--truth", "--bus", "--max-time", "1", "--can-log", str(log), "--no-record",
                            "--no-telemetry"])
    assert log.is_file(), r.output
    r = runner.invoke(app, ["bus", "monitor", "--log", str(log), "--json"])
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in r.output.splitlines()]
    frames, summary = lines[:-1], lines[-1]
    assert len(frames) == summary["frames"] == sum(1 for _ in can.LogReader(str(log))) > 3000
    assert summary["unnamed"] == 0 and all(f["kind"] != "unknown" for f in frames)
    assert {"nmt", "sync", "sdo", "tpdo", "rpdo", "heartbeat", "dbc"} <= set(summary["kinds"])
    names = {f["name"] for f in frames}
    assert {"SYNC", "TPDO1 node 1 (theta1)", "RPDO1 node 4 (theta2p)", "heartbeat node 127 (master)",
            "IMU_RATE", "VALVE_CMD", "VALVE_STATUS", "ESTOP_STATE", "GRIPPER_STATUS"} <= names
    tpdo = next(f for f in frames if f["name"] == "TPDO1 node 2 (theta2)")
    assert tpdo["detail"].startswith("Statusword=") and "Position actual value=" in tpdo["detail"]
    sdo = next(f for f in frames if f["kind"] == "sdo")
    assert sdo["detail"] == "upload 0x1000:00 Device type"
    rates = {row["name"]: row["rate_hz"] for row in summary["ids"]}
    assert rates["SYNC"] == pytest.approx(cfg.rates.joint_loop, rel=0.02)
    assert rates["IMU_RATE"] == pytest.approx(cfg.imu.rate, rel=0.02)
    assert 0.1 < summary["load"] < 1.0


def test_nmt_emcy_and_error_frames_are_named(cfg):
    n = FrameNamer(cfg)
    f = n.name(can.Message(arbitration_id=0x000, data=[0x01, 0], is_extended_id=False))
    assert (f.kind, f.detail) == ("nmt", "start all nodes")
    f = n.name(can.Message(arbitration_id=0x083, data=[0x10, 0x82, 0x11, 0, 0, 0, 0, 0], is_extended_id=False))
    assert f.kind == "emcy" and f.name == "EMCY node 3 (theta1p)" and f.detail.startswith("0x8210 PDO not processed")
    f = n.name(can.Message(arbitration_id=0x20000040, is_error_frame=True, data=[0] * 8))
    assert f.kind == "error"
    assert n.name(can.Message(arbitration_id=0x7FF, data=[1], is_extended_id=False)).kind == "unknown"


def test_the_live_monitor_on_the_mock_devices(cfg):
    r = runner.invoke(app, ["bus", "monitor", "--mock", "--seconds", "0.5", "--quiet"])
    assert r.exit_code == 0, r.output
    import re

    rate = float(re.search(r"^0x180 +([\d.]+) Hz +\d+  IMU_RATE$", r.output, re.M).group(1))
    assert rate == pytest.approx(cfg.imu.rate, rel=0.01) and ", 0 unnamed" in r.output
