"""CPU µs per EKF tick at 250 Hz (predict, encoders, gyro, late vision), against the previous code.

    .venv/bin/python benchmarks/bench_ekf.py [--seconds 20] [--seed 1] [--repeats 3]
                                             [--baseline REV]

A MockPlant (imperfections on) is driven open-loop by valve pulses and joint
torques; the sensor streams are recorded first (encoders at 250 Hz, gyro at
200 Hz, vision synthesized from the truth at 60 fps with the pipeline's
typical covariances, 25-50 ms late), then replayed into MissionEKF tick by
tick in the order the runtime would: predict to the tick, joints, gyro
samples since the last tick, vision observations that arrived. Only the
filter calls are timed, in CPU time of this thread (time.thread_time_ns), so
the other processes on a shared machine do not count; each call's figure is
its fastest of `--repeats` replays.

Baseline, measured in the same run on the same streams: the estimation/ekf*.py
and the dynamic model (testbed/model/dynamics.py) of git revision `--baseline`
(default: the commit before the latest per-tick cuts), imported beside today's
(benchmarks/baseline.py), stepped in lockstep with it
(which goes first alternates tick by tick). The two filters' states are
compared too (bit for bit where the arithmetic is the same, else the largest
difference). Also printed: a
plain filterpy KalmanFilter of the same size (23 states, 8 measurements, constant
F, one predict and one update per tick), the floor of any filterpy-based filter.

Target: estimator + supervisor + safety tick p99 ≤ 1 ms, so the
EKF tick should stay well below (aim p99 ≤ 0.5 ms).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from baseline import import_at, revision
from filterpy.kalman import KalmanFilter

from testbed.config import JOINT_NAMES, default_config
from testbed.estimation.ekf import MissionEKF
from testbed.messages import (
    GyroMeasurement,
    JointMeasurement,
    PoseObservation,
    ValveCommand,
)
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.plant import MockPlant

BASELINE = "c88b4aa25899bc285f26d22a589516eea8c12fdb"  # main before the second round of per-tick cuts
CALLS = ("predict", "joints", "gyro", "vision")

BASE_COV = np.diag([3e-5 ** 2, 3e-5 ** 2, math.radians(0.003) ** 2])
OBJ_COV = np.diag([4e-5 ** 2, 4e-5 ** 2, math.radians(0.015) ** 2])


def record(cfg, seed: int, seconds: float):
    """Sensor streams of an open-loop run: ticks, joints, gyro, valves, (arrival, obs)."""
    rng = np.random.default_rng(seed)
    plant = MockPlant(cfg, seed=seed, imperfections=Imperfections.default(seed, cfg))
    plant.reset(np.array([1.9, 0.5, 1.2, -0.5, 0.3, -0.3, -0.2]), np.array([0.7, 0.7, 0.2]))
    drives = [cfg.drive_for(j) for j in JOINT_NAMES]
    quantum = np.array([2 * math.pi / (d.gear_ratio * d.encoder_counts) for d in drives])
    sig_g = math.radians(cfg.imu.noise_density_deg) * math.sqrt(cfg.imu.rate)
    tick = 1.0 / cfg.rates.estimator
    ticks, joints, gyro, valves, vision = [], [], [], [], []
    n = round(seconds / 0.001)
    next_frame, last_arrival = 0.0, 0.0
    w = np.array([0.9, 1.3, 1.1, 0.7]) * math.pi
    for i in range(n + 1):
        t = i * 0.001
        if i % 100 == 0:
            on = np.zeros(8)
            k = i // 100
            if k % 20 in (1, 2):
                on[[0, 4] if (k // 20) % 2 == 0 else [2, 6]] = 0.03
            if k % 40 == 10:
                on[[0, 6]] = 0.02
            plant.set_valve_command(t, on)
            valves.append(ValveCommand(t, on, 0.1))
        tr = plant.truth()
        if i % round(tick / 0.001) == 0:
            tau = np.array([0.04, 0.02, -0.04, 0.02]) * np.cos(w * t)
            plant.set_joint_torques(tau)
            th, om = plant.joint_state()
            ticks.append(t)
            joints.append(JointMeasurement(t, np.round(th / quantum) * quantum,
                                           np.round(om / quantum) * quantum, tau))
        if i % 5 == 0:
            gyro.append(GyroMeasurement(t, plant.base_rate() + sig_g * rng.standard_normal()))
        if t >= next_frame - 1e-9:
            next_frame += 1.0 / cfg.camera.fps
            zb = np.array([tr.q[5], tr.q[6], tr.q[4]]) + rng.multivariate_normal(np.zeros(3), BASE_COV)
            zo = tr.object_pose + rng.multivariate_normal(np.zeros(3), OBJ_COV)
            last_arrival = max(t + rng.uniform(0.025, 0.05), last_arrival)
            vision.append((last_arrival, [PoseObservation(t, "base", zb, BASE_COV, 4),
                                          PoseObservation(t, "object", zo, OBJ_COV, 2)]))
        plant.step(0.001)
    return ticks, joints, gyro, valves, vision


def time_ekf(cfg, streams) -> tuple[np.ndarray, np.ndarray, MissionEKF]:
    ticks, joints, gyro, valves, vision = streams
    ekf = MissionEKF(cfg)
    per_tick, vision_tick = [], []
    vi = gi = ci = 0
    clock = time.perf_counter
    for k, t in enumerate(ticks):
        t0 = clock()
        while ci < len(valves) and valves[ci].t <= t + 1e-9:
            ekf.apply_valve_command(valves[ci])
            ci += 1
        ekf.predict(t)
        ekf.update_joints(joints[k])
        while gi < len(gyro) and gyro[gi].t <= t + 1e-9:
            ekf.update_gyro(gyro[gi])
            gi += 1
        had_vision = False
        while vi < len(vision) and vision[vi][0] <= t + 1e-9:
            ekf.update_vision(vision[vi][1])  # one frame's observations together
            vi += 1
            had_vision = True
        dt = (clock() - t0) * 1e6
        if ekf.initialized and k > 250:  # after init and a second of warm-up
            per_tick.append(dt)
            if had_vision:
                vision_tick.append(dt)
    return np.array(per_tick), np.array(vision_tick), ekf


def time_calls(ekfs: list, streams) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
    """CPU ns of every call of each filter by kind (CALLS; per tick, 0 where the tick had
    none), and each filter's state after every tick. The filters are stepped in lockstep,
    the one that goes first alternating tick by tick, so a change in the machine's load
    falls on all of them alike."""
    ticks, joints, gyro, valves, vision = streams
    n = len(ekfs)
    out = [{c: np.zeros(len(ticks), dtype=np.int64) for c in CALLS} for _ in ekfs]
    xs = [np.zeros((len(ticks), 23)) for _ in ekfs]
    vi = gi = ci = 0
    clock = time.thread_time_ns
    for k, t in enumerate(ticks):
        ci0, gi0, vi0 = ci, gi, vi
        for j in (range(n) if k % 2 == 0 else range(n - 1, -1, -1)):
            ekf, o = ekfs[j], out[j]
            ci, gi, vi = ci0, gi0, vi0
            while ci < len(valves) and valves[ci].t <= t + 1e-9:
                ekf.apply_valve_command(valves[ci])
                ci += 1
            t0 = clock()
            ekf.predict(t)
            t1 = clock()
            ekf.update_joints(joints[k])
            t2 = clock()
            o["predict"][k], o["joints"][k] = t1 - t0, t2 - t1
            while gi < len(gyro) and gyro[gi].t <= t + 1e-9:
                t0 = clock()
                ekf.update_gyro(gyro[gi])
                o["gyro"][k] += clock() - t0
                gi += 1
            while vi < len(vision) and vision[vi][0] <= t + 1e-9:
                t0 = clock()
                ekf.update_vision(vision[vi][1])  # one frame's observations together
                o["vision"][k] += clock() - t0
                vi += 1
            xs[j][k] = ekf.x
    return out, xs


def compare(cfg, streams, baseline: str, repeats: int) -> dict:
    """Today's MissionEKF and the baseline revision's on the same streams, in lockstep,
    `repeats` times; per call kind the fastest of the repeats, tick by tick."""
    old = import_at(baseline, "estimation", "ekf")
    # The baseline filter on the baseline's dynamic model too (its M and bias are half its predict).
    old_core = import_at(baseline, "estimation", "ekf_core")
    old_core.DualArmModel = import_at(baseline, "testbed/model", "dynamics").DualArmModel
    classes = {"new": MissionEKF, "baseline": old.MissionEKF}
    best: dict[str, dict[str, np.ndarray]] = {}
    states = {}
    for _ in range(repeats):
        ekfs = [cls(cfg) for cls in classes.values()]
        calls, xs = time_calls(ekfs, streams)
        for name, c_, x, ekf in zip(classes, calls, xs, ekfs, strict=True):
            states[name] = (x, ekf)
            b = best.setdefault(name, c_)
            for c in CALLS:
                np.minimum(b[c], c_[c], out=b[c])
    warm = slice(251, None)  # after init and a second of warm-up
    res = {"states": states}
    for name, b in best.items():
        res[name] = {c: b[c][warm] / 1e3 for c in CALLS}  # µs
        res[name]["tick"] = sum(res[name][c] for c in CALLS)
    return res


def _stats(a: np.ndarray) -> tuple[float, float, float, int]:
    """(mean, p50, p99) of the ticks that made the call, µs, and their count."""
    a = a[a > 0]
    if not a.size:
        return math.nan, math.nan, math.nan, 0
    return float(a.mean()), float(np.percentile(a, 50)), float(np.percentile(a, 99)), int(a.size)


def time_baseline(n: int) -> np.ndarray:
    kf = KalmanFilter(dim_x=23, dim_z=8)
    kf.F = np.eye(23) + np.diag(np.full(22, 0.004), 1)
    kf.Q = np.eye(23) * 1e-9
    kf.H = np.zeros((8, 23))
    kf.H[np.arange(8), np.arange(8)] = 1.0
    kf.R = np.eye(8) * 1e-10
    z = np.zeros(8)
    out = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        kf.predict()
        kf.update(z)
        out[i] = (clock() - t0) * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="replays of each filter (fastest counts)")
    ap.add_argument("--baseline", default=BASELINE, help="git revision of the baseline estimation/")
    args = ap.parse_args()
    cfg = default_config()
    streams = record(cfg, args.seed, args.seconds)
    res = compare(cfg, streams, args.baseline, args.repeats)
    new, old = res["new"], res["baseline"]
    print(f"EKF calls over {len(new['tick'])} ticks at 250 Hz, CPU µs (fastest of {args.repeats}); "
          f"baseline: estimation/ at {revision(args.baseline)}")
    print(f"  {'call':<9s} {'n':>6s}  {'mean':>7s} {'p50':>7s} {'p99':>7s}   {'baseline mean':>13s} "
          f"{'p50':>7s} {'p99':>7s}   {'ratio (mean)':>12s}")
    for c in (*CALLS, "tick"):
        mn, p50, p99, n = _stats(new[c])
        bm, b50, b99, _ = _stats(old[c])
        print(f"  {c:<9s} {n:6d}  {mn:7.1f} {p50:7.1f} {p99:7.1f}   {bm:13.1f} {b50:7.1f} {b99:7.1f}   "
              f"{mn / bm:11.2f}x")
    (xn, ekf), (xb, _) = res["states"]["new"], res["states"]["baseline"]
    ok = np.isfinite(xn[:, 0]) & np.isfinite(xb[:, 0])
    print(f"state, new against baseline over the run: max |dx| {np.max(np.abs(xn[ok] - xb[ok])):.2e} "
          f"(largest |x| {np.max(np.abs(xb[ok])):.2f}); bit for bit: {bool(np.array_equal(xn[ok], xb[ok]))}")
    base = time_baseline(len(new["tick"]))
    print(f"floor: filterpy KalmanFilter 23x8, constant F, predict + update: p50 {np.percentile(base, 50):.1f} µs "
          f"(wall clock)")
    p99 = _stats(new["tick"])[2]
    print(f"target: EKF tick p99 <= 500 µs: {'met' if p99 <= 500 else 'NOT met'} ({p99:.0f} µs)")
    h = ekf.health()
    print(f"filter health: diverged={h.diverged} rejected={h.rejected}")


if __name__ == "__main__":
    main()
