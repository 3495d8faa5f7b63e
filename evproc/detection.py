"""Detection of moving obstacles in one window of compensated events (SPEC §5.1–5.5).

Input: compensated event positions in undistorted pixel coordinates of the ideal pinhole `K`
(x = column, y = row, pixel centres at integers), their times, the window's bounds, the image size,
the angular speed ‖ω‖ (rad/s) and the UAV speed ‖v‖ (m/s). Output: the normalised mean-timestamp
image ρ, the dynamic mask, the component labels and one oriented rectangle per component.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from evproc.config import DetectionConfig, ThresholdConfig
from evproc.errors import UsageError

log = logging.getLogger(__name__)

THRESHOLD_METHODS = ("adaptive", "fixed", "falanga")
_PACK = 1 << 20  # see _mean_timestamp


@dataclass(frozen=True, slots=True)
class Detection:
    """One dynamic region as an oriented rectangle, in undistorted pixel coordinates.

    `width_px` is the long side, along the direction `angle_deg` (degrees from +x toward +y, i.e.
    clockwise on screen, in (−90, 90]); `height_px` is the short side. Sides measure pixel extent
    (a single pixel is 1×1). `label` is the component's value in `DetectionResult.labels` (0 for
    the depth-motion cue's, which have no component there);
    `bbox` = (x0, y0, w, h) its axis-aligned pixel bounds.
    """

    cx_px: float
    cy_px: float
    width_px: float
    height_px: float
    angle_deg: float
    area_px: int
    label: int
    bbox: tuple[int, int, int, int]

    def contains(
        self, x: np.ndarray, y: np.ndarray, scale: float = 1.0, pad_px: float = 0.0
    ) -> np.ndarray:
        """Boolean mask of the points (x, y) inside the rectangle, its sides scaled then padded."""
        th = np.deg2rad(self.angle_deg)
        c, s = np.cos(th), np.sin(th)
        dx = np.asarray(x, dtype=np.float64) - self.cx_px
        dy = np.asarray(y, dtype=np.float64) - self.cy_px
        u = dx * c + dy * s
        w = dy * c - dx * s
        half_w = 0.5 * (self.width_px * scale + pad_px)
        half_h = 0.5 * (self.height_px * scale + pad_px)
        return (np.abs(u) <= half_w) & (np.abs(w) <= half_h)


@dataclass(frozen=True, slots=True)
class DetectionResult:
    """Everything one window's detection produced. Images are H×W.

    `rho`: the normalised mean timestamp after the smoothing (float32; without smoothing 0 where no
    event); `counts`: events per pixel; `mask`: ρ > τ at pixels with events, after morphology;
    `labels`: int32, component label of the kept components (0 elsewhere) — the pixels the
    detector calls dynamic; `threshold`: τ used.
    """

    rho: np.ndarray
    counts: np.ndarray
    mask: np.ndarray
    labels: np.ndarray
    threshold: float
    detections: list[Detection]

    @property
    def dynamic(self) -> np.ndarray:
        """H×W bool: pixels of the kept components (read-only where there is none)."""
        if not self.detections and self.labels is _nothing(self.labels.shape)[1]:
            return _nothing(self.labels.shape)[0]
        return self.labels > 0


@functools.cache
def _nothing(shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(mask, labels) of a window without components: zeros, shared and read-only (most windows:
    allocating and zeroing two images each cost more than detecting nothing)."""
    mask, labels = np.zeros(shape, bool), np.zeros(shape, np.int32)
    mask.flags.writeable = labels.flags.writeable = False
    return mask, labels


def pixel_index(
    x: np.ndarray, y: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Round (x, y) to the nearest pixel; return (linear index y·W + x, in-image mask)."""
    if np.asarray(x).dtype.kind in "iu" and np.asarray(y).dtype.kind in "iu":
        xi = np.asarray(x, dtype=np.int64)
        yi = np.asarray(y, dtype=np.int64)
    else:
        xi = np.rint(x).astype(np.int64)
        yi = np.rint(y).astype(np.int64)
    inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
    return yi * width + xi, inside


def _binned_index(
    x: np.ndarray, y: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """`pixel_index`'s linear index, with `width·height` (one bin past the image) for the events
    outside it: they go to a bin that is dropped, which costs less than selecting the others.
    → (index, in-image mask; None when every event is inside)."""
    n_pix = width * height
    if np.asarray(x).dtype.kind in "iu" and np.asarray(y).dtype.kind in "iu":
        idx, inside = pixel_index(x, y, width, height)
        if inside.all():
            return idx, None
        np.putmask(idx, ~inside, n_pix)
        return idx, inside
    xf, yf = np.rint(x), np.rint(y)
    inside = xf >= 0  # all four False for NaN
    inside &= xf < width
    inside &= yf >= 0
    inside &= yf < height
    flat = yf * width
    flat += xf  # exact: integers below 2**24 even in float32
    if inside.all():
        return flat.astype(np.intp), None
    np.putmask(flat, ~inside, n_pix)  # before the cast: NaN does not cast
    return flat.astype(np.intp), inside


@dataclass(frozen=True, slots=True)
class _PixelEvents:
    """Per event of one window: its pixel (`idx`, `n_pix` outside the image), `inside`
    (None: all inside), and `weight` = 1 / (events at its pixel), 0 outside, so that a weighted
    sum over the events is a sum over the pixels with events (`n_active` of them)."""

    idx: np.ndarray
    inside: np.ndarray | None
    weight: np.ndarray
    n_active: int


def mean_timestamp_image(
    x: np.ndarray,
    y: np.ndarray,
    t_ns: np.ndarray,
    t_start_ns: int,
    t_end_ns: int,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised mean-timestamp image (SPEC §5.1, Falanga et al. 2020).

    T̄(x) = mean(t_i − t_start) over the events at pixel x; ρ(x) = (T̄(x) − mean_active T̄)/Δt with
    Δt = t_end − t_start (ρ = 0 when Δt = 0: a batch of events at one time). Returns (ρ float32
    H×W, 0 at pixels without events; counts int32 H×W).
    Events outside the image are ignored; times outside the window are clipped to its bounds.
    """
    rho, counts, _ = _mean_timestamp(x, y, t_ns, t_start_ns, t_end_ns, width, height)
    return rho, counts


def _mean_timestamp(
    x: np.ndarray,
    y: np.ndarray,
    t_ns: np.ndarray,
    t_start_ns: int,
    t_end_ns: int,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray, _PixelEvents]:
    """`mean_timestamp_image` plus each event's pixel and weight (`_PixelEvents`).

    Computed per event, not per pixel: a window has a few thousand events on a 43 200-pixel image,
    and finding its active pixels (`flatnonzero` of the image) cost more than all the rest.
    """
    dt_ns = int(t_end_ns) - int(t_start_ns)
    if dt_ns < 0:
        raise UsageError(f"window must not end before it starts, got {dt_ns} ns")
    n_pix = width * height
    idx, inside = _binned_index(x, y, width, height)
    # a window of no duration (a batch of events at one time) has no temporal information: ρ = 0
    rel = (np.asarray(t_ns, dtype=np.int64) - int(t_start_ns)) * (1.0 / dt_ns if dt_ns else 0.0)
    np.clip(rel, 0.0, 1.0, out=rel)  # events outside the window count at its bounds
    # One scatter for counts and sums: each event adds _PACK + rel, rel in [0, 1], so a pixel
    # holds _PACK·count + Σrel with Σrel ≤ count < _PACK: floor(·/_PACK) is the count, and T̄ is
    # accurate to ~1e-7 Δt for any realistic count (float64).
    rel += _PACK
    packed = np.bincount(idx, weights=rel, minlength=n_pix + 1)  # bin n_pix: outside
    at_event = packed.take(idx)  # each event's pixel's sum
    counts_ev = np.floor(at_event * (1.0 / _PACK))
    tbar = at_event - counts_ev * _PACK
    tbar /= counts_ev  # T̄ of each event's pixel (/Δt)
    weight = np.reciprocal(counts_ev)
    if inside is not None:
        weight *= inside
    n_active = round(float(np.add.reduce(weight)))  # Σ over a pixel's events of 1/count is 1
    rho = np.zeros(n_pix + 1, dtype=np.float32)
    counts = np.zeros(n_pix + 1, dtype=np.int32)
    if n_active:
        tbar -= float(np.dot(weight, tbar)) / n_active
        rho[idx] = tbar.astype(np.float32)  # the events of one pixel write the same value
        counts[idx] = counts_ev.astype(np.int32)  # (cast first: a third faster than in the scatter)
    ev = _PixelEvents(idx, inside, weight, n_active)
    return rho[:n_pix].reshape(height, width), counts[:n_pix].reshape(height, width), ev


def smooth_rho(rho: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian smoothing of ρ (SPEC §5.2); pixels without events count as ρ = 0 (the mean)."""
    if sigma_px <= 0:
        return rho
    return cv2.GaussianBlur(rho, (0, 0), sigmaX=sigma_px, sigmaY=sigma_px,
                            borderType=cv2.BORDER_CONSTANT)


def threshold_fixed(b: float) -> float:
    """`fixed` baseline: τ = b."""
    return float(b)


def threshold_falanga(omega_norm_rad_s: float, a: float, b: float) -> float:
    """`falanga` baseline (Falanga et al. 2020): τ = a·‖ω‖ + b."""
    return float(a * omega_norm_rad_s + b)


def _mean_std(a: np.ndarray) -> tuple[float, float]:
    """`a.mean(dtype=float64)` and `a.std(dtype=float64)` of a 1-D array, the same sums in the
    same order as numpy's (`_methods._mean`, `_var`) without their wrappers (every window)."""
    n = a.shape[0]
    mean = np.add.reduce(a, dtype=np.float64) / n
    dev = np.subtract(a, mean, dtype=np.float64)
    np.square(dev, out=dev)
    return float(mean), float(np.sqrt(np.add.reduce(dev, dtype=np.float64) / n))


def _adaptive_tau(mu: float, sigma: float, omega_norm_rad_s: float, v_norm_m_s: float,
                  cfg: ThresholdConfig) -> float:
    tau = (mu + cfg.k_sigma * sigma + cfg.k_omega_s_rad * omega_norm_rad_s
           + cfg.k_v_s_m * v_norm_m_s + cfg.bias)
    return float(min(max(tau, cfg.tau_min), cfg.tau_max))  # as np.clip, NaN included


def threshold_adaptive(
    rho_active: np.ndarray,
    omega_norm_rad_s: float,
    v_norm_m_s: float,
    cfg: ThresholdConfig,
) -> float:
    """The paper's motion-aware threshold (SPEC §5.3).

    τ = μ_ρ + k_σ·σ_ρ + k_ω·‖ω‖ + k_v·‖v‖ + b, clipped to [τ_min, τ_max]; μ_ρ, σ_ρ are the mean and
    standard deviation of `rho_active`, the values of ρ at the pixels with events.
    """
    mu, sigma = _mean_std(rho_active) if rho_active.size else (0.0, 0.0)
    return _adaptive_tau(mu, sigma, omega_norm_rad_s, v_norm_m_s, cfg)


def compute_threshold(
    rho_active: np.ndarray,
    omega_norm_rad_s: float,
    v_norm_m_s: float,
    cfg: ThresholdConfig,
) -> float:
    """τ by `cfg.method` (adaptive | fixed | falanga); `rho_active`: ρ at the pixels with events."""
    if cfg.method == "adaptive":
        return threshold_adaptive(rho_active, omega_norm_rad_s, v_norm_m_s, cfg)
    return _motion_threshold(omega_norm_rad_s, cfg)


def _motion_threshold(omega_norm_rad_s: float, cfg: ThresholdConfig) -> float:
    """τ of the methods that do not look at ρ (fixed | falanga)."""
    if cfg.method == "fixed":
        return threshold_fixed(cfg.fixed_b)
    if cfg.method == "falanga":
        return threshold_falanga(omega_norm_rad_s, cfg.falanga_a, cfg.falanga_b)
    raise UsageError(
        f"unknown threshold method {cfg.method!r} (choose from {', '.join(THRESHOLD_METHODS)})"
    )


def _threshold_at_events(
    rho_ev: np.ndarray, ev: _PixelEvents, omega_norm_rad_s: float, v_norm_m_s: float, cfg: ThresholdConfig
) -> tuple[float, bool]:
    """(τ, whether ρ > τ at a pixel with events) from ρ at each event's pixel (`rho_ev`): μ_ρ and
    σ_ρ over the pixels are the event sums weighted by `ev.weight`. The comparison is in float64:
    where it finds nothing, neither does the float32 `ρ > τ` of the mask (rounding τ to float32
    cannot move it below a float32 ρ that is not above it)."""
    tau = _tau_at_events(rho_ev, ev, omega_norm_rad_s, v_norm_m_s, cfg)
    if ev.n_active == 0:
        return tau, False
    over = rho_ev > np.float64(tau)
    if ev.inside is not None:  # (the events outside read a clipped index's ρ)
        over &= ev.inside
    return tau, bool(over.any())


def _tau_at_events(
    rho_ev: np.ndarray, ev: _PixelEvents, omega_norm_rad_s: float, v_norm_m_s: float, cfg: ThresholdConfig
) -> float:
    """τ of `_threshold_at_events`."""
    if cfg.method != "adaptive":
        return _motion_threshold(omega_norm_rad_s, cfg)
    if ev.n_active == 0:
        return _adaptive_tau(0.0, 0.0, omega_norm_rad_s, v_norm_m_s, cfg)
    values = rho_ev.astype(np.float64)
    mu = float(np.dot(ev.weight, values)) / ev.n_active
    values -= mu
    np.square(values, out=values)
    sigma = math.sqrt(max(float(np.dot(ev.weight, values)) / ev.n_active, 0.0))
    return _adaptive_tau(mu, sigma, omega_norm_rad_s, v_norm_m_s, cfg)


def _kernel(side_px: int) -> np.ndarray | None:
    if side_px < 2:
        return None
    return np.ones((side_px, side_px), dtype=np.uint8)


def _open_close(mask: np.ndarray, k: np.ndarray, op: int) -> np.ndarray:
    """`cv2.morphologyEx(mask, op, k)` (MORPH_OPEN or MORPH_CLOSE), also for an even side: OpenCV
    anchors both steps at the same pixel without mirroring the element, which for an even side
    moved the result by one pixel in x and y (review: a 2×2 opening of a 2×2 block gave the block
    one pixel down and right). There the second step is anchored at the mirrored pixel."""
    side = k.shape[0]
    if side % 2:
        return cv2.morphologyEx(mask, op, k)
    a, b = side // 2, side - 1 - side // 2
    first, second = (cv2.erode, cv2.dilate) if op == cv2.MORPH_OPEN else (cv2.dilate, cv2.erode)
    return second(first(mask, k, anchor=(a, a)), k, anchor=(b, b))


def morphology(mask: np.ndarray, open_px: int, close_px: int) -> np.ndarray:
    """Opening then closing of a uint8 0/1 mask with square structuring elements of side
    `open_px`, `close_px` (below 2: none) (SPEC §5.4); neither moves a shape, even sides too."""
    out = mask
    k = _kernel(open_px)
    if k is not None:
        out = _open_close(out, k, cv2.MORPH_OPEN)
    k = _kernel(close_px)
    if k is not None:
        out = _open_close(out, k, cv2.MORPH_CLOSE)
    return out


def components(
    mask: np.ndarray, min_area_px: int, max_components: int
) -> tuple[np.ndarray, list[Detection]]:
    """8-connected components of a uint8 mask, those under `min_area_px` dropped; at most
    `max_components` kept (largest first, ties by label). Each → `Detection` via cv2.minAreaRect.

    Returns (labels int32 H×W with only the kept components, detections in label order).
    """
    full = np.zeros(mask.shape, dtype=np.int32)
    bx, by, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return full, []
    # Labelling costs time per pixel: label only the box that holds the mask.
    n, labels, stats, _ = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(mask[by:by + bh, bx:bx + bw]), connectivity=8, ltype=cv2.CV_32S)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= min_area_px) + 1
    if keep.size > max_components:
        order = np.lexsort((keep, -areas[keep - 1]))
        keep = np.sort(keep[order[:max_components]])
    if keep.size < n - 1:
        lut = np.zeros(n, dtype=np.int32)
        lut[keep] = keep
        labels = lut[labels]
    full[by:by + bh, bx:bx + bw] = labels
    detections = []
    for k in keep:
        x0, y0, w, h, area = (int(v) for v in stats[k, :5])
        roi = (labels[y0:y0 + h, x0:x0 + w] == k).view(np.uint8)
        (cx, cy), (rw, rh), ang = cv2.minAreaRect(cv2.findNonZero(roi))
        x0 += bx
        y0 += by
        detections.append(_canonical(cx + x0, cy + y0, rw + 1.0, rh + 1.0, ang, area, int(k),
                                     (x0, y0, w, h)))
    return full, detections


def _canonical(cx: float, cy: float, w: float, h: float, ang: float, area: int, label: int,
               bbox: tuple[int, int, int, int]) -> Detection:
    """Width = long side, angle of the long side in (−90, 90] (independent of OpenCV's version)."""
    if w < h:
        w, h = h, w
        ang += 90.0
    ang = (ang + 90.0) % 180.0 - 90.0
    if ang == -90.0:
        ang = 90.0
    return Detection(float(cx), float(cy), float(w), float(h), float(ang), area, label, bbox)


def detect(
    x: np.ndarray,
    y: np.ndarray,
    t_ns: np.ndarray,
    t_start_ns: int,
    t_end_ns: int,
    width: int,
    height: int,
    omega_norm_rad_s: float,
    v_norm_m_s: float,
    cfg: DetectionConfig,
) -> DetectionResult:
    """Detect moving obstacles in one window (SPEC §5.1–5.5).

    ρ → optional smoothing → τ (cfg.threshold) → mask ρ > τ on pixels with events → opening,
    closing → 8-connected components ≥ min area → oriented rectangles.
    """
    rho, counts, ev = _mean_timestamp(x, y, t_ns, t_start_ns, t_end_ns, width, height)
    rho = smooth_rho(rho, cfg.smoothing_sigma_px)
    rho_ev = rho.ravel().take(ev.idx, mode="clip")  # (outside events: weight 0, not in the max)
    tau, above = _threshold_at_events(rho_ev, ev, omega_norm_rad_s, v_norm_m_s, cfg.threshold)
    if not above:  # no pixel with events above τ (most windows)
        log.debug("window %d: tau=%.3f, nothing above it", t_end_ns, tau)
        mask, labels = _nothing(rho.shape)
        return DetectionResult(rho, counts, mask, labels, tau, [])
    mask = ((rho > tau) & (counts > 0)).view(np.uint8)
    mask = morphology(mask, cfg.open_px, cfg.close_px)
    labels, detections = components(mask, cfg.min_area_px, cfg.max_detections)
    log.debug("window %d: tau=%.3f, %d detections", t_end_ns, tau, len(detections))
    return DetectionResult(rho, counts, mask.astype(bool), labels, tau, detections)
