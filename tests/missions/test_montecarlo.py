"""`testbed montecarlo`: statistics and acceptance on canned results, resume,
failures saved as scenario files that reproduce their runs, and one real campaign end to end."""

from __future__ import annotations

import json
import math
import shlex
from dataclasses import replace

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

import testbed.campaigns.montecarlo as mc
from testbed.cli import montecarlo, sim  # noqa: F401  registers the commands
from testbed.cli.main import app
from testbed.mission.scenario import load_scenario, random_scenario

RUNNER = CliRunner()
QUIET = Console(file=open("/dev/null", "w"))  # noqa: SIM115  the progress bar, not under test


def good(seed: int, grasp_mm: float = 1.0, heading_deg: float = 0.1, place_mm: float = 1.0,
         angle_deg: float = 0.2, **kw) -> dict:
    """A canned result of a placed run (the docs/architecture.md §6 keys the campaign reads)."""
    return {"seed": seed, "scenario": f"random:{seed}", "kind": seed % 4 + 1, "outcome": "placed",
            "reason": "backed_away", "success": True,
            "grasp": {"position_error_m": [0.5 * grasp_mm * 1e-3, grasp_mm * 1e-3],
                      "heading_error_rad": math.radians(heading_deg)},
            "placement": {"position_error_m": place_mm * 1e-3, "orientation_error_rad": math.radians(angle_deg)},
            "min_clearance_m": 0.05 + 0.001 * seed, "collisions": 0, "table_violations": 0,
            "fuel_Ns": 10.0 + seed, "sim_time_s": 100.0 + seed, "wall_time_s": 5.0} | kw


def timed_out(seed: int) -> dict:
    return {"seed": seed, "scenario": f"random:{seed}", "kind": seed % 4 + 1, "outcome": "timeout",
            "reason": "timeout", "success": False, "grasp": None, "placement": None, "min_clearance_m": 0.1,
            "collisions": 0, "table_violations": 0, "fuel_Ns": 3.0, "sim_time_s": 20.0, "wall_time_s": 1.0}


def test_statistics_and_acceptance_on_canned_results():
    # grasp errors 0.00, 0.02, ..., 2.00 mm over 101 runs: p50 = 1.00, p99 = 1.98 (linear), max 2.00
    runs = [good(s, grasp_mm=0.02 * s, heading_deg=0.004 * s, place_mm=0.04 * s, angle_deg=0.009 * s)
            for s in range(101)]
    s = mc.summarize(runs, mc.Campaign(n=101, mode="truth"))
    assert s["n"] == 101 and s["placed"] == 101 and s["placed_pct"] == 100.0
    assert s["cases"] == {"case1": 26, "case2": 25, "case3": 25, "case4": 25}
    assert s["grasp_error_mm"] == pytest.approx({"p50": 1.0, "p99": 1.98, "max": 2.0})
    assert s["grasp_heading_deg"] == pytest.approx({"p50": 0.2, "p99": 0.396, "max": 0.4})
    assert s["placement_error_mm"] == pytest.approx({"p50": 2.0, "p99": 3.96, "max": 4.0})
    assert s["placement_angle_deg"] == pytest.approx({"p50": 0.45, "p99": 0.891, "max": 0.9})
    assert s["min_clearance_mm"] == pytest.approx({"p1": 51.0, "min": 50.0})
    assert s["gas_Ns"] == pytest.approx({"p50": 60.0, "p99": 109.0})
    assert s["sim_time_s"] == pytest.approx({"p50": 150.0, "p99": 199.0})
    assert s["failures"] == [] and s["acceptance"] == {"passed": True, "failed": [], "criteria": s["acceptance"][
        "criteria"]}
    assert mc.exit_code(s) == 0

    # One run past the grasp limit fails as a run, yet p99 of 101 stays within: acceptance holds.
    runs[50] = good(50, grasp_mm=3.2)
    s = mc.summarize(runs, mc.Campaign(n=101, mode="truth"))
    assert [f["why"] for f in s["failures"]] == [["grasp error 3.20 mm > 3 mm"]]
    assert mc.exit_code(s) == 0
    # 99 of 100 placed is enough, 98 is not; a collision or a table violation never is.
    hundred = [good(s) for s in range(99)] + [timed_out(99)]
    assert mc.summarize(hundred, mc.Campaign(n=100))["acceptance"]["passed"]
    hundred[0] = timed_out(0)
    s = mc.summarize(hundred, mc.Campaign(n=100))
    assert s["acceptance"]["failed"] == ["placed"] and s["placed_pct"] == 98.0 and mc.exit_code(s) == 1
    bad = [good(0), good(1, collisions=2), good(2, table_violations=1), good(3, heading_deg=0.6, angle_deg=1.5)]
    s = mc.summarize(bad, mc.Campaign(n=4))
    assert s["acceptance"]["failed"] == ["collisions", "table violations", "grasp heading p99",
                                         "placement angle p99"]
    assert [f["why"] for f in s["failures"]] == [
        ["2 collision(s)"], ["1 table violation(s)"],
        ["grasp heading error 0.600° > 0.5°", "placement angle error 1.500° > 1°"]]
    # Nothing grasped: the p99 criteria cannot hold; an unfinished campaign cannot pass.
    s = mc.summarize([timed_out(0)], mc.Campaign(n=2))
    assert s["acceptance"]["failed"][0] == "runs completed" and "grasp error p99" in s["acceptance"]["failed"]
    assert s["grasp_error_mm"] == {"p50": None, "p99": None, "max": None}


def _canned(job):
    campaign, seed = job
    CALLS.append(seed)
    return good(seed)


CALLS: list[int] = []


def test_resume_skips_finished_runs_and_appends_only_new_ones(tmp_path):
    CALLS.clear()
    out = tmp_path / "mc"
    first = mc.run_campaign(mc.Campaign(n=3), out, workers=1, console=QUIET, runner=_canned)
    assert [r["seed"] for r in first] == [0, 1, 2] and CALLS == [0, 1, 2]
    before = (out / mc.RESULTS).read_text()
    with pytest.raises(mc.CampaignError, match="already holds runs: pass --resume"):
        mc.run_campaign(mc.Campaign(n=5), out, workers=1, console=QUIET, runner=_canned)
    with pytest.raises(mc.CampaignError, match=r"other settings: model_error 0.1 \(now 0.2\)"):
        mc.run_campaign(mc.Campaign(n=5, model_error=0.2), out, resume=True, workers=1, console=QUIET,
                        runner=_canned)
    # A run killed while its line was being written: the torn line is dropped and re-run.
    with open(out / mc.RESULTS, "a") as f:
        f.write('{"seed": 3, "outco')
    CALLS.clear()
    runs = mc.run_campaign(mc.Campaign(n=5), out, resume=True, workers=1, console=QUIET, runner=_canned)
    assert CALLS == [3, 4] and [r["seed"] for r in runs] == [0, 1, 2, 3, 4]
    text = (out / mc.RESULTS).read_text()
    assert text.startswith(before) and [json.loads(x)["seed"] for x in text.splitlines()] == [0, 1, 2, 3, 4]
    CALLS.clear()
    assert len(mc.run_campaign(mc.Campaign(n=5), out, resume=True, workers=1, console=QUIET,
                               runner=_canned)) == 5
    assert CALLS == []


def test_a_failure_is_saved_as_a_scenario_file_that_loads_back(tmp_path, cfg):
    scen = random_scenario(6, cfg)
    runs = [good(5), timed_out(6) | {"scenario_doc": scen.to_dict()}]
    campaign = mc.Campaign(n=2, seed0=5, mode="truth", max_time=20.0)
    files = mc.write_failures(runs, campaign, tmp_path)
    path = tmp_path / "failures" / "random-6.toml"
    cmd = f"testbed sim --scenario {path} --seed 6 --model-error 0.1 --truth --max-time 20"
    assert files == {6: {"file": str(path), "command": cmd}}
    assert load_scenario(str(path), cfg) == replace(scen, kind=None)  # the kind is not a file key
    assert (tmp_path / "failures" / "random-6.cmd").read_text() == cmd + "\n"
    assert cmd in (tmp_path / "failures" / "README").read_text()
    assert sorted(p.name for p in (tmp_path / "failures").iterdir()) == ["README", "random-6.cmd", "random-6.toml"]


def test_cli_exit_codes_on_canned_runs_and_bad_usage(tmp_path, monkeypatch):
    monkeypatch.setattr(mc, "run_one", _canned)
    out = tmp_path / "ok"
    r = RUNNER.invoke(app, ["montecarlo", "--n", "4", "--truth", "--workers", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "acceptance" in r.output and "passed" in r.output
    summary = json.loads((out / mc.SUMMARY).read_text())
    assert summary["acceptance"]["passed"] and summary["cases"] == {f"case{k}": 1 for k in (1, 2, 3, 4)}
    for args, message in (
            (["--n", "2", "--truth", "--full-stack"], "choose exactly one of --full-stack or --truth"),
            (["--n", "2"], "choose exactly one of --full-stack or --truth"),
            (["--n", "0", "--truth"], "--n 0: need at least one run"),
            (["--n", "2", "--truth", "--model-error", "1.5"], "--model-error 1.5: expected a fraction in [0, 1)"),
            (["--n", "2", "--truth", "--workers", "0"], "--workers 0: need at least one"),
            (["--n", "4", "--truth", "--workers", "1"], "already holds runs: pass --resume")):
        r = RUNNER.invoke(app, ["montecarlo", *args, "--out", str(out)])
        assert r.exit_code == 2, (args, r.output)
        assert message in " ".join(r.output.split()), (args, r.output)
        assert "Traceback" not in r.output


def test_real_truth_campaign_end_to_end_and_its_failure_reproduces(tmp_path):
    out = tmp_path / "mc"
    # 10 s of simulated time ends both missions early ("timeout"): every output path, fast.
    r = RUNNER.invoke(app, ["montecarlo", "--n", "2", "--truth", "--max-time", "10", "--out", str(out)])
    assert r.exit_code == 1, r.output
    lines = (out / mc.RESULTS).read_text().splitlines()
    runs = sorted((json.loads(x) for x in lines), key=lambda x: x["seed"])
    assert [x["seed"] for x in runs] == [0, 1] and {x["outcome"] for x in runs} == {"timeout"}
    assert all(0.9 <= x["model_scale"]["mass"] <= 1.1 and 0.9 <= x["model_scale"]["inertia"] <= 1.1 for x in runs)
    summary = json.loads((out / mc.SUMMARY).read_text())
    assert summary["n"] == 2 and summary["cases"] == {"case1": 1, "case2": 1, "case3": 0, "case4": 0}
    assert "placed" in summary["acceptance"]["failed"] and len(summary["failures"]) == 2
    for name in mc.PLOTS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    # The saved scenario and its command repeat the run bit for bit.
    cmd = shlex.split((out / "failures" / "random-1.cmd").read_text())
    assert cmd[:2] == ["testbed", "sim"]
    rep = tmp_path / "rep.json"
    r = RUNNER.invoke(app, [*cmd[1:], "--no-telemetry", "--no-record", "--json", str(rep)])
    assert r.exit_code == 3, r.output  # not placed
    again = json.loads(rep.read_text())
    for key in ("outcome", "sim_time_s", "fuel_Ns", "min_clearance_m", "collisions", "table_violations"):
        assert again[key] == runs[1][key], key
    assert np.isfinite(runs[1]["fuel_Ns"]) and runs[1]["fuel_Ns"] > 0
