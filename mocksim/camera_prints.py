"""Printed targets the mock camera sees: marker prints and calibration boards, and their sampling.

A print is premultiplied grey `P` (grey × coverage) and coverage `A`, float32
texels, pre-filtered with the footprint of the pixel it will be sampled at (a
Gaussian of the variance of the 1-px box, 1/12 px²), so bilinear sampling at
a pixel centre gives about the pixel's mean over its area, as supersampling
would, with no quantization of edge positions. `sample` maps the pixels of a
box of the image through the lens (the undistorted normalized coordinates of
every pixel, the lens map) and one projective map onto the print: corners
land where the camera model says, distortion included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# Grey levels of the prints (8-bit): dark ink, white paper.
INK, PAPER = 25.0, 225.0
QUIET_CELLS = 1.5  # white margin around every printed marker, in cells
TEXELS_PER_PIXEL = 4  # resolution of the marker prints


def _prefilter(im: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(im, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)


@dataclass(frozen=True)
class MarkerPrint:
    """A marker's print (grey × coverage, coverage) pre-filtered for its pixel size.

    `opaque` is the print laid over a uniform face of grey `face` (uint8: P + face·(1 - A)),
    for a marker whose print and its transparent rim lie inside that face: one remap draws
    it, the rim blending into the face it lies on.
    """

    P: np.ndarray  # (n, n) float32, grey × coverage
    A: np.ndarray  # (n, n) float32, coverage
    texels_per_cell: int
    margin: int  # transparent texels around the white margin
    opaque: np.ndarray | None = None
    face: float = 0.0

    @classmethod
    def make(cls, bits: np.ndarray, cell_px: float, face: float | None = None) -> MarkerPrint:
        """The print of one marker (`bits` cells×cells, 0/255) seen at `cell_px` pixels per cell.

        Cell edges fall on texel edges (T even, so the 1.5-cell margin is whole
        texels). (The exact footprint, a box turned with the marker, renders
        markers more accurately than the pipeline's corner-noise model expects:
        that model was fitted on the supersampling renderer, whose aliasing added
        error; the Gaussian keeps the pipeline's accuracy figures and NEES.)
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
        P, A = _prefilter(P, sigma), _prefilter(A, sigma)
        opaque = None if face is None else np.clip(np.rint(P + np.float32(face) * (1 - A)), 0, 255).astype(np.uint8)
        return cls(P, A, T, margin, opaque, 0.0 if face is None else float(face))

    def rim_m(self, size: float, cells: int) -> float:
        """Half the side of the whole print (white margin and transparent rim), m."""
        return (cells / 2 + QUIET_CELLS) * size / cells + self.margin * size / (cells * self.texels_per_cell)


def print_map(norm: np.ndarray, hinv: np.ndarray, pose: tuple[float, float, float], size: float,
              cells: int, pr: MarkerPrint) -> np.ndarray:
    """Texel coordinates (h, w, 2) float32 of the pixels whose lens map is `norm` (h, w, 2).

    `hinv` takes undistorted normalized coordinates to the marker's plane (table x, y);
    the marker's centre and the print's rotation are `pose`. Texel i's centre is at i
    (cv2.remap's convention); print columns run along the marker's x, rows downwards in
    the print, i.e. along the body's -y (the print is read from above, unmirrored). A
    camera looking straight down sees horizontal planes through an affine map (the
    homography's last row is (0, 0, c)), applied as such, at a third of the cost.
    """
    cx, cy, th = pose
    c, s = math.cos(th), math.sin(th)
    k = cells * pr.texels_per_cell / size
    o = pr.margin + (cells / 2 + QUIET_CELLS) * pr.texels_per_cell - 0.5
    rows = [[k * c, k * s, o - k * (c * cx + s * cy)], [k * s, -k * c, o - k * (s * cx - c * cy)]]
    (g0, g1, g2), (h0, h1, h2), (w0, w1, w2) = hinv.tolist()
    if abs(w0) + abs(w1) <= 1e-12 * abs(w2):  # affine: H's last row is hinv's, (0, 0, w2)
        # the top rows of to_print @ hinv / w2 in scalar math (six markers a frame); cv2.transform
        # applies them in float32
        return cv2.transform(norm, np.array([[(a * g0 + b * h0 + t * w0) / w2, (a * g1 + b * h1 + t * w1) / w2,
                                               (a * g2 + b * h2 + t * w2) / w2] for a, b, t in rows]))
    return cv2.perspectiveTransform(norm, np.array(rows + [[0.0, 0.0, 1.0]]) @ hinv)


def sample(texture: np.ndarray, m: np.ndarray) -> np.ndarray:
    """`texture` sampled bilinearly at texel coordinates `m`, zero outside."""
    return cv2.remap(texture, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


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
        return cls(_prefilter(P, sigma), _prefilter(A, sigma), k, (nx * side, ny * side), (m + pad) / k)
