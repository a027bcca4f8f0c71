"""Every frame of the testbed's bus by name: the DBC's messages and CANopen's services.

`FrameNamer(cfg).name(msg)` gives a `FrameName`: what the frame is (its DBC
message, or NMT, SYNC, EMCY, heartbeat, a PDO of a drive with its mapped
objects, an SDO request or response with the object it addresses, an error
frame) and what it carries, decoded. The DBC (testbed/canproto/testbed.dbc) wins where
an id is both (the IMU's 0x180 is no drive's TPDO: node 0 does not exist).
The drives' PDO contents follow `cia402.PDO_LAYOUT` and their object names
`od.drive_object_dictionary`, the definitions the driver and the mock share.
`testbed bus monitor` prints them; a frame the namer cannot place is kind
"unknown".
"""

from __future__ import annotations

from dataclasses import dataclass

import can

from testbed.canproto import od
from testbed.canproto.dbc import load_dbc
from testbed.config import TestbedConfig
from testbed.drivers.cia402 import PDO_LAYOUT

NMT_COMMANDS = {0x01: "start", 0x02: "stop", 0x80: "enter pre-operational", 0x81: "reset node",
                0x82: "reset communication"}
NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
SDO_REQUESTS = {1: "download", 2: "upload", 0: "download segment", 3: "upload segment", 4: "abort"}
SDO_RESPONSES = {2: "upload response", 3: "download response", 0: "upload segment", 1: "download segment",
                 4: "abort"}


@dataclass(frozen=True)
class FrameName:
    kind: str  # dbc, nmt, sync, emcy, heartbeat, tpdo, rpdo, sdo, error, unknown
    name: str
    detail: str = ""


class FrameNamer:
    """Names and decodes the frames of one testbed's bus (see the module docstring)."""

    def __init__(self, cfg: TestbedConfig):
        self.db = load_dbc(cfg)
        self.joints = {d.node_id: d.joint for d in cfg.drives}
        self.od = od.drive_object_dictionary(next(iter(self.joints), 1))
        self.pdos: dict[int, tuple[str, int, int, object, list]] = {}
        for node in self.joints:
            for kind, bases in (("tpdo", od.TPDO_BASE), ("rpdo", od.RPDO_BASE)):
                for n, entries in PDO_LAYOUT[kind].items():
                    self.pdos[bases[n - 1] + node] = (kind, n, node, od.pdo_struct(self.od, entries), entries)

    def _object(self, index: int, sub: int) -> str:
        try:
            obj = self.od[index]
        except KeyError:
            return f"0x{index:04X}:{sub:02X}"
        name = obj.name
        if not hasattr(obj, "data_type"):  # a record or array: name its member
            try:
                name += f".{obj[sub].name}"
            except KeyError:
                name += f"[{sub}]"
        return f"0x{index:04X}:{sub:02X} {name}"

    def _node(self, node: int) -> str:
        return f"node {node}" + (f" ({self.joints[node]})" if node in self.joints else
                                 " (master)" if node == od.MASTER_NODE_ID else "")

    def name(self, msg: can.Message) -> FrameName:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if msg.is_error_frame:
            return FrameName("error", "error frame", f"class 0x{cid:08X} data {data.hex()}")
        if msg.is_extended_id:
            return FrameName("unknown", f"extended id 0x{cid:08X}", data.hex())
        try:
            m = self.db.get_message_by_frame_id(cid)
        except KeyError:
            m = None
        if m is not None:
            try:
                values = m.decode(data, decode_choices=False)
                detail = " ".join(f"{k}={v:g}" for k, v in values.items())
            except Exception as e:  # noqa: BLE001 - a bad payload is named and shown, not raised
                detail = f"undecodable: {e}"
            return FrameName("dbc", m.name, detail)
        return self._canopen(cid, data, msg)

    def _canopen(self, cid: int, data: bytes, msg: can.Message) -> FrameName:
        if cid == od.NMT_ID:
            cmd, node = (data + b"\0\0")[:2]
            return FrameName("nmt", "NMT", f"{NMT_COMMANDS.get(cmd, f'command 0x{cmd:02X}')} "
                                           f"{'all nodes' if node == 0 else self._node(node)}")
        if cid == od.SYNC_ID:
            return FrameName("sync", "SYNC", f"counter {data[0]}" if data else "")
        if od.EMCY_BASE < cid <= od.EMCY_BASE + 0x7F:
            code = int.from_bytes(data[:2], "little") if len(data) >= 2 else 0
            return FrameName("emcy", f"EMCY {self._node(cid - od.EMCY_BASE)}",
                             f"0x{code:04X} {od.emcy_text(code)}" if code else "error reset")
        if od.HEARTBEAT_BASE < cid <= od.HEARTBEAT_BASE + 0x7F:
            state = data[0] & 0x7F if data else None
            return FrameName("heartbeat", f"heartbeat {self._node(cid - od.HEARTBEAT_BASE)}",
                             NMT_STATES.get(state, f"state {state}"))
        if cid in self.pdos:
            kind, n, node, layout, entries = self.pdos[cid]
            name = f"{kind.upper()}{n} {self._node(node)}"
            if msg.is_remote_frame or len(data) != layout.size:
                return FrameName(kind, name, f"{len(data)} bytes, mapped {layout.size}")
            values = layout.unpack(data)
            return FrameName(kind, name, " ".join(f"{self._object(i, s).split(' ', 1)[1]}={v}"
                                                  for (i, s, _), v in zip(entries, values, strict=True)))
        for base, what, specs in ((od.SDO_RX_BASE, "SDO request", SDO_REQUESTS),
                                  (od.SDO_TX_BASE, "SDO response", SDO_RESPONSES)):
            if base < cid <= base + 0x7F and data:
                cs = data[0] >> 5
                obj = self._object(int.from_bytes(data[1:3], "little"), data[3]) if len(data) >= 4 else ""
                return FrameName("sdo", f"{what} {self._node(cid - base)}", f"{specs.get(cs, f'cs {cs}')} {obj}")
        return FrameName("unknown", f"0x{cid:03X}", data.hex())
