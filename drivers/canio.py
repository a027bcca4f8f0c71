"""CAN I/O of the testbed: the DBC nodes' codec and the facade over the whole bus.

`CanCodec` encodes the commands and decodes the status frames of the custom
nodes defined in `testbed.dbc` (valve board, IMU, grippers, hardware
e-stop) with the DBC's compiled codecs (`testbed.canproto.dbc.FrameCodec`, cantools'
numbers). Decoding validates before anything becomes data:
unknown ids, short frames, a wrong DLC, undecodable payloads and values
outside the DBC ranges are counted in `BadFrames` by reason (with a text
naming the frame) and dropped; nothing is raised into the loop.

`CanNodes` owns the bus, the joint drives (`cia402.JointDrives`) and the
codec, and is what the runtime uses: per control tick

    meas = nodes.poll(t)          # frames in: joints, gyro samples, valves, grippers, e-stop
    ... estimator, supervisor, control ...
    nodes.send_joint(cmd)         # RPDOs + SYNC at cmd.t
    nodes.send_valves(vcmd)       # when a PWM period starts
    mock.step(t); plant.advance   # simulation only, in lockstep

The joint sample returned by `poll(t)` is the one the drives took at the
previous SYNC (its `t` says when).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from testbed.canproto.dbc import FrameCodec, frame_codecs, load_dbc
from testbed.canproto.od import Mode
from testbed.config import VALVE_CMD_MAX_ON, VALVE_CMD_UNIT, TestbedConfig
from testbed.drivers.bus import BadFrames, BusHealth, CanBus, check_frame_length
from testbed.drivers.cia402 import DriveFault, DriveHealth, JointDrives
from testbed.messages import (
    GripperCommand,
    GripperState,
    GyroMeasurement,
    JointCommand,
    JointMeasurement,
    ValveCommand,
    ValveState,
)

ESTOP_STALE = 0.150  # s: 3 periods of the e-stop node


@dataclass(frozen=True)
class EstopState:
    """The hardware e-stop chain as its CAN node reports it."""

    t: float
    pressed: bool
    counter: int = 0


class CanCodec:
    """Encode commands and validate + decode the status frames of the DBC nodes."""

    def __init__(self, cfg: TestbedConfig, bad: BadFrames | None = None):
        self.cfg = cfg
        self.db = load_dbc(cfg)
        self.bad = bad if bad is not None else BadFrames()
        self.n_valves = len(cfg.thrusters.valve)
        if self.n_valves > 8:
            raise ValueError(f"thrusters.valve: the valve board (VALVE_CMD) drives at most 8 "
                             f"valves, the config has {self.n_valves}")
        self.period = cfg.thrusters.pwm_period
        self.resolution = cfg.thrusters.resolution
        self.clipped_commands = 0
        self.sequence_gaps: dict[str, int] = {}
        self._alive = 0
        self._gripper_counter = 0
        self._last_counter: dict[str, int] = {}
        m = frame_codecs(self.db)
        self._valve_cmd = m["VALVE_CMD"]
        self._gripper_cmd = m["GRIPPER_CMD"]
        self._decoders: dict[int, tuple[FrameCodec, Callable]] = {
            m["IMU_RATE"].frame_id: (m["IMU_RATE"], self._gyro),
            m["VALVE_STATUS"].frame_id: (m["VALVE_STATUS"], self._valves),
            m["GRIPPER_STATUS"].frame_id: (m["GRIPPER_STATUS"], self._grippers),
            m["ESTOP_STATE"].frame_id: (m["ESTOP_STATE"], self._estop),
        }
        # Half a raw step of tolerance on the DBC ranges (scaling round-off).
        self._ranges = {
            fid: [(s.name, s.minimum - 0.5 * s.scale, s.maximum + 0.5 * s.scale)
                  for s in codec.message.signals if s.minimum is not None and s.maximum is not None]
            for fid, (codec, _) in self._decoders.items()}

    @property
    def ids(self) -> set[int]:
        return set(self._decoders) | {self._valve_cmd.frame_id, self._gripper_cmd.frame_id}

    # -- encode ------------------------------------------------------------------------
    def encode_valves(self, cmd: ValveCommand) -> can.Message:
        """On-times (s) to multiples of the resolution (whole milliseconds) within [0, period] and
        VALVE_CMD's 100 ms, so the encode never raises; bad values clipped and counted."""
        on = np.zeros(8)
        src = np.asarray(cmd.on_times, dtype=float).ravel()[: self.n_valves]
        clean = np.where(np.isfinite(src), src, 0.0)
        clipped = np.clip(clean, 0.0, min(self.period, VALVE_CMD_MAX_ON))
        if src.size != self.n_valves or not np.array_equal(clipped, src):
            self.clipped_commands += 1
        on[: clipped.size] = clipped
        self._alive = (self._alive + 1) & 0xFF
        step = max(1, round(self.resolution / VALVE_CMD_UNIT))  # ms per resolution step
        values = {f"ON_TIME_{k}": step * int(round(on[k] / VALVE_CMD_UNIT / step)) for k in range(8)}
        values["ALIVE"] = self._alive
        return can.Message(arbitration_id=self._valve_cmd.frame_id,
                           data=self._valve_cmd.encode(values), is_extended_id=False)

    def encode_grippers(self, cmd: GripperCommand) -> can.Message:
        self._gripper_counter = (self._gripper_counter + 1) & 0xFF
        data = self._gripper_cmd.encode({"CLOSE_1": int(bool(cmd.close[0])),
                                         "CLOSE_2": int(bool(cmd.close[1])),
                                         "COUNTER": self._gripper_counter})
        return can.Message(arbitration_id=self._gripper_cmd.frame_id, data=data,
                           is_extended_id=False)

    # -- decode ------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> GyroMeasurement | ValveState | GripperState | \
            EstopState | None:
        """The record a frame carries, or None (counted in `bad`) if it is not valid data."""
        entry = self._decoders.get(msg.arbitration_id)
        if entry is None:
            self.bad.add("unknown_id", msg)
            return None
        dbmsg, make = entry
        if msg.is_remote_frame:
            self.bad.add("remote_frame", msg, dbmsg.name)
            return None
        if not check_frame_length(msg, dbmsg.length, self.bad, dbmsg.name):
            return None
        try:
            v = dbmsg.decode(msg.data)
        except Exception as e:  # whatever the payload, never into the loop
            self.bad.add("decode_error", msg, f"{dbmsg.name}: {e}")
            return None
        for name, lo, hi in self._ranges[msg.arbitration_id]:
            x = v[name]
            if not (lo <= x <= hi) or not math.isfinite(x):
                self.bad.add("out_of_range", msg, f"{dbmsg.name}.{name} = {x:g} outside "
                                                  f"[{lo:g}, {hi:g}]")
                return None
        self._sequence(dbmsg.name, int(v["COUNTER"]))
        return make(msg.timestamp, v)

    def _sequence(self, name: str, counter: int) -> None:
        last = self._last_counter.get(name)
        if last is not None and counter != (last + 1) & 0xFF:
            self.sequence_gaps[name] = self.sequence_gaps.get(name, 0) + 1
        self._last_counter[name] = counter

    @staticmethod
    def _gyro(t: float, v: dict) -> GyroMeasurement:
        return GyroMeasurement(t=t, rate=float(v["RATE_Z"]), temperature=float(v["TEMPERATURE"]),
                               counter=int(v["COUNTER"]), status=int(v["STATUS"]))

    @staticmethod
    def _valves(t: float, v: dict) -> ValveState:
        return ValveState(t=t, supply_pressure=float(v["SUPPLY_PRESSURE"]),
                          open_mask=int(v["OPEN_MASK"]), counter=int(v["COUNTER"]),
                          watchdog_tripped=bool(v["WATCHDOG"]))

    @staticmethod
    def _grippers(t: float, v: dict) -> GripperState:
        return GripperState(t=t, closed=(bool(v["CLOSED_1"]), bool(v["CLOSED_2"])),
                            holding=(bool(v["HOLDING_1"]), bool(v["HOLDING_2"])))

    @staticmethod
    def _estop(t: float, v: dict) -> EstopState:
        return EstopState(t=t, pressed=bool(v["PRESSED"]), counter=int(v["COUNTER"]))


@dataclass
class CanMeasurements:
    """What one `poll(t)` read off the bus."""

    t: float
    joints: JointMeasurement
    gyro: list[GyroMeasurement]  # every sample since the last poll, oldest first
    valves: ValveState | None  # latest ever received (None before the first)
    grippers: GripperState | None
    estop: EstopState | None

    @property
    def latest_gyro(self) -> GyroMeasurement | None:
        return self.gyro[-1] if self.gyro else None

    @property
    def latest_usable_gyro(self) -> GyroMeasurement | None:
        """The newest sample the IMU does not flag (GyroMeasurement.usable)."""
        return next((g for g in reversed(self.gyro) if g.usable), None)


@dataclass
class CanHealth:
    bus: BusHealth
    drives: DriveHealth
    bad_frames: dict[str, int]
    bad_total: int
    recent_bad: list[str]
    ages: dict[str, float]  # s since the last valid gyro / valves / grippers / estop frame
    estop_stale: bool
    sequence_gaps: dict[str, int] = field(default_factory=dict)
    clipped_commands: int = 0


@dataclass(frozen=True)
class DeviceHealth:
    """The part of `CanHealth` the safety stage reads every tick, without its copies of the
    counters and logs: each drive's active fault and lost heartbeat (q order), the bus
    state, the e-stop node stale."""

    active_faults: tuple[DriveFault | None, ...]
    heartbeat_lost: tuple[bool, ...]
    bus_state: str
    estop_stale: bool


class CanNodes:
    """The bus, the joint drives, the valve board, IMU, grippers and e-stop as one object.

    `clock` stamps the frames sent; by default it is the time last given to
    `poll(t)` or carried by a command (the virtual clock in simulation). On
    hardware pass `testbed.drivers.bus.monotonic_clock`.
    """

    def __init__(self, cfg: TestbedConfig, bus: CanBus | None = None, *,
                 clock: Callable[[], float] | None = None, log_path: str | Path | None = None,
                 use_notifier: bool | None = None):
        self.cfg = cfg
        self._t = 0.0
        self._clock = clock if clock is not None else (lambda: self._t)
        self.bus = bus if bus is not None else CanBus.from_config(
            cfg, self._clock, log_path=log_path, use_notifier=use_notifier)
        self.bad = BadFrames()
        self.drives = JointDrives(cfg, self.bus, self.bad)
        self.codec = CanCodec(cfg, self.bad)
        clash = self.codec.ids & set(self.drives.cob_ids)
        if clash:
            self.bus.close()
            raise ValueError("can ids used twice: " + ", ".join(
                f"0x{i:03X} ({self.drives.cob_ids[i]} and a DBC frame)" for i in sorted(clash))
                + "; change imu.can_id or the drives' node ids")
        self._latest: dict[type, object] = {}
        self._t_rx: dict[str, float] = {}
        self._joints: JointMeasurement | None = None

    def _now(self, t: float) -> None:
        self._t = t

    def start(self, t: float, mode: Mode = Mode.CST, peer: Callable[[], None] | None = None,
              enable: bool = True, **kw) -> None:
        """Drive start-up over SDO (see `JointDrives.start`, and its `reset_faults`,
        `require_homed`, `homing_offsets`); raises DriveStartError."""
        self._now(t)
        self.drives.start(t, mode=mode, peer=peer, enable=enable, **kw)

    def poll(self, t: float) -> CanMeasurements:
        self._now(t)
        gyro: list[GyroMeasurement] = []
        for msg in self.bus.receive():
            if self.drives.feed(msg):
                continue
            rec = self.codec.decode(msg)
            if rec is None:
                continue
            if isinstance(rec, GyroMeasurement):
                gyro.append(rec)
                self._t_rx["gyro"] = rec.t
            else:
                self._latest[type(rec)] = rec
                self._t_rx[type(rec).__name__] = rec.t
        self._joints = self.drives.update(t)
        return CanMeasurements(t=t, joints=self._joints, gyro=gyro,
                               valves=self._latest.get(ValveState),  # type: ignore[arg-type]
                               grippers=self._latest.get(GripperState),  # type: ignore[arg-type]
                               estop=self._latest.get(EstopState))  # type: ignore[arg-type]

    def send_joint(self, cmd: JointCommand) -> None:
        self._now(cmd.t)
        self.drives.command(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self._now(cmd.t)
        self.bus.send(self.codec.encode_valves(cmd))

    def send_grippers(self, cmd: GripperCommand) -> None:
        self._now(cmd.t)
        self.bus.send(self.codec.encode_grippers(cmd))

    def enable(self) -> None:
        """(Re-)request the enable sequence; releases a latched quick stop."""
        self.drives.enable()

    def disable(self) -> None:
        self.drives.disable()

    def quick_stop(self) -> None:
        """All drives to QUICK STOP ACTIVE (holding position) until `enable()`."""
        self.drives.quick_stop()

    def fault_reset(self, joint: str | None = None) -> None:
        self.drives.fault_reset(joint)

    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]:
        """The operator's bounded fault reset (`JointDrives.reset_fault`)."""
        return self.drives.reset_fault(t, joint)

    def new_faults(self) -> list[DriveFault]:
        return self.drives.new_faults()

    def health(self) -> CanHealth:
        t = self._t
        ages = {k: t - self._t_rx[k] if k in self._t_rx else math.inf
                for k in ("gyro", "ValveState", "GripperState", "EstopState")}
        return CanHealth(bus=self.bus.health(), drives=self.drives.health(t),
                         bad_frames=self.bad.as_dict(), bad_total=self.bad.total,
                         recent_bad=list(self.bad.recent), ages=ages,
                         estop_stale=ages["EstopState"] > ESTOP_STALE,
                         sequence_gaps=dict(self.codec.sequence_gaps),
                         clipped_commands=self.codec.clipped_commands)

    def device_health(self) -> DeviceHealth:
        """`health()`'s figures the safety stage reads each tick, at a fraction of its cost."""
        drives = self.drives.drives
        t_estop = self._t_rx.get("EstopState")
        age = math.inf if t_estop is None else self._t - t_estop
        return DeviceHealth(tuple(d.fault for d in drives), tuple(d.hb_lost for d in drives),
                            self.bus.health().state, age > ESTOP_STALE)

    def close(self) -> None:
        self.bus.close()
