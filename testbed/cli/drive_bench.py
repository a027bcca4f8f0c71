"""The CAN side alone, for the bring-up commands: the lab's bus, or the mock's on a virtual bus.

`open_bench(cfg, mock=...)` gives a `Bench`: `io` is the loop's io without camera or
estimator (`bringup.CycleIO`: on hardware the config's python-can interface with a
Notifier thread on the monotonic clock, sleeping to each tick's deadline; with `mock`
the mock's CAN devices and plant in lockstep on python-can's virtual bus, paced to real
time when a person is watching), `peer` answers start-up SDO in lockstep, `wait(s)` lets
time pass with the master silent (scan's listening window), and `close()` shuts the
drives down in order (quick stop, disable voltage, NMT pre-operational) before the bus
closes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from testbed.backends import backend_for
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers import bringup
from testbed.drivers.bus import CanBus, monotonic_clock
from testbed.drivers.canio import CanNodes
from testbed.drivers.drive_setup import INCREMENTAL
from testbed.loop.can_io import CanLoopIO
from testbed.loop.realtime import PacedIO
from testbed.loop.timing import sleep_until


class HardwareBench(CanLoopIO):
    """The lab's bus (cfg.can) without camera: the bring-up commands' io on hardware."""

    name = "bench"

    def __init__(self, cfg: TestbedConfig, can_log: str | Path | None = None):
        self.clock = monotonic_clock
        bus = CanBus.from_config(cfg, self.clock, use_notifier=True, log_path=can_log)
        super().__init__(cfg, CanNodes(cfg, bus, clock=self.clock))

    def now(self) -> float:
        return self.clock()

    def advance(self, t_next: float) -> None:
        sleep_until(int(t_next * 1e9), lambda: int(self.clock() * 1e9))

    def close(self) -> None:
        self.nodes.close()


@dataclass
class Bench:
    io: bringup.CycleIO
    peer: Callable[[], None] | None
    mock: object | None  # the MockCanNetwork, with --mock
    _closer: Callable[[], None]

    @property
    def nodes(self) -> CanNodes:
        return self.io.nodes

    def wait(self, seconds: float) -> None:
        """Let `seconds` pass with the master sending nothing."""
        dt = 1.0 / self.nodes.cfg.rates.joint_loop
        t_end = self.io.now() + seconds
        while self.io.now() < t_end - 1e-9:
            self.io.advance(self.io.now() + dt)

    def close(self) -> list[str]:
        """The drives' orderly shutdown (when started), then the bus; what the shutdown did."""
        log: list[str] = []
        try:
            if any(d.started for d in self.nodes.drives.drives):
                log = bringup.shutdown(self.io, self.peer)
        finally:
            self._closer()
        return log


def open_bench(cfg: TestbedConfig, *, mock: bool, can_log: str | Path | None = None, realtime: bool = False,
               seed: int = 0, mock_homed: bool = False) -> Bench:
    """The bench on the lab's bus, or (`mock`) on the mock's devices at the default scenario's
    pose. `mock_homed`: the mock's incremental axes are homed on their current position
    first (a mock lives for one command, so `testbed home` cannot have run before it).
    Raises ValueError / OSError / can.CanError when the bus cannot be opened."""
    if not mock:
        hw = HardwareBench(cfg, can_log)
        return Bench(hw, None, None, hw.close)
    # the mock (MuJoCo) only for --mock: the bench on the lab's bus imports none of it
    from testbed.mission.scenario import load_scenario  # noqa: PLC0415
    from testbed.mocksim.plant import MockPlant  # noqa: PLC0415

    scen = load_scenario("default", cfg)
    plant = MockPlant(cfg, seed=seed)
    plant.reset(scen.q0(), scen.object_pose)
    busio = backend_for("mock-bus")(cfg, plant, seed, can_log=can_log)
    for d in busio.mock.drives:  # powered on now that the master listens: their boot-ups are heard
        d.power_on()
    io = PacedIO(busio, 1.0) if realtime else busio
    bench = Bench(io, busio.mock.service, busio.mock, lambda: (busio.nodes.close(), busio.mock.close()))
    if mock_homed:
        joints = [d.joint for d in cfg.drives if d.homing.mode in INCREMENTAL]
        if joints:
            q, _ = plant.joint_state()
            _home_now(bench, {j: float(q[JOINT_NAMES.index(j)]) for j in joints})
    return bench


def _home_now(bench: Bench, offsets: dict[str, float]) -> None:
    nodes = bench.nodes
    nodes.start(bench.io.now(), peer=bench.peer, require_homed=False, homing_offsets=offsets)
    bringup.wait_enabled(bench.io)
    bringup.home(bench.io, list(offsets))
    bringup.shutdown(bench.io, bench.peer)
