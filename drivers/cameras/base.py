"""What every camera backend is: the `Camera` contract, its settings, and the capture clock.

A backend (OpenCV, GenICam, a video file, an image folder, the mock) is one
class meeting `Camera`: a `FrameSource` (`read()`, `exhausted`, `close()`;
testbed.model.camera_geometry) that also says what it is (`info()`) and
what became of each setting it was asked for (`settings`: the value asked
and the value the device took). Live backends grab in their own thread and
keep only the newest frame (`ThreadedCamera`).

Capture time (`CaptureClock`): every frame's `t` is the mid-exposure time on
the run's clock,

    t = stamp − latency        latency = exposure / 2 + transfer (cfg.camera.latency)

where `stamp` is the device's time stamp (GenICam), the driver's buffer time
(V4L2: CLOCK_MONOTONIC, the clock `time.monotonic` reads), or the time the
frame reached us when the source gives neither. A stamp on a clock of its
own (a camera's tick counter, GStreamer's running time) is first mapped
onto the run's clock by the smallest observed (arrival − stamp): the fastest
frame is taken to have arrived at once, and the device's frame spacing is kept.
docs/bring-up.md says how to measure the latency (an LED, or a stopwatch).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from testbed.drivers.stamps import StampMap, usable
from testbed.model.camera_geometry import Frame, FrameSource

__all__ = ["Camera", "CameraError", "CameraSettings", "CaptureClock", "Frame", "FrameSource", "Setting",
           "ThreadedCamera", "refused_lines"]

MAX_FAILURES = 30  # grabs in a row that fail before a live source gives up


class CameraError(Exception):
    """A source that cannot be opened or configured; the message says which and why."""


@dataclass(frozen=True)
class CameraSettings:
    """What a camera is asked for (cfg.camera's capture keys); None leaves the device's own."""

    width: int | None = None
    height: int | None = None
    fps: float | None = None
    exposure: float | None = None  # s; None (or 0 in the config): the camera's auto exposure
    gain: float | None = None  # the backend's units (GenICam: dB; V4L2: the driver's raw value)
    fourcc: str | None = None  # OpenCV/V4L2 pixel format, e.g. "MJPG", "YUYV"
    buffers: int | None = None  # driver buffers (V4L2 queue length, GenTL announced buffers)
    pixel_format: str | None = None  # GenICam PixelFormat, e.g. "Mono8"
    trigger: str = "off"  # "off" (free run) or a GenICam TriggerSource ("Line0", "Software")
    latency: float = 0.0  # s, mid-exposure to the stamp (see the module docstring)
    cti: str | None = None  # GenTL producer file for the GenICam backend

    @classmethod
    def from_config(cls, cam) -> CameraSettings:
        """From a `CameraConfig` (cfg.camera)."""
        return cls(width=int(cam.width), height=int(cam.height), fps=float(cam.fps),
                   exposure=float(cam.exposure) if cam.exposure > 0 else None, gain=cam.gain,
                   fourcc=cam.fourcc, buffers=cam.buffers, pixel_format=cam.pixel_format,
                   trigger=cam.trigger, latency=float(cam.latency), cti=cam.genicam_cti)


@dataclass(frozen=True)
class Setting:
    """One setting: what was asked, what the device reports now, and whether it took it."""

    name: str
    asked: object
    got: object
    accepted: bool
    note: str = ""

    def describe(self, camera: str) -> str:
        def fmt(v: object) -> str:
            return f"{v:g}" if isinstance(v, float) else ("?" if v is None else str(v))

        tail = f" ({self.note})" if self.note else ""
        return f"{camera}: {self.name}: asked {fmt(self.asked)}, got {fmt(self.got)}{tail}"


def close_enough(asked: object, got: object, rel: float = 0.01) -> bool:
    """A read-back that matches what was asked (numbers within `rel`, text exactly)."""
    if isinstance(asked, int | float) and isinstance(got, int | float):
        return math.isfinite(got) and abs(got - asked) <= rel * max(abs(asked), 1e-12)
    return str(asked).lower() == str(got).lower()


def refused_lines(camera: FrameSource) -> list[str]:
    """One line per setting the camera did not take (asked vs got); none for sources without settings."""
    name = getattr(camera, "name", "camera")
    return [s.describe(name) for s in getattr(camera, "settings", []) if not s.accepted]


@runtime_checkable
class Camera(FrameSource, Protocol):
    """The contract of a camera backend (a FrameSource that also describes itself).

    `settings`: one `Setting` per value asked for; `info()`: backend, device,
    the modes it offers where it can list them, and its current settings;
    `start()`: begin delivering (a live camera starts its capture thread).
    """

    backend: str
    settings: list[Setting]

    def info(self) -> dict: ...

    def start(self) -> Camera: ...


class CaptureClock:
    """Frame stamps to capture times on the run's clock (see the module docstring)."""

    def __init__(self, latency: float, stamps_on_run_clock: bool = False):
        self.latency = float(latency)
        self.same_clock = stamps_on_run_clock
        self._map = StampMap()

    @property
    def offset(self) -> float | None:
        """Run clock − device clock, the smallest delay seen (None before a device stamp)."""
        return self._map.offset

    def capture_time(self, t_arrival: float, stamp: float | None) -> float:
        if not usable(stamp):
            return t_arrival - self.latency
        if self.same_clock:
            return stamp - self.latency
        return self._map.map(t_arrival, stamp) - self.latency


class ThreadedCamera:
    """Live capture in a background thread, latest frame only; a backend implements `_grab()`.

    `_grab()` returns (image or None, stamp in s or None); `poll()` grabs once in the
    caller's thread (tests drive it so, with an injected clock). MAX_FAILURES failed
    grabs in a row stop the thread, with `error` saying so.
    """

    backend = "?"

    def __init__(self, name: str, settings: CameraSettings, clock: Callable[[], float],
                 stamps_on_run_clock: bool = False):
        self.name = name
        self.requested = settings
        self.settings: list[Setting] = []
        self._clock = clock
        self.stamps = CaptureClock(settings.latency, stamps_on_run_clock)
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._index = 0
        self._failures = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.grabbed = 0
        self.skipped = 0
        self.failed = 0
        self.error: str | None = None

    @property
    def latency(self) -> float:
        return self.stamps.latency

    def _grab(self) -> tuple[np.ndarray | None, float | None]:
        raise NotImplementedError

    def _release(self) -> None:
        raise NotImplementedError

    def poll(self) -> bool:
        """Grab one frame (the capture thread calls this in a loop)."""
        try:
            img, stamp = self._grab()
        except CameraError as e:
            img, stamp = None, None
            self.error = str(e)
        t_arrival = self._clock()
        if img is None:
            self.failed += 1
            self._failures += 1
            if self._failures >= MAX_FAILURES:
                self.error = f"{self.name}: {self._failures} grabs failed in a row"
                self._stop.set()
            return False
        self._failures = 0
        frame = Frame(self._index, self.stamps.capture_time(t_arrival, stamp), img, self.name, t_arrival)
        self._index += 1
        self.grabbed += 1
        with self._lock:
            if self._latest is not None:
                self.skipped += 1
            self._latest = frame
        return True

    def start(self):
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.poll()

    def read(self) -> Frame | None:
        with self._lock:
            f, self._latest = self._latest, None
        return f

    @property
    def exhausted(self) -> bool:
        return self.error is not None and self._latest is None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._release()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
