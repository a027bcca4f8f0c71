"""The DBC nodes (valve board, IMU, e-stop) from the master's side, for the bring-up commands.

`Bench` is what `testbed valves|imu|estop ...` talk through: the configured bus
(`cfg.can`, a Notifier thread, the monotonic clock) or, with `mock=True`, the
mock's CAN devices (`testbed.mocksim.can_devices`) on a python-can virtual bus
with the mock plant at rest, stepped in lockstep on a virtual clock in 1 ms
steps, so a 10 s watch takes about a second. Frames are decoded with the
drivers' `CanCodec`, so what a command prints is what the loop would see.
Every frame in and out can go to a CAN log (`can_log`).
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable

import can
import numpy as np

from testbed.config import TestbedConfig
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanCodec, EstopState
from testbed.messages import GyroMeasurement, ValveCommand, ValveState

STEP = 0.001  # s, the mock's lockstep step
_channels = itertools.count()


class Bench:
    """The bus to the DBC nodes and their codec; `wait(s)` returns the records that arrived."""

    def __init__(self, cfg: TestbedConfig, *, mock: bool = False, can_log: str | None = None, seed: int = 0):
        self.cfg = cfg
        self.mock = None
        self.plant = None
        self.on_step: Callable[[float], None] | None = None  # mock: called after every step (tests)
        if mock:
            # the mock (MuJoCo) only for --mock: the bench on the lab's bus imports none of it
            from testbed.mission.scenario import builtin
            from testbed.mocksim.can_devices import MockCanNetwork
            from testbed.mocksim.plant import MockPlant

            channel = f"testbed-bench-{os.getpid()}-{next(_channels)}"

            def factory() -> can.BusABC:
                return can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)

            self.plant = MockPlant(cfg, seed)
            scn = builtin("default", cfg)
            self.plant.reset(scn.q0(), scn.object_pose)
            self.mock = MockCanNetwork(cfg, factory, self.plant, seed)
            self.clock = VirtualClock()
            self.bus = CanBus(factory, cfg.can.bitrate, self.clock, log_path=can_log)
        else:
            self.clock = time.monotonic
            self.bus = CanBus.from_config(cfg, self.clock, use_notifier=True, log_path=can_log)
        self.codec = CanCodec(cfg)
        self.t0 = self.now()

    def now(self) -> float:
        return self.clock()

    @property
    def elapsed(self) -> float:
        return self.now() - self.t0

    def wait(self, seconds: float, on_frame: Callable[[can.Message], None] | None = None
             ) -> list[GyroMeasurement | ValveState | EstopState]:
        """Advance `seconds` (the virtual clock on the mock, real time on hardware); the DBC
        records that arrived meanwhile, oldest first (other frames, e.g. the drives', are skipped).
        `on_frame` sees every frame received, whatever it is."""
        out: list = []
        end = self.now() + seconds
        while self.now() < end - 1e-9:
            if self.mock is not None:
                t = self.clock.t + STEP
                self.mock.step(t)
                self.plant.step(STEP)
                self.clock.t = t
                if self.on_step is not None:
                    self.on_step(t)
            else:
                time.sleep(min(STEP, max(end - self.now(), 0.0)))
            for msg in self.bus.receive():
                if on_frame is not None:
                    on_frame(msg)
                if msg.arbitration_id in self.codec.ids:
                    rec = self.codec.decode(msg)
                    if rec is not None:
                        out.append(rec)
        return out

    def send_valves(self, on_times: list[float]) -> can.Message:
        msg = self.codec.encode_valves(ValveCommand(t=self.now(), on_times=np.asarray(on_times, float),
                                                    period=self.cfg.thrusters.pwm_period))
        self.bus.send(msg)
        return msg

    def close(self) -> None:
        self.bus.close()
        if self.mock is not None:
            self.mock.close()
