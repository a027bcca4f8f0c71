"""The dry runs of `testbed run` (--no-valves, --joints-only, --no-camera): the valves kept
closed on the wire, the arms following a joint trajectory on the mock's drives, and the
refusals of what a dry run cannot do."""

from __future__ import annotations

import json
import math
from importlib import resources

import can
import numpy as np
import pytest
from typer.testing import CliRunner

import testbed.cli.run  # noqa: F401  registers the command
from testbed.backends.hardware import HardwareIO
from testbed.backends.mock import BusIO
from testbed.canproto.dbc import load_dbc
from testbed.cli.main import app
from testbed.config import load_config
from testbed.control.modulation import SigmaDeltaModulator
from testbed.loop.dry_run import ClosedValves, JointTrajectory, dry_loop
from testbed.messages import ValveCommand
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, make_plant

RUNNER = CliRunner()
DEFAULT = resources.files("testbed").joinpath("data/default.toml").read_text()


def _run(tmp_path, *args: str):
    cfg = tmp_path / "lab.toml"
    cfg.write_text(DEFAULT)
    return RUNNER.invoke(app, ["run", "--config", str(cfg), "--no-telemetry", "--no-record", *args])


def _one_error_line(r) -> str:
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


@pytest.mark.parametrize("flag", ["--no-camera", "--joints-only"])
def test_a_dry_run_without_the_camera_refuses_a_mission(tmp_path, flag):
    line = _one_error_line(_run(tmp_path, flag, "--target", "0.5", "0.2", "0"))
    assert f"{flag}: the mission needs the camera for the base and object pose" in line
    line = _one_error_line(_run(tmp_path, flag, "--camera", "0"))
    assert f"--camera 0: {flag} runs without the camera" in line


def test_the_mission_names_what_it_needs_and_the_dry_runs_do_not_mix(tmp_path):
    assert "--target X Y THETA: the mission needs it" in _one_error_line(_run(tmp_path, "--camera", "0"))
    line = _one_error_line(_run(tmp_path, "--no-valves", "--target", "0.5", "0.2", "0"))
    assert "--camera: the mission needs the camera for the base and object pose" in line
    line = _one_error_line(_run(tmp_path, "--joints-only", "--no-camera"))
    assert "--joints-only and --no-camera: give one of them" in line
    traj = tmp_path / "traj.csv"
    traj.write_text("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n1,0.1,0,0,0\n")
    line = _one_error_line(_run(tmp_path, "--no-camera", "--joints", str(traj)))
    assert "--joints: the trajectory of --joints-only" in line


@pytest.mark.parametrize("text, where", [
    ("t,theta1,theta2\n0,0,0\n", "line 1: the header must be t,theta1,theta2,theta1p,theta2p"),
    ("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n0.5,0,0,0\n", "line 3: 4 columns, the header has 5"),
    ("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n1,0,x,0,0\n", "line 3: not numbers: 1,0,x,0,0"),
    ("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n1,0,0,0,0\n1,0,0,0,0\n", "line 4: t = 1 s: times start at 0"),
    ("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n", "fewer than two points"),
])
def test_a_bad_joint_trajectory_is_one_line_naming_file_and_line(tmp_path, text, where):
    traj = tmp_path / "traj.csv"
    traj.write_text(text)
    line = _one_error_line(_run(tmp_path, "--joints-only", "--joints", str(traj)))
    assert f"--joints {traj}: {where}" in line


def test_closed_valves_send_zero_on_times_and_count_the_burns_asked(cfg):
    closed = ClosedValves(SigmaDeltaModulator(cfg))
    n = len(cfg.thrusters.valve)
    for k in range(10):
        cmd = closed.update(k * cfg.thrusters.pwm_period, np.full(n, 0.5))
        assert np.all(cmd.on_times == 0.0) and cmd.period == cfg.thrusters.pwm_period
    assert closed.asked == 10  # half a newton on every valve: a burn every period, none sent
    closed.update(1.0, np.zeros(n))
    assert closed.asked == 10


def test_the_hardware_backend_with_the_valves_closed_puts_zero_on_times_on_the_wire(tmp_path):
    """The last gate: a burn handed to the backend leaves as an all-closed VALVE_CMD."""
    channel = f"dry-{tmp_path.name}"
    cfg_path = tmp_path / "lab.toml"
    cfg_path.write_text(DEFAULT.replace('channel = "testbed0"', f'channel = "{channel}"'))
    cfg = load_config(cfg_path)
    db = load_dbc(cfg)
    vcmd = db.get_message_by_name("VALVE_CMD")
    sniffer = can.Bus(interface="virtual", channel=channel)
    n = len(cfg.thrusters.valve)
    try:
        for closed in (False, True):
            io = HardwareIO(cfg, None, valves_closed=closed)
            try:
                io.send_valves(ValveCommand(io.now(), np.full(n, 0.02), cfg.thrusters.pwm_period))
            finally:
                io.close()
            msg = sniffer.recv(timeout=1.0)
            assert msg is not None and msg.arbitration_id == vcmd.frame_id
            on = [v for k, v in db.decode_message(vcmd.frame_id, msg.data).items() if k.startswith("ON_TIME_")]
            assert on[:n] == ([0] * n if closed else [20] * n), (closed, on)
    finally:
        sniffer.shutdown()


def test_joints_only_follows_the_trajectory_on_the_mock_drives_with_the_valves_closed(cfg, tmp_path):
    """The dry loop on the mock's drives (the bus in lockstep): the joints, as the mock's truth
    has them, follow the offsets; every VALVE_CMD on the CAN log is closed; the base stays put."""
    traj_path = tmp_path / "traj.csv"
    traj_path.write_text("t,theta1,theta2,theta1p,theta2p\n0,0,0,0,0\n0.6,0.05,-0.05,0.03,-0.03\n"
                         "1.2,0.05,-0.05,0.03,-0.03\n")
    traj = JointTrajectory.from_csv(traj_path)
    scen = load_scenario("default", cfg)
    plant = make_plant(cfg, scen, RunOptions(seed=1, io="bus", estimator="truth"))
    log = tmp_path / "dry.log"
    io = BusIO(cfg, plant, seed=1, can_log=log)
    base0 = plant.truth().q[4:].copy()
    samples = []
    advance = io.advance

    def sampled(t_next: float) -> None:
        samples.append((io.now(), plant.truth().q[:4].copy()))
        advance(t_next)

    io.advance = sampled
    try:
        end = dry_loop(cfg, io, "joints_only", 0.0, trajectory=traj)
    finally:
        io.close()
    assert end.reason == "done", end
    assert end.clipped == 0 and end.valve_commands >= 10
    # at the end of the hold the joints stand at the offsets (truth, the drives' own CSP loop)
    t_end, q_end = samples[-1]
    q_begin = next(q for t, q in samples if t >= t_end - end.t_run - 1e-9)
    assert np.allclose(q_end - q_begin, traj.offsets[-1], atol=math.radians(0.3)), (q_end - q_begin)
    assert all(e < math.radians(2.0) for e in end.max_tracking_error.values()), end.max_tracking_error
    # the base: no thrust; only the arms' reaction moves it (free-floating), a little
    assert np.linalg.norm(plant.truth().q[5:7] - base0[1:3]) < 0.02
    db = load_dbc(cfg)
    vcmd = db.get_message_by_name("VALVE_CMD")
    n_frames = 0
    for msg in can.LogReader(str(log)):
        if msg.arbitration_id == vcmd.frame_id:
            n_frames += 1
            assert all(v == 0 for k, v in db.decode_message(msg.arbitration_id, msg.data).items()
                       if k.startswith("ON_TIME_")), msg
    assert n_frames >= end.valve_commands


def test_no_camera_holds_the_drives_and_hears_the_imu_with_the_valves_closed(cfg, tmp_path):
    """The bus check on the mock's drives (lockstep): every tick's joint samples, the IMU at
    the rate its frames come, the joints held where they stood, every VALVE_CMD closed."""
    scen = load_scenario("default", cfg)
    plant = make_plant(cfg, scen, RunOptions(seed=1, io="bus", estimator="truth"))
    log = tmp_path / "bus.log"
    io = BusIO(cfg, plant, seed=1, can_log=log)
    q0 = plant.truth().q[:4].copy()
    try:
        end = dry_loop(cfg, io, "no_camera", 1.0)
    finally:
        io.close()
    assert end.reason == "done" and end.t_run == pytest.approx(1.0, abs=2 / cfg.rates.joint_loop)
    assert end.joint_samples == end.ticks and end.max_tracking_error == {}
    assert end.gyro_rate_hz == pytest.approx(cfg.imu.rate, rel=0.05), end
    assert np.allclose(plant.truth().q[:4], q0, atol=math.radians(0.2))
    db = load_dbc(cfg)
    vcmd = db.get_message_by_name("VALVE_CMD")
    sent = [m for m in can.LogReader(str(log)) if m.arbitration_id == vcmd.frame_id]
    assert len(sent) == end.valve_commands >= cfg.rates.valves
    assert all(v == 0 for m in sent for k, v in db.decode_message(m.arbitration_id, m.data).items()
               if k.startswith("ON_TIME_"))


def test_a_dry_run_whose_drives_do_not_answer_ends_at_start_up_in_one_line(tmp_path):
    """The virtual bus with nobody on it: --no-camera's start-up names the first drive."""
    cfg = tmp_path / "lab.toml"
    cfg.write_text(DEFAULT.replace('channel = "testbed0"', f'channel = "nobody-{tmp_path.name}"'))
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--no-camera", "--max-time", "1", "--json",
                            str(tmp_path / "res.json")])
    assert r.exit_code == 3, r.output
    assert "start-up: bus and drives: drive theta1 (node 1):" in r.output
    assert "dry run (--no-camera): aborted at start-up; the base was never actuated" in r.output
    assert "Traceback" not in r.output
    res = json.loads((tmp_path / "res.json").read_text())
    assert res["outcome"] == "dry_run" and res["reason"].startswith("startup: bus and drives: drive theta1")
