"""The overhead camera: live capture, video files and image folders behind one interface.

Every source is a `FrameSource` (testbed.model.camera_geometry, which the
mock camera implements too): `read()` gives the newest frame not yet
returned, or None. Frames carry (index, capture time t, image).

`CameraSource` grabs in its own thread (OpenCV `VideoCapture` on a V4L2
device, a GStreamer pipeline or a device index) and keeps only the latest
frame: a slow consumer skips frames instead of working on stale ones (they
are counted in `skipped`). Capture times:

- V4L2 stamps every buffer on CLOCK_MONOTONIC (OpenCV returns it as
  CAP_PROP_POS_MSEC), the clock `time.monotonic` reads, so with the default
  clock that stamp is the capture time.
- Another backend's stamp (GStreamer's running time, a network camera's
  clock) is on its own timeline: it is mapped onto the run's clock by the
  smallest observed (grab time - latency - stamp), so the driver's frame
  spacing is kept and the fastest frame gets the configured latency.
- Without a stamp, the capture time is the grab time minus the configured
  latency (cfg.camera.latency: exposure mid-point to delivery).

`VideoFileSource` and `ImageFolderSource` replay recordings; their frame
times come from the file (CAP_PROP_POS_MSEC) or the frame rate. An image
that cannot be decoded yields a Frame with image None and the reason, so the
pipeline counts it and goes on.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from testbed.model.camera_geometry import Frame, FrameSource

__all__ = ["CameraError", "CameraSource", "Frame", "FrameSource", "ImageFolderSource",
           "VideoFileSource", "open_source", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_MAX_FAILURES = 30  # grabs in a row that fail before a live source gives up


class CameraError(Exception):
    """A source that cannot be opened or configured; the message says which and why."""


class CameraSource:
    """Live capture in a background thread, latest frame only.

    `device`: an int (device index), "/dev/videoN" (V4L2) or a GStreamer
    pipeline (a string with "!"). `exposure` is in seconds, `gain` in the
    backend's units; settings the backend refuses are listed in `warnings`.
    `capture_factory(device, api) -> VideoCapture-like` and `clock` are
    injectable for tests (a fake capture, a virtual clock).
    """

    def __init__(self, device: int | str, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, exposure: float | None = None, gain: float | None = None,
                 latency: float = 0.0, clock: Callable[[], float] = time.monotonic,
                 capture_factory: Callable | None = None, name: str | None = None):
        self.device = device
        self.name = name or f"camera:{device}"
        self.latency = float(latency)
        self._clock = clock
        self._monotonic = clock is time.monotonic
        self.api = _api_for(device)
        factory = capture_factory or cv2.VideoCapture
        try:
            self._cap = factory(device, self.api)
        except cv2.error as e:
            raise CameraError(f"{self.name}: cannot open: {e}") from None
        if self._cap is None or not self._cap.isOpened():
            raise CameraError(f"{self.name}: cannot open the device (not present, busy or no permission)")
        self.warnings: list[str] = []
        self._configure(width, height, fps, exposure, gain)
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._index = 0
        self._offset: float | None = None
        self._failures = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.grabbed = 0
        self.skipped = 0
        self.failed = 0
        self.error: str | None = None

    def _configure(self, width, height, fps, exposure, gain) -> None:
        settings = []
        if width:
            settings.append(("width", cv2.CAP_PROP_FRAME_WIDTH, float(width)))
        if height:
            settings.append(("height", cv2.CAP_PROP_FRAME_HEIGHT, float(height)))
        if fps:
            settings.append(("fps", cv2.CAP_PROP_FPS, float(fps)))
        if exposure is not None:
            # Manual exposure first. V4L2 takes exposure_time_absolute in 100 µs
            # units and auto-exposure "1" as manual; other backends take ms.
            v4l2 = self.api == cv2.CAP_V4L2
            settings.append(("auto exposure off", cv2.CAP_PROP_AUTO_EXPOSURE, 1.0 if v4l2 else 0.0))
            settings.append(("exposure", cv2.CAP_PROP_EXPOSURE, exposure * (1e4 if v4l2 else 1e3)))
        if gain is not None:
            settings.append(("gain", cv2.CAP_PROP_GAIN, float(gain)))
        for label, prop, value in settings:
            if not self._cap.set(prop, value):
                self.warnings.append(f"{self.name}: the backend refused {label} = {value:g}")
        # The calibration (and the vision's camera model) is for one image size: a camera in
        # another mode gives frames the pipeline would refuse one by one ("wrong_size").
        got = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if width and height and all(got) and got != (int(width), int(height)):
            self._cap.release()
            raise CameraError(f"{self.name}: gives {got[0]}x{got[1]} images, the config's camera is "
                              f"{int(width)}x{int(height)} (camera.width, camera.height): set the camera's "
                              "mode, or calibrate and configure that size")

    # -- grabbing -------------------------------------------------------------
    def poll(self) -> bool:
        """Grab one frame (in the caller's thread; the capture thread calls it in a loop)."""
        ok = self._cap.grab()
        t_grab = self._clock()
        img = None
        if ok:
            ok, img = self._cap.retrieve()
        if not ok or img is None:
            self.failed += 1
            self._failures += 1
            if self._failures >= _MAX_FAILURES:
                self.error = f"{self.name}: {self._failures} grabs failed in a row"
                self._stop.set()
            return False
        self._failures = 0
        frame = Frame(self._index, self._capture_time(t_grab), img, self.name, t_grab)
        self._index += 1
        self.grabbed += 1
        with self._lock:
            if self._latest is not None:
                self.skipped += 1
            self._latest = frame
        return True

    def _capture_time(self, t_grab: float) -> float:
        stamp = float(self._cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0) / 1e3
        if not (stamp > 0 and math.isfinite(stamp)):
            return t_grab - self.latency
        if self.api == cv2.CAP_V4L2 and self._monotonic:
            return stamp
        off = t_grab - self.latency - stamp
        self._offset = off if self._offset is None else min(self._offset, off)
        return stamp + self._offset

    def start(self) -> CameraSource:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.poll()

    # -- FrameSource ----------------------------------------------------------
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
        self._cap.release()

    def __enter__(self) -> CameraSource:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def _api_for(device: int | str) -> int:
    if isinstance(device, str) and "!" in device:
        return cv2.CAP_GSTREAMER
    if isinstance(device, str) and device.startswith("/dev/video"):
        return cv2.CAP_V4L2
    return cv2.CAP_ANY


class VideoFileSource:
    """Frames of a video file in order; t from the file's timeline (or index / fps)."""

    def __init__(self, path: str | Path, *, fps: float | None = None, t0: float = 0.0):
        self.path = Path(path)
        self.name = str(self.path)
        if not self.path.is_file():
            raise CameraError(f"{self.path}: no such video file")
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise CameraError(f"{self.path}: cannot open as a video (unknown or corrupt format)")
        self.fps = fps or (self._cap.get(cv2.CAP_PROP_FPS) or 0.0) or None
        self.t0 = t0
        self._index = 0
        self._done = False

    def read(self) -> Frame | None:
        if self._done:
            return None
        ok, img = self._cap.read()
        if not ok or img is None:
            self._done = True
            return None
        pos = float(self._cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0) / 1e3
        t = self.t0 + (self._index / self.fps if self.fps else pos)
        frame = Frame(self._index, t, img, self.name, t)
        self._index += 1
        return frame

    @property
    def exhausted(self) -> bool:
        return self._done

    def close(self) -> None:
        self._cap.release()
        self._done = True


class ImageFolderSource:
    """Images of a folder (sorted by name) or a list of files; t = index / fps.

    A file that cannot be decoded gives a Frame with image None and the reason.
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], *, fps: float = 1.0, t0: float = 0.0,
                 grayscale: bool = False):
        if isinstance(paths, (str, Path)):
            p = Path(paths)
            if p.is_dir():
                files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
                if not files:
                    raise CameraError(f"{p}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
            elif p.is_file():
                files = [p]
            else:
                raise CameraError(f"{p}: no such file or folder")
            self.name = str(p)
        else:
            files = [Path(f) for f in paths]
            missing = [str(f) for f in files if not f.is_file()]
            if missing:
                raise CameraError(f"{missing[0]}: no such file")
            self.name = "images"
        self.files = files
        self.fps = fps
        self.t0 = t0
        self.grayscale = grayscale
        self._index = 0

    def read(self) -> Frame | None:
        if self._index >= len(self.files):
            return None
        i = self._index
        self._index += 1
        f = self.files[i]
        t = self.t0 + i / self.fps
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE if self.grayscale else cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            return Frame(i, t, None, str(f), t, f"{f}: cannot decode the image (corrupt or not an image)")
        return Frame(i, t, np.ascontiguousarray(img), str(f), t)

    @property
    def exhausted(self) -> bool:
        return self._index >= len(self.files)

    def close(self) -> None:
        self._index = len(self.files)


def open_source(spec: str, *, fps: float | None = None, latency: float = 0.0, exposure: float | None = None,
                gain: float | None = None, size: tuple[int, int] | None = None,
                clock: Callable[[], float] = time.monotonic, capture_factory: Callable | None = None) -> FrameSource:
    """A source from a command-line spec: a device index or /dev/videoN, a GStreamer
    pipeline (contains "!"), a video file, an image file or a folder of images.

    `size` (width, height): the image size a live camera is set to, and must then give."""
    if spec.isdigit() or spec.startswith("/dev/video") or "!" in spec:
        dev: int | str = int(spec) if spec.isdigit() else spec
        width, height = size if size is not None else (None, None)
        cam = CameraSource(dev, width=width, height=height, fps=fps, exposure=exposure, gain=gain,
                           latency=latency, clock=clock, capture_factory=capture_factory)
        return cam.start()
    p = Path(spec)
    if p.is_dir() or p.suffix.lower() in IMAGE_SUFFIXES:
        return ImageFolderSource(p, fps=fps or 1.0)
    return VideoFileSource(p, fps=fps)
