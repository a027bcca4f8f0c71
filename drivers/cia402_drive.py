"""The master's view of one CiA 402 drive, and the network the master speaks through.

`RemoteDrive` holds one drive's canopen `RemoteNode` (its dictionary, SDO client, NMT),
its PDO codecs (precompiled structs of the mapping `drive_setup.PDO_LAYOUT` writes), its
COB-IDs, and the latest values its TPDOs, heartbeat and EMCYs brought, with what the
master's services (`cia402_state`, `cia402_supervision`, `cia402_pdo`) keep per drive.
`PumpedNetwork` is canopen's `Network` sending through `CanBus`, able to pump a lockstep
peer after every frame (start-up SDO, `cia402_sdo`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import can
import canopen

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.canproto.units import DriveScaling, joint_rated_torque
from testbed.config import DriveConfig, TestbedConfig
from testbed.drivers.bus import CanBus
from testbed.drivers.cia402_records import DriveFault
from testbed.drivers.drive_setup import PDO_LAYOUT, DrivePlan


class PumpedNetwork(canopen.Network):
    """A canopen Network that sends through `CanBus` and can pump a lockstep peer."""

    def __init__(self, bus: CanBus):
        super().__init__(None)
        self.canbus = bus
        self.after_send: Callable[[], None] | None = None

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self.canbus.send(can.Message(arbitration_id=can_id, data=bytearray(data),
                                     is_extended_id=can_id > 0x7FF, is_remote_frame=remote))
        if self.after_send is not None:
            self.after_send()


class RemoteDrive:
    """The master's view of one drive: its canopen node, PDO codecs, latest sample."""

    def __init__(self, joint: str, index: int, cfg: TestbedConfig, network: PumpedNetwork):
        d = cfg.drive_for(joint)
        self.cfg = d
        self.joint, self.index, self.node_id = joint, index, d.node_id
        dic, self.source = od.dictionary_for(d)
        self.node = canopen.RemoteNode(d.node_id, dic)
        network.add_node(self.node)
        self.dic = dic
        self.scale = provisional_scaling(d, dic)
        try:
            self.rpdo = {n: od.pdo_struct(dic, e) for n, e in PDO_LAYOUT["rpdo"].items()}
            self.tpdo = {n: od.pdo_struct(dic, e) for n, e in PDO_LAYOUT["tpdo"].items()}
        except ValueError as e:
            raise od.DictionaryError(f"drive {joint} (node {d.node_id}): {self.source}: {e}") from None
        self.rpdo_id = {n: od.RPDO_BASE[n - 1] + d.node_id for n in self.rpdo}
        self.tpdo_id = {n: od.TPDO_BASE[n - 1] + d.node_id for n in self.tpdo}
        # latest values (drive units) and when they were sampled
        self.statusword: int | None = None
        self.state: State402 | None = None
        self.position = 0
        self.velocity = 0
        self.torque = 0
        self.mode_display = 0
        self.error_code = 0
        self.t_tpdo = {n: -math.inf for n in self.tpdo}
        self.missed = 0
        self.hb_t = -math.inf
        self.hb_state: int | None = None
        self.hb_lost = False
        self.fault: DriveFault | None = None
        self.reset_phase = 0  # fault reset: 1 = send 0x0000, 2 = send the 0x0080 edge
        self.reset_watch: tuple[float, DriveFault | None] | None = None  # operator's: (t, fault)
        self.started = False
        self.was_enabled = False  # reached OPERATION ENABLED since start()
        self.startup_reset = False  # its one start-up fault reset is used
        self.startup_fault: str | None = None  # found in FAULT at start-up (0x603F), with --reset-faults
        self.homed: bool | None = None  # incremental axes: homing attained (None: absolute)
        self.homing = 0  # 1 requested, 2 bit 4 low, 3 bit 4 high (running)
        self.mode_cmd: Mode | None = None  # the mode the last RPDO1 carried
        self.mode_mismatch = 0  # enabled cycles whose 0x6061 was not that mode
        self.plan: DrivePlan | None = None

    @property
    def t_sample(self) -> float:
        """When the oldest of its TPDOs' latest values was sampled (a complete sample)."""
        return min(self.t_tpdo.values())


def provisional_scaling(d: DriveConfig, dic) -> DriveScaling:
    """A drive's units until start-up reads its 0x6076: the config's rated torque, else the
    description's default 0x6076, else (not known at all) the max torque as a stand-in."""
    rated = d.rated_torque
    if rated is None and od.RATED_TORQUE in dic and dic[od.RATED_TORQUE].default:
        rated = joint_rated_torque(int(dic[od.RATED_TORQUE].default), d)
    return DriveScaling.from_config(d, rated if rated is not None else d.max_torque)
