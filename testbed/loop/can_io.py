"""The loop's devices on CAN, the same on the mock's devices and on the physical testbed.

`CanLoopIO` wraps the drivers' `CanNodes`: one poll of the bus per tick, the
commands out, and the safety stage's view of the devices
(`device_safety_inputs`: drives, IMU, e-stop node, valve board). `ValveWatch`
tells from the valve board's status which valves do not do what they are
commanded. The backends (`testbed.backends`: the mock on the bus, the
hardware, the replay) give it their bus and clock; nothing here knows which.
"""

from __future__ import annotations

import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers.bus import BUS_OFF, FAILED, PASSIVE
from testbed.drivers.canio import CanMeasurements, CanNodes, DeviceHealth
from testbed.loop.interfaces import DeviceInputs
from testbed.messages import GripperCommand, GripperState, JointCommand, ValveCommand, ValveState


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
        self._stuck: tuple[str, ...] = ()  # the counts change only on a new status frame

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
            self._stuck = tuple(n for n, c, z in zip(self.names, self._count, self._closed, strict=True)
                                if c >= self.confirm or z >= self.confirm)
        return self._stuck


def device_safety_inputs(m: CanMeasurements, h: DeviceHealth, valves: ValveWatch, t: float) -> DeviceInputs:
    """The safety stage's view of the CAN devices (drives, IMU, e-stop node, valve board)."""
    faults = {JOINT_NAMES[i]: str(f) for i, f in enumerate(h.active_faults) if f is not None}
    lost = tuple(JOINT_NAMES[i] for i, x in enumerate(h.heartbeat_lost) if x)
    # A sample the IMU flags (self-test failed, saturated) does not refresh the gyro for the
    # stale check; the EKF refuses it too (MissionEKF.update_gyro).
    usable = m.latest_usable_gyro
    g = usable or m.latest_gyro
    return DeviceInputs(t_joints=m.joints.t, joints_valid=bool(np.asarray(m.joints.valid).all()),
                        t_gyro=None if g is None else g.t, gyro_valid=usable is not None,
                        drive_faults=faults, heartbeat_lost=lost,
                        bus_off=h.bus_state in (BUS_OFF, FAILED), error_passive=h.bus_state == PASSIVE,
                        estop_hardware=bool(m.estop is not None and m.estop.pressed),
                        estop_hardware_stale=bool(h.estop_stale),
                        valves_stuck=valves.stuck(m.valves))


class CanLoopIO:
    """The loop's devices on CAN, the same on the mock and on the physical testbed: one poll
    of the bus per tick, the commands out, and the safety stage's view of the devices."""

    has_drives = True  # the CiA 402 drives: a fault reset reaches them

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

    def safety_inputs(self, t: float) -> DeviceInputs:
        return device_safety_inputs(self.measurements(t), self.nodes.device_health(), self._valves, t)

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
