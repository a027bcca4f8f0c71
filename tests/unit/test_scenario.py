"""Scenarios: built-ins are the §4.1 cases their names say; bad files give one message per problem."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from testbed.control.retreat import classify_case
from testbed.mission.scenario import (
    BUILTINS,
    FAULT_KINDS,
    ScenarioError,
    load_scenario,
    random_scenario,
    room_problems,
)

D = math.radians


def good_doc() -> dict:
    """A valid file: case 3's situation (rod in the pocket of the upright arms), heading +y."""
    return {
        "name": "pocket", "seed": 3,
        "robot": {"pose": [0.0, 0.0, 0.0], "joints": [D(90), 0.0, D(90), 0.0]},
        "object": {"pose": [0.25, 0.2, 0.0]},
        "target": {"pose": [1.0, 0.3, 1.0]},
    }


def write(tmp_path: Path, doc: dict) -> str:
    p = tmp_path / "scn.toml"
    p.write_bytes(tomli_w.dumps(doc).encode())
    return str(p)


def problems(tmp_path: Path, doc: dict, cfg) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        load_scenario(write(tmp_path, doc), cfg)
    return str(e.value).splitlines()


# -- built-ins are geometrically what their names say -----------------------------
def test_case1_no_common_interior_points_but_inside_gamma(cfg, geom):
    s = load_scenario("case1", cfg)
    q, rod = s.q0(), geom.object_polygon(s.object_pose)
    hull = geom.convex_hull(q)
    assert hull.polygon.intersection(rod).area == 0.0
    assert geom.swept_region(q, cfg.control.boundary_layer).distance(rod) == 0.0  # a retreat is needed
    assert classify_case(geom, q, s.object_pose, cfg.control.boundary_layer) == 1


def test_case2_partly_inside_with_an_exit_edge_clear_of_it(cfg, geom):
    s = load_scenario("case2", cfg)
    q, rod = s.q0(), geom.object_polygon(s.object_pose)
    hull = geom.convex_hull(q)
    inside = hull.polygon.intersection(rod).area
    assert 0.0 < inside < rod.area
    exits = hull.exit_edges()
    assert any(not e.line().intersects(rod) for e in exits)  # an exit edge not meeting it
    crossed = [e for e in exits if e.line().intersects(rod)]  # and the one it sticks out of
    assert len(crossed) == 1 and all(e.kind == "exit" for e in crossed)
    assert classify_case(geom, q, s.object_pose, cfg.control.boundary_layer) == 2


@pytest.mark.parametrize("name, case", [("case3", 3), ("case4", 4), ("case4_infeasible", 4)])
def test_case3_and_4_inside_the_hull(cfg, geom, name, case):
    s = load_scenario(name, cfg)
    q, rod = s.q0(), geom.object_polygon(s.object_pose)
    hull = geom.convex_hull(q)
    assert rod.difference(hull.polygon).area == 0.0  # Σ_O ⊂ co(Σ_R)
    D_ = max(geom.domains(q, hull), key=lambda f: f.intersection(rod).area)
    assert D_.buffer(1e-9).contains(rod)
    exits = [e for e in hull.exit_edges() if D_.boundary.intersection(e.line()).length > 1e-9]
    assert len(exits) == 1
    width = exits[0].length
    if case == 3:
        assert width > cfg.object.length  # the rod fits through E
    else:
        assert width < cfg.object.length  # E narrower than the rod: (7) fails for every v
    assert classify_case(geom, q, s.object_pose, cfg.control.boundary_layer) == case


def test_case4_infeasible_is_inside_the_boundary_layer(cfg, geom):
    s = load_scenario("case4_infeasible", cfg)
    assert 0.0 < geom.clearances(s.q0(), s.object_pose).robot_object < cfg.control.boundary_layer


@pytest.mark.parametrize("name", BUILTINS)
def test_builtins_are_valid_and_leave_room_for_the_mission(cfg, name):
    s = load_scenario(name, cfg)
    assert s.name == name and len(s.q0()) == 7
    assert room_problems(s, cfg) == []


def test_default_is_a_comfortable_mission(cfg, geom):
    s = load_scenario("default", cfg)
    q = s.q0()
    O = q[5:7]
    n_R = np.array([-math.sin(q[4]), math.cos(q[4])])
    rel = np.array(s.object_pose[:2]) - O
    assert 0.9 < rel @ n_R < 1.1  # about 1 m ahead
    assert np.linalg.norm(np.array(s.target_pose[:2]) - np.array(s.object_pose[:2])) > 0.5


# -- files ------------------------------------------------------------------------
def test_a_good_file_loads_and_round_trips(tmp_path, cfg):
    doc = good_doc()
    doc["disturbances"] = {"tilt_g": 5e-5, "drag_base": [0.03, 0.002], "gas_mass": True}
    doc["faults"] = [{"kind": "drive_fault", "t": 12.0, "params": {"joint": "theta2", "code": 0x2310}},
                     {"kind": "camera_dark", "phase": "P2", "after": 1.5, "params": {"duration": 2.0}}]
    s = load_scenario(write(tmp_path, doc), cfg)
    assert s.name == "pocket" and s.seed == 3
    assert np.allclose(s.q0(), [D(90), 0, D(90), 0, 0, 0, 0])
    assert s.faults[1].phase == "P2" and s.faults[0].params["joint"] == "theta2"
    again = load_scenario(write(tmp_path, s.to_dict()), cfg)
    assert again == s


def test_name_defaults_to_the_file_stem(tmp_path, cfg):
    doc = good_doc()
    del doc["name"]
    assert load_scenario(write(tmp_path, doc), cfg).name == "scn"


def test_missing_key(tmp_path, cfg):
    doc = good_doc()
    del doc["robot"]["joints"]
    path = str(tmp_path / "scn.toml")
    assert problems(tmp_path, doc, cfg) == [f"{path}: robot.joints: missing (required key)"]


def test_wrong_type(tmp_path, cfg):
    doc = good_doc()
    doc["object"]["pose"] = [0.25, "near", 0.0]
    (msg,) = problems(tmp_path, doc, cfg)
    assert msg.startswith(f"{tmp_path / 'scn.toml'}: object.pose[1]: ")


def test_unknown_keys(tmp_path, cfg):
    doc = good_doc()
    doc["robot"]["colour"] = "red"
    doc["disturbances"] = {"wind": 1.0}
    msgs = problems(tmp_path, doc, cfg)
    assert msgs[0] == f"{tmp_path / 'scn.toml'}: robot.colour: unknown key"
    doc["robot"].pop("colour")
    (msg,) = problems(tmp_path, doc, cfg)
    assert msg.startswith(f"{tmp_path / 'scn.toml'}: disturbances.wind: unknown key (known: ")


def test_object_overlapping_the_robot(tmp_path, cfg):
    doc = good_doc()
    doc["object"]["pose"] = [0.1, 0.3, 0.0]  # across link 1 of arm 1
    assert problems(tmp_path, doc, cfg) == [f"{tmp_path / 'scn.toml'}: object.pose: overlaps the robot (link1)"]


def test_off_the_table(tmp_path, cfg):
    doc = good_doc()
    doc["robot"]["pose"] = [1.7, 0.0, 0.0]
    doc["object"]["pose"] = [1.95, 0.2, 0.0]
    doc["target"]["pose"] = [0.0, 1.47, 0.0]
    msgs = problems(tmp_path, doc, cfg)
    p = tmp_path / "scn.toml"
    assert msgs[0].startswith(f"{p}: robot.pose: off the table or inside its 0.1 m keep-out margin (")
    assert msgs[1].startswith(f"{p}: object.pose: off the table or inside its 0.1 m keep-out margin (")
    assert msgs[2].startswith(f"{p}: target.pose: off the table or inside its 0.1 m keep-out margin (")
    assert len(msgs) == 3


def test_target_over_the_start_is_fine(tmp_path, cfg):
    doc = good_doc()
    doc["target"]["pose"] = [0.25, 0.2, 0.0]  # where the rod is now
    assert load_scenario(write(tmp_path, doc), cfg).target_pose == (0.25, 0.2, 0.0)


def test_joints_outside_c2_and_arms_colliding(tmp_path, cfg):
    doc = good_doc()
    doc["object"]["pose"] = [0.25, 1.0, 0.0]
    doc["robot"]["joints"] = [D(30), D(179), D(90), 0.0]
    p = tmp_path / "scn.toml"
    assert problems(tmp_path, doc, cfg)[:2] == [
        f"{p}: robot.joints: θ1 = 30.0° outside C2 (52.2°, 178.0°)",
        f"{p}: robot.joints: |θ2| = 179.0° must be < 178.0° (C2 (4))"]
    doc["robot"]["joints"] = [D(80), D(-80), D(100), D(80)]  # links 2 tip to tip
    assert problems(tmp_path, doc, cfg) == [f"{p}: robot.joints: the arms collide (requirement (a)(ii))"]


def test_fault_validation(tmp_path, cfg):
    doc = good_doc()
    doc["faults"] = [
        {"kind": "meteor", "t": 1.0},
        {"kind": "valve_stuck_open", "t": 1.0, "params": {"valve": "XX"}},
        {"kind": "estop", "t": 1.0, "phase": "P1"},
        {"kind": "frame_drop", "phase": "P3", "params": {"rate": 0.1}},
        {"kind": "babble", "t": 2.0, "params": {"load": 1.5}},
    ]
    msgs = problems(tmp_path, doc, cfg)
    assert msgs[0].startswith(f"{tmp_path / 'scn.toml'}: faults[0].kind: ")
    assert len(msgs) == 1  # shape errors first; the rest once the shape is right
    doc["faults"].pop(0)
    p = tmp_path / "scn.toml"
    assert problems(tmp_path, doc, cfg) == [
        f"{p}: faults[0].params.valve: must be a valve name (FL_x, FL_y, FR_x, FR_y, RL_x, RL_y, RR_x, RR_y)",
        f"{p}: faults[1]: give exactly one of `t` (s) or `phase` (P1, P2, P3)",
        f"{p}: faults[2].params.rate: unknown parameter for frame_drop (known: ids, count, probability, "
        "duration)",
        f"{p}: faults[3].params.load: must be a fraction of the bitrate in (0, 1]",
    ]


def test_every_fault_kind_is_accepted(tmp_path, cfg):
    doc = good_doc()
    doc["faults"] = [{"kind": k, "t": float(i)} for i, k in enumerate(FAULT_KINDS)]
    assert [f.kind for f in load_scenario(write(tmp_path, doc), cfg).faults] == list(FAULT_KINDS)


def test_bad_specs(cfg, tmp_path):
    with pytest.raises(ScenarioError, match="no such file, and not a built-in"):
        load_scenario(str(tmp_path / "nope.toml"), cfg)
    with pytest.raises(ScenarioError, match="random:SEED needs a non-negative integer seed, got 'x'"):
        load_scenario("random:x", cfg)
    bad = tmp_path / "bad.toml"
    bad.write_text("robot = [")
    with pytest.raises(ScenarioError, match="TOML syntax error"):
        load_scenario(str(bad), cfg)


# -- random:SEED --------------------------------------------------------------------
def test_random_is_deterministic_and_cycles_the_kinds(cfg, geom):
    a = [load_scenario(f"random:{s}", cfg) for s in range(4)]
    assert [s.kind for s in a] == [1, 2, 3, 4]
    for seed in (0, 2):  # a name names one scenario, whenever it is loaded
        again = load_scenario(f"random:{seed}", cfg)
        assert again == a[seed] and again.name == f"random:{seed}" and again.seed == seed
    for s in a:
        assert classify_case(geom, s.q0(), s.object_pose, cfg.control.boundary_layer) == s.kind
        assert room_problems(s, cfg, geom) == []
    assert random_scenario(5, cfg) != random_scenario(9, cfg)


def test_random_scenario_poses_spread_over_the_table(cfg):
    rods = np.array([random_scenario(s, cfg).object_pose for s in range(8)])
    assert np.ptp(rods[:, 0]) > 0.3 and np.ptp(rods[:, 2]) > 1.0
