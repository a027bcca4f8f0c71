"""Driver cost per cycle and bus load at 250 Hz with 4 CiA 402 drives.

    .venv/bin/python benchmarks/bench_can.py [--seconds 10] [--repeats 3]

Runs the master (`CanNodes`: poll + send_joint) against the mock
(`MockCanNetwork`) on python-can's virtual bus in lockstep, with a trivial
plant, and prints per control cycle:

- the driver's cost (µs): master side only, `poll(t)` + `send_joint(cmd)`;
- the baseline measured in the same run: raw python-can sending the same
  frames (SYNC + 4 RPDOs, pre-packed) and receiving the same number of frames
  with `recv(timeout=0)`, no decoding, no supervision; and their ratio;
- the mock's cost (µs) for the same cycles (not on the controller's budget);
- the bus load at 1 Mbit/s from the driver's estimate (worst-case stuffing)
  next to the analytic schedule, and the frames per cycle.
Best of `repeats`, so other load on the machine inflates only the spread.
"""

from __future__ import annotations

import argparse
import itertools
import struct
import time

import can
import numpy as np

from testbed.canproto.frames import frame_bits
from testbed.canproto.od import Mode
from testbed.config import default_config
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanNodes
from testbed.messages import JointCommand, JointMode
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


def run_driver(seconds: float, mode: Mode) -> dict:
    ch = f"bench-{next(_ch)}"

    def factory():
        return can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)

    plant = StillPlant()
    mock = MockCanNetwork(CFG, factory, plant, seed=0)
    clock = VirtualClock()
    nodes = CanNodes(CFG, CanBus(factory, CFG.can.bitrate, clock))
    nodes.start(0.0, mode=mode, peer=mock.service)
    jm = JointMode.TORQUE if mode is Mode.CST else JointMode.POSITION
    n = int(round(seconds / DT))
    t_drv = t_mock = 0.0
    rx = 0
    for k in range(n):
        t = k * DT
        clock.t = plant.t = t
        w0 = time.perf_counter()
        m = nodes.poll(t)
        nodes.send_joint(JointCommand(t=t, mode=jm, torque=np.zeros(4),
                                      position=m.joints.position))
        w1 = time.perf_counter()
        mock.step(t)
        w2 = time.perf_counter()
        t_drv += w1 - w0
        t_mock += w2 - w1
    h = nodes.health()
    rx = h.bus.rx_frames
    assert h.drives.all_enabled and sum(h.drives.missed_tpdo) == 0 and h.bad_total == 0
    out = dict(driver_us=t_drv / n * 1e6, mock_us=t_mock / n * 1e6, load=h.bus.load,
               tx_per_cycle=h.bus.tx_frames / n, rx_per_cycle=rx / n)
    nodes.close()
    mock.close()
    return out


def run_baseline(seconds: float, rx_per_cycle: float, tx_frames: int) -> float:
    """Raw python-can: send the same frames, receive as many, no decoding."""
    ch = f"bench-raw-{next(_ch)}"
    master = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    peer = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    rpdo = struct.Struct("<HbH")
    n = int(round(seconds / DT))
    incoming = [can.Message(arbitration_id=0x181 + (i % 4), data=bytes(8))
                for i in range(int(np.ceil(rx_per_cycle)))]
    n_rx = int(round(rx_per_cycle))
    spent = 0.0
    for k in range(n):
        for msg in incoming[:n_rx]:
            peer.send(msg)
        w0 = time.perf_counter()
        got = 0
        while master.recv(timeout=0) is not None:
            got += 1
        for i in range(tx_frames - 1):
            master.send(can.Message(arbitration_id=0x201 + i % 4, data=rpdo.pack(0x0F, 10, k & 0x3FF),
                                    timestamp=k * DT))
        master.send(can.Message(arbitration_id=0x080, data=b"", timestamp=k * DT))
        spent += time.perf_counter() - w0
        while peer.recv(timeout=0) is not None:
            pass
    master.shutdown()
    peer.shutdown()
    return spent / n * 1e6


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
          f"({int(a.seconds / DT)} cycles), best of {a.repeats}")
    for mode in (Mode.CST, Mode.CSP):
        runs = [run_driver(a.seconds, mode) for _ in range(a.repeats)]
        best = min(runs, key=lambda r: r["driver_us"])
        tx = int(round(best["tx_per_cycle"]))
        base = min(run_baseline(a.seconds, best["rx_per_cycle"], tx) for _ in range(a.repeats))
        budget = DT * 1e6
        print(f"{mode.name}: driver {best['driver_us']:7.1f} µs/cycle "
              f"({100 * best['driver_us'] / budget:4.1f} % of the {budget:.0f} µs cycle), "
              f"raw python-can baseline {base:6.1f} µs/cycle, ratio {best['driver_us'] / base:4.1f}x; "
              f"mock {min(r['mock_us'] for r in runs):7.1f} µs/cycle; "
              f"frames/cycle tx {best['tx_per_cycle']:.2f} rx {best['rx_per_cycle']:.2f}; "
              f"bus load {100 * best['load']:.1f} %")
    print(f"analytic bus load, CST schedule (worst-case stuffing): {100 * analytic_load():.1f} %")


if __name__ == "__main__":
    main()
