"""The three-phase strategy end to end on the mock, state from ground truth.

Every mission is scored from the mock's truth (result JSON of docs/architecture.md §6). The
limits are those of the issue: grasp ≤ 3 mm at each point, heading ≤ 0.5°,
contact speed ≤ 5 mm/s, monotone final approach; placement ≤ 5 mm and ≤ 1°;
no collision and no table violation.

CI places case 4 (the most maneuvers); the other cases, every random draw and the ideal mock are
breadth (`-m slow`): the same check on other geometry. `testbed sim` runs the short mission
(tests/data/short_mission.toml) for its summary and result JSON.
"""

from __future__ import annotations

import json

import pytest
from mission_checks import assert_placed_within_limits, breadth
from paths import SHORT_MISSION
from typer.testing import CliRunner

import testbed.cli.sim  # noqa: F401  registers `testbed sim`
from testbed.cli.main import app
from testbed.config import default_toml_text
from testbed.mission.result import MissionResult
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.telemetry.session import free_port, loopback

RUNNER = CliRunner()


def _run(cfg, spec: str, imperfections: bool, model_error: float, seed: int | None = None) -> MissionResult:
    scen = load_scenario(spec, cfg)
    return run_mission(cfg, scen, RunOptions(seed=scen.seed if seed is None else seed, io="truth", estimator="truth",
                                             imperfections=imperfections, model_error=model_error))


def _sim(cwd, *args: str):
    """`testbed sim ARGS` in-process, in the folder `cwd` (where a default recording would go)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        return RUNNER.invoke(app, ["sim", *args])


# case 4 (the joints reconfigured before the retreat: the most maneuvers) in CI, the others breadth
@pytest.mark.parametrize("case", ["case4"] + breadth("default", "case1", "case2", "case3"))
def test_builtin_cases_placed_with_imperfections_and_model_error(cfg, case):
    assert_placed_within_limits(_run(cfg, case, imperfections=True, model_error=0.10))


# the ideal mock is breadth: the imperfect runs place every case with more to overcome
@pytest.mark.parametrize("case", breadth("case1", "case2", "case3", "case4"))
def test_builtin_cases_placed_on_the_ideal_mock(cfg, case):
    assert_placed_within_limits(_run(cfg, case, imperfections=False, model_error=0.0))


# the Monte Carlo campaigns run hundreds of draws; here twenty of each, as breadth
@pytest.mark.parametrize("seed", breadth(*range(20)))
def test_random_scenarios_placed_with_imperfections_and_model_error(cfg, seed):
    assert_placed_within_limits(_run(cfg, f"random:{seed}", imperfections=True, model_error=0.10))


@pytest.mark.parametrize("seed", breadth(*range(20)))
def test_random_scenarios_placed_on_the_ideal_mock(cfg, seed):
    assert_placed_within_limits(_run(cfg, f"random:{seed}", imperfections=False, model_error=0.0))


def test_infeasible_case4_ends_infeasible_without_moving_into_contact(cfg):
    r = _run(cfg, "case4_infeasible", imperfections=True, model_error=0.0)
    assert r.outcome == "infeasible" and r.success is False
    assert r.reason == "infeasible"
    assert r.collisions == 0 and r.grasp is None
    assert r.min_clearance_m > 0.0
    assert [ph.name for ph in r.phases] == ["alignment", "abort"]


def test_sim_cli_writes_the_result_json(tmp_path):
    out, rec = tmp_path / "result.json", tmp_path / "short.mcap"
    # no zenoh node (the default 7447 may hold someone's run) and the recording under tmp_path
    r = _sim(tmp_path, "--scenario", str(SHORT_MISSION), "--truth", "--model-error", "0.1", "--no-telemetry",
             "--record", str(rec), "--json", str(out))
    assert r.exit_code == 0, r.output
    assert rec.is_file() and not (tmp_path / "runs").exists()
    assert "placed" in r.output and "grasp error" in r.output and "placement error" in r.output
    res = json.loads(out.read_text())
    for key in ("success", "outcome", "reason", "seed", "scenario", "phases", "grasp", "placement",
                "min_clearance_m", "collisions", "table_violations", "fuel_Ns", "sim_time_s", "wall_time_s",
                "realtime_factor", "log", "estimator", "estimation_error"):
        assert key in res
    assert (res["outcome"], res["estimator"], res["io"]) == ("placed", "truth", "truth")
    assert res["scenario"] == "short" and res["log"] == str(rec)


def test_sim_cli_refuses_a_bad_scenario(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text("[robot]\npose = [9.0, 0.0, 0.0]\njoints = [1.5, 0.0, 1.5, 0.0]\n"
                   "[object]\npose = [0.0, 0.0, 0.0]\n[target]\npose = [0.5, 0.5, 0.0]\n")
    r = _sim(tmp_path, "--scenario", str(bad), "--no-telemetry", "--no-record")
    assert r.exit_code == 2, r.output
    assert "robot.pose" in r.stderr
    assert r.exception is None or isinstance(r.exception, SystemExit)  # a message, not a traceback


def test_sim_cli_names_an_unreadable_users_file(tmp_path):
    missing = tmp_path / "zenoh_users"
    cfg = tmp_path / "lab.toml"
    users = f"connect = []\nusers_file = {json.dumps(str(missing))}"
    cfg.write_text(default_toml_text().replace("connect = []", users, 1))
    # a free loopback port: had the users file passed, the node would not take the default 7447
    r = _sim(tmp_path, "--config", str(cfg), "--no-record", "--listen", loopback(free_port()))
    assert r.exit_code == 2, r.output
    assert f"error: zenoh.users_file: cannot read {missing}: No such file or directory" in r.stderr
    assert r.exception is None or isinstance(r.exception, SystemExit)
