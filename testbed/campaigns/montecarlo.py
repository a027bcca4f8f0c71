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
import math
import os
import shlex
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tomli_w
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from testbed.campaigns.engine import Engine, EngineError, LocalPool
from testbed.config import TestbedConfig, load_config
from testbed.json_payload import encode

MODES = ("full-stack", "truth")
# (estimator, io) of each mode (testbed.mission.sim.RunOptions)
MODE_OPTIONS = {"full-stack": ("ekf", "bus"), "truth": ("truth", "truth")}
DEFAULT_MAX_TIME = 900.0  # s, as `testbed sim --max-time`

# Per-run limits (a run beyond any is a failure) and the campaign's acceptance.
GRASP_LIMIT_M = 3e-3
GRASP_HEADING_LIMIT_DEG = 0.5
PLACEMENT_LIMIT_M = 5e-3
PLACEMENT_ANGLE_LIMIT_DEG = 1.0
PLACED_MIN_PCT = 99.0

RESULTS, SUMMARY, CAMPAIGN, FAILURES = "results.jsonl", "summary.json", "campaign.json", "failures"
PLOTS = ("grasp.png", "placement.png", "clearance.png", "gas.png", "durations.png", "outcomes.png")


class CampaignError(Exception):
    """Bad usage: an output folder that cannot be used, a resume that does not match."""


@dataclass(frozen=True)
class Campaign:
    """What a campaign runs. Seeds seed0 .. seed0+n-1; `config` a testbed TOML path or None."""

    n: int
    mode: str = "full-stack"
    seed0: int = 0
    model_error: float = 0.1
    max_time: float = DEFAULT_MAX_TIME
    config: str | None = None

    def __post_init__(self) -> None:
        problems = []
        if self.mode not in MODES:
            problems.append(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if self.n < 1:
            problems.append(f"--n {self.n}: need at least one run")
        if self.seed0 < 0:
            problems.append(f"--seed0 {self.seed0}: seeds are non-negative")
        if not 0.0 <= self.model_error < 1.0:
            problems.append(f"--model-error {self.model_error:g}: expected a fraction in [0, 1), e.g. 0.1 = ±10 %")
        if not self.max_time > 0.0:
            problems.append(f"--max-time {self.max_time:g}: expected a positive number of seconds")
        if problems:
            raise CampaignError("; ".join(problems))

    @property
    def seeds(self) -> range:
        return range(self.seed0, self.seed0 + self.n)

    def identity(self) -> dict:
        """What every run of the campaign depends on (must match on resume)."""
        return {"mode": self.mode, "model_error": self.model_error, "max_time": self.max_time,
                "config": self.config}


# -- one run (in a worker process) ----------------------------------------------------
_CONFIGS: dict[str | None, TestbedConfig] = {}


def _config(path: str | None) -> TestbedConfig:
    if path not in _CONFIGS:
        _CONFIGS[path] = load_config(path)
    return _CONFIGS[path]


def run_one(job: tuple[Campaign, int], pace: float = 0.0) -> dict:
    """One mission of the campaign: the result dict of docs/architecture.md §6 plus the scenario's document.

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
        cfg = _config(campaign.config)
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
    return res | base | extra


# -- the results file ---------------------------------------------------------------
def read_results(path: Path) -> list[dict]:
    """The runs in a results.jsonl; a torn last line (killed while writing) is dropped."""
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise CampaignError(f"{path}: line {i + 1} is not JSON; fix or remove it") from None
        if not isinstance(r, dict) or not isinstance(r.get("seed"), int):
            raise CampaignError(f"{path}: line {i + 1} is not a run result (no integer 'seed')")
        out.append(r)
    return out


def _drop_torn_tail(path: Path) -> None:
    """Cut a partial last line so the next append starts on a line of its own."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])


def _prepare(campaign: Campaign, out: Path, resume: bool) -> list[dict]:
    """The output folder ready to append to; the runs already in it (resume)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CampaignError(f"--out {out}: cannot create the folder: {e.strerror}") from None
    results, meta = out / RESULTS, out / CAMPAIGN
    have = results.exists() and results.stat().st_size > 0
    if have and not resume:
        raise CampaignError(f"{results} already holds runs: pass --resume to continue that campaign, "
                            "or choose another --out")
    if resume and meta.exists():
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            raise CampaignError(f"{meta}: not JSON; it records what the runs depend on") from None
        diff = [f"{k} {old.get(k)!r} (now {v!r})" for k, v in campaign.identity().items() if old.get(k) != v]
        if diff:
            raise CampaignError(f"--resume: {out} holds a campaign with other settings: " + ", ".join(diff))
    elif have:
        raise CampaignError(f"--resume: {meta} is missing, cannot tell what {results} was run with")
    meta.write_text(json.dumps(campaign.identity(), indent=2) + "\n", encoding="utf-8")
    if not have:
        return []
    _drop_torn_tail(results)
    return read_results(results)


def campaign_progress(console: Console) -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TextColumn("ETA"),
                    TimeRemainingColumn(), console=console)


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
    done = {r["seed"]: r for r in _prepare(campaign, out, resume)}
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


# -- statistics ---------------------------------------------------------------------
def grasp_error_m(r: dict) -> float | None:
    """The worse of the two end-effectors' grasp position errors (m), None without a grasp."""
    g = r.get("grasp")
    return None if not g else float(max(g["position_error_m"]))


def failure_reasons(r: dict) -> list[str]:
    """Why a run counts as failed (the campaign's limits); empty for a good run."""
    why = []
    if r.get("outcome") != "placed":
        why.append(f"outcome {r.get('outcome')}: {r.get('reason')}")
    g, p = r.get("grasp"), r.get("placement")
    if g:
        if grasp_error_m(r) > GRASP_LIMIT_M:
            why.append(f"grasp error {grasp_error_m(r) * 1e3:.2f} mm > {GRASP_LIMIT_M * 1e3:g} mm")
        if math.degrees(g["heading_error_rad"]) > GRASP_HEADING_LIMIT_DEG:
            why.append(f"grasp heading error {math.degrees(g['heading_error_rad']):.3f}° > "
                       f"{GRASP_HEADING_LIMIT_DEG:g}°")
    elif r.get("outcome") == "placed":
        why.append("placed without a grasp record")
    if p:
        if p["position_error_m"] > PLACEMENT_LIMIT_M:
            why.append(f"placement error {p['position_error_m'] * 1e3:.2f} mm > {PLACEMENT_LIMIT_M * 1e3:g} mm")
        if math.degrees(p["orientation_error_rad"]) > PLACEMENT_ANGLE_LIMIT_DEG:
            why.append(f"placement angle error {math.degrees(p['orientation_error_rad']):.3f}° > "
                       f"{PLACEMENT_ANGLE_LIMIT_DEG:g}°")
    elif r.get("outcome") == "placed":
        why.append("placed without a placement record")
    if r.get("collisions", 0):
        why.append(f"{r['collisions']} collision(s)")
    if r.get("table_violations", 0):
        why.append(f"{r['table_violations']} table violation(s)")
    return why


def _pcts(values: list[float], which: Iterable[str], scale: float = 1.0) -> dict[str, float | None]:
    """{p50: .., p99: .., max: .., min: ..} of values × scale (numpy's linear percentiles)."""
    v = np.asarray(values, float) * scale
    out: dict[str, float | None] = {}
    for w in which:
        if not v.size:
            out[w] = None
        elif w in ("max", "min"):
            out[w] = float(getattr(np, w)(v))
        else:
            out[w] = float(np.percentile(v, float(w[1:])))
    return out


def _samples(results: list[dict]) -> dict[str, list[float]]:
    """Each figure's per-run samples, SI units (runs without the record left out)."""
    gr = [r for r in results if r.get("grasp")]
    pl = [r for r in results if r.get("placement")]
    return {
        "grasp_m": [grasp_error_m(r) for r in gr],
        "grasp_heading_deg": [math.degrees(r["grasp"]["heading_error_rad"]) for r in gr],
        "placement_m": [r["placement"]["position_error_m"] for r in pl],
        "placement_deg": [math.degrees(r["placement"]["orientation_error_rad"]) for r in pl],
        "clearance_m": [r["min_clearance_m"] for r in results if r.get("min_clearance_m") is not None],
        "gas_Ns": [r["fuel_Ns"] for r in results if r.get("fuel_Ns") is not None],
        "sim_time_s": [r["sim_time_s"] for r in results if r.get("sim_time_s") is not None],
        "wall_time_s": [r["wall_time_s"] for r in results if r.get("wall_time_s") is not None],
    }


def _criterion(name: str, value: float | None, limit: float, unit: str, at_least: bool = False) -> dict:
    ok = value is not None and (value >= limit if at_least else value <= limit)
    return {"name": name, "value": value, "limit": limit, "unit": unit, "rule": ">=" if at_least else "<=",
            "passed": bool(ok)}


def summarize(results: list[dict], campaign: Campaign, failure_files: dict[int, dict] | None = None) -> dict:
    """Campaign figures (mm, degrees, N s, s), the failures, and the campaign's acceptance.

    Grasp figures over the runs that grasped, placement over those that placed, clearance
    over those with a pre-grasp clearance; percentiles are numpy's (linear interpolation).
    `failure_files`: per seed, the saved scenario and its command (`write_failures`).
    """
    n = len(results)
    s = _samples(results)
    outcomes = Counter(r.get("outcome") for r in results)
    placed_pct = 100.0 * outcomes.get("placed", 0) / n if n else 0.0
    summary = {
        "campaign": asdict(campaign), "n": n, "requested": campaign.n,
        "cases": {f"case{k}": sum(r.get("kind") == k for r in results) for k in (1, 2, 3, 4)},
        "outcomes": dict(sorted(outcomes.items(), key=lambda kv: str(kv[0]))),
        "placed": outcomes.get("placed", 0), "placed_pct": placed_pct,
        "collisions": sum(r.get("collisions", 0) for r in results),
        "table_violations": sum(r.get("table_violations", 0) for r in results),
        # The code behind the figures: more than one revision means a campaign resumed on other code.
        "revisions": dict(Counter(str(r.get("revision")) for r in results)),
        "grasp_error_mm": _pcts(s["grasp_m"], ("p50", "p99", "max"), 1e3),
        "grasp_heading_deg": _pcts(s["grasp_heading_deg"], ("p50", "p99", "max")),
        "placement_error_mm": _pcts(s["placement_m"], ("p50", "p99", "max"), 1e3),
        "placement_angle_deg": _pcts(s["placement_deg"], ("p50", "p99", "max")),
        "min_clearance_mm": _pcts(s["clearance_m"], ("p1", "min"), 1e3),
        "gas_Ns": _pcts(s["gas_Ns"], ("p50", "p99")),
        "sim_time_s": _pcts(s["sim_time_s"], ("p50", "p99")),
        "wall_time_s": _pcts(s["wall_time_s"], ("p50", "p99")),
    }
    est = estimation_summary(results)
    if est:
        summary["estimation"] = est
    summary["failures"] = [
        {"seed": r["seed"], "scenario": r.get("scenario"), "case": r.get("kind"), "outcome": r.get("outcome"),
         "reason": r.get("reason"), "why": failure_reasons(r)} | (failure_files or {}).get(r["seed"], {})
        for r in results if failure_reasons(r)]
    crit = [
        _criterion("placed", placed_pct, PLACED_MIN_PCT, "%", at_least=True),
        _criterion("collisions", summary["collisions"], 0, ""),
        _criterion("table violations", summary["table_violations"], 0, ""),
        _criterion("grasp error p99", summary["grasp_error_mm"]["p99"], GRASP_LIMIT_M * 1e3, "mm"),
        _criterion("grasp heading p99", summary["grasp_heading_deg"]["p99"], GRASP_HEADING_LIMIT_DEG, "°"),
        _criterion("placement error p99", summary["placement_error_mm"]["p99"], PLACEMENT_LIMIT_M * 1e3, "mm"),
        _criterion("placement angle p99", summary["placement_angle_deg"]["p99"], PLACEMENT_ANGLE_LIMIT_DEG, "°"),
    ]
    if n < campaign.n:  # an incomplete campaign cannot show the acceptance
        crit.insert(0, _criterion("runs completed", n, campaign.n, "", at_least=True))
    failed = [c["name"] for c in crit if not c["passed"]]
    summary["acceptance"] = {"passed": not failed, "failed": failed, "criteria": crit}
    return summary


def estimation_summary(results: list[dict]) -> dict | None:
    """Full-stack runs: the worst estimation error and the mean NEES/NIS over the runs."""
    ee = [r["estimation_error"] for r in results if r.get("estimation_error")]
    if not ee:
        return None
    nb = [r["estimation_consistency"]["base_pose_nees_mean"] for r in results
          if (r.get("estimation_consistency") or {}).get("base_pose_nees_mean") is not None]
    no = [r["estimation_consistency"]["object_pose_nees_mean"] for r in results
          if (r.get("estimation_consistency") or {}).get("object_pose_nees_mean") is not None]
    health = [r["estimator_health"] for r in results if r.get("estimator_health")]
    nis = {k: float(np.mean([h["nis_mean"][k] for h in health if h["nis_mean"].get(k) is not None]))
           for k in (health[0]["nis_mean"] if health else {})}
    return {"worst_base_position_rms_mm": max(e["base_position_rms_m"] for e in ee) * 1e3,
            "worst_base_attitude_rms_deg": math.degrees(max(e["base_attitude_rms_rad"] for e in ee)),
            "worst_grip_points_rms_mm": max(e.get("grip_points_rms_m") or 0.0 for e in ee) * 1e3,
            "base_pose_nees_mean": float(np.mean(nb)) if nb else None,
            "object_pose_nees_mean": float(np.mean(no)) if no else None,
            "nis_mean": nis, "nis_dof": health[0].get("nis_dof") if health else None,
            "diverged_runs": sum(bool(h.get("diverged")) for h in health)}


def exit_code(summary: dict) -> int:
    """0 when the campaign's acceptance holds, 1 otherwise."""
    return 0 if summary["acceptance"]["passed"] else 1


def _fmt(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def summary_table(summary: dict) -> Table:
    """The summary as a rich table (the same figures as summary.json)."""
    c = summary["campaign"]
    t = Table(title=f"{c['mode']} Monte Carlo: {summary['n']} of {summary['requested']} missions "
                    f"(random:{c['seed0']}..{c['seed0'] + c['n'] - 1}), model error ±{c['model_error']:.0%}")
    for col in ("figure", "p50", "p99", "max / min", "limit"):
        t.add_column(col)
    t.add_row("cases", ", ".join(f"{k} {v}" for k, v in summary["cases"].items()), "", "", "")
    t.add_row("outcomes", ", ".join(f"{k} {v}" for k, v in summary["outcomes"].items()), "", "", "")
    t.add_row("placed", f"{summary['placed']}/{summary['n']} = {summary['placed_pct']:.1f} %", "", "",
              f"≥ {PLACED_MIN_PCT:g} %")
    t.add_row("collisions / table violations", f"{summary['collisions']} / {summary['table_violations']}",
              "", "", "0 / 0")
    for label, key, limit in (("grasp error [mm]", "grasp_error_mm", GRASP_LIMIT_M * 1e3),
                              ("grasp heading [°]", "grasp_heading_deg", GRASP_HEADING_LIMIT_DEG),
                              ("placement error [mm]", "placement_error_mm", PLACEMENT_LIMIT_M * 1e3),
                              ("placement angle [°]", "placement_angle_deg", PLACEMENT_ANGLE_LIMIT_DEG)):
        v = summary[key]
        t.add_row(label, _fmt(v["p50"]), _fmt(v["p99"]), _fmt(v["max"]), f"p99 ≤ {limit:g}")
    mc = summary["min_clearance_mm"]
    t.add_row("min clearance [mm]", "", f"p1 {_fmt(mc['p1'], 1)}", f"min {_fmt(mc['min'], 1)}", "")
    for label, key in (("gas used [N s]", "gas_Ns"), ("mission time [s]", "sim_time_s"),
                       ("wall time per run [s]", "wall_time_s")):
        t.add_row(label, _fmt(summary[key]["p50"], 2), _fmt(summary[key]["p99"], 2), "", "")
    acc = summary["acceptance"]
    t.add_row("acceptance", Text("passed", style="green") if acc["passed"]
              else Text.assemble(("FAILED", "red"), ": " + ", ".join(acc["failed"])),
              "", "", "")
    t.add_row("failed runs", str(len(summary["failures"])), "", "", "")
    revisions = summary.get("revisions") or {}
    if len(revisions) > 1:
        t.add_row("[yellow]code revisions[/]", ", ".join(f"{k} {v}" for k, v in revisions.items()), "", "", "one")
    return t


# -- plots --------------------------------------------------------------------------
def write_plots(results: list[dict], out: Path, boundary_layer_m: float | None = None) -> list[Path]:
    """PNG histograms (limits drawn) and the outcome bar chart; the files written."""
    from matplotlib.figure import Figure  # noqa: PLC0415  Agg canvas, no pyplot (as testbed.recording.report)

    s = _samples(results)
    panels = {
        "grasp.png": [("grasp position error (worse end-effector)", "mm", np.array(s["grasp_m"]) * 1e3,
                       GRASP_LIMIT_M * 1e3),
                      ("grasp heading error", "°", s["grasp_heading_deg"], GRASP_HEADING_LIMIT_DEG)],
        "placement.png": [("placement position error", "mm", np.array(s["placement_m"]) * 1e3,
                           PLACEMENT_LIMIT_M * 1e3),
                          ("placement orientation error", "°", s["placement_deg"], PLACEMENT_ANGLE_LIMIT_DEG)],
        "clearance.png": [("minimum clearance before the grasp", "mm", np.array(s["clearance_m"]) * 1e3,
                           None if boundary_layer_m is None else boundary_layer_m * 1e3)],
        "gas.png": [("gas used", "N s", s["gas_Ns"], None)],
        "durations.png": [("mission time (simulated)", "s", s["sim_time_s"], None),
                          ("wall time per run", "s", s["wall_time_s"], None)],
    }
    written = []
    for fname, specs in panels.items():
        fig = Figure(figsize=(5.0 * len(specs), 3.6), dpi=100, layout="constrained")
        for i, (title, unit, values, limit) in enumerate(specs):
            ax = fig.add_subplot(1, len(specs), i + 1)
            _hist(ax, np.asarray(values, float), title, unit, limit)
        written.append(_save(fig, out / fname))
    fig = Figure(figsize=(6.0, 3.6), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    counts = Counter(str(r.get("outcome")) for r in results)
    failed = sum(bool(failure_reasons(r)) for r in results)
    labels, values = [*counts.keys(), "failed (any limit)"], [*counts.values(), failed]
    bars = ax.bar(labels, values, color=["#4caf50" if k == "placed" else "#e57373" for k in counts] + ["#9e9e9e"])
    ax.bar_label(bars)
    ax.set_ylabel("runs")
    ax.set_title(f"outcomes of {len(results)} runs")
    written.append(_save(fig, out / "outcomes.png"))
    return written


def _hist(ax, v: np.ndarray, title: str, unit: str, limit: float | None) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(unit)
    ax.set_ylabel("runs")
    if v.size:
        ax.hist(v, bins=min(30, max(5, v.size // 4)), color="#64b5f6", edgecolor="white")
        ax.set_xlim(left=min(0.0, float(v.min())))  # errors, gas and times from zero: the limit in scale
    else:
        ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
    if limit is not None:
        ax.axvline(limit, color="#d32f2f", linestyle="--", label=f"limit {limit:g} {unit}")
        ax.legend(fontsize=8)


def _save(fig, path: Path) -> Path:
    fig.savefig(path)
    return path


# -- failures -----------------------------------------------------------------------
def reproduce_command(campaign: Campaign, seed: int, scenario_file: Path) -> str:
    """The `testbed sim` command line that repeats run `seed` from its saved scenario."""
    args = ["testbed", "sim", "--scenario", str(scenario_file), "--seed", str(seed),
            "--model-error", f"{campaign.model_error:g}"]
    if campaign.mode == "truth":
        args.append("--truth")
    if campaign.max_time != DEFAULT_MAX_TIME:
        args += ["--max-time", f"{campaign.max_time:g}"]
    if campaign.config:
        args += ["--config", campaign.config]
    return shlex.join(args)


def file_stem(scenario_name: str) -> str:
    return scenario_name.replace(":", "-").replace("/", "_")


def write_failures(results: list[dict], campaign: Campaign, out: Path) -> dict[int, dict]:
    """Each failed run as out/failures/<name>.toml + <name>.cmd, and a README listing them.

    Returns, per seed, {"file", "command"} for the summary. A run that could not draw its
    scenario has no file; its command uses random:SEED.
    """
    failed = [r for r in results if failure_reasons(r)]
    folder = out / FAILURES
    if not failed:
        return {}
    folder.mkdir(exist_ok=True)
    saved: dict[int, dict] = {}
    lines = ["# Failed runs of this campaign; each command repeats its run.", ""]
    for r in failed:
        why = "; ".join(failure_reasons(r))
        doc = r.get("scenario_doc")
        if doc:
            path = folder / f"{file_stem(doc['name'])}.toml"
            cmd = reproduce_command(campaign, r["seed"], path)
            header = (f"# testbed montecarlo ({campaign.mode}) failure: {why}\n"
                      f"# case {r.get('kind')}; reproduce with:\n# {cmd}\n")
            path.write_text(header + tomli_w.dumps(doc), encoding="utf-8")
            path.with_suffix(".cmd").write_text(cmd + "\n", encoding="utf-8")
            saved[r["seed"]] = {"file": str(path), "command": cmd}
        else:
            cmd = reproduce_command(campaign, r["seed"], Path(f"random:{r['seed']}"))
            saved[r["seed"]] = {"file": None, "command": cmd}
        lines += [f"## {r.get('scenario')} (seed {r['seed']}): {why}", cmd, ""]
    (folder / "README").write_text("\n".join(lines), encoding="utf-8")
    return saved


def finish(results: list[dict], campaign: Campaign, out: Path) -> dict:
    """Write failures, summary.json and the plots for the campaign's runs; the summary."""
    out = Path(out)
    files = write_failures(results, campaign, out)
    summary = summarize(results, campaign, files)
    layer = _config(campaign.config).control.boundary_layer
    summary["plots"] = [str(p) for p in write_plots(results, out, layer)]
    (out / SUMMARY).write_text(json.dumps(json.loads(encode(summary)), indent=2) + "\n", encoding="utf-8")
    return summary
