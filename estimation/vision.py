"""The vision pipeline: marker corners → planar poses of the base and the object.

Per frame (`VisionPipeline.process`):

1. Reject bad frames (undecodable, empty, wrong size or format, black,
   saturated) with a counted reason and no observation.
2. Detect markers (`markers.MarkerDetector`, tracked between frames).
3. Every marker lies on a known horizontal plane (its configured height), so
   its corners are back-projected onto that plane: undistort, then the plane
   homography (`CameraGeometry.backproject`). That fixes the top-down
   ambiguity a free planar PnP has (a marker seen straight down has two
   poses of nearly equal error): the plane is known, only (x, y, φ) is not.
   A marker whose corners do not fit its printed square (reprojection RMS
   above `max_reprojection_px`) is rejected; so are unknown ids.
4. All corners of a body's markers are fitted together to the body's marker
   layout by weighted Gauss-Newton on (x, y, θ) (a rigid 2-D fit; each corner
   weighted by the information of its back-projection, J_iᵀ J_i / σ², where
   J_i = ∂pixel/∂(x, y) on the marker's plane and σ the corner noise). A
   marker that disagrees with the others (its corners' RMS residual above
   `max_fit_residual_px`) is dropped and the fit repeated; two markers that
   disagree reject the body. The covariance is the inverse of the
   Gauss-Newton information, i.e. the corner noise propagated to the pose.
5. Outputs: `PoseObservation` of the base (x, y, θ0 of O, the origin of the
   body frame C_B) and of the object (rod centre and long-axis angle), and a
   `GripPointsObservation` (the two gripping points of cfg.object, n_o and
   their 4×4 covariance by the Jacobian of the points with respect to the
   rod pose), all stamped with the frame's CAPTURE time.

Nothing here raises on bad input: every problem is a reason in `counters`.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np

from testbed.estimation.camera_model import UNDISTORT_ITERATIONS, plane_jacobian
from testbed.estimation.markers import MarkerDetection, MarkerDetector
from testbed.messages import GripPointsObservation, PoseObservation
from testbed.model.camera_geometry import CameraGeometry, Frame
from testbed.model.frames import wrap

# Corner noise of the detector (px, 1 σ per coordinate) for a marker imaged at
# 4 px per cell, and how it grows on smaller markers: σ = σ0 (cell_px / 4)^-p.
# Measured on mock-rendered frames of the default camera (noise 2 grey levels,
# PSF 0.6 px, blur on) as the σ that makes the pose errors consistent (see
# tests/integration/test_vision_pipeline.py); a lab re-measures it on its own camera (the
# spread of the poses of static markers). The effective σ is what reaches the
# pose: it leaves out error modes that only scale a marker about its centre.
CORNER_SIGMA_PX = 0.0159
CORNER_SIGMA_EXPONENT = 0.75
_LEVELS = np.arange(256.0)  # the grey levels of an 8-bit image

Observation = PoseObservation | GripPointsObservation


def square_corners(size: float) -> np.ndarray:
    """Corners of a printed marker in its own frame, OpenCV order (TL, TR, BR, BL).

    The print is read from above unmirrored: its top edge is along the body's
    +y, its left edge along -x (the camera convention of camera_geometry).
    """
    s = size / 2
    return np.array([[-s, s], [s, s], [s, -s], [-s, -s]])


_UNIT_SQUARE_Z = square_corners(1.0) @ [1.0, 1j]  # the unit square's corners as x + i y


@dataclass(frozen=True)
class RigidFit:
    pose: np.ndarray  # (x, y, θ)
    cov: np.ndarray  # 3×3
    residual: np.ndarray  # (N,) per-corner residual length in units of its σ (√(rᵀ W r))


def fit_rigid(model: np.ndarray, measured: np.ndarray, info: np.ndarray, iterations: int = 2) -> RigidFit:
    """Pose (x, y, θ) carrying body points `model` (N, 2) onto `measured` (N, 2).

    `info` (N, 2, 2) is each measured point's information matrix (inverse
    covariance, symmetric). Starts from the closed-form (Procrustes) solution,
    then Gauss-Newton; the covariance is the inverse information of the fit.
    Written out in scalars: for the few dozen corners of a body, Python's float arithmetic
    costs half what numpy's calls on (N, 2) arrays do.
    """
    pts = list(zip(model.tolist(), measured.tolist(), info.reshape(-1, 4).tolist(), strict=True))
    th, tx, ty = _procrustes(pts)
    for _ in range(max(iterations, 1)):
        H, g = _gauss_newton_terms(pts, th, tx, ty)
        cov = _inverse3(*H)
        if iterations:
            (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = cov
            tx += a0 * g[0] + a1 * g[1] + a2 * g[2]
            ty += b0 * g[0] + b1 * g[1] + b2 * g[2]
            th += c0 * g[0] + c1 * g[1] + c2 * g[2]
    c, s = math.cos(th), math.sin(th)
    res = []
    for (mx, my), (ux, uy), (w00, w01, w10, w11) in pts:
        rx, ry = ux - (c * mx - s * my) - tx, uy - (s * mx + c * my) - ty
        res.append(math.sqrt(w00 * rx * rx + (w01 + w10) * rx * ry + w11 * ry * ry))
    return RigidFit(np.array([tx, ty, wrap(th)]), np.array(cov), np.array(res))


def _procrustes(pts: list) -> tuple[float, float, float]:
    """Closed-form rigid 2-D fit (θ, tx, ty) with measured ≈ R(θ) model + t, equal weights:
    θ = atan2(Σ a × b, Σ a·b) of the centred model and measured points a, b."""
    n = len(pts)
    mcx = sum(p[0][0] for p in pts) / n
    mcy = sum(p[0][1] for p in pts) / n
    ucx = sum(p[1][0] for p in pts) / n
    ucy = sum(p[1][1] for p in pts) / n
    dot = cross = 0.0
    for (mx, my), (ux, uy), _ in pts:
        ax, ay, bx, by = mx - mcx, my - mcy, ux - ucx, uy - ucy
        dot += ax * bx + ay * by
        cross += ax * by - ay * bx
    th = math.atan2(cross, dot)
    c, s = math.cos(th), math.sin(th)
    return th, ucx - (c * mcx - s * mcy), ucy - (s * mcx + c * mcy)


def _gauss_newton_terms(pts: list, th: float, tx: float, ty: float) -> tuple[tuple, tuple]:
    """Information H (its six sums h00, h01, h11, h02, h12, h22) and gradient g (3,) of the rigid
    fit at (tx, ty, th).

    Point n's Jacobian is [I, p_n] with p_n = ∂(R m_n)/∂θ = R J m_n and r_n its residual:
    H = Σ [[W, W p], [pᵀ W, pᵀ W p]], g = Σ [W r, pᵀ W r].
    """
    c, s = math.cos(th), math.sin(th)
    h00 = h01 = h11 = h02 = h12 = h22 = g0 = g1 = g2 = 0.0
    for (mx, my), (ux, uy), (w00, w01, _, w11) in pts:
        rx, ry = c * mx - s * my, s * mx + c * my  # R m; p = R J m = (-ry, rx)
        ex, ey = ux - rx - tx, uy - ry - ty
        wpx, wpy = w01 * rx - w00 * ry, w11 * rx - w01 * ry
        h00 += w00
        h01 += w01
        h11 += w11
        h02 += wpx
        h12 += wpy
        h22 += rx * wpy - ry * wpx
        g0 += w00 * ex + w01 * ey
        g1 += w01 * ex + w11 * ey
        g2 += wpx * ex + wpy * ey
    return (h00, h01, h11, h02, h12, h22), (g0, g1, g2)


def _inverse3(h00: float, h01: float, h11: float, h02: float, h12: float, h22: float) -> list[list[float]]:
    """The inverse of the symmetric 3×3 [[h00, h01, h02], [h01, h11, h12], [h02, h12, h22]], by
    its cofactors; numpy's LinAlgError when it is singular (a body's points all on one spot)."""
    c00, c01, c02 = h11 * h22 - h12 * h12, h02 * h12 - h01 * h22, h01 * h12 - h02 * h11
    det = h00 * c00 + h01 * c01 + h02 * c02
    if not det or not math.isfinite(det):
        raise np.linalg.LinAlgError("singular rigid-fit information")
    c11, c12, c22 = h00 * h22 - h02 * h02, h01 * h02 - h00 * h12, h00 * h11 - h01 * h01
    return [[c00 / det, c01 / det, c02 / det], [c01 / det, c11 / det, c12 / det],
            [c02 / det, c12 / det, c22 / det]]


def square_fit_rms(xy: np.ndarray, sizes: np.ndarray, A: np.ndarray) -> np.ndarray:
    """RMS pixel residual (K,) of each marker's back-projected corners xy (K, 4, 2) against its
    printed square of side `sizes` (K,) fitted rigidly (closed form), the plane residuals
    carried to pixels by the corners' Jacobians A (K, 4, 2, 2)."""
    # As complex numbers: the square's corners q (centred), the measured ones b (centred); the
    # best turn is arg Σ conj(q) b and the residual b - e^{iθ} q.
    q = _UNIT_SQUARE_Z * sizes[:, None]  # (K, 4)
    z = xy[..., 0] + 1j * xy[..., 1]
    b = z - np.add.reduce(z, axis=1, keepdims=True) * 0.25
    turn = np.add.reduce(q.conj() * b, axis=1, keepdims=True)
    r = b - q * (turn / np.where(turn == 0, 1.0, np.abs(turn)))
    # A r, the residual in pixels: A's columns times r's parts.
    ex = A[..., 0, 0] * r.real + A[..., 0, 1] * r.imag
    ey = A[..., 1, 0] * r.real + A[..., 1, 1] * r.imag
    return np.sqrt(np.add.reduce(ex * ex + ey * ey, axis=1) * 0.25)


@dataclass(frozen=True)
class VisionResult:
    """What one frame gave: its markers, the observations and why not, if nothing."""

    frame: int
    t: float
    source: str
    markers: list[MarkerDetection]
    observations: list[Observation]
    reason: str | None = None
    rejected: dict[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class _FrameCorners:
    """The known markers' corners of one frame on their planes (K markers, 4 corners each)."""

    ids: list[int]
    model: np.ndarray  # (K, 4, 2) the corners in their body's frame
    xy: np.ndarray  # (K, 4, 2) back-projected onto the markers' planes (table frame)
    info: np.ndarray  # (K, 4, 2, 2) their information
    sigmas: np.ndarray  # (K,) corner noise (px)
    fits: np.ndarray  # (K,) the marker makes its printed square

    def points(self, ks: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model points, measured points and information of markers ks, for `fit_rigid`."""
        return self.model[ks].reshape(-1, 2), self.xy[ks].reshape(-1, 2), self.info[ks].reshape(-1, 2, 2)

    def worst(self, fit: RigidFit, ks: list[int]) -> tuple[int, float]:
        """The marker whose corners fit worst (index in ks) and its RMS residual (px)."""
        res = fit.residual.reshape(len(ks), 4) * self.sigmas[ks][:, None]
        rms = np.sqrt(np.add.reduce(res * res, axis=1) * 0.25)
        worst = int(np.argmax(rms))
        return worst, float(rms[worst])


class VisionPipeline:
    """Markers to observations for one camera; `process(frame)` per frame, never raises."""

    def __init__(self, cfg, camera: CameraGeometry | None = None, *, dictionary: str | None = None,
                 corner_sigma_px: float = CORNER_SIGMA_PX,
                 corner_sigma_exponent: float = CORNER_SIGMA_EXPONENT, max_reprojection_px: float = 1.0,
                 max_fit_residual_px: float = 1.0, track: bool = True, refinement: str = "none",
                 detector: MarkerDetector | None = None):
        self.cfg = cfg
        self.camera = camera if camera is not None else CameraGeometry.from_config(cfg.camera)
        self.markers = {m.id: m for m in cfg.markers.marker}
        # Each marker's corners in its body's frame, the model the body fit carries onto the table.
        self._model = {m.id: np.asarray(m.position, float) + square_corners(m.size) for m in cfg.markers.marker}
        # The markers' table as arrays (a row per marker), for the per-frame gathers.
        self._row = {m.id: k for k, m in enumerate(cfg.markers.marker)}
        self._models = np.array([self._model[m.id] for m in cfg.markers.marker]).reshape(-1, 4, 2)
        self._heights = np.array([m.height for m in cfg.markers.marker], float)
        self._sizes = np.array([m.size for m in cfg.markers.marker], float)
        self.detector = detector or MarkerDetector(dictionary or cfg.markers.dictionary,
                                                   known_ids=set(self.markers), track=track,
                                                   track_ids={m.id for m in cfg.markers.marker
                                                              if m.body != "table"},
                                                   refinement=refinement, camera=self.camera)
        self.sigma = corner_sigma_px
        self.sigma_exponent = corner_sigma_exponent
        self._cells = self.detector.cells
        self.max_reprojection_px = max_reprojection_px
        self.max_fit_residual_px = max_fit_residual_px
        self.counters: Counter[str] = Counter()
        self.frames = 0
        o = cfg.object
        self._grip = np.asarray(o.gripping_points, float)
        self._approach = np.asarray(o.approach, float)

    # -- frame checks ---------------------------------------------------------
    def frame_problem(self, frame: Frame) -> str | None:
        """Why a frame cannot be measured ("corrupt", "empty", ...), or None when it can."""
        img = frame.image
        if img is None:
            return "corrupt"
        if not isinstance(img, np.ndarray) or img.size == 0:
            return "empty"
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
            return "bad_format"
        w, h = self.camera.size
        if img.shape[1] != w or img.shape[0] != h:
            return "wrong_size"
        # Every 16th pixel (and channel) of every 16th row, as the counts of its grey levels:
        # one gather and one histogram give every figure below.
        counts = np.bincount(img[::16, ::16].ravel(), minlength=256)
        below = np.cumsum(counts)  # below[v]: samples <= v
        n = int(below[-1])
        if n - int(below[249]) > 0.5 * n:
            return "saturated"
        lo, hi = int(np.searchsorted(below, 1)), int(np.searchsorted(below, n))  # min, max
        if int(below[10]) > 0.9 * n or hi - lo < 8:
            return "black" if float(counts @ _LEVELS) / n < 128 else "saturated"
        return None

    def corner_sigma(self, corners: np.ndarray) -> float:
        """Corner noise (px) of a marker from its size in the image (pixels per cell)."""
        return float(self.corner_sigmas(np.asarray(corners, float)[None])[0])

    def corner_sigmas(self, corners: np.ndarray) -> np.ndarray:
        """`corner_sigma` of markers (K, 4, 2) at once, (K,)."""
        e = corners - corners[:, [3, 0, 1, 2]]
        side = 0.25 * np.sqrt(np.sum(e * e, axis=2)).sum(axis=1)
        return self.sigma * (np.maximum(side / self._cells, 0.5) / 4.0) ** -self.sigma_exponent

    # -- per frame ------------------------------------------------------------
    def process(self, frame: Frame) -> VisionResult:
        self.frames += 1
        problem = self.frame_problem(frame)
        if problem is not None:
            self.counters[problem] += 1
            return VisionResult(frame.index, frame.t, frame.source, [], [], problem)
        try:
            dets = self.detector.detect(frame.image)
            obs, rejected = self.observe(dets, frame.t)
        except (cv2.error, np.linalg.LinAlgError, ValueError) as e:
            # Odd input OpenCV or the fit cannot handle must not stop the loop.
            self.counters["pipeline_error"] += 1
            return VisionResult(frame.index, frame.t, frame.source, [], [], f"pipeline_error: {e}")
        reason = None
        if not dets:
            reason = "no_markers"
            self.counters[reason] += 1
        return VisionResult(frame.index, frame.t, frame.source, dets, obs, reason, rejected)

    def observe(self, dets: list[MarkerDetection], t: float) -> tuple[list[Observation], dict[int, str]]:
        """Observations from detected markers (capture time t) and the markers rejected, with why."""
        rejected: dict[int, str] = {}
        good: dict[str, list[int]] = {"base": [], "object": [], "table": []}
        known = []
        for d in dets:
            if d.id not in self.markers:
                rejected[d.id] = "unknown_id"
            elif d.occluded:
                rejected[d.id] = "occluded"
            else:
                known.append(d)
        frame = self._corners(known) if known else None
        if frame is not None:
            for k, d in enumerate(known):
                if not frame.fits[k]:
                    rejected[d.id] = "reprojection"
                    continue
                good[self.markers[d.id].body].append(k)
        self.counters.update(rejected.values())
        out: list[Observation] = []
        fits = self._fit_bodies(frame, good, rejected) if frame is not None else {}
        for body in ("base", "object"):
            fit = fits.get(body)
            if fit is None:
                continue
            n = len(good[body])
            out.append(PoseObservation(t, body, fit.pose, fit.cov, n))
            if body == "object":
                out.append(self._grip_points(t, fit))
        return out, rejected

    def _corners(self, known: list[MarkerDetection]) -> _FrameCorners:
        """All corners of the frame at once: undistorted, onto each marker's plane, and
        ∂pixel/∂(x, y) there (one OpenCV call each); each marker checked against its square."""
        rows = np.array([self._row[d.id] for d in known])
        corners = np.array([d.corners for d in known])  # (K, 4, 2)
        heights = self._heights[rows].repeat(4)
        xy = self.camera.normalized_to_plane(self.camera.normalize(corners.reshape(-1, 2), UNDISTORT_ITERATIONS),
                                            heights)
        A = plane_jacobian(self.camera, xy, heights)
        sigmas = self.corner_sigmas(corners)
        xy = xy.reshape(-1, 4, 2)
        # Each marker alone against its printed square: corners that do not make that square
        # (a wrong height, a partly hidden marker, a false detection) are not used.
        rms = square_fit_rms(xy, self._sizes[rows], A.reshape(-1, 4, 2, 2))
        info = (A.transpose(0, 2, 1) @ A).reshape(-1, 4, 2, 2) / (sigmas**2)[:, None, None, None]
        return _FrameCorners([d.id for d in known], self._models[rows], xy, info, sigmas,
                             np.isfinite(rms) & (rms <= self.max_reprojection_px))

    def _fit_bodies(self, frame: _FrameCorners, good: dict[str, list[int]], rejected: dict[int, str]
                    ) -> dict[str, RigidFit]:
        """The base's and the object's fits (where it has markers that agree)."""
        out = {}
        for b in ("base", "object"):
            if good[b] and (fit := self._fit_body(frame, good[b], rejected)) is not None:
                out[b] = fit
        return out

    def _fit_body(self, frame: _FrameCorners, ks: list[int], rejected: dict[int, str]) -> RigidFit | None:
        while ks:
            # One Gauss-Newton step from the closed form is converged: the weighted optimum
            # lies ~1e-4 rad from it, so the step leaves ~1e-8 (m, rad) of a second.
            fit = fit_rigid(*frame.points(ks), iterations=1)
            worst, rms = frame.worst(fit, ks)
            if rms <= self.max_fit_residual_px:
                return fit
            # The markers disagree: with three or more drop the worst; two that
            # disagree cannot say which is wrong, so the body is not observed.
            drop = [worst] if len(ks) >= 3 else list(range(len(ks)))
            for j in sorted(drop, reverse=True):
                rejected[frame.ids[ks[j]]] = "inconsistent"
                self.counters["inconsistent"] += 1
                del ks[j]
        return None

    def _grip_points(self, t: float, fit: RigidFit) -> GripPointsObservation:
        x, y, th = fit.pose.tolist()
        c, s = math.cos(th), math.sin(th)
        (g1, h1), (g2, h2) = self._grip.tolist()
        ax, ay, bx, by = c * g1 - s * h1, s * g1 + c * h1, c * g2 - s * h2, s * g2 + c * h2  # R g
        n1, n2 = self._approach.tolist()
        # ∂p/∂(x, y, θ) of each point p = (x, y) + R g: [I, R J g].
        G = np.array([[1.0, 0.0, -ay], [0.0, 1.0, ax], [1.0, 0.0, -by], [0.0, 1.0, bx]])
        return GripPointsObservation(t, np.array([[x + ax, y + ay], [x + bx, y + by]]),
                                     np.array([c * n1 - s * n2, s * n1 + c * n2]), G @ fit.cov @ G.T)


def observation_to_json(obs: Observation) -> dict:
    """A JSON-ready dict of one observation (SI units, as in telemetry)."""
    if isinstance(obs, PoseObservation):
        return {"type": "pose", "t": obs.t, "body": obs.body, "pose": [float(v) for v in obs.pose],
                "cov": np.asarray(obs.cov).tolist(), "n_markers": obs.n_markers}
    return {"type": "grip_points", "t": obs.t, "points": np.asarray(obs.points).tolist(),
            "approach": [float(v) for v in obs.approach], "cov": np.asarray(obs.cov).tolist()}
