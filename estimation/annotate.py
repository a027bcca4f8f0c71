"""A frame annotated for a person: markers with their ids, each body's pose axes, reprojection error.

`testbed vision --show PATH.png` writes the latest frame drawn so. The
reprojection error of a body is the RMS, over its markers' corners, of the
distance between the corners detected and the corners its estimated pose
puts there (through the camera model): what a wrong calibration or a
marker moved on the body shows first.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from testbed.estimation.vision import VisionResult, square_corners
from testbed.messages import PoseObservation
from testbed.model import body_to_table
from testbed.model.camera_geometry import CameraGeometry

AXIS = 0.10  # m, length of the drawn pose axes
_GREEN, _RED, _BLUE, _YELLOW = (60, 200, 60), (40, 40, 230), (230, 120, 40), (40, 220, 230)


def reprojection_rms(result: VisionResult, obs: PoseObservation, cfg, camera: CameraGeometry) -> float | None:
    """RMS pixel distance of the body's detected marker corners from where its pose projects them."""
    found = {m.id: m.corners for m in result.markers}
    err = []
    for m in cfg.markers_on(obs.body):
        if m.id in found:
            xy = body_to_table(obs.pose, np.asarray(m.position) + square_corners(m.size))
            px = camera.project_at(xy, m.height)
            err.append(np.sum((px - found[m.id]) ** 2, axis=1))
    return float(math.sqrt(np.mean(np.concatenate(err)))) if err else None


def annotate(image: np.ndarray, result: VisionResult, cfg, camera: CameraGeometry) -> tuple[np.ndarray, dict]:
    """(BGR image, {body: reprojection rms px}) of one frame and what the pipeline made of it."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    for m in result.markers:
        c = np.rint(m.corners).astype(np.int32)
        cv2.polylines(out, [c], True, _GREEN, 2, cv2.LINE_AA)
        cv2.circle(out, tuple(int(v) for v in c[0]), 4, _RED, -1, cv2.LINE_AA)  # corner 0: orientation
        cv2.putText(out, str(m.id), tuple(int(v) for v in c.mean(axis=0)), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    _YELLOW, 2, cv2.LINE_AA)
    errors: dict[str, float] = {}
    for o in result.observations:
        if not isinstance(o, PoseObservation):
            continue
        h = max((m.height for m in cfg.markers_on(o.body)), default=0.0)
        pts = camera.project_at(body_to_table(o.pose, np.array([[0.0, 0.0], [AXIS, 0.0], [0.0, AXIS]])), h)
        p0, px, py = (tuple(int(v) for v in np.rint(p)) for p in pts)
        cv2.arrowedLine(out, p0, px, _RED, 2, cv2.LINE_AA, tipLength=0.2)
        cv2.arrowedLine(out, p0, py, _GREEN, 2, cv2.LINE_AA, tipLength=0.2)
        rms = reprojection_rms(result, o, cfg, camera)
        if rms is not None:
            errors[o.body] = rms
        label = f"{o.body} ({o.pose[0]:+.3f}, {o.pose[1]:+.3f}) m {math.degrees(o.pose[2]):+.2f} deg" \
                + (f" reproj {rms:.2f} px" if rms is not None else "")
        cv2.putText(out, label, (p0[0] + 8, p0[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6, _BLUE, 2, cv2.LINE_AA)
    head = f"frame {result.frame} t={result.t:.3f} s markers {len(result.markers)}" \
           + (f" ({result.reason})" if result.reason else "")
    cv2.putText(out, head, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, _YELLOW, 2, cv2.LINE_AA)
    return out, errors
