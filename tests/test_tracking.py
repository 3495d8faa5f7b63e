"""3D from depth, Kalman tracking, prediction and collision test (SPEC §5.6–5.8)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evproc.config import CollisionConfig, DepthLookupConfig, TrackerConfig
from evproc.detection import Detection, components
from evproc.errors import InputError
from evproc.geometry import undistort_points
from evproc.tracking import (
    Tracker,
    bearing,
    depth_on_undistorted_grid,
    detection_depth,
    locate,
    nearest_depth_mode,
    predict_collision,
    raw_pixel_map,
)
from evproc.types import CameraModel

W, H = 240, 180
K = np.array([[199.37, 0.0, 133.75], [0.0, 199.37, 113.99], [0.0, 0.0, 1.0]])
MS = 1_000_000


def _sphere_depth(centre, radius, background_m=15.0):
    """z-depth image of a sphere (centre in C, m) in front of a fronto-parallel wall."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    c = np.asarray(centre, dtype=np.float64)
    dd = (d * d).sum(-1)
    dc = d @ c
    disc = dc ** 2 - dd * (c @ c - radius ** 2)
    s = (dc - np.sqrt(np.maximum(disc, 0.0))) / dd  # ray parameter = z-depth (d has z = 1)
    return np.where(disc > 0, s, background_m).astype(np.float32)


def _disc_detection(centre, radius):
    """The detection of the sphere's full silhouette (a disc in the image)."""
    u, v = K[0, 0] * centre[0] / centre[2] + K[0, 2], K[1, 1] * centre[1] / centre[2] + K[1, 2]
    r_px = K[0, 0] * radius / centre[2]
    ys, xs = np.mgrid[0:H, 0:W]
    mask = ((xs - u) ** 2 + (ys - v) ** 2 <= r_px ** 2).astype(np.uint8)
    _, dets = components(mask, 1, 5)
    assert len(dets) == 1
    return dets[0]


def test_nearest_depth_mode_ignores_background_and_specks():
    cfg = DepthLookupConfig()
    rng = np.random.default_rng(0)
    ball = rng.normal(5.0, 0.03, 40)
    wall = rng.normal(12.0, 0.05, 200)  # larger, farther mode: a mean would give ~10.8 m
    specks = np.array([1.0, 2.2])  # too few to be significant
    d = np.concatenate([wall, ball, specks, [np.nan] * 10, [30.0, 0.1]])
    assert nearest_depth_mode(d, cfg) == pytest.approx(5.0, abs=0.03)
    assert nearest_depth_mode(wall, cfg) == pytest.approx(12.0, abs=0.03)
    assert nearest_depth_mode(np.array([np.nan, np.nan]), cfg) is None
    assert nearest_depth_mode(np.full(50, 25.0), cfg) is None  # out of range
    # two specks two bins apart pass the three-bin test together, but neither is a mode: the wall
    specks2 = np.concatenate([np.full(6, 1.3), np.full(5, 1.7), rng.normal(5.0, 0.03, 80)])
    assert nearest_depth_mode(specks2, cfg) == pytest.approx(5.0, abs=0.05)
    assert nearest_depth_mode(np.array([], np.float64), dataclasses.replace(cfg, mode_min_pixels=0)) is None


def test_locate_sphere_centre_from_depth():
    cfg = DepthLookupConfig()
    for centre, radius in (((0.5, -0.2, 6.0), 0.3), ((-0.8, 0.4, 10.0), 0.25),
                           ((0.0, 0.0, 3.0), 0.2)):
        depth = _sphere_depth(centre, radius)
        det = _disc_detection(centre, radius)
        # median z-depth of the visible disc lies about √½·r in front of the centre
        z_expect = centre[2] - 0.71 * radius
        assert detection_depth(depth, det, cfg).depth_m == pytest.approx(z_expect, abs=0.05)
        mode = detection_depth(depth, det, cfg, f_px=K[0, 0])
        assert mode.depth_m == pytest.approx(z_expect, abs=0.05)
        assert mode.n_pixels == pytest.approx(det.area_px, rel=0.1)
        assert (mode.u_px, mode.v_px) == pytest.approx((det.cx_px, det.cy_px), abs=0.5)
        loc = locate(det, depth, K, np.eye(3), np.zeros(3), cfg)
        assert loc is not None
        assert loc.radius_m == pytest.approx(radius, rel=0.15)
        assert np.linalg.norm(loc.p_cam_m - np.asarray(centre)) < 0.06
        np.testing.assert_allclose(loc.p_world_m, loc.p_cam_m)


def test_locate_a_sphere_whose_depth_spans_two_bins_at_every_range():
    """A ball's surface depth usually spans two 0.2 m bins, each under 10 % of the enlarged
    rectangle (the ball fills ~20 % of it): the mode's significance is that of the bins it takes
    its members from (the bin and its two neighbours), else the wall behind was taken (a 0.3 m ball
    at 8.1 m came out at 15.4 m; off by > 0.5 m at 30 of 106 ranges, reviewer's sweep). Up to
    10 m: beyond, the 0.12 m ball (a 16 px disc in a 13×13 px rectangle) is under 10 % of it, by
    design not significant (`mode_min_fraction`)."""
    cfg = DepthLookupConfig()
    worst = 0.0
    for radius in (0.12, 0.2, 0.3):
        for z in np.arange(1.5, 10.0, 0.1):
            centre = (0.3, 0.1, float(z))
            det = _disc_detection(centre, radius)
            loc = locate(det, _sphere_depth(centre, radius), K, np.eye(3), np.zeros(3), cfg)
            assert loc is not None, (radius, z)
            worst = max(worst, float(np.linalg.norm(loc.p_cam_m - np.asarray(centre))))
    assert worst < 0.1
    c = (0.3, 0.1, 8.1)
    loc = locate(_disc_detection(c, 0.3), _sphere_depth(c, 0.3), K, np.eye(3), np.zeros(3), cfg)
    assert np.linalg.norm(loc.p_cam_m - np.asarray(c)) < 0.05


def test_locate_a_sphere_cut_by_the_image_edge():
    """A ball passing the camera leaves through the image's side: its silhouette's centroid and
    area put it 0.12–0.15 m inward at 1.5 m (the tracks' lateral velocity 3 m/s off on
    `ball_s101`, review). The disc is fitted to the silhouette's outline, the image's edge left
    out, and the distance to the centre found from the surface depths: a cone fitted to the
    outline's bearings (a circle fitted in pixels was 2.5-8.6 cm off off-axis, and the edges of
    depth holes pulled it inward). With 1 % of the depths invalid too. A straight edge (a pole at
    the image's side) gives no sphere larger than `max_obstacle_radius_m`. (A thinner sliver,
    under 10 % of the enlarged rectangle, has no significant depth mode: the wall is taken.)"""
    cfg = DepthLookupConfig()
    ys, xs = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(4)
    for holes in (0.0, 0.01):
        worst = worst_lateral = 0.0
        for z, radius in ((0.8, 0.12), (1.0, 0.2), (1.5, 0.3), (2.0, 0.3), (3.0, 0.2)):
            for u_target in (-5.0, 10.0, 220.0, 238.0, 245.0):  # centre off the image at -5 and 245
                c = np.array([(u_target - K[0, 2]) / K[0, 0] * z, 0.1, z])
                u, v = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
                r_px = K[0, 0] * radius / c[2]
                disc = ((xs - u) ** 2 + (ys - v) ** 2 <= r_px ** 2).astype(np.uint8)
                _, dets = components(disc, 1, 5)
                depth = _sphere_depth(c, radius)
                depth[rng.random(depth.shape) < holes] = np.nan
                loc = locate(dets[0], depth, K, np.eye(3), np.zeros(3), cfg)
                worst = max(worst, float(np.linalg.norm(loc.p_cam_m - c)))
                worst_lateral = max(worst_lateral, abs(float(loc.p_cam_m[0] - c[0])))
        assert worst_lateral < 0.03 and worst < 0.04, holes
    pole = np.full((H, W), 15.0, np.float32)
    pole[:, :20] = 3.0
    mask = np.zeros((H, W), np.uint8)
    mask[40:60, 0:20] = 1
    _, dets = components(mask, 1, 5)
    loc = locate(dets[0], pole, K, np.eye(3), np.zeros(3), cfg)
    assert loc is not None and loc.radius_m <= cfg.max_obstacle_radius_m and loc.p_cam_m[2] < 5.0


def test_locate_a_crescent_of_a_sphere_just_in_front_of_a_wall():
    """A wall 0.2 m behind the ball's back, the detection its leading crescent: the mode is
    followed uphill bin by bin, so the wall's large bins next to the ball's do not pull it (by
    the three-bin sums, 6 of these 150 cases were > 0.1 m off)."""
    cfg = DepthLookupConfig()
    ys, xs = np.mgrid[0:H, 0:W]
    worst = 0.0
    for radius in (0.12, 0.2, 0.3):
        for z in np.arange(1.0, 6.0, 0.1):
            c = np.array([0.3, 0.1, float(z)])
            u, v = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
            r_px = K[0, 0] * radius / c[2]
            crescent = (((xs - u) ** 2 + (ys - v) ** 2 <= r_px ** 2) & (xs > u + 0.4 * r_px)).astype(np.uint8)
            _, dets = components(crescent, 1, 5)
            depth = _sphere_depth(c, radius, background_m=z + radius + 0.2)
            loc = locate(dets[0], depth, K, np.eye(3), np.zeros(3), cfg)
            worst = max(worst, float(np.linalg.norm(loc.p_cam_m - c)))
    assert worst < 0.1


def test_locate_a_near_sphere_from_its_angular_radius():
    """Close up, the silhouette is set by the distance to the centre, not to the surface: a
    0.5 m ball 2 m away came out 18 % small and 6 cm near with r = z·r_px/f."""
    cfg = DepthLookupConfig()
    for centre, radius in (((0.0, 0.0, 2.0), 0.5), ((0.2, -0.1, 1.5), 0.3)):
        depth = _sphere_depth(centre, radius)
        loc = locate(_disc_detection(centre, radius), depth, K, np.eye(3), np.zeros(3), cfg)
        assert loc.radius_m == pytest.approx(radius, rel=0.03)
        assert np.linalg.norm(loc.p_cam_m - np.asarray(centre)) < 0.02


def test_locate_from_a_leading_crescent_uses_the_depth_silhouette():
    """Events often mark only the leading crescent of a moving ball: the rectangle's centre is
    then off by about half a radius; the depth mode's centroid and area recover the centre."""
    centre, radius = np.array([0.4, 0.1, 6.0]), 0.3
    depth = _sphere_depth(centre, radius)
    u, v = K[0, 0] * centre[0] / centre[2] + K[0, 2], K[1, 1] * centre[1] / centre[2] + K[1, 2]
    r_px = K[0, 0] * radius / centre[2]
    ys, xs = np.mgrid[0:H, 0:W]
    disc = (xs - u) ** 2 + (ys - v) ** 2 <= r_px ** 2
    crescent = (disc & (xs > u + 0.4 * r_px)).astype(np.uint8)  # ball moving to +x
    _, dets = components(crescent, 1, 5)
    det = dets[0]
    assert det.cx_px - u > 0.5 * r_px  # the rectangle alone is biased forward
    cfg = DepthLookupConfig()
    loc = locate(det, depth, K, np.eye(3), np.zeros(3), cfg)
    assert np.linalg.norm(loc.p_cam_m - centre) < 0.06
    assert loc.radius_m == pytest.approx(radius, rel=0.1)
    plain = locate(det, depth, K, np.eye(3), np.zeros(3),
                   DepthLookupConfig(centre_from_depth=False))
    assert np.linalg.norm(plain.p_cam_m - centre) > 0.1
    # a mode much larger than the detection (a wall at the obstacle's depth) is not trusted
    wall = np.full((H, W), 6.0, np.float32)
    loc = locate(det, wall, K, np.eye(3), np.zeros(3), cfg)
    ray = np.array([(det.cx_px - K[0, 2]) / K[0, 0], (det.cy_px - K[1, 2]) / K[1, 1], 1.0])
    np.testing.assert_allclose(loc.p_cam_m / np.linalg.norm(loc.p_cam_m),
                               ray / np.linalg.norm(ray), atol=1e-9)


def test_locate_transforms_into_the_world():
    # camera looking along world +y (optical z = world y, x = world x, y down = world -z)
    R_world_cam = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    p_world_cam = np.array([1.0, 2.0, 1.5])
    centre = (0.3, -0.1, 7.0)
    depth = _sphere_depth(centre, 0.3)
    det = _disc_detection(centre, 0.3)
    loc = locate(det, depth, K, R_world_cam, p_world_cam, DepthLookupConfig())
    np.testing.assert_allclose(loc.p_world_m, R_world_cam @ loc.p_cam_m + p_world_cam)
    assert np.linalg.norm(loc.p_world_m - np.array([1.3, 9.0, 1.6])) < 0.06


def test_locate_without_depth_is_none():
    det = Detection(100.0, 80.0, 10.0, 10.0, 0.0, 80, 1, (95, 75, 10, 10))
    depth = np.full((H, W), np.nan, np.float32)
    assert locate(det, depth, K, np.eye(3), np.zeros(3), DepthLookupConfig()) is None


def test_bearing_is_inverse_of_projection():
    b = bearing(150.0, 90.0, K)
    assert b[2] == 1.0
    assert K[0, 0] * b[0] + K[0, 2] == pytest.approx(150.0)
    assert K[1, 1] * b[1] + K[1, 2] == pytest.approx(90.0)


def test_raw_pixel_map_identity_without_distortion_and_inverse_of_undistortion():
    cam0 = CameraModel(W, H, K, np.zeros(5))
    mx, my = raw_pixel_map(cam0)
    ys, xs = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(mx, xs, atol=1e-3)
    np.testing.assert_allclose(my, ys, atol=1e-3)
    cam = CameraModel(W, H, K, np.array([-0.383, 0.189, -0.001, -0.001, 0.0]))
    mx, my = raw_pixel_map(cam)
    pts = [(20, 20), (120, 100), (230, 170)]
    ux, uy = undistort_points(cam, np.array([mx[v, u] for u, v in pts]),
                              np.array([my[v, u] for u, v in pts]))
    np.testing.assert_allclose(ux, [p[0] for p in pts], atol=1e-3)
    np.testing.assert_allclose(uy, [p[1] for p in pts], atol=1e-3)
    raw = np.arange(W * H, dtype=np.float32).reshape(H, W)
    und = depth_on_undistorted_grid(raw, (mx, my))
    u, v = 120, 100
    assert und[v, u] == raw[int(round(float(my[v, u]))), int(round(float(mx[v, u])))]


def _run_cv(seed, n=100, sigma=0.1):
    rng = np.random.default_rng(seed)
    cfg = TrackerConfig(meas_sigma_m=sigma)
    tr = Tracker(cfg)
    p0, v = np.array([0.5, 12.0, 1.0]), np.array([0.4, -10.0, 0.2])
    out = []
    for k in range(n):
        t = k * 10 * MS
        p = p0 + v * (t * 1e-9)
        out.append(tr.update(t, [(p + rng.normal(0, sigma, 3), 0.2)]))
    return out, p0 + v * ((n - 1) * 0.01), v


def test_kalman_converges_on_constant_velocity_target():
    states, p_true, v_true = _run_cv(1)
    last = states[-1]
    assert len(last) == 1 and last[0].track_id == 1 and last[0].hits == 100
    assert np.linalg.norm(last[0].velocity_m_s - v_true) < 0.6
    assert np.linalg.norm(last[0].position_m - p_true) < 0.1
    assert last[0].radius_m == pytest.approx(0.2)
    s = last[0]
    np.testing.assert_allclose(s.predict(0.5), s.position_m + 0.5 * s.velocity_m_s)
    taus = np.array([0.0, 0.1])
    np.testing.assert_allclose(last[0].predict_many(taus)[1], last[0].predict(0.1))


def test_tracker_is_deterministic():
    a, _, _ = _run_cv(2, n=20)
    b, _, _ = _run_cv(2, n=20)
    np.testing.assert_array_equal(a[-1][0].position_m, b[-1][0].position_m)


def test_birth_after_two_hits_and_death_after_misses():
    cfg = TrackerConfig(birth_hits=2, death_misses=3, tentative_max_misses=1)
    tr = Tracker(cfg)
    p = np.array([0.0, 5.0, 1.0])
    assert tr.update(0, [(p, 0.2)]) == []  # tentative
    s = tr.update(10 * MS, [(p, 0.2)])
    assert [x.track_id for x in s] == [1] and s[0].detection_index == 0 and s[0].misses == 0
    s = tr.update(20 * MS, [])
    assert len(s) == 1 and s[0].misses == 1 and s[0].detection_index is None
    assert len(tr.update(30 * MS, [])) == 1
    assert tr.update(40 * MS, []) == []  # third consecutive miss: gone
    # a tentative track dies after one miss, and ids count confirmed tracks only
    assert tr.update(50 * MS, [(p, 0.2)]) == []
    assert tr.update(60 * MS, []) == []
    assert tr.update(70 * MS, [(p, 0.2)]) == []
    assert [x.track_id for x in tr.update(80 * MS, [(p, 0.2)])] == [2]


def test_gating_and_two_targets():
    tr = Tracker(TrackerConfig())
    a, b = np.array([0.0, 8.0, 1.0]), np.array([3.0, 8.0, 1.0])
    va, vb = np.array([0.0, -5.0, 0.0]), np.array([0.0, -8.0, 0.0])
    for k in range(10):
        t = k * 0.01
        dets = [(b + vb * t, 0.3), (a + va * t, 0.2)]  # order must not matter
        if k % 2:
            dets.reverse()
        states = tr.update(k * 10 * MS, dets)
    assert [s.track_id for s in states] == [1, 2]
    by_x = sorted(states, key=lambda s: s.position_m[0])
    assert by_x[0].radius_m == pytest.approx(0.2) and by_x[1].radius_m == pytest.approx(0.3)
    assert by_x[0].velocity_m_s[1] == pytest.approx(-5.0, abs=1.0)
    assert by_x[1].velocity_m_s[1] == pytest.approx(-8.0, abs=1.0)
    # a detection 5 m away updates neither track (gate), both coast
    states = tr.update(100 * MS, [(np.array([10.0, 8.0, 1.0]), 0.2)])
    assert all(s.misses == 1 for s in states)
    with pytest.raises(InputError):
        tr.update(50 * MS, [])


def test_an_uncertain_track_does_not_take_a_well_tracked_ones_detection():
    """Two static obstacles 0.6 m apart: A tracked for 20 windows, B confirmed two windows before
    and missed once. The one detection of the next window lies 0.25 m from A and 0.35 m from B.
    Ranked by d² alone, B (its larger S makes every detection near in σ: d² 1.44 against A's 2.31)
    took it and jumped to x = 0.34 while A missed (review); by d² + ln|S| A takes it."""
    tr = Tracker(TrackerConfig())
    A, B = np.array([0.0, 5.0, 1.0]), np.array([0.6, 5.0, 1.0])
    for k in range(20):
        states = tr.update(k * 10 * MS, [(A, 0.2)] + ([(B, 0.2)] if k >= 18 else []))
    ids = {round(float(s.position_m[0]), 1): s.track_id for s in states}
    tr.update(20 * 10 * MS, [(A, 0.2)])
    states = {s.track_id: s for s in tr.update(21 * 10 * MS, [(A + np.array([0.25, 0.0, 0.0]), 0.2)])}
    a, b = states[ids[0.0]], states[ids[0.6]]
    assert a.misses == 0 and a.detection_index == 0
    assert b.misses == 2 and b.detection_index is None
    assert b.position_m[0] == pytest.approx(0.6, abs=0.05)


def test_collision_prediction_analytic():
    cfg = CollisionConfig(uav_radius_m=0.3, margin_m=0.3, horizon_s=3.0)
    # UAV along +y at 3 m/s, ball 20 m ahead at 0.5 m lateral offset coming at 10 m/s
    c = predict_collision([0.5, 20.0, 1.0], [0.0, -10.0, 0.0], 0.2,
                          [0.0, 0.0, 1.0], [0.0, 3.0, 0.0], cfg)
    assert c.t_closest_s == pytest.approx(20.0 / 13.0)
    assert c.miss_distance_m == pytest.approx(0.5)
    assert c.collision  # 0.5 < 0.2 + 0.3 + 0.3
    c = predict_collision([2.0, 20.0, 1.0], [0.0, -10.0, 0.0], 0.2,
                          [0.0, 0.0, 1.0], [0.0, 3.0, 0.0], cfg)
    assert c.miss_distance_m == pytest.approx(2.0) and not c.collision
    # oblique: Δp = (4, 0, 0), Δv = (−1, 1, 0): t* = 2 s, miss = ‖(2, 2, 0)‖
    c = predict_collision([4.0, 0.0, 0.0], [-1.0, 1.0, 0.0], 0.1, [0, 0, 0], [0, 0, 0], cfg)
    assert c.t_closest_s == pytest.approx(2.0)
    assert c.miss_distance_m == pytest.approx(np.sqrt(8.0))
    # receding: t* clipped to 0; far and slow: clipped to the horizon
    c = predict_collision([0.0, 5.0, 0.0], [0.0, 1.0, 0.0], 0.2, [0, 0, 0], [0, 0, 0], cfg)
    assert c.t_closest_s == 0.0 and c.miss_distance_m == pytest.approx(5.0)
    c = predict_collision([0.0, 50.0, 0.0], [0.0, -1.0, 0.0], 0.2, [0, 0, 0], [0, 0, 0], cfg)
    assert c.t_closest_s == 3.0 and c.miss_distance_m == pytest.approx(47.0)
    # same velocity: no relative motion, the current distance
    c = predict_collision([0.3, 0.0, 0.0], [1.0, 1.0, 0.0], 0.2, [0, 0, 0], [1.0, 1.0, 0.0], cfg)
    assert c.t_closest_s == 0.0 and c.miss_distance_m == pytest.approx(0.3) and c.collision


def test_perception_on_a_crossing_ball():
    """A ball (r = 0.25 m) crossing 3.5 m in front of a static camera at 10 m/s (≈ 5.7 px per
    10 ms window): detections → 3D → one confirmed track whose position, velocity and time of
    closest approach match the truth; rows carry the SPEC §8 columns."""
    from evproc.bench.detection import synthetic_window
    from evproc.config import DetectionConfig, ThresholdConfig
    from evproc.tracking import DETECTION_COLUMNS, TRACK_COLUMNS, Perception, tum_line

    # light smoothing and a lower threshold for these synthetic windows (the defaults were tuned on full simulator logs)
    cfg = DetectionConfig(smoothing_sigma_px=1.0, min_area_px=10,
                          threshold=ThresholdConfig(k_sigma=1.0, tau_min=0.12))
    perc = Perception(cfg, K)
    radius, v = 0.25, np.array([10.0, 0.0, 0.0])

    def ball(t_s):
        return np.array([-1.0, 0.1, 3.5]) + v * t_s

    def px(p):
        return K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]

    out = []
    for k in range(12):
        t0, t1 = k * 10 * MS, (k + 1) * 10 * MS
        p_end = ball(t1 * 1e-9)
        w = synthetic_window(np.random.default_rng(k), t_start_ns=t0, n_background=15000,
                             n_texture_px=1500, jitter_px=0.2, n_disc=1500,
                             disc_radius_px=K[0, 0] * radius / p_end[2],
                             disc_start_px=px(ball(t0 * 1e-9)), disc_end_px=px(p_end))
        depth = _sphere_depth(p_end, radius)
        depth *= 1 + 0.01 * np.random.default_rng(100 + k).standard_normal(depth.shape)  # ±1 %
        out.append(perc.process(window=k, x=w.x, y=w.y, t_ns=w.t_ns, t_start_ns=t0, t_end_ns=t1,
                                width=W, height=H, omega_norm_rad_s=0.0, v_norm_m_s=0.0,
                                depth_m=depth, R_world_cam=np.eye(3), p_world_cam=np.zeros(3),
                                p_uav_world_m=np.zeros(3), v_uav_world_m_s=np.zeros(3)))
    assert all(o.result.detections for o in out)
    # the crescent often splits in two: the fragments locate to one centre and are merged
    assert sum(len(o.duplicate_of) for o in out) >= 3
    assert all(len(o.tracker_inputs) == 1 for o in out)
    errs = [np.linalg.norm(loc.p_world_m - ball(o.t_ns * 1e-9))
            for o in out for loc in o.located if loc is not None]
    assert np.median(errs) < 0.06
    last = out[-1]
    assert [s.track_id for s in last.tracks] == [1]
    s = last.tracks[0]
    assert np.linalg.norm(s.position_m - ball(last.t_ns * 1e-9)) < 0.08
    assert np.linalg.norm(s.velocity_m_s - v) < 1.0
    # Δp = (x, 0.1, 3.5), Δv = v: t* = −x/10 s, miss ≈ 3.5 m, no collision
    c = last.collisions[0]
    assert c.t_closest_s == pytest.approx(-ball(last.t_ns * 1e-9)[0] / 10.0, abs=0.05)
    assert c.miss_distance_m == pytest.approx(3.5, abs=0.2) and not c.collision
    det_rows, trk_rows = last.detection_rows(), last.track_rows()
    assert tuple(det_rows[0]) == DETECTION_COLUMNS and tuple(trk_rows[0]) == TRACK_COLUMNS
    assert det_rows[0]["track_id"] == 1 and det_rows[0]["t_ns"] == 120 * MS
    assert trk_rows[0]["collision"] is False and trk_rows[0]["ttc_s"] == c.t_closest_s
    assert tum_line(s).split()[0] == "0.120000000" and tum_line(s).endswith(" 0 0 0 1")
    epoch = dataclasses.replace(s, t_ns=1_700_000_000_123_456_789)
    assert tum_line(epoch).split()[0] == "1700000000.123456789"  # to the nanosecond
    # without depth: detections but no 3D, the track coasts
    o = perc.process(window=12, x=w.x, y=w.y, t_ns=w.t_ns + 10 * MS, t_start_ns=120 * MS,
                     t_end_ns=130 * MS, width=W, height=H, omega_norm_rad_s=0.0, v_norm_m_s=0.0,
                     depth_m=None, R_world_cam=np.eye(3), p_world_cam=np.zeros(3),
                     p_uav_world_m=np.zeros(3), v_uav_world_m_s=np.zeros(3))
    assert o.located == [None] * len(o.result.detections)
    assert o.tracks[0].misses == 1 and o.detection_rows()[0]["depth_m"] is None


def test_locate_points_finds_a_spheres_centre_and_radius_from_its_surface():
    """The depth-motion cue's 3D: the visible surface points of a sphere (rendered depth) give its
    centre within 5 cm and its radius within 10 %, from a camera that is turned and moved."""
    from evproc.bench.detection import sphere_depth_image
    from evproc.config import DepthLookupConfig
    from evproc.geometry import so3_exp
    from evproc.tracking import locate_points

    K = np.array([[199.37, 0.0, 133.75], [0.0, 199.37, 113.99], [0.0, 0.0, 1.0]])
    for centre_cam, radius in ((np.array([0.5, -0.2, 6.0]), 0.3), (np.array([-1.0, 0.4, 3.0]), 0.15)):
        d = sphere_depth_image(K, 240, 180, centre_cam, radius, background_m=np.inf)
        ys, xs = np.nonzero(np.isfinite(d))
        z = d[ys, xs].astype(np.float64)
        pts_cam = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=1)
        R_wc, p_wc = so3_exp(np.array([0.3, -0.5, 1.2])), np.array([4.0, -2.0, 1.0])
        loc = locate_points(pts_cam @ R_wc.T + p_wc, R_wc, p_wc, DepthLookupConfig())
        assert loc is not None
        assert np.linalg.norm(loc.p_world_m - (R_wc @ centre_cam + p_wc)) < 0.05
        assert loc.radius_m == pytest.approx(radius, rel=0.1)
        np.testing.assert_allclose(loc.p_cam_m, centre_cam, atol=0.05)
    assert locate_points(np.array([[0.0, 0.0, -1.0]]), np.eye(3), np.zeros(3), DepthLookupConfig()) is None


def _sphere_surface_points(centre_cam, radius, noise_rel=0.0, seed=0):
    """A depth camera's view of a sphere (centre in C): the near surface's z-depth at every pixel
    centre of a pinhole grid (the test's focal length, a sensor wide enough for the whole
    silhouette), optionally with multiplicative noise, back-projected into C (n, 3)."""
    from evproc.bench.detection import sphere_depth_image

    Kw = np.array([[K[0, 0], 0.0, 319.5], [0.0, K[1, 1], 319.5], [0.0, 0.0, 1.0]])
    d = sphere_depth_image(Kw, 640, 640, np.asarray(centre_cam, dtype=np.float64), radius, background_m=np.inf)
    seen = np.isfinite(d)
    assert not (seen[[0, -1]].any() or seen[:, [0, -1]].any())  # the whole silhouette
    ys, xs = np.nonzero(seen)
    z = d[ys, xs].astype(np.float64)
    if noise_rel:
        z = z * (1.0 + noise_rel * np.random.default_rng(seed).standard_normal(z.size))
    return np.stack([(xs - Kw[0, 2]) / Kw[0, 0] * z, (ys - Kw[1, 2]) / Kw[1, 1] * z, z], axis=1)


def _off_axis(distance_m, off_axis_deg, azimuth_deg):
    th, ph = np.radians(off_axis_deg), np.radians(azimuth_deg)
    return distance_m * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


@pytest.mark.parametrize("off_axis_deg, azimuth_deg", [(0.0, 0.0), (20.0, 35.0), (30.0, 200.0)])
def test_locate_points_is_exact_for_a_sphere_near_or_far_on_or_off_the_optical_axis(off_axis_deg, azimuth_deg):
    """A 0.3 m ball 1-10 m away, on the optical axis and 20-30° off it: radius and centre from its
    surface points within 2 and 3 mm up to 2 m (the far-field rule: 5.5 and 9.7 cm small and off at
    1 m, 30° off), within 1 cm at 5-10 m (pixel sampling; the far-field rule: to 1.1 and 3.0 cm)."""
    from evproc.geometry import so3_exp
    from evproc.tracking import locate_points

    R_wc, p_wc = so3_exp(np.array([0.3, -0.5, 1.2])), np.array([4.0, -2.0, 1.0])
    for distance, tol_r, tol_c in ((1.0, 0.002, 0.003), (2.0, 0.002, 0.003), (5.0, 0.01, 0.01), (10.0, 0.01, 0.01)):
        centre = _off_axis(distance, off_axis_deg, azimuth_deg)
        loc = locate_points(_sphere_surface_points(centre, 0.3) @ R_wc.T + p_wc, R_wc, p_wc, DepthLookupConfig())
        assert loc is not None
        assert abs(loc.radius_m - 0.3) < tol_r, distance
        assert np.linalg.norm(loc.p_cam_m - centre) < tol_c, distance
        assert np.linalg.norm(loc.p_world_m - (R_wc @ centre + p_wc)) < tol_c, distance


def test_locate_points_of_a_noisy_sphere_with_a_few_background_pixels():
    """The depth-motion cue's regions: 1 % depth noise (bearings are exact) and a few pixels of the
    wall just outside the silhouette. A 0.3 m ball 1-5 m away, 25° off the axis: radius within
    5 mm, centre within 1 cm up to 2 m and 2 cm at 5 m (the noise floor there: ~5 mm RMS; the
    far-field rule: 3.4 cm small and 7.9 cm off at 1 m)."""
    from evproc.tracking import locate_points

    for distance, tol_c, seed in ((1.0, 0.01, 1), (2.0, 0.01, 2), (5.0, 0.02, 3)):
        centre = _off_axis(distance, 25.0, 120.0)
        pts = _sphere_surface_points(centre, 0.3, noise_rel=0.01, seed=seed)
        axis = centre / distance
        rim = pts[np.argsort(-np.linalg.norm(pts / np.linalg.norm(pts, axis=1, keepdims=True) - axis, axis=1))[:3]]
        wall = (rim + 0.02 * (rim - np.outer(rim @ axis, axis))) * (15.0 / rim[:, 2:])  # 2 % further out, at 15 m
        loc = locate_points(np.vstack([pts, wall]), np.eye(3), np.zeros(3), DepthLookupConfig())
        assert loc is not None
        assert abs(loc.radius_m - 0.3) < 0.005, distance
        assert np.linalg.norm(loc.p_cam_m - centre) < tol_c, distance


def test_locate_points_degenerate_regions():
    """One point, or points on one bearing: radius 0, centre on that bearing (at the points for one
    point); bearings spanning a hemisphere are no sphere seen from outside: None."""
    from evproc.tracking import locate_points

    cfg = DepthLookupConfig()
    loc = locate_points(np.array([[0.3, -0.2, 2.0]]), np.eye(3), np.zeros(3), cfg)
    assert loc is not None and loc.radius_m == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(loc.p_cam_m, [0.3, -0.2, 2.0])
    loc = locate_points(np.array([[0.3, -0.2, 2.0], [0.45, -0.3, 3.0], [0.6, -0.4, 4.0]]), np.eye(3), np.zeros(3), cfg)
    assert loc is not None and loc.radius_m == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(loc.p_cam_m / loc.p_cam_m[2], [0.15, -0.1, 1.0])
    assert loc.p_cam_m[2] == pytest.approx(3.0, abs=0.05)
    fan = np.array([[100.0, 0.0, 0.01], [-100.0, 0.0, 0.01], [0.0, 100.0, 0.01], [0.0, -100.0, 0.01]])
    assert locate_points(fan, np.eye(3), np.zeros(3), cfg) is None
