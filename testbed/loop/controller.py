"""The controller cores of one mission, built from the config: the supervisor, the
computed-torque law, the thruster allocation and the valve modulation (plain objects,
stepped by the loop)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.allocation import ThrusterAllocator
from testbed.control.laws import ComputedTorqueLaw, Gains
from testbed.control.modulation import SigmaDeltaModulator
from testbed.control.supervisor import Supervisor
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry


@dataclass
class Controller:
    """The controller cores of one mission (plain objects, stepped by the loop)."""

    supervisor: Supervisor
    law: ComputedTorqueLaw
    allocator: ThrusterAllocator
    modulator: SigmaDeltaModulator


def build_controller(cfg: TestbedConfig, params: RobotParams, target: np.ndarray,
                     geom: RobotGeometry | None = None) -> Controller:
    """The controller cores for one mission to `target` (x, y, θ of the rod), from the config."""
    c = cfg.control
    law = ComputedTorqueLaw(params, Gains.from_bandwidths(c.translation_bandwidth, c.rotation_bandwidth,
                                                          c.joint_bandwidth, c.damping))
    return Controller(Supervisor(cfg, params, np.asarray(target, float), geom or RobotGeometry(cfg)), law,
                      ThrusterAllocator(cfg, centroid=(params.x_co, params.y_co)), SigmaDeltaModulator(cfg))


__all__ = ["Controller", "build_controller"]
