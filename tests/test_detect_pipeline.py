"""The detection pipeline: log → compensation → detection, 3D, tracking, scoring, on a small
synthetic log with a known moving ball."""

from __future__ import annotations

import dataclasses

from pathlib import Path

import numpy as np
import pytest

from evproc.bench.detection import sphere_depth_image
from evproc.config import CompensationConfig, DetectionConfig, ThresholdConfig
from evproc.errors import UsageError
from evproc.io.reader import open_log
from evproc.io.writer import LogWriter
from evproc.pipeline import R_CAM_FLU, DetectionPipeline, SharedPass, build_setup
from evproc.types import (
    CameraModel,
    DepthFrame,
    Events,
    ImuSample,
    Obstacle,
    ObstacleSet,
    Odometry,
    Transform,
)

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000
W, H = 240, 180
K = np.array([[200.0, 0.0, 119.5], [0.0, 200.0, 89.5], [0.0, 0.0, 1.0]])
CAM = CameraModel(W, H, K, np.zeros(5), "plumb_bob", "dvs_optical")
DEPTH_CAM = CameraModel(W, H, K, np.zeros(5), "plumb_bob", "depth_optical")
R_BASE_OPTICAL = R_CAM_FLU.T  # optical frame in base_link (camera looks along base x)
T_BASE_CAM = np.array([0.1, 0.0, 0.0])
N_WIN = 8
BALL_R_M = 0.2
BALL_Z_M = 4.0
BALL_X0_M, BALL_VX_M_S = -0.8, 16.0  # in C: 8 px per 10 ms window at 4 m (radius 10 px)


def ball_cam(t_ns: int | np.ndarray) -> np.ndarray:
    """Ball centre in C at `t_ns` (moving right at 16 m/s, 4 m ahead)."""
    s = (np.asarray(t_ns, dtype=np.int64) - T0) * 1e-9
    return np.stack(np.broadcast_arrays(BALL_X0_M + BALL_VX_M_S * s, 0.0, BALL_Z_M), axis=-1)


def ball_world(t_ns: int) -> np.ndarray:
    return R_BASE_OPTICAL @ ball_cam(t_ns) + T_BASE_CAM  # body = world (still UAV at the origin)


def write_ball_log(path: Path, *, labels: bool = True, imu: bool = True, depth: bool = True,
                   seed: int = 0, odometry: bool = True, depth_transform: bool = True,
                   depth_cropped_every: int = 0) -> Path:
    """`N_WIN` windows of 10 ms: a still camera over a static texture (3,000 events/window on
    1,500 fixed pixels, uniform in time) and a ball (3,000 events/window on its disc at their time).
    1 kHz zero-rate IMU, depth of the ball before a 15 m wall every 10 ms, still odometry,
    obstacles and event labels (ball = id 3). `odometry`, `depth_transform`: leave out the
    odometry messages, the depth camera's transform in /tf_static; `depth_cropped_every` n: every
    n-th depth frame 2 px smaller than its calibration (from the n-th on)."""
    rng = np.random.default_rng(seed)
    tex_x = rng.integers(0, W, 1500)
    tex_y = rng.integers(0, H, 1500)
    items: list[tuple[int, int, str, object]] = []
    for k in range(N_WIN):
        t_lo = T0 + k * 10 * MS
        nb, nd = 3000, 3000
        tb = rng.integers(t_lo, t_lo + 10 * MS, nb)
        j = rng.integers(0, tex_x.size, nb)
        td = rng.integers(t_lo, t_lo + 10 * MS, nd)
        c = ball_cam(td)
        r_px = K[0, 0] * BALL_R_M / BALL_Z_M
        rr = r_px * np.sqrt(rng.uniform(0, 1, nd))
        phi = rng.uniform(0, 2 * np.pi, nd)
        dx = K[0, 2] + K[0, 0] * c[:, 0] / c[:, 2] + rr * np.cos(phi)
        dy = K[1, 2] + K[1, 1] * c[:, 1] / c[:, 2] + rr * np.sin(phi)
        x = np.concatenate([tex_x[j], np.clip(np.rint(dx), 0, W - 1).astype(np.int64)])
        y = np.concatenate([tex_y[j], np.clip(np.rint(dy), 0, H - 1).astype(np.int64)])
        t = np.concatenate([tb, td])
        lab = np.concatenate([np.zeros(nb, np.uint16), np.full(nd, 3, np.uint16)])
        if k == 0:
            t[0] = T0
        order = np.argsort(t, kind="stable")
        ev = Events(t[order].astype(np.int64), x[order].astype(np.uint16), y[order].astype(np.uint16),
                    np.where(rng.random(t.size) < 0.5, 1, -1).astype(np.int8))
        items.append((t_lo + 10 * MS, 5, "events", (ev, lab[order])))
    end = T0 + N_WIN * 10 * MS
    if imu:
        for t in range(T0 - 20 * MS, end + 20 * MS + 1, MS):
            items.append((t, 1, "imu", ImuSample(t, "imu_link", np.zeros(3), np.array([0.0, 0.0, 9.81]))))
    if depth:
        for i, t in enumerate(range(T0, end + 20 * MS, 10 * MS)):
            d = sphere_depth_image(K, W, H, ball_cam(t), BALL_R_M)
            if depth_cropped_every and i % depth_cropped_every == depth_cropped_every - 1:
                d = np.ascontiguousarray(d[1:-1, 1:-1])
            items.append((t, 2, "depth", DepthFrame(t, "depth_optical", d)))
    for t in range(T0 - 20 * MS, end + 20 * MS + 1, 5 * MS):
        if odometry:
            items.append((t, 3, "odom", Odometry(t, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))))
        items.append((t, 4, "obs", ObstacleSet(t, (Obstacle(3, ball_world(t), BALL_R_M),))))
    with LogWriter(path, "mcap") as wr:
        wr.write_tf_static(T0 - 30 * MS, [
            Transform("base_link", "dvs_optical", R_BASE_OPTICAL, T_BASE_CAM),
            *([Transform("base_link", "depth_optical", R_BASE_OPTICAL, T_BASE_CAM)] if depth_transform else []),
            Transform("base_link", "imu_link", np.eye(3), np.zeros(3)),
        ])
        wr.write_camera_info("/dvs/camera_info", T0 - 30 * MS, CAM)
        if depth:
            wr.write_camera_info("/camera/depth/camera_info", T0 - 30 * MS, DEPTH_CAM)
        for t, _, kind, item in sorted(items, key=lambda i: (i[0], i[1])):
            if kind == "events":
                ev, lab = item  # type: ignore[misc]
                wr.write_events("/dvs/events", t, "dvs_optical", W, H, ev)
                if labels:
                    wr.write_labels("/ground_truth/event_labels", t, "dvs_optical", lab)
            elif kind == "imu":
                wr.write_imu("/dvs/imu", item)  # type: ignore[arg-type]
            elif kind == "depth":
                wr.write_depth("/camera/depth/image_rect_raw", item)  # type: ignore[arg-type]
            elif kind == "odom":
                wr.write_odometry("/ground_truth/odometry", item)  # type: ignore[arg-type]
            elif labels:
                wr.write_obstacles("/ground_truth/obstacles", item)  # type: ignore[arg-type]
    return path


@pytest.fixture(scope="module")
def ball_log(tmp_path_factory) -> Path:
    return write_ball_log(tmp_path_factory.mktemp("det") / "ball.mcap")


def run(path: Path, method: str = "nonlinear", **det) -> tuple[list, DetectionPipeline]:
    with open_log(path) as L:
        pipe = DetectionPipeline(L, CompensationConfig(), DetectionConfig(**det), method)
        return list(pipe), pipe


def test_detects_locates_and_tracks_the_ball(ball_log):
    results, pipe = run(ball_log)
    assert len(results) == N_WIN and pipe.method == "nonlinear" and pipe.ground_truth
    for r in results[1:]:
        wp = r.perception
        t = r.compensation.window.t_end_ns
        c = ball_cam(t)
        u, v = K[0, 2] + K[0, 0] * c[0] / c[2], K[1, 2] + K[1, 1] * c[1] / c[2]
        near = [d for d in wp.result.detections if abs(d.cx_px - u) < 15 and abs(d.cy_px - v) < 15]
        assert near, f"window {r.compensation.window.index}: no detection near ({u:.0f}, {v:.0f})"
        assert len(wp.result.detections) == 1  # the static texture makes none
        loc = wp.located[0]
        assert loc is not None and np.linalg.norm(loc.p_world_m - ball_world(t)) < 0.3
        assert r.p_world_cam == pytest.approx(T_BASE_CAM)
    last = results[-1].perception
    assert [s.track_id for s in last.tracks] == [1]
    tr = last.tracks[0]
    assert np.linalg.norm(tr.position_m - ball_world(results[-1].compensation.window.t_end_ns)) < 0.3
    # the ball moves along -y in W (camera x = -base y) at 16 m/s
    assert tr.velocity_m_s[1] == pytest.approx(-16.0, abs=4.0)
    st = pipe.stats
    assert st.tracks_born == 1 and st.tracks_died == 0 and st.windows_without_depth == 0
    assert st.windows_scored == N_WIN and st.detections_3d == st.detections


def test_scores_against_ground_truth(ball_log):
    _, pipe = run(ball_log)
    m = pipe.metrics()
    assert m is not None
    assert m["object"]["precision"] == 1.0 and m["object"]["recall"] >= 7 / 8
    assert m["event"]["precision"] > 0.9 and 0.05 < m["event"]["recall"] < 0.5  # the leading part
    assert m["position_error_m"]["median"] < 0.3
    assert m["first_detection_range_m"] == pytest.approx(4.0, abs=0.5)
    assert m["windows"] == N_WIN


def test_windows_without_a_pose_have_no_collision_test(ball_log):
    """Windows whose pose is missing (a gap in the odometry) keep their tracks coasting but test no
    collision: t* and the miss distance NaN, no flag (the origin of W stood in for the UAV; here
    the UAV sits at the origin, so it gave the same numbers as the pose)."""
    import math

    with open_log(ball_log) as L:
        pipe = DetectionPipeline(L, CompensationConfig(read_ahead_process=False), DetectionConfig(), "nonlinear")
        inner = pipe.compensation

        class Gap:  # the last three windows lose their pose
            def __getattr__(self, name):
                return getattr(inner, name)

            def __iter__(self):
                for res in inner:
                    if res.window.index >= N_WIN - 3:
                        res = dataclasses.replace(res, window=dataclasses.replace(res.window, odometry=None))
                    yield res

        pipe.compensation = Gap()
        results = list(pipe)
    before, gap = results[N_WIN - 4].perception, [r.perception for r in results[N_WIN - 3:]]
    assert before.tracks and all(math.isfinite(c.t_closest_s) for c in before.collisions)
    assert all(o.tracks for o in gap)  # coasting
    for o in gap:
        assert all(math.isnan(c.t_closest_s) and math.isnan(c.miss_distance_m) and not c.collision
                   for c in o.collisions)
        assert all(loc is None for loc in o.located)
    assert pipe.stats.windows_without_pose == 3


def test_windows_with_a_pose_but_no_uav_velocity_have_no_collision_test(ball_log):
    """A pose without a velocity (one PoseStamped sample extrapolated, a non-finite twist dropped)
    was tested as a hovering UAV (velocity 0): a UAV flying at 5 m/s at a slow ball 4 m ahead got
    t* 3.00 s, miss 2.50 m, no flag, for 0.73 s, 0 m, a flag (review). Now there is no test there
    (t* and the miss NaN, no flag) and it is counted; the tracks and their 3D are kept."""
    import math

    with open_log(ball_log) as L:
        pipe = DetectionPipeline(L, CompensationConfig(read_ahead_process=False), DetectionConfig(), "nonlinear")
        inner = pipe.compensation

        class NoVelocity:  # the last three windows' poses lose their velocity
            def __getattr__(self, name):
                return getattr(inner, name)

            def __iter__(self):
                for res in inner:
                    w = res.window
                    if w.index >= N_WIN - 3:
                        w = dataclasses.replace(w, odometry=dataclasses.replace(w.odometry, v_world_m_s=None))
                        res = dataclasses.replace(res, window=w)
                    yield res

        pipe.compensation = NoVelocity()
        results = list(pipe)
    before, late = results[N_WIN - 4].perception, [r.perception for r in results[N_WIN - 3:]]
    assert before.tracks and all(math.isfinite(c.t_closest_s) for c in before.collisions)
    for o in late:
        assert o.tracks and any(loc is not None for loc in o.located)
        assert all(math.isnan(c.t_closest_s) and math.isnan(c.miss_distance_m) and not c.collision
                   for c in o.collisions)
    assert pipe.stats.windows_without_uav_velocity == 3 and pipe.stats.windows_without_pose == 0


def test_windows_not_compensated_are_scored_as_missed(ball_log):
    """Windows with an IMU gap (not compensated, so not detected in) were left out of the scoring:
    the ball present there was not missed, and a log with gaps scored a higher recall than one
    without (review: 0.985 for 0.742). Now they count: the ball is present in as many windows as
    without the gaps, and missed in those."""
    def metrics(gap_every):
        with open_log(ball_log) as L:
            pipe = DetectionPipeline(L, CompensationConfig(read_ahead_process=False), DetectionConfig(), "nonlinear")
            inner = pipe.compensation

            class Gaps:
                def __getattr__(self, name):
                    return getattr(inner, name)

                def __iter__(self):
                    for res in inner:
                        if gap_every and res.window.index % gap_every == gap_every - 1:
                            res = dataclasses.replace(res, compensation=None)
                        yield res

            pipe.compensation = Gaps()
            results = list(pipe)
            return pipe.metrics(), pipe.stats, results

    whole, _, _ = metrics(0)
    gaps, st, results = metrics(4)
    n_gaps = N_WIN // 4
    assert st.windows_scored == N_WIN and st.windows_detected == N_WIN - n_gaps
    assert gaps["windows"] == whole["windows"] == N_WIN
    assert gaps["object"]["present"] == whole["object"]["present"] > 0
    assert whole["object"]["detected"] - gaps["object"]["detected"] >= n_gaps - 1
    assert all(r.score is not None and r.perception is None for r in results if r.compensation.window.index % 4 == 3)


def test_depth_is_registered_only_for_detection_when_the_method_does_not_use_it(ball_log):
    with open_log(ball_log) as L:
        s = build_setup(L, CompensationConfig(methods=("nonlinear",)), with_depth=True, odometry=True,
                        ground_truth=True)
        assert s.depth is not None and s.calibration.depth is None
        assert {"depth", "odometry", "event_labels", "obstacles"} <= s.kinds
        s = build_setup(L, CompensationConfig(methods=("rigid",)))
        assert s.calibration.depth is s.depth is not None
        s = build_setup(L, CompensationConfig(methods=("nonlinear",)))
        assert s.depth is None and "event_labels" not in s.kinds


def test_without_labels_no_scoring_and_without_depth_no_tracks(tmp_path):
    log = write_ball_log(tmp_path / "bare.mcap", labels=False, depth=False)
    results, pipe = run(log)
    assert pipe.metrics() is None and not pipe.ground_truth
    assert sum(len(r.perception.result.detections) for r in results) >= N_WIN - 1  # 2D still
    assert all(not r.perception.tracks for r in results)
    assert pipe.stats.windows_without_depth == N_WIN
    notes = pipe.summary()["notes"]
    assert any("no depth stream" in n for n in notes) and any("no ground truth" in n for n in notes)


def test_without_imu_falls_back_to_none(tmp_path):
    log = write_ball_log(tmp_path / "noimu.mcap", imu=False)
    results, pipe = run(log, method="rigid")
    assert pipe.method == "none"
    assert pipe.summary()["skipped_methods"] == {"rigid": "no IMU stream in the log"}
    assert results[-1].perception.tracks  # a still camera needs no compensation


def test_bad_method_names(ball_log):
    with open_log(ball_log) as L:
        with pytest.raises(UsageError, match="compensation method"):
            DetectionPipeline(L, CompensationConfig(), DetectionConfig(), "magic")
        cfg = DetectionConfig()
        cfg.threshold.method = "otsu"
        with pytest.raises(UsageError, match="threshold method"):
            DetectionPipeline(L, CompensationConfig(), cfg, "none")


def test_depth_cue_says_when_it_compared_nothing(ball_log):
    from evproc.config import DepthCueConfig

    _, pipe = run(ball_log, depth_cue=DepthCueConfig(enabled=True, baseline_ms=1000.0))  # 100 ms of log
    assert pipe.stats.depth_cue_frames == 0 and pipe.stats.detections_depth_cue == 0
    assert any("depth cue: no two depth frames 500-1500 ms apart" in n for n in pipe.summary()["notes"])
    _, pipe = run(ball_log, depth_cue=DepthCueConfig(enabled=True))
    assert pipe.stats.depth_cue_frames >= 3
    assert not any(n.startswith("depth cue") for n in pipe.summary()["notes"])


def test_depth_cue_without_depth_says_so(tmp_path):
    from evproc.config import DepthCueConfig

    log = write_ball_log(tmp_path / "nodepth.mcap", depth=False)
    _, pipe = run(log, depth_cue=DepthCueConfig(enabled=True))
    assert pipe.depth_cue is None
    assert any("depth cue: needs a usable depth stream and odometry" in n for n in pipe.summary()["notes"])
    assert pipe.summary()["depth_cue"] == "not usable"
    assert run(log)[1].summary()["depth_cue"] == "off"
    assert run(write_ball_log(tmp_path / "ball.mcap"), depth_cue=DepthCueConfig(enabled=True))[1].summary()["depth_cue"] == "on"


def test_depth_cue_keeps_its_history_through_windows_skipped_for_an_imu_gap(ball_log):
    """Windows not compensated (every one here: a 0.5 ms gap limit on a 1 kHz IMU) detect
    nothing, but their depth frames still enter the cue, which needs no IMU."""
    from evproc.config import DepthCueConfig

    with open_log(ball_log) as L:
        pipe = DetectionPipeline(L, CompensationConfig(imu_max_gap_ms=0.5),
                                 DetectionConfig(depth_cue=DepthCueConfig(enabled=True)), "nonlinear")
        results = list(pipe)
    assert all(r.perception is None for r in results) and pipe.stats.windows_detected == 0
    assert pipe.stats.depth_cue_frames >= 3  # compared, although no window was detected


def _cue_pipeline(L, read_ahead_process: bool) -> DetectionPipeline:
    from evproc.config import DepthCueConfig

    return DetectionPipeline(L, CompensationConfig(read_ahead_process=read_ahead_process),
                             DetectionConfig(depth_cue=DepthCueConfig(enabled=True)), "nonlinear")


def _cue_outputs(results: list) -> list:
    return [(r.perception.result.detections, [None if loc is None else loc.p_world_m.tolist()
                                              for loc in r.perception.located]) for r in results]


@pytest.mark.fork_first
def test_depth_cue_shares_its_frames_with_the_reader_process(ball_log):
    """With a reader process, every other new depth frame is compared there and comes with its
    regions (`DetectionPipeline._cue_in_reader`), the others here: the same detections, 3D and
    counts as reading here, with part of the comparisons made here."""
    with open_log(ball_log) as L:
        here = _cue_pipeline(L, read_ahead_process=False)
        expected = _cue_outputs(list(here))
    with open_log(ball_log) as L:
        split = _cue_pipeline(L, read_ahead_process=True)
        got = _cue_outputs(list(split))
    assert split.compensation.reader_process
    assert split.stats.detections_depth_cue == here.stats.detections_depth_cue >= 1
    assert got == expected
    assert split.stats.depth_cue_frames == here.stats.depth_cue_frames == here.depth_cue.frames_compared >= 3
    assert 0 < split.depth_cue.frames_compared < split.stats.depth_cue_frames  # the rest: there
    assert split.stats.depth_cue_frames_in_reader == split.stats.depth_cue_frames - split.depth_cue.frames_compared
    assert here.stats.depth_cue_frames_in_reader == 0


def test_depth_cue_in_the_reader_skips_depth_frames_of_the_wrong_size(tmp_path):
    """The reader's share of the cue (`_cue_in_reader`) leaves alone the depth frames the
    iteration drops for their size (`CompensationPipeline.depth_fits`), and the split run gives
    what one process gives."""
    log = write_ball_log(tmp_path / "crop.mcap", depth_cropped_every=3)
    with open_log(log) as L:
        pipe = _cue_pipeline(L, read_ahead_process=False)
        windows = list(pipe.compensation.synchronised())
        bad = [w for w in windows if w.depth is not None and not pipe.compensation.depth_fits(w)]
        good = [w for w in windows if w.depth is not None and pipe.compensation.depth_fits(w)]
        assert bad and good
        assert all(pipe._cue_in_reader(w) is None for w in bad)
        assert all(pipe._cue_in_reader(w) is not None for w in good)
    outcomes = []
    for reader in (False, True):
        with open_log(log) as L:
            p = _cue_pipeline(L, read_ahead_process=reader)
            outcomes.append((_cue_outputs(list(p)), p.stats.depth_cue_frames, p.compensation.stats.depth_frames_bad_size))
    assert outcomes[0] == outcomes[1] and outcomes[0][2] >= 1


def test_depth_cue_regions_made_with_other_settings_are_not_used(ball_log):
    """A window whose reader-made regions carry another key (a read shared by pipelines with other
    settings) is compared here as if it had none."""
    with open_log(ball_log) as L:
        here = _cue_pipeline(L, read_ahead_process=False)
        expected = _cue_outputs(list(here))
        windows = list(_cue_pipeline(L, read_ahead_process=False).compensation.synchronised())
        other = _cue_pipeline(L, read_ahead_process=False)
        other.compensation.source = iter([dataclasses.replace(w, from_reader=("depth_cue", ("other",), [], 7))
                                          for w in windows])
        assert _cue_outputs(list(other)) == expected
    assert other.stats.depth_cue_frames == here.stats.depth_cue_frames


def test_batch_windows_with_a_last_batch_of_one_event(ball_log):
    """`batch_events` leaving one event for the last window (t_start = t_end): the run completes."""
    with open_log(ball_log) as L:
        n_events = L.count_events()
        pipe = DetectionPipeline(L, CompensationConfig(batch_events=n_events - 1), DetectionConfig(), "nonlinear")
        results = list(pipe)
    last = results[-1].compensation.window
    assert len(results) == 2 and len(last.events) == 1 and last.t_start_ns == last.t_end_ns
    assert results[-1].perception is not None and results[-1].perception.result.detections == []
    assert pipe.metrics()["windows"] == 2


# ---------------------------------------------------------------- one read, several pipelines


def _outcome(results: list) -> list:
    """What a pass gives per window: the detections' rectangles, 3D and tracks."""
    out = []
    for r in results:
        wp = r.perception
        out.append(None if wp is None else (
            [(d.cx_px, d.cy_px, d.width_px, d.height_px, d.area_px) for d in wp.result.detections],
            [None if loc is None else tuple(loc.p_world_m) for loc in wp.located],
            [(s.track_id, tuple(s.position_m), tuple(s.velocity_m_s)) for s in wp.tracks]))
    return out


@pytest.mark.parametrize("reader_process", [True, False])
def test_shared_pass_gives_each_pipeline_its_own_results(ball_log, reader_process):
    settings = [("nonlinear", "adaptive"), ("none", "fixed"), ("rigid", "falanga"), ("linear", "adaptive")]
    comp = CompensationConfig(read_ahead_process=reader_process)
    alone = []
    for method, th in settings:
        results, pipe = run(ball_log, method, threshold=ThresholdConfig(method=th))
        alone.append((_outcome(results), pipe.metrics(), pipe.summary()))
    with open_log(ball_log) as L:
        pipes = [DetectionPipeline(L, comp, DetectionConfig(threshold=ThresholdConfig(method=th)), method)
                 for method, th in settings]
        shared = SharedPass(pipes)
        got: list[list] = [[] for _ in pipes]
        order = []
        for i, res in shared:
            got[i].append(res)
            order.append(i)
        assert shared.errors == {}
    assert order == [0, 1, 2, 3] * N_WIN  # window by window, pipeline by pipeline
    for k, pipe in enumerate(pipes):
        outcome, metrics, summary = alone[k]
        assert _outcome(got[k]) == outcome and pipe.metrics() == metrics
        mine = pipe.summary()
        assert mine["sync"] == summary["sync"] and mine["pipeline"] == summary["pipeline"]  # the shared read's counters
        assert mine["reader"] == summary["reader"] and mine["detection"] == summary["detection"]
    assert any(a[0] != alone[0][0] for a in alone[1:])  # the settings differ in what they find


@pytest.mark.fork_first
def test_shared_pass_with_the_depth_cue_and_a_reader_process(ball_log):
    """Two cue pipelines with different cue settings on one read with a reader process: each gets
    the detections and 3D of its own run alone in one process (the reader's regions are made with
    the first pipeline's settings; the other compares every frame itself)."""
    from evproc.config import DepthCueConfig

    cues = [DepthCueConfig(enabled=True), DepthCueConfig(enabled=True, min_area_px=100_000)]  # the second: none
    alone = []
    for cue in cues:
        with open_log(ball_log) as L:
            pipe = DetectionPipeline(L, CompensationConfig(read_ahead_process=False),
                                     DetectionConfig(depth_cue=cue), "nonlinear")
            alone.append((_cue_outputs(list(pipe)), pipe.stats.depth_cue_frames, pipe.stats.detections_depth_cue))
    with open_log(ball_log) as L:
        pipes = [DetectionPipeline(L, CompensationConfig(read_ahead_process=True), DetectionConfig(depth_cue=cue),
                                   "nonlinear") for cue in cues]
        shared = SharedPass(pipes)
        got: list[list] = [[] for _ in pipes]
        for i, res in shared:
            got[i].append(res)
        assert shared.errors == {}
    assert pipes[0].compensation.reader_process
    for k, pipe in enumerate(pipes):
        assert _cue_outputs(got[k]) == alone[k][0] and pipe.stats.depth_cue_frames == alone[k][1] >= 3
        assert pipe.stats.detections_depth_cue == alone[k][2]
    assert alone[0][2] >= 1 and alone[1][2] == 0  # the settings differ in what the cue finds
    # the first pipeline's cue runs in part in the reader, the second's all here
    assert 0 < pipes[0].depth_cue.frames_compared < alone[0][1] and pipes[1].depth_cue.frames_compared == alone[1][1]


def test_shared_pass_drops_a_failing_pipeline_and_keeps_the_others(ball_log, monkeypatch):
    from evproc import tracking

    with open_log(ball_log) as L:
        pipes = [DetectionPipeline(L, CompensationConfig(), DetectionConfig(), m) for m in ("nonlinear", "linear")]
        real = tracking.Perception.process
        calls = {"n": 0}

        def failing(self, **kw):  # the first pipeline's perception fails at its third window
            if self is pipes[0].perception:
                calls["n"] += 1
                if calls["n"] == 3:
                    raise ValueError("boom")
            return real(self, **kw)

        monkeypatch.setattr(tracking.Perception, "process", failing)
        shared = SharedPass(pipes)
        got = [i for i, _ in shared]
    assert got.count(0) == 2 and got.count(1) == N_WIN
    assert isinstance(shared.errors[0], ValueError) and 1 not in shared.errors
    _, alone = run(ball_log, "linear")
    assert pipes[1].stats.windows_detected == N_WIN and pipes[1].metrics() == alone.metrics()


def test_shared_pass_refuses_pipelines_that_read_other_windows_and_windows_are_read_only(ball_log):
    with open_log(ball_log) as L:
        a = DetectionPipeline(L, CompensationConfig(), DetectionConfig(), "nonlinear")
        b = DetectionPipeline(L, CompensationConfig(window_ms=5.0), DetectionConfig(), "nonlinear")
        with pytest.raises(UsageError, match="same log"):
            SharedPass([a, b])
        c = DetectionPipeline(L, CompensationConfig(read_ahead_process=False), DetectionConfig(), "nonlinear")
        with pytest.raises(UsageError, match="same log"):  # read differently: its summary says so
            SharedPass([a, c])
        with pytest.raises(UsageError):
            SharedPass([])
        _, res = next(iter(SharedPass([a])))
        w = res.compensation.window
        with pytest.raises(ValueError, match="read-only"):
            w.events.t_ns[0] = 0  # a pipeline must not change a window the others get too


def test_shared_pass_stops_reading_when_every_pipeline_failed(ball_log, monkeypatch):
    from evproc import tracking
    from evproc.pipeline import CompensationPipeline

    read = []
    real_read = CompensationPipeline.synchronised

    def counted(self):
        for w in real_read(self):
            read.append(w.index)
            yield w

    def failing(self, **kw):
        raise ValueError("boom")

    monkeypatch.setattr(CompensationPipeline, "synchronised", counted)
    monkeypatch.setattr(tracking.Perception, "process", failing)
    with open_log(ball_log) as L:
        shared = SharedPass([DetectionPipeline(L, CompensationConfig(), DetectionConfig(), m) for m in ("none", "linear")])
        assert list(shared) == []
    assert set(shared.errors) == {0, 1} and read == [0]  # nothing read after the failures


def test_tracks_miss_the_windows_skipped_for_an_imu_gap(ball_log):
    """Windows not compensated (an IMU gap) detect nothing, and the tracks miss them: a track
    confirmed before a gap of 5 windows dies in it (it outlived any gap before)."""
    with open_log(ball_log) as L:
        pipe = DetectionPipeline(L, CompensationConfig(read_ahead_process=False), DetectionConfig(), "nonlinear")
        inner = pipe.compensation

        class Gap:  # windows 3.. are skipped for an IMU gap
            def __getattr__(self, name):
                return getattr(inner, name)

            def __iter__(self):
                for res in inner:
                    if res.window.index >= 3:
                        res = dataclasses.replace(res, compensation=None, skipped="imu gap")
                    yield res

        pipe.compensation = Gap()
        results = list(pipe)
    assert [s.track_id for s in results[2].perception.tracks] == [1]
    assert all(r.perception is None for r in results[3:]) and len(results) == N_WIN
    assert pipe.stats.tracks_born == 1 and pipe.stats.tracks_died == 1
