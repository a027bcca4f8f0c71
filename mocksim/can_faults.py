"""Faults the mock injects on the CAN wire, deterministic from a seed.

Device faults act on the mock nodes (a drive fault is an EMCY plus the
statusword in FAULT; a silent drive sends nothing; a silent IMU; a valve
board that ignores its commands; the hardware e-stop pressed). Wire faults
act on the frames the mock sends: dropped, corrupted (truncated, a wrong
DLC, an unknown id, out-of-range values), and bus-off (an error frame with
the SocketCAN bus-off class, then nothing on the wire for a while), and a
babbling node: malformed frames filling every bit the other nodes leave on the
bus (unknown ids; a real node's id with a wrong length, as a remote frame, or
with values beyond the DBC's ranges), so the master must refuse them all at
the bus's full rate without losing a good one.

`MockCanNetwork` owns one `CanFaults` (`net.faults`) and passes every frame
it sends through `filter_tx`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING

import can
import numpy as np

from testbed.canproto.frames import frame_bits

if TYPE_CHECKING:
    from testbed.mocksim.can_devices import MockCanNetwork

# linux/can/error.h: error class of a bus-off error frame.
CAN_ERR_BUSOFF = 0x0000_0040
CORRUPTIONS = ("truncate", "extend", "id", "range")
UNKNOWN_ID = 0x7E5  # not used by any node of the testbed
# Ids no node of the testbed uses (0x7E4, LSS slave -> master, is left out: canopen listens there).
BABBLE_UNKNOWN_IDS = tuple(range(0x7E5, 0x7F0))
BABBLE_KINDS = ("unknown_id", "wrong_length", "remote", "out_of_range")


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
        self._babble: tuple[float, float] | None = None  # (load, until)
        self._to_master: list = []  # the DBC frames the master receives (set when a babble starts)
        self.babbled: Counter[str] = Counter()  # frames sent, by BABBLE_KINDS

    def tick(self, t: float) -> None:
        self.t = t

    # -- device faults ---------------------------------------------------------------
    def drive_fault(self, joint: str | int, code: int = 0x2310, persistent: bool = False) -> None:
        """The drive faults: EMCY with `code`, statusword FAULT, torque off; `persistent`: the
        cause stays, a fault reset does not clear it."""
        self.net.drive(joint).fault(code, persistent=persistent)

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

    def imu_self_test_failed(self, failed: bool = True) -> None:
        """The IMU keeps sending, flagging its samples (STATUS bit 0) with a frozen rate."""
        self.net.imu.self_test_failed = failed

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

    def babble(self, load: float = 1.0, duration: float | None = None) -> None:
        """A babbling node from now on (for `duration` s, None: until `babble_off`): malformed
        frames, so many that the bus carries `load` of its bitrate (1.0: every free bit)."""
        if not 0.0 < load <= 1.0:
            raise ValueError(f"babble load {load!r}: expected a fraction of the bitrate in (0, 1]")
        self._babble = (load, np.inf if duration is None else self.t + duration)
        self._to_master = [m for m in self.net.db.messages if "MASTER" in m.receivers]

    def babble_off(self) -> None:
        self._babble = None

    def babble_frames(self, t: float, dt: float, bits_used: int) -> list[can.Message]:
        """The babbler's frames for the step of `dt` s ending at t, in which the other nodes put
        `bits_used` bits on the wire: as many as fit in what they left (worst-case stuffing)."""
        if self._babble is None:
            return []
        load, until = self._babble
        if t >= until:
            self._babble = None
            return []
        budget = load * self.net.cfg.can.bitrate * dt - bits_used
        out: list[can.Message] = []
        while True:
            kind, msg = self._babble_frame(t)
            budget -= frame_bits(msg.dlc)
            if budget < 0:
                return out
            self.babbled[kind] += 1
            out.append(msg)

    def _babble_frame(self, t: float) -> tuple[str, can.Message]:
        """One malformed frame, none of which a correct master may take as data."""
        rng, net = self.rng, self.net
        kind = BABBLE_KINDS[int(rng.integers(len(BABBLE_KINDS)))]
        dbc = self._to_master
        kw = dict(timestamp=t, is_extended_id=False)
        if kind == "unknown_id":
            n = int(rng.integers(9))
            return kind, can.Message(arbitration_id=int(rng.choice(BABBLE_UNKNOWN_IDS)),
                                     data=rng.bytes(n), **kw)
        if kind == "out_of_range":  # IMU_RATE with RATE_Z (int32, 1e-7 rad/s) beyond its +-10 rad/s
            raw = int(rng.integers(100_000_001, 2**31)) * (1 if rng.random() < 0.5 else -1)
            data = raw.to_bytes(4, "little", signed=True) + rng.bytes(4)
            return kind, can.Message(arbitration_id=net.cfg.imu.can_id, data=data, **kw)
        if rng.random() < 0.5:  # a DBC frame of the master's: any length but its own
            m = dbc[int(rng.integers(len(dbc)))]
            can_id, n = m.frame_id, int(rng.choice([k for k in range(9) if k != m.length]))
        else:  # a drive's heartbeat, EMCY or TPDO: shorter than any of them (1, 8, 7/8 bytes)
            node = net.drives[int(rng.integers(len(net.drives)))].node_id
            base = int(rng.choice([0x700, 0x080, 0x180, 0x280]))
            can_id, n = base + node, 0 if base == 0x700 else int(rng.integers(7))
        if kind == "remote":
            return kind, can.Message(arbitration_id=can_id, is_remote_frame=True, dlc=n, **kw)
        return kind, can.Message(arbitration_id=can_id, data=rng.bytes(n), **kw)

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

