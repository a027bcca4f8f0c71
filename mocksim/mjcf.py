"""The mock testbed as a MuJoCo model, built from the same `TestbedConfig` (no second copy).

Planar by construction (docs/architecture.md §8 pitfall): every free body moves on slide x,
slide y and hinge z joints, and gravity is the in-plane part of the table tilt
only, g sin(tilt), never -9.81 along z: the planar joints take the normal load
of the air film.

The base body frame is O with e_x toward O' (docs/architecture.md §3), and its joints are
slide x, slide y, hinge z *in that order*, so that its qpos is exactly
(X0, Y0, θ0): MuJoCo applies a body's joints in order, and a hinge after the
slides turns about the already translated O. Joint angles are body-referenced
like the model's (θ1 from e_x, θ2 from link 1). MuJoCo's tree order makes

    qpos = (X0, Y0, θ0, θ1, θ2, θ1', θ2', x_obj, y_obj, θ_obj)

so `Q_TO_QPOS` maps q of docs/architecture.md §3 into it (q[i] = qpos[Q_TO_QPOS[i]]).

Inputs: joint torques go to `qfrc_applied` on the joint dofs (generalized
forces conjugate to the relative joint angles, exactly the model's τ); the
thrusters' summed body-frame force acts through two site actuators at O
(`ACT_THRUST`), their moment about O on θ0's dof (`DOF_BASE_TH`).

Contact filtering (bit masks, MuJoCo collides two geoms when
contype1 & conaffinity2 or contype2 & conaffinity1):
  robot parts   contype ROBOT, conaffinity ROBOT|OBJECT|WALL
  object        contype OBJECT, conaffinity WALL
  table edges   contype WALL, conaffinity 0
  table plane   none (z is a joint constraint, not a contact)
A gripper that holds the object drops OBJECT from its conaffinity, so the
weld, not a contact, carries the grasp. Links joined by a joint are parent and
child, which MuJoCo never collides (link 1 on the base, link 2 on link 1); the
elbow housing belongs to link 2 so that elbow-base contact is seen, as the
paper's requirement (a) wants.

Geom margins are 0, so a contact acts only on real penetration. The plant's
proximity probe runs MuJoCo's collision detection with every margin set to
`PROBE_MARGIN` (and the midphase off: its bounding boxes are compiled for
the compiled margins) for that one call, which lists every pair closer than
twice that with its distance (MuJoCo 4 adds the two geoms' margins and no longer
lets `gap` make such contacts inactive, so a permanent margin would push
geoms apart from a distance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig

from .imperfections import Imperfections

G0 = 9.80665  # m/s², standard gravity (also the g0 of Isp)
ROBOT, OBJECT, WALL = 1, 2, 4
ROBOT_AFFINITY = ROBOT | OBJECT | WALL
HOLDING_AFFINITY = ROBOT | WALL
PROBE_MARGIN = 0.05  # m per geom: the plant's probe sees pairs closer than 0.1 m
Z = 0.05  # m, height of the plane all collision geometry shares
HALF_HEIGHT = 0.04  # m, half-height of boxes and cylinders
WALL_THICKNESS = 0.10  # m
# q of docs/architecture.md §3 = (θ1, θ2, θ1', θ2', θ0, X0, Y0) in MuJoCo's qpos (and dof) order.
Q_TO_QPOS = np.array([3, 4, 5, 6, 2, 0, 1])
OBJECT_QPOS = np.array([7, 8, 9])
DOF_JOINTS = Q_TO_QPOS[:4]  # hinge joints: qpos index = dof index here
DOF_BASE_TH = 2
ACT_THRUST = slice(0, 2)
LINK_BODIES = ("link1", "link2", "link1p", "link2p")
GRIPPER_GEOMS = ("gripper1", "gripper2")
EE_BODIES = ("link2", "link2p")
WELDS = ("grasp1", "grasp2")


def _f(*v: float) -> str:
    # repr round-trips a double exactly, so the MJCF holds the config's numbers bit for bit.
    return " ".join(repr(float(x)) for x in v)


def _inertial(pos: tuple[float, float], mass: float, izz: float) -> str:
    # Only Izz acts on a planar body; x and y equal it to satisfy MuJoCo's
    # triangle inequality without changing any planar quantity.
    return (f'<inertial pos="{_f(pos[0], pos[1], 0.0)}" mass="{_f(mass)}" '
            f'diaginertia="{_f(izz, izz, izz)}"/>')


def _planar_joints(prefix: str, drag: tuple[float, float]) -> str:
    lin, ang = drag
    return (f'<joint name="{prefix}_x" type="slide" axis="1 0 0" damping="{_f(lin)}"/>'
            f'<joint name="{prefix}_y" type="slide" axis="0 1 0" damping="{_f(lin)}"/>'
            f'<joint name="{prefix}_th" type="hinge" axis="0 0 1" damping="{_f(ang)}"/>')


def _arm(cfg: TestbedConfig, arm: int, imp: Imperfections) -> str:
    a = cfg.robot.arm1 if arm == 0 else cfg.robot.arm2
    sfx = "" if arm == 0 else "p"
    j1, j2 = JOINT_NAMES[2 * arm], JOINT_NAMES[2 * arm + 1]
    r, jr = cfg.base.link_radius, cfg.base.joint_radius
    f1, f2 = imp.joint_friction[2 * arm], imp.joint_friction[2 * arm + 1]
    root = 0.0 if arm == 0 else cfg.robot.w
    # Link 2's capsule stops one gripper length short of the tip (a capsule's cap
    # would reach r past its end); the gripper box's front face is the tip itself,
    # so the end-effector point can reach a gripping point on the object's face.
    return f"""
      <body name="link1{sfx}" pos="{_f(root, 0, 0)}">
        <joint name="{j1}" type="hinge" axis="0 0 1" frictionloss="{_f(f1)}"/>
        {_inertial((a.lc1, 0.0), a.m1, a.I1)}
        <geom name="link1{sfx}" type="capsule" fromto="{_f(0, 0, Z, a.l1, 0, Z)}" size="{_f(r)}"/>
        <body name="link2{sfx}" pos="{_f(a.l1, 0, 0)}">
          <joint name="{j2}" type="hinge" axis="0 0 1" frictionloss="{_f(f2)}"/>
          {_inertial((a.lc2, 0.0), a.m2, a.I2)}
          <geom name="elbow{arm + 1}" type="cylinder" pos="{_f(0, 0, Z)}"
                size="{_f(jr, HALF_HEIGHT)}"/>
          <geom name="link2{sfx}" type="capsule" fromto="{_f(0, 0, Z, a.l2 - 2 * r, 0, Z)}"
                size="{_f(r)}"/>
          <geom name="gripper{arm + 1}" type="box" pos="{_f(a.l2 - r, 0, Z)}"
                size="{_f(r, r, HALF_HEIGHT)}"/>
          <site name="ee{arm + 1}" pos="{_f(a.l2, 0, Z)}"/>
        </body>
      </body>"""


def _walls(cfg: TestbedConfig) -> str:
    hx, hy = cfg.table.size[0] / 2, cfg.table.size[1] / 2
    t = WALL_THICKNESS / 2
    out = []
    for name, pos, size in (
        ("edge_xp", (hx + t, 0.0), (t, hy + 2 * t)),
        ("edge_xm", (-hx - t, 0.0), (t, hy + 2 * t)),
        ("edge_yp", (0.0, hy + t), (hx, t)),
        ("edge_ym", (0.0, -hy - t), (hx, t)),
    ):
        out.append(f'<geom name="{name}" type="box" pos="{_f(pos[0], pos[1], Z)}" '
                   f'size="{_f(size[0], size[1], 2 * HALF_HEIGHT)}" contype="{WALL}" '
                   f'conaffinity="0"/>')
    return "\n    ".join(out)


def _marker_sites(cfg: TestbedConfig, body: str) -> str:
    return "".join(f'<site name="marker{m.id}" pos="{_f(m.position[0], m.position[1], m.height)}" '
                   f'size="{_f(m.size / 2)}"/>' for m in cfg.markers_on(body))


def _base_body(cfg: TestbedConfig, imp: Imperfections) -> str:
    """The base: planar joints, its mass at the (offset) centroid, the box and the joint
    housings, the valve and marker sites, and both arms."""
    r = cfg.robot
    b = cfg.base
    cx = r.centroid[0] + imp.centroid_offset[0]
    cy = r.centroid[1] + imp.centroid_offset[1]
    bx = (b.x_range[0] + b.x_range[1]) / 2, (b.x_range[1] - b.x_range[0]) / 2
    by = (b.y_range[0] + b.y_range[1]) / 2, (b.y_range[1] - b.y_range[0]) / 2
    valves = "".join(
        f'<site name="valve{i}" pos="{_f(v.position[0], v.position[1], Z)}"/>'
        for i, v in enumerate(cfg.thrusters.valve))
    return f"""<body name="base" pos="0 0 0">
      {_planar_joints("base", imp.drag_base)}
      {_inertial((cx, cy), r.m0, r.I0)}
      <geom name="base" type="box" pos="{_f(bx[0], by[0], Z)}"
            size="{_f(bx[1], by[1], HALF_HEIGHT)}"/>
      <geom name="housing_O" type="cylinder" pos="{_f(0, 0, Z)}"
            size="{_f(b.joint_radius, HALF_HEIGHT)}"/>
      <geom name="housing_Op" type="cylinder" pos="{_f(r.w, 0, Z)}"
            size="{_f(b.joint_radius, HALF_HEIGHT)}"/>
      <site name="origin" pos="{_f(0, 0, Z)}"/>
      <site name="centroid" pos="{_f(cx, cy, Z)}"/>
      {valves}
      {_marker_sites(cfg, "base")}
      {_arm(cfg, 0, imp)}
      {_arm(cfg, 1, imp)}
    </body>"""


def _object_body(cfg: TestbedConfig, imp: Imperfections) -> str:
    """The rod: planar joints, its mass, the box, the gripping-point and marker sites."""
    o = cfg.object
    grips = "".join(f'<site name="grip{i}" pos="{_f(p[0], p[1], Z)}"/>'
                    for i, p in enumerate(o.gripping_points))
    return f"""<body name="object" pos="0 0 0">
      {_planar_joints("object", imp.drag_object)}
      {_inertial((0.0, 0.0), o.mass, o.inertia)}
      <geom name="object" type="box" pos="{_f(0, 0, Z)}"
            size="{_f(o.length / 2, o.width / 2, HALF_HEIGHT)}"
            contype="{OBJECT}" conaffinity="{WALL}"/>
      {grips}
      {_marker_sites(cfg, "object")}
    </body>"""


def build_mjcf(cfg: TestbedConfig, imperfections: Imperfections | None = None,
               integrator: str = "RK4") -> str:
    """The MJCF text of the mock testbed for `cfg` (imperfections off by default).

    RK4 because the conservation tests need it. Measured over 10 s at 1 kHz
    from a free-floating state: semi-implicit Euler and implicitfast drift the
    linear momentum by 4e-5 to 4e-4 relative (first order: the mass matrix
    changes along a step), RK4 by 2e-15.
    """
    imp = imperfections or Imperfections.none()
    r = cfg.robot
    gx, gy = imp.gravity(G0)
    # The valves' summed thrust acts as one body-frame force at O (a site
    # transmission turns it with the base inside every RK4 stage) plus its moment
    # about O, which the plant puts on θ0's dof in qfrc_applied with the joint
    # torques: the same rigid-body wrench as eight forces at the valve sites,
    # at a quarter of the transmission cost (mj_step 9.0 vs 11.1 µs measured).
    thrusters = ('<general name="thrust_fx" site="origin" gear="1 0 0 0 0 0"/>'
                 '<general name="thrust_fy" site="origin" gear="0 1 0 0 0 0"/>')
    return f"""<mujoco model="testbed_mock_{r.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(1.0 / cfg.rates.physics)}" integrator="{integrator}"
          gravity="{_f(gx, gy, 0.0)}"/>
  <default>
    <geom contype="{ROBOT}" conaffinity="{ROBOT_AFFINITY}" condim="3" friction="0.5 0.005 0.0001"/>
    <joint armature="0" damping="0" frictionloss="0"/>
    <site type="sphere" size="0.005"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="{_f(cfg.table.size[0] / 2, cfg.table.size[1] / 2, 0.01)}"
          contype="0" conaffinity="0"/>
    {_walls(cfg)}
    {_marker_sites(cfg, "table")}
    {_base_body(cfg, imp)}
    {_object_body(cfg, imp)}
  </worldbody>
  <equality>
    <weld name="{WELDS[0]}" body1="{EE_BODIES[0]}" body2="object" active="false"/>
    <weld name="{WELDS[1]}" body1="{EE_BODIES[1]}" body2="object" active="false"/>
  </equality>
  <actuator>
    {thrusters}
  </actuator>
</mujoco>
"""


@dataclass(frozen=True)
class ModelIndex:
    """Ids into a compiled mock model, looked up once by name."""

    body: dict[str, int]
    geom: dict[str, int]
    site: dict[str, int]
    weld: tuple[int, int]

    @classmethod
    def of(cls, m: mujoco.MjModel) -> ModelIndex:
        def names(kind: mujoco.mjtObj, n: int) -> dict[str, int]:
            return {mujoco.mj_id2name(m, kind, i): i for i in range(n)
                    if mujoco.mj_id2name(m, kind, i)}

        return cls(
            body=names(mujoco.mjtObj.mjOBJ_BODY, m.nbody),
            geom=names(mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
            site=names(mujoco.mjtObj.mjOBJ_SITE, m.nsite),
            weld=tuple(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, w) for w in WELDS),
        )


def build_model(cfg: TestbedConfig, imperfections: Imperfections | None = None,
                integrator: str = "RK4") -> mujoco.MjModel:
    """Compile `build_mjcf` (raises ValueError naming MuJoCo's complaint)."""
    xml = build_mjcf(cfg, imperfections, integrator)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:  # pragma: no cover - a config that validates compiles
        raise ValueError(f"mock MJCF does not compile: {e}") from None


def set_state(m: mujoco.MjModel, d: mujoco.MjData, q: np.ndarray, qd: np.ndarray,
              object_pose: np.ndarray | None = None,
              object_vel: np.ndarray | None = None) -> None:
    """Write q, q̇ of docs/architecture.md §3 (and the object's planar pose/velocity) into MuJoCo's state."""
    d.qpos[Q_TO_QPOS] = q
    d.qvel[Q_TO_QPOS] = qd
    if object_pose is not None:
        d.qpos[OBJECT_QPOS] = object_pose
    if object_vel is not None:
        d.qvel[OBJECT_QPOS] = object_vel


def robot_q(d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(q, q̇) of docs/architecture.md §3 from MuJoCo's state."""
    return d.qpos[Q_TO_QPOS].copy(), d.qvel[Q_TO_QPOS].copy()


def planar_pose(d: mujoco.MjData, body: int) -> np.ndarray:
    """(x, y, θ) of a body frame in the table frame."""
    xm = d.xmat[body]
    return np.array([d.xpos[body, 0], d.xpos[body, 1], math.atan2(xm[3], xm[0])])
