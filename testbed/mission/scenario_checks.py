"""What makes a scenario impossible: a robot or rod off the table, overlaps, joints outside
C2, bad disturbances and faults (`validate`), and no room for the whole mission
(`room_problems`: every foreseeable swept region keeps ROOM_MARGIN from the keep-out margin)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from testbed.config import (
    JOINT_NAMES,
    Problem,
    TestbedConfig,
)
from testbed.control.retreat import plan_retreat
from testbed.control.supervisor import Supervisor
from testbed.mission.scenario_records import (
    BACK_AWAY,
    CORRUPTIONS,
    FAULT_PARAMS,
    NOMINAL_REACH,
    ROOM_MARGIN,
    Fault,
    Scenario,
    ScenarioError,
)
from testbed.mocksim.imperfections import Imperfections
from testbed.model.frames import rot
from testbed.model.geometry import RobotGeometry


# -- validation -------------------------------------------------------------------
def table_box(cfg: TestbedConfig, margin: float = 0.0) -> tuple[float, float]:
    sx, sy = cfg.table.size
    k = cfg.table.keep_out + margin
    return 0.5 * sx - k, 0.5 * sy - k


def _excess(points: np.ndarray, radius: float, box: tuple[float, float]) -> float:
    """How far (m) points grown by `radius` reach beyond the box |x| ≤ bx, |y| ≤ by."""
    bx, by = box
    return float(max(np.max(np.abs(points[:, 0]) + radius - bx), np.max(np.abs(points[:, 1]) + radius - by)))


def robot_excess(geom: RobotGeometry, q: np.ndarray, box: tuple[float, float]) -> tuple[float, str]:
    """(the largest reach beyond the box of any member, that member)."""
    worst = (-math.inf, "")
    for name, s in geom.shapes(q).items():
        worst = max(worst, (_excess(s.core, s.radius, box), name))
    return worst


def scenario_problems(scn: Scenario, cfg: TestbedConfig, geom: RobotGeometry) -> list[Problem]:
    p: list[Problem] = []
    box = table_box(cfg)
    q = scn.q0()
    ex, member = robot_excess(geom, q, box)
    if ex > 0.0:
        p.append(Problem("robot.pose", f"off the table or inside its {cfg.table.keep_out:g} m keep-out "
                                       f"margin ({member} reaches {ex * 1e3:.0f} mm beyond)"))
    bounds = geom.c2_bounds(0.0)
    for msg in bounds.problems(scn.joints):
        p.append(Problem("robot.joints", msg))
    aa, lb = geom.self_clearances(q)
    if aa <= 0.0:
        p.append(Problem("robot.joints", "the arms collide (requirement (a)(ii))"))
    for arm, gap in zip(("arm 1", "arm 2"), lb, strict=True):
        if gap <= 0.0:
            p.append(Problem("robot.joints", f"{arm} meets the base (requirement (a)(iii))"))
    gap, member = geom.polygon_clearance(q, geom.object_vertices(scn.object_pose))
    if gap <= 0.0:
        p.append(Problem("object.pose", f"overlaps the robot ({member})"))
    for key, pose in (("object.pose", scn.object_pose), ("target.pose", scn.target_pose)):
        ex = _excess(geom.object_vertices(pose), 0.0, box)
        if ex > 0.0:
            p.append(Problem(key, f"off the table or inside its {cfg.table.keep_out:g} m keep-out margin "
                                  f"(a rod corner is {ex * 1e3:.0f} mm beyond)"))
    p += _fault_problems(scn.faults, cfg)
    p += _disturbance_problems(scn.disturbances)
    return p


def _disturbance_problems(dist: dict[str, Any]) -> list[Problem]:
    if not dist:
        return []
    # The mock owns the imperfection set; its validation names the key and what it expects.
    try:
        Imperfections.none().with_overrides(**dist)
    except ValueError as e:
        msg = str(e)
        if msg.startswith("disturbances: unknown key(s)"):
            known = msg.split("known: ", 1)[-1]
            unknown = sorted(set(dist) - set(Imperfections.__dataclass_fields__) - {"tilt_g"})
            return [Problem(f"disturbances.{k}", f"unknown key (known: {known}, tilt_g)") for k in unknown]
        key, _, rest = msg.partition(": ")
        return [Problem(key, rest)]
    return []


def _fault_problems(faults: tuple[Fault, ...], cfg: TestbedConfig) -> list[Problem]:
    p: list[Problem] = []
    valves = [v.name for v in cfg.thrusters.valve]
    nodes = [d.node_id for d in cfg.drives]
    for i, f in enumerate(faults):
        k = f"faults[{i}]"
        if (f.t is None) == (f.phase is None):
            p.append(Problem(k, "give exactly one of `t` (s) or `phase` (P1, P2, P3)"))
        allowed = {**FAULT_PARAMS[f.kind], "duration": "seconds"}
        for name, value in f.params.items():
            kind = allowed.get(name)
            where = f"{k}.params.{name}"
            if kind is None:
                p.append(Problem(where, f"unknown parameter for {f.kind} (known: {', '.join(allowed) or '-'})"))
            elif kind == "joint" and value not in JOINT_NAMES and value not in nodes:
                p.append(Problem(where, f"must be one of {', '.join(JOINT_NAMES)} or a drive node id {nodes}"))
            elif kind == "valve" and value not in valves:
                p.append(Problem(where, f"must be a valve name ({', '.join(valves)})"))
            elif kind == "int" and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                p.append(Problem(where, "must be a non-negative integer"))
            elif kind == "bool" and not isinstance(value, bool):
                p.append(Problem(where, "must be true or false"))
            elif kind == "force" and not (isinstance(value, list) and len(value) == 2 and all(
                    isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in value)):
                p.append(Problem(where, "must be [fx, fy] in N, the base's frame (e_y its heading)"))
            elif kind == "seconds" and (isinstance(value, bool) or not isinstance(value, int | float)
                                        or value < 0):
                p.append(Problem(where, "must be a non-negative number of seconds"))
            elif kind == "probability" and (isinstance(value, bool) or not isinstance(value, int | float)
                                            or not 0.0 <= value <= 1.0):
                p.append(Problem(where, "must be a number in [0, 1]"))
            elif kind == "ids" and not (isinstance(value, list) and all(isinstance(x, int) for x in value)):
                p.append(Problem(where, "must be a list of integer ids"))
            elif kind == "load" and (isinstance(value, bool) or not isinstance(value, int | float)
                                     or not 0.0 < value <= 1.0):
                p.append(Problem(where, "must be a fraction of the bitrate in (0, 1]"))
            elif kind == "corruption" and value not in CORRUPTIONS:
                p.append(Problem(where, f"must be one of {', '.join(CORRUPTIONS)}"))
    return p


def validate(scn: Scenario, cfg: TestbedConfig, source: str = "<scenario>",
             geom: RobotGeometry | None = None) -> Scenario:
    """The scenario itself, or ScenarioError naming every impossible key."""
    problems = scenario_problems(scn, cfg, geom or RobotGeometry(cfg))
    if problems:
        raise ScenarioError(source, problems)
    return scn



# -- room for the whole mission ---------------------------------------------------
def composite_disc(geom: RobotGeometry, rod_pose, approach_back: float = 0.0) -> tuple[np.ndarray, float]:
    """Disc swept by robot + rod rotating about their centroid in a nominal grasp at rod_pose.

    Nominal grasp: heading n_R = n_o, the end-effectors on the gripping points at
    C_B y = NOMINAL_REACH, symmetric about the base; the composite's farthest point
    from its centroid (rod corners, base corners, the arms' reach from the joints)
    bounds the disc. `approach_back` shifts it back along −n_o (the back-away).
    """
    p = geom.params
    cfg = geom.cfg
    grip = geom.grip_body
    # C_B of the rod frame in the nominal grasp: its gripping points at y = reach.
    th0 = float(np.arctan2(geom.approach_body[1], geom.approach_body[0])) - 0.5 * math.pi
    rod_in_body = np.array([0.5 * p.w, NOMINAL_REACH]) - rot(-th0) @ grip.mean(axis=0)
    masses = [p.m0, p.m1 + p.m2 + p.m1p + p.m2p, cfg.object.mass]
    arms = np.array([0.5 * p.w, 0.5 * NOMINAL_REACH])
    c = (masses[0] * geom.centroid_body + masses[1] * arms + masses[2] * rod_in_body) / sum(masses)
    rod = rod_in_body + geom.object_body @ rot(-th0).T
    reach = max(p.l1 + p.l2, p.l1p + p.l2p) + geom.link_radius
    r = max(float(np.max(np.linalg.norm(geom.base_body - c, axis=1))),
            float(np.max(np.linalg.norm(rod - c, axis=1))),
            float(np.linalg.norm(c)) + reach, float(np.linalg.norm(c - [p.w, 0.0])) + reach)
    # Table frame: the rod frame at rod_pose, C_B rotated by th0 from it.
    x, y, th = rod_pose
    body_th = th + th0
    centre = np.array([x, y]) + rot(body_th) @ (c - rod_in_body)
    n_o = rot(th) @ geom.approach_body
    return centre - approach_back * n_o, r


def room_problems(scn: Scenario, cfg: TestbedConfig, geom: RobotGeometry | None = None,
                  plan=None, margin: float = ROOM_MARGIN) -> list[str]:
    """Foreseeable swept regions that come within `margin` of the keep-out margin.

    Checked: the robot at the start; the rotation disc at the end of the retreat
    (locked joints, after any Case 4 joint change); the composite's rotation
    disc at the grasp and at the target, and after the back-away. `plan`: the
    RetreatPlan (computed when None). Straight moves between these stay inside
    because the allowed area is convex and the footprint only translates.
    """
    geom = geom or RobotGeometry(cfg)
    box = table_box(cfg, margin)
    out = []
    q = scn.q0()
    ex, member = robot_excess(geom, q, box)
    if ex > 0:
        out.append(f"start: {member} {ex * 1e3:.0f} mm too close to the edge")
    plan = plan or plan_retreat(geom, q, scn.object_pose, cfg.control.eps_A, cfg.control.boundary_layer)
    if plan.feasible:
        if not Supervisor(cfg, geom.params, np.asarray(scn.target_pose, float), geom).alignment_feasible(
                plan.final_q, scn.object_pose):
            out.append("alignment: no straight-line path on the table to the pre-approach point")
        qe = np.asarray(plan.final_q, float)
        c = geom.centroid(qe)
        ex = _excess(c[None], geom.locked_radius(qe), box)
        if ex > 0:
            out.append(f"retreat end: the rotation disc is {ex * 1e3:.0f} mm too close to the edge")
    # The supervisor starts the approach from where Γ lies wholly in front of the
    # gripping face, ε_A clear, plus the run-up (control/supervisor.py `_pre_approach`).
    ctl = cfg.control
    pre = (geom.swept_radius(ctl.boundary_layer) + ctl.eps_A + ctl.approach_standoff
           - (NOMINAL_REACH - float(geom.centroid_body[1])))
    x, y, th = scn.object_pose
    n_o = rot(th) @ geom.approach_body
    th0 = math.atan2(n_o[1], n_o[0]) - 0.5 * math.pi
    grip = np.array([x, y]) + geom.grip_body @ rot(th).T
    mid = grip.mean(axis=0)
    shift = -max(pre, 0.0) * n_o
    # The robot there, heading aligned: its base and (nominal) end-effectors.
    O = mid + rot(th0) @ (-np.array([0.5 * geom.params.w, NOMINAL_REACH])) + shift
    base = O + geom.base_body @ rot(th0).T
    ex = max(_excess(base, 0.0, box), _excess(grip + shift, geom.link_radius, box))
    if ex > 0:
        out.append(f"pre-approach: the robot is {ex * 1e3:.0f} mm too close to the edge")
    for what, pose, back in (("grasp", scn.object_pose, 0.0), ("target", scn.target_pose, 0.0),
                             ("back-away", scn.target_pose, BACK_AWAY)):
        c, r = composite_disc(geom, pose, back)
        ex = _excess(c[None], r, box)
        if ex > 0:
            out.append(f"{what}: the composite's rotation disc is {ex * 1e3:.0f} mm too close to the edge")
    return out
