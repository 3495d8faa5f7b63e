"""Speed of detection (image, threshold, segmentation, rectangles) per window.

Target (issue 5): at most 1 ms per 10 ms window at 240×180; the paper reports 0.1 s for
thresholding and segmentation of a 15,000-event batch. Windows are synthetic: a compensated static
background (events on fixed texture pixels, spread over the whole window, with a small residual
jitter) and one moving textured disc, at realistic event counts (2,000–20,000 per window).
The reference is a plain `np.add.at` accumulation of the same events, timed in the same process.
Times are the best of three runs of `repeats` calls, with the allocator warmed (`_warm_allocator`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from evproc.bench import BenchRow
from evproc.config import DepthCueConfig, DetectionConfig
from evproc.depth_cue import DepthPose, approach_regions
from evproc.detection import components, detect
from evproc.tracking import Perception, Tracker, locate, predict_collision


@dataclass(frozen=True)
class SyntheticWindow:
    """Events of one window (x, y float px, t_ns sorted) with labels (1 = disc, 0 = static)."""

    x: np.ndarray
    y: np.ndarray
    t_ns: np.ndarray
    labels: np.ndarray
    t_start_ns: int
    t_end_ns: int
    width: int
    height: int
    disc_centre_end_px: tuple[float, float]
    disc_radius_px: float


def synthetic_window(
    rng: np.random.Generator,
    *,
    width: int = 240,
    height: int = 180,
    t_start_ns: int = 0,
    dt_ns: int = 10_000_000,
    n_background: int = 8000,
    n_texture_px: int = 4000,
    jitter_px: float = 0.25,
    n_disc: int = 1500,
    disc_radius_px: float = 10.0,
    disc_start_px: tuple[float, float] = (100.0, 90.0),
    disc_end_px: tuple[float, float] = (106.0, 90.0),
) -> SyntheticWindow:
    """One window: static texture events at uniform times with `jitter_px` residual (a
    compensated background, ρ ≈ 0), plus a disc whose centre moves linearly from `disc_start_px`
    to `disc_end_px`; disc events fall uniformly on the disc at its position at their time."""
    tex_x = rng.uniform(0, width - 1, n_texture_px)
    tex_y = rng.uniform(0, height - 1, n_texture_px)
    k = rng.integers(0, n_texture_px, n_background)
    bx = tex_x[k] + rng.normal(0, jitter_px, n_background)
    by = tex_y[k] + rng.normal(0, jitter_px, n_background)
    bt = rng.uniform(0, 1, n_background)
    dt = rng.uniform(0, 1, n_disc)
    r = disc_radius_px * np.sqrt(rng.uniform(0, 1, n_disc))
    phi = rng.uniform(0, 2 * np.pi, n_disc)
    dx = disc_start_px[0] + dt * (disc_end_px[0] - disc_start_px[0]) + r * np.cos(phi)
    dy = disc_start_px[1] + dt * (disc_end_px[1] - disc_start_px[1]) + r * np.sin(phi)
    x = np.concatenate([bx, dx])
    y = np.concatenate([by, dy])
    frac = np.concatenate([bt, dt])
    labels = np.concatenate([np.zeros(n_background, np.uint16), np.ones(n_disc, np.uint16)])
    t_ns = t_start_ns + np.minimum((frac * dt_ns).astype(np.int64), dt_ns - 1)
    order = np.argsort(t_ns, kind="stable")
    return SyntheticWindow(x[order].astype(np.float32), y[order].astype(np.float32), t_ns[order],
                           labels[order], t_start_ns, t_start_ns + dt_ns, width, height,
                           disc_end_px, disc_radius_px)


def sphere_depth_image(
    K: np.ndarray, width: int, height: int, centre_cam_m: np.ndarray, radius_m: float,
    background_m: float = 15.0,
) -> np.ndarray:
    """z-depth image (m, float32) of a sphere (centre in C) before a fronto-parallel wall."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    c = np.asarray(centre_cam_m, dtype=np.float64)
    dd = (d * d).sum(-1)
    dc = d @ c
    disc = dc ** 2 - dd * (c @ c - radius_m ** 2)
    s = (dc - np.sqrt(np.maximum(disc, 0.0))) / dd
    return np.where(disc > 0, s, background_m).astype(np.float32)


def _warm_allocator() -> None:
    """Free one large array, as every window of a pipeline does (event messages, depth
    registration): glibc then serves the detector's 100–350 kB images from the heap instead of
    fresh pages. Cold, the first such images cost up to ~0.5 ms of page faults per window."""
    big = np.ones(1 << 20)
    del big


def _time_per_call(fn, repeats: int) -> float:
    fn()
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeats)
    return best


def run(quick: bool) -> list[BenchRow]:
    """Time `detect` per window at 2,000, 8,000 and 20,000 events (240×180)."""
    cfg = DetectionConfig()
    rng = np.random.default_rng(1)
    _warm_allocator()
    repeats = 20 if quick else 200
    rows = []
    for n_events in (2000, 8000, 20000):
        n_disc = max(200, n_events // 10)
        win = synthetic_window(rng, n_background=n_events - n_disc, n_disc=n_disc)

        def run_detect(win: SyntheticWindow = win) -> None:
            detect(win.x, win.y, win.t_ns, win.t_start_ns, win.t_end_ns, win.width, win.height,
                   1.0, 2.0, cfg)

        xi = np.rint(win.x).astype(np.int64).clip(0, win.width - 1)
        yi = np.rint(win.y).astype(np.int64).clip(0, win.height - 1)

        def run_reference(xi: np.ndarray = xi, yi: np.ndarray = yi, win: SyntheticWindow = win) -> None:
            img = np.zeros((win.height, win.width))
            np.add.at(img, (yi, xi), 1.0)

        t_det = _time_per_call(run_detect, repeats)
        t_ref = _time_per_call(run_reference, repeats)
        rows.append(BenchRow(
            stage="detection", name=f"detect_ms_per_window_{n_events}ev",
            value=t_det * 1e3, unit="ms",
            reference=f"np.add.at event-count image of the same events: {t_ref * 1e3:.3f} ms",
            ratio=t_det / t_ref, target="<= 1 ms per 10 ms window at 240x180",
            paper="0.1 s thresholding and segmentation per 15,000-event batch",
        ))
    rows.extend(_bench_3d(cfg, repeats))
    rows.extend(_bench_depth_cue(repeats))
    return rows


def _bench_depth_cue(repeats: int) -> list[BenchRow]:
    """The depth-motion cue per depth frame (240×180, 1 % noise, 100 ms baseline): a wall seen
    while flying forward at 3 m/s, without and with a ball coming head-on at 10 m/s."""
    K = np.array([[199.37, 0.0, 133.75], [0.0, 199.37, 113.99], [0.0, 0.0, 1.0]])
    ys, xs = np.mgrid[0:180, 0:240].astype(np.float64)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    rays = rays.reshape(-1, 3).astype(np.float32)
    rng = np.random.default_rng(3)
    cfg = DepthCueConfig(enabled=True)

    def frame(t_ns: int, wall_m: float, ball_cam: np.ndarray | None, p_world: np.ndarray) -> DepthPose:
        d = np.full((180, 240), wall_m, np.float32)
        if ball_cam is not None:
            d = np.minimum(d, sphere_depth_image(K, 240, 180, ball_cam, 0.3, background_m=np.inf))
        d *= 1.0 + np.float32(0.01) * rng.standard_normal(d.shape, np.float32)
        return DepthPose(t_ns, d, np.eye(3), p_world)

    out = []
    for name, ball in (("static", False), ("ball", True)):
        cur = frame(100_000_000, 15.0, np.array([0.5, 0.0, 6.4]) if ball else None, np.zeros(3))
        prev = frame(0, 15.3, np.array([0.5, 0.0, 7.7]) if ball else None, np.array([0.0, 0.0, -0.3]))
        found = approach_regions(cur, prev, rays, K, cfg)
        if len(found) != int(ball):  # the benchmark times what the cue is for
            raise RuntimeError(f"depth cue bench: {len(found)} regions on the {name} frame")
        t = _time_per_call(lambda cur=cur, prev=prev: approach_regions(cur, prev, rays, K, cfg), repeats)
        out.append(BenchRow(
            stage="detection", name=f"depth_cue_ms_per_depth_frame_{name}", value=t * 1e3, unit="ms",
            target="opt-in (--depth-cue); 60 depth frames/s, part of evproc detect's budget"))
    return out


def _bench_3d(cfg: DetectionConfig, repeats: int) -> list[BenchRow]:
    """Depth lookup + back-projection per detection, tracker update and collision test."""
    K = np.array([[199.37, 0.0, 133.75], [0.0, 199.37, 113.99], [0.0, 0.0, 1.0]])
    centre = np.array([0.5, -0.2, 6.0])
    depth = sphere_depth_image(K, 240, 180, centre, 0.3)
    u, v = K[0, 0] * centre[0] / centre[2] + K[0, 2], K[1, 1] * centre[1] / centre[2] + K[1, 2]
    ys, xs = np.mgrid[0:180, 0:240]
    r_px = K[0, 0] * 0.3 / centre[2]
    _, dets = components(((xs - u) ** 2 + (ys - v) ** 2 <= r_px ** 2).astype(np.uint8), 1, 1)
    det = dets[0]
    tracker = Tracker(cfg.tracking)
    step = [0]

    def run_track() -> None:
        step[0] += 1
        p = np.array([0.0, 10.0 - 0.1 * step[0], 1.0])
        for tr in tracker.update(step[0] * 10_000_000, [(p, 0.3)]):
            predict_collision(tr.position_m, tr.velocity_m_s, tr.radius_m, np.zeros(3),
                              np.array([0.0, 3.0, 0.0]), cfg.collision)

    t_loc = _time_per_call(lambda: locate(det, depth, K, np.eye(3), np.zeros(3), cfg.depth),
                           repeats)
    t_trk = _time_per_call(run_track, repeats)

    # the whole per-window chain on a ball (r = 0.3 m at 6 m) moving 5 px over the window
    perception = Perception(cfg, K)
    win = synthetic_window(np.random.default_rng(2), n_background=7000, n_disc=1000,
                           disc_radius_px=r_px, disc_start_px=(u - 5.0, v), disc_end_px=(u, v))
    step_w = [0]

    def run_window() -> None:
        step_w[0] += 1
        dt = step_w[0] * 10_000_000
        perception.process(window=step_w[0], x=win.x, y=win.y, t_ns=win.t_ns + dt,
                           t_start_ns=win.t_start_ns + dt, t_end_ns=win.t_end_ns + dt,
                           width=240, height=180, omega_norm_rad_s=0.5, v_norm_m_s=2.0,
                           depth_m=depth, R_world_cam=np.eye(3), p_world_cam=np.zeros(3),
                           p_uav_world_m=np.zeros(3), v_uav_world_m_s=np.array([0.0, 0.0, 3.0]))

    t_win = _time_per_call(run_window, repeats)
    return [
        BenchRow(stage="detection", name="locate_ms_per_detection", value=t_loc * 1e3,
                 unit="ms", target="part of the 10x real-time budget of evproc detect"),
        BenchRow(stage="detection", name="track_and_collision_ms_per_window_1_track",
                 value=t_trk * 1e3, unit="ms",
                 target="part of the 10x real-time budget of evproc detect"),
        BenchRow(stage="detection", name="perception_ms_per_window_8000ev_1_ball",
                 value=t_win * 1e3, unit="ms",
                 target="detect + 3D + tracking + collision; 10x real time leaves 1 ms per 10 ms "
                        "window for the whole of evproc detect"),
    ]
