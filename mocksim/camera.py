"""The mock overhead camera: renders each frame from ground-truth poses.

What is drawn (painter's order by height, which is exact for horizontal
surfaces seen from above: along a ray going down the first surface hit is
the highest one it crosses):

    table (z = 0, granite texture, the fixed table markers)
    object: walls, then its top at the object markers' height, its markers
    arms: links and joint housings at `arm_height` (0.12 m by default: the
          arms hang from the base's front edge below its top and above the
          object's top, so an arm passing over an object marker hides it)
    base: walls, then its top at the base markers' height, its markers

How a frame is made (`render_image`, ~3 ms at 1280×1024 on one core; see
benchmarks/bench_render.py):

- The static scene (table texture and table markers, through the lens' PSF)
  is rendered once, at construction, and kept as 1/64-grey fixed point.
- Each moving body is a *layer* (premultiplied grey P and coverage A, float32)
  drawn only inside its own bounding box, at the mid-exposure pose:
  silhouettes are anti-aliased polygons (their edges are not measured);
  markers are sampled perspective-correct *through the lens*: the undistorted
  normalized coordinates of the box's pixels (a per-pixel map computed once)
  go through one projective map (plane homography of
  `testbed.model.camera_geometry`, then the marker's pose and print scale)
  into a high-resolution print of the marker (~4 texels per pixel), which
  cv2.remap samples bilinearly. The print is pre-filtered with the pixel's
  footprint (a Gaussian with the variance of the 1-px box), so a pixel
  holds about the mean of the print over its area, as with supersampling,
  and corners land where the camera model says, distortion included.
- Every layer is then filtered with its own kernel: the lens PSF (Gaussian,
  `psf_sigma` px) convolved with the straight segment the layer's image
  moves along during the exposure (motion blur along the true velocity,
  centred on the mid-exposure pose; each body's motion is the mean image
  displacement of its key points), and laid over the frame in painter's
  order (so an arm laid after the object hides the object's markers).
  Within one 4 ms exposure a body turns by < 0.1° at the rate limits, so the
  blur of a rigid body varies across it by < 0.1 px (an arm's, root to
  tip, by < 0.5 px; arms are not measured).
- Sensor noise (`_NoiseBank`: seeded bank, random window and sign per
  frame) and rounding to 8 bits happen in one pass over the frame.

`render_reference` is the former full-frame renderer (sub-frames averaged
over the exposure, 16 supersamples per marker pixel, float noise over the
whole frame, 15-30× slower). It draws the same scene (same polygons, same
painter's order) and is kept only as the reference the fast path is tested
and benchmarked against.

Frames are dropped at random with cfg.camera.drop_rate (seeded); every frame
carries its capture time (mid-exposure) and its availability time (capture
+ cfg.camera.latency). Same seed, same calls → the same frames bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from testbed.config import TestbedConfig
from testbed.model import DualArmModel, RobotParams, body_to_table
from testbed.model.camera_geometry import CameraGeometry, Frame

# Grey levels of the scene (8-bit): dark ink, white paper, surfaces in between.
INK, PAPER = 25.0, 225.0
TABLE_GREY, OBJECT_TOP, OBJECT_WALL = 120.0, 165.0, 140.0
BASE_TOP, BASE_WALL, ARM_GREY, JOINT_GREY = 85.0, 65.0, 50.0, 40.0
QUIET_CELLS = 1.5  # white margin around every printed marker, in cells
SUPERSAMPLE = 4  # reference renderer: samples per pixel along each axis (on a rotated grid)
TEXELS_PER_PIXEL = 4  # resolution of the marker prints the fast path samples
_SUB = 8  # fixed-point bits of polygon vertices given to cv2.fillPoly
_FIX = 64  # the frame is assembled in int16 at 1/64 grey level (6 fractional bits)
_CIRCLE = 48  # joint housings: vertices of the polygon


def _rotated_grid(n: int) -> np.ndarray:
    """n² sub-pixel offsets in (-0.5, 0.5)², on a grid rotated by atan(1/2).

    A rotated grid does not alias with axis-aligned edges, so the coverage of
    a straight edge is unbiased for every orientation (an aligned n×n grid
    quantizes edge positions to 1/n px when the edge is parallel to it).
    """
    g = (np.arange(n) + 0.5) / n - 0.5
    u, v = np.meshgrid(g, g)
    a = math.atan2(1.0, 2.0)
    c, s = math.cos(a), math.sin(a)
    pu, pv = c * u - s * v, s * u + c * v
    # Fold back into the pixel (a torus) so the samples stay uniform over it.
    return np.column_stack(((pu.ravel() + 0.5) % 1.0 - 0.5, (pv.ravel() + 0.5) % 1.0 - 0.5))


# -- the scene as drawn -------------------------------------------------------------
@dataclass(frozen=True)
class _Polygon:
    px: np.ndarray  # (N, 2) outline in image pixels
    value: float  # grey level


@dataclass(frozen=True)
class _Patch:
    """A printed marker with its white margin, lying on the plane z = height."""

    id: int
    pose: tuple[float, float, float]  # centre (table x, y) and the print's rotation
    size: float  # side of the black square, m
    height: float
    px: np.ndarray  # (N, 2) outline of the margin in image pixels (for bounds)


@dataclass(frozen=True)
class _Layer:
    """One moving body's drawing (painter's order: polygons first) and where it is in the image."""

    items: tuple[_Polygon | _Patch, ...]
    lo: np.ndarray  # (2,) pixel bounds of everything drawn
    hi: np.ndarray
    motion: np.ndarray  # (2,) image displacement over the exposure, px (mean over its key points)
    travel: float  # the largest displacement of one of its key points, px


def _layer(items: list, start: np.ndarray | None, end: np.ndarray | None) -> _Layer:
    pts = np.concatenate([it.px for it in items])
    if start is None:
        motion, travel = np.zeros(2), 0.0
    else:
        motion, travel = np.mean(end - start, axis=0), float(np.max(np.linalg.norm(end - start, axis=1)))
    return _Layer(tuple(items), pts.min(axis=0), pts.max(axis=0), motion, travel)


# -- marker prints ------------------------------------------------------------------
@dataclass(frozen=True)
class _Print:
    """A marker's print as premultiplied grey and coverage, pre-filtered for its pixel size."""

    P: np.ndarray  # (n, n) float32, grey × coverage
    A: np.ndarray  # (n, n) float32, coverage
    texels_per_cell: int
    margin: int  # transparent texels around the white margin


def _make_print(bits: np.ndarray, cell_px: float) -> _Print:
    """The print of one marker (`bits` cells×cells, 0/255) seen at `cell_px` pixels per cell.

    Cell edges fall on texel edges (T even, so the 1.5-cell margin is whole
    texels). The print is pre-filtered with the pixel's footprint: a Gaussian
    with the variance of the 1-px box (1/12 px²), in texels. Sampling it at a
    pixel centre gives about the pixel's mean over its area, with no
    quantization of the edge positions. (The exact footprint, a box turned
    with the marker, renders markers more accurately than the pipeline's
    corner-noise model expects: that model was fitted on the former
    supersampling renderer, whose aliasing added error; the Gaussian keeps
    the pipeline's accuracy figures and NEES where they were.)
    """
    T = 2 * math.ceil(TEXELS_PER_PIXEL * cell_px / 2)
    sigma = T / cell_px / math.sqrt(12.0)
    margin = int(math.ceil(4 * sigma)) + 2
    q = int(QUIET_CELLS * T)
    cells = bits.shape[0]
    code = np.where(np.kron(bits > 127, np.ones((T, T), bool)), PAPER, INK).astype(np.float32)
    n = cells * T + 2 * q + 2 * margin
    P = np.zeros((n, n), np.float32)
    A = np.zeros((n, n), np.float32)
    P[margin:n - margin, margin:n - margin] = PAPER
    A[margin:n - margin, margin:n - margin] = 1.0
    P[margin + q:margin + q + cells * T, margin + q:margin + q + cells * T] = code
    blur = lambda im: cv2.GaussianBlur(im, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    return _Print(blur(P), blur(A), T, margin)


@dataclass(frozen=True)
class BoardPrint:
    """A printed calibration board (OpenCV's CharucoBoard image) with a white margin, pre-filtered.

    `P` (grey × coverage) and `A` (coverage) are texels of `1 / texels_per_m` m; the
    print is filtered with a Gaussian of the variance of the footprint of one pixel at
    `pixel_m` (the board's nearest distance), as the marker prints are.
    """

    P: np.ndarray
    A: np.ndarray
    texels_per_m: float
    size_m: tuple[float, float]  # the squares' extent, x and y
    margin_m: float  # white paper around it

    @classmethod
    def charuco(cls, board: cv2.aruco.CharucoBoard, pixel_m: float, texels_per_pixel: float = 4.0
                ) -> BoardPrint:
        nx, ny = board.getChessboardSize()
        side = board.getSquareLength()
        k = texels_per_pixel / pixel_m
        tps = max(8, int(round(k * side)))  # whole texels per square: corners on texel edges
        k = tps / side
        ink = board.generateImage((nx * tps, ny * tps), marginSize=0, borderBits=1)
        grey = np.where(ink > 127, PAPER, INK).astype(np.float32)
        m = tps
        P = np.full((ny * tps + 2 * m, nx * tps + 2 * m), PAPER, np.float32)
        P[m:m + ny * tps, m:m + nx * tps] = grey
        A = np.ones_like(P)
        pad = int(math.ceil(4 * texels_per_pixel)) + 2  # transparent texels outside the paper
        P, A = (np.pad(x, pad) for x in (P, A))
        sigma = texels_per_pixel / math.sqrt(12.0)
        blur = lambda im: cv2.GaussianBlur(im, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
        return cls(blur(P), blur(A), k, (nx * side, ny * side), (m + pad) / k)


# -- sensor noise -------------------------------------------------------------------
class _NoiseBank:
    """Per-frame Gaussian sensor noise from a seeded bank, added while rounding to 8 bits.

    The bank holds `FRAMES` fields of i.i.d. N(0, σ²) samples (in 1/64 grey,
    int16), each `PAD` px larger than the image both ways, drawn once from a
    generator seeded with the camera's seed. A frame's noise is a window of
    one field at a random offset, with a random sign, both drawn per frame
    from the camera's seeded generator. So:

    - per pixel the noise is N(0, σ²) (quantized to 1/64 grey: + (1/64)²/12
      grey², nil); the rounding to integers adds 1/12 grey² as in any camera,
      so the 8-bit frame's per-pixel σ is √(σ² + 1/12) (2.02 for 2.0), as before;
    - neighbouring pixels are independent (i.i.d. fields);
    - a pixel's noise in two frames is independent unless both draw the same
      field, offset and sign (chance 1 / (2·FRAMES·(PAD+1)²) ≈ 8e-6 per pair
      of frames); otherwise it comes from different samples of the bank;
    - the same seed gives the same sequence of noise, bit for bit.

    What it does not model: the noise fields of two frames are, with chance
    1/FRAMES, shifted copies of one another (a correlation at one image lag
    that no per-pixel or per-frame statistic sees). One pass over the frame
    (noise, rounding, saturation together) is what makes this ~40× cheaper
    than drawing 1.3 M Gaussian samples per frame.
    """

    FRAMES = 4
    PAD = 128

    def __init__(self, size: tuple[int, int], sigma: float, seed: int):
        w, h = size
        rng = np.random.default_rng([seed, 0x6E6F697365])
        s = np.float32(sigma * _FIX)
        self.fields = [np.rint(rng.standard_normal((h + self.PAD, w + self.PAD), np.float32) * s)
                       .astype(np.int16) for _ in range(self.FRAMES)]
        self.size = size

    def apply(self, static16: np.ndarray, boxes: list, rng: np.random.Generator) -> np.ndarray:
        """uint8 of round(image / 64 + noise), saturated to 0..255.

        The image (1/64 grey, int16) is `static16` with `boxes` ((y0, y1, x0, x1),
        int16 box) over it; `static16` is not modified.
        """
        w, h = self.size
        k, x, y, sign = rng.integers(0, [self.FRAMES, self.PAD + 1, self.PAD + 1, 2])
        noise = self.fields[k][y:y + h, x:x + w]
        beta = (1.0 if sign else -1.0) / _FIX
        out = cv2.addWeighted(static16, 1.0 / _FIX, noise, beta, 0.0, dtype=cv2.CV_8U)
        for (r0, r1, c0, c1), box in boxes:
            out[r0:r1, c0:c1] = cv2.addWeighted(box, 1.0 / _FIX, noise[r0:r1, c0:c1], beta, 0.0, dtype=cv2.CV_8U)
        return out


class MockCamera:
    """Renders frames of the testbed from poses; also a `FrameSource`.

    `render(t, q, object_pose, qd=None, object_vel=None)` draws the scene at
    capture time t (the exposure's mid-point) and returns the Frame, or None
    when the frame is dropped. As a FrameSource, `read()` gives the newest
    rendered frame not yet read (once its latency has elapsed on `clock`,
    when a clock is given).
    """

    def __init__(self, cfg: TestbedConfig, seed: int = 0, *, arm_height: float = 0.12,
                 clock: Callable[[], float] | None = None, noise: bool = True,
                 blur: bool = True, drops: bool = True, psf_sigma: float = 0.6, name: str = "mock"):
        self.cfg = cfg
        self.name = name
        self.geometry = CameraGeometry.from_config(cfg.camera)
        self.model = DualArmModel(RobotParams.from_config(cfg))
        self.arm_height = float(arm_height)
        self.noise_sigma = cfg.camera.pixel_noise if noise else 0.0
        self.exposure = cfg.camera.exposure if blur else 0.0
        self.drop_rate = cfg.camera.drop_rate if drops else 0.0
        self.latency = cfg.camera.latency
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._index = 0
        self._pending: Frame | None = None
        self.dropped = 0
        # Fault injection: markers covered (their ids; the body's face shows instead) and a dark
        # camera (lens capped, lights off: every pixel black).
        self.hidden: set[int] = set()
        self.dark = False
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.markers.dictionary))
        self._cells = dictionary.markerSize + 2  # data bits plus a one-cell black border
        bits = {m.id: cv2.aruco.generateImageMarker(dictionary, m.id, self._cells, borderBits=1)
                for m in cfg.markers.marker}
        self._textures = {i: b.astype(np.float32) / 255.0 for i, b in bits.items()}  # reference path
        self._markers = {b: cfg.markers_on(b) for b in ("base", "object", "table")}
        self.base_top = max((m.height for m in self._markers["base"]), default=0.25)
        self.object_top = max((m.height for m in self._markers["object"]), default=0.08)
        self._offsets = _rotated_grid(SUPERSAMPLE)
        self._norm = _lens_map(self.geometry)
        g = self.geometry
        focal = (g.K[0, 0] + g.K[1, 1]) / 2
        self._prints = {m.id: _make_print(bits[m.id], focal * m.size / self._cells / (g.center[2] - m.height))
                        for m in cfg.markers.marker}
        self._hinv: dict[float, np.ndarray] = {}
        # Body-frame outlines, densified once (straight table edges bend with the lens).
        (xa, xb), (ya, yb) = cfg.base.x_range, cfg.base.y_range
        self._base_shape = _densify(np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]]))
        a, b = cfg.object.length / 2, cfg.object.width / 2
        self._rod_shape = _densify(np.array([[-a, -b], [a, -b], [a, b], [-a, b]]))
        half = 0.5 + QUIET_CELLS / self._cells
        self._patch_shape = _densify(np.array([[-half, -half], [half, -half], [half, half], [-half, half]]), 8)
        self._patches = {b: np.array([m.position + self._patch_shape * m.size for m in ms]).reshape(-1, len(
            self._patch_shape), 2) for b, ms in self._markers.items()}
        ang = np.arange(_CIRCLE) * (2 * math.pi / _CIRCLE)
        self._circle = np.column_stack((np.cos(ang), np.sin(ang))) * cfg.base.joint_radius
        # The lens' point-spread function (Gaussian, px): a real image is never
        # sharper than this, and sub-pixel edge location relies on it being smooth.
        self.psf_sigma = float(psf_sigma)
        self._sharp = self._render_table(seed)
        self._background = self._psf(self._sharp)
        self._canvas = self._background.copy()  # work frame: the background outside this frame's layers
        self._bg16 = np.rint(self._background * _FIX).astype(np.int16)
        self._bg8 = cv2.convertScaleAbs(self._bg16, alpha=1.0 / _FIX)
        self._noise = _NoiseBank(g.size, self.noise_sigma, seed) if self.noise_sigma > 0 else None

    # -- FrameSource ----------------------------------------------------------
    def read(self) -> Frame | None:
        f = self._pending
        if f is None:
            return None
        if self._clock is not None and f.t_available is not None and self._clock() < f.t_available:
            return None
        self._pending = None
        return f

    @property
    def exhausted(self) -> bool:
        return False

    def close(self) -> None:
        self._pending = None

    # -- the camera-backend interface (testbed.drivers.cameras.base.Camera) ---------
    backend = "mock"
    settings: list = []  # nothing is asked of it: it renders cfg.camera's size, rate and exposure

    def start(self) -> MockCamera:
        return self

    def info(self) -> dict:
        c = self.cfg.camera
        return {"backend": self.backend, "device": self.name, "size": list(self.geometry.size), "fps": c.fps,
                "exposure_s": self.exposure, "latency_s": self.latency, "pixel_noise": self.noise_sigma,
                "drop_rate": self.drop_rate, "modes": [f"{c.width}x{c.height} Mono8 @ {c.fps:g} fps"]}

    # -- the calibration board -----------------------------------------------------
    def render_board(self, board: BoardPrint, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The 8-bit image of a printed board at pose (R, t) board → camera, over the empty table.

        The board's frame is OpenCV's CharucoBoard's (x right, y down the print, origin at
        its top-left square's corner). Each pixel's undistorted normalized coordinates (the
        lens map) go through the inverse of the board's plane homography [r1 r2 t] into the
        print, sampled bilinearly; then the lens PSF, noise and rounding as for every frame.
        """
        H = np.column_stack((R[:, 0], R[:, 1], np.asarray(t, float)))
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * board.margin_m
        corners += [[0, 0], [board.size_m[0], 0], board.size_m, [0, board.size_m[1]]]
        hom = (H @ np.column_stack((corners, np.ones(4))).T).T
        px = self.geometry.project_normalized(hom[:, :2] / hom[:, 2:])
        w, h = self.geometry.size
        pad = 3 + int(math.ceil(3 * self.psf_sigma))
        x0, y0 = np.maximum(np.floor(px.min(axis=0)).astype(int) - pad, 0)
        x1, y1 = np.minimum(np.ceil(px.max(axis=0)).astype(int) + pad + 1, (w, h))
        if x1 <= x0 or y1 <= y0:
            return self._bg8.copy()
        # board metres → print texels (texel i's centre at (i + 0.5) / k - margin)
        k = board.texels_per_m
        to_print = np.array([[k, 0.0, k * board.margin_m - 0.5], [0.0, k, k * board.margin_m - 0.5],
                             [0.0, 0.0, 1.0]])
        m = cv2.perspectiveTransform(self._norm[y0:y1, x0:x1], to_print @ np.linalg.inv(H))
        P = cv2.remap(board.P, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        A = cv2.remap(board.A, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        P, A = self._psf(P), self._psf(A)
        box = self._background[y0:y1, x0:x1] * (1.0 - A) + P
        box16 = np.rint(box * np.float32(_FIX)).astype(np.int16)
        if self._noise is not None:
            return self._noise.apply(self._bg16, [((y0, y1, x0, x1), box16)], self._rng)
        out = self._bg8.copy()
        out[y0:y1, x0:x1] = cv2.convertScaleAbs(box16, alpha=1.0 / _FIX)
        return out

    # -- rendering ------------------------------------------------------------
    def render(self, t: float, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
               object_vel: np.ndarray | None = None) -> Frame | None:
        """The frame captured at t (mid-exposure) of robot q (7,) and object pose (x, y, θ).

        A dropped frame (None) still uses its index, so a consumer sees the gap.
        """
        index = self._index
        self._index += 1
        if self.drop_rate > 0 and self._rng.random() < self.drop_rate:
            self.dropped += 1
            return None
        if self.dark:
            image = np.zeros(self.geometry.size[::-1], np.uint8)
        else:
            image = self.render_image(q, object_pose, qd, object_vel)
        frame = Frame(index, float(t), image, self.name, float(t) + self.latency)
        self._pending = frame
        return frame

    def render_image(self, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
                     object_vel: np.ndarray | None = None) -> np.ndarray:
        """The 8-bit grey image of the scene (noise and blur as configured), no drop."""
        rois = [r for layer in self._scene(*_state(q, object_pose, qd, object_vel)) if (r := self._lay(layer))]
        # The layers' boxes in fixed point (after all layers: where boxes overlap
        # they hold the final composite), then the work frame back to the background.
        boxes = [(r, np.rint(self._canvas[r[0]:r[1], r[2]:r[3]] * np.float32(_FIX)).astype(np.int16)) for r in rois]
        for y0, y1, x0, x1 in rois:
            self._canvas[y0:y1, x0:x1] = self._background[y0:y1, x0:x1]
        if self._noise is not None:
            return self._noise.apply(self._bg16, boxes, self._rng)
        out = self._bg8.copy()
        for (y0, y1, x0, x1), box in boxes:
            out[y0:y1, x0:x1] = cv2.convertScaleAbs(box, alpha=1.0 / _FIX)  # ≥ 0: rounds to 0..255
        return out

    def render_reference(self, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
                         object_vel: np.ndarray | None = None) -> np.ndarray:
        """The same image by the former full-frame method: the reference for tests and benchmarks.

        Sub-frames over the exposure (enough that a point moves < 0.2 px between
        two) drawn with 16 supersamples per marker pixel and averaged, the PSF
        over the bounding box of everything that moves, float Gaussian noise
        over the whole frame from the camera's generator.
        """
        q, obj, qd, ov = _state(q, object_pose, qd, object_vel)
        poses = [(q, obj)]
        travel = max(layer.travel for layer in self._scene(q, obj, qd, ov))
        k = int(min(9, max(1, math.ceil(travel / 0.2) + 1))) if travel > 0 else 1
        if k > 1:
            s = (np.arange(k) / (k - 1) - 0.5) * self.exposure
            poses = [(q + qd * si, obj + ov * si) for si in s]
        scenes = [self._scene(qq, oo) for qq, oo in poses]
        img = self._background.copy()
        w, h = self.geometry.size
        pad = 3 + int(math.ceil(3 * self.psf_sigma))
        lo = np.min([la.lo for sc in scenes for la in sc], axis=0)
        hi = np.max([la.hi for sc in scenes for la in sc], axis=0)
        x0, y0 = np.floor(lo).astype(int) - pad
        x1, y1 = np.ceil(hi).astype(int) + pad + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 > x0 and y1 > y0:
            acc = np.zeros((y1 - y0, x1 - x0), np.float32)
            for sc in scenes:
                roi = self._sharp[y0:y1, x0:x1].copy()
                for item in (it for layer in sc for it in layer.items):
                    if isinstance(item, _Polygon):
                        _fill_pixels(roi, (x0, y0), item.px, item.value)
                    else:
                        self._supersample_patch(roi, (x0, y0), item)
                acc += roi
            img[y0:y1, x0:x1] = self._psf(acc / len(scenes))
        if self.noise_sigma > 0:
            img += self._rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.noise_sigma)
        np.maximum(img, 0.0, out=img)
        return cv2.convertScaleAbs(img)  # rounds and saturates to 0..255

    def _psf(self, img: np.ndarray) -> np.ndarray:
        if self.psf_sigma <= 0:
            return img
        return cv2.GaussianBlur(img, (0, 0), self.psf_sigma, borderType=cv2.BORDER_REPLICATE)

    # -- scene ----------------------------------------------------------------
    def _scene(self, q: np.ndarray, obj: np.ndarray, qd: np.ndarray | None = None,
               ov: np.ndarray | None = None) -> list[_Layer]:
        """The moving bodies at one pose, as layers in painter's order: object, arm 1, arm 2, base.

        With velocities (and an exposure), each layer also gets its image motion
        over the exposure, from key points at its start and end: the corners of
        the object's and the base's tops (where their markers are), each arm's
        joint points. All points go through the lens in one projection call.
        """
        base_pose = np.array([q[5], q[6], q[4]])
        joints = self.model.joint_points(q)
        d = joints[[1, 2, 4, 5]] - joints[[0, 1, 3, 4]]  # the four links
        n = np.column_stack((-d[:, 1], d[:, 0])) / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
        n *= self.cfg.base.link_radius
        a, b = joints[[0, 1, 3, 4]], joints[[1, 2, 4, 5]]
        links = np.stack((a + n, b + n, b - n, a - n), axis=1)  # (4, 4, 2)
        s = np.arange(16)[:, None] / 16
        links = (links[:, :, None] + s * (np.roll(links, -1, axis=1) - links)[:, :, None]).reshape(4, -1, 2)
        circles = joints[[0, 1, 3, 4], None] + self._circle  # (4, C, 2)
        groups: list[tuple[np.ndarray, float]] = []
        bodies = (("object", obj, self._rod_shape, self.object_top), ("base", base_pose, self._base_shape,
                                                                       self.base_top))
        for _, pose, shape, top in bodies:
            outline = body_to_table(pose, shape)
            groups += [(outline, 0.0), (outline, top)]
        for body, pose, _, _ in bodies:
            outlines = body_to_table(pose, self._patches[body])
            groups += [(o, m.height) for o, m in zip(outlines, self._markers[body], strict=True)]
        groups += [(p, self.arm_height) for p in links] + [(c, self.arm_height) for c in circles]
        moving = qd is not None and self.exposure > 0 and (np.any(qd) or np.any(ov))
        if moving:
            for sgn in (-0.5, 0.5):
                qq, oo = q + qd * (sgn * self.exposure), obj + ov * (sgn * self.exposure)
                jj = self.model.joint_points(qq)
                groups += [(body_to_table(oo, self._rod_shape[::16]), self.object_top),
                           (jj[:3], self.arm_height), (jj[3:], self.arm_height),
                           (body_to_table((qq[5], qq[6], qq[4]), self._base_shape[::16]), self.base_top)]
        px = iter(_project_groups(self.geometry, groups))
        boxes = {}
        for body, _, _, _ in bodies:
            low, high = next(px), next(px)
            hull = cv2.convexHull(np.concatenate((low, high)).astype(np.float32)).reshape(-1, 2).astype(float)
            wall, face = (OBJECT_WALL, OBJECT_TOP) if body == "object" else (BASE_WALL, BASE_TOP)
            boxes[body] = [_Polygon(hull, wall), _Polygon(high, face)]
        for body, pose, _, _ in bodies:
            centres = body_to_table(pose, [m.position for m in self._markers[body]]).reshape(-1, 2)
            boxes[body] += [_Patch(m.id, (c[0], c[1], pose[2]), m.size, m.height, next(px))
                            for m, c in zip(self._markers[body], centres, strict=True)]
        link_px, circle_px = [next(px) for _ in range(4)], [next(px) for _ in range(4)]
        arms = [[_Polygon(link_px[i], ARM_GREY) for i in (2 * k, 2 * k + 1)]
                + [_Polygon(circle_px[i], JOINT_GREY) for i in (2 * k, 2 * k + 1)] for k in (0, 1)]
        start, end = ([next(px) for _ in range(4)] for _ in range(2)) if moving else ([None] * 4, [None] * 4)
        items = [boxes["object"], arms[0], arms[1], boxes["base"]]
        return [_layer(*a) for a in zip(items, start, end, strict=True)]

    # -- fast path: layers --------------------------------------------------------
    def _lay(self, layer: _Layer) -> tuple[int, int, int, int] | None:
        """Draw one layer in its box, blur it (PSF ⊛ its motion) and lay it over the work frame."""
        kernel = _blur_kernel(self.psf_sigma, layer.motion)
        r = kernel.shape[0] // 2 if kernel is not None else 0
        w, h = self.geometry.size
        x0, y0 = np.floor(layer.lo).astype(int) - r - 3
        x1, y1 = np.ceil(layer.hi).astype(int) + r + 4
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return None
        # Silhouettes straight into 8-bit grey × coverage and coverage: OpenCV's
        # anti-aliased fill blends over what is there, old·(1-α) + colour·α,
        # which is the painter's "over" of premultiplied layers.
        P8 = np.zeros((y1 - y0, x1 - x0), np.uint8)
        A8 = np.zeros_like(P8)
        for item in layer.items:
            if isinstance(item, _Polygon):
                pts = [np.rint((item.px - (x0, y0)) * (1 << _SUB)).astype(np.int32)]
                cv2.fillPoly(P8, pts, round(item.value), cv2.LINE_AA, _SUB)
                cv2.fillPoly(A8, pts, 255, cv2.LINE_AA, _SUB)
        P = P8.astype(np.float32)
        A = A8.astype(np.float32)
        A *= np.float32(1 / 255)
        for item in layer.items:
            if isinstance(item, _Patch) and item.id not in self.hidden:
                self._paint_patch(P, A, (x0, y0), item)
        if kernel is None and self.psf_sigma > 0:  # at rest: the separable PSF alone
            P, A = self._psf(P), self._psf(A)
        elif kernel is not None:
            P = cv2.filter2D(P, -1, kernel, borderType=cv2.BORDER_REPLICATE)
            A = cv2.filter2D(A, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        c = self._canvas[y0:y1, x0:x1]
        c *= 1.0 - A
        c += P
        return y0, y1, x0, x1

    def _paint_patch(self, P: np.ndarray, A: np.ndarray, off: tuple[int, int], patch: _Patch) -> None:
        """A marker's print over the layer: one projective map per pixel, then the pre-filtered print."""
        hgt, wid = P.shape
        px = patch.px - off
        bx0, by0 = np.maximum(np.floor(px.min(axis=0)).astype(int) - 2, 0)
        bx1, by1 = np.minimum(np.ceil(px.max(axis=0)).astype(int) + 3, (wid, hgt))
        if bx1 <= bx0 or by1 <= by0:
            return
        sp, sa = self._sample_print(patch, (off[0] + bx0, off[1] + by0), (by1 - by0, bx1 - bx0))
        b = 1.0 - sa
        p, al = P[by0:by1, bx0:bx1], A[by0:by1, bx0:bx1]
        p *= b
        p += sp
        al *= b
        al += sa

    def _sample_print(self, patch: _Patch, origin: tuple[int, int], shape: tuple[int, int]
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(grey × coverage, coverage) of a marker's print at the pixels of a box of the image."""
        pr = self._prints[patch.id]
        if patch.height not in self._hinv:
            self._hinv[patch.height] = np.linalg.inv(self.geometry.plane_homography(patch.height))
        cx, cy, th = patch.pose
        c, s = math.cos(th), math.sin(th)
        # Table point on the marker's plane → print texel (the map's pixel-centre
        # convention: texel i's centre is at i). Print columns run along the
        # marker's x, rows downwards in the print, i.e. along the body's -y
        # (the print is read from above, unmirrored).
        k = self._cells * pr.texels_per_cell / patch.size
        o = pr.margin + (self._cells / 2 + QUIET_CELLS) * pr.texels_per_cell - 0.5
        to_print = np.array([[k * c, k * s, o - k * (c * cx + s * cy)],
                             [k * s, -k * c, o - k * (s * cx - c * cy)], [0.0, 0.0, 1.0]])
        x0, y0 = origin
        h, w = shape
        m = cv2.perspectiveTransform(self._norm[y0:y0 + h, x0:x0 + w], to_print @ self._hinv[patch.height])
        # Two one-channel remaps cost less than one two-channel remap.
        return (cv2.remap(pr.P, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                cv2.remap(pr.A, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))

    def _render_table(self, seed: int) -> np.ndarray:
        """Sharp background: granite texture on z = 0 and the fixed table markers."""
        w, h = self.geometry.size
        xy = cv2.perspectiveTransform(self._norm, np.linalg.inv(self.geometry.plane_homography(0.0)))
        x, y = xy[..., 0], xy[..., 1]
        rng = np.random.default_rng(seed + 7919)
        tex = np.zeros((h, w), np.float32)
        for _ in range(10):
            k = 2 * math.pi / rng.uniform(0.01, 0.25)
            a = rng.uniform(0, 2 * math.pi)
            tex += np.cos(np.float32(k * math.cos(a)) * x + np.float32(k * math.sin(a)) * y
                          + np.float32(rng.uniform(0, 6.3)))
        img = np.float32(TABLE_GREY) + np.float32(3.0) * tex
        for m in self._markers["table"]:
            px = self.geometry.project_at(m.position + self._patch_shape * m.size, m.height)
            patch = _Patch(m.id, (m.position[0], m.position[1], 0.0), m.size, m.height, px)
            x0, y0 = np.maximum(np.floor(px.min(axis=0)).astype(int) - 2, 0)
            x1, y1 = np.minimum(np.ceil(px.max(axis=0)).astype(int) + 3, (w, h))
            if x1 > x0 and y1 > y0:
                sp, sa = self._sample_print(patch, (x0, y0), (y1 - y0, x1 - x0))
                region = img[y0:y1, x0:x1]
                region *= 1.0 - sa
                region += sp
        return img

    # -- reference path: supersampled markers ----------------------------------
    def _supersample_patch(self, img: np.ndarray, off: tuple[int, int], patch: _Patch) -> None:
        """A marker over `img` (a box at `off`), each pixel the mean of 16 exact samples through the lens."""
        cells = self._cells
        texture = self._textures[patch.id]
        px = patch.px - off
        hgt, wid = img.shape
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, wid), min(y1, hgt)
        if x1 <= x0 or y1 <= y0:
            return
        gx0, gy0 = x0 + off[0], y0 + off[1]
        gx1, gy1 = x1 + off[0], y1 + off[1]
        # Exact mapping at the pixel centres (and one beyond, for the local
        # derivatives): normalized image → the marker's plane → its own frame.
        n = self._norm[max(gy0 - 1, 0):gy1 + 1, max(gx0 - 1, 0):gx1 + 1].astype(np.float64)
        Hinv = np.linalg.inv(self.geometry.plane_homography(patch.height))
        hx = Hinv[0, 0] * n[..., 0] + Hinv[0, 1] * n[..., 1] + Hinv[0, 2]
        hy = Hinv[1, 0] * n[..., 0] + Hinv[1, 1] * n[..., 1] + Hinv[1, 2]
        hw = Hinv[2, 0] * n[..., 0] + Hinv[2, 1] * n[..., 1] + Hinv[2, 2]
        cth, sth = math.cos(patch.pose[2]), math.sin(patch.pose[2])
        dx, dy = hx / hw - patch.pose[0], hy / hw - patch.pose[1]
        col = ((cth * dx + sth * dy) / patch.size + 0.5) * cells
        row = ((sth * dx - cth * dy) / patch.size + 0.5) * cells
        # Within a pixel the mapping is affine to well below 1e-4 px: samples
        # off the centre use the centre's value plus the local derivatives.
        cu, cv = np.gradient(col, axis=1), np.gradient(col, axis=0)
        ru, rv = np.gradient(row, axis=1), np.gradient(row, axis=0)
        sl = (slice(gy0 - max(gy0 - 1, 0), gy0 - max(gy0 - 1, 0) + (y1 - y0)),
              slice(gx0 - max(gx0 - 1, 0), gx0 - max(gx0 - 1, 0) + (x1 - x0)))
        col, row, cu, cv, ru, rv = (a[sl].astype(np.float32) for a in (col, row, cu, cv, ru, rv))
        o = self._offsets.astype(np.float32)
        sc = col[None] + o[:, 0, None, None] * cu[None] + o[:, 1, None, None] * cv[None]
        sr = row[None] + o[:, 0, None, None] * ru[None] + o[:, 1, None, None] * rv[None]
        lim = np.float32(cells / 2 + QUIET_CELLS)
        mid = np.float32(cells / 2)
        inside = (np.abs(sc - mid) <= lim) & (np.abs(sr - mid) <= lim)
        in_code = (sc >= 0) & (sc < cells) & (sr >= 0) & (sr < cells)
        ci = np.clip(sc.astype(np.int32), 0, cells - 1)
        ri = np.clip(sr.astype(np.int32), 0, cells - 1)
        val = np.where(in_code, texture[ri, ci], np.float32(1.0)) * np.float32(PAPER - INK) + np.float32(INK)
        cov = inside.mean(axis=0, dtype=np.float32)
        paint = np.where(inside, val, np.float32(0.0)).sum(axis=0) / np.float32(len(o))
        region = img[y0:y1, x0:x1]
        region *= 1.0 - cov
        region += paint


def _state(q, object_pose, qd, object_vel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    q = np.asarray(q, float)
    obj = np.asarray(object_pose, float)
    qd = np.zeros(7) if qd is None else np.asarray(qd, float)
    ov = np.zeros(3) if object_vel is None else np.asarray(object_vel, float)
    return q, obj, qd, ov


def _project_groups(geometry: CameraGeometry, groups: list[tuple[np.ndarray, float]]) -> list[np.ndarray]:
    """Pixels of several point sets (table xy (N, 2) on the plane z = h), in one projection call."""
    xy = np.concatenate([g for g, _ in groups])
    z = np.concatenate([np.full(len(g), h) for g, h in groups])
    px = geometry.project(np.column_stack((xy, z)))
    return np.split(px, np.cumsum([len(g) for g, _ in groups])[:-1])


def _fill_pixels(roi: np.ndarray, off: tuple[int, int], px: np.ndarray, value: float) -> None:
    """A polygon (image pixels) over a float box at `off`: anti-aliased coverage, then blended."""
    mask = np.zeros(roi.shape, np.uint8)
    cv2.fillPoly(mask, [np.rint((px - off) * (1 << _SUB)).astype(np.int32)], 255, cv2.LINE_AA, _SUB)
    a = mask.astype(np.float32) / 255.0
    roi *= 1.0 - a
    roi += a * np.float32(value)


def _blur_kernel(sigma: float, d: np.ndarray) -> np.ndarray | None:
    """2-D kernel: Gaussian PSF (σ px) convolved with the segment [-d/2, d/2]; None when d is nil.

    The segment is integrated by the midpoint rule with samples 0.05 px apart;
    each sample is the PSF centred there and sampled at the pixel offsets
    (normalized, as cv2.GaussianBlur's kernel is). With σ = 0 the PSF is the
    linear-interpolation tent, so the kernel is the segment alone.
    """
    length = float(np.hypot(*d))
    if length < 1e-3:
        return None
    reach = max(abs(d[0]), abs(d[1])) / 2
    r = int(math.ceil(3 * sigma + reach)) if sigma > 0 else int(math.ceil(reach)) + 1
    n = max(2, math.ceil(length / 0.05))
    s = (np.arange(n) + 0.5) / n - 0.5
    x = np.arange(-r, r + 1)
    def profile(c):  # (n, 2r+1) weights of the samples at offsets c
        u = x[None, :] - c[:, None]
        w = np.exp(-0.5 * (u / sigma) ** 2) if sigma > 0 else np.maximum(0.0, 1.0 - np.abs(u))
        return w / w.sum(axis=1, keepdims=True)
    return np.einsum("ni,nj->ij", profile(s * d[1]), profile(s * d[0])).astype(np.float32) / n


_LENS_CACHE: dict[bytes, np.ndarray] = {}


def _lens_map(geometry: CameraGeometry) -> np.ndarray:
    """Undistorted normalized coordinates of every pixel centre, (height, width, 2) float32.

    Undistorting a whole frame to convergence takes most of a second, and
    every camera with the same intrinsics shares the result (read-only), so
    it is kept for the last two lenses asked for.
    """
    key = geometry.K.tobytes() + np.asarray(geometry.dist, float).tobytes() + bytes(str(geometry.size), "ascii")
    if key not in _LENS_CACHE:
        norm = np.ascontiguousarray(geometry.normalized_grid(), np.float32)
        norm.flags.writeable = False
        if len(_LENS_CACHE) >= 2:
            _LENS_CACHE.pop(next(iter(_LENS_CACHE)))
        _LENS_CACHE[key] = norm
    return _LENS_CACHE[key]


def _densify(poly: np.ndarray, per_edge: int = 16) -> np.ndarray:
    """Points along a closed polygon's edges, so straight table edges bend with the lens."""
    poly = np.asarray(poly, float)
    s = np.arange(per_edge)[:, None] / per_edge
    return np.concatenate([a + s * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)])


def random_scene(cfg: TestbedConfig, rng: np.random.Generator, clearance: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A random scene for vision tests and benchmarks: (q, qd, object pose, object velocity).

    The base anywhere in view at any heading, joints in their usual ranges,
    velocities up to cfg.limits, and the object at least `clearance` from the
    base centre so no arm passes over it (occlusion is tested on purpose, not
    by chance).
    """
    lim = cfg.limits
    q = np.array([*rng.uniform([0.3, -1.2, 1.8, 0.3], [1.3, -0.3, 2.8, 1.2]), rng.uniform(-math.pi, math.pi),
                  *rng.uniform([-1.2, -0.8], [1.2, 0.8])])
    centre = body_to_table((q[5], q[6], q[4]), [np.mean(cfg.base.x_range), np.mean(cfg.base.y_range)])
    while True:
        obj = np.array([*rng.uniform([-1.5, -1.1], [1.5, 1.1]), rng.uniform(-math.pi, math.pi)])
        if np.linalg.norm(obj[:2] - centre) > clearance:
            break
    w_j, w_b = math.radians(lim.joint_speed_deg), math.radians(lim.base_rate_deg)
    qd = np.array([*rng.uniform(-w_j, w_j, 4), rng.uniform(-w_b, w_b),
                   *rng.uniform(-1, 1, 2) * lim.base_speed / math.sqrt(2)])
    ov = np.array([*rng.uniform(-1, 1, 2) * lim.base_speed / math.sqrt(2), rng.uniform(-w_b, w_b)])
    return q, qd, obj, ov
