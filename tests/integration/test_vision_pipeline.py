"""The vision pipeline on mock-rendered frames: accuracy, covariance consistency, tracking,
outlier rejection and bad input; and on real photographs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from paths import REAL_PHOTOS
from scipy.stats import chi2

from testbed.config import default_config, with_overrides
from testbed.drivers.cameras.files import ImageFolderSource
from testbed.estimation.markers import MarkerDetector, detector_parameters, refine_edges
from testbed.estimation.vision import VisionPipeline, square_corners
from testbed.messages import GripPointsObservation, PoseObservation
from testbed.mocksim.camera import MockCamera, random_scene
from testbed.model import body_to_table, wrap
from testbed.model.camera_geometry import Frame

CFG = default_config()
REAL = REAL_PHOTOS
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"real photographs not present at {REAL}")


@pytest.fixture(scope="module")
def camera() -> MockCamera:
    return MockCamera(CFG, seed=11, drops=False)


def _by_kind(result):
    out = {o.body: o for o in result.observations if isinstance(o, PoseObservation)}
    grips = [o for o in result.observations if isinstance(o, GripPointsObservation)]
    if grips:
        out["grip"] = grips[0]
    return out


def _accuracy(camera: MockCamera, n: int, seed: int) -> dict:
    """Errors of n random frames against the truth, and the normalized errors (NEES)."""
    pipe = VisionPipeline(CFG, track=False)
    rng = np.random.default_rng(seed)
    ids = {m.id for m in CFG.markers.marker}
    pos, att, grip, nees_base, nees_grip, false_ids, missing = [], [], [], [], [], 0, 0
    for i in range(n):
        q, qd, obj, ov = random_scene(CFG, rng)
        r = pipe.process(camera.render(i / 60, q, obj, qd, ov))
        false_ids += sum(m.id not in ids for m in r.markers)
        got = _by_kind(r)
        if "base" not in got or "grip" not in got:
            missing += 1
            continue
        b = got["base"]
        e = b.pose - [q[5], q[6], q[4]]
        e[2] = wrap(e[2])
        pos.append(e[:2])
        att.append(e[2])
        nees_base.append(e @ np.linalg.solve(b.cov, e))
        g = got["grip"]
        eg = g.points - body_to_table(obj, np.asarray(CFG.object.gripping_points))
        grip.extend(eg)
        for k in range(2):  # the 4×4 covariance has rank 3 (a rigid rod): per point
            nees_grip.append(eg[k] @ np.linalg.solve(g.cov[2 * k:2 * k + 2, 2 * k:2 * k + 2], eg[k]))
        assert b.t == r.t == i / 60  # capture time
    return {"pos_rms": math.sqrt(np.mean(np.sum(np.square(pos), axis=1))),
            "att_rms": math.sqrt(np.mean(np.square(att))),
            "grip_rms": math.sqrt(np.mean(np.sum(np.square(grip), axis=1))),
            "nees_base": np.array(nees_base), "nees_grip": np.array(nees_grip),
            "false_ids": false_ids, "missing": missing, "counters": pipe.counters}


def _check_accuracy(a: dict, n: int) -> None:
    assert a["false_ids"] == 0 and a["missing"] == 0, a["counters"]
    assert a["pos_rms"] <= 0.5e-3
    assert math.degrees(a["att_rms"]) <= 0.05
    assert a["grip_rms"] <= 0.5e-3
    # Consistency: the mean NEES inside the two-sided 99 % χ² interval of its
    # sample size, and about 95 % of single NEES below the 95 % point.
    for key, dof in (("nees_base", 3), ("nees_grip", 2)):
        x = a[key]
        lo, hi = chi2.ppf([0.005, 0.995], len(x) * dof) / len(x)
        assert lo <= x.mean() <= hi, (key, x.mean(), lo, hi)
        assert 0.90 <= np.mean(x <= chi2.ppf(0.95, dof)) <= 0.99, key


def test_accuracy_and_consistency_on_1000_random_frames(camera):
    # The sample: 1,000 random poses (about 17 s with the ROI renderer).
    a = _accuracy(camera, 1000, seed=2)
    print(f"base {a['pos_rms'] * 1e3:.4f} mm, {math.degrees(a['att_rms']):.5f} deg; grip "
          f"{a['grip_rms'] * 1e3:.4f} mm; mean NEES base {a['nees_base'].mean():.3f} (3), grip "
          f"{a['nees_grip'].mean():.3f} (2)")
    _check_accuracy(a, 1000)


def _sequence(camera, n: int, q0, qd, obj):
    return [camera.render(i / 60, q0 + qd * i / 60, obj, qd) for i in range(n)]


def test_tracking_follows_the_markers_at_full_frame_accuracy(camera):
    q0 = np.array([1.0, -0.8, 2.2, 0.8, 0.3, -0.5, -0.2])
    qd = np.array([0.3, -0.2, 0.2, 0.1, 0.3, 0.08, -0.06])
    frames = _sequence(camera, 30, q0, qd, np.array([0.6, 0.7, 0.3]))
    tracked = VisionPipeline(CFG, track=True)
    full = VisionPipeline(CFG, track=False)
    for f in frames:
        a, b = tracked.process(f), full.process(f)
        ca = {m.id: m.corners for m in a.markers if m.id < 20}
        cb = {m.id: m.corners for m in b.markers if m.id < 20}
        assert ca.keys() == cb.keys() == {0, 1, 2, 3, 10, 11}
        assert max(np.abs(ca[i] - cb[i]).max() for i in ca) < 0.06  # the edge fit's own spread
    assert tracked.detector.full_frames == 1 and tracked.detector.tracked_frames == 29


def test_a_marker_hidden_by_an_arm_is_reacquired_when_it_reappears(camera):
    obj = np.array([0.12, 0.35, 0.0])
    over = np.array([math.pi / 2, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0])  # arm 1 over marker 10
    away = over.copy()
    away[0] = math.radians(150)
    pipe = VisionPipeline(CFG, track=True)
    seen = []
    for i in range(48):
        r = pipe.process(camera.render(i / 60, over if i < 6 else away, obj))
        seen.append({m.id for m in r.markers})
        if i < 6:
            obj_obs = _by_kind(r)["object"]
            assert obj_obs.n_markers == 1  # from marker 11 alone
    assert all(10 not in s for s in seen[:6])
    back = next(i for i, s in enumerate(seen) if i >= 6 and 10 in s)
    nx, ny = pipe.detector.tiles
    assert back <= 6 + nx * ny  # one rolling pass over the frame at most
    assert pipe.detector.full_frames == 1


def test_bad_frames_give_a_counted_reason_and_no_observation(tmp_path):
    pipe = VisionPipeline(CFG)
    w, h = CFG.camera.width, CFG.camera.height
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    corrupt = ImageFolderSource(bad).read()
    frames = {
        "empty": Frame(0, 0.0, np.zeros((0, 0), np.uint8)),
        "black": Frame(1, 0.1, np.zeros((h, w), np.uint8)),
        "saturated": Frame(2, 0.2, np.full((h, w), 255, np.uint8)),
        "wrong_size": Frame(3, 0.3, np.random.default_rng(0).integers(0, 255, (480, 640), np.uint8)),
        "corrupt": corrupt,
        "bad_format": Frame(5, 0.5, np.zeros((h, w), np.float32)),
    }
    assert corrupt.image is None and "cannot decode" in corrupt.error
    for reason, f in frames.items():
        r = pipe.process(f)
        assert r.reason == reason and r.observations == [] and r.markers == []
    assert dict(pipe.counters) == {k: 1 for k in frames}


def _markers_without(cfg, marker_id):
    return [m.model_dump() for m in cfg.markers.marker if m.id != marker_id]


def _edit_marker(cfg, marker_id, **changes):
    return [dict(m.model_dump(), **(changes if m.id == marker_id else {})) for m in cfg.markers.marker]


@pytest.fixture(scope="module")
def scene(camera):
    q = np.array([1.0, -0.8, 2.2, 0.8, 0.3, -0.5, -0.2])
    obj = np.array([0.6, 0.7, 0.3])
    return q, obj, camera.render(0.5, q, obj)


def test_unknown_ids_are_rejected_not_misidentified(scene):
    q, _, frame = scene
    cfg = with_overrides(CFG, markers={"marker": _markers_without(CFG, 3)})
    pipe = VisionPipeline(cfg)
    r = pipe.process(frame)
    assert r.rejected == {3: "unknown_id"} and pipe.counters["unknown_id"] == 1
    base = _by_kind(r)["base"]
    assert base.n_markers == 3
    assert np.linalg.norm(base.pose[:2] - q[5:]) < 2e-4


def test_a_marker_inconsistent_with_its_body_is_dropped(scene):
    q, _, frame = scene
    cfg = with_overrides(CFG, markers={"marker": _edit_marker(CFG, 1, position=[0.47, -0.10])})
    pipe = VisionPipeline(cfg)
    r = pipe.process(frame)
    assert r.rejected == {1: "inconsistent"}
    base = _by_kind(r)["base"]
    assert base.n_markers == 3 and np.linalg.norm(base.pose[:2] - q[5:]) < 2e-4
    # Two markers that disagree: neither can be trusted, the object is not observed.
    cfg2 = with_overrides(CFG, markers={"marker": _edit_marker(CFG, 11, position=[0.15, 0.0])})
    r2 = VisionPipeline(cfg2).process(frame)
    assert r2.rejected == {10: "inconsistent", 11: "inconsistent"}
    assert set(_by_kind(r2)) == {"base"}


def test_a_marker_off_its_plane_fails_the_reprojection_check(scene):
    _, obj, frame = scene
    cfg = with_overrides(CFG, markers={"marker": _edit_marker(CFG, 10, height=0.40)})
    pipe = VisionPipeline(cfg)
    r = pipe.process(frame)
    assert r.rejected == {10: "reprojection"}
    o = _by_kind(r)
    assert o["object"].n_markers == 1
    assert np.linalg.norm(o["object"].pose[:2] - obj[:2]) < 1e-3
    # n_o is the object's approach direction turned with it.
    th = o["object"].pose[2]
    assert np.allclose(o["grip"].approach, [-math.sin(th), math.cos(th)], atol=1e-9)


@needs_real
def test_real_photograph_markers_with_subpixel_corners():
    img = cv2.imread(str(REAL / "singlemarkersoriginal.jpg"), cv2.IMREAD_GRAYSCALE)
    det = MarkerDetector("DICT_6X6_250", track=False)
    found = det.detect(img)
    assert len(found) >= 5
    ref = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250),
                                  detector_parameters("subpix"))
    rc, rids, _ = ref.detectMarkers(img)
    refd = {int(i): c.reshape(4, 2) for c, i in zip(rc, rids.ravel(), strict=True)}
    corners = np.array([d.corners for d in found])
    frac = np.abs(corners - np.rint(corners))
    assert frac.mean() > 0.1  # not on the integer grid
    diff = np.concatenate([np.abs(d.corners - refd[d.id]) for d in found])
    assert np.median(diff) < 0.3 and diff.max() < 1.5  # OpenCV's sub-pixel corners agree
    again, ok, _ = refine_edges(img, corners, det.cells)
    assert ok.all() and np.abs(again - corners).max() < 0.05  # a fixed point: converged


def test_corner_noise_model_shrinks_with_marker_size(scene):
    pipe = VisionPipeline(CFG)
    big, small = square_corners(40.0), square_corners(20.0)
    assert pipe.corner_sigma(small) > pipe.corner_sigma(big)
