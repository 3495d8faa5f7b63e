"""Detection (SPEC §5.1–5.5): mean-timestamp image, thresholds, segmentation, rectangles."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from evproc.bench import BenchRow
from evproc.bench.detection import run as bench_run
from evproc.bench.detection import synthetic_window
from evproc.config import DetectionConfig, ThresholdConfig
from evproc.detection import (
    Detection,
    components,
    compute_threshold,
    detect,
    mean_timestamp_image,
    morphology,
    smooth_rho,
    threshold_adaptive,
    threshold_falanga,
    threshold_fixed,
)
from evproc.errors import UsageError

MS = 1_000_000
# Light smoothing for the synthetic windows below (the tuned defaults smooth more, for real logs)
SYNTH = DetectionConfig(smoothing_sigma_px=1.0, min_area_px=10,
                        threshold=ThresholdConfig(k_sigma=1.0))


def test_mean_timestamp_image_by_hand():
    # pixel (1, 1): events at 2 and 4 ms -> T = 3 ms; pixel (3, 2): 9 ms; mean of active = 6 ms.
    # 1.4 and 0.6 round to 1; (7, 0) and (-1, 0) are outside
    x = np.array([1.4, 0.6, 3.0, 7.0, -1.0])
    y = np.array([1.0, 1.2, 2.0, 0.0, 0.0])
    t = np.array([12, 14, 19, 15, 15]) * MS
    rho, counts = mean_timestamp_image(x, y, t, 10 * MS, 20 * MS, width=5, height=4)
    assert rho.shape == (4, 5) and rho.dtype == np.float32
    assert counts[1, 1] == 2 and counts[2, 3] == 1 and counts.sum() == 3
    assert rho[1, 1] == pytest.approx(-0.3, abs=1e-6)
    assert rho[2, 3] == pytest.approx(0.3, abs=1e-6)
    rho[1, 1] = rho[2, 3] = 0
    assert not rho.any()


def test_mean_timestamp_image_ignores_outside_and_nan_events_exactly():
    # the events outside the image (or NaN after a warp) must not change a single bit of the rest
    rng = np.random.default_rng(4)
    n = 5000
    x = rng.uniform(-20, 260, n)
    y = rng.uniform(-20, 200, n).astype(np.float32)
    x[::97] = np.nan
    t = np.sort(rng.integers(0, 10 * MS, n))
    inside = np.flatnonzero((np.rint(x) >= 0) & (np.rint(x) < 240) & (np.rint(y) >= 0) & (np.rint(y) < 180))
    assert 0 < inside.size < n
    rho, counts = mean_timestamp_image(x, y, t, 0, 10 * MS, 240, 180)
    rho_in, counts_in = mean_timestamp_image(x[inside], y[inside], t[inside], 0, 10 * MS, 240, 180)
    np.testing.assert_array_equal(counts, counts_in)
    np.testing.assert_array_equal(rho, rho_in)
    xi, yi = np.rint(x[inside]).astype(int), np.rint(y[inside]).astype(int)
    assert counts.sum() == inside.size and counts[yi[0], xi[0]] >= 1


def test_mean_timestamp_image_integer_coordinates_and_empty():
    x = np.array([2, 2], dtype=np.uint16)
    y = np.array([0, 0], dtype=np.uint16)
    rho, counts = mean_timestamp_image(x, y, np.array([0, 10]), 0, 10, 3, 2)
    assert counts[0, 2] == 2 and rho[0, 2] == 0.0
    rho, counts = mean_timestamp_image(np.empty(0), np.empty(0), np.empty(0, np.int64), 0, 10, 3, 2)
    assert not rho.any() and not counts.any()
    with pytest.raises(UsageError):
        mean_timestamp_image(x, y, np.array([0, 10]), 10, 9, 3, 2)
    rho, counts = mean_timestamp_image(x, y, np.array([10, 10]), 10, 10, 3, 2)  # no duration: ρ = 0
    assert counts[0, 2] == 2 and not rho.any()


def test_smoothing_keeps_mass_and_spreads():
    rho = np.zeros((21, 21), np.float32)
    rho[10, 10] = 1.0
    s = smooth_rho(rho, 1.0)
    assert s.sum() == pytest.approx(1.0, rel=1e-3)
    assert s[10, 10] == pytest.approx(1 / (2 * np.pi), rel=0.05)  # peak of a unit 2D Gaussian
    assert smooth_rho(rho, 0.0) is rho


def test_threshold_formulas():
    assert threshold_fixed(0.2) == 0.2
    assert threshold_falanga(2.0, a=0.5, b=0.2) == pytest.approx(1.2)
    cfg = ThresholdConfig(k_sigma=1.0, k_omega_s_rad=0.05, k_v_s_m=0.01, bias=0.05,
                          tau_min=0.0, tau_max=10.0)
    vals = np.array([0.1, -0.1, 0.3, -0.3, 0.5])
    mu, sigma = vals.mean(), vals.std()
    expect = mu + sigma + 0.05 * 2.0 + 0.01 * 3.0 + 0.05
    assert threshold_adaptive(vals, 2.0, 3.0, cfg) == pytest.approx(expect)
    # Higher at speed, clipped to [tau_min, tau_max].
    assert threshold_adaptive(vals, 4.0, 3.0, cfg) > threshold_adaptive(vals, 2.0, 3.0, cfg)
    clipped = dataclasses.replace(cfg, tau_max=0.3)
    assert threshold_adaptive(vals, 2.0, 3.0, clipped) == 0.3
    floor = dataclasses.replace(cfg, tau_min=0.9)
    assert threshold_adaptive(vals, 2.0, 3.0, floor) == 0.9
    assert threshold_adaptive(np.empty(0), 0.0, 0.0, floor) == 0.9


def test_compute_threshold_dispatch():
    vals = np.array([0.0, 0.2])
    cfg = ThresholdConfig(method="falanga", falanga_a=0.5, falanga_b=0.2)
    assert compute_threshold(vals, 1.0, 5.0, cfg) == pytest.approx(0.7)
    cfg = ThresholdConfig(method="fixed", fixed_b=0.33)
    assert compute_threshold(vals, 1.0, 5.0, cfg) == pytest.approx(0.33)
    with pytest.raises(UsageError):
        compute_threshold(vals, 1.0, 5.0, ThresholdConfig(method="otsu"))


def _rect_mask(shape, centre, size, angle_deg):
    m = np.zeros(shape, np.uint8)
    box = cv2.boxPoints((centre, size, angle_deg))
    cv2.fillPoly(m, [np.round(box).astype(np.int32)], 1)
    return m


@pytest.mark.parametrize("angle", [0.0, 30.0, -60.0, 90.0])
def test_oriented_rectangle_of_a_drawn_rectangle(angle):
    m = _rect_mask((120, 160), (80.0, 60.0), (40.0, 10.0), angle)
    labels, dets = components(m, min_area_px=10, max_components=5)
    assert len(dets) == 1
    d = dets[0]
    assert (d.cx_px, d.cy_px) == pytest.approx((80.0, 60.0), abs=0.6)
    # pixel extent of the filled polygon: 40 + 1 px, exactly when axis-aligned (up to about one
    # more when rasterised rotated)
    assert 41.0 <= d.width_px <= 42.2 and 11.0 <= d.height_px <= 12.2
    if angle in (0.0, 90.0):
        assert (d.width_px, d.height_px) == (41.0, 11.0)
    assert d.width_px >= d.height_px and -90.0 < d.angle_deg <= 90.0
    # long side's direction agrees with the drawn one, modulo 180°
    diff = (d.angle_deg - angle + 90.0) % 180.0 - 90.0
    assert abs(diff) < 2.0
    assert d.area_px == int(m.sum()) == int((labels == d.label).sum())


def test_contains_follows_the_rectangle():
    d = Detection(10.0, 20.0, 8.0, 2.0, 90.0, 16, 1, (9, 16, 2, 8))  # long side along +y
    assert d.contains(np.array([10.0, 10.0, 13.0]), np.array([23.9, 16.1, 20.0])).tolist() == [
        True, True, False]
    assert not d.contains(np.array([12.0]), np.array([20.0]))[0]
    assert d.contains(np.array([12.0]), np.array([20.0]), scale=1.0, pad_px=2.0)[0]
    assert d.contains(np.array([10.0]), np.array([27.0]), scale=2.0)[0]


def test_morphology_opening_removes_specks_and_closing_fills_holes():
    m = np.zeros((40, 40), np.uint8)
    m[5, 5] = 1  # speck
    m[10:30, 10:30] = 1
    m[20, 20] = 0  # hole
    out = morphology(m, open_px=3, close_px=5)
    assert out[5, 5] == 0 and out[20, 20] == 1 and out[15, 15] == 1
    assert morphology(m, 0, 0) is m


@pytest.mark.parametrize("side", [2, 3, 4, 5, 6])
def test_opening_and_closing_move_no_shape_whatever_the_side(side):
    """With an even side OpenCV's opening and closing moved the mask one pixel down and right (the
    same anchor for both steps, the element not mirrored): a 2×2 opening of a 2×2 block gave rows
    and columns 5–6 for 4–5, and a 9×9 block's rectangle centre moved from 24 to 25 (review).
    Now a block the element fits in stays where it is, and a speck smaller than it goes."""
    m = np.zeros((50, 50), np.uint8)
    m[20:29, 20:29] = 1  # 9×9, centre (24, 24)
    m[5:5 + side - 1, 5:5 + side - 1] = 1  # a speck one pixel smaller than the element
    opened = morphology(m, open_px=side, close_px=0)
    assert opened[5:5 + side, 5:5 + side].sum() == 0
    np.testing.assert_array_equal(opened[10:], m[10:])
    closed = morphology(m, open_px=0, close_px=side)
    np.testing.assert_array_equal(closed, m)
    # a gap narrower than the element is closed symmetrically: the shape stays in place
    g = np.zeros((50, 50), np.uint8)
    g[20:29, 20:24] = g[20:29, 24 + side - 1:28 + side] = 1
    closed = morphology(g, open_px=0, close_px=side)
    assert closed[20:29, 20:28 + side].all() and not closed[:20].any() and not closed[29:].any()
    assert not closed[:, :20].any() and not closed[:, 28 + side:].any()


def test_components_min_area_and_max_count():
    m = np.zeros((60, 60), np.uint8)
    m[2:4, 2:4] = 1  # 4 px
    m[10:15, 10:15] = 1  # 25 px
    m[30:40, 30:40] = 1  # 100 px
    m[50:53, 50:57] = 1  # 21 px
    labels, dets = components(m, min_area_px=10, max_components=2)
    assert sorted(d.area_px for d in dets) == [25, 100]
    assert set(np.unique(labels)) == {0} | {d.label for d in dets}
    labels, dets = components(np.zeros((5, 5), np.uint8), 1, 5)
    assert dets == [] and not labels.any()
    # 8-connectivity: two diagonal pixels are one component
    m = np.zeros((5, 5), np.uint8)
    m[1, 1] = m[2, 2] = 1
    assert len(components(m, 1, 5)[1]) == 1


def test_moving_disc_on_compensated_background_is_found():
    """A disc (R = 8 px) moving 8 px to +x over the window on a compensated, dense background.

    A pixel at x (disc centre ends at 120) is covered from t_in = (x − 120)/8 to the end, so
    ρ ≈ t_in/2 > 0 only in the leading part x ∈ (120, 128]: the region is a crescent about
    2R = 16 px long, across the motion (angle ±90°), centred near x ≈ 124.
    """
    cfg = SYNTH
    for seed in range(3):
        rng = np.random.default_rng(seed)
        w = synthetic_window(rng, n_background=15000, n_texture_px=1500, jitter_px=0.2,
                             n_disc=1500, disc_radius_px=8.0, disc_start_px=(112.0, 90.0),
                             disc_end_px=(120.0, 90.0))
        r = detect(w.x, w.y, w.t_ns, w.t_start_ns, w.t_end_ns, w.width, w.height, 0.5, 1.0, cfg)
        assert len(r.detections) == 1, r.detections
        d = r.detections[0]
        assert 121.0 <= d.cx_px <= 127.0
        assert d.cy_px == pytest.approx(90.0, abs=2.5)
        assert d.width_px == pytest.approx(16.0, abs=3.0)
        assert abs(abs(d.angle_deg) - 90.0) <= 12.0
        assert r.rho[90, 126] > 0.15 > r.rho[90, 108] + 0.3  # leading edge late, trailing early
        assert r.dynamic[90, 125] and not r.dynamic[90, 112]
        # every dynamic pixel lies on the disc's final footprint (+2 px of smoothing/closing)
        yy, xx = np.nonzero(r.dynamic)
        assert np.hypot(xx - 120.0, yy - 90.0).max() <= 8.0 + 2.0


@pytest.mark.parametrize("method", ["adaptive", "fixed", "falanga"])
@pytest.mark.parametrize("cfg", [SYNTH, DetectionConfig()], ids=["synth", "default"])
def test_static_compensated_scene_gives_no_detection(method, cfg):
    c = dataclasses.replace(cfg, threshold=dataclasses.replace(cfg.threshold, method=method))
    for seed in range(3):
        w = synthetic_window(np.random.default_rng(10 + seed), n_background=15000,
                             n_texture_px=1500, jitter_px=0.2, n_disc=0)
        r = detect(w.x, w.y, w.t_ns, w.t_start_ns, w.t_end_ns, w.width, w.height, 0.2, 1.0, c)
        assert r.detections == []


def test_detect_on_no_events():
    r = detect(np.empty(0), np.empty(0), np.empty(0, np.int64), 0, 10 * MS, 24, 18, 0.0, 0.0,
               DetectionConfig())
    assert r.detections == [] and r.labels.shape == (18, 24) and not r.dynamic.any()


def test_windows_without_components_share_read_only_zeros():
    """A window with nothing above τ gets the shared zero mask and labels (read-only: a consumer
    that writes into them fails instead of changing the next window's); `dynamic` is all False,
    also with detections added to the result afterwards (the depth cue)."""
    a = detect(np.empty(0), np.empty(0), np.empty(0, np.int64), 0, 10 * MS, 24, 18, 0.0, 0.0, DetectionConfig())
    b = detect(np.array([3.0]), np.array([4.0]), np.array([MS]), 0, 10 * MS, 24, 18, 0.0, 0.0, DetectionConfig())
    assert a.labels is b.labels and a.mask is b.mask and a.dynamic is b.dynamic
    for img in (a.labels, a.mask, a.dynamic):
        assert not img.any() and img.shape == (18, 24)
        with pytest.raises(ValueError, match="read-only"):
            img[0, 0] = 1
    extra = dataclasses.replace(a, detections=[Detection(3.0, 4.0, 2.0, 2.0, 0.0, 4, 0, (2, 3, 2, 2))])
    assert extra.dynamic is not a.dynamic and not extra.dynamic.any() and extra.dynamic.flags.writeable


def test_bench_rows():
    rows = bench_run(quick=True)
    assert len(rows) == 8 and all(isinstance(r, BenchRow) and r.value > 0 for r in rows)
    assert {r.name for r in rows} >= {"depth_cue_ms_per_depth_frame_static", "depth_cue_ms_per_depth_frame_ball"}
    assert all(r.unit == "ms" and r.stage == "detection" for r in rows)
    assert all(r.ratio is not None for r in rows if r.name.startswith("detect_"))


def test_mean_timestamp_counts_stay_exact_at_the_window_bounds():
    # events exactly at t_end, and one before t_start (clipped to it): counts must not drift
    x = np.zeros(7)
    y = np.zeros(7)
    t = np.array([10, 10, 10, 10, 10, 10, -5]) * MS
    rho, counts = mean_timestamp_image(x, y, t, 0, 10 * MS, 2, 1)
    assert counts[0, 0] == 7 and rho[0, 0] == 0.0  # the only active pixel is the mean
    x = np.array([0.0, 1.0])
    rho, counts = mean_timestamp_image(x, np.zeros(2), np.array([-5, 10]) * MS, 0, 10 * MS, 2, 1)
    assert counts.tolist() == [[1, 1]] and rho[0, 1] - rho[0, 0] == pytest.approx(1.0)


def test_a_window_of_no_duration_detects_nothing_and_does_not_fail():
    """A batch of events at one time (`batch_events`: t_start = t_end) has no temporal
    information: ρ = 0, nothing is detected; a window ending before it starts is refused."""
    from evproc.config import DetectionConfig
    from evproc.detection import detect

    x = np.array([10.0, 11.0, 50.0])
    y = np.array([10.0, 10.0, 60.0])
    t = np.full(3, 7_000, np.int64)
    res = detect(x, y, t, 7_000, 7_000, 240, 180, 0.5, 1.0, DetectionConfig())
    assert res.detections == [] and not np.any(res.rho)
    assert res.counts.sum() == 3
    with pytest.raises(UsageError, match="must not end before it starts"):
        detect(x, y, t, 7_000, 6_999, 240, 180, 0.5, 1.0, DetectionConfig())


@pytest.mark.parametrize("above", [True, False])
def test_a_window_with_nothing_above_the_threshold_ends_early_with_the_same_result(above):
    """`detect` stops after τ when no pixel with events exceeds it (most windows of a flight):
    its mask, labels and detections are then those the full path gives to an empty mask."""
    w = synthetic_window(np.random.default_rng(11))
    probe = detect(w.x, w.y, w.t_ns, w.t_start_ns, w.t_end_ns, 240, 180, 0.0, 0.0, DetectionConfig())
    top = float(probe.rho[probe.counts > 0].max())
    cfg = DetectionConfig(threshold=ThresholdConfig(method="fixed", fixed_b=top + 1e-3 if above else top - 0.05))
    got = detect(w.x, w.y, w.t_ns, w.t_start_ns, w.t_end_ns, 240, 180, 0.0, 0.0, cfg)
    full_mask = morphology(((got.rho > got.threshold) & (got.counts > 0)).view(np.uint8), cfg.open_px, cfg.close_px)
    labels, detections = components(full_mask, cfg.min_area_px, cfg.max_detections)
    np.testing.assert_array_equal(got.rho, probe.rho)
    assert got.mask.dtype == bool and got.labels.dtype == labels.dtype
    np.testing.assert_array_equal(got.mask, full_mask.astype(bool))
    np.testing.assert_array_equal(got.labels, labels)
    assert got.detections == detections and (not got.mask.any()) == above


def test_threshold_statistics_equal_numpys_to_the_bit():
    from evproc.detection import _mean_std

    rng = np.random.default_rng(12)
    for n in [1, 2, 7, 8, 9, 127, 128, 129, 3000, 5001]:
        a = (rng.normal(size=n) * 0.3 + 0.1).astype(np.float32)
        assert _mean_std(a) == (float(a.mean(dtype=np.float64)), float(a.std(dtype=np.float64)))


@pytest.mark.parametrize("method", ["adaptive", "fixed", "falanga"])
def test_threshold_from_the_events_equals_the_per_pixel_one(method):
    """`detect` takes τ's statistics over the events, each weighted by 1 / (events at its pixel):
    they must equal the per-pixel ones of SPEC §5 (ρ at the pixels with events), with events
    outside the image, NaN ones, and many events on one pixel."""
    rng = np.random.default_rng(21)
    n = 6000
    x = rng.uniform(-15, 255, n)
    y = rng.uniform(-15, 195, n)
    x[:1500] = rng.normal(120, 3, 1500)  # a dense blob: pixels with up to dozens of events
    y[:1500] = rng.normal(90, 3, 1500)
    x[::101] = np.nan
    t = np.sort(rng.integers(0, 10 * MS, n))
    cfg = DetectionConfig(threshold=ThresholdConfig(method=method, k_sigma=1.5, tau_min=0.0, tau_max=10.0))
    got = detect(x, y, t, 0, 10 * MS, 240, 180, 1.3, 2.1, cfg)
    rho_active = got.rho[got.counts > 0]
    assert got.counts.max() >= 10 and rho_active.size < n
    expect = compute_threshold(rho_active, 1.3, 2.1, cfg.threshold)
    assert got.threshold == pytest.approx(expect, rel=1e-12, abs=1e-12)
    if method == "adaptive":  # the statistics matter: τ is neither clipped nor the motion terms
        assert got.threshold > float(rho_active.mean()) + 0.5 * float(rho_active.std())


def test_highest_rho_is_over_the_pixels_with_events_only():
    """The events outside the image read ρ at a clipped index: neither τ nor the highest ρ that
    decides the early exit may see that value."""
    from evproc.detection import _mean_timestamp, _threshold_at_events

    x = np.array([1.0, 1.0, 2.0, -4.0, np.nan])
    y = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
    t = np.array([0, 4, 10, 10, 10]) * MS
    _, counts, ev = _mean_timestamp(x, y, t, 0, 10 * MS, 3, 2)
    assert ev.n_active == 2 and counts.sum() == 3 and list(ev.weight) == [0.5, 0.5, 1.0, 0.0, 0.0]
    rho_ev = np.array([-0.4, -0.4, 0.4, 9.0, 9.0], dtype=np.float32)  # 9: not a pixel with events
    cfg = ThresholdConfig(method="adaptive", k_sigma=1.0, k_omega_s_rad=0.0, k_v_s_m=0.0, bias=0.0,
                          tau_min=-1.0, tau_max=1.0)
    tau, above = _threshold_at_events(rho_ev, ev, 0.0, 0.0, cfg)
    assert tau == pytest.approx(0.4) and not above  # μ 0, σ 0.4 over two pixels; the highest is τ itself
    tau, above = _threshold_at_events(rho_ev, ev, 0.0, 0.0, dataclasses.replace(cfg, k_sigma=0.5))
    assert tau == pytest.approx(0.2) and above
    rho_ev[2] = np.float32(-0.4)  # every pixel with events at -0.4 = τ: only the outside 9s are above it
    tau, above = _threshold_at_events(rho_ev, ev, 0.0, 0.0, cfg)
    assert tau == pytest.approx(-0.4) and not above


def test_integer_x_with_float_y_rounds_y_too():
    """Only x's type chose the integer path, which truncated a float y (1.7 went to row 1: review);
    both must be integers for it, else both are rounded to the nearest pixel (SPEC §4)."""
    from evproc.detection import pixel_index

    x = np.array([3, 4], dtype=np.uint16)
    y = np.array([1.7, 2.2])
    idx, inside = pixel_index(x, y, 10, 10)
    assert idx.tolist() == [2 * 10 + 3, 2 * 10 + 4] and inside.all()
    rho, counts = mean_timestamp_image(x, y, np.array([0, 5]), 0, 10, 10, 10)
    assert counts[2, 3] == 1 and counts[2, 4] == 1 and counts.sum() == 2
