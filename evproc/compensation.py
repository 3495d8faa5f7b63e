"""Ego-motion compensation: the four warps, the density metrics and the density table (SPEC §4).

Every warp maps event i at `t_i` to its position at the window's reference time `t_ref` on the
undistorted image of the camera's own pinhole `K` (pixel centres at integers). `Θ_i` is the camera
rotation from `t_i` to `t_ref` in the camera frame C (x right, y down, z forward) as a rotation
vector: `R(Θ_i) = R_{C(t_i) C(t_ref)}`, so a static point seen at `P` in C(t_i) is seen at
`R(Θ_i)ᵀ (P − d_i)` in C(t_ref). With a constant rate (`mean10`) `Θ_i = ω̄_C (t_ref − t_i)`.

Signs of the linear and nonlinear warps were checked against the exact rotation homography on
synthetic static scenes (tests/test_compensation.py); SPEC §4's formulas agree with physics under
SPEC §1's frames: a rotation `+Θy` (camera turning right, about its down axis) moves the image
left by `f·Θy`, a rotation `+Θx` (camera pitching up, about its right axis) moves it down by
`f·Θx`, and `+Θz` rotates the image by `−Θz` about `c0` (`R2(a) = [[cos a, −sin a], [sin a, cos a]]`).

Precision: per-event arithmetic is float32 (error < 1e-4 px on a 240×180 sensor).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from evproc.config import CompensationConfig
from evproc.errors import InputError, UsageError
from evproc.geometry import distort_normalized, so3_exp, so3_log, undistort_points, undistortion_lut
from evproc.sync import Window
from evproc.types import CameraModel, Events

METHODS = ("none", "linear", "nonlinear", "rigid")
IMU_MODES = ("mean10", "integrate")


# ---------------------------------------------------------------- camera grid and prepared events


@dataclass(frozen=True)
class WarpModel:
    """The event camera for warping: size, pinhole `K` and the undistortion table.

    `lut_u`, `lut_v`: flat (H·W) float32 undistorted coordinates relative to the principal point
    (`x_u − cx`, `y_u − cy`, pixels) of raw pixel `y·W + x`; computed on first use (12 ms at
    240×180: a reader process that only reads never needs them).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera: CameraModel = field(repr=False, compare=False)

    @staticmethod
    def from_camera(camera: CameraModel) -> WarpModel:
        return WarpModel(width=camera.width, height=camera.height, fx=camera.fx, fy=camera.fy, cx=camera.cx,
                         cy=camera.cy, camera=camera)

    @functools.cached_property
    def _luts(self) -> tuple[np.ndarray, np.ndarray]:
        lut_x, lut_y = undistortion_lut(self.camera)
        return (lut_x - np.float32(self.cx)).ravel(), (lut_y - np.float32(self.cy)).ravel()

    @property
    def lut_u(self) -> np.ndarray:
        return self._luts[0]

    @property
    def lut_v(self) -> np.ndarray:
        return self._luts[1]


@dataclass(frozen=True)
class Prepared:
    """Events ready to warp: `u, v` undistorted pixel offsets from `c0` (float32), `dt_s` =
    `t_ref − t_i` in seconds (float32), `idx` = raw flat pixel index `y·W + x` (None when the
    coordinates did not come from integer pixels)."""

    u: np.ndarray
    v: np.ndarray
    dt_s: np.ndarray
    idx: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.u.shape[0])


def prepare(model: WarpModel, events: Events, t_ref_ns: int) -> Prepared:
    """Undistort events through the lookup table and compute `t_ref − t_i` (s)."""
    idx = events.y.astype(np.intp)
    idx *= model.width
    idx += events.x
    dt = np.subtract(t_ref_ns, events.t_ns, dtype=np.int64).astype(np.float32)
    dt *= np.float32(1e-9)
    return Prepared(u=model.lut_u.take(idx), v=model.lut_v.take(idx), dt_s=dt, idx=idx)  # take: faster than [idx]


# ---------------------------------------------------------------- rotations per event


@dataclass(frozen=True)
class EventRotations:
    """Per-event rotation vectors `Θ_i` in C (rad, float32 arrays, one per axis)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray


def gyro_to_camera(omega_imu: np.ndarray, R_cam_imu: np.ndarray) -> np.ndarray:
    """`ω_C = R_CI ω_I` for one (3,) or many (N, 3) rates (SPEC §1)."""
    return np.asarray(omega_imu, dtype=np.float64) @ np.asarray(R_cam_imu, dtype=np.float64).T


def mean_rate(imu_t_ns: np.ndarray, omega: np.ndarray, t_ref_ns: int, n: int = 10) -> np.ndarray | None:
    """The paper's IMU averaging: mean of the last `n` rates at or before `t_ref` (rad/s, (3,)).

    Falls back to the first `n` samples when none precede `t_ref`; None without samples.
    """
    t = np.asarray(imu_t_ns)
    if t.shape[0] == 0:
        return None
    w = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    k = int(np.searchsorted(t, t_ref_ns, side="right"))
    sel = w[max(0, k - n) : k] if k > 0 else w[:n]
    return np.add.reduce(sel, axis=0) / sel.shape[0]  # `sel.mean(axis=0)`'s bits without its wrapper


def rotations_constant_rate(omega_cam: np.ndarray, dt_s: np.ndarray) -> EventRotations:
    """`Θ_i = ω̄_C (t_ref − t_i)` (SPEC §4, `mean10`). The paper accumulates the constant rate in
    1 ms steps; at a constant rate that equals this closed form evaluated at each event's time."""
    w = np.asarray(omega_cam, dtype=np.float32).reshape(3)
    return EventRotations(dt_s * w[0], dt_s * w[1], dt_s * w[2])


def rotations_integrated(
    imu_t_ns: np.ndarray,
    omega_cam: np.ndarray,
    t_ns: np.ndarray,
    t_ref_ns: int,
    dt_s: np.ndarray | None = None,
) -> EventRotations:
    """`integrate` mode: gyro integrated on SO(3), rotation of each event interpolated (SPEC §3).

    Knots: `t_ref`, the earliest event time and every IMU sample between them; the rate at a knot
    is the gyro linearly interpolated (held constant outside the samples). Going back from
    `t_ref`, `R(Θ_k) = exp(ω̄_k Δt_k) R(Θ_{k+1})` with the interval's midpoint rate
    `ω̄_k = (ω_k + ω_{k+1})/2`; `Θ_k = log R(Θ_k)`.
    Approximation: between two knots `Θ_i` is the linear interpolation of the knots' rotation
    vectors. Exact when the rate's axis is constant over the window (e.g. a constant rate); otherwise
    the error is second order in the rate change within one IMU interval (tested against fine
    integration). `dt_s` (float32 `t_ref − t_i`, s) may be passed to reuse `prepare`'s.
    """
    t_imu = np.asarray(imu_t_ns, dtype=np.int64)
    w = np.asarray(omega_cam, dtype=np.float64).reshape(-1, 3)
    t_ev = np.asarray(t_ns, dtype=np.int64)
    n = t_ev.shape[0]
    if t_imu.shape[0] == 0:
        raise UsageError("integrate mode needs at least one IMU sample")
    if n == 0 or int(t_ev.min()) >= t_ref_ns:
        z = np.zeros(n, np.float32)
        return EventRotations(z, z.copy(), z.copy())
    if dt_s is None:
        dt_s = (np.subtract(t_ref_ns, t_ev, dtype=np.int64) * 1e-9).astype(np.float32)
    t_lo = int(t_ev.min())
    inner = t_imu[(t_imu > t_lo) & (t_imu < t_ref_ns)]
    knots = np.unique(np.concatenate(([t_lo], inner, [t_ref_ns])))
    rel = (knots - t_ref_ns).astype(np.float64)
    t_rel_imu = (t_imu - t_ref_ns).astype(np.float64)
    rates = np.stack([np.interp(rel, t_rel_imu, w[:, a]) for a in range(3)], axis=1)
    dts = np.diff(knots).astype(np.float64) * 1e-9
    steps = so3_exp(0.5 * (rates[1:] + rates[:-1]) * dts[:, None])
    Rs = np.empty((knots.shape[0], 3, 3))
    Rs[-1] = np.eye(3)
    for k in range(knots.shape[0] - 2, -1, -1):
        Rs[k] = steps[k] @ Rs[k + 1]
    theta = _unwrapped(so3_log(Rs))
    # per interval k = [knot_k, knot_k+1): Θ = c_k + s_k · (t_ref − t), linear in the event's dt
    dt_knot = -rel * 1e-9
    slope = (theta[1:] - theta[:-1]) / (dt_knot[1:] - dt_knot[:-1])[:, None]
    icpt = (theta[:-1] - slope * dt_knot[:-1, None]).astype(np.float32)
    slope = slope.astype(np.float32)
    if n < 2 or bool(np.all(t_ev[1:] >= t_ev[:-1])):  # sorted (the normal case): no per-event search
        bounds = np.searchsorted(t_ev, knots[1:-1], side="left")
        k = np.repeat(np.arange(knots.shape[0] - 1), np.diff(np.concatenate(([0], bounds, [n]))))
    else:
        k = np.clip(np.searchsorted(knots, t_ev, side="right") - 1, 0, knots.shape[0] - 2)
    out = []
    for a in range(3):
        th = slope[:, a][k]
        th *= dt_s
        th += icpt[:, a][k]
        out.append(th)
    return EventRotations(*out)


def _unwrapped(theta: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) along a path ending at the reference (θ[-1] = 0), each replaced by
    its equivalent θ̂(‖θ‖ + 2πm) nearest to the next one (m around the next one's turn, so past
    several turns too): `so3_log` keeps
    ‖θ‖ ≤ π, and interpolating across its jump from +π to −π turned events by up to 167°."""
    if theta.shape[0] < 2 or not bool((np.linalg.norm(np.diff(theta, axis=0), axis=1) > np.pi).any()):
        return theta  # no jump (windows turning less than π: all but the longest)
    out = theta.copy()
    norms = np.linalg.norm(theta, axis=1)
    for k in range(theta.shape[0] - 2, -1, -1):
        a = norms[k]
        if a < 1e-12:
            continue
        axis = theta[k] / a
        m0 = round((float(axis @ out[k + 1]) - a) / (2.0 * np.pi))  # the turn nearest the next one
        cands = [axis * (a + 2.0 * np.pi * m) for m in (m0 - 1, m0, m0 + 1)]
        out[k] = min(cands, key=lambda c: float(np.sum((c - out[k + 1]) ** 2)))
    return out


def event_rotations(
    imu_mode: str,
    imu_t_ns: np.ndarray,
    omega_cam: np.ndarray,
    t_ns: np.ndarray,
    t_ref_ns: int,
    dt_s: np.ndarray,
    mean_samples: int = 10,
    omega_mean: np.ndarray | None = None,
) -> EventRotations | None:
    """Per-event rotations for `imu_mode` (`mean10` | `integrate`); None without IMU samples.
    `omega_mean`: `mean_rate` of these samples when the caller has it already."""
    if imu_mode not in IMU_MODES:
        raise UsageError(f"unknown IMU mode {imu_mode!r} (one of {', '.join(IMU_MODES)})")
    if np.asarray(imu_t_ns).shape[0] == 0:
        return None
    if imu_mode == "mean10":
        w = omega_mean if omega_mean is not None else mean_rate(imu_t_ns, omega_cam, t_ref_ns, mean_samples)
        assert w is not None
        return rotations_constant_rate(w, dt_s)
    return rotations_integrated(imu_t_ns, omega_cam, t_ns, t_ref_ns, dt_s)


# ---------------------------------------------------------------- warps


@dataclass(frozen=True)
class WarpResult:
    """Warped undistorted pixel coordinates (float32; NaN where the point went behind the camera).

    `degraded`: `rigid` fell back to the rotation homography (reason in `note`)."""

    x: np.ndarray
    y: np.ndarray
    degraded: bool = False
    note: str | None = None


def warp_none(prep: Prepared, model: WarpModel) -> WarpResult:
    """`none`: the undistorted event positions."""
    return WarpResult(prep.u + np.float32(model.cx), prep.v + np.float32(model.cy))


def _in_plane(prep: Prepared, rot: EventRotations) -> tuple[np.ndarray, np.ndarray]:
    """`R2(−Θz)(X − c0)` (SPEC §4)."""
    c = np.cos(rot.z)
    s = np.sin(rot.z)
    xr = c * prep.u
    xr += s * prep.v
    yr = c * prep.v
    yr -= s * prep.u
    return xr, yr


def warp_linear(prep: Prepared, rot: EventRotations, model: WarpModel) -> WarpResult:
    """`linear` (the paper's eqs. 3–5): `X' = c0 + R2(−Θz)(X − c0) + f·(−Θy, +Θx)` (SPEC §4)."""
    xr, yr = _in_plane(prep, rot)
    xr += np.float32(model.cx)
    xr -= np.float32(model.fx) * rot.y
    yr += np.float32(model.cy)
    yr += np.float32(model.fy) * rot.x
    return WarpResult(xr, yr)


def depth_scale(
    depth_m: np.ndarray, gamma: float, depth_min_m: float, depth_max_m: float, eps_m: float
) -> np.ndarray:
    """`S(D) = 1 + γ (1/(D̂ + ε) − 1/(D_max + ε))`, `D̂ = clip(D, D_min, D_max)`, `S = 1` where D is
    NaN (SPEC §4). float32."""
    d = np.clip(np.asarray(depth_m, dtype=np.float32), depth_min_m, depth_max_m)
    s = np.float32(gamma) / (d + np.float32(eps_m))
    s += np.float32(1.0 - gamma / (depth_max_m + eps_m))
    s[np.isnan(s)] = 1.0
    return s


def warp_nonlinear(
    prep: Prepared,
    rot: EventRotations,
    model: WarpModel,
    eta: float = 1.0,
    scale: np.ndarray | None = None,
) -> WarpResult:
    """`nonlinear` (the paper's method; Zhao, Li & Lyu ICRA 2023 per-axis exact shifts, SPEC §4).

    `Δl_x = f (tan(β − Θy) − tan β)`, `Δl_y = f (tan(α + Θx) − tan α)` with `tan β = (x − cx)/f`,
    `tan α = (y − cy)/f`, evaluated without atan by the tangent subtraction formula
    `f tan(β − Θ) = (u − f tanΘ)/(1 + u tanΘ / f) = (u cosΘ − f sinΘ)/(cosΘ + u sinΘ / f)` (the
    last form: numpy's float32 sin and cos are vectorised, its tan is not: 4 % of the main loop's
    instructions); `X' = c0 + R2(−Θz)(X − c0) + η Δl`.
    `scale` = per-event `S(D)` (see `depth_scale`): `X'' = X + S (X' − X)`; None means S = 1.
    Exact for a rotation about y on the principal row and about x on the principal column.
    """
    fx = np.float32(model.fx)
    fy = np.float32(model.fy)
    xr, yr = _in_plane(prep, rot)
    with np.errstate(divide="ignore", invalid="ignore"):
        sy, cy = np.sin(rot.y), np.cos(rot.y)
        den = sy * prep.u
        den /= fx
        den += cy
        dlx = prep.u * cy - fx * sy
        dlx /= den
        dlx -= prep.u
        sx, cx = np.sin(rot.x), np.cos(rot.x)
        den = sx * prep.v
        den /= fy
        np.subtract(cx, den, out=den)
        dly = prep.v * cx + fy * sx
        dly /= den
        dly -= prep.v
    if eta != 1.0:
        dlx *= np.float32(eta)
        dly *= np.float32(eta)
    xr += dlx
    yr += dly
    if scale is not None:
        # X'' = X + S (X' − X) on offsets from c0
        xr -= prep.u
        xr *= scale
        xr += prep.u
        yr -= prep.v
        yr *= scale
        yr += prep.v
    xr += np.float32(model.cx)
    yr += np.float32(model.cy)
    return WarpResult(xr, yr)


def warp_rigid(
    prep: Prepared,
    rot: EventRotations,
    model: WarpModel,
    depth_event_m: np.ndarray | None = None,
    v_cam_m_s: np.ndarray | None = None,
) -> WarpResult:
    """`rigid` (SPEC §4): `P = D K⁻¹x̃`, `P' = R(Θ_i)ᵀ (P − d_i)`, `x' = K π(P')`.

    `depth_event_m`: z-depth in C of each event's pixel (NaN invalid). `v_cam_m_s`: velocity of the
    camera origin expressed in C at `t_ref` (m/s). `d_i` is the translation from `t_i` to `t_ref`
    expressed in C(t_i), `d_i = R(Θ_i) v_C (t_ref − t_i)` (constant velocity in W), so
    `P' = R(Θ_i)ᵀ P − v_C (t_ref − t_i)`; computed on `P/D` so an invalid depth (1/D = 0) gives
    the rotation homography for that event. Without depth or velocity it is the exact rotation
    homography `K R(Θ_i)ᵀ K⁻¹` for every event and `degraded` is set.
    Rodrigues per event: `Rᵀp = p(1 − Bφ²) − A (Θ × p) + B (Θ·p) Θ`, `A = sin φ/φ`,
    `B = (1 − cos φ)/φ²` from the half angle (no cancellation at small φ).
    """
    notes = []
    if depth_event_m is None:
        notes.append("no depth")
    if v_cam_m_s is None:
        notes.append("no velocity")
    degraded = bool(notes)
    fx = np.float32(model.fx)
    fy = np.float32(model.fy)
    a = prep.u / fx
    b = prep.v / fy
    tx, ty, tz = rot.x, rot.y, rot.z
    phi2 = tx * tx
    phi2 += ty * ty
    phi2 += tz * tz
    h = np.sqrt(phi2)
    h *= np.float32(0.5)
    np.maximum(h, np.float32(1e-12), out=h)
    q = np.sin(h)
    q /= h  # sin(h)/h
    A = q * np.cos(h)  # sin φ / φ
    B = q * q
    B *= np.float32(0.5)  # (1 − cos φ)/φ²
    dot = tx * a
    dot += ty * b
    dot += tz
    dot *= B  # B (Θ·p)
    diag = B * phi2
    np.subtract(np.float32(1.0), diag, out=diag)  # 1 − Bφ²
    # Θ × p with p = (a, b, 1): (ty − tz b, tz a − tx, tx b − ty a)
    px = a * diag
    px -= A * (ty - tz * b)
    px += dot * tx
    py = b * diag
    py -= A * (tz * a - tx)
    py += dot * ty
    pz = diag.copy()
    pz -= A * (tx * b - ty * a)
    pz += dot * tz
    if not degraded:
        assert depth_event_m is not None and v_cam_m_s is not None
        v = np.asarray(v_cam_m_s, dtype=np.float32).reshape(3)
        with np.errstate(divide="ignore"):
            inv_d = np.float32(1.0) / np.asarray(depth_event_m, dtype=np.float32)
        inv_d[~np.isfinite(inv_d)] = 0.0
        inv_d *= prep.dt_s  # (t_ref − t_i)/D
        px -= v[0] * inv_d
        py -= v[1] * inv_d
        pz -= v[2] * inv_d
    with np.errstate(divide="ignore", invalid="ignore"):
        pz[pz <= 0] = np.nan
        px /= pz
        py /= pz
    px *= fx
    px += np.float32(model.cx)
    py *= fy
    py += np.float32(model.cy)
    note = None
    if degraded:
        note = f"rigid degraded to the rotation homography ({', '.join(notes)})"
    return WarpResult(px, py, degraded=degraded, note=note)


def warp(
    method: str,
    prep: Prepared,
    rot: EventRotations | None,
    model: WarpModel,
    *,
    eta: float = 1.0,
    scale: np.ndarray | None = None,
    depth_event_m: np.ndarray | None = None,
    v_cam_m_s: np.ndarray | None = None,
) -> WarpResult:
    """Dispatch one method. Without a rotation (no IMU) every method returns `none`'s positions."""
    if method not in METHODS:
        raise UsageError(f"unknown compensation method {method!r} (one of {', '.join(METHODS)})")
    if method == "none" or rot is None:
        res = warp_none(prep, model)
        if method != "none":
            return WarpResult(res.x, res.y, degraded=True, note=f"{method}: no IMU, not compensated")
        return res
    if method == "linear":
        return warp_linear(prep, rot, model)
    if method == "nonlinear":
        return warp_nonlinear(prep, rot, model, eta=eta, scale=scale)
    return warp_rigid(prep, rot, model, depth_event_m, v_cam_m_s)


# ---------------------------------------------------------------- metrics (SPEC §4)


@dataclass(frozen=True)
class DensityMetrics:
    """Per window and method: `events` inside the image, `pixels` hit, `density = events/pixels`
    (NaN when nothing is inside), `contrast` = variance of the count image over all W·H pixels,
    `outside_fraction` of the window's events that left the image (or went behind the camera)."""

    events: int
    pixels: int
    density: float
    contrast: float
    outside_fraction: float


def count_image(x: np.ndarray, y: np.ndarray, width: int, height: int) -> tuple[np.ndarray, int]:
    """Warped positions → flat (H·W) int64 count image (rounded to the nearest pixel,
    `floor(x + 0.5)`), and the number of events inside. Inside: `−0.5 <= x < W − 0.5`, same for y;
    NaN is outside."""
    inside = x >= np.float32(-0.5)
    inside &= x < np.float32(width - 0.5)
    inside &= y >= np.float32(-0.5)
    inside &= y < np.float32(height - 0.5)
    xi = x[inside]
    xi += np.float32(0.5)
    yi = y[inside]
    yi += np.float32(0.5)
    flat = yi.astype(np.intp)
    flat *= width
    flat += xi.astype(np.intp)
    counts = np.bincount(flat, minlength=width * height)
    return counts, int(flat.shape[0])


def density_metrics(x: np.ndarray, y: np.ndarray, width: int, height: int) -> DensityMetrics:
    """Density, contrast and outside fraction of warped positions (SPEC §4)."""
    counts, n_in = count_image(x, y, width, height)
    return metrics_from_counts(counts, n_in, int(x.shape[0]))


def metrics_from_counts(counts: np.ndarray, n_inside: int, n_total: int) -> DensityMetrics:
    """Metrics of a flat count image; `n_total` includes the events that left the image."""
    pixels = int(np.count_nonzero(counts))
    npix = counts.shape[0]
    mean = n_inside / npix
    sq = float(np.dot(counts, counts))
    return DensityMetrics(
        events=n_inside,
        pixels=pixels,
        density=n_inside / pixels if pixels else math.nan,
        contrast=sq / npix - mean * mean,
        outside_fraction=(n_total - n_inside) / n_total if n_total else math.nan,
    )


# ---------------------------------------------------------------- inputs from calibration and sensors


def camera_velocity(
    R_world_body: np.ndarray,
    v_world_m_s: np.ndarray,
    R_body_cam: np.ndarray,
    t_body_cam_m: np.ndarray,
    omega_cam: np.ndarray | None = None,
) -> np.ndarray:
    """Velocity of the camera origin expressed in C (m/s): `R_CB (R_WBᵀ v_W) + ω_C × (R_CB t_BC)`.

    The lever-arm term uses the camera rate `ω_C` (rad/s) when given."""
    R_cb = np.asarray(R_body_cam, dtype=np.float64).T
    v = R_cb @ (np.asarray(R_world_body, dtype=np.float64).T @ np.asarray(v_world_m_s, dtype=np.float64))
    if omega_cam is not None:
        v = v + np.cross(np.asarray(omega_cam, dtype=np.float64), R_cb @ np.asarray(t_body_cam_m, float))
    return v


def _rotated_rays(rays: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rr = (rays @ R.T).astype(np.float32)
    return np.ascontiguousarray(rr[:, 0]), np.ascontiguousarray(rr[:, 1]), np.ascontiguousarray(rr[:, 2])


@dataclass(frozen=True)
class DepthRegistration:
    """Maps a depth camera's image into the event camera's raw pixel grid (precomputed rays)."""

    rays: np.ndarray
    """(Hd·Wd, 3) rays of the depth pixels in the depth camera frame, z = 1 (undistorted)."""
    depth_shape: tuple[int, int]
    R_event_depth: np.ndarray
    t_event_depth_m: np.ndarray
    event_camera: CameraModel
    rays_event: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """The rays rotated into the event camera, `R_event_depth · ray`, per axis (float32)."""

    @staticmethod
    def create(
        depth_camera: CameraModel,
        event_camera: CameraModel,
        R_event_depth: np.ndarray,
        t_event_depth_m: np.ndarray,
    ) -> DepthRegistration:
        h, w = depth_camera.height, depth_camera.width
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        if np.any(np.asarray(depth_camera.D, dtype=np.float64) != 0):
            xs, ys = undistort_points(depth_camera, xs, ys)
        xn = (xs.ravel() - depth_camera.cx) / depth_camera.fx
        yn = (ys.ravel() - depth_camera.cy) / depth_camera.fy
        rays = np.stack([xn, yn, np.ones_like(xn)], axis=1)
        return DepthRegistration(
            rays=rays,
            depth_shape=(h, w),
            R_event_depth=np.asarray(R_event_depth, dtype=np.float64),
            t_event_depth_m=np.asarray(t_event_depth_m, dtype=np.float64).reshape(3),
            event_camera=event_camera,
            rays_event=_rotated_rays(rays, np.asarray(R_event_depth, dtype=np.float64)),
        )

    def register(self, depth_m: np.ndarray, fill_holes: bool = True) -> np.ndarray:
        """Depth image (m, z-depth, NaN/<=0 invalid) → z-depth in the event camera on its raw
        (distorted) pixel grid, float32 (H, W), NaN where unknown. Forward-maps every depth
        pixel, keeps the nearest point per event pixel (z-buffer), then fills one-pixel cracks
        with the nearest valid depth of the 3×3 neighbourhood when `fill_holes`."""
        d = np.asarray(depth_m, dtype=np.float32)
        if d.shape != self.depth_shape:
            raise InputError(f"depth image is {d.shape[1]}x{d.shape[0]}, camera info says "
                             f"{self.depth_shape[1]}x{self.depth_shape[0]}")
        flat = d.ravel()
        ok = np.isfinite(flat) & (flat > 0)
        rx, ry, rz = self.rays_event if self.rays_event is not None else _rotated_rays(self.rays, self.R_event_depth)
        t = self.t_event_depth_m.astype(np.float32)
        if not ok.all():
            flat, rx, ry, rz = flat[ok], rx[ok], ry[ok], rz[ok]
        # P_event = D (R ray) + t, per coordinate in float32
        z = rz * flat
        z += t[2]
        front = z > 0
        if not front.all():
            flat, rx, ry, z = flat[front], rx[front], ry[front], z[front]
        x = rx * flat
        x += t[0]
        x /= z
        y = ry * flat
        y += t[1]
        y /= z
        cam = self.event_camera
        W, H = cam.width, cam.height
        xd, yd = distort_normalized(x, y, cam.D)
        xp = np.floor(np.float32(cam.fx) * xd + np.float32(cam.cx + 0.5))
        yp = np.floor(np.float32(cam.fy) * yd + np.float32(cam.cy + 0.5))
        inside = (xp >= 0) & (xp < W) & (yp >= 0) & (yp < H)
        idx = (yp[inside] * W + xp[inside]).astype(np.intp)
        out = np.full(W * H, np.inf, dtype=np.float32)
        np.minimum.at(out, idx, z[inside])
        img = out.reshape(H, W)
        if fill_holes:
            import cv2

            eroded = cv2.erode(img, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
            holes = ~np.isfinite(img)
            img[holes] = eroded[holes]
        img[~np.isfinite(img)] = np.nan
        return img


# ---------------------------------------------------------------- one window, all methods


@dataclass(frozen=True)
class Calibration:
    """What compensation needs from the log's calibration (all optional but the model).

    `R_cam_imu`: `R_CI` rotating gyro rates into C. `R_body_cam`, `t_body_cam_m`: pose of C in
    `base_link` (for the camera velocity). `depth`: registration of the depth camera."""

    model: WarpModel
    R_cam_imu: np.ndarray
    R_body_cam: np.ndarray | None = None
    t_body_cam_m: np.ndarray | None = None
    depth: DepthRegistration | None = None


@dataclass(frozen=True)
class WindowCompensation:
    """All methods on one window: `results[method] = (WarpResult, DensityMetrics)`."""

    index: int
    t_start_ns: int
    t_end_ns: int
    segment: str | None
    omega_cam: np.ndarray | None
    """Camera rate at the window end (rad/s in C): the mean of the last `imu_mean_samples` gyro
    samples at or before it (mean10's rate; not the mean over a long window), None without IMU."""
    v_cam_m_s: np.ndarray | None
    """Camera velocity in C at the window end (m/s), None without a pose stream."""
    depth_used: bool
    depth_event_fraction: float
    """Share of the window's events with a valid registered depth (NaN without depth)."""
    results: dict[str, tuple[WarpResult, DensityMetrics | None]]
    """Density metrics are None when the `Compensator` was made with `density=False`."""
    notes: tuple[str, ...]


@dataclass(frozen=True)
class WindowInputs:
    """One window's prepared events and motion: rotations (None without IMU), mean camera rate
    (rad/s in C), per-event registered depth (m, NaN unknown; None without depth) and camera
    velocity in C (m/s; None without a pose stream), plus notes on what was missing."""

    prep: Prepared
    rot: EventRotations | None
    omega_cam: np.ndarray | None
    depth_event_m: np.ndarray | None
    v_cam_m_s: np.ndarray | None
    notes: tuple[str, ...]


class Compensator:
    """Runs the configured methods on `sync.Window`s. Keeps the last registered depth frame.
    `density=False`: warps only, no density metrics (stages that only need the warped events)."""

    def __init__(self, calib: Calibration, cfg: CompensationConfig, density: bool = True) -> None:
        bad = [m for m in cfg.methods if m not in METHODS]
        if bad or not cfg.methods:
            raise UsageError(f"unknown compensation method(s) {', '.join(bad) or '(none given)'} "
                             f"(choose from {', '.join(METHODS)})")
        if cfg.imu_mode not in IMU_MODES:
            raise UsageError(f"unknown IMU mode {cfg.imu_mode!r} (one of {', '.join(IMU_MODES)})")
        if cfg.imu_mean_samples < 1:
            raise UsageError("imu_mean_samples must be >= 1")
        if not (0 < cfg.depth_min_m < cfg.depth_max_m):
            raise UsageError("need 0 < depth_min_m < depth_max_m")
        self.calib = calib
        self.cfg = cfg
        self.density = density
        self._depth_key: tuple[int, str] | None = None
        self._depth_flat: np.ndarray | None = None

    def registered_depth(self, window: Window) -> np.ndarray | None:
        """The window's depth frame registered into the event camera, flat (H·W) float32."""
        if window.depth is None or self.calib.depth is None:
            return None
        key = (int(window.depth.t_ns), window.depth.frame_id)
        if key != self._depth_key:
            img = self.calib.depth.register(window.depth.depth_m, fill_holes=self.cfg.depth_fill_holes)
            self._depth_flat = img.ravel()
            self._depth_key = key
        return self._depth_flat

    def inputs(self, window: Window) -> WindowInputs:
        """Everything the warps need for `window`, computed once (the η/γ sweep reuses it)."""
        cfg, cal, model = self.cfg, self.calib, self.calib.model
        t_ref = int(window.t_end_ns)
        prep = prepare(model, window.events, t_ref)
        notes: list[str] = []
        omega_cam_all = gyro_to_camera(window.omega_imu, cal.R_cam_imu) if window.omega_imu.size else None
        rot = None
        omega_mean = None
        if omega_cam_all is not None:
            omega_mean = mean_rate(window.imu_t_ns, omega_cam_all, t_ref, cfg.imu_mean_samples)
            rot = event_rotations(cfg.imu_mode, window.imu_t_ns, omega_cam_all, window.events.t_ns,
                                  t_ref, prep.dt_s, cfg.imu_mean_samples, omega_mean)
        else:
            notes.append("no IMU samples: methods other than none are not compensated")
        depth_flat = self.registered_depth(window)
        depth_event = None
        if depth_flat is not None and prep.idx is not None:
            depth_event = depth_flat[prep.idx]
        v_cam = None
        odo = window.odometry
        if odo is not None and odo.v_world_m_s is not None and cal.R_body_cam is not None:
            t_bc = cal.t_body_cam_m if cal.t_body_cam_m is not None else np.zeros(3)
            v_cam = camera_velocity(odo.R_world_body, odo.v_world_m_s, cal.R_body_cam, t_bc, omega_mean)
            if not np.isfinite(v_cam).all():  # (the synchroniser drops such velocities; a window built elsewhere)
                v_cam = None
        return WindowInputs(prep, rot, omega_mean, depth_event, v_cam, tuple(notes))

    def scale_for(self, inputs: WindowInputs, gamma: float) -> tuple[np.ndarray | None, str | None]:
        """`S(D)` per event for `gamma` (None when γ = 0 or without depth, with a note then)."""
        cfg = self.cfg
        if gamma == 0.0:
            return None, None
        if inputs.depth_event_m is None:
            return None, "nonlinear: no depth, S(D) = 1"
        return depth_scale(inputs.depth_event_m, gamma, cfg.depth_min_m, cfg.depth_max_m, cfg.depth_eps_m), None

    def __call__(self, window: Window, inputs: WindowInputs | None = None) -> WindowCompensation:
        cfg, model = self.cfg, self.calib.model
        inp = self.inputs(window) if inputs is None else inputs
        prep, rot, depth_event = inp.prep, inp.rot, inp.depth_event_m
        notes = list(inp.notes)
        scale = None
        if "nonlinear" in cfg.methods:
            scale, note = self.scale_for(inp, cfg.gamma)
            if note:
                notes.append(note)
        results: dict[str, tuple[WarpResult, DensityMetrics | None]] = {}
        for m in cfg.methods:
            res = warp(m, prep, rot, model, eta=cfg.eta, scale=scale, depth_event_m=depth_event,
                       v_cam_m_s=inp.v_cam_m_s)
            if res.note and rot is not None:
                notes.append(res.note)
            results[m] = (res, density_metrics(res.x, res.y, model.width, model.height) if self.density else None)
        return WindowCompensation(
            index=window.index,
            t_start_ns=window.t_start_ns,
            t_end_ns=int(window.t_end_ns),
            segment=window.segment,
            omega_cam=inp.omega_cam,
            v_cam_m_s=inp.v_cam_m_s,
            depth_used=depth_event is not None,
            depth_event_fraction=(
                float(np.count_nonzero(np.isfinite(depth_event))) / max(len(prep), 1)
                if depth_event is not None else math.nan
            ),
            results=results,
            notes=tuple(notes),
        )


def density_rows(comp: WindowCompensation) -> list[dict[str, object]]:
    """The `density.csv` rows of one window (SPEC §8): one per method (none without metrics)."""
    rows = []
    for m, (_, met) in comp.results.items():
        if met is None:  # a `Compensator(density=False)` result
            continue
        rows.append({
            "window": comp.index,
            "t_start_ns": comp.t_start_ns,
            "t_end_ns": comp.t_end_ns,
            "segment": comp.segment or "",
            "method": m,
            "events": met.events,
            "pixels": met.pixels,
            "density": met.density,
            "contrast": met.contrast,
            "outside_fraction": met.outside_fraction,
        })
    return rows


# ---------------------------------------------------------------- the density table


def density_table(
    rows: Iterable[Mapping[str, object]], methods: Sequence[str], baseline: str = "linear"
) -> list[dict[str, object]]:
    """Aggregate per-window rows (`segment`, `method`, `density`) into one row per segment plus
    `all`: `windows`, the mean density of each method (windows with a finite density), and
    `gain_<m>_pct = 100 (mean_m / mean_baseline − 1)` for every other method. Segments keep their
    order of first appearance; a missing segment is named `unsegmented`."""
    sums: dict[str, dict[str, list[float]]] = {}
    windows: dict[str, set[object]] = {}
    for r in rows:
        seg = str(r.get("segment") or "unsegmented")
        m = str(r["method"])
        dens = float(r["density"])  # type: ignore[arg-type]
        for key in (seg, "all"):
            acc = sums.setdefault(key, {})
            windows.setdefault(key, set()).add(r.get("window"))
            if math.isfinite(dens):
                a = acc.setdefault(m, [0.0, 0.0])
                a[0] += dens
                a[1] += 1
    order = [k for k in sums if k != "all"] + (["all"] if "all" in sums else [])
    table = []
    for seg in order:
        row: dict[str, object] = {"segment": seg, "windows": len(windows[seg])}
        means = {}
        for m in methods:
            s, n = sums[seg].get(m, [0.0, 0.0])
            means[m] = s / n if n else math.nan
            row[m] = means[m]
        if baseline in methods:
            base = means[baseline]
            for m in methods:
                if m != baseline:
                    ok = math.isfinite(base) and base > 0 and math.isfinite(means[m])
                    row[f"gain_{m}_pct"] = 100.0 * (means[m] / base - 1.0) if ok else math.nan
        table.append(row)
    return table


def density_table_markdown(table: Sequence[Mapping[str, object]], methods: Sequence[str]) -> str:
    """The density table as a GitHub markdown table (densities to 3 decimals, gains to 1)."""
    gains = [k for k in (table[0].keys() if table else []) if str(k).startswith("gain_")]
    head = ["segment", "windows", *methods, *[f"{g[5:-4]} vs linear (%)" for g in gains]]

    def fmt(v: object, digits: int) -> str:
        if isinstance(v, float):
            return "–" if not math.isfinite(v) else f"{v:+.{digits}f}" if digits == 1 else f"{v:.{digits}f}"
        return str(v)

    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in table:
        cells = [str(r["segment"]), str(r["windows"])]
        cells += [fmt(r.get(m, math.nan), 3) for m in methods]
        cells += [fmt(r.get(g, math.nan), 1) for g in gains]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
