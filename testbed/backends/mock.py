"""The mock testbed behind the loop's interface: by function calls, or on the wire.

`TruthIO` reads the plant's ground truth and commands it directly (controller
development). `BusIO` runs every joint, gyro, valve and gripper exchange through CAN
frames on the mock's in-process channel (`testbed.mocksim.can_channel.LockstepBus`, a
python-can bus): the real drivers (`testbed.loop.can_io.CanLoopIO`
over `testbed.drivers.canio.CanNodes`) against the mock's devices
(`testbed.mocksim.can_devices`), in lockstep on the virtual clock; with a camera, its
frames are rendered from truth and processed between ticks. `BusIO.state()` (the
truth-estimator mode on the bus) takes the base and object poses from truth, the joints
from the drives' TPDOs and the base rate from the IMU frame; the full stack estimates
them instead (`testbed.loop.fusion`).

Both offer the same small interface, so the loop in `testbed.mission.sim` is one.
"""
from __future__ import annotations

import itertools
import os
from pathlib import Path

import can
import cv2
import numpy as np

from testbed.canproto.od import Mode
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers import bringup
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanMeasurements, CanNodes
from testbed.drivers.cia402 import DriveStartError
from testbed.drivers.drive_setup import INCREMENTAL
from testbed.estimation.vision import VisionPipeline
from testbed.loop.can_io import CanLoopIO
from testbed.loop.interfaces import DeviceInputs, MeasuredState
from testbed.messages import (
    GripperCommand,
    GripperState,
    JointCommand,
    JointMode,
    RobotState,
    ValveCommand,
)
from testbed.mocksim.camera import MockCamera
from testbed.mocksim.can_channel import LockstepBus
from testbed.mocksim.can_devices import MockCanNetwork
from testbed.mocksim.cia402_device import effective_joint_inertia, position_gains
from testbed.mocksim.plant import MockPlant
from testbed.model.camera_geometry import Frame

_channels = itertools.count()


def truth_state(truth) -> RobotState:
    return RobotState(t=truth.t, q=truth.q, qd=truth.qd, object_pose=truth.object_pose,
                      object_vel=truth.object_vel, grasped=all(truth.grasped), source="truth")


class TruthIO:
    """Direct calls on the plant; the state is its truth."""

    name = "truth"

    def __init__(self, cfg: TestbedConfig, plant: MockPlant):
        self.cfg = cfg
        self.plant = plant
        self._max_tau = np.array([cfg.drive_for(j).max_torque for j in ("theta1", "theta2", "theta1p", "theta2p")])
        self._hold: np.ndarray | None = None
        # HOLD as a drive holds: its position loop, tuned on the inertia it sees, at the tick rate
        # (the mock's CiA 402 drives use the same gains)
        gains = np.array([position_gains(J) for J in effective_joint_inertia(cfg)])
        self._kp, self._kd = gains[:, 0], gains[:, 1]

    def start(self, t: float) -> None:
        pass

    def ready(self, t: float) -> bool:
        return True

    def now(self) -> float:
        return self.plant.t

    def advance(self, t_next: float) -> None:
        """The plant steps to the next tick (lockstep on the virtual clock)."""
        self.plant.step(t_next - self.plant.t)

    def state(self, t: float) -> RobotState:
        return truth_state(self.plant.truth())

    def joints(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.plant.joint_state()

    def grippers(self, t: float) -> GripperState:
        closed, holding = self.plant.gripper_state()
        return GripperState(t, closed, holding)

    def send_joint(self, cmd: JointCommand) -> None:
        if cmd.mode is JointMode.HOLD:  # no drive here to hold: its position loop on the truth
            pos, vel = self.plant.joint_state()
            ref = pos if cmd.position is None else np.asarray(cmd.position, float)
            self._hold = ref if self._hold is None else self._hold
            tau = self._kp * (self._hold - pos) - self._kd * vel
        else:
            self._hold = None
            tau = np.asarray(cmd.torque, float)
        self.plant.set_joint_torques(np.clip(tau, -self._max_tau, self._max_tau))

    def send_valves(self, cmd: ValveCommand) -> None:
        self.plant.set_valve_command(cmd.t, np.asarray(cmd.on_times, float))

    def send_grippers(self, cmd: GripperCommand) -> None:
        for arm in (0, 1):
            self.plant.set_gripper(arm, cmd.close[arm])

    def quick_stop(self) -> None:
        pass

    def safety_inputs(self, t: float) -> DeviceInputs:
        """Direct calls: every sensor is fresh and no device can fail."""
        return DeviceInputs(t_joints=t, t_gyro=t)

    has_drives = False  # no drives here: nothing for a fault reset to reach

    def health(self) -> dict:
        return {}

    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]:
        return ()

    def new_reset_outcomes(self) -> list:
        return []

    def t_vision(self) -> float | None:
        return self.plant.t

    def measured_state(self) -> TruthSource:
        """The state source of the truth mode: this io's `state(t)`."""
        return TruthSource(self)

    def bus_report(self) -> None:
        return None  # no bus

    def close(self) -> None:
        pass


class BusIO(CanLoopIO):
    """The real drivers against the mock's CAN devices, in lockstep."""

    name = "bus"

    def __init__(self, cfg: TestbedConfig, plant: MockPlant, seed: int = 0, can_log: str | Path | None = None,
                 camera: bool = False, pipeline=None):
        self.plant = plant
        # The overhead camera: frames rendered from truth at the frame times and
        # delivered after their latency (docs/architecture.md §5, determinism).
        self.camera = MockCamera(cfg, seed) if camera else None
        if camera:
            # One thread for OpenCV too: the run is one thread in lockstep, and on the frames'
            # small boxes OpenCV's pool costs more CPU than it saves (a 10 s default mission:
            # 8.2 s of CPU with the pool, 7.3 s without, 7 % longer on an idle machine), and
            # takes the core another run or test process needs. The same pixels either way.
            cv2.setNumThreads(1)
        # the frames' processing: here, or a vision node in another process (remote_vision)
        self.pipeline = (pipeline or VisionPipeline(cfg)) if camera else None
        self._results: list = []
        self._frame_period = 1.0 / cfg.camera.fps
        self._next_frame = 0.0
        self._frames: list[Frame] = []
        channel = f"testbed-sim-{os.getpid()}-{next(_channels)}"

        def factory() -> can.BusABC:
            return LockstepBus(channel)

        self.mock = MockCanNetwork(cfg, factory, plant, seed)
        self.clock = VirtualClock()
        self._closing = False
        super().__init__(cfg, CanNodes(cfg, CanBus(factory, cfg.can.bitrate, self.clock, log_path=can_log)))

    def start(self, t: float) -> None:
        self.clock.t = t
        incremental = [d.joint for d in self.cfg.drives if d.homing.mode in INCREMENTAL]
        if incremental:
            self._home(incremental)
        self.nodes.start(self.plant.t, mode=Mode.CST, peer=self.mock.service)

    def _home(self, joints: list[str]) -> None:
        """The mock's incremental encoders start unhomed: as a lab runs `testbed home` before a
        mission, each is zeroed on its current position (a manual zero at the angle the joint
        stands at, the scenario's start joints) through the master's homing, on the wire."""
        q, _ = self.plant.joint_state()
        offsets = {j: float(q[JOINT_NAMES.index(j)]) for j in joints}
        self.nodes.start(self.plant.t, mode=Mode.CST, peer=self.mock.service, require_homed=False,
                         homing_offsets=offsets)
        if not bringup.wait_enabled(self):
            raise DriveStartError("homing: the drives did not enable within 1 s")
        for r in bringup.home(self, joints):
            if r.state != "done":
                raise DriveStartError(f"drive {r.joint}: homing {r.state}" + (f": {r.detail}" if r.detail else ""))

    def now(self) -> float:
        return self.plant.t

    def advance(self, t_next: float) -> None:
        """The mock's devices answer (frames on its channel), the camera exposes, then the
        plant steps to the next tick: lockstep on the virtual clock (docs/architecture.md §5, determinism)."""
        t = self.plant.t
        self.mock.step(t)
        if self.camera is not None and not self._closing and t >= self._next_frame - 1e-9:
            self._next_frame += self._frame_period
            tr = self.plant.truth()
            frame = self.camera.render(t, tr.q, tr.object_pose, tr.qd, tr.object_vel)
            if frame is not None:
                self._frames.append(frame)
        # The vision thread's work, between ticks (as on hardware, outside the control tick):
        # every frame available by the next tick is processed now and its result handed over
        # at its availability time.
        for f in self._take_frames(t_next):
            self._results.append((f.t_available if f.t_available is not None else f.t, self.pipeline.process(f)))
        self.plant.step(t_next - t)

    def vision_results(self, t: float) -> list:
        """Vision results of the frames available by t (each keeps its capture time)."""
        ready = [r for ta, r in self._results if ta <= t + 1e-12]
        self._results = [(ta, r) for ta, r in self._results if ta > t + 1e-12]
        return ready

    def _poll_nodes(self, t: float) -> CanMeasurements:
        self.clock.t = t
        return self.nodes.poll(t)

    def state(self, t: float) -> RobotState:
        """Truth-estimator mode on the bus: joints from the drives, base rate from the IMU, the
        base and object poses from the mock's truth (the controller-development mode)."""
        m = self.measurements(t)
        truth = self.plant.truth()
        q = truth.q.copy()
        qd = truth.qd.copy()
        q[:4] = m.joints.position
        qd[:4] = m.joints.velocity
        qd[4] = self._gyro
        return RobotState(t=t, q=q, qd=qd, object_pose=truth.object_pose, object_vel=truth.object_vel,
                          grasped=all(truth.grasped), source="bus+truth")

    def t_vision(self) -> float | None:
        return self.plant.t  # truth-estimator mode: the poses are always fresh

    def measured_state(self) -> TruthSource:
        """The state source of the truth mode on the bus: this io's `state(t)`."""
        return TruthSource(self)

    def _take_frames(self, t: float) -> list[Frame]:
        """Camera frames that have become available by t (capture time in each)."""
        ready, later = [], []
        for f in self._frames:
            (ready if (f.t_available if f.t_available is not None else f.t) <= t + 1e-12 else later).append(f)
        self._frames = later
        return ready

    def close(self) -> None:
        """The drives' orderly shutdown on the wire (the plant steps meanwhile), then the buses."""
        try:
            if any(d.started for d in self.nodes.drives.drives):
                self._closing = True
                bringup.shutdown(self, peer=self.mock.service)
        finally:
            self.nodes.close()
            self.mock.close()


class TruthSource(MeasuredState):
    """The loop's state source in truth mode: `io.state(t)`, always trusted."""

    def __init__(self, io: TruthIO | BusIO):
        self.io = io

    def sense(self, t: float) -> RobotState:
        return self.io.state(t)

    ready = True
    trusted = True

    def t_vision(self) -> float | None:
        return self.io.t_vision()
