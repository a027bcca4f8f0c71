"""The mock camera: geometry of what it draws, occlusion, blur, noise, drops, timing."""

from __future__ import annotations

import math
import weakref

import numpy as np
import pytest

from testbed.config import default_config, with_overrides
from testbed.estimation.markers import MarkerDetector, refine_edges
from testbed.estimation.vision import square_corners
from testbed.mocksim.camera import MockCamera, random_scene
from testbed.model import body_to_table
from testbed.model.camera_geometry import CameraGeometry, FrameSource

CFG = default_config()
Q = np.array([math.radians(70), math.radians(40), math.radians(110), math.radians(-40), 0.4, -0.6, -0.3])
OBJ = np.array([0.7, 0.6, -0.5])


@pytest.fixture(scope="module")
def still() -> MockCamera:
    return MockCamera(CFG, seed=3, noise=False, blur=False, drops=False)


def _truth(cfg, marker_id: int, q: np.ndarray, obj: np.ndarray, geom: CameraGeometry) -> np.ndarray:
    m = next(m for m in cfg.markers.marker if m.id == marker_id)
    pose = {"base": np.array([q[5], q[6], q[4]]), "object": obj, "table": np.zeros(3)}[m.body]
    return geom.project_at(body_to_table(pose, np.asarray(m.position) + square_corners(m.size)), m.height)


def test_markers_are_drawn_where_the_camera_model_projects_them(still):
    img = still.render_image(Q, OBJ)
    dets = MarkerDetector(CFG.markers.dictionary, track=False, camera=still.geometry).detect(img)
    assert sorted(d.id for d in dets) == sorted(m.id for m in CFG.markers.marker)
    err = np.concatenate([d.corners - _truth(CFG, d.id, Q, OBJ, still.geometry) for d in dets])
    assert np.sqrt(np.mean(err**2)) < 0.08  # px, all ten markers, distortion included
    assert np.abs(err).max() < 0.3


def test_image_is_not_mirrored(still):
    g = still.geometry
    centre = g.project_at([[0.0, 0.0]], 0.0)[0]
    px_x = g.project_at([[0.5, 0.0]], 0.0)[0]
    px_y = g.project_at([[0.0, 0.5]], 0.0)[0]
    assert px_x[0] > centre[0] + 100 and abs(px_x[1] - centre[1]) < 1e-6  # table +x → image right
    assert px_y[1] < centre[1] - 100 and abs(px_y[0] - centre[0]) < 1e-6  # table +y → image up
    # Handedness: a marker's printed corners stay clockwise in the image.
    c = _truth(CFG, 20, Q, OBJ, g)
    e1, e2 = c[1] - c[0], c[2] - c[1]
    assert e1[0] * e2[1] - e1[1] * e2[0] > 0


def test_backprojection_inverts_projection_at_every_height():
    g = CameraGeometry.from_config(with_overrides(CFG, camera={"yaw_deg": 17.0, "position": [0.3, -0.2]}).camera)
    rng = np.random.default_rng(0)
    xy = rng.uniform([-1.5, -1.1], [1.5, 1.1], (50, 2))
    h = rng.uniform(0.0, 0.3, 50)
    assert np.allclose(g.backproject(g.project_at(xy, h), h), xy, atol=1e-7)
    H = g.plane_homography(0.25)
    p = np.column_stack((xy, np.ones(50))) @ H.T
    assert np.allclose(p[:, :2] / p[:, 2:], g.normalize(g.project_at(xy, 0.25)), atol=1e-9)


def test_an_arm_over_an_object_marker_hides_it(still):
    # Arm 1 straight out along +e_y over marker 10 (object frame (-0.12, 0)).
    q = np.array([math.pi / 2, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0])
    obj = np.array([0.12, 0.35, 0.0])
    ids = {d.id for d in MarkerDetector(CFG.markers.dictionary, track=False).detect(still.render_image(q, obj))}
    assert 11 in ids and 10 not in ids
    # The same scene with the arm swung away shows both.
    q2 = q.copy()
    q2[0] = math.radians(150)
    ids2 = {d.id for d in MarkerDetector(CFG.markers.dictionary, track=False).detect(still.render_image(q2, obj))}
    assert {10, 11} <= ids2


def test_motion_blur_smears_along_the_velocity_and_keeps_the_mid_exposure_pose():
    cam = MockCamera(with_overrides(CFG, camera={"exposure": 0.02}), seed=1, noise=False, drops=False)
    qd = np.array([0, 0, 0, 0, 0.0, 0.25, 0.0])  # 0.25 m/s along x: 5 mm ≈ 1.7 px over 20 ms
    sharp = cam.render_image(Q, OBJ).astype(float)
    moving = cam.render_image(Q, OBJ, qd).astype(float)
    assert np.abs(moving - sharp).max() > 12  # edges smeared (a sharp edge would differ by ~0)
    dets = {d.id: d for d in MarkerDetector(CFG.markers.dictionary, track=False,
                                            camera=cam.geometry).detect(moving.astype(np.uint8))}
    err = np.concatenate([dets[i].corners - _truth(CFG, i, Q, OBJ, cam.geometry) for i in (0, 1, 2, 3)])
    assert np.abs(err.mean(axis=0)).max() < 0.05  # symmetric blur: centred on the mid-exposure pose
    # On the moving marker, edges across the motion (image x) soften, the others do not.
    c = _truth(CFG, 0, Q, OBJ, cam.geometry)
    (x0, y0), (x1, y1) = np.floor(c.min(axis=0)).astype(int) - 4, np.ceil(c.max(axis=0)).astype(int) + 4
    def grad(img, axis):
        return np.abs(np.diff(img[y0:y1, x0:x1], axis=axis)).max()
    assert grad(moving, 1) < 0.8 * grad(sharp, 1)
    assert grad(moving, 0) > 0.5 * grad(sharp, 0)


def test_motion_blur_is_the_mean_of_the_scene_over_the_exposure():
    # The definition of motion blur: the frame equals the average of sharp frames
    # taken through the exposure, here along image y, with the object moving too.
    cfg = with_overrides(CFG, camera={"exposure": 0.02})
    cam = MockCamera(cfg, seed=1, noise=False, drops=False)
    still = MockCamera(cfg, seed=1, noise=False, drops=False, blur=False)
    qd = np.array([0, 0, 0, 0, 0.0, 0.0, 0.25])  # along table y: image -y
    ov = np.array([0.2, 0.0, 0.0])
    s = ((np.arange(24) + 0.5) / 24 - 0.5) * 0.02
    mean = np.mean([still.render_image(Q + qd * si, OBJ + ov * si).astype(float) for si in s], axis=0)
    moving = cam.render_image(Q, OBJ, qd, ov).astype(float)
    sharp = cam.render_image(Q, OBJ).astype(float)
    assert (np.abs(mean - sharp) > 1).sum() > 2000  # the blur is real...
    for i in (0, 1, 2, 3, 10, 11):  # ...and on the markers what the exposure integrates
        c = _truth(CFG, i, Q, OBJ, cam.geometry)
        (x0, y0), (x1, y1) = np.floor(c.min(axis=0)).astype(int) - 3, np.ceil(c.max(axis=0)).astype(int) + 4
        d = (moving - mean)[y0:y1, x0:x1]
        assert np.sqrt(np.mean(d**2)) < 1.5 and np.abs(d).max() < 8, i
    # Base marker edges across the motion (image rows) soften, those along it do not.
    c = _truth(CFG, 0, Q, OBJ, cam.geometry)
    (x0, y0), (x1, y1) = np.floor(c.min(axis=0)).astype(int) - 4, np.ceil(c.max(axis=0)).astype(int) + 4
    def grad(img, axis):
        return np.abs(np.diff(img[y0:y1, x0:x1], axis=axis)).max()
    assert grad(moving, 0) < 0.8 * grad(sharp, 0)
    assert grad(moving, 1) > 0.5 * grad(sharp, 1)


def test_fast_renderer_matches_the_former_full_frame_renderer():
    # Noise off: the moving regions agree with the former method (sub-frames,
    # supersampled markers) to its own aliasing, the static scene to rounding,
    # and the pipeline's corners agree to a few hundredths of a pixel.
    cam = MockCamera(CFG, seed=2, noise=False, drops=False)
    rng = np.random.default_rng(4)
    dif, corner = [], []
    for _ in range(3):
        q, qd, obj, ov = random_scene(CFG, rng)
        fast = cam.render_image(q, obj, qd, ov).astype(float)
        ref = cam.render_reference(q, obj, qd, ov).astype(float)
        moving = np.zeros(fast.shape, bool)
        for layer in cam.bodies.layers(q, obj):
            (x0, y0), (x1, y1) = np.floor(layer.lo).astype(int) - 6, np.ceil(layer.hi).astype(int) + 7
            moving[max(y0, 0):y1, max(x0, 0):x1] = True
        assert np.abs(fast - ref)[~moving].max() <= 1  # the static scene: fixed-point rounding only
        dif.append((fast - ref)[moving])
        ids = [m.id for m in CFG.markers.marker if m.body != "table"]
        truth = np.array([_truth(CFG, i, q, obj, cam.geometry) for i in ids])
        (a, ok_a, _), (b, ok_b, _) = (refine_edges(img.astype(np.uint8), truth, cam.cells) for img in (fast, ref))
        assert ok_a.all() and ok_b.all()
        corner.append(a - b)
    d = np.concatenate(dif)
    assert abs(d.mean()) < 0.1 and np.sqrt(np.mean(d**2)) < 1.5 and np.abs(d).max() < 25
    c = np.concatenate(corner).reshape(-1, 2)
    assert np.sqrt(np.mean(c**2)) < 0.05 and np.abs(c.mean(axis=0)).max() < 0.01


def test_sensor_noise_has_the_configured_sigma():
    cam = MockCamera(CFG, seed=1, blur=False, drops=False)
    a, b = (cam.render_image(Q, OBJ).astype(float) for _ in range(2))  # same scene, new noise
    d = (a - b)[100:300, 300:600]  # a table patch
    assert abs(d.std() / math.sqrt(2) - CFG.camera.pixel_noise) < 0.15


def test_sensor_noise_statistics_over_whole_frames():
    # Against the noise-free frame: zero mean, σ = √(σ² + 1/12 + 1/12) (the two
    # roundings to 8 bits), independent between neighbouring pixels and between
    # frames, in the static scene and on the moving bodies alike.
    noisy = MockCamera(CFG, seed=6, drops=False)
    clean = MockCamera(CFG, seed=6, noise=False, drops=False).render_image(Q, OBJ, np.full(7, 0.05)).astype(float)
    n = [noisy.render_image(Q, OBJ, np.full(7, 0.05)).astype(float) - clean for _ in range(3)]
    sigma = math.sqrt(CFG.camera.pixel_noise**2 + 2 / 12)
    base = _truth(CFG, 0, Q, OBJ, noisy.geometry).mean(axis=0).astype(int)  # a marker on the moving base
    for e in n:
        assert abs(e.mean()) < 0.01 and abs(e.std() - sigma) < 0.03
        patch = e[base[1] - 60:base[1] + 60, base[0] - 60:base[0] + 60]
        assert abs(patch.std() - sigma) < 0.1
        assert abs(np.corrcoef(e[:, 1:].ravel(), e[:, :-1].ravel())[0, 1]) < 0.01
    for i, j in ((0, 1), (1, 2), (0, 2)):  # the clean frame's rounding (1/12 of 4.17 grey²) is shared
        assert abs(np.corrcoef(n[i].ravel(), n[j].ravel())[0, 1] - (1 / 12) / sigma**2) < 0.01


def test_an_arm_drawn_over_a_marker_covers_its_pixels():
    # Arm 1 straight out along +e_y over marker 10: the link's grey replaces the print there.
    q = np.array([math.pi / 2, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0])
    obj = np.array([0.12, 0.35, 0.0])
    cam = MockCamera(CFG, seed=3, noise=False, blur=False, drops=False)
    img = cam.render_image(q, obj, np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])).astype(float)
    centre = cam.geometry.project_at(body_to_table(obj, [[-0.12, 0.0]]), cam.arm_height)[0]
    x, y = np.rint(centre).astype(int)
    # Across the 0.03 m wide link (≈ 10 px, along image x here) the pixels are the arm's grey.
    assert np.abs(img[y - 8:y + 9, x - 2:x + 3] - 50).max() <= 2
    away = q.copy()
    away[0] = math.radians(150)
    assert cam.render_image(away, obj)[y - 8:y + 9, x - 2:x + 3].max() > 150  # the white print shows


def test_drops_are_seeded_and_near_the_configured_rate():
    cfg = with_overrides(CFG, camera={"drop_rate": 0.2})
    runs = []
    for _ in range(2):
        cam = MockCamera(cfg, seed=5, noise=False, blur=False)
        cam.render_image = lambda *a, **k: np.zeros((1, 1), np.uint8)  # timing only, skip drawing
        runs.append([cam.render(i / 60, Q, OBJ) is None for i in range(400)])
    assert runs[0] == runs[1]
    assert 0.15 < np.mean(runs[0]) < 0.25


def test_frames_carry_capture_time_and_arrive_after_the_latency():
    now = [0.0]
    cam = MockCamera(CFG, seed=0, drops=False, clock=lambda: now[0])
    assert isinstance(cam, FrameSource)
    f = cam.render(1.0, Q, OBJ)
    assert f.index == 0 and f.t == 1.0 and f.t_available == pytest.approx(1.0 + CFG.camera.latency)
    assert f.image.shape == (CFG.camera.height, CFG.camera.width) and f.image.dtype == np.uint8
    now[0] = 1.0 + CFG.camera.latency / 2
    assert cam.read() is None
    now[0] = 1.0 + CFG.camera.latency
    assert cam.read() is f and cam.read() is None


def test_same_seed_same_frames_bit_for_bit():
    cfg = with_overrides(CFG, camera={"drop_rate": 0.2})
    rng = np.random.default_rng(8)
    scenes = [random_scene(cfg, rng) for _ in range(6)]
    def run(seed):
        cam = MockCamera(cfg, seed=seed)
        return [cam.render(i / 60, q, obj, qd, ov) for i, (q, qd, obj, ov) in enumerate(scenes)]
    a, b, c = run(9), run(9), run(10)
    assert [f is None for f in a] == [f is None for f in b]
    assert all(np.array_equal(f.image, g.image) for f, g in zip(a, b, strict=True) if f is not None)
    assert any(f is not None and g is not None and not np.array_equal(f.image, g.image)
               for f, g in zip(a, c, strict=True))


def test_a_frame_held_is_never_written_again_and_a_frame_let_go_is_reused_unchanged():
    # The sensor writes a new frame into the last one made from the same bank entry once
    # nobody holds that one: frames kept (all of them) and frames let go (copied, then dropped)
    # must be the same, and a kept frame must not change while later ones are rendered.
    rng = np.random.default_rng(3)
    scenes = [random_scene(CFG, rng) for _ in range(14)]
    kept_cam, loose_cam = MockCamera(CFG, seed=4, drops=False), MockCamera(CFG, seed=4, drops=False)
    kept = [kept_cam.render_image(q, obj, qd, ov) for q, qd, obj, ov in scenes]
    snapshot = [f.copy() for f in kept]
    loose, made = [], []
    for q, qd, obj, ov in scenes:
        f = loose_cam.render_image(q, obj, qd, ov)
        loose.append(f.copy())
        made.append(weakref.ref(f))
        del f
    assert all(np.array_equal(a, b) for a, b in zip(kept, loose, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(kept, snapshot, strict=True))
    assert len({id(f) for f in kept}) == len(kept)  # every held frame its own buffer
    assert not kept[0].flags.writeable  # a consumer cannot write into a frame the sensor reuses
    assert len({id(r()) for r in made if r() is not None}) <= 8 < len(scenes)  # let go: reused


def test_the_renderers_projection_is_the_camera_models():
    # The bodies go through the lens by the renderer's own projector (the model's matrices
    # kept): it must give the camera model's pixels, distortion and a turned camera included.
    from testbed.mocksim.camera_bodies import Projector
    cfg = with_overrides(CFG, camera={"yaw_deg": 17.0, "position": [0.3, -0.2],
                                      "dist": [-0.1, 0.03, 0.001, -0.002, 0.01]})
    g = CameraGeometry.from_config(cfg.camera)
    rng = np.random.default_rng(1)
    pts = np.column_stack((rng.uniform([-1.5, -1.1], [1.5, 1.1], (300, 2)), rng.uniform(0.0, 0.3, 300)))
    p = Projector(g)
    assert np.abs(p(pts) - g.project(pts)).max() < 1e-9
    assert np.abs(p.at(pts[:, :2], p.offsets(pts[:, 2])) - g.project(pts)).max() < 1e-9
    # The default lens (k1 only, no skew) takes the short path: it leaves out terms that are
    # exact zeros, so its pixels are those of the full formula bit for bit.
    short = Projector(CameraGeometry.from_config(CFG.camera))
    full = Projector(CameraGeometry.from_config(CFG.camera))
    full.radial_only = False
    assert short.radial_only and np.array_equal(short(pts), full(pts))


def test_the_blur_kernel_is_the_psf_swept_along_the_motion():
    # Along an axis the 1-D kernel is the PSF averaged over the segment the image moves along:
    # compare with the PSF sampled at 2000 points of the segment.
    from testbed.mocksim.camera_motion import axis_kernel
    for sigma, length in ((0.6, 0.0), (0.6, 0.3), (0.6, 1.7), (0.6, 4.0), (0.0, 1.7)):
        k = axis_kernel(sigma, length)
        r = len(k) // 2
        x = np.arange(-r, r + 1)
        s = ((np.arange(2000) + 0.5) / 2000 - 0.5) * length
        u = x[None, :] - s[:, None]
        w = np.exp(-0.5 * (u / sigma) ** 2) if sigma > 0 else np.maximum(0.0, 1 - np.abs(u))
        ref = (w / w.sum(axis=1, keepdims=True)).mean(axis=0)
        assert abs(k.sum() - 1) < 1e-6 and np.abs(k - ref).max() < 2e-3, (sigma, length)
        assert abs((k * x).sum()) < 1e-6  # centred: the mid-exposure pose stays where it is
        if sigma > 0:  # variance of the PSF plus that of the segment, L²/12
            assert abs((k * x * x).sum() - (sigma**2 + length**2 / 12)) < 0.02, (sigma, length)
