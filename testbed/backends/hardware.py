"""The physical testbed behind the loop's interface (`testbed run`).

Same drivers as on the mock (`CanNodes`: CiA 402 drives, DBC nodes), but on
the configured python-can interface (`cfg.can`: socketcan, pcan, kvaser, ...)
with a Notifier thread feeding the receive queue, stamped on the monotonic
clock; the overhead camera grabs in its own thread (`drivers.cameras`), and
the vision pipeline runs in another (`VisionThread`), so a frame's 4-13 ms of
processing never sits inside a 4 ms control tick. Results keep their capture
time; the EKF fuses them in the past.

Dry runs: with `valves_closed` every VALVE_CMD that leaves carries zero on-times, whatever
the loop asked (the board is commanded closed: the last gate before the bus); with
`camera=None` there is no camera and no vision results (encoders, IMU and the other CAN
nodes only).

Time: `now()` is the monotonic clock since start; `advance(t_next)` sleeps
until that deadline (sleep, then a short spin). A tick that ends after its
deadline is late: the loop's deadline monitor counts it.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np

from testbed.backends.remote_vision import RemoteVision
from testbed.canproto.od import Mode
from testbed.config import TestbedConfig
from testbed.drivers import bringup
from testbed.drivers.bus import CanBus
from testbed.drivers.cameras import open_camera
from testbed.drivers.canio import CanNodes
from testbed.estimation.camera_model import camera_model
from testbed.estimation.vision import VisionPipeline, VisionResult
from testbed.loop.can_io import CanLoopIO
from testbed.loop.timing import sleep_until
from testbed.messages import ValveCommand
from testbed.model.camera_geometry import FrameSource


class VisionThread:
    """Frames from a FrameSource through the pipeline in a thread; results to a bounded queue.

    The newest frame wins: the source keeps only the latest, and a full queue drops its
    oldest result (a stale pose is worth less than the next one), counted in `dropped`.
    """

    def __init__(self, cfg: TestbedConfig, source: FrameSource, *, maxsize: int = 8, camera=None):
        self.pipeline = VisionPipeline(cfg, camera)  # camera: the calibrated model (camera_model)
        self.source = source
        self.results: queue.Queue[VisionResult] = queue.Queue(maxsize)
        self.dropped = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vision", daemon=True)

    def start(self) -> VisionThread:
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self.source.read()
                if frame is None:
                    self._stop.wait(0.001)
                    continue
                res = self.pipeline.process(frame)
                try:
                    self.results.put_nowait(res)
                except queue.Full:
                    self.results.get_nowait()
                    self.dropped += 1
                    self.results.put_nowait(res)
        except BaseException as e:  # noqa: BLE001 - reported to the loop (stale vision trips)
            self.error = e

    def take(self) -> list[VisionResult]:
        out = []
        while True:
            try:
                out.append(self.results.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.source.close()


class NoVision:
    """No camera (a dry run of the bus): no frames, no results."""

    source = None

    def take(self) -> list[VisionResult]:
        return []

    def close(self) -> None:
        pass


class HardwareIO(CanLoopIO):
    """The real bus and camera on the monotonic clock; the loop's `LoopIO`."""

    name = "hardware"

    def __init__(self, cfg: TestbedConfig, camera: str | None, *, can_log: str | None = None,
                 monotonic=time.monotonic, session=None, config_dir: str | None = None,
                 reset_faults: bool = False, valves_closed: bool = False):
        self._mono = monotonic
        self.valves_closed = valves_closed
        self.reset_faults = reset_faults  # a drive found in FAULT at start-up: reset it once
        # The run's clock is the machine's monotonic clock itself: a vision node in another
        # process (`testbed vision --publish`) stamps its frames on the same clock.
        self._t0 = 0.0
        self.clock = monotonic
        bus = CanBus.from_config(cfg, self.clock, use_notifier=True, log_path=can_log)
        super().__init__(cfg, CanNodes(cfg, bus, clock=self.clock))
        # The camera stamps its frames on the run's clock (drivers.cameras maps the device's
        # own stamps onto it), so vision results need no shifting.
        if camera is None:
            self.vision = NoVision()
        elif camera == "remote":  # observations from `testbed vision --publish` over zenoh
            if session is None:
                self.nodes.close()
                raise ValueError("--camera remote needs a zenoh session")
            self.vision = RemoteVision(session, cfg.robot.name)
        else:
            try:
                source = open_camera(camera, cfg, clock=self.clock)  # as `testbed vision` opens it
            except Exception:
                self.nodes.close()
                raise
            try:
                cam = camera_model(cfg, config_dir)
            except Exception:
                self.nodes.close()
                source.close()
                raise
            self.vision = VisionThread(cfg, source, camera=cam).start()
        self.late = 0  # ticks that ended after their deadline

    def start(self, t: float) -> None:
        self.nodes.start(t, mode=Mode.CST, reset_faults=self.reset_faults)

    def now(self) -> float:
        return self.clock()

    def advance(self, t_next: float) -> None:
        deadline = int((t_next + self._t0) * 1e9)
        lateness = sleep_until(deadline, lambda: int(self._mono() * 1e9))
        if lateness > 0:
            self.late += 1

    def send_valves(self, cmd: ValveCommand) -> None:
        if self.valves_closed:
            # the last gate before the bus: whatever the loop and the safety stage asked
            cmd = ValveCommand(cmd.t, np.zeros(len(cmd.on_times)), cmd.period)
        super().send_valves(cmd)

    def vision_results(self, t: float) -> list[VisionResult]:
        return self.vision.take()

    def close(self) -> None:
        """The drives' orderly shutdown (quick stop, disable voltage, NMT pre-operational, their
        heartbeat consumer off) in real time, then vision stopped and the bus closed."""
        try:
            if any(d.started for d in self.nodes.drives.drives):
                bringup.shutdown(self)  # first: the drives watch the master's heartbeat meanwhile
        finally:
            try:
                self.vision.close()
            finally:
                self.nodes.close()
