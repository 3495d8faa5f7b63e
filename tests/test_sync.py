import numpy as np
import pytest

from evproc.config import CompensationConfig
from evproc.errors import UsageError
from evproc.geometry import so3_exp, so3_log
from evproc.sync import LABEL_MISSING, SyncParams, Synchronizer, interpolate_odometry
from evproc.types import DepthFrame, EventChunk, EventLabels, Events, Odometry
from tests.synthetic import random_events, sensor_stream

T0 = 1_000_000_000
MS = 1_000_000


def run(stream, **kw):
    s = Synchronizer(SyncParams(**kw))
    return list(s.windows(stream)), s.stats


def collect_events(stream):
    ts = []
    for kind, item in stream:
        if kind == "events":
            ts.append(item.events.t_ns)
    return np.concatenate(ts)


def test_time_windows_tile_from_the_first_event_across_messages():
    rng = np.random.default_rng(0)
    all_t = collect_events(sensor_stream(105 * MS, np.random.default_rng(0), event_msg_ns=3_300_000))
    wins, st = run(sensor_stream(105 * MS, rng, event_msg_ns=3_300_000), window_ns=10 * MS)
    t0 = int(all_t[0])
    assert [w.index for w in wins] == list(range(len(wins)))
    for k, w in enumerate(wins):
        assert w.t_start_ns == t0 + k * 10 * MS and w.t_end_ns == w.t_start_ns + 10 * MS
        if len(w.events):
            assert w.events.t_ns.min() >= w.t_start_ns and w.events.t_ns.max() < w.t_end_ns
    got = np.concatenate([w.events.t_ns for w in wins])
    np.testing.assert_array_equal(got, all_t)  # every event exactly once, in order
    assert st.windows == len(wins) and st.events == all_t.shape[0]
    assert wins[-1].t_end_ns > all_t[-1]


def test_batch_windows_have_n_events():
    rng = np.random.default_rng(1)
    all_t = collect_events(sensor_stream(60 * MS, np.random.default_rng(1)))
    wins, _ = run(sensor_stream(60 * MS, rng), window_ns=None, batch_events=1500)
    sizes = [len(w.events) for w in wins]
    assert all(s == 1500 for s in sizes[:-1]) and 0 < sizes[-1] <= 1500
    assert sum(sizes) == all_t.shape[0]
    for w in wins:
        assert w.t_start_ns == w.events.t_ns[0] and w.t_end_ns == w.events.t_ns[-1]


def test_depth_nearest_within_tolerance_and_counted():
    def stream():
        rng = np.random.default_rng(2)
        for k in range(10):  # events 0..100 ms
            yield "events", EventChunk(T0 + k * 10 * MS, "dvs", 240, 180,
                                       random_events(rng, T0 + k * 10 * MS, T0 + (k + 1) * 10 * MS, 100))
            if k == 1:  # one depth frame at 22 ms, after the window ending ~10 ms was closed
                yield "depth", DepthFrame(T0 + 22 * MS, "d", np.ones((2, 2), np.float32))
            if k == 2:
                yield "depth", DepthFrame(T0 + 31 * MS, "d", np.ones((2, 2), np.float32))

    wins, st = run(stream(), window_ns=10 * MS)
    t0 = wins[0].t_start_ns
    for w in wins:
        cands = [t for t in (T0 + 22 * MS, T0 + 31 * MS) if abs(t - w.t_end_ns) <= 25 * MS]
        if cands:
            best = min(cands, key=lambda t: (abs(t - w.t_end_ns), t))
            assert w.depth is not None and w.depth.t_ns == best
        else:
            assert w.depth is None
    assert st.windows_without_depth == sum(w.depth is None for w in wins) > 0
    assert wins[0].t_end_ns == t0 + 10 * MS and wins[0].depth.t_ns == T0 + 22 * MS


def test_imu_gap_is_flagged_and_history_kept():
    rng = np.random.default_rng(3)
    wins, st = run(sensor_stream(200 * MS, rng, imu_gap=(100 * MS, 130 * MS)), window_ns=10 * MS)
    gaps = [w for w in wins if w.imu_gap]
    assert st.windows_with_imu_gap == len(gaps) > 0
    for w in wins:
        overlaps = w.t_start_ns - T0 < 130 * MS + 10 * MS and w.t_end_ns - T0 > 100 * MS - 10 * MS
        if not overlaps:
            assert not w.imu_gap
        if (w.t_start_ns - T0) > 102 * MS and (w.t_end_ns - T0) < 128 * MS:
            assert w.imu_gap
    ok = [w for w in wins if not w.imu_gap and T0 + 20 * MS < w.t_start_ns and w.t_end_ns < T0 + 199 * MS]
    for w in ok:
        assert np.count_nonzero(w.imu_t_ns <= w.t_end_ns) >= 10 + 9  # history + inside
        assert np.count_nonzero(w.imu_t_ns < w.t_start_ns) == 10
        assert w.imu_t_ns[-1] > w.t_end_ns  # one sample after, for integration
        np.testing.assert_allclose(w.omega_imu, np.tile([0.1, -0.2, 0.3], (w.imu_t_ns.shape[0], 1)))
    assert st.windows_without_imu == 0


def test_no_imu_at_all():
    rng = np.random.default_rng(4)
    wins, st = run(sensor_stream(50 * MS, rng, imu_ns=None), window_ns=10 * MS)
    assert st.windows_without_imu == len(wins) == st.windows_with_imu_gap
    assert all(w.imu_t_ns.shape == (0,) and w.omega_imu.shape == (0, 3) for w in wins)


def test_odometry_interpolated_at_window_end_and_segments():
    rng = np.random.default_rng(5)
    segs = ((0, "hover"), (55 * MS, "yaw"), (120 * MS, "aggressive"))
    wins, st = run(sensor_stream(200 * MS, rng, segments=segs, odom_ns=7 * MS), window_ns=10 * MS)
    assert st.windows_without_odometry == 0
    for w in wins:
        s = (w.t_end_ns - T0) * 1e-9
        o = w.odometry
        assert o is not None and o.t_ns == w.t_end_ns
        np.testing.assert_allclose(o.p_world_m, [s, 0, 0], atol=1e-9)  # 1 m/s along x
        np.testing.assert_allclose(so3_log(o.R_world_body), [0, 0, 0.5 * s], atol=1e-9)  # slerp
        np.testing.assert_allclose(o.v_world_m_s, [1, 0, 0])
        rel = w.t_end_ns - T0
        expect = "aggressive" if rel >= 120 * MS else "yaw" if rel >= 55 * MS else "hover"
        assert w.segment == expect


def test_depth_frames_get_the_pose_at_their_own_time():
    """`depth_odometry` is the pose interpolated at the depth frame's stamp (up to 25 ms from the
    window end, before or after it), not at the window end."""
    rng = np.random.default_rng(6)
    wins, _ = run(sensor_stream(300 * MS, rng, odom_ns=7 * MS), window_ns=10 * MS, depth_pose=True)
    assert all(w.depth_odometry is None for w in run(sensor_stream(100 * MS, rng), window_ns=10 * MS)[0])
    offsets = []
    for w in wins:
        if w.depth is None:
            assert w.depth_odometry is None
            continue
        o = w.depth_odometry
        assert o is not None and o.t_ns == w.depth.t_ns
        s = (w.depth.t_ns - T0) * 1e-9
        np.testing.assert_allclose(o.p_world_m, [s, 0, 0], atol=1e-9)
        np.testing.assert_allclose(so3_log(o.R_world_body), [0, 0, 0.5 * s], atol=1e-9)
        offsets.append(w.depth.t_ns - w.t_end_ns)
    assert min(offsets) < -3 * MS and max(offsets) > 3 * MS  # frames before and after the window end


def test_depth_pose_is_interpolated_with_slow_odometry():
    """Odometry at 22 Hz carrying no velocity: a depth frame up to 25 ms after a window's end
    still gets its pose interpolated (windows wait for the odometry after it), never
    extrapolated with the (zero) velocity."""
    import dataclasses

    rng = np.random.default_rng(7)

    def stream():
        for kind, item in sensor_stream(600 * MS, rng, odom_ns=45 * MS, depth_ns=33_333_333):
            if kind == "odometry":
                item = dataclasses.replace(item, v_world_m_s=np.zeros(3), omega_body=np.zeros(3))
            yield kind, item

    wins, _ = run(stream(), window_ns=10 * MS, depth_pose=True)
    checked = 0
    for w in wins[:-5]:  # the last windows have no odometry after them
        if w.depth is None:
            continue
        s = (w.depth.t_ns - T0) * 1e-9
        np.testing.assert_allclose(w.depth_odometry.p_world_m, [s, 0, 0], atol=1e-9)
        np.testing.assert_allclose(so3_log(w.depth_odometry.R_world_body), [0, 0, 0.5 * s], atol=1e-9)
        checked += 1
    assert checked > 30


def test_interpolate_odometry_slerp_halfway():
    a = Odometry(0, np.zeros(3), np.eye(3), np.zeros(3))
    b = Odometry(100, np.array([2.0, 0, 0]), so3_exp(np.array([0, 1.0, 0])), np.array([1.0, 0, 0]))
    m = interpolate_odometry(a, b, 25)
    np.testing.assert_allclose(m.p_world_m, [0.5, 0, 0])
    np.testing.assert_allclose(so3_log(m.R_world_body), [0, 0.25, 0], atol=1e-12)
    np.testing.assert_allclose(m.v_world_m_s, [0.25, 0, 0])


@pytest.mark.parametrize("labels_first", [False, True])
def test_labels_are_paired_with_their_events(labels_first):
    rng = np.random.default_rng(6)
    items = []
    truth = []
    for k in range(30):
        t = T0 + k * 2 * MS
        ev = random_events(rng, t, t + 2 * MS, 200)
        lab = (np.arange(200) % 7 + k).astype(np.uint16)
        chunk = ("events", EventChunk(t, "dvs", 240, 180, ev))
        labels = ("event_labels", EventLabels(t, lab))
        if k == 12:  # lost labels message
            items.append(chunk)
            truth.append(np.full(200, LABEL_MISSING, np.uint16))
            continue
        items += [labels, chunk] if labels_first else [chunk, labels]
        truth.append(lab)
    wins, st = run(items, window_ns=5 * MS, with_labels=True)
    got = np.concatenate([w.labels for w in wins])
    np.testing.assert_array_equal(got, np.concatenate(truth))
    assert all(w.labels.shape[0] == len(w.events) for w in wins)
    assert st.chunks_missing_labels == 1


def test_memory_is_bounded_on_long_streams():
    peaks = []
    for dur in (300 * MS, 3000 * MS):
        rng = np.random.default_rng(7)
        s = Synchronizer(SyncParams(window_ns=10 * MS))
        n = 0
        for w in s.windows(sensor_stream(dur, rng, event_rate_hz=20_000)):
            n += 1
            assert w.depth is not None and not w.imu_gap
        peaks.append(s.stats.max_buffered_items)
        assert n == s.stats.windows >= dur // (10 * MS)
    assert peaks[1] <= peaks[0] + 2
    assert peaks[1] < 200  # ~ (window + lookahead) × (1 kHz IMU + 1 kHz messages) + a few frames


def test_params_from_config_and_validation():
    p = SyncParams.from_config(CompensationConfig(window_ms=5.0, depth_max_dt_ms=20.0))
    assert p.window_ns == 5 * MS and p.batch_events is None and p.depth_max_dt_ns == 20 * MS
    p = SyncParams.from_config(CompensationConfig(batch_events=15000), with_labels=True)
    assert p.window_ns is None and p.batch_events == 15000 and p.with_labels
    with pytest.raises(UsageError):
        SyncParams(window_ns=10, batch_events=10)
    with pytest.raises(UsageError):
        SyncParams(window_ns=0)
    with pytest.raises(UsageError):
        SyncParams(window_ns=10, lookahead_ns=1, depth_max_dt_ns=5)


@pytest.mark.parametrize("labels_first", [False, True])
@pytest.mark.parametrize("drop", [False, True])
def test_labels_follow_the_events_the_reader_kept_and_sorted(tmp_path, labels_first, drop):
    """Through a real log: the reader sorts an unsorted message (and drops an event outside the
    sensor); the labels, whether their message comes before or after the events', stay aligned."""
    from evproc.io.reader import open_log
    from evproc.io.writer import LogWriter
    from evproc.types import CameraModel, Events

    n = 20
    t = T0 + np.arange(n)[::-1].astype(np.int64) * 100_000  # reversed: unsorted
    x = np.arange(n, dtype=np.uint16)  # event i: x = i, label i + 1
    if drop:
        x[3] = 500  # outside the 240-wide sensor
    ev = Events(t, x, np.zeros(n, np.uint16), np.ones(n, np.int8))
    labels = (np.arange(n) + 1).astype(np.uint16)
    cam = CameraModel(240, 180, np.array([[200.0, 0, 119.5], [0, 200.0, 89.5], [0, 0, 1]]), np.zeros(5), "plumb_bob", "dvs")
    path = tmp_path / "l.mcap"
    with LogWriter(path, "mcap") as wr:
        wr.write_camera_info("/dvs/camera_info", T0 - 30 * MS, cam)
        stamp = T0 + 5 * MS
        writes = [lambda: wr.write_events("/dvs/events", stamp, "dvs", 240, 180, ev),
                  lambda: wr.write_labels("/ground_truth/event_labels", stamp, "dvs", labels)]
        for write in writes[::-1] if labels_first else writes:
            write()
    with open_log(path) as L:
        wins, st = run(L.iter_streams(["events", "event_labels"]), window_ns=10 * MS, with_labels=True)
    got_x = np.concatenate([w.events.x for w in wins]).astype(int)
    got_labels = np.concatenate([w.labels for w in wins]).astype(int)
    assert len(got_x) == n - drop and np.all(np.diff(np.concatenate([w.events.t_ns for w in wins])) >= 0)
    np.testing.assert_array_equal(got_labels, got_x + 1)
    assert st.chunks_missing_labels == 0


def test_obstacles_are_interpolated_at_the_window_end():
    """Ground truth at 200 Hz, windows ending 2.5 ms after a set: the centre at the window end and
    the velocity from the two sets around it (an obstacle only in the earlier set stays as it is)."""
    from evproc.types import Events, Obstacle, ObstacleSet

    def centre(t_ns):
        return np.array([1.0, 2.0, 3.0]) + np.array([10.0, -4.0, 0.0]) * (t_ns - T0) * 1e-9

    items = []
    for k in range(12):  # sets every 5 ms from T0 - 2.5 ms; obstacle 9 only in the first ones
        t = T0 - 2_500_000 + k * 5 * MS
        obs = [Obstacle(3, centre(t), 0.2)] + ([Obstacle(9, np.zeros(3), 0.5)] if k < 3 else [])
        items.append(("obstacles", ObstacleSet(t, tuple(obs))))
    ev_t = T0 + np.arange(0, 50 * MS, MS // 2, dtype=np.int64)
    ev = Events(ev_t, np.zeros(ev_t.size, np.uint16), np.zeros(ev_t.size, np.uint16), np.ones(ev_t.size, np.int8))
    items.append(("events", EventChunk(int(ev_t[-1]), "dvs", 240, 180, ev)))
    items.sort(key=lambda kv: kv[1].t_ns if kv[0] == "obstacles" else kv[1].stamp_ns)
    wins, _ = run(items, window_ns=10 * MS)
    w0 = wins[0]
    assert w0.t_end_ns == T0 + 10 * MS and w0.obstacles.t_ns == w0.t_end_ns
    (o3, o9) = w0.obstacles.obstacles
    np.testing.assert_allclose(o3.centre_world_m, centre(w0.t_end_ns), atol=1e-12)
    np.testing.assert_allclose(o3.velocity_world_m_s, [10.0, -4.0, 0.0], atol=1e-9)
    assert o9.velocity_world_m_s is None and not o9.centre_world_m.any()
    for w in wins[1:-1]:
        c = {o.id: o for o in w.obstacles.obstacles}[3]
        np.testing.assert_allclose(c.centre_world_m, centre(w.t_end_ns), atol=1e-12)


def _batched(stream, group: int):
    """The stream as `Log.iter_streams(..., batches=True)` gives it: among each `group` items in a
    row, the IMU samples (one frame), the odometry samples, the events messages and the labels
    messages as one batch item each, at the place of the first of them."""
    from evproc.types import EventsBatch, ImuBatch, LabelsBatch, OdometryBatch

    items = list(stream)
    out = []
    for k in range(0, len(items), group):
        part = items[k : k + group]
        imu = [s for kind, s in part if kind == "imu"]
        odo = [s for kind, s in part if kind == "odometry"]
        chunks = [c for kind, c in part if kind == "events"]
        labs = [lab for kind, lab in part if kind == "event_labels"]
        placed = set()
        for kind, item in part:
            if kind == "events" and len(chunks) > 1:
                if "events" not in placed:
                    placed.add("events")
                    ends = tuple(np.cumsum([0] + [len(c.events) for c in chunks]).tolist())
                    joint = Events.concat([c.events for c in chunks])
                    assert not (np.diff(joint.t_ns) < 0).any()  # (what the reader batches)
                    out.append(("events_batch", EventsBatch(tuple(c.stamp_ns for c in chunks),
                                                            ends, "dvs", 240, 180, joint)))
                continue
            if kind == "event_labels" and len(labs) > 1:
                if "labels" not in placed:
                    placed.add("labels")
                    ends = tuple(np.cumsum([0] + [lab.labels.shape[0] for lab in labs]).tolist())
                    out.append(("event_labels_batch", LabelsBatch(tuple(lab.t_ns for lab in labs), ends,
                                                                  np.concatenate([lab.labels for lab in labs]))))
                continue
            if kind == "imu" and len({s.frame_id for s in imu}) == 1:
                if "imu" not in placed:
                    placed.add("imu")
                    out.append(("imu_batch", ImuBatch(np.array([s.t_ns for s in imu], np.int64), imu[0].frame_id,
                                                      np.array([s.omega_imu for s in imu]), np.array([s.accel_imu for s in imu]))))
            elif kind == "odometry":
                if "odometry" not in placed:
                    placed.add("odometry")
                    out.append(("odometry_batch", OdometryBatch(
                        np.array([s.t_ns for s in odo], np.int64), np.array([s.p_world_m for s in odo]),
                        np.array([s.R_world_body for s in odo]), np.array([s.v_world_m_s for s in odo]),
                        np.array([s.omega_body for s in odo]))))
            else:
                out.append((kind, item))
    return out


def _same_value(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape \
            and a.tobytes() == b.tobytes()
    if isinstance(a, Odometry) and isinstance(b, Odometry):
        return all(_same_value(getattr(a, n), getattr(b, n)) for n in a.__slots__)
    if isinstance(a, DepthFrame) and isinstance(b, DepthFrame):
        return a.t_ns == b.t_ns
    if hasattr(a, "t_ns") and hasattr(a, "x"):  # Events
        return all(_same_value(getattr(a, n), getattr(b, n)) for n in ("t_ns", "x", "y", "p"))
    return a == b


@pytest.mark.parametrize("kw", [
    {"window_ns": 10 * MS},
    {"window_ns": 5 * MS, "depth_pose": True, "imu_history": 3},
    {"window_ns": None, "batch_events": 700},
], ids=["10ms", "5ms-depth-pose", "700-events"])
@pytest.mark.parametrize("group", [1, 7, 64, 256])
def test_windows_from_batches_equal_windows_from_samples(kw, group):
    """IMU and odometry as batch items (`imu_batch`, `odometry_batch`, their later samples early)
    give the windows of one sample per item, to the bit, with an IMU gap inside."""
    def stream():
        return sensor_stream(400 * MS, np.random.default_rng(11), odom_ns=MS, imu_gap=(120 * MS, 150 * MS),
                             segments=((0, "hover"), (200 * MS, "yaw")))

    want, st_want = run(stream(), **kw)
    got, st_got = run(_batched(stream(), group), **kw)
    assert len(got) == len(want) > 30 and st_got.windows_with_imu_gap == st_want.windows_with_imu_gap > 0
    for a, b in zip(got, want, strict=True):
        for name in a.__dataclass_fields__:
            assert _same_value(getattr(a, name), getattr(b, name)), (a.index, name)


def _with_labels(stream, lost=(), wrong=(), first=()):
    """`stream` with an `EventLabels` message for each events message k (labels k·1000 + i),
    after it or (`first`) before it; none for k in `lost`, one label too many for k in `wrong`."""
    k = 0
    for kind, item in stream:
        if kind != "events":
            yield kind, item
            continue
        n = len(item.events) + (k in wrong)
        labels = ("event_labels", EventLabels(item.stamp_ns, ((np.arange(n) + k * 1000) % 60000).astype(np.uint16)))
        if k in lost:
            yield kind, item
        elif k in first:
            yield from (labels, (kind, item))
        else:
            yield from ((kind, item), labels)
        k += 1


@pytest.mark.parametrize("kw", [
    {"window_ns": 10 * MS, "with_labels": True},
    {"window_ns": 5 * MS, "depth_pose": True, "with_labels": True},
    {"window_ns": None, "batch_events": 700, "with_labels": True},
    {"window_ns": 10 * MS},
], ids=["10ms", "5ms-depth-pose", "700-events", "no-labels"])
@pytest.mark.parametrize("group", [7, 64, 256])
@pytest.mark.parametrize("labels", [{}, {"lost": (5, 40, 41)}, {"wrong": (9, 77)}, {"first": (3, 4, 60)}],
                         ids=["clean", "lost", "wrong-count", "labels-first"])
def test_events_and_labels_batches_give_the_windows_of_one_message_per_item(kw, group, labels):
    """Events and labels messages as batch items (`events_batch`, `event_labels_batch`) give the
    windows and labels of one message per item, to the bit, with labels that are lost, of the
    wrong length or logged before their events."""
    def stream():
        return _with_labels(sensor_stream(300 * MS, np.random.default_rng(12), odom_ns=MS), **labels)

    want, st_want = run(stream(), **kw)
    batched = _batched(stream(), group)
    assert any(k == "events_batch" for k, _ in batched)
    got, st_got = run(batched, **kw)
    assert len(got) == len(want) > 25
    assert st_got.chunks_missing_labels == st_want.chunks_missing_labels
    if kw.get("with_labels"):
        assert st_want.chunks_missing_labels == len(labels.get("lost", ())) + len(labels.get("wrong", ()))
    for a, b in zip(got, want, strict=True):
        for name in a.__dataclass_fields__:
            assert _same_value(getattr(a, name), getattr(b, name)), (a.index, name)


@pytest.mark.parametrize("batched", [False, True])
def test_imu_samples_and_poses_that_are_not_finite_are_dropped(batched):
    """A NaN gyro sample wiped out its window (every warped event NaN, density NaN, not flagged);
    now it is dropped and counted, and a window missing samples is an IMU gap as for any hole. A
    pose with a NaN position is dropped; a NaN velocity is dropped from its pose."""
    from evproc.types import ImuBatch, ImuSample, OdometryBatch

    def stream():
        rng = np.random.default_rng(9)
        imu_t = np.arange(T0 - 5 * MS, T0 + 65 * MS, MS, dtype=np.int64)
        omega = np.tile([0.1, -0.2, 0.3], (imu_t.size, 1))
        omega[25] = np.nan  # in window 2 ([20, 30) ms): one sample
        omega[40:55] = np.inf  # 35..49 ms lost: a 16 ms hole across windows 3 and 4
        odo_t = np.arange(T0 - 10 * MS, T0 + 70 * MS, 5 * MS, dtype=np.int64)
        p = np.stack([(odo_t - T0) * 1e-9, np.zeros(odo_t.size), np.zeros(odo_t.size)], axis=1)
        v = np.tile([1.0, 0.0, 0.0], (odo_t.size, 1))
        p[3] = np.nan  # one pose dropped
        v[8] = np.nan  # one velocity dropped
        R = np.tile(np.eye(3), (odo_t.size, 1, 1))
        w = np.zeros((odo_t.size, 3))
        items = [(T0 + (k + 1) * 10 * MS, 0, "events", EventChunk(
            T0 + (k + 1) * 10 * MS, "dvs", 240, 180, random_events(rng, T0 + k * 10 * MS, T0 + (k + 1) * 10 * MS, 50)))
            for k in range(6)]
        if batched:  # (at its first sample's place, as the reader gives it)
            items.append((int(imu_t[0]), 1, "imu_batch", ImuBatch(imu_t, "imu", omega, np.zeros_like(omega))))
            items.append((int(odo_t[0]), 2, "odometry_batch", OdometryBatch(odo_t, p, R, v, w)))
        else:
            items += [(int(t), 1, "imu", ImuSample(int(t), "imu", om, np.zeros(3))) for t, om in zip(imu_t, omega, strict=True)]
            items += [(int(t), 2, "odometry", Odometry(int(t), p[i], R[i], v[i], w[i])) for i, t in enumerate(odo_t)]
        for _t, _o, kind, item in sorted(items, key=lambda i: i[:2]):
            yield kind, item

    wins, st = run(stream(), window_ns=10 * MS, imu_max_gap_ns=10 * MS)
    assert st.imu_samples_not_finite == 16 and st.poses_not_finite == 1
    assert all(np.isfinite(w.omega_imu).all() for w in wins)
    assert [w.imu_gap for w in wins] == [False, False, False, True, True, False]
    assert all(w.odometry is not None and np.isfinite(w.odometry.p_world_m).all() for w in wins)
    np.testing.assert_allclose([w.odometry.v_world_m_s[0] for w in wins], 1.0)


def _stream_with_stamps(imu_t, omega, odo_t, p, batched):
    """Events 0..60 ms in 6 messages, IMU samples and poses (1 m/s along x) logged in the order
    given at their log times `T0 - 5 ms + k ms` / `T0 - 10 ms + 5k ms`, stamped `imu_t` / `odo_t`
    (which need not increase), one by one or as one batch each (at its first sample's place)."""
    from evproc.types import ImuBatch, ImuSample, OdometryBatch

    rng = np.random.default_rng(9)
    log_imu = T0 - 5 * MS + MS * np.arange(imu_t.size, dtype=np.int64)
    log_odo = T0 - 10 * MS + 5 * MS * np.arange(odo_t.size, dtype=np.int64)
    R = np.tile(np.eye(3), (odo_t.size, 1, 1))
    v, w = np.tile([1.0, 0.0, 0.0], (odo_t.size, 1)), np.zeros((odo_t.size, 3))
    items = [(T0 + (k + 1) * 10 * MS, 0, "events", EventChunk(
        T0 + (k + 1) * 10 * MS, "dvs", 240, 180, random_events(rng, T0 + k * 10 * MS, T0 + (k + 1) * 10 * MS, 50)))
        for k in range(6)]
    if batched:
        items.append((int(log_imu[0]), 1, "imu_batch", ImuBatch(imu_t, "imu", omega, np.zeros_like(omega))))
        items.append((int(log_odo[0]), 2, "odometry_batch", OdometryBatch(odo_t, p, R, v, w)))
    else:
        items += [(int(lt), 1, "imu", ImuSample(int(t), "imu", om, np.zeros(3)))
                  for lt, t, om in zip(log_imu, imu_t, omega, strict=True)]
        items += [(int(lt), 2, "odometry", Odometry(int(t), p[i], R[i], v[i], w[i]))
                  for i, (lt, t) in enumerate(zip(log_odo, odo_t, strict=True))]
    for _t, _o, kind, item in sorted(items, key=lambda i: i[:2]):
        yield kind, item


@pytest.mark.parametrize("batched", [False, True])
def test_imu_samples_stamped_at_or_before_the_last_one_are_dropped(batched):
    """A gyro sample whose stamp is not after the previous one (a duplicate stamp; one going back
    after a driver restart or from a second clock) was kept in log order: the buffer's binary
    searches and the compensation's `np.interp` over the samples assume increasing stamps. A
    duplicate (50 rad/s) in window 2 gave mean10 5.9 rad/s for 1 and `integrate` 8.4 times the
    rotation (0.0835 rad for 0.0100); a sample 43 ms back in window 4 made it a spurious IMU gap
    (not compensated; mean10 5.9 rad/s there too). Now such a sample is dropped and counted, and
    the rotations are the true ones."""
    from evproc.compensation import event_rotations

    imu_t = np.arange(T0 - 5 * MS, T0 + 65 * MS, MS, dtype=np.int64)
    omega = np.tile([0.0, 0.0, 1.0], (imu_t.size, 1))  # 1 rad/s about z
    imu_t[30], omega[30] = T0 + 24 * MS, [0.0, 0.0, 50.0]  # logged at 25 ms, stamped as the one before
    imu_t[50], omega[50] = T0 + 2 * MS, [0.0, 0.0, 50.0]  # logged at 45 ms, stamped 43 ms back
    odo_t = np.arange(T0 - 10 * MS, T0 + 70 * MS, 5 * MS, dtype=np.int64)
    p = np.stack([(odo_t - T0) * 1e-9, np.zeros(odo_t.size), np.zeros(odo_t.size)], axis=1)

    wins, st = run(_stream_with_stamps(imu_t, omega, odo_t, p, batched), window_ns=10 * MS, imu_max_gap_ns=10 * MS)
    assert len(wins) == 6
    for w in wins:
        dt_s = ((w.t_end_ns - w.events.t_ns) * 1e-9).astype(np.float32)
        for mode in ("mean10", "integrate"):
            rot = event_rotations(mode, w.imu_t_ns, w.omega_imu, w.events.t_ns, w.t_end_ns, dt_s)
            np.testing.assert_allclose(rot.z, dt_s, rtol=1e-5, atol=1e-7, err_msg=f"window {w.index}, {mode}")
            np.testing.assert_allclose(np.hypot(rot.x, rot.y), 0.0, atol=1e-7)
        assert (np.diff(w.imu_t_ns) > 0).all(), w.index
    assert [w.imu_gap for w in wins] == [False] * 6
    assert st.imu_samples_out_of_order == 2 and st.imu_samples_not_finite == 0
    assert st.poses_out_of_order == 0


@pytest.mark.parametrize("batched", [False, True])
def test_poses_stamped_at_or_before_the_last_one_are_dropped(batched):
    """A pose whose stamp is not after the previous one was kept in log order, and the pose at a
    window end came from the wrong pair: one stamped 23 ms back was taken as the pose before 20 ms
    (x 0.0282 m instead of 0.020), a duplicate stamp as the one before 40 ms (0.0425 for 0.040).
    Now it is dropped and counted, as a gyro sample."""
    imu_t = np.arange(T0 - 5 * MS, T0 + 65 * MS, MS, dtype=np.int64)
    omega = np.tile([0.0, 0.0, 1.0], (imu_t.size, 1))
    odo_t = np.arange(T0 - 10 * MS, T0 + 70 * MS, 5 * MS, dtype=np.int64)
    p = np.stack([(odo_t - T0) * 1e-9, np.zeros(odo_t.size), np.zeros(odo_t.size)], axis=1)  # 1 m/s along x
    odo_t[7] = T0 + 2 * MS  # the pose of 25 ms stamped 2 ms (another clock)
    odo_t[10] = T0 + 35 * MS  # the pose of 40 ms stamped as the one before

    wins, st = run(_stream_with_stamps(imu_t, omega, odo_t, p, batched), window_ns=10 * MS)
    assert len(wins) == 6
    got = [w.odometry.p_world_m[0] for w in wins]
    np.testing.assert_allclose(got, [(w.t_end_ns - T0) * 1e-9 for w in wins], atol=1e-12)
    assert st.poses_out_of_order == 2 and st.poses_not_finite == 0
    assert st.imu_samples_out_of_order == 0


@pytest.mark.parametrize("batched", [False, True])
def test_a_sample_stamped_far_ahead_costs_one_window_not_the_rest_of_the_log(batched):
    """One gyro sample and one pose stamped 10 s ahead (a clock glitch): dropping every later one
    until the stamps pass it made every later window an IMU gap (review). Now the sample after a
    jump beyond the allowed gap that is back in order with the one before it removes it at once:
    only the glitch's own window misses a sample; poses and rotations elsewhere are right."""
    imu_t = np.arange(T0 - 5 * MS, T0 + 65 * MS, MS, dtype=np.int64)
    omega = np.tile([0.0, 0.0, 1.0], (imu_t.size, 1))
    imu_t[20] = T0 + 10_000 * MS  # logged at 15 ms
    odo_t = np.arange(T0 - 10 * MS, T0 + 70 * MS, 5 * MS, dtype=np.int64)
    p = np.stack([(odo_t - T0) * 1e-9, np.zeros(odo_t.size), np.zeros(odo_t.size)], axis=1)
    odo_t[7] = T0 + 10_000 * MS  # the pose of 25 ms

    wins, st = run(_stream_with_stamps(imu_t, omega, odo_t, p, batched), window_ns=10 * MS, imu_max_gap_ns=10 * MS)
    assert [w.imu_gap for w in wins] == [False] * 6  # 14 → 16 ms is 2 ms: no gap
    assert all((np.diff(w.imu_t_ns) > 0).all() and (w.imu_t_ns < T0 + 100 * MS).all() for w in wins)
    assert st.imu_samples_out_of_order == 1 and st.poses_out_of_order == 1
    got = [w.odometry.p_world_m[0] for w in wins]
    np.testing.assert_allclose(got, [(w.t_end_ns - T0) * 1e-9 for w in wins], atol=1e-12)


@pytest.mark.parametrize("batched", [False, True])
def test_a_delayed_burst_of_old_samples_is_dropped_and_nothing_else(batched):
    """Twelve samples stamped 100 ms back, logged at 150 ms (a delayed burst): dropped, counted,
    and no kept sample removed (a rule that followed such a burst as a clock restart removed the
    good samples after its stamps: review)."""
    imu_t = np.arange(T0 - 5 * MS, T0 + 65 * MS, MS, dtype=np.int64)
    omega = np.tile([0.0, 0.0, 1.0], (imu_t.size, 1))
    imu_t[40:52] -= 100 * MS
    odo_t = np.arange(T0 - 10 * MS, T0 + 70 * MS, 5 * MS, dtype=np.int64)
    p = np.stack([(odo_t - T0) * 1e-9, np.zeros(odo_t.size), np.zeros(odo_t.size)], axis=1)
    wins, st = run(_stream_with_stamps(imu_t, omega, odo_t, p, batched), window_ns=10 * MS, imu_max_gap_ns=10 * MS)
    assert st.imu_samples_out_of_order == 12
    # the hole the burst leaves (35-46 ms) is an IMU gap there, nowhere else
    assert [w.imu_gap for w in wins] == [False, False, False, True, True, False]


def test_a_stamp_far_ahead_does_not_release_windows_early():
    """The synchroniser's notion of how far the log has come (`_now`) must not follow a gyro
    sample stamped 10 s ahead: it did, and every window for the next 10 s was released before
    its depth frame, pose and labels had come (review: 12 of 30 windows took an older depth
    frame, 200 of 300 event messages lost their labels)."""
    imu_t = np.arange(T0 - 5 * MS, T0 + 65 * MS, MS, dtype=np.int64)
    omega = np.tile([0.0, 0.0, 1.0], (imu_t.size, 1))
    imu_t[20] = T0 + 10_000 * MS
    odo_t = np.arange(T0 - 10 * MS, T0 + 70 * MS, 5 * MS, dtype=np.int64)
    p = np.stack([(odo_t - T0) * 1e-9, np.zeros(odo_t.size), np.zeros(odo_t.size)], axis=1)
    odo_t[7] = T0 + 10_000 * MS
    for batched in (False, True):
        sync = Synchronizer(SyncParams(window_ns=10 * MS, imu_max_gap_ns=10 * MS))

        def checked(batched=batched, sync=sync):
            for kind, item in _stream_with_stamps(imu_t, omega, odo_t, p, batched):
                yield kind, item
                assert sync._now < T0 + 1_000 * MS, (batched, kind)

        assert len(list(sync.windows(checked()))) == 6


def _depth_stream(sync, stamps, *, n_win=30, order=None, depth_first=False):
    """Events 0..`n_win`·10 ms in 10 ms messages; depth frame k (value k) stamped `stamps[k]`,
    logged after the events message covering its true time `T0 + 5 ms + k·period` (`order`: log
    order of the frames; `depth_first`: frame 0 before any event). Checks that `_now` never
    runs 1 s ahead of the events."""
    rng = np.random.default_rng(12)
    frames = list(range(len(stamps))) if order is None else order
    true_t = {k: T0 + 5 * MS + k * ((n_win * 10 * MS) // len(stamps)) for k in frames}
    if depth_first:
        yield "depth", DepthFrame(stamps[frames[0]], "d", np.full((2, 2), float(frames[0]), np.float32))
        frames = frames[1:]
    for w in range(n_win):
        yield "events", EventChunk(T0 + (w + 1) * 10 * MS, "dvs", 240, 180,
                                   random_events(rng, T0 + w * 10 * MS, T0 + (w + 1) * 10 * MS, 50))
        for k in [k for k in frames if T0 + w * 10 * MS <= true_t[k] < T0 + (w + 1) * 10 * MS]:
            yield "depth", DepthFrame(stamps[k], "d", np.full((2, 2), float(k), np.float32))
        assert sync._now < T0 + 1_000 * MS


def _check_nearest(wins, good):
    """Each window took the nearest of the `good` stamps within 25 ms (ties: the earlier)."""
    for w in wins:
        near = [t for t in good if abs(t - w.t_end_ns) <= 25 * MS]
        want = min(near, key=lambda t: (abs(t - w.t_end_ns), t)) if near else None
        assert (None if w.depth is None else w.depth.t_ns) == want, w.index


def test_depth_frames_stamped_far_ahead_or_twice_are_dropped_late_ones_kept():
    """Depth frames moved `_now` with their own stamps: one stamped 10 s ahead released every
    pending window at once (before its own depth frame had come) and, stuck at the buffer's front,
    kept every later frame from being pruned. Now depth stamps do not move `_now`; a frame stamped
    over 1 s ahead of the log is dropped, one with a buffered frame's stamp too, and one logged
    late (three frames after its time) is kept in its place."""
    true = [T0 + 5 * MS + k * 10 * MS for k in range(30)]
    stamps = list(true)
    stamps[8] = T0 + 10_000 * MS  # far ahead
    stamps[15] = true[14]  # a duplicate
    order = [k for k in range(30) if k != 20]
    order.insert(order.index(23) + 1, 20)  # frame 20 logged after frame 23
    clean = Synchronizer(SyncParams(window_ns=10 * MS))
    ref = list(clean.windows(_depth_stream(clean, true)))
    sync = Synchronizer(SyncParams(window_ns=10 * MS))
    wins = list(sync.windows(_depth_stream(sync, stamps, order=order)))
    assert len(wins) == len(ref) == 30
    _check_nearest(wins, [t for k, t in enumerate(true) if k not in (8, 15)])
    assert all(w.depth is None or float(w.depth.depth_m[0, 0]) == (w.depth.t_ns - T0 - 5 * MS) // (10 * MS)
               for w in wins)
    assert (sync.stats.depth_frames_far_ahead, sync.stats.depth_frames_duplicate) == (1, 1)
    assert (clean.stats.depth_frames_far_ahead, clean.stats.depth_frames_duplicate) == (0, 0)
    assert sync.stats.max_buffered_items <= clean.stats.max_buffered_items + 2


@pytest.mark.parametrize("period_ms", [1000 / 15, 1000 / 6])
def test_a_bad_first_depth_frame_or_one_of_a_slow_camera_costs_no_good_frame(period_ms):
    """A first frame stamped 10 s ahead (logged before any event, so before the log's progress
    is known), and one in the middle of a 15 or 6 Hz stream: a rule judging jumps by a fixed gap
    (50 ms, under these frame periods) kept the glitch and dropped every good frame after it
    (review: 59 of 60 at 30 Hz). Now only the two glitches go."""
    n = int(600 / period_ms)  # 60 windows: 9 or 3 frames
    true = [T0 + 5 * MS + k * ((600 * MS) // n) for k in range(n)]
    stamps = list(true)
    stamps[0] = stamps[n // 2] = T0 + 10_000 * MS
    sync = Synchronizer(SyncParams(window_ns=10 * MS))
    wins = list(sync.windows(_depth_stream(sync, stamps, n_win=60, depth_first=True)))
    assert len(wins) == 60
    _check_nearest(wins, [t for k, t in enumerate(true) if k not in (0, n // 2)])
    assert sync.stats.depth_frames_far_ahead == 2 and sync.stats.depth_frames_duplicate == 0


def test_depth_on_a_clock_far_ahead_is_dropped_not_buffered():
    """Depth stamped on another clock, 100 s ahead of the events: the first frame released every
    window at once (99 of 100 event messages lost their labels, review) and no frame was ever
    pruned (the buffer grew with the log). Now each is dropped and counted, and the buffer stays
    small; the windows have no depth, as they must."""
    true = [T0 + 5 * MS + k * 10 * MS for k in range(30)]
    sync = Synchronizer(SyncParams(window_ns=10 * MS))
    wins = list(sync.windows(_depth_stream(sync, [t + 100_000 * MS for t in true])))
    assert len(wins) == 30 and all(w.depth is None for w in wins)
    assert sync.stats.depth_frames_far_ahead == 30
    assert sync.stats.max_buffered_items < 15


def test_the_logs_last_window_is_covered_up_to_its_last_event():
    """The last window of a log ends after its data (here 300 ms windows on 1 s): its IMU coverage
    was judged up to its end, so it was an IMU gap and its events (here 10 % of the log) were
    dropped as such (black-box test). It is judged up to its last event; an IMU that stops before
    the events do still leaves a gap there."""
    rng = np.random.default_rng(8)
    wins, st = run(sensor_stream(1000 * MS, rng), window_ns=300 * MS)
    assert len(wins) == 4 and wins[-1].t_end_ns > wins[-1].events.t_ns[-1] + 150 * MS
    assert not any(w.imu_gap for w in wins) and st.windows_with_imu_gap == 0
    assert all((np.diff(w.imu_t_ns) > 0).all() for w in wins)
    wins, st = run(sensor_stream(1000 * MS, np.random.default_rng(8), imu_gap=(950 * MS, 2000 * MS)),
                   window_ns=300 * MS)
    assert [w.imu_gap for w in wins] == [False, False, False, True]
