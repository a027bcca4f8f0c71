"""How the mission loop reaches the mock testbed: by function calls, or on the wire.

`TruthIO` reads the plant's ground truth and commands it directly (the
controller-development mode of issue 4). `BusIO` runs every joint, gyro,
valve and gripper exchange through CAN frames on python-can's virtual bus:
the real drivers (`testbed.drivers.canio.CanNodes`: CANopen CiA 402 drives,
DBC nodes) against the mock's devices (`testbed.mocksim.can_devices`), in
lockstep on the virtual clock. Until the estimator lands, `BusIO` takes only
the base pose and the object pose from truth; joint angles and rates come
from the drives' TPDOs and the base rate from the IMU frame.

Both offer the same small interface, so the loop in `testbed.mission.sim` is one.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import can
import numpy as np

from testbed.canproto.od import Mode
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers import bringup
from testbed.drivers.bus import BUS_OFF, FAILED, PASSIVE, CanBus, VirtualClock
from testbed.drivers.canio import CanHealth, CanMeasurements, CanNodes
from testbed.drivers.cia402 import DriveStartError
from testbed.drivers.drive_setup import INCREMENTAL
from testbed.estimation.vision import VisionPipeline
from testbed.messages import (
    GripperCommand,
    GripperState,
    JointCommand,
    JointMode,
    RobotState,
    ValveCommand,
    ValveState,
)
from testbed.mocksim.camera import MockCamera
from testbed.mocksim.can_devices import MockCanNetwork
from testbed.mocksim.cia402_device import effective_joint_inertia, position_gains
from testbed.mocksim.plant import MockPlant
from testbed.model.camera_geometry import Frame

_channels = itertools.count()


class ValveWatch:
    """Which valves do not do what they are commanded: stuck open, or stuck closed (a
    failed valve, or a board that ignores its commands while its watchdog keeps them shut).

    The board's status (VALVE_STATUS, every 20 ms) carries the valves actually open; a
    valve may be open from its period's start + open delay to start + on-time + close delay
    (plus one status period of slack for the frame's own age). Open outside that window in
    `confirm` status frames in a row: stuck open. Closed in `confirm` status frames that fall
    well inside the window (after the open delay and the slack, before the on-time's end):
    stuck closed; a valve only shows it while it is commanded open long enough to be seen.
    """

    def __init__(self, cfg: TestbedConfig, confirm: int = 3, slack: float = 0.02, inner_slack: float = 0.005):
        th = cfg.thrusters
        self.names = [v.name for v in th.valve]
        self.period, self.confirm, self.slack, self.inner = th.pwm_period, confirm, slack, inner_slack
        self.open_delay = th.open_delay
        self.delay = th.open_delay + th.close_delay
        self._cmds: list[ValveCommand] = []
        self._count = np.zeros(len(self.names), int)
        self._closed = np.zeros(len(self.names), int)
        self._last_status: float | None = None

    def command(self, cmd: ValveCommand) -> None:
        self._cmds = [c for c in self._cmds if c.t > cmd.t - 2 * self.period] + [cmd]

    def _windows(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(may be open, must be open) at t, per valve. A command rules until the next one:
        the board restarts its period on each (a close or a burn sent off the PWM schedule
        cuts the pulses under way)."""
        may = np.zeros(len(self.names), bool)
        must = np.zeros(len(self.names), bool)
        for i, c in enumerate(self._cmds):
            end = c.t + self.period
            if i + 1 < len(self._cmds):
                end = min(end, self._cmds[i + 1].t)
            on = np.minimum(np.asarray(c.on_times, float), end - c.t)
            if c.t - self.slack <= t < end + self.slack:
                may |= t <= c.t + on + self.delay + self.slack
            if c.t + self.open_delay + self.inner <= t < end:
                must |= (t <= c.t + on - self.inner) & (on > 0)
        return may, must

    def stuck(self, status: ValveState | None) -> tuple[str, ...]:
        if status is not None and status.t != self._last_status:
            self._last_status = status.t
            mask = np.array([(status.open_mask >> i) & 1 for i in range(len(self.names))], bool)
            may, must = self._windows(status.t)
            self._count = np.where(mask & ~may, self._count + 1, 0)
            # a valve seen open when it must be resets its count; not seen at all: unchanged
            self._closed = np.where(must & ~mask, self._closed + 1, np.where(must, 0, self._closed))
        return tuple(n for n, c, z in zip(self.names, self._count, self._closed, strict=True)
                     if c >= self.confirm or z >= self.confirm)


def device_safety_inputs(m: CanMeasurements, h: CanHealth, valves: ValveWatch, t: float) -> dict:
    """The safety stage's view of the CAN devices (drives, IMU, e-stop node, valve board)."""
    faults = {JOINT_NAMES[i]: str(f) for i, f in enumerate(h.drives.active_faults) if f is not None}
    lost = tuple(JOINT_NAMES[i] for i, x in enumerate(h.drives.heartbeat_lost) if x)
    # A sample the IMU flags (self-test failed, saturated) does not refresh the gyro for the
    # stale check; the EKF refuses it too (MissionEKF.update_gyro).
    usable = m.latest_usable_gyro
    g = usable or m.latest_gyro
    return {"t_joints": m.joints.t, "joints_valid": bool(np.all(m.joints.valid)),
            "t_gyro": None if g is None else g.t, "gyro_valid": usable is not None,
            "drive_faults": faults, "heartbeat_lost": lost,
            "bus_off": h.bus.state in (BUS_OFF, FAILED), "error_passive": h.bus.state == PASSIVE,
            "estop_hardware": bool(m.estop is not None and m.estop.pressed),
            "estop_hardware_stale": bool(h.estop_stale),
            "valves_stuck": valves.stuck(m.valves)}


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

    def safety_inputs(self, t: float) -> dict:
        """Direct calls: every sensor is fresh and no device can fail."""
        return {"t_joints": t, "t_gyro": t}

    def t_vision(self) -> float | None:
        return self.plant.t

    def bus_report(self) -> None:
        return None  # no bus

    def close(self) -> None:
        pass


class CanLoopIO:
    """The loop's devices on CAN, the same on the mock and on the physical testbed: one poll
    of the bus per tick, the commands out, and the safety stage's view of the devices."""

    def __init__(self, cfg: TestbedConfig, nodes: CanNodes):
        self.cfg = cfg
        self.nodes = nodes
        self._valves = ValveWatch(cfg)
        self._meas: CanMeasurements | None = None
        self._polled_at: float | None = None
        self._gyro = 0.0
        self._gyro_seen = False
        self.measurement_listeners: list = []  # each tick's poll, e.g. the run's telemetry tap

    def _poll_nodes(self, t: float) -> CanMeasurements:
        return self.nodes.poll(t)

    def measurements(self, t: float) -> CanMeasurements:
        """This tick's frames (the bus is read once per tick time)."""
        if self._polled_at != t:
            self._meas = self._poll_nodes(t)
            self._polled_at = t
            g = self._meas.latest_usable_gyro
            if g is not None:  # a flagged sample is not a rate (the truth mode) nor a live IMU (ready)
                self._gyro = g.rate
                self._gyro_seen = True
            for listener in self.measurement_listeners:
                listener(self._meas)
        return self._meas

    def ready(self, t: float) -> bool:
        """Start-up done: every drive enabled and reporting, the IMU heard from."""
        m = self.measurements(t)
        return bool(np.all(m.joints.valid) and self.nodes.drives.health(t).all_enabled and self._gyro_seen)

    def grippers(self, t: float) -> GripperState:
        m = self.measurements(t)
        return m.grippers if m.grippers is not None else GripperState(t, (False, False), (False, False))

    def send_joint(self, cmd: JointCommand) -> None:
        self.nodes.send_joint(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self._valves.command(cmd)
        self.nodes.send_valves(cmd)

    def send_grippers(self, cmd: GripperCommand) -> None:
        self.nodes.send_grippers(cmd)

    def quick_stop(self) -> None:
        self.nodes.quick_stop()

    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]:
        """The operator's drive fault reset; outcomes in `new_reset_outcomes`."""
        return self.nodes.reset_fault(t, joint)

    def new_reset_outcomes(self) -> list:
        return self.nodes.drives.new_reset_outcomes()

    def safety_inputs(self, t: float) -> dict:
        return device_safety_inputs(self.measurements(t), self.nodes.health(), self._valves, t)

    def health(self) -> dict:
        """The bus and drives as the health topic shows them."""
        h = self.nodes.health()
        return {"bad_frames": h.bad_total, "bus_load": h.bus.load, "bus_state": h.bus.state,
                "missed_tpdo": list(h.drives.missed_tpdo)}

    def bus_report(self) -> dict:
        """The master's view of the bus over the whole run (the result's `can`)."""
        h = self.nodes.health()
        return {"bad_frames": {k: v for k, v in h.bad_frames.items() if v}, "bad_total": h.bad_total,
                "recent_bad": list(h.recent_bad), "missed_tpdo": list(h.drives.missed_tpdo),
                "sequence_gaps": {k: v for k, v in h.sequence_gaps.items() if v},
                "rx_frames": h.bus.rx_frames, "tx_frames": h.bus.tx_frames, "error_frames": h.bus.error_frames,
                "peak_load": h.bus.peak_load, "state": h.bus.state}


class BusIO(CanLoopIO):
    """The real drivers against the mock's CAN devices, in lockstep."""

    name = "bus"

    def __init__(self, cfg: TestbedConfig, plant: MockPlant, seed: int = 0, can_log: str | Path | None = None,
                 camera: bool = False, pipeline=None):
        self.plant = plant
        # The overhead camera: frames rendered from truth at the frame times and
        # delivered after their latency (DESIGN §5, determinism).
        self.camera = MockCamera(cfg, seed) if camera else None
        # the frames' processing: here, or a vision node in another process (remote_vision)
        self.pipeline = (pipeline or VisionPipeline(cfg)) if camera else None
        self._results: list = []
        self._frame_period = 1.0 / cfg.camera.fps
        self._next_frame = 0.0
        self._frames: list[Frame] = []
        channel = f"testbed-sim-{os.getpid()}-{next(_channels)}"

        def factory() -> can.BusABC:
            return can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)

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
        """The mock's devices answer (frames on the virtual bus), the camera exposes, then the
        plant steps to the next tick: lockstep on the virtual clock (DESIGN §5, determinism)."""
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


class TruthSource:
    """The loop's state source in truth mode (issue 4): `io.state(t)`, always trusted."""

    def __init__(self, io: TruthIO | BusIO):
        self.io = io

    def sense(self, t: float) -> RobotState:
        return self.io.state(t)

    ready = True
    trusted = True

    def t_vision(self) -> float | None:
        return self.io.t_vision()

    def on_valves(self, cmd: ValveCommand) -> None:
        pass

    def on_joint_torques(self, t: float, tau: np.ndarray) -> None:
        pass

    def on_grasp(self, t: float, grasped: bool) -> None:
        pass
