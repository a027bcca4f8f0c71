"""The three-phase strategy end to end on the mock, state from ground truth.

Every mission is scored from the mock's truth (result JSON of docs/architecture.md §6). The
limits are those of the issue: grasp ≤ 3 mm at each point, heading ≤ 0.5°,
contact speed ≤ 5 mm/s, monotone final approach; placement ≤ 5 mm and ≤ 1°;
no collision and no table violation.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from mission_checks import assert_placed_within_limits, breadth

from testbed.config import default_config
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.telemetry.session import free_port, loopback

CFG = default_config()


def _run(spec: str, imperfections: bool, model_error: float, seed: int | None = None) -> dict:
    scen = load_scenario(spec, CFG)
    return run_mission(CFG, scen, RunOptions(seed=scen.seed if seed is None else seed, io="truth", estimator="truth",
                                             imperfections=imperfections, model_error=model_error))


# the ideal mock is breadth: the imperfect runs below place every case with more to overcome
@pytest.mark.parametrize("case", breadth("case1", "case2", "case3", "case4"))
def test_builtin_cases_placed_on_the_ideal_mock(case):
    assert_placed_within_limits(_run(case, imperfections=False, model_error=0.0))


@pytest.mark.parametrize("case", ["default", "case1", "case2", "case3", "case4"])
def test_builtin_cases_placed_with_imperfections_and_model_error(case):
    assert_placed_within_limits(_run(case, imperfections=True, model_error=0.10))


# one draw in CI, the other nineteen as breadth (the Monte Carlo campaigns run hundreds)
@pytest.mark.parametrize("seed", [0] + breadth(*range(1, 20)))
def test_random_scenarios_placed_with_imperfections_and_model_error(seed):
    assert_placed_within_limits(_run(f"random:{seed}", imperfections=True, model_error=0.10))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20))
def test_random_scenarios_placed_on_the_ideal_mock(seed):
    assert_placed_within_limits(_run(f"random:{seed}", imperfections=False, model_error=0.0))


def test_infeasible_case4_ends_infeasible_without_moving_into_contact():
    r = _run("case4_infeasible", imperfections=True, model_error=0.0)
    assert r.outcome == "infeasible" and r.success is False
    assert r.reason == "infeasible"
    assert r.collisions == 0 and r.grasp is None
    assert r.min_clearance_m > 0.0
    assert [ph.name for ph in r.phases] == ["alignment", "abort"]


def test_sim_cli_writes_the_result_json(tmp_path):
    out, rec = tmp_path / "result.json", tmp_path / "case2.mcap"
    # no zenoh node (the default 7447 may hold someone's run) and the recording under tmp_path
    p = subprocess.run([sys.executable, "-m", "testbed.cli", "sim", "--scenario", "case2", "--truth",
                        "--no-telemetry", "--record", str(rec), "--json", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert rec.is_file() and not (tmp_path / "runs").exists()
    assert "placed" in p.stdout and "grasp error" in p.stdout
    r = json.loads(out.read_text())
    for key in ("success", "outcome", "reason", "seed", "scenario", "phases", "grasp", "placement",
                "min_clearance_m", "collisions", "table_violations", "fuel_Ns", "sim_time_s", "wall_time_s",
                "realtime_factor", "log", "estimator", "estimation_error"):
        assert key in r
    assert r["estimator"] == "truth" and r["scenario"] == "case2" and r["log"] == str(rec)


def test_sim_cli_refuses_a_bad_scenario(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text("[robot]\npose = [9.0, 0.0, 0.0]\njoints = [1.5, 0.0, 1.5, 0.0]\n"
                   "[object]\npose = [0.0, 0.0, 0.0]\n[target]\npose = [0.5, 0.5, 0.0]\n")
    p = subprocess.run([sys.executable, "-m", "testbed.cli", "sim", "--scenario", str(bad), "--no-telemetry",
                        "--no-record"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 2
    assert "robot.pose" in p.stderr and "Traceback" not in p.stderr


def test_sim_cli_names_an_unreadable_users_file(tmp_path):
    from testbed.config import default_toml_text  # noqa: PLC0415

    missing = tmp_path / "zenoh_users"
    cfg = tmp_path / "lab.toml"
    users = f"connect = []\nusers_file = {json.dumps(str(missing))}"
    cfg.write_text(default_toml_text().replace("connect = []", users, 1))
    # a free loopback port: had the users file passed, the node would not take the default 7447
    p = subprocess.run([sys.executable, "-m", "testbed.cli", "sim", "--config", str(cfg), "--no-record",
                        "--listen", loopback(free_port())], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert f"error: zenoh.users_file: cannot read {missing}: No such file or directory" in p.stderr
    assert "Traceback" not in p.stderr
