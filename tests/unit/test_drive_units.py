"""Joint SI units <-> drive units (testbed/canproto/units.py): a round trip for every unit and sign."""

from __future__ import annotations

import math
import typing

import pytest
from hypothesis import given
from hypothesis import strategies as st

from testbed.canproto.units import (
    VELOCITY_UNIT_CODES,
    DriveScaling,
    joint_rated_torque,
    motor_rated_mNm,
    velocity_factor,
    velocity_unit_code,
    velocity_unit_name,
)
from testbed.config import DriveConfig

VELOCITY_UNITS = typing.get_args(typing.get_args(DriveConfig.model_fields["velocity_unit"].annotation)[0])
UNITS = [*VELOCITY_UNITS, 0.5, 12.5]  # the names, and two bare factors (drive units per count/s)


@pytest.fixture(scope="module")
def drive(cfg) -> DriveConfig:
    """The default config's first drive: gear 100, 4096 counts/rev, rated 5 N m, max 10 N m."""
    return cfg.drives[0]


def _scaling(drive, unit, polarity: int = 1, offset: float = 0.0, rated: float | None = None) -> DriveScaling:
    return DriveScaling.from_config(drive.model_copy(update={"velocity_unit": unit, "polarity": polarity,
                                                            "position_offset": offset}), rated)


def test_every_named_unit_has_its_0x60A9_code(drive):
    assert set(VELOCITY_UNIT_CODES) == set(VELOCITY_UNITS)
    assert velocity_unit_name(0x00B44700) == "rpm" and velocity_unit_name(0xFFB44700) == "0.1rpm"
    assert velocity_unit_name(0x12345678) == "0x12345678"
    assert velocity_unit_code(drive.model_copy(update={"velocity_unit": 2.0})) is None  # a factor: not checkable


@pytest.mark.parametrize("unit", UNITS)
def test_velocity_in_each_unit(drive, unit):
    sc = _scaling(drive, unit)
    rate = 0.5  # rad/s at the joint = 50 rad/s at the motor = 477.46 rpm = 32595.9 counts/s
    motor_rpm = rate * 100 * 60 / (2 * math.pi)
    expected = {"counts/s": motor_rpm / 60 * 4096, "rpm": motor_rpm, "0.1rpm": 10 * motor_rpm,
                "0.01rpm": 100 * motor_rpm, "0.001rpm": 1000 * motor_rpm}.get(unit)
    if expected is None:
        expected = unit * motor_rpm / 60 * 4096
    assert sc.velocity(rate) == round(expected)
    resolution = 1.0 / (sc.counts_per_rad * velocity_factor(sc_cfg(drive, unit)))  # rad/s per drive unit
    assert sc.rate(sc.velocity(rate)) == pytest.approx(rate, abs=resolution / 2 + 1e-12)
    assert sc.speed(-rate) == sc.speed(rate) > 0 and sc.acceleration(2 * rate) == sc.velocity(2 * rate)


def sc_cfg(drive, unit):
    return drive.model_copy(update={"velocity_unit": unit})


@given(angle=st.floats(-4.0, 4.0), rate=st.floats(-5.0, 5.0), torque=st.floats(-10.0, 10.0),
       polarity=st.sampled_from([1, -1]), offset=st.floats(-1.0, 1.0), unit=st.sampled_from(UNITS))
def test_round_trips_within_one_step_of_the_drives_resolution(drive, angle, rate, torque, polarity, offset, unit):
    sc = _scaling(drive, unit, polarity, offset)
    assert abs(sc.angle(sc.counts(angle)) - angle) <= 0.5 / sc.counts_per_rad + 1e-12
    assert abs(sc.rate(sc.velocity(rate)) - rate) <= 0.5 / (sc.counts_per_rad * sc.velocity_per_count_s) + 1e-12
    assert abs(sc.torque(sc.permille(torque)) - torque) <= 0.5e-3 * sc.rated_torque + 1e-12
    # the polarity turns all three together: a positive joint quantity has the drive's sign
    if abs(angle - offset) > 1e-3:
        assert math.copysign(1, sc.counts(angle)) == polarity * math.copysign(1, angle - offset)
    if abs(rate) > 1e-2:
        assert math.copysign(1, sc.velocity(rate)) == polarity * math.copysign(1, rate)
    if abs(torque) > 0.01:
        assert math.copysign(1, sc.permille(torque)) == polarity * math.copysign(1, torque)


def test_offset_and_spans(drive):
    sc = _scaling(drive, "counts/s", polarity=-1, offset=0.25)
    assert sc.counts(0.25) == 0 and sc.angle(0) == 0.25
    assert sc.counts_span(0.0, 1.0) == (sc.counts(1.0), sc.counts(0.0))  # min < max whatever the sign
    assert sc.angle_delta(sc.counts(0.5) - sc.counts(0.25)) == pytest.approx(0.25, abs=1e-5)


def test_torque_is_per_mille_of_the_motors_rated_torque_times_the_torque_constant(drive):
    d = drive.model_copy(update={"rated_torque": None, "torque_constant": 90.0})  # gear 100 at 90 % efficiency
    assert joint_rated_torque(60, d) == pytest.approx(5.4)  # 60 mN m at the motor
    sc = DriveScaling.from_config(d, joint_rated_torque(60, d))
    assert sc.permille(5.4) == 1000 and sc.max_torque_permille == round(1000 * 10 / 5.4)
    assert sc.permille(50.0) == sc.max_torque_permille  # clipped to the max torque
    assert motor_rated_mNm(drive) == 50  # 5 N m at the joint through 100:1
    with pytest.raises(ValueError, match="no rated torque"):
        DriveScaling.from_config(d)
