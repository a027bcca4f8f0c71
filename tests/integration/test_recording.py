"""MCAP recording: round trip, Foxglove-readable channels, kill -9 truncation, corruption."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from testbed.messages import JointMeasurement, RobotState
from testbed.recording.mcap_file import (
    CAN_TOPIC,
    Recorder,
    RecordingError,
    git_revision,
    open_run_recording,
    read_recording,
)
from testbed.telemetry.payloads import joints_payload, state_payload
from testbed.telemetry.schemas import schema_text


def _state(i: int) -> RobotState:
    return RobotState(t=i * 0.004, q=np.full(7, float(i)), qd=np.zeros(7), object_pose=np.zeros(3),
                      object_vel=np.zeros(3), source="ekf")


def _write_run(path, n=2000, **kw):
    with open_run_recording(path, config_toml="[robot]\nname = 'dualarm'\n", scenario="case1", seed=7,
                            **kw) as rec:
        for i in range(n):
            rec.write("state", state_payload(_state(i)))
            rec.write("measurements/joints", joints_payload(JointMeasurement(
                t=i * 0.004, position=np.full(4, i * 1e-3), velocity=np.zeros(4), torque=np.zeros(4))))
            rec.write_can_frame(i * 0.004, 0x181 + i % 4, bytes([i % 256, 1, 2]))


def test_round_trip_messages_metadata_and_schemas(tmp_path):
    path = tmp_path / "run.mcap"
    _write_run(path)
    rec = read_recording(path)
    assert rec.complete and rec.damage is None
    assert rec.counts == {"state": 2000, "measurements/joints": 2000, CAN_TOPIC: 2000}
    assert rec.topics == {"state": "testbed.state", "measurements/joints": "testbed.joints",
                          CAN_TOPIC: "testbed.can_frame"}
    assert rec.schemas["testbed.state"] == schema_text("testbed.state")
    assert rec.run["scenario"] == "case1" and rec.run["seed"] == "7"
    assert rec.run["config_toml"].startswith("[robot]")
    assert rec.run["git_revision"] == git_revision()
    states = list(rec.messages("state"))
    assert [m.data["q"][0] for m in states] == [float(i) for i in range(2000)]
    assert states[10].log_time_ns == 40_000_000 and states[10].t == pytest.approx(0.04)
    frames = list(rec.messages(CAN_TOPIC))
    assert frames[5].data == {"schema": "testbed.can_frame", "t": 0.02, "bus": "can0", "id": 0x182,
                              "is_extended": False, "dlc": 3, "data": "050102", "is_rx": True}
    for m in (states[0], frames[0], next(rec.messages("measurements/joints"))):
        jsonschema.validate(m.data, json.loads(rec.schemas[rec.topics[m.topic]]))


def test_file_is_standard_mcap_chunked_and_compressed(tmp_path):
    """What Foxglove relies on: jsonschema channel schemas, json messages, lz4 chunks."""
    path = tmp_path / "run.mcap"
    _write_run(path, n=1000)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert len(summary.chunk_indexes) > 5  # small chunks: little lost on a crash
        assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
        assert sum(c.compressed_size for c in summary.chunk_indexes) < 0.5 * sum(
            c.uncompressed_size for c in summary.chunk_indexes)
        n = sum(1 for _ in reader.iter_messages(topics=["state"]))
    assert n == 1000


_WRITER = textwrap.dedent("""
    import os, sys
    import numpy as np
    from testbed.messages import RobotState
    from testbed.recording.mcap_file import open_run_recording
    from testbed.telemetry.payloads import state_payload
    rec = open_run_recording(sys.argv[1], config_toml="", scenario="default", seed=1, chunk_size=4096)
    i = 0
    while os.path.getsize(sys.argv[1]) < 60_000:  # what has reached the OS
        rec.write("state", state_payload(RobotState(t=i * 0.004, q=np.full(7, float(i)), qd=np.zeros(7),
                  object_pose=np.zeros(3), object_vel=np.zeros(3))))
        i += 1
    # mid-run: chunks written, one chunk in progress, the file not closed
    for _ in range(5):
        rec.write("state", state_payload(RobotState(t=i * 0.004, q=np.full(7, float(i)), qd=np.zeros(7),
                  object_pose=np.zeros(3), object_vel=np.zeros(3))))
        i += 1
    print(i, flush=True)
    sys.stdin.read()  # wait to be killed
""")


def test_killed_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        written = int(proc.stdout.readline())
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    size = path.stat().st_size
    with pytest.raises(RecordingError, match=rf"killed.mcap: damaged at byte {size}: file ends without a "
                                             r"footer \(writer was killed\?\)"):
        read_recording(path)
    rec = read_recording(path, tolerant=True)
    assert not rec.complete and rec.damage.offset == size
    q0 = [m.data["q"][0] for m in rec.messages("state")]
    # everything up to the last flushed chunk, in order; only the open chunk is lost
    assert q0 == [float(i) for i in range(len(q0))]
    assert written - 200 < len(q0) < written
    assert rec.run["scenario"] == "default"

    # a kill in the middle of writing a chunk: the file ends inside a record
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: size - 1000])
    rec_cut = read_recording(cut, tolerant=True)
    assert rec_cut.damage.offset < size - 1000
    assert "truncated Chunk record" in rec_cut.damage.problem
    assert 0 < len(list(rec_cut.messages())) < len(q0)


def test_corrupt_chunk_names_its_offset(tmp_path):
    path = tmp_path / "run.mcap"
    _write_run(path, n=500)
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[2]
    data = bytearray(path.read_bytes())
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid: mid + 8] = b"\x00" * 8
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"run.mcap: damaged at byte {chunk.chunk_start_offset}: "
                                             r"bad Chunk record: "):
        read_recording(path)
    rec = read_recording(path, tolerant=True)
    assert rec.damage.offset == chunk.chunk_start_offset
    assert 0 < rec.counts["state"] < 500


def test_not_an_mcap(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"hello world, this is not a recording")
    with pytest.raises(RecordingError, match=r"notes.mcap: damaged at byte 0: not an MCAP file \(bad magic\)"):
        read_recording(path)
    with pytest.raises(RecordingError, match=r"missing.mcap: cannot open: No such file or directory"):
        read_recording(tmp_path / "missing.mcap")


def test_time_based_flush_bounds_the_loss(tmp_path):
    """A slow channel still reaches the disk every flush_interval of run time."""
    path = tmp_path / "slow.mcap"
    rec = Recorder(path, chunk_size=1 << 20, flush_interval=0.5)
    try:
        for i in range(11):  # 1 Hz health: 10 s
            rec.write("state", state_payload(_state(i * 250)))
        got = read_recording(path, tolerant=True)
        assert got.counts["state"] >= 10
    finally:
        rec.close()


def test_git_revision_outside_a_checkout(tmp_path):
    assert git_revision(tmp_path) == "unknown"
    assert len(git_revision()) == 40
