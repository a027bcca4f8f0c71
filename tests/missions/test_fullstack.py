"""The full stack in the loop: drivers on the bus, the rendered camera, the vision
pipeline and the EKF give the controller its state; the runtime loop with the safety stage
between control and actuation. Truth only scores.

CI runs a short tracking check here; the full stack to the end of a mission runs in CI through
the fault rows (test_faults), the babble, replay and remote-vision runs. Whole missions placed on
the full stack (about 150 s wall each here, the default one too) are `slow`:
benchmarks/montecarlo_fullstack.py runs them as a campaign.
"""

from __future__ import annotations

import math

import pytest
from mission_checks import assert_placed_within_limits

from testbed.config import default_config
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission

CFG = default_config()


def test_full_stack_estimate_tracks_truth_during_the_alignment():
    scen = load_scenario("default", CFG)
    r = run_mission(CFG, scen, RunOptions(seed=3, max_time=4.0))
    assert r.estimator == "ekf" and r.io == "bus" and r.outcome == "timeout"  # cut short on purpose
    assert r.collisions == 0 and r.safety_trips == []
    e = r.estimation_error
    assert e.base_position_rms_m <= 0.001
    assert e.base_attitude_rms_rad <= math.radians(0.1)
    assert [p.name for p in r.phases][0] == "alignment"
    assert r.estimator_health.diverged is False


def _full_stack_mission(name: str) -> dict:
    scen = load_scenario(name, CFG)
    r = run_mission(CFG, scen, RunOptions(seed=scen.seed or 0, model_error=0.1))
    assert r.estimator == "ekf"
    assert_placed_within_limits(r)
    e = r.estimation_error
    assert e.base_position_rms_m <= 0.001 and e.base_attitude_rms_rad <= math.radians(0.1)
    assert e.grip_points_rms_m <= 0.001
    assert r.safety_trips == []
    return r


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "case1", "case2", "case3", "case4"] + [f"random:{s}" for s in range(20)])
def test_missions_placed_on_the_full_stack(name):
    _full_stack_mission(name)
