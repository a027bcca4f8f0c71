"""Contacts of the mock plant: a probe that says how long nothing can touch, and contact events.

A probe runs MuJoCo's collision detection at the current state with every geom's margin
at mjcf.PROBE_MARGIN (margins are 0 otherwise) and finds the smallest gap g between any
two geoms that may collide. Bounds V and A on the speed and acceleration of every geom
point follow from q̇ and q̈ (link lengths times absolute rates), so no pair can touch
while (2V + V_ACC) t + A t² < g - NEAR: for that long (at most CLEAR_MAX; a joint torque
step or a grasp change ends it) the plant skips the collision pipeline, which changes no
number because no contact would have acted (tests/unit/test_mocksim.py checks
bit-identity with plain mj_step through a collision). When g < NEAR the plant steps one
step at a time with collision on and every contact that touches is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import Event

from . import mjcf

NEAR = 0.005  # m: a gap below this steps with collision on
CLEAR_MAX = 0.02  # s, longest stretch without a probe
V_ACC = 0.5  # m/s: speed allowance for what the last step's q̈ does not show (25 m/s² over
#              CLEAR_MAX: a torque change below TORQUE_STEP moves a tip < 20 m/s²)
TORQUE_STEP = 1.0  # N m: a joint torque change beyond this forces a new probe
KINDS = ("robot_object", "arm_arm", "arm_base", "table_edge", "gripper")


@dataclass(frozen=True)
class ContactEvent:
    """Two bodies touching, from first touch `t` to `t_end` (None while touching)."""

    t: float
    bodies: tuple[str, str]
    geoms: tuple[str, str]
    depth: float  # m, deepest penetration so far
    kind: str  # one of KINDS
    allowed: bool = False  # a gripper at its own gripping point
    t_end: float | None = None

    @property
    def collision(self) -> bool:
        return not self.allowed

    def as_event(self) -> Event:
        return Event(t=self.t, kind="contact", reason=self.kind,
                     detail={"bodies": list(self.bodies), "geoms": list(self.geoms),
                             "depth_m": self.depth, "allowed": self.allowed, "t_end": self.t_end})


class ContactWatch:
    """Contact events from MuJoCo's contact list, and `clear_until`: the time before which no
    pair can touch (the plant steps without collision until then)."""

    def __init__(self, cfg: TestbedConfig, model: mujoco.MjModel, data: mujoco.MjData,
                 index: mjcf.ModelIndex):
        self.model, self.data = model, data
        self._no_midphase = int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        self._gripper_geom = [index.geom[g] for g in mjcf.GRIPPER_GEOMS]
        self._grip_site = [index.site["grip0"], index.site["grip1"]]
        # A gripper touching the object this close to its own gripping point is the grasp.
        self._grip_zone = 2.0 * cfg.base.link_radius + cfg.grippers.capture_tolerance
        self._classify_geoms(index)
        # Radii for motion_bounds: base geometry about O; links (elbow, tip + radius);
        # arm roots about O; object half-diagonal.
        b, o = cfg.base, cfg.object
        corners = [math.hypot(x, y) for x in b.x_range for y in b.y_range]
        r_link = b.link_radius
        a1, a2 = cfg.robot.arm1, cfg.robot.arm2
        self._reach = (max(*corners, cfg.robot.w + b.joint_radius),
                       (a1.l1 + b.joint_radius, a1.l2 + r_link * math.sqrt(2)),
                       (a2.l1 + b.joint_radius, a2.l2 + r_link * math.sqrt(2)),
                       0.0, cfg.robot.w, math.hypot(o.length, o.width) / 2)
        self.reset([])

    def _classify_geoms(self, index: mjcf.ModelIndex) -> None:
        m = self.model
        owner = {}
        for g in index.geom.values():
            body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
            if body == "world":
                owner[g] = "edge"
            elif body in ("link1", "link2"):
                owner[g] = "arm1"
            elif body in ("link1p", "link2p"):
                owner[g] = "arm2"
            else:
                owner[g] = body  # base, object
        self._owner = owner
        self._geom_name = {g: n for n, g in index.geom.items()}
        self._body_name = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
                           for g in range(m.ngeom)]

    def reset(self, events: list) -> None:
        """No contact so far; new events go into `events` (the plant's one event list)."""
        self._events = events
        self._active: dict[tuple[int, int], int] = {}  # (g1, g2) -> index into events
        self.collisions = 0
        self.clear_until = 0.0
        self._tau_probe = np.zeros(4)

    def invalidate(self) -> None:
        """The last probe's bound no longer holds (a push, a grasp change): probe again."""
        self.clear_until = 0.0

    def torques_changed(self, tau: np.ndarray) -> None:
        if np.abs(tau - self._tau_probe).max() > TORQUE_STEP:
            self.clear_until = 0.0  # last q̈ no longer bounds the motion: probe again

    def probe(self, t: float, dt: float) -> bool:
        """Collision detection at the current state with every geom's margin at PROBE_MARGIN.

        Records what touches; True if some gap is below NEAR, else sets how long no pair
        can touch (`clear_until`).
        """
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        # The midphase culls with bounding boxes compiled for margin 0: off for the probe.
        m.opt.disableflags |= self._no_midphase
        m.geom_margin[:] = mjcf.PROBE_MARGIN
        mujoco.mj_collision(m, d)
        m.geom_margin[:] = 0.0
        m.opt.disableflags &= ~self._no_midphase
        self.record(t)
        gap = float(d.contact.dist.min()) if d.ncon else 2.0 * mjcf.PROBE_MARGIN
        self._tau_probe = d.qfrc_applied[mjcf.DOF_JOINTS].copy()
        # Two points close at most at 2V + V_ACC + 2A t: no touch while
        # (2V + V_ACC) t + A t² < gap - NEAR.
        speed, acc = self.motion_bounds()
        b, room = 2.0 * speed + V_ACC, gap - NEAR
        clear = (2.0 * room / (b + math.sqrt(b * b + 4.0 * acc * room)) if room > 0 else 0.0)
        clear = min(CLEAR_MAX, clear)
        if clear < dt:
            return True
        self.clear_until = t + clear
        return False

    def motion_bounds(self) -> tuple[float, float]:
        """Upper bounds on the speed and the acceleration of any point of any geom.

        From q̇ and the last step's q̈: a point at distance r along a chain moves at
        most Σ |ω| r and accelerates at most Σ (|α| + ω²) r, plus its root's.
        """
        v, a = self.data.qvel, self.data.qacc
        vo, ao = math.hypot(v[0], v[1]), math.hypot(a[0], a[1])
        w0, e0 = abs(v[2]), abs(a[2]) + v[2] * v[2]
        r = self._reach
        speed, acc = vo + w0 * r[0], ao + e0 * r[0]
        for arm, (i1, i2) in enumerate(((3, 4), (5, 6))):
            w1, w2 = v[2] + v[i1], v[2] + v[i1] + v[i2]
            e1, e2 = abs(a[2] + a[i1]) + w1 * w1, abs(a[2] + a[i1] + a[i2]) + w2 * w2
            l1, l2 = r[1 + arm]
            root = r[3 + arm]
            speed = max(speed, vo + w0 * root + abs(w1) * l1 + abs(w2) * l2)
            acc = max(acc, ao + e0 * root + e1 * l1 + e2 * l2)
        speed = max(speed, math.hypot(v[7], v[8]) + abs(v[9]) * r[5])
        acc = max(acc, math.hypot(a[7], a[8]) + (abs(a[9]) + v[9] * v[9]) * r[5])
        return speed, acc

    def record(self, t: float) -> bool:
        """Open and close contact events from MuJoCo's contact list; True if anything is near."""
        d = self.data
        ncon = d.ncon
        active = self._active
        if ncon == 0 and not active:
            return False
        touching = self._touching() if ncon else {}
        events = self._events
        for key in [k for k in active if k not in touching]:
            i = active.pop(key)
            events[i] = replace(events[i], t_end=t)
        for key, (depth, ci) in touching.items():
            if key in active:
                i = active[key]
                ev = events[i]
                if depth > ev.depth:
                    events[i] = replace(ev, depth=depth)
                continue
            kind, allowed = self._kind(key, d.contact.pos[ci])
            g1, g2 = key
            ev = ContactEvent(t=t, bodies=(self._body_name[g1], self._body_name[g2]),
                              geoms=(self._geom_name[g1], self._geom_name[g2]),
                              depth=depth, kind=kind, allowed=allowed)
            active[key] = len(events)
            events.append(ev)
            if not allowed:
                self.collisions += 1
        return ncon > 0

    def _touching(self) -> dict[tuple[int, int], tuple[float, int]]:
        """The penetrating geom pairs of the contact list: deepest depth and its contact."""
        con = self.data.contact
        dist = con.dist
        touching: dict[tuple[int, int], tuple[float, int]] = {}
        hits = np.flatnonzero(dist < 0.0)
        if hits.size:
            geoms = con.geom
            for i in hits:
                g1, g2 = int(geoms[i, 0]), int(geoms[i, 1])
                key = (g1, g2) if g1 < g2 else (g2, g1)
                depth = -float(dist[i])
                if key not in touching or depth > touching[key][0]:
                    touching[key] = (depth, int(i))
        return touching

    def _kind(self, key: tuple[int, int], pos: np.ndarray) -> tuple[str, bool]:
        a, b = (self._owner[g] for g in key)
        owners = {a, b}
        if "edge" in owners:
            return "table_edge", False
        if "object" in owners:
            g = key[0] if self._owner[key[0]] != "object" else key[1]
            if g in self._gripper_geom:
                arm = self._gripper_geom.index(g)
                mujoco.mj_kinematics(self.model, self.data)
                gp = self.data.site_xpos[self._grip_site[arm], :2]
                if math.dist(gp, pos[:2]) <= self._grip_zone:
                    return "gripper", True
            return "robot_object", False
        if owners == {"arm1", "arm2"}:
            return "arm_arm", False
        return "arm_base", False
