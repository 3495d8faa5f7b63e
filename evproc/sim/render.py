"""Ray-cast renderer of the aisle and balls: log intensity, z-depth and object labels (SPEC §7).

Each pixel's ray `(x, y, 1)` in the optical frame is the undistorted bearing of the (distorted)
pixel centre, computed once per camera (`camera.pixel_rays`), so renders apply the lens distortion
for free. The ray parameter is the optical-frame z, i.e. the depth image value. Intersections are
analytic: the aisle is an axis-aligned box; the boxes on the shelves are found by stepping from
edge to edge of the regular slot grid (at most `MAX_SLOT_STEPS` edges, then the back panel);
balls are ray–sphere intersections.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evproc.sim.camera import pixel_rays
from evproc.sim.scene import TEXEL_M, MipTexture, Scene
from evproc.types import CameraModel

MAX_SLOT_STEPS = 4
LOG_EPS = 1e-3
"""log intensity = ln(LOG_EPS + I), I the linear intensity (~0–1.2)."""

# surface classes
FLOOR, CEILING, BACK, END_WALL, START_WALL, BOX_FRONT, BOX_YSIDE, BOX_ZSIDE, BALL = range(9)


@dataclass
class RenderOutput:
    """One render, flat row-major arrays of H*W: log intensity, z-depth (m), label (0 static, else ball id)."""

    log_intensity: np.ndarray | None
    depth_m: np.ndarray
    label: np.ndarray


def _remap_points(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear samples of `img` at texel coordinates (mx column, my row), wrapping in both axes."""
    import cv2

    n = mx.shape[0]
    cols = 256
    rows = -(-n // cols)
    pad = rows * cols - n
    if pad:
        mx = np.concatenate([mx, np.zeros(pad, np.float32)])
        my = np.concatenate([my, np.zeros(pad, np.float32)])
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1)[:n]


def sample_texture(tex: MipTexture, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Trilinear (mip-mapped) albedo at surface coordinates (m), band-limited to the pixel footprint (m)."""
    lvl = np.log2(np.maximum(footprint_m, TEXEL_M) / TEXEL_M).astype(np.float32)
    np.minimum(lvl, len(tex.levels) - 1, out=lvl)
    out = np.zeros(u_m.shape, np.float32)
    if u_m.size == 0:
        return out
    lo, hi = int(np.floor(lvl.min())), int(np.ceil(lvl.max()))
    h0, w0 = tex.shape
    for level in range(lo, hi + 1):
        w = np.clip(1.0 - np.abs(lvl - level), 0.0, 1.0)
        if not np.any(w):
            continue
        img = tex.levels[level]
        sy, sx = img.shape[0] / h0, img.shape[1] / w0
        mx = np.mod(u_m * np.float32(sx / TEXEL_M), np.float32(img.shape[1])) - np.float32(0.5)
        my = np.mod(v_m * np.float32(sy / TEXEL_M), np.float32(img.shape[0])) - np.float32(0.5)
        out += w * _remap_points(img, mx.astype(np.float32), my.astype(np.float32))
    return out


class Renderer:
    """Renders `scene` through `camera` (distortion applied). Arrays are float32, flat (H*W)."""

    def __init__(self, scene: Scene, camera: CameraModel) -> None:
        self.scene = scene
        self.camera = camera
        rays = pixel_rays(camera)
        self.rays = rays.astype(np.float32)
        h, w = camera.height, camera.width
        grid = rays[:, :2].reshape(h, w, 2)
        gx = np.gradient(grid, axis=1)
        gy = np.gradient(grid, axis=0)
        # pixel footprint on the z = 1 plane (normalised units per pixel)
        self.pixel_size = np.sqrt(np.abs(gx[..., 0] * gy[..., 1] - gx[..., 1] * gy[..., 0])).reshape(-1).astype(np.float32)
        self.ray_norm = np.linalg.norm(rays, axis=1).astype(np.float32)
        self.max_tan = float(np.max(np.linalg.norm(rays[:, :2], axis=1)))
        # coarse grid for motion bounds
        step = max(1, min(h, w) // 30)
        yy, xx = np.mgrid[0:h:step, 0:w:step]
        self.coarse_index = (yy * w + xx).reshape(-1)

    # ---------------------------------------------------------------- geometry
    def _static_hits(self, o: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest static hit: (t, surface class, aux) where aux is the box-slot face sign / side."""
        g = self.scene.geometry
        n = D.shape[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.float32(1.0) / D
        hw = np.float32(g.half_width_m)
        bx = np.where(D[:, 0] > 0, hw, -hw)
        by = np.where(D[:, 1] > 0, np.float32(g.end_y_m), np.float32(g.start_y_m))
        bz = np.where(D[:, 2] > 0, np.float32(g.ceiling_height_m), np.float32(0.0))
        tx = (bx - np.float32(o[0])) * inv[:, 0]
        ty = (by - np.float32(o[1])) * inv[:, 1]
        tz = (bz - np.float32(o[2])) * inv[:, 2]
        for t_axis in (tx, ty, tz):
            t_axis[~np.isfinite(t_axis)] = np.inf
        t = np.minimum(np.minimum(tx, ty), tz)
        cls = np.where(t == tz, np.where(D[:, 2] > 0, CEILING, FLOOR),
                       np.where(t == ty, np.where(D[:, 1] > 0, END_WALL, START_WALL), BACK)).astype(np.int8)
        aux = np.zeros(n, np.int8)

        # shelf slab: rays that cross the box-front plane before leaving the aisle
        xf = np.float32(g.half_width_m - g.shelf_depth_m)
        tf = (np.where(D[:, 0] > 0, xf, -xf) - np.float32(o[0])) * inv[:, 0]
        cand = np.flatnonzero(np.isfinite(tf) & (tf > 0) & (tf < t))
        if cand.size == 0:
            return t, cls, aux
        Dc = D[cand]
        side = (Dc[:, 0] > 0).astype(np.intp)
        t_cur = tf[cand]
        t_lim = t[cand]
        hit_t = np.full(cand.size, np.inf, np.float32)
        hit_cls = np.zeros(cand.size, np.int8)
        hit_aux = np.zeros(cand.size, np.int8)
        active = np.arange(cand.size)
        arrived = np.full(cand.size, BOX_FRONT, np.int8)
        arrived_sign = np.zeros(cand.size, np.int8)
        pitch, gap, bw = np.float32(g.bay_pitch_m), np.float32((g.bay_pitch_m - g.box_width_m) / 2), np.float32(g.box_width_m)
        lp, z0, bh = np.float32(g.level_pitch_m), np.float32(g.first_level_m), np.float32(g.box_height_m)
        present = self.scene.box_present
        n_bays = present.shape[1]
        nudge = np.float32(2e-4)
        for step in range(MAX_SLOT_STEPS + 1):
            if active.size == 0:
                break
            Da = Dc[active]
            tc = t_cur[active]
            tp = tc + nudge
            y = np.float32(o[1]) + tp * Da[:, 1]
            z = np.float32(o[2]) + tp * Da[:, 2]
            bay = np.floor(y / pitch)
            ly = y - bay * pitch
            lev = np.floor((z - z0) / lp)
            lz = z - z0 - lev * lp
            ok_lev = (lev >= 0) & (lev < g.levels)
            inside = ok_lev & (ly >= gap) & (ly <= gap + bw) & (lz <= bh)
            if np.any(inside):
                ib = np.mod(bay[inside].astype(np.int64), n_bays)
                il = lev[inside].astype(np.int64)
                inside[inside] = present[side[active[inside]], ib, il]
            done = active[inside]
            hit_t[done] = tc[inside]
            hit_cls[done] = arrived[done]
            hit_aux[done] = arrived_sign[done]
            keep = ~inside
            if step == MAX_SLOT_STEPS:
                break
            active, Da, y, z, ly, lz, bay, lev = (a[keep] for a in (active, Da, y, z, ly, lz, bay, lev))
            dy, dz = Da[:, 1], Da[:, 2]
            ey = np.where(dy > 0, np.where(ly < gap, gap, np.where(ly < gap + bw, gap + bw, pitch)),
                          np.where(ly > gap + bw, gap + bw, np.where(ly > gap, gap, np.float32(0))))
            ez = np.where(dz > 0, np.where(lz < bh, bh, lp), np.where(lz > bh, bh, np.float32(0)))
            with np.errstate(divide="ignore", invalid="ignore"):
                t_y = (bay * pitch + ey - np.float32(o[1])) / dy
                t_z = (z0 + lev * lp + ez - np.float32(o[2])) / dz
            t_y = np.where(np.isfinite(t_y), t_y, np.inf)
            t_z = np.where(np.isfinite(t_z), t_z, np.inf)
            ynext = t_y <= t_z
            t_next = np.where(ynext, t_y, t_z)
            go = t_next < t_lim[active]
            active, t_next, ynext, dy, dz = active[go], t_next[go], ynext[go], dy[go], dz[go]
            t_cur[active] = t_next
            arrived[active] = np.where(ynext, BOX_YSIDE, BOX_ZSIDE)
            arrived_sign[active] = np.where(ynext, np.sign(dy), np.sign(dz)).astype(np.int8)
        hit = np.isfinite(hit_t)
        sel = cand[hit]
        t[sel] = hit_t[hit]
        cls[sel] = hit_cls[hit]
        aux[sel] = hit_aux[hit]
        return t, cls, aux

    def _ball_hits(self, t_s: float, o: np.ndarray, D: np.ndarray, t: np.ndarray, label: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Overwrite `t`/`label` where a ball is nearer; returns (ball index, pixel indices) per visible ball."""
        out = []
        dd = self.ray_norm**2
        for k, ball in enumerate(self.scene.balls):
            c = ball.position(t_s)
            oc = (o - c).astype(np.float32)
            cc = float(oc @ oc) - ball.radius_m**2
            if cc <= 0:  # camera inside the ball: not rendered
                continue
            b = D @ oc
            disc = b * b - dd * np.float32(cc)
            idx = np.flatnonzero(disc > 0)
            if idx.size == 0:
                continue
            th = (-b[idx] - np.sqrt(disc[idx])) / dd[idx]
            m = (th > 0) & (th < t[idx])
            idx = idx[m]
            t[idx] = th[m]
            label[idx] = ball.id
            out.append((k, idx))
        return out

    # ---------------------------------------------------------------- render
    def render(self, t_s: float, R_world_cam: np.ndarray, p_world_cam: np.ndarray, intensity: bool = True) -> RenderOutput:
        """Render at scene time `t_s` with the camera pose (optical frame → world)."""
        D = self.rays @ R_world_cam.astype(np.float32).T
        o = np.asarray(p_world_cam, dtype=np.float64)
        t, cls, aux = self._static_hits(o, D)
        label = np.zeros(t.shape[0], np.uint16)
        balls = self._ball_hits(t_s, o, D, t, label)
        if not intensity:
            return RenderOutput(None, t, label)
        for _, idx in balls:
            cls[idx] = BALL
        I = self._shade(t_s, o, D, t, cls, aux, balls, label)
        return RenderOutput(np.log(np.float32(LOG_EPS) + I), t, label)

    def _shade(self, t_s: float, o: np.ndarray, D: np.ndarray, t: np.ndarray, cls: np.ndarray, aux: np.ndarray,
               balls: list[tuple[int, np.ndarray]], label: np.ndarray) -> np.ndarray:
        sc = self.scene
        g = sc.geometry
        hw = np.float32(g.half_width_m)
        I = np.zeros(t.shape[0], np.float32)
        order = np.argsort(cls, kind="stable")
        counts = np.bincount(cls, minlength=BALL + 1)
        starts = np.concatenate([[0], np.cumsum(counts)])
        for c in range(BALL):
            idx = order[starts[c]: starts[c + 1]]
            if idx.size == 0:
                continue
            tt = t[idx]
            Dk = D[idx]
            P = np.float32(o) + tt[:, None] * Dk
            base_fp = tt * self.pixel_size[idx] * self.ray_norm[idx]
            x, y, z = P[:, 0], P[:, 1], P[:, 2]
            if c in (FLOOR, CEILING):
                fp = base_fp / np.maximum(np.abs(Dk[:, 2]), 0.02)
                tex = sc.floor if c == FLOOR else sc.ceiling
                alb = sample_texture(tex, y, x + hw, fp)
                shade = (1.0 - 0.35 * (x / hw) ** 2) if c == FLOOR else np.float32(0.6)
            elif c in (END_WALL, START_WALL):
                fp = base_fp / np.maximum(np.abs(Dk[:, 1]), 0.02)
                alb = sample_texture(sc.end_wall if c == END_WALL else sc.start_wall, x + hw, z, fp)
                shade = np.float32(0.8)
            elif c in (BACK, BOX_FRONT):
                fp = base_fp / np.maximum(np.abs(Dk[:, 0]), 0.02)
                right = x > 0
                alb = np.empty(idx.size, np.float32)
                for s, msk in ((0, ~right), (1, right)):
                    tex = (sc.back_panel if c == BACK else sc.box_front)[s]
                    alb[msk] = sample_texture(tex, y[msk], z[msk], fp[msk])
                shade = (0.45 + 0.25 * z / np.float32(g.ceiling_height_m)) if c == BACK else (0.6 + 0.4 * z / np.float32(g.ceiling_height_m))
            elif c == BOX_YSIDE:  # side of a box: its front colour at the edge, darker
                fp = base_fp / np.maximum(np.abs(Dk[:, 1]), 0.02)
                right = x > 0
                yin = y + np.float32(0.02) * aux[idx]
                alb = np.empty(idx.size, np.float32)
                for s, msk in ((0, ~right), (1, right)):
                    alb[msk] = sample_texture(sc.box_front[s], yin[msk], z[msk], fp[msk])
                shade = np.float32(0.45)
            else:  # BOX_ZSIDE: top (ray going down) or bottom of a box
                fp = base_fp / np.maximum(np.abs(Dk[:, 2]), 0.02)
                right = x > 0
                zin = z + np.float32(0.02) * aux[idx]
                alb = np.empty(idx.size, np.float32)
                for s, msk in ((0, ~right), (1, right)):
                    alb[msk] = sample_texture(sc.box_front[s], y[msk], zin[msk], fp[msk])
                shade = np.where(aux[idx] < 0, np.float32(0.85), np.float32(0.3))
            I[idx] = alb * shade * sc.illumination(y, t_s)
        for k, idx in balls:
            I[idx] = self._shade_ball(k, t_s, o, D[idx], t[idx], self.pixel_size[idx] * self.ray_norm[idx])
        return I

    def _shade_ball(self, k: int, t_s: float, o: np.ndarray, D: np.ndarray, t: np.ndarray, ang_px: np.ndarray) -> np.ndarray:
        ball = self.scene.balls[k]
        c = ball.position(t_s)
        n = (np.float32(o - c) + t[:, None] * D) / np.float32(ball.radius_m)
        nb = n @ ball.R_world_ball(t_s).astype(np.float32)  # pattern (ball) frame
        phi = np.arctan2(nb[:, 1], nb[:, 0])
        # sectors and a band; fade the pattern where it would alias (sector width vs pixel footprint)
        fp = t * ang_px
        sector_m = 2 * np.pi * ball.radius_m / (2 * ball.n_sectors)
        fade = np.clip(2.0 - 4.0 * fp / np.float32(sector_m), 0.0, 1.0)
        s = np.tanh(2.5 * np.cos(ball.n_sectors * phi)) * fade
        band = np.exp(-((nb[:, 2] / 0.25) ** 2))
        hi, lo = ball.albedo
        alb = 0.5 * (hi + lo) + 0.5 * (hi - lo) * s
        alb = alb * (1 - 0.6 * band) + 0.6 * band * 0.9
        shade = 0.55 + 0.45 * n[:, 2]
        return (alb * shade * self.scene.illumination(np.array([c[1]]), t_s)[0]).astype(np.float32)

    # ---------------------------------------------------------------- motion bounds
    def max_flow_px_s(self, depth_m: np.ndarray, label: np.ndarray, v_cam: np.ndarray, omega_cam: np.ndarray,
                      t_s: float, R_world_cam: np.ndarray, p_world_cam: np.ndarray, v_world_cam: np.ndarray) -> float:
        """Upper estimate of the fastest image motion (px/s): static scene (motion field on a coarse
        grid of the last depth) and balls (relative speed over distance)."""
        f = max(self.camera.fx, self.camera.fy)
        idx = self.coarse_index
        r = self.rays[idx].astype(np.float64)
        x, y = r[:, 0], r[:, 1]
        Z = np.maximum(depth_m[idx].astype(np.float64), 0.05)
        vx, vy, vz = v_cam
        wx, wy, wz = omega_cam
        u = (-vx + x * vz) / Z + x * y * wx - (1 + x * x) * wy + y * wz
        v = (-vy + y * vz) / Z + (1 + y * y) * wx - x * y * wy - x * wz
        static = float(np.sqrt(np.max(u * u + v * v))) * f * 1.3
        ball_flow = 0.0
        fov = np.arctan(self.max_tan)
        for ball in self.scene.balls:
            c = ball.position(t_s)
            pc = R_world_cam.T @ (c - p_world_cam)
            d = float(np.linalg.norm(pc))
            if d <= ball.radius_m:
                continue
            ang = np.arctan2(np.hypot(pc[0], pc[1]), pc[2]) - np.arcsin(ball.radius_m / d)
            if ang > fov + 0.05:
                continue
            v_rel = np.linalg.norm(ball.velocity(t_s) - v_world_cam)
            rot = np.linalg.norm(omega_cam) * (1 + self.max_tan**2)
            ball_flow = max(ball_flow, f * (1.5 * v_rel / max(d - ball.radius_m, 0.05) + rot))
        return max(static, ball_flow)
