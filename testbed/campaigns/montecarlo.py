"""Monte Carlo campaigns of missions on the mock (`testbed montecarlo`).

A campaign runs `random:SEED` for SEED in seed0 .. seed0+N-1: feasible random
scenarios, kind SEED % 4 + 1, so any four consecutive seeds cover the four
cases of the paper's §4.1. Every mock imperfection is on (drawn from the
seed) and the controller's masses and inertias are off by a factor drawn
within ±model_error from the seed (`testbed.mission.sim.controller_params`), so
`testbed sim --scenario FILE --seed SEED --model-error E` repeats a run bit
for bit (docs/architecture.md §5 "Determinism").

Mode "full-stack": the EKF's state, every device on the CAN bus, the rendered
camera. Mode "truth": the mock's truth by direct calls.

Resumable: each finished run is one JSON line appended to DIR/results.jsonl
and flushed at once, so a killed campaign loses only the runs in flight;
`resume` skips the seeds already there. DIR/campaign.json holds what the
runs depend on (mode, model error, max time, config); a resume with other
values is refused rather than mixing two campaigns in one file.

Outputs: summary.json (figures and the campaign's acceptance), PNG plots,
and each failed run as DIR/failures/<name>.toml with the command that
reproduces it (<name>.cmd and failures/README).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from rich.console import Console

from testbed.campaigns.acceptance import (
    GRASP_HEADING_LIMIT_DEG,
    GRASP_LIMIT_M,
    PLACED_MIN_PCT,
    PLACEMENT_ANGLE_LIMIT_DEG,
    PLACEMENT_LIMIT_M,
    exit_code,
    failure_reasons,
    grasp_error_m,
)
from testbed.campaigns.campaign import (
    CAMPAIGN,
    DEFAULT_MAX_TIME,
    FAILURES,
    MODE_OPTIONS,
    MODES,
    PLOTS,
    RESULTS,
    SUMMARY,
    Campaign,
    CampaignError,
)
from testbed.campaigns.engine import Engine, EngineError, LocalPool
from testbed.campaigns.failures import file_stem, reproduce_command, write_failures
from testbed.campaigns.progress import campaign_progress
from testbed.campaigns.report import summary_table, write_plots
from testbed.campaigns.results_file import prepare, read_results
from testbed.campaigns.statistics import estimation_summary, summarize
from testbed.campaigns.worker_config import worker_config
from testbed.json_payload import encode

# The campaign's interface, whichever module holds each piece.
__all__ = ["CAMPAIGN", "DEFAULT_MAX_TIME", "FAILURES", "GRASP_HEADING_LIMIT_DEG", "GRASP_LIMIT_M", "MODES",
           "MODE_OPTIONS", "PLACED_MIN_PCT", "PLACEMENT_ANGLE_LIMIT_DEG", "PLACEMENT_LIMIT_M", "PLOTS", "RESULTS",
           "SUMMARY", "Campaign", "CampaignError", "campaign_progress", "estimation_summary", "exit_code",
           "failure_reasons", "file_stem", "finish", "grasp_error_m", "read_results", "reproduce_command",
           "run_campaign", "run_one", "summarize", "summary_table", "write_failures", "write_plots"]


def run_one(job: tuple[Campaign, int], pace: float = 0.0) -> dict:
    """One mission of the campaign as its result line: the result JSON of docs/architecture.md §6
    (`to_json()`, taken here: everything after reads the line) plus the scenario's document.

    Never raises: a crash is a failed run to report (outcome "exception"), not a lost one.
    `pace` (RunOptions.pace) only slows the wall clock; the run is the same bit for bit.
    """
    campaign, seed = job
    from testbed.mission.scenario import ScenarioError, random_scenario  # noqa: PLC0415
    from testbed.mission.sim import RunOptions, controller_params, run_mission  # noqa: PLC0415
    from testbed.model import RobotParams  # noqa: PLC0415  workers import the stack themselves

    name = f"random:{seed}"
    base = {"seed": seed, "scenario": name, "mode": campaign.mode, "model_error": campaign.model_error}
    try:
        cfg = worker_config(campaign.config)
        scen = random_scenario(seed, cfg)
    except ScenarioError as e:
        return base | {"outcome": "no_scenario", "reason": str(e), "success": False}
    estimator, io = MODE_OPTIONS[campaign.mode]
    opts = RunOptions(seed=seed, estimator=estimator, io=io, imperfections=True,
                      model_error=campaign.model_error, max_time=campaign.max_time, pace=pace)
    nominal, drawn = RobotParams.from_config(cfg), controller_params(cfg, opts)
    extra = {"kind": scen.kind, "scenario_doc": scen.to_dict(),
             "model_scale": {"mass": drawn.m0 / nominal.m0, "inertia": drawn.I0 / nominal.I0}}
    try:
        res = run_mission(cfg, scen, opts)
    except Exception as e:  # noqa: BLE001  reported as the run's outcome, with the scenario to repeat it
        return base | extra | {"outcome": "exception", "reason": f"{type(e).__name__}: {e}", "success": False}
    return res.to_json() | base | extra



def run_campaign(campaign: Campaign, out: Path, *, resume: bool = False, workers: int = 2,
                 console: Console | None = None,
                 runner: Callable[[tuple[Campaign, int]], dict] | None = None,
                 engine: Engine | None = None) -> list[dict]:
    """Run the campaign's missing seeds into out/results.jsonl; all its runs, sorted by seed.

    `engine` runs the missions (testbed.campaigns.engine; default this machine's pool of
    `workers` processes, 1: in this process); each line is written as its mission finishes,
    with the code revision and the worker that ran it. `runner` (default `run_one`, looked up
    at call time) maps (campaign, seed) to a result.
    """
    runner = runner or run_one
    if workers < 1:
        raise CampaignError(f"--workers {workers}: need at least one")
    engine = engine or LocalPool(workers)
    out = Path(out)
    done = {r["seed"]: r for r in prepare(campaign, out, resume)}
    todo = [s for s in campaign.seeds if s not in done]
    console = console or Console(stderr=True)
    if resume and done:
        console.print(f"resume: {sum(s in done for s in campaign.seeds)} of {campaign.n} runs already in "
                      f"{out / RESULTS}, {len(todo)} to go", highlight=False)
    jobs = [(campaign, s) for s in todo]
    failed = 0
    with open(out / RESULTS, "a", encoding="utf-8") as f, campaign_progress(console) as prog:
        task = prog.add_task(f"{campaign.mode} missions", total=len(jobs), status="")
        try:
            for r, who in engine.imap(runner, jobs):
                r = r | {"revision": who.revision, "worker": who.worker}
                f.write(encode(r).decode() + "\n")
                f.flush()
                os.fsync(f.fileno())  # on disk before the next run is counted: a kill loses only runs in flight
                done[r["seed"]] = json.loads(encode(r))
                failed += bool(failure_reasons(r))
                prog.update(task, advance=1, status=f"{failed} failed")
        except EngineError as e:
            raise CampaignError(f"{e}; the finished runs are in {out / RESULTS}: --resume continues") from None
    return [done[s] for s in campaign.seeds if s in done]


def finish(results: list[dict], campaign: Campaign, out: Path) -> dict:
    """Write failures, summary.json and the plots for the campaign's runs; the summary."""
    out = Path(out)
    files = write_failures(results, campaign, out)
    summary = summarize(results, campaign, files)
    layer = worker_config(campaign.config).control.boundary_layer
    summary["plots"] = [str(p) for p in write_plots(results, out, layer)]
    (out / SUMMARY).write_text(json.dumps(json.loads(encode(summary)), indent=2) + "\n", encoding="utf-8")
    return summary
