"""Container backends: list topics and yield raw messages in log-time order.

- ROS 1 `.bag`: rosbags' `rosbag1.Reader`.
- Bare `.mcap` and ROS 2 bags with MCAP storage: the `mcap` library (several files merged in time).
- ROS 2 bags with sqlite3 storage: the standard `sqlite3` module on the rosbag2 schema.
ROS 2 bag folders are opened from their `metadata.yaml`, whose `storage_identifier` may be empty
(the storage is then told by the files' extension).
"""

from __future__ import annotations

import bisect
import copy
import heapq
import logging
import os
import sqlite3
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import Any

import yaml

from evproc.io.errors import LogFormatError

try:  # the MCAP chunk CRC (IEEE): zlib-ng's is SIMD, 11 GB/s against zlib's 3.4 here (218 MB a 10 s log)
    from zlib_ng.zlib_ng import crc32 as _crc32
except ImportError:  # (a platform without its wheel)
    from zlib import crc32 as _crc32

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
    damage: str | None = None
    """What could not be read of a damaged (e.g. truncated) container, or None."""

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        raise NotImplementedError

    def reopened(self) -> Backend | None:
        """The same container through handles of its own (a forked reader's), what was parsed at
        opening kept; None where the container must be opened again (`open_backend`)."""
        return None

    def close(self) -> None:  # pragma: no cover - overridden
        pass


class Rosbag1Backend(Backend):
    format = "rosbag1"
    cdr = False

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag1 import Reader, ReaderError

        self._scan: _Ros1Scan | None = None
        self._reader = Reader(path)
        try:
            try:
                self._reader.open()
            except (AssertionError, IndexError, KeyError, ValueError, struct.error) as exc:  # rosbags' checks on a damaged index
                raise ReaderError(f"damaged index: {type(exc).__name__} {exc}".strip()) from None
        except ReaderError as exc:  # unindexed (recording cut short) or damaged index: scan records
            self._scan = _Ros1Scan(path, f"damaged ROS 1 bag ({exc})")
            self.topics, self.start_ns, self.end_ns = self._scan.topics, self._scan.start_ns, self._scan.end_ns
            self.damage = self._scan.damage
            if not self.topics:
                raise LogFormatError(f"not a readable ROS 1 bag: {exc}", path) from None
            return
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
        if self._scan is not None:
            yield from self._scan.messages(wanted)
            return
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        for conn, t_ns, raw in self._reader.messages(connections=conns):
            yield conn.topic, int(t_ns), raw

    def close(self) -> None:
        if self._scan is None:
            self._reader.close()


def _size_text(n_bytes: int) -> str:
    """A byte count for a message: bytes, KiB or MiB ("0.00 MiB" said nothing of a small file)."""
    if n_bytes < 1024:
        return f"{n_bytes} bytes"
    if n_bytes < 2**20:
        return f"{n_bytes / 1024:.1f} KiB"
    return f"{n_bytes / 2**20:.2f} MiB"


class _Ros1Scan:
    """Sequential reader of a ROS 1 bag's records (format 2.0) for bags without a usable index.

    Records: `u32 header_len, header (u32 len + "name=value" fields), u32 data_len, data`; op 0x05
    chunks hold connection (0x07) and message (0x02) records, compressed `none`, `bz2` or `lz4`.
    Reading stops at the first damaged record; messages come in file order.
    """

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.conns: dict[int, TopicInfo] = {}
        self.topics: dict[str, TopicInfo] = {}
        start, end, count, good = None, None, 0, 13
        for kind, conn, t_ns, _data, position in self._records():
            if kind == "conn":
                continue
            info = self.conns.get(conn)
            if info is not None:
                info.count += 1
                count += 1
                start = t_ns if start is None else min(start, t_ns)
                end = t_ns if end is None else max(end, t_ns)
            good = position
        self.start_ns, self.end_ns = (start or 0), (end or 0)
        size = path.stat().st_size
        lost = max(size - good, 0)
        self.damage = (
            f"{reason}; read {count} messages from the intact first {_size_text(good)}, "
            f"{_size_text(lost)} ({100 * lost / max(size, 1):.1f} %) at the end could not be read"
        )
        if self.topics:  # (none: the bag is refused, in one line)
            logger.warning("%s: %s", path, self.damage)

    @staticmethod
    def _fields(header: bytes) -> dict[str, bytes]:
        fields, pos = {}, 0
        while pos + 4 <= len(header):
            (n,) = struct.unpack_from("<I", header, pos)
            pos += 4
            name, _, value = header[pos : pos + n].partition(b"=")
            fields[name.decode(errors="replace")] = value
            pos += n
        return fields

    def _parse(self, buf: bytes | memoryview, pos: int, end: int) -> Iterator[tuple[int, dict[str, bytes], memoryview, int]]:
        view = memoryview(buf)
        while pos + 4 <= end:
            (hlen,) = struct.unpack_from("<I", view, pos)
            if pos + 8 + hlen > end:
                return
            header = bytes(view[pos + 4 : pos + 4 + hlen])
            (dlen,) = struct.unpack_from("<I", view, pos + 4 + hlen)
            dstart = pos + 8 + hlen
            if dstart + dlen > end:
                return
            fields = self._fields(header)
            op = fields.get("op", b"\xff")[0]
            yield op, fields, view[dstart : dstart + dlen], dstart + dlen
            pos = dstart + dlen

    def _records(self) -> Iterator[tuple[str, int, int, memoryview, int]]:
        """Yield ("conn"|"msg", conn id, t_ns, data, file position after the record)."""
        import bz2

        import lz4.frame

        with self.path.open("rb") as fh:
            if fh.read(13) != b"#ROSBAG V2.0\n":
                return
            while True:
                head = fh.read(4)
                if len(head) < 4:
                    return
                (hlen,) = struct.unpack("<I", head)
                header = fh.read(hlen)
                size = fh.read(4)
                if len(header) < hlen or len(size) < 4:
                    return
                (dlen,) = struct.unpack("<I", size)
                payload = fh.read(dlen)
                if len(payload) < dlen:
                    return
                position = fh.tell()
                fields = self._fields(header)
                op = fields.get("op", b"\xff")[0]
                if op == 0x05:
                    compression = fields.get("compression", b"none").decode(errors="replace")
                    try:
                        if compression == "none":
                            inner: bytes = payload
                        elif compression == "bz2":
                            inner = bz2.decompress(payload)
                        elif compression == "lz4":
                            inner = lz4.frame.decompress(payload)
                        else:
                            return
                    except Exception:  # a damaged chunk: stop here
                        return
                    yield from self._inner(inner, position)
                elif op in (0x02, 0x07):
                    yield from self._inner_one(op, fields, memoryview(payload), position)

    def _inner(self, buf: bytes | memoryview, position: int) -> Iterator[tuple[str, int, int, memoryview, int]]:
        for op, fields, payload, _pos in self._parse(buf, 0, len(buf)):
            yield from self._inner_one(op, fields, payload, position)

    def _inner_one(self, op: int, fields: dict[str, bytes], payload: memoryview, position: int) -> Iterator[tuple[str, int, int, memoryview, int]]:
        if "conn" not in fields or len(fields["conn"]) != 4:
            return
        (conn,) = struct.unpack("<I", fields["conn"])
        if op == 0x07:
            if conn not in self.conns:
                c = self._fields(bytes(payload))
                topic = fields.get("topic", c.get("topic", b"")).decode(errors="replace")
                msgtype = ros2_typename(c.get("type", b"").decode(errors="replace"))
                info = self.topics.get(topic)
                if info is None:
                    info = TopicInfo(topic, msgtype, 0, c.get("message_definition", b"").decode(errors="replace"), "ros1msg")
                    self.topics[topic] = info
                self.conns[conn] = info
            yield "conn", conn, 0, payload, position
        elif op == 0x02 and "time" in fields and len(fields["time"]) == 8:
            sec, nsec = struct.unpack("<II", fields["time"])
            yield "msg", conn, sec * 1_000_000_000 + nsec, payload, position

    def messages(self, topics: set[str]) -> Iterator[RawMessage]:
        for kind, conn, t_ns, data, _pos in self._records():
            if kind == "msg":
                info = self.conns.get(conn)
                if info is not None and info.name in topics:
                    yield info.name, t_ns, bytes(data)


_CHUNK_HEAD = struct.Struct("<QQQII")  # message_start_time, message_end_time, uncompressed_size, crc, compression length
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_MCAP_COMPRESSIONS = ("", "zstd", "lz4")


def _mcap_chunk_records(record: bytes, zstd: Any) -> bytes:
    """The decompressed records of an MCAP chunk record (opcode, length and body), `zstd` a
    `zstandard.ZstdDecompressor`; damage raises `ValueError`, `struct.error` or a decompressor's
    error (not `InputError`: the reader records it as damage)."""
    _start, _end, size, crc, clen = _CHUNK_HEAD.unpack_from(record, 9)
    pos = 9 + _CHUNK_HEAD.size
    compression = record[pos : pos + clen].decode()
    (dlen,) = struct.unpack_from("<Q", record, pos + clen)
    pos += clen + 8
    if pos + dlen > len(record):
        raise ValueError(f"MCAP chunk truncated ({len(record) - pos} of {dlen} bytes)")
    if compression == "":
        out = record[pos : pos + dlen]
    elif compression == "zstd":
        out = zstd.decompress(memoryview(record)[pos : pos + dlen], max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        out = lz4.frame.decompress(memoryview(record)[pos : pos + dlen])
    else:
        raise ValueError(f"unsupported MCAP chunk compression {compression!r}")
    if crc and _crc32(out) != crc:  # (0: not computed by the writer)
        raise ValueError("MCAP chunk CRC mismatch (its bytes were damaged)")
    return out


@dataclass(frozen=True, slots=True)
class McapSchema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class McapChannel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True, slots=True)
class McapStatistics:
    message_count: int
    schema_count: int
    channel_count: int
    attachment_count: int
    metadata_count: int
    chunk_count: int
    message_start_time: int
    message_end_time: int
    channel_message_counts: dict[int, int]


@dataclass(frozen=True, slots=True)
class McapChunkIndex:
    message_start_time: int
    message_end_time: int
    chunk_start_offset: int
    chunk_length: int
    message_index_offsets: dict[int, int]
    message_index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


@dataclass
class McapSummary:
    """An MCAP file's summary section, with the `mcap` library's `Summary` attributes we read."""

    schemas: dict[int, McapSchema]
    channels: dict[int, McapChannel]
    chunk_indexes: list[McapChunkIndex]
    statistics: McapStatistics | None


class NotPlainSummary(Exception):
    """Raised by `read_mcap_summary`: the summary section is not one it reads (damaged, unusual
    or too large); the `mcap` library reads it instead. Not an `EvprocError`: no input error yet."""


class _Fields:
    """Little-endian fields of one record's content, each read within it (`NotPlainSummary` past it)."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: memoryview, pos: int, end: int) -> None:
        self.buf, self.pos, self.end = buf, pos, end

    def take(self, fmt: struct.Struct) -> tuple[Any, ...]:
        if self.pos + fmt.size > self.end:
            raise NotPlainSummary
        out = fmt.unpack_from(self.buf, self.pos)
        self.pos += fmt.size
        return out

    def raw(self) -> bytes:
        (n,) = self.take(_U32)
        if self.pos + n > self.end:
            raise NotPlainSummary
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def text(self) -> str:
        try:
            return self.raw().decode()
        except UnicodeDecodeError:
            raise NotPlainSummary from None

    def int_map(self, entry: struct.Struct) -> dict[int, int]:
        (n,) = self.take(_U32)
        stop = self.pos + n
        if stop > self.end or n % entry.size:
            raise NotPlainSummary
        out = dict(entry.iter_unpack(self.buf[self.pos : stop]))
        self.pos = stop
        return out

    def text_map(self) -> dict[str, str]:
        (n,) = self.take(_U32)
        stop = self.pos + n
        if stop > self.end:
            raise NotPlainSummary
        out, sub = {}, _Fields(self.buf, self.pos, stop)
        while sub.pos < stop:
            key = sub.text()
            out[key] = sub.text()
        self.pos = stop
        return out


_U16 = struct.Struct("<H")
_U16_U16 = struct.Struct("<HH")
_U32 = struct.Struct("<I")
_U64_U64 = struct.Struct("<QQ")
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")  # opcode 0x02, length 20, summary start, summary offset start, crc
_STATISTICS = struct.Struct("<QHIIIIQQ")
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQ")
_U64 = struct.Struct("<Q")
_U16_U64 = struct.Struct("<HQ")
_SUMMARY_OPCODES = {0x03, 0x04, 0x08, 0x0A, 0x0B, 0x0D, 0x0E}  # schema, channel, chunk/attachment index, ...
SUMMARY_MAX_BYTES = 64 << 20
"""A summary section larger than this is left to the `mcap` library, which reads it record by
record (a damaged footer's summary start could otherwise take the whole data section at once)."""


def read_mcap_summary(handle: Any) -> McapSummary | None:
    """The summary section of the MCAP file open as `handle` (None: the footer says there is
    none), read with `struct` instead of the `mcap` library's reader and its import. Raises
    `NotPlainSummary` for anything but plain records from the footer's summary start to the footer, or
    more than `SUMMARY_MAX_BYTES` of them (a damaged or unusual file: the library reads it, and
    says what is wrong)."""
    size = handle.seek(0, 2)
    if size < 8 + _FOOTER.size + 8:
        raise NotPlainSummary
    handle.seek(0)
    if handle.read(8) != _MCAP_MAGIC:
        raise NotPlainSummary
    handle.seek(size - 8 - _FOOTER.size)
    tail = handle.read(_FOOTER.size + 8)
    opcode, length, start, _offsets, _crc = _FOOTER.unpack_from(tail)
    if opcode != 0x02 or length != 20 or tail[_FOOTER.size:] != _MCAP_MAGIC:
        raise NotPlainSummary
    if start == 0:
        return None
    footer_at = size - 8 - _FOOTER.size
    if not 8 <= start <= footer_at or footer_at - start > SUMMARY_MAX_BYTES:
        raise NotPlainSummary
    summary = McapSummary({}, {}, [], None)
    if start == footer_at:
        return summary  # (an empty summary section)
    handle.seek(start)
    head = handle.read(_RECORD_HEAD.size)
    if (len(head) < _RECORD_HEAD.size or head[0] not in _SUMMARY_OPCODES
            or start + _RECORD_HEAD.size + _RECORD_HEAD.unpack(head)[1] > footer_at):
        raise NotPlainSummary  # (no summary record that fits where the footer says: checked before reading on)
    buf = memoryview(head + handle.read(footer_at - start - len(head)))
    pos = 0
    while pos < len(buf):
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos) if pos + 9 <= len(buf) else (None, 0)
        if opcode not in _SUMMARY_OPCODES or pos + 9 + length > len(buf):
            raise NotPlainSummary
        f = _Fields(buf, pos + 9, pos + 9 + length)
        if opcode == 0x03:
            (sid,) = f.take(_U16)
            schema = McapSchema(sid, f.text(), f.text(), f.raw())
            summary.schemas[schema.id] = schema
        elif opcode == 0x04:
            cid, schema_id = f.take(_U16_U16)
            channel = McapChannel(cid, schema_id, f.text(), f.text(), f.text_map())
            summary.channels[channel.id] = channel
        elif opcode == 0x0B:
            summary.statistics = McapStatistics(*f.take(_STATISTICS), f.int_map(_U16_U64))
        elif opcode == 0x08:
            head = f.take(_CHUNK_INDEX_HEAD)
            offsets = f.int_map(_U16_U64)
            (index_length,) = f.take(_U64)
            compression = f.text()
            sizes = f.take(_U64_U64)
            summary.chunk_indexes.append(McapChunkIndex(*head, offsets, index_length, compression, *sizes))
        else:  # attachment and metadata indexes, summary offsets: not read
            f.pos = f.end
        if f.pos != f.end:  # (a record may grow fields in a later version: the library reads it)
            raise NotPlainSummary
        pos = f.end
    return summary


class DamageAtEnd(ValueError):
    """Damage a backend found and read past (`Log._raw_messages` says so without "the rest is not
    read"): raised once its readable messages have all been given. `parts`: its sentences, each
    said once per log (another pass over other topics finds the same chunks); `lost`: messages
    per topic the summary lists that were not found."""

    def __init__(self, parts: list[str], lost: dict[str, int] | None = None) -> None:
        super().__init__("; ".join(parts))
        self.parts, self.lost = parts, dict(lost or {})


class _IndexedMcap:
    """An MCAP file with a summary section: topics from the summary, messages in log-time order."""

    def __init__(self, path: Path, handle: Any) -> None:
        self.path = path
        self.handle = handle
        self._reader: Any = None
        try:
            summary: Any = read_mcap_summary(handle)
        except NotPlainSummary:
            summary = self.reader.get_summary()
        if summary is None:
            raise LogFormatError("MCAP file has no summary section", path)
        self.summary = summary
        self.size = handle.seek(0, 2)
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        self.channels = [(c, summary.schemas.get(c.schema_id), int(counts.get(cid, 0))) for cid, c in summary.channels.items()]
        stats = summary.statistics
        self.span = (stats.message_start_time, stats.message_end_time) if stats and stats.message_count else None
        self.damage: str | None = None

    @property
    def reader(self) -> Any:
        """The `mcap` library's reader of this file (made on first use: most reads need none)."""
        if self._reader is None:
            from mcap.reader import make_reader

            self.handle.seek(0)  # (it reads the magic where the handle is)
            self._reader = make_reader(self.handle)
        return self._reader

    def messages(self, topics: list[str]) -> Iterator[RawMessage]:
        """Messages of `topics` in the `mcap` library's log-time order (log time, chunk offset,
        record index), read chunk by chunk from the chunk indexes."""
        import zstandard

        chunks = self.summary.chunk_indexes
        if not chunks or any(ci.compression not in _MCAP_COMPRESSIONS for ci in chunks):
            yield from self._library_messages(topics)
            return
        wanted = {cid: c.topic for cid, c in self.summary.channels.items() if c.topic in topics}
        if not wanted:
            return
        # chunks without message indexes may hold any channel (as in the library)
        chunks = [ci for ci in chunks if not ci.message_index_offsets or not wanted.keys().isdisjoint(ci.message_index_offsets)]
        chunks.sort(key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
        pending: list[tuple[int, int, int, str, bytes]] = []  # log time, chunk offset, record index, topic, data
        record_head, message_head = _RECORD_HEAD, _MESSAGE_HEAD
        zstd = zstandard.ZstdDecompressor()
        found = dict.fromkeys(wanted, 0)
        skipped: list[str] = []  # damaged chunks: the others are read (each is independent)
        for k, ci in enumerate(chunks):
            before = len(pending)
            in_chunk = dict.fromkeys(wanted, 0)
            try:
                if ci.chunk_start_offset + ci.chunk_length > self.size:
                    raise ValueError(f"MCAP chunk at {ci.chunk_start_offset} beyond the end of the file")
                self.handle.seek(ci.chunk_start_offset)
                record = self.handle.read(ci.chunk_length)
                if len(record) < ci.chunk_length:
                    raise ValueError(f"MCAP chunk at {ci.chunk_start_offset} truncated")
                buf = memoryview(_mcap_chunk_records(record, zstd))  # messages are views: no copy each
                offset, pos, end, index = ci.chunk_start_offset, 0, len(buf), 0
                while pos < end:
                    opcode, length = record_head.unpack_from(buf, pos)
                    pos += 9
                    stop = pos + length
                    if stop > end:
                        raise ValueError(f"MCAP record overruns its chunk at {offset}")
                    if opcode == 0x05:
                        if length < 22:
                            raise ValueError(f"MCAP message record too short in the chunk at {offset}")
                        channel_id, _seq, log_time, _pub = message_head.unpack_from(buf, pos)
                        topic = wanted.get(channel_id)
                        if topic is not None:
                            pending.append((log_time, offset, index, topic, buf[pos + 22 : stop]))
                            in_chunk[channel_id] += 1
                    pos = stop
                    index += 1
            except (ValueError, RuntimeError, struct.error, zstandard.ZstdError) as exc:  # (lz4: RuntimeError)
                del pending[before:]  # none of a damaged chunk's messages
                t0 = self.span[0] if self.span else ci.message_start_time
                skipped.append(f"{(ci.message_start_time - t0) * 1e-9:.3f}–{(ci.message_end_time - t0) * 1e-9:.3f} s "
                               f"into the log (the chunk at byte {ci.chunk_start_offset}: {exc})")
                continue
            for c, n in in_chunk.items():
                found[c] += n
            pending.sort()
            cut = len(pending)
            if k + 1 < len(chunks):
                cut = bisect.bisect_left(pending, chunks[k + 1].message_start_time, key=itemgetter(0))
            for log_time, _off, _i, topic, data in pending[:cut]:
                yield topic, log_time, data
            del pending[:cut]
        for log_time, _off, _i, topic, data in pending:  # (waiting for a last chunk that was damaged)
            yield topic, log_time, data
        # a chunk whose bytes were damaged may parse as fewer (or no) messages: the summary counts them
        listed = self.summary.statistics.channel_message_counts if self.summary.statistics else {}
        lost = {wanted[c]: int(listed[c]) - n for c, n in found.items() if c in listed and int(listed[c]) > n}
        if skipped or lost:
            parts = [f"skipped {len(skipped)} damaged chunk(s), the others read: {', '.join(skipped[:3])}"
                     + ("; ..." if len(skipped) > 3 else "")] if skipped else []
            if lost and not skipped:  # (a skipped chunk's messages are lost: said by it, and in `lost`)
                parts.append("messages listed in the summary are missing from their chunks: "
                             + ", ".join(f"{n} on {t}" for t, n in sorted(lost.items())))
            raise DamageAtEnd(parts, lost)

    def _library_messages(self, topics: list[str]) -> Iterator[RawMessage]:
        for _schema, channel, message in self.reader.iter_messages(topics=topics, log_time_order=True):
            yield channel.topic, int(message.log_time), message.data


class _ScannedMcap:
    """An MCAP file without a usable summary (unfinished or truncated recording): read record by
    record up to the first damaged byte, in file order (MCAP writers write in arrival order)."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.channels_by_id: dict[int, Any] = {}
        self.schemas: dict[int, Any] = {}
        counts: dict[int, int] = {}
        start, end = None, None
        good = 0
        size = path.stat().st_size
        for record, position in self._records():
            kind = type(record).__name__
            if kind == "Schema":
                self.schemas[record.id] = record
            elif kind == "Channel":
                self.channels_by_id[record.id] = record
            elif kind == "Message":
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                start = record.log_time if start is None else min(start, record.log_time)
                end = record.log_time if end is None else max(end, record.log_time)
            good = position
        self.channels = [(c, self.schemas.get(c.schema_id), counts.get(cid, 0)) for cid, c in self.channels_by_id.items()]
        self.span = (start, end) if start is not None else None
        lost = max(size - good, 0)
        self.intact_bytes, self.size = good, size
        """Bytes read before the first damaged record (0: not even one), and the file's size."""
        self.damage = (
            f"{reason}; read {sum(counts.values())} messages from the intact first {_size_text(good)}, "
            f"{_size_text(lost)} ({100 * lost / max(size, 1):.1f} %) at the end could not be read"
        )

    def _records(self) -> Iterator[tuple[Any, int]]:
        from mcap.stream_reader import StreamReader

        with self.path.open("rb") as handle:
            reader = StreamReader(handle, record_size_limit=2**31)
            it = reader.records
            while True:
                try:
                    record = next(it)
                except StopIteration:
                    return
                except Exception:  # truncated or corrupt from here on: keep what was read
                    return
                yield record, handle.tell()

    def messages(self, topics: list[str]) -> Iterator[RawMessage]:
        wanted = {cid for cid, c in self.channels_by_id.items() if c.topic in topics}
        for record, _pos in self._records():
            if type(record).__name__ == "Message" and record.channel_id in wanted:
                yield self.channels_by_id[record.channel_id].topic, int(record.log_time), record.data


def _unreadable(source: _ScannedMcap) -> str:
    """Why an MCAP file without a usable summary gave no channel: nothing after its magic, no
    record, or no channel before the damage. (The library's exception says little here: it reads
    a footer from whatever bytes end the file.)"""
    magic = len(_MCAP_MAGIC)
    try:
        with source.path.open("rb") as fh:
            head = fh.read(magic)
    except OSError:
        head = _MCAP_MAGIC
    if head != _MCAP_MAGIC[: len(head)] or len(head) < magic:  # (a bag's data file of zeros, say)
        return "it does not start with the MCAP magic bytes (not an MCAP file, or overwritten)"
    if source.size <= magic:
        return "nothing after the magic bytes (a recording cut off at its start)"
    if source.intact_bytes <= magic:
        return f"no readable record after the magic bytes ({source.size - magic} bytes of damage)"
    return (f"no summary at its end, and no channel in the records before byte {source.intact_bytes} of "
            f"{source.size} (damaged or cut off from there)")


class McapBackend(Backend):
    """One or more MCAP files with ROS 2 CDR messages (several files are merged by log time)."""

    format = "mcap"
    cdr = True

    def __init__(self, files: list[Path], display: Path) -> None:
        self._files = []
        self._sources: list[_IndexedMcap | _ScannedMcap] = []
        self.topics = {}
        starts, ends, damage = [], [], []
        for path in files:
            handle = path.open("rb")
            self._files.append(handle)
            source: _IndexedMcap | _ScannedMcap
            try:
                source = _IndexedMcap(path, handle)
            except Exception as exc:  # the mcap library raises many classes on damaged files
                source = _ScannedMcap(path, f"damaged MCAP file ({type(exc).__name__})")
                if not source.channels:
                    raise LogFormatError(f"not a readable MCAP file: {_unreadable(source)}", path) from None
                logger.warning("%s: %s", path, source.damage)  # (only when something can be read: else the error alone)
            self._sources.append(source)
            if source.damage:
                damage.append(f"{path.name}: {source.damage}")
            for channel, schema, count in source.channels:
                if channel.message_encoding != "cdr":
                    logger.info("%s: skipping topic %s with encoding %s", path, channel.topic, channel.message_encoding)
                    continue
                info = self.topics.get(channel.topic)
                if info is None:
                    name = ros2_typename(schema.name) if schema else ""
                    text = schema.data.decode(errors="replace") if schema else ""
                    info = TopicInfo(channel.topic, name, 0, text, schema.encoding if schema else "")
                    self.topics[channel.topic] = info
                info.count += count
            if source.span:
                starts.append(source.span[0])
                ends.append(source.span[1])
        self.start_ns = int(min(starts)) if starts else 0
        self.end_ns = int(max(ends)) if ends else 0
        self.damage = "; ".join(damage) or None
        self._display = display

    def reopened(self) -> McapBackend:
        """The same files through handles of their own, the summaries kept (not parsed again)."""
        twin = copy.copy(self)
        twin._files, twin._sources = [], []
        for source in self._sources:
            if isinstance(source, _IndexedMcap):
                handle = source.path.open("rb")
                twin._files.append(handle)
                source = copy.copy(source)
                source.handle, source._reader = handle, None
            twin._sources.append(source)  # (a scanned file opens itself when read)
        return twin

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        wanted = [t for t in topics if t in self.topics]
        if not wanted:
            return
        if len(self._sources) == 1:
            yield from self._sources[0].messages(wanted)
            return
        damage: list[str] = []  # a file's damage read past must not end the other files' streams
        lost: dict[str, int] = {}

        def until_damage(source: Any) -> Iterator[RawMessage]:
            try:
                yield from source.messages(wanted)
            except DamageAtEnd as exc:
                damage.extend(f"{source.path.name}: {part}" for part in exc.parts)
                for topic, n in exc.lost.items():
                    lost[topic] = lost.get(topic, 0) + n

        yield from heapq.merge(*(until_damage(s) for s in self._sources), key=lambda m: m[1])
        if damage:
            raise DamageAtEnd(damage, lost)

    def close(self) -> None:
        for handle in self._files:
            handle.close()


_DB_ERRORS = (sqlite3.DatabaseError, UnicodeDecodeError)
"""What a damaged `.db3` raises: sqlite's errors, and invalid UTF-8 in the error messages sqlite
writes about a damaged schema (Python decodes them)."""


def _decode_text(raw: bytes) -> str:
    """sqlite text → str; damaged bytes become U+FFFD instead of an exception."""
    return raw.decode("utf-8", "replace")


def _connect_ro(path: Path) -> sqlite3.Connection:
    """Read-only connection whose text columns never raise on invalid UTF-8 (a damaged file)."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    db.text_factory = _decode_text
    return db


class SqliteBackend(Backend):
    """ROS 2 bag sqlite3 storage (`.db3` files; schema of rosbag2 versions 1–9)."""

    format = "rosbag2"
    cdr = True

    def __init__(self, files: list[Path]) -> None:
        self._paths = files
        self._damaged: set[Path] = set()
        self._dbs = []
        self.topics = {}
        self._ids: list[dict[int, str]] = []
        self._copies: list[Path] = []
        try:
            self._open_files(files)
        except BaseException:
            self.close()  # the connections opened so far, and the temporary copies of truncated files
            raise

    def _open_files(self, files: list[Path]) -> None:
        starts, ends = [], []
        for path in files:
            db = None
            try:
                db = _connect_ro(path)
                try:
                    tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                except _DB_ERRORS:
                    db.close()
                    db = self._open_truncated(path)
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
                try:
                    rows = db.execute(
                        "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages GROUP BY topic_id"
                    ).fetchall()
                except _DB_ERRORS as exc:
                    rows = self._scan_damaged(db, path, exc)
                else:
                    if path in self._damaged:  # header repaired and every row readable
                        rows = self._scan_damaged(db, path, sqlite3.DatabaseError("file truncated"))
                for tid, count, tmin, tmax in rows:
                    if tid in ids:
                        self.topics[ids[tid]].count += count
                        starts.append(tmin)
                        ends.append(tmax)
            except BaseException as exc:
                if db is not None:
                    db.close()
                if isinstance(exc, _DB_ERRORS):
                    raise LogFormatError(f"not a readable rosbag2 sqlite3 file: {exc}", path) from None
                raise
            self._dbs.append(db)
            self._ids.append(ids)
        self.start_ns = int(min(starts)) if starts else 0
        self.end_ns = int(max(ends)) if ends else 0

    def _open_truncated(self, path: Path) -> sqlite3.Connection:
        """Open a truncated `.db3` through a temporary copy whose header no longer claims the lost
        pages (the in-header size is invalidated, so sqlite sizes the file by its length)."""
        import tempfile

        with path.open("rb") as src:
            head = bytearray(src.read(100))
            if len(head) < 100 or not head.startswith(b"SQLite format 3\x00"):
                raise sqlite3.DatabaseError("not an sqlite3 file")
            fd, name = tempfile.mkstemp(suffix=".db3", prefix="evproc-recover-")
            copy = Path(name)
            self._copies.append(copy)
            head[92:96] = (int.from_bytes(head[24:28], "big") ^ 1).to_bytes(4, "big")
            with open(fd, "wb") as dst:
                dst.write(head)
                while block := src.read(1 << 20):
                    dst.write(block)
        self._damaged.add(path)
        db = _connect_ro(copy)
        db.execute("PRAGMA schema_version").fetchone()  # the file is open from here on
        try:  # gone from the disk now (POSIX keeps an open file readable): nothing can leak it later,
            copy.unlink()  # not even a reader process that is terminated
            self._copies.remove(copy)
        except OSError:  # an open file cannot be removed (Windows): removed on close
            pass
        return db

    def _scan_damaged(self, db: sqlite3.Connection, path: Path, exc: Exception) -> list[tuple[int, int, int, int]]:
        """Per-topic (id, count, min, max) of the rows readable in storage order before the damage."""
        self._damaged.add(path)
        stats: dict[int, list[int]] = {}
        read = 0
        try:
            for tid, t_ns in db.execute("SELECT topic_id, timestamp FROM messages"):
                if not isinstance(t_ns, int):
                    continue  # a damaged row
                entry = stats.setdefault(tid, [0, t_ns, t_ns])
                entry[0] += 1
                entry[1], entry[2] = min(entry[1], t_ns), max(entry[2], t_ns)
                read += 1
        except _DB_ERRORS:
            pass
        text = f"damaged sqlite3 storage ({exc}); read the first {read} messages in storage order, the rest is lost"
        self.damage = "; ".join(filter(None, [self.damage, f"{path.name}: {text}"]))
        logger.warning("%s: %s", path, text)
        return [(tid, c, lo, hi) for tid, (c, lo, hi) in stats.items()]

    def _iter_one(self, db: sqlite3.Connection, ids: dict[int, str], topics: set[str], damaged: bool) -> Iterator[RawMessage]:
        wanted = [tid for tid, name in ids.items() if name in topics]
        if not wanted:
            return
        marks = ",".join("?" * len(wanted))
        order = "" if damaged else " ORDER BY timestamp, id"  # a damaged file is read in storage order
        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}){order}"
        try:
            for tid, t_ns, data in db.execute(query, wanted):
                if tid in ids and isinstance(t_ns, int) and isinstance(data, bytes):
                    yield ids[tid], int(t_ns), data
        except _DB_ERRORS:
            if not damaged:
                raise

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        wanted = set(topics)
        streams = [
            self._iter_one(db, ids, wanted, path in self._damaged)
            for db, ids, path in zip(self._dbs, self._ids, self._paths, strict=True)
        ]
        yield from heapq.merge(*streams, key=lambda m: m[1])

    def close(self) -> None:
        for db in self._dbs:
            db.close()
        for temp in self._copies:
            temp.unlink(missing_ok=True)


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
    if storage == "mcap":
        backend: Backend = McapBackend(files, folder)
    elif storage == "sqlite3":
        backend = SqliteBackend(files)
    else:
        raise LogFormatError(f"rosbag2 storage {storage!r} is not supported (mcap and sqlite3 are)", folder)
    backend.format = "rosbag2"
    return backend


def is_mcap_file(path: Path) -> bool:
    """Does `path` name a file that starts as an MCAP file does (False for anything else, a FIFO
    too: opening one waits for a writer)?"""
    try:
        if not path.is_file():
            return False
        with path.open("rb") as fh:
            return fh.read(8) == _MCAP_MAGIC
    except OSError:
        return False


def open_backend(path: Path) -> Backend:
    """Open the container at `path` by its kind: bag folder, `.bag`, `.mcap` (or by magic bytes)."""
    if not path.exists():
        if path.is_symlink():  # a link to nothing, or a loop of links
            try:
                os.stat(path)
            except OSError as exc:
                raise LogFormatError(f"is a symbolic link that cannot be followed: {exc.strerror}", path) from None
        raise LogFormatError("no such file or folder", path)
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise LogFormatError("folder is not a ROS 2 bag (no metadata.yaml)", path)
        return _open_rosbag2(path)
    if not path.is_file():  # a FIFO, socket or device: reading one would hang or never end
        raise LogFormatError("not a regular file (a pipe, socket or device)", path)
    try:
        with path.open("rb") as fh:
            magic = fh.read(13)
    except OSError as exc:
        raise LogFormatError(f"cannot read: {exc.strerror}", path) from None
    if not magic:
        raise LogFormatError("file is empty", path)
    if magic.startswith(_MCAP_MAGIC):
        return McapBackend([path], path)
    if magic.startswith(b"#ROSBAG V2.0"):
        return Rosbag1Backend(path)
    if magic.startswith(b"SQLite format"):
        return SqliteBackend([path])
    if path.name == "metadata.yaml":
        return _open_rosbag2(path.parent)
    raise LogFormatError("not a ROS 1 bag, ROS 2 bag or MCAP file (unknown file signature)", path)
