"""`LogWriter`: write logs as MCAP (ROS 2 CDR, the default), ROS 1 bag or ROS 2 bag (MCAP storage).

Definitions of every type are embedded (MCAP schemas `ros2msg`, ROS 1 connection headers, ROS 2
bag metadata), so any reader decodes `dvs_msgs` and `evproc_msgs` without our bundled files.
Events and labels are serialised with numpy (`event_codecs`); other messages through rosbags.
The output is written atomically (`atomic_output`).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np

from evproc.errors import OutputError, UsageError
from evproc.io import event_codecs, messages
from evproc.io.atomic import atomic_output
from evproc.io.typestore import shared_ros1_typestore, shared_ros2_typestore
from evproc.types import (
    CameraModel,
    DepthFrame,
    Events,
    ImuSample,
    ObstacleSet,
    Odometry,
    Segment,
    Transform,
)

Format = Literal["mcap", "rosbag1", "rosbag2"]
FORMATS: tuple[str, ...] = ("mcap", "rosbag1", "rosbag2")

EVENTS_TYPE = "dvs_msgs/msg/EventArray"
LABELS_TYPE = "evproc_msgs/msg/EventLabels"


class _McapBackend:
    def __init__(self, path: Path, store: Any) -> None:
        from mcap.writer import CompressionType, Writer

        self._file = path.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        self._writer.start(profile="ros2", library="evproc")
        self._store = store

    def add(self, topic: str, msgtype: str) -> int:
        msgdef, _ = self._store.generate_msgdef(msgtype, ros_version=2)
        schema_id = self._writer.register_schema(name=msgtype, encoding="ros2msg", data=msgdef.encode())
        return self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema_id)

    def write(self, handle: int, t_ns: int, data: bytes) -> None:
        self._writer.add_message(channel_id=handle, log_time=t_ns, data=data, publish_time=t_ns)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def abort(self) -> None:
        self._file.close()


class _RosbagsBackend:
    def __init__(self, path: Path, store: Any, ros1: bool) -> None:
        if ros1:
            from rosbags.rosbag1 import Writer

            self._writer = Writer(path)
            self._writer.set_compression(Writer.CompressionFormat.LZ4)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self._writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._store = store

    def add(self, topic: str, msgtype: str) -> Any:
        return self._writer.add_connection(topic, msgtype, typestore=self._store)

    def write(self, handle: Any, t_ns: int, data: bytes) -> None:
        self._writer.write(handle, t_ns, data)

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._writer.close()


class LogWriter:
    """Write a log; use as a context manager. Nothing is left at `path` if the block raises.

    `fmt`: "mcap" (a file), "rosbag1" (a `.bag` file) or "rosbag2" (a folder, MCAP storage).
    """

    def __init__(self, path: str | Path, fmt: Format = "mcap", overwrite: bool = False) -> None:
        if fmt not in FORMATS:
            raise UsageError(f"unknown log format {fmt!r} (choose from {', '.join(FORMATS)})")
        self.path = Path(path)
        self.format = fmt
        self.overwrite = overwrite
        self.cdr = fmt != "rosbag1"
        self.store = shared_ros2_typestore() if self.cdr else shared_ros1_typestore()
        self._handles: dict[str, tuple[str, Any]] = {}
        self._seq: dict[str, int] = {}
        self._backend: _McapBackend | _RosbagsBackend | None = None
        self._atomic: Any = None

    # -- lifecycle --
    def __enter__(self) -> LogWriter:
        self._atomic = atomic_output(self.path, self.overwrite)
        tmp = self._atomic.__enter__()
        try:
            if self.format == "mcap":
                self._backend = _McapBackend(tmp, self.store)
            else:
                self._backend = _RosbagsBackend(tmp, self.store, ros1=self.format == "rosbag1")
        except OSError as exc:
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise OutputError(f"cannot write: {exc.strerror}", self.path) from None
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        backend, self._backend = self._backend, None
        if backend is None:
            return
        if exc_type is None:
            try:
                backend.close()
            except OSError as err:
                self._atomic.__exit__(type(err), err, err.__traceback__)
                raise OutputError(f"cannot write: {err.strerror}", self.path) from None
        else:
            backend.abort()
        self._atomic.__exit__(exc_type, exc, tb)

    # -- raw --
    def write_raw(self, topic: str, msgtype: str, t_ns: int, data: bytes) -> None:
        """Write already-serialised bytes (CDR for mcap/rosbag2, ROS 1 for rosbag1)."""
        if self._backend is None:
            raise UsageError("LogWriter used outside its `with` block")
        entry = self._handles.get(topic)
        if entry is None:
            entry = (msgtype, self._backend.add(topic, msgtype))
            self._handles[topic] = entry
        elif entry[0] != msgtype:
            raise UsageError(f"topic {topic} already carries {entry[0]}, not {msgtype}")
        self._backend.write(entry[1], int(t_ns), data)

    def write_message(self, topic: str, msgtype: str, msg: Any, t_ns: int) -> None:
        """Serialise a message object of `self.store` and write it."""
        if self.cdr:
            data = bytes(self.store.serialize_cdr(msg, msgtype))
        else:
            data = bytes(self.store.serialize_ros1(msg, msgtype))
        self.write_raw(topic, msgtype, t_ns, data)

    def _next_seq(self, topic: str) -> int:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return seq

    # -- typed --
    def write_events(self, topic: str, stamp_ns: int, frame_id: str, width: int, height: int, events: Events) -> None:
        data = event_codecs.encode_event_array(stamp_ns, frame_id, height, width, events, self.cdr, self._next_seq(topic))
        self.write_raw(topic, EVENTS_TYPE, stamp_ns, data)

    def write_labels(self, topic: str, stamp_ns: int, frame_id: str, labels: np.ndarray) -> None:
        data = event_codecs.encode_labels(stamp_ns, frame_id, labels, self.cdr, self._next_seq(topic))
        self.write_raw(topic, LABELS_TYPE, stamp_ns, data)

    def write_imu(self, topic: str, sample: ImuSample) -> None:
        self.write_message(topic, "sensor_msgs/msg/Imu", messages.imu_to_msg(self.store, sample), sample.t_ns)

    def write_depth(self, topic: str, frame: DepthFrame) -> None:
        self.write_message(topic, "sensor_msgs/msg/Image", messages.depth_to_msg(self.store, frame), frame.t_ns)

    def write_camera_info(self, topic: str, t_ns: int, camera: CameraModel) -> None:
        self.write_message(topic, "sensor_msgs/msg/CameraInfo", messages.camera_to_msg(self.store, t_ns, camera), t_ns)

    def write_tf_static(self, t_ns: int, transforms: list[Transform], topic: str = "/tf_static") -> None:
        self.write_message(topic, "tf2_msgs/msg/TFMessage", messages.tf_to_msg(self.store, t_ns, transforms), t_ns)

    def write_odometry(self, topic: str, odom: Odometry, frame_id: str = "world", child_frame_id: str = "base_link") -> None:
        msg = messages.odometry_to_msg(self.store, odom, frame_id, child_frame_id)
        self.write_message(topic, "nav_msgs/msg/Odometry", msg, odom.t_ns)

    def write_obstacles(self, topic: str, obstacles: ObstacleSet, frame_id: str = "world") -> None:
        msg = messages.obstacles_to_msg(self.store, obstacles, frame_id)
        self.write_message(topic, "visualization_msgs/msg/MarkerArray", msg, obstacles.t_ns)

    def write_segment(self, topic: str, segment: Segment) -> None:
        self.write_message(topic, "std_msgs/msg/String", messages.segment_to_msg(self.store, segment), segment.t_ns)
