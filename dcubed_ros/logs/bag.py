"""rosbag2 bag folders: a run's log folder is a bag that rosbag2's tools and rosbags open, and any bag folder
(ours or one rosbag2 or rosbags wrote, MCAP storage) reads as one log.

A bag is a folder of storage files plus ``metadata.yaml`` (top key ``rosbag2_bagfile_information``, version
8: files in order, per-file and per-topic message counts, start time and duration, and each topic's name,
type, serialisation format and offered QoS). ``RunWriter`` writes it when it closes (a recorder killed
before that leaves no metadata.yaml: readers fall back on the files' own order, and ``dcubed log recover``
mends each file). The type description hash (RIHS01) is left empty: it needs every nested type's
description, and rosbag2 and rosbags read the bag without it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

import yaml

from .reader import LogError, LogMessage, LogReader, TopicInfo, log_files

METADATA = "metadata.yaml"
VERSION = 8


def write_metadata(folder, files: list[dict], topics: dict[str, dict], custom: dict | None = None) -> Path:
    """metadata.yaml for `files` ([{path, first, last, count}], log times in ns, in order) and `topics`
    ({name: {type, count, offered_qos}}); written through a temporary file and renamed."""
    folder = Path(folder)
    starts = [f["first"] for f in files if f["count"]]
    ends = [f["last"] for f in files if f["count"]]
    start = min(starts) if starts else 0
    info = {
        "version": VERSION, "storage_identifier": "mcap",
        "relative_file_paths": [Path(f["path"]).name for f in files],
        "duration": {"nanoseconds": (max(ends) - start) if ends else 0},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(f["count"] for f in files),
        "topics_with_message_count": [
            {"topic_metadata": {"name": name, "type": t["type"], "serialization_format": "cdr",
                                "offered_qos_profiles": t.get("offered_qos") or "", "type_description_hash": ""},
             "message_count": t["count"]} for name, t in topics.items()],
        "compression_format": "", "compression_mode": "",
        "files": [{"path": Path(f["path"]).name, "starting_time": {"nanoseconds_since_epoch": f["first"] or 0},
                   "duration": {"nanoseconds": (f["last"] - f["first"]) if f["count"] else 0},
                   "message_count": f["count"]} for f in files],
        "custom_data": {str(k): str(v) for k, v in (custom or {}).items()} or None,
        "ros_distro": "jazzy",
    }
    tmp = folder / (METADATA + ".partial")
    tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
    os.replace(tmp, folder / METADATA)
    return folder / METADATA


def bag_files(folder) -> list[Path]:
    """A folder's MCAP files in bag order: metadata.yaml's relative_file_paths when it is there (LogError
    when it names a file that is missing or is not MCAP storage), else the files' rotation order; a file
    -> [it]."""
    folder = Path(folder)
    if not folder.is_dir():
        return [folder]
    meta = folder / METADATA
    if not meta.is_file():
        return log_files(folder)
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        names = list(info["relative_file_paths"])
        storage = info.get("storage_identifier", "")
    except Exception as e:  # noqa: BLE001
        raise LogError(meta, f"not a rosbag2 metadata file ({type(e).__name__}: {e})") from None
    if storage != "mcap":
        raise LogError(meta, f"the bag's storage is {storage!r}; only MCAP bags are read")
    files = [folder / n for n in names]
    missing = [str(f.name) for f in files if not f.is_file()]
    if missing:
        raise LogError(meta, f"names {', '.join(missing)}, which the folder does not have")
    return files


class LogSet:
    """Several MCAP files read as one log (a bag or run folder, files in order): LogReader's queries."""

    def __init__(self, folder, salvage: bool = False):
        self.path = Path(folder)
        files = bag_files(self.path)
        if not files:
            raise LogError(self.path, "a folder without MCAP files (not a bag or run folder)")
        self.readers = [LogReader(f, salvage=salvage) for f in files]
        self.salvage = salvage

    @property
    def problem(self) -> str | None:
        found = [f"{r.path.name}: {r.problem}" for r in self.readers if r.problem]
        return "; ".join(found) or None

    @property
    def complete(self) -> bool:
        return all(r.complete for r in self.readers)

    def topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for r in self.readers:
            for topic, info in r.topics().items():
                n = info.message_count + (out[topic].message_count if topic in out else 0)
                out[topic] = info._replace(message_count=n)
        return out

    def metadata(self) -> dict[str, dict[str, str]]:
        return self.readers[0].metadata()

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        for r in self.readers:
            yield from r.messages(topics)

    def decoded(self, topics: Iterable[str] | None = None):
        for r in self.readers:
            yield from r.decoded(topics)

    def ros_messages(self, topics: Iterable[str] | None = None):
        for r in self.readers:
            yield from r.ros_messages(topics)

    def check(self) -> dict[str, TopicInfo]:
        return self.topics()
