"""The DBC's compiled codecs give cantools' bytes and values, and refuse what cantools refuses."""

from __future__ import annotations

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.canproto.dbc import frame_codecs, load_dbc
from testbed.config import default_config

DB = load_dbc(default_config())
CODECS = frame_codecs(DB)
NAMES = sorted(CODECS)


def _value(signal) -> st.SearchStrategy:
    lo, hi = signal.minimum, signal.maximum
    if signal.conversion.scale == 1:
        return st.integers(int(lo), int(hi)) | st.floats(lo, hi)
    return st.floats(lo, hi)


@st.composite
def _frame(draw) -> tuple[str, dict]:
    name = draw(st.sampled_from(NAMES))
    return name, {s.name: draw(_value(s)) for s in DB.get_message_by_name(name).signals}


def test_every_message_of_the_dbc_is_compiled():
    assert all(c.fields is not None for c in CODECS.values()) and len(CODECS) == 6


@settings(max_examples=400, deadline=None)
@given(_frame())
def test_encode_gives_cantools_bytes(frame):
    name, values = frame
    c = CODECS[name]
    assert c.encode(values) == c.message.encode(values)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(NAMES), st.data())
def test_decode_gives_cantools_values_of_cantools_types(name, data):
    c = CODECS[name]
    payload = data.draw(st.binary(min_size=c.length, max_size=c.length))
    ours, theirs = c.decode(bytearray(payload)), c.message.decode(payload, decode_choices=False)
    assert ours == theirs and list(ours) == list(theirs)
    assert [type(v) for v in ours.values()] == [type(v) for v in theirs.values()]


@pytest.mark.parametrize("values, match", [
    ({"RATE_Z": 10.5, "TEMPERATURE": 25.0, "STATUS": 0, "COUNTER": 1}, "RATE_Z"),
    ({"RATE_Z": 0.0, "TEMPERATURE": 25.0, "STATUS": 0}, "COUNTER"),
    ({"RATE_Z": 0.0, "TEMPERATURE": 25.0, "STATUS": 0, "COUNTER": 1, "EXTRA": 1}, "EXTRA"),
])
def test_what_cantools_refuses_is_refused_with_its_error(values, match):
    with pytest.raises(cantools.database.EncodeError, match=match):
        CODECS["IMU_RATE"].encode(values)


def test_a_payload_of_another_length_is_cantools_decode_error():
    with pytest.raises(cantools.database.DecodeError, match="Wrong data size"):
        CODECS["IMU_RATE"].decode(b"\x00" * 7)
