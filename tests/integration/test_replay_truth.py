"""Replay of the truth modes' recordings: `testbed sim --truth --bus` replays identically through
its recorded states (the poses came from the mock's truth, which no recorded sensor saw);
`testbed sim --truth` (no bus) is refused in one line naming the mode and what to use instead;
a replay that ends before its recording counts its ticks consistently."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

import testbed.cli.replay  # noqa: F401  registers the commands
import testbed.cli.sim  # noqa: F401
import testbed.mission.assembly as assembly_mod
from testbed.cli.main import app
from testbed.recording.mcap_file import read_recording
from testbed.recording.replay import ReplayError, into_mock, replay
from testbed.recording.truth_states import TRUTH_STATES

RUN_TIME = "4"  # s of run time: start-up, then the alignment under way
RUNNER = CliRunner()
REFUSED = ("recorded by `testbed sim --truth` (the mock's devices by direct calls: no CAN frames for the drivers "
           "to replay); use `testbed replay --into-mock`, or record with --truth --bus or the full stack")


def _sim(path, *mode: str) -> dict:
    out = path.with_suffix(".json")
    r = RUNNER.invoke(app, ["sim", "--scenario", "case3", *mode, "--max-time", RUN_TIME, "--record", str(path),
                            "--no-telemetry", "--json", str(out)])
    assert r.exit_code == 3, r.output  # not placed: the run times out
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def truth_bus(tmp_path_factory):
    path = tmp_path_factory.mktemp("truth-bus") / "case3-truth-bus.mcap"
    return path, _sim(path, "--truth", "--bus")


@pytest.fixture(scope="module")
def truth_direct(tmp_path_factory):
    path = tmp_path_factory.mktemp("truth") / "case3-truth.mcap"
    return path, _sim(path, "--truth")


def test_a_truth_bus_recording_replays_identically_through_its_recorded_states(truth_bus):
    path, res = truth_bus
    rec = read_recording(path)
    ticks = rec.counts["control/commands"]
    assert rec.counts[TRUTH_STATES] >= ticks > 0.9 * float(RUN_TIME) * 250
    s = replay(path)
    assert s.identical, s.differences[:3]
    assert (s.ticks, s.differing_ticks, s.unreplayed_ticks) == (ticks, 0, 0)
    assert s.can["identical"] and s.can["rx_delivered"] == s.can["rx_total"] > 0
    assert s.can["tx_matched"] == s.can["tx_total"] > 0
    assert (s.outcome, s.reason) == (s.recorded_outcome, s.recorded_reason) == (res["outcome"], res["reason"])
    r = RUNNER.invoke(app, ["replay", str(path)])
    assert r.exit_code == 0, r.output
    assert "identical: every command of every tick as recorded" in r.output


def test_a_changed_controller_differs_on_the_truth_bus_replay(truth_bus, monkeypatch):
    """The recorded states are the source: a controller that reads them otherwise is found."""
    real = assembly_mod.build_controller

    def changed(*args, **kwargs):
        ctl = real(*args, **kwargs)
        torques = ctl.law.joint_torques
        ctl.law.joint_torques = lambda *a, **k: 1.25 * torques(*a, **k)
        return ctl

    monkeypatch.setattr(assembly_mod, "build_controller", changed)
    s = replay(truth_bus[0])
    assert not s.identical and 0 < s.differing_ticks <= s.ticks
    assert set(s.differences[0]["fields"]) == {"joint_torque"}


def test_a_truth_recording_without_the_bus_is_refused_in_one_line_naming_its_mode(truth_direct):
    path, _ = truth_direct
    with pytest.raises(ReplayError) as e:
        replay(path)
    assert str(e.value) == f"{path}: {REFUSED}"
    r = RUNNER.invoke(app, ["replay", str(path)])
    assert (r.exit_code, r.output.count("\n")) == (2, 1), r.output
    assert r.output == f"error: {path}: {REFUSED}\n"
    # what it points to works on that recording: the commands into the mock (through its CAN
    # drivers, which quantize the torques the direct calls took as they were) follow the run
    doc = into_mock(path)
    assert doc["ticks"] == read_recording(path).counts["control/commands"]
    assert doc["samples"] > 0 and doc["base_position_max_m"] < 1e-5


def test_a_replay_that_ends_early_counts_its_ticks_consistently(truth_bus, monkeypatch):
    """The replay's safety stage never arms: start-up gives up after 3 s, while the recording
    runs on; the recorded ticks it never reached are counted apart, not as differing ticks."""
    monkeypatch.setattr(assembly_mod.SafetySupervisor, "arm", lambda self, t: False)
    s = replay(truth_bus[0])
    recorded = read_recording(truth_bus[0]).counts["control/commands"]
    assert (s.outcome, s.reason) == ("aborted", "startup") and not s.identical
    assert 0 < s.differing_ticks <= s.ticks < recorded
    assert s.ticks + s.unreplayed_ticks == recorded
    doc = s.as_dict()
    assert doc["differing_ticks"] <= doc["ticks"] and doc["unreplayed_ticks"] == recorded - doc["ticks"]
