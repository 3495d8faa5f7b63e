"""Camera model helpers and SO(3) tools. Conventions: SPEC §1.

Pixels: x = column, y = row, pixel centres at integers. Camera optical frame C: x right, y down,
z forward. `R_AB` maps B-vectors into A. Rotation vectors are axis × angle (rad). Quaternions are
in ROS order `(x, y, z, w)`, Hamilton convention, unit norm.
"""

from __future__ import annotations

import math

import numpy as np

from evproc.errors import InputError
from evproc.types import CameraModel

# cv2.undistortPoints by default runs a fixed 5 iterations, which leaves up to ~0.1 px error in the
# corners of a strongly distorted lens (the paper's k1 = -0.383); iterate to convergence instead.
_UNDISTORT_CRITERIA = (3, 200, 1e-9)  # cv2.TERM_CRITERIA_COUNT + EPS, max iterations, eps (px)


# ---------------------------------------------------------------- camera model


def plumb_bob(camera: CameraModel) -> np.ndarray:
    """The five plumb_bob coefficients (k1, k2, p1, p2, k3), zero-padded."""
    if camera.distortion_model not in ("plumb_bob", "rational_polynomial", ""):
        raise InputError(f"unsupported distortion model {camera.distortion_model!r} (plumb_bob only)")
    d = np.zeros(5, dtype=np.float64)
    coeffs = np.asarray(camera.D, dtype=np.float64).ravel()
    if camera.distortion_model == "rational_polynomial" and np.any(coeffs[5:] != 0):
        raise InputError("rational_polynomial distortion with k4..k6 != 0 is not supported")
    d[: min(5, coeffs.size)] = coeffs[:5]
    return d


def distort_normalized(xn: np.ndarray, yn: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """plumb_bob distortion of normalised coordinates (x/z, y/z) → distorted normalised coordinates.

    `D = (k1, k2, p1, p2, k3)` (OpenCV / ROS CameraInfo order).
    """
    d = np.zeros(5)
    coeffs = np.asarray(D, dtype=np.float64).ravel()[:5]
    d[: coeffs.size] = coeffs
    k1, k2, p1, p2, k3 = (float(v) for v in d)
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def project_points(
    points_cam: np.ndarray, camera: CameraModel, distort: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points in C (N×3, metres) to pixels; `distort=False` gives the ideal pinhole `K`.

    Returns `(x, y, in_front)`; points with z <= 0 get NaN coordinates and `in_front = False`.
    """
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = P[:, 2]
    in_front = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = np.where(in_front, P[:, 0] / z, np.nan)
        yn = np.where(in_front, P[:, 1] / z, np.nan)
    if distort:
        xn, yn = distort_normalized(xn, yn, plumb_bob(camera))
    return camera.fx * xn + camera.cx, camera.fy * yn + camera.cy, in_front


def undistort_points(camera: CameraModel, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixel coordinates → undistorted pixel coordinates of the same `K` (cv2.undistortPoints).

    Iterates to convergence (not OpenCV's default fixed 5 iterations).
    """
    import cv2

    pts = np.stack([np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()], axis=1)
    K = np.asarray(camera.K, dtype=np.float64)
    out = cv2.undistortPoints(
        pts.reshape(-1, 1, 2), K, plumb_bob(camera), None, K, criteria=_UNDISTORT_CRITERIA
    ).reshape(-1, 2)
    shape = np.shape(x)
    return out[:, 0].reshape(shape), out[:, 1].reshape(shape)


def undistortion_lut(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel undistortion lookup table: `lut_x[y, x], lut_y[y, x]` (float32, H×W).

    The undistorted pixel position (ideal pinhole with the camera's own `K`) of the centre of raw
    pixel (x, y). SPEC §4: every method works on these coordinates.
    """
    if camera.width <= 0 or camera.height <= 0:
        raise InputError(f"camera size {camera.width}x{camera.height} is not valid")
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width]
    ux, uy = undistort_points(camera, xs.astype(np.float64), ys.astype(np.float64))
    return ux.astype(np.float32), uy.astype(np.float32)


def pinhole_rays(camera: CameraModel, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Undistorted pixel coordinates → rays `K⁻¹ [x, y, 1]ᵀ` (N×3, z = 1)."""
    xn = (np.asarray(x, np.float64) - camera.cx) / camera.fx
    yn = (np.asarray(y, np.float64) - camera.cy) / camera.fy
    return np.stack([xn, yn, np.ones_like(xn)], axis=-1)


# ---------------------------------------------------------------- SO(3)


def norm(v: np.ndarray) -> float:
    """Euclidean norm of a vector: √(v·v), the bits of `float(np.linalg.norm(v))` (which computes
    the same) without its wrapper, a few µs per call in the per-window scoring."""
    sq = v.dot(v)
    return math.sqrt(sq) if type(sq) is np.float64 else float(np.sqrt(sq))  # float32: its own sqrt


def row_norms(a: np.ndarray) -> np.ndarray:
    """Norms of the rows of a float64 (n, k) array: √Σ a², the bits of `np.linalg.norm(a, axis=1)`."""
    return np.sqrt(np.add.reduce(a * a, axis=1))


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix `[v]×` (so that `skew(a) @ b == cross(a, b)`)."""
    x, y, z = (float(c) for c in np.asarray(v, dtype=np.float64).ravel()[:3])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) → rotation matrix (Rodrigues). Accepts (3,) or (N, 3) → (3,3)/(N,3,3)."""
    r = np.asarray(rotvec, dtype=np.float64)
    single = r.ndim == 1
    r = r.reshape(-1, 3)
    phi2 = np.einsum("ij,ij->i", r, r)
    phi = np.sqrt(phi2)
    small = phi < 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(small, 1.0 - phi2 / 6.0, np.sin(phi) / phi)
        b = np.where(small, 0.5 - phi2 / 24.0, (1.0 - np.cos(phi)) / phi2)
    Kx = np.zeros((r.shape[0], 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -r[:, 2], r[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = r[:, 2], -r[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -r[:, 1], r[:, 0]
    R = np.eye(3)[None] + a[:, None, None] * Kx + b[:, None, None] * (Kx @ Kx)
    return R[0] if single else R


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → rotation vector (rad), angle in [0, π]. Accepts (3,3) or (N,3,3)."""
    M = np.asarray(R, dtype=np.float64)
    single = M.ndim == 2
    M = M.reshape(-1, 3, 3)
    cos = np.clip((np.trace(M, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    phi = np.arccos(cos)
    w = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)
    sin = np.sin(phi)
    out = np.empty((M.shape[0], 3))
    small = phi < 1e-4
    out[small] = 0.5 * w[small] * (1.0 + phi[small, None] ** 2 / 6.0)
    regular = ~small & (phi < np.pi - 1e-3)
    out[regular] = w[regular] * (phi[regular] / (2.0 * sin[regular]))[:, None]
    near_pi = ~small & ~regular
    if np.any(near_pi):
        for i in np.flatnonzero(near_pi):
            # symmetric part (R + Rᵀ)/2 = cos φ I + (1 − cos φ) nnᵀ: take its largest column
            B = ((M[i] + M[i].T) / 2.0 - cos[i] * np.eye(3)) / (1.0 - cos[i])
            k = int(np.argmax(np.diag(B)))
            n = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
            # fix the sign of n with the antisymmetric part (valid while sin(phi) > 0)
            if np.dot(n, w[i]) < 0:
                n = -n
            out[i] = n * phi[i]
    return out[0] if single else out


def quat_rows(x: float, y: float, z: float, w: float) -> list[list[float]]:
    """Quaternion (x, y, z, w), any norm > 0 → rows of its rotation matrix, plain floats (the scalar
    core of `quat_to_matrix`, for per-message decoders). Raises `InputError` on a zero or non-finite one."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not (math.isfinite(n) and n >= 1e-12):
        raise InputError(f"not a valid quaternion: {[x, y, z, w]}")
    x, y, z, w = x / n, y / n, z / n, w / n
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion in ROS order (x, y, z, w) → rotation matrix. Normalises the input."""
    q = np.asarray(q_xyzw, dtype=np.float64).ravel()
    if q.size != 4:
        raise InputError(f"not a valid quaternion: {q.tolist()}")
    return np.array(quat_rows(*(float(v) for v in q)))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
    M = np.asarray(R, dtype=np.float64)
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s, s / 4])
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        s = 2.0 * np.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
        q = np.array([s / 4, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s, (M[2, 1] - M[1, 2]) / s])
    elif M[1, 1] > M[2, 2]:
        s = 2.0 * np.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
        q = np.array([(M[0, 1] + M[1, 0]) / s, s / 4, (M[1, 2] + M[2, 1]) / s, (M[0, 2] - M[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
        q = np.array([(M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, s / 4, (M[1, 0] - M[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def _so3_exp_floats(x: float, y: float, z: float) -> np.ndarray:
    """`so3_exp` of one rotation vector with plain floats (Rodrigues)."""
    phi2 = x * x + y * y + z * z
    if phi2 < 1e-8:
        a, b = 1.0 - phi2 / 6.0, 0.5 - phi2 / 24.0
    else:
        phi = math.sqrt(phi2)
        a, b = math.sin(phi) / phi, (1.0 - math.cos(phi)) / phi2
    xx, yy, zz, xy, xz, yz = b * x * x, b * y * y, b * z * z, b * x * y, b * x * z, b * y * z
    return np.array([[1.0 - yy - zz, xy - a * z, xz + a * y],
                     [xy + a * z, 1.0 - xx - zz, yz - a * x],
                     [xz - a * y, yz + a * x, 1.0 - xx - yy]])


def slerp(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """Geodesic interpolation `R0 · exp(s · log(R0ᵀ R1))`, s in [0, 1] (s outside extrapolates).
    One pair of matrices takes a plain-float path (the synchroniser calls this per window); the
    relative rotation near π takes `so3_log`'s careful one."""
    D = R0.T @ R1
    if D.shape == (3, 3):
        (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = D.tolist()
        phi = math.acos(max(-1.0, min(1.0, (d00 + d11 + d22 - 1.0) / 2.0)))
        if phi < math.pi - 1e-3:
            f = 0.5 * (1.0 + phi * phi / 6.0) if phi < 1e-4 else phi / (2.0 * math.sin(phi))
            f *= s
            return R0 @ _so3_exp_floats(f * (d21 - d12), f * (d02 - d20), f * (d10 - d01))
    return R0 @ so3_exp(s * so3_log(D))


def integrate_gyro(t_ns: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Integrate body rates on SO(3): orientations `R_0k` of the frame at `t_k` in the frame at `t_0`.

    `omega` (N×3, rad/s) in the rotating frame itself (body rates, dR/dt = R [ω]×). Each interval
    uses the midpoint rate (ω_k + ω_{k+1})/2 — exact for a constant rate, second order otherwise.
    Returns (N, 3, 3) with `R_00 = I`.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    w = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    n = t.shape[0]
    out = np.empty((n, 3, 3))
    if n == 0:
        return out
    out[0] = np.eye(3)
    if n > 1:
        dt_s = np.diff(t).astype(np.float64) * 1e-9
        steps = so3_exp(0.5 * (w[1:] + w[:-1]) * dt_s[:, None])
        for k in range(n - 1):
            out[k + 1] = out[k] @ steps[k]
    return out
