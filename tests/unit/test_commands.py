"""Operator commands: validation, refusals with reasons, never an exception."""

from __future__ import annotations

import json
import math

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.telemetry.commands import (
    COMMANDS,
    Command,
    CommandError,
    CommandReply,
    accept,
    dispatch,
    parse_command,
    parse_target,
    refuse,
)
from testbed.telemetry.schemas import load_schema


@pytest.fixture
def table(cfg):
    return cfg.table  # 4.0 x 3.0 m, keep-out 0.10 m


def recording_handlers(seen: list):
    def handler(cmd: Command) -> CommandReply:
        seen.append(cmd)
        return accept(cmd.name)
    return {c: handler for c in COMMANDS}


def test_target_parsed_in_si_and_wrapped(table):
    assert parse_target(b'{"x": 1.2, "y": -0.5, "theta": 0.3}', table) == (1.2, -0.5, 0.3)
    x, y, th = parse_target('{"x": 0, "y": 0, "theta": 7.0}', table)
    assert (x, y) == (0.0, 0.0) and th == pytest.approx(7.0 - 2 * math.pi)


@pytest.mark.parametrize("payload, reason", [
    (b'{"x": 1.95, "y": 0, "theta": 0}',
     "target: (1.950, 0.000) m is off the table's usable area |x| <= 1.900, |y| <= 1.400 m"),
    (b'{"x": 0, "y": -1.41, "theta": 0}',
     "target: (0.000, -1.410) m is off the table's usable area |x| <= 1.900, |y| <= 1.400 m"),
    (b'{"x": 0, "y": 0}', "target: missing field(s) theta (expects x, y in m, theta in rad)"),
    (b"", "target: missing field(s) x, y, theta (expects x, y in m, theta in rad)"),
    (b'{"x": 0, "y": 0, "theta": 0, "z": 1}', "target: unexpected field(s) z (allowed: x, y, theta)"),
    (b'{"x": true, "y": 0, "theta": 0}', "target: x must be a number, got true"),
    (b'{"x": "1", "y": 0, "theta": 0}', 'target: x must be a number, got "1"'),
    (b'{"x": 0, "y": 0, "theta": NaN}', "payload contains NaN, which is not a number"),
    (b'{"x": 0, "y": 1e999, "theta": 0}', "target: y must be finite"),
    (b"[1, 2, 3]", "target expects a JSON object, got list"),
    (b'{"x": 0,', "payload is not JSON: Expecting property name enclosed in double quotes: "
                 "line 1 column 9 (char 8)"),
    (b"\xff\xfe", "payload is not UTF-8 text (byte 0)"),
    (b" " * 5000, "payload of 5000 bytes is larger than 4096"),
])
def test_bad_target_is_refused_with_its_reason(table, payload, reason):
    seen: list = []
    reply = dispatch("target", payload, recording_handlers(seen), table)
    assert reply == CommandReply("target", False, reason)
    assert seen == []  # the runtime never sees a malformed command


def test_start_abort_accept_empty_or_reason(table):
    seen: list = []
    h = recording_handlers(seen)
    assert dispatch("start", None, h, table).accepted
    assert dispatch("abort", b'{"reason": "object slipped"}', h, table).accepted
    assert seen == [Command("start"), Command("abort", note="object slipped")]
    assert dispatch("start", b'{"go": 1}', h, table) == refuse(
        "start", "start: unexpected field(s) go (allowed: reason)")
    assert dispatch("abort", b'{"reason": 3}', h, table) == refuse("abort", "abort: reason must be a string")


def test_fault_reset_takes_an_optional_joint_by_name(table):
    seen: list = []
    h = recording_handlers(seen)
    assert dispatch("fault_reset", None, h, table).accepted
    assert dispatch("fault_reset", b'{"joint": "theta1p", "reason": "EMCY read"}', h, table).accepted
    assert seen == [Command("fault_reset"), Command("fault_reset", note="EMCY read", joint="theta1p")]
    assert dispatch("fault_reset", b'{"joint": "elbow"}', h, table) == refuse(
        "fault_reset", 'fault_reset: joint must be one of theta1, theta2, theta1p, theta2p, got "elbow"')
    assert dispatch("fault_reset", b'{"node": 2}', h, table) == refuse(
        "fault_reset", "fault_reset: unexpected field(s) node (allowed: reason, joint)")
    assert len(seen) == 2


def test_estop_is_accepted_whatever_the_payload(table):
    seen: list = []
    h = recording_handlers(seen)
    for payload in (None, b"", b"\xff garbage", b"[1]", b'{"reason": 5}', b'{"reason": "hand"}'):
        assert dispatch("estop", payload, h, table).accepted
    assert [c.name for c in seen] == ["estop"] * 6
    assert seen[-1].note == "hand"


def test_handler_problems_become_refusals(table):
    def boom(cmd):
        raise RuntimeError("drives not enabled")
    assert dispatch("start", b"", {"start": boom}, table) == refuse(
        "start", "start failed: RuntimeError: drives not enabled")
    assert dispatch("start", b"", {"start": lambda c: "ok"}, table) == refuse(
        "start", "start handler returned str, not a CommandReply")
    assert dispatch("abort", b"", {}, table) == refuse("abort", "abort is not available in this node")
    assert dispatch("launch", b"", {}, table) == refuse(
        "launch", "unknown command 'launch' (known: start, abort, estop, target, fault_reset)")
    with pytest.raises(CommandError, match="unknown command"):
        parse_command("launch", b"", table)


def test_reply_payload_matches_its_schema(table):
    payload = refuse("target", "off the table").payload(12.5)
    jsonschema.validate(payload, load_schema("testbed.command_reply"))
    assert payload == {"schema": "testbed.command_reply", "t": 12.5, "command": "target",
                       "accepted": False, "reason": "off the table"}


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(COMMANDS + ("bogus",)),
       payload=st.one_of(st.binary(max_size=64), st.text(max_size=64), st.none(),
                         st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(),
                                      lambda c: st.lists(c) | st.dictionaries(st.text(), c),
                                      max_leaves=8).map(json.dumps)))
def test_any_payload_gives_a_reply_never_an_exception(cfg, name, payload):
    seen: list = []
    reply = dispatch(name, payload, recording_handlers(seen), cfg.table)
    assert isinstance(reply, CommandReply) and reply.command == name and reply.reason
    assert reply.accepted == bool(seen)
    if name == "estop":
        assert reply.accepted
