"""The fault matrix (`testbed faults`): every fault the mock can inject, at each
phase of the default mission, full stack; per row: detected (and when), the trip reason
against the expected one, the safe state reached (and when), the outcome, the recording
complete and readable, no exception.

Each row runs the default mission (EKF state, every device on the CAN bus, rendered camera,
mock imperfections on, seeded) with one `[[faults]]` entry `phase = P<n>, after = AFTER[phase]`
(`testbed.mission.fault_schedule`: injected AFTER seconds into the phase), recorded to
DIR/<kind>-<phase>.mcap. A detected fault ends the run by itself (abort, the settle time, any
braking burn to its bounded end); `max_time` only bounds a fault that is not detected.

`EXPECTED` (via `expectations(cfg)`) is the table of tests/missions/test_faults.py, completed for the
kinds that file does not inject: what each fault is injected as, the trip reason it must cause
first and the detection bound after the injection. A row passes when all of these hold:

- the fault was injected (its phase was reached) and nothing tripped before it;
- the first trip after it has the expected reason, within the detection bound;
- the safe state was reached: at once (one joint tick) or after a braking burn no longer
  than the safety stage's `max_brake_time` (+ one tick), `braking` meaning valve pulses were
  sent after the trip;
- the base came to rest (the result's `rest`, from the mock's truth) if the trip reason allows a
  braking burn (not in `NO_BRAKE_REASONS`), and nothing touched after the trip;
- the run ended `aborted` with that reason, no collision, no table violation;
- the recording reads back (`read_recording`, not tolerant), is complete (footer) and holds
  the run's "run" and "result" metadata, the latter with this run's outcome and reason, and
  the trip as a recorded safety event;
- the run raised no exception (a run that raises is a failed row with the exception's text).

A fault the stack must ride through (`reason` None: the babbling node) passes instead when
nothing trips, the mission goes on, and the master refused and counted every malformed frame
the mock sent. A latent fault (`on_demand`: a valve stuck closed) is timed from its first
demand instead of its injection.
"""

from __future__ import annotations

import json
import shlex
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

from rich.console import Console
from rich.table import Table
from rich.text import Text

from testbed.campaigns.engine import Engine, LocalPool
from testbed.campaigns.montecarlo import campaign_progress  # the campaigns' progress bar
from testbed.config import TestbedConfig, load_config
from testbed.json_payload import encode
from testbed.mission.scenario import FAULT_KINDS, Fault
from testbed.recording.mcap_file import RecordingError, git_revision, read_recording

# Mission phase (the result's `phases[].name`) -> the scenario's fault `phase` key.
PHASES = {"alignment": "P1", "acquisition": "P2", "task": "P3"}
# Seconds into the phase the fault starts. Alignment: 6 s, the base turning and translating
# (the instant tests/missions/test_faults.py validated); acquisition and task: 2 s, the approach under
# way and the carry just started (the grasp closes the acquisition phase).
AFTER = {"alignment": 6.0, "acquisition": 2.0, "task": 2.0}
# Phase starts (s, run clock) of the default mission, full stack, seed 1, measured once
# (alignment 0.05, acquisition 19.95, task 41.13; placed at 113.8 s). Only `max_time` uses them,
# with PHASE_MARGIN: a row whose phase starts later is reported "not injected", never wrong.
PHASE_START = {"alignment": 0.05, "acquisition": 19.95, "task": 41.13}
PHASE_MARGIN = 1.1
SCENARIO = "default"
SEED = 1
ESTOP_FRAME_PERIOD = 0.05  # s, the e-stop node's frame period (the DBC's ESTOP_STATE cycle)
_TIME_EPS = 1e-9
MATRIX_JSON = "matrix.json"
DEMAND_WAIT_S = 20.0  # s a row of an on-demand fault runs past its injection for the first demand


@dataclass(frozen=True)
class Expectation:
    """How one fault kind is injected and what the stack must do about it."""

    params: dict
    # The first trip's reason (TripReason value), also the run's abort reason. None: a fault
    # the stack must ride through (refuse what is wrong, lose nothing, trip nothing).
    reason: str | None
    detect_bound_s: float  # detection after the injection (after its first demand: `on_demand`), at most
    injected_as: str
    note: str = ""  # a known gap, when the current stack does not detect the fault
    phase_params: Mapping[str, dict] = field(default_factory=dict)  # per phase, over `params`
    # A latent fault (a valve that does not open) has no effect, so nothing can show it, until
    # the mission asks for what failed: its detection is timed from that first demand.
    on_demand: bool = False

    def params_at(self, phase: str) -> dict:
        return dict(self.params) | dict(self.phase_params.get(phase, {}))


def expectations(cfg: TestbedConfig) -> dict[str, Expectation]:
    """The expected trip reason and detection bound of every fault kind (FAULT_KINDS order)."""
    tick = 1.0 / cfg.rates.joint_loop
    gyro = cfg.safety.stale_gyro + 3 * tick
    vision = cfg.safety.stale_vision + 0.05
    valve = 0.3  # 3 valve-status frames + a PWM period
    imu = [cfg.imu.can_id]
    # A valve that does not open shows it only while it is commanded open long enough to be
    # seen in 3 status frames: seconds, depending on the thrust the maneuver asks of it.
    closed = 3.0
    # The stuck-closed valve of each phase is one its maneuvers fire (default mission, seed 1,
    # full stack): FL_y turns the base in alignment (first >= 25 ms pulse 3.3 s after the
    # injection) and carries the first correction of the acquisition's station keeping (11.9 s
    # after); FL_x pushes the carry (task). FL_x itself is first fired in the task phase.
    closed_valve = {"alignment": {"valve": "FL_y"}, "acquisition": {"valve": "FL_y"}}
    table = {
        "estop": Expectation({}, "estop_hardware", ESTOP_FRAME_PERIOD + 2 * tick,
                             "e-stop node reports pressed"),
        "drive_fault": Expectation({"joint": "theta2"}, "drive_fault", 3 * tick, "EMCY + FAULT, theta2"),
        "drive_silent": Expectation({"joint": "theta1p"}, "stale_joints", 6 * tick,
                                    "drive theta1p sends nothing"),
        "imu_silent": Expectation({}, "stale_gyro", gyro, "no gyro frames"),
        "imu_self_test": Expectation({}, "stale_gyro", gyro, "gyro frames flagged self-test failed"),
        "camera_dark": Expectation({"duration": 1.0}, "stale_vision", vision, "black frames for 1 s"),
        "markers_occluded": Expectation({}, "stale_vision", vision, "every marker covered"),
        "bus_off": Expectation({"duration": 0.5}, "bus_off", 3 * tick, "master bus-off for 0.5 s"),
        "valve_stuck_open": Expectation({"valve": "FL_x"}, "valve_stuck", valve, "valve FL_x stays open"),
        "valve_stuck_closed": Expectation({"valve": "FL_x"}, "valve_stuck", closed,
                                          "a valve the phase fires stays closed", phase_params=closed_valve,
                                          on_demand=True),
        "valve_board_ignore": Expectation({}, "valve_stuck", closed,
                                          "valve board ignores commands (its watchdog closes them)"),
        "frame_drop": Expectation({"ids": imu, "count": 100}, "stale_gyro", gyro,
                                  "the next 100 gyro frames dropped (0.5 s)"),
        "frame_corrupt": Expectation({"how": "range", "ids": imu, "count": 100}, "stale_gyro", gyro,
                                     "the next 100 gyro frames out of range (0.5 s)"),
        "babble": Expectation({"load": 1.0, "duration": 2.0}, None, 0.0,
                              "a node fills every free bit of the bus with malformed frames for 2 s"),
        "overrun_storm": Expectation({"count": 60, "extra": 0.010}, "overrun",
                                     (cfg.safety.overrun_budget + 2) * tick, "60 ticks 10 ms late"),
    }
    return {k: table[k] for k in FAULT_KINDS}


def safe_bound(cfg: TestbedConfig, braking: bool) -> float:
    """Time (s) from detection to the safe state, at most: one tick, or the braking burn's cap."""
    from testbed.loop.safety import SafetySupervisor  # noqa: PLC0415  keeps `testbed --help` fast

    tick = 1.0 / cfg.rates.joint_loop
    return (SafetySupervisor(cfg).max_brake_time if braking else 0.0) + tick


def max_time(cfg: TestbedConfig, phase: str, kind: str | None = None) -> float:
    """Simulated seconds a row may run: its injection (with margin), the wait for the first
    demand of an on-demand fault, detection, brake, settle."""
    exp = expectations(cfg)
    worst_detect = max(e.detect_bound_s for e in exp.values())
    wait = DEMAND_WAIT_S if kind is not None and exp[kind].on_demand else 0.0
    settle = 1.0  # RunOptions.settle_after_end
    return (PHASE_MARGIN * PHASE_START[phase] + AFTER[phase] + wait + worst_detect + safe_bound(cfg, True)
            + settle + 1.0)


def demand_on_time(cfg: TestbedConfig) -> float:
    """The on-time (s) a command must exceed for the valve to be due open at all (ValveWatch:
    after the open delay and the inner slack, before the on-time's end less that slack): the
    first such command is a closed valve's first chance to show in a VALVE_STATUS frame."""
    from testbed.loop.can_io import ValveWatch  # noqa: PLC0415  keeps `testbed --help` fast

    w = ValveWatch(cfg)
    return w.open_delay + 2 * w.inner


def first_demand(path: str | Path, cfg: TestbedConfig, valve: str, t0: float) -> float | None:
    """Run time (s) of the first valve command at or after t0 that opens `valve` for longer
    than `demand_on_time`, from the recording's `control/commands`; None if there is none."""
    i = [v.name for v in cfg.thrusters.valve].index(valve)
    on_min = demand_on_time(cfg) + _TIME_EPS
    for m in read_recording(path).messages("control/commands"):
        on = m.data.get("valve_on_times")
        if on and m.data["t"] >= t0 - _TIME_EPS and on[i] > on_min:
            return float(m.data["t"])
    return None


# -- one row ------------------------------------------------------------------------------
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
        early = [t for t in trips if t["t_detect"] < t0 - _TIME_EPS]
        if early:
            p.append(f"tripped before the fault: {early[0]['reason']} at {early[0]['t_detect']:.3f} s")
        after = [t for t in trips if t["t_detect"] >= t0 - _TIME_EPS]
        if exp.reason is None:
            _ridden_through(row, result, after)
        elif not after:
            demand = "" if not exp.on_demand else (
                "; never demanded" if t_demand is None else f"; first demanded at {t_demand:.2f} s")
            p.append("not detected" + (f" ({exp.note})" if exp.note else "") + demand)
        else:
            first = after[0]
            row.detected, row.reason = True, first["reason"]
            row.detect_s = first["t_detect"] - t0
            row.reason_ok = first["reason"] == exp.reason
            if not row.reason_ok:
                p.append(f"trip reason {first['reason']}, expected {exp.reason}")
            since, t_from = (t0, "the injection") if not exp.on_demand else (t_demand, "the first demand")
            if since is None:
                p.append("no demand of the faulty part was recorded")
            elif first["t_detect"] - since > exp.detect_bound_s + _TIME_EPS:
                p.append(f"detected {(first['t_detect'] - since) * 1e3:.0f} ms after {t_from}, bound "
                         f"{exp.detect_bound_s * 1e3:.0f} ms")
            row.braking = bool(first.get("braking"))
            row.safe_bound_s = safe_bound(cfg, row.braking)
            if first.get("t_safe") is None:
                p.append("safe state not reached")
            else:
                row.safe_s = first["t_safe"] - first["t_detect"]
                row.safe = row.safe_s <= row.safe_bound_s + _TIME_EPS
                if not row.safe:
                    p.append(f"safe state {row.safe_s:.3f} s after detection, bound {row.safe_bound_s:.3f} s")
            _rest(row, result.get("rest"), first["t_detect"])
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


# -- the runs -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    kind: str
    phase: str
    out: str  # folder of the recordings
    seed: int = SEED
    config: str | None = None

    @property
    def recording(self) -> str:
        return str(Path(self.out) / f"{self.kind}-{self.phase}.mcap")


_CONFIGS: dict[str | None, TestbedConfig] = {}


def _config(path: str | None) -> TestbedConfig:
    if path not in _CONFIGS:
        _CONFIGS[path] = load_config(path)
    return _CONFIGS[path]


def run_row(job: Job) -> Row:
    """Run one row (in a worker process). Never raises: an exception is the row's failure."""
    from testbed.mission.scenario import load_scenario  # noqa: PLC0415  workers import the stack themselves
    from testbed.mission.sim import RunOptions, run_mission  # noqa: PLC0415

    wall0 = time.perf_counter()
    cfg = _config(job.config)
    exp = expectations(cfg)[job.kind]
    try:
        params = exp.params_at(job.phase)
        fault = Fault(job.kind, phase=PHASES[job.phase], after=AFTER[job.phase], params=params)
        scen = replace(load_scenario(SCENARIO, cfg), faults=(fault,))
        result = run_mission(cfg, scen, RunOptions(seed=job.seed, max_time=max_time(cfg, job.phase, job.kind),
                                                   record=job.recording))
        problem = check_recording(job.recording, result)
        t0 = injection_time(result, job.kind)
        t_demand = (first_demand(job.recording, cfg, params["valve"], t0)
                    if exp.on_demand and t0 is not None and problem is None else None)
    except Exception as e:  # noqa: BLE001  the row reports it; the matrix goes on
        row = evaluate(job.kind, job.phase, exp, cfg, None, exception=f"{type(e).__name__}: {e}",
                       recording=job.recording)
    else:
        row = evaluate(job.kind, job.phase, exp, cfg, result, problem, recording=job.recording,
                       t_demand=t_demand)
    row.wall_time_s = time.perf_counter() - wall0
    return row


def run_matrix(kinds: Sequence[str], phases: Sequence[str], out: Path, *, workers: int = 2,
               seed: int = SEED, config: str | None = None, console: Console | None = None,
               runner: Callable[[Job], Row] | None = None, engine: Engine | None = None,
               on_row: Callable[[Row], None] | None = None) -> list[Row]:
    """Every (kind, phase) row, in (kind, phase) order; `runner` (default run_row) runs one,
    on `engine` (default this machine's pool of `workers` processes); `on_row` is told of each
    row as it finishes (the CLI's progress). Each row carries the code revision and the worker
    that ran it. Recordings go to `out` as the worker sees it: on a cluster, a folder every
    worker shares."""
    runner = runner or run_row
    engine = engine or LocalPool(workers)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [Job(k, ph, str(out), seed, config) for k in kinds for ph in phases]
    # Longest rows first (the later the phase, the longer the run): the pool's workers finish
    # together instead of one running the last task-phase row alone.
    order = sorted(jobs, key=lambda j: -PHASE_START[j.phase])
    rows: dict[tuple[str, str], Row] = {}
    failed = 0
    with campaign_progress(console or Console(stderr=True)) as prog:
        task = prog.add_task("fault matrix", total=len(jobs), status="")
        for row, who in engine.imap(runner, order):
            row.revision, row.worker = who.revision, who.worker
            rows[row.kind, row.phase] = row
            failed += not row.passed
            prog.update(task, advance=1, status=f"{failed} failed")
            if on_row is not None:
                on_row(row)
    return [rows[j.kind, j.phase] for j in jobs]


# -- outputs --------------------------------------------------------------------------------
def command_line(kinds: Sequence[str], phases: Sequence[str], out: Path, workers: int,
                 doc: Path | None, seed: int = SEED, config: str | None = None, *,
                 scheduler: str | None = None, cluster: str | None = None) -> str:
    """The `testbed faults` command that runs this matrix again."""
    where = (["--scheduler", scheduler] if scheduler else ["--cluster", cluster] if cluster
             else ["--workers", str(workers)])
    args = ["testbed", "faults", "--phases", ",".join(phases), "--kinds", ",".join(kinds), *where,
            "--out", str(out)]
    if seed != SEED:
        args += ["--seed", str(seed)]
    if config is not None:
        args += ["--config", config]
    if doc is not None:
        args += ["--doc", str(doc)]
    return shlex.join(args)


def matrix_doc(rows: Iterable[Row], command: str, wall_time_s: float, *, seed: int = SEED,
               when: datetime | None = None, revision: str | None = None) -> dict:
    rows = list(rows)
    return {"command": command, "date": (when or datetime.now(UTC)).isoformat(timespec="seconds"),
            "git_revision": revision or git_revision(), "scenario": SCENARIO, "seed": seed,
            "after_s": AFTER, "wall_time_s": wall_time_s, "passed": all(r.passed for r in rows),
            "rows": [r.as_dict() for r in rows]}


def write_json(doc: dict, path: Path) -> None:
    path.write_text(encode(doc).decode() + "\n", encoding="utf-8")


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:.0f} ms"


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:.0f} mm"


def _rest_cells(r: Row) -> list[str]:
    """came to rest, travel after trip, min clearance after trip."""
    if r.rest_reached is None:
        return ["—", "—", "—"]
    if r.rest_reached:
        came = f"yes, {r.rest_s:.2f} s" if r.rest_s is not None else "yes"
    else:
        speed = "" if r.rest_speed_m_s is None else f" ({r.rest_speed_m_s * 1e3:.0f} mm/s)"
        came = ("NO" if r.burn_allowed else "no, no burn") + speed
    clear = "— (rod held)" if r.clearance_after_m is None else _mm(r.clearance_after_m)
    if r.contacts_after:
        clear += f", {r.contacts_after} CONTACT(S)"
    return [came, _mm(r.travel_m), clear]


def _cells(r: Row) -> list[str]:
    """fault, phase, injected, detected, reason, safe, came to rest, travel, clearance after,
    outcome, recording, result."""
    if r.refused is not None:
        det = f"{'yes' if r.detected else 'NO'}, refused {r.refused} frames"
    elif not r.detected:
        det = "no"
    elif r.t_demand is not None and r.t_inject is not None and r.detect_s is not None:
        latent = r.t_demand - r.t_inject
        det = (f"yes, {_ms(r.detect_s)}: {latent:.2f} s latent, then {_ms(r.detect_s - latent)} "
               f"after the first demand (≤ {_ms(r.detect_bound_s)})")
    else:
        det = f"yes, {_ms(r.detect_s)} (≤ {_ms(r.detect_bound_s)})"
    if r.expected_reason is None:
        reason = "none (rides through)" if r.reason is None else r.reason
        safe = "rode through" if r.safe else "NO"
    else:
        reason = "—" if r.reason is None else r.reason + ("" if r.reason_ok else f" (expected {r.expected_reason})")
        safe = "—" if r.safe_s is None else f"{'yes' if r.safe else 'NO'}, {_ms(r.safe_s)}" + (
            " braking" if r.braking else "")
    outcome = "exception" if r.exception else f"{r.outcome} ({r.run_reason})"
    return [r.kind, r.phase, "—" if r.t_inject is None else f"{r.t_inject:.2f} s", det, reason, safe,
            *_rest_cells(r), outcome, "ok" if r.recording_ok else "NO", "pass" if r.passed else "FAIL"]


HEADERS = ["fault", "phase", "injected at", "detected (after injection)", "trip reason", "safe state",
           "came to rest", "travel after trip", "min clearance after trip", "outcome (reason)", "recording",
           "row"]


def rich_table(rows: Iterable[Row]) -> Table:
    rows = list(rows)
    t = Table(title=f"fault matrix: {sum(r.passed for r in rows)} of {len(rows)} rows pass")
    for i, h in enumerate(HEADERS):
        t.add_column(h, no_wrap=i < 2)
    for r in rows:
        cells = _cells(r)
        cells[-1] = Text("pass", style="green") if r.passed else Text("FAIL", style="bold red")
        t.add_row(*cells)
    return t


def markdown(doc: dict, rows: Iterable[Row], cfg: TestbedConfig) -> str:
    """docs/fault-matrix.md: the table, when and how it was made, what each row expects."""
    rows = list(rows)
    exp = expectations(cfg)
    n_pass = sum(r.passed for r in rows)
    lines = [
        "# Fault matrix",
        "",
        "Written by `testbed faults --doc`; do not edit by hand.",
        "",
        f"- date: {doc['date']}",
        f"- git revision: `{doc['git_revision']}`",
        f"- command: `{doc['command']}`",
        f"- wall time: {doc['wall_time_s']:.0f} s; result: {n_pass} of {len(rows)} rows pass",
        "",
        f"Each row runs the `{SCENARIO}` mission full stack (EKF state, devices on the CAN bus, rendered "
        f"camera, mock imperfections on, seed {doc['seed']}) with one fault injected "
        + ", ".join(f"{a:g} s into {p}" for p, a in AFTER.items())
        + ", recorded to `<out>/<fault>-<phase>.mcap`. A row passes when the fault is detected "
        "within its bound with the expected trip reason, the safe state is reached (at once, or "
        "after a bounded braking burn: `braking` means valve pulses went out after the trip), the "
        "base comes to rest where the reason allows a burn, nothing touches after the trip, the run "
        "ends aborted with that reason without contact, the recording reads back complete with the "
        "run's result, and nothing raised. *Came to rest* (since, after the detection), *travel "
        "after trip* (the farthest the base centroid got from where it was at the trip, until rest) "
        "and *min clearance after trip* (to the rod, before the grasp) are the mock's truth; the run "
        "goes on until the estimate shows the base at rest for 1 s, at most 10 s after the trip. "
        "Where no burn may be tried (`no, no burn`: the valves close at once) the base coasts on at "
        "the speed it had. A fault to ride through passes when nothing trips, the mission goes on "
        "and every malformed frame the mock sent was refused and counted by the master.",
        "",
        "| " + " | ".join(HEADERS) + " |",
        "| " + " | ".join("---" for _ in HEADERS) + " |",
    ]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in _cells(r)) + " |" for r in rows]
    failing = [r for r in rows if not r.passed]
    if failing:
        lines += ["", "## Failing rows", ""]
        lines += [f"- {r.kind} at {r.phase}: {'; '.join(r.problems)}" for r in failing]
    lines += ["", "## What each fault is and must cause", "",
              "| fault | injected as (params) | first trip (and abort) reason | detection bound |",
              "| --- | --- | --- | --- |"]
    for kind in dict.fromkeys(r.kind for r in rows):
        e = exp[kind]
        by_phase = {ph: e.params_at(ph) for ph in dict.fromkeys(r.phase for r in rows if r.kind == kind)}
        shown = sorted({json.dumps(v, sort_keys=True) for v in by_phase.values()})
        if len(shown) <= 1:
            params = ", ".join(f"{k} = {v}" for k, v in e.params_at(next(iter(by_phase))).items())
        else:
            params = "; ".join(f"{ph}: " + ", ".join(f"{k} = {v}" for k, v in pv.items())
                               for ph, pv in by_phase.items())
        bound = _ms(e.detect_bound_s) + (" after the first demand" if e.on_demand else "")
        if e.reason is None:
            bound = "every frame refused and counted"
        lines.append(f"| {kind} | {e.injected_as}{f' ({params})' if params else ''} | "
                     f"{e.reason or 'none: ride through'} | {bound} |")
    notes = {e.note for k, e in exp.items() if e.note and k in {r.kind for r in rows}}
    if notes:
        lines += [""] + [f"Known gap: {n}." for n in sorted(notes)]
    if any(exp[k].on_demand for k in {r.kind for r in rows}):
        lines += ["", "A valve that stays closed is latent: until the mission commands it open it has no "
                  "effect, so nothing can show it. Its detection is timed from its first demand, the "
                  "first valve command after the injection that opens it for longer than "
                  f"{demand_on_time(cfg) * 1e3:.0f} ms (the open delay and the watch's slack at both "
                  "ends: shorter, it is never due open when a VALVE_STATUS frame looks)."]
    return "\n".join(lines) + "\n"
