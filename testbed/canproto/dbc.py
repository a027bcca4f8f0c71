"""The testbed's DBC (testbed.dbc beside this module): the custom CAN nodes' frames.

The valve board, the IMU, the grippers and the hardware e-stop node, as the
master's codec (`testbed.drivers.canio`) and the mock's devices
(`testbed.mocksim.can_devices`) both read them, so the two cannot disagree.
"""

from __future__ import annotations

from importlib import resources

import cantools

from testbed.config import TestbedConfig

DBC_FILE = "testbed.dbc"


def load_dbc(cfg: TestbedConfig) -> cantools.database.can.Database:
    """The testbed DBC, with the IMU frame on `cfg.imu.can_id`."""
    text = resources.files("testbed.canproto").joinpath(DBC_FILE).read_text(encoding="utf-8")
    db = cantools.database.load_string(text, database_format="dbc")
    db.get_message_by_name("IMU_RATE").frame_id = cfg.imu.can_id
    db.refresh()
    return db
