"""Configuration: the default testbed, and one clear message per problem for bad files."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w

from testbed.config import ConfigError, load_config, parse_config, with_overrides
from testbed.model import RobotParams


def _write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "lab.toml"
    p.write_bytes(tomli_w.dumps(doc).encode())
    return p


def test_default_is_the_design_card_testbed(cfg):
    p = RobotParams.from_config(cfg)
    assert (p.m0, p.I0, p.w, p.x_co, p.y_co) == (14.0, 0.61, 0.50, 0.25, -0.20)
    assert (p.l1, p.l2, p.lc1, p.lc2, p.m1, p.m2, p.I1, p.I2) == (0.28, 0.20, 0.14, 0.12, 0.9, 0.6, 0.0059, 0.0020)
    assert p == RobotParams.default()
    assert len(cfg.thrusters.valve) == 8 and all(v.force == 0.25 for v in cfg.thrusters.valve)
    assert [d.node_id for d in cfg.drives] == [1, 2, 3, 4]
    assert cfg.markers.dictionary == "DICT_APRILTAG_36h11"
    assert cfg.zenoh.multicast_scouting is False and cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]
    # the base rectangle is 0.60 × 0.40 m with O, O' 0.05 m in from the corners
    assert math.isclose(cfg.base.x_range[1] - cfg.base.x_range[0], 0.60)
    assert math.isclose(cfg.base.y_range[1] - cfg.base.y_range[0], 0.40)
    assert math.isclose(-cfg.base.x_range[0], 0.05) and math.isclose(cfg.base.x_range[1] - cfg.robot.w, 0.05)


def _problems(doc: dict) -> list[str]:
    with pytest.raises(ConfigError) as ei:
        parse_config(doc, "lab.toml")
    return [p.render("lab.toml") for p in ei.value.problems]


def test_missing_key(default_doc):
    del default_doc["robot"]["arm1"]["lc2"]
    assert _problems(default_doc) == ["lab.toml: robot.arm1.lc2: missing (required key)"]


def test_wrong_type(default_doc):
    default_doc["camera"]["fx"] = "wide"
    (msg,) = _problems(default_doc)
    assert msg.startswith("lab.toml: camera.fx: Input should be a valid number") and "'wide'" in msg


def test_negative_mass(default_doc):
    default_doc["robot"]["arm2"]["m2"] = -0.6
    assert _problems(default_doc) == ["lab.toml: robot.arm2.m2: must be > 0 (got -0.6)"]


def test_unknown_key_is_refused(default_doc):
    default_doc["robot"]["arm1"]["l3"] = 0.1
    assert _problems(default_doc) == ["lab.toml: robot.arm1.l3: unknown key"]


def test_c1_link_lengths(default_doc):
    default_doc["robot"]["arm1"]["l1"] = 0.20
    default_doc["robot"]["arm1"]["lc1"] = 0.10
    assert _problems(default_doc) == ["lab.toml: robot.arm1.l1: must be > robot.arm1.l2 (C1), got 0.2 <= 0.2"]


def test_c1_reach_against_w(default_doc):
    default_doc["robot"]["arm2"]["l1"] = 0.33
    assert _problems(default_doc) == [
        "lab.toml: robot.arm2.l1: robot.arm2.l1 + robot.arm2.l2 must be < robot.w (C1), got 0.53 >= 0.5"]


def test_every_problem_reported_once(default_doc):
    default_doc["robot"]["arm1"]["l1"] = 0.1
    default_doc["robot"]["arm1"]["lc1"] = 0.05
    default_doc["robot"]["arm2"]["l1"] = 0.4
    msgs = _problems(default_doc)
    assert len(msgs) == 2 and "robot.arm1.l1: must be > robot.arm1.l2 (C1)" in msgs[0] and "robot.arm2.l1" in msgs[1]


def test_toml_syntax_error(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[robot\nm0 = 1\n")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    (prob,) = ei.value.problems
    assert prob.render(str(p)).startswith(f"{p}: TOML syntax error:") and "line 1" in prob.message


def test_overrides_revalidate(cfg):
    c2 = with_overrides(cfg, robot={"m0": 15.0})
    assert c2.robot.m0 == 15.0 and cfg.robot.m0 == 14.0
    with pytest.raises(ConfigError, match="robot.w"):
        with_overrides(cfg, robot={"w": 0.4})


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed.cli", *args], capture_output=True, text=True, timeout=120)


def test_check_config_cli_ok_and_errors(tmp_path, default_doc):
    ok = _cli("check-config")
    assert ok.returncode == 0, ok.stderr
    assert "embedded default: OK" in ok.stdout and "dualarm" in ok.stdout
    default_doc["robot"]["arm1"]["l1"] = 0.1
    default_doc["robot"]["arm1"]["lc1"] = 0.05
    default_doc["robot"]["m0"] = -14.0
    del default_doc["imu"]["rate"]
    bad = _cli("check-config", str(_write(tmp_path, default_doc)))
    assert bad.returncode == 1
    lines = [ln for ln in bad.stderr.splitlines() if ln.strip()]
    assert f"{tmp_path / 'lab.toml'}: robot.m0: must be > 0 (got -14.0)" in lines
    assert f"{tmp_path / 'lab.toml'}: imu.rate: missing (required key)" in lines
    assert f"{tmp_path / 'lab.toml'}: robot.arm1.l1: must be > robot.arm1.l2 (C1), got 0.1 <= 0.2" in lines
    assert "Traceback" not in bad.stderr and "Traceback" not in bad.stdout
    missing = _cli("check-config", str(tmp_path / "nope.toml"))
    assert missing.returncode == 1 and "cannot read: No such file or directory" in missing.stderr


def test_check_config_refuses_a_pwm_period_valve_cmd_cannot_carry(tmp_path, default_doc):
    default_doc["thrusters"]["pwm_period"] = 0.2
    default_doc["rates"]["valves"] = 5.0  # consistent otherwise: only the encoding's limit is left
    bad = _cli("check-config", str(_write(tmp_path, default_doc)))
    assert bad.returncode == 1
    assert bad.stderr.splitlines()[0] == (f"{tmp_path / 'lab.toml'}: thrusters.pwm_period: 200 ms is longer than "
                                          "VALVE_CMD can carry: on-times are 7-bit milliseconds, at most 100 ms")


def test_the_resolution_must_be_whole_milliseconds_and_divide_the_period(default_doc):
    default_doc["thrusters"]["resolution"] = 0.0015
    with pytest.raises(ConfigError) as e:
        parse_config(default_doc)
    assert [(p.key, p.message) for p in e.value.problems] == [
        ("thrusters.resolution", "1.5 ms is not a whole number of milliseconds (VALVE_CMD's on-time unit)"),
        ("thrusters.pwm_period", "must be a whole multiple of thrusters.resolution")]


def test_valve_on_times_are_encoded_at_the_resolution_and_never_raise(default_doc):
    import numpy as np

    from testbed.drivers.canio import CanCodec
    from testbed.messages import ValveCommand

    default_doc["thrusters"]["resolution"] = 0.002
    default_doc["thrusters"]["min_on_time"] = 0.010
    codec = CanCodec(parse_config(default_doc))
    msg = codec.encode_valves(ValveCommand(0.0, np.array([0.0123, 0.5, -1, np.nan, 0.1, 0.0029, 0.001, 0.099]), 0.1))
    v = codec.db.get_message_by_name("VALVE_CMD").decode(bytes(msg.data))
    assert [v[f"ON_TIME_{k}"] for k in range(8)] == [12, 100, 0, 0, 100, 2, 0, 100]
    assert codec.clipped_commands == 1


@pytest.mark.parametrize("path, value, message", [
    ("safety.thrust_margin", 1.2, "must be in (0, 1] (got 1.2)"),
    ("safety.brake_floor", 1.0, "must be in (0, 1) (got 1.0)"),
    ("safety.brake_time_factor", 0.9, "must be >= 1 (got 0.9)"),
    ("safety.stop_speed", 0.0, "must be > 0 (got 0.0)"),
    ("control.cruise_speed_fraction", 0.0, "must be in (0, 1] (got 0.0)"),
    ("control.track_margin_share", -0.1, "must be in [0, 1] (got -0.1)"),
    ("control.accel_headroom", 0.5, "must be >= 1 (got 0.5)"),
    ("control.approach.end_fraction", 1.5, "must be in (0, 1] (got 1.5)"),
    ("control.drift.lookahead", -1.0, "must be >= 0 (got -1.0)"),
    ("control.grip_hold.timeout", 0, "must be > 0 (got 0)"),
    ("control.carry.rate_fraction", 2, "must be in (0, 1] (got 2)"),
])
def test_a_tuning_value_out_of_range_is_one_line_with_its_range(default_doc, path, value, message):
    *tables, key = path.split(".")
    section = default_doc
    for t in tables:
        section = section[t]
    section[key] = value
    assert _problems(default_doc) == [f"lab.toml: {path}: {message}"]


def test_the_tuning_may_be_left_out_and_takes_the_defaults(default_doc, cfg):
    for key in ("thrust_margin", "stop_speed", "max_brake_time"):
        del default_doc["safety"][key]
    for table in ("approach", "drift", "grip_hold", "carry"):
        del default_doc["control"][table]
    del default_doc["control"]["accel_headroom"]
    assert parse_config(default_doc) == cfg


def test_the_tuning_within_the_limits(default_doc):
    default_doc["control"]["approach"]["contact_trigger"] = 0.004
    default_doc["safety"]["stop_speed"] = 0.2
    default_doc["safety"]["stop_rate_deg"] = 20.0
    assert _problems(default_doc) == [
        "lab.toml: control.approach.contact_trigger: must be <= control.grasp_tolerance, got 0.004 > 0.003",
        "lab.toml: safety.stop_speed: must be < limits.base_speed, got 0.2 >= 0.1",
        "lab.toml: safety.stop_rate_deg: must be < limits.base_rate_deg, got 20 >= 20"]
