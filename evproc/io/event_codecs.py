"""Numpy codecs for event messages: `dvs_msgs/EventArray` and `evproc_msgs/EventLabels`.

Layouts (verified against rosbags' own serialisers in tests/io/test_event_codecs.py):
- ROS 1: `Header` = seq u32, stamp (sec u32, nsec u32), frame_id (u32 length + bytes); then
  height u32, width u32, count u32 and `count` packed 13-byte events `x u16, y u16, sec u32,
  nsec u32, polarity u8`.
- ROS 2 CDR: 4-byte encapsulation header (byte 1: 1 little endian, 0 big endian); `Header` = sec i32,
  nanosec u32, frame_id (u32 length incl. NUL + bytes + NUL); height, width, count (u32, 4-aligned);
  events 4-aligned. Each field is aligned to its size relative to the payload, so event 0 is
  `x@0 y@2 sec@4 nsec@8 pol@12` and every later event starts 14 + 16·(k−1) bytes after it with
  `x@0 y@2 sec@6 nsec@10 pol@14` (a 16-byte period once aligned).
Times become int64 nanoseconds, polarity +1 (bool true: brighter) / −1.
"""

from __future__ import annotations

import struct

import numpy as np

from evproc.io.errors import DecodeError
from evproc.types import Events

NS = 1_000_000_000

ROS1_EVENT_SIZE = 13
CDR_EVENT_PERIOD = 16


class EventArrayHeader:
    """The fixed part of an EventArray: stamp, frame id, size and the byte offset of the events."""

    __slots__ = ("count", "frame_id", "height", "offset", "stamp_ns", "width")

    def __init__(self, stamp_ns: int, frame_id: str, height: int, width: int, count: int, offset: int) -> None:
        self.stamp_ns = stamp_ns
        self.frame_id = frame_id
        self.height = height
        self.width = width
        self.count = count
        self.offset = offset


def _need(raw: memoryview | bytes, end: int, what: str) -> None:
    if end > len(raw):
        raise DecodeError(f"message truncated: {what} needs {end} bytes, has {len(raw)}")


def _string(raw: memoryview | bytes, pos: int, endian: str, cdr: bool) -> tuple[str, int]:
    _need(raw, pos + 4, "string length")
    (length,) = struct.unpack_from(endian + "I", raw, pos)
    pos += 4
    _need(raw, pos + length, "string")
    data = bytes(raw[pos : pos + length])
    if cdr:
        if length == 0 or data[-1:] != b"\x00":
            raise DecodeError("corrupt CDR string (no terminating NUL)")
        data = data[:-1]
    try:
        text = data.decode()
    except UnicodeDecodeError:
        raise DecodeError("frame_id is not valid UTF-8") from None
    return text, pos + length


def cdr_endian(raw: memoryview | bytes) -> str:
    """'<' or '>' from a CDR encapsulation header."""
    _need(raw, 4, "CDR encapsulation header")
    kind = raw[1]
    if raw[0] != 0 or kind not in (0, 1):
        raise DecodeError(f"unsupported CDR encapsulation {bytes(raw[:2]).hex()}")
    return "<" if kind == 1 else ">"


def _cdr_align(pos: int, size: int) -> int:
    rel = pos - 4
    return 4 + ((rel + size - 1) // size) * size


def parse_header_cdr(raw: memoryview | bytes) -> tuple[str, int, str, int]:
    """CDR `std_msgs/Header`: (endian, stamp_ns, frame_id, position after it)."""
    endian = cdr_endian(raw)
    _need(raw, 12, "header stamp")
    sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
    frame_id, pos = _string(raw, 12, endian, cdr=True)
    return endian, sec * NS + nsec, frame_id, pos


def parse_header_ros1(raw: memoryview | bytes) -> tuple[int, str, int]:
    """ROS 1 `std_msgs/Header`: (stamp_ns, frame_id, position after it)."""
    _need(raw, 12, "header stamp")
    _seq, sec, nsec = struct.unpack_from("<IiI", raw, 0)  # sec as int32, like rosbags
    frame_id, pos = _string(raw, 12, "<", cdr=False)
    return sec * NS + nsec, frame_id, pos


class Headers:
    """`parse_header_cdr` / `parse_header_ros1` for the messages of one topic in a row: a message
    whose encapsulation and frame id bytes are those of the last one parsed in full is read at
    its offsets (only its stamp is read), the others in full. The same answers."""

    __slots__ = ("cdr", "endian", "frame_end", "frame_id", "key", "stamp")

    def __init__(self, cdr: bool) -> None:
        self.cdr = cdr
        self.key: tuple[bytes, bytes] | None = None
        self.endian, self.frame_id, self.frame_end, self.stamp = "<", "", 0, struct.Struct("<iI")

    def parse(self, raw: memoryview | bytes) -> tuple[str, int, str, int]:
        """(endian, stamp ns, frame id, position after the header); raises as the parsers."""
        key = self.key
        if key is not None and raw[12 : self.frame_end] == key[1] and raw[: len(key[0])] == key[0]:
            sec, nsec = self.stamp.unpack_from(raw, 4)
            return self.endian, sec * NS + nsec, self.frame_id, self.frame_end
        if self.cdr:
            endian, stamp_ns, frame_id, pos = parse_header_cdr(raw)
        else:
            endian, (stamp_ns, frame_id, pos) = "<", parse_header_ros1(raw)
        self.endian, self.frame_id, self.frame_end = endian, frame_id, pos
        self.stamp = struct.Struct(endian + "iI")  # sec as int32, like rosbags
        self.key = (bytes(raw[:4]) if self.cdr else b"", bytes(raw[12:pos]))  # (ROS 1: bytes 0-4 are the seq)
        return endian, stamp_ns, frame_id, pos


def event_array_header(raw: memoryview | bytes, cdr: bool, headers: Headers | None = None) -> tuple[str, EventArrayHeader]:
    """Parse the fixed part of a `dvs_msgs/EventArray` and check the buffer holds all events
    (the header through `headers` when given)."""
    endian, stamp_ns, frame_id, pos = (headers or Headers(cdr)).parse(raw)
    if cdr:
        pos = _cdr_align(pos, 4)
    _need(raw, pos + 12, "height, width and event count")
    height, width, count = struct.unpack_from(endian + "III", raw, pos)
    pos += 12
    size = (ROS1_EVENT_SIZE * count if not cdr else 13 + CDR_EVENT_PERIOD * (count - 1)) if count else 0
    _check_size(raw, pos + size, cdr, f"{count} events")
    return endian, EventArrayHeader(stamp_ns, frame_id, height, width, count, pos)


def _check_size(raw: memoryview | bytes, end: int, cdr: bool, what: str) -> None:
    """The message must end where its content ends: exactly (ROS 1), or within 3 padding bytes (CDR),
    the rules of rosbags' deserialisers."""
    _need(raw, end, what)
    if (not cdr and end != len(raw)) or (cdr and end + 3 < len(raw)):
        raise DecodeError(f"message size mismatch: content ends at byte {end}, message has {len(raw)}")


def _record_dtype(endian: str, itemsize: int, offsets: tuple[int, int, int, int, int]) -> np.dtype:
    """Structured dtype of one event record: x, y, sec, nsec, polarity at `offsets`."""
    formats = [endian + "u2", endian + "u2", endian + "i4", endian + "u4", "u1"]
    return np.dtype({"names": ["x", "y", "sec", "nsec", "p"], "formats": formats,
                     "offsets": list(offsets), "itemsize": itemsize})


_ROS1_RECORD = _record_dtype("<", ROS1_EVENT_SIZE, (0, 2, 4, 8, 12))
# CDR, viewed from 2 bytes before event 0 with a 16-byte stride: every event k >= 1 is
# `x@0 y@2 sec@6 nsec@10 pol@14` of record k; event 0 has sec, nsec, pol at the same places
# (its x, y at 2, 4 are patched in; record 0's first 2 bytes are the event count's last two).
# Records are 15 bytes, so the last one ends with the last polarity byte.
_CDR_RECORD = {e: _record_dtype(e, 15, (0, 2, 6, 10, 14)) for e in "<>"}
_U2 = {e: np.dtype(e + "u2") for e in "<>"}


def _assemble(rec: np.ndarray, x: np.ndarray, y: np.ndarray) -> Events:
    t_ns = rec["sec"].astype(np.int64)
    t_ns *= NS
    t_ns += rec["nsec"]
    p = (rec["p"] != 0).view(np.int8)
    p *= 2
    p -= 1
    return Events(t_ns, x, y, p)


def decode_event_array(raw: memoryview | bytes, cdr: bool) -> tuple[EventArrayHeader, Events]:
    """Decode a serialised `dvs_msgs/EventArray` (ROS 1 or CDR) into its header and `Events`.

    The events keep message order (sorting is the reader's job). Raises `DecodeError`.
    """
    endian, head = event_array_header(raw, cdr)
    n, pos = head.count, head.offset
    if n == 0:
        return head, Events.empty()
    if not cdr:
        rec = np.ndarray((n,), dtype=_ROS1_RECORD, buffer=raw, offset=pos)
        return head, _assemble(rec, rec["x"].astype(np.uint16), rec["y"].astype(np.uint16))
    rec = np.ndarray((n,), dtype=_CDR_RECORD[endian], buffer=raw, offset=pos - 2, strides=(CDR_EVENT_PERIOD,))
    x, y = rec["x"].astype(np.uint16), rec["y"].astype(np.uint16)
    x[0], y[0] = np.ndarray((2,), dtype=_U2[endian], buffer=raw, offset=pos)
    return head, _assemble(rec, x, y)


def decode_event_arrays(raws: list[memoryview | bytes], cdr: bool
                        ) -> tuple[list[tuple[EventArrayHeader, Events] | None], Events]:
    """`decode_event_array` of many messages at once: each header is read as there, the events of
    all of them are converted by one pass over their joined records (one message's fixed cost
    is most of its time at ~1 000 events), each message's `Events` a view of the joint arrays.
    → (per message (header, events), or None for one whose header does not decode or of another
    byte order than the first decodable one: decode it alone, it raises there; the joint events,
    message after message)."""
    heads: list[tuple[EventArrayHeader, int] | None] = []  # (header, first event in the joint arrays)
    endian = None
    parts: list[memoryview | bytes] = []
    total = 0
    headers = Headers(cdr)
    for raw in raws:
        try:
            e, head = event_array_header(raw, cdr, headers)
        except DecodeError:
            heads.append(None)
            continue
        if endian is None:
            endian = e
        if e != endian:
            heads.append(None)
            continue
        n, pos = head.count, head.offset
        heads.append((head, total))
        if n:
            if cdr:  # from 2 bytes before event 0, padded to whole 16-byte periods (`_CDR_RECORD`)
                parts += [memoryview(raw)[pos - 2 : pos + 13 + CDR_EVENT_PERIOD * (n - 1)], b"\0"]
            else:
                parts.append(memoryview(raw)[pos : pos + ROS1_EVENT_SIZE * n])
            total += n
    if not total or endian is None:
        return [None if h is None else (h[0], Events.empty()) for h in heads], Events.empty()
    joint = b"".join(parts)
    if not cdr:
        rec = np.frombuffer(joint, dtype=_ROS1_RECORD, count=total)
        ev = _assemble(rec, rec["x"].astype(np.uint16), rec["y"].astype(np.uint16))
    else:
        rec = np.ndarray((total,), dtype=_CDR_RECORD[endian], buffer=joint, strides=(CDR_EVENT_PERIOD,))
        x, y = rec["x"].astype(np.uint16), rec["y"].astype(np.uint16)
        firsts = np.array([h[1] for h in heads if h is not None and h[0].count], dtype=np.intp)
        u16 = np.frombuffer(joint, dtype=_U2[endian])  # each message's event 0: x, y at bytes 2, 4
        x[firsts], y[firsts] = u16[8 * firsts + 1], u16[8 * firsts + 2]
        ev = _assemble(rec, x, y)
    out: list[tuple[EventArrayHeader, Events] | None] = []
    for h in heads:
        if h is None:
            out.append(None)
        elif not h[0].count:
            out.append((h[0], Events.empty()))
        else:
            out.append((h[0], ev.select(slice(h[1], h[1] + h[0].count))))
    return out, ev


def _split_time(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sec, nsec = np.divmod(np.asarray(t_ns, dtype=np.int64), NS)
    return sec, nsec


def _header_cdr(stamp_ns: int, frame_id: str) -> bytearray:
    sec, nsec = divmod(int(stamp_ns), NS)
    name = frame_id.encode() + b"\x00"
    buf = bytearray(b"\x00\x01\x00\x00")
    buf += struct.pack("<iII", sec, nsec, len(name)) + name
    buf += b"\x00" * ((-(len(buf) - 4)) % 4)
    return buf


def _header_ros1(stamp_ns: int, frame_id: str, seq: int) -> bytearray:
    sec, nsec = divmod(int(stamp_ns), NS)
    name = frame_id.encode()
    return bytearray(struct.pack("<IiII", seq & 0xFFFFFFFF, sec, nsec, len(name)) + name)


def encode_event_array(
    stamp_ns: int, frame_id: str, height: int, width: int, events: Events, cdr: bool, seq: int = 0
) -> bytes:
    """Serialise `dvs_msgs/EventArray` (CDR little endian, or ROS 1); inverse of `decode_event_array`."""
    n = len(events)
    head = _header_cdr(stamp_ns, frame_id) if cdr else _header_ros1(stamp_ns, frame_id, seq)
    head += struct.pack("<III", height, width, n)
    if n == 0:
        return bytes(head)
    sec, nsec = _split_time(events.t_ns)
    cols = {"x": events.x, "y": events.y, "sec": sec, "nsec": nsec, "p": (events.p > 0).astype(np.uint8)}
    if not cdr:
        body = np.zeros(n * ROS1_EVENT_SIZE, dtype=np.uint8)
        rec = np.ndarray((n,), dtype=_ROS1_RECORD, buffer=body)
        for name, col in cols.items():
            rec[name] = col
        return bytes(head) + body.tobytes()
    buf = np.zeros(2 + 13 + CDR_EVENT_PERIOD * (n - 1), dtype=np.uint8)  # from 2 bytes before event 0
    rec = np.ndarray((n,), dtype=_CDR_RECORD["<"], buffer=buf, strides=(CDR_EVENT_PERIOD,))
    for name, col in cols.items():
        rec[name] = col
    np.ndarray((2,), dtype=_U2["<"], buffer=buf, offset=2)[:] = (events.x[0], events.y[0])  # event 0's x, y
    return bytes(head) + buf[2:].tobytes()


def decode_labels(raw: memoryview | bytes, cdr: bool) -> tuple[int, str, np.ndarray]:
    """Decode `evproc_msgs/EventLabels`: (stamp_ns, frame_id, labels uint16)."""
    endian, stamp_ns, frame_id, count, pos = _labels_head(raw, cdr)
    labels = np.frombuffer(raw, dtype=np.dtype("u2").newbyteorder(endian), count=count, offset=pos)
    return stamp_ns, frame_id, labels.astype(np.uint16)


def _labels_head(raw: memoryview | bytes, cdr: bool, headers: Headers | None = None) -> tuple[str, int, str, int, int]:
    """(endian, stamp ns, frame id, label count, offset of the labels) of `evproc_msgs/EventLabels`
    (the header through `headers` when given)."""
    endian, stamp_ns, frame_id, pos = (headers or Headers(cdr)).parse(raw)
    if cdr:
        pos = _cdr_align(pos, 4)
    _need(raw, pos + 4, "label count")
    (count,) = struct.unpack_from(endian + "I", raw, pos)
    pos += 4
    _check_size(raw, pos + 2 * count, cdr, f"{count} labels")
    return endian, stamp_ns, frame_id, count, pos


def decode_labels_many(raws: list[memoryview | bytes], cdr: bool) -> list[tuple[int, str, np.ndarray] | None]:
    """`decode_labels` of many messages at once (the labels of all of them converted by one pass,
    each message's a view of the joint array); None for a message whose head does not decode or
    of another byte order than the first decodable one (decode it alone: it raises there)."""
    heads: list[tuple[int, str, int, int] | None] = []  # stamp, frame id, count, first label in the joint array
    parts: list[memoryview] = []
    endian, total = None, 0
    headers = Headers(cdr)
    for raw in raws:
        try:
            e, stamp_ns, frame_id, count, pos = _labels_head(raw, cdr, headers)
        except DecodeError:
            heads.append(None)
            continue
        endian = e if endian is None else endian
        if e != endian:
            heads.append(None)
            continue
        heads.append((stamp_ns, frame_id, count, total))
        parts.append(memoryview(raw)[pos : pos + 2 * count])
        total += count
    joint = np.frombuffer(b"".join(parts), dtype=_U2[endian or "<"]).astype(np.uint16)
    return [None if h is None else (h[0], h[1], joint[h[3] : h[3] + h[2]]) for h in heads]


def encode_labels(stamp_ns: int, frame_id: str, labels: np.ndarray, cdr: bool, seq: int = 0) -> bytes:
    """Serialise `evproc_msgs/EventLabels` (CDR little endian, or ROS 1)."""
    head = _header_cdr(stamp_ns, frame_id) if cdr else _header_ros1(stamp_ns, frame_id, seq)
    arr = np.ascontiguousarray(labels, dtype="<u2")
    return bytes(head) + struct.pack("<I", arr.shape[0]) + arr.tobytes()
