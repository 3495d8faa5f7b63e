"""The scenarios of `evproc simulate` (SPEC §7): scripted UAV paths (open loop) and balls, seeded.

`ball` follows the paper's 5.2: the UAV flies along the aisle from (0, 0, 1) toward (0, 20, 1) at up
to 3 m/s with at most 2 m/s² (cosine velocity ramps, nose down while accelerating as a multirotor
does), yaw +90° (body x = world +y, the camera looks down the aisle). A ball of seeded radius comes
toward it at 10 m/s on a straight line that misses the camera by the ball's radius plus 0.25–0.5 m,
reaching it at about 60 % of the duration (at most 6 s in); it waits at its launch point until it is
thrown 2 s before that.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evproc.config import SimConfig
from evproc.errors import UsageError
from evproc.sim.camera import EVENT_CAM_T_BASE_M
from evproc.sim.scene import Ball
from evproc.sim.trajectory import SpeedProfile, Trajectory, window_osc

G = 9.81


@dataclass
class ScenarioSetup:
    trajectory: Trajectory
    balls: list[Ball]


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    description: str
    default_duration_s: float
    build: Callable[[int, float, SimConfig], ScenarioSetup]


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, sum(ord(c) * 31**i for i, c in enumerate(name)) % (2**31)])


# ------------------------------------------------------------------ flights
def _aisle_flight(duration_s: float, aggressive: bool) -> Trajectory:
    """(0, 0, 1) → (0, 20, 1), v ≤ 3 m/s, a ≤ 2 m/s², yaw 90°; optionally fast yaw/roll/pitch swings."""
    prof = SpeedProfile.with_accel(0.3, 3.0, 2.0, 20.0)
    T = max(duration_s - 0.6, 0.5)

    def cycles(freq_hz: float) -> float:
        return max(0.5, round(2 * freq_hz * T) / 2)

    def position(t: np.ndarray) -> np.ndarray:
        return np.stack([np.zeros_like(t), prof.distance(t), np.ones_like(t)], axis=1)

    def euler(t: np.ndarray) -> np.ndarray:
        roll = np.zeros_like(t)
        pitch = np.arctan(prof.accel(t) / G)
        yaw = np.full_like(t, np.pi / 2)
        if aggressive:
            yaw = yaw + window_osc(t, 0.3, T, 0.3, cycles(1.6))
            roll = roll + window_osc(t, 0.3, T, 0.25, cycles(2.1))
            pitch = pitch + window_osc(t, 0.3, T, 0.1, cycles(1.3))
        return np.stack([roll, pitch, yaw], axis=1)

    t_cruise = prof.t0 + prof.ramp_s
    t_dec = prof.t_stop - prof.ramp_s
    if aggressive:
        segs = [(0.0, "hover"), (0.3, "aggressive"), (prof.t_stop, "hover_end")]
    else:
        segs = [(0.0, "hover"), (0.3, "accelerate"), (t_cruise, "cruise"), (t_dec, "decelerate"), (prof.t_stop, "hover_end")]
    return Trajectory(position, euler, [s for s in segs if s[0] < duration_s])


def _sequences_flight() -> Trajectory:
    """Six ~2 s segments for the density table: hover yaw, pitch, roll; forward 3 m/s; combined; aggressive."""
    prof = SpeedProfile(6.0, 3.0, 0.5, 2 * 3.0 * 0.5 / 2 + 3.0 * 5.0)  # stops at t = 12 s

    def position(t: np.ndarray) -> np.ndarray:
        x = window_osc(t, 10.0, 2.0, 0.3, 2.0)
        z = 1.2 + window_osc(t, 10.0, 2.0, 0.2, 1.5)
        return np.stack([x, prof.distance(t), z], axis=1)

    def euler(t: np.ndarray) -> np.ndarray:
        yaw = np.pi / 2 + window_osc(t, 0, 2, 0.35, 1.5) + window_osc(t, 8, 2, 0.25, 1.5) + window_osc(t, 10, 2, 0.6, 3)
        pitch = (window_osc(t, 2, 2, 0.25, 1.5) + window_osc(t, 8, 2, 0.12, 1.5) + window_osc(t, 10, 2, 0.3, 2)
                 + np.arctan(prof.accel(t) / G))
        roll = window_osc(t, 4, 2, 0.3, 1.5) + window_osc(t, 8, 2, 0.15, 2) + window_osc(t, 10, 2, 0.5, 2.5)
        return np.stack([roll, pitch, yaw], axis=1)

    segs = [(0.0, "hover_yaw"), (2.0, "hover_pitch"), (4.0, "hover_roll"), (6.0, "forward"), (8.0, "combined"),
            (10.0, "aggressive"), (12.0, "hover_end")]
    return Trajectory(position, euler, segs)


# ------------------------------------------------------------------ balls
def _camera_position(traj: Trajectory, t_s: float) -> np.ndarray:
    p, R = traj.pose(np.array([t_s]))
    return p[0] + R[0] @ np.array(EVENT_CAM_T_BASE_M)


def _balls(traj: Trajectory, duration_s: float, seed: int, name: str, cfg: SimConfig, count: int) -> list[Ball]:
    rng = _rng(seed, name)
    t_meet = float(np.clip(0.6 * duration_s, 1.0, 6.0) + rng.uniform(-0.3, 0.3))
    t_fly = min(2.0, t_meet - 0.3)
    radius = float(rng.uniform(cfg.ball_radius_min_m, cfg.ball_radius_max_m))
    miss = radius + float(rng.uniform(0.25, 0.5))
    ang = float(rng.uniform(-0.6, 0.6)) + (0.0 if rng.random() < 0.5 else np.pi)  # mostly to one side
    offset = np.array([miss * np.cos(ang), 0.0, miss * np.sin(ang)])
    target = _camera_position(traj, t_meet) + offset
    target[2] = max(target[2], radius + 0.1)
    direction = np.array([rng.uniform(-0.04, 0.04), -1.0, rng.uniform(-0.02, 0.02)])
    direction /= np.linalg.norm(direction)
    v = cfg.ball_speed_m_s * direction
    t_launch = t_meet - t_fly
    balls = [Ball(1, radius, target - v * t_fly, v, t_launch, albedo=(0.9, 0.2), n_sectors=3,
                  spin_rad_s=float(rng.uniform(4, 10)), spin_axis=np.array([1.0, 0.0, 0.0]))]
    if count > 1:  # a smaller second ball 2.5–3.5 m behind the first, hidden by it at first
        behind = float(rng.uniform(2.5, 3.5))
        r2 = radius * float(rng.uniform(0.7, 0.9))
        side = np.cross(direction, [0.0, 0.0, 1.0])
        shift = side / np.linalg.norm(side) * float(rng.uniform(0.1, 0.3)) * radius
        balls.append(Ball(2, r2, balls[0].p_launch_m - direction * behind + shift, v, t_launch,
                          albedo=(0.8, 0.3), n_sectors=4, spin_rad_s=float(rng.uniform(4, 10)),
                          spin_axis=np.array([0.0, 0.0, 1.0])))
    return balls


def _build_sequences(seed: int, duration_s: float, cfg: SimConfig) -> ScenarioSetup:
    traj = _sequences_flight()
    traj.segments = [s for s in traj.segments if s[0] < duration_s]
    return ScenarioSetup(traj, [])


def _flight_builder(aggressive: bool, n_balls: int, name: str) -> Callable[[int, float, SimConfig], ScenarioSetup]:
    def build(seed: int, duration_s: float, cfg: SimConfig) -> ScenarioSetup:
        traj = _aisle_flight(duration_s, aggressive)
        balls = _balls(traj, duration_s, seed, name, cfg, n_balls) if n_balls else []
        return ScenarioSetup(traj, balls)

    return build


SCENARIOS: dict[str, ScenarioSpec] = {
    s.name: s
    for s in (
        ScenarioSpec("sequences", "hover yaw, hover pitch, hover roll, forward 3 m/s, combined, aggressive "
                     "(2 s each, no obstacle; for the density table)", 12.0, _build_sequences),
        ScenarioSpec("ball", "paper 5.2: flight (0,0,1) -> (0,20,1) at <= 3 m/s, a ball of seeded size at "
                     "10 m/s toward the UAV", 10.0, _flight_builder(False, 1, "ball")),
        ScenarioSpec("two-balls", "as ball, with a second, smaller ball behind the first (hidden at first)",
                     10.0, _flight_builder(False, 2, "two-balls")),
        ScenarioSpec("static", "the ball flight without any obstacle (false positives)", 10.0,
                     _flight_builder(False, 0, "static")),
        ScenarioSpec("aggressive-ball", "ball plus fast yaw/roll/pitch swings (~3 rad/s) during the flight",
                     10.0, _flight_builder(True, 1, "aggressive-ball")),
    )
}


def get_scenario(name: str) -> ScenarioSpec:
    if name not in SCENARIOS:
        raise UsageError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
    return SCENARIOS[name]

