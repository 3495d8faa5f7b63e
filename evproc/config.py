"""Every parameter of evproc as typed dataclasses with documented defaults; YAML in and out.

Each stage has one section; `Config` holds them all. Every output folder gets the resolved
configuration as `config.yaml` (`dump_yaml`), which `load_yaml` reads back unchanged.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from evproc.errors import InputError


@dataclass
class IoConfig:
    """Reading logs. Topics left `None` are found by message type (SPEC §2)."""

    events_topic: str | None = None
    imu_topic: str | None = None
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    odometry_topic: str | None = None
    polarity_inverted: bool = False
    """The Gazebo DVS plugin inverts polarity; set to undo it."""
    camera_file: str | None = None
    """YAML calibration of the event camera (width, height, K, D) for logs without CameraInfo;
    it replaces the log's CameraInfo when given."""


# --- section: sim (owned by the simulator) ---
@dataclass
class SimConfig:
    """`evproc simulate` (SPEC §7). Times in s unless the name says otherwise."""

    contrast_threshold: float = 0.2
    """Nominal ESIM contrast threshold C (log intensity), both polarities."""
    contrast_sigma: float = 0.03
    """Std of the fixed per-pixel threshold mismatch (log intensity), seeded."""
    refractory_s: float = 1.0e-4
    """Refractory period of a pixel after an event (s)."""
    noise_rate_hz: float = 0.1
    """Background noise events per pixel per second (label 65535)."""
    max_px_per_render: float = 0.5
    """Adaptive render rate: largest image motion between two renders (px)."""
    min_render_dt_s: float = 5.0e-5
    """Shortest time between renders (s); caps the render rate at 20 kHz."""
    max_render_dt_s: float = 2.0e-3
    """Longest time between renders (s)."""
    events_period_s: float = 0.002
    """Period of the `/dvs/events` messages (s); one labels message per events message."""
    imu_rate_hz: float = 1000.0
    """IMU sample rate (Hz)."""
    depth_rate_hz: float = 60.0
    """Depth frame rate (Hz)."""
    depth_noise_rel: float = 0.01
    """Depth noise std relative to the depth (0.01 = 1 %)."""
    depth_noise_quad_per_m: float = 0.0
    """Plus this times the depth in the relative std (1/m): σ = rel·z + quad·z², as a stereo
    camera's, whose error grows with z² (RealSense D435, 848×480: subpixel 0.08 px / (f 424 px ·
    B 0.05 m) ≈ 0.0038 /m). 0: SPEC §7's ±1 % alone."""
    depth_min_m: float = 0.5
    """Depth below this is invalid (NaN), m."""
    depth_max_m: float = 18.0
    """Depth above this is invalid (NaN), m."""
    odometry_rate_hz: float = 1000.0
    """Ground-truth odometry rate (Hz)."""
    obstacles_rate_hz: float = 200.0
    """Ground-truth obstacle MarkerArray rate (Hz)."""
    gyro_noise_density: float = 1.0e-4
    """Gyro white noise, rad/s/√Hz."""
    gyro_bias_sigma: float = 0.005
    """Gyro initial bias std per axis, rad/s."""
    gyro_bias_walk: float = 2.0e-5
    """Gyro bias random walk, rad/s²/√Hz."""
    accel_noise_density: float = 2.0e-3
    """Accelerometer white noise, m/s²/√Hz."""
    accel_bias_sigma: float = 0.05
    """Accelerometer initial bias std per axis, m/s²."""
    accel_bias_walk: float = 3.0e-4
    """Accelerometer bias random walk, m/s³/√Hz."""
    flicker_hz: float = 100.0
    """Frequency of the lamps' flicker (Hz), used when flicker_amplitude > 0."""
    flicker_amplitude: float = 0.0
    """Relative amplitude of the lamps' flicker (0 = off, 0.1 = ±10 %)."""
    ball_speed_m_s: float = 10.0
    """Speed of the balls (m/s)."""
    ball_radius_min_m: float = 0.12
    """Smallest ball radius (m); each ball's radius is drawn uniformly from [min, max] by seed."""
    ball_radius_max_m: float = 0.3
    """Largest ball radius (m)."""
    start_time_ns: int = 1_700_000_000_000_000_000
    """Log time of the first sample (ns since the Unix epoch)."""


# --- end section: sim ---

# --- section: compensation ---
@dataclass
class CompensationConfig:
    """Windows and ego-motion compensation (SPEC §3, §4)."""

    methods: tuple[str, ...] = ("none", "linear", "nonlinear", "rigid")
    """Methods to run, among `none`, `linear`, `nonlinear`, `rigid`."""
    window_ms: float = 10.0
    """Window length Δt (ms), windows tile time from the first event. Ignored with `batch_events`."""
    batch_events: int | None = None
    """Windows of this many events instead of `window_ms` (the paper uses about 15,000)."""
    imu_mode: str = "mean10"
    """`mean10` (the paper: mean of the last `imu_mean_samples` rates, constant over the window)
    or `integrate` (gyro integrated on SO(3), rotation interpolated per event)."""
    imu_mean_samples: int = 10
    """mean10: number of most recent gyro samples (at or before the window end) averaged."""
    eta: float = 1.05
    """nonlinear: η, the factor on the per-axis nonlinear shift Δl (1 = the exact Zhao shift).
    1.05 from the sweep on `sequences` seed 0 (tools/sweep_eta_gamma.py, tools/sweep_eta_gamma.md):
    within 0.05 % of the best score, η ≈ 1.05 at γ = 0 ties with η = 1 at γ ≈ 0.2 m (both add the
    parallax of the camera's 0.1 m lever arm); the simpler γ = 0 is kept."""
    gamma: float = 0.0
    """nonlinear: γ of the depth scaling S(D), in metres (S is 1 + γ·(1/D − 1/D_max)); 0 = no
    depth scaling, the exact per-axis warp (no depth needed). 0 from the same sweep."""
    depth_min_m: float = 0.5
    """S(D): depths are clipped to [depth_min_m, depth_max_m] (m)."""
    depth_max_m: float = 18.0
    """S(D): upper clip of the depth (m); S = 1 at this depth."""
    depth_eps_m: float = 0.01
    """S(D): ε added to the depth for numerical stability (m)."""
    depth_max_dt_ms: float = 25.0
    """A window uses the depth frame nearest to its end within this many ms, else none."""
    depth_fill_holes: bool = True
    """Fill one-pixel cracks of the depth image registered into the event camera (3×3 nearest)."""
    imu_max_gap_ms: float = 10.0
    """A window is flagged `imu_gap` when its IMU samples are spaced more than this (ms)."""
    odometry_max_gap_ms: float = 200.0
    """Pose samples further apart than this (ms) are not interpolated across."""
    lookahead_ms: float = 50.0
    """A window is processed once the log has passed its end by this much (ms): the depth
    tolerance plus slack for message latency. Memory grows with it."""
    read_ahead_process: bool = True
    """Read and synchronise the log in a second process (forked; a 1 MB pipe ahead) while
    this one computes. Off, or where fork is unavailable or the caller is itself a daemon process
    (Dask workers): one process. The results are the same either way."""
    imu_to_camera: str | None = None
    """Override of `R_CI`, the rotation of gyro rates into the camera frame, for logs without
    /tf_static (or with a wrong one): `identity` (IMU axes = camera optical axes), `flu` (IMU axes
    x forward, y left, z up, camera looking along IMU x: REP 103 body vs optical frame) or
    `rx,ry,rz`: `R_CI` as a rotation vector (rad). None = from /tf_static (camera ← IMU frame)."""
    body_frame: str = "base_link"
    """Frame of the odometry's body (its child frame); the camera's pose in it (/tf_static) turns
    the body velocity into the camera velocity that `rigid` needs."""
    static_only: bool = False
    """Keep only the events labelled static scene (simulator labels = 0): the density of the
    static part of a log with obstacles. Needs /ground_truth/event_labels."""
    segment_rotation_min_rad_s: float = 0.3
    """Segments classified from the IMU (logs without /ground_truth/segment): a window whose mean
    ‖ω‖ over its gyro samples is at least this (rad/s) is `rotation`."""
    segment_aggressive_min_rad_s: float = 3.0
    """... at least this (rad/s): `aggressive`."""
    segment_translation_min_m_s: float = 0.5
    """... below the rotation threshold and with a pose speed of at least this (m/s): `translation`;
    else `hover` (`low_rotation` when the log has no velocity)."""


# --- end section: compensation ---

# --- section: detection ---
@dataclass
class ThresholdConfig:
    """Threshold on the normalised mean-timestamp image ρ (SPEC §5.3); ρ is dimensionless."""

    method: str = "adaptive"
    """`adaptive` (the paper), `fixed` (τ = fixed_b) or `falanga` (τ = falanga_a·‖ω‖ + falanga_b)."""
    k_sigma: float = 0.5
    """adaptive: weight of σ_ρ, the spatial standard deviation of ρ over active pixels. The
    adaptive constants (k_sigma, bias, tau_min) are `tools/tune_thresholds.py`'s choice on seed 0
    (ball_s0, static_s0, nonlinear; its report: tools/tune_thresholds.md), with its rule of a
    95 % bound on the static log's false-detection rate (tau_min 0.12 with the point estimate,
    until the sixth session of 2026-12-22). There τ rarely rises above tau_min: the adaptive
    threshold is the fixed one."""
    k_omega_s_rad: float = 0.05
    """adaptive: weight of the angular speed ‖ω‖, per rad/s."""
    k_v_s_m: float = 0.01
    """adaptive: weight of the UAV speed ‖v‖, per m/s."""
    bias: float = 0.05
    """adaptive: constant b added to τ."""
    tau_min: float = 0.14
    """adaptive: lower clip of τ."""
    tau_max: float = 0.45
    """adaptive: upper clip of τ (ρ of a single late event is at most about 0.5)."""
    fixed_b: float = 0.14
    """fixed: τ = fixed_b (`tools/tune_thresholds.py` on seed 0, as the adaptive constants).
    Falanga's released b = 0.2 is for unsmoothed ρ and detects almost nothing after the σ = 2.5 px
    smoothing."""
    falanga_a: float = 0.2
    """falanga: a in τ = a·‖ω‖ + b, per rad/s: their released (a, b) = (0.5, 0.2) scaled by 0.4,
    their ratio a/b = 2.5 s/rad kept (`tools/tune_thresholds.py` on seed 0)."""
    falanga_b: float = 0.08
    """falanga: b in τ = a·‖ω‖ + b (see falanga_a)."""


@dataclass
class DepthLookupConfig:
    """Depth of a detection from the registered depth image (SPEC §5.6)."""

    roi_scale: float = 2.0
    """Depth ROI: the detection's rectangle with both sides = roi_scale × its long side + pad."""
    roi_pad_px: float = 2.0
    """Added to each side of the depth ROI (px) after scaling."""
    min_m: float = 0.5
    """Depths below this (m) are ignored (sensor minimum range)."""
    max_m: float = 18.0
    """Depths above this (m) are ignored (sensor maximum range)."""
    bin_m: float = 0.2
    """Width of the depth histogram's bins (m)."""
    mode_min_fraction: float = 0.1
    """A bin is significant when it holds at least this fraction of the valid depths in the ROI."""
    mode_min_pixels: int = 4
    """... and at least this many pixels."""
    centre_offset_factor: float = 0.71
    """Centre = surface point + factor·r along the bearing. The surface point is at the median depth
    of the silhouette (or of the nearest mode); for a sphere that median lies √½·r in front of the
    centre, hence 0.71."""
    centre_from_depth: bool = True
    """Grow the depth mode into the obstacle's silhouette in depth and take the centre, radius and
    depth from it rather than from the rectangle, which may cover only the leading crescent."""
    max_obstacle_radius_m: float = 1.0
    """A silhouette wider than an obstacle of this radius (m) is background: not used."""


@dataclass
class TrackerConfig:
    """Constant-velocity Kalman tracker in the world frame (SPEC §5.7)."""

    meas_sigma_m: float = 0.15
    """Standard deviation of a 3D detection's position, per axis (m)."""
    accel_sigma_m_s2: float = 4.0
    """White-acceleration process noise, per axis (m/s²)."""
    init_speed_sigma_m_s: float = 10.0
    """Velocity standard deviation of a new track, per axis (m/s)."""
    gate_chi2: float = 11.34
    """Mahalanobis gate on the innovation (χ², 3 degrees of freedom; 11.34 = 99 %)."""
    gate_max_m: float = 2.0
    """Largest distance (m) between a prediction and a detection that may be associated."""
    birth_hits: int = 2
    """A tentative track is confirmed (gets an id, is reported) after this many hits."""
    tentative_max_misses: int = 1
    """A tentative track is dropped after this many consecutive missed windows."""
    death_misses: int = 5
    """A confirmed track is dropped after this many consecutive missed windows."""


@dataclass
class CollisionConfig:
    """Collision prediction against the UAV's own motion (SPEC §5.8)."""

    uav_radius_m: float = 0.3
    """Radius of a sphere that contains the UAV (m)."""
    margin_m: float = 0.3
    """Safety margin added to the two radii (m)."""
    horizon_s: float = 3.0
    """Time of closest approach is searched on [0, horizon_s] (s)."""


@dataclass
class ScoringConfig:
    """Ground-truth metrics on simulator logs (SPEC §5, ground-truth metrics)."""

    presence_min_events: int = 20
    """An obstacle with at least this many labelled events in a window is present in it."""
    majority_fraction: float = 0.5
    """A detection matches the obstacle owning at least this share of the events in its rectangle."""
    range_m: float = 12.0
    """Object precision/recall are also reported over the windows with an obstacle this close (m)."""
    backdate_within_m: float = 1.0
    """A track's first detection (and first warning) of an obstacle goes back from its first matched
    detection over the unbroken run of windows before, in which the track stayed this close to
    the obstacle's centre (m): its first detections may match nothing (too few labelled events)."""


@dataclass
class DepthCueConfig:
    """Depth-motion cue (beyond SPEC §5, `evproc.depth_cue`): regions of the depth image that come
    closer faster than the static scene would, added to the event detections. Off by default (the
    paper's pipeline); `evproc detect --depth-cue` turns it on. Constants: README, detection
    (checked on the training logs ball seed 9, static seed 13, aggressive-ball seed 0)."""

    enabled: bool = False
    """Add the cue's regions to the event detections."""
    baseline_ms: float = 100.0
    """Compare each depth frame with the buffered one closest to this long before (ms, at least
    half of it). Longer: more signal per noise, later first detection."""
    min_speed_m_s: float = 3.0
    """A pixel must come closer at least this much faster than the static scene predicts (m/s)."""
    k_sigma: float = 3.0
    """... and by at least k_sigma standard deviations of the two frames' depth noise."""
    noise_rel: float = 0.01
    """Depth noise standard deviation relative to the depth (0.01 = 1 %)."""
    noise_quad_per_m: float = 0.0
    """Plus this times the depth (1/m): σ(z) = noise_rel·z + noise_quad_per_m·z², a stereo
    camera's z² growth (`SimConfig.depth_noise_quad_per_m`). 0: relative noise alone."""
    min_filter_px: int = 5
    """Side of the minimum filter on the older frame (px): tolerates this much mapping error at
    depth edges (3 px: 6.9 false detections/s on the training log static seed 13, from the edges
    of near shelves; 5 px: 0.0)."""
    border_px: int = 4
    """Pixels this close to the image edge are ignored (px)."""
    min_area_px: int = 6
    """Regions smaller than this (depth pixels) are dropped."""
    max_regions: int = 5
    """At most this many regions per depth frame, largest first."""
    grow_fraction: float = 0.5
    """A region grows into the connected pixels that come closer by at least this fraction of the
    speed asked of its seed pixels (hysteresis) and lie within `grow_depth_m` of the seeds'
    median depth. Beyond ~12 m the minimum filter reads a ball's approach speed ~2σ low and only a
    patch of it passed: its sphere fit was small and near. 1 = no growth."""
    grow_depth_m: float = 0.5
    """Depth tolerance of the growth (m), beyond 4σ of the depth noise where that is larger: two
    obstacles one behind the other stay apart, also when a slower mover joins them in the image
    (two at the same depth joined so become one region)."""


@dataclass
class DetectionConfig:
    """Detection (SPEC §5.1–5.5), 3D (§5.6), tracking (§5.7), collision (§5.8) and scoring.

    Defaults of smoothing and min area: a hand sweep of 2026-12-12 (no script kept) on simulator
    training logs (ball seeds 7, 8 (4 s), 9 (10 s); static seeds 11, 12 (4 s), 13 (10 s);
    nonlinear): the setting with ≤ 0.5 false detections/s on every static log and the most ball
    detections. The threshold's constants: `tools/tune_thresholds.py` by the same rule on seed 0
    (`ThresholdConfig`).
    """

    smoothing_sigma_px: float = 2.5
    """Gaussian smoothing of ρ (px, standard deviation; pixels without events count as ρ = 0);
    0 disables it. Averages out the scatter of ρ at pixels with few events."""
    open_px: int = 0
    """Side of the square structuring element of the opening (px); below 2 disables it. Off by
    default: smoothing and `min_area_px` already remove specks, while a 2×2 opening erases the
    thin leading crescents of moving obstacles (synthetic windows: hit rate 1.0 → 0.65)."""
    close_px: int = 5
    """Side of the square structuring element of the closing (px); below 2 disables it."""
    min_area_px: int = 15
    """Connected components smaller than this (px, after morphology) are dropped."""
    max_detections: int = 20
    """Only the largest components are kept, at most this many per window."""
    threshold: ThresholdConfig = field(default_factory=ThresholdConfig)
    """Threshold on ρ (SPEC §5.3)."""
    depth: DepthLookupConfig = field(default_factory=DepthLookupConfig)
    """Depth and 3D of a detection (SPEC §5.6)."""
    depth_cue: DepthCueConfig = field(default_factory=DepthCueConfig)
    """Depth-motion cue (beyond SPEC §5), off by default."""
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    """Tracker in the world frame (SPEC §5.7)."""
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    """Collision prediction (SPEC §5.8)."""
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    """Ground-truth metrics (simulator logs)."""


# --- end section: detection ---

# --- section: planning ---
@dataclass
class ApfConfig:
    """Planner gains and limits (SPEC §6). Forces are velocities (m/s); clearances in metres."""

    k_att_1_s: float = 1.0
    """Attraction gain: F_att = k_att (g − p), per second."""
    d_att_m: float = 3.0
    """Attraction saturates beyond this distance to the goal: ‖F_att‖ ≤ k_att·d_att (m)."""
    k_rep_m4_s: float = 15.0
    """Repulsion gain: F_rep = k_rep (1/d − 1/d0)(1/d²) n (m⁴/s). With d0 = 5 m the repulsion equals
    the saturated attraction (3 m/s) at d ≈ 1.5 m. Gains from a sweep on scenario seeds 1000–1019
    (the benchmark reports seeds 0–99)."""
    k_rot_m3_s: float = 20.0
    """Rotational gain: F_rot = k_rot (1/d − 1/d0)(1/d) t (m³/s), ≈ 2× the attraction at d = 1.5 m;
    0 is the classical APF."""
    d0_m: float = 5.0
    """Influence distance d0: obstacles with clearance d ≥ d0 exert no force (m). It must exceed the
    stopping distance at v_max (2.25 m at 3 m/s and 2 m/s²) plus the lag, or the UAV cannot brake."""
    d_min_m: float = 0.05
    """Clearances below this are clipped to it inside the force formulas (m)."""
    r_uav_m: float = 0.25
    """UAV radius, part of every clearance (m)."""
    v_max_m_s: float = 3.0
    """Commanded speed limit (m/s)."""
    horizon_s: float = 2.0
    """Closest approach is searched on [0, horizon_s] (SPEC §5.8) (s)."""
    collision_margin_m: float = 0.2
    """A collision is predicted when the miss distance < r_obstacle + r_uav + margin (m)."""
    static_speed_m_s: float = 0.5
    """Obstacles observed slower than this enter at their observed position, not a prediction (m/s)."""
    rot_degenerate_sin: float = 0.1
    """|ĝ − (ĝ·n)n| below this on first contact: head-on, the side comes from the other obstacles'
    repulsion, else from the fixed axis."""
    rot_flip_sin: float = 0.5
    """A remembered side is given up only when the goal side is opposite and |ĝ − (ĝ·n)n| ≥ this."""
    rot_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Fixed axis a (world): the degenerate tangent is ±normalize(n × a)."""
    rot_side: str = "left"
    """Side of the fixed-axis tangent in a head-on encounter: `left` (n × a) or `right`."""
    roll_speed_m_s: float = 2.0
    """Roll baseline: lateral escape speed added to the attraction while a collision is predicted."""
    roll_hold_s: float = 0.5
    """Roll baseline: the escape lasts at least this long once triggered (s)."""
    roll_side: str = "left"
    """Roll baseline: fixed escape side relative to the direction to the goal (`left`/`right`)."""
    yaw_min_speed_m_s: float = 0.1
    """The yaw command holds its last value when the horizontal command is slower than this (m/s)."""


@dataclass
class KinematicUavConfig:
    """Closed-loop UAV model: first-order velocity tracking with limits (SPEC §6)."""

    dt_s: float = 0.01
    """Simulation and planner period (s)."""
    tau_s: float = 0.15
    """Velocity-tracking time constant: a = (v_cmd − v)/τ before clipping (s)."""
    a_max_m_s2: float = 2.0
    """Acceleration limit (m/s²)."""
    v_max_m_s: float = 3.0
    """Speed limit (m/s)."""
    yaw_rate_max_rad_s: float = 1.5
    """Yaw follows the yaw command at most this fast (rad/s); display only."""


@dataclass
class ScenarioConfig:
    """Closed-loop scenarios: geometry, sensing and success (SPEC §6)."""

    start_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """UAV start position in W (m); the aisle runs along +y."""
    goal_m: tuple[float, float, float] = (0.0, 20.0, 1.0)
    """Goal position in W (m)."""
    goal_tolerance_m: float = 0.3
    """The goal is reached within this distance (m)."""
    time_limit_s: float = 15.0
    """Success requires reaching the goal within this time (s)."""
    ball_speed_m_s: float = 10.0
    """Speed of the thrown balls (m/s)."""
    ball_gap_m: float = 4.0
    """two-balls: distance of the second ball behind the first, on the same line (m)."""
    sense_range_m: float = 15.0
    """Obstacles are observed only within this distance of the UAV (m)."""
    latency_s: float = 0.02
    """Observation latency: the planner sees obstacle states this old (s)."""
    pos_noise_m: float = 0.05
    """Standard deviation of observed obstacle positions, per axis, white per step (m)."""
    vel_noise_m_s: float = 0.2
    """Standard deviation of observed obstacle velocities, per axis, white per step (m/s)."""
    occlusion: bool = True
    """A sphere hidden behind a nearer sphere (line of sight) is not observed."""


@dataclass
class PlanningConfig:
    """Planner (`evproc plan`): APF variants, open-loop replay, closed-loop benchmark (SPEC §6)."""

    apf: ApfConfig = field(default_factory=ApfConfig)
    uav: KinematicUavConfig = field(default_factory=KinematicUavConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    replay_dt_s: float = 0.01
    """Open loop: a command every this many seconds (the window length), the recorded pose
    interpolated there (s)."""
    track_max_age_s: float = 0.05
    """Open loop: a track row older than this at the pose time is not used (s)."""
# --- end section: planning ---


@dataclass
class Config:
    """The whole configuration; sections are added as the stages land."""

    io: IoConfig = field(default_factory=IoConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    compensation: CompensationConfig = field(default_factory=CompensationConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)


def to_dict(obj: Any) -> Any:
    """Dataclass tree → plain dict/list/scalars (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


_YAML11_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
"""A number with an exponent that YAML 1.1 (PyYAML) reads as a string: `1e-3`, `5E2`."""


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where)
            except (TypeError, ValueError, InputError):
                continue
        raise InputError(f"{where}: {value!r} is not a {tp}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        seq = [_coerce(inner, v, where) for v in value]
        return tuple(seq) if origin is tuple else seq
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML11_EXPONENT.fullmatch(value.strip()):
            value = float(value)  # `1e-3`: a string to YAML 1.1 (it wants `1.0e-3`), a number to anyone
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise InputError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    return value


_POSITIVE: tuple[str, Any] = ("> 0", lambda v: v > 0)
_NON_NEGATIVE: tuple[str, Any] = (">= 0", lambda v: v >= 0)
_AT_LEAST_ONE: tuple[str, Any] = (">= 1", lambda v: v >= 1)
WINDOW_MS_RANGE = (0.1, 2000.0)
"""Window lengths accepted (ms): below, a 10 s log is 100 000+ windows of a few events (hours);
above, a window's events fill memory (a 9 s window: 520 MB)."""
BATCH_EVENTS_RANGE = (100, 2_000_000)
"""Event-count windows accepted (the paper's: 15 000): below, hours per log; above, as a window
over ~2 s."""

def is_imu_to_camera(text: str) -> bool:
    """`identity`, `flu` or `rx,ry,rz` (three finite numbers): what `pipeline.parse_imu_to_camera` reads."""
    key = text.strip().lower()
    if key in ("identity", "flu"):
        return True
    try:
        parts = [float(v) for v in key.split(",")]
    except ValueError:
        return False
    return len(parts) == 3 and all(math.isfinite(v) for v in parts)


_RANGES: dict[str, tuple[str, Any]] = {
    "CompensationConfig.imu_to_camera": ("identity, flu or rx,ry,rz (rad)", is_imu_to_camera),
    "SimConfig.events_period_s": _POSITIVE,
    "SimConfig.imu_rate_hz": _POSITIVE,
    "SimConfig.depth_rate_hz": _POSITIVE,
    "SimConfig.depth_noise_quad_per_m": _NON_NEGATIVE,
    "CompensationConfig.window_ms": (f"in [{WINDOW_MS_RANGE[0]:g}, {WINDOW_MS_RANGE[1]:g}] ms",
                                     lambda v: WINDOW_MS_RANGE[0] <= v <= WINDOW_MS_RANGE[1]),
    "CompensationConfig.depth_max_dt_ms": _NON_NEGATIVE,
    "CompensationConfig.imu_max_gap_ms": _POSITIVE,
    "CompensationConfig.imu_mean_samples": _AT_LEAST_ONE,
    "CompensationConfig.batch_events": (f"in [{BATCH_EVENTS_RANGE[0]}, {BATCH_EVENTS_RANGE[1]}] events",
                                        lambda v: BATCH_EVENTS_RANGE[0] <= v <= BATCH_EVENTS_RANGE[1]),
    "CompensationConfig.eta": _POSITIVE,
    "CompensationConfig.depth_min_m": _POSITIVE,
    "CompensationConfig.odometry_max_gap_ms": _POSITIVE,
    "CompensationConfig.lookahead_ms": _NON_NEGATIVE,
    "CompensationConfig.methods": ("one or more of none, linear, nonlinear, rigid",
                                   lambda v: len(v) >= 1 and set(v) <= {"none", "linear", "nonlinear", "rigid"}),
    "CompensationConfig.imu_mode": ("mean10 or integrate", lambda v: v in ("mean10", "integrate")),
    "ThresholdConfig.method": ("adaptive, fixed or falanga", lambda v: v in ("adaptive", "fixed", "falanga")),
    "DetectionConfig.open_px": _NON_NEGATIVE,
    "DetectionConfig.close_px": _NON_NEGATIVE,
    "DetectionConfig.min_area_px": _AT_LEAST_ONE,
    "DetectionConfig.max_detections": _AT_LEAST_ONE,
    "TrackerConfig.meas_sigma_m": _POSITIVE,
    "TrackerConfig.accel_sigma_m_s2": _POSITIVE,
    "TrackerConfig.init_speed_sigma_m_s": _POSITIVE,
    "TrackerConfig.gate_chi2": _POSITIVE,
    "TrackerConfig.gate_max_m": _POSITIVE,
    "TrackerConfig.birth_hits": _AT_LEAST_ONE,
    "TrackerConfig.tentative_max_misses": _NON_NEGATIVE,
    "TrackerConfig.death_misses": _AT_LEAST_ONE,
    "CollisionConfig.uav_radius_m": _NON_NEGATIVE,
    "CollisionConfig.margin_m": _NON_NEGATIVE,
    "CollisionConfig.horizon_s": _NON_NEGATIVE,
    "ScoringConfig.presence_min_events": _AT_LEAST_ONE,
    "ScoringConfig.majority_fraction": ("in (0, 1]", lambda v: 0 < v <= 1),
    "ScoringConfig.range_m": _POSITIVE,
    "ScoringConfig.backdate_within_m": _NON_NEGATIVE,
    "DepthLookupConfig.bin_m": _POSITIVE,
    "DepthLookupConfig.mode_min_pixels": _AT_LEAST_ONE,
    "DepthLookupConfig.mode_min_fraction": ("in [0, 1]", lambda v: 0 <= v <= 1),
    "DepthLookupConfig.centre_offset_factor": ("in [0, 1]", lambda v: 0 <= v <= 1),
    "DetectionConfig.smoothing_sigma_px": ("in [0, 20] px", lambda v: 0 <= v <= 20),
    "DepthCueConfig.baseline_ms": _POSITIVE,
    "DepthCueConfig.max_regions": _AT_LEAST_ONE,
    "DepthCueConfig.min_filter_px": ("odd (a centred square) or below 2 (none)", lambda v: v < 2 or v % 2 == 1),
    "DepthCueConfig.grow_fraction": ("in (0, 1]", lambda v: 0 < v <= 1),
    "DepthCueConfig.grow_depth_m": _NON_NEGATIVE,
    "DepthCueConfig.noise_rel": _NON_NEGATIVE,
    "DepthCueConfig.noise_quad_per_m": _NON_NEGATIVE,
    "ApfConfig.d_att_m": _POSITIVE,
    "ApfConfig.v_max_m_s": _POSITIVE,
    "ApfConfig.horizon_s": _NON_NEGATIVE,
    "ApfConfig.r_uav_m": _NON_NEGATIVE,
    "KinematicUavConfig.dt_s": _POSITIVE,
    "KinematicUavConfig.tau_s": _POSITIVE,
    "KinematicUavConfig.a_max_m_s2": _POSITIVE,
    "KinematicUavConfig.v_max_m_s": _POSITIVE,
    "KinematicUavConfig.yaw_rate_max_rad_s": _POSITIVE,
    "ScenarioConfig.time_limit_s": _POSITIVE,
    "ScenarioConfig.goal_tolerance_m": _POSITIVE,
    "ScenarioConfig.latency_s": _NON_NEGATIVE,
    "ScenarioConfig.pos_noise_m": _NON_NEGATIVE,
    "ScenarioConfig.vel_noise_m_s": _NON_NEGATIVE,
    "PlanningConfig.replay_dt_s": _POSITIVE,
}
"""Value ranges checked when a configuration file sets the key (a zero time step or a huge blur
kernel would divide by zero, hang or exhaust the memory instead of failing with a message). The
core classes check what they need again (they are usable without a file), but only here does the
message name the file."""

_ORDERED: dict[str, tuple[str, str, bool]] = {
    "CompensationConfig": ("depth_min_m", "depth_max_m", False),
    "SimConfig": ("depth_min_m", "depth_max_m", False),
    "ThresholdConfig": ("tau_min", "tau_max", True),
    "DepthLookupConfig": ("min_m", "max_m", False),
}
"""Pairs of keys that must come in this order (lower < upper; or equal where the third item says
so: τ pinned by tau_min = tau_max), checked as `_RANGES`."""


def from_dict(cls: type, data: Any, where: str = "config") -> Any:
    """Plain dict → dataclass `cls`, checking names, types and `_RANGES`; missing keys keep their defaults."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}")
    kwargs = {k: _coerce(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    for k, v in kwargs.items():
        rule = _RANGES.get(f"{cls.__name__}.{k}")
        if rule is not None and v is not None and not rule[1](v):
            raise InputError(f"{where}.{k}: must be {rule[0]}, got {v!r}")
    out = cls(**kwargs)
    pair = _ORDERED.get(cls.__name__)
    if pair is not None:
        lo, hi, equal_ok = pair
        a, b = getattr(out, lo), getattr(out, hi)
        if not (a < b or (equal_ok and a == b)):
            raise InputError(f"{where}: {lo} must be below {hi}{' or equal' if equal_ok else ''}, got {a!r} and {b!r}")
    return out


def dump_yaml(config: Any) -> str:
    """The configuration as YAML text."""
    return yaml.safe_dump(to_dict(config), sort_keys=False)


class _UniqueKeyLoader(yaml.SafeLoader):
    """`yaml.SafeLoader` that refuses a key given twice in one mapping (the last would win silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def safe_load_unique(text: str) -> Any:
    """`yaml.safe_load`, but a key given twice in a mapping is a `yaml.YAMLError`."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


def read_yaml(path: str | Path, what: str) -> Any:
    """A YAML file's content; `InputError` naming the file when it cannot be read, is not text or
    not valid YAML (a key given twice included). `what`: the file's role, for the message."""
    path = Path(path)
    try:
        return safe_load_unique(path.read_text())
    except FileNotFoundError:
        raise InputError(f"cannot read {what}: no such file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", path) from None
    except UnicodeDecodeError:
        raise InputError(f"{what} is not a text file (YAML expected)", path) from None
    except yaml.YAMLError as exc:
        mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
        if mark is not None and problem:  # where and what (the first line alone said "while parsing ...")
            raise InputError(f"{what} is not valid YAML at line {mark.line + 1}, column {mark.column + 1}: "
                             f"{problem}", path) from None
        raise InputError(f"{what} is not valid YAML: {str(exc).splitlines()[0]}", path) from None


def load_yaml(path: str | Path, cls: type = Config) -> Any:
    """Read a YAML configuration file into `cls` (default `Config`)."""
    path = Path(path)
    data = read_yaml(path, "configuration") or {}
    try:
        return from_dict(cls, data)
    except InputError as exc:
        raise InputError(exc.message, path) from None
