"""Open a log, find its streams by message type, and iterate them as evproc types in time order.

`open_log(path)` accepts a ROS 1 `.bag`, a ROS 2 bag folder (sqlite3 or MCAP storage) or a bare
`.mcap` file. Streams (SPEC §2) are found by message type; `IoConfig` topics override. Events are
decoded with numpy (`event_codecs`) when the log's definition has the known layout, else through
rosbags' generic deserialiser. Iteration is a stream: memory does not grow with log length.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evproc.config import IoConfig
from evproc.errors import InputError, StreamMissingError
from evproc.io import event_codecs, messages, std_codecs
from evproc.io.backends import Backend, DamageAtEnd, TopicInfo, open_backend
from evproc.io.errors import DecodeError, LogFormatError
from evproc.io.packet_codecs import PACKET_TYPES, EventPacketMsg, PacketDecoder, parse_event_packet
from evproc.io.typestore import (
    ROS1_STORE,
    ROS2_STORE,
    add_missing,
    builtin_types,
    bundled_types,
    defines_all,
    embedded_types,
    reference_types,
    same_definitions,
    typestore_for_log,
)
from evproc.types import CameraModel, EventChunk, EventLabels, Events, EventsBatch, LabelsBatch, Transform

logger = logging.getLogger(__name__)

EVENT_TYPES = ("dvs_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray")
"""Event message types with the dvs layout (x u16, y u16, time, bool polarity)."""
STREAM_KINDS = (
    "events", "imu", "depth", "camera_info", "depth_camera_info",
    "odometry", "obstacles", "event_labels", "segments",
)  # fmt: skip
DEPTH_ENCODINGS = ("32FC1", "16UC1", "MONO16")


class TfTree:
    """Static transforms from `/tf_static`; `lookup(target, source)` composes along the tree."""

    def __init__(self, transforms: Iterable[Transform] = ()) -> None:
        self._edges: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
        self.transforms: list[Transform] = []
        for tf in transforms:
            self.add(tf)

    def add(self, tf: Transform) -> None:
        self.transforms.append(tf)
        R, t = np.asarray(tf.R), np.asarray(tf.t)
        # parent <- child: p_parent = R p_child + t ; child <- parent: p_child = Rᵀ (p_parent - t)
        self._edges.setdefault(tf.child, []).append((tf.parent, R, t))
        self._edges.setdefault(tf.parent, []).append((tf.child, R.T, -R.T @ t))

    @property
    def frames(self) -> set[str]:
        return set(self._edges)

    def lookup(self, target: str, source: str) -> Transform:
        """`T_target_source` (p_target = R p_source + t). Raises `InputError` if not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return Transform(target, source, np.eye(3), np.zeros(3))
        queue: deque[tuple[str, np.ndarray, np.ndarray]] = deque([(source, np.eye(3), np.zeros(3))])
        seen = {source}
        while queue:
            frame, R, t = queue.popleft()  # p_frame = R p_source + t
            for nxt, R_e, t_e in self._edges.get(frame, []):
                if nxt in seen:
                    continue
                R_n, t_n = R_e @ R, R_e @ t + t_e
                if nxt == target:
                    return Transform(target, source, R_n, t_n)
                seen.add(nxt)
                queue.append((nxt, R_n, t_n))
        raise InputError(f"no transform from {source!r} to {target!r} in /tf_static (frames: {sorted(self.frames)})")


@dataclass
class ReadStats:
    """What the reader dropped or repaired while iterating (reported by the commands)."""

    event_messages: int = 0
    empty_event_messages: int = 0
    events: int = 0
    """Events delivered (after the drops below)."""
    events_outside_sensor: int = 0
    """Dropped: x ≥ width or y ≥ height of the sensor."""
    events_unsorted_messages: int = 0
    """Messages whose events were out of time order (sorted, stable)."""
    triggers: int = 0
    """External-trigger events delivered beside the change events (driver packets)."""
    packet_events_out_of_bounds: int = 0
    """Driver packets: change events outside the packet's width × height, dropped by the decoder."""
    packet_clock_jumps: int = 0
    """Driver packets: time jumps between packets repaired (missed EVT 3.0 wraps, counter resets)."""
    undecodable_messages: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


_IN_BATCH = ("in_batch", None)
"""A group decoder's answer for a message whose item is in the batch item at the group's first."""


def _labels_items(decoded: list[Any]) -> list[Any]:
    """`decode_labels_many`'s answer as group items: `("event_labels", EventLabels)` each, None
    where a message did not decode (it is then decoded alone)."""
    return [None if d is None else ("event_labels", EventLabels(d[0], d[2])) for d in decoded]


class Log:
    """An opened log. Use `open_log`; close it (or use it as a context manager)."""

    def __init__(self, path: Path, backend: Backend, io_config: IoConfig) -> None:
        self.path = path
        self._backend = backend
        self.io_config = io_config
        self.format: str = backend.format
        self.cdr: bool = backend.cdr
        self.topics: dict[str, TopicInfo] = backend.topics
        self.start_ns: int = backend.start_ns
        self.end_ns: int = backend.end_ns
        self.damage: str | None = backend.damage
        self.lost_messages: dict[str, int] = {}
        """Topic → messages the container's index lists that damage made unreadable (read so far)."""
        """What of a damaged container could not be read (also logged as a warning), or None."""
        self.stats = ReadStats()
        """What the last pass of `iter_streams` dropped or repaired."""
        self._decoders: dict[str, PacketDecoder] = {}
        self._store: Any = None
        self._fielddefs = self._definitions()
        self._event_fast = self._event_layout_is_known()
        self._std_fast = self._std_layout_is_known()
        self.streams: dict[str, str | None] = dict.fromkeys(STREAM_KINDS)
        self.events_frame: str | None = None
        self.events_size: tuple[int, int] | None = None  # (width, height) from the event messages
        self.imu_frame: str | None = None
        self.camera: CameraModel | None = None
        self.depth_camera: CameraModel | None = None
        self.tf = TfTree()
        self._find_streams()

    # -- set-up ----------------------------------------------------------------------------------
    def _definitions(self) -> Mapping[str, Any]:
        """The field definitions the log is decoded with (`typestore`'s), for the layout checks of
        the fast codecs. Where the log defines all its types (MCAP, ROS 1, ROS 2 Iron+), these are
        its own and evproc's bundled ones, and the type store itself is built only when a message
        needs a generic decode (registering ~30 types costs ~20 ms; a standard log needs none)."""
        embedded = embedded_types({
            t.msgtype: (t.definition, t.definition_encoding) for t in self.topics.values() if t.definition
        })
        self._embedded = embedded
        if embedded and defines_all(embedded, {t.msgtype for t in self.topics.values()}):
            return {**builtin_types(), **bundled_types(), **embedded}
        return self.typestore.fielddefs

    @property
    def typestore(self) -> Any:
        """The log's own definitions, over rosbags' store of its ROS version where they leave a
        type of one of its topics undefined (a ROS 2 bag before Iron records none); built on
        first use."""
        if self._store is None:
            store = typestore_for_log(self._embedded, {t.msgtype for t in self.topics.values()},
                                      ROS2_STORE if self.cdr else ROS1_STORE)
            add_missing(store, bundled_types())
            self._store = store
        return self._store

    def _event_layout_is_known(self) -> dict[str, bool]:
        """Per event type: does the log's definition equal the bundled one (numpy fast path)?"""
        bundled = bundled_types()
        result = {}
        for msgtype in (*EVENT_TYPES, *PACKET_TYPES):
            names = [msgtype] if msgtype in PACKET_TYPES else [msgtype, f"{msgtype.split('/')[0]}/msg/Event"]
            result[msgtype] = same_definitions(self._fielddefs, bundled, names)
        return result

    def _std_layout_is_known(self) -> dict[str, bool]:
        """Per `std_codecs` type: does the log define it (and its parts) as rosbags' store does?"""
        return std_codecs.layout_is_standard(self._fielddefs, reference_types(2 if self.cdr else 1))

    def _topics_of(self, *msgtypes: str) -> list[str]:
        return [name for name, t in self.topics.items() if t.msgtype in msgtypes and t.count > 0]

    def _first(self, topic: str, pick: Any = None, pick_raw: Any = None) -> Any | None:
        """`pick(message)` (default: the message) of the first message of `topic` that decodes
        generically and has what `pick` reads (the log's own definition may lack a field); None.
        `pick_raw(raw)`: the same from the serialised message by a `std_codecs` decoder, used where
        the log's definition is the standard one (no generic decoder to build: ~5 ms a type)."""
        fast = pick_raw is not None and self._std_fast.get(self.topics[topic].msgtype)
        for _topic, _t, raw in self._raw_messages([topic]):
            try:
                if fast:
                    return pick_raw(raw)
                msg = self.deserialize(topic, raw)
                return msg if pick is None else pick(msg)
            except (InputError, AttributeError, TypeError, ValueError):
                continue
        return None

    def _choose(self, kind: str, override: str | None, candidates: list[str], prefer: tuple[str, ...] = (),
                types: tuple[str, ...] = ()) -> str | None:
        """The topic of `kind`: `override` (which must be one of `types`, when given), else the
        first candidate with a word of `prefer` in its name, else the first candidate."""
        if override is not None:
            if override not in self.topics:
                raise StreamMissingError(f"{kind} topic {override} is not in the log", self.path)
            msgtype = self.topics[override].msgtype
            if types and msgtype not in types:
                raise StreamMissingError(f"{kind} topic {override} carries {msgtype}, not {' or '.join(types)}",
                                         self.path)
            return override
        for word in prefer:
            for name in candidates:
                if word in name.lower():
                    return name
        return candidates[0] if candidates else None

    def _find_streams(self) -> None:
        cfg, s = self.io_config, self.streams
        candidates = self._topics_of(*EVENT_TYPES, *PACKET_TYPES)
        s["events"] = self._choose("events", cfg.events_topic, candidates, ("event",), (*EVENT_TYPES, *PACKET_TYPES))
        if s["events"] is not None:
            self._peek_events(s["events"])
        s["imu"] = self._choose("IMU", cfg.imu_topic, self._topics_of("sensor_msgs/msg/Imu"), ("dvs", "event", "imu"),
                                ("sensor_msgs/msg/Imu",))
        if s["imu"] is not None:
            self.imu_frame = self._first(s["imu"], lambda m: str(m.header.frame_id).lstrip("/"),
                                         lambda raw: std_codecs.imu_frame_id(raw, self.cdr).lstrip("/"))
        images = self._topics_of("sensor_msgs/msg/Image")
        if cfg.depth_topic is None:
            images = [t for t in images if self._is_depth(t)]
        s["depth"] = self._choose("depth", cfg.depth_topic, images, ("depth",), ("sensor_msgs/msg/Image",))
        depth_frame = None
        if s["depth"] is not None:
            depth_frame = self._first(s["depth"], lambda m: str(m.header.frame_id).lstrip("/"),
                                      lambda raw: std_codecs.image_fields(raw, self.cdr)[1].lstrip("/"))
        self._find_cameras(depth_frame)
        odo = self._topics_of("nav_msgs/msg/Odometry") or self._topics_of("geometry_msgs/msg/PoseStamped")
        s["odometry"] = self._choose("odometry", cfg.odometry_topic, odo, ("ground_truth", "odom"),
                                     ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped"))
        s["obstacles"] = self._choose("obstacles", None, self._topics_of("visualization_msgs/msg/MarkerArray"), ("obstacle",))
        s["event_labels"] = self._choose("event labels", None, self._topics_of("evproc_msgs/msg/EventLabels"))
        segs = [t for t in self._topics_of("std_msgs/msg/String") if "segment" in t.lower()]
        s["segments"] = self._choose("segments", None, segs)
        for name in self._topics_of("tf2_msgs/msg/TFMessage"):
            if name.rstrip("/").endswith("tf_static"):
                fast = self._std_fast.get(std_codecs.TF_TYPE)
                for _topic, _t, raw in self._raw_messages([name]):
                    try:
                        if fast:
                            transforms = std_codecs.decode_tf(raw, self.cdr)
                        else:
                            transforms = messages.transforms_from_msg(self.deserialize(name, raw))
                    except InputError as exc:
                        raise DecodeError(f"unusable transform on {name}: {exc.message}", self.path) from None
                    except (AttributeError, TypeError, ValueError) as exc:  # the log's own definition
                        raise DecodeError(f"unusable transform on {name}: {exc}", self.path) from None
                    for tf in transforms:
                        self.tf.add(tf)

    def _peek_events(self, topic: str) -> None:
        """Frame id and sensor size from the first decodable events message (nothing decoded)."""
        packets = self.topics[topic].msgtype in PACKET_TYPES
        for _topic, _t, raw in self._raw_messages([topic]):
            try:
                if packets:
                    pk = self._packet(topic, raw)
                    frame_id, width, height = pk.frame_id, pk.width, pk.height
                elif self._event_fast.get(self.topics[topic].msgtype):
                    head = event_codecs.event_array_header(raw, self.cdr)[1]
                    frame_id, width, height = head.frame_id, head.width, head.height
                else:
                    msg = self.deserialize(topic, raw)
                    frame_id, width, height = str(msg.header.frame_id), int(msg.width), int(msg.height)
            except (DecodeError, AttributeError, TypeError, ValueError):  # skipped (counted when read)
                continue
            self.events_frame = frame_id.lstrip("/")
            if width and height:
                self.events_size = (width, height)
            return

    def _is_depth(self, topic: str) -> bool:
        return self._first(topic, lambda m: str(m.encoding).upper(),
                           lambda raw: std_codecs.image_fields(raw, self.cdr)[2].upper()) in DEPTH_ENCODINGS

    def _find_cameras(self, depth_frame: str | None) -> None:
        infos = {}
        for name in self._topics_of("sensor_msgs/msg/CameraInfo"):
            msg = self._first(name, None, lambda raw: std_codecs.camera_info_fields(raw, self.cdr))
            if msg is None:
                continue
            try:  # the fields by the struct codec (a standard definition), else the message
                infos[name] = messages.camera_model(*msg) if isinstance(msg, tuple) else messages.camera_from_msg(msg)
            except DecodeError as exc:
                logger.warning("%s: ignoring CameraInfo on %s: %s", self.path, name, exc.message)
            except (AttributeError, TypeError, ValueError) as exc:  # the log's own definition lacks a field
                logger.warning("%s: ignoring CameraInfo on %s: %s", self.path, name, exc)
        cfg = self.io_config
        if cfg.camera_info_topic is not None:
            if cfg.camera_info_topic not in infos:
                raise StreamMissingError(f"camera info topic {cfg.camera_info_topic} is not a usable CameraInfo", self.path)
            event_topic = cfg.camera_info_topic
        else:  # never the depth camera's (same size in many rigs): not its frame, not a "depth" topic
            others = {k: v for k, v in infos.items()
                      if not (depth_frame and v.frame_id.lstrip("/") == depth_frame != self.events_frame)}
            event_topic = self._match_camera(others, self.events_frame, self.events_size, ("dvs", "event"), exclude=("depth",))
        depth_topic = self._match_camera(
            {k: v for k, v in infos.items() if k != event_topic}, depth_frame, None, ("depth",)
        )
        self.streams["camera_info"] = event_topic
        self.streams["depth_camera_info"] = depth_topic
        self.camera = infos.get(event_topic) if event_topic else None
        if cfg.camera_file is not None:
            from evproc.io.camera_file import load_camera_yaml

            self.camera = load_camera_yaml(cfg.camera_file, frame_id=self.events_frame or "")
            self.streams["camera_info"] = None
        self.depth_camera = infos.get(depth_topic) if depth_topic else None

    @staticmethod
    def _match_camera(
        infos: dict[str, CameraModel], frame: str | None, size: tuple[int, int] | None,
        words: tuple[str, ...], exclude: tuple[str, ...] = (),
    ) -> str | None:  # fmt: skip
        """The CameraInfo whose frame_id is `frame`, else whose size is `size`, else by topic name
        (the last two never on a topic named with a word of `exclude`)."""
        if frame:
            for name, cam in infos.items():
                if cam.frame_id.lstrip("/") == frame:
                    return name
        if size:
            for name, cam in infos.items():
                if (cam.width, cam.height) == size and not any(x in name.lower() for x in exclude):
                    return name
        for word in words:
            for name in infos:
                if word in name.lower() and not any(x in name.lower() for x in exclude):
                    return name
        return None

    # -- decoding --------------------------------------------------------------------------------
    def deserialize(self, topic: str, raw: bytes | memoryview) -> Any:
        """Generic decode of one message of `topic` with the log's type store (`DecodeError` if bad)."""
        msgtype = self.topics[topic].msgtype
        if isinstance(raw, memoryview):  # rosbags' arrays would be views pinning the whole chunk
            raw = bytes(raw)
        try:
            if self.cdr:
                return self.typestore.deserialize_cdr(raw, msgtype)
            return self.typestore.deserialize_ros1(raw, msgtype)
        except Exception as exc:  # rosbags raises assorted classes on corrupt bytes
            raise DecodeError(f"cannot decode a {msgtype} message on {topic}: {exc}", self.path) from None

    def _packet(self, topic: str, raw: bytes | memoryview) -> EventPacketMsg:
        """The fields of an `EventPacket` message: fast parser for the known layout, else rosbags
        with the log's own definition (a fork may reuse the names with another layout)."""
        msgtype = self.topics[topic].msgtype
        if self._event_fast.get(msgtype):
            try:
                return parse_event_packet(raw, self.cdr)
            except DecodeError as exc:
                raise DecodeError(f"{topic}: {exc.message}", self.path) from None
        msg = self.deserialize(topic, raw)
        try:
            return EventPacketMsg(
                messages.stamp_ns(msg.header), msg.header.frame_id, int(msg.height), int(msg.width), int(msg.seq),
                int(msg.time_base), str(msg.encoding), bool(msg.is_bigendian),
                memoryview(np.ascontiguousarray(msg.events, dtype=np.uint8)),
            )  # fmt: skip
        except AttributeError as exc:
            raise DecodeError(f"{topic}: {msgtype} lacks a field evproc needs: {exc}", self.path) from None

    def decode_events(self, topic: str, raw: bytes | memoryview, decoders: dict[str, PacketDecoder] | None = None) -> EventChunk:
        """One events message → `EventChunk` (events in message order).

        Driver packets (`EventPacket`) are decoded with the stateful decoder of `decoders[topic]`,
        created at the topic's first message: pass the same dict for one pass over the log.
        """
        msgtype = self.topics[topic].msgtype
        if msgtype in PACKET_TYPES:
            pk = self._packet(topic, raw)
            decoders = {} if decoders is None else decoders
            dec = decoders.get(topic)
            if dec is None:
                dec = decoders[topic] = PacketDecoder(pk.encoding, pk.width, pk.height)
            elif pk.encoding != dec.encoding:
                raise DecodeError(f"{topic}: encoding changed from {dec.encoding} to {pk.encoding}", self.path)
            try:
                events, triggers = dec.decode(pk.events, pk.time_base, pk.stamp_ns, pk.is_bigendian)
            except DecodeError as exc:
                raise DecodeError(f"{topic}: {exc.message}", self.path) from None
            return EventChunk(pk.stamp_ns, pk.frame_id, pk.width, pk.height, events, triggers)
        if self._event_fast.get(msgtype):
            try:
                head, events = event_codecs.decode_event_array(raw, self.cdr)
            except DecodeError as exc:
                raise DecodeError(f"{topic}: {exc.message}", self.path) from None
            return EventChunk(head.stamp_ns, head.frame_id, head.width, head.height, events)
        msg = self.deserialize(topic, raw)
        try:  # the log's own definition may lack a field or give it another type
            evs = msg.events
            t_ns = np.array([int(e.ts.sec) * 1_000_000_000 + int(e.ts.nanosec) for e in evs], dtype=np.int64)
            events = Events(
                t_ns,
                np.array([e.x for e in evs], dtype=np.uint16),
                np.array([e.y for e in evs], dtype=np.uint16),
                np.array([1 if e.polarity else -1 for e in evs], dtype=np.int8),
            )
            return EventChunk(messages.stamp_ns(msg.header), msg.header.frame_id, int(msg.width), int(msg.height),
                              events)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            raise DecodeError(f"{topic}: the log's {msgtype} is not an event array evproc can read: {exc}",
                              self.path) from None

    def count_events(self) -> int:
        """Exact number of change events in the decodable events messages."""
        return self.count_events_and_triggers()[0]

    def count_events_and_triggers(self) -> tuple[int, int]:
        """(change events, external triggers) of the events stream; dvs messages are counted from
        their headers, driver packets decoded in batches (their decoders carry state)."""
        topic = self.streams["events"]
        if topic is None:
            return 0, 0
        msgtype = self.topics[topic].msgtype
        events = triggers = 0
        if msgtype in PACKET_TYPES:
            decoder: PacketDecoder | None = None
            batch: list[tuple[memoryview, int, int, bool]] = []

            def flush() -> None:
                nonlocal events, triggers
                if decoder is not None and batch:
                    try:
                        for ev, tr in decoder.decode_batch(batch):
                            events += len(ev)
                            triggers += len(tr)
                    except DecodeError:  # counted by iter_streams when the events are read
                        pass
                batch.clear()

            for _topic, _t, raw in self._raw_messages([topic]):
                try:
                    pk = self._packet(topic, raw)
                    if decoder is None:
                        decoder = PacketDecoder(pk.encoding, pk.width, pk.height)
                except DecodeError:
                    continue
                if pk.encoding != decoder.encoding:
                    continue
                batch.append((pk.events, pk.time_base, pk.stamp_ns, pk.is_bigendian))
                if len(batch) >= 64:
                    flush()
            flush()
            return events, triggers
        fast = self._event_fast.get(msgtype)
        for _topic, _t, raw in self._raw_messages([topic]):
            try:
                if fast:
                    events += event_codecs.event_array_header(raw, self.cdr)[1].count
                else:
                    events += len(self.decode_events(topic, raw).events)
            except DecodeError:
                continue  # counted by iter_streams when the events are read
        return events, triggers

    def _convert(self, kind: str, topic: str, t_ns: int, raw: bytes | memoryview) -> Any:
        if kind == "events":
            return self._clean_events(self.decode_events(topic, raw, self._decoders))
        if kind == "event_labels":  # per message event: aligned with the kept events by the sync
            stamp, _frame, labels = event_codecs.decode_labels(raw, self.cdr)
            return EventLabels(stamp, labels)
        msgtype = self.topics[topic].msgtype
        fast = std_codecs.DECODERS.get(msgtype) if self._std_fast.get(msgtype) else None
        if fast is not None:  # imu, odometry, depth, obstacles
            try:
                return fast(raw, self.cdr, t_ns)
            except DecodeError as exc:
                raise DecodeError(f"cannot decode a {msgtype} message on {topic}: {exc.message}", self.path) from None
        msg = self.deserialize(topic, raw)
        try:  # the log's own definition may lack a field or give it another type
            return self._from_msg(kind, msg, t_ns)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            raise DecodeError(f"{topic}: the log's {msgtype} lacks a field evproc needs or holds a bad value: {exc}",
                              self.path) from None

    @staticmethod
    def _from_msg(kind: str, msg: Any, t_ns: int) -> Any:
        """A generically decoded message of stream `kind` → its evproc item."""
        if kind == "imu":
            return messages.imu_from_msg(msg)
        if kind == "depth":
            return messages.depth_from_msg(msg)
        if kind == "odometry":
            return messages.odometry_from_msg(msg)
        if kind == "obstacles":
            return messages.obstacles_from_msg(msg, t_ns)
        if kind == "segments":
            return messages.segment_from_msg(msg, t_ns)
        if kind in ("camera_info", "depth_camera_info"):
            return messages.camera_from_msg(msg)
        raise InputError(f"unknown stream kind {kind!r}")

    def _clean_events(self, chunk: EventChunk, checked: bool = False) -> EventChunk:
        """Drop events outside the sensor and sort out-of-order ones (stable), counting both
        (`checked`: the caller found all inside and in order).

        The selection is kept in the chunk (`kept`), so that the sync can apply it to the message's
        `EventLabels` whichever of the two comes first. Polarity is inverted here when configured.
        """
        ev, st = chunk.events, self.stats
        st.event_messages += 1
        if len(ev) == 0:
            st.empty_event_messages += 1
            return chunk
        index: np.ndarray | None = None
        width, height = self.sensor_size(chunk)
        if not checked and width and height and (int(ev.x.max()) >= width or int(ev.y.max()) >= height):
            index = np.flatnonzero((ev.x < width) & (ev.y < height))
            st.events_outside_sensor += len(ev) - index.shape[0]
            ev = ev.select(index)
        if not checked and len(ev) > 1 and bool((ev.t_ns[1:] < ev.t_ns[:-1]).any()):
            order = np.argsort(ev.t_ns, kind="stable")
            index = order if index is None else index[order]
            ev = ev.select(order)
            st.events_unsorted_messages += 1
        if self.io_config.polarity_inverted:
            ev = Events(ev.t_ns, ev.x, ev.y, (-ev.p).astype(np.int8))
        st.events += len(ev)
        if chunk.triggers is not None:
            st.triggers += len(chunk.triggers)
        return EventChunk(chunk.stamp_ns, chunk.frame_id, chunk.width, chunk.height, ev, chunk.triggers,
                          index, len(chunk.events))

    def sensor_size(self, chunk: EventChunk | None = None) -> tuple[int, int]:
        """(width, height) of the event sensor: CameraInfo, else the events messages, else (0, 0)."""
        if self.camera is not None:
            return self.camera.width, self.camera.height
        if chunk is not None and chunk.width and chunk.height:
            return chunk.width, chunk.height
        return self.events_size or (0, 0)

    def iter_streams(self, kinds: Iterable[str], batches: bool = False) -> Iterator[tuple[str, Any]]:
        """Yield `(kind, item)` for the requested streams present in the log, in log-time order.

        Items: events → `EventChunk` (time-sorted), imu → `ImuSample`, depth → `DepthFrame`,
        odometry → `Odometry`, obstacles → `ObstacleSet`, event_labels → `EventLabels`,
        segments → `Segment`, camera_info / depth_camera_info → `CameraModel`.
        With `batches`, a group of IMU, odometry, events or labels messages decoded at once
        (`_iter_batched`) may come as one `("imu_batch", ImuBatch)`, `("odometry_batch",
        OdometryBatch)`, `("events_batch", EventsBatch)` or `("event_labels_batch", LabelsBatch)`
        at its first message's place: its later messages come before items of other streams
        logged before them (the synchroniser takes that).
        """
        by_topic: dict[str, list[str]] = {}
        for kind in kinds:
            if kind not in STREAM_KINDS:
                raise InputError(f"unknown stream kind {kind!r}")
            topic = self.streams.get(kind)
            if topic is not None:
                by_topic.setdefault(topic, []).append(kind)
        if not by_topic:
            return
        self._decoders = {}  # driver-packet decoder state: one pass, from the log's start
        self.stats = ReadStats()  # the counters of this pass (a log may be read more than once)
        events_topic = self.streams.get("events")
        if by_topic.get(events_topic or "") == ["events"] and self.topics[events_topic].msgtype in PACKET_TYPES:
            yield from self._iter_with_packets(by_topic, events_topic)
            return
        batched = self._group_decoders(by_topic, batches)
        if batched:
            yield from self._iter_batched(by_topic, batched)
            return
        for topic, t_ns, raw in self._raw_messages(list(by_topic)):
            yield from self._items(by_topic[topic], topic, t_ns, raw)

    GroupDecoder = Callable[[list[Any]], list[Any]]
    """Raw messages of one topic → per message its `(kind, item)`, or None to decode it alone."""

    def _group_decoders(self, by_topic: dict[str, list[str]], batches: bool = False) -> dict[str, GroupDecoder]:
        """The topics of `by_topic` read with a group decoder (`_iter_batched`): events arrays and
        their labels, IMU, odometry and ground-truth markers where their definitions are the
        standard ones (IMU and odometry as one batch item a group with `batches`)."""
        out: dict[str, Log.GroupDecoder] = {}
        for topic, kinds in by_topic.items():
            msgtype = self.topics[topic].msgtype
            if kinds == ["events"] and self._event_fast.get(msgtype):
                out[topic] = self._event_batch_group if batches else self._event_group
            elif kinds == ["event_labels"]:
                out[topic] = self._labels_batch_group if batches else self._labels_group
            elif kinds in (["imu"], ["odometry"], ["obstacles"]) and msgtype in std_codecs.BATCH_DECODERS and self._std_fast.get(msgtype):
                if batches and msgtype in std_codecs.ARRAY_DECODERS:
                    out[topic] = functools.partial(self._std_group, f"{kinds[0]}_batch", std_codecs.ARRAY_DECODERS[msgtype])
                else:
                    out[topic] = functools.partial(self._std_group, kinds[0], std_codecs.BATCH_DECODERS[msgtype])
        return out

    def _iter_batched(self, by_topic: dict[str, list[str]], batched: dict[str, GroupDecoder], group: int = 256,
                      group_bytes: int = 1 << 20) -> Iterator[tuple[str, Any]]:  # fmt: skip
        """`iter_streams` with the messages of the `batched` topics (IMU, odometry: 2 000 a second;
        ground-truth markers; events arrays and their labels) decoded `group` messages at a time by one call each
        (`std_codecs.BATCH_DECODERS`, `event_codecs.decode_event_arrays`, `decode_labels_many`: a
        third to a half of the time of one by one), everything yielded in log order. Messages a
        group decoder does not take (sizes or frame ids that vary, a bad one among them) are
        decoded one by one. A group ends at `group` messages or `group_bytes` of them (memory
        stays bounded); the first groups are smaller (doubling from 16 messages, 64 kB), so that
        the first items come soon."""
        buffer: list[tuple[str, int, Any]] = []

        def flush() -> Iterator[tuple[str, Any]]:
            decoded: dict[int, Any] = {}
            for topic, decode in batched.items():
                at = [i for i, m in enumerate(buffer) if m[0] == topic]
                if at:
                    items = decode([buffer[i][2] for i in at])
                    decoded.update((i, item) for i, item in zip(at, items, strict=True) if item is not None)
            for i, (topic, t_ns, raw) in enumerate(buffer):
                item = decoded.get(i)
                if item is None:
                    yield from self._items(by_topic[topic], topic, t_ns, raw)
                elif item is not _IN_BATCH:
                    yield item
            buffer.clear()

        size = 0
        limit, limit_bytes = min(16, group), min(1 << 16, group_bytes)  # small first: the first items come soon
        for message in self._raw_messages(list(by_topic)):
            buffer.append(message)
            size += len(message[2])
            if len(buffer) >= limit or size >= limit_bytes:
                yield from flush()
                size = 0
                limit, limit_bytes = min(2 * limit, group), min(2 * limit_bytes, group_bytes)
        yield from flush()

    def _std_group(self, kind: str, decode: Callable[[list[Any], bool], Any], raws: list[Any]) -> list[Any]:
        """A `std_codecs.BATCH_DECODERS` decoder as a group decoder (all or none of the group): its
        items each as `(kind, item)`; an `ARRAY_DECODERS` one's batch as `(kind, batch)` at the first
        message, the others taken by it (`_IN_BATCH`)."""
        try:
            got = decode(raws, self.cdr)
        except InputError:  # the first message is bad: one by one says which
            got = None
        if got is None:
            return [None] * len(raws)
        if isinstance(got, list):
            return [(kind, item) for item in got]
        return [(kind, got), *[_IN_BATCH] * (len(raws) - 1)]

    def _labels_group(self, raws: list[Any]) -> list[Any]:
        return _labels_items(event_codecs.decode_labels_many(raws, self.cdr))

    def _labels_batch_group(self, raws: list[Any]) -> list[Any]:
        """`_labels_group` as one `("event_labels_batch", LabelsBatch)` at the first message, the
        others taken by it (`_IN_BATCH`), when every message decodes and the stamps increase (a
        `Synchronizer` finds labels by stamp: two of one batch with the same stamp would be one);
        else as `_labels_group`."""
        got = event_codecs.decode_labels_many(raws, self.cdr)
        if (len(got) < 2 or any(d is None for d in got)
                or any(a[0] >= b[0] for a, b in zip(got, got[1:]))):  # type: ignore[index]
            return _labels_items(got)
        offsets = (0, *itertools.accumulate(d[2].shape[0] for d in got))
        batch = LabelsBatch(tuple(d[0] for d in got), offsets, np.concatenate([d[2] for d in got]))
        return [("event_labels_batch", batch), *[_IN_BATCH] * (len(raws) - 1)]

    def _event_batch_group(self, raws: list[Any]) -> list[Any]:
        """`_event_group` as one `("events_batch", EventsBatch)` at the first message, the others
        taken by it (`_IN_BATCH`), when every message decodes with the same frame id and size, the
        stamps increase and `_clean_events` would change none of them: every event inside the
        known sensor, in time order across the messages too (a `Synchronizer` then cuts the joint
        events as it would cut them message by message); else as `_event_group`."""
        decoded, joint = event_codecs.decode_event_arrays(raws, self.cdr)
        if len(decoded) < 2 or self.camera is None or not len(joint) or any(d is None for d in decoded):
            return self._event_items(decoded, joint)
        t, h0 = joint.t_ns, decoded[0][0]  # type: ignore[index]
        if (int(joint.x.max()) >= self.camera.width or int(joint.y.max()) >= self.camera.height
                or bool((t[1:] < t[:-1]).any())
                or any(h.frame_id != h0.frame_id or h.width != h0.width or h.height != h0.height
                       for h, _ in decoded)):  # type: ignore[misc]
            return self._event_items(decoded, joint)
        stamps = tuple(h.stamp_ns for h, _ in decoded)  # type: ignore[misc]
        if any(a >= b for a, b in zip(stamps, stamps[1:])):  # (labels are found by stamp)
            return self._event_items(decoded, joint)
        counts = [len(ev) for _, ev in decoded]  # type: ignore[misc]
        st = self.stats  # as `_clean_events` counts each message
        st.event_messages += len(counts)
        st.empty_event_messages += counts.count(0)
        st.events += len(joint)
        if self.io_config.polarity_inverted:
            joint = Events(joint.t_ns, joint.x, joint.y, (-joint.p).astype(np.int8))
        batch = EventsBatch(stamps, (0, *itertools.accumulate(counts)), h0.frame_id, h0.width,
                            h0.height, joint)
        return [("events_batch", batch), *[_IN_BATCH] * (len(raws) - 1)]

    def _event_group(self, raws: list[Any]) -> list[Any]:
        """The events messages `raws` that decode together, as `("events", chunk)`; the others None
        (decoded one by one)."""
        return self._event_items(*event_codecs.decode_event_arrays(raws, self.cdr))

    def _event_items(self, decoded: list[Any], joint: Events) -> list[Any]:
        """`_event_group` of `decode_event_arrays`' answer. The sensor and order checks of
        `_clean_events` are made once on all of them when that gives each message's answer (a
        known sensor size; boundaries between messages not compared)."""
        checked = False
        if self.camera is not None and len(joint):
            t = joint.t_ns
            backwards = t[1:] < t[:-1]
            ends = np.cumsum([len(d[1]) for d in decoded if d is not None])[:-1] - 1  # last event of a message
            backwards[ends[(ends >= 0) & (ends < backwards.shape[0])]] = False  # (empty messages at either end)
            checked = (int(joint.x.max()) < self.camera.width and int(joint.y.max()) < self.camera.height
                       and not backwards.any())
        out: list[Any] = []
        for d in decoded:
            if d is None:
                out.append(None)
                continue
            head, events = d
            chunk = EventChunk(head.stamp_ns, head.frame_id, head.width, head.height, events)
            out.append(("events", self._clean_events(chunk, checked)))
        return out

    def _items(self, kinds: list[str], topic: str, t_ns: int, raw: bytes | memoryview) -> list[tuple[str, Any]]:
        """`(kind, item)` of one raw message for each kind read from its topic (a list: a generator
        per message costs more, 33 000 messages per 10 s)."""
        items = []
        for kind in kinds:
            try:
                items.append((kind, self._convert(kind, topic, t_ns, raw)))
            except InputError as exc:  # a message that cannot be used (DecodeError, bad quaternion, ...)
                self._skip(topic, exc)
        return items

    def _skip(self, topic: str, exc: InputError, n: int = 1) -> None:
        bad = self.stats.undecodable_messages
        if topic not in bad:
            logger.warning("%s: skipping undecodable messages on %s: %s", self.path, topic, exc.message)
        bad[topic] = bad.get(topic, 0) + n

    def _iter_with_packets(self, by_topic: dict[str, list[str]], packet_topic: str, batch_size: int = 64,
                           max_buffered: int = 512) -> Iterator[tuple[str, Any]]:  # fmt: skip
        """`iter_streams` over a log whose events are driver packets: messages are read ahead in
        groups holding `batch_size` packets (at most `max_buffered` messages), the packets decoded by
        one `decode_batch` call (the same events as message by message, at one call's fixed cost:
        EVT 3.0 packets are often tiny), and everything yielded in log order."""
        buffer: list[tuple[str, int, Any, EventPacketMsg | None]] = []
        packets: list[EventPacketMsg] = []
        decoder: PacketDecoder | None = None

        def flush() -> Iterator[tuple[str, Any]]:
            decoded: dict[int, tuple[Events, Any]] = {}
            if packets and decoder is not None:
                try:
                    out = decoder.decode_batch([(pk.events, pk.time_base, pk.stamp_ns, pk.is_bigendian) for pk in packets])
                    decoded = {id(pk): r for pk, r in zip(packets, out, strict=True)}
                except DecodeError as exc:
                    self._skip(packet_topic, DecodeError(f"{packet_topic}: {exc.message}", self.path), len(packets))
            for topic, t_ns, raw, pk in buffer:
                if pk is not None:
                    if id(pk) in decoded:
                        events, triggers = decoded[id(pk)]
                        yield "events", self._clean_events(EventChunk(pk.stamp_ns, pk.frame_id, pk.width, pk.height, events, triggers))
                    continue
                yield from self._items(by_topic[topic], topic, t_ns, raw)
            buffer.clear()
            packets.clear()

        for topic, t_ns, raw in self._raw_messages(list(by_topic)):
            pk = None
            if topic == packet_topic:
                try:
                    pk = self._packet(topic, raw)
                    if decoder is None:
                        decoder = PacketDecoder(pk.encoding, pk.width, pk.height)
                    elif pk.encoding != decoder.encoding:
                        raise DecodeError(f"{topic}: encoding changed from {decoder.encoding} to {pk.encoding}", self.path)
                except InputError as exc:
                    self._skip(topic, exc)
                    continue
                packets.append(pk)
            buffer.append((topic, t_ns, raw, pk))
            if len(packets) >= batch_size or len(buffer) >= max_buffered:
                yield from flush()
        yield from flush()
        if decoder is not None:
            self.stats.packet_events_out_of_bounds += decoder.dropped_out_of_bounds
            self.stats.packet_clock_jumps += decoder.clock_jumps

    def _raw_messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        """The backend's messages; damage found while reading ends the stream with a warning."""
        it = self._backend.messages(topics)
        last_ns = self.start_ns
        while True:
            try:
                message = next(it)
            except StopIteration:
                return
            except InputError:
                raise
            except DamageAtEnd as exc:  # read past: every readable message was given
                for part in exc.parts:  # each once per log (a pass over other topics finds the same)
                    self._add_damage(f"damaged data: {part}")
                for topic, n in exc.lost.items():
                    self.lost_messages[topic] = max(self.lost_messages.get(topic, 0), n)
                return
            except Exception as exc:  # container libraries raise many classes on damaged data
                # where: the log time of the last message read (a count would depend on the topics read)
                where = f"{(last_ns - self.start_ns) * 1e-9:.3f} s into the log"
                self._add_damage(f"damaged data after {where} ({type(exc).__name__}: {exc}); the rest is not read")
                return
            last_ns = message[1]
            yield message

    def _add_damage(self, text: str) -> None:
        """Say damage found while reading (a warning) and keep it in `damage`, once: a log read
        again (several passes, other topics) finds the same."""
        if text not in (self.damage or ""):
            logger.warning("%s: %s", self.path, text)
            self.damage = "; ".join(filter(None, [self.damage, text]))

    def require(self, *kinds: str) -> None:
        """Raise `StreamMissingError` naming the first missing stream (with the fix)."""
        for kind in kinds:
            if kind == "camera_info":
                if self.camera is None:
                    lost = sorted(t for t in self.lost_messages if "camera_info" in t)
                    why = f", its message on {lost[0]} was in a damaged part of the log" if lost else ""
                    raise StreamMissingError(
                        f"no CameraInfo for the event camera{why} (give one with --camera FILE or "
                        "--camera-info-topic)",
                        self.path,
                    )
                continue
            if self.streams.get(kind) is None:
                option = {"events": "--events-topic", "imu": "--imu-topic", "depth": "--depth-topic",
                          "odometry": "--odometry-topic"}.get(kind)  # fmt: skip
                hint = f" (name it with {option})" if option else ""
                raise StreamMissingError(f"no {kind} stream in the log{hint}", self.path)

    # -- lifecycle -------------------------------------------------------------------------------
    def reopen_in_child(self) -> None:
        """In a forked child: read through a container handle of its own (file position, database
        connection), keeping everything parsed at opening. The parent's handle is kept, never used
        or closed here (a SQLite connection must not be touched across a fork)."""
        self._parents_backend = self._backend
        self._backend = self._backend.reopened() or open_backend(self.path)

    def close(self) -> None:
        self._backend.close()

    def __enter__(self) -> Log:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_log(path: str | Path, io_config: IoConfig | None = None) -> Log:
    """Open a log (ROS 1 bag, ROS 2 bag folder, or MCAP file). Raises `InputError` with the path."""
    path = Path(path)
    backend = open_backend(path)
    try:
        return Log(path, backend, io_config or IoConfig())
    except InputError:
        backend.close()
        raise
    except Exception as exc:
        backend.close()
        raise LogFormatError(f"cannot read the log: {type(exc).__name__}: {exc}", path) from None
    except BaseException:  # Ctrl-C, SIGTERM: nothing left open
        backend.close()
        raise
