"""The mock plant's grippers: closing takes cfg.grippers.close_time; a gripper that closes
within the capture tolerance of its gripping point welds the rod to its link 2."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import Event
from testbed.model.frames import wrap

from . import mjcf

WELD_SOLREF = (0.004, 1.0)  # s, 1: a stiff grasp (time constant 4 physics steps)


@dataclass(frozen=True)
class GraspEvent:
    """A gripper finished closing: attached, or not with the errors that prevented it."""

    t: float
    arm: int
    success: bool
    reason: str  # "attached" or "outside tolerance"
    position_error: float  # m, end-effector to its gripping point
    angle_error: float  # rad, link 2 direction to the approach direction

    def as_event(self) -> Event:
        return Event(t=self.t, kind="grasp", reason=self.reason,
                     detail={"arm": self.arm, "success": self.success,
                             "position_error_m": self.position_error,
                             "angle_error_rad": self.angle_error})


@dataclass
class Gripper:
    closing_done: float | None = None  # time the jaws finish closing
    closed: bool = False
    holding: bool = False


class Grippers:
    """Both grippers and the welds that carry a grasp. `on_change` is called when which
    pairs may collide changes (a weld made or released)."""

    def __init__(self, cfg: TestbedConfig, model: mujoco.MjModel, data: mujoco.MjData,
                 index: mjcf.ModelIndex, on_change: Callable[[], None]):
        self.model, self.data, self._welds = model, data, index.weld
        for w in index.weld:
            model.eq_solref[w] = WELD_SOLREF
        self._on_change = on_change
        self._close_time = cfg.grippers.close_time
        self._obj_id = index.body["object"]
        self._ee_site = [index.site["ee1"], index.site["ee2"]]
        self._grip_site = [index.site["grip0"], index.site["grip1"]]
        self._ee_body = [index.body[b] for b in mjcf.EE_BODIES]
        self._link2_geoms = [[g for g in range(model.ngeom) if model.geom_bodyid[g] == self._ee_body[a]]
                             for a in (0, 1)]
        o = cfg.object
        self._approach_angle = math.atan2(o.approach[1], o.approach[0])
        self._tol = cfg.grippers.capture_tolerance
        self._tol_angle = math.radians(cfg.grippers.capture_tolerance_angle_deg)
        self.reset([])

    def reset(self, events: list) -> None:
        """Both open, nothing held; grasp events go into `events` (the plant's one event list)."""
        self._events = events
        self.g = [Gripper(), Gripper()]
        for a in (0, 1):
            self.set_holding(a, False)

    @property
    def holding_any(self) -> bool:
        return any(g.holding for g in self.g)

    def command(self, arm: int, close: bool, t: float) -> None:
        """Start closing at t, or open at once (releases)."""
        g = self.g[arm]
        if close:
            if not g.closed and g.closing_done is None:
                g.closing_done = t + self._close_time
        else:
            g.closing_done = None
            g.closed = False
            if g.holding:
                self.set_holding(arm, False)

    def steps_to_event(self, t: float, dt: float, k: int) -> int:
        """`k` physics steps, fewer if a gripper finishes closing sooner (at least one)."""
        for g in self.g:
            if g.closing_done is not None:
                k = min(k, max(1, math.ceil((g.closing_done - t) / dt - 1e-9)))
        return k

    def finish_closing(self, t: float) -> None:
        for arm, g in enumerate(self.g):
            if g.closing_done is not None and t >= g.closing_done - 1e-9:
                g.closing_done = None
                g.closed = True
                self._try_attach(arm, t)

    def _grasp_errors(self, arm: int) -> tuple[float, float]:
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        ee = d.site_xpos[self._ee_site[arm], :2]
        gp = d.site_xpos[self._grip_site[arm], :2]
        link = d.xmat[self._ee_body[arm]]
        link_angle = math.atan2(link[3], link[0])
        obj_angle = float(d.qpos[mjcf.OBJECT_QPOS[2]])
        return (math.dist(ee, gp),
                abs(wrap(link_angle - (obj_angle + self._approach_angle))))

    def _try_attach(self, arm: int, t: float) -> None:
        pos_err, ang_err = self._grasp_errors(arm)
        ok = pos_err <= self._tol and ang_err <= self._tol_angle
        self._events.append(GraspEvent(t=t, arm=arm, success=ok,
                                       reason="attached" if ok else "outside tolerance",
                                       position_error=pos_err, angle_error=ang_err))
        if ok:
            self.set_holding(arm, True)

    def set_holding(self, arm: int, hold: bool) -> None:
        """Weld (or release) the object to link 2 of `arm` at their current relative pose."""
        m, d = self.model, self.data
        w = self._welds[arm]
        if hold:
            mujoco.mj_kinematics(m, d)
            b1, b2 = self._ee_body[arm], self._obj_id
            # MuJoCo's weld: body1 point R1·relpos + p1 = body2 anchor (here its origin),
            # and q1·relquat = q2 (engine_core_constraint.c).
            relpos = d.xmat[b1].reshape(3, 3).T @ (d.xpos[b2] - d.xpos[b1])
            q1inv = np.zeros(4)
            mujoco.mju_negQuat(q1inv, d.xquat[b1])
            relquat = np.zeros(4)
            mujoco.mju_mulQuat(relquat, q1inv, d.xquat[b2])
            m.eq_data[w, 0:3] = 0.0
            m.eq_data[w, 3:6] = relpos
            m.eq_data[w, 6:10] = relquat
            m.eq_data[w, 10] = 1.0
        d.eq_active[w] = 1 if hold else 0
        self._on_change()  # which pairs may collide changed
        # The weld carries the grasp: that link 2 no longer collides with the object.
        aff = mjcf.HOLDING_AFFINITY if hold else mjcf.ROBOT_AFFINITY
        for g in self._link2_geoms[arm]:
            m.geom_conaffinity[g] = aff
        self.g[arm].holding = hold
