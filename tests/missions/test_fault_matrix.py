"""The fault matrix (`testbed faults`): the row logic on canned results, the recording
check on small MCAP files, and a real two-row matrix through the CLI (2 workers)."""

from __future__ import annotations

import json
import re

import pytest
from paths import REPO
from typer.testing import CliRunner

from testbed.campaigns.fault_matrix import (
    AFTER,
    DEMAND_WAIT_S,
    PHASE_MARGIN,
    PHASE_START,
    PHASES,
    check_recording,
    demand_on_time,
    evaluate,
    expectations,
    first_demand,
    max_time,
)
from testbed.cli import faults  # noqa: F401  registers `testbed faults`
from testbed.cli.main import app
from testbed.config import default_config
from testbed.messages import Event, ValveCommand
from testbed.mission.scenario import FAULT_KINDS
from testbed.recording.mcap_file import open_run_recording, read_recording
from testbed.telemetry.payloads import commands_payload, event_payload

CFG = default_config()
EXP = expectations(CFG)
TICK = 1.0 / CFG.rates.joint_loop
T0 = 6.048


def result(reason="stale_gyro", t_detect=T0 + 0.016, t_safe=None, braking=False, outcome="aborted",
           run_reason=None, t_inject=T0, trips=None, kind="imu_silent", rest=None, **extra) -> dict:
    """A run_mission result dict with one fault and one trip (as sim.run_mission shapes them);
    the base at rest 1.2 s after the trip unless `rest` says otherwise."""
    t_safe = t_detect if t_safe is None else t_safe
    rest = {"reached": True, "t_s": t_detect + 1.2, "t_stop_s": t_detect, "speed_m_s": 0.0004,
            "rate_deg_s": 0.05, "travel_m": 0.019, "min_clearance_m": 0.25, "cause": reason,
            "contacts": 0} | (rest or {})
    trips = trips if trips is not None else [
        {"reason": reason, "t_detect": t_detect, "t_safe": t_safe,
         "time_to_safe_s": None if t_safe is None else t_safe - t_detect, "braking": braking, "detail": {}}]
    return {"outcome": outcome, "reason": run_reason or reason, "collisions": 0, "table_violations": 0,
            "sim_time_s": 8.0, "wall_time_s": 10.0, "safety_trips": trips, "rest": rest,
            "faults": [] if t_inject is None else [{"t": t_inject, "kind": kind, "injected": True}]} | extra


def row(res, recording_problem=None, kind="imu_silent"):
    return evaluate(kind, "alignment", EXP[kind], CFG, res, recording_problem)


def test_every_kind_has_an_expectation_and_the_matrix_covers_the_phases():
    assert list(EXP) == list(FAULT_KINDS)
    assert set(PHASES) == {"alignment", "acquisition", "task"} == set(AFTER)
    # the bounds of tests/missions/test_faults.py
    assert EXP["estop"].detect_bound_s == pytest.approx(0.05 + 2 * TICK)
    assert EXP["imu_silent"].detect_bound_s == pytest.approx(0.020 + 3 * TICK)
    assert EXP["overrun_storm"].detect_bound_s == pytest.approx((CFG.safety.overrun_budget + 2) * TICK)
    assert EXP["drive_silent"].reason == "stale_joints"


def test_each_row_runs_past_the_injection_and_detection_the_last_matrix_measured():
    """`max_time` (a row's run is cut there before a detection) and PHASE_START (when a phase is
    expected to begin) against the injection times docs/fault-matrix.md measured on the real
    stack: a mission that got slower injects later, and its rows would read "not injected" or
    time out before the fault is detected."""
    text = (REPO / "docs" / "fault-matrix.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| (\w+) \| (alignment|acquisition|task) \| ([\d.]+) s \|", text, re.M)
    assert {(k, ph) for k, ph, _ in rows} == {(k, ph) for k in FAULT_KINDS for ph in PHASES}
    for kind, phase, t in rows:
        t_inject, e = float(t), EXP[kind]
        assert t_inject - AFTER[phase] <= PHASE_MARGIN * PHASE_START[phase], (kind, phase)
        wait = DEMAND_WAIT_S if e.on_demand else 0.0
        assert max_time(CFG, phase, kind) >= t_inject + wait + e.detect_bound_s, (kind, phase)


def test_a_detected_fault_in_bound_safe_at_once_with_a_good_recording_passes():
    r = row(result())
    assert r.passed, r.problems
    assert r.detected and r.reason_ok and r.safe and r.recording_ok
    assert r.detect_s == pytest.approx(0.016)
    assert r.safe_s == 0.0 and r.t_inject == T0


def test_an_undetected_fault_fails_and_says_so():
    r = row(result(trips=[], outcome="timeout", run_reason="timeout", kind="valve_stuck_closed"),
            kind="valve_stuck_closed")
    assert not r.passed and not r.detected
    note = EXP["valve_stuck_closed"].note
    assert r.problems == ["not detected" + (f" ({note})" if note else "") + "; never demanded",
                          "outcome timeout (timeout), expected aborted (valve_stuck)"]


def test_a_latent_valve_fault_is_timed_from_its_first_demand():
    """A closed valve nobody commands open has no effect: the bound runs from the first demand."""
    e = EXP["valve_stuck_closed"]
    assert e.on_demand and not EXP["valve_stuck_open"].on_demand
    assert e.params_at("alignment") == {"valve": "FL_y"} and e.params_at("task") == {"valve": "FL_x"}
    # due open at all only past the open delay (4 ms) and the watch's slack at both ends (2 x 5 ms)
    assert demand_on_time(CFG) == pytest.approx(0.004 + 2 * 0.005)
    assert max_time(CFG, "acquisition", "valve_stuck_closed") == pytest.approx(
        max_time(CFG, "acquisition") + DEMAND_WAIT_S)
    trip = dict(reason="valve_stuck", kind="valve_stuck_closed")
    late = result(t_detect=T0 + 9.0, **trip)  # 9 s after the injection, 2 s after the first demand
    r = evaluate("valve_stuck_closed", "alignment", e, CFG, late, t_demand=T0 + 7.0)
    assert r.passed, r.problems
    assert r.t_demand == T0 + 7.0 and r.detect_s == pytest.approx(9.0)
    slow = evaluate("valve_stuck_closed", "alignment", e, CFG, late, t_demand=T0 + 5.0)
    assert slow.problems == ["detected 4000 ms after the first demand, bound 3000 ms"]
    unknown = evaluate("valve_stuck_closed", "alignment", e, CFG, late, t_demand=None)
    assert unknown.problems == ["no demand of the faulty part was recorded"]
    # a fault that is not on demand keeps its bound from the injection
    assert row(result(t_detect=T0 + 0.040)).problems == ["detected 40 ms after the injection, bound 32 ms"]


def test_first_demand_is_the_first_long_enough_opening_after_the_injection(tmp_path):
    path = tmp_path / "demand.mcap"
    rec = open_run_recording(path, config_toml="", scenario="default", seed=1)
    names = [v.name for v in CFG.thrusters.valve]
    i = names.index("FL_y")

    def valves(t, on_fl_y):
        on = [0.05] * len(names)
        on[i] = on_fl_y
        rec.write("control/commands", commands_payload(t, valves=ValveCommand(t, on, 0.1)))

    valves(5.0, 0.090)  # before the injection
    valves(6.1, 0.014)  # never due open: a status frame cannot see it closed
    rec.write("control/commands", commands_payload(6.15))  # a tick with no valve command
    valves(6.2, 0.016)
    valves(6.3, 0.090)
    rec.close()
    assert first_demand(path, CFG, "FL_y", T0) == pytest.approx(6.2)
    assert first_demand(path, CFG, "FL_y", 6.25) == pytest.approx(6.3)
    assert first_demand(path, CFG, "FL_y", 7.0) is None


def test_the_wrong_reason_or_a_late_detection_fails():
    r = row(result(reason="estimator"))
    assert not r.reason_ok
    assert r.problems == ["trip reason estimator, expected stale_gyro",
                          "outcome aborted (estimator), expected aborted (stale_gyro)"]
    late = row(result(t_detect=T0 + 0.040))
    assert late.problems == ["detected 40 ms after the injection, bound 32 ms"]


def test_the_safe_state_must_be_reached_within_its_bound():
    assert row(result(t_safe=T0 + 0.016 + 3.0, braking=True)).passed  # a braking burn of 3 s
    slow = row(result(t_safe=T0 + 0.016 + 0.5))  # no burn: valves close at once
    assert slow.problems == [f"safe state 0.500 s after detection, bound {TICK:.3f} s"]
    never = row(result(trips=[{"reason": "stale_gyro", "t_detect": T0 + 0.01, "t_safe": None,
                               "time_to_safe_s": None, "braking": True, "detail": {}}]))
    assert never.problems == ["safe state not reached"]


def test_a_burn_reason_must_end_at_rest_and_no_row_may_touch_after_the_trip():
    drive = dict(reason="drive_fault", kind="drive_fault", braking=True, t_detect=T0 + 0.004, t_safe=T0 + 1.3)
    r = evaluate("drive_fault", "alignment", EXP["drive_fault"], CFG, result(**drive))
    assert r.passed, r.problems
    assert (r.burn_allowed, r.rest_reached) == (True, True) and r.rest_s == pytest.approx(1.2)
    coasting = result(**drive, rest={"reached": False, "t_s": None, "speed_m_s": 0.0213})
    r = evaluate("drive_fault", "alignment", EXP["drive_fault"], CFG, coasting)
    assert r.problems == ["the base did not come to rest (21.3 mm/s at the end)"]
    # stale_gyro forbids a burn: coasting on is the design's safe state, not a failure
    r = row(result(rest={"reached": False, "t_s": None, "speed_m_s": 0.031}))
    assert r.passed and r.burn_allowed is False and r.rest_reached is False
    touched = row(result(rest={"contacts": 2, "min_clearance_m": 0.0}))
    assert touched.problems == ["2 contact(s) after the trip"]


def test_a_trip_before_the_fault_a_missing_injection_or_contact_fails():
    early = [{"reason": "geofence", "t_detect": 3.0, "t_safe": 3.0, "time_to_safe_s": 0.0, "braking": False}]
    r = row(result(trips=early + result()["safety_trips"]))
    assert r.problems == ["tripped before the fault: geofence at 3.000 s"]
    assert row(result(t_inject=None)).problems[0] == ("not injected: the alignment phase did not start "
                                                      "6 s before the run ended")
    assert row(result(collisions=1)).problems == ["1 collision(s), 0 table violation(s)"]


def test_a_recording_problem_or_an_exception_fails_the_row():
    r = row(result(), recording_problem="x.mcap: no footer")
    assert not r.recording_ok and r.problems == ["recording: x.mcap: no footer"]
    e = evaluate("bus_off", "task", EXP["bus_off"], CFG, None, exception="ValueError: boom")
    assert not e.passed and e.problems == ["exception: ValueError: boom"] and e.exception == "ValueError: boom"


def _recording(path, res, trip_reason="stale_gyro", close=True):
    rec = open_run_recording(path, config_toml="", scenario="default", seed=1)
    rec.write("events", event_payload(Event(6.06, "safety", trip_reason, {"reason": trip_reason})))
    rec.add_metadata("result", {"json": json.dumps(res)})
    if close:
        rec.close()
    return rec


def test_check_recording_wants_it_complete_with_the_result_and_the_trip(tmp_path):
    res = result()
    good = tmp_path / "good.mcap"
    _recording(good, res)
    assert check_recording(good, res) is None
    assert check_recording(good, res | {"reason": "bus_off"}) == (
        f"{good}: recorded reason 'stale_gyro', the run's 'bus_off'")
    other = tmp_path / "other.mcap"
    _recording(other, res, trip_reason="bus_off")
    assert check_recording(other, res) == f"{other}: the stale_gyro trip is not among the recorded events"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:-40])
    assert check_recording(cut, res).startswith(f"{cut}: damaged at byte ")
    assert check_recording(tmp_path / "none.mcap", res) == (
        f"{tmp_path / 'none.mcap'}: cannot open: No such file or directory")


def test_bad_options_are_refused_with_the_known_names(tmp_path):
    r = CliRunner().invoke(app, ["faults", "--phases", "landing", "--out", str(tmp_path)])
    assert r.exit_code == 2
    assert "--phases 'landing': unknown 'landing'; choose from alignment, acquisition, task" in r.output
    r = CliRunner().invoke(app, ["faults", "--kinds", "estop,meteor", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--kinds 'estop,meteor': unknown 'meteor'; choose from estop," in r.output
    r = CliRunner().invoke(app, ["faults", "--workers", "0", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--workers 0: need at least one" in r.output


def test_two_faults_at_alignment_through_the_cli(tmp_path):
    """Real full-stack runs on 2 workers: both rows pass, matrix.json and the markdown written."""
    out, doc = tmp_path / "faults", tmp_path / "fault-matrix.md"
    r = CliRunner().invoke(app, ["faults", "--phases", "alignment", "--kinds", "imu_silent,estop",
                                 "--workers", "2", "--out", str(out), "--doc", str(doc)])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "matrix.json").read_text())
    assert m["passed"] and [(x["kind"], x["phase"]) for x in m["rows"]] == [("imu_silent", "alignment"),
                                                                            ("estop", "alignment")]
    # off a terminal: each row as it finishes (in the order the workers end them), then 50 %, 100 %
    said = [line for line in r.output.splitlines() if re.match(r"^ *([12]/2|\d+ %) ", line)]
    rows = {x["kind"]: x for x in m["rows"]}
    assert sorted(line[7:] for line in said[0:3:2]) == sorted(
        f"{k} at alignment: trip {x['reason']} {x['detect_s'] * 1e3:.0f} ms after the injection; pass"
        for k, x in rows.items())
    assert [line[:5] for line in said] == ["  1/2", " 50 %", "  2/2", "100 %"]
    assert m["command"] == (f"testbed faults --phases alignment --kinds imu_silent,estop --workers 2 "
                            f"--out {out} --doc {doc}")
    for x in m["rows"]:
        assert x["passed"] and x["detected"] and x["reason"] == x["expected_reason"], x
        assert x["t_inject"] == pytest.approx(PHASE_START["alignment"] + AFTER["alignment"], abs=2 * TICK)
        assert 0 <= x["detect_s"] <= x["detect_bound_s"] and x["safe"]
        rec = read_recording(x["recording"])
        assert rec.complete and json.loads(rec.metadata["result"]["json"])["reason"] == x["expected_reason"]
    text = doc.read_text()
    assert f"- git revision: `{m['git_revision']}`" in text and f"- command: `{m['command']}`" in text
    assert "| imu_silent | alignment | 6.05 s | yes, 16 ms (≤ 32 ms) | stale_gyro | yes, 0 ms |" in text
    assert "2 of 2 rows pass" in text


def test_a_run_that_raises_is_a_failed_row_not_a_crash(tmp_path, monkeypatch):
    import testbed.mission.sim

    def boom(cfg, scenario, opts):
        f = scenario.faults[0]
        raise RuntimeError(f"the plant exploded {f.after:g} s into {f.phase}")

    monkeypatch.setattr(testbed.mission.sim, "run_mission", boom)
    out = tmp_path / "faults"
    r = CliRunner().invoke(app, ["faults", "--phases", "task,alignment", "--kinds", "bus_off", "--workers", "1",
                                 "--out", str(out)])
    assert r.exit_code == 1, r.output
    assert "FAILED bus_off at task: exception: RuntimeError: the plant exploded 2 s into P3" in r.output
    rows = json.loads((out / "matrix.json").read_text())["rows"]
    assert [(x["phase"], x["exception"], x["passed"]) for x in rows] == [
        ("task", "RuntimeError: the plant exploded 2 s into P3", False),
        ("alignment", "RuntimeError: the plant exploded 6 s into P1", False)]
