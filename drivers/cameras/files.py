"""Recorded sources: a video file, an image file or a folder of images.

Frame times come from the file's timeline (CAP_PROP_POS_MSEC) or the frame
rate (index / fps). An image that cannot be decoded yields a Frame with image
None and the reason, so the pipeline counts it and goes on. Nothing is asked
of a recording, so `settings` is empty.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from testbed.drivers.cameras.base import CameraError, Frame, Setting

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class VideoFileSource:
    """Frames of a video file in order; t from the file's timeline (or index / fps)."""

    backend = "video"
    settings: list[Setting] = []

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

    def start(self) -> VideoFileSource:
        return self

    def info(self) -> dict:
        g = self._cap.get
        return {"backend": self.backend, "device": self.name, "fps": self.fps,
                "size": [int(g(cv2.CAP_PROP_FRAME_WIDTH)), int(g(cv2.CAP_PROP_FRAME_HEIGHT))],
                "frames": int(g(cv2.CAP_PROP_FRAME_COUNT))}

    @classmethod
    def open(cls, device: str, cfg, *, fps: float | None = None, **_: object) -> VideoFileSource:
        return cls(device, fps=fps)


class ImageFolderSource:
    """Images of a folder (sorted by name) or a list of files; t = index / fps.

    A file that cannot be decoded gives a Frame with image None and the reason.
    """

    backend = "images"
    settings: list[Setting] = []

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

    def start(self) -> ImageFolderSource:
        return self

    def info(self) -> dict:
        return {"backend": self.backend, "device": self.name, "fps": self.fps, "images": len(self.files)}

    @classmethod
    def open(cls, device: str, cfg, *, fps: float | None = None, **_: object) -> ImageFolderSource:
        return cls(device, fps=fps or 1.0)
