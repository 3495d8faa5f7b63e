"""Stream selection rules, the static transform tree, and bounded memory while iterating."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from evproc.config import IoConfig
from evproc.errors import InputError
from evproc.io.reader import Log, TfTree, open_log
from evproc.io.writer import LogWriter
from evproc.types import CameraModel, Events, Transform
from tests.synthetic_logs import CAMERA


def _rot_z(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_tf_tree_composes_and_inverts():
    tree = TfTree([
        Transform("world", "base", _rot_z(0.3), np.array([1.0, 2.0, 3.0])),
        Transform("base", "cam", _rot_z(-0.1), np.array([0.1, 0.0, 0.0])),
    ])  # fmt: skip
    p_cam = np.array([0.5, -0.2, 4.0])
    w_c = tree.lookup("world", "cam")
    expected = _rot_z(0.3) @ (_rot_z(-0.1) @ p_cam + [0.1, 0, 0]) + [1, 2, 3]
    np.testing.assert_allclose(w_c.R @ p_cam + w_c.t, expected)
    c_w = tree.lookup("cam", "world")
    np.testing.assert_allclose(c_w.R @ expected + c_w.t, p_cam)
    with pytest.raises(InputError, match="no transform"):
        tree.lookup("cam", "elsewhere")


def _cam(w: int, h: int, frame: str) -> CameraModel:
    return CameraModel(w, h, CAMERA.K, CAMERA.D, "plumb_bob", frame)


def test_event_camera_info_by_frame_then_size_then_name():
    infos = {"/a/camera_info": _cam(640, 480, "rgb"), "/b/camera_info": _cam(346, 260, "davis")}
    assert Log._match_camera(infos, "davis", (640, 480), ()) == "/b/camera_info"  # frame wins over size
    assert Log._match_camera(infos, "other", (346, 260), ()) == "/b/camera_info"  # then size
    assert Log._match_camera(infos, None, None, ("a/",)) == "/a/camera_info"  # then topic name
    assert Log._match_camera(infos, None, None, ("dvs",)) is None


def test_camera_found_by_frame_not_topic_name(tmp_path):
    path = tmp_path / "x.mcap"
    ev = Events(np.array([1, 2]), np.array([1, 2], np.uint16), np.array([1, 2], np.uint16), np.array([1, -1], np.int8))
    with LogWriter(path) as w:
        w.write_camera_info("/cam0/info", 0, _cam(640, 480, "rgb_optical"))
        w.write_camera_info("/cam1/info", 0, _cam(346, 260, "ev_optical"))
        w.write_events("/sensor/stream", 5, "ev_optical", 346, 260, ev)
    with open_log(path) as log:
        assert log.streams["events"] == "/sensor/stream"
        assert log.streams["camera_info"] == "/cam1/info" and log.camera.width == 346


def test_the_depth_camera_info_is_never_taken_for_the_event_camera(tmp_path):
    """A log whose event CameraInfo is missing but whose depth camera has the same size: no event
    camera (a clear error later), rather than the depth camera's calibration."""
    from evproc.types import DepthFrame

    path = tmp_path / "nocam.mcap"
    ev = Events(np.array([1, 2]), np.array([1, 2], np.uint16), np.array([1, 2], np.uint16), np.array([1, -1], np.int8))
    with LogWriter(path) as w:
        w.write_camera_info("/camera/depth/camera_info", 0, _cam(240, 180, "depth_optical"))
        w.write_depth("/camera/depth/image_rect_raw", DepthFrame(3, "depth_optical", np.ones((180, 240), np.float32)))
        w.write_events("/dvs/events", 5, "dvs_optical", 240, 180, ev)
    with open_log(path) as log:
        assert log.camera is None and log.streams["camera_info"] is None
        assert log.streams["depth_camera_info"] == "/camera/depth/camera_info"
        with pytest.raises(InputError, match="no CameraInfo for the event camera"):
            log.require("camera_info")


def _write_long(path, fmt: str, messages_n: int) -> None:
    rng = np.random.default_rng(0)
    n = 2000
    ev = Events(
        np.arange(n, dtype=np.int64), rng.integers(0, 240, n).astype(np.uint16),
        rng.integers(0, 180, n).astype(np.uint16), np.ones(n, np.int8),
    )  # fmt: skip
    with LogWriter(path, fmt) as w:
        for k in range(messages_n):
            w.write_events("/dvs/events", k * 10**6, "cam", 240, 180, Events(ev.t_ns + k * 10**6, ev.x, ev.y, ev.p))


@pytest.mark.parametrize(("fmt", "name"), [("mcap", "l.mcap"), ("rosbag1", "l.bag"), ("rosbag2", "l_bag")])
def test_iteration_memory_does_not_grow_with_length(tmp_path, fmt, name):
    peaks = []
    for messages_n in (100, 800):
        path = tmp_path / f"{messages_n}_{name}"
        _write_long(path, fmt, messages_n)
        with open_log(path) as log:
            tracemalloc.start()
            count = sum(len(item.events) for _k, item in log.iter_streams(["events"]))
            peaks.append(tracemalloc.get_traced_memory()[1])
            tracemalloc.stop()
        assert count == 2000 * messages_n
    # 8x the log, same working set (one message and one chunk); 16 MB of 8x data would be ~6x
    assert peaks[1] < 1.5 * peaks[0] + 2e6, peaks


@pytest.mark.parametrize(("option", "topic", "kind"), [
    ("imu_topic", "/dvs/events", "IMU"), ("events_topic", "/imu", "events"),
    ("depth_topic", "/cam/info", "depth"), ("odometry_topic", "/imu", "odometry"),
    ("imu_topic", "/nowhere", "IMU"),
])
def test_a_topic_override_of_the_wrong_type_is_refused(tmp_path, option, topic, kind):
    from evproc.config import IoConfig
    from evproc.types import ImuSample

    path = tmp_path / "t.mcap"
    ev = Events(np.array([1, 2]), np.array([1, 2], np.uint16), np.array([1, 2], np.uint16), np.array([1, -1], np.int8))
    with LogWriter(path) as w:
        w.write_camera_info("/cam/info", 0, _cam(240, 180, "dvs"))
        w.write_events("/dvs/events", 5, "dvs", 240, 180, ev)
        w.write_imu("/imu", ImuSample(6, "imu", np.zeros(3), np.zeros(3)))
    with pytest.raises(InputError, match=f"{kind} topic {topic} (carries|is not in the log)"):
        open_log(path, IoConfig(**{option: topic}))


def test_read_stats_are_those_of_the_last_pass(tmp_path):
    """A log read twice (`evproc sweep`'s shared reads: one per window length) counts each pass alone."""
    path = tmp_path / "l.mcap"
    _write_long(path, "mcap", 5)
    with open_log(path) as L:
        counts = []
        for _ in range(2):
            list(L.iter_streams(["events"]))
            counts.append((L.stats.event_messages, L.stats.events))
    assert counts == [(5, 10_000), (5, 10_000)]


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1"])
def test_imu_and_odometry_read_in_batches_equal_one_by_one(tmp_path, monkeypatch, fmt):
    """`iter_streams` decodes IMU and odometry messages in groups (`Log._iter_batched`): the items,
    their order among the other streams, and the skipped messages are those of one by one, across
    a frame id that changes and a bad quaternion inside a group."""
    from evproc.io import messages, std_codecs
    from evproc.types import ImuSample, Odometry

    path = tmp_path / ("log.mcap" if fmt == "mcap" else "log.bag")
    rng = np.random.default_rng(8)
    with LogWriter(path, fmt) as w:
        w.write_camera_info("/dvs/camera_info", 0, CAMERA)
        for k in range(700):
            t = 10**9 + k * 10**6
            w.write_imu("/dvs/imu", ImuSample(t, "imu" if k < 400 else "imu_link", rng.normal(size=3), rng.normal(size=3)))
            odo = Odometry(t, rng.normal(size=3), _rot_z(0.01 * k), rng.normal(size=3), rng.normal(size=3))
            msg = messages.odometry_to_msg(w.store, odo, "world", "base_link")
            if k == 300:  # a zero quaternion: skipped
                msg.pose.pose.orientation = messages.make(w.store, "geometry_msgs/msg/Quaternion")
            w.write_message("/odom", "nav_msgs/msg/Odometry", msg, t)
            if k % 5 == 0:
                ev = Events(np.array([t]), np.array([1], np.uint16), np.array([2], np.uint16), np.array([1], np.int8))
                w.write_events("/dvs/events", t, "cam", CAMERA.width, CAMERA.height, ev)
    batches = []
    for msgtype, decode in list(std_codecs.BATCH_DECODERS.items()):
        def counted(raws, cdr, decode=decode):
            out = decode(raws, cdr)
            batches.append(out is not None)
            return out
        monkeypatch.setitem(std_codecs.BATCH_DECODERS, msgtype, counted)
    with open_log(path) as log:
        kinds = ["imu", "odometry", "events"]
        got = list(log.iter_streams(kinds))
        assert sum(batches) >= 4 and not all(batches)  # most groups in one call, those across changes not
        assert log.stats.undecodable_messages == {"/odom": 1}
        expected = []
        by_topic = {log.streams[k]: [k] for k in kinds}
        for topic, t_ns, raw in log._raw_messages(list(by_topic)):
            expected += log._items(by_topic[topic], topic, t_ns, raw)
        with_batches = list(log.iter_streams(kinds, batches=True))
        assert log.stats.undecodable_messages == {"/odom": 1}
    assert std_codecs.BATCH_DECODERS and len(got) == len(expected) == 700 + 699 + 140
    assert [k for k, _ in got] == [k for k, _ in expected]
    for (kind, a), (_, b) in zip(got, expected, strict=True):
        _assert_items_equal(kind, a, b)
    # batches=True: each batch at its first sample's place, its samples those of one by one
    kinds_of = [k for k, _ in with_batches]
    assert {"imu_batch", "odometry_batch", "events_batch"} <= set(kinds_of) and len(with_batches) < len(expected) / 2
    flat = []
    for kind, item in with_batches:
        samples = item.chunks() if kind == "events_batch" else item.samples() if kind.endswith("_batch") else [item]
        flat += [(kind.removesuffix("_batch"), s) for s in samples]
    for k in kinds:
        mine, theirs = [a for c, a in flat if c == k], [b for c, b in expected if c == k]
        assert len(mine) == len(theirs)
        for a, b in zip(mine, theirs, strict=True):
            _assert_items_equal(k, a, b)
    others = [k for k, _ in expected if k == "events"]
    assert [k for k, _ in flat if k == "events"] == others
    # each item at its first message's place: the items in the order of their first messages
    def key(kind, item):
        if kind == "events_batch" or kind == "events":
            return "events", int(item.stamp_ns)
        return kind.removesuffix("_batch"), int(item.t_ns[0] if kind.endswith("_batch") else item.t_ns)
    place = {key(c, b): i for i, (c, b) in enumerate(expected)}
    places = [place[key(c, b)] for c, b in with_batches]
    assert places == sorted(places) and len(set(places)) == len(places)


def _assert_items_equal(kind, a, b):
    if kind == "events":
        np.testing.assert_array_equal(a.events.t_ns, b.events.t_ns)
        return
    for name in a.__slots__:
        u, v = getattr(a, name), getattr(b, name)
        assert (u.tobytes() == v.tobytes()) if isinstance(u, np.ndarray) else (u == v), name


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1"])
@pytest.mark.parametrize("dirty", [(), ("outside",), ("unsorted",), ("outside", "unsorted"), ("overlap",), ("repeat",),
                                   ("repeat", "labelled")])
def test_events_read_in_batches_equal_one_by_one(tmp_path, fmt, dirty):
    """Events messages decoded together (`Log._event_group`): the chunks and the read counters are
    those of one by one, with events outside the sensor or out of order in one message of a group.
    With `batches=True` (`events_batch`, `event_labels_batch`) the messages and their labels are
    those of one by one too; a group with such a message, or with a message that starts before the
    one before it ends, is not one batch; nor are labels messages with a repeated stamp
    ("labelled": the repeated events message has labels too)."""
    path = tmp_path / ("log.mcap" if fmt == "mcap" else "log.bag")
    rng = np.random.default_rng(9)
    written_labels = []
    with LogWriter(path, fmt) as w:
        w.write_camera_info("/dvs/camera_info", 0, CAMERA)
        for k in range(300):
            n = int(rng.integers(0, 30)) if 0 < k < 297 else 0  # empty ones at the ends too
            t = np.sort(rng.integers(0, 10**6, n)) + 10**9 + k * 10**6
            x = rng.integers(0, CAMERA.width, n).astype(np.uint16)
            if k == 100 and "outside" in dirty and n:
                x[0] = CAMERA.width + 3
            if k == 150 and "unsorted" in dirty and n > 1:
                t = t[::-1].copy()
            if k == 200 and "overlap" in dirty and n:
                t[0] = 10**9 + 150 * 10**6  # before the messages before it end
            ev = Events(t, x, rng.integers(0, CAMERA.height, n).astype(np.uint16), np.ones(n, np.int8))
            stamp = 10**9 + (k - 1 if k == 250 and "repeat" in dirty else k) * 10**6  # (the one before's stamp)
            w.write_events("/dvs/events", stamp, "cam", CAMERA.width, CAMERA.height, ev)
            if not (k == 250 and "repeat" in dirty) or "labelled" in dirty:
                w.write_labels("/ground_truth/event_labels", stamp, "cam", (np.arange(n) + k).astype(np.uint16))
                written_labels.append((stamp, (np.arange(n) + k).astype(np.uint16)))
    with open_log(path) as log:
        got = list(log.iter_streams(["events"]))
        stats = log.stats
        with_batches = list(log.iter_streams(["events", "event_labels"], batches=True))
        assert log.stats == stats
    with open_log(path) as log:
        expected = []
        for topic, t_ns, raw in log._raw_messages([log.streams["events"]]):
            expected += log._items(["events"], topic, t_ns, raw)
        assert log.stats == stats
    assert ("outside" in dirty) == (stats.events_outside_sensor > 0)
    assert ("unsorted" in dirty) == (stats.events_unsorted_messages == 1)
    assert len(got) == len(expected) == 300
    dirty_at = [k for k, what in ((100, "outside"), (150, "unsorted"), (200, "overlap"), (249, "repeat")) if what in dirty]
    chunks, labels = [], []
    for kind, item in with_batches:
        if kind == "events_batch":  # no dirty message in a batch
            assert not {10**9 + k * 10**6 for k in dirty_at} & set(item.stamps_ns)
        chunks += item.chunks() if kind == "events_batch" else [item] if kind == "events" else []
        labels += item.items() if kind == "event_labels_batch" else [item] if kind == "event_labels" else []
    kinds = {k for k, _ in with_batches}
    assert {"events_batch", "event_labels_batch"} <= kinds and ("events" in kinds) == bool(dirty)
    with open_log(path, IoConfig(polarity_inverted=True)) as log:  # inverted in batches too
        p_inv = [item.events.p for _k, item in log.iter_streams(["events"], batches=True)]
    np.testing.assert_array_equal(np.concatenate(p_inv), -np.concatenate([b.events.p for _, b in expected]))
    for c, (_, b) in zip(chunks, expected, strict=True):
        assert c.stamp_ns == b.stamp_ns
        if b.kept is None:
            assert all(getattr(c.events, n).tobytes() == getattr(b.events, n).tobytes() for n in ("t_ns", "x", "y", "p"))
    for lab, (stamp, want) in zip(labels, written_labels, strict=True):
        assert lab.t_ns == stamp
        np.testing.assert_array_equal(lab.labels, want)
    if "labelled" in dirty:  # the two labels messages stamped alike are not one batch
        batches = [item for kind, item in with_batches if kind == "event_labels_batch"]
        assert not any(10**9 + 249 * 10**6 in b.stamps_ns for b in batches)
        from evproc.sync import Synchronizer, SyncParams

        def windows(batches: bool) -> tuple[list[tuple[int, bytes, bytes]], int]:
            with open_log(path) as log:
                sync = Synchronizer(SyncParams(window_ns=5 * 10**6, with_labels=True))
                got = [(w.index, w.events.t_ns.tobytes(), w.labels.tobytes())
                       for w in sync.windows(log.iter_streams(["events", "event_labels"], batches=batches))]
                return got, sync.stats.chunks_missing_labels
        assert windows(True) == windows(False)
        assert windows(True)[1] == 0
    for (_, a), (_, b) in zip(got, expected, strict=True):
        assert (a.stamp_ns, a.message_events) == (b.stamp_ns, b.message_events)
        assert (a.kept is None and b.kept is None) or np.array_equal(a.kept, b.kept)
        for name in ("t_ns", "x", "y", "p"):
            u, v = getattr(a.events, name), getattr(b.events, name)
            assert u.dtype == v.dtype and u.tobytes() == v.tobytes(), name


def test_frame_ids_at_open_come_from_the_first_whole_message(tmp_path):
    """Read at open without a generic decoder where the definition is the standard one
    (`Log._first` with `std_codecs`): a truncated first message is passed over, as generic."""
    from evproc.io import messages
    from evproc.types import DepthFrame, ImuSample

    path = tmp_path / "log.mcap"
    with LogWriter(path, "mcap") as w:
        good = bytes(w.store.serialize_cdr(messages.imu_to_msg(w.store, ImuSample(1, "first", np.zeros(3), np.zeros(3))),
                                           "sensor_msgs/msg/Imu"))
        w.write_raw("/dvs/imu", "sensor_msgs/msg/Imu", 1, good[:-16])  # truncated
        w.write_imu("/dvs/imu", ImuSample(2, "/imu_link", np.zeros(3), np.zeros(3)))
        w.write_depth("/cam/depth", DepthFrame(3, "depth_optical", np.ones((2, 3), np.float32)))
    with open_log(path) as log:
        assert log._std_fast["sensor_msgs/msg/Imu"] and log._std_fast["sensor_msgs/msg/Image"]
        assert log.imu_frame == "imu_link" and log.streams["depth"] == "/cam/depth"
