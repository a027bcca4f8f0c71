"""A babbling node (malformed CAN frames at full bus rate): the mock fills every bit
the other nodes leave on the 1 Mbit/s bus with malformed frames; the full stack must refuse and
count each one, name its CAN id, trip nothing and lose nothing."""

from __future__ import annotations

from dataclasses import replace

import pytest

from testbed.campaigns.fault_matrix import evaluate, expectations
from testbed.mission.scenario import Fault, load_scenario
from testbed.mission.sim import RunOptions, run_mission

RUN_S = 4.0


@pytest.fixture(scope="module")
def runs(cfg):
    """The same full-stack start of the default mission, without and with 2 s of babble."""
    base = load_scenario("default", cfg)
    babble = replace(base, faults=(Fault("babble", t=1.5, params={"duration": 2.0}),))
    return (run_mission(cfg, base, RunOptions(seed=1, max_time=RUN_S)),
            run_mission(cfg, babble, RunOptions(seed=1, max_time=RUN_S)))


def test_every_babbled_frame_is_refused_counted_and_named(runs):
    quiet, loud = runs
    bus = loud.can
    sent = bus["mock_babbled"]
    assert set(sent) == {"unknown_id", "wrong_length", "remote", "out_of_range"}
    # at 1 Mbit/s the babbler gets the ~55 % the testbed leaves: thousands of frames a second
    assert sum(sent.values()) > 2.0 * 4000
    assert bus["bad_total"] == sum(sent.values())
    by_reason = bus["bad_frames"]
    assert by_reason["unknown_id"] == sent["unknown_id"]
    assert by_reason["remote_frame"] == sent["remote"]
    assert by_reason["out_of_range"] == sent["out_of_range"]
    assert by_reason["short_frame"] + by_reason["wrong_dlc"] == sent["wrong_length"]
    assert quiet.can["bad_total"] == 0 and quiet.can["mock_babbled"] == {}
    # the bus was full, and the master still saw it as healthy (no error frames, active)
    assert bus["peak_load"] > 0.95 > quiet.can["peak_load"]
    assert bus["state"] == "active" and bus["error_frames"] == 0
    text = "\n".join(bus["recent_bad"])
    assert "id=0x7E" in text and "unknown_id" in text
    assert "heartbeat: 0 bytes, expected 1" in text or "remote frame on a drive COB-ID" in text


def test_nothing_is_lost_and_nothing_trips(runs):
    quiet, loud = runs
    assert loud.safety_trips == [] and loud.outcome == quiet.outcome == "timeout"
    for key in ("missed_tpdo", "sequence_gaps"):
        assert loud.can[key] == quiet.can[key]
    # every good frame came through in the same tick: the estimate is the same to the last bit
    assert loud.estimation_error == quiet.estimation_error
    assert loud.phases == quiet.phases
    assert loud.estimator_health.accepted == quiet.estimator_health.accepted


def test_the_fault_matrix_row_of_a_babble_rides_through(cfg, runs):
    _, loud = runs
    exp = expectations(cfg)["babble"]
    assert exp.reason is None
    doc = loud.to_json()  # the fault matrix judges a row on the result's document
    row = evaluate("babble", "alignment", exp, cfg, doc)
    assert row.passed, row.problems
    assert row.refused == f"{loud.can['bad_total']} / {loud.can['bad_total']}" and row.safe
    short = doc | {"can": loud.can | {"bad_total": loud.can["bad_total"] - 3}}
    assert evaluate("babble", "alignment", exp, cfg, short).problems == [
        f"{loud.can['bad_total'] - 3} bad frames counted, the mock sent {loud.can['bad_total']}"]
    trip = {"reason": "stale_gyro", "t_detect": 2.0, "t_safe": 2.0, "time_to_safe_s": 0.0, "braking": False}
    tripped = doc | {"safety_trips": [trip], "outcome": "aborted", "reason": "stale_gyro"}
    assert evaluate("babble", "alignment", exp, cfg, tripped).problems == [
        "tripped on a fault to ride through: stale_gyro at 2.000 s",
        "outcome aborted (stale_gyro), expected the mission to go on"]
