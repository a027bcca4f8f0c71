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

from testbed.estimation.camera_model import plane_jacobian, undistort
from testbed.estimation.markers import MarkerDetection, MarkerDetector
from testbed.messages import GripPointsObservation, PoseObservation
from testbed.model.camera_geometry import CameraGeometry, Frame
from testbed.model.frames import body_to_table, rot, wrap

# Corner noise of the detector (px, 1 σ per coordinate) for a marker imaged at
# 4 px per cell, and how it grows on smaller markers: σ = σ0 (cell_px / 4)^-p.
# Measured on mock-rendered frames of the default camera (noise 2 grey levels,
# PSF 0.6 px, blur on) as the σ that makes the pose errors consistent (see
# tests/integration/test_vision_pipeline.py); a lab re-measures it on its own camera (the
# spread of the poses of static markers). The effective σ is what reaches the
# pose: it leaves out error modes that only scale a marker about its centre.
CORNER_SIGMA_PX = 0.0159
CORNER_SIGMA_EXPONENT = 0.75
_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d/dθ R(θ) = R(θ) J

Observation = PoseObservation | GripPointsObservation


def square_corners(size: float) -> np.ndarray:
    """Corners of a printed marker in its own frame, OpenCV order (TL, TR, BR, BL).

    The print is read from above unmirrored: its top edge is along the body's
    +y, its left edge along -x (the camera convention of camera_geometry).
    """
    s = size / 2
    return np.array([[-s, s], [s, s], [s, -s], [-s, -s]])


_UNIT_SQUARE = square_corners(1.0)


@dataclass(frozen=True)
class RigidFit:
    pose: np.ndarray  # (x, y, θ)
    cov: np.ndarray  # 3×3
    residual: np.ndarray  # (N,) per-corner residual length in units of its σ (√(rᵀ W r))


def procrustes(model: np.ndarray, measured: np.ndarray) -> tuple[float, np.ndarray]:
    """Closed-form rigid 2-D fit (θ, t) with measured ≈ R(θ) model + t, equal weights."""
    mc, pc = model.sum(axis=0) / len(model), measured.sum(axis=0) / len(measured)
    S = (model - mc).T @ (measured - pc)  # Σ a bᵀ: its trace is Σ a·b, S01 - S10 is Σ a × b
    th = math.atan2(float(S[0, 1] - S[1, 0]), float(S[0, 0] + S[1, 1]))
    return th, pc - rot(th) @ mc


def fit_rigid(model: np.ndarray, measured: np.ndarray, info: np.ndarray, iterations: int = 2) -> RigidFit:
    """Pose (x, y, θ) carrying body points `model` (N, 2) onto `measured` (N, 2).

    `info` (N, 2, 2) is each measured point's information matrix (inverse
    covariance, symmetric). Starts from the closed-form (Procrustes) solution,
    then Gauss-Newton; the covariance is the inverse information of the fit.
    """
    th, t = procrustes(model, measured)
    tx, ty = float(t[0]), float(t[1])
    pts = list(zip(model.tolist(), measured.tolist(), info.reshape(-1, 4).tolist(), strict=True))
    for _ in range(iterations):
        H, g = _gauss_newton_terms(pts, th, tx, ty)
        cov = np.linalg.inv(H)
        d = cov @ g
        tx, ty, th = tx + float(d[0]), ty + float(d[1]), th + float(d[2])
    if not iterations:
        cov = np.linalg.inv(_gauss_newton_terms(pts, th, tx, ty)[0])
    r = measured - (model @ rot(th).T + [tx, ty])
    res = np.sqrt(np.sum(r * (info @ r[..., None])[..., 0], axis=1))
    return RigidFit(np.array([tx, ty, wrap(th)]), cov, res)


def _gauss_newton_terms(pts: list, th: float, tx: float, ty: float) -> tuple[np.ndarray, np.ndarray]:
    """Information H (3×3) and gradient g (3,) of the rigid fit at (tx, ty, th).

    Point n's Jacobian is [I, p_n] with p_n = ∂(R m_n)/∂θ = R J m_n and r_n its residual:
    H = Σ [[W, W p], [pᵀ W, pᵀ W p]], g = Σ [W r, pᵀ W r]. Written out per point: for the
    few dozen corners of a body, scalar arithmetic costs less than numpy's calls on (N, 2, 2).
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
    return (np.array([[h00, h01, h02], [h01, h11, h12], [h02, h12, h22]]), np.array([g0, g1, g2]))


def square_fit_rms(xy: np.ndarray, sizes: np.ndarray, A: np.ndarray) -> np.ndarray:
    """RMS pixel residual (K,) of each marker's back-projected corners xy (K, 4, 2) against its
    printed square of side `sizes` (K,) fitted rigidly (closed form), the plane residuals
    carried to pixels by the corners' Jacobians A (K, 4, 2, 2)."""
    sq = _UNIT_SQUARE * sizes[:, None, None]  # (K, 4, 2), centred
    b = xy - 0.25 * xy.sum(axis=1, keepdims=True)
    th = np.arctan2(np.sum(sq[..., 0] * b[..., 1] - sq[..., 1] * b[..., 0], axis=1), np.sum(sq * b, axis=(1, 2)))
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    r = b - np.stack((c * sq[..., 0] - s * sq[..., 1], s * sq[..., 0] + c * sq[..., 1]), axis=-1)
    e = (A @ r[..., None])[..., 0]
    return np.sqrt(np.sum(e * e, axis=(1, 2)) / 4)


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
        sub = img[::16, ::16]
        if np.count_nonzero(sub >= 250) > 0.5 * sub.size:
            return "saturated"
        if np.count_nonzero(sub <= 10) > 0.9 * sub.size or int(sub.max()) - int(sub.min()) < 8:
            return "black" if float(sub.mean()) < 128 else "saturated"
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
        good: dict[str, list[tuple]] = {"base": [], "object": [], "table": []}
        known = []
        for d in dets:
            if d.id not in self.markers:
                rejected[d.id] = "unknown_id"
            elif d.occluded:
                rejected[d.id] = "occluded"
            else:
                known.append(d)
        if known:
            # All corners of the frame at once: undistort, onto each marker's
            # plane, and ∂pixel/∂(x, y) there (one OpenCV call each).
            ms = [self.markers[d.id] for d in known]
            corners = np.array([d.corners for d in known])  # (K, 4, 2)
            heights = np.repeat([m.height for m in ms], 4)
            xy = self.camera.normalized_to_plane(undistort(self.camera, corners.reshape(-1, 2)), heights)
            A = plane_jacobian(self.camera, xy, heights)
            xy = xy.reshape(-1, 4, 2)
            AtA = (A.transpose(0, 2, 1) @ A).reshape(-1, 4, 2, 2)
            sigmas = self.corner_sigmas(corners)
            # Each marker alone against its printed square: corners that do not
            # make that square (a wrong height, a partly hidden marker, a false
            # detection) are not used.
            rms = square_fit_rms(xy, np.array([m.size for m in ms]), A.reshape(-1, 4, 2, 2))
            info = AtA / (sigmas**2)[:, None, None, None]
            for k, (d, m) in enumerate(zip(known, ms, strict=True)):
                if not math.isfinite(rms[k]) or rms[k] > self.max_reprojection_px:
                    rejected[d.id] = "reprojection"
                    continue
                good[m.body].append((m, xy[k], info[k], float(sigmas[k])))
        self.counters.update(rejected.values())
        out: list[Observation] = []
        for body in ("base", "object"):
            fit = self._fit_body(good[body], rejected)
            if fit is None:
                continue
            n = len(good[body])
            out.append(PoseObservation(t, body, fit.pose, fit.cov, n))
            if body == "object":
                out.append(self._grip_points(t, fit))
        return out, rejected

    def _fit_body(self, items: list[tuple], rejected: dict[int, str]) -> RigidFit | None:
        while items:
            model = np.concatenate([self._model[it[0].id] for it in items])
            meas = np.concatenate([it[1] for it in items])
            info = np.concatenate([it[2] for it in items])
            # One Gauss-Newton step from the closed form is converged: the weighted optimum
            # lies ~1e-4 rad from it, so the step leaves ~1e-8 (m, rad) of a second.
            fit = fit_rigid(model, meas, info, iterations=1)
            res = fit.residual.reshape(len(items), 4) * np.array([it[3] for it in items])[:, None]
            rms = np.sqrt(np.sum(res * res, axis=1) / 4)
            worst = int(np.argmax(rms))
            if rms[worst] <= self.max_fit_residual_px:
                return fit
            # The markers disagree: with three or more drop the worst; two that
            # disagree cannot say which is wrong, so the body is not observed.
            drop = [worst] if len(items) >= 3 else list(range(len(items)))
            for k in sorted(drop, reverse=True):
                rejected[items[k][0].id] = "inconsistent"
                self.counters["inconsistent"] += 1
                del items[k]
        return None

    def _grip_points(self, t: float, fit: RigidFit) -> GripPointsObservation:
        th = float(fit.pose[2])
        pts = body_to_table(fit.pose, self._grip)
        # ∂p/∂(x, y, θ) of each point: [I, R J g], and R g is the point less the rod's centre.
        (ax, ay), (bx, by) = (pts - fit.pose[:2]).tolist()
        G = np.array([[1.0, 0.0, -ay], [0.0, 1.0, ax], [1.0, 0.0, -by], [0.0, 1.0, bx]])
        return GripPointsObservation(t, pts, rot(th) @ self._approach, G @ fit.cov @ G.T)


def observation_to_json(obs: Observation) -> dict:
    """A JSON-ready dict of one observation (SI units, as in telemetry)."""
    if isinstance(obs, PoseObservation):
        return {"type": "pose", "t": obs.t, "body": obs.body, "pose": [float(v) for v in obs.pose],
                "cov": np.asarray(obs.cov).tolist(), "n_markers": obs.n_markers}
    return {"type": "grip_points", "t": obs.t, "points": np.asarray(obs.points).tolist(),
            "approach": [float(v) for v in obs.approach], "cov": np.asarray(obs.cov).tolist()}
