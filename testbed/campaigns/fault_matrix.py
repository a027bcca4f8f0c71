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

import shlex
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

from rich.console import Console

from testbed.campaigns.engine import Engine, LocalPool
from testbed.campaigns.fault_expectations import (
    AFTER,
    DEMAND_WAIT_S,
    ESTOP_FRAME_PERIOD,
    PHASE_MARGIN,
    PHASE_START,
    PHASES,
    SCENARIO,
    SEED,
    Expectation,
    demand_on_time,
    expectations,
    max_time,
    safe_bound,
)
from testbed.campaigns.fault_report import HEADERS, markdown, rich_table
from testbed.campaigns.fault_rows import Row, check_recording, evaluate, first_demand, injection_time
from testbed.campaigns.progress import campaign_progress
from testbed.campaigns.worker_config import worker_config
from testbed.json_payload import encode
from testbed.mission.scenario import Fault
from testbed.recording.mcap_file import git_revision

# The matrix's interface, whichever module holds each piece.
__all__ = ["AFTER", "DEMAND_WAIT_S", "ESTOP_FRAME_PERIOD", "HEADERS", "MATRIX_JSON", "PHASES", "PHASE_MARGIN",
           "PHASE_START", "SCENARIO", "SEED", "Expectation", "Job", "Row", "check_recording", "command_line",
           "demand_on_time", "evaluate", "expectations", "first_demand", "injection_time", "markdown",
           "matrix_doc", "max_time", "rich_table", "run_matrix", "run_row", "safe_bound", "write_json"]

MATRIX_JSON = "matrix.json"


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


def run_row(job: Job) -> Row:
    """Run one row (in a worker process). Never raises: an exception is the row's failure.

    The row is judged on the run's result document (`to_json()`, taken once here): the form the
    recording stores it in, which `check_recording` compares with."""
    from testbed.mission.scenario import load_scenario  # noqa: PLC0415  workers import the stack themselves
    from testbed.mission.sim import RunOptions, run_mission  # noqa: PLC0415

    wall0 = time.perf_counter()
    cfg = worker_config(job.config)
    exp = expectations(cfg)[job.kind]
    try:
        params = exp.params_at(job.phase)
        fault = Fault(job.kind, phase=PHASES[job.phase], after=AFTER[job.phase], params=params)
        scen = replace(load_scenario(SCENARIO, cfg), faults=(fault,))
        result = run_mission(cfg, scen, RunOptions(seed=job.seed, max_time=max_time(cfg, job.phase, job.kind),
                                                   record=job.recording)).to_json()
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

