"""The GenICam backend against a real GenTL producer that needs no hardware: viky.cti, the
software producer the `genicam` package (harvesters' dependency) ships. Viky offers Width,
Height, PixelFormat (RGBa8, Mono8) and AcquisitionFrameRate, and no ExposureTime, Gain,
TriggerMode or buffer time stamps: so what it lacks is reported, not raised, and capture
times fall back to the arrival time minus the latency."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from testbed.config import default_config, with_overrides
from testbed.drivers.cameras import CameraError, open_camera, refused_lines

genicam = pytest.importorskip("genicam", reason="the genicam extra is not installed (pip install .[genicam])")
pytest.importorskip("harvesters.core")
VIKY = str(Path(genicam.__file__).parent / "viky.cti")


def _cfg(**camera):
    base = {"genicam_cti": VIKY, "width": 640, "height": 480, "fps": 50.0, "exposure": 0.004, "gain": 2.0,
            "pixel_format": "Mono8", "trigger": "Line0", "buffers": 4, "latency": 0.010}
    return with_overrides(default_config(), camera=base | camera)


def test_a_viky_camera_runs_at_the_asked_mode_and_reports_what_it_lacks():
    clock = iter(np.arange(100.0, 200.0, 0.5)).__next__
    cam = open_camera("genicam:1", _cfg(), clock=clock, start=False)  # serial number 1: VikyTL_DEV_green
    try:
        assert refused_lines(cam) == [
            "genicam:1: exposure: asked 0.004, got ? (the camera has no ExposureTime)",
            "genicam:1: gain: asked 2, got ? (the camera has no Gain)",
            "genicam:1: trigger mode: asked On, got ? (the camera has no TriggerMode)"]
        took = {s.name: s.got for s in cam.settings if s.accepted}
        assert took == {"pixel_format": "Mono8", "width": 640, "height": 480, "fps": 50.0, "buffers": 4}
        assert cam.poll() and cam.poll()
        f = cam.read()
        assert f.image.shape == (480, 640) and f.image.dtype == np.uint8
        assert f.index == 1 and f.t == pytest.approx(100.5 - 0.010)  # no device stamp: arrival − latency
        info = cam.info()
        assert info["backend"] == "genicam" and info["model"] == "Viky" and info["serial"] == "1"
        assert info["modes"]["pixel_formats"] == ["RGBa8", "Mono8"] and info["size"] == [640, 480]
    finally:
        cam.close()


def test_colour_frames_become_grey_and_the_capture_thread_delivers():
    cam = open_camera("genicam", _cfg(pixel_format="RGBa8", trigger="off", exposure=0.0, gain=None))
    try:
        assert refused_lines(cam) == []
        import time

        deadline = time.monotonic() + 10.0
        while (f := cam.read()) is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert f is not None and f.image.shape == (480, 640) and f.image.ndim == 2
    finally:
        cam.close()
    assert cam.grabbed >= 1 and cam.error is None


def test_unknown_cameras_and_producers_are_one_line_errors(tmp_path):
    with pytest.raises(CameraError, match=r"^genicam:serial-9: no camera with serial, id or index 'serial-9'; "
                                          r"the producer lists 0 \(Viky\), 1 \(Viky\), 2 \(Viky\)$"):
        open_camera("genicam:serial-9", _cfg())
    with pytest.raises(CameraError, match=r"camera.genicam_cti .*nothing.cti: no such GenTL producer file"):
        open_camera("genicam", _cfg(genicam_cti=str(tmp_path / "nothing.cti")))
    with pytest.raises(CameraError, match=r"genicam:0: gives 400x400 images, the config's camera is 1280x1024"):
        open_camera("genicam", _cfg(width=1280, height=1024))  # beyond Viky's 800 px: kept at its 400
