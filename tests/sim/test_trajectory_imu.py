"""Trajectories and the IMU model: derivatives, frames, gravity sign, gyro integration."""

from __future__ import annotations

import numpy as np
import pytest

from evproc.sim.imu import ImuParams, ImuSimulator
from evproc.sim.scenarios import SCENARIOS
from evproc.config import SimConfig
from evproc.sim.trajectory import SpeedProfile, Trajectory, so3_log


def _const(v):
    return lambda t: np.tile(np.asarray(v, float), (t.shape[0], 1))


def test_speed_profile_respects_limits_and_distance() -> None:
    prof = SpeedProfile.with_accel(0.0, 3.0, 2.0, 20.0)
    t = np.linspace(-1, 12, 130001)
    s = prof.distance(t)
    v = np.gradient(s, t)
    a = np.gradient(v, t)
    assert s[-1] == pytest.approx(20.0, abs=1e-9)
    assert v.max() == pytest.approx(3.0, abs=1e-6) and v.min() > -1e-9
    assert np.abs(a).max() == pytest.approx(2.0, abs=1e-3)
    np.testing.assert_allclose(prof.accel(t)[10:-10], a[10:-10], atol=2e-3)


def test_constant_yaw_rate_gives_body_rate_about_z() -> None:
    traj = Trajectory(_const([0, 0, 1]), lambda t: np.stack([0 * t, 0 * t, 0.7 * t], axis=1))
    st = traj.state(np.array([0.3, 1.0]))
    np.testing.assert_allclose(st.omega_body, [[0, 0, 0.7]] * 2, atol=1e-7)


def test_body_rate_is_in_the_body_frame() -> None:
    """Roll rate at yaw 90°: the rate is about body x, not world x."""
    traj = Trajectory(_const([0, 0, 1]), lambda t: np.stack([0.5 * t, 0 * t, np.pi / 2 + 0 * t], axis=1))
    st = traj.state(np.array([0.2]))
    np.testing.assert_allclose(st.omega_body[0], [0.5, 0, 0], atol=1e-7)
    np.testing.assert_allclose(st.R_world_body[0] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_accelerometer_reads_plus_g_up_at_rest_and_specific_force_in_flight() -> None:
    params = ImuParams(gyro_noise_density=0, gyro_bias_sigma=0, gyro_bias_walk=0, accel_noise_density=0,
                       accel_bias_sigma=0, accel_bias_walk=0, rate_hz=1000.0)
    imu = ImuSimulator(params, np.random.default_rng(0))
    rest = Trajectory(_const([1, 2, 1]), _const([0, 0, 1.0]))
    om, acc = imu.measure(rest.state(np.arange(5) * 1e-3))
    np.testing.assert_allclose(acc, [[0, 0, 9.81]] * 5, atol=1e-6)
    np.testing.assert_allclose(om, 0, atol=1e-9)
    # accelerating at 2 m/s² along world +y with yaw 90°: body x reads +2
    move = Trajectory(lambda t: np.stack([0 * t, t * t, 0 * t + 1], axis=1), _const([0, 0, np.pi / 2]))
    _, acc = imu.measure(move.state(np.array([0.5])))
    np.testing.assert_allclose(acc[0], [2.0, 0, 9.81], atol=1e-4)


def test_integrated_gyro_matches_ground_truth_orientation_within_noise() -> None:
    """`sequences`' hover-yaw segment: integrate the noisy gyro on SO(3) against R_world_body."""
    setup = SCENARIOS["sequences"].build(0, 12.0, SimConfig())
    traj = setup.trajectory
    params = ImuParams.from_config(SimConfig())
    imu = ImuSimulator(params, np.random.default_rng(1))
    t = np.arange(0, 2001) * 1e-3
    st = traj.state(t)
    omega, _ = imu.measure(st)
    R = st.R_world_body[0].copy()
    err = np.zeros(len(t))
    for k in range(len(t) - 1):
        R = R @ _exp(0.5 * (omega[k] + omega[k + 1]) * 1e-3)
        err[k + 1] = np.linalg.norm(so3_log((st.R_world_body[k + 1].T @ R)[None])[0])
    # bias (≤ 4σ per axis) over 2 s plus the white noise's random walk (density·√T), 3σ, 3 axes
    bound = 4 * params.gyro_bias_sigma * np.sqrt(3) * 2.0 + 3 * params.gyro_noise_density * np.sqrt(2.0 * 3)
    assert err.max() < bound
    # the segment really rotates, so a sign or frame error would fail: its largest excursion
    swing = max(np.linalg.norm(so3_log((st.R_world_body[0].T @ st.R_world_body[k])[None])[0]) for k in range(0, 2001, 50))
    assert swing > 3 * bound  # a sign error would be off by ~2 swings


def _exp(w: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if a < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(a) / a * K + (1 - np.cos(a)) / a**2 * K @ K
