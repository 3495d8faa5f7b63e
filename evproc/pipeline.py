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
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from evproc.compensation import (
    Calibration,
    Compensator,
    DepthRegistration,
    WarpModel,
    WindowCompensation,
    density_rows,
)
from evproc.config import CompensationConfig
from evproc.errors import InputError, StreamMissingError, UsageError
from evproc.geometry import so3_exp
from evproc.sync import SyncParams, Synchronizer, Window
from evproc.types import LABEL_STATIC

if TYPE_CHECKING:
    from evproc.io.reader import Log, TfTree
    from evproc.types import Transform

log = logging.getLogger(__name__)

R_CAM_FLU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
"""`R_CI` of an IMU with REP 103 body axes (x forward, y left, z up) and a forward-looking camera."""
IMU_TO_CAMERA_PRESETS = {"identity": np.eye(3), "flu": R_CAM_FLU}


def parse_imu_to_camera(text: str) -> np.ndarray:
    """`identity`, `flu` or `rx,ry,rz` (rotation vector of `R_CI`, rad) → `R_CI` (3×3)."""
    key = text.strip().lower()
    if key in IMU_TO_CAMERA_PRESETS:
        return IMU_TO_CAMERA_PRESETS[key].copy()
    try:
        parts = [float(v) for v in key.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise UsageError(f"imu-to-camera must be {', '.join(IMU_TO_CAMERA_PRESETS)} or rx,ry,rz (rad), got {text!r}")
    return so3_exp(np.array(parts))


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
    return float(np.linalg.norm(w, axis=1).mean())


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


def _lookup(tf: TfTree, target: str, source: str) -> Transform | None:
    try:
        return tf.lookup(target, source)
    except InputError:
        return None


def _camera_frame(log_: Log) -> str:
    cam = log_.camera
    assert cam is not None
    return (cam.frame_id or log_.events_frame or "").lstrip("/")


def build_setup(L: Log, cfg: CompensationConfig) -> PipelineSetup:
    """Resolve calibration and streams of an opened log (`evproc.io.reader.Log`) for `cfg`."""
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
    if has_odom and ("rigid" in methods or streams.get("segments") is None):
        kinds.add("odometry")

    # depth registration (rigid, or nonlinear with γ ≠ 0)
    depth = None
    wants_depth = "rigid" in methods or ("nonlinear" in methods and cfg.gamma != 0.0)
    if wants_depth:
        dcam = L.depth_camera
        if streams.get("depth") is None:
            who = [m for m in ("rigid",) if m in methods] + (["nonlinear S(D)"] if "nonlinear" in methods and cfg.gamma else [])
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

    used = dataclasses.replace(cfg, methods=methods)
    calib = Calibration(model, R_cam_imu, R_body_cam, t_body_cam, depth)
    return PipelineSetup(
        calibration=calib, cfg=used, kinds=kinds, skipped_methods=skipped, notes=notes,
        imu_to_camera_source=source, segments_from="log" if streams.get("segments") is not None else "imu",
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

    def __init__(self, log_: Log, cfg: CompensationConfig) -> None:
        self.log = log_
        self.setup = build_setup(log_, cfg)
        self.cfg = self.setup.cfg
        self.sync = Synchronizer(SyncParams.from_config(self.cfg, with_labels=self.cfg.static_only))
        self.compensator = Compensator(self.setup.calibration, self.cfg)
        self.stats = PipelineStats()

    def windows(self) -> Iterator[tuple[Window, str]]:
        """Synchronised windows (static events only with `static_only`) and their segment."""
        L = self.log
        reg = self.setup.calibration.depth
        st = self.stats
        for w in self.sync.windows(L.iter_streams(self.setup.kinds)):
            if self.cfg.static_only and w.labels is not None:
                keep = np.flatnonzero(w.labels == LABEL_STATIC)
                st.events_dropped_not_static += len(w.events) - keep.shape[0]
                w = dataclasses.replace(w, events=w.events.select(keep), labels=w.labels[keep])
            if reg is not None and w.depth is not None and w.depth.depth_m.shape != reg.depth_shape:
                st.depth_frames_bad_size += 1
                w = dataclasses.replace(w, depth=None)
            if self.setup.segments_from == "log":
                segment = w.segment or "unsegmented"
            else:
                segment = classify_motion(mean_gyro_norm(w), _speed(w), self.cfg)
            yield w, segment

    def __iter__(self) -> Iterator[WindowResult]:
        st = self.stats
        uses_imu = "imu" in self.setup.kinds
        uses_depth = "depth" in self.setup.kinds
        for w, segment in self.windows():
            st.windows += 1
            st.segments[segment] = st.segments.get(segment, 0) + 1
            omega_norm, speed = mean_gyro_norm(w), _speed(w)
            if uses_imu and w.imu_gap:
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
            "pipeline": dataclasses.asdict(self.stats),
            "sync": dataclasses.asdict(self.sync.stats),
            "reader": L.stats.as_dict(),
            "damage": L.damage,
        }


def _speed(w: Window) -> float:
    o = w.odometry
    if o is None or o.v_world_m_s is None:
        return math.nan
    return float(np.linalg.norm(o.v_world_m_s))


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
    if sy["chunks_missing_labels"]:
        lines.append(f"{sy['chunks_missing_labels']} event messages had no labels message (events unlabelled)")
    if summary["segments_from"] == "imu":
        lines.append("no /ground_truth/segment: segments classified from the IMU "
                     f"(rotation >= {cfg.segment_rotation_min_rad_s:g} rad/s, aggressive >= "
                     f"{cfg.segment_aggressive_min_rad_s:g} rad/s)")
    return lines
