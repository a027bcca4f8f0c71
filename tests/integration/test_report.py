"""`testbed report RUN.mcap`: the PNG report of a recorded run, its summary
against the recording's own counts, a recording cut short, and bad input."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest
from matplotlib import image as mpimg
from typer.testing import CliRunner

from testbed.cli import bridge as _bridge_cli  # noqa: F401  registers the commands
from testbed.cli.main import app
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.recording.mcap_file import MAGIC, RecordingError, read_recording
from testbed.recording.report import DPI, FIGSIZE, SERIES, make_report

SIM_S = 8.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
W, H = round(FIGSIZE[0] * DPI), round(FIGSIZE[1] * DPI)


@pytest.fixture(scope="module")
def recording(cfg, tmp_path_factory):
    path = tmp_path_factory.mktemp("report") / "r.mcap"
    res = run_mission(cfg, load_scenario("default", cfg),
                      RunOptions(seed=0, estimator="truth", io="bus", max_time=SIM_S, record=str(path)))
    assert res.outcome == "timeout"
    return path


def _png(path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC
    return mpimg.imread(path)


def _chunks(path) -> list[tuple[int, int]]:
    """(offset, length) of every top-level Chunk record (opcode 0x06), walked by hand."""
    data = path.read_bytes()
    pos, out = len(MAGIC), []
    while pos + 9 <= len(data):
        op, n = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos, n))
        if op == 0x02:  # footer
            break
        pos += 9 + n
    return out


def test_report_png_and_summary_match_the_recording(cfg, recording, tmp_path):
    out = tmp_path / "report.png"
    s = make_report(recording, out)
    img = _png(out)
    assert img.shape[:2] == (H, W) and s.size_px == (W, H)
    # drawn, not blank: a good part of the page is neither white nor transparent
    assert (img[..., :3] < 0.95).any(axis=-1).mean() > 0.2

    rec = read_recording(recording)
    assert rec.complete and s.truncated is None
    for topic in ("state", "truth", "control/errors", "control/phase", "events"):
        assert s.samples[topic] == rec.counts[topic] > 0, topic
    assert s.samples["state"] >= SIM_S * cfg.rates.telemetry_state
    changes, finite, last = [], dict.fromkeys(SERIES, 0), 0.0
    for m in rec.messages(["control/phase", "control/errors", "state"]):  # one pass: it decodes every chunk
        if m.topic == "control/phase":
            changes.append((m.t, m.data["phase"], m.data["step"]))
        elif m.topic == "control/errors":
            for k in SERIES:
                finite[k] += m.data["errors"].get(k) is not None
        else:
            last = max(last, m.t)
    assert s.phase_changes == changes
    assert s.phases == list(dict.fromkeys(p for _, p, _ in changes)) == ["alignment"]
    assert s.points == finite
    assert s.points["gas_Ns"] == rec.counts["control/errors"]  # the gas is always known
    assert s.t_end == pytest.approx(last, abs=1e-9) and s.t_end >= SIM_S
    assert s.notes == []


def test_cli_writes_the_png_beside_the_run_by_default(recording, tmp_path):
    run = tmp_path / "run.mcap"
    shutil.copyfile(recording, run)
    res = CliRunner().invoke(app, ["report", str(run)])
    assert res.exit_code == 0, res.output
    assert _png(tmp_path / "run.png").shape[:2] == (H, W)
    n = read_recording(run).counts
    assert res.output.strip().startswith(
        f"wrote {tmp_path / 'run.png'} ({W}×{H} px): ")
    assert f"{n['state']} state, {n['truth']} truth, {n['control/errors']} error samples; phases: alignment" \
        in res.output


def test_a_truncated_recording_is_reported_up_to_its_end_and_says_so(recording, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    d = read_recording(cut, tolerant=True).damage
    assert d is not None
    res = CliRunner().invoke(app, ["report", str(cut), "--out", str(tmp_path / "cut.png")])
    assert res.exit_code == 0, res.output
    assert _png(tmp_path / "cut.png").shape[:2] == (H, W)
    assert res.output.strip().splitlines()[-1].startswith(
        f"warning: the recording is truncated at byte {d.offset} ({d.problem}); reported up to t = ")
    s = make_report(cut, tmp_path / "cut2.png")
    full = read_recording(recording).counts
    assert s.truncated == d
    assert 0 < s.samples["state"] < full["state"]
    assert s.t_end < SIM_S


def test_a_damaged_recording_names_the_offset_and_exits_2(recording, tmp_path):
    bad = tmp_path / "bad.mcap"
    data = bytearray(recording.read_bytes())
    chunks = _chunks(recording)
    off, n = chunks[len(chunks) // 2]
    for i in range(16):  # inside the chunk's compressed records: its CRC no longer matches
        data[off + 9 + n // 2 + i] ^= 0xFF
    bad.write_bytes(bytes(data))
    res = CliRunner().invoke(app, ["report", str(bad)])
    assert res.exit_code == 2
    line = res.output.strip()
    assert line.startswith(f"error: {bad}: damaged at byte {off}: bad Chunk record: "), line
    assert "\n" not in line and "Traceback" not in line
    with pytest.raises(RecordingError) as e:
        make_report(bad)
    assert e.value.offset == off
    assert not (tmp_path / "bad.png").exists()


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(MAGIC)
    cases = [
        (tmp_path / "missing.mcap", f"error: {tmp_path / 'missing.mcap'}: no such file"),
        (tmp_path, f"error: {tmp_path}: not a file"),
        (text, f"error: {text}: damaged at byte 0: not an MCAP file (bad magic)"),
        (empty, f"error: {empty}: no `state` messages before its damage at byte 8: nothing to report"),
    ]
    for path, expected in cases:
        res = CliRunner().invoke(app, ["report", str(path)])
        assert (res.exit_code, res.output.strip()) == (2, expected), path

