"""A python-can bus that replays a recorded CAN stream into the real drivers.

The recording is the bus traffic in the order the master saw it: every frame with its
time `t` on the run's clock and its direction (`is_rx`: received by the master, or sent
by it). `ReplayBus` stands in for the master's python-can bus (`CanBus(ReplayBus(...))`):
in lockstep with the replay's virtual clock it hands the recorded received frames back to
`recv`, and checks every frame the replayed master `send`s against the recorded ones.

Delivery rule (why it works in lockstep, docs/architecture.md §5): a recorded RX frame comes out of
`recv` once (a) its `t` <= clock() and (b) every recorded TX frame before it in the stream
is matched by a send or is in the past (t < clock(): the replay did not send it, it is
counted missing). In the loop the master drains its RX frames, then sends the tick's
frames, so (b) makes the TX frames of a tick a barrier: the frames received in the next
tick come out at the next tick, whichever of the two conventions stamped them (the
sender's time stamp, one tick earlier on the mock, or the master's receive time). At
start-up, where the SDO client sends a request and reads its answer many times at one
instant, (b) replays the exchange request by request: an answer comes out only once its
request was sent.

Matching: a send is compared with the next unmatched recorded TX frame due at clock().
Same id and data: matched. Same id, other data: a difference ("changed"), and the
recorded frame is consumed so that one changed payload does not shift the rest. Another
id: the recorded frames due at this instant are searched a few frames ahead
(`lookahead`) for that id; found, the ones skipped are "missing"; not found, the send is
"extra". Nothing raises into the loop (the control loop never dies on data); the first
`max_differences` differences are kept as records with times and hex payloads.

Every call is O(1) amortized: two cursors over the index lists of RX and TX frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import can

MISSING, CHANGED, EXTRA = "missing", "changed", "extra"


@dataclass(frozen=True, slots=True)
class RecordedFrame:
    """One frame of the recording: `t` on the run's clock, `is_rx` True when the master
    received it, False when it sent it."""

    t: float
    arbitration_id: int
    data: bytes
    is_extended: bool = False
    is_rx: bool = True
    is_error_frame: bool = False
    # The frame's own time stamp, when it is not `t` (the time the master saw it): on the
    # virtual bus a received frame keeps its sender's stamp, which the drivers use.
    stamp: float | None = None

    @classmethod
    def from_message(cls, msg: can.Message, *, t: float | None = None,
                     is_rx: bool | None = None) -> RecordedFrame:
        """The frame of a python-can message (`t`, `is_rx` default to the message's own)."""
        return cls(msg.timestamp if t is None else t, msg.arbitration_id, bytes(msg.data),
                   msg.is_extended_id, msg.is_rx if is_rx is None else is_rx,
                   msg.is_error_frame)

    @classmethod
    def from_payload(cls, p: Mapping) -> RecordedFrame:
        """The frame of a `testbed.can_frame` payload (recording channel `can/frames`).

        Raises ValueError naming the field that is missing or wrong.
        """
        try:
            t, fid, hexdata = p["t"], p["id"], p["data"]
        except KeyError as e:
            raise ValueError(f"CAN frame payload: missing field {e.args[0]!r}") from None
        except TypeError:
            raise ValueError(f"CAN frame payload: expected a mapping, got "
                             f"{type(p).__name__}") from None
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise ValueError(f"CAN frame payload: field 't' must be a finite number, got {t!r}")
        ext = bool(p.get("is_extended", False))
        limit = 0x1FFF_FFFF if ext else 0x7FF
        if isinstance(fid, bool) or not isinstance(fid, int) or not 0 <= fid <= limit:
            raise ValueError(f"CAN frame payload at t={t}: field 'id' must be an integer in "
                             f"[0, 0x{limit:X}], got {fid!r}")
        try:
            data = bytes.fromhex(hexdata)
        except (TypeError, ValueError):
            raise ValueError(f"CAN frame payload at t={t}: field 'data' must be hex digits, "
                             f"got {hexdata!r}") from None
        if len(data) > 64:
            raise ValueError(f"CAN frame payload at t={t}: {len(data)} data bytes, at most 64")
        return cls(float(t), fid, data, ext, bool(p.get("is_rx", True)),
                   bool(p.get("is_error", False)))


@dataclass(frozen=True)
class TxDifference:
    """Where a replayed send differs from the recording.

    `kind`: "changed" (same id, other data), "missing" (recorded, not sent), "extra" (sent,
    not recorded). `t`: the replay's time of the send, or the recorded time of a missing
    frame. `index`: position in the stream of the recorded frame (None: none compared).
    """

    t: float
    kind: str
    index: int | None
    recorded_id: int | None
    recorded_data: str | None  # hex
    replayed_id: int | None
    replayed_data: str | None  # hex
    recorded_extended: bool = False
    replayed_extended: bool = False

    def __str__(self) -> str:
        def frame(fid: int | None, data: str | None, ext: bool) -> str:
            if fid is None:
                return "-"
            return (f"0x{fid:08X} (extended)" if ext else f"0x{fid:03X}") + f" [{data}]"
        return (f"t={self.t:.6f} {self.kind}: recorded "
                f"{frame(self.recorded_id, self.recorded_data, self.recorded_extended)}, replayed "
                f"{frame(self.replayed_id, self.replayed_data, self.replayed_extended)}")


@dataclass(frozen=True)
class ReplayReport:
    """Counts of a replay so far; `identical` when it reproduced the recording exactly."""

    t: float  # the replay's clock when reported
    rx_total: int
    rx_delivered: int
    tx_total: int
    tx_matched: int
    tx_differing: int  # consumed with another payload
    tx_missing: int
    tx_extra: int
    tx_pending: int  # recorded, not reached yet (at or after the replay's time)
    differences: tuple[TxDifference, ...]  # the first `max_differences`, in order
    identical: bool

    def summary(self) -> str:
        head = (f"replay at t={self.t:.6f}: rx {self.rx_delivered}/{self.rx_total} delivered, "
                f"tx {self.tx_matched}/{self.tx_total} matched, {self.tx_differing} changed, "
                f"{self.tx_missing} missing, {self.tx_extra} extra"
                + (f", {self.tx_pending} pending" if self.tx_pending else "")
                + (": identical" if self.identical else ""))
        return "\n".join([head, *(f"  {d}" for d in self.differences)])


class ReplayBus(can.BusABC):
    """Replays `frames` (in recorded order) against the clock `clock` (the replay's run time).

    `time_tolerance` (s) absorbs time stamps stored coarser than the clock (MCAP log times
    are whole ns; the payloads' own `t` round-trips exactly and is the one to use);
    `lookahead` bounds the search for a send whose id is not the next recorded one.
    """

    channel_info = "replay"

    def __init__(self, frames: Iterable[RecordedFrame], clock: Callable[[], float], *,
                 max_differences: int = 50, time_tolerance: float = 1e-6, lookahead: int = 8,
                 can_filters: can.typechecking.CanFilters | None = None, **kwargs: object):
        self._frames: list[RecordedFrame] = list(frames)
        self._rx: list[int] = []  # stream positions of the RX frames, in order
        self._tx: list[int] = []
        for i, f in enumerate(self._frames):
            if not isinstance(f, RecordedFrame):
                raise TypeError(f"replay frame {i}: expected a RecordedFrame, got "
                                f"{type(f).__name__}")
            if not math.isfinite(f.t):
                raise ValueError(f"replay frame {i} (id 0x{f.arbitration_id:03X}): time {f.t} "
                                 f"is not finite")
            (self._rx if f.is_rx else self._tx).append(i)
        self._clock = clock
        self.max_differences = max_differences
        self.tol = time_tolerance
        self.lookahead = lookahead
        self._rx_k = 0  # next RX frame to deliver (index into _rx)
        self._tx_k = 0  # next recorded TX frame not matched nor missing (index into _tx)
        self.matched = self.differing = self.missing = self.extra = 0
        self._differences: list[TxDifference] = []
        super().__init__(channel="replay", can_filters=can_filters, **kwargs)

    # -- receiving ----------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        now = self._clock()
        self._expire(now)
        k = self._rx_k
        if k >= len(self._rx):
            return None, False
        i = self._rx[k]
        f = self._frames[i]
        if f.t > now + self.tol:
            return None, False
        if self._tx_k < len(self._tx) and self._tx[self._tx_k] < i:
            return None, False  # a TX frame due now comes first: wait for the send
        self._rx_k = k + 1
        return can.Message(timestamp=f.t if f.stamp is None else f.stamp, arbitration_id=f.arbitration_id,
                           data=f.data,
                           is_extended_id=f.is_extended, is_error_frame=f.is_error_frame,
                           is_rx=True, channel="replay"), False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame due, or None; never waits, whatever `timeout`: time moves only
        when the replay's clock does (BusABC.recv would spin until the timeout, or forever)."""
        while True:
            msg, filtered = self._recv_internal(0.0)
            if msg is None or filtered or self._matches_filters(msg):
                return msg

    # -- sending ------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Compare `msg` with the recording (see the module docstring); never raises."""
        now = self._clock()
        self._expire(now)
        fid, ext = msg.arbitration_id, bool(msg.is_extended_id)
        data = bytes(msg.data) if msg.data is not None else b""
        k = self._tx_k
        tx, frames = self._tx, self._frames
        if k >= len(tx) or frames[tx[k]].t > now + self.tol:
            self.extra += 1
            self._note(now, EXTRA, None, None, fid, data, ext)
            return
        f = frames[tx[k]]
        if f.arbitration_id != fid or f.is_extended != ext:
            j = self._find(k, now, fid, ext)
            if j is None:
                self.extra += 1
                self._note(now, EXTRA, tx[k], f, fid, data, ext)
                return
            for m in range(k, j):  # recorded before the one this send is: not sent
                self.missing += 1
                self._note(frames[tx[m]].t, MISSING, tx[m], frames[tx[m]], None, b"")
            k = j
            f = frames[tx[k]]
        self._tx_k = k + 1
        if f.data == data:
            self.matched += 1
        else:
            self.differing += 1
            self._note(now, CHANGED, tx[k], f, fid, data, ext)

    def _find(self, k: int, now: float, fid: int, ext: bool) -> int | None:
        """The first recorded TX frame with this id due now, within `lookahead` of k."""
        tx, frames = self._tx, self._frames
        for j in range(k + 1, min(k + 1 + self.lookahead, len(tx))):
            f = frames[tx[j]]
            if f.t > now + self.tol:
                return None
            if f.arbitration_id == fid and f.is_extended == ext:
                return j
        return None

    def _expire(self, now: float) -> None:
        """Recorded TX frames of a past instant that were never sent: missing."""
        tx, frames = self._tx, self._frames
        k = self._tx_k
        while k < len(tx) and frames[tx[k]].t < now - self.tol:
            self.missing += 1
            f = frames[tx[k]]
            self._note(f.t, MISSING, tx[k], f, None, b"")
            k += 1
        self._tx_k = k

    def _note(self, t: float, kind: str, index: int | None, rec: RecordedFrame | None,
              fid: int | None, data: bytes, ext: bool = False) -> None:
        if len(self._differences) < self.max_differences:
            self._differences.append(TxDifference(
                t, kind, index, None if rec is None else rec.arbitration_id,
                None if rec is None else rec.data.hex(), fid, None if fid is None else data.hex(),
                rec is not None and rec.is_extended, ext))

    # -- results ------------------------------------------------------------------------
    def service(self) -> None:
        """The start-up `peer` (`CanNodes.start(t, peer=bus.service)`): nothing to step, the
        recorded answers are due as soon as their requests are sent."""

    def report(self) -> ReplayReport:
        n_rx, n_tx = len(self._rx), len(self._tx)
        done = self.matched + self.differing + self.missing
        identical = (self.matched == n_tx and self.extra == 0 and self._rx_k == n_rx)
        return ReplayReport(t=self._clock(), rx_total=n_rx, rx_delivered=self._rx_k, tx_total=n_tx,
                            tx_matched=self.matched, tx_differing=self.differing,
                            tx_missing=self.missing, tx_extra=self.extra, tx_pending=n_tx - done,
                            differences=tuple(self._differences), identical=identical)

    def remaining_rx(self) -> list[RecordedFrame]:
        """Recorded RX frames not delivered yet (at the end: the ones the replay never reached)."""
        return [self._frames[i] for i in self._rx[self._rx_k:]]

    @property
    def end_time(self) -> float:
        """Time of the last recorded frame (-inf for an empty recording)."""
        return self._frames[-1].t if self._frames else -math.inf
