"""The testbed's DBC (testbed.dbc beside this module): the custom CAN nodes' frames.

The valve board, the IMU, the grippers and the hardware e-stop node, as the
master's codec (`testbed.drivers.canio`) and the mock's devices
(`testbed.mocksim.can_devices`) both read them, so the two cannot disagree; both encode
and decode through `FrameCodec`, each message compiled once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

import cantools
from cantools.database.conversion import IdentityConversion

from testbed.config import TestbedConfig

DBC_FILE = "testbed.dbc"


def load_dbc(cfg: TestbedConfig) -> cantools.database.can.Database:
    """The testbed DBC, with the IMU frame on `cfg.imu.can_id`."""
    text = resources.files("testbed.canproto").joinpath(DBC_FILE).read_text(encoding="utf-8")
    db = cantools.database.load_string(text, database_format="dbc")
    db.get_message_by_name("IMU_RATE").frame_id = cfg.imu.can_id
    db.refresh()
    return db


@dataclass(frozen=True)
class _Field:
    """One signal's place in the frame's little-endian integer, and its conversions."""

    name: str
    start: int
    mask: int
    sign: int  # the sign bit's value (0: unsigned)
    raw_min: int
    raw_max: int
    low: float  # cantools' strict range, its tolerance included
    high: float
    to_raw: Callable[[float], int | float]
    to_scaled: Callable[[int, bool], object] | None  # None: the raw value is the value


class FrameCodec:
    """One DBC message's encoder and decoder, compiled once: the signals' shifts and masks.

    cantools packs a frame through bitstruct formats and checks every signal by name on
    every call; a frame of little-endian integer signals is one integer, each signal a
    shift and a mask of it. The numbers are cantools' own: the signals' conversion objects
    scale them, and anything this codec does not take (a value out of range or of another
    type, a choice's name, a missing or extra signal, a payload of another length, a message
    with big-endian, float or multiplexed signals) goes to cantools, which answers or raises
    as it always does.
    """

    def __init__(self, message: cantools.database.can.Message):
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.fields: tuple[_Field, ...] | None = self._compile(message)

    @staticmethod
    def _compile(message: cantools.database.can.Message) -> tuple[_Field, ...] | None:
        if message.is_multiplexed() or message.is_container:
            return None
        fields = []
        for s in message.signals:
            c = s.conversion
            if s.byte_order != "little_endian" or c.is_float:
                return None
            tol = abs(c.scale) * 1e-6
            span = 1 << s.length
            fields.append(_Field(
                s.name, s.start, span - 1, span >> 1 if s.is_signed else 0,
                -(span >> 1) if s.is_signed else 0, (span >> 1) - 1 if s.is_signed else span - 1,
                -math.inf if s.minimum is None else s.minimum - tol,
                math.inf if s.maximum is None else s.maximum + tol,
                *_conversions(c)))
        return tuple(fields)

    def encode(self, values: dict) -> bytes:
        """As `message.encode(values)` (scaled, strict)."""
        fields = self.fields
        if fields is None or len(values) != len(fields):
            return self.message.encode(values)
        frame = 0
        for f in fields:
            v = values.get(f.name)
            if not isinstance(v, (int, float)) or not f.low <= v <= f.high:
                return self.message.encode(values)
            raw = f.to_raw(v)
            if not f.raw_min <= raw <= f.raw_max:
                return self.message.encode(values)
            frame |= (raw & f.mask) << f.start
        return frame.to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray) -> dict:
        """As `message.decode(data, decode_choices=False)`."""
        fields = self.fields
        if fields is None or len(data) != self.length:
            return self.message.decode(bytes(data), decode_choices=False)
        frame = int.from_bytes(data, "little")
        out = {}
        for f in fields:
            raw = (frame >> f.start) & f.mask
            if raw & f.sign:
                raw -= f.mask + 1
            out[f.name] = raw if f.to_scaled is None else f.to_scaled(raw, False)
        return out


def _conversions(c) -> tuple[Callable, Callable | None]:
    """A signal conversion's (scaled to raw, raw to scaled); cantools' identity (an integer
    signal without scale or offset) is `round` one way and nothing the other."""
    if isinstance(c, IdentityConversion):  # numeric_scaled_to_raw: round(x), not float
        return round, None
    return c.numeric_scaled_to_raw, c.raw_to_scaled


def frame_codecs(db: cantools.database.can.Database) -> dict[str, FrameCodec]:
    """Every message of `db` by name, compiled."""
    return {m.name: FrameCodec(m) for m in db.messages}
