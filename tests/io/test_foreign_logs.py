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
