"""`testbed run --no-valves` against the mock devices, as in a lab without air.

Three processes and this one: a loopback socketcand hub (mocksim.can_hub), the mock lab
(tests/mock_lab_child.py: the mock's CAN devices on a real-time MuJoCo plant, and a vision
node publishing on zenoh what the mock camera sees), and `testbed run` itself, on the
config's bus (python-can's socketcand interface to the hub) with `--camera remote`. What the
run did is read from its CAN log, which the run writes as the master sees the bus.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import can
import pytest
from drive_helpers import write_config
from paths import TESTS
from test_drive_master_loss import hub_process
from zenoh_nodes import eventually

from testbed.canproto import od
from testbed.canproto.dbc import load_dbc
from testbed.canproto.units import DriveScaling
from testbed.config import load_config
from testbed.mission.scenario import load_scenario
from testbed.telemetry.session import free_port, loopback

CHILD = TESTS / "mock_lab_child.py"
RUN_S = 6.0  # s of the mission after start-up


@contextmanager
def mock_lab(tmp_path: Path, default_doc: dict):
    """The hub and the mock lab running; yields (config path, config)."""
    with hub_process() as options:
        port, vision_port = free_port(), free_port()
        doc = default_doc
        doc["can"] = {"interface": "socketcand", "channel": "vcan0", "bitrate": 1_000_000, "options": options}
        doc["zenoh"] = {**doc["zenoh"], "listen": [loopback(port)], "connect": [loopback(vision_port)]}
        # A shared test machine's timing, not a lab's: four real-time processes on two busy
        # cores see frames tens to hundreds of ms late, which a lab's limits (rightly) trip on:
        # the drives' RPDO timeout is 3 cycles of the joint loop, 12 ms at 250 Hz, 60 ms at 50.
        doc["rates"] |= {"joint_loop": 50.0, "estimator": 50.0, "supervisor": 25.0, "telemetry_state": 25.0}
        doc["drive_timing"] |= {"heartbeat_consumer": 1.5}
        doc["safety"] |= {"stale_joints_cycles": 250, "stale_gyro": 1.0, "stale_vision": 1.5,
                          "overrun_budget": 100000}
        path = write_config(doc, tmp_path / "lab.toml")
        child = subprocess.Popen([sys.executable, str(CHILD), str(path), loopback(vision_port)], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=os.environ | {"PYTHONUNBUFFERED": "1"})
        try:
            line = eventually(lambda: child.stdout.readline().strip() or None, timeout=60.0)
            assert line == "ready", child.stderr.read()
            yield path, load_config(path)
        finally:
            child.kill()
            child.wait(timeout=5.0)


def _run(path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed.cli", "run", "--config", str(path), *args],
                          capture_output=True, text=True, timeout=120)


def _valve_on_times(cfg, frames: list[can.Message]) -> tuple[list[can.Message], list[int]]:
    db = load_dbc(cfg)
    vcmd = db.get_message_by_name("VALVE_CMD")
    valves = [f for f in frames if f.arbitration_id == vcmd.frame_id]
    return valves, [v for f in valves for k, v in db.decode_message(f.arbitration_id, f.data).items()
                    if k.startswith("ON_TIME_")]


@pytest.mark.slow  # real time across four processes: ~20 s on a loaded machine, and its timing
@pytest.mark.timeout(180)
def test_run_no_valves_starts_up_runs_the_arms_and_keeps_every_valve_command_closed(tmp_path, default_doc):
    log, res_path = tmp_path / "run.log", tmp_path / "run.json"
    with mock_lab(tmp_path, default_doc) as (path, cfg):
        target = load_scenario("default", cfg).target_pose
        run = _run(path, "--camera", "remote", "--target", *map(str, target), "--no-valves", "--no-wait-start",
                   "--max-time", str(RUN_S), "--can-log", str(log), "--json", str(res_path), "--no-record", "--quiet")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "dry run (--no-valves): the base was never actuated" in run.stdout
    res = json.loads(res_path.read_text())
    assert res["outcome"] == "dry_run" and res["dry_run"]["base_actuated"] is False
    assert res["mission"]["outcome"] != "placed" and not res["safety_trips"], res
    # -- the CAN log ----------------------------------------------------------------------------
    frames = list(can.LogReader(str(log)))
    valves, on_times = _valve_on_times(cfg, frames)
    span = valves[-1].timestamp - valves[0].timestamp
    # the whole run: one command per valve period (10 Hz) from the mission's start to the
    # shutdown's close, every one closed (during start-up the loop sends none: the board's
    # watchdog holds it closed)
    assert span >= RUN_S - 2 / cfg.rates.valves and len(valves) >= 0.9 * span * cfg.rates.valves, (len(valves), span)
    assert on_times and set(on_times) == {0}
    # the mission wanted the base moved (it is away from the target) and was never let
    assert res["dry_run"]["burns_asked"] > 0
    # start-up and the arms: every drive enabled (statusword in its TPDO1) and commanded each
    # SYNC (RPDO1: the torque of computed torque) over the run
    syncs = [f.timestamp for f in frames if f.arbitration_id == od.SYNC_ID]
    commanded: dict[str, tuple[int, int, int]] = {}
    for d in cfg.drives:
        rpdo = [f for f in frames if f.arbitration_id == od.RPDO_BASE[0] + d.node_id]
        tpdo = [f for f in frames if f.arbitration_id == od.TPDO_BASE[0] + d.node_id]
        assert len(rpdo) >= 0.9 * RUN_S * cfg.rates.joint_loop, (d.joint, len(rpdo))
        # RPDO1: controlword, mode, target torque (per mille of rated): cyclic synchronous torque
        # from the arms' law (a planar arm at rest needs next to none: most round to 0)
        assert {f.data[2] for f in rpdo} == {od.Mode.CST.value}, d.joint
        torques = [int.from_bytes(f.data[3:5], "little", signed=True) for f in rpdo]
        assert any(x != 0 for x in torques), d.joint
        enabled = [f for f in tpdo if od.state_from_statusword(int.from_bytes(f.data[:2], "little"))
                   is od.State402.OPERATION_ENABLED]
        assert enabled and enabled[-1].timestamp - enabled[0].timestamp >= RUN_S - 0.1, d.joint
        commanded[d.joint] = (len(rpdo), sum(1 for x in torques if x), max(abs(x) for x in torques))
    print(f"--no-valves against the mock devices: {len(valves)} VALVE_CMD over {span:.2f} s, every on-time 0; "
          f"{len(syncs)} SYNC; the mission asked for a burn in {res['dry_run']['burns_asked']} valve periods; "
          f"the mission's own end: {res['mission']['outcome']}: {res['mission']['reason']}; RPDO1 per drive "
          f"(count, non-zero, largest |torque| per mille): {commanded}")


@pytest.mark.slow  # real time across three processes: ~15 s on a loaded machine
@pytest.mark.timeout(180)
def test_run_joints_only_and_no_camera_on_the_mock_devices(tmp_path, default_doc):
    """--joints-only: the encoders (TPDO1, in the CAN log) follow the trajectory's offsets and
    hold them; --no-camera: the drives holding, the IMU heard at its rate; valves closed in both."""
    traj = tmp_path / "arms.csv"
    offsets = (0.05, -0.04, 0.03, -0.02)  # rad
    traj.write_text("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n1.5," + ",".join(map(str, offsets))
                    + "\n3.0," + ",".join(map(str, offsets)) + "\n")
    arms_log, bus_log = tmp_path / "arms.log", tmp_path / "bus.log"
    arms_json, bus_json = tmp_path / "arms.json", tmp_path / "bus.json"
    with mock_lab(tmp_path, default_doc) as (path, cfg):
        arms = _run(path, "--joints-only", "--joints", str(traj), "--can-log", str(arms_log), "--json", str(arms_json))
        bus = _run(path, "--no-camera", "--max-time", "3", "--can-log", str(bus_log), "--json", str(bus_json))
    print(arms.stdout.strip())
    print(bus.stdout.strip())
    assert arms.returncode == 0, arms.stdout + arms.stderr
    assert bus.returncode == 0, bus.stdout + bus.stderr
    # -- --joints-only: the encoders as the master saw them --------------------------------------
    frames = list(can.LogReader(str(arms_log)))
    valves, on_times = _valve_on_times(cfg, frames)
    assert len(valves) >= 0.9 * 3.0 * cfg.rates.valves and set(on_times) == {0}
    doc = json.loads(arms_json.read_text())["dry_run"]
    assert doc["reason"] == "done" and doc["base_actuated"] is False and doc["clipped"] == 0
    moved = []
    for d, want in zip(cfg.drives, offsets, strict=True):
        scale = DriveScaling.from_config(d)
        rpdo2 = [f for f in frames if f.arbitration_id == od.RPDO_BASE[1] + d.node_id]  # CSP target position
        tpdo = [f for f in frames if f.arbitration_id == od.TPDO_BASE[0] + d.node_id]
        assert len(rpdo2) >= 0.9 * 3.0 * cfg.rates.joint_loop, d.joint
        first_cmd = rpdo2[0].timestamp
        q = [(f.timestamp, scale.angle(int.from_bytes(f.data[2:6], "little", signed=True))) for f in tpdo]
        q_start = [a for t, a in q if t <= first_cmd][-1]
        q_end = q[-1][1]
        moved.append(q_end - q_start)
        assert q_end - q_start == pytest.approx(want, abs=2e-3), d.joint
    print("--joints-only: moved (rad, measured from TPDO1)", [round(m, 4) for m in moved], "asked", offsets)
    # -- --no-camera: the drives holding, the IMU at its rate ----------------------------------
    frames = list(can.LogReader(str(bus_log)))
    valves, on_times = _valve_on_times(cfg, frames)
    assert len(valves) >= 0.9 * 3.0 * cfg.rates.valves and set(on_times) == {0}
    doc = json.loads(bus_json.read_text())["dry_run"]
    assert doc["reason"] == "done" and doc["joint_samples"] >= 0.9 * doc["ticks"]
    # the IMU's rate as the dry run reports it is the rate of IMU_RATE frames in the log (the
    # mock's IMU sends one per step of its real-time loop: short of 200 Hz on a busy machine)
    imu = [f.timestamp for f in frames if f.arbitration_id == load_dbc(cfg).get_message_by_name("IMU_RATE").frame_id]
    on_wire = (len(imu) - 1) / (imu[-1] - imu[0])
    assert doc["gyro_rate_hz"] == pytest.approx(on_wire, rel=0.05) and doc["gyro_rate_hz"] > 50.0
    print(f"--no-camera: IMU {doc['gyro_rate_hz']:.1f} Hz in the dry run, {on_wire:.1f} Hz of IMU_RATE on the wire")
