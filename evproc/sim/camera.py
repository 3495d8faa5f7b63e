"""Simulated cameras: the paper's calibration, plumb_bob distortion, per-pixel rays, mounting (SPEC §7).

Optical frame C: x right, y down, z forward. `base_link` B: x forward, y left, z up (REP 103).
Rendering goes backwards through the lens: for each pixel centre (distorted image) the undistorted
normalised ray `(x, y, 1)` is computed once (OpenCV's iterative undistortion, then refined with
Newton steps so that re-distorting it lands on the pixel centre within 1e-6 px).
"""

from __future__ import annotations


import numpy as np

from evproc.errors import InputError
from evproc.types import CameraModel, Transform

# The paper's calibration (Section 5, Kalibr): 240x180, f = 199.37 px, c = (133.75, 113.99).
PAPER_WIDTH = 240
PAPER_HEIGHT = 180
PAPER_F_PX = 199.37
PAPER_C_PX = (133.75, 113.99)
PAPER_D = (-0.383, 0.189, -0.001, -0.001, 0.0)  # k1, k2, p1, p2, k3

EVENT_FRAME = "dvs_optical_frame"
DEPTH_FRAME = "depth_optical_frame"
BASE_FRAME = "base_link"
IMU_FRAME = "imu_link"

# Columns: the optical axes x (right), y (down), z (forward) expressed in base_link.
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
EVENT_CAM_T_BASE_M = (0.1, 0.0, 0.0)
DEPTH_CAM_T_BASE_M = (0.1, 0.0, -0.03)


def paper_camera(frame_id: str = EVENT_FRAME) -> CameraModel:
    """The paper's event camera: 240x180, f 199.37 px, plumb_bob (k1 -0.383, k2 0.189, p1 = p2 = -0.001)."""
    K = np.array([[PAPER_F_PX, 0.0, PAPER_C_PX[0]], [0.0, PAPER_F_PX, PAPER_C_PX[1]], [0.0, 0.0, 1.0]])
    return CameraModel(PAPER_WIDTH, PAPER_HEIGHT, K, np.array(PAPER_D, dtype=float), "plumb_bob", frame_id)


def depth_camera_for(event_camera: CameraModel, frame_id: str = DEPTH_FRAME) -> CameraModel:
    """The depth camera: same size and K as the event camera, rectified (no distortion, `image_rect_raw`)."""
    return CameraModel(event_camera.width, event_camera.height, event_camera.K.copy(), np.zeros(5), "plumb_bob", frame_id)


def distort_normalised(xy: np.ndarray, D: np.ndarray) -> np.ndarray:
    """plumb_bob (OpenCV) distortion of normalised coordinates `(N, 2)` → distorted normalised `(N, 2)`."""
    d = np.zeros(8)
    d[: min(8, D.size)] = D[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def project(camera: CameraModel, p_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates `(N, 2)` (x column, y row) of points `(N, 3)` in the optical frame (z > 0)."""
    xy = p_cam[:, :2] / p_cam[:, 2:3]
    xd = distort_normalised(xy, camera.D)
    K = camera.K
    u = K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2]
    v = K[1, 1] * xd[:, 1] + K[1, 2]
    return np.stack([u, v], axis=1)


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """Undistorted rays `(H*W, 3)` (x, y, 1) in the optical frame through each pixel centre, row-major.

    The depth along the ray parameter equals the optical-frame z (the depth image's value).
    Raises `InputError` when the distortion is not invertible over the image.
    """
    import cv2

    w, h = camera.width, camera.height
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1)
    if not np.any(camera.D):
        K = camera.K
        y = (pix[:, 1] - K[1, 2]) / K[1, 1]
        x = (pix[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y, np.ones_like(x)], axis=1)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    xy = cv2.undistortPoints(pix.reshape(-1, 1, 2), camera.K, camera.D, None, None, None, criteria).reshape(-1, 2)
    Kinv = np.linalg.inv(camera.K)
    target = (pix @ Kinv[:2, :2].T) + Kinv[:2, 2]  # distorted normalised coordinates of pixel centres
    eps = 1e-6
    for _ in range(20):  # Newton refinement with a numerical Jacobian
        f0 = distort_normalised(xy, camera.D) - target
        jx = (distort_normalised(xy + [eps, 0.0], camera.D) - distort_normalised(xy - [eps, 0.0], camera.D)) / (2 * eps)
        jy = (distort_normalised(xy + [0.0, eps], camera.D) - distort_normalised(xy - [0.0, eps], camera.D)) / (2 * eps)
        det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        dx = (jy[:, 1] * f0[:, 0] - jy[:, 0] * f0[:, 1]) / det
        dy = (-jx[:, 1] * f0[:, 0] + jx[:, 0] * f0[:, 1]) / det
        xy = xy - np.stack([dx, dy], axis=1)
    residual_px = np.abs(distort_normalised(xy, camera.D) - target).max() * camera.fx
    if not np.isfinite(residual_px) or residual_px > 1e-3:
        raise InputError(f"camera distortion is not invertible over the image (residual {residual_px:.3g} px)")
    return np.stack([xy[:, 0], xy[:, 1], np.ones(len(xy))], axis=1)


def mounting_transforms() -> list[Transform]:
    """`/tf_static`: base_link → imu_link (identity), → event and depth optical frames (SPEC §7)."""
    return [
        Transform(BASE_FRAME, IMU_FRAME, np.eye(3), np.zeros(3)),
        Transform(BASE_FRAME, EVENT_FRAME, R_BASE_OPTICAL.copy(), np.array(EVENT_CAM_T_BASE_M)),
        Transform(BASE_FRAME, DEPTH_FRAME, R_BASE_OPTICAL.copy(), np.array(DEPTH_CAM_T_BASE_M)),
    ]
