"""Robot parameters in the names of the paper and docs/architecture.md §6."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from testbed.config import TestbedConfig, default_config


@dataclass(frozen=True)
class RobotParams:
    """Rigid-body parameters of the base and both two-link arms (SI units).

    Arm 1 is rooted at O, arm 2 at O' = O + w e_x; suffix `p` is the paper's
    prime (arm 2). (x_co, y_co) is the base centroid in C_B.
    """

    m0: float
    I0: float
    x_co: float
    y_co: float
    w: float
    l1: float
    l2: float
    lc1: float
    lc2: float
    m1: float
    m2: float
    I1: float
    I2: float
    l1p: float
    l2p: float
    lc1p: float
    lc2p: float
    m1p: float
    m2p: float
    I1p: float
    I2p: float

    @classmethod
    def from_config(cls, cfg: TestbedConfig) -> RobotParams:
        r, a, b = cfg.robot, cfg.robot.arm1, cfg.robot.arm2
        return cls(
            m0=r.m0, I0=r.I0, x_co=r.centroid[0], y_co=r.centroid[1], w=r.w,
            l1=a.l1, l2=a.l2, lc1=a.lc1, lc2=a.lc2, m1=a.m1, m2=a.m2, I1=a.I1, I2=a.I2,
            l1p=b.l1, l2p=b.l2, lc1p=b.lc1, lc2p=b.lc2, m1p=b.m1, m2p=b.m2, I1p=b.I1, I2p=b.I2,
        )

    @classmethod
    def default(cls) -> RobotParams:
        """The default testbed of docs/architecture.md §4 (from the embedded config)."""
        return cls.from_config(default_config())

    @property
    def total_mass(self) -> float:
        return self.m0 + self.m1 + self.m2 + self.m1p + self.m2p

    def scaled(self, mass: float = 1.0, inertia: float = 1.0) -> RobotParams:
        """Masses and inertias scaled (model-error studies); lengths unchanged."""
        d = asdict(self)
        for k in ("m0", "m1", "m2", "m1p", "m2p"):
            d[k] *= mass
        for k in ("I0", "I1", "I2", "I1p", "I2p"):
            d[k] *= inertia
        return replace(self, **d)
