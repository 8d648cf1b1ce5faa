"""Recovering a log cut off by a crash, and a log's one-screen description.

A recorder killed mid-run (SIGKILL, power loss) leaves an MCAP file without its summary and footer: our
reader salvages it, but rosbags ("File end magic is invalid") and mcap's seeking reader, the tools a user
would open it with, refuse it. ``recover(src, dst)`` rewrites it into a complete MCAP: every record before
the first damaged one (schemas, channels with their QoS metadata, metadata records, messages with their raw CDR bytes,
times and sequence numbers), then the summary and footer. The new file is written beside its destination
as ``.partial`` and renamed when complete, and the source is never touched.

    dcubed log recover runs/demo-x/log/log_0.mcap          # -> runs/demo-x/log/log_0.recovered.mcap
    dcubed log info runs/demo-x/log                        # topics, types, counts, duration
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .reader import RECOVERED, LogError, LogReader


@dataclass
class Recovery:
    source: Path
    output: Path | None  # None: the source was complete, nothing written
    messages: int
    problem: str | None  # what was wrong with the source (the reader's words)


def recovered_path(src) -> Path:
    src = Path(src)
    return src.with_name(src.stem + RECOVERED + ".mcap")


def recover(src, dst=None, force: bool = False) -> Recovery:
    """Rewrite the readable part of `src` into a complete MCAP at `dst` (default: <stem>.recovered.mcap).
    A complete source is left as it is (Recovery.output None) unless `force`. Raises LogError for a file
    that is not an MCAP log at all, or when dst is src."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src = Path(src)
    reader = LogReader(src, salvage=True)
    if reader.complete and reader.problem is None and not force:
        reader.check()  # every chunk's CRC: a complete file can still be corrupt inside
        if reader.problem is None:
            return Recovery(src, None, sum(t.message_count for t in reader.topics().values()), None)
    dst = Path(dst) if dst is not None else recovered_path(src)
    if dst.resolve() == src.resolve():
        raise LogError(src, "the recovered log must be another file than the one it is recovered from")
    tmp = dst.with_name(dst.name + ".partial")
    dst.parent.mkdir(parents=True, exist_ok=True)
    schema_ids, channel_ids, n = {}, {}, 0
    with open(tmp, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library=f"dcubed_ros log recover (from {src.name})")
        for record in reader.records():
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                channel_ids[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                                 schema_ids.get(record.schema_id, 0),
                                                                 dict(record.metadata))
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                n += 1
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, dst)
    return Recovery(src, dst, n, reader.problem)


def describe(path) -> str:
    """Topics (type, messages), time span and state of a log file or of a run / bag folder's files."""
    from .bag import bag_files

    lines = []
    for file in bag_files(path):
        try:
            reader = LogReader(file, salvage=True)
            topics = reader.topics()
        except LogError as e:
            lines.append(f"{file}: {e}")
            continue
        times = [m.log_time for m in reader.messages()]
        span = (max(times) - min(times)) / 1e9 if times else 0.0
        state = "complete" if reader.problem is None else f"CUT OFF: {reader.problem} (dcubed log recover {file})"
        lines.append(f"{file}: {sum(t.message_count for t in topics.values())} messages over {span:.2f} s, {state}")
        width = max((len(t) for t in topics), default=0)
        for topic, info in topics.items():
            lines.append(f"  {topic:<{width}}  {info.type}  {info.message_count}")
    if not lines:
        lines.append(f"{path}: no MCAP files")
    return "\n".join(lines)


def cut_off_logs(folder) -> list[Path]:
    """The .mcap files under `folder` (a recorder's output folder) that end without a footer and have not
    been recovered beside themselves: the logs of a recorder that was killed."""
    out = []
    for path in sorted(Path(folder).glob("**/*.mcap")):
        if path.stem.endswith(RECOVERED) or recovered_path(path).exists():
            continue
        try:
            if not LogReader(path, salvage=True).complete:
                out.append(path)
        except LogError:
            continue
    return out
