"""The GenICam backend: any GenTL producer (.cti) through `harvesters` (`pip install .[genicam]`).

Basler, FLIR, Allied Vision, Matrix Vision... each ship a GenTL producer; give
its file as cfg.camera.genicam_cti (or put its folder on GENICAM_GENTL64_PATH,
the standard search path). The device spec after "genicam:" picks the
camera: a serial number, a device id, or an index in the producer's list
(default 0).

Settings are the SFNC features: PixelFormat, Width, Height,
AcquisitionFrameRate (with AcquisitionFrameRateEnable where the camera has
it), ExposureAuto Off + ExposureTime (µs), GainAuto Off + Gain (dB),
TriggerMode / TriggerSource, and the number of announced buffers. Each is
read back; a feature the camera lacks, refuses or clamps is a `Setting`
with the value asked and the value got.

Time: the buffer's device time stamp (GenTL's TIMESTAMP_NS, or TIMESTAMP
over the producer's tick frequency) is on the camera's clock; it is mapped
onto the run's clock by the smallest observed delay (`base.CaptureClock`),
then the configured latency is subtracted. A producer without time stamps
gives the arrival time minus the latency.

Images: Mono8 as is; Mono10/12/16 scaled to 8 bits; RGB/BGR(a)8 and Bayer
8-bit converted to grey (the marker pipeline works on grey).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from testbed.drivers.cameras.base import CameraError, CameraSettings, Setting, ThreadedCamera, close_enough

FETCH_TIMEOUT = 1.0  # s a grab waits for a buffer (a triggered camera may wait longer: it retries)

_TO_GREY = {"RGB8": cv2.COLOR_RGB2GRAY, "BGR8": cv2.COLOR_BGR2GRAY, "RGBa8": cv2.COLOR_RGBA2GRAY,
            "BGRa8": cv2.COLOR_BGRA2GRAY, "BayerRG8": cv2.COLOR_BayerRG2GRAY,
            "BayerGB8": cv2.COLOR_BayerGB2GRAY, "BayerGR8": cv2.COLOR_BayerGR2GRAY,
            "BayerBG8": cv2.COLOR_BayerBG2GRAY}
_BITS = {"Mono10": 10, "Mono12": 12, "Mono14": 14, "Mono16": 16}


def find_producer(cti: str | None) -> str:
    """The GenTL producer file: `cti`, else the first .cti on GENICAM_GENTL64_PATH."""
    if cti:
        if not Path(cti).is_file():
            raise CameraError(f"camera.genicam_cti {cti}: no such GenTL producer file")
        return cti
    for folder in os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep):
        if folder and Path(folder).is_dir():
            found = sorted(Path(folder).glob("*.cti"))
            if found:
                return str(found[0])
    raise CameraError("no GenTL producer: set camera.genicam_cti to the camera maker's .cti file "
                      "(or put its folder on GENICAM_GENTL64_PATH)")


def _info(device_info, key: str) -> object:
    """One field of a producer's device info; None where the producer does not give it."""
    try:
        return getattr(device_info, key, None)
    except Exception:  # noqa: BLE001 - GenTL's NotAvailableException for an optional field
        return None


def to_grey(data: np.ndarray, width: int, height: int, fmt: str) -> np.ndarray:
    """The buffer's first component as an 8-bit grey image (height, width)."""
    if fmt in _BITS:
        img = data.reshape(height, width).astype(np.uint16)
        return (img >> (_BITS[fmt] - 8)).astype(np.uint8)
    if fmt in _TO_GREY:
        channels = {"RGB8": 3, "BGR8": 3, "RGBa8": 4, "BGRa8": 4}.get(fmt, 1)
        img = data.reshape(height, width, channels) if channels > 1 else data.reshape(height, width)
        return cv2.cvtColor(np.ascontiguousarray(img), _TO_GREY[fmt])
    if fmt == "Mono8":
        return data.reshape(height, width).copy()
    raise CameraError(f"pixel format {fmt} is not handled (use Mono8, Mono10/12/16, RGB8, BGR8 or Bayer*8: "
                      "camera.pixel_format)")


class GenICamCamera(ThreadedCamera):
    """A GenICam camera through harvesters' `ImageAcquirer`, latest frame only (`ThreadedCamera`)."""

    backend = "genicam"

    def __init__(self, device: str = "", settings: CameraSettings = CameraSettings(), *,
                 clock: Callable[[], float] = time.monotonic, harvester_factory: Callable | None = None):
        try:
            from harvesters.core import Harvester  # the optional genicam extra
        except ImportError:
            raise CameraError("the genicam backend needs harvesters: pip install .[genicam]") from None
        super().__init__(f"genicam:{device or 0}", settings, clock)
        self.device = device
        self.producer = find_producer(settings.cti)
        self._h = (harvester_factory or Harvester)()
        self._ia = None
        try:
            self._h.add_file(self.producer)
            self._h.update()
            infos = self._h.device_info_list
            if not infos:
                raise CameraError(f"{self.name}: the producer {self.producer} lists no camera")
            index = self._search_key(device, infos)
            self.device_info = {k: _info(infos[index], k) for k in ("vendor", "model", "serial_number", "id_")}
            self._ia = self._h.create(index)
            self.node_map = self._ia.remote_device.node_map
            self._configure(settings)
            self._ia.start()
        except CameraError:
            self._release()
            raise
        except Exception as e:  # noqa: BLE001 - GenTL/GenApi errors: one line, no traceback
            self._release()
            raise CameraError(f"{self.name}: {type(e).__name__}: {e}") from None

    @classmethod
    def open(cls, device: str, cfg, *, clock: Callable[[], float] = time.monotonic,
             harvester_factory: Callable | None = None, **_: object) -> GenICamCamera:
        return cls(device, CameraSettings.from_config(cfg.camera), clock=clock, harvester_factory=harvester_factory)

    def _search_key(self, device: str, infos) -> int:
        """The index of the camera `device` names (serial number, device id, user name or index)."""
        if not device:
            return 0
        for key in ("serial_number", "id_", "user_defined_name"):
            for k, i in enumerate(infos):
                if str(_info(i, key) or "") == device:
                    return k
        if device.isdigit() and int(device) < len(infos):
            return int(device)
        listed = ", ".join(f"{_info(i, 'serial_number')} ({_info(i, 'model')})" for i in infos)
        raise CameraError(f"{self.name}: no camera with serial, id or index {device!r}; the producer lists "
                          f"{listed}")

    # -- settings -------------------------------------------------------------
    def _node(self, name: str):
        nm = self.node_map
        return getattr(nm, name) if nm.has_node(name) else None

    def _feature(self, feature: str, value: object, *, label: str | None = None, asked: object = None,
                 shown: Callable = lambda v: v) -> bool:
        """Set one feature and read it back into `settings`; True if it took the value."""
        label = label or feature
        asked = value if asked is None else asked
        node = self._node(feature)
        if node is None:
            self.settings.append(Setting(label, asked, None, False, f"the camera has no {feature}"))
            return False
        try:
            node.value = value
        except Exception as e:  # noqa: BLE001 - read-only, out of range, locked: reported, not raised
            got = self._read(node, shown)
            self.settings.append(Setting(label, asked, got, False, f"{feature}: {type(e).__name__}"))
            return False
        got = self._read(node, shown)
        ok = close_enough(asked, got)
        self.settings.append(Setting(label, asked, got, ok, "" if ok else "clamped by the camera"))
        return ok

    @staticmethod
    def _read(node, shown: Callable) -> object:
        try:
            return shown(node.value)
        except Exception:  # noqa: BLE001 - a write-only or unavailable feature
            return None

    def _quiet(self, feature: str, value: object) -> None:
        """An enabling feature (ExposureAuto Off...): set where present, not itself reported."""
        node = self._node(feature)
        if node is not None:
            try:
                node.value = value
            except Exception:  # noqa: BLE001 - what it enables is read back and reported
                pass

    def _configure(self, s: CameraSettings) -> None:
        if s.pixel_format:
            self._feature("PixelFormat", s.pixel_format, label="pixel_format")
        if s.width:
            self._feature("Width", int(s.width), label="width")
        if s.height:
            self._feature("Height", int(s.height), label="height")
        if s.fps:
            self._quiet("AcquisitionFrameRateEnable", True)
            self._feature("AcquisitionFrameRate", float(s.fps), label="fps")
        if s.exposure is not None:
            self._quiet("ExposureAuto", "Off")
            self._feature("ExposureTime", s.exposure * 1e6, label="exposure", asked=s.exposure,
                          shown=lambda us: us * 1e-6)
        if s.gain is not None:
            self._quiet("GainAuto", "Off")
            self._feature("Gain", float(s.gain), label="gain")
        if s.trigger != "off":
            self._quiet("TriggerSelector", "FrameStart")
            if self._feature("TriggerMode", "On", label="trigger mode"):
                self._feature("TriggerSource", s.trigger, label="trigger source")
        elif self._node("TriggerMode") is not None:
            self._quiet("TriggerMode", "Off")
        if s.buffers:
            try:
                self._ia.num_buffers = int(s.buffers)
                got = int(self._ia.num_buffers)
            except Exception:  # noqa: BLE001
                got = None
            self.settings.append(Setting("buffers", int(s.buffers), got, got == int(s.buffers)))
        w, h = self._read(self._node("Width"), int), self._read(self._node("Height"), int)
        if s.width and s.height and w and h and (w, h) != (int(s.width), int(s.height)):
            raise CameraError(f"{self.name}: gives {w}x{h} images, the config's camera is {int(s.width)}x"
                              f"{int(s.height)} (camera.width, camera.height): set the camera's mode, or "
                              "calibrate and configure that size")

    # -- grabbing -------------------------------------------------------------
    def _grab(self) -> tuple[np.ndarray | None, float | None]:
        try:
            buf = self._ia.try_fetch(timeout=FETCH_TIMEOUT)
        except Exception as e:  # noqa: BLE001 - a lost camera: counted as a failed grab
            raise CameraError(f"{self.name}: fetch: {type(e).__name__}: {e}") from None
        if buf is None:
            return None, None
        with buf:
            c = buf.payload.components[0]
            img = to_grey(np.asarray(c.data), int(c.width), int(c.height), str(c.data_format))
            try:
                ticks, freq = int(buf.timestamp), int(buf.timestamp_frequency)
            except Exception:  # noqa: BLE001 - producers without time stamps
                ticks, freq = 0, 0
        return img, (ticks / freq if ticks > 0 and freq > 0 else None)

    def _release(self) -> None:
        try:
            if self._ia is not None:
                if self._ia.is_acquiring():
                    self._ia.stop()
                self._ia.destroy()
                self._ia = None
        finally:
            self._h.reset()

    def info(self) -> dict:
        def val(name: str) -> object:
            node = self._node(name)
            return self._read(node, lambda v: v) if node is not None else None

        pf = self._node("PixelFormat")
        modes = {"pixel_formats": list(getattr(pf, "symbolics", ())) if pf is not None else []}
        for name in ("Width", "Height"):
            node = self._node(name)
            if node is not None:
                modes[name.lower()] = [int(node.min), int(node.max)]
        return {"backend": self.backend, "device": self.device or "0", "producer": self.producer,
                "model": self.device_info["model"], "vendor": self.device_info["vendor"],
                "serial": self.device_info["serial_number"], "size": [val("Width"), val("Height")],
                "pixel_format": val("PixelFormat"), "fps": val("AcquisitionFrameRate"),
                "exposure_s": (val("ExposureTime") or 0) * 1e-6 or None, "gain": val("Gain"),
                "trigger_mode": val("TriggerMode"), "buffers": self._ia.num_buffers,
                "latency_s": self.latency, "modes": modes}
