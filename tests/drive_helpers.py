"""Shared by the drive tests: the vendor-style drive configuration, and the test rig as the
loop's io (`drivers.bringup.CycleIO`)."""

from __future__ import annotations

import copy
from pathlib import Path

import tomli_w

from testbed.config import TestbedConfig, parse_config

VENDOR_EDS = Path(__file__).parent / "data" / "vendor_drive.eds"


def vendor_doc(default_doc: dict, **per_drive: dict) -> dict:
    """The default config with every drive a vendor drive described by VENDOR_EDS: rated torque
    from its 0x6076, velocity in rpm, incremental (manual zero); `per_drive[joint]` merged in."""
    doc = copy.deepcopy(default_doc)
    for d in doc["drives"]:
        d.pop("rated_torque", None)
        d.update(eds=str(VENDOR_EDS), mock_profile="vendor", velocity_unit="rpm", homing={"mode": "manual"})
        d.update(per_drive.get(d["joint"], {}))
    return doc


def vendor_config(default_doc: dict, **per_drive: dict) -> TestbedConfig:
    return parse_config(vendor_doc(default_doc, **per_drive), "<vendor>")


def write_config(doc: dict, path: Path) -> Path:
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path


class RigIO:
    """A test_cia402.Rig as the loop's io: poll once per tick, command, then mock and plant step."""

    def __init__(self, rig):
        self.rig, self.nodes = rig, rig.nodes
        self._m = None

    def now(self) -> float:
        return self.rig.t

    def measurements(self, t: float):
        if self._m is None or self._m[0] != t:
            self.rig.clock.t = t
            self._m = (t, self.rig.nodes.poll(t))
        return self._m[1]

    def send_joint(self, cmd) -> None:
        self.rig.nodes.send_joint(cmd)

    def advance(self, t_next: float) -> None:
        from test_cia402 import DT

        self.rig.clock.t = self.rig.t
        self.rig.mock.step(self.rig.t)
        self.rig.plant.advance(DT)
        self.rig.k += 1
