"""Small synthetic logs for fast tests: written by evproc's LogWriter or directly by rosbags."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Rosbag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Rosbag2Writer

from evproc.io import event_codecs, messages
from evproc.io.typestore import ros1_typestore, ros2_typestore
from evproc.io.writer import LogWriter
from evproc.types import (
    CameraModel,
    DepthFrame,
    Events,
    ImuSample,
    Obstacle,
    ObstacleSet,
    Odometry,
    Segment,
    Transform,
)

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000  # a realistic epoch stamp
WIDTH, HEIGHT = 346, 260  # DAVIS346, deliberately not 240x180
CAMERA = CameraModel(
    WIDTH, HEIGHT,
    np.array([[255.5, 0.0, 171.2], [0.0, 256.1, 129.7], [0.0, 0.0, 1.0]]),
    np.array([-0.31, 0.12, 0.001, -0.002, 0.0]), "plumb_bob", "dvs_optical",
)  # fmt: skip
DEPTH_CAMERA = CameraModel(
    64, 48, np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]]), np.zeros(5), "plumb_bob", "depth_optical"
)
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # REP 103 optical in base_link
TRANSFORMS = [
    Transform("base_link", "dvs_optical", R_BASE_OPTICAL, np.array([0.1, 0.0, 0.0])),
    Transform("base_link", "depth_optical", R_BASE_OPTICAL, np.array([0.1, 0.0, -0.03])),
    Transform("base_link", "imu_link", np.eye(3), np.zeros(3)),
]


@dataclass
class Content:
    """Everything a synthetic log holds, to compare against what the reader returns."""

    events: list[tuple[int, Events]]
    imu: list[ImuSample]
    depth: list[DepthFrame]
    odometry: list[Odometry]
    obstacles: list[ObstacleSet]
    labels: list[tuple[int, np.ndarray]]
    segments: list[Segment]

    @property
    def all_events(self) -> Events:
        return Events.concat([e for _, e in self.events])


def make_content(seed: int = 0, messages_n: int = 6, per_message: int = 250) -> Content:
    rng = np.random.default_rng(seed)
    events, labels, imu, depth, odom, obs = [], [], [], [], [], []
    for k in range(messages_n):
        n = per_message + k  # odd and even counts
        if k == 2:
            n = 0  # an empty message
        t = np.sort(rng.integers(T0 + k * 5 * MS, T0 + (k + 1) * 5 * MS, n)).astype(np.int64)
        ev = Events(
            t,
            rng.integers(0, WIDTH, n).astype(np.uint16),
            rng.integers(0, HEIGHT, n).astype(np.uint16),
            np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8),
        )
        stamp = T0 + (k + 1) * 5 * MS
        events.append((stamp, ev))
        labels.append((stamp, rng.choice(np.array([0, 1, 65535], np.uint16), n)))
    for k in range(messages_n * 5):
        t = T0 + k * MS
        imu.append(ImuSample(t, "imu_link", rng.normal(size=3), np.array([0.0, 0.0, 9.81]) + rng.normal(size=3) * 0.01))
    for k in range(2):
        d = rng.uniform(0.5, 18.0, (DEPTH_CAMERA.height, DEPTH_CAMERA.width)).astype(np.float32)
        d[0, :5] = np.nan
        depth.append(DepthFrame(T0 + k * 16 * MS, "depth_optical", d))
    for k in range(messages_n * 2):
        t = T0 + k * 2 * MS
        yaw = 0.1 * k
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
        odom.append(Odometry(t, np.array([0.0, 0.01 * k, 1.0]), R, np.array([0.0, 3.0, 0.0]), np.array([0.0, 0.0, 0.5])))
        obs.append(ObstacleSet(t, (Obstacle(7, np.array([0.0, 20.0 - 0.02 * k, 1.0]), 0.15),)))
    segments = [Segment(T0, "hover_yaw"), Segment(T0 + 15 * MS, "forward")]
    return Content(events, imu, depth, odom, obs, labels, segments)


def write_with_evproc(path: Path, fmt: str, content: Content) -> Path:
    with LogWriter(path, fmt) as w:
        w.write_tf_static(T0, TRANSFORMS)
        w.write_camera_info("/dvs/camera_info", T0, CAMERA)
        w.write_camera_info("/camera/depth/camera_info", T0, DEPTH_CAMERA)
        items: list[tuple[int, int, object]] = []
        items += [(s.t_ns, 0, ("seg", s)) for s in content.segments]
        items += [(s.t_ns, 1, ("imu", s)) for s in content.imu]
        items += [(d.t_ns, 2, ("depth", d)) for d in content.depth]
        items += [(o.t_ns, 3, ("odom", o)) for o in content.odometry]
        items += [(o.t_ns, 4, ("obs", o)) for o in content.obstacles]
        items += [(s, 5, ("ev", (s, e, lab))) for (s, e), (_, lab) in zip(content.events, content.labels, strict=True)]
        for _t, _k, (kind, item) in sorted(items, key=lambda i: (i[0], i[1])):
            if kind == "seg":
                w.write_segment("/ground_truth/segment", item)
            elif kind == "imu":
                w.write_imu("/dvs/imu", item)
            elif kind == "depth":
                w.write_depth("/camera/depth/image_rect_raw", item)
            elif kind == "odom":
                w.write_odometry("/ground_truth/odometry", item)
            elif kind == "obs":
                w.write_obstacles("/ground_truth/obstacles", item)
            else:
                stamp, ev, lab = item
                w.write_events("/dvs/events", stamp, "dvs_optical", WIDTH, HEIGHT, ev)
                w.write_labels("/ground_truth/event_labels", stamp, "dvs_optical", lab)
    return path


def write_with_rosbags(path: Path, fmt: str, content: Content) -> Path:
    """A log that evproc did not write: rosbags' own writers and serialisers, rosbags' msgdefs.

    `fmt`: "rosbag1", "rosbag2-sqlite3" or "rosbag2-mcap" (its inner `.mcap` is a bare MCAP file).
    """
    ros1 = fmt == "rosbag1"
    store = ros1_typestore() if ros1 else ros2_typestore()
    if ros1:
        writer = Rosbag1Writer(path)
    else:
        plugin = StoragePlugin.MCAP if fmt.endswith("mcap") else StoragePlugin.SQLITE3
        writer = Rosbag2Writer(path, version=8 if plugin is StoragePlugin.SQLITE3 else 9, storage_plugin=plugin)
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    T = store.types["builtin_interfaces/msg/Time"]
    E = store.types["dvs_msgs/msg/Event"]
    with writer:
        conns = {}

        def put(topic: str, msgtype: str, msg: object, t_ns: int) -> None:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], t_ns, bytes(ser(msg, msgtype)))

        put("/tf_static", "tf2_msgs/msg/TFMessage", messages.tf_to_msg(store, T0, TRANSFORMS), T0)
        put("/dvs/camera_info", "sensor_msgs/msg/CameraInfo", messages.camera_to_msg(store, T0, CAMERA), T0)
        for s in content.imu:
            put("/dvs/imu", "sensor_msgs/msg/Imu", messages.imu_to_msg(store, s), s.t_ns)
        for d in content.depth:
            put("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", messages.depth_to_msg(store, d), d.t_ns)
        for stamp, ev in content.events:
            evs = [
                E(x=int(x), y=int(y), ts=T(sec=int(t) // 10**9, nanosec=int(t) % 10**9), polarity=bool(p > 0))
                for t, x, y, p in zip(ev.t_ns, ev.x, ev.y, ev.p, strict=True)
            ]
            msg = store.types["dvs_msgs/msg/EventArray"](
                header=messages.header(store, stamp, "dvs_optical"), height=HEIGHT, width=WIDTH, events=evs
            )
            put("/dvs/events", "dvs_msgs/msg/EventArray", msg, stamp)
    return path


def encode_reference(stamp: int, ev: Events, cdr: bool) -> bytes:
    return event_codecs.encode_event_array(stamp, "dvs_optical", HEIGHT, WIDTH, ev, cdr)
