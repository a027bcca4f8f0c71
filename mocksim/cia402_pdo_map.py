"""The mock drive's PDO service (CiA 301): the mapping the master writes, RPDOs in, TPDOs out.

`MockPdoMapping` is the part of `cia402_device.MockDrive` that honours the PDO mapping as
the master wrote it (0x1400-0x1A03): mapping entries are checked when written (SDO abort
0x06040041 / 0x06040042; the PDO must be invalid first), the layouts are rebuilt lazily
after any write (`_dirty`) with the communication parameters that go with them (heartbeat
consumer 0x1016, cycle 0x1006, max torque 0x6072, interpolation period 0x60C2, event
timers), RPDOs of the wrong length give EMCY 0x8210, and a TPDO carries the drive's live
values (`LIVE_OBJECTS`), read through one precompiled getter per PDO.

It works on the drive's attributes (`dic`, `network`, `scale`, the live values): a mixin of
`MockDrive`, not a device of its own.
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass

from canopen.sdo import SdoAbortedError

from testbed.canproto import od

#: The objects a PDO or an SDO read carries live, by the drive's attribute holding each.
LIVE_OBJECTS = {
    od.STATUSWORD: "statusword", od.POSITION_ACTUAL: "position", od.VELOCITY_ACTUAL: "velocity",
    od.TORQUE_ACTUAL: "torque_actual", od.MODES_DISPLAY: "mode", od.ERROR_CODE: "error_code",
    od.ERROR_REGISTER: "error_register", od.MODES_OF_OPERATION: "mode",
    od.CONTROLWORD: "controlword", od.TARGET_TORQUE: "target_torque",
    od.TARGET_POSITION: "target_position", od.TORQUE_OFFSET: "torque_offset",
}


@dataclass
class Pdo:
    """One PDO as mapped: COB-ID, transmission type, entries (index, sub, bits), its codec."""

    cob_id: int
    trans_type: int
    entries: list[tuple[int, int, int]]
    codec: struct.Struct
    indices: tuple[int, ...] = ()  # the mapped objects' indices, in order
    live: Callable[[object], tuple] | None = None  # a TPDO's mapped values, read off the drive

    def __post_init__(self) -> None:
        self.indices = tuple(e[0] for e in self.entries)
        if all(i in LIVE_OBJECTS for i in self.indices):
            get = operator.attrgetter(*(LIVE_OBJECTS[i] for i in self.indices))
            self.live = get if len(self.indices) > 1 else (lambda drive: (get(drive),))


class MockPdoMapping:
    """PDO mapping, RPDO reception and TPDO transmission of a mock drive (module docstring)."""

    def _check_mapping_write(self, index: int, sub: int, value: int) -> None:
        com = index - 0x200  # 0x1600 -> 0x1400, 0x1A00 -> 0x1800
        if not self._raw(com, 1) & od.PDO_NOT_VALID:
            raise SdoAbortedError(od.ABORT_STATE)  # CiA 301: invalidate the PDO first
        if sub == 0:
            entries = [self._entry(index, k) for k in range(1, value + 1)]
            try:
                od.pdo_struct(self.dic, entries)
            except ValueError:
                raise SdoAbortedError(od.ABORT_PDO_TOO_LONG) from None
        elif value:
            try:
                od.pdo_struct(self.dic, [(value >> 16, (value >> 8) & 0xFF, value & 0xFF)])
            except ValueError:
                raise SdoAbortedError(od.ABORT_CANNOT_MAP) from None

    def _entry(self, index: int, k: int) -> tuple[int, int, int]:
        v = self._raw(index, k)
        return v >> 16, (v >> 8) & 0xFF, v & 0xFF

    def _layouts(self) -> None:
        """Rebuild the PDO codecs from the mapping the master wrote."""
        self._dirty = False
        for com_base, map_base, store in ((od.RPDO_COM, od.RPDO_MAP, self._rpdos),
                                          (od.TPDO_COM, od.TPDO_MAP, self._tpdos)):
            store.clear()
            for n in range(od.N_PDO):
                cob = self._raw(com_base + n, 1)
                count = self._raw(map_base + n, 0)
                if cob & od.PDO_NOT_VALID or count == 0:
                    continue
                entries = [self._entry(map_base + n, k) for k in range(1, count + 1)]
                store[n + 1] = Pdo(cob & 0x7FF, self._raw(com_base + n, 2), entries,
                                    od.pdo_struct(self.dic, entries))
        consumer = self._raw(od.CONSUMER_HEARTBEAT, 1)
        self._consumer_ok = (consumer >> 16) & 0x7F == od.MASTER_NODE_ID
        self._consumer_limit = (consumer & 0xFFFF) / 1000.0
        self._cycle = self._raw(od.COMM_CYCLE_PERIOD) * 1e-6
        self._torque_limit = min(self.scale.max_torque, abs(self.scale.torque(self._raw(od.MAX_TORQUE))))
        ip = self._raw(od.INTERPOLATION_PERIOD, 1) * 10.0 ** self._raw(od.INTERPOLATION_PERIOD, 2)
        self._interp_period = ip if ip > 0 else 0.0
        self._event_timer = {n: self._raw(od.TPDO_COM + n - 1, 5) / 1000.0 for n in self._tpdos}
        self._sync_tpdos = [p for p in self._tpdos.values() if p.trans_type <= 240]
        self._timed_tpdos = [(n, p) for n, p in self._tpdos.items() if p.trans_type >= 254]
        self._rpdo_by_cob = {}
        for p in self._rpdos.values():
            self._rpdo_by_cob[p.cob_id] = (*self._rpdo_by_cob.get(p.cob_id, ()), p)
        for p in self._rpdos.values():
            if p.cob_id not in self._rpdo_subscribed:
                self.network.subscribe(p.cob_id, self._on_rpdo)
                self._rpdo_subscribed.add(p.cob_id)

    @property
    def tpdos(self) -> dict[int, Pdo]:
        """The TPDOs as mapped now (number 1-4 -> COB-ID, transmission type, entries)."""
        if self._dirty:
            self._layouts()
        return self._tpdos

    @property
    def rpdos(self) -> dict[int, Pdo]:
        if self._dirty:
            self._layouts()
        return self._rpdos

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        if self._dirty:
            self._layouts()
        for p in self._rpdo_by_cob.get(can_id, ()):
            if len(data) != p.codec.size:
                self._emcy(0x8210, od.ERR_REG_COMMUNICATION)  # PDO length error
                return
            values = dict(zip(p.indices, p.codec.unpack(data), strict=True))
            self.last_rpdo_t = self.network.t  # the drive's own clock: when it received it
            if p.trans_type <= 240:
                self._latched.update(values)  # applied at the next SYNC
            else:
                self._apply(values)

    def _send_tpdo(self, p: Pdo) -> None:
        values = p.live(self) if p.live is not None else \
            tuple(self._raw(i, sub) for i, sub, _ in p.entries)  # a stored object: its value
        self.network.send_message(p.cob_id, p.codec.pack(*values))
