"""The CAN bus as the drivers see it: one python-can bus, its health, its log.

`CanBus` wraps a python-can bus made from the config and adds what a lab
needs on top of it:

- every frame sent is stamped with the injected clock (the run's clock: the
  virtual clock in simulation, `time.monotonic` on hardware), so logs and
  measurements share one time base;
- two receive paths feeding the same `receive()`:
  *lockstep* (simulation, docs/architecture.md §5): `recv(timeout=0)` until empty, called
  by the loop after the mock has stepped, so nothing depends on thread
  timing; *notifier* (hardware): one `can.Notifier` thread buffers frames,
  `notifier.exception` is checked on every `receive()` (the thread dies
  silently on the first receive error, docs/architecture.md §8);
- bus health: bus-off and error-passive from error frames (SocketCAN error
  classes) and from `bus.state`, recovery after `recovery_time` (re-opening
  the bus when it was made from a factory), ENOBUFS on send retried a bounded
  number of times, never an exception into the loop;
- a bus-load estimate from the bits of every frame seen (worst-case bit
  stuffing) over a window of the run's clock;
- a CAN log of all frames in python-can's formats, chosen by suffix
  (candump `.log`, `.blf`, `.asc`), time stamps on the run's clock.

`BadFrames` counts frames rejected by the decoders, by reason, so that bad
input is reported and never reaches the caller as data.
"""

from __future__ import annotations

import errno
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can

from testbed.canproto.frames import frame_bits
from testbed.config import TestbedConfig
from testbed.drivers.stamps import StampMap, usable

LOG_SUFFIXES = (".log", ".blf", ".asc")

# SocketCAN error-frame classes (linux/can/error.h), the convention python-can
# uses for error frames on every interface that reports them.
CAN_ERR_CRTL = 0x0000_0004
CAN_ERR_BUSOFF = 0x0000_0040
CAN_ERR_RESTARTED = 0x0000_0100
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

ACTIVE, PASSIVE, BUS_OFF, FAILED = "active", "error-passive", "bus-off", "failed"


@dataclass
class BusHealth:
    state: str = ACTIVE
    tx_frames: int = 0
    rx_frames: int = 0
    tx_dropped: int = 0  # not sent: bus-off, or retries exhausted
    tx_retries: int = 0  # ENOBUFS retries
    error_frames: int = 0
    bus_off_count: int = 0
    passive_count: int = 0
    recoveries: int = 0
    load: float = 0.0  # fraction of the bitrate over the last full window
    peak_load: float = 0.0
    last_error: str | None = None
    state_source: str = "bus.state"  # or "error frames, silence" where the backend has no state
    silent_for: float = 0.0  # s since the last frame received (notifier mode)
    silent: bool = False  # silent_for over the limit on a backend without bus.state
    error_counters: dict | None = None  # what the backend reports (Kvaser: error frames, overruns)


class BadFrames:
    """Counts of rejected frames by reason, with the last few reports as text."""

    REASONS = ("unknown_id", "short_frame", "wrong_dlc", "out_of_range", "remote_frame",
               "decode_error")

    def __init__(self, keep: int = 20):
        self.counts: Counter[str] = Counter()
        self.by_id: Counter[int] = Counter()
        self.recent: deque[str] = deque(maxlen=keep)

    def add(self, reason: str, msg: can.Message, detail: str = "") -> None:
        self.counts[reason] += 1
        self.by_id[msg.arbitration_id] += 1
        text = f"t={msg.timestamp:.6f} id=0x{msg.arbitration_id:03X} dlc={msg.dlc} " \
               f"data={bytes(msg.data).hex()}: {reason}"
        self.recent.append(text + (f" ({detail})" if detail else ""))

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return {r: self.counts.get(r, 0) for r in self.REASONS}


def check_frame_length(msg: can.Message, expected: int, bad: BadFrames, what: str) -> bool:
    """True if the frame carries exactly `expected` bytes; otherwise count why not."""
    n = len(msg.data)
    if msg.dlc != n:
        bad.add("wrong_dlc", msg, f"{what}: DLC {msg.dlc} but {n} data bytes")
        return False
    if n < expected:
        bad.add("short_frame", msg, f"{what}: {n} bytes, expected {expected}")
        return False
    if n > expected:
        bad.add("wrong_dlc", msg, f"{what}: DLC {n}, expected {expected}")
        return False
    return True


class _Buffer(can.Listener):
    """Notifier listener: append frames for the loop; optionally hand them over directly."""

    def __init__(self, clock: Callable[[], float], adapter_stamps: bool = False):
        self.frames: deque[can.Message] = deque()
        self.clock = clock
        self.direct: Callable[[can.Message], None] | None = None
        self.stamps = StampMap() if adapter_stamps else None
        self.last_rx: float | None = None

    def on_message_received(self, msg: can.Message) -> None:
        # The adapter's stamp (its own clock) mapped onto the run's, which keeps the adapter's
        # precise spacing of the frames; without one, the time the frame reached us.
        now = self.clock()
        self.last_rx = now
        msg.timestamp = self.stamps.map(now, msg.timestamp) if self.stamps is not None and \
            usable(msg.timestamp) else now
        if self.direct is not None:
            self.direct(msg)
        else:
            self.frames.append(msg)

    def stop(self) -> None:
        pass


BusSource = can.BusABC | Callable[[], can.BusABC]


class CanBus:
    """One CAN bus with health, load and logging; see the module docstring.

    `source` is a bus or a factory making one (a factory lets bus-off recovery
    re-open the bus). `clock` gives the run's time in seconds.
    """

    def __init__(self, source: BusSource, bitrate: int, clock: Callable[[], float], *,
                 use_notifier: bool = False, log_path: str | Path | None = None,
                 recovery_time: float = 0.1, max_retries: int = 3,
                 retry_sleep: Callable[[float], None] | None = None,
                 retry_delay: float = 0.0002, load_window: float = 1.0,
                 state_poll_period: float = 0.1, adapter_stamps: bool = False, silence_limit: float = 0.1):
        self._factory = source if callable(source) and not isinstance(source, can.BusABC) else None
        self.bus: can.BusABC = self._factory() if self._factory else source  # type: ignore[assignment]
        self.bitrate = bitrate
        self.clock = clock
        self.recovery_time = recovery_time
        self.max_retries = max_retries
        self.retry_sleep = retry_sleep
        self.retry_delay = retry_delay
        self.load_window = load_window
        self.state_poll_period = state_poll_period
        self._health = BusHealth()
        self._recover_at: float | None = None
        self._window_start: float | None = None
        self._window_bits = 0
        self._next_state_poll = -float("inf")
        self._lock = threading.Lock()  # send path only: SDO start-up may come from a thread
        # Every frame in and out goes to these (a CAN log file, the run's recording).
        self._listeners: list[can.Listener] = []
        self._listen_lock = threading.Lock()
        if log_path is not None:
            path = Path(log_path)
            if path.suffix.lower() not in LOG_SUFFIXES:
                raise ValueError(f"CAN log {str(path)!r}: unsupported suffix {path.suffix!r}, "
                                 f"use one of {', '.join(LOG_SUFFIXES)}")
            self._listeners.append(can.Logger(str(path)))
        self._buffer = _Buffer(clock, adapter_stamps)
        # Where the backend reports its controller's state (python-can's BusABC.state answers
        # ACTIVE for every backend that does not override it); elsewhere frame silence tells.
        self.silence_limit = silence_limit
        self._has_state = type(self.bus).state is not can.BusABC.state
        self._health.state_source = "bus.state" if self._has_state else "error frames, silence"
        self._notifier: can.Notifier | None = None
        if use_notifier:
            self._start_notifier()

    @classmethod
    def from_config(cls, cfg: TestbedConfig, clock: Callable[[], float], *,
                    use_notifier: bool | None = None, **kw) -> CanBus:
        """A bus from `cfg.can`; the virtual interface keeps the senders' time stamps."""
        c = cfg.can
        extra = {"preserve_timestamps": True} if c.interface == "virtual" else {}
        extra.update(c.options)  # the backend's own (fd, data_bitrate, sjw, receive_own_messages, ...)
        kw.setdefault("adapter_stamps", c.timestamps == "adapter" and c.interface != "virtual")

        def factory() -> can.BusABC:
            return can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate, **extra)

        if use_notifier is None:
            use_notifier = c.interface != "virtual"
        return cls(factory, c.bitrate, clock, use_notifier=use_notifier, **kw)

    def add_listener(self, listener: can.Listener) -> None:
        """`listener.on_message_received` gets every frame sent and received (in the loop's
        thread, stamped with the run's clock when sent); stopped when the bus closes."""
        self._listeners.append(listener)

    # -- sending -------------------------------------------------------------------
    def send_frame(self, can_id: int, data: bytes | bytearray | list[int] = b"") -> bool:
        return self.send(can.Message(arbitration_id=can_id, data=bytes(data),
                                     is_extended_id=can_id > 0x7FF))

    def send(self, msg: can.Message) -> bool:
        """Send one frame stamped with the run's clock; False if it was dropped.

        Never raises: a full transmit queue (ENOBUFS) is retried `max_retries`
        times, other errors and bus-off drop the frame and show in `health()`.
        """
        h = self._health
        if h.state in (BUS_OFF, FAILED):
            h.tx_dropped += 1
            return False
        msg.timestamp = self.clock()
        msg.is_rx = False  # the log tells the master's frames from the others
        tries = 0
        with self._lock:
            while True:
                try:
                    self.bus.send(msg)
                    break
                except (can.CanError, OSError) as e:
                    if _is_enobufs(e) and tries < self.max_retries:
                        tries += 1
                        h.tx_retries += 1
                        if self.retry_sleep is not None:
                            self.retry_sleep(self.retry_delay * tries)
                        continue
                    h.tx_dropped += 1
                    h.last_error = f"send 0x{msg.arbitration_id:03X}: {e}"
                    return False
        h.tx_frames += 1
        self._account(msg)
        self._notify(msg)
        return True

    # -- receiving ------------------------------------------------------------------
    def receive(self) -> list[can.Message]:
        """All frames received since the last call, error frames consumed into health."""
        out: list[can.Message] = []
        if self._notifier is not None:
            frames = self._buffer.frames
            while frames:
                self._take(frames.popleft(), out)
        elif self._health.state != FAILED:
            while True:
                try:
                    msg = self.bus.recv(timeout=0)
                except (can.CanError, OSError) as e:
                    self._fail(f"receive: {e}")
                    break
                if msg is None:
                    break
                self._take(msg, out)
        self._supervise()  # after the drain: a re-opened bus must not lose queued frames
        return out

    def set_direct_handler(self, handler: Callable[[can.Message], None] | None) -> None:
        """Notifier mode: hand frames to `handler` in the notifier thread (start-up SDO);
        the listeners (CAN log, recording) see them too."""
        if handler is None:
            self._buffer.direct = None
            return

        def direct(msg: can.Message) -> None:
            self._notify(msg)
            handler(msg)

        self._buffer.direct = direct

    def _notify(self, msg: can.Message) -> None:
        if not self._listeners:
            return
        with self._listen_lock:  # the notifier thread (start-up) and the loop's sends
            for lst in self._listeners:
                lst.on_message_received(msg)

    def _take(self, msg: can.Message, out: list[can.Message]) -> None:
        self._account(msg)
        self._notify(msg)
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        self._health.rx_frames += 1
        out.append(msg)

    def _on_error_frame(self, msg: can.Message) -> None:
        h = self._health
        h.error_frames += 1
        cls_ = msg.arbitration_id
        ctrl = msg.data[1] if len(msg.data) > 1 else 0
        if cls_ & CAN_ERR_BUSOFF:
            self._enter_bus_off("bus-off error frame")
        elif cls_ & CAN_ERR_RESTARTED or (cls_ & CAN_ERR_CRTL and ctrl & CAN_ERR_CRTL_ACTIVE):
            if h.state == PASSIVE:
                h.state = ACTIVE
        elif cls_ & CAN_ERR_CRTL and ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            if h.state == ACTIVE:
                h.state = PASSIVE
                h.passive_count += 1

    def _enter_bus_off(self, why: str) -> None:
        h = self._health
        if h.state != BUS_OFF:
            h.state = BUS_OFF
            h.bus_off_count += 1
            h.last_error = why
            self._recover_at = self.clock() + self.recovery_time

    def _fail(self, why: str) -> None:
        h = self._health
        h.state = FAILED
        h.last_error = why
        self._recover_at = self.clock() + self.recovery_time

    def _supervise(self) -> None:
        """Notifier exception, controller state, recovery when due."""
        h = self._health
        if self._notifier is not None and self._notifier.exception is not None \
                and h.state != FAILED:
            self._fail(f"notifier stopped: {self._notifier.exception}")
        now = self.clock()
        if h.state in (BUS_OFF, FAILED):
            if self._recover_at is not None and now >= self._recover_at:
                self._recover()
            return
        if self._notifier is not None and self._buffer.last_rx is not None:
            h.silent_for = now - self._buffer.last_rx
            h.silent = not self._has_state and h.silent_for > self.silence_limit
        if now >= self._next_state_poll:
            self._next_state_poll = now + self.state_poll_period
            h.error_counters = _error_counters(self.bus)
            try:
                st = self.bus.state if self._has_state else can.BusState.ACTIVE
            except (NotImplementedError, can.CanError, OSError):
                st = can.BusState.ACTIVE
            if st == can.BusState.ERROR:
                self._enter_bus_off("controller reports bus-off")
            elif st == can.BusState.PASSIVE and h.state == ACTIVE:
                h.state = PASSIVE
                h.passive_count += 1

    def _recover(self) -> None:
        h = self._health
        if self._notifier is not None:
            self._notifier.stop(timeout=0.5)
            self._notifier = None
            reopen_notifier = True
        else:
            reopen_notifier = False
        if self._factory is not None:
            try:
                self.bus.shutdown()
                self.bus = self._factory()
            except (can.CanError, OSError) as e:
                h.last_error = f"re-open failed: {e}"
                self._recover_at = self.clock() + self.recovery_time
                return
        if reopen_notifier:
            self._start_notifier()
        h.state = ACTIVE
        h.recoveries += 1
        self._recover_at = None

    def _start_notifier(self) -> None:
        self._notifier = can.Notifier(self.bus, [self._buffer], timeout=0.1)

    # -- load -----------------------------------------------------------------------
    def _account(self, msg: can.Message) -> None:
        t = msg.timestamp
        if self._window_start is None:
            self._window_start = t
        elif t - self._window_start >= self.load_window:
            load = self._window_bits / (self.bitrate * (t - self._window_start))
            h = self._health
            h.load = load
            h.peak_load = max(h.peak_load, load)
            self._window_start, self._window_bits = t, 0
        if not msg.is_error_frame:
            self._window_bits += frame_bits(msg.dlc, msg.is_extended_id)

    # -- status ---------------------------------------------------------------------
    def health(self) -> BusHealth:
        h = self._health
        return BusHealth(**{k: getattr(h, k) for k in h.__dataclass_fields__})

    @property
    def threaded(self) -> bool:
        """True when a Notifier thread receives (hardware); False in lockstep."""
        return self._notifier is not None

    @property
    def ok(self) -> bool:
        return self._health.state in (ACTIVE, PASSIVE)

    def close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        for lst in self._listeners:
            lst.stop()
        self._listeners.clear()
        self.bus.shutdown()


def _error_counters(bus: can.BusABC) -> dict | None:
    """Error statistics where python-can's backend offers them (Kvaser's get_stats), else None."""
    get_stats = getattr(bus, "get_stats", None)
    if get_stats is None:
        return None
    try:
        s = get_stats()
    except (can.CanError, OSError, NotImplementedError):
        return None
    return {k: int(getattr(s, k)) for k in ("err_frame", "overruns", "bus_load") if hasattr(s, k)}


def _is_enobufs(e: BaseException) -> bool:
    code = getattr(e, "error_code", None) or getattr(e, "errno", None)
    return code == errno.ENOBUFS or "No buffer space" in str(e)


@dataclass
class VirtualClock:
    """A settable clock for lockstep runs: `clock.t = ...`, `clock()` returns it."""

    t: float = 0.0

    def __call__(self) -> float:
        return self.t


def monotonic_clock() -> float:
    return time.monotonic_ns() * 1e-9
