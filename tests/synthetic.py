"""Synthetic scenes, motions and streams with known answers for the compensation and sync tests."""

from __future__ import annotations

import heapq
from collections.abc import Iterator

import numpy as np

from evproc.geometry import distort_normalized, so3_exp
from evproc.types import CameraModel, DepthFrame, EventChunk, Events, ImuSample, Odometry, Segment


def paper_camera(distorted: bool = True) -> CameraModel:
    """The paper's event camera: 240×180, f = 199.37 px, c = (133.75, 113.99), plumb_bob."""
    K = np.array([[199.37, 0.0, 133.75], [0.0, 199.37, 113.99], [0.0, 0.0, 1.0]])
    D = np.array([-0.383, 0.189, -0.001, -0.001, 0.0]) if distorted else np.zeros(5)
    return CameraModel(240, 180, K, D, "plumb_bob", "dvs_optical")


def points_in_view(camera: CameraModel, n: int, rng: np.random.Generator, z_m=(1.0, 10.0), margin_px=20.0):
    """`n` points in C whose ideal-pinhole projection lies inside the image (with a margin)."""
    x = rng.uniform(margin_px, camera.width - margin_px, n)
    y = rng.uniform(margin_px, camera.height - margin_px, n)
    z = rng.uniform(*z_m, n)
    return np.stack([(x - camera.cx) / camera.fx * z, (y - camera.cy) / camera.fy * z, z], axis=1)


def pinhole(camera: CameraModel, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ideal (undistorted) projection of points in C."""
    return camera.fx * P[:, 0] / P[:, 2] + camera.cx, camera.fy * P[:, 1] / P[:, 2] + camera.cy


def observe(P_ref: np.ndarray, theta: np.ndarray, v_cam: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Where static points seen at `P_ref` in C(t_ref) were in C(t_i): `R(Θ_i)(P_ref + v_C dt_i)`.

    `theta` (N, 3): rotation C(t_i) → C(t_ref) (R(Θ) = R_{C_i C_ref}); `v_cam`: camera velocity
    in C(t_ref) (constant in W); `dt_s = t_ref − t_i`.
    """
    R = so3_exp(theta)
    Q = P_ref + np.asarray(v_cam, float)[None, :] * dt_s[:, None]
    return np.einsum("nij,nj->ni", R, Q)


def raw_pixels(camera: CameraModel, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted (raw sensor) projection of points in C."""
    xd, yd = distort_normalized(P[:, 0] / P[:, 2], P[:, 1] / P[:, 2], camera.D)
    return camera.fx * xd + camera.cx, camera.fy * yd + camera.cy


def rotating_events(
    camera: CameraModel,
    omega_cam: np.ndarray,
    rng: np.random.Generator,
    n_points: int = 400,
    n_events: int = 15_000,
    t0_ns: int = 0,
    window_ns: int = 10_000_000,
) -> tuple[Events, int]:
    """Events of a static point scene under a constant camera rate, on integer raw pixels.

    Returns the events (time-sorted, inside the sensor) and `t_ref_ns` (window end)."""
    t_ref = t0_ns + window_ns
    t = np.sort(rng.integers(t0_ns, t_ref, n_events))
    P_ref = points_in_view(camera, n_points, rng)
    which = rng.integers(0, n_points, n_events)
    dt = (t_ref - t) * 1e-9
    P = observe(P_ref[which], np.asarray(omega_cam)[None, :] * dt[:, None], np.zeros(3), dt)
    x, y = raw_pixels(camera, P)
    xi, yi = np.rint(x), np.rint(y)
    ok = (xi >= 0) & (xi < camera.width) & (yi >= 0) & (yi < camera.height) & (P[:, 2] > 0)
    ev = Events(
        t[ok].astype(np.int64),
        xi[ok].astype(np.uint16),
        yi[ok].astype(np.uint16),
        np.where(rng.random(int(ok.sum())) < 0.5, 1, -1).astype(np.int8),
    )
    return ev, t_ref


def random_events(rng: np.random.Generator, t0_ns: int, t1_ns: int, n: int, width=240, height=180) -> Events:
    t = np.sort(rng.integers(t0_ns, t1_ns, n)).astype(np.int64)
    return Events(
        t,
        rng.integers(0, width, n).astype(np.uint16),
        rng.integers(0, height, n).astype(np.uint16),
        np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8),
    )


def sensor_stream(
    duration_ns: int,
    rng: np.random.Generator,
    event_rate_hz: float = 300_000.0,
    event_msg_ns: int = 1_000_000,
    imu_ns: int | None = 1_000_000,
    depth_ns: int | None = 16_666_667,
    odom_ns: int | None = 10_000_000,
    segments: tuple[tuple[int, str], ...] = ((0, "hover"),),
    omega_imu=(0.1, -0.2, 0.3),
    imu_gap: tuple[int, int] | None = None,
    velocity_world=(1.0, 0.0, 0.0),
    yaw_rate=0.5,
    t0_ns: int = 1_000_000_000,
) -> Iterator[tuple[str, object]]:
    """A time-ordered `(kind, item)` stream like `log.iter_streams` (generated lazily).

    Odometry: constant velocity in W from the origin, yaw angle `yaw_rate·t`. IMU samples whose
    time falls in `imu_gap = (start, end)` (relative ns) are dropped."""

    def events_gen():
        t = t0_ns
        while t < t0_ns + duration_ns:
            n = rng.poisson(event_rate_hz * event_msg_ns * 1e-9)
            ev = random_events(rng, t, t + event_msg_ns, n)
            # a message is logged when its last event is known
            yield (t + event_msg_ns, 0, "events", EventChunk(t, "dvs", 240, 180, ev))
            t += event_msg_ns

    def periodic(period, kind, make, order):
        if period is None:
            return
        t = t0_ns
        while t < t0_ns + duration_ns:
            item = make(t)
            if item is not None:
                yield (t, order, kind, item)
            t += period

    def imu(t):
        if imu_gap is not None and imu_gap[0] <= t - t0_ns < imu_gap[1]:
            return None
        return ImuSample(t, "imu", np.asarray(omega_imu, float), np.array([0.0, 0.0, 9.81]))

    def depth(t):
        return DepthFrame(t, "depth", np.full((4, 4), 3.0, np.float32))

    def odom(t):
        s = (t - t0_ns) * 1e-9
        v = np.asarray(velocity_world, float)
        return Odometry(t, v * s, so3_exp(np.array([0.0, 0.0, yaw_rate * s])), v, np.array([0, 0, yaw_rate]))

    segs = ((t0_ns + dt, 1, "segments", Segment(t0_ns + dt, name)) for dt, name in segments)
    streams = [
        events_gen(),
        periodic(imu_ns, "imu", imu, 2),
        periodic(depth_ns, "depth", depth, 3),
        periodic(odom_ns, "odometry", odom, 4),
        segs,
    ]
    for _, _, kind, item in heapq.merge(*streams, key=lambda r: (r[0], r[1])):
        yield kind, item
