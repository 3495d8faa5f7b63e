"""Detections to 3D, tracking in the world frame, prediction and collision test (SPEC §5.6–5.8).

Frames: camera optical C (x right, y down, z forward), world W (z up). A pose `R_world_cam`,
`p_world_cam` maps C into W: p_W = R_world_cam @ p_C + p_world_cam. Depth images here are z-depth
in metres (NaN invalid) on the event camera's undistorted pixel grid (the ideal pinhole `K` of the
compensated events). Registration of the depth camera into the event camera is done elsewhere
(`evproc.compensation.DepthRegistration`, raw grid); `depth_on_undistorted_grid` resamples it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from evproc.config import CollisionConfig, DepthLookupConfig, TrackerConfig
from evproc.detection import Detection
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


def nearest_depth_mode(depths_m: np.ndarray, cfg: DepthLookupConfig) -> float | None:
    """Depth (m) of the nearest significant mode of `depths_m` (as FAST-Dynamic-Vision does).

    Valid depths (finite, in [min_m, max_m]) are binned by `bin_m`; a bin is significant with at
    least `mode_min_pixels` and `mode_min_fraction` of the valid depths. From the nearest
    significant bin the histogram is followed uphill to its peak; the depths within one bin of the
    peak form the mode, whose median is returned. None when no bin is significant. A plain mean
    would mix in the background behind the obstacle.
    """
    d = depths_m[np.isfinite(depths_m)]
    d = d[(d >= cfg.min_m) & (d <= cfg.max_m)]
    if d.size < cfg.mode_min_pixels:
        return None
    bins = ((d - cfg.min_m) / cfg.bin_m).astype(np.int64)
    hist = np.bincount(bins)
    need = max(cfg.mode_min_pixels, cfg.mode_min_fraction * d.size)
    significant = np.flatnonzero(hist >= need)
    if significant.size == 0:
        return None
    k = int(significant[0])
    while k + 1 < hist.size and hist[k + 1] > hist[k]:
        k += 1
    in_mode = np.abs(bins - k) <= 1
    return float(np.median(d[in_mode]))


def detection_depth(
    depth_m: np.ndarray, det: Detection, cfg: DepthLookupConfig
) -> float | None:
    """Nearest significant depth mode (m) inside the detection's enlarged oriented rectangle.

    `depth_m`: H×W z-depth in metres registered into the event camera, NaN invalid.
    """
    h, w = depth_m.shape
    x0, y0, x1, y1 = det.pixel_bounds(w, h, cfg.roi_scale, cfg.roi_pad_px)
    if x1 <= x0 or y1 <= y0:
        return None
    roi = depth_m[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inside = det.contains(xx, yy, cfg.roi_scale, cfg.roi_pad_px)
    return nearest_depth_mode(roi[inside], cfg)


def bearing(u_px: float, v_px: float, K: np.ndarray) -> np.ndarray:
    """K⁻¹ [u, v, 1]: the ray through an undistorted pixel, in C, scaled to z = 1."""
    return np.linalg.solve(np.asarray(K, dtype=np.float64), np.array([u_px, v_px, 1.0]))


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

    z = nearest significant depth mode in the enlarged rectangle; surface point P_s = z·K⁻¹[c, 1]
    (c = rectangle centre); radius r = z·(width/2)/f (width = long side, f = mean focal length);
    centre P_C = P_s + factor·r·b̂, b̂ the unit bearing; P_W = R_world_cam P_C + p_world_cam.
    None without a depth mode.
    """
    z = detection_depth(depth_m, det, cfg)
    if z is None:
        return None
    K = np.asarray(K, dtype=np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    ray = bearing(det.cx_px, det.cy_px, K)
    radius = z * 0.5 * det.width_px / f
    p_cam = z * ray + cfg.centre_offset_factor * radius * ray / np.linalg.norm(ray)
    p_world = np.asarray(R_world_cam, dtype=np.float64) @ p_cam + np.asarray(p_world_cam,
                                                                            dtype=np.float64)
    return Located(z, float(radius), p_cam, p_world)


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
    first, then smallest distance), updates, starts a tentative track per unused detection,
    confirms after `birth_hits` hits (ids 1, 2, … in confirmation order) and drops tentative
    tracks after `tentative_max_misses` and confirmed ones after `death_misses` consecutive misses.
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

    def _correct(self, tr: _Track, z: np.ndarray) -> None:
        S = _H @ tr.P @ _H.T + self._R
        G = tr.P @ _H.T @ np.linalg.inv(S)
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
        for i, tr in enumerate(self._tracks):
            S_inv = np.linalg.inv(_H @ tr.P @ _H.T + self._R)
            for j, (z, _) in enumerate(meas):
                y = z - tr.x[:3]
                d2 = float(y @ S_inv @ y)
                if d2 <= cfg.gate_chi2 and float(np.linalg.norm(y)) <= cfg.gate_max_m:
                    pairs.append((tr.track_id is None, d2, i, j))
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
                self._correct(tr, meas[j][0])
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
