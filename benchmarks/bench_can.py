"""The CAN path's cost per 250 Hz tick and the bus load, 4 CiA 402 drives and the DBC nodes.

    .venv/bin/python benchmarks/bench_can.py [--seconds 10] [--repeats 3]

Runs the master (`CanNodes`: poll + send_joint, a valve command every PWM period) against
the mock (`MockCanNetwork`: its step, the drives' SYNC answers, the IMU and status frames)
in lockstep, with a trivial plant, on two channels in the same run:

- the mock's own in-process channel (`testbed.mocksim.can_channel.LockstepBus`, what
  `testbed sim` runs on: one frame object per message);
- python-can's stock `virtual` interface (a deep copy of every frame per receiver and a
  locked queue), the path the missions ran on before;

and prints per tick (µs) the master's cost, the mock's, their sum (the CAN path of one
tick of a `--bus` mission) and the ratio of the two channels; the bus load at 1 Mbit/s from
the master's estimate (worst-case stuffing) next to the analytic schedule, and the frames
per tick. Times are this process's CPU time (a shared machine's other load does not count
in them), best of `repeats`, the two channels alternating.
"""

from __future__ import annotations

import argparse
import itertools
import time

import can
import numpy as np

from testbed.canproto.frames import frame_bits
from testbed.canproto.od import Mode
from testbed.config import default_config
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanNodes
from testbed.messages import JointCommand, JointMode, ValveCommand
from testbed.mocksim.can_channel import LockstepBus
from testbed.mocksim.can_devices import MockCanNetwork

CFG = default_config()
DT = 1.0 / CFG.rates.joint_loop
_ch = itertools.count()


class StillPlant:
    """Joints that move on a slow sinusoid; enough for frames to carry changing values."""

    t = 0.0

    def joint_state(self):
        return 0.1 * np.sin(self.t + np.arange(4)), 0.1 * np.cos(self.t + np.arange(4))

    def set_joint_torques(self, tau):
        pass

    def base_rate(self):
        return 0.01

    def set_valve_command(self, t_start, on_times):
        pass

    def valve_open_mask(self):
        return 0

    def supply_pressure(self):
        return 6e5

    def set_gripper(self, arm, close):
        pass

    def gripper_state(self):
        return ((False, False), (False, False))


CHANNELS = {
    "lockstep": lambda ch: LockstepBus(ch),
    "virtual": lambda ch: can.Bus(interface="virtual", channel=ch, preserve_timestamps=True),
}


def run_path(seconds: float, mode: Mode, channel: str) -> dict:
    """One lockstep run of master and mock on `channel` (a CHANNELS key); µs per tick."""
    ch = f"bench-{next(_ch)}"

    def factory() -> can.BusABC:
        return CHANNELS[channel](ch)

    plant = StillPlant()
    mock = MockCanNetwork(CFG, factory, plant, seed=0)
    clock = VirtualClock()
    nodes = CanNodes(CFG, CanBus(factory, CFG.can.bitrate, clock))
    nodes.start(0.0, mode=mode, peer=mock.service)
    jm = JointMode.TORQUE if mode is Mode.CST else JointMode.POSITION
    n = int(round(seconds / DT))
    valve_every = int(round(CFG.thrusters.pwm_period / DT))
    on_times = np.full(len(CFG.thrusters.valve), 0.02)
    t_drv = t_mock = 0.0
    for k in range(n):
        t = k * DT
        clock.t = plant.t = t
        w0 = time.process_time()
        m = nodes.poll(t)
        nodes.send_joint(JointCommand(t=t, mode=jm, torque=np.zeros(4),
                                      position=m.joints.position))
        if k % valve_every == 0:
            nodes.send_valves(ValveCommand(t=t, on_times=on_times, period=CFG.thrusters.pwm_period))
        w1 = time.process_time()
        mock.step(t)
        w2 = time.process_time()
        t_drv += w1 - w0
        t_mock += w2 - w1
    h = nodes.health()
    assert h.drives.all_enabled and sum(h.drives.missed_tpdo) == 0 and h.bad_total == 0
    out = dict(driver_us=t_drv / n * 1e6, mock_us=t_mock / n * 1e6, load=h.bus.load,
               tx_per_cycle=h.bus.tx_frames / n, rx_per_cycle=h.bus.rx_frames / n)
    out["total_us"] = out["driver_us"] + out["mock_us"]
    nodes.close()
    mock.close()
    return out


def analytic_load() -> float:
    per_cycle = frame_bits(0) + 4 * frame_bits(5) + 4 * (frame_bits(8) + frame_bits(7))
    per_s = (CFG.rates.joint_loop * per_cycle + 5 * 10 * frame_bits(1)
             + CFG.imu.rate * frame_bits(8) + 50 * frame_bits(6) + 2 * 20 * frame_bits(2))
    return per_s / CFG.can.bitrate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(f"{CFG.rates.joint_loop:g} Hz, 4 drives, {a.seconds:g} s simulated "
          f"({int(a.seconds / DT)} ticks), best of {a.repeats}; µs per tick")
    print(f"{'mode':4} {'channel':9} {'master':>8} {'mock':>8} {'CAN path':>9}  frames tx/rx  bus load")
    for mode in (Mode.CST, Mode.CSP):
        runs: dict[str, list[dict]] = {c: [] for c in CHANNELS}
        for _ in range(a.repeats):
            for c in CHANNELS:
                runs[c].append(run_path(a.seconds, mode, c))
        best = {c: min(rs, key=lambda r: r["total_us"]) for c, rs in runs.items()}
        for c, b in best.items():
            print(f"{mode.name:4} {c:9} {b['driver_us']:8.1f} {b['mock_us']:8.1f} {b['total_us']:9.1f}  "
                  f"{b['tx_per_cycle']:5.2f}/{b['rx_per_cycle']:5.2f}  {100 * b['load']:5.1f} %")
        lo, vi = best["lockstep"], best["virtual"]
        print(f"{mode.name:4} ratio     {lo['driver_us'] / vi['driver_us']:8.2f} {lo['mock_us'] / vi['mock_us']:8.2f} "
              f"{lo['total_us'] / vi['total_us']:9.2f}  (lockstep / virtual)")
    print(f"analytic bus load, CST schedule (worst-case stuffing): {100 * analytic_load():.1f} %")


if __name__ == "__main__":
    main()
