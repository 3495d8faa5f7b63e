"""Container backends: list topics and yield raw messages in log-time order.

- ROS 1 `.bag`: rosbags' `rosbag1.Reader`.
- Bare `.mcap` and ROS 2 bags with MCAP storage: the `mcap` library (several files merged in time).
- ROS 2 bags with sqlite3 storage: the standard `sqlite3` module on the rosbag2 schema.
ROS 2 bag folders are opened from their `metadata.yaml`, whose `storage_identifier` may be empty
(the storage is then told by the files' extension).
"""

from __future__ import annotations

import heapq
import logging
import sqlite3
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from evproc.io.errors import LogFormatError

logger = logging.getLogger(__name__)

RawMessage = tuple[str, int, bytes]  # topic, log time (ns), serialised data


def ros2_typename(name: str) -> str:
    """`pkg/Type` → `pkg/msg/Type` (ROS 2 spelling); already-spelled names are kept."""
    parts = name.strip("/").split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int
    definition: str = ""
    definition_encoding: str = ""  # "ros1msg", "ros2msg", "ros2idl" or "" (none embedded)


class Backend:
    """Common interface of the containers."""

    format: str
    cdr: bool
    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - overridden
        pass


class Rosbag1Backend(Backend):
    format = "rosbag1"
    cdr = False

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag1 import Reader, ReaderError

        self._reader = Reader(path)
        try:
            self._reader.open()
        except ReaderError as exc:
            raise LogFormatError(f"not a readable ROS 1 bag: {exc}", path) from None
        self.topics = {}
        for conn in self._reader.connections:
            msgtype = ros2_typename(conn.msgtype)
            info = self.topics.get(conn.topic)
            if info is None:
                self.topics[conn.topic] = TopicInfo(conn.topic, msgtype, conn.msgcount, conn.msgdef.data, "ros1msg")
            else:
                info.count += conn.msgcount
        counts = sum(t.count for t in self.topics.values())
        self.start_ns = int(self._reader.start_time) if counts else 0
        self.end_ns = int(self._reader.end_time) - 1 if counts else 0  # rosbags: time *after* the last message

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        for conn, t_ns, raw in self._reader.messages(connections=conns):
            yield conn.topic, int(t_ns), raw

    def close(self) -> None:
        self._reader.close()


class McapBackend(Backend):
    """One or more MCAP files with ROS 2 CDR messages (several files are merged by log time)."""

    format = "mcap"
    cdr = True

    def __init__(self, files: list[Path], display: Path) -> None:
        from mcap.reader import make_reader

        self._files = []
        self._readers = []
        self.topics = {}
        starts, ends = [], []
        for path in files:
            handle = path.open("rb")
            self._files.append(handle)
            try:
                reader = make_reader(handle)
                summary = reader.get_summary()
            except Exception as exc:  # the mcap library raises many classes on corrupt files
                raise LogFormatError(f"not a readable MCAP file: {exc}", path) from None
            self._readers.append(reader)
            if summary is None:
                raise LogFormatError("MCAP file has no summary section (unfinished recording?)", path)
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            for cid, channel in summary.channels.items():
                if channel.message_encoding != "cdr":
                    logger.info("%s: skipping topic %s with encoding %s", path, channel.topic, channel.message_encoding)
                    continue
                schema = summary.schemas.get(channel.schema_id)
                name = ros2_typename(schema.name) if schema else ""
                info = self.topics.get(channel.topic)
                if info is None:
                    text = schema.data.decode(errors="replace") if schema else ""
                    info = TopicInfo(channel.topic, name, 0, text, schema.encoding if schema else "")
                    self.topics[channel.topic] = info
                info.count += int(counts.get(cid, 0))
            if summary.statistics and summary.statistics.message_count:
                starts.append(summary.statistics.message_start_time)
                ends.append(summary.statistics.message_end_time)
        self.start_ns = int(min(starts)) if starts else 0
        self.end_ns = int(max(ends)) if ends else 0
        self._display = display

    def _iter_one(self, reader: Any, topics: list[str]) -> Iterator[RawMessage]:
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            yield channel.topic, int(message.log_time), message.data

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        wanted = [t for t in topics if t in self.topics]
        if not wanted:
            return
        streams = [self._iter_one(r, wanted) for r in self._readers]
        yield from streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda m: m[1])

    def close(self) -> None:
        for handle in self._files:
            handle.close()


class SqliteBackend(Backend):
    """ROS 2 bag sqlite3 storage (`.db3` files; schema of rosbag2 versions 1–9)."""

    format = "rosbag2"
    cdr = True

    def __init__(self, files: list[Path], meta_types: dict[str, str]) -> None:
        self._dbs = []
        self.topics = {}
        self._ids: list[dict[int, str]] = []
        starts, ends = [], []
        for path in files:
            try:
                db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
                tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                if not {"topics", "messages"} <= tables:
                    raise LogFormatError("sqlite file has no rosbag2 tables", path)
                defs = {}
                if "message_definitions" in tables:
                    for typ, enc, text in db.execute(
                        "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"
                    ):
                        defs[typ] = (text or "", enc or "")
                ids = {}
                for tid, name, typ, fmt in db.execute("SELECT id, name, type, serialization_format FROM topics"):
                    if fmt != "cdr":
                        logger.info("%s: skipping topic %s with serialization %s", path, name, fmt)
                        continue
                    ids[tid] = name
                    info = self.topics.get(name)
                    if info is None:
                        text, enc = defs.get(typ, ("", ""))
                        self.topics[name] = info = TopicInfo(name, ros2_typename(typ), 0, text, enc)
                for tid, count, tmin, tmax in db.execute(
                    "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages GROUP BY topic_id"
                ):
                    if tid in ids:
                        self.topics[ids[tid]].count += count
                        starts.append(tmin)
                        ends.append(tmax)
            except sqlite3.DatabaseError as exc:
                raise LogFormatError(f"not a readable rosbag2 sqlite3 file: {exc}", path) from None
            self._dbs.append(db)
            self._ids.append(ids)
        self.start_ns = int(min(starts)) if starts else 0
        self.end_ns = int(max(ends)) if ends else 0

    def _iter_one(self, db: sqlite3.Connection, ids: dict[int, str], topics: set[str]) -> Iterator[RawMessage]:
        wanted = [tid for tid, name in ids.items() if name in topics]
        if not wanted:
            return
        marks = ",".join("?" * len(wanted))
        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY timestamp, id"
        for tid, t_ns, data in db.execute(query, wanted):
            yield ids[tid], int(t_ns), data

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        wanted = set(topics)
        streams = [self._iter_one(db, ids, wanted) for db, ids in zip(self._dbs, self._ids, strict=True)]
        yield from heapq.merge(*streams, key=lambda m: m[1])

    def close(self) -> None:
        for db in self._dbs:
            db.close()


def _open_rosbag2(folder: Path) -> Backend:
    meta_path = folder / "metadata.yaml"
    try:
        meta = yaml.safe_load(meta_path.read_text())["rosbag2_bagfile_information"]
    except OSError as exc:
        raise LogFormatError(f"cannot read metadata.yaml: {exc.strerror}", folder) from None
    except (yaml.YAMLError, TypeError, KeyError):
        raise LogFormatError("metadata.yaml is not rosbag2 metadata", meta_path) from None
    if meta.get("compression_mode"):
        raise LogFormatError(f"compressed rosbag2 ({meta.get('compression_format')}) is not supported", folder)
    rel = meta.get("relative_file_paths") or []
    files = [folder / p for p in rel] if rel else sorted(folder.glob("*.mcap")) + sorted(folder.glob("*.db3"))
    missing = [f for f in files if not f.exists()]
    if missing:
        raise LogFormatError(f"storage file listed in metadata.yaml is missing: {missing[0].name}", folder)
    if not files:
        raise LogFormatError("rosbag2 folder holds no storage file", folder)
    storage = meta.get("storage_identifier") or ""
    if not storage:  # seen in real recordings: tell the storage by the files' extension
        storage = "mcap" if all(f.suffix == ".mcap" for f in files) else "sqlite3"
    meta_types = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in meta.get("topics_with_message_count") or []
    }
    if storage == "mcap":
        backend: Backend = McapBackend(files, folder)
    elif storage == "sqlite3":
        backend = SqliteBackend(files, meta_types)
    else:
        raise LogFormatError(f"rosbag2 storage {storage!r} is not supported (mcap and sqlite3 are)", folder)
    backend.format = "rosbag2"
    return backend


def open_backend(path: Path) -> Backend:
    """Open the container at `path` by its kind: bag folder, `.bag`, `.mcap` (or by magic bytes)."""
    if not path.exists():
        raise LogFormatError("no such file or folder", path)
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise LogFormatError("folder is not a ROS 2 bag (no metadata.yaml)", path)
        return _open_rosbag2(path)
    try:
        with path.open("rb") as fh:
            magic = fh.read(13)
    except OSError as exc:
        raise LogFormatError(f"cannot read: {exc.strerror}", path) from None
    if not magic:
        raise LogFormatError("file is empty", path)
    if magic.startswith(b"\x89MCAP0\r\n"):
        return McapBackend([path], path)
    if magic.startswith(b"#ROSBAG V2.0"):
        return Rosbag1Backend(path)
    if magic.startswith(b"SQLite format"):
        return SqliteBackend([path], {})
    if path.name == "metadata.yaml":
        return _open_rosbag2(path.parent)
    raise LogFormatError("not a ROS 1 bag, ROS 2 bag or MCAP file (unknown file signature)", path)
