"""The master in its own process, for the master-loss test (test_drive_master_loss.py).

What a lab's first mission does on the drives, on the config's bus (there: python-can's
socketcand interface to a loopback hub, the mock drives in the test's process): home the
incremental axes on their current position, start up, enable, then command constant joint
torques at the joint-loop rate until killed. Prints `running` once the drives are enabled.

    python tests/drive_master_child.py CONFIG.toml TAU1 TAU2 TAU1P TAU2P
"""

from __future__ import annotations

import logging
import sys

import canopen
import numpy as np

from testbed.cli.drive_bench import open_bench
from testbed.config import load_config
from testbed.drivers import bringup
from testbed.messages import JointCommand, JointMode


def main() -> None:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # "incomplete message": TCP
    # The hub over loopback TCP, with the mock drives in a busy test process, answers slower
    # than a CAN bus does (canopen's default is 0.3 s).
    canopen.sdo.SdoClient.RESPONSE_TIMEOUT = 3.0
    cfg = load_config(sys.argv[1])
    tau = np.array([float(x) for x in sys.argv[2:6]])
    bench = open_bench(cfg, mock=False)
    nodes, io = bench.nodes, bench.io
    joints = [d.joint for d in cfg.drives]
    nodes.start(io.now(), require_homed=False, homing_offsets={j: 0.0 for j in joints})
    if not bringup.wait_enabled(io, timeout=3.0):
        sys.exit("drives did not enable")
    bringup.home(io, joints)
    nodes.start(io.now())
    if not bringup.wait_enabled(io, timeout=3.0):
        sys.exit("drives did not enable after homing")
    print("running", flush=True)
    while True:
        bringup.cycle(io, lambda t, m: JointCommand(t, JointMode.TORQUE, tau))


if __name__ == "__main__":
    main()
