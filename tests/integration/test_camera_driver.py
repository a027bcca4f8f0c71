"""Camera backends: the registry and specs, OpenCV capture (with a fake VideoCapture and an injected
clock), video files, image folders, the mock, and the common Camera interface."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from testbed.backends import open_camera  # the drivers' table with the mock's camera, as the CLI opens it
from testbed.config import default_config, with_overrides
from testbed.drivers.cameras import (
    BACKENDS,
    Camera,
    CameraError,
    CameraSettings,
    FrameSource,
    parse_spec,
    refused_lines,
)
from testbed.drivers.cameras.files import ImageFolderSource, VideoFileSource
from testbed.drivers.cameras.opencv import OpenCVCamera
from testbed.mocksim.camera import MockCamera


def open_source(cfg, spec, *, size=None, capture_factory=None, fps=None):
    cam = {} if size is None else {"width": size[0], "height": size[1]}
    return open_camera(spec, with_overrides(cfg, camera=cam), capture_factory=capture_factory, fps=fps)


class FakeCapture:
    """Stands in for cv2.VideoCapture: frames from a list, stamps from a list, settings recorded."""

    def __init__(self, n: int = 5, stamps_ms=None, refuse=(), opened: bool = True):
        self.n, self.i = n, 0
        self.stamps = stamps_ms
        self.refuse = set(refuse)
        self.opened = opened
        self.settings: dict[int, float] = {}
        self.released = False

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.opened

    def set(self, prop, value):
        if prop in self.refuse:
            return False
        self.settings[prop] = value
        return True

    def grab(self):
        self.i += 1
        return self.i <= self.n

    def retrieve(self):
        return True, np.full((4, 6), self.i, np.uint8)

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC and self.stamps is not None:
            return self.stamps[self.i - 1]
        return 0.0

    def release(self):
        self.released = True


def CameraSource(device, *, latency=0.0, capture_factory=None, clock=None, **settings):  # noqa: N802
    kw = {"clock": clock} if clock is not None else {}
    return OpenCVCamera(device, CameraSettings(latency=latency, **settings), capture_factory=capture_factory, **kw)


def _source(fake, clock, device=0, **kw):
    return CameraSource(device, capture_factory=lambda dev, api: fake, clock=clock, **kw)


def test_without_a_driver_stamp_capture_time_is_grab_time_minus_latency():
    times = iter([10.0, 10.02, 10.04])
    src = _source(FakeCapture(3), lambda: next(times), latency=0.025)
    assert src.poll()
    f = src.read()
    assert f.index == 0 and f.t == pytest.approx(10.0 - 0.025) and f.t_available == 10.0
    assert isinstance(src, FrameSource)


def test_a_driver_stamp_on_its_own_clock_is_mapped_by_the_smallest_delay():
    # Driver stamps 1/60 s apart on its own timeline; grabs arrive with jitter.
    stamps = [1000.0, 1016.667, 1033.333, 1050.0]
    grabs = iter([50.040, 50.052, 50.080, 50.091])
    src = _source(FakeCapture(4, stamps), lambda: next(grabs), latency=0.025)
    ts = []
    for _ in range(4):
        src.poll()
        ts.append(src.read().t)
    # The offset settles on the fastest frame (the 2nd: 50.052 - 1.016667); then the latency.
    off = 50.052 - 1.016667
    assert ts[1:] == pytest.approx([s / 1e3 + off - 0.025 for s in stamps[1:]], abs=1e-9)
    assert np.diff(ts[1:]) == pytest.approx(np.diff(stamps[1:]) / 1e3, abs=1e-9)  # driver spacing kept


def test_v4l2_stamps_are_monotonic_clock_times():
    import time

    src = CameraSource("/dev/video0", capture_factory=lambda dev, api: FakeCapture(1, [123456.0]))
    assert src.api == cv2.CAP_V4L2 and src._clock is time.monotonic
    src.poll()
    assert src.read().t == pytest.approx(123.456)


def test_only_the_latest_frame_is_kept():
    src = _source(FakeCapture(3), iter([1.0, 2.0, 3.0]).__next__)
    for _ in range(3):
        src.poll()
    f = src.read()
    assert f.index == 2 and int(f.image[0, 0]) == 3
    assert src.read() is None
    assert (src.grabbed, src.skipped) == (3, 2)


def test_capture_thread_delivers_and_stops_after_repeated_failures():
    fake = FakeCapture(5)
    src = _source(fake, iter(range(1000)).__next__).start()
    src._thread.join(timeout=10)  # 5 frames, then 30 failed grabs end the thread
    assert not src._thread.is_alive()
    assert src.grabbed == 5 and src.failed == 30 and "30 grabs failed in a row" in src.error
    f = src.read()
    assert f.index == 4 and src.exhausted
    src.close()
    assert fake.released


def test_exposure_and_gain_are_set_and_refusals_reported():
    fake = FakeCapture(refuse={cv2.CAP_PROP_GAIN})
    src = CameraSource("/dev/video2", exposure=0.004, gain=6.0, fps=60.0, capture_factory=lambda dev, api: fake)
    assert fake.settings[cv2.CAP_PROP_EXPOSURE] == pytest.approx(40.0)  # V4L2: 100 µs units
    assert fake.settings[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0 and fake.settings[cv2.CAP_PROP_FPS] == 60.0
    assert refused_lines(src) == ["camera:/dev/video2: gain: asked 6, got ? (the backend refused it)"]


class ReadBackCapture(FakeCapture):
    """A camera that takes every setting but clamps some: reads back what it really runs at."""

    def __init__(self, clamp):
        super().__init__()
        self.clamp = clamp

    def get(self, prop):
        if prop in self.clamp:
            return self.clamp[prop]
        return self.settings.get(prop, super().get(prop))


def test_clamped_settings_show_the_value_asked_and_the_value_got():
    fake = ReadBackCapture({cv2.CAP_PROP_EXPOSURE: 333.0, cv2.CAP_PROP_FPS: 30.0,
                            cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter_fourcc(*"YUYV"))})
    src = CameraSource("/dev/video0", exposure=0.004, fps=60.0, fourcc="MJPG", buffers=2,
                       capture_factory=lambda dev, api: fake)
    assert refused_lines(src) == ["camera:/dev/video0: fourcc: asked MJPG, got YUYV",
                                  "camera:/dev/video0: fps: asked 60, got 30",
                                  "camera:/dev/video0: exposure: asked 0.004, got 0.0333"]
    assert fake.settings[cv2.CAP_PROP_BUFFERSIZE] == 2.0
    assert [s.name for s in src.settings if s.accepted] == ["buffers", "auto exposure"]


def test_the_registry_names_every_backend_and_infers_specs(tmp_path):
    # the drivers' five and the mock's, which the composition layer (testbed.backends) registers
    assert set(BACKENDS) == {"opencv", "genicam", "video", "images", "playback", "mock"}
    (tmp_path / "frames").mkdir()
    assert [parse_spec(s) for s in ("0", "/dev/video2", "a ! appsink", "genicam:2131", "mock", "mock:board",
                                    str(tmp_path / "frames"), "x.png", "clip.mp4", "opencv:3")] == [
        ("opencv", "0"), ("opencv", "/dev/video2"), ("opencv", "a ! appsink"), ("genicam", "2131"),
        ("mock", ""), ("mock", "board"), ("images", str(tmp_path / "frames")), ("images", "x.png"),
        ("video", "clip.mp4"), ("opencv", "3")]


def test_run_and_vision_open_the_camera_with_the_configured_settings(cfg):
    # testbed run (hardware.HardwareIO) and testbed vision both call open_camera(spec, cfg):
    # the exposure, gain, fourcc and buffers of cfg.camera reach the device.
    fake = ReadBackCapture({})
    tuned = with_overrides(cfg, camera={"exposure": 0.002, "gain": 3.0, "fourcc": "MJPG", "buffers": 3})
    cam = open_camera("/dev/video0", tuned, capture_factory=lambda dev, api: fake, start=False)
    assert fake.settings[cv2.CAP_PROP_EXPOSURE] == pytest.approx(20.0)
    assert fake.settings[cv2.CAP_PROP_GAIN] == 3.0 and fake.settings[cv2.CAP_PROP_BUFFERSIZE] == 3.0
    assert fake.settings[cv2.CAP_PROP_FOURCC] == float(cv2.VideoWriter_fourcc(*"MJPG"))
    assert (fake.settings[cv2.CAP_PROP_FRAME_WIDTH], fake.settings[cv2.CAP_PROP_FRAME_HEIGHT]) == (1280, 1024)
    assert refused_lines(cam) == [] and isinstance(cam, Camera)
    import inspect

    from testbed.backends import hardware
    from testbed.cli import vision

    assert "open_camera(camera, cfg, clock=self.clock)" in inspect.getsource(hardware.HardwareIO)
    assert "open_cli_camera(source, False, cfg, fps=fps)" in inspect.getsource(vision.vision_cmd)


def test_a_camera_that_does_not_open_is_a_clear_error():
    with pytest.raises(CameraError, match=r"camera:3: cannot open the device"):
        CameraSource(3, capture_factory=lambda dev, api: FakeCapture(opened=False))


def test_gstreamer_pipelines_use_the_gstreamer_backend():
    seen = {}

    def factory(dev, api):
        seen["api"] = api
        return FakeCapture()

    CameraSource("videotestsrc ! videoconvert ! appsink", capture_factory=factory)
    assert seen["api"] == cv2.CAP_GSTREAMER


def test_video_file_frames_and_times(cfg, tmp_path):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for i in range(5):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    src = open_source(cfg, str(path))
    assert isinstance(src, VideoFileSource) and isinstance(src, Camera)
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4] and src.exhausted
    assert [f.t for f in frames] == pytest.approx([i / 30 for i in range(5)])


def test_a_corrupt_video_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"RIFF junk")
    with pytest.raises(CameraError, match="bad.avi: cannot open as a video"):
        VideoFileSource(bad)
    with pytest.raises(CameraError, match="nothing.mp4: no such video file"):
        VideoFileSource(tmp_path / "nothing.mp4")


def test_image_folder_in_name_order_with_corrupt_files_reported(cfg, tmp_path):
    for name, v in (("b.png", 2), ("a.png", 1)):
        cv2.imwrite(str(tmp_path / name), np.full((8, 8), v, np.uint8))
    (tmp_path / "c.jpg").write_bytes(b"\xff\xd8 broken")
    (tmp_path / "notes.txt").write_text("not an image")
    src = open_source(cfg, str(tmp_path), fps=10.0)
    assert isinstance(src, ImageFolderSource)
    a, b, c = src.read(), src.read(), src.read()
    assert src.read() is None and src.exhausted
    assert (int(a.image[0, 0]), int(b.image[0, 0])) == (1, 2)
    assert [a.t, b.t, c.t] == pytest.approx([0.0, 0.1, 0.2])
    assert c.image is None and c.error.endswith("c.jpg: cannot decode the image (corrupt or not an image)")
    with pytest.raises(CameraError, match="no images"):
        ImageFolderSource(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else tmp_path)


def test_the_mock_camera_is_a_frame_source():
    cam = MockCamera(default_config(), seed=0, drops=False)
    assert isinstance(cam, FrameSource)
    cam.render(0.0, np.array([1.0, -0.8, 2.2, 0.8, 0.3, -0.5, -0.2]), np.zeros(3))
    f = cam.read()
    assert f is not None and f.t == 0.0 and cam.read() is None and not cam.exhausted
    assert isinstance(cam, Camera) and cam.info()["size"] == [1280, 1024] and refused_lines(cam) == []


def test_the_mock_backend_renders_the_default_scene_as_a_run_does(cfg):
    q, obj = np.array([1.0, -0.8, 2.2, 0.8, 0.3, -0.5, -0.2]), np.array([0.6, 0.7, 0.3])
    src = open_camera("mock", cfg, state=(q, obj))
    f0, f1 = src.read(), src.read()
    assert (f0.index, f1.index) == (0, 1) and f1.t == pytest.approx(1 / cfg.camera.fps)
    ref = MockCamera(cfg, seed=0, drops=False).render_image(q, obj)  # the same renderer, same seed
    assert np.array_equal(f0.image, ref)
    with pytest.raises(ValueError, match="needs the robot's and the rod's state"):
        open_camera("mock", cfg)


class ModeCapture(FakeCapture):
    """A camera with one image mode: it reports `mode` whatever it was asked (None: what it was set to)."""

    def __init__(self, mode=None):
        super().__init__()
        self.mode = mode

    def get(self, prop):
        keys = {cv2.CAP_PROP_FRAME_WIDTH: 0, cv2.CAP_PROP_FRAME_HEIGHT: 1}
        if prop in keys:
            return float(self.mode[keys[prop]]) if self.mode else self.settings.get(prop, 0.0)
        return super().get(prop)


def test_a_live_camera_is_set_to_the_configured_size_and_must_give_it(cfg):
    c = default_config().camera
    size = (c.width, c.height)
    fake = ModeCapture()
    src = open_source(cfg, "/dev/video0", size=size, capture_factory=lambda dev, api: fake)
    src.close()
    assert (fake.settings[cv2.CAP_PROP_FRAME_WIDTH], fake.settings[cv2.CAP_PROP_FRAME_HEIGHT]) == size
    stuck = ModeCapture(mode=(640, 480))  # a camera left in another mode
    with pytest.raises(CameraError, match=rf"^camera:/dev/video0: gives 640x480 images, the config's camera is "
                                          rf"{c.width}x{c.height} \(camera.width, camera.height\)"):
        open_source(cfg, "/dev/video0", size=size, capture_factory=lambda dev, api: stuck)
    assert stuck.released
