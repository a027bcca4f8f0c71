"""The loop's I/O backends, picked by name from one table (as python-can's interface table).

`BACKENDS` maps a backend name to (module, class); `backend_for(name)` imports the
module and returns the class, so the hardware path never imports the mock (MuJoCo).
Adding a backend is one module whose class meets the loop's I/O interface
(`testbed.loop.interfaces.LoopIO`: start, ready, now, advance, the measurements and
commands, safety_inputs, health, the drives' fault reset, close; with `measured_state()`
if it can run without the EKF) and one line here; `testbed.mission.assembly.RunSpec`
names it.

The composition layer's cameras are here too: the drivers' camera table
(`testbed.drivers.cameras`) gets the mock's camera ("mock") when this package is
imported, so the drivers name nothing of the mock; `open_camera` is the drivers' one.
"""

from __future__ import annotations

import importlib

from testbed.drivers import cameras
from testbed.drivers.cameras import open_camera

__all__ = ["BACKENDS", "backend_for", "open_camera"]

BACKENDS: dict[str, tuple[str, str]] = {
    "mock-truth": ("testbed.backends.mock", "TruthIO"),  # direct calls on the mock plant
    "mock-bus": ("testbed.backends.mock", "BusIO"),  # the real drivers against the mock's CAN devices
    "hardware": ("testbed.backends.hardware", "HardwareIO"),  # the configured CAN interface and camera
    "replay": ("testbed.backends.replay", "ReplayIO"),  # a recording's frames, ticks and vision results
}

cameras.register("mock", "testbed.mocksim.camera_source", "MockCameraSource")


def backend_for(name: str) -> type:
    """The class of backend `name`; ValueError naming the known ones otherwise."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; known: {', '.join(BACKENDS)}")
    module, cls = BACKENDS[name]
    return getattr(importlib.import_module(module), cls)
