"""The fast path's drawing: moving layers into the sharp scene, each blurred in its own box.

The canvas is the static scene's sharp image in 8-bit grey (the camera's own
pixel format: mono8), restored box by box after every frame. A frame:

1. every layer is drawn sharp over the canvas in painter's order, only
   inside its box: silhouettes as anti-aliased polygons (OpenCV's AA fill
   blends edge pixels with what is under them: the painter's "over"),
   markers by sampling their prints through the lens (`camera_prints`): a
   marker whose print lies inside its body's top is one remap of the print
   laid over the top's grey, written straight into the canvas (pixels that
   map outside the print keep the face drawn under it); one whose print
   overhangs its top is blended with its coverage;
2. each layer's box (its bounds plus the kernel's reach) is filtered from the
   canvas with the PSF and that layer's motion blur (`camera_motion`): what
   the lens and the exposure make of the scene there, the background under
   the body included. Where two boxes overlap the later layer's kernel is
   used (they differ by sub-pixel motions);
3. the boxes' float values go to the sensor (`camera_noise`), and the canvas
   is put back.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from testbed.mocksim import camera_motion
from testbed.mocksim.camera_bodies import SUB, Layer, Patch, Polygon
from testbed.mocksim.camera_prints import MarkerPrint, print_map, sample
from testbed.mocksim.camera_scene import HomographyCache

Box = tuple[int, int, int, int]  # y0, y1, x0, x1


class LayerPainter:
    def __init__(self, sharp: np.ndarray, norm: np.ndarray, hinv: HomographyCache,
                 prints: dict[int, MarkerPrint], cells: int, psf_sigma: float):
        self.sharp8 = cv2.convertScaleAbs(sharp)
        self.canvas = self.sharp8.copy()
        self.norm = norm
        self.hinv = hinv
        self.prints = prints
        self.cells = cells
        self.psf_sigma = psf_sigma
        self.size = (sharp.shape[1], sharp.shape[0])

    def paint(self, layers: list[Layer], hidden: set[int]) -> list[tuple[Box, np.ndarray]]:
        """Each layer's box and its noise-free float32 image, in painter's order."""
        sigma = self.psf_sigma
        drawn = []
        for layer in layers:
            kx, ky = camera_motion.kernels(sigma, layer.motion)
            r = max(len(kx), len(ky)) // 2  # the kernel's reach
            box = self._draw(layer, hidden, r + 3)
            if box is not None:
                drawn.append((box, kx, ky, r, layer.motion))
        out = [(box, self._blurred(box, kx, ky, r, motion)) for box, kx, ky, r, motion in drawn]
        canvas, sharp = self.canvas, self.sharp8
        for (y0, y1, x0, x1), *_ in drawn:
            canvas[y0:y1, x0:x1] = sharp[y0:y1, x0:x1]
        return out

    def _draw(self, layer: Layer, hidden: set[int], pad: int) -> Box | None:
        w, h = self.size
        (xa, ya), (xb, yb) = layer.lo.tolist(), layer.hi.tolist()
        x0, y0 = max(math.floor(xa) - pad, 0), max(math.floor(ya) - pad, 0)
        x1, y1 = min(math.ceil(xb) + pad + 1, w), min(math.ceil(yb) + pad + 1, h)
        if x1 <= x0 or y1 <= y0:
            return None
        canvas = self.canvas
        for item in layer.items:
            if item.__class__ is Polygon:
                cv2.fillPoly(canvas, [item.fixed], round(item.value), cv2.LINE_AA, SUB)
            elif item.id not in hidden:
                self._patch(item)
        return y0, y1, x0, x1

    def _patch(self, patch: Patch) -> None:
        x0, y0, x1, y1 = patch.bounds
        w, h = self.size
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return
        pr = self.prints[patch.id]
        m = print_map(self.norm[y0:y1, x0:x1], self.hinv[patch.height], patch.pose, patch.size, self.cells, pr)
        region = self.canvas[y0:y1, x0:x1]
        if pr.opaque is not None:
            cv2.remap(pr.opaque, m, None, cv2.INTER_LINEAR, dst=region, borderMode=cv2.BORDER_TRANSPARENT)
            return
        f = region.astype(np.float32)
        f *= 1.0 - sample(pr.A, m)
        f += sample(pr.P, m)
        cv2.convertScaleAbs(f, dst=region)

    def _blurred(self, box: Box, kx: np.ndarray, ky: np.ndarray, r: int, motion: tuple[float, float]) -> np.ndarray:
        y0, y1, x0, x1 = box
        if self.psf_sigma <= 0 and motion == (0.0, 0.0):
            return self.canvas[y0:y1, x0:x1].astype(np.float32)
        w, h = self.size
        ey0, ex0 = max(y0 - r, 0), max(x0 - r, 0)
        src = self.canvas[ey0:min(y1 + r, h), ex0:min(x1 + r, w)]
        return camera_motion.blur(src, kx, ky)[y0 - ey0:y1 - ey0, x0 - ex0:x1 - ex0]
