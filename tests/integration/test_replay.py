"""Recording + replay of a full-stack mock mission: bit-identical closed-loop replay,
a changed controller located, truncated / killed / corrupt files, into-mock, republishing.

One short mission (default scenario, 8 s of run time) is recorded once for the module and reused.
Waits are bounded (deadlines on polls, process timeouts), never bare sleeps.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner
from zenoh_nodes import session

import testbed.cli.replay  # noqa: F401  registers the command
import testbed.mission.assembly as assembly_mod
from testbed.cli.main import app
from testbed.config import default_config
from testbed.json_payload import encode
from testbed.messages import RobotState
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.recording.mcap_file import Recorder, RecordingError, read_recording
from testbed.recording.replay import REPLAY_ONLY, ReplayError, into_mock, load_run, replay, republish
from testbed.telemetry.keys import key
from testbed.telemetry.payloads import state_payload
from testbed.telemetry.session import free_port, loopback

RUN_TIME = 8.0  # s of run time: start-up, then the approach
WAIT = 10.0  # s, bound of any wait on the network; normally milliseconds
RUNNER = CliRunner()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(path, result JSON) of one recorded full-stack mission. Under xdist the workers share
    one recording (made by the first to take the lock), not one each: it is the costly part."""
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    root = tmp_path_factory.getbasetemp() if run_id is None else tmp_path_factory.getbasetemp().parent
    path, result = root / f"replay-{run_id or 'run'}.mcap", root / f"replay-{run_id or 'run'}.json"
    with open(root / f"replay-{run_id or 'run'}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not result.exists():
            cfg = default_config()
            scen = load_scenario("default", cfg)
            res = run_mission(cfg, scen, RunOptions(seed=scen.seed or 0, max_time=RUN_TIME, record=str(path)))
            result.write_text(json.dumps({"outcome": res.outcome, "reason": res.reason, "sim_time_s": res.sim_time_s}))
    return path, json.loads(result.read_text())


def _report(s) -> dict:
    return {k: v for k, v in s.as_dict().items() if k != "wall_time_s"}


def _chunk_spans(data: bytes):
    """(start, end) byte spans of the MCAP Chunk records (opcode 0x06), read from the record
    framing: opcode (1 byte), content length (uint64 LE), content."""
    pos = 8  # the magic
    while pos + 9 <= len(data):
        op, n = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        if op == 0x06:
            yield pos, pos + 9 + n
        pos += 9 + n


def _commands(path) -> list[dict]:
    return [m.data for m in read_recording(path, tolerant=True).messages("control/commands")]


# -- 1. an unchanged build replays bit-identically ------------------------------------------------
def test_recorded_mission_replays_bit_identically(recorded):
    path, res = recorded
    rec = read_recording(path)
    assert rec.complete and rec.damage is None
    s = replay(path)
    assert s.identical, s.differences[:3]
    assert s.ticks == rec.counts["control/commands"] > 0.9 * RUN_TIME * 250
    assert s.differing_ticks == 0 and s.differences == []
    assert s.can["identical"] and s.can["tx_differing"] == s.can["tx_missing"] == s.can["tx_extra"] == 0
    assert s.can["rx_delivered"] == s.can["rx_total"] > 0 and s.can["tx_matched"] == s.can["tx_total"] > 0
    assert (s.outcome, s.reason) == (s.recorded_outcome, s.recorded_reason) == (res["outcome"], res["reason"])
    assert s.end == "loop ended" and s.damage is None
    # the mission's clock runs on through the drives' orderly shutdown (3 ticks), the loop's does not
    assert s.sim_time_s == pytest.approx(res["sim_time_s"], abs=0.02)
    # deterministic: a second replay reports exactly the same (but for its wall time)
    assert _report(replay(path)) == _report(s)


# -- 2. a changed controller shows where its commands differ ---------------------------------------
def test_changed_joint_law_shows_where_commands_differ(recorded, monkeypatch):
    """The joint loop's torques (between supervisor ticks) scaled by 1.25: the replay must find it.
    (The RPDOs carry torques in per-mille of the rated 5 N m: the locked joints' few mN m of the
    first seconds move by whole steps only with a change this large.)"""
    real = assembly_mod.build_controller

    def changed(*args, **kwargs):
        ctl = real(*args, **kwargs)
        law_torques = ctl.law.joint_torques
        ctl.law.joint_torques = lambda *a, **k: 1.25 * np.asarray(law_torques(*a, **k), float)
        return ctl

    monkeypatch.setattr(assembly_mod, "build_controller", changed)
    s = replay(recorded[0])
    assert not s.identical
    assert 0 < s.differing_ticks <= s.ticks
    first = s.differences[0]
    assert set(first["fields"]) == {"joint_torque"}  # only the torques, nothing downstream yet
    got, want = (np.asarray(first["fields"]["joint_torque"][k], float) for k in ("replayed", "recorded"))
    np.testing.assert_allclose(got, 1.25 * want, rtol=1e-12)
    assert np.any(want != 0)
    # every tick before the first difference was identical; the first one is a recorded tick
    cmds = _commands(recorded[0])
    i = next(k for k, c in enumerate(cmds) if c["t"] == first["t"])
    assert cmds[i]["joint_torque"] == first["fields"]["joint_torque"]["recorded"]
    assert not s.can["identical"] and s.can["tx_differing"] > 0  # the RPDOs carried other torques


# -- 3. a truncated recording replays up to its last complete chunk --------------------------------
def test_truncated_recording_replays_up_to_its_last_chunk(recorded, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = recorded[0].read_bytes()
    # cut through the middle of the chunk that holds the 60 % mark: where a plain fraction lands
    # (a chunk, or the message index after it) depends on the recording's exact sizes
    start, end = next((a, b) for a, b in _chunk_spans(data) if b > 0.6 * len(data))
    cut.write_bytes(data[: (start + end) // 2])
    with pytest.raises(RecordingError, match=r"cut.mcap: damaged at byte \d+: truncated Chunk record") as e:
        read_recording(cut)
    assert e.value.offset == start  # the damaged chunk named at its first byte
    n_cut = len(_commands(cut))
    s = replay(cut)
    assert s.differing_ticks == 0 and s.differences == []
    assert s.ticks == n_cut < 0.7 * len(_commands(recorded[0]))
    assert re.fullmatch(r"the recording's ticks end at t = \d+\.\d{3} s", s.end)
    assert s.damage.startswith(f"offset {e.value.offset}: truncated Chunk record")
    assert s.recorded_outcome is None and not s.identical  # the result record was never reached


# -- 4. a run killed with SIGKILL -------------------------------------------------------------------
def test_killed_run_opens_and_replays_up_to_its_end(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "sim", "--scenario", "default",
                             "--record", str(path), "--no-telemetry", "--max-time", "60"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (path.exists() and path.stat().st_size > 300_000):
            try:  # the poll interval: the run ending early is a failure
                proc.wait(timeout=0.05)
                pytest.fail(f"testbed sim ended (rc {proc.returncode}) before the kill: {proc.stderr.read()!r}")
            except subprocess.TimeoutExpired:
                pass
            assert time.monotonic() < deadline, "the recording never grew past 300 kB"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(RecordingError, match=r"killed.mcap: damaged at byte \d+"):
        read_recording(path)
    rec = read_recording(path, tolerant=True)
    assert not rec.complete and rec.damage is not None and "result" not in rec.metadata
    assert rec.run["scenario"] == "default" and rec.run["config_toml"] and rec.run["options_json"]
    assert rec.counts["control/commands"] > 0
    s = replay(path)
    assert s.differing_ticks == 0 and s.differences == []
    assert s.ticks == rec.counts["control/commands"]
    assert s.end.startswith("the recording's ticks end at t = ")


# -- 5. damaged or foreign files: a clear error, no traceback ---------------------------------------
def test_corrupt_chunk_cli_names_the_offset(recorded, tmp_path):
    src = recorded[0]
    with open(src, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    c = chunks[len(chunks) // 2]
    data = bytearray(src.read_bytes())
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid: mid + 16] = bytes(b ^ 0xFF for b in data[mid: mid + 16])
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"corrupt.mcap: damaged at byte {c.chunk_start_offset}: "
                                             r"bad Chunk record"):
        read_recording(bad)
    r = RUNNER.invoke(app, ["replay", str(bad)])
    assert r.exit_code != 0
    assert re.search(rf"offset\s+{c.chunk_start_offset}", r.output), r.output
    assert "Traceback" not in r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)


def test_not_an_mcap_says_so(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"hello, this is not a recording\n")
    r = RUNNER.invoke(app, ["replay", str(path)])
    assert r.exit_code == 2
    assert "not an MCAP file" in r.output


def test_not_an_mcap_is_one_line_exit_2(tmp_path):
    for name, content in (("notes.mcap", b"hello, this is not a recording\n"), ("empty.mcap", b"")):
        path = tmp_path / name
        path.write_bytes(content)
        r = RUNNER.invoke(app, ["replay", str(path)])
        assert r.exit_code == 2
        assert r.output.startswith(f"error: {path}: ") and r.output.count("\n") == 1, r.output
        assert "Traceback" not in r.output


def test_mcap_that_is_not_a_run_recording(tmp_path):
    path = tmp_path / "other.mcap"
    with Recorder(path) as rec:
        rec.write("state", state_payload(_state()))
    missing = ("no config_toml, options_json, controller_params_json, scenario_json or target_json in its 'run' "
               "metadata")
    with pytest.raises(ReplayError, match=re.escape(f"{path}: not a replayable run recording ({missing}")):
        load_run(path)
    r = RUNNER.invoke(app, ["replay", str(path)])
    assert r.exit_code == 2
    assert missing in r.output and "Traceback" not in r.output


def test_cli_replay_of_the_recording_exits_0_with_report(recorded, tmp_path):
    out = tmp_path / "rep.json"
    r = RUNNER.invoke(app, ["replay", str(recorded[0]), "--json", str(out)])
    assert r.exit_code == 0, r.output
    assert "identical" in r.output
    doc = json.loads(out.read_text())
    assert doc["identical"] is True and doc["differing_ticks"] == 0


def _state() -> RobotState:
    return RobotState(t=0.0, q=np.zeros(7), qd=np.zeros(7), object_pose=np.zeros(3), object_vel=np.zeros(3))


# -- 6. the recorded commands into the mock ---------------------------------------------------------
def test_into_mock_reproduces_the_trajectory(recorded):
    doc = into_mock(recorded[0])
    assert doc["ticks"] == len(_commands(recorded[0]))
    assert doc["samples"] > 0.9 * RUN_TIME * 50  # the 50 Hz state samples
    assert doc["base_position_rms_m"] < 1e-3  # the estimator's error, not a different trajectory
    assert doc["base_position_max_m"] < 3e-3
    assert doc["base_attitude_max_rad"] < 5e-3


# -- 7. republishing for dashboards ------------------------------------------------------------------
def test_republish_delivers_every_state_in_order(recorded):
    cfg = default_config()
    robot = cfg.robot.name
    port = free_port()
    node = cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    viewer = cfg.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)]})
    want = [m.data["t"] for m in read_recording(recorded[0]).messages("state")]
    with session(node) as pub, session(viewer) as sub:
        states: list[float] = []
        probes: list[int] = []
        s1 = sub.declare_subscriber(key(robot, "state"), lambda smp: states.append(
            json.loads(smp.payload.to_bytes())["t"]))
        s2 = sub.declare_subscriber(key(robot, "probe"), lambda smp: probes.append(1))
        deadline = time.monotonic() + WAIT
        while not probes:  # the two sessions connected and the subscription known at the publisher
            assert time.monotonic() < deadline, "subscriber never connected"
            pub.put(key(robot, "probe"), encode({"t": 0.0}))
            threading_wait(0.02)
        # paced at real time on a clock of its own: each pause moves it on, none is waited out
        clock = [0.0]
        doc = republish(recorded[0], pub, speed=1.0, sleep=lambda s: clock.__setitem__(0, clock[0] + s),
                        clock=lambda: clock[0])
        deadline = time.monotonic() + WAIT
        while len(states) < len(want) and time.monotonic() < deadline:
            threading_wait(0.01)
        s1.undeclare()
        s2.undeclare()
    assert doc["damage"] is None and doc["messages"] > len(want)
    # the last message went out when the run's log time said, a pause's rounding (2 ms) at most early
    log_s = [ns * 1e-9 for _, ns, _ in read_recording(recorded[0], tolerant=True).raw_messages(
        [t for t in read_recording(recorded[0]).topics if t not in REPLAY_ONLY])]
    span = max(log_s) - log_s[0]
    assert span - 0.002 <= doc["wall_s"] <= span + 1e-9 and span > 0.9 * RUN_TIME
    assert states == want


def threading_wait(s: float) -> None:
    """The interval of a polling loop that has a deadline."""
    threading.Event().wait(s)


@pytest.mark.parametrize("speed", [0.0, -1.0, float("nan"), float("inf")])
def test_republish_refuses_bad_speed(recorded, speed):
    with pytest.raises(ValueError, match=r"speed must be a positive number, got"):
        republish(recorded[0], None, speed)
