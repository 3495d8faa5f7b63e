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

MAX_SLOT_STEPS = 3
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


class TextureAtlas:
    """All mip levels of the scene's textures in one image (each level padded by one wrapped texel),
    so that one bilinear `cv2.remap` per mip level samples every pixel of a render."""

    def __init__(self, textures: list[MipTexture]) -> None:
        n_lv = len(textures[0].levels)
        self.n_levels = n_lv
        rows = [t.shape[0] + 2 for t in textures]
        width = max(sum(lv.shape[1] + 2 for lv in t.levels) for t in textures)
        self.image = np.zeros((sum(rows), width), np.float32)
        shape = (len(textures) * n_lv,)
        self.ox, self.oy, self.w, self.h = (np.zeros(shape, np.float32) for _ in range(4))
        y0 = 0
        for i, tex in enumerate(textures):
            x0 = 0
            for lv, img in enumerate(tex.levels):
                h, w = img.shape
                self.image[y0: y0 + h + 2, x0: x0 + w + 2] = np.pad(img, 1, mode="wrap")
                k = i * n_lv + lv
                if (w, h) != (tex.shape[1] >> lv, tex.shape[0] >> lv):
                    raise ValueError("texture sizes must halve exactly at every mip level")
                self.ox[k], self.oy[k], self.w[k], self.h[k] = x0 + 1, y0 + 1, w, h
                x0 += w + 2
            y0 += rows[i]
        self.w0 = self.w[::n_lv].copy()
        self.h0 = self.h[::n_lv].copy()
        self.oy0 = self.oy[::n_lv].copy()

    def sample(self, tex_id: np.ndarray, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear albedo of texture `tex_id` at surface coordinates (m), band-limited to the
        pixel footprint (m) by blending the two mip levels around log2(footprint / texel)."""
        import cv2

        lvl = np.log2(np.maximum(footprint_m, np.float32(TEXEL_M)) * np.float32(1.0 / TEXEL_M))
        np.minimum(lvl, np.float32(self.n_levels - 1), out=lvl)
        l0 = np.floor(lvl)
        frac = lvl - l0
        w0 = self.w0.take(tex_id)
        h0 = self.h0.take(tex_id)
        oy = self.oy0.take(tex_id)
        ut = u_m * np.float32(1.0 / TEXEL_M)
        vt = v_m * np.float32(1.0 / TEXEL_M)
        n = u_m.shape[0]
        cols = 256
        rows = -(-n // cols)
        pad = rows * cols - n
        out = None
        for lv, wgt in ((l0, np.float32(1) - frac), (np.minimum(l0 + 1, np.float32(self.n_levels - 1)), frac)):
            s = np.exp2(-lv)
            w, h = w0 * s, h0 * s
            a, b = ut * s, vt * s
            # level lv of a texture starts at column W0 (2 - 2^(1-lv)) + 2 lv + 1 (levels halve exactly)
            mx = w0 * (np.float32(2) - np.float32(2) * s) + np.float32(2) * lv + np.float32(0.5) + (a - np.floor(a / w) * w)
            my = oy + (b - np.floor(b / h) * h) - np.float32(0.5)
            if pad:
                mx = np.concatenate([mx, np.zeros(pad, np.float32)])
                my = np.concatenate([my, np.zeros(pad, np.float32)])
            val = cv2.remap(self.image, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE).reshape(-1)[:n]
            out = val * wgt if out is None else out + val * wgt
        return out


#                      FLOOR CEIL  BACK  END  START FRONT YSIDE ZSIDE BALL
_TEX_BASE = np.array([0, 1, 2, 6, 7, 4, 4, 4, 0], np.int64)  # texture id in the atlas
_TEX_SIDED = np.array([0, 0, 1, 0, 0, 1, 1, 1, 0], np.int64)  # + 1 on the right (x > 0) shelf
_SHADE_A = np.array([1.0, 0.6, 0.45, 0.8, 0.8, 0.6, 0.45, 0.575, 1.0], np.float32)
_SHADE_AUX = np.array([0, 0, 0, 0, 0, 0, 0, -0.275, 0], np.float32)  # box top (ray down) 0.85, bottom 0.3
_SHADE_Z = np.array([0, 0, 0.25, 0, 0, 0.4, 0, 0, 0], np.float32)  # × z / ceiling height
_SHADE_X2 = np.array([-0.35, 0, 0, 0, 0, 0, 0, 0, 0], np.float32)  # × (x / half width)²


class Renderer:
    """Renders `scene` through `camera` (distortion applied). Arrays are float32, flat (H*W)."""

    def __init__(self, scene: Scene, camera: CameraModel, pixels: np.ndarray | None = None,
                 intensity: bool = True) -> None:
        """`pixels`: flat indices of the pixels to render (default all); `intensity`: False for
        depth and labels only (no textures)."""
        self.scene = scene
        self.camera = camera
        full = pixel_rays(camera)
        self.full_rays = full
        h, w = camera.height, camera.width
        grid = full[:, :2].reshape(h, w, 2)
        gx = np.gradient(grid, axis=1)
        gy = np.gradient(grid, axis=0)
        # pixel footprint on the z = 1 plane (normalised units per pixel)
        pixel_size = np.sqrt(np.abs(gx[..., 0] * gy[..., 1] - gx[..., 1] * gy[..., 0])).reshape(-1)
        rays = full if pixels is None else full[pixels]
        if pixels is not None:
            pixel_size = pixel_size[pixels]
        self.rays = rays.astype(np.float32)
        self.rx = np.ascontiguousarray(self.rays[:, 0])
        self.ry = np.ascontiguousarray(self.rays[:, 1])
        self.ray_norm = np.linalg.norm(rays, axis=1).astype(np.float32)
        self.ray_norm2 = self.ray_norm**2
        self.footprint_factor = (pixel_size * self.ray_norm).astype(np.float32)
        """Pixel footprint (m) perpendicular to the ray per metre of z-depth."""
        self.atlas: TextureAtlas | None = None
        if intensity:
            sc = scene
            self.atlas = TextureAtlas([sc.floor, sc.ceiling, sc.back_panel[0], sc.back_panel[1], sc.box_front[0],
                                       sc.box_front[1], sc.end_wall, sc.start_wall])

    def directions(self, R_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray directions in W as three contiguous float32 arrays (z-depth parametrisation)."""
        R = R_world_cam.astype(np.float32)
        return tuple(self.rx * R[i, 0] + self.ry * R[i, 1] + R[i, 2] for i in range(3))  # type: ignore[return-value]

    # ---------------------------------------------------------------- geometry
    def _static_hits(self, o: np.ndarray, D: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, ...]:
        """Nearest static hit: z-depth `t`, surface class (int8), texture offsets `du`, `dv` (m),
        and the shading sign `aux` (box tops/bottoms)."""
        g = self.scene.geometry
        Dx, Dy, Dz = D
        ox, oy, oz = (np.float32(v) for v in o)
        with np.errstate(divide="ignore", invalid="ignore"):
            ix, iy, iz = np.float32(1) / Dx, np.float32(1) / Dy, np.float32(1) / Dz
            hw = np.float32(g.half_width_m)
            # inside the box, the exit along each axis is the larger of the two plane parameters
            tx = np.maximum((hw - ox) * ix, (-hw - ox) * ix)
            ty = np.maximum((np.float32(g.end_y_m) - oy) * iy, (np.float32(g.start_y_m) - oy) * iy)
            tz = np.maximum((np.float32(g.ceiling_height_m) - oz) * iz, -oz * iz)
            txy = np.minimum(tx, ty)
            t = np.minimum(txy, tz)
            xf = np.float32(g.half_width_m - g.shelf_depth_m)
            tf = np.maximum((xf - ox) * ix, (-xf - ox) * ix)
        is_z = (tz <= txy).view(np.int8)
        is_y = ((ty < tx).view(np.int8) & (1 - is_z)).astype(np.int8)
        # FLOOR 0 / CEILING 1 (z); END 3 / START 4 (y); BACK 2 (x)
        cls = BACK + is_z * ((Dz > 0).view(np.int8) - BACK) + is_y * (1 + (Dy < 0).view(np.int8))
        cls = cls.astype(np.int8)
        n = t.shape[0]
        du = np.zeros(n, np.float32)
        dv = np.zeros(n, np.float32)
        aux = np.zeros(n, np.float32)

        # shelf slab: rays that cross the box-front plane before leaving the aisle
        cand = np.flatnonzero(tf < t)
        if cand.size == 0:
            return t, cls, du, dv, aux
        dy, dz = Dy.take(cand), Dz.take(cand)
        side = (Dx.take(cand) > 0).astype(np.int64)
        t_cur = tf.take(cand)
        t_lim = t.take(cand)
        hit_t = np.full(cand.size, np.inf, np.float32)
        hit_cls = np.zeros(cand.size, np.int8)
        hit_sign = np.zeros(cand.size, np.float32)
        arrived = np.full(cand.size, BOX_FRONT, np.int8)
        arrived_sign = np.zeros(cand.size, np.float32)
        pitch, gap, bw = np.float32(g.bay_pitch_m), np.float32((g.bay_pitch_m - g.box_width_m) / 2), np.float32(g.box_width_m)
        lp, z0, bh = np.float32(g.level_pitch_m), np.float32(g.first_level_m), np.float32(g.box_height_m)
        gbw = gap + bw
        present = self.scene.box_present.reshape(-1)
        n_bays, n_lev = self.scene.box_present.shape[1], self.scene.box_present.shape[2]
        nudge = np.float32(2e-4)
        active = np.arange(cand.size)
        for step in range(MAX_SLOT_STEPS + 1):
            tc = t_cur if step == 0 else t_cur.take(active)
            tp = tc + nudge
            y = oy + tp * dy
            z = oz + tp * dz
            bay = np.floor(y * np.float32(1.0 / pitch))
            ly = y - bay * pitch
            lev = np.floor((z - z0) * np.float32(1.0 / lp))
            lz = z - z0 - lev * lp
            inside = (lev >= 0) & (lev < n_lev) & (ly >= gap) & (ly <= gbw) & (lz <= bh)
            ii = np.flatnonzero(inside)
            if ii.size:
                bi = bay.take(ii).astype(np.int64)
                bi -= (bi // n_bays) * n_bays
                slot = (side.take(active.take(ii)) * n_bays + bi) * n_lev + lev.take(ii).astype(np.int64)
                ii = ii[present.take(slot)]
                inside[:] = False
                inside[ii] = True
                done = active.take(ii)
                hit_t[done] = tc.take(ii)
                hit_cls[done] = arrived.take(done)
                hit_sign[done] = arrived_sign.take(done)
            if step == MAX_SLOT_STEPS:
                break
            kk = np.flatnonzero(~inside)
            active = active.take(kk)
            if active.size == 0:
                break
            ly, lz, bay, lev = ly.take(kk), lz.take(kk), bay.take(kk), lev.take(kk)
            dy, dz = dy.take(kk), dz.take(kk)
            pos_y = dy > 0
            # next slot edge along the ray: forward among (gap, gap+bw, pitch), backward among (0, gap, gap+bw)
            ey = np.where(pos_y, gap + bw * (ly >= gap) + (pitch - gbw) * (ly >= gbw),
                          gap * (ly > gap) + bw * (ly > gbw))
            ez = np.where(dz > 0, bh + (lp - bh) * (lz >= bh), bh * (lz > bh))
            with np.errstate(divide="ignore", invalid="ignore"):
                t_y = (bay * pitch + ey - oy) / dy
                t_z = (z0 + lev * lp + ez - oz) / dz
            t_y[~(t_y > 0)] = np.inf  # NaN/negative (parallel rays) never cross
            t_z[~(t_z > 0)] = np.inf
            ynext = t_y <= t_z
            t_next = np.minimum(t_y, t_z)
            go = np.flatnonzero(t_next < t_lim.take(active))
            active, t_next, ynext = active.take(go), t_next.take(go), ynext.take(go)
            dy, dz = dy.take(go), dz.take(go)
            t_cur[active] = t_next
            arrived[active] = np.where(ynext, BOX_YSIDE, BOX_ZSIDE)
            arrived_sign[active] = np.sign(np.where(ynext, dy, dz))
        hit = np.flatnonzero(np.isfinite(hit_t))
        sel = cand.take(hit)
        t[sel] = hit_t.take(hit)
        c = hit_cls.take(hit)
        cls[sel] = c
        sg = hit_sign.take(hit)
        du[sel] = np.float32(0.02) * sg * (c == BOX_YSIDE)
        dv[sel] = np.float32(0.02) * sg * (c == BOX_ZSIDE)
        aux[sel] = sg * (c == BOX_ZSIDE)
        return t, cls, du, dv, aux

    def _ball_hits(self, t_s: float, o: np.ndarray, D: tuple[np.ndarray, ...], t: np.ndarray,
                   label: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Overwrite `t`/`label` where a ball is nearer; returns (ball index, pixel indices) per visible ball."""
        out = []
        dd = self.ray_norm2
        for k, ball in enumerate(self.scene.balls):
            c = ball.position(t_s)
            oc = (o - c).astype(np.float32)
            cc = float(oc @ oc) - ball.radius_m**2
            if cc <= 0:  # camera inside the ball: not rendered
                continue
            b = D[0] * oc[0] + D[1] * oc[1] + D[2] * oc[2]
            disc = b * b - dd * np.float32(cc)
            idx = np.flatnonzero(disc > 0)
            if idx.size == 0:
                continue
            th = (-b.take(idx) - np.sqrt(disc.take(idx))) / dd.take(idx)
            m = (th > 0) & (th < t.take(idx))
            idx = idx[m]
            t[idx] = th[m]
            label[idx] = ball.id
            out.append((k, idx))
        return out

    # ---------------------------------------------------------------- render
    def render(self, t_s: float, R_world_cam: np.ndarray, p_world_cam: np.ndarray, intensity: bool = True) -> RenderOutput:
        """Render at scene time `t_s` with the camera pose (optical frame → world)."""
        D = self.directions(R_world_cam)
        o = np.asarray(p_world_cam, dtype=np.float64)
        t, cls, du, dv, aux = self._static_hits(o, D)
        label = np.zeros(t.shape[0], np.uint16)
        balls = self._ball_hits(t_s, o, D, t, label)
        if not intensity or self.atlas is None:
            return RenderOutput(None, t, label)
        I = self._shade(t_s, o, D, t, cls, du, dv, aux)
        for k, idx in balls:
            I[idx] = self._shade_ball(k, t_s, o, D, idx, t.take(idx))
        return RenderOutput(np.log(np.float32(LOG_EPS) + I), t, label)

    def _shade(self, t_s: float, o: np.ndarray, D: tuple[np.ndarray, ...], t: np.ndarray, cls: np.ndarray,
               du: np.ndarray, dv: np.ndarray, aux: np.ndarray) -> np.ndarray:
        """Linear intensity = albedo (mip-mapped texture) × shading (per surface) × illumination(y)."""
        g = self.scene.geometry
        hw = np.float32(g.half_width_m)
        Dx, Dy, Dz = D
        x = np.float32(o[0]) + t * Dx
        y = np.float32(o[1]) + t * Dy
        z = np.float32(o[2]) + t * Dz
        c8 = cls.view(np.uint8)
        flat = c8 <= CEILING  # floor, ceiling (u = y, v = x + hw)
        wall = (c8 - np.uint8(END_WALL)) <= 1  # end, start (u = x + hw, v = z)
        zn = flat | (c8 == BOX_ZSIDE)
        yn = wall | (c8 == BOX_YSIDE)
        xh = x + hw
        u = np.where(wall, xh, y) + du
        v = np.where(flat, xh, z) + dv
        dn = np.where(zn, Dz, np.where(yn, Dy, Dx))
        fp = t * self.footprint_factor / np.maximum(np.abs(dn), np.float32(0.02))
        tex_id = _TEX_BASE.take(c8) + _TEX_SIDED.take(c8) * (x > 0)
        alb = self.atlas.sample(tex_id, u, v, fp)
        xr2 = x * x * np.float32(1.0 / (g.half_width_m**2))
        shade = (_SHADE_A.take(c8) + _SHADE_AUX.take(c8) * aux
                 + _SHADE_Z.take(c8) * (z * np.float32(1.0 / g.ceiling_height_m)) + _SHADE_X2.take(c8) * xr2)
        return alb * shade * self.scene.illumination(y, t_s)

    def _shade_ball(self, k: int, t_s: float, o: np.ndarray, D: tuple[np.ndarray, ...], idx: np.ndarray,
                    t: np.ndarray) -> np.ndarray:
        ball = self.scene.balls[k]
        c = ball.position(t_s)
        Dk = np.stack([d.take(idx) for d in D], axis=1)
        n = (np.float32(o - c) + t[:, None] * Dk) / np.float32(ball.radius_m)
        nb = n @ ball.R_world_ball(t_s).astype(np.float32)  # pattern (ball) frame
        phi = np.arctan2(nb[:, 1], nb[:, 0])
        # sectors and a band; fade the pattern where it would alias (sector width vs pixel footprint)
        fp = t * self.footprint_factor.take(idx)
        sector_m = 2 * np.pi * ball.radius_m / (2 * ball.n_sectors)
        fade = np.clip(2.0 - 4.0 * fp / np.float32(sector_m), 0.0, 1.0)
        s = np.tanh(2.5 * np.cos(ball.n_sectors * phi)) * fade
        band = np.exp(-((nb[:, 2] / 0.25) ** 2))
        hi, lo = ball.albedo
        alb = 0.5 * (hi + lo) + 0.5 * (hi - lo) * s
        alb = alb * (1 - 0.6 * band) + 0.6 * band * 0.9
        shade = 0.55 + 0.45 * n[:, 2]
        return (alb * shade * self.scene.illumination(np.array([c[1]]), t_s)[0]).astype(np.float32)



class FlowBound:
    """Estimate of the fastest image motion (px/s) at a camera pose, for the adaptive render rate.

    Static scene: the motion field (Longuet-Higgins & Prazdny) on a coarse pixel grid, with the
    depth of the aisle whose shelves are flattened to their box fronts (never farther than the true
    depth, so the motion is not underestimated), through the lens distortion's Jacobian. Balls: their
    tangential and radial speed relative to the camera over their distance.
    """

    def __init__(self, scene: Scene, camera: CameraModel, grid: int = 30) -> None:
        from evproc.sim.camera import project

        h, w = camera.height, camera.width
        step = max(1, min(h, w) // grid)
        rows = np.unique(np.r_[np.arange(0, h, step), h - 1])
        cols = np.unique(np.r_[np.arange(0, w, step), w - 1])
        index = (rows[:, None] * w + cols[None, :]).ravel()
        self.scene = scene
        full = pixel_rays(camera)
        rays = full[index]
        self.x, self.y = rays[:, 0], rays[:, 1]
        eps = 1e-6
        pts = np.stack([self.x, self.y, np.ones_like(self.x)], axis=1)
        jx = (project(camera, pts + [eps, 0, 0]) - project(camera, pts - [eps, 0, 0])) / (2 * eps)
        jy = (project(camera, pts + [0, eps, 0]) - project(camera, pts - [0, eps, 0])) / (2 * eps)
        self.J = np.stack([jx, jy], axis=2)  # (n, 2 pixel axes, 2 normalised axes)
        self.max_tan = float(np.max(np.linalg.norm(full[:, :2], axis=1)))
        self.max_gain = float(np.max(np.linalg.norm(self.J, ord=2, axis=(1, 2))))

    def _nearest_planes(self, R_world_cam: np.ndarray, p_world_cam: np.ndarray) -> np.ndarray:
        """z-depth (m) to the aisle with the shelves' box fronts as walls (never farther than the truth)."""
        g = self.scene.geometry
        D = np.stack([self.x, self.y, np.ones_like(self.x)], axis=1) @ R_world_cam.T
        o = p_world_cam
        xf = g.half_width_m - g.shelf_depth_m
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.maximum((xf - o[0]) / D[:, 0], (-xf - o[0]) / D[:, 0])
            ty = np.maximum((g.end_y_m - o[1]) / D[:, 1], (g.start_y_m - o[1]) / D[:, 1])
            tz = np.maximum((g.ceiling_height_m - o[2]) / D[:, 2], -o[2] / D[:, 2])
        t = np.minimum(np.minimum(tx, ty), tz)
        return np.where(np.isfinite(t), t, 100.0)

    def max_flow_px_s(self, t_s: float, R_world_cam: np.ndarray, p_world_cam: np.ndarray, v_world_cam: np.ndarray,
                      omega_cam: np.ndarray) -> float:
        """Fastest image motion (px/s); `v_world_cam` in W, `omega_cam` in the optical frame."""
        Z = np.maximum(self._nearest_planes(R_world_cam, p_world_cam), 0.05)
        x, y = self.x, self.y
        vx, vy, vz = R_world_cam.T @ v_world_cam
        wx, wy, wz = omega_cam
        u = (-vx + x * vz) / Z + x * y * wx - (1 + x * x) * wy + y * wz
        v = (-vy + y * vz) / Z + (1 + y * y) * wx - x * y * wy - x * wz
        J = self.J
        pu = J[:, 0, 0] * u + J[:, 0, 1] * v
        pv = J[:, 1, 0] * u + J[:, 1, 1] * v
        static = float(np.sqrt(np.max(pu * pu + pv * pv))) * 1.1
        ball_flow = 0.0
        f = self.max_gain
        fov = np.arctan(self.max_tan)
        w_norm = float(np.linalg.norm(omega_cam))
        for ball in self.scene.balls:
            c = ball.position(t_s)
            pc = R_world_cam.T @ (c - p_world_cam)
            d = float(np.linalg.norm(pc))
            R = ball.radius_m
            if d <= R * 1.01:
                continue
            ang_c = float(np.arctan2(np.hypot(pc[0], pc[1]), pc[2]))
            ang_r = float(np.arcsin(R / d))
            if ang_c - ang_r > fov + 0.05:
                continue
            tan_e = np.tan(min(ang_c + ang_r, fov))
            v_rel = R_world_cam.T @ (ball.velocity(t_s) - v_world_cam)
            los = pc / d
            v_rad = float(abs(v_rel @ los))
            v_tan = float(np.linalg.norm(v_rel - (v_rel @ los) * los))
            ang_speed = v_tan / (d - R) + R * v_rad / (d * d - R * R) + w_norm
            ball_flow = max(ball_flow, 1.2 * f * (1 + tan_e**2) * ang_speed)
        return max(static, ball_flow)
