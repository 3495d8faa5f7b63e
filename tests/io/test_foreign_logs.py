"""Logs evproc did not write (rosbags' writers, a 346x260 camera) and the shared real recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evproc.io.reader import open_log
from tests.synthetic_logs import CAMERA, HEIGHT, WIDTH, make_content, write_with_rosbags

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "event_camera_py"


@pytest.fixture(scope="module")
def content():
    return make_content(seed=5, messages_n=4, per_message=40)


@pytest.fixture(scope="module", params=["rosbag1", "rosbag2-sqlite3", "rosbag2-mcap", "bare-mcap"])
def foreign(request, tmp_path_factory, content):
    kind = request.param
    base = tmp_path_factory.mktemp(kind.replace("-", "_"))
    if kind == "rosbag1":
        return kind, write_with_rosbags(base / "f.bag", "rosbag1", content)
    bag = write_with_rosbags(base / "f_bag", "rosbag2-mcap" if kind != "rosbag2-sqlite3" else kind, content)
    if kind == "bare-mcap":
        return kind, next(bag.glob("*.mcap"))
    return kind, bag


def test_reads_foreign_logs(foreign, content):
    kind, path = foreign
    with open_log(path) as log:
        assert log.format == {"rosbag1": "rosbag1", "bare-mcap": "mcap"}.get(kind, "rosbag2")
        assert log.streams["events"] == "/dvs/events" and log.streams["imu"] == "/dvs/imu"
        assert log.streams["depth"] == "/camera/depth/image_rect_raw"
        assert (log.camera.width, log.camera.height) == (WIDTH, HEIGHT) == (CAMERA.width, CAMERA.height)
        assert log.count_events() == len(content.all_events)
        chunks = [item for _k, item in log.iter_streams(["events"])]
    got = np.concatenate([c.events.t_ns for c in chunks])
    np.testing.assert_array_equal(got, content.all_events.t_ns)
    np.testing.assert_array_equal(np.concatenate([c.events.p for c in chunks]), content.all_events.p)


@pytest.mark.skipif(not SHARED.exists(), reason="shared recordings not present")
def test_shared_recordings_open():
    with open_log(SHARED / "test_events_1.bag") as log:
        assert log.format == "rosbag1"
        assert log.topics["/event_camera/events"].count == 517
    with open_log(SHARED / "test_events_2") as log:  # empty storage_identifier, ros2idl with #include
        assert log.format == "rosbag2"
        assert log.topics["/event_camera/events"].msgtype == "event_camera_msgs/msg/EventPacket"
        msg = next(log.deserialize(t, raw) for t, _ts, raw in log._backend.messages(["/event_camera/events"]))
        assert (msg.encoding, msg.width, msg.height) == ("libcaer_cmp", 346, 260)


def test_a_log_s_own_definitions_win_over_the_store_s(tmp_path):
    """A ROS 2 Foxy log: its `Marker` has no texture fields (Humble's has). The obstacles decode with
    the log's embedded definition, and the struct decoder (Humble's layout) is not used on them."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    from evproc.io import messages, std_codecs
    from evproc.types import Obstacle, ObstacleSet

    foxy = get_typestore(Stores.ROS2_FOXY)
    text, _ = foxy.generate_msgdef(std_codecs.MARKER_ARRAY_TYPE)
    sets = [ObstacleSet(1_000 + k, (Obstacle(3, np.array([1.0, 2.0 + k, 3.0]), 0.25),)) for k in range(3)]
    path = tmp_path / "foxy.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema(std_codecs.MARKER_ARRAY_TYPE, "ros2msg", text.encode())
        cid = w.register_channel("/ground_truth/obstacles", "cdr", sid)
        for s in sets:
            raw = bytes(foxy.serialize_cdr(messages.obstacles_to_msg(foxy, s, "world"), std_codecs.MARKER_ARRAY_TYPE))
            w.add_message(cid, log_time=s.t_ns, data=raw, publish_time=s.t_ns)
        w.finish()
    with open_log(path) as log:
        assert not log._std_fast[std_codecs.MARKER_ARRAY_TYPE]
        got = [item for _k, item in log.iter_streams(["obstacles"])]
        assert log.stats.undecodable_messages == {}
    assert [g.t_ns for g in got] == [s.t_ns for s in sets]
    for g, s in zip(got, sets, strict=True):
        assert [o.id for o in g.obstacles] == [3] and g.obstacles[0].radius_m == 0.25
        np.testing.assert_array_equal(g.obstacles[0].centre_world_m, s.obstacles[0].centre_world_m)


def test_a_log_s_own_definition_lacking_the_fields_evproc_reads_is_skipped_not_a_crash(tmp_path):
    """An MCAP whose embedded `Imu` and `EventArray` definitions lack `header`, `polarity` (a
    damaged or foreign schema): opening says nothing is known of the IMU frame, reading skips and
    counts the messages, and nothing but `EvprocError`s can come out."""
    import struct

    from mcap.reader import make_reader
    from mcap.writer import Writer

    from evproc.config import IoConfig
    from tests.synthetic_logs import make_content, write_with_evproc

    good = write_with_evproc(tmp_path / "good.mcap", "mcap", make_content(seed=1, messages_n=4, per_message=20))
    path = tmp_path / "odd.mcap"
    with open(good, "rb") as f, open(path, "wb") as g:
        r = make_reader(f)
        s = r.get_summary()
        w = Writer(g)
        w.start(profile="ros2")
        sids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in s.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id]) for cid, c in s.channels.items()}
        odd_imu = w.register_channel("/odd/imu", "cdr", w.register_schema("sensor_msgs/msg/Imu", "ros2msg", b"float64 x\n"))
        odd_ev = w.register_channel("/odd/events", "cdr", w.register_schema(
            "dvs_msgs/msg/EventArray", "ros2msg",
            b"uint32 height\nuint32 width\nEvent[] events\n" + b"=" * 80 + b"\nMSG: dvs_msgs/Event\nuint16 x\nuint16 y\n"))
        for _sc, c, m in r.iter_messages(log_time_order=True):
            w.add_message(cids[c.id], m.log_time, m.data, m.publish_time)
        for k in range(3):
            w.add_message(odd_imu, 10**9 + k, b"\x00\x01\x00\x00" + struct.pack("<d", 1.0), 10**9 + k)
            w.add_message(odd_ev, 10**9 + k, b"\x00\x01\x00\x00" + struct.pack("<IIIHH", 180, 240, 1, 5, 6), 10**9 + k)
        w.finish()
    with open_log(path, IoConfig(imu_topic="/odd/imu", events_topic="/odd/events")) as log:
        assert log.streams["imu"] == "/odd/imu" and log.imu_frame is None
        assert list(log.iter_streams(["imu", "events"])) == []
        assert log.stats.undecodable_messages == {"/odd/imu": 3, "/odd/events": 3}
