"""Every writer format round-trips through evproc's reader and opens with independent readers."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from evproc.io.reader import open_log
from tests.synthetic_logs import CAMERA, DEPTH_CAMERA, R_BASE_OPTICAL, T0, make_content, write_with_evproc

FORMATS = {"mcap": "log.mcap", "rosbag1": "log.bag", "rosbag2": "log_bag"}


@pytest.fixture(scope="module")
def content():
    return make_content(seed=3)


@pytest.fixture(scope="module", params=list(FORMATS))
def written(request, tmp_path_factory, content):
    fmt = request.param
    path = tmp_path_factory.mktemp(fmt) / FORMATS[fmt]
    return fmt, write_with_evproc(path, fmt, content)


def test_streams_found_and_metadata(written, content):
    fmt, path = written
    with open_log(path) as log:
        assert log.format == fmt
        assert log.streams == {
            "events": "/dvs/events", "imu": "/dvs/imu", "depth": "/camera/depth/image_rect_raw",
            "camera_info": "/dvs/camera_info", "depth_camera_info": "/camera/depth/camera_info",
            "odometry": "/ground_truth/odometry", "obstacles": "/ground_truth/obstacles",
            "event_labels": "/ground_truth/event_labels", "segments": "/ground_truth/segment",
        }  # fmt: skip
        assert log.start_ns == T0
        assert log.end_ns == max(s for s, _ in content.events)
        assert log.count_events() == len(content.all_events)
        assert log.events_frame == "dvs_optical" and log.imu_frame == "imu_link"
        cam = log.camera
        assert (cam.width, cam.height, cam.frame_id) == (CAMERA.width, CAMERA.height, CAMERA.frame_id)
        np.testing.assert_array_equal(cam.K, CAMERA.K)
        np.testing.assert_array_equal(cam.D, CAMERA.D)
        assert log.depth_camera.width == DEPTH_CAMERA.width
        tf = log.tf.lookup("base_link", "dvs_optical")
        np.testing.assert_allclose(tf.R, R_BASE_OPTICAL, atol=1e-12)
        np.testing.assert_allclose(tf.t, [0.1, 0, 0])
        # composed: depth optical -> dvs optical is a pure 3 cm shift along optical y (down = -z_base)
        between = log.tf.lookup("dvs_optical", "depth_optical")
        np.testing.assert_allclose(between.R, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(between.t, [0, 0.03, 0], atol=1e-12)


def test_values_round_trip(written, content):
    _fmt, path = written
    got: dict[str, list] = {}
    with open_log(path) as log:
        kinds = ["events", "imu", "depth", "odometry", "obstacles", "event_labels", "segments"]
        for kind, item in log.iter_streams(kinds):
            got.setdefault(kind, []).append(item)
    ev = [c.events for c in got["events"]]
    assert len(ev) == len(content.events)
    for chunk, (stamp, want) in zip(got["events"], content.events, strict=True):
        assert chunk.stamp_ns == stamp and (chunk.width, chunk.height) == (CAMERA.width, CAMERA.height)
        for name in ("t_ns", "x", "y", "p"):
            np.testing.assert_array_equal(getattr(chunk.events, name), getattr(want, name))
    for a, b in zip(got["imu"], content.imu, strict=True):
        assert a.t_ns == b.t_ns and a.frame_id == b.frame_id
        np.testing.assert_array_equal(a.omega_imu, b.omega_imu)
        np.testing.assert_array_equal(a.accel_imu, b.accel_imu)
    for a, b in zip(got["depth"], content.depth, strict=True):
        assert a.t_ns == b.t_ns and a.depth_m.dtype == np.float32
        np.testing.assert_array_equal(a.depth_m, b.depth_m)  # NaN positions equal too
    for a, b in zip(got["odometry"], content.odometry, strict=True):
        assert a.t_ns == b.t_ns
        np.testing.assert_allclose(a.p_world_m, b.p_world_m)
        np.testing.assert_allclose(a.R_world_body, b.R_world_body, atol=1e-12)
        np.testing.assert_allclose(a.v_world_m_s, b.v_world_m_s, atol=1e-12)
        np.testing.assert_allclose(a.omega_body, b.omega_body, atol=1e-12)
    for a, b in zip(got["obstacles"], content.obstacles, strict=True):
        assert a.t_ns == b.t_ns and [o.id for o in a.obstacles] == [o.id for o in b.obstacles]
        np.testing.assert_allclose(a.obstacles[0].centre_world_m, b.obstacles[0].centre_world_m)
        assert a.obstacles[0].radius_m == pytest.approx(b.obstacles[0].radius_m)
    for a, (stamp, lab) in zip(got["event_labels"], content.labels, strict=True):
        assert a.t_ns == stamp
        np.testing.assert_array_equal(a.labels, lab)
    assert [(s.t_ns, s.name) for s in got["segments"]] == [(s.t_ns, s.name) for s in content.segments]


def test_time_order(written):
    _fmt, path = written
    with open_log(path) as log:
        stamps = [t for _topic, t, _raw in log._backend.messages(list(log.topics))]
    assert stamps == sorted(stamps)


def test_independent_readers(written, content):
    fmt, path = written
    n_events = 0
    if fmt == "mcap":
        store = get_typestore(Stores.EMPTY)  # only what the file embeds
        from rosbags.typesys import get_types_from_msg

        with path.open("rb") as fh:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages():
                if schema.name not in store.fielddefs:
                    store.register(get_types_from_msg(schema.data.decode(), schema.name))
                msg = store.deserialize_cdr(message.data, schema.name)
                if channel.topic == "/dvs/events":
                    n_events += len(msg.events)
    else:
        with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as reader:
            for conn, _t, raw in reader.messages():
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == "/dvs/events":
                    n_events += len(msg.events)
                    assert msg.width == CAMERA.width
    assert n_events == len(content.all_events)


def test_writer_is_atomic_and_does_not_clobber(tmp_path, content):
    from evproc.errors import OutputError
    from evproc.io.writer import LogWriter

    target = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError), LogWriter(target, "mcap") as w:
        w.write_segment("/s", content.segments[0])
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    write_with_evproc(target, "mcap", content)
    before = target.read_bytes()
    with pytest.raises(OutputError):
        LogWriter(target, "mcap").__enter__()
    assert target.read_bytes() == before
