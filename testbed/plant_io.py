"""How the mission loop reaches the mock testbed: by function calls, or on the wire.

`TruthIO` reads the plant's ground truth and commands it directly (the
controller-development mode of issue 4). `BusIO` runs every joint, gyro,
valve and gripper exchange through CAN frames on python-can's virtual bus:
the real drivers (`testbed.drivers.canio.CanNodes`: CANopen CiA 402 drives,
DBC nodes) against the mock's devices (`testbed.mocksim.can_devices`), in
lockstep on the virtual clock. Until the estimator lands, `BusIO` takes only
the base pose and the object pose from truth; joint angles and rates come
from the drives' TPDOs and the base rate from the IMU frame.

Both offer the same small interface, so the loop in `testbed.sim` is one.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import can
import numpy as np

from testbed.config import TestbedConfig
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanMeasurements, CanNodes
from testbed.drivers.od import Mode
from testbed.messages import GripperCommand, GripperState, JointCommand, JointMode, RobotState, ValveCommand
from testbed.mocksim.camera import MockCamera
from testbed.mocksim.can_devices import MockCanNetwork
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

    def start(self, t: float) -> None:
        pass

    def ready(self, t: float) -> bool:
        return True

    def state(self, t: float) -> RobotState:
        return truth_state(self.plant.truth())

    def joints(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.plant.joint_state()

    def grippers(self, t: float) -> GripperState:
        closed, holding = self.plant.gripper_state()
        return GripperState(t, closed, holding)

    def send_joints(self, t: float, tau: np.ndarray) -> None:
        self.plant.set_joint_torques(np.clip(tau, -self._max_tau, self._max_tau))

    def send_valves(self, t: float, on_times: np.ndarray) -> None:
        self.plant.set_valve_command(t, on_times)

    def send_grippers(self, t: float, close: tuple[bool, bool]) -> None:
        for arm in (0, 1):
            self.plant.set_gripper(arm, close[arm])

    def after_tick(self, t: float) -> None:
        pass

    def health(self) -> dict:
        return {}

    def close(self) -> None:
        pass


class BusIO:
    """The real drivers against the mock's CAN devices, in lockstep."""

    name = "bus"

    def __init__(self, cfg: TestbedConfig, plant: MockPlant, seed: int = 0, can_log: str | Path | None = None,
                 camera: bool = False):
        self.cfg = cfg
        self.plant = plant
        # The overhead camera: frames rendered from truth at the frame times and
        # delivered after their latency (DESIGN §5, determinism).
        self.camera = MockCamera(cfg, seed) if camera else None
        self._frame_period = 1.0 / cfg.camera.fps
        self._next_frame = 0.0
        self._frames: list[Frame] = []
        channel = f"testbed-sim-{os.getpid()}-{next(_channels)}"

        def factory() -> can.BusABC:
            return can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)

        self.mock = MockCanNetwork(cfg, factory, plant, seed)
        self.clock = VirtualClock()
        self.nodes = CanNodes(cfg, CanBus(factory, cfg.can.bitrate, self.clock, log_path=can_log))
        self._meas: CanMeasurements | None = None
        self._polled_at = -1.0
        self._gyro = 0.0
        self._gyro_seen = False

    def start(self, t: float) -> None:
        self.clock.t = t
        self.nodes.start(t, mode=Mode.CST, peer=self.mock.service)

    def _poll(self, t: float) -> CanMeasurements:
        if self._polled_at != t:
            self.clock.t = t
            self._meas = self.nodes.poll(t)
            self._polled_at = t
            g = self._meas.latest_gyro
            if g is not None:
                self._gyro = g.rate
                self._gyro_seen = True
        return self._meas

    def ready(self, t: float) -> bool:
        """Start-up done: every drive enabled and reporting, the IMU heard from."""
        m = self._poll(t)
        return bool(np.all(m.joints.valid) and self.nodes.drives.health(t).all_enabled and self._gyro_seen)

    def state(self, t: float) -> RobotState:
        m = self._poll(t)
        truth = self.plant.truth()
        q = truth.q.copy()
        qd = truth.qd.copy()
        q[:4] = m.joints.position
        qd[:4] = m.joints.velocity
        qd[4] = self._gyro
        return RobotState(t=t, q=q, qd=qd, object_pose=truth.object_pose, object_vel=truth.object_vel,
                          grasped=all(truth.grasped), source="bus+truth")

    def joints(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        m = self._poll(t)
        return m.joints.position, m.joints.velocity

    def grippers(self, t: float) -> GripperState:
        m = self._poll(t)
        return m.grippers if m.grippers is not None else GripperState(t, (False, False), (False, False))

    def send_joints(self, t: float, tau: np.ndarray) -> None:
        self.nodes.send_joint(JointCommand(t=t, mode=JointMode.TORQUE, torque=np.asarray(tau, float)))

    def send_valves(self, t: float, on_times: np.ndarray) -> None:
        self.nodes.send_valves(ValveCommand(t=t, on_times=np.asarray(on_times, float),
                                            period=self.cfg.thrusters.pwm_period))

    def send_grippers(self, t: float, close: tuple[bool, bool]) -> None:
        self.nodes.send_grippers(GripperCommand(t=t, close=close))

    def measurements(self, t: float) -> CanMeasurements:
        return self._poll(t)

    def frames(self, t: float) -> list[Frame]:
        """Camera frames that have become available by t (capture time in each)."""
        ready, later = [], []
        for f in self._frames:
            (ready if (f.t_available if f.t_available is not None else f.t) <= t + 1e-12 else later).append(f)
        self._frames = later
        return ready

    def after_tick(self, t: float) -> None:
        self.mock.step(t)
        if self.camera is not None and t >= self._next_frame - 1e-9:
            self._next_frame += self._frame_period
            tr = self.plant.truth()
            frame = self.camera.render(t, tr.q, tr.object_pose, tr.qd, tr.object_vel)
            if frame is not None:
                self._frames.append(frame)

    def health(self) -> dict:
        h = self.nodes.health()
        return {"bad_frames": h.bad_total, "bus_load": h.bus.load if hasattr(h.bus, "load") else None,
                "missed_tpdo": dict(h.drives.missed_tpdo) if isinstance(h.drives.missed_tpdo, dict)
                else h.drives.missed_tpdo}

    def close(self) -> None:
        self.nodes.close()
        self.mock.close()
