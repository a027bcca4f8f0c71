"""Real-time factor of the mock's physics (target >= 500x on one core).

Prints the MockPlant's real-time factor in the way the runtime drives it
(step(1/joint_loop) in lockstep, valve commands every PWM period, joint torques
every tick) next to baselines measured in the same run: MuJoCo's own mj_step
on the same model without the plant wrapper, and the MockPlant of git revision
`--baseline` (mocksim/ as it was then, benchmarks/baseline.py) on the same inputs.
Times are CPU time of this thread, best of several repeats, so other load on the
machine inflates nothing but the spread.

    .venv/bin/python benchmarks/bench_mock.py [--seconds 5] [--repeats 3] [--baseline REV]
"""

from __future__ import annotations

import argparse
import math
import time

import mujoco
import numpy as np
from baseline import import_at, revision

from testbed.config import default_config, with_overrides
from testbed.mocksim import mjcf
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.plant import MockPlant

BASELINE = "acd252a86ff4a86589a27ed1cb327b0e1713cc00"  # main before mocksim/plant.py was split

CFG = default_config()
Q0 = np.array([1.5, 0.2, 1.6, -0.2, 0.0, 0.0, 0.0])
QD0 = np.array([0.02, -0.01, -0.02, 0.01, 0.05, 0.01, 0.0])
OBJECT = np.array([1.2, 0.9, 0.0])


def _best(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - t0)
    return best


def bare(seconds: float, repeats: int, integrator: str = "RK4", contact: bool = True) -> float:
    m = mjcf.build_model(CFG, Imperfections.none(), integrator)
    if not contact:
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    d = mujoco.MjData(m)
    n = round(seconds / m.opt.timestep)

    def run():
        mujoco.mj_resetData(m, d)
        mjcf.set_state(m, d, Q0, QD0, OBJECT, np.zeros(3))
        mujoco.mj_step(m, d, n)

    return seconds / _best(run, repeats)


def plant_rtf(seconds: float, repeats: int, imp: Imperfections | None, valves: bool,
              cfg=CFG, plant_cls=MockPlant) -> float:
    plant = plant_cls(cfg, seed=1, imperfections=imp)
    tick = 1.0 / CFG.rates.joint_loop
    period = CFG.thrusters.pwm_period
    ticks = round(seconds / tick)
    per_period = round(period / tick)
    rng = np.random.default_rng(0)
    on = rng.uniform(0.0, 0.04, (ticks // per_period + 1, len(CFG.thrusters.valve)))
    tau = rng.uniform(-0.02, 0.02, (ticks, 4))

    def run():
        plant.reset(Q0, OBJECT, QD0)
        for k in range(ticks):
            if valves and k % per_period == 0:
                plant.set_valve_command(plant.t, on[k // per_period])
            plant.set_joint_torques(tau[k])
            plant.step(tick)

    return seconds / _best(run, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", default=BASELINE, help="git revision of the baseline mocksim/")
    a = ap.parse_args()
    s, r = a.seconds, a.repeats
    old = import_at(a.baseline, "mocksim", "plant").MockPlant
    print(f"mock physics at {CFG.rates.physics:g} Hz, {s:g} s simulated, best of {r}, CPU time")
    base = bare(s, r)
    rows = [
        ("baseline: bare mj_step, RK4, collision on", base),
        ("bare mj_step, RK4, collision off", bare(s, r, contact=False)),
        ("bare mj_step, Euler, collision on (not conservative)", bare(s, r, "Euler")),
        ("MockPlant ideal, joints only (250 Hz ticks)",
         plant_rtf(s, r, Imperfections.none(), False)),
        ("MockPlant ideal, joints + valves at 10 Hz", plant_rtf(s, r, Imperfections.none(), True)),
        ("MockPlant all imperfections, joints + valves", plant_rtf(s, r, None, True)),
        (f"  same, MockPlant of {revision(a.baseline)}", plant_rtf(s, r, None, True, plant_cls=old)),
        ("  same at rates.physics = 500 Hz (a lab's choice)",
         plant_rtf(s, r, None, True, with_overrides(CFG, rates={"physics": 500.0}))),
    ]
    for name, rtf in rows:
        print(f"  {name:<55s} {rtf:8.1f}x real time  ({rtf / base:5.2f} x baseline)")
    print("  target: >= 500x real time")


if __name__ == "__main__":
    main()
