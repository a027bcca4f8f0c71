"""The `playback` camera backend (testbed.drivers.cameras.playback): a folder of images or a
video file played as a camera at its fps, on a virtual clock; bad recordings refused in one
line naming the file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from testbed.cli import vision  # noqa: F401  registers `testbed vision`
from testbed.cli.main import app
from testbed.drivers.cameras import CameraError, open_camera


class VirtualClock:
    """The run's clock, advanced only by the camera's waits."""

    def __init__(self, t: float = 100.0):
        self.t = t
        self.waits: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.waits.append(dt)
        self.t += dt


def write_frames(folder, n: int, size=(8, 6)) -> None:
    """Frame i filled with the value 10 i, named so that name order is play order (written backwards)."""
    folder.mkdir(exist_ok=True)
    for i in reversed(range(n)):
        cv2.imwrite(str(folder / f"frame{i:03d}.png"), np.full((size[1], size[0]), 10 * i, np.uint8))


def play(cam) -> list:
    frames = []
    while not cam.exhausted:
        cam.poll()
        f = cam.read()
        if f is not None:
            frames.append(f)
    return frames


def test_a_folder_plays_in_order_each_frame_when_due(tmp_path, cfg):
    write_frames(tmp_path / "rec", 5)
    clock = VirtualClock()
    cam = open_camera(f"playback:{tmp_path / 'rec'}", cfg, clock=clock, fps=20.0, sleep=clock.sleep, start=False)
    frames = play(cam)
    latency = cfg.camera.latency
    assert [int(f.image[0, 0]) for f in frames] == [0, 10, 20, 30, 40]
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [f.t for f in frames] == pytest.approx([100.0 + i / 20.0 - latency for i in range(5)], abs=1e-12)
    # Each frame waited for its time, none ran ahead: the clock stands at the last one's.
    assert clock.t == pytest.approx(100.0 + 4 / 20.0) and len(clock.waits) == 4
    assert cam.failed == 0 and cam.error is None
    assert cam.info() == {"backend": "playback", "device": str(tmp_path / "rec"), "fps": 20.0, "frames": 5,
                          "source": "images"}


def test_a_frame_that_does_not_decode_is_skipped_and_named(tmp_path, cfg):
    write_frames(tmp_path / "rec", 3)
    png = (tmp_path / "rec" / "frame001.png").read_bytes()
    (tmp_path / "rec" / "frame001.png").write_bytes(png[:40])  # its header still reads, the data does not
    clock = VirtualClock()
    cam = open_camera(f"playback:{tmp_path / 'rec'}", cfg, clock=clock, fps=10.0, sleep=clock.sleep, start=False)
    frames = play(cam)
    assert [int(f.image[0, 0]) for f in frames] == [0, 20]
    assert [f.t + cfg.camera.latency for f in frames] == pytest.approx([100.0, 100.2])
    assert cam.error == f"{tmp_path / 'rec' / 'frame001.png'}: cannot decode the image (corrupt or truncated)"


def test_a_video_file_plays_at_its_own_rate(tmp_path, cfg):
    path = tmp_path / "rec.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    for i in range(4):
        out.write(np.full((24, 32, 3), 40 * i, np.uint8))
    out.release()
    clock = VirtualClock(0.0)
    cam = open_camera(f"playback:{path}", cfg, clock=clock, sleep=clock.sleep, start=False)
    frames = play(cam)
    assert cam.fps == 25.0
    assert [f.t + cfg.camera.latency for f in frames] == pytest.approx([0.0, 0.04, 0.08, 0.12])
    assert [int(f.image[0, 0, 0]) for f in frames] == pytest.approx([0, 40, 80, 120], abs=4)  # MJPG is lossy


def test_a_missing_folder_or_an_unreadable_image_is_one_line_naming_it(tmp_path, cfg):
    with pytest.raises(CameraError) as e:
        open_camera(f"playback:{tmp_path / 'nowhere'}", cfg, start=False)
    assert str(e.value) == f"{tmp_path / 'nowhere'}: no such folder or video file"
    write_frames(tmp_path / "rec", 2)
    (tmp_path / "rec" / "frame000.png").write_bytes(b"not an image at all")
    with pytest.raises(CameraError) as e:
        open_camera(f"playback:{tmp_path / 'rec'}", cfg, start=False)
    bad = tmp_path / "rec" / "frame000.png"
    assert str(e.value) == f"{bad}: not an image OpenCV can read (corrupt or another format)"
    r = CliRunner().invoke(app, ["vision", "--source", f"playback:{tmp_path / 'rec'}"])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "frame000.png: not an image OpenCV can read" in lines[0], r.output
    assert "Traceback" not in r.output
