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
A packet whose sensor time disagrees with its header stamp by more than `max_clock_jump_ns` (beyond
the first packet's latency) is a jump: whole EVT 3.0 wraps missed in a gap are added back, any other
jump (counter reset) re-anchors the offset once. Both are logged and counted in `clock_jumps`.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass

import numpy as np

from evproc.errors import UsageError
from evproc.io.errors import DecodeError
from evproc.types import Events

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


@dataclass(frozen=True, slots=True)
class Triggers:
    """External-trigger events on the log clock: `t_ns` int64, `id` channel uint16, `polarity` int8
    (+1 edge bit 1, Metavision's rising edge; -1 edge bit 0)."""

    t_ns: np.ndarray
    id: np.ndarray
    polarity: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def empty() -> Triggers:
        return Triggers(np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.int8))

    @staticmethod
    def concat(parts: list[Triggers]) -> Triggers:
        if not parts:
            return Triggers.empty()
        if len(parts) == 1:
            return parts[0]
        return Triggers(
            np.concatenate([t.t_ns for t in parts]),
            np.concatenate([t.id for t in parts]),
            np.concatenate([t.polarity for t in parts]),
        )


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


def _need(raw: memoryview, end: int, what: str) -> None:
    if end > len(raw):
        raise DecodeError(f"EventPacket truncated: {what} needs {end} bytes, has {len(raw)}")


def _text(raw: memoryview, pos: int, length: int, cdr: bool, what: str) -> str:
    _need(raw, pos + length, what)
    data = bytes(raw[pos : pos + length])
    if cdr:
        if not data.endswith(b"\x00"):
            raise DecodeError(f"corrupt CDR string in {what} (no terminating NUL)")
        data = data[:-1]
    try:
        return data.decode()
    except UnicodeDecodeError:
        raise DecodeError(f"{what} is not valid UTF-8") from None


def parse_event_packet(raw: bytes | memoryview, cdr: bool) -> EventPacketMsg:
    """Parse a serialised EventPacket (ROS 1, or CDR with the 4-byte encapsulation header).

    Layout: Header (ROS 1: seq u32, stamp u32 u32, frame_id; CDR: stamp i32 u32, frame_id), height
    u32, width u32, seq u64, time_base u64, encoding string, is_bigendian u8, events u8[] (u32
    length + bytes); CDR aligns each field to its size relative to the payload after the
    encapsulation header. Only for the known field layout (`PACKET_FIELDS`). Raises `DecodeError`.
    """
    mv = memoryview(raw).cast("B")
    if cdr:
        _need(mv, 4, "CDR encapsulation header")
        if mv[0] != 0 or mv[1] not in (0, 1):
            raise DecodeError(f"unsupported CDR encapsulation {bytes(mv[:2]).hex()}")
        e = "<" if mv[1] == 1 else ">"
        _need(mv, 16, "header")
        sec, nsec, flen = struct.unpack_from(e + "iII", mv, 4)
        frame_id = _text(mv, 16, flen, True, "frame_id")
        pos = 16 + flen
        pos += -(pos - 4) % 4
        _need(mv, pos + 8, "height, width")
        height, width = struct.unpack_from(e + "II", mv, pos)
        pos += 8
        pos += -(pos - 4) % 8
        _need(mv, pos + 20, "seq, time_base, encoding length")
        seq, time_base, elen = struct.unpack_from(e + "QQI", mv, pos)
        encoding = _text(mv, pos + 20, elen, True, "encoding")
        pos += 20 + elen
        _need(mv, pos + 1, "is_bigendian")
        bigendian = mv[pos] != 0
        pos += 1
        pos += -(pos - 4) % 4
    else:
        e = "<"
        _need(mv, 16, "header")
        _hseq, sec, nsec, flen = struct.unpack_from("<IIII", mv, 0)
        frame_id = _text(mv, 16, flen, False, "frame_id")
        pos = 16 + flen
        _need(mv, pos + 28, "height .. encoding length")
        height, width, seq, time_base, elen = struct.unpack_from("<IIQQI", mv, pos)
        encoding = _text(mv, pos + 28, elen, False, "encoding")
        pos += 28 + elen
        _need(mv, pos + 1, "is_bigendian")
        bigendian = mv[pos] != 0
        pos += 1
    _need(mv, pos + 4, "events length")
    (n,) = struct.unpack_from(e + "I", mv, pos)
    pos += 4
    _need(mv, pos + n, f"{n} event bytes")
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
        self.jumps = 0

    def offset(self, first_sensor_ns: int, stamp_ns: int) -> int:
        if self.offset_ns is None:
            self.first_sensor_ns = first_sensor_ns
            self.offset_ns = stamp_ns - first_sensor_ns if self.mode == "header" else 0
            self._latency0 = stamp_ns - first_sensor_ns - self.offset_ns
            return self.offset_ns
        drift = stamp_ns - (first_sensor_ns + self.offset_ns) - self._latency0
        if abs(drift) > self.max_jump_ns:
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
def _bounded(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray | None:
    """Index of the in-bounds events, or None when all are (or the size is unknown)."""
    if not width or not height or len(x) == 0:
        return None
    if int(x.max()) < width and int(y.max()) < height:
        return None
    return np.flatnonzero((x < width) & (y < height))


