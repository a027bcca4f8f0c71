"""Mock camera rendering speed: today's renderer against a previous revision's and the former full-frame one.

    .venv/bin/python benchmarks/bench_render.py [--frames 600] [--baseline REV] [--random 200]
                                                [--sizes 1280x1024,2048x1536]

On ONE core (cv2.setNumThreads(1)), CPU time of the rendering thread (what one core
spends, whatever else the machine runs):

- **mission frames**: the default mission's poses at the camera's frame times (run
  once on the mock's truth, recorded from the plant at 60 Hz: the base translating and
  turning, the arms reaching, the object at rest then carried), `--frames` of them spread
  over the mission, rendered by today's `MockCamera.render_image` and by the MockCamera of
  git revision `--baseline` (mocksim/camera*.py as they were then), interleaved frame by
  frame, same seed: ms per frame (p50, mean), the ratio, and how the frames compare
  (frames bit-identical, max and mean |Δ| in grey levels);
- **random scenes** per image size (the default camera's field of view at that
  resolution: robot and object anywhere in view, velocities up to cfg.limits): today's
  renderer against `MockCamera.render_reference` (the former full-frame renderer:
  sub-frames over the exposure, supersampled markers, float noise over the whole frame).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from baseline import import_at, revision
from bench_vision import camera_config  # same field of view at another resolution (one definition)

from testbed.config import TestbedConfig, default_config
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.mocksim.camera import MockCamera, random_scene

BASELINE = "c88b4aa"  # main before the renderer's per-frame cuts


def baseline_camera(rev: str) -> type:
    """`MockCamera` of git revision `rev`: mocksim/ as it was then, its own imports of itself
    pointed at the old copies (the camera's modules import each other absolutely)."""
    return import_at(rev, "mocksim", "camera", package="testbed.mocksim").MockCamera


class _FrameTimes:
    """Records the plant's truth at the camera's frame times (as the bus backend renders them)."""

    def __init__(self, fps: float):
        self.period = 1.0 / fps
        self.next = 0.0
        self.rows: list[np.ndarray] = []

    def bind(self, runtime) -> None:
        plant = runtime.io.plant
        step = plant.step

        def recording(dt: float):
            if plant.t >= self.next - 1e-9:
                self.next += self.period
                tr = plant.truth()
                self.rows.append(np.concatenate([tr.q, tr.qd, tr.object_pose, tr.object_vel]))
            return step(dt)

        plant.step = recording

    def on_supervisor(self, t, state, status, sup) -> None:
        pass


def mission_poses(cfg: TestbedConfig, scenario: str = "default") -> np.ndarray:
    """(n, 20): q, qd, object pose, object velocity at every frame time of the mission on the truth."""
    sc = load_scenario(scenario, cfg)
    rec = _FrameTimes(cfg.camera.fps)
    run_mission(cfg, sc, RunOptions(seed=sc.seed or 0, estimator="truth", io="truth"), observers=[rec])
    return np.array(rec.rows)


def mission(n: int, rev: str) -> dict:
    """Today's renderer against revision `rev`'s on n frames of the default mission, interleaved."""
    cfg = default_config()
    poses = mission_poses(cfg)
    poses = poses[np.linspace(0, len(poses) - 1, min(n, len(poses))).round().astype(int)]
    new, old = MockCamera(cfg, seed=1, drops=False), baseline_camera(rev)(cfg, seed=1, drops=False)
    tn, to, same, dmax, dsum = [], [], 0, 0, 0.0
    for k, p in enumerate(poses):
        q, qd, obj, ov = p[:7], p[7:14], p[14:17], p[17:20]
        t = time.thread_time()
        a = new.render_image(q, obj, qd, ov)
        tn.append(time.thread_time() - t)
        t = time.thread_time()
        b = old.render_image(q, obj, qd, ov)
        to.append(time.thread_time() - t)
        if k < 3:  # warm caches and allocators
            tn.pop()
            to.pop()
        d = np.abs(a.astype(np.int16) - b)
        same += int(not d.any())
        dmax = max(dmax, int(d.max()))
        dsum += float(d.mean())
    return {"n": len(poses), "new_p50": 1e3 * float(np.median(tn)), "old_p50": 1e3 * float(np.median(to)),
            "new_mean": 1e3 * float(np.mean(tn)), "old_mean": 1e3 * float(np.mean(to)), "identical": same,
            "max_diff": dmax, "mean_diff": dsum / len(poses)}


def run(width: int, height: int, n: int, n_reference: int) -> dict:
    """Today's renderer on n random scenes, the former full-frame one on the first n_reference."""
    cfg = camera_config(width, height)
    t0 = time.perf_counter()
    cam = MockCamera(cfg, seed=1, drops=False)
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(7)
    scenes = [random_scene(cfg, rng) for _ in range(n)]
    for q, qd, obj, ov in scenes[:3]:  # warm caches and allocators
        cam.render_image(q, obj, qd, ov)
    fast, ref = [], []
    for i, (q, qd, obj, ov) in enumerate(scenes):
        t = time.thread_time()
        cam.render_image(q, obj, qd, ov)
        fast.append(time.thread_time() - t)
        if i < n_reference:
            t = time.thread_time()
            cam.render_reference(q, obj, qd, ov)
            ref.append(time.thread_time() - t)
    ms = lambda x, p: 1e3 * float(np.percentile(x, p))  # noqa: E731
    return {"size": f"{width}x{height}", "setup_s": setup, "fast_p50": ms(fast, 50), "fast_p99": ms(fast, 99),
            "ref_p50": ms(ref, 50), "ref_p99": ms(ref, 99), "n": n, "n_ref": len(ref),
            "fps": cfg.camera.fps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="default-mission frames (today's and the baseline's)")
    ap.add_argument("--baseline", default=BASELINE, help="git revision of the baseline mocksim/camera*.py")
    ap.add_argument("--random", type=int, default=200, help="random scenes per size for today's renderer")
    ap.add_argument("--reference-frames", type=int, default=40, help="of those, also by the former full-frame one")
    ap.add_argument("--sizes", default="1280x1024,2048x1536")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.frames > 0:
        m = mission(args.frames, args.baseline)
        print(f"default mission, {m['n']} frames at 1280x1024 (CPU ms per frame, one core):")
        print(f"  today      p50 {m['new_p50']:6.3f}  mean {m['new_mean']:6.3f}")
        print(f"  {revision(args.baseline):10s} p50 {m['old_p50']:6.3f}  mean {m['old_mean']:6.3f}")
        print(f"  ratio      p50 {m['old_p50'] / m['new_p50']:5.2f}×  mean {m['old_mean'] / m['new_mean']:5.2f}×")
        print(f"  frames bit-identical {m['identical']}/{m['n']}, max |Δ| {m['max_diff']} grey, "
              f"mean |Δ| {m['mean_diff']:.2e} grey")
    if args.random <= 0:
        return
    print(f"{'size':>10} {'setup s':>8} {'fast p50':>9} {'p99':>7} {'ref p50':>8} {'p99':>7} "
          f"{'speed-up':>9} {'real time':>10}   (random scenes, CPU ms per frame, one core)")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        r = run(w, h, args.random, min(args.reference_frames, args.random))
        rt = 1e3 / r["fps"] / r["fast_p50"]
        print(f"{r['size']:>10} {r['setup_s']:8.2f} {r['fast_p50']:9.2f} {r['fast_p99']:7.2f} {r['ref_p50']:8.1f} "
              f"{r['ref_p99']:7.1f} {r['ref_p50'] / r['fast_p50']:8.1f}× {rt:9.1f}×")


if __name__ == "__main__":
    main()
