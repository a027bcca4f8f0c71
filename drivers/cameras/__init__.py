"""Camera backends, picked by name from one table (as python-can's interface table).

`BACKENDS` maps a backend name to (module, class); adding a backend is one
module meeting `base.Camera` and one line here, or a `register(name, module,
class)` call from outside the drivers (the composition layer, testbed.backends,
adds the mock's camera this way). Modules are imported when their backend is
opened, so an optional one (genicam: harvesters) costs nothing unless used.

A camera spec (`testbed run --camera`, `testbed vision --source`,
`testbed camera ... --camera`) is `BACKEND:DEVICE` or, without a backend
name, inferred: a device index, /dev/videoN or a GStreamer pipeline (with
"!") is opencv; a folder or an image file is images; another file is video.
`open_camera(spec, cfg)` opens it with the config's camera settings
(cfg.camera) and starts it: `testbed run` and `testbed vision` both open
their camera here, so both run the camera the same way.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from pathlib import Path

from testbed.drivers.cameras.base import (
    Camera,
    CameraError,
    CameraSettings,
    CaptureClock,
    Frame,
    FrameSource,
    Setting,
    refused_lines,
)
from testbed.drivers.cameras.files import IMAGE_SUFFIXES

__all__ = ["BACKENDS", "Camera", "CameraError", "CameraSettings", "CaptureClock", "Frame", "FrameSource",
           "IMAGE_SUFFIXES", "Setting", "backend_class", "open_camera", "parse_spec", "refused_lines", "register"]

BACKENDS: dict[str, tuple[str, str]] = {
    "opencv": ("testbed.drivers.cameras.opencv", "OpenCVCamera"),
    "genicam": ("testbed.drivers.cameras.genicam", "GenICamCamera"),
    "video": ("testbed.drivers.cameras.files", "VideoFileSource"),
    "images": ("testbed.drivers.cameras.files", "ImageFolderSource"),
    "playback": ("testbed.drivers.cameras.playback", "PlaybackCamera"),
}


def register(name: str, module: str, cls: str) -> None:
    """Add a backend to the table: `module`.`cls` meets `base.Camera`, imported when opened."""
    BACKENDS[name] = (module, cls)


def parse_spec(spec: str) -> tuple[str, str]:
    """(backend, device) of a camera spec; see the module docstring."""
    name, sep, rest = spec.partition(":")
    if sep and name in BACKENDS:
        return name, rest
    if spec in BACKENDS:
        return spec, ""
    if spec.isdigit() or spec.startswith("/dev/video") or "!" in spec:
        return "opencv", spec
    p = Path(spec)
    if p.is_dir() or p.suffix.lower() in IMAGE_SUFFIXES:
        return "images", spec
    return "video", spec


def backend_class(name: str) -> type:
    if name not in BACKENDS:
        raise CameraError(f"unknown camera backend {name!r}; known: {', '.join(BACKENDS)}")
    module, cls = BACKENDS[name]
    return getattr(importlib.import_module(module), cls)


def open_camera(spec: str, cfg, *, clock: Callable[[], float] = time.monotonic, start: bool = True,
                **options: object) -> Camera:
    """The camera `spec` names, set up from cfg.camera, started (a live one grabs in its thread).

    `options` go to the backend's `open` (fps of a recording, a capture factory in tests,
    the mock's scene)."""
    name, device = parse_spec(spec)
    cam = backend_class(name).open(device, cfg, clock=clock, **options)
    return cam.start() if start else cam
