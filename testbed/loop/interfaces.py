"""What the loop needs of its parts: the backend (`LoopIO`), the state source, the observers,
and the devices' safety inputs as one record (`DeviceInputs`).

The backends of `testbed.backends.BACKENDS` meet `LoopIO`; a wrapper around a backend (the
run tap, the mock's pacing) derives from `IOWrapper`, which forwards every method of the
interface by name, so what a wrapper changes is what it defines and nothing is reached
through a catch-all attribute lookup.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from testbed.control.supervisor import Supervisor, SupervisorStatus
from testbed.messages import GripperCommand, GripperState, JointCommand, RobotState, ValveCommand


@dataclass(frozen=True)
class DeviceInputs:
    """The safety stage's view of the devices at one tick (times on the run's clock, s):
    the latest joint and gyro samples and their validity, the drives' faults and lost
    heartbeats, the bus, the e-stop chain and the valve board."""

    t_joints: float | None = None
    joints_valid: bool = True  # every joint in the sample valid (drive enabled, fresh TPDOs)
    t_gyro: float | None = None
    gyro_valid: bool = True  # the IMU flags nothing
    drive_faults: dict[str, str] = field(default_factory=dict)  # joint -> str(DriveFault)
    heartbeat_lost: tuple[str, ...] = ()
    bus_off: bool = False
    error_passive: bool = False
    estop_hardware: bool = False
    estop_hardware_stale: bool = False
    valves_stuck: tuple[str, ...] = ()


class LoopIO(Protocol):
    """What the loop needs of the testbed; the backends of `testbed.backends.BACKENDS` meet it."""

    name: str

    def start(self, t: float) -> None: ...
    def ready(self, t: float) -> bool: ...
    def now(self) -> float: ...
    def advance(self, t_next: float) -> None: ...
    def grippers(self, t: float) -> GripperState: ...
    def send_joint(self, cmd: JointCommand) -> None: ...
    def send_valves(self, cmd: ValveCommand) -> None: ...
    def send_grippers(self, cmd: GripperCommand) -> None: ...
    def quick_stop(self) -> None: ...
    def safety_inputs(self, t: float) -> DeviceInputs: ...
    def health(self) -> dict: ...  # extra checks for the health topic (the bus, the drives)
    @property
    def has_drives(self) -> bool: ...  # drives that a fault reset can reach
    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]: ...
    def new_reset_outcomes(self) -> list: ...  # the drives' reset outcomes since the last call
    def close(self) -> None: ...


class IOWrapper:
    """A backend with something in its path: every `LoopIO` method forwarded by name, plus the
    sensor side the state sources read (`measurements`, `vision_results`)."""

    def __init__(self, io):
        self._io = io

    @property
    def inner(self):
        """The wrapped backend (its own extras: the mock's plant, the hardware's late ticks)."""
        return self._io

    @property
    def name(self) -> str:
        return self._io.name

    @property
    def has_drives(self) -> bool:
        return self._io.has_drives

    def start(self, t: float) -> None:
        self._io.start(t)

    def ready(self, t: float) -> bool:
        return self._io.ready(t)

    def now(self) -> float:
        return self._io.now()

    def advance(self, t_next: float) -> None:
        self._io.advance(t_next)

    def grippers(self, t: float) -> GripperState:
        return self._io.grippers(t)

    def send_joint(self, cmd: JointCommand) -> None:
        self._io.send_joint(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self._io.send_valves(cmd)

    def send_grippers(self, cmd: GripperCommand) -> None:
        self._io.send_grippers(cmd)

    def quick_stop(self) -> None:
        self._io.quick_stop()

    def safety_inputs(self, t: float) -> DeviceInputs:
        return self._io.safety_inputs(t)

    def health(self) -> dict:
        return self._io.health()

    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]:
        return self._io.reset_fault(t, joint)

    def new_reset_outcomes(self) -> list:
        return self._io.new_reset_outcomes()

    def measurements(self, t: float):
        return self._io.measurements(t)

    def vision_results(self, t: float) -> list:
        return self._io.vision_results(t)

    def close(self) -> None:
        self._io.close()


class StateSource(Protocol):
    """The controller's state: the EKF on sensors (fusion.SensorFusion), or the mock's truth."""

    def sense(self, t: float) -> RobotState: ...
    @property
    def ready(self) -> bool: ...
    @property
    def trusted(self) -> bool: ...
    def t_vision(self) -> float | None: ...
    def on_valves(self, cmd: ValveCommand) -> None: ...
    def on_joint_torques(self, t: float, tau: np.ndarray) -> None: ...
    def on_grasp(self, t: float, grasped: bool) -> None: ...


class MeasuredState:
    """Base of a state source whose state is given, not predicted (the mock's truth, or the
    states a run recorded): the commands that feed an estimator's prediction change nothing."""

    def on_valves(self, cmd: ValveCommand) -> None:
        pass

    def on_joint_torques(self, t: float, tau: np.ndarray) -> None:
        pass

    def on_grasp(self, t: float, grasped: bool) -> None:
        pass


class Observer(Protocol):
    """Takes a copy of each supervisor tick (scoring, telemetry, recording), and of the tick a
    stop of the base began (`on_stop`, optional: a trip or the mission's end)."""

    def on_supervisor(self, t: float, state: RobotState, status: SupervisorStatus, sup: Supervisor) -> None: ...


__all__ = ["DeviceInputs", "IOWrapper", "LoopIO", "MeasuredState", "Observer", "StateSource"]
