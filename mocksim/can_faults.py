"""Faults the mock injects on the CAN wire, deterministic from a seed.

Device faults act on the mock nodes (a drive fault is an EMCY plus the
statusword in FAULT; a silent drive sends nothing; a silent IMU; a valve
board that ignores its commands; the hardware e-stop pressed). Wire faults
act on the frames the mock sends: dropped, corrupted (truncated, a wrong
DLC, an unknown id, out-of-range values), and bus-off (an error frame with
the SocketCAN bus-off class, then nothing on the wire for a while).

`MockCanNetwork` owns one `CanFaults` (`net.faults`) and passes every frame
it sends through `filter_tx`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import can
import numpy as np

if TYPE_CHECKING:
    from testbed.mocksim.can_devices import MockCanNetwork

# linux/can/error.h: error class of a bus-off error frame.
CAN_ERR_BUSOFF = 0x0000_0040
CORRUPTIONS = ("truncate", "extend", "id", "range")
UNKNOWN_ID = 0x7E5  # not used by any node of the testbed


@dataclass
class _Plan:
    ids: frozenset[int] | None  # None: every id
    remaining: int
    probability: float
    how: str | None = None  # corruption kind; None: drop


class CanFaults:
    def __init__(self, net: MockCanNetwork, rng: np.random.Generator):
        self.net = net
        self.rng = rng
        self.t = 0.0
        self._silent: set[int] = set()
        self._plans: list[_Plan] = []
        self._bus_off_until = -np.inf
        self.dropped = 0
        self.corrupted = 0

    def tick(self, t: float) -> None:
        self.t = t

    # -- device faults ---------------------------------------------------------------
    def drive_fault(self, joint: str | int, code: int = 0x2310) -> None:
        """The drive faults: EMCY with `code`, statusword FAULT, torque off."""
        self.net.drive(joint).fault(code)

    def drive_silent(self, joint: str | int, silent: bool = True) -> None:
        """The drive stops sending (no heartbeat, TPDO, EMCY, SDO answer); it still listens."""
        node = self.net.drive(joint).node_id
        ids = {0x080 + node, 0x180 + node, 0x280 + node, 0x380 + node, 0x480 + node,
               0x580 + node, 0x700 + node}
        if silent:
            self._silent |= ids
        else:
            self._silent -= ids

    def imu_silent(self, silent: bool = True) -> None:
        self.net.imu.silent = silent

    def valve_ignore(self, ignore: bool = True) -> None:
        self.net.valves.ignoring = ignore

    def estop(self, pressed: bool = True) -> None:
        self.net.estop.set(pressed)

    # -- wire faults ------------------------------------------------------------------
    def drop(self, ids: list[int] | None = None, count: int = 1, probability: float = 1.0) -> None:
        """Drop the next `count` frames with one of `ids` (each with `probability`)."""
        self._plans.append(_Plan(None if ids is None else frozenset(ids), count, probability))

    def corrupt(self, how: str, ids: list[int] | None = None, count: int = 1,
                probability: float = 1.0) -> None:
        if how not in CORRUPTIONS:
            raise ValueError(f"corruption {how!r}: expected one of {', '.join(CORRUPTIONS)}")
        self._plans.append(_Plan(None if ids is None else frozenset(ids), count, probability, how))

    def bus_off(self, duration: float) -> None:
        """The master's controller goes bus-off now: error frame, then silence for `duration`."""
        self.net.bus.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                                      data=bytes(8), timestamp=self.t, is_extended_id=False))
        self._bus_off_until = self.t + duration

    def rx_blocked(self) -> bool:
        return self.t < self._bus_off_until

    def filter_tx(self, msg: can.Message) -> can.Message | None:
        if msg.arbitration_id in self._silent or self.t < self._bus_off_until:
            return None
        for plan in self._plans:
            if plan.remaining <= 0 or (plan.ids is not None and msg.arbitration_id not in plan.ids):
                continue
            if plan.probability < 1.0 and self.rng.random() >= plan.probability:
                continue
            plan.remaining -= 1
            self._plans = [p for p in self._plans if p.remaining > 0]
            if plan.how is None:
                self.dropped += 1
                return None
            self.corrupted += 1
            return _corrupt(msg, plan.how)
        return msg


def _corrupt(msg: can.Message, how: str) -> can.Message:
    data = bytearray(msg.data)
    kw = dict(timestamp=msg.timestamp, is_extended_id=False)
    if how == "truncate":
        return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data[:-1]), **kw)
    if how == "extend":
        return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data) + b"\0",
                           **kw) if len(data) < 8 else \
            can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), dlc=len(data) - 1,
                        **kw)
    if how == "id":
        return can.Message(arbitration_id=UNKNOWN_ID, data=bytes(data), **kw)
    # "range": raw fields near the top of their width, beyond the DBC ranges
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes([0x7F] * len(data)), **kw)

