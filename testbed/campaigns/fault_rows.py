"""One row of the fault matrix from its run: `evaluate` turns the result document
(`MissionResult.to_json()`) and the recording's check into a `Row` whose `problems` say why
it fails, if it does."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from testbed.campaigns.fault_expectations import AFTER, TIME_EPS, Expectation, demand_on_time, safe_bound
from testbed.config import TestbedConfig
from testbed.recording.mcap_file import RecordingError, read_recording


def first_demand(path: str | Path, cfg: TestbedConfig, valve: str, t0: float) -> float | None:
    """Run time (s) of the first valve command at or after t0 that opens `valve` for longer
    than `demand_on_time`, from the recording's `control/commands`; None if there is none."""
    i = [v.name for v in cfg.thrusters.valve].index(valve)
    on_min = demand_on_time(cfg) + TIME_EPS
    for m in read_recording(path).messages("control/commands"):
        on = m.data.get("valve_on_times")
        if on and m.data["t"] >= t0 - TIME_EPS and on[i] > on_min:
            return float(m.data["t"])
    return None



@dataclass
class Row:
    """One fault kind at one phase: what happened and whether it passes."""

    kind: str
    phase: str
    expected_reason: str | None  # None: ridden through
    detect_bound_s: float
    t_inject: float | None = None  # s, run clock
    t_demand: float | None = None  # s, run clock: an on-demand fault's first demand
    refused: str | None = None  # a ridden-through wire fault: bad frames counted / frames the mock sent
    detected: bool = False
    detect_s: float | None = None  # after the injection
    reason: str | None = None  # the first trip's after the injection
    reason_ok: bool = False
    safe: bool = False
    braking: bool | None = None
    safe_s: float | None = None  # after the detection
    safe_bound_s: float | None = None
    burn_allowed: bool | None = None  # the expected reason allows a braking burn
    rest_reached: bool | None = None  # the mock's truth: at rest at the end (result's `rest`)
    rest_s: float | None = None  # at rest since, after the detection
    rest_speed_m_s: float | None = None  # at the end
    travel_m: float | None = None  # after the trip, until rest
    clearance_after_m: float | None = None  # least clearance to the rod after the trip (None: held)
    contacts_after: int | None = None
    outcome: str | None = None
    run_reason: str | None = None
    collisions: int | None = None
    table_violations: int | None = None
    recording: str | None = None  # its path
    recording_ok: bool = False
    exception: str | None = None
    sim_time_s: float | None = None
    wall_time_s: float | None = None
    problems: list[str] = field(default_factory=list)
    note: str = ""
    revision: str | None = None  # the code that ran the row (testbed.campaigns.engine.code_revision)
    worker: str | None = None  # the worker that ran it

    @property
    def passed(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        return asdict(self) | {"passed": self.passed}


def check_recording(path: str | Path, result: dict) -> str | None:
    """None when the run's recording is complete and readable with its result; else the problem."""
    try:
        rec = read_recording(path)
    except RecordingError as e:
        return str(e)
    except OSError as e:
        return f"{path}: cannot read: {e.strerror}"
    if not rec.complete:
        return f"{path}: no footer (the writer did not close it)"
    if not rec.run:
        return f"{path}: no 'run' metadata"
    meta = rec.metadata.get("result")
    if meta is None or "json" not in meta:
        return f"{path}: no 'result' metadata"
    try:
        stored = json.loads(meta["json"])
    except ValueError as e:
        return f"{path}: 'result' metadata is not JSON: {e}"
    for key in ("outcome", "reason"):
        if stored.get(key) != result.get(key):
            return f"{path}: recorded {key} {stored.get(key)!r}, the run's {result.get(key)!r}"
    trips = result.get("safety_trips") or []
    if trips:
        want = trips[0]["reason"]
        try:
            seen = {m.data.get("reason") for m in rec.messages("events") if m.data.get("kind") == "safety"}
        except RecordingError as e:
            return str(e)
        if want not in seen:
            return f"{path}: the {want} trip is not among the recorded events"
    return None


def injection_time(result: dict, kind: str) -> float | None:
    """Run time (s) the run's fault of `kind` was injected, None if its phase never came."""
    starts = [f["t"] for f in result.get("faults") or [] if f.get("kind") == kind and f.get("injected")]
    return float(starts[0]) if starts else None


def evaluate(kind: str, phase: str, exp: Expectation, cfg: TestbedConfig, result: dict | None,
             recording_problem: str | None = None, exception: str | None = None,
             recording: str | None = None, t_demand: float | None = None) -> Row:
    """The row of one run from its result dict (None when it raised: `exception`); `t_demand`
    the first demand of an on-demand fault (`first_demand`), its detection timed from there."""
    row = Row(kind, phase, exp.reason, exp.detect_bound_s, recording=recording, exception=exception,
              note=exp.note, t_demand=t_demand)
    p = row.problems
    if exception is not None:
        p.append(f"exception: {exception}")
        return row
    assert result is not None
    row.outcome, row.run_reason = result.get("outcome"), result.get("reason")
    row.collisions, row.table_violations = result.get("collisions"), result.get("table_violations")
    row.sim_time_s, row.wall_time_s = result.get("sim_time_s"), result.get("wall_time_s")
    t_inject = injection_time(result, kind)
    trips = result.get("safety_trips") or []
    if t_inject is None:
        p.append(f"not injected: the {phase} phase did not start {AFTER[phase]:g} s before the run ended")
    else:
        t0 = row.t_inject = t_inject
        early = [t for t in trips if t["t_detect"] < t0 - TIME_EPS]
        if early:
            p.append(f"tripped before the fault: {early[0]['reason']} at {early[0]['t_detect']:.3f} s")
        after = [t for t in trips if t["t_detect"] >= t0 - TIME_EPS]
        if exp.reason is None:
            _ridden_through(row, result, after)
        elif not after:
            demand = "" if not exp.on_demand else (
                "; never demanded" if t_demand is None else f"; first demanded at {t_demand:.2f} s")
            p.append("not detected" + (f" ({exp.note})" if exp.note else "") + demand)
        else:
            _first_trip(row, exp, cfg, after[0], t0, t_demand)
            _rest(row, result.get("rest"), after[0]["t_detect"])
    if exp.reason is None:
        if row.outcome not in ("placed", "timeout"):
            p.append(f"outcome {row.outcome} ({row.run_reason}), expected the mission to go on")
    elif row.outcome != "aborted" or row.run_reason != exp.reason:
        p.append(f"outcome {row.outcome} ({row.run_reason}), expected aborted ({exp.reason})")
    if row.collisions or row.table_violations:
        p.append(f"{row.collisions} collision(s), {row.table_violations} table violation(s)")
    row.recording_ok = recording_problem is None
    if recording_problem is not None:
        p.append(f"recording: {recording_problem}")
    return row


def _first_trip(row: Row, exp: Expectation, cfg: TestbedConfig, first: dict, t0: float,
                t_demand: float | None) -> None:
    """The first trip after the injection at t0: its reason, detection time and safe state."""
    p = row.problems
    row.detected, row.reason = True, first["reason"]
    row.detect_s = first["t_detect"] - t0
    row.reason_ok = first["reason"] == exp.reason
    if not row.reason_ok:
        p.append(f"trip reason {first['reason']}, expected {exp.reason}")
    since, t_from = (t0, "the injection") if not exp.on_demand else (t_demand, "the first demand")
    if since is None:
        p.append("no demand of the faulty part was recorded")
    elif first["t_detect"] - since > exp.detect_bound_s + TIME_EPS:
        p.append(f"detected {(first['t_detect'] - since) * 1e3:.0f} ms after {t_from}, bound "
                 f"{exp.detect_bound_s * 1e3:.0f} ms")
    row.braking = bool(first.get("braking"))
    row.safe_bound_s = safe_bound(cfg, row.braking)
    if first.get("t_safe") is None:
        p.append("safe state not reached")
    else:
        row.safe_s = first["t_safe"] - first["t_detect"]
        row.safe = row.safe_s <= row.safe_bound_s + TIME_EPS
        if not row.safe:
            p.append(f"safe state {row.safe_s:.3f} s after detection, bound {row.safe_bound_s:.3f} s")


def _rest(row: Row, rest: dict | None, t_detect: float) -> None:
    """The stop after the trip as the mock's truth shows it: at rest where a burn is allowed,
    and no contact after the trip."""
    from testbed.loop.safety import NO_BRAKE_REASONS  # noqa: PLC0415  keeps `testbed --help` fast

    p = row.problems
    row.burn_allowed = row.expected_reason not in {r.value for r in NO_BRAKE_REASONS}
    if rest is None:
        p.append("no stop of the base in the result")
        return
    row.rest_reached = bool(rest["reached"])
    row.rest_s = None if rest["t_s"] is None else rest["t_s"] - t_detect
    row.rest_speed_m_s = rest["speed_m_s"]
    row.travel_m, row.clearance_after_m = rest["travel_m"], rest["min_clearance_m"]
    row.contacts_after = int(rest.get("contacts") or 0)
    if row.burn_allowed and not row.rest_reached:
        speed = "?" if rest["speed_m_s"] is None else f"{rest['speed_m_s'] * 1e3:.1f} mm/s"
        p.append(f"the base did not come to rest ({speed} at the end)")
    if row.contacts_after:
        p.append(f"{row.contacts_after} contact(s) after the trip")


def _ridden_through(row: Row, result: dict, trips_after: list[dict]) -> None:
    """A fault the stack must ride through: no trip, and every malformed frame the mock sent
    refused and counted by the master (its bad-frame count equals the mock's)."""
    p = row.problems
    if trips_after:
        p.append(f"tripped on a fault to ride through: {trips_after[0]['reason']} at "
                 f"{trips_after[0]['t_detect']:.3f} s")
    bus = result.get("can") or {}
    sent = sum((bus.get("mock_babbled") or {}).values())
    row.refused = f"{bus.get('bad_total', 0)} / {sent}"
    row.detected = sent > 0 and bus.get("bad_total") == sent
    row.safe = not trips_after
    if not sent:
        p.append("the mock sent no malformed frame")
    elif bus.get("bad_total") != sent:
        p.append(f"{bus.get('bad_total')} bad frames counted, the mock sent {sent}")

