"""The full stack in the loop (issue 7, in progress): drivers on the bus, the
rendered camera, the vision pipeline and the EKF give the controller its state.

A short run only (the full-stack missions are long): the estimator starts from
its first consistent vision fix and tracks the truth within the issue's limits.
"""

from __future__ import annotations

import math

from testbed.config import default_config
from testbed.scenario import load_scenario
from testbed.sim import RunOptions, run_mission

CFG = default_config()


def test_full_stack_estimate_tracks_truth_during_the_alignment():
    scen = load_scenario("default", CFG)
    r = run_mission(CFG, scen, RunOptions(seed=3, io="bus", estimator="ekf", max_time=4.0))
    assert r["estimator"] == "ekf" and r["outcome"] == "timeout"  # cut short on purpose
    assert r["collisions"] == 0
    e = r["estimation_error"]
    assert e["base_position_rms_m"] <= 0.001
    assert e["base_attitude_rms_rad"] <= math.radians(0.1)
    assert [p["name"] for p in r["phases"]][0] == "alignment"
