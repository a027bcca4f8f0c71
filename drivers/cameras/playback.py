"""The `playback` backend: a lab's recorded frames played as a live camera at their rate.

`playback:DIR` plays the images of a folder (sorted by name), `playback:FILE` a video file
through OpenCV, so the vision pipeline (and `testbed run`) meets them as it meets a camera:
a capture thread delivers each frame when it is due on the run's clock, keeping only the
newest (a slow consumer skips frames, as with a real camera). Unlike the `images` and
`video` sources, which hand over the next frame whenever asked, nothing runs ahead of the
recording's own time.

Frame i is due at t_start + i / fps (t_start: the first grab) and stamped so, less the
configured latency (`base.CaptureClock`: the stamp is on the run's clock). fps: the `fps`
option (`testbed vision --fps`), else the video's own rate, else the config's camera.fps.
A folder's files are checked when opened (a file OpenCV has no reader for is refused,
named); a file that then fails to decode is skipped with `error` naming it, as a camera
drops a frame. At the end of the recording the camera is exhausted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from testbed.drivers.cameras.base import CameraError, CameraSettings, ThreadedCamera
from testbed.drivers.cameras.files import IMAGE_SUFFIXES


class PlaybackCamera(ThreadedCamera):
    """A folder of images or a video file as a camera at `fps` (see the module docstring).

    `clock` and `sleep` are injectable: tests play a folder on a virtual clock with `poll()`.
    """

    backend = "playback"

    def __init__(self, path: str | Path, settings: CameraSettings = CameraSettings(), *,
                 fps: float | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.path = Path(path)
        super().__init__(f"playback:{self.path}", settings, clock, stamps_on_run_clock=True)
        self._sleep = sleep
        self._cap = None
        self.files: list[Path] = []
        if self.path.is_dir():
            self.files = sorted(f for f in self.path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not self.files:
                raise CameraError(f"{self.path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
            bad = next((f for f in self.files if not cv2.haveImageReader(str(f))), None)
            if bad is not None:
                raise CameraError(f"{bad}: not an image OpenCV can read (corrupt or another format)")
            own_fps = None
        elif self.path.is_file():
            self._cap = cv2.VideoCapture(str(self.path))
            if not self._cap.isOpened():
                raise CameraError(f"{self.path}: cannot open as a video (unknown or corrupt format)")
            own_fps = self._cap.get(cv2.CAP_PROP_FPS) or None
        else:
            raise CameraError(f"{self.path}: no such folder or video file")
        rate = fps or own_fps or settings.fps
        if not rate or rate <= 0:
            raise CameraError(f"{self.path}: no frame rate: give --fps (the recording has none)")
        self.fps = float(rate)
        self.frames = len(self.files) if self._cap is None else int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._next = 0  # the frame due next
        self._t_start: float | None = None
        self.finished = False

    @classmethod
    def open(cls, device: str, cfg, *, clock: Callable[[], float] = time.monotonic, fps: float | None = None,
             sleep: Callable[[float], None] = time.sleep, **_: object) -> PlaybackCamera:
        return cls(device, CameraSettings.from_config(cfg.camera), fps=fps, clock=clock, sleep=sleep)

    def _grab(self) -> tuple[np.ndarray | None, float | None]:
        if self._t_start is None:
            self._t_start = self._clock()
        i = self._next
        img = self._frame(i)  # decoded ahead of its time: the end is known at once, no wait for it
        if img is None:
            return None, None
        due = self._t_start + i / self.fps
        wait = due - self._clock()
        if wait > 0:
            self._sleep(wait)
        self._next += 1
        return img, due

    def _frame(self, i: int) -> np.ndarray | None:
        """Frame i; None at the end (the camera is then finished); CameraError for one that
        does not decode (skipped: the next grab plays the one after it)."""
        if self._cap is not None:
            ok, img = self._cap.read()
            if not ok or img is None:
                self._finish()
                return None
            return img
        if i >= len(self.files):
            self._finish()
            return None
        img = cv2.imread(str(self.files[i]), cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            self._next += 1
            raise CameraError(f"{self.files[i]}: cannot decode the image (corrupt or truncated)")
        return np.ascontiguousarray(img)

    def _finish(self) -> None:
        self.finished = True
        self._stop.set()

    def poll(self) -> bool:
        """Play the next frame when it is due (the capture thread calls this in a loop)."""
        if self.finished:
            return False
        ok = super().poll()
        if not ok and self.finished:
            self.failed -= 1  # the end of the recording is not a failed grab
        return ok

    @property
    def exhausted(self) -> bool:
        return self.finished and self._latest is None

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()

    def info(self) -> dict:
        return {"backend": self.backend, "device": str(self.path), "fps": self.fps, "frames": self.frames,
                "source": "video" if self._cap is not None else "images"}
