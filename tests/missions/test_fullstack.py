"""The full stack in the loop: drivers on the bus, the rendered camera, the vision
pipeline and the EKF give the controller its state; the runtime loop with the safety stage
between control and actuation. Truth only scores.

CI places the short mission (tests/data/short_mission.toml: the three phases in about a minute
of run time); the full stack also runs in CI through the fault rows (test_faults), the babble,
replay and remote-vision runs. The built-in and random missions placed on the full stack (about
150 s wall each here) are `slow`: benchmarks/montecarlo_fullstack.py runs them as a campaign.
"""

from __future__ import annotations

import math

import pytest
from mission_checks import assert_placed_within_limits
from paths import SHORT_MISSION

from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission


def _full_stack_mission(cfg, spec: str):
    scen = load_scenario(spec, cfg)
    r = run_mission(cfg, scen, RunOptions(seed=scen.seed or 0, model_error=0.1))
    assert (r.estimator, r.io) == ("ekf", "bus")
    assert_placed_within_limits(r)
    e = r.estimation_error  # the estimate tracked the mock's truth all along
    assert e.base_position_rms_m <= 0.001 and e.base_attitude_rms_rad <= math.radians(0.1)
    assert e.grip_points_rms_m <= 0.001
    assert r.estimator_health.diverged is False
    assert r.safety_trips == []
    return r


def test_the_short_mission_is_placed_on_the_full_stack(cfg):
    _full_stack_mission(cfg, str(SHORT_MISSION))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "case1", "case2", "case3", "case4"] + [f"random:{s}" for s in range(20)])
def test_missions_placed_on_the_full_stack(cfg, name):
    _full_stack_mission(cfg, name)
