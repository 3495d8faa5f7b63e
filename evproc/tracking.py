"""Detections to 3D, tracking in the world frame, prediction and collision test (SPEC §5.6–5.8).

Frames: camera optical C (x right, y down, z forward), world W (z up). A pose `R_world_cam`,
`p_world_cam` maps C into W: p_W = R_world_cam @ p_C + p_world_cam. Depth images here are z-depth
in metres (NaN invalid) on the event camera's undistorted pixel grid (the ideal pinhole `K` of the
compensated events). Registration of the depth camera into the event camera is done elsewhere
(`evproc.compensation.DepthRegistration`, raw grid); `depth_on_undistorted_grid` resamples it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from evproc.config import CollisionConfig, DepthLookupConfig, DetectionConfig, TrackerConfig
from evproc.detection import Detection, DetectionResult, detect
from evproc.errors import InputError
from evproc.geometry import pinhole_rays, project_points
from evproc.types import CameraModel

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# 3D from depth (SPEC §5.6)


def raw_pixel_map(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Raw (distorted) pixel position of every pixel of the undistorted grid (same W×H and `K`).

    Float32 H×W maps for `cv2.remap`: `map_x[v, u], map_y[v, u]` = where the ray through
    undistorted pixel (u, v) lands on the sensor.
    """
    ys, xs = np.mgrid[0:camera.height, 0:camera.width]
    x, y, _ = project_points(pinhole_rays(camera, xs.ravel(), ys.ravel()), camera, distort=True)
    shape = (camera.height, camera.width)
    return x.reshape(shape).astype(np.float32), y.reshape(shape).astype(np.float32)


def depth_on_undistorted_grid(
    depth_raw_m: np.ndarray, maps: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Depth registered on the event camera's raw pixel grid (what `DepthRegistration.register`
    returns) → the same z-depth on the undistorted grid of the compensated events (nearest
    pixel; NaN outside the sensor). `maps` from `raw_pixel_map`."""
    return cv2.remap(np.asarray(depth_raw_m, dtype=np.float32), maps[0], maps[1],
                     interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float("nan"))


def _depth_mode(
    depths_m: np.ndarray, cfg: DepthLookupConfig
) -> tuple[float, float, np.ndarray] | None:
    """(lower, upper bound (m), member depths) of the nearest significant depth mode: the nearest
    bin that with its two neighbours (a mode's members) holds enough of the depths, followed uphill
    bin by bin to its peak. A bin alone was tested before: a ball's surface often spans two bins,
    each too small, and the wall behind won. (Followed uphill by the three-bin sums instead, a
    wall just behind the ball pulls the peak toward it.) The peak's own three bins must hold
    enough too, else the next significant bin past it is tried (two specks two bins apart passed
    together, and the climb kept one)."""
    d = depths_m[(depths_m >= cfg.min_m) & (depths_m <= cfg.max_m)]  # NaN compares False
    if d.size == 0 or d.size < cfg.mode_min_pixels:
        return None
    bins = ((d - cfg.min_m) * (1.0 / cfg.bin_m)).astype(np.int64)
    hist = np.bincount(bins)
    mode = np.convolve(hist, np.ones(3, dtype=np.int64))[1:-1]  # mode[k] = hist[k-1] + hist[k] + hist[k+1]
    need = max(cfg.mode_min_pixels, cfg.mode_min_fraction * d.size)
    k = -1
    for start in np.flatnonzero(mode >= need):
        if start <= k:  # (within the last climb)
            continue
        k = int(start)
        while k + 1 < hist.size and hist[k + 1] > hist[k]:
            k += 1
        if mode[k] >= need:
            break
    else:
        return None
    lo = cfg.min_m + (k - 1) * cfg.bin_m
    hi = cfg.min_m + (k + 2) * cfg.bin_m
    return lo, hi, d[np.abs(bins - k) <= 1]


def nearest_depth_mode(depths_m: np.ndarray, cfg: DepthLookupConfig) -> float | None:
    """Depth (m) of the nearest significant mode of `depths_m` (as FAST-Dynamic-Vision does).

    Valid depths (finite, in [min_m, max_m]) are binned by `bin_m`; a bin is significant with at
    least `mode_min_pixels` and `mode_min_fraction` of the valid depths. From the nearest
    significant bin the histogram is followed uphill to its peak; the depths within one bin of the
    peak form the mode, whose median is returned. None when no bin is significant. A plain mean
    would mix in the background behind the obstacle.
    """
    found = _depth_mode(np.asarray(depths_m, dtype=np.float64).ravel(), cfg)
    return None if found is None else float(np.median(found[2]))


@dataclass(frozen=True, slots=True)
class DepthMode:
    """A detection's depth: median z-depth (m) of the nearest significant mode in its ROI, and
    the obstacle's silhouette in depth when found (pixel count, centroid in undistorted px)."""

    depth_m: float
    n_pixels: int = 0
    u_px: float | None = None
    v_px: float | None = None
    cut: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    """For a silhouette cut by the image's edge: its outer outline off the edge (u, v, px) and its
    pixels (u, v, px) with their z-depths (m), from which `locate` fits the sphere (its centroid and
    median depth are not the whole disc's then)."""


def _silhouette(
    depth_m: np.ndarray, lo: float, hi: float, inside_roi: np.ndarray,
    roi_box: tuple[int, int, int, int], f_px: float, z: float, cfg: DepthLookupConfig,
) -> DepthMode | None:
    """The connected pixels with depth in [lo, hi) that touch the mode's pixels in the ROI.

    Searched in the ROI's box grown on each side by the diameter of an obstacle of
    `max_obstacle_radius_m` at depth z (at least by the ROI's size); None when the silhouette is
    wider than such an obstacle or reaches the search box's edge inside the image (background).
    """
    h, w = depth_m.shape
    x0, y0, x1, y1 = roi_box
    grow = int(max(x1 - x0, y1 - y0, 2.0 * f_px * cfg.max_obstacle_radius_m / z)) + 1
    sx0, sy0, sx1, sy1 = max(0, x0 - grow), max(0, y0 - grow), min(w, x1 + grow), min(h, y1 + grow)
    win = depth_m[sy0:sy1, sx0:sx1]
    with np.errstate(invalid="ignore"):
        band = ((win >= lo) & (win < hi)).view(np.uint8)
    # (connectedComponentsWithStats costs ~6x more than the plain labelling here)
    _, labels = cv2.connectedComponents(band, connectivity=8, ltype=cv2.CV_32S)
    seeds = labels[y0 - sy0:y1 - sy0, x0 - sx0:x1 - sx0][inside_roi]
    seeds = seeds[seeds > 0]
    if seeds.size == 0:
        return None
    if not (seeds == seeds[0]).all():  # usually one component: skip the sort
        seeds = np.unique(seeds)
    member = (labels == seeds[0] if seeds.size == 1 else np.isin(labels, seeds)).view(np.uint8)
    bx, by, bw, bh = cv2.boundingRect(member)
    bx0, by0, bx1, by1 = bx + sx0, by + sy0, bx + bw + sx0, by + bh + sy0
    if ((bx0 == sx0 and sx0 > 0) or (by0 == sy0 and sy0 > 0) or (bx1 == sx1 and sx1 < w)
            or (by1 == sy1 and sy1 < h)):
        return None
    pts = cv2.findNonZero(member).reshape(-1, 2)
    xs, ys = pts[:, 0], pts[:, 1]
    n = int(xs.size)
    if np.sqrt(n / np.pi) > f_px * cfg.max_obstacle_radius_m / z:
        return None
    median = float(np.median(win[ys, xs]))
    mode = DepthMode(median, n, float(xs.mean() + sx0), float(ys.mean() + sy0))
    if bx0 == 0 or by0 == 0 or bx1 == w or by1 == h:  # cut by the image's edge: the centroid is not the centre
        contours, _ = cv2.findContours(member, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)  # (not holes' edges)
        ou, ov = np.concatenate([c.reshape(-1, 2) for c in contours]).T + np.array([[sx0], [sy0]])
        off_edge = (ou > 0) & (ov > 0) & (ou < w - 1) & (ov < h - 1)
        if np.count_nonzero(off_edge) >= 8:
            return dataclasses.replace(mode, cut=(ou[off_edge].astype(np.float64), ov[off_edge].astype(np.float64),
                                                  (xs + sx0).astype(np.float64), (ys + sy0).astype(np.float64),
                                                  win[ys, xs].astype(np.float64)))
    return mode


def _unit_bearings(u: np.ndarray, v: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit bearings (n, 3) in C of undistorted pixels (K upper triangular, skew allowed)."""
    yn = (v - K[1, 2]) / K[1, 1]
    rays = np.column_stack([(u - K[0, 2] - K[0, 1] * yn) / K[0, 0], yn, np.ones_like(yn)])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _near_surface_range(cos_t: np.ndarray | float, sin2_a: float) -> np.ndarray | float:
    """t(θ)/D = cos θ − √(sin²α − sin²θ): the range along a ray θ off a sphere's axis to its near
    surface, per unit centre distance D (silhouette cone's half-angle α, sin α = r/D; θ ≤ α)."""
    return cos_t - np.sqrt(np.maximum(sin2_a - (1.0 - cos_t * cos_t), 0.0))


def _sphere_of_cut_silhouette(cut: tuple[np.ndarray, ...], K: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """(unit axis, sin α, D (m)) of the sphere whose silhouette, cut by the image's edge, is `cut`
    (`DepthMode.cut`). Its outline's bearings b̂ lie on the cone b̂·â = cos α: b̂·n = 1 with
    n = â/cos α (least squares, exact off the optical axis, where the sphere's image is an
    ellipse). A pixel θ off the axis meets the surface at R = D·(cos θ − √(sin²α − sin²θ)): each
    gives D, the median of those in the inner half of the disc's area (the limb's are
    ill-conditioned), else of all. None when the fit is no cone in front of the camera. (A ball
    passing the camera leaves through the image's side: its centroid put it 0.12 m inward at 1.5 m.)"""
    ou, ov, pu, pv, z = cut
    n_vec, *_ = np.linalg.lstsq(_unit_bearings(ou, ov, K), np.ones(ou.size), rcond=None)
    norm_n = float(np.linalg.norm(n_vec))
    if not (np.isfinite(norm_n) and norm_n > 1.0):
        return None
    axis = n_vec / norm_n
    cos_a = 1.0 / norm_n
    sin2_a = 1.0 - cos_a * cos_a
    if axis[2] <= 0.0:
        return None
    b = _unit_bearings(pu, pv, K)
    cos_t = b @ axis
    sin2_t = np.clip(1.0 - cos_t * cos_t, 0.0, None)
    ok = sin2_t <= 0.5 * sin2_a
    if np.count_nonzero(ok) < 3:
        ok = sin2_t < sin2_a
    if not ok.any():
        return None
    ranges = z[ok] / b[ok, 2]  # z-depth → range along each bearing
    d = float(np.median(ranges / _near_surface_range(cos_t[ok], sin2_a)))
    return (axis, float(np.sqrt(sin2_a)), d) if np.isfinite(d) and d > 0 else None


def _roi_mask(
    det: Detection, width: int, height: int, cfg: DepthLookupConfig
) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """The depth ROI as a uint8 mask over its pixel box (x0, y0, x1, y1): the detection's
    rectangle, oriented as detected, both sides = roi_scale·(long side) + roi_pad_px."""
    side = cfg.roi_scale * det.width_px + cfg.roi_pad_px
    box = cv2.boxPoints(((det.cx_px, det.cy_px), (side, side), det.angle_deg))
    x0 = max(0, int(np.floor(box[:, 0].min())))
    y0 = max(0, int(np.floor(box[:, 1].min())))
    x1 = min(width, int(np.ceil(box[:, 0].max())) + 1)
    y1 = min(height, int(np.ceil(box[:, 1].max())) + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    pts = np.rint((box - (x0, y0)) * 16).astype(np.int32)  # 4 fractional bits
    cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=4)
    return mask, (x0, y0, x1, y1)


def detection_depth(
    depth_m: np.ndarray, det: Detection, cfg: DepthLookupConfig, f_px: float | None = None
) -> DepthMode | None:
    """Depth of a detection from the registered depth image (SPEC §5.6).

    The nearest significant depth mode inside the enlarged rectangle: the detection's rectangle,
    oriented as detected, with both sides set to `roi_scale`·(long side) + `roi_pad_px` (the
    detected region is often only the leading crescent of a moving obstacle: its long side spans
    the obstacle, its short side does not). With `centre_from_depth` and the focal length `f_px`,
    the mode's pixels are grown into the obstacle's whole silhouette in depth (`_silhouette`),
    whose median depth, area and centroid are returned. `depth_m`: H×W z-depth (m) on the
    undistorted grid, NaN invalid.
    """
    h, w = depth_m.shape
    roi = _roi_mask(det, w, h, cfg)
    if roi is None:
        return None
    mask, (x0, y0, x1, y1) = roi
    inside = mask.view(bool)
    found = _depth_mode(depth_m[y0:y1, x0:x1][inside], cfg)
    if found is None:
        return None
    lo, hi, members = found
    if cfg.centre_from_depth and f_px is not None:
        z_guess = 0.5 * (lo + hi)
        sil = _silhouette(depth_m, lo, hi, inside, (x0, y0, x1, y1), f_px, z_guess, cfg)
        if sil is not None:
            return sil
    return DepthMode(float(np.median(members)))


def bearing(u_px: float, v_px: float, K: np.ndarray) -> np.ndarray:
    """K⁻¹ [u, v, 1]: the ray through an undistorted pixel, in C, scaled to z = 1 (K upper
    triangular, skew allowed)."""
    yn = (v_px - K[1, 2]) / K[1, 1]
    return np.array([(u_px - K[0, 2] - K[0, 1] * yn) / K[0, 0], yn, 1.0])


@dataclass(frozen=True, slots=True)
class Located:
    """A detection in 3D: surface z-depth used (m), radius (m), centre in C and in W (m)."""

    depth_m: float
    radius_m: float
    p_cam_m: np.ndarray
    p_world_m: np.ndarray


def locate(
    det: Detection,
    depth_m: np.ndarray,
    K: np.ndarray,
    R_world_cam: np.ndarray,
    p_world_cam: np.ndarray,
    cfg: DepthLookupConfig,
) -> Located | None:
    """The obstacle's centre in C and W from a detection and the registered depth (SPEC §5.6).

    z, image centre c and radius r_px: from the obstacle's silhouette in depth when
    `detection_depth` finds it (median depth, centroid, √(n/π): whole even when only part of the
    obstacle made events), else the nearest mode's median depth, the rectangle's centre and half
    its long side. Surface point P_s = z·K⁻¹[c, 1], at range R_s = ‖P_s‖. A sphere of radius r
    whose centre is D away subtends sin α = r/D, and the median depth of its silhouette lies at
    D·(1 − sin α/√2)/(1 + tan²α/2) (the depth at the half-area radius of the disc). So, with tan α =
    r_px/f (f the mean focal length) and k = `centre_offset_factor` (1/√2 for a sphere):
    D = R_s·(1 + tan²α/2)/(1 − k·sin α), r = D·sin α, centre P_C = D·b̂ (b̂ the unit bearing);
    P_W = R_world_cam P_C + p_world_cam. None without a depth mode. (r = z·r_px/f, the far-field
    limit, made a 0.5 m ball at 2 m 18 % small and 6 cm near.)
    """
    K = np.asarray(K, dtype=np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    mode = detection_depth(depth_m, det, cfg, f_px=f)
    if mode is None:
        return None
    z = mode.depth_m
    u, v, r_px = det.cx_px, det.cy_px, 0.5 * det.width_px
    if mode.u_px is not None and mode.v_px is not None:
        u, v, r_px = mode.u_px, mode.v_px, float(np.sqrt(mode.n_pixels / np.pi))
    ray = bearing(u, v, K)
    tan_a = r_px / f
    sin_a = tan_a / math.sqrt(1.0 + tan_a * tan_a)
    if mode.cut is not None:
        sphere = _sphere_of_cut_silhouette(mode.cut, K)
        if sphere is not None and sphere[2] * sphere[1] <= cfg.max_obstacle_radius_m:  # (else: a straight edge)
            axis, sin_c, d_centre = sphere
            r = d_centre * sin_c  # the surface on the axis is r before the centre (its z-depth: × axis z)
            return _centre((d_centre - r) * float(axis[2]), axis / axis[2], r, R_world_cam, p_world_cam, cfg,
                           offset_m=r)
    range_s = z * float(np.linalg.norm(ray))
    d_centre = range_s * (1.0 + 0.5 * tan_a * tan_a) / (1.0 - cfg.centre_offset_factor * sin_a)  # k ≤ 1
    return _centre(z, ray, d_centre * sin_a, R_world_cam, p_world_cam, cfg, offset_m=d_centre - range_s)


def _centre(z: float, ray: np.ndarray, radius: float, R_world_cam: np.ndarray, p_world_cam: np.ndarray,
            cfg: DepthLookupConfig, offset_m: float | None = None) -> Located:
    """The obstacle seen at depth `z` on `ray` (C, z = 1): surface point z·ray, centre `offset_m`
    (default `centre_offset_factor`·radius) further along the ray; in C and in W."""
    ray = np.asarray(ray, dtype=np.float64)
    offset = cfg.centre_offset_factor * radius if offset_m is None else offset_m
    p_cam = z * ray + offset * ray / np.linalg.norm(ray)
    p_world = np.asarray(R_world_cam, dtype=np.float64) @ p_cam + np.asarray(p_world_cam, dtype=np.float64)
    return Located(z, float(radius), p_cam, p_world)


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """The q-quantile of `values` with `weights` (> 0), interpolated between the sorted values'
    weight midpoints (for equal weights and q = ½: `np.median`)."""
    order = np.argsort(values)
    cw = np.cumsum(weights[order])
    return float(np.interp(q * cw[-1], cw - 0.5 * weights[order], values[order]))


def locate_points(
    points_world_m: np.ndarray,
    R_world_cam: np.ndarray,
    p_world_cam: np.ndarray,
    cfg: DepthLookupConfig,
) -> Located | None:
    """The centre of a sphere whose visible surface points are known (W, m; the depth-motion
    cue's regions, back-projected from a pixel grid), seen from the camera at (`R_world_cam`,
    `p_world_cam`): as `locate`, with the points instead of a depth lookup. Exact up to sampling at
    any distance, on or off the optical axis, from the geometry of `_sphere_of_cut_silhouette`:
    silhouette cone of half-angle α about â, sin α = r/D, and a ray θ off â meets the near surface
    at range t(θ) = D·(cos θ − √(sin²α − sin²θ)), increasing in θ.

    A point's unit bearing b̂ weighs w = b̂_z³, its pixel's solid angle (the grid is uniform in the
    image plane), so the bearings cover the cone's cap uniformly, where cos θ is uniform on
    [cos α, 1] (Archimedes' hat-box theorem). Hence â ∥ Σw·b̂, 1 − cos α = Σw‖b̂ − â‖²/Σw (far: the
    image's mean squared radius, tan²α/2), and the w-weighted q-quantile t_q of the ranges ‖P‖ lies
    at cos θ_q = 1 − q(1 − cos α): D = t_q/(cos θ_q − √(cos²θ_q − cos²α)), r = D·sin α, centre D·â.
    q = 1 − k², k = `centre_offset_factor` (the median for k = √½), keeps the far-field limit,
    centre = t_q + k·r. `depth_m`: the points' median z-depth. One point or one bearing: radius 0;
    None when no point is in front or cos α ≤ 0 (no sphere seen from outside). (The far-field
    rule alone, r = √2·RMS lateral distance, made a 0.3 m ball at 1 m 0.244 m.)"""
    R = np.asarray(R_world_cam, dtype=np.float64)
    P = (np.asarray(points_world_m, dtype=np.float64) - np.asarray(p_world_cam, dtype=np.float64)) @ R
    P = P[P[:, 2] > 1e-3]
    if P.shape[0] == 0:
        return None
    t = np.linalg.norm(P, axis=1)
    b = P / t[:, None]
    w = b[:, 2] ** 3
    axis = w @ b
    axis /= np.linalg.norm(axis)
    chord = b - axis
    h = float(w @ np.einsum("ij,ij->i", chord, chord) / w.sum())  # 1 − cos α
    if not h < 1.0:
        return None
    q = 1.0 - cfg.centre_offset_factor ** 2
    sin2_a = h * (2.0 - h)
    d = _weighted_quantile(t, w, q) / float(_near_surface_range(1.0 - q * h, sin2_a))  # cos θ_q = 1 − q·h
    z = float(np.median(P[:, 2]))
    return _centre(z, axis / axis[2], d * math.sqrt(sin2_a), R, p_world_cam, cfg, offset_m=d - z / float(axis[2]))


# ---------------------------------------------------------------------------------------------
# Tracking in W (SPEC §5.7)


@dataclass(frozen=True, slots=True)
class TrackState:
    """A confirmed track at `t_ns`, in W: position (m), velocity (m/s), radius (m).

    `misses`: consecutive windows without a detection (0 when updated now); `detection_index`:
    index of the detection that updated it in this `update` call, None when it coasted;
    `covariance`: 6×6 of (position, velocity).
    """

    track_id: int
    t_ns: int
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    radius_m: float
    hits: int
    misses: int
    detection_index: int | None
    covariance: np.ndarray

    def predict(self, tau_s: float) -> np.ndarray:
        """Position after `tau_s` seconds at constant velocity: p + v·τ (SPEC §5.7)."""
        return self.position_m + self.velocity_m_s * tau_s

    def predict_many(self, tau_s: np.ndarray) -> np.ndarray:
        """Positions (N×3) after each of the `tau_s` (N,) seconds."""
        tau = np.asarray(tau_s, dtype=np.float64)[:, None]
        return self.position_m[None, :] + tau * self.velocity_m_s[None, :]


class _Track:
    __slots__ = ("x", "P", "t_ns", "hits", "misses", "track_id", "radius_sum", "radius_n")

    def __init__(self, t_ns: int, p: np.ndarray, radius: float, cfg: TrackerConfig) -> None:
        self.x = np.concatenate([p, np.zeros(3)])
        self.P = np.diag([cfg.meas_sigma_m ** 2] * 3 + [cfg.init_speed_sigma_m_s ** 2] * 3)
        self.t_ns = t_ns
        self.hits = 1
        self.misses = 0
        self.track_id: int | None = None
        self.radius_sum = radius
        self.radius_n = 1


_H = np.hstack([np.eye(3), np.zeros((3, 3))])


class Tracker:
    """Constant-velocity Kalman tracker of obstacle centres in W (SPEC §5.7). Deterministic.

    Each `update` predicts every track to the window time, associates detections by gated global
    nearest neighbour (Mahalanobis gate `gate_chi2` and distance gate `gate_max_m`, confirmed tracks
    first, then the smallest d² + ln|S|, the negative log-likelihood of the pair up to a constant:
    by d² alone an uncertain track, a coasting or new one, took a nearby track's detection),
    updates, starts a tentative track per unused detection, confirms after `birth_hits` hits
    (ids 1, 2, … in confirmation order) and drops tentative tracks after `tentative_max_misses`
    and confirmed ones after `death_misses` consecutive misses.
    """

    def __init__(self, cfg: TrackerConfig) -> None:
        self.cfg = cfg
        self._tracks: list[_Track] = []
        self._next_id = 1
        self._t_ns: int | None = None
        self._R = np.eye(3) * cfg.meas_sigma_m ** 2

    def _predict(self, tr: _Track, t_ns: int) -> None:
        dt = (t_ns - tr.t_ns) * 1e-9
        if dt <= 0:
            return
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        q = self.cfg.accel_sigma_m_s2 ** 2
        Q = np.zeros((6, 6))
        Q[:3, :3] = np.eye(3) * (q * dt ** 4 / 4)
        Q[:3, 3:] = Q[3:, :3] = np.eye(3) * (q * dt ** 3 / 2)
        Q[3:, 3:] = np.eye(3) * (q * dt ** 2)
        tr.x = F @ tr.x
        tr.P = F @ tr.P @ F.T + Q
        tr.t_ns = t_ns

    def _correct(self, tr: _Track, z: np.ndarray, S_inv: np.ndarray) -> None:
        G = tr.P[:, :3] @ S_inv  # P Hᵀ S⁻¹ with H = [I 0]
        tr.x = tr.x + G @ (z - tr.x[:3])
        A = np.eye(6) - G @ _H
        tr.P = A @ tr.P @ A.T + G @ self._R @ G.T  # Joseph form

    def update(
        self, t_ns: int, detections_world: Sequence[tuple[np.ndarray, float]]
    ) -> list[TrackState]:
        """Advance to `t_ns` with this window's detections [(centre in W (m), radius (m)), …].

        Returns the confirmed tracks alive after the update, by track id.
        """
        t_ns = int(t_ns)
        if self._t_ns is not None and t_ns < self._t_ns:
            raise InputError(f"tracker time went back from {self._t_ns} to {t_ns} ns")
        self._t_ns = t_ns
        cfg = self.cfg
        meas = [(np.asarray(p, dtype=np.float64).reshape(3), float(r))
                for p, r in detections_world]
        for tr in self._tracks:
            self._predict(tr, t_ns)

        # Gated candidate pairs, then greedy global nearest neighbour.
        pairs = []
        S_invs = []
        for i, tr in enumerate(self._tracks):
            S = tr.P[:3, :3] + self._R  # H P Hᵀ + R
            S_inv = np.linalg.inv(S)
            S_invs.append(S_inv)
            log_det_S = float(np.linalg.slogdet(S)[1])
            for j, (z, _) in enumerate(meas):
                y = z - tr.x[:3]
                d2 = float(y @ S_inv @ y)
                if d2 <= cfg.gate_chi2 and float(np.linalg.norm(y)) <= cfg.gate_max_m:
                    pairs.append((tr.track_id is None, d2 + log_det_S, i, j))
        pairs.sort()
        track_det: dict[int, int] = {}
        used: set[int] = set()
        for _, _, i, j in pairs:
            if i in track_det or j in used:
                continue
            track_det[i] = j
            used.add(j)

        survivors = []
        for i, tr in enumerate(self._tracks):
            j = track_det.get(i)
            if j is not None:
                self._correct(tr, meas[j][0], S_invs[i])
                tr.hits += 1
                tr.misses = 0
                tr.radius_sum += meas[j][1]
                tr.radius_n += 1
            else:
                tr.misses += 1
                limit = cfg.tentative_max_misses if tr.track_id is None else cfg.death_misses
                if tr.misses >= limit:
                    continue
            survivors.append((tr, j))
        for j, (z, r) in enumerate(meas):
            if j not in used:
                survivors.append((_Track(t_ns, z, r, cfg), j))
        self._tracks = [tr for tr, _ in survivors]

        states = []
        for tr, j in survivors:
            if tr.track_id is None and tr.hits >= cfg.birth_hits:
                tr.track_id = self._next_id
                self._next_id += 1
            if tr.track_id is not None:
                states.append(TrackState(
                    track_id=tr.track_id, t_ns=t_ns, position_m=tr.x[:3].copy(),
                    velocity_m_s=tr.x[3:].copy(), radius_m=tr.radius_sum / tr.radius_n,
                    hits=tr.hits, misses=tr.misses,
                    detection_index=j if tr.misses == 0 else None, covariance=tr.P.copy(),
                ))
        states.sort(key=lambda s: s.track_id)
        return states


# ---------------------------------------------------------------------------------------------
# Collision prediction (SPEC §5.8)


@dataclass(frozen=True, slots=True)
class CollisionPrediction:
    """Closest approach within the horizon: time t* (s from now), miss distance (m), flag."""

    t_closest_s: float
    miss_distance_m: float
    collision: bool


NO_COLLISION_TEST = CollisionPrediction(math.nan, math.nan, False)
"""A track's prediction in a window without the UAV's pose: not tested."""


def predict_collision(
    p_obstacle_m: np.ndarray,
    v_obstacle_m_s: np.ndarray,
    radius_obstacle_m: float,
    p_uav_m: np.ndarray,
    v_uav_m_s: np.ndarray,
    cfg: CollisionConfig,
) -> CollisionPrediction:
    """Closest approach of two constant-velocity points (SPEC §5.8), all in one frame (W).

    Δp = p_obs − p_uav, Δv = v_obs − v_uav; t* = −(Δp·Δv)/‖Δv‖² clipped to [0, horizon_s]
    (0 when ‖Δv‖ = 0); miss distance ‖Δp + Δv·t*‖; collision when it is below
    r_obstacle + r_uav + margin.
    """
    dp = np.asarray(p_obstacle_m, dtype=np.float64) - np.asarray(p_uav_m, dtype=np.float64)
    dv = np.asarray(v_obstacle_m_s, dtype=np.float64) - np.asarray(v_uav_m_s, dtype=np.float64)
    vv = float(dv @ dv)
    t_star = 0.0 if vv <= 1e-12 else float(np.clip(-(dp @ dv) / vv, 0.0, cfg.horizon_s))
    miss = float(np.linalg.norm(dp + dv * t_star))
    return CollisionPrediction(
        t_star, miss, miss < radius_obstacle_m + cfg.uav_radius_m + cfg.margin_m
    )


# ---------------------------------------------------------------------------------------------
# One window, all stages; the rows of detections.csv and tracks.csv (SPEC §8)

DETECTION_COLUMNS = ("t_ns", "window", "det_id", "track_id", "cx_px", "cy_px", "width_px",
                     "height_px", "angle_deg", "area_px", "depth_m", "x_c_m", "y_c_m", "z_c_m",
                     "x_w_m", "y_w_m", "z_w_m", "source")
"""SPEC §8's columns plus `source`: `events` (mean-timestamp detector) or `depth` (depth-motion cue)."""
TRACK_COLUMNS = ("t_ns", "window", "track_id", "x_w_m", "y_w_m", "z_w_m", "vx_w_m_s", "vy_w_m_s",
                 "vz_w_m_s", "radius_m", "hits", "misses", "ttc_s", "miss_distance_m",
                 "collision")


@dataclass(frozen=True)
class WindowPerception:
    """One window's perception: detector output, 3D per detection (None without depth), the
    confirmed tracks, one collision prediction per track, `tracker_inputs[j]` = index in
    `result.detections` of the tracker's j-th input, and the detections merged into another
    (`duplicate_of[i]` = the kept one)."""

    window: int
    t_ns: int
    result: DetectionResult
    located: list[Located | None]
    tracks: list[TrackState]
    collisions: list[CollisionPrediction]
    tracker_inputs: list[int]
    duplicate_of: dict[int, int]
    n_event_detections: int
    """`result.detections[:n]` come from the events, the rest from the depth-motion cue."""

    def source(self, i: int) -> str:
        """`events` or `depth`: which detector found `result.detections[i]`."""
        return "depth" if i >= self.n_event_detections else "events"

    def detection_rows(self) -> list[dict[str, object]]:
        """`detections.csv` rows (SPEC §8); `t_ns` = window end; empty 3D fields are None."""
        track_of = {self.tracker_inputs[s.detection_index]: s.track_id
                    for s in self.tracks if s.detection_index is not None}
        for i, j in self.duplicate_of.items():
            if j in track_of:
                track_of[i] = track_of[j]
        rows = []
        for i, (d, loc) in enumerate(zip(self.result.detections, self.located, strict=True)):
            pc = loc.p_cam_m if loc is not None else (None, None, None)
            pw = loc.p_world_m if loc is not None else (None, None, None)
            rows.append(dict(zip(DETECTION_COLUMNS, (
                self.t_ns, self.window, i, track_of.get(i), d.cx_px, d.cy_px, d.width_px,
                d.height_px, d.angle_deg, d.area_px, loc.depth_m if loc is not None else None,
                *(None if v is None else float(v) for v in pc),
                *(None if v is None else float(v) for v in pw), self.source(i)), strict=True)))
        return rows

    def track_rows(self) -> list[dict[str, object]]:
        """`tracks.csv` rows (SPEC §8): position and velocity in W, `ttc_s` = time of closest
        approach t* (s), miss distance (m), collision flag."""
        return [dict(zip(TRACK_COLUMNS, (
            self.t_ns, self.window, s.track_id, *map(float, s.position_m),
            *map(float, s.velocity_m_s), s.radius_m, s.hits, s.misses, c.t_closest_s,
            c.miss_distance_m, c.collision), strict=True))
            for s, c in zip(self.tracks, self.collisions, strict=True)]


def tum_line(state: TrackState) -> str:
    """One TUM trajectory line `t x y z 0 0 0 1` (seconds, metres in W) for `evo_ape`."""
    x, y, z = (float(v) for v in state.position_m)
    sec, ns = divmod(int(state.t_ns), 1_000_000_000)  # exact: a float of epoch seconds keeps ~0.2 µs
    return f"{sec}.{ns:09d} {x:.6f} {y:.6f} {z:.6f} 0 0 0 1"


class Perception:
    """Detection → 3D → tracking → collision test over consecutive windows (SPEC §5).

    `K`: the ideal pinhole of the compensated events. Stateful only through its tracker.
    """

    def __init__(self, cfg: DetectionConfig, K: np.ndarray) -> None:
        self.cfg = cfg
        self.K = np.asarray(K, dtype=np.float64)
        self.tracker = Tracker(cfg.tracking)

    def process(
        self,
        *,
        window: int,
        x: np.ndarray,
        y: np.ndarray,
        t_ns: np.ndarray,
        t_start_ns: int,
        t_end_ns: int,
        width: int,
        height: int,
        omega_norm_rad_s: float,
        v_norm_m_s: float,
        depth_m: np.ndarray | Callable[[], np.ndarray | None] | None,
        R_world_cam: np.ndarray,
        p_world_cam: np.ndarray,
        p_uav_world_m: np.ndarray | None,
        v_uav_world_m_s: np.ndarray | None,
        extra: Sequence[tuple[Detection, Located | None]] = (),
    ) -> WindowPerception:
        """One window. `x, y, t_ns`: compensated events (undistorted px); `depth_m`: z-depth on
        the undistorted grid, or a function returning it (called only when there are detections:
        registering a depth frame costs more than detecting); None: no depth for this window, so
        no 3D and the tracks coast. Pose of C in W at the window end; UAV position and velocity
        in W for the collision test (None: no pose, or no velocity, in this window, so no test:
        t* and the miss distance NaN, no flag; the origin of W stood in for the UAV before). `extra`: detections
        found elsewhere (the depth-motion cue's) with their 3D (`locate_points`), appended to the
        event detections for merging and tracking.
        """
        result = detect(x, y, t_ns, t_start_ns, t_end_ns, width, height, omega_norm_rad_s,
                        v_norm_m_s, self.cfg)
        n_events = len(result.detections)
        located: list[Located | None] = [None] * n_events
        if callable(depth_m):
            depth_m = depth_m() if n_events else None
        if depth_m is not None:
            located = [locate(d, depth_m, self.K, R_world_cam, p_world_cam, self.cfg.depth)
                       for d in result.detections]
        if extra:
            result = dataclasses.replace(result, detections=[*result.detections, *(d for d, _ in extra)])
            located += [loc for _, loc in extra]
        inputs, duplicate_of = merge_duplicates(result.detections, located)
        tracks = self.tracker.update(
            t_end_ns, [(located[i].p_world_m, located[i].radius_m) for i in inputs])
        if p_uav_world_m is None or v_uav_world_m_s is None:
            collisions = [NO_COLLISION_TEST] * len(tracks)
        else:
            collisions = [predict_collision(s.position_m, s.velocity_m_s, s.radius_m, p_uav_world_m,
                                            v_uav_world_m_s, self.cfg.collision) for s in tracks]
        return WindowPerception(window, int(t_end_ns), result, located, tracks, collisions,
                                inputs, duplicate_of, n_events)


def merge_duplicates(
    detections: Sequence[Detection], located: Sequence[Located | None]
) -> tuple[list[int], dict[int, int]]:
    """Fragments of one obstacle (a crescent split in two) locate to about the same centre: keep
    the largest detection of each group of overlapping spheres (centres closer than r_i + r_j).

    Returns (indices of the kept located detections, ascending; {dropped index: kept index}).
    """
    order = sorted(((i, loc) for i, loc in enumerate(located) if loc is not None),
                   key=lambda item: (-detections[item[0]].area_px, item[0]))
    kept: list[tuple[int, Located]] = []
    duplicate_of: dict[int, int] = {}
    for i, li in order:
        for j, lj in kept:
            if np.linalg.norm(li.p_world_m - lj.p_world_m) < li.radius_m + lj.radius_m:
                duplicate_of[i] = j
                break
        else:
            kept.append((i, li))
    return sorted(i for i, _ in kept), duplicate_of
