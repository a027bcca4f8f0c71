"""kill -9 of the master mid-run: what each drive does on its own, read from the CAN log.

The master runs in a child process (tests/drive_master_child.py: home, start up, enable,
constant torques at 250 Hz); the four vendor-profile mock drives run in this process in
real time; both, and a bus sniffer that writes the CAN log, are clients of a loopback
socketcand hub (mocksim.can_hub, a third process) through python-can's own socketcand
interface. Each drive
has another 0x6007: quick stop (the default), disable voltage, fault, and one left unset
(skip), which keeps its last torque: why the write matters.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import canopen
import pytest
from drive_helpers import VENDOR_EDS, vendor_doc, write_config
from paths import TESTS
from test_cia402 import FakePlant
from zenoh_nodes import eventually

from testbed.canproto import od
from testbed.canproto.od import State402
from testbed.config import load_config
from testbed.mocksim.can_devices import MockCanNetwork
from testbed.mocksim.cia402_device import effective_joint_inertia

CHILD = TESTS / "drive_master_child.py"
CHANNEL = "vcan0"
TORQUES = (0.06, -0.012, 0.06, 0.012)  # N m (10, -2, 10, 2 per-mille of 6 N m), theta1 ... theta2p
ACTIONS = {"theta1": "quick_stop", "theta2": "disable", "theta1p": "fault", "theta2p": "unset"}


class RealtimeMock:
    """The mock's CAN devices and a plant, stepped at the joint-loop rate; their clock is the
    wall clock (a late step sees its frames late, as a busy drive's CPU would)."""

    def __init__(self, cfg, plant, dt: float):
        self.mock = MockCanNetwork(cfg, None, plant, seed=0)
        self.plant, self.dt = plant, dt
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mock-drives", daemon=True)
        for d in self.mock.drives:
            d.power_on()
        self._thread.start()

    def _run(self) -> None:
        t0, k, t_last = time.monotonic(), 0, 0.0
        while not self._stop.is_set():
            while (delay := t0 + k * self.dt - time.monotonic()) > 0:
                with self.lock:
                    self.mock.service()  # SDO answered between steps, as a drive does
                time.sleep(min(delay, 0.0005))
            t = time.monotonic() - t0
            with self.lock:
                self.mock.step(t)
                self.plant.advance(t - t_last if k else self.dt)
            t_last, k = t, k + 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.mock.close()


@contextmanager
def hub_process() -> Iterator[dict]:
    """The hub in its own process; yields the `[can] options` of its clients."""
    proc = subprocess.Popen([sys.executable, "-m", "testbed.mocksim.can_hub"], stdout=subprocess.PIPE, text=True)
    try:
        port = int(eventually(lambda: proc.stdout.readline().strip() or None, timeout=30.0))
        yield {"host": "127.0.0.1", "port": port, "tcp_tune": True}
    finally:
        proc.kill()
        proc.wait(timeout=5.0)


def _drive_config(tmp_path: Path, default_doc: dict, options: dict) -> Path:
    doc = vendor_doc(default_doc, theta2={"sdo": [[od.ABORT_CONNECTION_OPTION, 0, 2]]},
                     theta1p={"sdo": [[od.ABORT_CONNECTION_OPTION, 0, 1]]},
                     theta2p={"skip": [od.ABORT_CONNECTION_OPTION]})
    doc["can"] = {"interface": "socketcand", "channel": CHANNEL, "bitrate": 1_000_000, "options": options}
    return write_config(doc, tmp_path / "lab.toml")


@pytest.mark.slow  # real time across three processes: 5-10 s, and a loaded machine's timing
@pytest.mark.timeout(120)
def test_kill_9_of_the_master_each_drive_does_its_0x6007(tmp_path, default_doc, caplog):
    caplog.set_level(logging.ERROR, logger="can.interfaces.socketcand")
    assert VENDOR_EDS.is_file()
    with hub_process() as options:
        path = _drive_config(tmp_path, default_doc, options)
        cfg = load_config(path)
        log_path = tmp_path / "master_loss.log"
        frames: list[can.Message] = []
        sniffer = can.Bus(interface="socketcand", channel=CHANNEL, **options)
        notifier = can.Notifier(sniffer, [can.Logger(str(log_path)), frames.append], timeout=0.05)
        # theta2p's link ten times heavier: under its kept torque it stays well below the drive's
        # own max speed (0x6080) for the whole test, which would cut that torque
        plant = FakePlant(effective_joint_inertia(cfg) * [1, 1, 1, 10])
        rt = RealtimeMock(cfg, plant, 1.0 / cfg.rates.joint_loop)
        child = subprocess.Popen([sys.executable, str(CHILD), str(path), *map(str, TORQUES)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=os.environ | {"PYTHONUNBUFFERED": "1"})
        network = None
        try:
            line = eventually(lambda: child.stdout.readline().strip() or None, timeout=60.0)
            assert line == "running", child.stderr.read()
            # a while of the mission: 100 SYNCs of the master after it is enabled
            n0 = sum(1 for f in frames if f.arbitration_id == od.SYNC_ID)
            eventually(lambda: sum(1 for f in frames if f.arbitration_id == od.SYNC_ID) >= n0 + 100 or None,
                       timeout=20.0)
            with rt.lock:
                qd_kill = plant.qd.copy()
            t_kill = time.time()
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=5.0)

            def emcys():
                return {f.arbitration_id - od.EMCY_BASE: f for f in frames
                        if od.EMCY_BASE < f.arbitration_id <= od.EMCY_BASE + 4 and f.timestamp > t_kill - 1.0
                        and od.EMCY_STRUCT.unpack(bytes(f.data))[0] == 0x8130}
            got = eventually(lambda: emcys() if len(emcys()) == 4 else None, timeout=5.0)
            assert got is not None, "not every drive sent EMCY 0x8130 within 5 s of the kill"
            # the drives go on for 0.5 s more of their own time
            t_emcy = max(f.timestamp for f in got.values())
            eventually(lambda: time.time() > t_emcy + 0.5 or None, timeout=5.0)
            with rt.lock:
                tau, qd_end = plant.tau.copy(), plant.qd.copy()
            # a service tool reads each drive over SDO (in the CAN log too)
            network = canopen.Network()
            network.connect(interface="socketcand", channel=CHANNEL, **options)
            states = {}
            for d in cfg.drives:
                node = network.add_node(d.node_id, od.load_dictionary(d.eds, d.node_id))
                states[d.joint] = (od.state_from_statusword(node.sdo[od.STATUSWORD].raw),
                                   node.sdo[od.TORQUE_ACTUAL].raw, node.sdo[od.ERROR_CODE].raw)
        finally:
            if child.poll() is None:
                child.kill()
            if network is not None:
                network.disconnect()
            rt.close()
            notifier.stop()
            sniffer.shutdown()
    # -- the CAN log ----------------------------------------------------------------------------
    master_ids = {od.NMT_ID, od.SYNC_ID, od.HEARTBEAT_BASE + od.MASTER_NODE_ID} | \
        {base + d.node_id for d in cfg.drives for base in od.RPDO_BASE}
    before = [f for f in frames if f.timestamp < t_kill + 0.05]
    t_last_master = max(f.timestamp for f in before if f.arbitration_id in master_ids)
    t_last_hb = max(f.timestamp for f in before if f.arbitration_id == od.HEARTBEAT_BASE + od.MASTER_NODE_ID)
    assert t_last_master <= t_kill + 0.01  # nothing from the master after the kill
    consumer, period = cfg.drive_timing.heartbeat_consumer, cfg.drive_timing.heartbeat_period
    latency = {d.joint: got[d.node_id].timestamp - t_last_hb for d in cfg.drives}
    for joint, dt in latency.items():
        assert consumer - 0.01 <= dt <= consumer + period, (joint, dt, latency)
    text = log_path.read_text()
    assert all(f"{od.EMCY_BASE + n:03X}#3081" in text for n in range(1, 5))  # EMCY 0x8130 per drive
    # -- what each drive did (SDO reads after the fact, and the torques the plant received) --------
    S = State402
    assert states["theta1"][0] is S.QUICK_STOP_ACTIVE  # 0x6007 = 3, 0x605A = 6: holding
    assert states["theta2"][0] is S.SWITCH_ON_DISABLED and states["theta2"][1] == 0 and tau[1] == 0.0
    assert states["theta1p"][0] is S.FAULT and states["theta1p"][2] == 0x8130 and tau[2] == 0.0
    # 0x6007 never written (0: no action): still enabled, still applying the last torque.
    rated = rt.mock.drives[3].scale.rated_torque
    assert states["theta2p"][0] is S.OPERATION_ENABLED
    assert states["theta2p"][1] == round(1000 * TORQUES[3] / rated)
    assert tau[3] == pytest.approx(TORQUES[3], abs=rated / 1000)
    # ... and its joint kept accelerating (J qd' = tau) for the >= 0.75 s from the kill to the end
    assert qd_end[3] - qd_kill[3] > 0.5 * TORQUES[3] / plant.J[3] * (consumer + 0.5)
    assert abs(qd_end[0]) < 0.01  # the quick-stopped joint holds still
    print("kill -9: EMCY 0x8130 after the master's last heartbeat:",
          ", ".join(f"{j} ({ACTIONS[j]}) {dt * 1e3:.0f} ms" for j, dt in latency.items()))
