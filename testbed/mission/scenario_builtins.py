"""The built-in scenarios (the paper's §4.1 cases, Fig. 4a-d, `builtin`) and feasible random
ones (`random_scenario`: random:SEED, kind SEED % 4 + 1)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from testbed.config import (
    Problem,
    TestbedConfig,
    default_config,
)
from testbed.control.retreat import classify_case, plan_retreat
from testbed.mission.scenario_checks import composite_disc, room_problems, scenario_problems, table_box, validate
from testbed.mission.scenario_records import (
    BUILTINS,
    ROOM_MARGIN,
    Scenario,
    ScenarioError,
    Vec3,
)
from testbed.model.frames import body_to_table, wrap
from testbed.model.geometry import RobotGeometry

# -- built-ins ----------------------------------------------------------------------
_D = math.radians
# (robot pose, joints (deg), rod pose in C_B (x, y, θ), target, kind). The robot heads +x
# (θ0 = −90°), centred on y = 0, so the retreat (mostly along −x) has the left of the table.
_HEADING_X = -0.5 * math.pi
_BUILTIN_SPECS: dict[str, tuple[tuple[float, float], tuple[float, ...], Vec3, Vec3, int | None]] = {
    # A comfortable mission: the rod 1 m ahead, no retreat needed; placed to the right.
    "default": ((-0.80, 0.25), (100, -30, 80, 30), (0.25, 1.00, 0.0), (0.80, -0.35, math.pi), None),
    # Fig. 4a: outside co(Σ_R) but inside Γ: to the front right of arm 2, nearly along n_R.
    "case1": ((-0.45, 0.45), (100, -30, 80, 30), (0.78, 0.45, -1.2), (0.80, -0.35, math.pi), 1),
    # Fig. 4b: across the exit edge between the end-effectors of the upright arms.
    "case2": ((-0.30, 0.25), (90, 0, 90, 0), (0.25, 0.48, 0.0), (0.80, -0.35, math.pi), 2),
    # Fig. 4c: in the pocket between the upright arms; exits straight back through E.
    "case3": ((-0.20, 0.25), (90, 0, 90, 0), (0.25, 0.20, 0.0), (0.80, -0.35, math.pi), 3),
    # Fig. 4d: in the pocket, closed by links 2 pointing inward: E is 0.1 m for a 0.4 m rod.
    "case4": ((-0.10, 0.25), (90, -80, 90, 80), (0.25, 0.15, 0.0), (0.80, -0.35, math.pi), 4),
    # Case 4 with the pocket leaning in: the rod is within the boundary layer of link 1',
    # so no arm may move (requirement (a) with the layer): the planner must say infeasible.
    "case4_infeasible": ((-0.20, 0.25), (85, -75, 95, 75), (0.25, 0.15, 0.0), (0.80, -0.35, math.pi), 4),
}


def _from_body(robot_xy: tuple[float, float], joints_deg, rod_body: Vec3, target: Vec3,
               name: str, kind: int | None, seed: int = 0, th0: float = _HEADING_X) -> Scenario:
    X, Y = robot_xy
    pose = (X, Y, th0)
    c = body_to_table(pose, rod_body[:2])
    rod = (float(c[0]), float(c[1]), wrap(rod_body[2] + th0))
    return Scenario(name=name, robot_pose=pose, joints=tuple(_D(a) for a in joints_deg), object_pose=rod,
                    target_pose=tuple(float(v) for v in target), seed=seed, kind=kind)


def builtin(name: str, cfg: TestbedConfig | None = None) -> Scenario:
    cfg = cfg or default_config()
    if name not in _BUILTIN_SPECS:
        raise ScenarioError(name, [Problem("", f"unknown built-in (known: {', '.join(BUILTINS)})")])
    robot, joints, rod, target, kind = _BUILTIN_SPECS[name]
    return validate(_from_body(robot, joints, rod, target, name, kind), cfg, name)


# -- random:SEED --------------------------------------------------------------------------
def _draw_body(kind: int, rng: np.random.Generator) -> tuple[tuple[float, ...], Vec3]:
    """Joints (deg) and the rod in C_B for one draw of a §4.1 kind (classified afterwards)."""
    u = rng.uniform
    if kind == 1:
        joints = (u(85, 120), u(-60, 20), u(60, 95), u(-20, 60))
        a, r = u(-math.pi, math.pi), u(0.55, 0.95)
        rod = (0.25 + r * math.cos(a), -0.2 + r * math.sin(a), u(-math.pi, math.pi))
    elif kind == 2:
        joints = (u(85, 100), u(-12, 12), u(80, 95), u(-12, 12))
        rod = (0.25 + u(-0.03, 0.03), 0.47 + u(-0.04, 0.04), u(-0.08, 0.08))
    elif kind == 3:
        joints = (u(88, 100), u(-6, 6), u(80, 92), u(-6, 6))
        rod = (0.25 + u(-0.02, 0.02), u(0.12, 0.26), u(-0.03, 0.03))
    else:
        joints = (u(87, 95), u(-88, -70), u(85, 93), u(70, 88))
        rod = (0.25 + u(-0.02, 0.02), u(0.12, 0.17), u(-0.03, 0.03))
    return joints, rod


def random_scenario(seed: int, cfg: TestbedConfig | None = None, max_draws: int = 400) -> Scenario:
    """A feasible random scenario of kind seed % 4 + 1 (same seed, same scenario).

    Draws the arms and the rod relative to the robot until `classify_case` says
    the kind and `plan_retreat` solves it with the rod outside the boundary layer,
    then the robot pose and the target on the table until everything is valid
    and `room_problems` is empty.
    """
    cfg = cfg or default_config()
    geom = RobotGeometry(cfg)
    rng = np.random.default_rng(seed)
    kind = seed % 4 + 1
    layer, eps = cfg.control.boundary_layer, cfg.control.eps_A
    bx, by = table_box(cfg, ROOM_MARGIN)
    name = f"random:{seed}"
    for _ in range(max_draws):
        joints, rod = _draw_body(kind, rng)
        th0 = float(rng.uniform(-math.pi, math.pi))
        body = _from_body((0.0, 0.0), joints, rod, (0.0, 0.0, 0.0), name, kind, seed, th0)
        q = body.q0()
        if not geom.c2_bounds(0.0).contains(body.joints) or geom.self_clearances(q)[0] <= 2 * layer:
            continue
        if geom.polygon_clearance(q, geom.object_vertices(body.object_pose))[0] < layer + 0.005:
            continue
        if classify_case(geom, q, body.object_pose, layer) != kind:
            continue
        plan = plan_retreat(geom, q, body.object_pose, eps, layer, max_joint_targets=60)
        if not plan.feasible or (kind != 4 and plan.joint_targets):
            continue
        for _ in range(40):
            # Place the robot so the rod's grasp disc is on the table, then a target.
            c_rod, r_rod = composite_disc(geom, body.object_pose)
            if r_rod > min(bx, by):
                break
            shift = np.array([_sym(rng, bx - r_rod), _sym(rng, by - r_rod)]) - c_rod
            target_c = np.array([_sym(rng, bx - r_rod), _sym(rng, by - r_rod)])
            tth = float(rng.uniform(-math.pi, math.pi))
            ct, _ = composite_disc(geom, (0.0, 0.0, tth))
            tpose = (float(target_c[0] - ct[0]), float(target_c[1] - ct[1]), tth)
            scn = Scenario(name=name, robot_pose=(float(shift[0]), float(shift[1]), th0), joints=body.joints,
                           object_pose=(body.object_pose[0] + float(shift[0]),
                                        body.object_pose[1] + float(shift[1]), body.object_pose[2]),
                           target_pose=tpose, seed=seed, kind=kind)
            if scenario_problems(scn, cfg, geom):
                continue
            moved = replace(plan, final_q=tuple(np.asarray(plan.final_q) + np.r_[0, 0, 0, 0, 0, shift]))
            if room_problems(scn, cfg, geom, moved):
                continue
            return scn
    raise ScenarioError(name, [Problem("", f"no feasible scenario of kind {kind} in {max_draws} draws")])


def _sym(rng: np.random.Generator, half: float) -> float:
    return float(rng.uniform(-half, half))
