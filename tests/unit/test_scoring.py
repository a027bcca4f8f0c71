"""The mission score's minimum clearance: the skipped clearance sets never hide a minimum."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from testbed.config import default_config
from testbed.mission.scoring import MissionScore
from testbed.model.geometry import RobotGeometry


@pytest.fixture
def geom():
    return RobotGeometry(default_config())


def _walk(rng: np.random.Generator, n: int, step: float):
    """Poses drifting by up to `step` per tick (rad, m), the rod near the end-effectors."""
    q = np.array([math.pi / 2, 0.6, math.pi / 2, -0.6, 0.1, 0.0, 0.0])
    obj = np.array([0.25, 0.55, 0.0])
    for _ in range(n):
        q = q + rng.uniform(-step, step, 7)
        obj = obj + rng.uniform(-step, step, 3)
        yield q.copy(), obj.copy()


@pytest.mark.parametrize("step", [1e-4, 2e-3, 2e-2])
def test_min_clearance_is_the_minimum_of_every_tick(geom, step):
    rng = np.random.default_rng(int(step * 1e5))
    score = MissionScore(default_config(), geom)
    exact, calls = math.inf, 0
    real = geom.clearances

    def counted(*a, **k):
        nonlocal calls
        calls += 1
        return real(*a, **k)

    geom.clearances = counted  # this instance's: counts the sets the score computes
    for k, (q, obj) in enumerate(_walk(rng, 600, step)):
        approaching = k >= 400  # the tips excluded from then on: a new set
        exact = min(exact, real(q, obj, 0.0, exclude_tips=approaching).min)
        score.tick(SimpleNamespace(q=q, object_pose=obj), approaching=approaching)
        assert score.min_clearance == exact, k
    if step <= 2e-3:  # slow drifts: many sets are skipped
        assert calls < 450, calls
