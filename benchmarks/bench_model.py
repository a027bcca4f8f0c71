"""µs per call of the model's hot paths, against baselines measured in the same run.

    .venv/bin/python benchmarks/bench_model.py [--n 5000]

Targets: mass matrix + bias ≤ 30 µs, full clearance set ≤ 200 µs
on one core. Baselines: a plain numpy matrix product of the same size (the
floor of any numpy call sequence) for the dynamics, and the same clearance
set done naively with shapely (parts built and `distance` on unprepared
geometries) for the geometry.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from testbed.config import default_config
from testbed.model import DualArmModel, RobotParams
from testbed.model.geometry import RobotGeometry


def per_call(fn, n: int) -> float:
    """Best of 5 runs of n calls, µs per call (the best run is the least disturbed)."""
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n)
    return best * 1e6


def shapely_clearances(geom: RobotGeometry, q, pose, layer: float):
    parts = geom.parts(q, layer)
    rod = geom.object_polygon(pose)
    ro = min(p.distance(rod) for p in parts.values())
    a1, a2 = ("link1", "link2", "joint1", "joint2"), ("link1p", "link2p", "joint1p", "joint2p")
    aa = min(parts[a].distance(parts[b]) for a in a1 for b in a2)
    lb = [min(parts[m].distance(parts["base"]) for m in ms) for ms in (("link2", "joint2"), ("link2p", "joint2p"))]
    return ro, aa, lb


def measure(n: int = 5000) -> dict:
    """The rows (call, µs/call, baseline, baseline µs) and the agreement with shapely (m)."""
    cfg = default_config()
    model = DualArmModel(RobotParams.from_config(cfg))
    geom = RobotGeometry(cfg)
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, 7)
    qd = rng.uniform(-1, 1, 7)
    pose = (0.4, 0.6, 0.2)
    A, x = rng.standard_normal((7, 7)), rng.standard_normal(7)

    rows = []
    t_mm = per_call(lambda: model.mass_matrix(q), n)
    t_b = per_call(lambda: model.bias(q, qd), n)
    t_np = per_call(lambda: A @ A @ x, n)
    rows += [("mass_matrix", t_mm, "numpy 7×7 @ 7×7 @ 7", t_np),
             ("bias", t_b, "numpy 7×7 @ 7×7 @ 7", t_np),
             ("mass_matrix + bias", t_mm + t_b, "target 30 µs", 30.0)]
    t_c = per_call(lambda: geom.clearances(q, pose, 0.02), n)
    t_s = per_call(lambda: shapely_clearances(geom, q, pose, 0.02), max(1, n // 20))
    t_p = per_call(lambda: geom.polygon_clearance(q, geom.object_vertices(pose), 0.02), n)
    rows += [("clearances (full set)", t_c, "naive shapely, same set", t_s),
             ("polygon_clearance (robot-rod)", t_p, "naive shapely, same set", t_s),
             ("clearances (full set)", t_c, "target 200 µs", 200.0)]

    c, ref = geom.clearances(q, pose, 0.02), shapely_clearances(geom, q, pose, 0.02)
    return {"rows": rows, "robot_rod_err_m": abs(c.robot_object - ref[0]),
            "arm_arm_err_m": abs(c.arm_arm - ref[1]), "ok": t_mm + t_b <= 30.0 and t_c <= 200.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="calls per timing run")
    m = measure(ap.parse_args().n)
    print(f"{'call':32s} {'µs/call':>9s}   {'baseline':28s} {'µs':>9s} {'ratio':>7s}")
    for name, t, base, tb in m["rows"]:
        print(f"{name:32s} {t:9.1f}   {base:28s} {tb:9.1f} {t / tb:7.2f}")
    print(f"\nagreement with shapely: robot-rod {m['robot_rod_err_m'] * 1e6:.1f} µm, "
          f"arm-arm {m['arm_arm_err_m'] * 1e6:.1f} µm (shapely arcs are 32-segment polygons)")
    print("targets met" if m["ok"] else "TARGETS MISSED")


if __name__ == "__main__":
    main()
