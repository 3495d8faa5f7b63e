"""Speed of detection (image, threshold, segmentation, rectangles) per window.

Target (issue 5): at most 1 ms per 10 ms window at 240×180; the paper reports 0.1 s for
thresholding and segmentation of a 15,000-event batch. Windows are synthetic: a compensated static
background (events on fixed texture pixels, spread over the whole window, with a small residual
jitter) and one moving textured disc, at realistic event counts (2,000–20,000 per window).
The reference is a plain `np.add.at` accumulation of the same events, timed in the same process.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from evproc.bench import BenchRow
from evproc.config import DetectionConfig
from evproc.detection import detect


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

        def run_reference(xi: np.ndarray = xi, yi: np.ndarray = yi) -> None:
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
    return rows
