"""The table's keep-out margin, watched on the mock plant: entries of the base, the object
or an arm into it, each counted once per entry."""

from __future__ import annotations

import math

import mujoco

from testbed.config import TestbedConfig

from . import mjcf

TABLE_CHECK_PERIOD = 0.02  # s


class TableWatch:
    """`check(t)` every TABLE_CHECK_PERIOD (`due`); `violations` entries so far."""

    def __init__(self, cfg: TestbedConfig, model: mujoco.MjModel, data: mujoco.MjData,
                 index: mjcf.ModelIndex):
        self.model, self.data = model, data
        b, o = cfg.base, cfg.object
        self._base_corners = [(x, y) for x in b.x_range for y in b.y_range]
        hl, hw = o.length / 2, o.width / 2
        self._obj_corners = [(x, y) for x in (-hl, hl) for y in (-hw, hw)]
        sx, sy = cfg.table.size
        self._keep = (sx / 2 - cfg.table.keep_out, sy / 2 - cfg.table.keep_out)
        self._link_radius = b.link_radius
        self._ee_site = [index.site["ee1"], index.site["ee2"]]
        self._ee_body = [index.body[n] for n in mjcf.EE_BODIES]
        self.reset()

    def reset(self) -> None:
        self._outside: dict[str, bool] = {}
        self.violations = 0
        self._next = 0.0

    def due(self, t: float) -> bool:
        return t >= self._next - 1e-12

    def check(self, t: float) -> None:
        """Count entries into the keep-out margin, once per entry, per member."""
        d = self.data
        self._next = t + TABLE_CHECK_PERIOD
        kx, ky = self._keep
        qp = d.qpos
        mujoco.mj_kinematics(self.model, d)
        r = self._link_radius
        members = (
            ("base", _rect_out(self._base_corners, qp[0], qp[1], qp[2], kx, ky)),
            ("object", _rect_out(self._obj_corners, *qp[mjcf.OBJECT_QPOS], kx, ky)),
        )
        arms = []
        for a in (0, 1):
            e, s = d.xpos[self._ee_body[a]], d.site_xpos[self._ee_site[a]]
            arms.append(max(abs(e[0]), abs(s[0])) + r > kx or max(abs(e[1]), abs(s[1])) + r > ky)
        for name, out in (*members, ("arm1", arms[0]), ("arm2", arms[1])):
            if out and not self._outside.get(name, False):
                self.violations += 1
            self._outside[name] = out


def _rect_out(corners: list[tuple[float, float]], x: float, y: float, th: float,
              kx: float, ky: float) -> bool:
    """True if any corner of a rectangle at pose (x, y, θ) lies outside |x| ≤ kx, |y| ≤ ky."""
    c, s = math.cos(th), math.sin(th)
    return any(abs(x + c * px - s * py) > kx or abs(y + s * px + c * py) > ky
               for px, py in corners)
