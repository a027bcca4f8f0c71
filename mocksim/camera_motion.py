"""What the optics and the exposure do to a moving body's image: the lens PSF and motion blur.

A body moving by d pixels during the exposure leaves the mean of its images
along the segment [-d/2, d/2] (centred on the mid-exposure pose, where it is
drawn), seen through the lens' point-spread function (a Gaussian of σ px).
Its kernel is the PSF convolved with the segment. Here it is applied as two
1-D kernels, along image x and y, each the PSF convolved with the segment's
component on that axis:

    k(x) = [Φ((x + L/2) / σ) - Φ((x - L/2) / σ)] / L,    L = |d_x| (or |d_y|)

(the PSF sampled at the pixel offsets, as cv2.GaussianBlur's kernel is,
normalized to sum 1). That is exact for motion along an image axis; in
another direction it has the exact mean and variances along x and y and drops
only their covariance d_x·d_y/12: at the rate limits over a 4 ms exposure a
marker moves < 0.3 px (< 0.004 px² of covariance, against the PSF's 0.36 px²),
an arm's tip < 0.7 px.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_STEP = 0.01  # px: motions are quantized to this (a kernel's centroid moves by < 0.005 px)
_cache: dict[tuple[float, int], np.ndarray] = {}


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def axis_kernel(sigma: float, length: float) -> np.ndarray:
    """1-D kernel (2r+1,) float32: PSF of σ px convolved with a segment of `length` px, centred.

    With σ = 0 the PSF is the linear-interpolation tent (what sampling a moving
    edge at sub-pixel positions gives), so the kernel is the segment alone.
    """
    key = (sigma, round(abs(length) / _STEP))
    k = _cache.get(key)
    if k is not None:
        return k
    length = key[1] * _STEP
    reach = length / 2
    r = int(math.ceil(3 * sigma + reach)) if sigma > 0 else int(math.ceil(reach)) + 1
    x = np.arange(-r, r + 1, dtype=float)
    if sigma > 0 and length > 1e-9:
        w = np.array([_phi((u + reach) / sigma) - _phi((u - reach) / sigma) for u in x])
    elif sigma > 0:
        w = np.exp(-0.5 * (x / sigma) ** 2)
    else:  # tent ⊛ segment, by the midpoint rule with samples 0.05 px apart
        n = max(2, math.ceil(length / 0.05))
        s = ((np.arange(n) + 0.5) / n - 0.5) * length
        w = np.maximum(0.0, 1.0 - np.abs(x[None, :] - s[:, None])).sum(axis=0)
    k = (w / w.sum()).astype(np.float32)
    if len(_cache) > 512:
        _cache.clear()
    _cache[key] = k
    return k


def kernels(sigma: float, motion: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The x and y kernels of a layer moving by `motion` (dx, dy px) over the exposure."""
    return axis_kernel(sigma, motion[0]), axis_kernel(sigma, motion[1])


def blur(src: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    """`src` (uint8 or float32) through the kernels `kx`, `ky` (`kernels`): float32."""
    return cv2.sepFilter2D(src, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REPLICATE)
