"""Writing MCAP logs in the ROS 2 profile: ``ros2msg`` schemas with the full definition text, ``cdr``
channels, messages written as the raw CDR bytes they arrived in (never re-serialised).

* ``LogWriter``: one file. Chunked (zstd by default), and every byte the MCAP writer hands over goes
  straight to the operating system (no user-space buffer), so a process killed at any moment leaves a
  file that holds everything up to its last finished chunk; ``flush()`` (called by ``RunWriter`` every
  ``flush_interval_s``) finishes the chunk in progress, bounding what a crash can lose. ``close()``
  writes the summary and footer.
* ``RunWriter``: a run folder of such files, ``<stem>_0.mcap``, ``<stem>_1.mcap``, ..., starting a new
  file after ``max_bytes`` or ``max_duration_s``; each file carries all schemas, channels and the run
  metadata, so each one reads on its own.

Metadata: a ``dcubed_run`` record (task, goal, method, package version, run name, file index, start
time, host, ...: all strings), and per channel ``offered_qos_profiles`` as rosbag2 writes it.
"""
from __future__ import annotations

import datetime as _dt
import os
import socket
import time
from pathlib import Path

from . import msgdefs
from . import qos as qos_mod

RUN_METADATA = "dcubed_run"
PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"


def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("dcubed_ros")
    except Exception:  # noqa: BLE001 (not installed: a source checkout)
        return "unknown"


class _Sink:
    """A write-only file for ``mcap.writer.Writer`` that hands each write to the OS at once (os.write),
    so the file on disk is always everything written so far, whatever happens to this process."""

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.offset = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
            self.offset += n
        return len(data)

    def tell(self) -> int:
        return self.offset

    def flush(self):
        pass

    def fsync(self):
        os.fsync(self.fd)

    def close(self):
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class LogWriter:
    """One MCAP file in the ROS 2 profile. ``add_channel`` then ``write(topic, raw_cdr, log_time_ns)``."""

    def __init__(self, path, metadata: dict | None = None, chunk_size: int = 512 * 1024,
                 compression: str = "zstd", library: str | None = None):
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                 "": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression must be one of zstd, lz4, none, not {compression!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._sink = _Sink(self.path)
        self._writer = Writer(self._sink, chunk_size=int(chunk_size), compression=kinds[compression])
        self._writer.start(profile=PROFILE, library=library or f"dcubed_ros {package_version()} (mcap)")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._pending = 0          # bytes in the chunk in progress
        self.message_count = 0
        self.topic_counts: dict[str, int] = {}
        self.first_log_time = None
        self.last_log_time = None
        self.closed = False
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # --- set-up ---------------------------------------------------------------------------------------

    def add_metadata(self, name: str, data: dict):
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_channel(self, topic: str, msg_type: str, definition: str | None = None,
                    offered_qos: list[dict] | str | None = None) -> int:
        """Register ``topic`` of ROS type ``msg_type`` (schema text built from the installed .msg files
        unless ``definition`` is given). Registering a topic again with the same type is a no-op."""
        msg_type = msgdefs.normalize_type(msg_type)
        if topic in self._channels:
            cid, known = self._channels[topic]
            if known != msg_type:
                raise ValueError(f"{self.path}: topic {topic} already registered as {known}, not {msg_type}")
            return cid
        if msg_type not in self._schemas:
            text = definition if definition is not None else msgdefs.full_text(msg_type)
            self._schemas[msg_type] = self._writer.register_schema(msg_type, SCHEMA_ENCODING, text.encode())
        if isinstance(offered_qos, list):
            offered_qos = qos_mod.dump(offered_qos)
        meta = {"offered_qos_profiles": offered_qos} if offered_qos else {}
        cid = self._writer.register_channel(topic, MESSAGE_ENCODING, self._schemas[msg_type], meta)
        self._channels[topic] = (cid, msg_type)
        return cid

    @property
    def topics(self) -> dict[str, str]:
        return {t: typ for t, (_, typ) in self._channels.items()}

    # --- data -----------------------------------------------------------------------------------------

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None, sequence: int = 0):
        """Append one message: ``data`` is the CDR payload as received (a raw subscription's bytes)."""
        if topic not in self._channels:
            raise KeyError(f"{self.path}: topic {topic} has no channel; add_channel it first")
        cid = self._channels[topic][0]
        log_time = int(log_time)
        chunks_before = self._sink.offset
        self._writer.add_message(cid, log_time, bytes(data), int(publish_time if publish_time else log_time),
                                 int(sequence))
        self._pending = 0 if self._sink.offset != chunks_before else self._pending + len(data) + 31
        self.message_count += 1
        self.topic_counts[topic] = self.topic_counts.get(topic, 0) + 1
        if self.first_log_time is None:
            self.first_log_time = log_time
        self.last_log_time = log_time if self.last_log_time is None else max(self.last_log_time, log_time)

    def flush(self):
        """Finish the chunk in progress (if it holds messages): it is on disk when this returns."""
        self._writer.flush()
        self._pending = 0

    @property
    def size(self) -> int:
        """Bytes on disk plus (uncompressed) bytes waiting in the chunk in progress."""
        return self._sink.offset + self._pending

    def close(self, fsync: bool = True):
        """Write the last chunk, the summary and the footer; the file is then complete."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            if fsync:
                self._sink.fsync()
        finally:
            self._sink.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RunWriter:
    """A run folder of MCAP files rotated by size and/or duration.

    ``topics`` registered with ``add_topic`` go into every file. ``write`` starts the next file first when
    the current one has reached ``max_bytes`` (0 = no limit; counted as the bytes on disk plus the
    uncompressed chunk in progress; the summary written at close, which repeats the schemas, comes on
    top) or spans ``max_duration_s`` of log time (0 = no limit). ``tick()`` (call it periodically) flushes the chunk in progress every
    ``flush_interval_s`` (0 = only when chunks fill)."""

    def __init__(self, folder, stem: str = "log", run_metadata: dict | None = None, max_bytes: int = 0,
                 max_duration_s: float = 0.0, flush_interval_s: float = 1.0, chunk_size: int = 512 * 1024,
                 compression: str = "zstd", clock=time.monotonic):
        self.folder = Path(folder)
        self.stem = stem
        self.max_bytes = int(max_bytes)
        self.max_duration_ns = int(float(max_duration_s) * 1e9)
        self.flush_interval = float(flush_interval_s)
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self.clock = clock
        self.run_metadata = {"run_name": self.folder.name, "package_version": package_version(),
                             "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
                             "host": socket.gethostname()}
        self.run_metadata.update({k: str(v) for k, v in (run_metadata or {}).items()})
        self._topics: dict[str, tuple[str, str | None, object]] = {}
        self.paths: list[Path] = []
        self.writer: LogWriter | None = None
        self._last_flush = clock()
        self._dirty = False
        self.message_count = 0
        self._files: list[dict] = []  # the closed files: path, first and last log time, message count
        self._topic_counts: dict[str, int] = {}
        self._open_next()

    def _open_next(self):
        index = len(self.paths)
        path = self.folder / f"{self.stem}_{index}.mcap"
        meta = dict(self.run_metadata, file_index=str(index))
        if index:
            meta["previous_file"] = self.paths[-1].name
        self.writer = LogWriter(path, {RUN_METADATA: meta}, chunk_size=self.chunk_size,
                                compression=self.compression)
        for topic, (msg_type, definition, offered) in self._topics.items():
            self.writer.add_channel(topic, msg_type, definition, offered)
        self.paths.append(path)
        self._dirty = False

    def add_topic(self, topic: str, msg_type: str, definition: str | None = None, offered_qos=None):
        if topic in self._topics:
            return
        msg_type = msgdefs.normalize_type(msg_type)
        if definition is None:
            definition = msgdefs.full_text(msg_type)
        self._topics[topic] = (msg_type, definition, offered_qos)
        self.writer.add_channel(topic, msg_type, definition, offered_qos)

    @property
    def topics(self) -> dict[str, str]:
        return {t: v[0] for t, v in self._topics.items()}

    def _full(self, log_time: int) -> bool:
        w = self.writer
        if not w.message_count:
            return False
        if self.max_bytes and w.size >= self.max_bytes:
            return True
        return bool(self.max_duration_ns and log_time - w.first_log_time >= self.max_duration_ns)

    def _finish_file(self):
        w = self.writer
        w.close()
        self._files.append({"path": w.path, "first": w.first_log_time, "last": w.last_log_time,
                            "count": w.message_count})
        for topic, n in w.topic_counts.items():
            self._topic_counts[topic] = self._topic_counts.get(topic, 0) + n

    def rotate(self):
        """Close the current file and start the next one."""
        self._finish_file()
        self._open_next()

    def write(self, topic: str, data: bytes, log_time: int | None = None, publish_time: int | None = None):
        log_time = time.time_ns() if log_time is None else int(log_time)
        if self._full(log_time):
            self.rotate()
        self.writer.write(topic, data, log_time, publish_time)
        self.message_count += 1
        self._dirty = True

    def tick(self):
        """Flush the chunk in progress if ``flush_interval_s`` has passed since the last flush."""
        now = self.clock()
        if self.flush_interval and self._dirty and now - self._last_flush >= self.flush_interval:
            self.writer.flush()
            self._dirty = False
            self._last_flush = now

    def close(self):
        """Close the last file and write the folder's metadata.yaml: the run is then a rosbag2 bag (bag.py)."""
        if self.writer is None or self.writer.closed:
            return
        self._finish_file()
        from .bag import write_metadata

        topics = {t: {"type": msg_type, "count": self._topic_counts.get(t, 0),
                      "offered_qos": offered if isinstance(offered, str) or offered is None else qos_mod.dump(offered)}
                  for t, (msg_type, _, offered) in self._topics.items()}
        write_metadata(self.folder, self._files, topics, self.run_metadata)


def default_run_name(prefix: str = "") -> str:
    return prefix + _dt.datetime.now().strftime("%Y%m%d_%H%M%S")
