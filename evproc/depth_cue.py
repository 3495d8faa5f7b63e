"""Depth-motion cue: obstacles that come closer faster than the static scene would (beyond SPEC §5).

Why: the mean-timestamp image (SPEC §5.1) sees an obstacle only through its motion in the image. A
ball flying head-on barely moves in the image until it is close (in `ball`, under 4 px per 10 ms
window until about 2 m; README, detection), so the paper's method cannot see it in time. The depth
camera sees it to 18 m: its depth shrinks faster than the UAV's own motion explains.

Method, on the depth camera's own images (optical frame D, z-depth in m, NaN invalid), once per
depth frame k against the buffered frame j closest to `baseline_ms` earlier:
1. back-project every valid pixel of frame k, `P = D_k(x)·K_d⁻¹x̃`, and move it into camera j with
   the two poses: `P_j = R_wj^T (R_wk P + p_wk − p_wj)`;
2. sample frame j at the projection of `P_j` after a `min_filter_px` square minimum filter (the
   nearest depth around it: it absorbs a pixel or two of mapping error at depth edges, and a
   disoccluded background then reads nearer, never farther);
3. approach speed `s = (D_j^min(u_j) − z(P_j)) / Δt` (m/s): ≈ 0 (or < 0) for the static scene, the
   obstacle's closing speed beyond the UAV's for an obstacle coming at it;
4. mask `s > max(min_speed, k_sigma·√2·σ(z)/Δt)` (depth noise `σ(z) = σ_rel·z + q·z²` in both
   frames, q = `noise_quad_per_m`, 0 by default; a stereo camera's grows with z²), a 3×3
   median of the margin, no `border_px` margin at the image edges, 8-connected components of at
   least `min_area_px` pixels, each grown into the connected pixels that pass `grow_fraction` of
   that speed and lie within `grow_depth_m` of its seeds' median depth (hysteresis).
Each region's pixels are returned as 3D points in W; `to_detection` projects them into the event
camera at the window's end (its own pose: under fast rotation the few ms between the depth frame
and the window end move the image by pixels) as an oriented rectangle in undistorted pixels, so it
joins the event detections for merging and tracking; its 3D comes from the region's points
(`evproc.tracking.locate_points`). Pure numpy/OpenCV; the stateful `DepthMotionCue` keeps only
the last `baseline_ms` ×1.5 of depth frames.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from evproc.config import DepthCueConfig
from evproc.detection import Detection, _canonical
from evproc.errors import UsageError
from evproc.geometry import distort_normalized


@dataclass(frozen=True, slots=True)
class DepthPose:
    """A depth frame with the depth camera's pose in W at its time: p_W = R_world_depth·p_D + p."""

    t_ns: int
    depth_m: np.ndarray
    R_world_depth: np.ndarray
    p_world_depth_m: np.ndarray


@dataclass(frozen=True, slots=True)
class ApproachRegion:
    """One region of the depth image coming closer than the static scene: its pixels' 3D points in
    W (m) at the depth frame's time, their median depth (m) and approach speed (m/s), the baseline
    used (s)."""

    points_world_m: np.ndarray
    depth_m: float
    speed_m_s: float
    baseline_s: float


def approach_speed(
    current: DepthPose, previous: DepthPose, rays: np.ndarray, K_depth: np.ndarray, min_filter_px: int,
    D_depth: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pixel approach speed (m/s, H×W float32, NaN where unknown) of `current` against the
    older `previous` (steps 1–3 of the module doc). `rays`: (H·W, 3) undistorted rays of the depth
    pixels, z = 1; `D_depth`: the depth camera's plumb_bob coefficients (None or zeros: rectified).
    Depths ≤ 0 or NaN are invalid."""
    dt_s = (current.t_ns - previous.t_ns) * 1e-9
    if not dt_s > 0:
        raise UsageError(f"depth cue: the older frame ({previous.t_ns} ns) must precede the current one "
                         f"({current.t_ns} ns)")
    h, w = current.depth_m.shape
    d = current.depth_m.astype(np.float32, copy=False)
    R = previous.R_world_depth.T @ current.R_world_depth
    t = previous.R_world_depth.T @ (current.p_world_depth_m - previous.p_world_depth_m)
    distorted = D_depth is not None and bool(np.any(np.asarray(D_depth) != 0))
    K = np.asarray(K_depth, dtype=np.float64)
    # P_j = d·(R ray) + t, projected: (u·z, v·z, z) = d·(M ray) + c with M = K R, c = K t (rectified;
    # distorted: M = R, c = t, normalised coordinates). One cv2.transform, then contiguous planes
    # (strided (H, W, 3) arithmetic cost four times the rest)
    M, c = (R, t) if distorted else (K @ R, K @ t)
    u, v, Z = cv2.split(cv2.transform(np.asarray(rays, dtype=np.float32).reshape(h, w, 3), M.astype(np.float32)))
    for plane, offset in ((u, c[0]), (v, c[1]), (Z, c[2])):
        plane *= d
        plane += np.float32(offset)
    with np.errstate(invalid="ignore", divide="ignore"):  # z = 0: inf, then 0·inf: NaN (off the image)
        inv_z = np.reciprocal(Z)
        u *= inv_z
        v *= inv_z
    if distorted:  # raw pixels of a distorted image
        xn, yn = distort_normalized(u, v, D_depth)
        u = (xn * np.float32(K[0, 0]) + np.float32(K[0, 2])).astype(np.float32, copy=False)
        v = (yn * np.float32(K[1, 1]) + np.float32(K[1, 2])).astype(np.float32, copy=False)
    prev = previous.depth_m.astype(np.float32, copy=True)
    prev[~(prev > 0)] = np.inf  # invalid: no prediction there (NaN after the subtraction)
    if min_filter_px >= 2:
        prev = cv2.erode(prev, np.ones((min_filter_px, min_filter_px), np.uint8))
    # non-finite coordinates (NaN depth, z = 0) sample the border: NaN (tests.test_depth_cue)
    speed = cv2.remap(prev, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=float("nan"))
    speed -= Z
    speed *= np.float32(1.0 / dt_s)
    with np.errstate(invalid="ignore"):
        bad = ~(d > 0)  # invalid depth (≤ 0, NaN)
        bad |= ~(Z > 0)  # behind the camera
        bad |= np.isinf(speed)  # no depth there in the older frame
    speed[bad] = np.nan
    return speed


def depth_sigma_m(cfg: DepthCueConfig, depth_m: Any) -> Any:
    """The depth noise's standard deviation (m) at `depth_m` (m; a float or a float32 array):
    `noise_rel·z + noise_quad_per_m·z²`."""
    if cfg.noise_quad_per_m > 0:
        return depth_m * (np.float32(cfg.noise_rel) + np.float32(cfg.noise_quad_per_m) * depth_m)
    return cfg.noise_rel * depth_m


def _clear_border(mask: np.ndarray, b: int) -> None:
    """Zero the `b` pixels along each edge of `mask` (in place)."""
    if b > 0:
        mask[:b, :] = 0
        mask[-b:, :] = 0
        mask[:, :b] = 0
        mask[:, -b:] = 0


def _grown(mask: np.ndarray, speed: np.ndarray, need: np.ndarray, depth: np.ndarray, cfg: DepthCueConfig,
           border_px: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(grown mask, seeds) for `approach_regions`: the seeds are the components of `mask` of at
    least `min_area_px` (growth enlarges regions, adds none); they grow into the 8-connected
    pixels whose speed passes `grow_fraction` of `need` (3×3 median, as the seeds), within a window
    of the seeds' box and as much again around it (at least 8 px: labelling costs time per
    pixel). A grown component that joins seeds more than the depth tolerance apart (two obstacles
    bridged by a slower mover) keeps those seeds alone; seeds of one obstacle at one depth (a large
    one seen in patches) grow together. None when no seed is large enough. The depth tolerance
    on the grown pixels is applied per region."""
    h, w = mask.shape
    sx, sy, sw, sh = cv2.boundingRect(mask)
    _, seed_labels, seed_stats, _ = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(mask[sy:sy + sh, sx:sx + sw]), connectivity=8, ltype=cv2.CV_32S)
    big = seed_stats[:, cv2.CC_STAT_AREA] >= cfg.min_area_px
    big[0] = False
    if not big.any():
        return None
    seed_id = np.zeros(mask.shape, dtype=np.int32)  # each seed's own label, 0 elsewhere
    seed_id[sy:sy + sh, sx:sx + sw] = np.where(big[seed_labels], seed_labels, 0)
    seeds = (seed_id > 0).view(np.uint8)
    gx, gy, gw, gh = cv2.boundingRect(seeds)
    m = max(8, gw, gh)
    x0, y0, x1, y1 = max(gx - m, 0), max(gy - m, 0), min(gx + gw + m, w), min(gy + gh + m, h)
    # the median on a crop one pixel larger where the image allows, so its edge is the image's
    px0, py0, px1, py1 = max(x0 - 1, 0), max(y0 - 1, 0), min(x1 + 1, w), min(y1 + 1, h)
    weak_margin = speed[py0:py1, px0:px1] - need[py0:py1, px0:px1] * np.float32(cfg.grow_fraction)
    weak_margin[np.isnan(weak_margin)] = -1e3
    weak_med = cv2.medianBlur(weak_margin, 3)[y0 - py0:y1 - py0, x0 - px0:x1 - px0] > 0
    weak = np.zeros_like(mask)
    weak[y0:y1, x0:x1] = weak_med.view(np.uint8) | seeds[y0:y1, x0:x1]
    _clear_border(weak, border_px)
    _, labels = cv2.connectedComponents(np.ascontiguousarray(weak[y0:y1, x0:x1]), connectivity=8,
                                        ltype=cv2.CV_32S)
    sid = seed_id[y0:y1, x0:x1]
    on = sid > 0
    pairs = np.unique(np.stack([labels[on], sid[on]]), axis=1)  # (grown component, seed) pairs
    keep = np.zeros(int(labels.max()) + 1, dtype=bool)
    keep[pairs[0]] = True
    several = np.flatnonzero(np.bincount(pairs[0], minlength=keep.shape[0]) > 1)
    if several.size:
        win_depth = depth[y0:y1, x0:x1]
        for c in several:
            d_seeds = [float(np.nanmedian(win_depth[sid == k])) for k in pairs[1][pairs[0] == c]]
            tol = max(cfg.grow_depth_m, 4.0 * depth_sigma_m(cfg, min(d_seeds)))
            keep[c] = max(d_seeds) - min(d_seeds) <= tol
    keep[0] = False
    grown = np.zeros_like(mask)
    grown[y0:y1, x0:x1] = (keep[labels] | on).view(np.uint8)
    return grown, seeds


def approach_regions(
    current: DepthPose, previous: DepthPose, rays: np.ndarray, K_depth: np.ndarray, cfg: DepthCueConfig,
    D_depth: np.ndarray | None = None,
) -> list[ApproachRegion]:
    """Regions of `current` coming closer faster than the static scene (module doc), largest first
    (arguments as `approach_speed`)."""
    h, w = current.depth_m.shape
    speed = approach_speed(current, previous, rays, K_depth, cfg.min_filter_px, D_depth)
    dt_s = (current.t_ns - previous.t_ns) * 1e-9
    depth = current.depth_m
    need = np.asarray(depth_sigma_m(cfg, depth), dtype=np.float32) * np.float32(cfg.k_sigma * np.sqrt(2.0) / dt_s)
    np.maximum(need, np.float32(cfg.min_speed_m_s), out=need)
    margin = speed - need
    margin[np.isnan(margin)] = -1e3
    mask = (cv2.medianBlur(margin, 3) > 0).view(np.uint8)
    b = cfg.border_px
    _clear_border(mask, b)
    if not cv2.countNonZero(mask):
        return []
    seeds = mask
    if cfg.grow_fraction < 1.0:  # hysteresis: seeds grow into the weaker pixels connected to them
        grown = _grown(mask, speed, need, depth, cfg, b)
        if grown is None:
            return []
        mask, seeds = grown
    # Labelling costs time per pixel (300 us on the whole image): label the box that holds the
    # mask, from even offsets (the labeller's 2x2 blocks, hence its numbering, stay the same)
    bx, by, bw_all, bh_all = cv2.boundingRect(mask)
    bx, by = bx - bx % 2, by - by % 2
    crop = np.ascontiguousarray(mask[by:by + bh_all + 1, bx:bx + bw_all + 1])
    _, labels, stats, _ = cv2.connectedComponentsWithStats(crop, connectivity=8, ltype=cv2.CV_32S)
    out: list[ApproachRegion] = []
    for i in np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1:
        if stats[i, cv2.CC_STAT_AREA] < cfg.min_area_px:
            break
        x0, y0, bw, bh = (int(stats[i, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                      cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        member = labels[y0:y0 + bh, x0:x0 + bw] == i
        x0, y0 = x0 + bx, y0 + by
        box = (slice(y0, y0 + bh), slice(x0, x0 + bw))
        member &= np.isfinite(depth[box]) & np.isfinite(speed[box])
        if mask is not seeds:  # grown pixels within grow_depth_m of the seeds' median depth
            seed = member & (seeds[box] > 0)
            if not seed.any():
                continue
            d_seed = float(np.median(depth[box][seed]))
            tol = max(cfg.grow_depth_m, 4.0 * depth_sigma_m(cfg, d_seed))
            member &= seed | (np.abs(depth[box] - np.float32(d_seed)) <= tol)
        if not member.any():
            continue
        dm = depth[box][member].astype(np.float64)
        ray = np.asarray(rays).reshape(h, w, 3)[box][member].astype(np.float64)
        pts = (ray * dm[:, None]) @ current.R_world_depth.T + current.p_world_depth_m
        out.append(ApproachRegion(pts, float(np.median(dm)), float(np.median(speed[box][member])), dt_s))
        if mask is seeds and len(out) >= cfg.max_regions:
            break
    if mask is not seeds:  # grown: ordered and cut by the sizes after the depth tolerance
        out = sorted((r for r in out if r.points_world_m.shape[0] >= cfg.min_area_px),
                     key=lambda r: -r.points_world_m.shape[0])[:cfg.max_regions]
    return out


def advanced_points(region: ApproachRegion, p_world_cam: np.ndarray, dt_s: float) -> np.ndarray:
    """The region's points (W, m; at its depth frame's time) moved `dt_s` on at its approach speed
    toward the camera at `p_world_cam`: the window they join ends up to a depth-frame period
    after the frame (at 60 Hz, 16.7 ms: 0.17 m at 10 m/s), and the tracker takes them at its end.
    Only the approach is known from the frame pair; the lateral motion is left to the tracker.
    Unchanged where the speed is not finite or the points sit at the camera; a move toward the
    camera stops at 90 % of the way (the ball reaching it: the points must stay in front)."""
    pts = region.points_world_m
    toward = np.asarray(p_world_cam, dtype=np.float64).reshape(3) - pts.mean(axis=0)
    n = float(np.linalg.norm(toward))
    if not (n > 0 and math.isfinite(region.speed_m_s) and math.isfinite(dt_s)):
        return pts
    step = min(region.speed_m_s * dt_s, 0.9 * n)
    return pts + (step / n) * toward


def to_detection(
    region: ApproachRegion, R_world_cam: np.ndarray, p_world_cam: np.ndarray, K_event: np.ndarray,
    width: int, height: int, depth_px_area: float = 1.0,
) -> Detection | None:
    """The region as an oriented rectangle (`cv2.minAreaRect`) in the undistorted pixels (ideal
    pinhole `K_event`) of the event camera at pose (`R_world_cam`, `p_world_cam`), label 0 (no
    component of the event image); None when it is not in front of the camera or not on the image.

    `depth_px_area`: the footprint of one depth pixel in event pixels, (fx·fy)_event / (fx·fy)_depth
    (about the same at any depth). Above 1 the projected points are sparser than the event pixels,
    so the area counts each point as that footprint and the sides grow by its side, not by 1 px."""
    R = np.asarray(R_world_cam, float)
    P = (region.points_world_m - np.asarray(p_world_cam, float).reshape(3)) @ R
    P = P[P[:, 2] > 1e-3]
    if P.shape[0] == 0:
        return None
    u = K_event[0, 0] * P[:, 0] / P[:, 2] + K_event[0, 2]
    v = K_event[1, 1] * P[:, 1] / P[:, 2] + K_event[1, 2]
    on = (u > -0.5) & (u < width - 0.5) & (v > -0.5) & (v < height - 0.5)
    # the pixels hit, each once, in np.unique(axis=0)'s order (by column, then row) from one
    # integer key per pixel (a row-wise unique sorts structured rows: 5x slower)
    key = np.unique(np.rint(u[on]).astype(np.int64) * height + np.rint(v[on]).astype(np.int64))
    if key.shape[0] == 0:
        return None
    px = np.stack([key // height, key % height], axis=1)
    area, pad = int(px.shape[0]), 1.0  # pixels hit; a point's extent: one pixel
    if depth_px_area > 1.0:  # sparse points: each stands for its depth pixel's footprint
        area = max(area, round(int(np.count_nonzero(on)) * float(depth_px_area)))
        pad = math.sqrt(depth_px_area)
    (cx, cy), (rw, rh), ang = cv2.minAreaRect(px.astype(np.float32))
    x0, y0 = px.min(axis=0)
    x1, y1 = px.max(axis=0)
    bbox = (int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1))
    return _canonical(cx, cy, rw + pad, rh + pad, ang, area, 0, bbox)


class DepthMotionCue:
    """Runs `approach_regions` on each new depth frame against the buffered one closest to
    `cfg.baseline_ms` earlier (at least half of it). `rays`, `K_depth`, `D_depth`: the depth
    camera's (as `approach_speed`). Raises `UsageError` on an unusable configuration."""

    def __init__(self, cfg: DepthCueConfig, rays: np.ndarray, K_depth: np.ndarray,
                 D_depth: np.ndarray | None = None) -> None:
        if not cfg.baseline_ms > 0:
            raise UsageError(f"detection.depth_cue.baseline_ms must be > 0, got {cfg.baseline_ms}")
        if cfg.max_regions < 1:
            raise UsageError(f"detection.depth_cue.max_regions must be >= 1, got {cfg.max_regions}")
        if cfg.min_filter_px >= 2 and cfg.min_filter_px % 2 == 0:
            raise UsageError(f"detection.depth_cue.min_filter_px must be odd (a centred square), "
                             f"got {cfg.min_filter_px}")
        self.cfg = cfg
        self.rays = np.asarray(rays, dtype=np.float32)
        self.K_depth = np.asarray(K_depth, dtype=np.float64)
        self.D_depth = None if D_depth is None else np.asarray(D_depth, dtype=np.float64)
        self._frames: deque[DepthPose] = deque()
        self._found: dict[int, list[ApproachRegion]] = {}
        """Regions of the frames seen within the buffer's span, by time: a frame seen again (the
        next window's, or a late repeat) is not compared again."""
        self.frames_compared = 0

    def regions(self, frame: DepthPose, found: list[ApproachRegion] | None = None) -> list[ApproachRegion]:
        """Regions of `frame` (cached: windows sharing a depth frame get the same regions);
        `found`: its regions from elsewhere (another process compared it), kept, not compared."""
        cached = self._found.get(frame.t_ns)
        if cached is not None:
            return cached
        base_ns = self.cfg.baseline_ms * 1e6
        keep_ns = 1.5 * base_ns
        while self._frames and frame.t_ns - self._frames[0].t_ns > keep_ns:
            self._frames.popleft()
        for t in [t for t in self._found if frame.t_ns - t > keep_ns]:
            del self._found[t]
        if found is None:
            found = []
            older = [f for f in self._frames if frame.t_ns - f.t_ns >= 0.5 * base_ns]
            if older:
                prev = min(older, key=lambda f: abs(frame.t_ns - f.t_ns - base_ns))
                found = approach_regions(frame, prev, self.rays, self.K_depth, self.cfg, self.D_depth)
                self.frames_compared += 1
        if not self._frames or frame.t_ns > self._frames[-1].t_ns:
            self._frames.append(frame)
        self._found[frame.t_ns] = found
        return found
