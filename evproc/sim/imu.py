"""IMU model: gyro and accelerometer with constant bias, bias random walk and white noise.

Measured in `imu_link` I (here rotated by `R_body_imu` from `base_link`, mounted at its origin):
`ω_I = R_body_imuᵀ ω_B + b_g + n_g` (rad/s) and the specific force
`f_I = R_body_imuᵀ R_world_bodyᵀ (a_W − g_W) + b_a + n_a` (m/s²), `g_W = (0, 0, −9.81)`, so an IMU at
rest reads +9.81 m/s² along its up axis (ROS convention). Noise densities are continuous-time
(per √Hz); the discrete std per sample is density·√rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evproc.config import SimConfig

from evproc.sim.trajectory import TrajectoryState

GRAVITY_W = np.array([0.0, 0.0, -9.81])


@dataclass
class ImuParams:
    """IMU noise model; values and units documented in `SimConfig` (`from_config`)."""

    gyro_noise_density: float
    gyro_bias_sigma: float
    gyro_bias_walk: float
    accel_noise_density: float
    accel_bias_sigma: float
    accel_bias_walk: float
    rate_hz: float

    @staticmethod
    def from_config(cfg: SimConfig) -> ImuParams:
        return ImuParams(cfg.gyro_noise_density, cfg.gyro_bias_sigma, cfg.gyro_bias_walk, cfg.accel_noise_density,
                         cfg.accel_bias_sigma, cfg.accel_bias_walk, cfg.imu_rate_hz)  # fmt: skip


class ImuSimulator:
    """Stateful IMU: call `measure` on consecutive, increasing chunks of sample times."""

    def __init__(self, params: ImuParams, rng: np.random.Generator, R_body_imu: np.ndarray | None = None) -> None:
        self.params = params
        self.rng = rng
        self.R_body_imu = np.eye(3) if R_body_imu is None else np.asarray(R_body_imu, float)
        self.gyro_bias = rng.normal(0.0, params.gyro_bias_sigma, 3)
        self.accel_bias = rng.normal(0.0, params.accel_bias_sigma, 3)

    def measure(self, state: TrajectoryState) -> tuple[np.ndarray, np.ndarray]:
        """(omega_imu (N, 3) rad/s, accel_imu (N, 3) m/s²) at the state's times."""
        p = self.params
        n = state.t_s.shape[0]
        dt = 1.0 / p.rate_hz
        sq = np.sqrt(p.rate_hz)
        gw = self.gyro_bias + np.cumsum(self.rng.normal(0.0, p.gyro_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
        aw = self.accel_bias + np.cumsum(self.rng.normal(0.0, p.accel_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
        self.gyro_bias, self.accel_bias = gw[-1].copy(), aw[-1].copy()
        Rbi_T = self.R_body_imu.T
        omega = state.omega_body @ Rbi_T.T + gw + self.rng.normal(0.0, p.gyro_noise_density * sq, (n, 3))
        f_world = state.a_world_m_s2 - GRAVITY_W
        f_body = np.einsum("nji,nj->ni", state.R_world_body, f_world)
        accel = f_body @ Rbi_T.T + aw + self.rng.normal(0.0, p.accel_noise_density * sq, (n, 3))
        return omega, accel
