"""Streaming decoders of the event camera drivers' packet formats (`event_camera_msgs/EventPacket`).

`event_camera_msgs/msg/EventPacket` (and its older name `event_array_msgs/msg/EventArray`, same
fields) carries a driver's raw event bytes in `events`, told by `encoding`:

- `evt3`: Prophesee EVT 3.0, 16-bit little-endian words (4-bit type, 12-bit payload) of a stateful
  stream: y, vector base x and the 24-bit microsecond time (wraps every 16.8 s) persist across
  words and packets. Decoded by the `evt3` package (Rust, streaming; Prophesee's reference rules:
  words before the stream's first TIME_HIGH are skipped, a TIME_HIGH resets the time to its base,
  a wrap is a TIME_HIGH drop of at least 4085 steps). External-trigger words (type 10: bit 0 edge,
  bits 8-11 channel) are read from the same stream state (see `_Evt3`).
- `libcaer_cmp`: libcaer_driver's compressed DAVIS format, 16-bit host-order words: type 0
  TIME_HIGH, 1 TIME_LOW (12 bits each, both reset at each packet), 2 ADDR_X, 3 ADDR_Y (y, bit 11
  polarity: one event), 4 VECT_BASE_Y (base y, polarity), 5 VECT_8 (8-bit mask of y = base + i;
  base += 8 after it). Time = `time_base` + ((high << 12) | low) µs. x, base y and polarity persist
  across packets (as upstream's decoder).
- `libcaer`: libcaer polarity events, 8 bytes little endian: `u32 data` (bit 1 polarity, bits 2-16
  y, bits 17-31 x), `i32` µs timestamp; time = `time_base` + ts µs (+2³¹ µs per wrap in the packet).
- `mono`: 64-bit host-order words: bit 63 polarity, bits 48-62 y, 32-47 x, 0-31 dt ns;
  time = `time_base` + dt.
- `trigger`: 64-bit host-order words: bit 63 edge, bits 48-62 channel, 0-31 dt ns (triggers only).

Sources: ros-event-camera/event_camera_codecs (the drivers' own decoders), event_camera_msgs'
README, Prophesee's EVT 3.0 documentation. Events outside the packet's `width` × `height` are
dropped (as upstream's evt3 and libcaer_cmp decoders do; counted in `dropped_out_of_bounds`).

Clock (SPEC §2): event times are the sensor clock plus ONE constant offset fixed at the first packet
that has a sensor time, never re-stamped packet by packet, so events keep their µs spacing:
- `clock="header"` (evt3, mono, trigger; the Metavision driver's sensor clock starts at camera
  start): offset = first packet's header stamp − its first sensor time.
- `clock="sensor"` (libcaer, libcaer_cmp): the sensor time is already ROS time (`time_base` = ROS
  time at the driver's start + elapsed sensor time), the clock libcaer_driver stamps its IMU
  messages with, so the offset is 0 and events share the IMU's clock exactly.
A packet whose sensor time disagrees with its (advancing) header stamp by more than
`max_clock_jump_ns` (beyond the first packet's latency) is a jump: whole EVT 3.0 wraps missed in a gap are added back, any other
jump (counter reset) re-anchors the offset once. Both are logged and counted in `clock_jumps`.
"""

from __future__ import annotations

import logging
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from evproc.errors import UsageError
from evproc.io.errors import DecodeError
from evproc.types import Events, Triggers

logger = logging.getLogger(__name__)

NS = 1_000_000_000
ENCODINGS = ("evt3", "libcaer_cmp", "libcaer", "mono", "trigger")
PACKET_TYPES = ("event_camera_msgs/msg/EventPacket", "event_array_msgs/msg/EventArray")
"""Message types with the EventPacket layout (bundled definitions in `msgdefs/`)."""
PACKET_FIELDS = ("header", "height", "width", "seq", "time_base", "encoding", "is_bigendian", "events")
"""Field names of the known EventPacket layout (the fast parser applies only to this layout)."""
SENSOR_CLOCK_ENCODINGS = ("libcaer", "libcaer_cmp")
EVT3_WRAP_NS = (1 << 24) * 1000
"""EVT 3.0's 24-bit µs time wraps every 16.777216 s."""
DEFAULT_MAX_CLOCK_JUMP_NS = 5 * NS
"""Sensor time vs header stamp disagreement (ns) taken for a jump; below half an EVT 3.0 wrap."""


_EMPTY_TRIGGERS = Triggers.empty()


# -- message layout -----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class EventPacketMsg:
    """The fields of one serialised EventPacket; `events` is a view into the message bytes."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    seq: int
    time_base: int
    encoding: str
    is_bigendian: bool
    events: memoryview


def _text(raw: memoryview, pos: int, length: int, cdr: bool, what: str) -> str:
    data = bytes(raw[pos : pos + length])
    if len(data) != length:
        raise DecodeError(f"EventPacket truncated in {what}")
    if cdr:
        if not data.endswith(b"\x00"):
            raise DecodeError(f"corrupt CDR string in {what} (no terminating NUL)")
        data = data[:-1]
    try:
        return data.decode()
    except UnicodeDecodeError:
        raise DecodeError(f"{what} is not valid UTF-8") from None


_CDR_HEAD = {"<": struct.Struct("<iII"), ">": struct.Struct(">iII")}
_CDR_SIZE = {"<": struct.Struct("<II"), ">": struct.Struct(">II")}
_CDR_MID = {"<": struct.Struct("<QQI"), ">": struct.Struct(">QQI")}
_CDR_LEN = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_ROS1_HEAD = struct.Struct("<IIII")
_ROS1_MID = struct.Struct("<IIQQI")
_ROS1_LEN = struct.Struct("<I")


def parse_event_packet(raw: bytes | memoryview, cdr: bool) -> EventPacketMsg:
    """Parse a serialised EventPacket (ROS 1, or CDR with the 4-byte encapsulation header).

    Layout: Header (ROS 1: seq u32, stamp u32 u32, frame_id; CDR: stamp i32 u32, frame_id), height
    u32, width u32, seq u64, time_base u64, encoding string, is_bigendian u8, events u8[] (u32
    length + bytes); CDR aligns each field to its size relative to the payload after the
    encapsulation header. Only for the known field layout (`PACKET_FIELDS`). Raises `DecodeError`.
    """
    mv = memoryview(raw).cast("B")
    try:
        if cdr:
            if len(mv) < 4 or mv[0] != 0 or mv[1] not in (0, 1):
                raise DecodeError(f"unsupported CDR encapsulation {bytes(mv[:2]).hex()}")
            e = "<" if mv[1] == 1 else ">"
            sec, nsec, flen = _CDR_HEAD[e].unpack_from(mv, 4)
            frame_id = _text(mv, 16, flen, True, "frame_id")
            pos = 16 + flen
            pos += -(pos - 4) % 4
            height, width = _CDR_SIZE[e].unpack_from(mv, pos)
            pos += 8
            pos += -(pos - 4) % 8
            seq, time_base, elen = _CDR_MID[e].unpack_from(mv, pos)
            encoding = _text(mv, pos + 20, elen, True, "encoding")
            pos += 20 + elen
            bigendian = mv[pos] != 0
            pos += 1
            pos += -(pos - 4) % 4
            (n,) = _CDR_LEN[e].unpack_from(mv, pos)
        else:
            _hseq, sec, nsec, flen = _ROS1_HEAD.unpack_from(mv, 0)
            frame_id = _text(mv, 16, flen, False, "frame_id")
            pos = 16 + flen
            height, width, seq, time_base, elen = _ROS1_MID.unpack_from(mv, pos)
            encoding = _text(mv, pos + 28, elen, False, "encoding")
            pos += 28 + elen
            bigendian = mv[pos] != 0
            (n,) = _ROS1_LEN.unpack_from(mv, pos + 1)
            pos += 1
    except (struct.error, IndexError):
        raise DecodeError(f"EventPacket truncated ({len(mv)} bytes)") from None
    pos += 4
    if pos + n > len(mv):
        raise DecodeError(f"EventPacket truncated: {n} event bytes announced, {len(mv) - pos} present")
    return EventPacketMsg(sec * NS + nsec, frame_id, height, width, seq, time_base, encoding, bigendian, mv[pos : pos + n])


# -- clock ----------------------------------------------------------------------------------------
class _Clock:
    """Sensor ns → log ns by one constant offset (module docstring); repairs jumps between packets."""

    def __init__(self, mode: str, max_jump_ns: int, wrap_ns: int | None) -> None:
        self.mode = mode
        self.max_jump_ns = max_jump_ns
        self.wrap_ns = wrap_ns
        self.offset_ns: int | None = None
        self.first_sensor_ns: int | None = None
        self._latency0 = 0  # first packet: header stamp − mapped first event time
        self._last_stamp_ns = 0
        self.jumps = 0

    def offset(self, first_sensor_ns: int, stamp_ns: int) -> int:
        if self.offset_ns is None:
            self.first_sensor_ns = first_sensor_ns
            self.offset_ns = stamp_ns - first_sensor_ns if self.mode == "header" else 0
            self._latency0 = stamp_ns - first_sensor_ns - self.offset_ns
            self._last_stamp_ns = stamp_ns
            return self.offset_ns
        drift = stamp_ns - (first_sensor_ns + self.offset_ns) - self._latency0
        advancing = stamp_ns > self._last_stamp_ns  # stamps that stand still tell nothing
        self._last_stamp_ns = max(stamp_ns, self._last_stamp_ns)
        if advancing and abs(drift) > self.max_jump_ns:
            fix, kind = drift, "counter jump: offset re-anchored"
            if self.wrap_ns:
                k = round(drift / self.wrap_ns)
                if k and abs(drift - k * self.wrap_ns) <= self.max_jump_ns:
                    fix, kind = k * self.wrap_ns, f"{k} time wrap(s) missed in a gap"
            self.offset_ns += fix
            self.jumps += 1
            logger.warning("event sensor clock %s (%.3f s)", kind, fix / 1e9)
        return self.offset_ns


# -- per-encoding decoders (sensor ns in, on the sensor clock) ---------------------------------
Decoded = tuple[tuple[np.ndarray, ...] | None, tuple[np.ndarray, ...] | None]
"""What an encoding's decoder yields for one packet, on the sensor clock in its own time unit:
change events `(t, x u16, y u16, p u8 0/1)` and triggers `(t, id u16, edge u8 0/1)`, or None."""

PacketArgs = tuple[bytes | memoryview, int, int, bool]
"""One packet for `PacketDecoder.decode_batch`: (payload, time_base, stamp_ns, is_bigendian)."""
_POLARITY = np.array([-1, 1], dtype=np.int8)
_TRIGGER_MARK_X = 2016
"""EVT 3.0 trigger words are fed to the evt3 package as ADDR_X events at x = 2016 + channel."""
_BOUNDARY_WORD = 0x2FFF
"""ADDR_X x = 2047, polarity 1: marks the end of each packet in a batch (`PacketDecoder.decode_batch`)."""


def _evt3_mark_table() -> np.ndarray:
    """uint16 word → word: EXT_TRIGGER (edge bit 0, channel bits 8-11) → ADDR_X marker, others kept."""
    table = np.arange(1 << 16, dtype=np.uint16)
    trig = np.arange(0xA000, 0xB000, dtype=np.uint16)
    table[0xA000:0xB000] = 0x2000 | ((trig & 1) << 11) | (_TRIGGER_MARK_X + ((trig >> 8) & 0xF))
    return table


_EVT3_MARK = _evt3_mark_table()
_TRIGGER_BYTE = re.compile(rb"[\xa0-\xaf]")  # the high byte of an EVT 3.0 EXT_TRIGGER word
_TIME_HIGH_BYTE = re.compile(rb"[\x80-\x8f]")  # ... of a TIME_HIGH word


class _Evt3:
    """EVT 3.0 through the `evt3` package's streaming decoder (times in µs), triggers included.

    The package's `Decoder.feed` returns change events only. So that each trigger gets the very
    time the package holds at its word, a packet's trigger words are rewritten in place as ADDR_X
    words (which change no decoder state) at x = 2016 + channel with polarity = edge; those events
    are read back as triggers and, lying outside any sensor narrower than 2016 px, are dropped with
    the out-of-bounds events. Normally they are exactly the events at 2016 ≤ x < 2032; when the
    count does not match (genuine out-of-range events, or words skipped before the stream's first
    TIME_HIGH) they are located exactly from the number of events each word yields. A batch of
    packets is fed as one stream with a marker word (x = 2047) after each packet.
    """

    scale = 1000  # µs → ns

    def __init__(self, width: int, height: int) -> None:
        try:
            import evt3
        except ImportError:  # pragma: no cover - evt3 is a dependency
            raise DecodeError("decoding evt3 needs the 'evt3' package (pip install evt3)") from None
        if width > _TRIGGER_MARK_X:
            raise DecodeError(f"EVT 3.0 sensors wider than {_TRIGGER_MARK_X} px are not supported (width {width})")
        self._dec = evt3.Decoder(sensor_width=max(width, 1), sensor_height=max(height, 1))
        self._pending = b""  # an odd trailing byte, completed by the next packet
        self._started = False  # a TIME_HIGH was seen: the package no longer skips words

    def __call__(self, payload: memoryview, time_base: int, is_bigendian: bool) -> Decoded:  # noqa: ARG002
        data = bytes(payload)  # the package takes bytes only
        if self._pending or len(data) % 2:
            joined = self._pending + data
            cut = len(joined) - len(joined) % 2
            data, self._pending = joined[:cut], joined[cut:]
        high = data[1::2]
        started_before = self._started
        if not started_before:
            self._started = _TIME_HIGH_BYTE.search(high) is not None
        if _TRIGGER_BYTE.search(high) is None:
            out = self._dec.feed(data)
            return (out.t, out.x, out.y, out.p), None
        w = np.frombuffer(data, dtype="<u2")
        marked = _EVT3_MARK[w]
        out = self._dec.feed(marked.tobytes())
        t, x, y, p = out.t, out.x, out.y, out.p
        sel = np.flatnonzero(x >= _TRIGGER_MARK_X)
        if sel.size == 0:  # all before the stream's first TIME_HIGH: skipped, as the package does
            return (t, x, y, p), None
        n_trig = int(np.count_nonzero((w >> 12) == 10))
        if not started_before or n_trig != sel.size or int(x[sel].max()) >= _TRIGGER_MARK_X + 16:
            sel = _marker_index(marked, (w >> 12) == 10, started_before, len(t))
        triggers = (t[sel], x[sel] - np.uint16(_TRIGGER_MARK_X), p[sel])
        return (t, x, y, p), triggers

    def can_batch(self, payloads: list[bytes]) -> bool:
        """A batch needs a started stream (no skipped words) and whole words in every packet."""
        return self._started and not self._pending and not any(len(b) % 2 for b in payloads)

    def batch(self, payloads: list[bytes]) -> tuple[np.ndarray, ...]:
        """Feed packets as one stream, a boundary marker after each: `(t µs, x, y, p, boundary
        event index per packet, trigger event indices)`."""
        boundary = _BOUNDARY_WORD.to_bytes(2, "little")
        data = boundary.join(payloads) + boundary
        trig_at = np.empty(0, np.intp)
        if _TRIGGER_BYTE.search(data, 1) is not None:  # cheap test on all bytes first
            buf = bytearray(data)
            w = np.frombuffer(buf, dtype="<u2")
            trig_at = np.flatnonzero((w >> 12) == 10)
            w[trig_at] = _EVT3_MARK[w[trig_at]]
            data = bytes(buf)
        out = self._dec.feed(data)
        t, x, y, p = out.t, out.x, out.y, out.p
        big = np.flatnonzero(x >= _TRIGGER_MARK_X)
        xb = x[big]
        bnd = big[(xb == 2047) & (p[big] == 1)]
        trg = big[xb < _TRIGGER_MARK_X + 16]
        if len(bnd) != len(payloads) or len(trg) != len(trig_at):  # genuine events at x ≥ 2016
            words = np.frombuffer(data, dtype="<u2")
            ends = np.cumsum([len(b) // 2 + 1 for b in payloads]) - 1
            is_mark = np.zeros(len(words), dtype=bool)
            is_mark[trig_at] = True
            is_mark[ends] = True
            marks = _marker_index(words, is_mark, True, len(t))
            is_end = np.zeros(len(words), dtype=bool)
            is_end[ends] = True
            kind = is_end[np.flatnonzero(is_mark)]
            bnd, trg = marks[kind], marks[~kind]
        return t, x, y, p, bnd, trg


def _marker_index(words: np.ndarray, trig: np.ndarray, started_before: bool, n_out: int) -> np.ndarray:
    """Event indices of the marker words `trig` in the package's output (`n_out` events) of `words`.

    Events per word: ADDR_X (marker included) 1, VECT_12 popcount of 12 bits, VECT_8 of 8 bits,
    none before the stream's first TIME_HIGH (the package skips those words).
    """
    start = 0
    if not started_before:
        th = np.flatnonzero((words >> 12) == 8)
        if th.size == 0:
            return np.empty(0, np.intp)
        start = int(th[0]) + 1
    w = words[start:]
    code = w >> 12
    n = np.zeros(len(w), dtype=np.int64)
    n[code == 2] = 1
    v12, v8 = code == 4, code == 5
    n[v12] = np.bitwise_count(w[v12] & 0xFFF)
    n[v8] = np.bitwise_count(w[v8] & 0xFF)
    if int(n.sum()) != n_out:
        raise DecodeError(f"evt3: the decoder yielded {n_out} events where the words encode {int(n.sum())}")
    first = np.cumsum(n) - n
    return first[trig[start:]].astype(np.intp)


def _bit_table() -> np.ndarray:
    """[mask, k] → index of the k-th set bit of the 8-bit `mask` (0 where there is none)."""
    table = np.zeros((256, 8), dtype=np.uint16)
    for mask in range(256):
        bits = [b for b in range(8) if mask >> b & 1]
        table[mask, : len(bits)] = bits
    return table


_BIT_OF = _bit_table()


_FIELD_BITS = 21
_FIELD_MASK = (1 << _FIELD_BITS) - 1


def _counts_before(code: np.ndarray, kinds: tuple[int, ...], query: np.ndarray) -> list[np.ndarray]:
    """For each word type in `kinds` (≤ 3): how many words of it precede each query word.

    One cumulative sum of the three counts packed in 21-bit fields of an int64 (packets under 2²¹
    words); larger packets take one sum per type.
    """
    if len(code) < (1 << _FIELD_BITS):
        table = np.zeros(16, dtype=np.int64)
        for k, kind in enumerate(kinds):
            table[kind] = 1 << (_FIELD_BITS * k)
        acc = np.cumsum(table.take(code))[query]
        return [(acc >> (_FIELD_BITS * k)) & _FIELD_MASK for k in range(len(kinds))]
    return [np.cumsum(code == kind)[query] for kind in kinds]


def _setter_values(w: np.ndarray, code: np.ndarray, kind: int, mask: int, carry: int) -> np.ndarray:
    """`[carry, value of each word of type kind...]`, indexed by a `_counts_before` count."""
    vals = w[np.flatnonzero(code == kind)] & mask
    return np.concatenate((np.array([carry], dtype=vals.dtype), vals))


class _LibcaerCmp:
    """libcaer_driver's compressed DAVIS format (module docstring); x, base y, polarity carried."""

    scale = 1  # ns

    def __init__(self) -> None:
        self.x = 0
        self.base_y = 0
        self.polarity = 0

    def __call__(self, payload: memoryview, time_base: int, is_bigendian: bool) -> Decoded:
        w = np.frombuffer(payload, dtype=">u2" if is_bigendian else "<u2", count=len(payload) // 2)
        code = w >> 12
        sub = np.flatnonzero((code - np.uint16(4)) <= 1)  # VECT_BASE_Y and VECT_8 words (usually few)
        vectors = sub.size > 0
        q = np.flatnonzero(((code == 3) | (code == 5)) if vectors else (code == 3))
        xs = _setter_values(w, code, 2, 0x7FF, self.x)
        self.x = int(xs[-1])
        vec_words = self._vectors(w, code, sub) if vectors else None  # updates the carried state
        if q.size == 0:
            return None, None
        # time: TIME_HIGH / TIME_LOW both start at 0 in each packet, µs after time_base
        n_high, n_low, n_x = _counts_before(code, (0, 1, 2), q)
        highs = _setter_values(w, code, 0, 0xFFF, 0).astype(np.int64)
        lows = _setter_values(w, code, 1, 0xFFF, 0).astype(np.int64)
        t = ((highs[n_high] << 12) | lows[n_low]) * 1000 + int(time_base)
        x_q = xs[n_x]
        wq = w[q]
        y = wq & 0x7FF
        p = ((wq >> 11) & 1).astype(np.uint8)
        if vec_words is None:
            return (t, x_q, y, p), None
        base_v, pol_v, mask_v = vec_words
        # each VECT_8 query becomes the set bits of its mask (y = base + bit, in order), in place
        k = np.searchsorted(q, sub[code[sub] == 5])
        n = np.bitwise_count(mask_v).astype(np.intp)
        per_row = np.ones(len(q), dtype=np.intp)
        per_row[k] = n
        rows = np.repeat(np.arange(len(q)), per_row)
        is_vec = np.zeros(len(q), dtype=bool)
        is_vec[k] = True
        y_e, p_e = y[rows], p[rows]
        at = np.flatnonzero(is_vec[rows])
        v = np.repeat(np.arange(len(k)), n)
        rank = np.arange(len(at)) - np.repeat(np.cumsum(n) - n, n)
        y_e[at] = base_v[v] + _BIT_OF[mask_v[v], rank]
        p_e[at] = pol_v[v]
        return (t[rows], x_q[rows], y_e, p_e), None

    def _vectors(self, w: np.ndarray, code: np.ndarray, sub: np.ndarray) -> tuple[np.ndarray, ...]:
        """Base y, polarity and 8-bit mask of each VECT_8 word (`sub`: the positions of the
        VECT_BASE_Y and VECT_8 words; VECT_BASE_Y sets base and polarity, each VECT_8 then moves
        the base by 8); updates the carried state."""
        is_base = code[sub] == 4
        group = np.cumsum(is_base)  # 0: the base carried from the previous packet
        ws = w[sub[is_base]]
        bases = np.concatenate(([self.base_y], ws & 0x7FF)).astype(np.int64)
        pols = np.concatenate(([self.polarity], (ws >> 11) & 1)).astype(np.uint8)
        is_v8 = ~is_base
        v8_before = np.cumsum(is_v8) - is_v8
        v8_at_base = np.concatenate(([0], v8_before[is_base]))
        g = int(group[-1])
        self.base_y = int(bases[g] + 8 * (int(np.count_nonzero(is_v8)) - int(v8_at_base[g])))
        self.polarity = int(pols[g])
        v8_group = group[is_v8]
        base = (bases[v8_group] + 8 * (v8_before[is_v8] - v8_at_base[v8_group])).astype(np.uint16)
        return base, pols[v8_group], (w[sub[is_v8]] & 0xFF).astype(np.uint8)


def _libcaer(payload: memoryview, time_base: int, is_bigendian: bool) -> Decoded:  # noqa: ARG001
    """libcaer polarity events (always little endian, as libcaer stores them)."""
    n = len(payload) // 8
    if n == 0:
        return None, None
    rec = np.frombuffer(payload, dtype=np.dtype([("data", "<u4"), ("ts", "<i4")]), count=n)
    data = rec["data"]
    ts = rec["ts"].astype(np.int64)
    if n > 1:
        back = ts[1:] < ts[:-1]
        if back.any():  # the 31-bit µs counter wrapped inside the packet
            ts[1:] += np.cumsum(back) << 31
    t = ts * 1000 + int(time_base)
    x = ((data >> 17) & 0x7FFF).astype(np.uint16)
    y = ((data >> 2) & 0x7FFF).astype(np.uint16)
    p = ((data >> 1) & 1).astype(np.uint8)
    return (t, x, y, p), None


def _words64(payload: memoryview, is_bigendian: bool) -> np.ndarray:
    return np.frombuffer(payload, dtype=">u8" if is_bigendian else "<u8", count=len(payload) // 8)


def _mono(payload: memoryview, time_base: int, is_bigendian: bool) -> Decoded:
    v = _words64(payload, is_bigendian)
    if len(v) == 0:
        return None, None
    hi = (v >> 32).astype(np.uint32)
    t = (v & 0xFFFFFFFF).astype(np.int64) + int(time_base)
    x = (hi & 0xFFFF).astype(np.uint16)
    y = ((hi >> 16) & 0x7FFF).astype(np.uint16)
    p = (hi >> 31).astype(np.uint8)
    return (t, x, y, p), None


def _trigger(payload: memoryview, time_base: int, is_bigendian: bool) -> Decoded:
    v = _words64(payload, is_bigendian)
    if len(v) == 0:
        return None, None
    hi = (v >> 32).astype(np.uint32)
    t = (v & 0xFFFFFFFF).astype(np.int64) + int(time_base)
    return None, (t, ((hi >> 16) & 0x7FFF).astype(np.uint16), (hi >> 31).astype(np.uint8))


_DECODERS = {"libcaer": _libcaer, "mono": _mono, "trigger": _trigger}


class _Plain:
    """A stateless decoder function with its time unit (ns)."""

    scale = 1

    def __init__(self, func) -> None:  # noqa: ANN001
        self.func = func

    def __call__(self, payload: memoryview, time_base: int, is_bigendian: bool) -> Decoded:
        return self.func(payload, time_base, is_bigendian)


def _to_log_ns(t: np.ndarray, scale: int, offset: int) -> np.ndarray:
    """Sensor times in units of `scale` ns → int64 log-clock ns (a new array)."""
    if scale == 1 and t.dtype == np.int64:
        return t + offset if offset else t
    out = np.multiply(t, scale, out=np.empty(len(t), dtype=np.int64), casting="unsafe")
    if offset:
        out += offset
    return out


class PacketDecoder:
    """Streaming decoder of one topic's EventPacket payloads (one instance per topic, in log order).

    `decode(payload, time_base, stamp_ns, is_bigendian) -> (Events, Triggers)` on the log clock
    (module docstring). `clock`: "auto" (sensor for libcaer/libcaer_cmp, header otherwise),
    "header" or "sensor". Raises `DecodeError` for an unknown encoding or corrupt data.
    """

    def __init__(
        self, encoding: str, width: int, height: int, clock: str = "auto",
        max_clock_jump_ns: int = DEFAULT_MAX_CLOCK_JUMP_NS,
    ) -> None:  # fmt: skip
        if encoding not in ENCODINGS:
            raise DecodeError(f"unsupported event encoding {encoding!r} (supported: {', '.join(ENCODINGS)})")
        if clock not in ("auto", "header", "sensor"):
            raise UsageError(f"clock must be 'auto', 'header' or 'sensor', not {clock!r}")
        if clock == "auto":
            clock = "sensor" if encoding in SENSOR_CLOCK_ENCODINGS else "header"
        self.encoding = encoding
        self.width = int(width)
        self.height = int(height)
        self._clock = _Clock(clock, int(max_clock_jump_ns), EVT3_WRAP_NS if encoding == "evt3" else None)
        self._impl: _Evt3 | _LibcaerCmp | _Plain
        # bounds: evt3's trigger markers (x ≥ 2016) must go even when the size is unknown
        self._bound_x, self._bound_y = self.width, self.height
        if encoding == "evt3":
            self._impl = _Evt3(self.width, self.height)
            self._bound_x = self.width or _TRIGGER_MARK_X
            self._bound_y = self.height or 2048
        elif encoding == "libcaer_cmp":
            self._impl = _LibcaerCmp()
        else:
            self._impl = _Plain(_DECODERS[encoding])
        self.dropped_out_of_bounds = 0
        """Change events outside width × height, dropped (as upstream's decoders do)."""

    @property
    def clock(self) -> str:
        return self._clock.mode

    @property
    def offset_ns(self) -> int | None:
        """The constant sensor → log clock offset (ns), None before the first timed packet."""
        return self._clock.offset_ns

    @property
    def first_sensor_time_ns(self) -> int | None:
        """Sensor time (ns) of the first decoded event or trigger."""
        return self._clock.first_sensor_ns

    @property
    def clock_jumps(self) -> int:
        """Jumps between packets repaired so far (missed wraps, counter resets)."""
        return self._clock.jumps

    def decode(
        self, payload: bytes | memoryview, time_base: int, stamp_ns: int, is_bigendian: bool = False
    ) -> tuple[Events, Triggers]:
        """One packet's payload → change events and triggers on the log clock (ns)."""
        try:
            ev, tr = self._impl(memoryview(payload).cast("B"), time_base, is_bigendian)
        except DecodeError:
            raise
        except ValueError as exc:  # the evt3 package raises on malformed streams
            raise DecodeError(f"cannot decode a {self.encoding} packet: {type(exc).__name__}: {exc}") from None
        has_ev = ev is not None and len(ev[0]) > 0
        has_tr = tr is not None and len(tr[0]) > 0
        if not has_ev and not has_tr:
            return Events.empty(), _EMPTY_TRIGGERS
        scale = self._impl.scale
        first = int(ev[0][0]) if has_ev else int(tr[0][0])
        if has_ev and has_tr:
            first = min(first, int(tr[0][0]))
        offset = self._clock.offset(first * scale, int(stamp_ns))
        events = Events.empty()
        if has_ev:
            t, x, y, p = ev
            if self._bound_x and self._bound_y and (int(x.max()) >= self._bound_x or int(y.max()) >= self._bound_y):
                keep = np.flatnonzero((x < self._bound_x) & (y < self._bound_y))
                self.dropped_out_of_bounds += len(x) - len(keep) - (len(tr[0]) if has_tr else 0)
                t, x, y, p = t[keep], x[keep], y[keep], p[keep]
            if len(t):
                events = Events(_to_log_ns(t, scale, offset), x, y, _POLARITY.take(p))
        triggers = _EMPTY_TRIGGERS
        if has_tr:
            triggers = Triggers(_to_log_ns(tr[0], scale, offset), tr[1], _POLARITY.take(tr[2]))
        return events, triggers

    def decode_batch(self, packets: Sequence[PacketArgs]) -> list[tuple[Events, Triggers]]:
        """`decode` of consecutive packets `(payload, time_base, stamp_ns, is_bigendian)` at once:
        the same results, with the per-call cost paid once (evt3; other encodings loop)."""
        if self.encoding != "evt3" or len(packets) < 2:
            return [self.decode(*pk) for pk in packets]
        impl = self._impl
        if not isinstance(impl, _Evt3):  # pragma: no cover - evt3 always has an _Evt3
            raise TypeError("decode_batch: evt3 decoder expected")
        payloads = [bytes(pk[0]) for pk in packets]
        if not impl.can_batch(payloads):
            head = self.decode(*packets[0])
            return [head, *self.decode_batch(packets[1:])]
        try:
            t, x, y, p, bnd, trg = impl.batch(payloads)
        except ValueError as exc:
            raise DecodeError(f"cannot decode a {self.encoding} packet: {type(exc).__name__}: {exc}") from None
        k = len(packets)
        starts = np.concatenate(([0], bnd[:-1] + 1))
        # the clock, packet by packet: first decoded word (event, out of bounds or trigger)
        offsets = np.zeros(k, dtype=np.int64)
        offset = self._clock.offset_ns or 0
        for i, (a, b) in enumerate(zip(starts.tolist(), bnd.tolist(), strict=True)):
            if b > a:
                offset = self._clock.offset(int(t[a]) * 1000, int(packets[i][2]))
            offsets[i] = offset
        sel = np.flatnonzero((x < self._bound_x) & (y < self._bound_y))
        ends = np.searchsorted(sel, bnd)
        counts = np.diff(ends, prepend=0)
        self.dropped_out_of_bounds += len(x) - len(sel) - k - len(trg)
        per_event = offsets[0] if bool(np.all(offsets == offsets[0])) else np.repeat(offsets, counts)
        t_all = np.multiply(t[sel], 1000, out=np.empty(len(sel), np.int64), casting="unsafe")
        t_all += per_event
        x_all, y_all, p_all = x[sel], y[sel], _POLARITY.take(p[sel])
        trig_of = np.searchsorted(bnd, trg)
        t_tr = np.multiply(t[trg], 1000, out=np.empty(len(trg), np.int64), casting="unsafe") + offsets[trig_of]
        id_tr = x[trg] - np.uint16(_TRIGGER_MARK_X)
        pol_tr = _POLARITY.take(p[trg])
        tr_ends = np.searchsorted(trig_of, np.arange(1, k + 1)).tolist()
        results = []
        a = ta = 0
        for b, tb in zip(ends.tolist(), tr_ends, strict=True):
            events = Events(t_all[a:b], x_all[a:b], y_all[a:b], p_all[a:b]) if b > a else Events.empty()
            trig = Triggers(t_tr[ta:tb], id_tr[ta:tb], pol_tr[ta:tb]) if tb > ta else _EMPTY_TRIGGERS
            results.append((events, trig))
            a, ta = b, tb
        return results

    def count(
        self, payload: bytes | memoryview, time_base: int, stamp_ns: int, is_bigendian: bool = False
    ) -> tuple[int, int]:
        """(change events, triggers) of one packet, exactly as `decode` yields them."""
        events, triggers = self.decode(payload, time_base, stamp_ns, is_bigendian)
        return len(events), len(triggers)
