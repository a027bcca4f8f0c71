"""The mock's in-process CAN channel: python-can's `BusABC` without a copy per frame.

`LockstepBus` is what python-can's `virtual` interface is (every bus opened on one channel
name in this process receives what the others send), cut for the lockstep simulation
(docs/architecture.md §5), where one thread sends and then drains every queue in turn:

- each frame reaches every other bus on the channel as the one `can.Message` the sender
  built, not a deep copy per receiver (the virtual interface's copy is most of the CAN
  path's cost in a mission). A sender hands the frame over with `send` and does not change
  it afterwards, as every sender here does (`CanBus.send` stamps and logs it first);
- the receiving bus marks the frame as python-can's virtual interface marks its copy:
  `is_rx` True and `channel` the channel's name, so the CAN logs and the recording read the
  same; the sender's time stamp is always kept (the run's virtual clock);
- the queues are plain deques: `recv(timeout=0)`, the lockstep drain, takes no lock and no
  clock reading; a blocking `recv` (a responder thread) waits on the bus's condition,
  which a send notifies only when someone waits. Filters work as on any `BusABC`.

The drivers see a `can.BusABC` and nothing else; tests of the wire keep python-can's own
`virtual` interface too (`tests/integration/test_cia402.py`), and `bench_can.py` measures
the two against each other.
"""

from __future__ import annotations

import copy
import threading
from collections import deque
from typing import Any

import can
from can.bus import CanProtocol


class _Channel:
    """The buses on one channel name; the tuple is replaced, never changed, so a send can
    walk it while another thread opens or shuts a bus."""

    def __init__(self) -> None:
        self.buses: tuple[LockstepBus, ...] = ()


_channels: dict[object, _Channel] = {}
_channels_lock = threading.Lock()


class LockstepBus(can.BusABC):
    """One connection to an in-process channel (see the module docstring)."""

    def __init__(self, channel: object = "lockstep-0", receive_own_messages: bool = False,
                 **kwargs: Any) -> None:
        kwargs.pop("preserve_timestamps", None)  # always preserved: the virtual clock's stamps
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"lockstep channel {channel}"
        self.receive_own_messages = receive_own_messages
        self._can_protocol = CanProtocol.CAN_20
        self._queue: deque[can.Message] = deque()
        self._arrived = threading.Condition()
        self._waiting = 0  # receivers blocked in recv: only they need waking
        self._own: set[int] = set()  # ids of the echoes of its own frames still queued
        self._open = True
        with _channels_lock:
            self._channel = _channels.setdefault(channel, _Channel())
            self._channel.buses += (self,)

    def _check_open(self) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_open()
        for bus in self._channel.buses:
            if bus is self:
                if not self.receive_own_messages:
                    continue
                own = copy.copy(msg)  # its own echo is the one frame that is not "received"
                own.is_rx = False
                own.channel = self.channel_id
                self._own.add(id(own))
                bus._put(own)
                continue
            bus._put(msg)

    def _put(self, msg: can.Message) -> None:
        # A receiver counts itself waiting (under the lock) before it looks at the queue, so a
        # frame appended before the count is seen by its look, one after it is notified.
        self._queue.append(msg)
        if self._waiting:
            with self._arrived:
                self._arrived.notify()

    def _take(self) -> can.Message | None:
        try:
            msg = self._queue.popleft()
        except IndexError:
            return None
        return self._mark(msg)

    def _mark(self, msg: can.Message) -> can.Message:
        if self._own and id(msg) in self._own:
            self._own.discard(id(msg))
            return msg
        msg.is_rx = True
        msg.channel = self.channel_id
        return msg

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """As `BusABC.recv`; without a timeout's wait (the lockstep drain) straight off the queue."""
        if timeout != 0:
            return super().recv(timeout)
        if not self._open:
            self._check_open()
        queue = self._queue
        while queue:
            msg = queue.popleft()
            if self._own:
                self._mark(msg)
            else:
                msg.is_rx = True
                msg.channel = self.channel_id
            if self._filters is None or self._matches_filters(msg):
                return msg
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        with self._arrived:
            if timeout != 0:
                self._waiting += 1
                try:
                    self._arrived.wait_for(lambda: bool(self._queue) or not self._open, timeout)
                finally:
                    self._waiting -= 1
        return self._take(), False

    def shutdown(self) -> None:
        super().shutdown()
        if not self._open:
            return
        self._open = False
        with self._arrived:
            self._arrived.notify_all()
        with _channels_lock:
            self._channel.buses = tuple(b for b in self._channel.buses if b is not self)
            if not self._channel.buses:
                _channels.pop(self.channel_id, None)
