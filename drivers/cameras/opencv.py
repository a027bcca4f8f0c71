"""The OpenCV backend: V4L2/UVC devices, a device index, or a GStreamer pipeline.

Settings go through `VideoCapture.set` in the order a UVC camera needs them
(the FOURCC first: it picks the mode list, e.g. MJPG for 1280×1024 at 60 fps on
USB 2; then the size, the frame rate, the buffer count, manual exposure,
gain), and each is read back: what the camera did not take is a `Setting`
with the value asked and the value got. V4L2 takes exposure_time_absolute in
100 µs units and auto-exposure 1 for manual; other OpenCV backends take ms.

V4L2 stamps every buffer on CLOCK_MONOTONIC (OpenCV returns it as
CAP_PROP_POS_MSEC), the clock `time.monotonic` reads: with the default clock
that stamp is used as is (minus the latency); another backend's stamp is on
a clock of its own and is mapped (`base.CaptureClock`).

The `opencv-python-headless` wheel is built without GStreamer: a pipeline
spec (one with "!") then never opens, and the error says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np

from testbed.drivers.cameras.base import CameraError, CameraSettings, Setting, ThreadedCamera, close_enough


def fourcc_text(code: float) -> str:
    n = int(code)
    return "".join(chr((n >> (8 * i)) & 0xFF) for i in range(4)).strip("\0") if n > 0 else ""


def api_for(device: int | str) -> int:
    if isinstance(device, str) and "!" in device:
        return cv2.CAP_GSTREAMER
    if isinstance(device, str) and device.startswith("/dev/video"):
        return cv2.CAP_V4L2
    return cv2.CAP_ANY


def has_gstreamer() -> bool:
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GStreamer:"):
            return "YES" in line
    return False


class OpenCVCamera(ThreadedCamera):
    """Live capture through `cv2.VideoCapture`, latest frame only (`ThreadedCamera`).

    `capture_factory(device, api) -> VideoCapture-like` and `clock` are injectable
    for tests (a fake capture, a virtual clock).
    """

    backend = "opencv"

    def __init__(self, device: int | str, settings: CameraSettings = CameraSettings(), *,
                 clock: Callable[[], float] = time.monotonic, capture_factory: Callable | None = None,
                 name: str | None = None):
        self.device = device
        self.api = api_for(device)
        super().__init__(name or f"camera:{device}", settings, clock,
                         stamps_on_run_clock=self.api == cv2.CAP_V4L2 and clock is time.monotonic)
        factory = capture_factory or cv2.VideoCapture
        try:
            self._cap = factory(device, self.api)
        except cv2.error as e:
            raise CameraError(f"{self.name}: cannot open: {e}") from None
        if self._cap is None or not self._cap.isOpened():
            if self.api == cv2.CAP_GSTREAMER and capture_factory is None and not has_gstreamer():
                raise CameraError(f"{self.name}: this OpenCV is built without GStreamer (the "
                                  "opencv-python-headless wheel is): use the genicam backend "
                                  "(pip install .[genicam]) or an OpenCV built with GStreamer")
            raise CameraError(f"{self.name}: cannot open the device (not present, busy or no permission)")
        self._configure(settings)

    @classmethod
    def open(cls, device: str, cfg, *, clock: Callable[[], float] = time.monotonic,
             capture_factory: Callable | None = None, **_: object) -> OpenCVCamera:
        dev: int | str = int(device) if device.isdigit() else device
        return cls(dev, CameraSettings.from_config(cfg.camera), clock=clock, capture_factory=capture_factory)

    def _set(self, name: str, prop: int, value: float, asked: object = None, shown=None) -> None:
        """Set one property and read it back; `shown` turns the device's value into the asked unit."""
        asked = value if asked is None else asked
        ok = bool(self._cap.set(prop, value))
        raw = float(self._cap.get(prop) or 0.0)
        got = (shown(raw) if shown else raw) if raw else None
        if not ok:
            self.settings.append(Setting(name, asked, got, False, "the backend refused it"))
        elif got is None:
            self.settings.append(Setting(name, asked, None, True, "not read back"))
        else:
            self.settings.append(Setting(name, asked, got, close_enough(asked, got)))

    def _configure(self, s: CameraSettings) -> None:
        v4l2 = self.api == cv2.CAP_V4L2
        if s.fourcc:
            self._set("fourcc", cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter_fourcc(*s.fourcc.ljust(4)[:4])),
                      s.fourcc, fourcc_text)
        if s.width:
            self._set("width", cv2.CAP_PROP_FRAME_WIDTH, float(s.width), s.width, int)
        if s.height:
            self._set("height", cv2.CAP_PROP_FRAME_HEIGHT, float(s.height), s.height, int)
        if s.fps:
            self._set("fps", cv2.CAP_PROP_FPS, float(s.fps))
        if s.buffers:
            self._set("buffers", cv2.CAP_PROP_BUFFERSIZE, float(s.buffers), s.buffers, int)
        if s.exposure is not None:
            # Manual exposure first: V4L2's auto-exposure menu 1 is manual; other backends take 0.
            manual = 1.0 if v4l2 else 0.0
            self._set("auto exposure", cv2.CAP_PROP_AUTO_EXPOSURE, manual, "manual",
                      lambda raw: "manual" if raw == manual else f"mode {raw:g}")
            unit = 1e4 if v4l2 else 1e3
            self._set("exposure", cv2.CAP_PROP_EXPOSURE, s.exposure * unit, s.exposure, lambda raw: raw / unit)
        if s.gain is not None:
            self._set("gain", cv2.CAP_PROP_GAIN, float(s.gain))
        if s.trigger != "off":
            self.settings.append(Setting("trigger", s.trigger, "off", False,
                                         "OpenCV has no trigger control: use the genicam backend"))
        # The calibration (and the vision's camera model) is for one image size: a camera in
        # another mode gives frames the pipeline would refuse one by one ("wrong_size").
        got = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if s.width and s.height and all(got) and got != (int(s.width), int(s.height)):
            self._cap.release()
            raise CameraError(f"{self.name}: gives {got[0]}x{got[1]} images, the config's camera is "
                              f"{int(s.width)}x{int(s.height)} (camera.width, camera.height): set the camera's "
                              "mode, or calibrate and configure that size")

    def _grab(self) -> tuple[np.ndarray | None, float | None]:
        if not self._cap.grab():
            return None, None
        ok, img = self._cap.retrieve()
        if not ok or img is None:
            return None, None
        stamp = float(self._cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0) / 1e3
        return img, stamp or None

    def _release(self) -> None:
        self._cap.release()

    def info(self) -> dict:
        g = self._cap.get
        try:
            api = self._cap.getBackendName()
        except (cv2.error, AttributeError):
            api = "?"
        return {"backend": self.backend, "device": str(self.device), "api": api,
                "size": [int(g(cv2.CAP_PROP_FRAME_WIDTH)), int(g(cv2.CAP_PROP_FRAME_HEIGHT))],
                "fps": float(g(cv2.CAP_PROP_FPS)), "fourcc": fourcc_text(g(cv2.CAP_PROP_FOURCC)),
                "exposure_raw": float(g(cv2.CAP_PROP_EXPOSURE)), "gain": float(g(cv2.CAP_PROP_GAIN)),
                "buffers": int(g(cv2.CAP_PROP_BUFFERSIZE)), "latency_s": self.latency,
                "modes": "OpenCV cannot list them: `v4l2-ctl -d DEVICE --list-formats-ext`"}
