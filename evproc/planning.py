"""3D APF planner with rotational force, baselines, kinematic UAV and closed-loop scenarios (SPEC §6).

Frames and units: everything in the world frame W (z up), metres, seconds, m/s. Forces are
velocities (m/s): the command is their sum saturated at `v_max`.

Planners (`PLANNERS`):
- `apf-rot` (the paper's): attraction + Khatib repulsion + rotational force around each obstacle;
- `apf`: the same with `k_rot = 0` (classical APF);
- `roll`: attraction only, plus a fixed lateral escape (`roll_side` of the direction to the goal)
  while a collision is predicted (SPEC §5.8) and for `roll_hold_s` after.

An obstacle is a tuple `(id, cx, cy, cz, vx, vy, vz, r)` (`ObstacleTuple`): centre, velocity and
radius. A dynamic one (observed speed ≥ `static_speed_m_s`) enters the forces at its predicted
position at closest approach, `o = c + v_o t*`, `t* = clip(−Δp·Δv/‖Δv‖², 0, T_h)`, `Δp = c − p`,
`Δv = v_o − v_uav`. A box enters as the point of the box nearest the UAV with radius 0.

Rotational force side: `t = normalize(ĝ − (ĝ·n)n)` (toward the goal side). When that is shorter than
`rot_degenerate_sin` on first contact (head-on), the side is taken from the other obstacles'
repulsion projected on the tangent plane, else from the fixed axis `±normalize(n × a)`. The chosen
tangent is remembered per obstacle id while the obstacle stays within `d0`, and kept (re-projected
on the new tangent plane) unless the goal side is clearly opposite (`rot_flip_sin`): no chattering.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from evproc.config import ApfConfig, PlanningConfig
from evproc.errors import UsageError

log = logging.getLogger(__name__)

PLANNERS = ("apf-rot", "apf", "roll")
SCENARIOS = ("head-on", "two-balls", "local-minimum", "corridor", "random")

ObstacleTuple = tuple[int, float, float, float, float, float, float, float]
Vec3 = tuple[float, float, float]

_EPS = 1e-9
_MEM_EPS = 1e-3  # a remembered tangent nearly parallel to n is useless
_TIE_EPS = 1e-3  # m/s: other obstacles' tangential repulsion below this does not pick a side
NUMPY_KERNEL_MIN_OBSTACLES = 512
"""`kernel="auto"` uses the numpy kernel from this many obstacles on (measured: evproc.bench.planning)."""


# --------------------------------------------------------------------------------------------
# Geometry shared by the planner, the replay and the scenarios
# --------------------------------------------------------------------------------------------


def closest_approach(dp: np.ndarray, dv: np.ndarray, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Time of closest approach and miss distance of relative motion `dp + dv·t` (SPEC §5.8).

    `dp`, `dv`: (..., 3) relative position (m) and velocity (m/s), obstacle minus UAV.
    Returns `t* = clip(−(dp·dv)/‖dv‖², 0, horizon_s)` (s; 0 where ‖dv‖ ≈ 0) and `‖dp + dv t*‖` (m).
    """
    dp = np.asarray(dp, dtype=float)
    dv = np.asarray(dv, dtype=float)
    dv2 = np.einsum("...i,...i->...", dv, dv)
    num = -np.einsum("...i,...i->...", dp, dv)
    t = np.where(dv2 > _EPS, num / np.where(dv2 > _EPS, dv2, 1.0), 0.0)
    t = np.clip(t, 0.0, horizon_s)
    miss = np.linalg.norm(dp + dv * t[..., None], axis=-1)
    return t, miss


def box_nearest_point(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Point of the axis-aligned box `[lo, hi]` nearest to `p` (m); `p` itself when inside."""
    return np.minimum(np.maximum(np.asarray(p, dtype=float), lo), hi)


def attraction(p: Sequence[float], goal: Sequence[float], k_att: float, d_att: float) -> np.ndarray:
    """`F_att = k_att (g − p)`, saturated at `k_att·d_att` beyond `d_att` (SPEC §6) (m/s)."""
    e = np.asarray(goal, dtype=float) - np.asarray(p, dtype=float)
    dist = float(np.linalg.norm(e))
    if dist > d_att:
        e = e * (d_att / dist)
    return k_att * e


def repulsion_magnitude(d: np.ndarray, k_rep: float, d0: float, d_min: float) -> np.ndarray:
    """Khatib repulsion `k_rep (1/d − 1/d0)(1/d²)` for `d < d0`, else 0; `d` clipped at `d_min` (m/s)."""
    d = np.asarray(d, dtype=float)
    dc = np.maximum(d, d_min)
    return np.where(d < d0, k_rep * (1.0 / dc - 1.0 / d0) / (dc * dc), 0.0)


def rotational_magnitude(d: np.ndarray, k_rot: float, d0: float, d_min: float) -> np.ndarray:
    """Rotational force magnitude `k_rot (1/d − 1/d0)(1/d)` for `d < d0`, else 0 (m/s)."""
    d = np.asarray(d, dtype=float)
    dc = np.maximum(d, d_min)
    return np.where(d < d0, k_rot * (1.0 / dc - 1.0 / d0) / dc, 0.0)


# --------------------------------------------------------------------------------------------
# Force kernels: plain-float (fast for a few obstacles) and numpy (fast for many); same results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Forces:
    """Forces (m/s) and per-obstacle facts of one evaluation.

    `clearance_m`: min over obstacles of ‖p − c‖ − r − r_uav at the observed centres (inf if none);
    `collision`: a collision is predicted with some obstacle (SPEC §5.8);
    `tangents`: obstacle id → unit tangent used (only obstacles within d0, only with k_rot > 0).
    """

    f_att: Vec3
    f_rep: Vec3
    f_rot: Vec3
    clearance_m: float
    collision: bool
    n_active: int
    tangents: dict[int, Vec3]


def _kernel_params(cfg: ApfConfig) -> tuple:
    ax, ay, az = (float(v) for v in cfg.rot_axis)
    an = math.sqrt(ax * ax + ay * ay + az * az)
    if an < _EPS:
        raise UsageError("planning.apf.rot_axis must not be zero")
    if cfg.rot_side not in ("left", "right"):
        raise UsageError(f"planning.apf.rot_side must be left or right, got {cfg.rot_side!r}")
    if cfg.d0_m <= cfg.d_min_m or cfg.d_min_m <= 0:
        raise UsageError("planning.apf needs 0 < d_min_m < d0_m")
    sign = 1.0 if cfg.rot_side == "left" else -1.0
    return (
        cfg.k_att_1_s, cfg.d_att_m, cfg.k_rep_m4_s, cfg.k_rot_m3_s, cfg.d0_m, cfg.d_min_m, cfg.r_uav_m,
        cfg.horizon_s, cfg.collision_margin_m, cfg.static_speed_m_s ** 2, cfg.rot_degenerate_sin,
        cfg.rot_flip_sin, ax / an, ay / an, az / an, sign,
    )


def forces_py(
    p: Vec3, v_uav: Vec3, goal: Vec3, obstacles: Sequence[ObstacleTuple], memory: dict[int, Vec3],
    params: tuple, k_rot: float | None = None,
) -> Forces:
    """APF forces in plain float math (SPEC §6). `memory`: id → last tangent (read only here).

    `params` from `_kernel_params`; `k_rot` overrides the configured gain (0: classical APF).
    """
    (k_att, d_att, k_rep, k_rot_cfg, d0, d_min, r_uav, horizon, margin, static2, deg_sin, flip_sin,
     axx, axy, axz, side) = params
    if k_rot is None:
        k_rot = k_rot_cfg
    px, py, pz = p
    ux, uy, uz = v_uav
    ex, ey, ez = goal[0] - px, goal[1] - py, goal[2] - pz
    gdist = math.sqrt(ex * ex + ey * ey + ez * ez)
    s_att = k_att * (d_att / gdist if gdist > d_att else 1.0)
    if gdist > _EPS:
        ghx, ghy, ghz = ex / gdist, ey / gdist, ez / gdist
    else:
        ghx = ghy = ghz = 0.0
    inv_d0 = 1.0 / d0
    frx = fry = frz = 0.0
    clearance = math.inf
    collision = False
    active = []
    for oid, cx, cy, cz, vx, vy, vz, r in obstacles:
        if not math.isfinite(cx + cy + cz + vx + vy + vz + r):  # unknown: not an obstacle (as forces_np)
            continue
        dpx, dpy, dpz = cx - px, cy - py, cz - pz
        dvx, dvy, dvz = vx - ux, vy - uy, vz - uz
        dv2 = dvx * dvx + dvy * dvy + dvz * dvz
        ts = 0.0
        if dv2 > _EPS:
            ts = -(dpx * dvx + dpy * dvy + dpz * dvz) / dv2
            ts = 0.0 if ts < 0.0 else (horizon if ts > horizon else ts)
        mx, my, mz = dpx + dvx * ts, dpy + dvy * ts, dpz + dvz * ts
        if mx * mx + my * my + mz * mz < (r + r_uav + margin) ** 2:
            collision = True
        cdist = math.sqrt(dpx * dpx + dpy * dpy + dpz * dpz)
        c_clear = cdist - r - r_uav
        if c_clear < clearance:
            clearance = c_clear
        if vx * vx + vy * vy + vz * vz >= static2:  # predicted position at closest approach
            nx, ny, nz = -dpx - vx * ts, -dpy - vy * ts, -dpz - vz * ts
        else:
            nx, ny, nz = -dpx, -dpy, -dpz
        dist = math.sqrt(nx * nx + ny * ny + nz * nz)
        d = dist - r - r_uav
        if d >= d0:
            continue
        if dist > _EPS:
            nx, ny, nz = nx / dist, ny / dist, nz / dist
        elif cdist > _EPS:  # predicted onto the UAV: push away from the observed centre
            nx, ny, nz = -dpx / cdist, -dpy / cdist, -dpz / cdist
        else:
            nx, ny, nz = 1.0, 0.0, 0.0
        dc = d if d > d_min else d_min
        w = 1.0 / dc - inv_d0
        a = k_rep * w / (dc * dc)
        rx, ry, rz = a * nx, a * ny, a * nz
        frx += rx
        fry += ry
        frz += rz
        active.append((oid, nx, ny, nz, w / dc, rx, ry, rz))
    ftx = fty = ftz = 0.0
    tangents: dict[int, Vec3] = {}
    if k_rot != 0.0:
        for oid, nx, ny, nz, wr, rx, ry, rz in active:
            gd = ghx * nx + ghy * ny + ghz * nz
            tx, ty, tz = ghx - gd * nx, ghy - gd * ny, ghz - gd * nz
            s = math.sqrt(tx * tx + ty * ty + tz * tz)
            m = memory.get(oid)
            sm = 0.0
            if m is not None:
                md = m[0] * nx + m[1] * ny + m[2] * nz
                qx, qy, qz = m[0] - md * nx, m[1] - md * ny, m[2] - md * nz
                sm = math.sqrt(qx * qx + qy * qy + qz * qz)
            if s >= flip_sin:
                tx, ty, tz = tx / s, ty / s, tz / s
            elif sm > _MEM_EPS:
                tx, ty, tz = qx / sm, qy / sm, qz / sm
            elif s >= deg_sin:
                tx, ty, tz = tx / s, ty / s, tz / s
            else:
                # head-on: side from the other obstacles' repulsion, else the fixed axis
                ox, oy, oz = frx - rx, fry - ry, frz - rz
                od = ox * nx + oy * ny + oz * nz
                tx, ty, tz = ox - od * nx, oy - od * ny, oz - od * nz
                s = math.sqrt(tx * tx + ty * ty + tz * tz)
                if s > _TIE_EPS:
                    tx, ty, tz = tx / s, ty / s, tz / s
                else:
                    tx, ty, tz = ny * axz - nz * axy, nz * axx - nx * axz, nx * axy - ny * axx
                    s = math.sqrt(tx * tx + ty * ty + tz * tz)
                    if s < _MEM_EPS:  # n parallel to the axis: n × x̂, or n × ŷ when n is along x
                        tx, ty, tz = (0.0, nz, -ny) if abs(nx) < 0.9 else (-nz, 0.0, nx)
                        s = math.sqrt(tx * tx + ty * ty + tz * tz)
                    tx, ty, tz = side * tx / s, side * ty / s, side * tz / s
            a = k_rot * wr
            ftx += a * tx
            fty += a * ty
            ftz += a * tz
            tangents[oid] = (tx, ty, tz)
    return Forces(
        (s_att * ex, s_att * ey, s_att * ez), (frx, fry, frz), (ftx, fty, ftz), clearance, collision,
        len(active), tangents,
    )


def forces_np(
    p: Vec3, v_uav: Vec3, goal: Vec3, obstacles: Sequence[ObstacleTuple], memory: dict[int, Vec3],
    params: tuple, k_rot: float | None = None,
) -> Forces:
    """The same as `forces_py`, vectorised over obstacles with numpy (for many obstacles)."""
    (k_att, d_att, k_rep, k_rot_cfg, d0, d_min, r_uav, horizon, margin, static2, deg_sin, flip_sin,
     axx, axy, axz, side) = params
    if k_rot is None:
        k_rot = k_rot_cfg
    p_a = np.asarray(p, dtype=float)
    e = np.asarray(goal, dtype=float) - p_a
    gdist = math.sqrt(float(e @ e))
    f_att = e * (k_att * (d_att / gdist if gdist > d_att else 1.0))
    gh = e / gdist if gdist > _EPS else np.zeros(3)
    z = (0.0, 0.0, 0.0)
    if len(obstacles) == 0:
        return Forces(tuple(f_att.tolist()), z, z, math.inf, False, 0, {})
    arr = np.array(obstacles, dtype=float).reshape(-1, 8)
    arr = arr[np.isfinite(arr[:, 1:]).all(axis=1)]  # unknown position, velocity or radius: ignored
    if arr.shape[0] == 0:
        return Forces(tuple(f_att.tolist()), z, z, math.inf, False, 0, {})
    c, vo, r = arr[:, 1:4], arr[:, 4:7], arr[:, 7]
    dp = c - p_a
    ts, miss = closest_approach(dp, vo - np.asarray(v_uav, dtype=float), horizon)
    rs = r + r_uav
    collision = bool(np.any(miss < rs + margin))
    cdist = np.sqrt(_dot(dp, dp))
    clearance = float(np.min(cdist - rs))
    nvec = -dp
    dyn = _dot(vo, vo) >= static2
    nvec[dyn] -= vo[dyn] * ts[dyn, None]
    dist = np.sqrt(_dot(nvec, nvec))
    d = dist - rs
    act = d < d0
    if not act.any():
        return Forces(tuple(f_att.tolist()), z, z, clearance, collision, 0, {})
    ids = arr[act, 0].astype(np.int64).tolist()
    nvec, dist, d, dp, cdist = nvec[act], dist[act], d[act], dp[act], cdist[act]
    n = nvec / np.maximum(dist, _EPS)[:, None]
    bad = dist <= _EPS  # predicted onto the UAV: away from the observed centre, else +x
    if bad.any():
        n[bad] = np.where((cdist[bad] > _EPS)[:, None], -dp[bad] / np.maximum(cdist[bad], _EPS)[:, None],
                          np.array([1.0, 0.0, 0.0]))
    rep = repulsion_magnitude(d, k_rep, d0, d_min)[:, None] * n
    f_rep = rep.sum(axis=0)
    if k_rot == 0.0:
        return Forces(tuple(f_att.tolist()), tuple(f_rep.tolist()), z, clearance, collision, len(ids), {})
    t = gh[None, :] - (n @ gh)[:, None] * n  # goal side
    s = np.sqrt(_dot(t, t))
    use_goal = s >= deg_sin
    t /= np.maximum(s, _EPS)[:, None]
    if memory:
        mem = np.array([memory.get(i, (0.0, 0.0, 0.0)) for i in ids], dtype=float)
        mq = mem - _dot(mem, n)[:, None] * n
        sm = np.sqrt(_dot(mq, mq))
        use_mem = (sm > _MEM_EPS) & (s < flip_sin)
        t[use_mem] = mq[use_mem] / sm[use_mem, None]
        use_goal |= use_mem
    if not use_goal.all():  # head-on: the other obstacles' repulsion, else the fixed axis
        h = ~use_goal
        nh = n[h]
        other = f_rep[None, :] - rep[h]
        oq = other - _dot(other, nh)[:, None] * nh
        so = np.sqrt(_dot(oq, oq))
        fix = np.stack([nh[:, 1] * axz - nh[:, 2] * axy, nh[:, 2] * axx - nh[:, 0] * axz,
                        nh[:, 0] * axy - nh[:, 1] * axx], axis=1)
        sa = np.sqrt(_dot(fix, fix))
        par = sa < _MEM_EPS
        if par.any():  # n parallel to the axis: n × x̂, or n × ŷ when n is along x
            npar = nh[par]
            along_x = (np.abs(npar[:, 0]) >= 0.9)[:, None]
            zero = np.zeros(npar.shape[0])
            fix[par] = np.where(along_x, np.stack([-npar[:, 2], zero, npar[:, 0]], axis=1),
                                np.stack([zero, npar[:, 2], -npar[:, 1]], axis=1))
            sa = np.sqrt(_dot(fix, fix))
        th = side * fix / sa[:, None]
        tie = so > _TIE_EPS
        th[tie] = oq[tie] / so[tie, None]
        t[h] = th
    f_rot = (rotational_magnitude(d, k_rot, d0, d_min)[:, None] * t).sum(axis=0)
    tangents = {i: tuple(v) for i, v in zip(ids, t.tolist())}
    return Forces(
        tuple(f_att.tolist()), tuple(f_rep.tolist()), tuple(f_rot.tolist()), clearance, collision,
        len(ids), tangents,
    )


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (N, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


# --------------------------------------------------------------------------------------------
# Planners
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlanStep:
    """One planner output. `v_cmd` (m/s, W) is the saturated sum of the three forces; `yaw_cmd_rad`
    is the heading of the horizontal command (atan2(vy, vx), W). For `roll`, `f_rep` holds the
    lateral escape and `f_rot` is zero."""

    v_cmd: Vec3
    yaw_cmd_rad: float
    f_att: Vec3
    f_rep: Vec3
    f_rot: Vec3
    clearance_m: float
    collision: bool
    n_active: int


class Planner:
    """A stateful planner (`apf-rot`, `apf` or `roll`): side memory, yaw hold, roll latch.

    `kernel`: `py`, `numpy` or `auto` (numpy from `NUMPY_KERNEL_MIN_OBSTACLES` obstacles on).
    """

    def __init__(self, kind: str, cfg: ApfConfig, kernel: str = "auto") -> None:
        if kind not in PLANNERS:
            raise UsageError(f"unknown planner {kind!r}; choose from {', '.join(PLANNERS)}")
        if kernel not in ("py", "numpy", "auto"):
            raise UsageError(f"unknown kernel {kernel!r}")
        if cfg.roll_side not in ("left", "right"):
            raise UsageError(f"planning.apf.roll_side must be left or right, got {cfg.roll_side!r}")
        self.kind = kind
        self.cfg = cfg
        self.kernel = kernel
        self._params = _kernel_params(cfg)
        self._k_rot = cfg.k_rot_m3_s if kind == "apf-rot" else 0.0
        self._vmax = cfg.v_max_m_s
        self.reset()

    def reset(self) -> None:
        """Forget the side memory, the held yaw and the roll latch."""
        self.memory: dict[int, Vec3] = {}
        self._yaw = math.nan
        self._roll_until = -math.inf
        self._roll_dir: Vec3 = (0.0, 0.0, 0.0)

    def step(
        self, t_s: float, p: Vec3, v_uav: Vec3, goal: Vec3, obstacles: Sequence[ObstacleTuple],
    ) -> PlanStep:
        """The command at time `t_s` (s) from UAV position `p` (m), velocity `v_uav` (m/s), `goal`."""
        use_np = self.kernel == "numpy" or (
            self.kernel == "auto" and len(obstacles) >= NUMPY_KERNEL_MIN_OBSTACLES
        )
        kern = forces_np if use_np else forces_py
        if self.kind == "roll":
            fr = kern(p, v_uav, goal, obstacles, self.memory, self._params, k_rot=0.0)
            fx, fy, fz = fr.f_att
            if fr.collision:
                if t_s > self._roll_until:  # a new escape: fix the side now
                    ex, ey = goal[0] - p[0], goal[1] - p[1]
                    en = math.hypot(ex, ey)
                    ex, ey = (ex / en, ey / en) if en > _EPS else (1.0, 0.0)
                    sgn = 1.0 if self.cfg.roll_side == "left" else -1.0
                    self._roll_dir = (-sgn * ey, sgn * ex, 0.0)  # z × (goal direction) for left
                self._roll_until = t_s + self.cfg.roll_hold_s
            if t_s <= self._roll_until:
                vr = self.cfg.roll_speed_m_s
                esc = (vr * self._roll_dir[0], vr * self._roll_dir[1], vr * self._roll_dir[2])
            else:
                esc = (0.0, 0.0, 0.0)
            f_rep, f_rot = esc, (0.0, 0.0, 0.0)
        else:
            fr = kern(p, v_uav, goal, obstacles, self.memory, self._params, k_rot=self._k_rot)
            self.memory = fr.tangents
            fx, fy, fz = fr.f_att
            f_rep, f_rot = fr.f_rep, fr.f_rot
        vx = fx + f_rep[0] + f_rot[0]
        vy = fy + f_rep[1] + f_rot[1]
        vz = fz + f_rep[2] + f_rot[2]
        sp = math.sqrt(vx * vx + vy * vy + vz * vz)
        if sp > self._vmax:
            k = self._vmax / sp
            vx, vy, vz = vx * k, vy * k, vz * k
        if math.hypot(vx, vy) >= self.cfg.yaw_min_speed_m_s or math.isnan(self._yaw):
            self._yaw = math.atan2(vy, vx) if math.hypot(vx, vy) > _EPS else 0.0
        return PlanStep((vx, vy, vz), self._yaw, fr.f_att, f_rep, f_rot, fr.clearance_m, fr.collision,
                        fr.n_active)


def obstacles_from_arrays(
    ids: np.ndarray, centres_m: np.ndarray, velocities_m_s: np.ndarray | None, radii_m: np.ndarray,
) -> list[ObstacleTuple]:
    """Arrays (N,), (N,3), (N,3) or None (static), (N,) → planner obstacle tuples."""
    ids = np.asarray(ids).reshape(-1)
    c = np.asarray(centres_m, dtype=float).reshape(-1, 3)
    v = np.zeros_like(c) if velocities_m_s is None else np.asarray(velocities_m_s, dtype=float).reshape(-1, 3)
    r = np.asarray(radii_m, dtype=float).reshape(-1)
    return [
        (int(i), *cc, *vv, rr)
        for i, cc, vv, rr in zip(ids.tolist(), c.tolist(), v.tolist(), r.tolist())
    ]


# --------------------------------------------------------------------------------------------
# Open-loop replay
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackTable:
    """Tracks as arrays, one row per track per window (SPEC §8 `tracks.csv`), sorted by `t_ns`.

    `p_world_m`, `v_world_m_s`: (M, 3) in W; `radius_m`: (M,).
    """

    t_ns: np.ndarray
    track_id: np.ndarray
    p_world_m: np.ndarray
    v_world_m_s: np.ndarray
    radius_m: np.ndarray

    @staticmethod
    def empty() -> TrackTable:
        return TrackTable(np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 3)),
                          np.empty(0))


COMMAND_COLUMNS = (
    "t_ns", "x_w_m", "y_w_m", "z_w_m", "yaw_rad", "vx_w_m_s", "vy_w_m_s", "vz_w_m_s",
    "vx_cmd_m_s", "vy_cmd_m_s", "vz_cmd_m_s", "yaw_cmd_rad",
    "f_att_x_m_s", "f_att_y_m_s", "f_att_z_m_s", "f_rep_x_m_s", "f_rep_y_m_s", "f_rep_z_m_s",
    "f_rot_x_m_s", "f_rot_y_m_s", "f_rot_z_m_s", "clearance_m", "n_obstacles", "collision",
)


def replay(
    t_ns: np.ndarray, p_world_m: np.ndarray, v_world_m_s: np.ndarray | None, yaw_rad: np.ndarray | None,
    tracks: TrackTable, goal_m: Sequence[float], planner: str, cfg: PlanningConfig,
) -> dict[str, np.ndarray]:
    """Open-loop replay (SPEC §6): the command the planner would issue along the recorded flight,
    once per window.

    Poses `t_ns` (N,) increasing, `p_world_m` (N,3), velocity (N,3) or None (then finite differences),
    recorded yaw (N,) or None (NaN). Commands are computed every `cfg.replay_dt_s` (the window
    length) from the first pose to the last, whatever the odometry's rate: position and velocity
    interpolated linearly, yaw the latest recorded one. At each time the latest row of each track
    with `t_track ≤ t` and age ≤ `cfg.track_max_age_s` enters.
    Returns the `COMMAND_COLUMNS` as arrays; `clearance_m` is NaN without obstacles.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    p = np.asarray(p_world_m, dtype=float).reshape(-1, 3)
    if p.shape[0] != t_ns.shape[0]:
        raise UsageError("replay: poses and times differ in length")
    if t_ns.shape[0] and np.any(np.diff(t_ns) <= 0):
        raise UsageError("replay: pose times must increase")
    if v_world_m_s is None:
        if t_ns.shape[0] >= 2:
            v = np.gradient(p, t_ns.astype(float) * 1e-9, axis=0)
        else:
            v = np.zeros_like(p)
    else:
        v = np.asarray(v_world_m_s, dtype=float).reshape(-1, 3)
    yaw = np.full(t_ns.shape[0], np.nan) if yaw_rad is None else np.asarray(yaw_rad, dtype=float).reshape(-1)
    step_ns = int(round(cfg.replay_dt_s * 1e9))
    if t_ns.shape[0]:
        grid = int(t_ns[0]) + step_ns * np.arange((int(t_ns[-1]) - int(t_ns[0])) // step_ns + 1, dtype=np.int64)
        rel, rel_grid = (t_ns - t_ns[0]).astype(float), (grid - t_ns[0]).astype(float)
        p = np.stack([np.interp(rel_grid, rel, p[:, k]) for k in range(3)], axis=1)
        v = np.stack([np.interp(rel_grid, rel, v[:, k]) for k in range(3)], axis=1)
        yaw = yaw[np.searchsorted(t_ns, grid, side="right") - 1]
        t_ns = grid
    goal = tuple(float(g) for g in goal_m)
    pl = Planner(planner, cfg.apf)
    max_age_ns = int(round(cfg.track_max_age_s * 1e9))
    tr_t = np.asarray(tracks.t_ns, dtype=np.int64)
    order = np.argsort(tr_t, kind="stable")
    tr_t = tr_t[order].tolist()
    tr_id = np.asarray(tracks.track_id)[order].tolist()
    tr_p = np.asarray(tracks.p_world_m, dtype=float).reshape(-1, 3)[order].tolist()
    tr_v = np.asarray(tracks.v_world_m_s, dtype=float).reshape(-1, 3)[order].tolist()
    tr_r = np.asarray(tracks.radius_m, dtype=float)[order].tolist()
    latest: dict[int, int] = {}
    j = 0
    out = np.zeros((t_ns.shape[0], len(COMMAND_COLUMNS) - 1))
    t0 = int(t_ns[0]) if t_ns.shape[0] else 0
    for i, t in enumerate(t_ns.tolist()):
        while j < len(tr_t) and tr_t[j] <= t:
            latest[int(tr_id[j])] = j
            j += 1
        obs = []
        for tid, k in list(latest.items()):
            if t - tr_t[k] > max_age_ns:
                del latest[tid]
                continue
            obs.append((tid, *tr_p[k], *tr_v[k], tr_r[k]))
        pi = (float(p[i, 0]), float(p[i, 1]), float(p[i, 2]))
        vi = (float(v[i, 0]), float(v[i, 1]), float(v[i, 2]))
        st = pl.step((t - t0) * 1e-9, pi, vi, goal, obs)
        out[i] = (*pi, yaw[i], *vi, *st.v_cmd, st.yaw_cmd_rad, *st.f_att, *st.f_rep, *st.f_rot,
                    st.clearance_m if obs else np.nan, len(obs), st.collision)
    cols: dict[str, np.ndarray] = {"t_ns": t_ns}
    for k, name in enumerate(COMMAND_COLUMNS[1:]):
        cols[name] = out[:, k]
    cols["n_obstacles"] = cols["n_obstacles"].astype(np.int64)
    cols["collision"] = cols["collision"].astype(bool)
    return cols


# --------------------------------------------------------------------------------------------
# Kinematic UAV and closed-loop scenarios
# --------------------------------------------------------------------------------------------


def uav_step(v: np.ndarray, v_cmd: np.ndarray, dt: float, tau: float, a_max: float, v_max: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """First-order velocity tracking: `a = clip_norm((v_cmd − v)/τ, a_max)`, `v' = clip_norm(v + a dt,
    v_max)`. Returns (new velocity m/s, applied acceleration m/s²)."""
    a = (np.asarray(v_cmd, dtype=float) - v) / tau
    an = float(np.linalg.norm(a))
    if an > a_max:
        a = a * (a_max / an)
    v_new = v + a * dt
    vn = float(np.linalg.norm(v_new))
    if vn > v_max:
        v_new = v_new * (v_max / vn)
    return v_new, (v_new - v) / dt


@dataclass(frozen=True)
class Ball:
    """A ball thrown at the UAV at `spawn_s`: it starts `distance_m` ahead along the direction to the
    goal, shifted by `start_offset_m`, and flies at `speed_m_s` toward the UAV's position predicted
    (constant velocity) at impact plus `aim_offset_m`. `behind_m` > 0 puts it that far behind the
    ball `follows` on the same line with the same velocity (occluded at first)."""

    id: int
    spawn_s: float
    distance_m: float
    speed_m_s: float
    radius_m: float
    start_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    aim_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    follows: int | None = None
    behind_m: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A closed-loop scenario: start and goal (m), static spheres `(id, centre, r)`, axis-aligned
    boxes `(id, lo, hi)` and thrown balls."""

    name: str
    seed: int
    start_m: Vec3
    goal_m: Vec3
    spheres: tuple[tuple[int, Vec3, float], ...] = ()
    boxes: tuple[tuple[int, Vec3, Vec3], ...] = ()
    balls: tuple[Ball, ...] = ()


def make_scenario(name: str, seed: int, cfg: PlanningConfig) -> Scenario:
    """Scenario `name` (one of `SCENARIOS`), its geometry varied by `seed` (SPEC §6).

    - head-on: one ball thrown at the UAV along the aisle;
    - two-balls: a second ball `ball_gap_m` behind the first on the same line;
    - local-minimum: a box (a pallet stack, 3 m wide) straight between start and goal — its flat face
      is a stable equilibrium of the classical APF (a single sphere's is a saddle that noise breaks);
    - corridor: a head-on ball with a shelf 0.7–0.9 m to the left (the roll side) and another 3 m to
      the right, along 10–70 % of the way (the goal area stays clear);
    - random: 3–6 static spheres at 4–13 m along the aisle (the goal outside their influence: an APF
      cannot settle on a goal inside an obstacle's field) and one ball from a random direction.
    """
    sc = cfg.scenario
    rng = np.random.default_rng([seed, SCENARIOS.index(name) if name in SCENARIOS else 99, 7])
    start = tuple(float(v) for v in sc.start_m)
    goal = tuple(float(v) for v in sc.goal_m)
    speed = sc.ball_speed_m_s

    def thrown(bid: int, aim_sigma: float = 0.05) -> Ball:
        return Ball(
            id=bid, spawn_s=float(rng.uniform(1.5, 3.0)), distance_m=float(rng.uniform(14.0, 17.0)),
            speed_m_s=speed, radius_m=float(rng.uniform(0.1, 0.2)),
            start_offset_m=(float(rng.normal(0, 0.05)), 0.0, float(rng.normal(0, 0.05))),
            aim_offset_m=(float(rng.normal(0, aim_sigma)), 0.0, float(rng.normal(0, aim_sigma))),
        )

    if name == "head-on":
        return Scenario(name, seed, start, goal, balls=(thrown(1),))
    if name == "two-balls":
        b1 = thrown(1)
        gap = sc.ball_gap_m * float(rng.uniform(0.8, 1.2))
        b2 = Ball(id=2, spawn_s=b1.spawn_s, distance_m=b1.distance_m, speed_m_s=speed,
                  radius_m=float(rng.uniform(0.1, 0.2)), follows=1, behind_m=gap)
        return Scenario(name, seed, start, goal, balls=(b1, b2))
    if name == "local-minimum":
        mid = [(s + g) / 2 for s, g in zip(start, goal)]
        jitter = float(rng.uniform(-0.3, 0.3))
        lo = (mid[0] - 1.5, mid[1] - 0.5 + jitter, 0.0)
        hi = (mid[0] + 1.5, mid[1] + 0.5 + jitter, 2.5)
        return Scenario(name, seed, start, goal, boxes=((101, lo, hi),))
    if name == "corridor":
        gap = float(rng.uniform(0.7, 0.9))
        y0, y1 = start[1] + 0.1 * (goal[1] - start[1]), start[1] + 0.7 * (goal[1] - start[1])
        left = ((101, (start[0] - gap - 1.0, y0, 0.0), (start[0] - gap, y1, 3.0)),)
        right = ((102, (start[0] + 3.0, y0, 0.0), (start[0] + 4.0, y1, 3.0)),)
        return Scenario(name, seed, start, goal, boxes=left + right, balls=(thrown(1),))
    if name == "random":
        spheres = []
        n = int(rng.integers(3, 7))
        k = 0
        while len(spheres) < n and k < 200:
            k += 1
            r = float(rng.uniform(0.2, 0.5))
            c = (float(rng.uniform(-1.5, 1.5)), float(rng.uniform(4.0, 13.0)), float(rng.uniform(0.6, 1.4)))
            if min(math.dist(c, start), math.dist(c, goal)) < r + 1.0:
                continue
            if any(math.dist(c, c2) < r + r2 + 0.8 for _, c2, r2 in spheres):
                continue  # leave passages between them
            spheres.append((10 + len(spheres), c, r))
        ball = thrown(1, aim_sigma=0.3)
        ball = Ball(ball.id, float(rng.uniform(1.0, 4.0)), ball.distance_m, speed, ball.radius_m,
                    start_offset_m=(float(rng.uniform(-4, 4)), 0.0, float(rng.uniform(-0.5, 0.5))),
                    aim_offset_m=ball.aim_offset_m)
        return Scenario(name, seed, start, goal, spheres=tuple(spheres), balls=(ball,))
    raise UsageError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")


@dataclass
class RunResult:
    """One closed-loop run: metrics and the trajectory (for figures).

    `t_s` (K,), `p_m`/`v_m_s`/`a_m_s2`/`v_cmd_m_s` (K,3), `yaw_rad` (K,); `balls`: id → (start (3),
    velocity (3), spawn time s, radius m) as thrown.
    """

    planner: str
    scenario: str
    seed: int
    success: bool
    collision: bool
    min_clearance_m: float
    path_length_m: float
    max_jerk_m_s3: float
    time_to_goal_s: float
    t_s: np.ndarray
    p_m: np.ndarray
    v_m_s: np.ndarray
    a_m_s2: np.ndarray
    v_cmd_m_s: np.ndarray
    yaw_rad: np.ndarray
    balls: dict[int, tuple[np.ndarray, np.ndarray, float, float]] = field(default_factory=dict)

    def metrics(self) -> dict[str, object]:
        """The `metrics.csv` row."""
        return {
            "planner": self.planner, "scenario": self.scenario, "seed": self.seed,
            "success": self.success, "collision": self.collision,
            "min_clearance_m": round(self.min_clearance_m, 4), "path_length_m": round(self.path_length_m, 3),
            "max_jerk": round(self.max_jerk_m_s3, 2),
            "time_to_goal_s": round(self.time_to_goal_s, 3) if math.isfinite(self.time_to_goal_s) else math.nan,
        }


def _segment_min_dist(a: np.ndarray, b: np.ndarray) -> float:
    """Minimum of ‖a + s(b − a)‖ over s ∈ [0, 1]: relative motion linear within a step."""
    d = b - a
    dd = float(d @ d)
    s = 0.0 if dd < _EPS else min(1.0, max(0.0, -float(a @ d) / dd))
    return float(np.linalg.norm(a + s * d))


def _throw(ball: Ball, p: np.ndarray, v: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start position and velocity of a ball thrown at the UAV (at `p`, `v`) now."""
    e = goal - p
    e = e / max(float(np.linalg.norm(e)), _EPS)
    b0 = p + e * ball.distance_m + np.asarray(ball.start_offset_m)
    t_hit = ball.distance_m / (ball.speed_m_s + float(np.linalg.norm(v)))
    for _ in range(6):  # intercept of a constant-velocity UAV
        aim = p + v * t_hit + np.asarray(ball.aim_offset_m)
        t_hit = float(np.linalg.norm(aim - b0)) / ball.speed_m_s
    d = aim - b0
    return b0, d / max(float(np.linalg.norm(d)), _EPS) * ball.speed_m_s


def run_scenario(scenario: Scenario, planner: str, cfg: PlanningConfig, kernel: str = "auto") -> RunResult:
    """Fly `planner` on the kinematic UAV through `scenario` (SPEC §6); deterministic per seed.

    The planner runs every `dt_s` on the true UAV state and on obstacles observed `latency_s` late
    with Gaussian noise (position `pos_noise_m`, velocity `vel_noise_m_s`), within `sense_range_m`,
    spheres hidden behind nearer spheres left out. Boxes enter as their nearest point (noisy offset).
    The run ends at the goal, at the first collision (true clearance < 0 at any instant of a step,
    relative motion linear within a step), or at `time_limit_s`.
    """
    sc, uc = cfg.scenario, cfg.uav
    dt = uc.dt_s
    n_steps = int(math.ceil(sc.time_limit_s / dt))
    noise = np.random.default_rng([scenario.seed, 1234])
    pl = Planner(planner, cfg.apf, kernel=kernel)
    r_uav = cfg.apf.r_uav_m
    goal = np.asarray(scenario.goal_m, dtype=float)
    goal_t = tuple(goal.tolist())
    p = np.asarray(scenario.start_m, dtype=float)
    v = np.zeros(3)
    yaw = math.atan2(goal[1] - p[1], goal[0] - p[0])
    spheres = [(sid, np.asarray(c, dtype=float), float(r)) for sid, c, r in scenario.spheres]
    boxes = [(bid, np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)) for bid, lo, hi in scenario.boxes]
    n_obj = len(spheres) + len(boxes) + len(scenario.balls)
    pos_noise = noise.normal(0.0, sc.pos_noise_m, size=(n_steps, n_obj, 3))
    vel_noise = noise.normal(0.0, sc.vel_noise_m_s, size=(n_steps, n_obj, 3))
    thrown: dict[int, tuple[np.ndarray, np.ndarray, float, float]] = {}
    ts, ps, vs, accs, vcs, yaws = [], [], [], [], [], []
    collision = False
    reached = math.nan
    min_clear = math.inf
    path = 0.0
    for k in range(n_steps):
        t = k * dt
        for b in scenario.balls:  # throw balls whose time has come
            if b.id not in thrown and t >= b.spawn_s:
                if b.follows is not None and b.follows in thrown:
                    b0f, vf, tf, _ = thrown[b.follows]
                    b0 = b0f - vf / np.linalg.norm(vf) * b.behind_m + vf * (t - tf)
                    thrown[b.id] = (b0, vf.copy(), t, b.radius_m)
                elif b.follows is None:
                    b0, vb = _throw(b, p, v, goal)
                    thrown[b.id] = (b0, vb, t, b.radius_m)
        # observation (latency, noise, range, occlusion)
        t_obs = t - sc.latency_s
        seen: list[tuple[int, np.ndarray, np.ndarray, float]] = []
        j = 0
        for sid, c, r in spheres:
            seen.append((sid, c + pos_noise[k, j], vel_noise[k, j], r))
            j += 1
        for b in scenario.balls:
            if b.id in thrown and t_obs >= thrown[b.id][2]:
                b0, vb, tb, rb = thrown[b.id]
                seen.append((b.id, b0 + vb * (t_obs - tb) + pos_noise[k, j], vb + vel_noise[k, j], rb))
            j += 1
        seen = [o for o in seen if np.linalg.norm(o[1] - p) - o[3] <= sc.sense_range_m]
        if sc.occlusion and len(seen) > 1:
            seen = _visible(p, seen)
        obs: list[ObstacleTuple] = [(sid, *c.tolist(), *vo.tolist(), r) for sid, c, vo, r in seen]
        for bi, (bid, lo, hi) in enumerate(boxes):
            off = pos_noise[k, len(spheres) + len(scenario.balls) + bi]
            q = box_nearest_point(p, lo + off, hi + off)
            if np.linalg.norm(q - p) <= sc.sense_range_m:
                obs.append((bid, *q.tolist(), 0.0, 0.0, 0.0, 0.0))
        st = pl.step(t, tuple(p.tolist()), tuple(v.tolist()), goal_t, obs)
        v_cmd = np.asarray(st.v_cmd)
        v_new, a = uav_step(v, v_cmd, dt, uc.tau_s, uc.a_max_m_s2, uc.v_max_m_s)
        p_new = p + v_new * dt
        # true clearance over the step
        step_clear = math.inf
        for _, c, r in spheres:
            step_clear = min(step_clear, _segment_min_dist(c - p, c - p_new) - r - r_uav)
        for b0, vb, tb, rb in thrown.values():
            c0, c1 = b0 + vb * (t - tb), b0 + vb * (t + dt - tb)
            step_clear = min(step_clear, _segment_min_dist(c0 - p, c1 - p_new) - rb - r_uav)
        for _, lo, hi in boxes:
            step_clear = min(step_clear, float(np.linalg.norm(box_nearest_point(p_new, lo, hi) - p_new)) - r_uav)
        min_clear = min(min_clear, step_clear)
        dyaw = (st.yaw_cmd_rad - yaw + math.pi) % (2 * math.pi) - math.pi
        yaw += max(-uc.yaw_rate_max_rad_s * dt, min(uc.yaw_rate_max_rad_s * dt, dyaw))
        path += float(np.linalg.norm(p_new - p))
        p, v = p_new, v_new
        ts.append(t + dt)
        ps.append(p)
        vs.append(v)
        accs.append(a)
        vcs.append(v_cmd)
        yaws.append(yaw)
        if step_clear < 0.0:
            collision = True
            break
        if np.linalg.norm(p - goal) <= sc.goal_tolerance_m:
            reached = t + dt
            break
    acc = np.asarray(accs)
    jerk = np.linalg.norm(np.diff(acc, axis=0), axis=1) / dt if acc.shape[0] > 1 else np.zeros(1)
    success = math.isfinite(reached) and not collision
    log.debug("%s %s seed %d: success=%s collision=%s", planner, scenario.name, scenario.seed, success, collision)
    return RunResult(
        planner, scenario.name, scenario.seed, success, collision, min_clear, path, float(jerk.max()),
        reached, np.asarray(ts), np.asarray(ps), np.asarray(vs), acc, np.asarray(vcs), np.asarray(yaws),
        thrown,
    )


def _visible(p: np.ndarray, seen: list[tuple[int, np.ndarray, np.ndarray, float]]
             ) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
    """Drop spheres whose centre is hidden behind a nearer sphere (line of sight from `p`)."""
    out = []
    for i, (_, ci, _, _) in enumerate(seen):
        di = ci - p
        li = float(np.linalg.norm(di))
        hidden = False
        for j, (_, cj, _, rj) in enumerate(seen):
            if j == i:
                continue
            dj = cj - p
            s = float(dj @ di) / max(li * li, _EPS)
            if 0.0 < s < 1.0 and float(np.linalg.norm(dj)) < li and float(np.linalg.norm(dj - s * di)) < rj:
                hidden = True
                break
        if not hidden:
            out.append(seen[i])
    return out


def benchmark(
    scenarios: Sequence[str], planners: Sequence[str], seeds: int, cfg: PlanningConfig,
    progress: Callable[[float], None] | None = None,
) -> tuple[list[dict[str, object]], dict[str, tuple[Scenario, list[RunResult]]]]:
    """Closed-loop runs of every scenario × seed (0..seeds-1) × planner: the metrics rows, and for
    seed 0 of each scenario the scenario and its results (for the trajectory figures).
    `progress(fraction done)` after each run."""
    total = max(len(scenarios) * seeds * len(planners), 1)
    rows: list[dict[str, object]] = []
    examples: dict[str, tuple[Scenario, list[RunResult]]] = {}
    for scen in scenarios:
        for seed in range(seeds):
            sc = make_scenario(scen, seed, cfg)
            for pl in planners:
                res = run_scenario(sc, pl, cfg)
                rows.append(res.metrics())
                if progress is not None:
                    progress(len(rows) / total)
                if seed == 0:
                    examples.setdefault(scen, (sc, []))[1].append(res)
    return rows, examples


def summarize(rows: Sequence[dict[str, object]]) -> list[dict[str, object]]:
    """Per planner and scenario: runs, success rate, collisions, min and median clearance, median time."""
    groups: dict[tuple[str, str], list[dict[str, object]]] = {}
    for r in rows:
        groups.setdefault((str(r["scenario"]), str(r["planner"])), []).append(r)
    out = []
    for (scen, plan), rs in groups.items():
        clear = np.array([float(r["min_clearance_m"]) for r in rs])
        ttg = np.array([float(r["time_to_goal_s"]) for r in rs], dtype=float)
        ttg = ttg[np.isfinite(ttg)]
        out.append({
            "scenario": scen, "planner": plan, "runs": len(rs),
            "success_rate": sum(bool(r["success"]) for r in rs) / len(rs),
            "collisions": sum(bool(r["collision"]) for r in rs),
            "min_clearance_m": float(clear.min()), "median_clearance_m": float(np.median(clear)),
            "median_time_to_goal_s": float(np.median(ttg)) if ttg.size else math.nan,
        })
    return out


def summary_markdown(summary: Sequence[dict[str, object]]) -> str:
    """The summary as a markdown table."""
    lines = [
        "| scenario | planner | runs | success | collisions | min clearance (m) | median clearance (m) "
        "| median time to goal (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for s in summary:
        ttg = s["median_time_to_goal_s"]
        lines.append(
            f"| {s['scenario']} | {s['planner']} | {s['runs']} | {100 * float(s['success_rate']):.0f} % "
            f"| {s['collisions']} | {float(s['min_clearance_m']):.2f} | {float(s['median_clearance_m']):.2f} "
            f"| {'—' if not math.isfinite(float(ttg)) else f'{float(ttg):.2f}'} |"
        )
    return "\n".join(lines) + "\n"
