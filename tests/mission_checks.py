"""The mission limits, shared by the truth, bus and full-stack mission tests."""

from __future__ import annotations

import math

import pytest

from testbed.mission.result import MissionResult


def assert_placed_within_limits(r: MissionResult) -> None:
    assert r.outcome == "placed", (r.outcome, r.reason)
    assert r.success is True
    assert r.collisions == 0 and r.table_violations == 0
    g = r.grasp
    assert max(g.position_error_m) <= 0.003
    assert g.heading_error_rad <= math.radians(0.5)
    assert max(g.contact_speed_mps) <= 0.005
    assert g.monotone is True
    p = r.placement
    assert p.position_error_m <= 0.005 and p.orientation_error_rad <= math.radians(1.0)
    assert r.min_clearance_m > 0.0
    assert [ph.name for ph in r.phases][:4] == ["alignment", "acquisition", "task", "done"]
    rest = r.rest  # backed away, the run ends with the base at rest (the mock's truth)
    assert rest["cause"] == "backed_away" and rest["reached"] and rest["contacts"] == 0, rest


def breadth(*values) -> list:
    """Parameters run only with `-m slow`: the breadth behind one value CI keeps."""
    return [pytest.param(v, marks=pytest.mark.slow) for v in values]
