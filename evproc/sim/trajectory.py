"""Scripted UAV trajectories (open loop): position and ZYX Euler angles as smooth functions of time.

World W: z up. Body `base_link` B: x forward, y left, z up; `R_world_body = Rz(yaw) Ry(pitch) Rx(roll)`
(yaw = +90° flies along +y). Velocity and acceleration (in W) and the body rate `omega_body` (in B)
are central differences of the analytic functions (step 1e-4 s; error ≪ the IMU noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Fn = Callable[[np.ndarray], np.ndarray]  # times (N,) in s → (N, 3)
_H = 1e-4


def euler_to_R(euler: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw (rad) → (N, 3, 3) `R = Rz(yaw) Ry(pitch) Rx(roll)`."""
    r, p, y = euler[:, 0], euler[:, 1], euler[:, 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty((euler.shape[0], 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def so3_log(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations → (N, 3) rotation vectors (angle < π)."""
    tr = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(tr)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1) / 2
    s = np.sin(angle)
    scale = np.where(s > 1e-9, angle / np.maximum(s, 1e-300), 1.0)
    return w * scale[:, None]


@dataclass
class TrajectoryState:
    """Sampled state at times `t_s` (N,): W position/velocity/acceleration, R_world_body, body rate."""

    t_s: np.ndarray
    p_world_m: np.ndarray
    R_world_body: np.ndarray
    v_world_m_s: np.ndarray
    a_world_m_s2: np.ndarray
    omega_body: np.ndarray


@dataclass
class Trajectory:
    """`position(t)` (m, W) and `euler(t)` (rad) vectorised; `segments`: (start s, name)."""

    position: Fn
    euler: Fn
    segments: list[tuple[float, str]] = field(default_factory=list)

    def pose(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return self.position(t), euler_to_R(self.euler(t))

    def state(self, t_s: np.ndarray) -> TrajectoryState:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        p0, pm, pp = self.position(t), self.position(t - _H), self.position(t + _H)
        v = (pp - pm) / (2 * _H)
        a = (pp - 2 * p0 + pm) / (_H * _H)
        R0 = euler_to_R(self.euler(t))
        Rm = euler_to_R(self.euler(t - _H))
        Rp = euler_to_R(self.euler(t + _H))
        omega = so3_log(np.einsum("nji,njk->nik", Rm, Rp)) / (2 * _H)  # body rate at t (midpoint)
        return TrajectoryState(t, p0, R0, v, a, omega)

    def segment_at(self, t_s: float) -> str:
        name = self.segments[0][1] if self.segments else ""
        for start, seg in self.segments:
            if t_s >= start:
                name = seg
        return name


# ------------------------------------------------------------------ smooth building blocks
def window_osc(t: np.ndarray, t0: float, T: float, amp: float, cycles: float) -> np.ndarray:
    """`amp·sin(2π·cycles·τ/T)·sin²(πτ/T)` for τ = t − t0 in [0, T], else 0 (zero rate at both ends)."""
    tau = np.clip((t - t0) / T, 0.0, 1.0)
    return amp * np.sin(2 * np.pi * cycles * tau) * np.sin(np.pi * tau) ** 2


@dataclass(frozen=True)
class SpeedProfile:
    """Along-track distance s(t) (m): smooth start at `t0`, cosine velocity ramps of duration
    `ramp_s` up to `v_max`, cruise, ramp down so that the total is `distance_m` (or no stop if None)."""

    t0: float
    v_max: float
    ramp_s: float
    distance_m: float | None = None

    @staticmethod
    def with_accel(t0: float, v_max: float, a_max: float, distance_m: float | None) -> SpeedProfile:
        """Peak acceleration of the cosine ramp is v_max·π/(2·ramp) = a_max."""
        return SpeedProfile(t0, v_max, np.pi * v_max / (2 * a_max), distance_m)

    def _ramp(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance and acceleration during an up-ramp, τ in [0, ramp]."""
        T, V = self.ramp_s, self.v_max
        s = V / 2 * (tau - T / np.pi * np.sin(np.pi * tau / T))
        a = V / 2 * np.pi / T * np.sin(np.pi * tau / T)
        return s, a

    @property
    def t_stop(self) -> float:
        if self.distance_m is None:
            return np.inf
        ramp_d = self.v_max * self.ramp_s / 2
        cruise = max(0.0, self.distance_m - 2 * ramp_d) / self.v_max
        return self.t0 + 2 * self.ramp_s + cruise

    def distance(self, t: np.ndarray) -> np.ndarray:
        T, V = self.ramp_s, self.v_max
        tau = np.maximum(t - self.t0, 0.0)
        up, _ = self._ramp(np.minimum(tau, T))
        s = up + V * np.maximum(tau - T, 0.0)
        if self.distance_m is not None:
            # down-ramp: v = V − v_up(td), so s = s(t_dec) + V·td − s_up(td); then at rest
            t_dec = self.t_stop - T
            s_dec = float(self._ramp(np.full(1, T))[0][0] + V * max(t_dec - self.t0 - T, 0.0))
            td = np.clip(t - t_dec, 0.0, T)
            s_up_td, _ = self._ramp(td)
            s = np.where(t > t_dec, s_dec + V * td - s_up_td, s)
        return s

    def accel(self, t: np.ndarray) -> np.ndarray:
        """Along-track acceleration (m/s²), for the pitch attitude of a real multirotor."""
        T = self.ramp_s
        tau = t - self.t0
        _, a_up = self._ramp(np.clip(tau, 0.0, T))
        a = np.where((tau > 0) & (tau < T), a_up, 0.0)
        if self.distance_m is not None:
            t_dec = self.t_stop - T
            td = t - t_dec
            _, a_dn = self._ramp(np.clip(td, 0.0, T))
            a = np.where((td > 0) & (td < T), -a_dn, a)
        return a
