"""The one place that joins reading with computing: log → synchronised windows → compensation per
method → per-window results (SPEC §3, §4). Used by `evproc compensate`, the η/γ sweep and the later
detection and report stages.

`CompensationPipeline(log, cfg)` resolves the calibration from the log (camera model, `R_CI` from
/tf_static or the `imu_to_camera` override, the camera's pose in the body frame for the velocity,
the depth camera's registration), decides which streams to read and which methods can run, and
yields one `WindowResult` per window in a stream. What it had to skip or degrade is counted in
`.stats` and listed in `.summary()`.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from evproc.compensation import (
    METHODS,
    Calibration,
    Compensator,
    DepthRegistration,
    WarpModel,
    WindowCompensation,
    density_rows,
)
from evproc.config import CompensationConfig, DetectionConfig
from evproc.depth_cue import ApproachRegion, DepthMotionCue, DepthPose, advanced_points, to_detection
from evproc.detection import THRESHOLD_METHODS, Detection
from evproc.errors import InputError, StreamMissingError, UsageError
from evproc.geometry import norm, plumb_bob, row_norms, so3_exp
from evproc.metrics import GroundTruthScorer, WindowScore
from evproc.reader_process import EarlyReader, can_fork, read_ahead
from evproc.sync import DEPTH_MAX_AHEAD_NS, Synchronizer, SyncParams, Window
from evproc.tracking import (
    NO_COLLISION_TEST,
    Located,
    Perception,
    TrackState,
    WindowPerception,
    depth_on_undistorted_grid,
    locate_points,
    raw_pixel_map,
)
from evproc.types import LABEL_MISSING, LABEL_STATIC, Odometry

if TYPE_CHECKING:
    from evproc.io.reader import Log, TfTree
    from evproc.types import Transform

log = logging.getLogger(__name__)

R_CAM_FLU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
"""`R_CI` of an IMU with REP 103 body axes (x forward, y left, z up) and a forward-looking camera."""
IMU_TO_CAMERA_PRESETS = {"identity": np.eye(3), "flu": R_CAM_FLU}


def parse_imu_to_camera(text: str) -> np.ndarray:
    """`identity`, `flu` or `rx,ry,rz` (rotation vector of `R_CI`, rad) → `R_CI` (3×3)."""
    from evproc.config import is_imu_to_camera

    if not is_imu_to_camera(text):
        raise UsageError(f"imu-to-camera must be {', '.join(IMU_TO_CAMERA_PRESETS)} or rx,ry,rz (rad), got {text!r}")
    key = text.strip().lower()
    if key in IMU_TO_CAMERA_PRESETS:
        return IMU_TO_CAMERA_PRESETS[key].copy()
    return so3_exp(np.array([float(v) for v in key.split(",")]))


def classify_motion(omega_norm_rad_s: float, speed_m_s: float, cfg: CompensationConfig) -> str:
    """Motion segment of a window from its mean gyro norm and its pose speed (NaN = unknown):
    `aggressive` ≥ `segment_aggressive_min_rad_s` > `rotation` ≥ `segment_rotation_min_rad_s`,
    else `translation` when the speed ≥ `segment_translation_min_m_s`, else `hover`
    (`low_rotation` when the speed is unknown). `unknown` without gyro samples."""
    if not math.isfinite(omega_norm_rad_s):
        return "unknown"
    if omega_norm_rad_s >= cfg.segment_aggressive_min_rad_s:
        return "aggressive"
    if omega_norm_rad_s >= cfg.segment_rotation_min_rad_s:
        return "rotation"
    if not math.isfinite(speed_m_s):
        return "low_rotation"
    return "translation" if speed_m_s >= cfg.segment_translation_min_m_s else "hover"


def mean_gyro_norm(window: Window) -> float:
    """Mean ‖ω‖ (rad/s, frame-independent) of the gyro samples inside the window, else of all the
    window's samples; NaN without samples."""
    t = window.imu_t_ns
    if t.shape[0] == 0:
        return math.nan
    inside = (t >= window.t_start_ns) & (t <= window.t_end_ns)
    w = window.omega_imu[inside] if inside.any() else window.omega_imu
    return float(np.add.reduce(row_norms(w))) / w.shape[0]  # `.mean()`'s bits without its wrapper


# ---------------------------------------------------------------- set-up from the log


@dataclass
class PipelineSetup:
    """What the log allows: the calibration, the methods that run and what was left out."""

    calibration: Calibration
    cfg: CompensationConfig
    """The configuration actually used (`methods` reduced to `none` without IMU)."""
    kinds: set[str]
    """Streams read from the log."""
    skipped_methods: dict[str, str] = field(default_factory=dict)
    """Requested methods that do not run, with the reason."""
    notes: list[str] = field(default_factory=list)
    """Degradations decided from the calibration (e.g. rigid without translation)."""
    imu_to_camera_source: str | None = None
    segments_from: str = "log"
    """`log` (/ground_truth/segment) or `imu` (classified per window)."""
    depth: DepthRegistration | None = None
    """The depth camera's registration when depth is read (also for a later stage that asked for
    it); `calibration.depth` holds it only when a method compensates with depth."""


def _lookup(tf: TfTree, target: str, source: str) -> Transform | None:
    try:
        return tf.lookup(target, source)
    except InputError:
        return None


def _camera_frame(log_: Log) -> str:
    cam = log_.camera
    assert cam is not None
    return (cam.frame_id or log_.events_frame or "").lstrip("/")


def build_setup(L: Log, cfg: CompensationConfig, *, with_depth: bool = False, odometry: bool = False,
                ground_truth: bool = False) -> PipelineSetup:
    """Resolve calibration and streams of an opened log (`evproc.io.reader.Log`) for `cfg`.

    A later stage may ask for more than compensation needs: `with_depth` (register the depth camera
    whatever the methods), `odometry` (read the pose stream) and `ground_truth` (read the event
    labels and obstacles, when the log has them)."""
    L.require("events", "camera_info")
    camera = L.camera
    assert camera is not None  # required above
    cam_frame = _camera_frame(L)
    model = WarpModel.from_camera(camera)
    streams = L.streams
    tf = L.tf
    methods = tuple(cfg.methods)
    skipped: dict[str, str] = {}
    notes: list[str] = []
    kinds = {"events", "segments"}

    # gyro → camera
    R_cam_imu = np.eye(3)
    source = None
    has_imu = streams.get("imu") is not None
    if not has_imu:
        for m in methods:
            if m != "none":
                skipped[m] = "no IMU stream in the log"
        methods = ("none",)
    else:
        kinds.add("imu")
        if cfg.imu_to_camera is not None:
            R_cam_imu = parse_imu_to_camera(cfg.imu_to_camera)
            source = f"override {cfg.imu_to_camera}"
        else:
            imu_frame = (L.imu_frame or "").lstrip("/")
            if not imu_frame or not cam_frame:
                raise InputError("the IMU or camera messages have no frame_id, so the IMU-to-camera rotation "
                                 "is unknown: give --imu-to-camera (identity, flu or rx,ry,rz)", L.path)
            try:
                R_cam_imu = tf.lookup(cam_frame, imu_frame).R
            except InputError:
                raise InputError(f"no transform from the IMU frame {imu_frame!r} to the camera frame {cam_frame!r} "
                                 "in /tf_static: give --imu-to-camera (identity, flu or rx,ry,rz)", L.path) from None
            source = f"/tf_static {cam_frame} <- {imu_frame}"

    # camera pose in the body (velocity for rigid)
    R_body_cam = t_body_cam = None
    has_odom = streams.get("odometry") is not None
    if "rigid" in methods:
        if not has_odom:
            notes.append("rigid: no odometry stream, no translation (rotation homography only)")
        else:
            T = _lookup(tf, cfg.body_frame, cam_frame)
            if T is None:
                notes.append(f"rigid: no transform {cfg.body_frame} <- {cam_frame} in /tf_static, no translation "
                             "(rotation homography only)")
            else:
                R_body_cam, t_body_cam = T.R, T.t
    if has_odom and (odometry or "rigid" in methods or streams.get("segments") is None):
        kinds.add("odometry")

    # depth registration (rigid, or nonlinear with γ ≠ 0)
    depth = None
    wants_depth = with_depth or "rigid" in methods or ("nonlinear" in methods and cfg.gamma != 0.0)
    if wants_depth:
        dcam = L.depth_camera
        if streams.get("depth") is None:
            who = [m for m in ("rigid",) if m in methods] + (["nonlinear S(D)"] if "nonlinear" in methods and cfg.gamma else [])
            if who:
                notes.append(f"no depth stream: {' and '.join(who)} without depth (rigid: rotation only; S(D) = 1)")
        elif dcam is None:
            notes.append("depth: no CameraInfo for the depth camera, depth not used")
        else:
            dframe = (dcam.frame_id or "").lstrip("/") or cam_frame
            T = _lookup(tf, cam_frame, dframe)
            if T is None:
                notes.append(f"depth: no transform {cam_frame} <- {dframe} in /tf_static, depth not used")
            else:
                depth = DepthRegistration.create(dcam, camera, T.R, T.t)
                kinds.add("depth")

    if cfg.static_only:
        if streams.get("event_labels") is None:
            raise StreamMissingError("static-only needs the event labels (/ground_truth/event_labels)", L.path)
        kinds.add("event_labels")
    if ground_truth:
        kinds.update(k for k in ("event_labels", "obstacles") if streams.get(k) is not None)

    used = dataclasses.replace(cfg, methods=methods)
    # the compensator registers depth per frame only when a method uses it
    comp_depth = depth if "rigid" in methods or ("nonlinear" in methods and cfg.gamma != 0.0) else None
    calib = Calibration(model, R_cam_imu, R_body_cam, t_body_cam, comp_depth)
    return PipelineSetup(
        calibration=calib, cfg=used, kinds=kinds, skipped_methods=skipped, notes=notes,
        imu_to_camera_source=source, segments_from="log" if streams.get("segments") is not None else "imu",
        depth=depth,
    )


# ---------------------------------------------------------------- per-window results


@dataclass(frozen=True)
class WindowResult:
    """One window: its (filtered) events and data, its segment, and the compensation (None when
    skipped, reason in `skipped`)."""

    window: Window
    segment: str
    compensation: WindowCompensation | None
    skipped: str | None
    omega_norm_rad_s: float
    """Mean gyro norm over the window (rad/s), NaN without IMU."""
    speed_m_s: float
    """Pose speed at the window end (m/s), NaN without a velocity."""

    def rows(self) -> list[dict[str, object]]:
        """`density.csv` rows (one per method, `DENSITY_COLUMNS`) with this result's segment; none
        when skipped."""
        if self.compensation is None:
            return []
        return [{**r, "segment": self.segment} for r in density_rows(self.compensation)]


DENSITY_COLUMNS = ("window", "t_start_ns", "t_end_ns", "segment", "method", "events", "pixels", "density",
                   "contrast", "outside_fraction")


@dataclass
class PipelineStats:
    """Counters of one run (besides the reader's `log.stats` and the synchroniser's stats)."""

    windows: int = 0
    windows_compensated: int = 0
    windows_skipped_imu_gap: int = 0
    """IMU samples spaced more than `imu_max_gap_ms` around the window: not compensated, no rows."""
    windows_empty: int = 0
    """Windows without events (density NaN, left out of the table's means)."""
    windows_without_depth: int = 0
    """Compensated windows with no depth frame within `depth_max_dt_ms` (when depth is used)."""
    windows_rigid_degraded: int = 0
    """Compensated windows where `rigid` was the rotation homography (no depth or no velocity)."""
    windows_nonlinear_without_depth: int = 0
    """Compensated windows where S(D) = 1 for lack of depth although γ ≠ 0."""
    depth_frames_bad_size: int = 0
    """Depth frames whose size differs from the depth CameraInfo (ignored)."""
    events: int = 0
    """Events in compensated windows."""
    events_without_depth: int = 0
    """Events of windows with depth whose pixel has no valid registered depth."""
    events_dropped_not_static: int = 0
    """`static_only`: events labelled obstacle, noise or unlabelled, dropped."""
    segments: dict[str, int] = field(default_factory=dict)
    """Windows per segment."""


class CompensationPipeline:
    """Log → windows → compensation. Iterate it once for `WindowResult`s."""

    def __init__(self, log_: Log, cfg: CompensationConfig, *, with_depth: bool = False, odometry: bool = False,
                 ground_truth: bool = False, density: bool = True, depth_pose: bool = False) -> None:
        """`with_depth`, `odometry`, `ground_truth`: streams a later stage needs too (`build_setup`);
        `density=False`: no density metrics per window (`Compensator`); `depth_pose`: the pose at
        each window's depth frame too (`Window.depth_odometry`)."""
        self.log = log_
        self.setup = build_setup(log_, cfg, with_depth=with_depth, odometry=odometry, ground_truth=ground_truth)
        self.cfg = self.setup.cfg
        with_labels = "event_labels" in self.setup.kinds
        self.sync = Synchronizer(SyncParams.from_config(self.cfg, with_labels=with_labels, depth_pose=depth_pose))
        self.compensator = Compensator(self.setup.calibration, self.cfg, density=density)
        self.stats = PipelineStats()
        self.reader_process = False
        """Whether the last pass read the log in a second process (`reader_process.read_ahead`)."""
        self.source: Iterator[Window] | None = None
        """Windows read by someone else (`SharedPass`) instead of by this pipeline."""
        self.early_reader: EarlyReader | None = None
        """A reader process started before the log was opened (`reader_process.EarlyReader`), used
        by the next pass when it reads what this pipeline reads (`read_ahead_process`)."""
        self.reader_work: Callable[[Window], Any] | None = None
        """A later stage's work on each window, done in the reader process where one reads (its
        result is the window's `from_reader`; `DetectionPipeline`: the depth-motion cue)."""

    @property
    def read_key(self) -> tuple[int, frozenset[str], SyncParams, bool]:
        """What the windows read depend on, and how they are read: pipelines with equal keys can
        share one read (`SharedPass`)."""
        return id(self.log), frozenset(self.setup.kinds), self.sync.p, self.cfg.read_ahead_process

    def synchronised(self) -> Iterator[Window]:
        """The log's synchronised windows, read in a second process where that is possible."""
        L = self.log
        early, self.early_reader = self.early_reader, None
        if early is not None and self.cfg.read_ahead_process:
            self.reader_process = True
            windows = early.windows(L, self.setup.kinds, self.sync, self.reader_work)
            self.compensator.calib.model.lut_u  # noqa: B018 - built now, while the reader reads its first windows
            return windows
        self.reader_process = self.cfg.read_ahead_process and can_fork()
        if self.reader_process:
            return read_ahead(L, self.setup.kinds, self.sync, self.reader_work)
        return self.sync.windows(L.iter_streams(self.setup.kinds, batches=True))

    def windows(self) -> Iterator[tuple[Window, str]]:
        """Synchronised windows (static events only with `static_only`) and their segment."""
        yield from self._prepared(self.source if self.source is not None else self.synchronised())

    def skips(self, w: Window) -> bool:
        """Whether the iteration leaves `w` uncompensated (an IMU gap in a log with IMU)."""
        return "imu" in self.setup.kinds and w.imu_gap

    def depth_fits(self, w: Window) -> bool:
        """False where `w` has a depth frame of another size than the depth registration's (the
        iteration drops it, `_prepared`)."""
        reg = self.setup.depth
        return reg is None or w.depth is None or w.depth.shape == reg.depth_shape

    def _prepared(self, source: Iterator[Window]) -> Iterator[tuple[Window, str]]:
        """The windows of `source` through the pipeline's own filters (static-only events, depth
        frames of the wrong size), with their segment."""
        st = self.stats
        for w in source:
            if self.cfg.static_only and w.labels is not None:
                keep = np.flatnonzero(w.labels == LABEL_STATIC)
                st.events_dropped_not_static += len(w.events) - keep.shape[0]
                w = dataclasses.replace(w, events=w.events.select(keep), labels=w.labels[keep])
            if not self.depth_fits(w):
                st.depth_frames_bad_size += 1
                w = dataclasses.replace(w, depth=None)
            if self.setup.segments_from == "log":
                segment = w.segment or "unsegmented"
            else:
                segment = classify_motion(mean_gyro_norm(w), _speed(w), self.cfg)
            yield w, segment

    def __iter__(self) -> Iterator[WindowResult]:
        st = self.stats
        uses_depth = "depth" in self.setup.kinds
        for w, segment in self.windows():
            st.windows += 1
            st.segments[segment] = st.segments.get(segment, 0) + 1
            omega_norm, speed = mean_gyro_norm(w), _speed(w)
            if self.skips(w):
                log.debug("window %d (%d ns): IMU gap, not compensated", w.index, w.t_end_ns)
                st.windows_skipped_imu_gap += 1
                yield WindowResult(w, segment, None, "imu_gap", omega_norm, speed)
                continue
            comp = self.compensator(w)
            st.windows_compensated += 1
            st.events += len(w.events)
            st.windows_empty += len(w.events) == 0
            if uses_depth and w.depth is None:
                st.windows_without_depth += 1
            if comp.depth_used and len(w.events):
                st.events_without_depth += round((1.0 - comp.depth_event_fraction) * len(w.events))
            if "rigid" in comp.results and comp.results["rigid"][0].degraded:
                st.windows_rigid_degraded += 1
            if any(n.startswith("nonlinear: no depth") for n in comp.notes):
                st.windows_nonlinear_without_depth += 1
            yield WindowResult(w, segment, comp, None, omega_norm, speed)

    def summary(self) -> dict[str, object]:
        """Everything that was dropped, skipped or degraded, and why (for stderr and summary.json)."""
        L = self.log
        s = self.setup
        return {
            "log": str(L.path),
            "methods": list(self.cfg.methods),
            "skipped_methods": dict(s.skipped_methods),
            "notes": list(s.notes),
            "imu_to_camera": s.imu_to_camera_source,
            "segments_from": s.segments_from,
            "streams_read": sorted(s.kinds),
            "reader_process": self.reader_process,
            "pipeline": dataclasses.asdict(self.stats),
            "sync": dataclasses.asdict(self.sync.stats),
            "reader": L.stats.as_dict(),
            "damage": L.damage,
        }


def _speed(w: Window) -> float:
    o = w.odometry
    if o is None or o.v_world_m_s is None:
        return math.nan
    return norm(o.v_world_m_s)


_SYNC_DROPS = (
    ("imu_samples_not_finite", "IMU samples with a NaN or infinite rate dropped"),
    ("poses_not_finite", "poses with a NaN or infinite position or rotation dropped"),
    ("imu_samples_out_of_order", "IMU samples with a duplicate or backward stamp dropped"),
    ("poses_out_of_order", "poses with a duplicate or backward stamp dropped"),
    ("depth_frames_duplicate", "depth frames with a duplicate stamp dropped"),
    ("depth_frames_far_ahead", f"depth frames stamped over {DEPTH_MAX_AHEAD_NS * 1e-9:g} s ahead of the events, "
                               "IMU and poses dropped (another clock?)"),
)
"""`SyncStats` counters of dropped input and their summary line (after the count)."""


def summary_lines(summary: dict[str, object], cfg: CompensationConfig) -> list[str]:
    """Human-readable lines of `CompensationPipeline.summary()`: what was skipped and why."""
    p = summary["pipeline"]
    sy = summary["sync"]
    assert isinstance(p, dict) and isinstance(sy, dict)
    lines = []
    for m, why in dict(summary["skipped_methods"]).items():  # type: ignore[arg-type]
        lines.append(f"skipped method {m}: {why}")
    lines += [str(n) for n in summary["notes"]]  # type: ignore[union-attr]
    if p["windows_skipped_imu_gap"]:
        lines.append(f"skipped {p['windows_skipped_imu_gap']} of {p['windows']} windows: IMU gap > "
                     f"{cfg.imu_max_gap_ms:g} ms (not compensated, not in the tables)")
    if p["windows_empty"]:
        lines.append(f"{p['windows_empty']} windows without events (density undefined, left out of the means)")
    if p["windows_without_depth"]:
        lines.append(f"{p['windows_without_depth']} windows without a depth frame within {cfg.depth_max_dt_ms:g} ms")
    if p["depth_frames_bad_size"]:
        lines.append(f"ignored {p['depth_frames_bad_size']} depth frames whose size differs from their CameraInfo")
    if p["windows_rigid_degraded"]:
        lines.append(f"rigid was the rotation homography (no depth or no velocity) in {p['windows_rigid_degraded']} windows")
    if p["windows_nonlinear_without_depth"]:
        lines.append(f"nonlinear had S(D) = 1 (no depth) in {p['windows_nonlinear_without_depth']} windows")
    if p["events_without_depth"]:
        lines.append(f"{p['events_without_depth']} events had no valid registered depth (rotation only for them)")
    if p["events_dropped_not_static"]:
        lines.append(f"static-only: dropped {p['events_dropped_not_static']} events not labelled static scene")
    if sy["late_events"]:
        lines.append(f"{sy['late_events']} events arrived after their window had started (kept)")
    for key, what in _SYNC_DROPS:  # (`get`: a summary written before the counter existed)
        if sy.get(key):
            lines.append(f"{sy[key]} {what}")
    if sy["chunks_missing_labels"]:
        lines.append(f"{sy['chunks_missing_labels']} event messages had no labels message (events unlabelled)")
    if summary["segments_from"] == "imu":
        lines.append("no /ground_truth/segment: segments classified from the IMU "
                     f"(rotation >= {cfg.segment_rotation_min_rad_s:g} rad/s, aggressive >= "
                     f"{cfg.segment_aggressive_min_rad_s:g} rad/s)")
    return lines


# ---------------------------------------------------------------- detection (SPEC §5)


@dataclass(frozen=True)
class DetectionWindowResult:
    """One window through compensation and perception. `perception` is None when the window was
    not compensated (`compensation.skipped`); `x, y` are the compensated event positions
    (undistorted px, None then); `p_world_cam` is the camera position at the window end (W, m),
    None without a pose; `score` the ground-truth outcome (None without ground truth)."""

    compensation: WindowResult
    perception: WindowPerception | None
    x: np.ndarray | None
    y: np.ndarray | None
    p_world_cam: np.ndarray | None
    score: WindowScore | None


@dataclass
class DetectionStats:
    """Counters of the detection stage (besides `CompensationPipeline.stats`)."""

    windows_detected: int = 0
    """Windows that went through detection (compensated ones)."""
    windows_without_pose: int = 0
    """Windows without an interpolated pose: no 3D, the tracks coast."""
    windows_without_uav_velocity: int = 0
    """Windows with a pose but no UAV velocity (one pose without a twist, extrapolated; a
    non-finite twist): no collision test there (a hovering UAV was assumed before)."""
    windows_without_depth: int = 0
    """Windows without a registered depth frame: no 3D, the tracks coast."""
    windows_scored: int = 0
    """Windows scored against ground truth."""
    detections: int = 0
    detections_depth_cue: int = 0
    """Detections from the depth-motion cue (`detection.depth_cue`), included in `detections`."""
    depth_cue_frames: int = 0
    """Depth frames the cue compared with an older one."""
    depth_cue_frames_in_reader: int = 0
    """Of `depth_cue_frames`, those compared in the reader process (`_cue_in_reader`)."""
    detections_3d: int = 0
    """Detections with a 3D position (depth mode found, pose known)."""
    detections_merged: int = 0
    """Detections merged into a larger one of the same obstacle (`merge_duplicates`)."""
    events_unlabelled: int = 0
    """Scored events whose label message was missing (counted as noise, i.e. not scored)."""
    tracks_born: int = 0
    """Confirmed tracks (ids given)."""
    tracks_died: int = 0
    """Confirmed tracks dropped after `death_misses` missed windows (not counting those alive at the end)."""
    collision_windows: int = 0
    """Windows in which at least one track was flagged on a collision course."""


class DetectionPipeline:
    """Log → windows → compensation with one method → detection, 3D, tracking, collision test
    (SPEC §5) → optional ground-truth scoring. Iterate it once for `DetectionWindowResult`s.

    Reuses `CompensationPipeline` with `methods = (method,)` and asks it for depth, odometry and
    ground truth. Without IMU the method falls back to `none` (said in `summary()`); without depth
    or pose there is no 3D and hence no tracks; without event labels there is no scoring.
    """

    def __init__(self, log_: Log, cfg: CompensationConfig, det_cfg: DetectionConfig,
                 method: str = "nonlinear") -> None:
        if method not in METHODS:
            raise UsageError(f"unknown compensation method {method!r} (choose from {', '.join(METHODS)})")
        if det_cfg.threshold.method not in THRESHOLD_METHODS:
            raise UsageError(f"unknown threshold method {det_cfg.threshold.method!r} "
                             f"(choose from {', '.join(THRESHOLD_METHODS)})")
        self.compensation = CompensationPipeline(log_, dataclasses.replace(cfg, methods=(method,)),
                                                 with_depth=True, odometry=True, ground_truth=True, density=False,
                                                 depth_pose=det_cfg.depth_cue.enabled)
        self.log = log_
        self.cfg = self.compensation.cfg
        self.det_cfg = det_cfg
        self.method = self.cfg.methods[0]
        setup = self.compensation.setup
        model = setup.calibration.model
        self.width, self.height = model.width, model.height
        self.K = np.array([[model.fx, 0.0, model.cx], [0.0, model.fy, model.cy], [0.0, 0.0, 1.0]])
        self.perception = Perception(det_cfg, self.K)
        self.notes: list[str] = []
        self.stats = DetectionStats()
        camera = log_.camera
        assert camera is not None  # build_setup required it
        self._registration = setup.depth
        self._maps = raw_pixel_map(camera) if setup.depth is not None else None
        self._depth_key: int | None = None
        self._depth_undist: np.ndarray | None = None
        if "depth" not in setup.kinds:
            why = "no depth stream" if log_.streams.get("depth") is None else "depth not usable (see notes)"
            self.notes.append(f"{why}: detections are 2D only, no 3D and no tracks")
        self.has_pose = "odometry" in setup.kinds
        if not self.has_pose:
            self.notes.append("no odometry stream: no camera pose, so no 3D in the world frame and no tracks")
        T = _lookup(log_.tf, self.cfg.body_frame, _camera_frame(log_))
        if T is None:
            self.R_body_cam, self.t_body_cam = setup.calibration.R_cam_imu.T, np.zeros(3)
            if self.has_pose:
                self.notes.append(f"no transform {self.cfg.body_frame} <- {_camera_frame(log_)} in /tf_static: "
                                  "camera pose = body pose rotated by the IMU-to-camera rotation, no lever arm")
        else:
            self.R_body_cam, self.t_body_cam = T.R, T.t
        self.ground_truth = "event_labels" in setup.kinds
        self.scorer = GroundTruthScorer(det_cfg.scoring) if self.ground_truth else None
        if not self.ground_truth:
            self.notes.append("no ground truth (/ground_truth/event_labels): no metrics.json")
        elif "obstacles" not in setup.kinds:
            self.notes.append(("no /ground_truth/obstacles: detections are matched by the labels alone; no 3D errors, "
                               "ranges or warning times"))
        self._alive: set[int] = set()
        self.depth_cue: DepthMotionCue | None = None
        self._cue_key: tuple[Any, ...] | None = None
        self._cue_owner: dict[int, bool] = {}
        """(Reader process.) Recent depth frames by time: compared there (True) or here."""
        self._cue_new_frames = 0
        self._depth_px_area = 1.0
        """Footprint of one depth pixel in event pixels, (fx·fy)_event / (fx·fy)_depth (`to_detection`)."""
        if det_cfg.depth_cue.enabled:
            dcam = log_.depth_camera
            if setup.depth is None or dcam is None or not self.has_pose:
                self.notes.append("depth cue: needs a usable depth stream and odometry, not used")
            else:
                self.depth_cue = DepthMotionCue(det_cfg.depth_cue, setup.depth.rays, dcam.K, plumb_bob(dcam))
                self._depth_px_area = float(self.K[0, 0] * self.K[1, 1] / (dcam.K[0, 0] * dcam.K[1, 1]))
                reg = setup.depth
                self._cue_key = (det_cfg.depth_cue, reg.depth_shape, *(np.asarray(a, float).tobytes() for a in (
                    self.R_body_cam, self.t_body_cam, reg.R_event_depth, reg.t_event_depth_m, dcam.K,
                    plumb_bob(dcam))))
                """What the cue's regions depend on besides the windows: a reader's regions made with
                other settings (a shared read) are not used."""
                self.compensation.reader_work = self._cue_in_reader

    def _camera_pose(self, odo: Odometry) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_cam, p_world_cam) of the event camera from a body pose."""
        return odo.R_world_body @ self.R_body_cam, odo.p_world_m + odo.R_world_body @ self.t_body_cam

    def _feeds_cue(self, w: Window) -> bool:
        """Whether the iteration (`__iter__`) gives `w`'s depth frame to the cue: a window it
        skips (IMU gap), or one with a pose (the others have no camera pose for its rectangles)."""
        return self.compensation.skips(w) or w.odometry is not None

    def _cue_in_reader(self, w: Window) -> tuple[Any, ...] | None:
        """(In the reader process: `CompensationPipeline.reader_work`.) The cue on the window as
        the iteration here sees it: every other new depth frame is compared there, the others
        here (the cue's work split over both processes). → `("depth_cue", _cue_key, regions,
        frames compared)` for a frame compared there, with `regions` None for one to compare
        here; None for a window the iteration does not give the cue. Both processes see the
        frames in the same order, and each keeps all of them (the older frame of a comparison)."""
        if self.depth_cue is None or not self._feeds_cue(w) or not self.compensation.depth_fits(w):
            return None  # (a depth frame of the wrong size: the iteration drops it)
        frame = self._depth_pose(w)
        if frame is None:
            return None
        owner = self._cue_owner
        if frame.t_ns not in owner:
            self._cue_new_frames += 1
            owner[frame.t_ns] = self._cue_new_frames % 2 == 1  # the first, third, ... there
            while len(owner) > 16:  # (windows share a frame only with their neighbours)
                del owner[next(iter(owner))]
        if not owner[frame.t_ns]:
            self.depth_cue.regions(frame, found=[])  # kept as an older frame; compared here
            return ("depth_cue", self._cue_key, None, 0)
        before = self.depth_cue.frames_compared
        regions = self.depth_cue.regions(frame)
        return ("depth_cue", self._cue_key, regions, self.depth_cue.frames_compared - before)

    def _depth_pose(self, w: Window) -> DepthPose | None:
        """The window's depth frame with the depth camera's pose in W at its time, for the cue;
        None without the cue's registration, depth or the pose at the frame."""
        reg, odo = self._registration, w.depth_odometry
        if reg is None or w.depth is None or odo is None:
            return None
        R_wc_d, p_wc_d = self._camera_pose(odo)
        return DepthPose(int(w.depth.t_ns), w.depth.depth_m, R_wc_d @ reg.R_event_depth,
                         p_wc_d + R_wc_d @ reg.t_event_depth_m)

    def _cue_regions(self, w: Window) -> list[ApproachRegion]:
        """The depth-motion cue's regions of the window's depth frame (W), [] without the cue,
        depth or the pose at the frame; each frame goes into the cue's buffer. A frame the
        reader process compared (`_cue_in_reader`) comes with its regions."""
        cue = self.depth_cue
        frame = self._depth_pose(w) if cue is not None else None
        if cue is None or frame is None:
            return []
        got = w.from_reader
        if got is not None and got[0] == "depth_cue" and got[1] == self._cue_key and got[2] is not None:
            self.stats.depth_cue_frames += got[3]
            self.stats.depth_cue_frames_in_reader += got[3]
            return cue.regions(frame, found=got[2])
        before = cue.frames_compared
        regions = cue.regions(frame)
        self.stats.depth_cue_frames += cue.frames_compared - before
        return regions

    def _cue_detections(self, regions: list[ApproachRegion], R_wc: np.ndarray, p_wc: np.ndarray,
                        dt_s: float) -> list[tuple[Detection, Located | None]]:
        """The depth-motion cue's regions (`_cue_regions`) as rectangles in the event camera at
        the window end (pose `R_wc`, `p_wc`), with their 3D from their own points, moved on at
        their approach speed over the `dt_s` from their depth frame to the window end
        (`advanced_points`)."""
        out: list[tuple[Detection, Located | None]] = []
        for r in regions:
            if dt_s:
                r = dataclasses.replace(r, points_world_m=advanced_points(r, p_wc, dt_s))
            d = to_detection(r, R_wc, p_wc, self.K, self.width, self.height, self._depth_px_area)
            if d is not None:
                out.append((d, locate_points(r.points_world_m, R_wc, p_wc, self.det_cfg.depth)))
        return out

    def _depth_on_grid(self, w: Window) -> np.ndarray | None:
        """The window's depth frame registered into the event camera, on the undistorted grid.
        Computed on demand (only windows with detections need it), once per depth frame."""
        if self._maps is None or self._registration is None or w.depth is None:
            return None
        key = int(w.depth.t_ns)
        if key != self._depth_key:
            flat = self.compensation.compensator.registered_depth(w)  # cached when it compensates
            if flat is None:
                flat = self._registration.register(w.depth.depth_m, fill_holes=self.cfg.depth_fill_holes)
            self._depth_undist = depth_on_undistorted_grid(flat.reshape(self.height, self.width), self._maps)
            self._depth_key = key
        return self._depth_undist

    def __iter__(self) -> Iterator[DetectionWindowResult]:
        st = self.stats
        for res in self.compensation:
            w, comp = res.window, res.compensation
            # the cue sees the windows `_feeds_cue` says (the reader process's share too): one place
            regions = self._cue_regions(w) if self._feeds_cue(w) else []
            if comp is None:  # not compensated (IMU gap): no detection, but the cue keeps its history
                # and the tracks miss the window (they would outlive any gap otherwise)
                tracks = self.perception.tracker.update(w.t_end_ns, [])
                self._count_tracks(tracks)
                yield DetectionWindowResult(res, None, None, None, None, self._score_undetected(w, tracks))
                continue
            warped = comp.results[self.method][0]
            x, y = warped.x, warped.y
            st.windows_detected += 1
            odo = w.odometry
            if odo is not None:
                R_wc, p_wc = self._camera_pose(odo)
                p_uav = odo.p_world_m
                v_uav = odo.v_world_m_s  # None: no collision test (not a hovering UAV)
                st.windows_without_uav_velocity += v_uav is None
            else:  # no pose: no 3D, the tracks coast, no collision test
                R_wc, p_wc, p_uav, v_uav = np.eye(3), None, None, None
                st.windows_without_pose += self.has_pose
            if odo is not None and w.depth is not None and self._maps is not None:
                depth: Callable[[], np.ndarray | None] | None = functools.partial(self._depth_on_grid, w)
            else:
                depth = None
                st.windows_without_depth += odo is not None
            omega = res.omega_norm_rad_s if math.isfinite(res.omega_norm_rad_s) else 0.0
            speed = res.speed_m_s if math.isfinite(res.speed_m_s) else 0.0
            wp = self.perception.process(
                window=w.index, x=x, y=y, t_ns=w.events.t_ns, t_start_ns=w.t_start_ns,
                t_end_ns=w.t_end_ns, width=self.width, height=self.height, omega_norm_rad_s=omega,
                v_norm_m_s=speed, depth_m=depth, R_world_cam=R_wc,
                p_world_cam=p_wc if p_wc is not None else np.zeros(3), p_uav_world_m=p_uav,
                v_uav_world_m_s=v_uav,
                extra=self._cue_detections(regions, R_wc, p_wc, (w.t_end_ns - w.depth.t_ns) * 1e-9)
                if p_wc is not None and regions and w.depth is not None else ())
            st.detections += len(wp.result.detections)
            st.detections_depth_cue += len(wp.result.detections) - wp.n_event_detections
            st.detections_3d += sum(loc is not None for loc in wp.located)
            st.detections_merged += len(wp.duplicate_of)
            self._count_tracks(wp.tracks)
            st.collision_windows += any(c.collision for c in wp.collisions)
            yield DetectionWindowResult(res, wp, x, y, p_wc, self._score(
                w, x, y, p_wc, wp.result.dynamic, wp.result.detections, wp.located, wp.tracks,
                wp.tracker_inputs, wp.collisions))

    def _score(self, w: Window, x: np.ndarray, y: np.ndarray, p_wc: np.ndarray | None, dynamic: np.ndarray,
               detections: Sequence[Detection], located: Sequence[Located | None], tracks: Sequence[TrackState],
               tracker_inputs: Sequence[int], collisions: Sequence[Any]) -> WindowScore | None:
        """The window's ground-truth score (`GroundTruthScorer.add_window`, counted in `stats`);
        None without ground truth or labels. Events of a lost labels message (LABEL_MISSING) are
        not scored."""
        if self.scorer is None or w.labels is None:
            return None
        self.stats.events_unlabelled += int(np.count_nonzero(w.labels == LABEL_MISSING))
        score = self.scorer.add_window(
            t_end_ns=w.t_end_ns, duration_ns=w.t_end_ns - w.t_start_ns, x=x, y=y, labels=w.labels,
            dynamic=dynamic, detections=detections, obstacles=w.obstacles.obstacles if w.obstacles is not None else (),
            p_world_cam=p_wc, located=located, tracks=tracks, tracker_inputs=tracker_inputs, collisions=collisions)
        self.stats.windows_scored += 1
        return score

    def _score_undetected(self, w: Window, tracks: Sequence[TrackState]) -> WindowScore | None:
        """Score a window the pipeline did not detect in (not compensated: an IMU gap) as what it
        output there: no detection, its events on no dynamic pixel, the tracks coasting, no
        collision test. An obstacle present (and near) there is missed: such windows were left out
        of the scoring, so a log with gaps had a higher recall than without them (review: every
        4th window a gap, recall 0.985 for 0.742)."""
        p_wc = self._camera_pose(w.odometry)[1] if w.odometry is not None else None
        return self._score(w, w.events.x, w.events.y, p_wc, np.zeros((self.height, self.width), dtype=bool),
                           [], [], tracks, [], [NO_COLLISION_TEST] * len(tracks))

    def _count_tracks(self, tracks: Sequence[TrackState]) -> None:
        """Tracks born and died since the window before (`stats`), from the confirmed ones now."""
        ids = {s.track_id for s in tracks}
        self.stats.tracks_born += len(ids - self._alive)
        self.stats.tracks_died += len(self._alive - ids)
        self._alive = ids

    def metrics(self) -> dict[str, object] | None:
        """`metrics.json` (SPEC §8), None without ground truth."""
        return self.scorer.result() if self.scorer is not None else None

    def summary(self) -> dict[str, object]:
        """The compensation summary plus the detection counters and notes."""
        out = self.compensation.summary()
        out["method"] = self.method
        out["threshold"] = self.det_cfg.threshold.method
        notes = list(self.notes)
        if self.depth_cue is not None and self.stats.depth_cue_frames == 0 and self.stats.windows_detected:
            b = self.det_cfg.depth_cue.baseline_ms
            notes.append(f"depth cue: no two depth frames {0.5 * b:g}-{1.5 * b:g} ms apart with poses, "
                         "nothing compared (detection.depth_cue.baseline_ms)")
        out["notes"] = list(out["notes"]) + notes  # type: ignore[arg-type]
        out["detection"] = dataclasses.asdict(self.stats)
        out["depth_cue"] = ("off" if not self.det_cfg.depth_cue.enabled
                            else "on" if self.depth_cue is not None else "not usable")
        out["tracks_alive_at_end"] = len(self._alive)
        out["ground_truth"] = self.ground_truth
        return out


# ---------------------------------------------------------------- one read, several pipelines


def _read_only(w: Window) -> Window:
    """`w` with its arrays made read-only: a pipeline sharing it must not change it for the others."""
    parts: list[object] = [w.events.t_ns, w.events.x, w.events.y, w.events.p, w.labels, w.imu_t_ns, w.omega_imu]
    if w.depth is not None:
        parts.append(w.depth.depth_m)
    for o in (w.odometry, w.depth_odometry):
        if o is not None:
            parts += [o.p_world_m, o.R_world_body, o.v_world_m_s, o.omega_body]
    for a in parts:
        if isinstance(a, np.ndarray):
            a.flags.writeable = False
    return w


def _reading(p: CompensationPipeline | DetectionPipeline) -> CompensationPipeline:
    return p if isinstance(p, CompensationPipeline) else p.compensation


class SharedPass:
    """Several pipelines (`CompensationPipeline`s or `DetectionPipeline`s) on one opened log, fed
    from one read of it: each window is read and synchronised once and given to every pipeline in
    turn (a grid of methods, thresholds or η on a log costs one read instead of one per task;
    `evproc sweep`).

    The pipelines must have equal `read_key`s (same log object, streams and window parameters;
    else `UsageError`). Iterating yields `(index, result)`, one result per pipeline and window in
    pipeline order, exactly the results each would give on its own. A pipeline that raises is
    dropped, its exception kept in `errors[index]` (as one whose consumer fails, `drop`); a read
    error ends the pass (raised), and so does the failure of every pipeline. At the end every
    pipeline's `sync.stats` and `reader_process` are the shared read's.
    """

    def __init__(self, pipelines: list[CompensationPipeline] | list[DetectionPipeline]) -> None:
        if not pipelines:
            raise UsageError("a shared pass needs at least one pipeline")
        if len({_reading(p).read_key for p in pipelines}) > 1:
            raise UsageError("pipelines of a shared pass must read the same log with the same streams and windows")
        self.pipelines = pipelines
        self.errors: dict[int, Exception] = {}
        self._running: dict[int, Iterator[WindowResult | DetectionWindowResult]] = {}

    def drop(self, index: int, exc: Exception) -> None:
        """Stop feeding pipeline `index` (its consumer failed with `exc`, kept in `errors`)."""
        if self._running.pop(index, None) is not None:
            self.errors[index] = exc

    def __iter__(self) -> Iterator[tuple[int, WindowResult | DetectionWindowResult]]:
        feeds: list[deque[Window]] = [deque() for _ in self.pipelines]
        ended = False

        def feed(queue: deque[Window]) -> Iterator[Window]:
            while True:
                if queue:
                    yield queue.popleft()
                elif ended:
                    return
                else:  # every pipeline gives one result per window: a second pull is a bug
                    raise RuntimeError("shared pass: a pipeline took a window without giving a result")

        readers = [_reading(p) for p in self.pipelines]
        running = self._running
        for i, (p, r) in enumerate(zip(self.pipelines, readers, strict=True)):
            r.source = feed(feeds[i])
            running[i] = iter(p)
        leader = readers[0]
        source = leader.synchronised()
        try:
            for w in source:
                _read_only(w)
                for i in list(running):
                    if i not in running:  # dropped by the consumer meanwhile
                        continue
                    feeds[i].append(w)
                    try:
                        res = next(running[i])
                    except Exception as exc:  # noqa: BLE001 - this pipeline's failure, not the others'
                        self.errors[i] = exc if not isinstance(exc, StopIteration) else RuntimeError(
                            "shared pass: a pipeline ended before the log")
                        del running[i]
                        continue
                    yield i, res
                if not running:  # every pipeline failed: stop reading
                    break
            ended = True
            for i, it in running.items():
                try:
                    next(it)
                except StopIteration:
                    continue
                except Exception as exc:  # noqa: BLE001
                    self.errors[i] = exc
                    continue
                self.errors[i] = RuntimeError("shared pass: a pipeline gave a result after the log's end")
        finally:
            close = getattr(source, "close", None)
            if close is not None:  # a reader process ends here, not when collected
                close()
            for r in readers:
                r.source = None
                r.sync.stats = leader.sync.stats
                r.reader_process = leader.reader_process
