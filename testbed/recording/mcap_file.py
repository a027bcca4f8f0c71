"""One MCAP file per run (docs/architecture.md §6 "Recording"): writer and reader.

Channels carry the telemetry JSON payloads (message encoding "json") with the
shipped JSON Schemas as channel schemas (encoding "jsonschema"), so Foxglove opens
the file as it is; raw CAN frames go on their own channel `can/frames`. Metadata
records (name "run": config TOML, scenario, seed, git revision) come first.

Crash tolerance: chunks are small and each one is flushed to the OS as soon as it
is complete, and at least every `flush_interval` seconds of run time; a process
killed with SIGKILL leaves every finished chunk readable. The reader walks the
top-level records itself, so a damaged file is reported by byte offset; with
`tolerant=True` it reads up to the first damaged record and says where that is.
"""

from __future__ import annotations

import json
import struct
import subprocess
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from testbed.json_payload import encode
from testbed.telemetry.payloads import can_frame_payload
from testbed.telemetry.schemas import schema_text

CAN_TOPIC = "can/frames"
MAGIC = b"\x89MCAP0\r\n"
_COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}


class RecordingError(Exception):
    """A recording that cannot be written or read; names the file and byte offset."""

    def __init__(self, path: str | Path, offset: int | None, problem: str):
        self.path, self.offset, self.problem = str(path), offset, problem
        where = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: damaged{where}: {problem}" if offset is not None
                         else f"{path}: {problem}")


def git_revision(cwd: str | Path | None = None) -> str:
    """`git rev-parse HEAD` of the source tree, or "unknown" outside a git checkout."""
    here = Path(cwd) if cwd is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and rev else "unknown"


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


class Recorder:
    """Writes one run's MCAP. `write(topic, payload)` takes any telemetry payload (its
    `schema` field picks the channel schema; log time = its `t`); channels are
    registered on first use. Use as a context manager, or call `close()`.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 32 * 1024,
                 flush_interval: float = 0.5, compression: str = "lz4"):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSION)}, got {compression!r}")
        self.path = Path(path)
        try:
            self._f = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise RecordingError(path, None, f"cannot create: {e.strerror}") from None
        self._w = Writer(self._f, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._w.start(profile="", library="testbed")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._flush_interval = flush_interval
        self._last_flush_t: float | None = None
        self._pos = self._f.tell()
        self.closed = False
        self.messages = 0

    def add_metadata(self, name: str, data: Mapping[str, object]) -> None:
        """A metadata record (string values; others are JSON-encoded), flushed at once."""
        self._w.add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(v)
                                    for k, v in data.items()})
        self._f.flush()

    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._w.register_schema(schema, "jsonschema", schema_text(schema).encode())
                self._schemas[schema] = sid
            cid = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def write(self, topic: str, payload: Mapping, *, data: bytes | None = None,
              log_time: float | None = None) -> None:
        """Record a payload on `topic` (e.g. "state", "measurements/joints"); `data` is its
        encoding if the caller already has it (from publishing); the log time is the
        payload's `t` unless given (a vision result is logged when it arrived)."""
        cid = self._channel(topic, payload["schema"])
        t = float(payload["t"] if log_time is None else log_time)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        ns = _ns(t)
        self._w.add_message(cid, ns, data if data is not None else encode(payload), ns, seq)
        self.messages += 1
        self._after_write(t)

    def write_can_frame(self, t: float, arbitration_id: int, data: bytes, *,
                        is_extended: bool = False, bus: str = "can0", is_rx: bool = True,
                        is_error: bool = False) -> None:
        self.write(CAN_TOPIC, can_frame_payload(t, arbitration_id, data, is_extended=is_extended,
                                                bus=bus, is_rx=is_rx, is_error=is_error))

    def _after_write(self, t: float) -> None:
        pos = self._f.tell()
        if pos != self._pos:  # a chunk was just completed: hand it to the OS now
            self._f.flush()
            self._pos = pos
            self._last_flush_t = t
        elif self._last_flush_t is None:
            self._last_flush_t = t
        elif t - self._last_flush_t >= self._flush_interval:
            self.flush()
            self._last_flush_t = t

    def flush(self) -> None:
        """Close the chunk in progress and flush it to the OS."""
        self._w.flush()
        self._pos = self._f.tell()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
        finally:
            self._f.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_run_recording(path: str | Path, *, config_toml: str, scenario: str, seed: int | None,
                       extra: Mapping[str, object] | None = None, **kwargs) -> Recorder:
    """A Recorder with the run's metadata record "run" written first."""
    rec = Recorder(path, **kwargs)
    rec.add_metadata("run", {"config_toml": config_toml, "scenario": scenario,
                             "seed": "none" if seed is None else str(seed),
                             "git_revision": git_revision()} | dict(extra or {}))
    return rec


# -- reading --------------------------------------------------------------------
@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    log_time_ns: int
    data: dict  # the decoded JSON payload

    @property
    def t(self) -> float:
        return self.log_time_ns * 1e-9


@dataclass(frozen=True)
class Damage:
    offset: int  # byte offset of the first damaged top-level record
    problem: str


@dataclass
class Recording:
    """What an MCAP file holds; see `read_recording`."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)  # name -> JSON Schema text
    topics: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    counts: dict[str, int] = field(default_factory=dict)  # messages per topic
    complete: bool = False  # ended with a footer (the writer closed it)
    damage: Damage | None = None  # where a tolerant read stopped

    def messages(self, topics: Iterable[str] | str | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (= log-time order for one writer), JSON decoded,
        optionally only those of `topics`; stops where the damage is, if any."""
        for offset, topic, log_time, data in self._raw(topics):
            try:
                doc = json.loads(data)
            except ValueError as e:
                raise RecordingError(self.path, offset, f"message on {topic} is not JSON: {e}") from None
            yield RecordedMessage(topic, log_time, doc)

    def raw_messages(self, topics: Iterable[str] | str | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, payload bytes as recorded) in file order: republishing needs
        no decoding."""
        for _offset, topic, log_time, data in self._raw(topics):
            yield topic, log_time, data

    def _raw(self, topics) -> Iterator[tuple[int, str, int, bytes]]:
        want = {topics} if isinstance(topics, str) else set(topics) if topics is not None else None
        channels: dict[int, str] = {}
        for offset, rec in _records(self.path, stop_at=self.damage.offset if self.damage else None):
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, _ChunkMessage | Message):
                topic = channels.get(rec.channel_id)
                if topic is None:
                    raise RecordingError(self.path, offset, f"message on unknown channel {rec.channel_id}")
                if want is None or topic in want:
                    yield offset, topic, rec.log_time, rec.data

    @property
    def run(self) -> dict[str, str]:
        """The "run" metadata record (config_toml, scenario, seed, git_revision)."""
        return self.metadata.get("run", {})


def read_recording(path: str | Path, *, tolerant: bool = False) -> Recording:
    """Scan an MCAP file (validating chunk CRCs). A damaged or truncated file raises
    `RecordingError` naming the byte offset, unless `tolerant`: then everything up to
    the first damaged record is available and `.damage` says where it stopped.
    """
    rec = Recording(Path(path))
    schema_names: dict[int, str] = {}
    channels: dict[int, str] = {}
    try:
        for _offset, r in _records(rec.path):
            if isinstance(r, Schema):
                schema_names[r.id] = r.name
                rec.schemas[r.name] = r.data.decode("utf-8", "replace")
            elif isinstance(r, Channel):
                channels[r.id] = r.topic
                rec.topics[r.topic] = schema_names.get(r.schema_id, "")
            elif isinstance(r, _ChunkMessage | Message):
                topic = channels.get(r.channel_id, "?")
                rec.counts[topic] = rec.counts.get(topic, 0) + 1
            elif isinstance(r, Metadata):
                rec.metadata[r.name] = dict(r.metadata)
            elif isinstance(r, Footer):
                rec.complete = True
    except RecordingError as e:
        if not tolerant or e.offset is None or e.offset < len(MAGIC):  # not an MCAP at all
            raise
        rec.damage = Damage(e.offset, e.problem)
    return rec


def _records(path: Path, stop_at: int | None = None) -> Iterator[tuple[int, object]]:
    """(offset of the top-level record, record) for every record, chunks broken up."""
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as e:
        raise RecordingError(path, None, f"cannot open: {e.strerror}") from None
    with f:
        size = f.seek(0, 2)
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordingError(path, 0, "not an MCAP file (bad magic)")
        pos = len(MAGIC)
        while stop_at is None or pos < stop_at:
            head = f.read(9)
            if not head:
                raise RecordingError(path, pos, "file ends without a footer (writer was killed?)")
            if len(head) < 9:
                raise RecordingError(path, pos, f"truncated record header ({len(head)} of 9 bytes)")
            opcode, length = struct.unpack("<BQ", head)
            if length > size - pos - 9:
                name = _opname(opcode)
                raise RecordingError(path, pos, f"truncated {name} record: {size - pos - 9} of {length} bytes")
            body = f.read(length)
            try:
                yield from ((pos, r) for r in _parse(opcode, body))
            except Exception as e:  # noqa: BLE001 - decompressors raise their own types
                raise RecordingError(path, pos, f"bad {_opname(opcode)} record: {e}") from None
            pos += 9 + length
            if opcode == Opcode.FOOTER:
                if f.read(len(MAGIC)) != MAGIC:
                    raise RecordingError(path, pos, "missing closing magic after the footer")
                return


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name.title().replace("_", "")
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


class _ChunkMessage:
    """A message inside a chunk, its payload sliced only when asked for: a run's file is
    mostly CAN frames, which a reader of the telemetry topics skips (mcap's breakup_chunk
    builds every Message: 15x slower on a 3-minute run)."""

    __slots__ = ("channel_id", "log_time", "_buf", "_a", "_b")

    def __init__(self, channel_id: int, log_time: int, buf: bytes, a: int, b: int):
        self.channel_id, self.log_time, self._buf, self._a, self._b = channel_id, log_time, buf, a, b

    @property
    def data(self) -> bytes:
        return self._buf[self._a:self._b]


_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_records(chunk: Chunk) -> list:
    stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    buf = stream.read(n)
    out: list = []
    pos = 0
    while pos < n:
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        a, pos = pos + 9, pos + 9 + length
        if pos > n:
            raise ValueError(f"record at {a - 9} of the chunk runs past its end")
        if opcode == Opcode.MESSAGE:
            cid, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(buf, a)
            out.append(_ChunkMessage(cid, log_time, buf, a + _MESSAGE_HEAD.size, pos))
        elif opcode == Opcode.CHANNEL:
            out.append(Channel.read(ReadDataStream(BytesIO(buf[a:pos]))))
        elif opcode == Opcode.SCHEMA:
            out.append(Schema.read(ReadDataStream(BytesIO(buf[a:pos]))))
    return out


def _parse(opcode: int, body: bytes) -> list:
    s = ReadDataStream(BytesIO(body))
    if opcode == Opcode.CHUNK:
        return _chunk_records(Chunk.read(s))
    if opcode == Opcode.SCHEMA:
        return [Schema.read(s)]
    if opcode == Opcode.CHANNEL:
        return [Channel.read(s)]
    if opcode == Opcode.MESSAGE:
        return [Message.read(s, len(body))]
    if opcode == Opcode.METADATA:
        return [Metadata.read(s)]
    if opcode == Opcode.FOOTER:
        return [Footer.read(s)]
    if opcode == Opcode.DATA_END:
        return [DataEnd.read(s)]
    # header, indexes, statistics, summary and unknown (user) opcodes: not needed here
    return []
