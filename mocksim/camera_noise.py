"""The mock camera's sensor: Gaussian read noise and rounding to 8 bits, at the cost of a copy.

A frame is the static background (table, fixed markers, lighting: never
changes) with the moving bodies' boxes over it. Noise everywhere every frame
would be a full-frame pass; instead:

- the **background** comes pre-noised: a bank of `BANK` frames, each
  round(background + n) with n an i.i.d. N(0, σ²) field, made once; a frame
  copies one of them, picked by the camera's seeded generator among those not
  used in the last `RECENT` frames. So any two frames less than `RECENT + 1`
  apart have independent noise everywhere, and the background's noise repeats
  only between frames further apart, on pixels that nothing measures:
- the **measured boxes** get fresh noise every frame: each moving body's box
  and each fixed table marker's box (`fresh`, given at construction) is
  round(value + s·w) with w a window of one of `FIELDS` i.i.d. N(0, σ²) fields
  at a random offset and s a random sign, all drawn per frame. A pixel's noise
  in two frames there is independent unless both draw the same field, offset
  and sign (chance 1 / (2·FIELDS·(PAD+1)²) ≈ 1.5e-5 per pair of frames).

Per pixel the noise is N(0, σ²) and the rounding to integers adds 1/12 grey²
as in any camera, so the 8-bit frame's per-pixel σ is √(σ² + 1/12); pixels
are independent of their neighbours; the same seed gives the same frames bit
for bit. With σ = 0 the frame is the rounded image, nothing drawn.

A frame is not a full-frame copy either, when it can be helped: each bank entry
keeps the last frame made from it, and when that frame is no longer held by
anyone (its only reference is the sensor's), the next frame from that entry is
written into it, its previous boxes put back from the bank first. Frames are
read-only (a consumer writing into one would write into a later frame).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

Box = tuple[int, int, int, int]  # y0, y1, x0, x1


class SensorNoise:
    BANK = 8
    RECENT = 4
    FIELDS = 2
    PAD = 128

    def __init__(self, background: np.ndarray, sigma: float, seed: int, fresh: list[Box] = ()):
        """`background` is the noise-free static image (float32, grey levels)."""
        self.sigma = float(sigma)
        self.background = background
        self.fresh = [(b, np.ascontiguousarray(background[b[0]:b[1], b[2]:b[3]])) for b in fresh]
        self.clean = cv2.convertScaleAbs(background)  # ≥ 0: rounds to 0..255
        self._recent: list[int] = []
        self._made: list[np.ndarray | None] = [None] * self.BANK  # the last frame from each bank entry
        self._written: list[list[Box]] = [[] for _ in range(self.BANK)]  # and its boxes
        self._highs: dict[int, np.ndarray] = {}
        if self.sigma <= 0:
            return
        h, w = background.shape
        rng = np.random.default_rng([seed, 0x6E6F697365])
        s = np.float32(self.sigma)
        self.fields = [rng.standard_normal((h + self.PAD, w + self.PAD), np.float32) * s
                       for _ in range(self.FIELDS)]
        self.bank = [cv2.add(background, rng.standard_normal((h, w), np.float32) * s, dtype=cv2.CV_8U)
                     for _ in range(self.BANK)]

    def frame(self, boxes: list[tuple[Box, np.ndarray]], rng: np.random.Generator) -> np.ndarray:
        """The uint8 frame: the background with `boxes` (their noise-free float32 values) over it,
        in order (a later box over an earlier one), noise and rounding as above."""
        if self.sigma <= 0:
            out = self.clean.copy()
            for (y0, y1, x0, x1), value in boxes:
                out[y0:y1, x0:x1] = cv2.convertScaleAbs(value)
            return out
        every = self.fresh + boxes
        n = len(every)
        if n not in self._highs:
            self._highs[n] = np.array([self.BANK - self.RECENT] + [self.FIELDS, self.PAD + 1, self.PAD + 1, 2] * n)
        draws = rng.integers(0, self._highs[n]).tolist()
        free = [k for k in range(self.BANK) if k not in self._recent]
        k = free[draws[0]]
        self._recent = (self._recent + [k])[-self.RECENT:]
        out = self._reuse(k)
        self._written[k] = [box for box, _ in every]
        for i, ((y0, y1, x0, x1), value) in enumerate(every):
            f, oy, ox, sign = draws[1 + 4 * i:5 + 4 * i]
            noise = self.fields[f][y0 + oy:y1 + oy, x0 + ox:x1 + ox]
            (cv2.add if sign else cv2.subtract)(value, noise, dst=out[y0:y1, x0:x1], dtype=cv2.CV_8U)
        out.flags.writeable = False
        return out

    def _reuse(self, k: int) -> np.ndarray:
        """A writable frame holding bank entry k: the last one made from it if nobody else holds
        it (its boxes put back), else a copy of the entry."""
        out = self._made[k]
        if out is not None and sys.getrefcount(out) <= 3:  # the list, `out`, the call's argument
            out.flags.writeable = True
            bank = self.bank[k]
            for y0, y1, x0, x1 in self._written[k]:
                out[y0:y1, x0:x1] = bank[y0:y1, x0:x1]
            return out
        out = self._made[k] = self.bank[k].copy()
        return out
