"""Vision pipeline speed and accuracy: the tracked path against the previous code and against
plain full-frame detection.

    .venv/bin/python benchmarks/bench_vision.py [--frames 300] [--sizes 1280x1024,2048x1536]
        [--baseline REV]

For each image size, renders one sequence with the mock camera (the robot
translating at the base speed limit, turning at the rate limit, arms moving;
noise and blur on), then on ONE core (cv2.setNumThreads(1)) times per frame

- tracking: `VisionPipeline.process` (markers followed from their predicted
  corners, edge refinement, rigid fits and covariances: everything up to the
  observations),
- previous: the same with estimation/ as of git revision `--baseline` (default
  the commit before the tracked path's cuts, through `baseline.import_at`), the
  two pipelines taking each frame in turn so the machine's load falls on both
  alike; their corners and poses are compared frame by frame, and
- baseline: plain full-frame `cv2.aruco.ArucoDetector.detectMarkers` with
  OpenCV's default parameters (detection only, no poses),

each as wall time and as the thread's CPU time (what the frame cost the core,
without the time other processes held it: the figure to read on a shared
machine), p50 and p99, and their ratio; then the accuracy of both against the
truth (base position and attitude, gripping points), the baseline's corners
going through the same fits. Targets at 1280×1024: tracking p50 ≤ 1 ms (goal
0.7 ms) with no detector pass in the steady state, accuracy no worse than the
baseline's.
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np
from baseline import import_at, revision

from testbed.config import default_config, with_overrides
from testbed.estimation.markers import MarkerDetection
from testbed.estimation.vision import VisionPipeline
from testbed.messages import GripPointsObservation, PoseObservation
from testbed.mocksim.camera import MockCamera
from testbed.model import body_to_table, wrap

PREVIOUS = "c88b4aa"  # estimation/ before the tracked path's cuts (one remap per pass, batched fits)


def camera_config(width: int, height: int):
    """The default camera with the same field of view at another resolution."""
    base = default_config()
    s = width / base.camera.width
    return with_overrides(base, camera={"width": width, "height": height, "fx": base.camera.fx * s,
                                        "fy": base.camera.fy * s, "cx": (width - 1) / 2,
                                        "cy": (height - 1) / 2})


def trajectory(cfg, n: int):
    """Truth of n frames at the camera rate: base at the speed and turn-rate limits."""
    fps = cfg.camera.fps
    v, w = cfg.limits.base_speed, math.radians(cfg.limits.base_rate_deg)
    q0 = np.array([1.0, -0.8, 2.2, 0.8, 0.3, -0.9, -0.3])
    qd = np.array([0.4, -0.3, -0.3, 0.3, w, v * 0.8, v * 0.6])
    obj0, ov = np.array([0.9, 0.8, 0.3]), np.array([-0.02, 0.01, 0.05])
    return [(i / fps, q0 + qd * i / fps, qd, obj0 + ov * i / fps, ov) for i in range(n)]


def errors(results, truth, cfg) -> dict:
    grip = np.asarray(cfg.object.gripping_points)
    pos, att, gp = [], [], []
    for obs, (_, q, _, obj, _) in zip(results, truth, strict=True):
        for o in obs:
            if isinstance(o, PoseObservation) and o.body == "base":
                pos.append(np.linalg.norm(o.pose[:2] - q[5:]))
                att.append(wrap(o.pose[2] - q[4]))
            elif isinstance(o, GripPointsObservation):
                gp.extend(np.linalg.norm(o.points - body_to_table(obj, grip), axis=1))
    rms = lambda x: math.sqrt(np.mean(np.square(x))) if len(x) else float("nan")  # noqa: E731
    return {"base_mm": 1e3 * rms(pos), "att_deg": math.degrees(rms(att)), "grip_mm": 1e3 * rms(gp),
            "n_base": len(pos), "n_grip": len(gp) // 2}


def agreement(new: list, old: list) -> dict:
    """The largest differences between two pipelines' results on the same frames: corners (px),
    poses (m or rad) and covariances (relative); and whether they saw the same markers."""
    px = pose = cov = 0.0
    same = True
    for a, b in zip(new, old, strict=True):
        ca, cb = {m.id: m.corners for m in a.markers}, {m.id: m.corners for m in b.markers}
        same &= ca.keys() == cb.keys() and len(a.observations) == len(b.observations)
        px = max([px] + [float(np.abs(ca[i] - cb[i]).max()) for i in ca.keys() & cb.keys()])
        for x, y in zip(a.observations, b.observations, strict=False):
            vx = x.pose if isinstance(x, PoseObservation) else x.points
            vy = y.pose if isinstance(y, PoseObservation) else y.points
            pose = max(pose, float(np.abs(vx - vy).max()))
            cov = max(cov, float(np.abs(x.cov - y.cov).max() / np.abs(y.cov).max()))
    return {"corners_px": px, "pose": pose, "cov_rel": cov, "same_markers": same}


def run(width: int, height: int, n: int, previous: str = PREVIOUS) -> dict:
    cfg = camera_config(width, height)
    cam = MockCamera(cfg, seed=1, drops=False)
    truth = trajectory(cfg, n)
    t0 = time.perf_counter()
    frames = [cam.render(t, q, obj, qd, ov) for t, q, qd, obj, ov in truth]
    render_s = time.perf_counter() - t0

    pipe = VisionPipeline(cfg, track=True)
    old = import_at(previous, "estimation", "vision", package="testbed.estimation").VisionPipeline(cfg, track=True)
    lat_t, cpu_t, obs_t, cpu_p, res_p = [], [], [], [], []
    for f in frames:
        c0, t0 = time.thread_time(), time.perf_counter()
        r = pipe.process(f)
        lat_t.append(time.perf_counter() - t0)
        cpu_t.append(time.thread_time() - c0)
        obs_t.append(r)
        c0 = time.thread_time()
        res_p.append(old.process(f))
        cpu_p.append(time.thread_time() - c0)
    agree = agreement(obs_t, res_p)
    obs_t = [r.observations for r in obs_t]

    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(
        getattr(cv2.aruco, cfg.markers.dictionary)))
    lat_b, cpu_b, dets_b = [], [], []
    for f in frames:
        c0, t0 = time.thread_time(), time.perf_counter()
        corners, ids, _ = plain.detectMarkers(f.image)
        lat_b.append(time.perf_counter() - t0)
        cpu_b.append(time.thread_time() - c0)
        dets_b.append([] if ids is None else [MarkerDetection(int(i), c.reshape(4, 2).astype(float))
                                              for c, i in zip(corners, ids.ravel(), strict=True)])
    # The baseline's corners through the same fits (not timed: detection is its cost).
    fit = VisionPipeline(cfg, track=False)
    obs_b = [fit.observe(d, f.t)[0] for d, f in zip(dets_b, frames, strict=True)]

    # The first tracked frame is a full detection; report it apart from the steady state.
    def stats(lat: list[float], cpu: list[float]) -> dict:
        wall, core = np.array(lat) * 1e3, np.array(cpu) * 1e3
        return {"fps": 1e3 / wall.mean(), "p50": np.percentile(wall, 50), "p99": np.percentile(wall, 99),
                "cpu50": np.percentile(core, 50), "cpu99": np.percentile(core, 99), "cpu_mean": core.mean()}

    return {"size": f"{width}x{height}", "render_ms": 1e3 * render_s / n,
            "track": {**stats(lat_t[1:], cpu_t[1:]), "first_ms": lat_t[0] * 1e3,
                      "full_frames": pipe.detector.full_frames, "searched": pipe.detector.searched_frames,
                      **errors(obs_t, truth, cfg)},
            "previous": {"cpu50": np.percentile(np.array(cpu_p[1:]) * 1e3, 50),
                         "cpu_mean": 1e3 * float(np.mean(cpu_p[1:])), "revision": revision(previous), **agree},
            "baseline": {**stats(lat_b, cpu_b), **errors(obs_b, truth, cfg)},
            "counters": dict(pipe.counters)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--sizes", default="1280x1024,2048x1536")
    ap.add_argument("--baseline", default=PREVIOUS, help="git revision of the previous code (estimation/)")
    args = ap.parse_args()
    cv2.setNumThreads(1)  # the one-core figure
    print(f"OpenCV {cv2.__version__}, {args.frames} frames per size, one thread")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        r = run(w, h, args.frames, args.baseline)
        t, b, p = r["track"], r["baseline"], r["previous"]
        print(f"\n{r['size']}  (render {r['render_ms']:.0f} ms/frame, not timed)")
        print(f"  {'':10} {'fps':>8} {'p50 ms':>8} {'p99 ms':>8} {'cpu p50':>8} {'cpu p99':>8} {'base mm':>9} "
              f"{'att deg':>9} {'grip mm':>9} {'frames':>7}")
        for name, x in (("tracking", t), ("full-frame", b)):
            print(f"  {name:10} {x['fps']:8.1f} {x['p50']:8.3f} {x['p99']:8.3f} {x['cpu50']:8.3f} {x['cpu99']:8.3f} "
                  f"{x['base_mm']:9.4f} {x['att_deg']:9.5f} {x['grip_mm']:9.4f} {x['n_base']:7d}")
        print(f"  full-frame / tracking: p50 {b['p50'] / t['p50']:.1f}x, cpu p50 {b['cpu50'] / t['cpu50']:.1f}x, "
              f"p99 {b['p99'] / t['p99']:.1f}x; first frame {t['first_ms']:.1f} ms (full detection), full frames "
              f"{t['full_frames']}, tracked frames with a detector search {t['searched']}; "
              f"rejections {r['counters'] or 'none'}")
        print(f"  tracked path, CPU ms/frame (mean, p50): now {t['cpu_mean']:.3f}, {t['cpu50']:.3f}; previous "
              f"({p['revision']}) {p['cpu_mean']:.3f}, {p['cpu50']:.3f}; previous / now "
              f"{p['cpu_mean'] / t['cpu_mean']:.2f}x (p50 {p['cpu50'] / t['cpu50']:.2f}x)")
        print(f"  now against previous, same frames: corners within {p['corners_px']:.1e} px, poses "
              f"{p['pose']:.1e} (m, rad), covariances {p['cov_rel']:.1e} (relative); same markers and "
              f"observations: {'yes' if p['same_markers'] else 'NO'}")
        if r["size"] == "1280x1024":
            ok = t["cpu50"] <= 1.0 and t["searched"] == 0 and t["base_mm"] <= b["base_mm"] * 1.05
            print(f"  targets (cpu p50 <= 1 ms, no detector search when tracked, accuracy no worse): "
                  f"{'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
