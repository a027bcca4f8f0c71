"""The mock camera as a camera backend (registry name "mock"): frames on demand from a fixed scene.

`testbed camera ... --mock`, `testbed vision --mock` and `testbed calibrate`'s
tests open it through `testbed.drivers.cameras.open_camera("mock", cfg)` like
any camera. Two scenes:

- "" (the default scene): the table, the robot and the rod at the state the
  caller gives (`state=(q, object_pose)`; the CLI gives the default
  scenario's start), rendered by `MockCamera.render`, bit for bit as in a run;
- "board": a ChArUco board held in front of the camera at a new pose every
  frame (`board_poses`: a fixed sequence over the field of view, tilted up to
  ~35° about both axes), for intrinsic calibration snapshots. The board is
  given as OpenCV's `CharucoBoard` (the one `testbed calibrate board` prints).

Each `read()` renders the next frame at t = index / fps on the mock's own
timeline (no frame is dropped: these are bring-up tools, not the run).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from testbed.config import TestbedConfig
from testbed.mocksim.camera import MockCamera
from testbed.mocksim.camera_prints import BoardPrint
from testbed.model.camera_geometry import Frame

BOARD_DISTANCE = 0.7  # m from the camera to the board's centre (varied ±15 % over the sequence)
BOARD_TILT = 0.4  # rad, the largest tilt of the board about one axis
_GRID = [(-0.35, -0.3), (0.0, -0.3), (0.35, -0.3), (-0.35, 0.0), (0.0, 0.0), (0.35, 0.0),
         (-0.35, 0.3), (0.0, 0.3), (0.35, 0.3)]


def board_poses(n: int, size: tuple[float, float], distance: float = BOARD_DISTANCE
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """n poses (R, t) board → camera: the board's centre over a 3×3 grid of the view, tilted
    ±0.6 rad about alternating axes, turned a little, at distance ±15 %."""
    out = []
    centre = np.array([size[0] / 2, size[1] / 2, 0.0])
    for k in range(n):
        gx, gy = _GRID[k % len(_GRID)]
        a = BOARD_TILT if k % 2 == 0 else -BOARD_TILT
        rx, ry = (0.7 * a, 0.25 * a) if (k // 2) % 2 == 0 else (-0.25 * a, 0.7 * a)
        R = cv2.Rodrigues(np.array([rx, ry, 0.3 * math.sin(1.3 * k)]))[0]
        z = distance * (1 + 0.15 * math.sin(0.7 * k))
        out.append((R, np.array([gx * z, gy * z, z]) - R @ centre))
    return out


class MockCameraSource:
    """The mock camera behind the `Camera` contract (testbed.drivers.cameras.base)."""

    backend = "mock"
    settings: list = []  # nothing is asked of the mock: it renders cfg.camera as configured

    def __init__(self, cfg: TestbedConfig, scene: str = "", *, seed: int = 0,
                 state: tuple[np.ndarray, np.ndarray] | None = None,
                 board: cv2.aruco.CharucoBoard | None = None, views: int = 48):
        if scene not in ("", "board"):
            raise ValueError(f"mock camera scene {scene!r}: expected 'mock' (the default scene) or 'mock:board'")
        if scene == "" and state is None:
            raise ValueError("the mock camera's default scene needs the robot's and the rod's state")
        if scene == "board" and board is None:
            raise ValueError("the mock camera's board scene needs the board")
        self.cfg = cfg
        self.scene = scene
        self.camera = MockCamera(cfg, seed, drops=False, name="mock" + (":board" if scene else ""))
        self.name = self.camera.name
        self.state = state
        self.board = board
        self.fps = cfg.camera.fps
        self._index = 0
        self._prints: dict[int, BoardPrint] = {}
        if board is not None:
            nx, ny = board.getChessboardSize()
            self._size = (nx * board.getSquareLength(), ny * board.getSquareLength())
            self._poses = board_poses(views, self._size)

    @classmethod
    def open(cls, device: str, cfg: TestbedConfig, *, clock: Callable[[], float] | None = None, seed: int = 0,
             state: tuple[np.ndarray, np.ndarray] | None = None, board=None, **_: object) -> MockCameraSource:
        return cls(cfg, device, seed=seed, state=state, board=board)

    def _print_for(self, R: np.ndarray, t: np.ndarray) -> BoardPrint:
        """The board's print pre-filtered for the largest pixel footprint on the board at this pose.

        A print filtered for a smaller footprint than the pixels it is sampled at aliases
        (deterministic corner errors, a bias in calibration); one for a larger footprint only
        blurs a little more, symmetrically. Footprints are quantized to steps of √2.
        """
        u = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]]) * self._size
        d = 1e-3
        pts = np.concatenate([u, u + [d, 0], u + [0, d]])
        cam = R @ np.column_stack((pts, np.zeros(len(pts)))).T + np.asarray(t, float)[:, None]
        px = self.camera.geometry.project_normalized((cam[:2] / cam[2]).T).reshape(3, len(u), 2)
        J = np.stack(((px[1] - px[0]) / d, (px[2] - px[0]) / d), axis=2)  # px per m, (points, 2, 2)
        footprint = float(np.max(1.0 / np.linalg.svd(J, compute_uv=False)[:, -1]))  # m per pixel, worst
        level = int(math.floor(2 * math.log2(footprint)))
        if level not in self._prints:
            self._prints[level] = BoardPrint.charuco(self.board, 2.0 ** (level / 2), texels_per_pixel=2.0)
        return self._prints[level]

    def board_pose(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The true pose (R, t) board → camera of frame `index` (tests score with it)."""
        return self._poses[index % len(self._poses)]

    def read(self) -> Frame | None:
        i = self._index
        self._index += 1
        t = i / self.fps
        if self.scene == "board":
            R, tb = self.board_pose(i)
            img = self.camera.render_board(self._print_for(R, tb), R, tb)
        else:
            q, obj = self.state
            img = self.camera.render_image(q, obj)
        return Frame(i, t, img, self.name, t + self.camera.latency)

    @property
    def exhausted(self) -> bool:
        return False

    def close(self) -> None:
        pass

    def start(self) -> MockCameraSource:
        return self

    def info(self) -> dict:
        doc = self.camera.info()
        doc.update(device=self.name, scene=self.scene or "default")
        if self.board is not None:
            doc["board"] = {"squares": list(self.board.getChessboardSize()),
                            "square": self.board.getSquareLength(), "marker": self.board.getMarkerLength(),
                            "views": len(self._poses)}
        return doc
