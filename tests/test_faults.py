"""The fault matrix of the README (reader- and command-level rows; the stage rows live with their
stage's tests). Each test names its row."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evproc.io.reader import open_log
from evproc.io.writer import LogWriter
from evproc.types import CameraModel, DepthFrame, Events, ImuSample
from tests.cli.run import run
from tests.synthetic_logs import CAMERA, make_content, write_with_evproc

W, H = CAMERA.width, CAMERA.height


def _ev(t, x, y, p=None) -> Events:
    n = len(t)
    return Events(
        np.asarray(t, np.int64), np.asarray(x, np.uint16), np.asarray(y, np.uint16),
        np.asarray(p if p is not None else [1] * n, np.int8),
    )  # fmt: skip


def _log(tmp_path, chunks, camera: CameraModel | None = CAMERA, name="f.mcap", labels=False):
    path = tmp_path / name
    with LogWriter(path) as w:
        if camera is not None:
            w.write_camera_info("/dvs/camera_info", 0, camera)
        for k, ev in enumerate(chunks):
            w.write_events("/dvs/events", 1000 * (k + 1), CAMERA.frame_id, W, H, ev)
            if labels:
                w.write_labels("/ground_truth/event_labels", 1000 * (k + 1), CAMERA.frame_id, np.arange(len(ev), dtype=np.uint16))
    return path


def test_row_events_outside_sensor_dropped_and_counted(tmp_path):
    path = _log(tmp_path, [_ev([1, 2, 3, 4], [0, W, 5, W - 1], [0, 0, H + 7, H - 1])])
    code, _, err = run("export", path, "--out", tmp_path / "e.npz")
    assert code == 0 and "dropped 2 events outside the 346x260 sensor" in err
    data = np.load(tmp_path / "e.npz")
    np.testing.assert_array_equal(data["x"], [0, W - 1])
    np.testing.assert_array_equal(data["t_ns"], [1, 4])


def test_row_out_of_order_inside_message_sorted_labels_follow(tmp_path):
    path = _log(tmp_path, [_ev([5, 3, 4, 1], [1, 2, 3, 4], [0, 0, 0, 0]), _ev([6, 7], [5, 6], [0, 0])], labels=True)
    with open_log(path) as log:
        items = list(log.iter_streams(["events", "event_labels"]))
        assert log.stats.events_unsorted_messages == 1
    first = items[0][1]
    np.testing.assert_array_equal(first.events.t_ns, [1, 3, 4, 5])
    np.testing.assert_array_equal(first.events.x, [4, 2, 3, 1])
    np.testing.assert_array_equal(first.kept, [3, 1, 2, 0])  # which message events, in which order
    from evproc.sync import Synchronizer, SyncParams

    windows = list(Synchronizer(SyncParams(window_ns=100, with_labels=True)).windows(items))
    labels = np.concatenate([w.labels for w in windows])  # originally 0..3 in message order: follow the sort
    np.testing.assert_array_equal(labels[:4], [3, 1, 2, 0])


def test_row_duplicate_timestamps_kept_in_order(tmp_path):
    path = _log(tmp_path, [_ev([1, 1, 1, 2], [1, 2, 3, 4], [0, 0, 0, 0])])
    with open_log(path) as log:
        (_, chunk), = list(log.iter_streams(["events"]))
        assert log.stats.events_unsorted_messages == 0
    np.testing.assert_array_equal(chunk.events.x, [1, 2, 3, 4])


def test_row_empty_event_messages(tmp_path):
    path = _log(tmp_path, [_ev([], [], []), _ev([5], [1], [1]), _ev([], [], [])])
    code, out, err = run("info", path, "--json")
    assert code == 0 and json.loads(out)["events"]["count"] == 1
    code, _, err = run("export", path, "--out", tmp_path / "e.txt")
    assert code == 0 and "2 event messages were empty" in err
    assert (tmp_path / "e.txt").read_text().count("\n") == 1


def test_row_no_events_stream(tmp_path):
    path = tmp_path / "imu_only.mcap"
    with LogWriter(path) as w:
        w.write_imu("/imu", ImuSample(1, "imu", np.zeros(3), np.zeros(3)))
    code, _, err = run("export", path, "--out", tmp_path / "e.npz")
    assert code == 3 and "no events stream" in err and "--events-topic" in err
    assert not (tmp_path / "e.npz").exists()


def test_row_no_camera_info_names_the_fix(tmp_path):
    path = _log(tmp_path, [_ev([1], [1], [1])], camera=None)
    with open_log(path) as log, pytest.raises(Exception, match="--camera FILE"):
        log.require("camera_info")
    cam = tmp_path / "cam.yaml"
    cam.write_text("width: 346\nheight: 260\nK: [[255.5, 0, 171.2], [0, 256.1, 129.7], [0, 0, 1]]\nD: [-0.31, 0.12, 0.001, -0.002]\n")
    code, out, _ = run("info", path, "--json", "--camera", cam)
    assert code == 0 and json.loads(out)["camera"]["fx"] == 255.5
    bad = tmp_path / "bad.yaml"
    bad.write_text("width: 346\nheight: 260\nK: [1, 2]\n")
    code, _, err = run("info", path, "--camera", bad)
    assert code == 3 and str(bad) in err and "9 finite numbers" in err


def _depth_log(tmp_path, name, encoding, data):
    from evproc.io import messages
    from evproc.io.typestore import shared_ros2_typestore

    store = shared_ros2_typestore()
    path = tmp_path / name
    h, w = data.shape
    msg = messages.make(
        store, "sensor_msgs/msg/Image", header=messages.header(store, 5, "depth"), height=h, width=w,
        encoding=encoding, is_bigendian=0, step=w * data.itemsize, data=data.view(np.uint8).reshape(-1),
    )  # fmt: skip
    with LogWriter(path) as wr:
        wr.write_message("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", msg, 5)
    with open_log(path) as log:
        return [f for _k, f in log.iter_streams(["depth"])][0]


def test_row_depth_16uc1_mm_and_zero_invalid(tmp_path):
    frame = _depth_log(tmp_path, "d16.mcap", "16UC1", np.array([[0, 1500], [65535, 250]], dtype="<u2"))
    assert isinstance(frame, DepthFrame) and frame.depth_m.dtype == np.float32
    np.testing.assert_allclose(frame.depth_m, [[np.nan, 1.5], [65.535, 0.25]], rtol=1e-6)


def test_row_depth_nan_zero_negative_inf_invalid(tmp_path):
    frame = _depth_log(tmp_path, "d32.mcap", "32FC1", np.array([[np.nan, 0.0], [-1.0, np.inf]], dtype="<f4"))
    assert np.isnan(frame.depth_m).all()


def test_row_depth_bad_encoding_skipped_and_counted(tmp_path, caplog):
    path = tmp_path / "rgb.mcap"
    from evproc.config import IoConfig

    frame = np.zeros((2, 2, 3), np.uint8)
    from evproc.io import messages
    from evproc.io.typestore import shared_ros2_typestore

    store = shared_ros2_typestore()
    msg = messages.make(store, "sensor_msgs/msg/Image", header=messages.header(store, 5, "c"), height=2, width=2,
                        encoding="rgb8", step=6, data=frame.reshape(-1))  # fmt: skip
    with LogWriter(path) as wr:
        wr.write_message("/camera/image", "sensor_msgs/msg/Image", msg, 5)
    with open_log(path) as log:
        assert log.streams["depth"] is None  # not taken as depth by type alone
    with open_log(path, IoConfig(depth_topic="/camera/image")) as log:
        assert list(log.iter_streams(["depth"])) == []
        assert log.stats.undecodable_messages == {"/camera/image": 1}


def test_row_unknown_message_types_ignored(tmp_path):
    """A topic of a type no store knows (its definition embedded) is listed and ignored."""
    from rosbags.rosbag1 import Writer

    from evproc.io import event_codecs
    from evproc.io.typestore import shared_ros1_typestore

    ev = _ev([1, 2, 3], [1, 2, 3], [4, 5, 6])
    path = tmp_path / "y.bag"
    with Writer(path) as w:
        conn = w.add_connection("/vendor/blob", "acme_msgs/msg/Blob", msgdef="uint8[] payload\nstring note\n", md5sum="0" * 32)
        w.write(conn, 10, b"\x02\x00\x00\x00ab\x01\x00\x00\x00z")
        events = w.add_connection("/dvs/events", "dvs_msgs/msg/EventArray", typestore=shared_ros1_typestore())
        w.write(events, 20, event_codecs.encode_event_array(20, "dvs_optical", H, W, ev, cdr=False))
    code, out, err = run("info", path, "--json")
    assert code == 0, err
    s = json.loads(out)
    assert {"name": "/vendor/blob", "type": "acme_msgs/msg/Blob", "count": 1} in s["topics"]
    assert s["streams"]["events"] == "/dvs/events" and s["events"]["count"] == 3


def test_row_unwritable_output(tmp_path):
    path = _log(tmp_path, [_ev([1], [1], [1])])
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    code, _, err = run("export", path, "--out", blocker / "sub" / "e.npz")
    assert code == 3 and "cannot create the output folder" in err and err.count("\n") == 1


def test_row_ctrl_c_exits_130(monkeypatch, tmp_path):
    import evproc.io.reader as reader

    def interrupted(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(reader, "open_log", interrupted)
    code, _, err = run("info", tmp_path / "x.mcap")
    assert code == 130 and "interrupted" in err and "Traceback" not in err


def test_row_truncated_log_info_warns(tmp_path):
    content = make_content(seed=0, messages_n=40, per_message=3000)
    path = write_with_evproc(tmp_path / "t.mcap", "mcap", content)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    code, out, err = run("info", path, "--json")
    assert code == 0
    s = json.loads(out)
    assert s["damage"] and "could not be read" in s["damage"]
    assert 0 < s["events"]["count"] < len(content.all_events)


def test_row_sigterm_cleans_up_and_exits_143(monkeypatch, tmp_path):
    import os
    import signal
    import time

    import evproc.compensation as compensation

    def terminated(*_a, **_k):  # SIGTERM arrives while the output folder is being written
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)
        raise AssertionError("SIGTERM did not interrupt")

    log = write_with_evproc(tmp_path / "t.mcap", "mcap", make_content(seed=1, messages_n=8, per_message=200))
    monkeypatch.setattr(compensation, "density_table", terminated)
    code, _, err = run("compensate", log, "--out", tmp_path / "out")
    assert code == 143 and "terminated" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.mcap"]  # no output, no temporary folder
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is the CLI's only while it runs


def test_row_failed_run_leaves_no_empty_output_folders(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    code, _, err = run("compensate", junk, "--out", tmp_path / "a" / "b" / "out")
    assert code == 3 and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.mcap"]  # no a/b left behind
