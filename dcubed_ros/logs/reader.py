"""Reading MCAP logs (ROS 2 profile): topics, metadata, and messages as raw CDR bytes or decoded.

``LogReader(path)`` checks the file's two magics and its footer at once, and every chunk's CRC as it
reads: a truncated or corrupt file raises ``LogError``, whose message names the file, says what is
wrong and where, and how to salvage it. ``LogReader(path, salvage=True)`` instead reads every record up
to the first damaged one (for a recorder killed mid-run: everything up to its last written chunk) and
notes the damage in ``reader.problem``.

Messages are ``LogMessage(topic, type, log_time, publish_time, data, sequence)`` (times in ns, ``data``
the CDR bytes as recorded). ``decoded()`` adds the message decoded by ``mcap_ros2`` from the schema in
the file (no ROS needed); ``ros_messages()`` deserialises into the rclpy classes instead.
"""
from __future__ import annotations

import io
import logging
import struct
import zlib
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
# Opcodes of the MCAP records we read (https://mcap.dev/spec)
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, METADATA, DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0C, 0x0F
FOOTER_RECORD_LEN = 1 + 8 + 20


class LogError(Exception):
    """A log that cannot be read as asked; ``str()`` names the file."""

    def __init__(self, path, message: str):
        self.path = Path(path)
        self.message = message
        super().__init__(f"{path}: {message}")


class LogMessage(NamedTuple):
    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes
    sequence: int = 0


class TopicInfo(NamedTuple):
    topic: str
    type: str
    message_count: int
    offered_qos: str          # rosbag2's offered_qos_profiles YAML ("" if none)
    definition: str           # the schema text


class _Damage(Exception):
    def __init__(self, offset: int, what: str, truncated: bool = False):
        super().__init__(what)
        self.offset, self.what, self.truncated = offset, what, truncated


def _parse(cls, body: bytes, *args):
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(io.BytesIO(body)), *args)


def _chunk_records(chunk, offset: int):
    """The schema, channel and message records inside a chunk, CRC checked."""
    from mcap.records import Channel, Message, Schema

    data = chunk.data
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(data)
        elif chunk.compression:
            raise _Damage(offset, f"chunk compressed with unsupported {chunk.compression!r}")
    except _Damage:
        raise
    except Exception as e:  # noqa: BLE001 (zstd/lz4 errors)
        raise _Damage(offset, f"chunk does not decompress ({e})") from None
    if len(data) != chunk.uncompressed_size:
        raise _Damage(offset, f"chunk decompresses to {len(data)} bytes, not {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Damage(offset, "chunk CRC mismatch")
    out, pos = [], 0
    parsers = {SCHEMA: Schema, CHANNEL: Channel}
    while pos < len(data):
        if pos + 9 > len(data):
            raise _Damage(offset, "chunk ends inside a record header")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        body = data[pos + 9:pos + 9 + length]
        if len(body) != length:
            raise _Damage(offset, "chunk ends inside a record")
        pos += 9 + length
        try:
            if opcode == MESSAGE:
                out.append(_parse(Message, body, length))
            elif opcode in parsers:
                out.append(_parse(parsers[opcode], body))
        except Exception as e:  # noqa: BLE001
            raise _Damage(offset, f"unreadable record in chunk ({type(e).__name__})") from None
    return out


class LogReader:
    """An MCAP log, read sequentially (see the module doc)."""

    def __init__(self, path, salvage: bool = False):
        self.path = Path(path)
        self.salvage = salvage
        self.problem: str | None = None
        if not self.path.is_file():
            raise LogError(self.path, "no such MCAP log" if not self.path.exists() else "not a file")
        self.size = self.path.stat().st_size
        self.complete = False
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
            if self.size == 0:
                raise LogError(self.path, "empty file, not an MCAP log")
            if head != MAGIC:
                raise LogError(self.path, "not an MCAP log (it does not start with the MCAP magic)")
            if self.size >= 2 * len(MAGIC) + FOOTER_RECORD_LEN:
                f.seek(self.size - len(MAGIC) - FOOTER_RECORD_LEN)
                tail = f.read()
                self.complete = tail[-len(MAGIC):] == MAGIC and tail[0] == FOOTER
        if not self.complete:
            msg = (f"truncated MCAP log: it ends at byte {self.size} without the footer (the writer did not "
                   "finish it: crashed or killed?)")
            if not salvage:
                raise LogError(self.path, msg + "; read it with salvage (replay --salvage) to get the "
                                                "messages up to its last complete chunk")
            self.problem = msg
        self._scanned = None

    # --- records --------------------------------------------------------------------------------------

    def _records(self, data_only: bool = True) -> Iterator:
        """Schema, Channel, Message and Metadata records in file order (chunks opened)."""
        from mcap.records import Channel, Chunk, Footer, Metadata, Schema

        parsers = {SCHEMA: Schema, CHANNEL: Channel, METADATA: Metadata, CHUNK: Chunk, FOOTER: Footer}
        with open(self.path, "rb", buffering=1 << 20) as f:
            f.seek(len(MAGIC))
            offset = len(MAGIC)
            try:
                while True:
                    head = f.read(9)
                    if len(head) < 9:
                        raise _Damage(offset, "the file ends inside a record header" if head else
                                      "the file ends without a footer", truncated=True)
                    opcode, length = struct.unpack("<BQ", head)
                    if offset + 9 + length > self.size:
                        raise _Damage(offset, f"a record of {length} bytes runs past the end of the file",
                                      truncated=not self.complete)
                    body = f.read(length)
                    if opcode == DATA_END and data_only:
                        return
                    if opcode == MESSAGE:
                        from mcap.records import Message

                        try:
                            yield _parse(Message, body, length)
                        except Exception as e:  # noqa: BLE001
                            raise _Damage(offset, f"unreadable message record ({type(e).__name__})") from None
                    elif opcode in parsers:
                        try:
                            record = _parse(parsers[opcode], body)
                        except Exception as e:  # noqa: BLE001
                            raise _Damage(offset, f"unreadable record, opcode {opcode:#x} "
                                                  f"({type(e).__name__})") from None
                        if isinstance(record, Chunk):
                            yield from _chunk_records(record, offset)
                        elif isinstance(record, Footer):
                            return
                        else:
                            yield record
                    offset += 9 + length
            except _Damage as d:
                kind = "truncated" if d.truncated else "corrupt"
                msg = f"{kind} MCAP log: {d.what} at byte {d.offset} of {self.size}"
                if not self.salvage:
                    raise LogError(self.path, msg + "; read it with salvage (replay --salvage) to get the "
                                                    "messages before that point") from None
                if self.problem is None or self.problem.startswith("truncated MCAP log: it ends"):
                    self.problem = msg
                log.info("%s: %s; kept the records before it", self.path, msg)

    def records(self) -> Iterator:
        """Schema, Channel, Message and Metadata records (mcap.records) in file order, chunks opened; with
        salvage, those before the first damaged record."""
        return self._records()

    def _scan(self):
        if self._scanned is None:
            from mcap.records import Channel, Message, Metadata, Schema

            schemas, channels, counts, metadata = {}, {}, {}, {}
            for r in self._records():
                if isinstance(r, Message):
                    counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Metadata):
                    metadata.setdefault(r.name, {}).update(r.metadata)
            self._scanned = schemas, channels, counts, metadata
        return self._scanned

    # --- queries --------------------------------------------------------------------------------------

    def topics(self) -> dict[str, TopicInfo]:
        """Every topic of the log (with its type and message count), in channel order."""
        schemas, channels, counts, _ = self._scan()
        out = {}
        for cid, ch in channels.items():
            schema = schemas.get(ch.schema_id)
            n = counts.get(cid, 0) + (out[ch.topic].message_count if ch.topic in out else 0)
            out[ch.topic] = TopicInfo(ch.topic, schema.name if schema else "", n,
                                      ch.metadata.get("offered_qos_profiles", ""),
                                      schema.data.decode(errors="replace") if schema else "")
        return out

    def metadata(self) -> dict[str, dict[str, str]]:
        """The metadata records by name (e.g. ``dcubed_run``: task, goal, method, package version...)."""
        return {k: dict(v) for k, v in self._scan()[3].items()}

    def _message_records(self, topics):
        """(channel, schema or None, message record) in file order, optionally only some topics."""
        from mcap.records import Channel, Message, Schema

        wanted = set(topics) if topics is not None else None
        schemas, channels = {}, {}
        for r in self._records():
            if isinstance(r, Message):
                ch = channels.get(r.channel_id)
                if ch is not None and (wanted is None or ch.topic in wanted):
                    yield ch, schemas.get(ch.schema_id), r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Schema):
                schemas[r.id] = r

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Messages in file order (the recorder's order of arrival), optionally only some topics."""
        for ch, schema, r in self._message_records(topics):
            yield LogMessage(ch.topic, schema.name if schema else "", r.log_time, r.publish_time, r.data, r.sequence)

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[LogMessage, object]]:
        """``(LogMessage, message)`` with the message decoded by mcap_ros2 from the file's own schema
        (attribute access like the ROS message: ``msg.header.stamp.sec``, ``msg.position``...)."""
        from mcap_ros2.decoder import DecoderFactory

        factory, decoders = DecoderFactory(), {}
        for ch, schema, r in self._message_records(topics):
            if ch.id not in decoders:
                try:
                    decoders[ch.id] = factory.decoder_for(ch.message_encoding, schema)
                except Exception as e:  # noqa: BLE001
                    raise LogError(self.path, f"cannot decode topic {ch.topic}: schema "
                                              f"{schema.name if schema else '?'} does not parse ({e})") from None
            decode = decoders[ch.id]
            if decode is None:
                raise LogError(self.path, f"topic {ch.topic} is not ROS 2 CDR with a ros2msg schema")
            try:
                msg = decode(r.data)
            except Exception as e:  # noqa: BLE001
                raise LogError(self.path, f"a message of {ch.topic} at log time {r.log_time} does not "
                                          f"decode as {schema.name} ({type(e).__name__}: {e})") from None
            yield LogMessage(ch.topic, schema.name, r.log_time, r.publish_time, r.data, r.sequence), msg

    def ros_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[LogMessage, object]]:
        """``(LogMessage, message)`` deserialised by rclpy into the message classes (needs rclpy and the
        interface packages installed)."""
        from rclpy.serialization import deserialize_message

        from .msgdefs import message_class

        classes = {}
        for m in self.messages(topics):
            if m.type not in classes:
                classes[m.type] = message_class(m.type)
            yield m, deserialize_message(m.data, classes[m.type])

    def check(self) -> dict[str, TopicInfo]:
        """Read the whole file (CRCs included); raise ``LogError`` unless ``salvage``. Returns topics()."""
        return self.topics()


def open_log(path, salvage: bool = False):
    """A LogReader for a file; for a folder (a run's log folder or a rosbag2 bag) a LogSet of its files in
    order, with the same queries."""
    if Path(path).is_dir():
        from .bag import LogSet

        return LogSet(path, salvage=salvage)
    return LogReader(path, salvage=salvage)


RECOVERED = ".recovered"  # `dcubed log recover` writes <stem>.recovered.mcap beside a cut-off <stem>.mcap


def log_files(path) -> list[Path]:
    """A .mcap file -> [it]; a run folder -> its .mcap files in rotation order (``<stem>_<n>.mcap``), each
    cut-off file replaced by its recovered copy where `dcubed log recover` made one."""
    path = Path(path)
    if path.is_dir():
        def base(p):
            return p.stem[:-len(RECOVERED)] if p.stem.endswith(RECOVERED) else p.stem

        def key(p):
            stem, _, n = base(p).rpartition("_")
            return (stem, int(n)) if n.isdigit() else (base(p), -1)
        files = {}
        for p in path.glob("*.mcap"):
            if base(p) not in files or p.stem.endswith(RECOVERED):
                files[base(p)] = p
        return sorted(files.values(), key=key)
    return [path]


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time (ROS or mcap_ros2 decoded) -> ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


__all__ = ["LogError", "LogMessage", "LogReader", "TopicInfo", "open_log", "log_files", "stamp_ns"]
