"""The pipeline: log → windows → compensation, on small synthetic logs with known motion."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from evproc.config import CompensationConfig
from evproc.errors import InputError, StreamMissingError, UsageError
from evproc.geometry import so3_exp, so3_log
from evproc.io.reader import open_log
from evproc.io.writer import LogWriter
from evproc.pipeline import R_CAM_FLU, CompensationPipeline, SharedPass, classify_motion, parse_imu_to_camera
from evproc.reader_process import can_fork
from evproc.types import DepthFrame, Events, ImuSample, Odometry, Segment, Transform
from tests.synthetic import paper_camera, rotating_events

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000
CAM = paper_camera()
DEPTH_CAM = dataclasses.replace(CAM, width=80, height=60, K=np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]]),
                                D=np.zeros(5), frame_id="depth_optical")
R_BASE_OPTICAL = R_CAM_FLU.T
R_BASE_IMU = so3_exp(np.array([0.2, -0.4, 1.1]))  # an IMU mounted at an odd angle
R_CAM_IMU = R_BASE_OPTICAL.T @ R_BASE_IMU
OMEGA_SPIN = np.array([2.0, -6.0, 3.0])  # rad/s in C
STILL, SPIN = 3, 4  # windows of 10 ms


def write_spin_log(
    path: Path, *, imu: bool = True, tf: bool = True, depth: bool = True, odometry: bool = True,
    segments: bool = True, labels: bool = False, imu_gap_ms: tuple[float, float] | None = None,
    v_world: tuple[float, float, float] = (0.0, 0.0, 0.0), omega_spin: np.ndarray = OMEGA_SPIN,
    events_per_window: int = 3000, seed: int = 0, fmt: str = "mcap",
) -> Path:
    """`STILL` windows of a static point scene with a still camera, then `SPIN` windows under a constant
    rate `omega_spin` (C). IMU 1 kHz in `imu_link` (mounted at an odd angle, /tf_static), depth 4 m
    at 60 Hz from a separate depth camera, odometry 200 Hz (yaw 90°, velocity `v_world`), segments
    `still`/`spin`. With `labels`, every 10th event is labelled obstacle 1 and every 10th+1 noise."""
    rng = np.random.default_rng(seed)
    items: list[tuple[int, int, str, object]] = []
    n_win = STILL + SPIN
    spin_from = T0 + STILL * 10 * MS
    for k in range(n_win):
        w = np.zeros(3) if k < STILL else np.asarray(omega_spin, float)
        ev, _ = rotating_events(CAM, w, rng, n_points=300, n_events=events_per_window, t0_ns=T0 + k * 10 * MS)
        if k == 0:
            ev.t_ns[0] = T0  # windows tile time from the first event
        for half in range(2):  # two messages per window
            lo, hi = T0 + k * 10 * MS + half * 5 * MS, T0 + k * 10 * MS + (half + 1) * 5 * MS
            part = ev.select(np.flatnonzero((ev.t_ns >= lo) & (ev.t_ns < hi)))
            lab = np.zeros(len(part), np.uint16)
            lab[::10] = 1
            lab[1::10] = 65535
            items.append((hi, 5, "events", (hi, part, lab)))
    end = T0 + n_win * 10 * MS
    if imu:
        for t in range(T0 - 20 * MS, end + 20 * MS + 1, MS):
            if imu_gap_ms and T0 + imu_gap_ms[0] * MS < t < T0 + imu_gap_ms[1] * MS:
                continue
            w_cam = np.asarray(omega_spin, float) if t > spin_from else np.zeros(3)
            items.append((t, 1, "imu", ImuSample(t, "imu_link", R_CAM_IMU.T @ w_cam, np.array([0, 0, 9.81]))))
    if depth:
        for t in range(T0 - 5 * MS, end + 20 * MS, 16_666_667):
            items.append((t, 2, "depth", DepthFrame(t, "depth_optical", np.full((60, 80), 4.0, np.float32))))
    if odometry:
        R_wb = so3_exp(np.array([0.0, 0.0, math.pi / 2]))
        for t in range(T0 - 20 * MS, end + 20 * MS + 1, 5 * MS):
            items.append((t, 3, "odom", Odometry(t, np.zeros(3), R_wb, np.array(v_world, float), np.zeros(3))))
    if segments:
        items.append((T0, 0, "seg", Segment(T0, "still")))
        # published just after the still part's last window ends (a window takes the segment active at its end)
        items.append((spin_from + 1000, 0, "seg", Segment(spin_from + 1000, "spin")))
    with LogWriter(path, fmt) as wr:
        if tf:
            wr.write_tf_static(T0 - 30 * MS, [
                Transform("base_link", "dvs_optical", R_BASE_OPTICAL, np.array([0.1, 0.0, 0.0])),
                Transform("base_link", "depth_optical", R_BASE_OPTICAL, np.array([0.1, 0.0, -0.03])),
                Transform("base_link", "imu_link", R_BASE_IMU, np.zeros(3)),
            ])
        wr.write_camera_info("/dvs/camera_info", T0 - 30 * MS, CAM)
        if depth:
            wr.write_camera_info("/camera/depth/camera_info", T0 - 30 * MS, DEPTH_CAM)
        for _t, _, kind, item in sorted(items, key=lambda i: (i[0], i[1])):
            if kind == "events":
                stamp, part, lab = item  # type: ignore[misc]
                wr.write_events("/dvs/events", stamp, "dvs_optical", CAM.width, CAM.height, part)
                if labels:
                    wr.write_labels("/ground_truth/event_labels", stamp, "dvs_optical", lab)
            elif kind == "imu":
                wr.write_imu("/dvs/imu", item)  # type: ignore[arg-type]
            elif kind == "depth":
                wr.write_depth("/camera/depth/image_rect_raw", item)  # type: ignore[arg-type]
            elif kind == "odom":
                wr.write_odometry("/ground_truth/odometry", item)  # type: ignore[arg-type]
            else:
                wr.write_segment("/ground_truth/segment", item)  # type: ignore[arg-type]
    return path


@pytest.fixture(scope="module")
def spin_log(tmp_path_factory) -> Path:
    return write_spin_log(tmp_path_factory.mktemp("pipe") / "spin.mcap")


def run(path: Path, **cfg) -> tuple[list, CompensationPipeline]:
    with open_log(path) as log:
        pipe = CompensationPipeline(log, CompensationConfig(**cfg))
        return list(pipe), pipe


def test_pipeline_compensates_the_spin_and_leaves_the_still_part(spin_log):
    results, pipe = run(spin_log)
    np.testing.assert_allclose(pipe.setup.calibration.R_cam_imu, R_CAM_IMU, atol=1e-9)
    assert [r.segment for r in results] == ["still"] * STILL + ["spin"] * SPIN
    assert all(r.compensation is not None for r in results)
    assert pipe.stats.windows == STILL + SPIN and pipe.stats.windows_skipped_imu_gap == 0
    assert pipe.stats.windows_without_depth == 0 and pipe.stats.windows_rigid_degraded == 0
    for r in results:
        d = {m: met.density for m, (_, met) in r.compensation.results.items()}
        if r.segment == "still":
            assert d["none"] == pytest.approx(d["linear"]) == pytest.approx(d["rigid"])
            np.testing.assert_allclose(r.compensation.omega_cam, 0.0, atol=1e-12)
        else:
            np.testing.assert_allclose(r.compensation.omega_cam, OMEGA_SPIN, atol=1e-9)  # gyro rotated into C
            assert d["rigid"] > 2 * d["none"]
            assert d["nonlinear"] > d["linear"] > 1.5 * d["none"]
            assert r.compensation.depth_used and r.compensation.depth_event_fraction > 0.5
    rows = results[-1].rows()
    assert [r["method"] for r in rows] == ["none", "linear", "nonlinear", "rigid"]
    assert rows[0]["segment"] == "spin" and rows[0]["t_end_ns"] == T0 + 70 * MS
    s = pipe.summary()
    assert s["imu_to_camera"].startswith("/tf_static") and s["segments_from"] == "log"
    assert s["sync"]["windows"] == STILL + SPIN and s["reader"]["events"] == pipe.stats.events


def test_camera_velocity_from_odometry_and_tf(tmp_path):
    # yaw 90°: world +y is body forward = camera +z; the camera sits 0.1 m ahead of base_link
    path = write_spin_log(tmp_path / "v.mcap", v_world=(0.0, 2.0, 0.0), events_per_window=300)
    results, _ = run(path, methods=("none", "rigid"))
    still = results[1].compensation
    np.testing.assert_allclose(still.v_cam_m_s, [0.0, 0.0, 2.0], atol=1e-9)
    spin = results[-1].compensation
    lever = np.cross(OMEGA_SPIN, [0.0, 0.0, 0.1])  # ω_C × (R_CB t_BC)
    np.testing.assert_allclose(spin.v_cam_m_s, np.array([0.0, 0.0, 2.0]) + lever, atol=1e-6)
    assert results[-1].speed_m_s == pytest.approx(2.0)


def test_imu_gap_windows_are_skipped_and_counted(tmp_path):
    path = write_spin_log(tmp_path / "gap.mcap", imu_gap_ms=(41.5, 58.5), events_per_window=500)
    results, pipe = run(path)
    skipped = [r.window.index for r in results if r.skipped]
    assert skipped == [4, 5]  # [40, 50) and [50, 60) ms lack samples for > 10 ms
    assert all(r.rows() == [] for r in results if r.skipped)
    assert pipe.stats.windows_skipped_imu_gap == 2 and pipe.stats.windows_compensated == STILL + SPIN - 2


def test_without_imu_only_none_runs(tmp_path):
    path = write_spin_log(tmp_path / "noimu.mcap", imu=False, events_per_window=500)
    results, pipe = run(path)
    assert pipe.cfg.methods == ("none",)
    assert set(pipe.setup.skipped_methods) == {"linear", "nonlinear", "rigid"}
    assert all(list(r.compensation.results) == ["none"] for r in results)
    assert pipe.stats.windows_skipped_imu_gap == 0  # no IMU at all is not a gap


def test_without_tf_the_imu_rotation_must_be_given(tmp_path):
    path = write_spin_log(tmp_path / "notf.mcap", tf=False, depth=False, events_per_window=2000)
    with pytest.raises(InputError, match="--imu-to-camera"):
        run(path)
    rv = ",".join(f"{v:.12f}" for v in so3_log(R_CAM_IMU))
    results, pipe = run(path, imu_to_camera=rv)
    assert pipe.setup.imu_to_camera_source == f"override {rv}"
    assert any("rigid" in n and "no transform" in n for n in pipe.setup.notes)
    spin = results[-1].compensation.results
    assert spin["rigid"][0].degraded  # no translation without the camera pose in base_link
    assert spin["rigid"][1].density > 1.5 * spin["none"][1].density
    # the wrong override compensates much worse
    bad, _ = run(path, imu_to_camera="identity")
    assert bad[-1].compensation.results["rigid"][1].density < 0.7 * spin["rigid"][1].density


def test_segments_classified_from_the_imu_without_a_segment_stream(tmp_path):
    path = write_spin_log(tmp_path / "noseg.mcap", segments=False, events_per_window=300)
    results, pipe = run(path)
    assert pipe.setup.segments_from == "imu"
    # ‖ω‖ = 7 rad/s ≥ 3: aggressive; still with a zero-velocity pose: hover
    assert [r.segment for r in results] == ["hover"] * STILL + ["aggressive"] * SPIN
    slow = write_spin_log(tmp_path / "slow.mcap", segments=False, odometry=False, omega_spin=np.array([0.0, 0.5, 0.0]),
                          events_per_window=300)
    results, _ = run(slow)
    assert [r.segment for r in results] == ["low_rotation"] * STILL + ["rotation"] * SPIN


def test_classify_motion_thresholds():
    cfg = CompensationConfig()
    assert classify_motion(0.1, 0.0, cfg) == "hover"
    assert classify_motion(0.1, 3.0, cfg) == "translation"
    assert classify_motion(0.1, math.nan, cfg) == "low_rotation"
    assert classify_motion(0.3, 3.0, cfg) == "rotation"
    assert classify_motion(2.99, 0.0, cfg) == "rotation"
    assert classify_motion(3.0, 0.0, cfg) == "aggressive"
    assert classify_motion(math.nan, 0.0, cfg) == "unknown"


def test_static_only_keeps_static_scene_events(tmp_path):
    path = write_spin_log(tmp_path / "lab.mcap", labels=True, events_per_window=1000)
    full, _ = run(path)
    static, pipe = run(path, static_only=True)
    n_full = sum(len(r.window.events) for r in full)
    n_static = sum(len(r.window.events) for r in static)
    assert pipe.stats.events_dropped_not_static == n_full - n_static
    assert 0.75 * n_full < n_static < 0.85 * n_full  # 2 in 10 are obstacle or noise
    assert all((r.window.labels == 0).all() for r in static)
    with pytest.raises(StreamMissingError, match="labels"):
        run(write_spin_log(tmp_path / "nolab.mcap", events_per_window=100), static_only=True)


def test_parse_imu_to_camera():
    np.testing.assert_array_equal(parse_imu_to_camera("identity"), np.eye(3))
    # flu: IMU x forward = camera z, IMU y left = camera −x, IMU z up = camera −y
    np.testing.assert_allclose(parse_imu_to_camera("FLU") @ [1, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(parse_imu_to_camera("flu") @ [0, 1, 0], [-1, 0, 0])
    np.testing.assert_allclose(parse_imu_to_camera("0,0,1.5707963267948966") @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    for bad in ("", "1,2", "a,b,c", "nan,0,0", "upside-down"):
        with pytest.raises(UsageError):
            parse_imu_to_camera(bad)


def test_events_written_in_two_messages_per_window_make_one_window(spin_log):
    with open_log(spin_log) as log:
        pipe = CompensationPipeline(log, CompensationConfig(methods=("none",), window_ms=20.0))
        results = list(pipe)
    assert [r.window.t_end_ns - T0 for r in results] == [20 * MS, 40 * MS, 60 * MS, 80 * MS]
    assert sum(len(r.window.events) for r in results) == pipe.sync.stats.events
    assert isinstance(results[0].window.events, Events)


@pytest.mark.parametrize("fmt", ["rosbag1", "rosbag2"])
def test_same_result_from_ros1_and_ros2_bags(spin_log, tmp_path, fmt):
    path = write_spin_log(tmp_path / ("spin.bag" if fmt == "rosbag1" else "spin_bag2"), fmt=fmt)
    ref, _ = run(spin_log, methods=("none", "nonlinear"))
    got, _ = run(path, methods=("none", "nonlinear"))
    assert [r.rows() for r in got] == [r.rows() for r in ref]


# -- reading in a second process ------------------------------------------------------------------
def _same_windows(a: list, b: list) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        wa, wb = ra.window, rb.window
        assert (wa.index, wa.t_start_ns, wa.t_end_ns, wa.segment) == (wb.index, wb.t_start_ns, wb.t_end_ns, wb.segment)
        for name in ("t_ns", "x", "y", "p"):
            assert np.array_equal(getattr(wa.events, name), getattr(wb.events, name))
        assert np.array_equal(wa.omega_imu, wb.omega_imu)
        # depth frames shared by consecutive windows are sent once by the reader process
        assert (wa.depth is None) == (wb.depth is None)
        if wa.depth is not None:
            assert wa.depth.t_ns == wb.depth.t_ns and np.array_equal(wa.depth.depth_m, wb.depth.depth_m)
        for m, (res, met) in ra.compensation.results.items():
            other, met_b = rb.compensation.results[m]
            assert np.array_equal(res.x, other.x) and met == met_b


def FORK(test):  # noqa: N802 - a decorator: run early (tests/conftest.py), and only where fork exists
    skip = pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="no fork here")
    return pytest.mark.fork_first(skip(test))


@pytest.fixture
def forked(monkeypatch):
    """The reader process even when earlier tests left threads in this process (Dask's)."""
    monkeypatch.setattr("evproc.pipeline.can_fork", lambda: True)


@FORK
def test_can_fork_refuses_threads_and_daemons():
    import threading

    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not can_fork()
    finally:
        stop.set()
        t.join()


@FORK
@pytest.mark.parametrize("slots", [16, 3])
def test_read_ahead_process_gives_the_same_windows_and_counters(tmp_path, forked, monkeypatch, slots):
    """With the depth images in shared slots too, even with the slots reused while this test
    still holds every window (the frames still held are copied out before a slot is given back)."""
    monkeypatch.setattr("evproc.reader_process.DEPTH_SLOTS", slots)
    path = write_spin_log(tmp_path / "gap.mcap", imu_gap_ms=(35.0, 52.0), labels=True)
    ahead, pipe_a = run(path, read_ahead_process=True)
    here, pipe_h = run(path, read_ahead_process=False)
    _same_windows([r for r in ahead if r.compensation], [r for r in here if r.compensation])
    depth_ns = [r.window.depth.t_ns for r in ahead if r.window.depth is not None]
    assert len(set(depth_ns)) < len(depth_ns)  # some windows share their depth frame
    assert len(set(depth_ns)) > slots or slots == 16  # with 3 slots, slots were reused
    from evproc.reader_process import _SharedDepthFrame

    assert all(isinstance(r.window.depth, _SharedDepthFrame) for r in ahead if r.window.depth is not None)
    assert [r.skipped for r in ahead] == [r.skipped for r in here] and pipe_a.stats.windows_skipped_imu_gap > 0
    sa, sh = pipe_a.summary(), pipe_h.summary()
    assert (sa.pop("reader_process"), sh.pop("reader_process")) == (True, False)
    assert sa == sh  # reader and sync counters came back from the reader process


@FORK
def test_depth_frames_held_past_their_shared_slot_are_copied_out(tmp_path, monkeypatch):
    """Windows kept by the consumer, their depth never touched while reading, 3 slots reused:
    every frame still reads as the log's (copied out of its slot before the slot was reused)."""
    from evproc.reader_process import _SharedDepthFrame, read_ahead
    from evproc.sync import Synchronizer

    monkeypatch.setattr("evproc.reader_process.DEPTH_SLOTS", 3)
    path = write_spin_log(tmp_path / "spin.mcap")
    with open_log(path) as L:
        pipe = CompensationPipeline(L, CompensationConfig(methods=("none",)), with_depth=True)
        kinds = pipe.setup.kinds
        assert "depth" in kinds
        ahead = list(read_ahead(L, kinds, Synchronizer(pipe.sync.p)))
        here = list(Synchronizer(pipe.sync.p).windows(L.iter_streams(kinds)))
    frames = {w.depth.t_ns: w.depth for w in ahead if w.depth is not None}
    assert len(frames) > 3 and all(isinstance(f, _SharedDepthFrame) for f in frames.values())
    assert len(here) == len(ahead)
    for a, b in zip(ahead, here, strict=True):
        assert (a.depth is None) == (b.depth is None)
        if a.depth is not None:
            assert a.depth.shape == b.depth.shape
            np.testing.assert_array_equal(a.depth.depth_m, b.depth.depth_m)


@FORK
@pytest.mark.parametrize("same", [True, False])
def test_an_early_reader_gives_the_windows_of_reading_here(tmp_path, same):
    """`EarlyReader` (started before the log is opened, it builds its own pipeline): the windows
    and counters of reading in this process; a reader whose pipeline reads other windows (here
    20 ms ones) is ended and the log read by `read_ahead` instead."""
    from evproc.reader_process import EarlyReader

    path = write_spin_log(tmp_path / "spin.mcap", labels=True)
    cfg = CompensationConfig(methods=("none", "nonlinear"))
    other = cfg if same else dataclasses.replace(cfg, window_ms=20.0)
    early = EarlyReader(path, None, lambda L: CompensationPipeline(L, other))
    try:
        with open_log(path) as log:
            pipe = CompensationPipeline(log, cfg)
            pipe.early_reader = early
            ahead = list(pipe)
            assert pipe.reader_process and early.taken and pipe.early_reader is None
            sa = pipe.summary()
    finally:
        early.close()
    assert not early.proc.is_alive()
    here, pipe_h = run(path, methods=("none", "nonlinear"), read_ahead_process=False)
    _same_windows([r for r in ahead if r.compensation], [r for r in here if r.compensation])
    sh = pipe_h.summary()
    assert (sa.pop("reader_process"), sh.pop("reader_process")) == (True, False)
    assert sa == sh


@FORK
def test_an_early_reader_not_used_is_ended(tmp_path):
    from evproc.reader_process import EarlyReader

    early = EarlyReader(tmp_path / "missing.mcap", None, lambda L: None)  # its opening fails too
    with pytest.raises(InputError, match="no such file"):
        open_log(tmp_path / "missing.mcap")
    early.close()
    assert not early.proc.is_alive() and early.proc.exitcode is not None


@FORK
def test_read_ahead_process_errors_are_raised_here(spin_log, monkeypatch, forked):
    import os

    from evproc.io.errors import DecodeError
    from evproc.io.reader import Log

    def broken(self, kinds, batches=False):
        yield from ()
        raise DecodeError("bad bytes in message 3", self.path)

    monkeypatch.setattr(Log, "iter_streams", broken)  # inherited by the forked reader
    with pytest.raises(DecodeError, match="bad bytes in message 3") as err:
        run(spin_log, read_ahead_process=True)
    assert err.value.path == str(spin_log)

    def dies(self, kinds, batches=False):
        yield from ()
        os._exit(7)

    monkeypatch.setattr(Log, "iter_streams", dies)
    with pytest.raises(InputError, match="reader process ended unexpectedly \\(exit code 7\\)"):
        run(spin_log, read_ahead_process=True)


@FORK
def test_read_ahead_process_dying_mid_message_is_an_error_not_a_hang(spin_log, monkeypatch, forked):
    import os

    from evproc import reader_process

    real_write = reader_process._write_all
    sent = {"n": 0}

    def half_write(fd, parts):  # the reader is killed half-way through its second message
        sent["n"] += 1
        if sent["n"] == 2:
            data = b"".join(bytes(p) for p in parts)
            os.write(fd, data[: len(data) // 2])
            os._exit(9)
        return real_write(fd, parts)

    monkeypatch.setattr(reader_process, "_write_all", half_write)
    with pytest.raises(InputError, match="reader process ended unexpectedly \\(exit code 9\\)"):
        run(spin_log, read_ahead_process=True)


@FORK
def test_read_ahead_process_log_records_reach_this_process(spin_log, monkeypatch, caplog, forked):
    import logging

    from evproc.io.reader import Log

    real = Log.iter_streams

    def chatty(self, kinds, batches=False):
        logging.getLogger("evproc.io.reader").warning("reader says %d", 42)
        yield from real(self, kinds, batches)

    monkeypatch.setattr(Log, "iter_streams", chatty)
    with caplog.at_level(logging.WARNING):
        results, _ = run(spin_log, read_ahead_process=True)
    assert len(results) == STILL + SPIN
    assert [r.getMessage() for r in caplog.records if r.name == "evproc.io.reader"] == ["reader says 42"]


@FORK
def test_read_ahead_process_works_with_fd_numbers_above_1024(spin_log, forked):
    """select() cannot watch fd numbers >= 1024; the pipe is watched with poll."""
    import os
    import resource

    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 1200:
        pytest.skip(f"open-file limit {soft} < 1200")
    held = [os.open(os.devnull, os.O_RDONLY) for _ in range(1100)]
    try:
        results, _ = run(spin_log, read_ahead_process=True)
    finally:
        for fd in held:
            os.close(fd)
    assert len(results) == STILL + SPIN


@FORK
def test_read_ahead_process_does_not_repeat_the_warnings_of_opening(tmp_path, caplog, forked):
    import logging

    path = write_spin_log(tmp_path / "cut.mcap")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.8)])  # no summary: opened by scanning, with a warning
    counts = []
    for ahead in (True, False):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            results, pipe = run(path, read_ahead_process=ahead)
        assert pipe.reader_process is ahead and 0 < len(results) < STILL + SPIN
        counts.append(sum("damaged MCAP file" in r.getMessage() for r in caplog.records))
    assert counts == [1, 1]


def test_shared_pass_of_compensation_pipelines_gives_each_its_own_results(spin_log):
    settings = [{"eta": 1.0}, {"eta": 1.3}, {"imu_mode": "integrate"}]  # the same streams and windows
    alone = [run(spin_log, **s) for s in settings]
    with open_log(spin_log) as L:
        pipes = [CompensationPipeline(L, CompensationConfig(**s)) for s in settings]
        got: list[list] = [[] for _ in pipes]
        shared = SharedPass(pipes)
        for i, res in shared:
            got[i].append(res)
    assert shared.errors == {}
    for k, (results, pipe) in enumerate(alone):
        _same_windows(got[k], results)
        assert [r.rows() for r in got[k]] == [r.rows() for r in results]
        assert pipes[k].summary()["sync"] == pipe.summary()["sync"] and pipes[k].stats == pipe.stats
    # the settings differ where they should: η moves the nonlinear density only
    d = [[row["density"] for r in res for row in r.rows() if row["method"] == "nonlinear"] for res in got[:2]]
    assert d[0] != d[1]


def test_poses_without_velocity_get_it_from_consecutive_poses(tmp_path):
    """A log whose pose stream is `geometry_msgs/PoseStamped` (written by rosbags, 200 Hz, the UAV
    flying +y at 3 m/s): each window's speed is the finite difference of the poses around its end
    (NaN before: the adaptive threshold's speed term and the collision test took 0)."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Rosbag2Writer

    from evproc.io import messages
    from evproc.io.typestore import ros2_typestore
    from tests.synthetic_logs import CAMERA, T0

    store = ros2_typestore()
    P, Pose, Point, Quat = (store.types[f"geometry_msgs/msg/{n}"] for n in ("PoseStamped", "Pose", "Point", "Quaternion"))
    path = tmp_path / "pose_bag"
    rng = np.random.default_rng(3)
    with Rosbag2Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}

        def put(topic, msgtype, msg, t_ns):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            w.write(conns[topic], t_ns, bytes(store.serialize_cdr(msg, msgtype)))

        put("/dvs/camera_info", "sensor_msgs/msg/CameraInfo", messages.camera_to_msg(store, T0, CAMERA), T0)
        for k in range(0, 101):
            t = T0 + k * 5 * MS
            pose = Pose(position=Point(x=0.0, y=3.0 * k * 5e-3, z=1.0), orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0))
            put("/pose", "geometry_msgs/msg/PoseStamped", P(header=messages.header(store, t, "world"), pose=pose), t)
        E, T = store.types["dvs_msgs/msg/Event"], store.types["builtin_interfaces/msg/Time"]
        for k in range(1, 41):
            stamp = T0 + k * 10 * MS
            ts = np.sort(rng.integers(stamp - 10 * MS, stamp, 50))
            evs = [E(x=int(rng.integers(0, CAMERA.width)), y=int(rng.integers(0, CAMERA.height)),
                     ts=T(sec=int(t) // 10**9, nanosec=int(t) % 10**9), polarity=True) for t in ts]
            msg = store.types["dvs_msgs/msg/EventArray"](header=messages.header(store, stamp, "dvs_optical"),
                                                           height=CAMERA.height, width=CAMERA.width, events=evs)
            put("/dvs/events", "dvs_msgs/msg/EventArray", msg, stamp)
    with open_log(path) as log:
        assert log.streams["odometry"] == "/pose"
        pipe = CompensationPipeline(log, CompensationConfig(methods=("none",), read_ahead_process=False))
        results = list(pipe)
    assert len(results) >= 30
    assert all(r.speed_m_s == pytest.approx(3.0, rel=1e-6) for r in results[1:-1])
