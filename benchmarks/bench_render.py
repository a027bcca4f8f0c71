"""Mock camera rendering speed: the fast renderer against the former full-frame one.

    .venv/bin/python benchmarks/bench_render.py [--frames 200] [--sizes 1280x1024,2048x1536]

For each image size (the default camera's field of view at that resolution),
on ONE core (cv2.setNumThreads(1)), renders the same random scenes (robot and
object anywhere in view, velocities up to cfg.limits; noise, blur and PSF on)
with

- fast: `MockCamera.render_image` (static scene pre-rendered and pre-noised,
  moving bodies drawn in mono8 and blurred in their own boxes, fresh noise
  only there and on the fixed markers), and
- reference: `MockCamera.render_reference` (the former renderer: sub-frames
  over the exposure, supersampled markers, float noise over the whole frame),

interleaved frame by frame so both see the same machine load, and prints
ms per frame (p50/p99) of the rendering thread's CPU time (what one core
spends, whatever else the machine runs), the speed-up, and the real-time
factor at the camera's frame rate (simulated seconds per CPU second spent
rendering). Target at 1280×1024: ≤ 0.5 ms per frame (fast).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from bench_vision import camera_config  # same field of view at another resolution (one definition)

from testbed.mocksim.camera import MockCamera, random_scene


def run(width: int, height: int, n: int, n_reference: int) -> dict:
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
    ap.add_argument("--frames", type=int, default=200, help="frames per size for the fast renderer")
    ap.add_argument("--reference-frames", type=int, default=40, help="of those, also by the reference")
    ap.add_argument("--sizes", default="1280x1024,2048x1536")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"{'size':>10} {'setup s':>8} {'fast p50':>9} {'p99':>7} {'ref p50':>8} {'p99':>7} "
          f"{'speed-up':>9} {'real time':>10}   (CPU ms per frame, one core)")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        r = run(w, h, args.frames, min(args.reference_frames, args.frames))
        rt = 1e3 / r["fps"] / r["fast_p50"]
        print(f"{r['size']:>10} {r['setup_s']:8.2f} {r['fast_p50']:9.2f} {r['fast_p99']:7.2f} {r['ref_p50']:8.1f} "
              f"{r['ref_p99']:7.1f} {r['ref_p50'] / r['fast_p50']:8.1f}× {rt:9.1f}×")


if __name__ == "__main__":
    main()
