"""Scenarios: the initial state of a mission and where the rod must go (docs/architecture.md §6).

A scenario file is TOML, SI units (angles in radians):

    name = "my-case"              # optional (default: the file stem)
    seed = 7                      # optional, default 0
    [robot]
    pose = [X, Y, θ0]             # joint O in the table frame, θ0 the angle of e_x
    joints = [θ1, θ2, θ1', θ2']   # body-referenced (docs/architecture.md §3)
    [object]
    pose = [x, y, θ]              # rod centre and the angle of its long axis
    [target]
    pose = [x, y, θ]              # where the rod must be placed
    [disturbances]                # optional: the mock's imperfections to set
    tilt_g = 5e-5                 # keys: the fields of testbed.mocksim.imperfections.
    drag_base = [0.03, 0.002]     #   Imperfections (tilt, tilt_g, tilt_direction,
    gas_mass = true               #   drag_base, drag_object, centroid_offset, thrust_scale,
                                  #   open_delay_scale, close_delay_scale, joint_friction, gas_mass)
    [[faults]]                    # optional, any number
    kind = "drive_fault"          # one of FAULT_KINDS, or a DISTURBANCE_KINDS (base_push)
    t = 12.0                      # seconds after the start, or
    # phase = "P2"                #   at the start of a phase (P1, P2, P3) plus `after` seconds
    params = { joint = "theta2", code = 0x2310 }   # per kind, see FAULT_PARAMS

`load_scenario(spec, cfg)` takes a built-in name (`default`, `case1`-`case4`,
`case4_infeasible`), a file path, or `random:SEED`. Every problem is reported
with the key it concerns (`object.pose: overlaps the robot (link2p ...)`), as
a `ScenarioError` (a `ConfigError`: same `problems` and rendering).

Built-ins put the rod in the four situations of the paper's §4.1 relative to
co(Σ_R(Θ0)) (Fig. 4a-d); `control.retreat.classify_case` confirms each. The
robot starts heading +x on the left half of the 4 × 3 m table, so the
retreat, the rotation, the approach, the carry and the back-away all keep
ROOM_MARGIN from the keep-out margin (`room_problems`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from testbed.config import (
    JOINT_NAMES,
    ConfigError,
    Problem,
    TestbedConfig,
    default_config,
    pydantic_problems,
    read_toml,
)
from testbed.control.retreat import classify_case, plan_retreat
from testbed.control.supervisor import Supervisor
from testbed.mocksim.imperfections import Imperfections
from testbed.model.frames import body_to_table, rot, wrap
from testbed.model.geometry import RobotGeometry

BUILTINS = ("default", "case1", "case2", "case3", "case4", "case4_infeasible")
ROOM_MARGIN = 0.15  # m kept from the keep-out margin by every foreseeable swept region
NOMINAL_REACH = 0.35  # m, C_B y of the end-effectors in a nominal grasp (for the room check)
BACK_AWAY = 0.20  # m the robot backs away from the placed rod (P3)

# Faults of the testbed's devices, bus and computer: the fault matrix runs every one.
FAULT_KINDS = ("estop", "drive_fault", "drive_silent", "imu_silent", "imu_self_test", "camera_dark",
               "markers_occluded",
               "bus_off", "valve_stuck_open", "valve_stuck_closed", "valve_board_ignore", "frame_drop",
               "frame_corrupt", "babble", "overrun_storm")
# Disturbances of the plant itself, injected the same way (`[[faults]]`): a situation forced
# on the mission (a push toward the rod), not a device that fails.
DISTURBANCE_KINDS = ("base_push",)
INJECTED_KINDS = FAULT_KINDS + DISTURBANCE_KINDS
# Parameters each fault kind accepts (all optional; `duration` (s) for every kind: absent =
# until the end of the run). Types: "joint" a JOINT_NAMES entry or a drive node id,
# "valve" a thrusters.valve name, "ids" a list of CAN ids (frames) or marker ids (markers),
# "force" [fx, fy] N in the base's frame.
FAULT_PARAMS: dict[str, dict[str, str]] = {
    "estop": {},
    "drive_fault": {"joint": "joint", "code": "int", "persistent": "bool"},
    "drive_silent": {"joint": "joint"},
    "imu_silent": {},
    "imu_self_test": {},
    "camera_dark": {},
    "markers_occluded": {"ids": "ids"},
    "bus_off": {},
    "valve_stuck_open": {"valve": "valve"},
    "valve_stuck_closed": {"valve": "valve"},
    "valve_board_ignore": {},
    "frame_drop": {"ids": "ids", "count": "int", "probability": "probability"},
    "frame_corrupt": {"how": "corruption", "ids": "ids", "count": "int", "probability": "probability"},
    "babble": {"load": "load"},
    "overrun_storm": {"count": "int", "extra": "seconds"},
    "base_push": {"force": "force"},
}
CORRUPTIONS = ("truncate", "extend", "id", "range")
PHASES = ("P1", "P2", "P3")

Vec3 = tuple[float, float, float]
ParamValue = bool | int | float | str | list[int]


class ScenarioError(ConfigError):
    """An unusable scenario; `problems` name the scenario key of each reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Robot(_Section):
    pose: Vec3
    joints: tuple[float, float, float, float]


class _Pose(_Section):
    pose: Vec3


class _Fault(_Section):
    kind: Literal[INJECTED_KINDS]  # type: ignore[valid-type]
    t: Annotated[float, Field(ge=0)] | None = None
    phase: Literal[PHASES] | None = None  # type: ignore[valid-type]
    after: Annotated[float, Field(ge=0)] = 0.0
    params: dict[str, ParamValue] = {}


class _File(_Section):
    name: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.:-]+$")
    seed: Annotated[int, Field(ge=0)] = 0
    robot: _Robot
    object: _Pose
    target: _Pose
    disturbances: dict[str, Any] = {}
    faults: list[_Fault] = []


@dataclass(frozen=True)
class Fault:
    """One injected fault: at time `t`, or `after` seconds into `phase`."""

    kind: str
    t: float | None = None
    phase: str | None = None
    after: float = 0.0
    params: dict[str, ParamValue] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """The initial state and the task of one mission (poses in the table frame)."""

    name: str
    robot_pose: Vec3
    joints: tuple[float, float, float, float]
    object_pose: Vec3
    target_pose: Vec3
    disturbances: dict[str, Any] = field(default_factory=dict)  # Imperfections overrides
    faults: tuple[Fault, ...] = ()
    seed: int = 0
    kind: int | None = None  # the §4.1 case a built-in or random scenario was made as

    def q0(self) -> np.ndarray:
        """Initial q = (θ1, θ2, θ1', θ2', θ0, X0, Y0) (docs/architecture.md §3)."""
        X, Y, th0 = self.robot_pose
        return np.array([*self.joints, th0, X, Y], float)

    def to_dict(self) -> dict:
        """The scenario as its TOML/JSON document (loads back to an equal scenario)."""
        d: dict[str, Any] = {"name": self.name, "seed": self.seed,
                             "robot": {"pose": list(self.robot_pose), "joints": list(self.joints)},
                             "object": {"pose": list(self.object_pose)},
                             "target": {"pose": list(self.target_pose)}}
        if self.disturbances:
            d["disturbances"] = dict(self.disturbances)
        if self.faults:
            d["faults"] = [{k: v for k, v in vars(f).items() if v is not None} for f in self.faults]
        return d


# -- validation -------------------------------------------------------------------
def _table_box(cfg: TestbedConfig, margin: float = 0.0) -> tuple[float, float]:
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


def _problems(scn: Scenario, cfg: TestbedConfig, geom: RobotGeometry) -> list[Problem]:
    p: list[Problem] = []
    box = _table_box(cfg)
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
    problems = _problems(scn, cfg, geom or RobotGeometry(cfg))
    if problems:
        raise ScenarioError(source, problems)
    return scn


def parse_scenario(data: dict, cfg: TestbedConfig, source: str = "<scenario>", name: str = "scenario",
                   ) -> Scenario:
    """A parsed TOML document to a validated Scenario."""
    try:
        f = _File.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(source, pydantic_problems(err)) from None
    scn = Scenario(
        name=f.name or name, robot_pose=tuple(f.robot.pose), joints=tuple(f.robot.joints),
        object_pose=tuple(f.object.pose), target_pose=tuple(f.target.pose),
        disturbances=dict(f.disturbances),
        faults=tuple(Fault(x.kind, x.t, x.phase, x.after, dict(x.params)) for x in f.faults),
        seed=f.seed)
    return validate(scn, cfg, source)


def load_scenario(spec: str, cfg: TestbedConfig | None = None) -> Scenario:
    """A built-in (BUILTINS), a TOML file, or `random:SEED` (a feasible random scenario)."""
    cfg = cfg or default_config()
    if spec in BUILTINS:
        return builtin(spec, cfg)
    if spec.startswith("random:"):
        s = spec.split(":", 1)[1]
        if not s.isdigit():
            raise ScenarioError(spec, [Problem("", f"random:SEED needs a non-negative integer seed, got {s!r}")])
        return random_scenario(int(s), cfg)
    path = Path(spec)
    if not path.exists():
        raise ScenarioError(spec, [Problem("", "no such file, and not a built-in "
                                               f"({', '.join(BUILTINS)}) or random:SEED")])
    try:
        data = read_toml(path)
    except ConfigError as e:
        raise ScenarioError(e.source, e.problems) from None
    return parse_scenario(data, cfg, str(path), path.stem)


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
    box = _table_box(cfg, margin)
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
    bx, by = _table_box(cfg, ROOM_MARGIN)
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
            if _problems(scn, cfg, geom):
                continue
            moved = replace(plan, final_q=tuple(np.asarray(plan.final_q) + np.r_[0, 0, 0, 0, 0, shift]))
            if room_problems(scn, cfg, geom, moved):
                continue
            return scn
    raise ScenarioError(name, [Problem("", f"no feasible scenario of kind {kind} in {max_draws} draws")])


def _sym(rng: np.random.Generator, half: float) -> float:
    return float(rng.uniform(-half, half))
