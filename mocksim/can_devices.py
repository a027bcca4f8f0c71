"""The mock testbed's CAN side: every node the controller talks to, on the wire.

`MockCanNetwork` owns one python-can bus and, on it, the four CiA 402 drives
(`cia402_device.MockDrive`), the valve board, the IMU, the grippers and the
hardware e-stop node of the DBC in `testbed.canproto` (the one definition
both sides use). It is stepped in lockstep with the plant (docs/architecture.md §5):
`step(t)` reads every frame the master sent, lets the drives answer the
SYNC with TPDOs sampled from the plant at `t`, applies their torques, sends
the heartbeats, IMU samples and status frames that are due at `t`. Every
frame is stamped with `t`, the virtual clock; nothing depends on threads.

Start-up SDO: the master calls `service()` (via its `peer` hook) after each
frame it sends, so the drives answer synchronously. An independent master
with its own Notifier thread (e.g. canopen's `BaseNode402`) is served by
`serve()`, a small responder thread, only for as long as that test needs it.

Physics come through `PlantPort` (the MockPlant of mocksim/plant.py).
"""

from __future__ import annotations

import importlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Protocol

import can
import canopen
import cantools
import numpy as np

from testbed.canproto.dbc import frame_codecs, load_dbc
from testbed.canproto.frames import frame_bits
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.mocksim.can_faults import CanFaults
from testbed.mocksim.cia402_device import MockDrive, effective_joint_inertia, position_gains

#: Mock drive profiles by name (`[[drives]] mock_profile`): (module, class), imported on first
#: use, the way python-can registers its interfaces. A profile is one module and one line here.
DRIVE_PROFILES: dict[str, tuple[str, str]] = {
    "builtin": ("testbed.mocksim.cia402_device", "MockDrive"),
    "vendor": ("testbed.mocksim.cia402_vendor", "VendorDrive"),
}


def drive_profile(name: str, where: str = "mock_profile") -> type[MockDrive]:
    """The mock drive class registered as `name`; ValueError naming the known ones."""
    if name not in DRIVE_PROFILES:
        raise ValueError(f"{where}: unknown mock drive profile {name!r}; known: {', '.join(DRIVE_PROFILES)}")
    module, cls = DRIVE_PROFILES[name]
    return getattr(importlib.import_module(module), cls)


ESTOP_PERIOD = 0.050
VALVE_STATUS_PERIOD = 0.020
GRIPPER_STATUS_PERIOD = 0.050
GYRO_RANGE = 10.0  # rad/s, the DBC's RATE_Z range
GYRO_BIAS_TAU = 100.0  # s, correlation time of the Gauss-Markov bias


class PlantPort(Protocol):
    t: float

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]: ...
    def set_joint_torques(self, tau: np.ndarray) -> None: ...
    def base_rate(self) -> float: ...
    def set_valve_command(self, t_start: float, on_times: np.ndarray) -> None: ...
    def valve_open_mask(self) -> int: ...
    def supply_pressure(self) -> float: ...
    def set_gripper(self, arm: int, close: bool) -> None: ...
    def gripper_state(self) -> tuple[tuple[bool, bool], tuple[bool, bool]]:
        """((closed1, closed2), (holding1, holding2))."""


class _VirtualTask:
    """Stands in for canopen's PeriodicMessageTask: fired by `step(t)` on the virtual clock."""

    def __init__(self, net: _MockNetwork, can_id: int, data, period: float):
        self.net, self.can_id, self.period = net, can_id, period
        self.data = bytes(data or b"")
        self.next_due = net.t
        self.active = True

    def stop(self) -> None:
        self.active = False

    def update(self, data) -> None:
        self.data = bytes(data)


class _MockNetwork(canopen.Network):
    """canopen Network for the mock nodes: frames stamped with the virtual clock."""

    def __init__(self, tx: Callable[[can.Message], None]):
        super().__init__(None)
        self.t = 0.0
        self.tx = tx
        self.tasks: list[_VirtualTask] = []

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self.tx(can.Message(arbitration_id=can_id, data=bytearray(data), timestamp=self.t,
                            is_extended_id=can_id > 0x7FF, is_remote_frame=remote))

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """The frame to the nodes subscribed to its id (canopen's, without its node scanner:
        the mock's nodes do not scan)."""
        for callback in self.subscribers.get(can_id, ()):
            callback(can_id, data, timestamp)

    def send_periodic(self, can_id: int, data, period: float, remote: bool = False) -> _VirtualTask:
        task = _VirtualTask(self, can_id, data, period)
        self.tasks = [k for k in self.tasks if k.active] + [task]
        return task

    def fire(self, t: float) -> None:
        for task in self.tasks:
            if task.active and t >= task.next_due - 1e-9:
                self.send_message(task.can_id, task.data)
                task.next_due += task.period
                if task.next_due <= t:
                    task.next_due = t + task.period


class _DbcNode:
    """A custom node: encodes and sends one DBC message, decodes the ones it listens to."""

    def __init__(self, net: _MockNetwork, db: cantools.database.can.Database):
        self.net, self.db = net, db
        self.codecs = frame_codecs(db)

    def send(self, name: str, values: dict) -> None:
        m = self.codecs[name]
        self.net.send_message(m.frame_id, m.encode(values))

    def decode(self, name: str, data: bytearray) -> dict | None:
        m = self.codecs[name]
        if len(data) != m.length:
            return None
        try:
            return m.decode(data)
        except (cantools.database.DecodeError, ValueError):
            return None


class MockValveBoard(_DbcNode):
    """Valve board: PWM of 8 valves, its own watchdog closes all after 3 missed periods."""

    def __init__(self, cfg: TestbedConfig, net: _MockNetwork, db, plant: PlantPort):
        super().__init__(net, db)
        self.plant = plant
        self.period = cfg.thrusters.pwm_period
        self.n = len(cfg.thrusters.valve)
        self.on_times = np.zeros(self.n)
        self.next_period: float | None = None  # None until the first command arms the watchdog
        self.missed = 0
        self.tripped = False
        self.ignoring = False  # fault injection
        self.last_alive: int | None = None
        self.rejected = 0
        self.counter = 0
        self._next_status = 0.0
        net.subscribe(db.get_message_by_name("VALVE_CMD").frame_id, self._on_command)

    def _on_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.ignoring:
            return
        v = self.decode("VALVE_CMD", data)
        if v is None or v["ALIVE"] == self.last_alive:
            self.rejected += 1  # malformed, or a repeated alive counter (stuck sender)
            return
        self.last_alive = int(v["ALIVE"])
        ms = np.array([v[f"ON_TIME_{k}"] for k in range(8)][: self.n], dtype=float)
        self.on_times = np.clip(ms * 1e-3, 0.0, self.period)
        t = self.net.t
        self.plant.set_valve_command(t, self.on_times.copy())
        self.next_period = t + self.period
        self.missed = 0
        self.tripped = False

    def step(self, t: float) -> None:
        while self.next_period is not None and t >= self.next_period - 1e-9:
            self.missed += 1
            if self.missed >= 3 and not self.tripped:
                self.tripped = True
                self.on_times = np.zeros(self.n)
            self.plant.set_valve_command(self.next_period, self.on_times.copy())
            self.next_period += self.period
        if t >= self._next_status - 1e-9:
            self._next_status = t + VALVE_STATUS_PERIOD
            self.counter = (self.counter + 1) & 0xFF
            self.send("VALVE_STATUS", {
                "SUPPLY_PRESSURE": min(max(self.plant.supply_pressure(), 0.0), 1.0e6),
                "OPEN_MASK": self.plant.valve_open_mask() & 0xFF,
                "WATCHDOG": int(self.tripped), "COUNTER": self.counter,
                "CMD_ALIVE": self.last_alive or 0})


class MockImu(_DbcNode):
    """Z-rate gyro: white noise of cfg.imu.noise_density, a Gauss-Markov bias, seeded."""

    def __init__(self, cfg: TestbedConfig, net: _MockNetwork, db, plant: PlantPort,
                 rng: np.random.Generator):
        super().__init__(net, db)
        self.plant, self.rng = plant, rng
        self.period = 1.0 / cfg.imu.rate
        # A rate noise density N (rad/s/√Hz) sampled at fs gives σ = N √fs per sample.
        self.sigma = math.radians(cfg.imu.noise_density_deg) * math.sqrt(cfg.imu.rate)
        self.bias_sigma = math.radians(cfg.imu.bias_instability_deg_h) / 3600.0
        self.bias = float(rng.normal(0.0, self.bias_sigma))
        self._phi = math.exp(-self.period / GYRO_BIAS_TAU)
        self.silent = False
        self.self_test_failed = False  # STATUS bit 0 on every frame, the rate frozen at its last value
        self._frozen: float | None = None
        self.temperature = 25.0  # °C
        self.counter = 0
        self.next_due = 0.0

    def step(self, t: float) -> None:
        if t < self.next_due - 1e-9:
            return
        self.next_due = self.next_due + self.period if t - self.next_due < self.period else \
            t + self.period
        self.bias = self._phi * self.bias + self.bias_sigma * math.sqrt(1 - self._phi ** 2) * \
            float(self.rng.standard_normal())
        rate = self.plant.base_rate() + self.bias + self.sigma * float(self.rng.standard_normal())
        status = 0
        if abs(rate) > GYRO_RANGE:
            rate, status = math.copysign(GYRO_RANGE, rate), 0x02
        if self.self_test_failed:
            self._frozen = rate if self._frozen is None else self._frozen
            rate, status = self._frozen, status | 0x01
        else:
            self._frozen = None
        self.counter = (self.counter + 1) & 0xFF
        if self.silent:
            return
        self.send("IMU_RATE", {"RATE_Z": rate, "TEMPERATURE": self.temperature,
                               "STATUS": status, "COUNTER": self.counter})


class MockGrippers(_DbcNode):
    def __init__(self, net: _MockNetwork, db, plant: PlantPort):
        super().__init__(net, db)
        self.plant = plant
        self.counter = 0
        self._next_status = 0.0
        net.subscribe(db.get_message_by_name("GRIPPER_CMD").frame_id, self._on_command)

    def _on_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        v = self.decode("GRIPPER_CMD", data)
        if v is None:
            return
        self.plant.set_gripper(0, bool(v["CLOSE_1"]))
        self.plant.set_gripper(1, bool(v["CLOSE_2"]))

    def step(self, t: float) -> None:
        if t < self._next_status - 1e-9:
            return
        self._next_status = t + GRIPPER_STATUS_PERIOD
        (c1, c2), (h1, h2) = self.plant.gripper_state()  # ((closed), (holding)) per arm
        self.counter = (self.counter + 1) & 0xFF
        self.send("GRIPPER_STATUS", {"CLOSED_1": int(c1), "HOLDING_1": int(h1),
                                     "CLOSED_2": int(c2), "HOLDING_2": int(h2),
                                     "COUNTER": self.counter})


class MockEstop(_DbcNode):
    """Hardware e-stop chain: its state every 50 ms and immediately on change."""

    def __init__(self, net: _MockNetwork, db):
        super().__init__(net, db)
        self.pressed = False
        self.counter = 0
        self._next = 0.0

    def set(self, pressed: bool) -> None:
        if pressed != self.pressed:
            self.pressed = pressed
            self._next = -math.inf  # report on the next step

    def step(self, t: float) -> None:
        if t < self._next - 1e-9:
            return
        self._next = t + ESTOP_PERIOD
        self.counter = (self.counter + 1) & 0xFF
        self.send("ESTOP_STATE", {"PRESSED": int(self.pressed), "COUNTER": self.counter})


BusSource = can.BusABC | Callable[[], can.BusABC] | None


class MockCanNetwork:
    """All mock CAN nodes on one bus, stepped in lockstep with the plant."""

    def __init__(self, cfg: TestbedConfig, bus: BusSource, plant: PlantPort, seed: int = 0, *,
                 drive_bandwidth: float = 30.0,
                 drive_gains: list[tuple[float, float]] | None = None):
        """`drive_gains` [(kp, kd)] per joint overrides the drives' position-loop tuning,
        by default `position_gains` on `effective_joint_inertia(cfg)` at `drive_bandwidth`."""
        if bus is None:
            extra = {"preserve_timestamps": True} if cfg.can.interface == "virtual" else {}
            bus = can.Bus(interface=cfg.can.interface, channel=cfg.can.channel, **cfg.can.options, **extra)
        elif callable(bus) and not isinstance(bus, can.BusABC):
            bus = bus()
        self.cfg = cfg
        self.bus: can.BusABC = bus
        self.plant = plant
        self.rng = np.random.default_rng(seed)
        self.faults = CanFaults(self, np.random.default_rng([seed, 1]))
        self.network = _MockNetwork(self._tx)
        self.db = load_dbc(cfg)
        self.t = 0.0
        self.frames_rx = 0
        self.frames_tx = 0
        self.frames_malformed = 0
        self._step_bits = 0  # on the wire since the last step, both ways (the babbler fills the rest)
        self._t_step: float | None = None
        if drive_gains is None:
            drive_gains = [position_gains(J, drive_bandwidth) for J in effective_joint_inertia(cfg)]
        self.drives: list[MockDrive] = []
        for i, j in enumerate(JOINT_NAMES):
            d = cfg.drive_for(j)
            cls = drive_profile(d.mock_profile, f"drives[{cfg.drives.index(d)}].mock_profile")
            self.drives.append(cls(d, i, self.network, kp=drive_gains[i][0], kd=drive_gains[i][1]))
        self._sample()
        self.valves = MockValveBoard(cfg, self.network, self.db, plant)
        self.imu = MockImu(cfg, self.network, self.db, plant, self.rng)
        self.grippers = MockGrippers(self.network, self.db, plant)
        self.estop = MockEstop(self.network, self.db)
        self._lock = threading.Lock()

    def drive(self, joint: str | int) -> MockDrive:
        return self.drives[joint if isinstance(joint, int) else JOINT_NAMES.index(joint)]

    def _tx(self, msg: can.Message) -> None:
        out = self.faults.filter_tx(msg)
        if out is not None:
            self.bus.send(out)
            self.frames_tx += 1
            self._step_bits += frame_bits(out.dlc)

    def service(self) -> None:
        """Process every frame received so far, without advancing time (start-up SDO, NMT);
        the drives' encoders read the plant as it is now."""
        with self._lock:
            self._sample()
            while (msg := self.bus.recv(timeout=0)) is not None:
                self._handle(msg)

    def _sample(self) -> None:
        q, qd = self.plant.joint_state()
        for d in self.drives:
            d.sample(float(q[d.index]), float(qd[d.index]))

    def _handle(self, msg: can.Message) -> None:
        self.frames_rx += 1
        self._step_bits += frame_bits(msg.dlc)
        if msg.is_error_frame or msg.is_remote_frame or self.faults.rx_blocked():
            return
        try:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        except Exception:  # a device ignores a malformed frame (canopen's own listener does too)
            self.frames_malformed += 1

    def step(self, t: float) -> None:
        """One lockstep step at time t: frames in, drives on SYNC, plant torques, frames out."""
        with self._lock:
            self.t = self.network.t = t
            self.faults.tick(t)
            while (msg := self.bus.recv(timeout=0)) is not None:
                self._handle(msg)
            self._drives_step(t)
            self.network.fire(t)  # heartbeats
            self.valves.step(t)
            self.imu.step(t)
            self.grippers.step(t)
            self.estop.step(t)
            if self._t_step is not None:
                for msg in self.faults.babble_frames(t, t - self._t_step, self._step_bits):
                    self.bus.send(msg)
            self._t_step, self._step_bits = t, 0

    def _drives_step(self, t: float) -> None:
        q, qd = self.plant.joint_state()
        tau = np.zeros(len(self.drives))
        for d in self.drives:
            d.watchdogs(t)
            d.sync_step(t, float(q[d.index]), float(qd[d.index]))
            tau[d.index] = d.torque
        self.plant.set_joint_torques(tau)

    @contextmanager
    def serve(self, poll: float = 0.002) -> Iterator[None]:
        """Answer an independent master (own Notifier thread) from a responder thread.

        Only for tests of third-party masters such as canopen's BaseNode402: the
        clock is the wall clock since entry, the plant is sampled but not stepped.
        """
        stop = threading.Event()
        t0 = time.monotonic() - self.t

        def run() -> None:
            while not stop.is_set():
                msg = self.bus.recv(timeout=poll)
                with self._lock:
                    self.t = self.network.t = time.monotonic() - t0
                    if msg is not None:
                        self._handle(msg)
                    if any(d.sync_pending for d in self.drives):
                        self._drives_step(self.t)
                    self.network.fire(self.t)

        th = threading.Thread(target=run, name="mock-can-responder", daemon=True)
        th.start()
        try:
            yield
        finally:
            stop.set()
            th.join(timeout=2.0)

    def close(self) -> None:
        self.bus.shutdown()
