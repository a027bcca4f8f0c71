"""`testbed montecarlo`: a resumable Monte Carlo campaign of random missions.

Exit code 0 when the issue's acceptance holds, 1 when it does not (the summary names the
criteria that failed), 2 on bad usage, 130 when interrupted (the finished runs are kept:
`--resume` continues).
"""

from __future__ import annotations

from pathlib import Path

import typer

from testbed.cli.main import app, console, err_console, fail, load_or_fail


@app.command("montecarlo")
def montecarlo(
    n: int = typer.Option(..., "--n", help="number of missions: random:SEED for SEED in seed0 .. seed0+N-1"),
    full_stack: bool = typer.Option(False, "--full-stack", help="the EKF's state, devices on the CAN bus, "
                                                                "rendered camera"),
    truth: bool = typer.Option(False, "--truth", help="the mock's truth by direct calls"),
    workers: int = typer.Option(2, "--workers", help="processes running missions on this machine"),
    scheduler: str = typer.Option(None, "--scheduler", help="run on a Dask cluster: its scheduler's address, "
                                                            "tcp://HOST:8786 (docs/campaigns.md)"),
    cluster: str = typer.Option(None, "--cluster", help="run on a cluster that dask-jobqueue starts: slurm, "
                                                        "with the config's cluster section"),
    out: Path = typer.Option(None, "--out", help="output folder (default runs/montecarlo-<mode>)"),
    resume: bool = typer.Option(False, "--resume", help="skip the runs already in OUT/results.jsonl"),
    seed0: int = typer.Option(0, "--seed0", help="first seed"),
    model_error: float = typer.Option(0.1, "--model-error", help="controller mass/inertia error drawn per run "
                                                                 "within ±this (0.1 = ±10 %)"),
    max_time: float = typer.Option(900.0, "--max-time", help="simulated seconds per mission before 'timeout'"),
    config: Path = typer.Option(None, "--config", "-c", help="testbed TOML (embedded default when omitted)"),
) -> None:
    """Run randomized feasible missions of all four cases; a table, plots, and failures as scenario files."""
    from testbed.campaigns.engine import EngineError, open_engine  # noqa: PLC0415  keeps `testbed --help` fast
    from testbed.campaigns.montecarlo import Campaign, CampaignError, exit_code, finish, run_campaign  # noqa: PLC0415

    if full_stack == truth:
        fail("choose exactly one of --full-stack or --truth")
    if workers < 1:
        fail(f"--workers {workers}: need at least one")
    mode = "truth" if truth else "full-stack"
    cfg = load_or_fail(config)  # every problem of a bad config now, not once per worker
    out = out if out is not None else Path("runs") / f"montecarlo-{mode}"
    try:
        campaign = Campaign(n=n, mode=mode, seed0=seed0, model_error=model_error, max_time=max_time,
                            config=str(config) if config is not None else None)
        with open_engine(workers=workers, scheduler=scheduler, cluster=cluster,
                         cluster_config=cfg.cluster) as engine:
            results = run_campaign(campaign, out, resume=resume, workers=workers, console=err_console,
                                   engine=engine)
    except (CampaignError, EngineError) as e:
        fail(str(e))
    except KeyboardInterrupt:
        err_console.print(f"interrupted: the finished runs are in {out / 'results.jsonl'}; "
                          "continue with the same command and --resume", highlight=False)
        raise typer.Exit(130) from None
    try:
        summary = finish(results, campaign, out)
    except OSError as e:
        fail(f"--out {out}: cannot write the outputs: {e.strerror}")
    _print_summary(summary, out)
    raise typer.Exit(exit_code(summary))


def _print_summary(summary: dict, out: Path) -> None:
    """The summary table, each failed run with its command, the criteria missed, the files written."""
    from testbed.campaigns.montecarlo import SUMMARY, summary_table  # noqa: PLC0415  keeps `testbed --help` fast

    console.print(summary_table(summary))
    for f in summary["failures"]:
        console.print(f"FAILED {f['scenario']} (case {f['case']}): {'; '.join(f['why'])}\n  {f['command']}",
                      highlight=False, markup=False, soft_wrap=True)
    acc = summary["acceptance"]
    if not acc["passed"]:
        console.print("acceptance not met: " + ", ".join(
            f"{c['name']} {'n/a' if c['value'] is None else format(c['value'], '.4g')} "
            f"(needs {c['rule']} {c['limit']:g}{c['unit'] and ' ' + c['unit']})"
            for c in acc["criteria"] if not c["passed"]), highlight=False, markup=False, soft_wrap=True)
    console.print(f"written: {out / SUMMARY}, {out / 'results.jsonl'}, {len(summary['plots'])} plots"
                  + (f", {len(summary['failures'])} failure(s) in {out / 'failures'}" if summary["failures"] else ""),
                  highlight=False, soft_wrap=True)
