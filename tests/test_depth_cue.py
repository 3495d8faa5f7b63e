"""The depth-motion cue on rendered depth images with known poses: a static scene seen by a camera
that flies forward and turns gives nothing (and its motion is undone exactly), a ball coming at it
gives one region at the ball with the ball's speed, in W and in the event camera's pixels."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from evproc.bench.detection import sphere_depth_image
from evproc.config import DepthCueConfig
from evproc.depth_cue import DepthMotionCue, DepthPose, approach_regions, approach_speed, to_detection
from evproc.geometry import so3_exp

W, H = 240, 180
K = np.array([[200.0, 0.0, 119.5], [0.0, 200.0, 89.5], [0.0, 0.0, 1.0]])
MS = 1_000_000
ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
RAYS = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1).reshape(-1, 3)
V_CAM = np.array([0.0, 0.0, 3.0])  # forward at 3 m/s (W = the camera frame at t = 0: z ahead, y down)
OMEGA = np.array([0.0, 0.8, 0.0])  # turning at 0.8 rad/s about the camera's y axis


def pose(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    return so3_exp(OMEGA * t_s), V_CAM * t_s


def render(t_s: float, ball_world: np.ndarray | None = None, radius: float = 0.3,
           noise_rel: float = 0.0, seed: int = 0, noise_quad: float = 0.0) -> DepthPose:
    """z-depth of a wall at z = 15 m and a floor at y = 1.2 m (W), optionally a ball, with noise
    (std `noise_rel·z + noise_quad·z²`)."""
    R, p = pose(t_s)
    dirs = RAYS @ R.T  # ray directions in W; the ray parameter is the camera z-depth
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = (15.0 - p[2]) / dirs[:, 2]
        t_floor = (1.2 - p[1]) / dirs[:, 1]
    cand = np.stack([np.where(t_wall > 0, t_wall, np.inf), np.where(t_floor > 0, t_floor, np.inf)])
    depth = cand.min(axis=0).reshape(H, W)
    if ball_world is not None:
        c = R.T @ (ball_world - p)
        ball = sphere_depth_image(K, W, H, c, radius, background_m=np.inf)
        depth = np.minimum(depth, ball)
    depth = depth.astype(np.float32)
    if noise_rel or noise_quad:
        rel = np.float32(noise_rel) + np.float32(noise_quad) * np.where(np.isfinite(depth), depth, 0)
        depth *= 1.0 + rel * np.random.default_rng(seed).standard_normal(depth.shape, np.float32)
    depth[~(depth <= 18.0)] = np.nan
    return DepthPose(int(round(t_s * 1e9)), depth, R, p)


def ball_at(t_s: float) -> np.ndarray:
    """A ball 9 m ahead at t = 0, 0.5 m to the side, coming at 10 m/s along −z (W)."""
    return np.array([0.5, 0.0, 9.0]) + np.array([0.0, 0.0, -10.0]) * t_s


def test_static_scene_motion_is_undone_exactly():
    """Noise-free, no minimum filter: the camera's translation and rotation over 100 ms are
    predicted, so the static scene's approach speed is zero (to the pixel rounding of the floor)."""
    cur, prev = render(0.2), render(0.1)
    s = approach_speed(cur, prev, RAYS.astype(np.float32), K, min_filter_px=1)
    valid = np.isfinite(s)
    assert valid.mean() > 0.8
    wall = valid & (cur.depth_m > 14.0)
    assert np.median(np.abs(s[wall])) < 0.05
    assert np.median(np.abs(s[valid])) < 0.2
    # a wrong pose is not undone: leave out the translation, and the static wall comes closer at 3 m/s
    still = DepthPose(prev.t_ns, prev.depth_m, prev.R_world_depth, cur.p_world_depth_m)
    s_still = approach_speed(cur, still, RAYS.astype(np.float32), K, min_filter_px=1)
    assert np.nanmedian(s_still[wall]) == pytest.approx(3.0, abs=0.3)


def test_static_scene_with_noise_gives_no_region():
    cfg = DepthCueConfig(enabled=True)
    for k in range(5):
        t = 0.1 + 0.05 * k
        cur, prev = render(t, noise_rel=0.01, seed=k), render(t - 0.1, noise_rel=0.01, seed=100 + k)
        assert approach_regions(cur, prev, RAYS, K, cfg) == []


def test_ball_coming_head_on_gives_one_region_at_the_ball():
    cfg = DepthCueConfig(enabled=True)
    t = 0.2  # ball 7 m from where it started, the camera 0.6 m further: ~6.4 m ahead
    cur = render(t, ball_at(t), noise_rel=0.01, seed=1)
    prev = render(t - 0.1, ball_at(t - 0.1), noise_rel=0.01, seed=2)
    regions = approach_regions(cur, prev, RAYS, K, cfg)
    assert len(regions) == 1
    r = regions[0]
    assert r.speed_m_s == pytest.approx(10.0, abs=1.5)  # the ball's own speed, not the UAV's
    assert r.baseline_s == pytest.approx(0.1)
    dist = np.linalg.norm(r.points_world_m - ball_at(t), axis=1)
    assert dist.max() < 0.3 + 0.15  # on the ball's surface
    assert r.points_world_m.shape[0] > 30
    # in the event camera at a later pose (5 ms on): a rectangle around the ball's image
    R_c, p_c = pose(t + 0.005)
    det = to_detection(r, R_c, p_c, K, W, H)
    assert det is not None
    c = R_c.T @ (ball_at(t) - p_c)
    assert det.cx_px == pytest.approx(K[0, 2] + K[0, 0] * c[0] / c[2], abs=2.0)
    assert det.cy_px == pytest.approx(K[1, 2] + K[1, 1] * c[1] / c[2], abs=2.0)
    r_px = K[0, 0] * 0.3 / c[2]
    assert 1.2 * r_px < det.width_px < 2.6 * r_px


def test_two_balls_give_two_regions_largest_first_each_on_its_ball():
    """Regions are labelled in the box that holds the mask (`approach_regions`): each region's
    points must still be its own ball's, wherever the balls lie (odd pixel offsets included)."""
    cfg = DepthCueConfig(enabled=True)
    t = 0.2
    near, far = ball_at(t) + np.array([-2.1, 0.3, -1.0]), ball_at(t) + np.array([1.4, -0.7, 0.5])

    def frame(t_s: float, noise_seed: int) -> DepthPose:
        f = render(t_s, ball_at(t_s) + np.array([-2.1, 0.3, -1.0]), noise_rel=0.01, seed=noise_seed)
        R, p = pose(t_s)
        other = sphere_depth_image(K, W, H, R.T @ (ball_at(t_s) + np.array([1.4, -0.7, 0.5]) - p), 0.3,
                                   background_m=np.inf)
        return DepthPose(f.t_ns, np.fmin(f.depth_m, other.astype(np.float32)), R, p)

    regions = approach_regions(frame(t, 1), frame(t - 0.1, 2), RAYS, K, cfg)
    assert len(regions) == 2
    assert regions[0].points_world_m.shape[0] > regions[1].points_world_m.shape[0]  # the nearer ball
    for r, centre in zip(regions, (near, far), strict=True):
        assert np.linalg.norm(r.points_world_m - centre, axis=1).max() < 0.3 + 0.15


def test_cue_compares_with_the_frame_about_the_baseline_before_and_forgets_older_ones():
    cue = DepthMotionCue(DepthCueConfig(enabled=True, baseline_ms=100.0), RAYS, K)
    found = []
    for k in range(30):  # 60 Hz
        t = k / 60.0
        found.append(cue.regions(render(t, ball_at(t), noise_rel=0.01, seed=k)))
        assert len(cue._frames) <= 10  # 1.5 × the baseline at 60 Hz
    assert all(f == [] for f in found[:3])  # nothing at least half the baseline old yet
    assert cue.frames_compared == 27
    assert all(len(f) == 1 for f in found[6:])
    again = cue.regions(render(29 / 60.0, ball_at(29 / 60.0), noise_rel=0.01, seed=29))
    assert again is found[-1]  # a window sharing the depth frame gets the same regions
    late = cue.regions(render(27 / 60.0, ball_at(27 / 60.0), noise_rel=0.01, seed=27))
    assert late is found[27] and cue.frames_compared == 27  # a late repeat: neither compared nor counted again
    assert len(cue._found) <= 10  # the cache forgets with the buffer


def test_distorted_depth_camera_still_scene_gives_nothing():
    """A depth camera with lens distortion: rays are undistorted, the older image is sampled at
    the distorted projection. Two identical frames from one pose: zero speed, no region."""
    from evproc.compensation import DepthRegistration
    from evproc.types import CameraModel

    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    cam = CameraModel(W, H, K, D, "plumb_bob", "depth")
    rays = DepthRegistration.create(cam, cam, np.eye(3), np.zeros(3)).rays
    depth = np.full((H, W), 15.0, np.float32)
    depth[20:160, 20:220] = 2.0  # a box before the wall, out to where the distortion is large
    a = DepthPose(0, depth, np.eye(3), np.zeros(3))
    b = DepthPose(100 * MS, depth.copy(), np.eye(3), np.zeros(3))
    cfg = DepthCueConfig(enabled=True)
    s = approach_speed(b, a, rays.astype(np.float32), K, 1, D)
    assert np.nanmax(np.abs(s)) < 1e-3
    assert approach_regions(b, a, rays, K, cfg, D) == []
    # ignoring the distortion samples the box's edges off by pixels
    assert approach_regions(b, a, rays, K, DepthCueConfig(enabled=True, min_filter_px=1)) != []
    assert approach_regions(b, a, rays, K, DepthCueConfig(enabled=True, min_filter_px=1), D) == []


def test_invalid_depth_time_order_and_config_are_refused_or_ignored():
    from evproc.errors import UsageError

    cur, prev = render(0.2), render(0.1)
    zero = cur.depth_m.copy()
    zero[80:100, 100:120] = 0.0  # zero depth is invalid, not an obstacle at 0 m
    cur0 = DepthPose(cur.t_ns, zero, cur.R_world_depth, cur.p_world_depth_m)
    cfg = DepthCueConfig(enabled=True)
    assert approach_regions(cur0, prev, RAYS, K, cfg) == []
    assert np.isnan(approach_speed(cur0, prev, RAYS.astype(np.float32), K, 5)[80:100, 100:120]).all()
    with pytest.raises(UsageError, match="precede"):
        approach_speed(prev, cur, RAYS.astype(np.float32), K, 5)
    with pytest.raises(UsageError, match="precede"):
        approach_speed(cur, cur, RAYS.astype(np.float32), K, 5)
    for bad in (dict(baseline_ms=0.0), dict(max_regions=0), dict(min_filter_px=4)):
        with pytest.raises(UsageError):
            DepthMotionCue(DepthCueConfig(enabled=True, **bad), RAYS, K)


def test_a_finer_event_camera_gets_the_region_s_full_area_and_extent():
    """Event camera with 3× the depth camera's focal length: the depth points land 3 px apart, and
    each stands for 9 event pixels; the rectangle is as wide as the ball's image, not one point short."""
    cfg = DepthCueConfig(enabled=True)
    t = 0.2
    cur = render(t, ball_at(t), noise_rel=0.01, seed=1)
    prev = render(t - 0.1, ball_at(t - 0.1), noise_rel=0.01, seed=2)
    (r,) = approach_regions(cur, prev, RAYS, K, cfg)
    R_c, p_c = pose(t)
    K3 = K.copy()
    K3[:2] *= 3.0
    coarse = to_detection(r, R_c, p_c, K, W, H)
    fine = to_detection(r, R_c, p_c, K3, 3 * W, 3 * H, depth_px_area=9.0)
    assert coarse is not None and fine is not None
    assert fine.area_px == pytest.approx(9 * coarse.area_px, rel=0.1)
    assert fine.width_px == pytest.approx(3 * coarse.width_px, rel=0.1)
    plain = to_detection(r, R_c, p_c, K3, 3 * W, 3 * H)  # without the footprint: a third of the pixels or less
    assert plain.area_px < 0.2 * fine.area_px


def test_region_points_are_moved_on_to_the_window_end_at_their_approach_speed():
    """A region's 3D is at its depth frame's time; the window it joins ends up to a frame period
    later (16.7 ms at 60 Hz: the ball, coming at 10 m/s, is 0.12 m nearer 12 ms on).
    `advanced_points` moves the points toward the camera at the region's approach speed: the
    located centre then matches the ball at the window end within 3 cm (0.12 m off without)."""
    from evproc.config import DepthLookupConfig
    from evproc.depth_cue import advanced_points
    from evproc.tracking import locate_points

    cfg = DepthCueConfig(enabled=True)
    t, dt = 0.2, 0.012
    cur = render(t, ball_at(t), noise_rel=0.01, seed=1)
    prev = render(t - 0.1, ball_at(t - 0.1), noise_rel=0.01, seed=2)
    [r] = approach_regions(cur, prev, RAYS, K, cfg)
    R_c, p_c = pose(t + dt)
    lookup = DepthLookupConfig()
    before = locate_points(r.points_world_m, R_c, p_c, lookup)
    after = locate_points(advanced_points(r, p_c, dt), R_c, p_c, lookup)
    assert np.linalg.norm(before.p_world_m - ball_at(t + dt)) > 0.1
    assert np.linalg.norm(after.p_world_m - ball_at(t + dt)) < 0.03
    # a region without a finite speed, or no time to cover, stays where it is
    assert np.array_equal(advanced_points(r, p_c, 0.0), r.points_world_m)
    nan = dataclasses.replace(r, speed_m_s=float("nan"))
    assert np.array_equal(advanced_points(nan, p_c, dt), r.points_world_m)
    # a ball about to reach the camera stays in front of it (12 m/s over 16.7 ms from 0.15 m)
    near = dataclasses.replace(r, points_world_m=np.array([[0.0, 0.0, 0.15]]), speed_m_s=12.0)
    moved = advanced_points(near, np.zeros(3), 0.0167)
    assert 0.0 < moved[0, 2] < 0.15


def test_a_far_ball_s_region_grows_over_its_whole_silhouette():
    """At 14 m the older frame's minimum filter reads the ball's approach ~2σ low and the speed
    asked is 6 m/s: only a patch of it passed (6-45 of its pixels on `ball_s101`), and the sphere
    fit on it was small and near. The seeds now grow into the connected pixels passing half the
    speed within 0.5 m of their depth (hysteresis): the region covers the ball's silhouette, and
    the static scene around it still gives nothing."""
    from evproc.config import DepthLookupConfig
    from evproc.tracking import locate_points

    def ball_far(t_s: float) -> np.ndarray:
        return np.array([0.3, 0.0, 17.0]) + np.array([0.0, 0.0, -10.0]) * t_s

    def wall(t_s, ball, seed):  # a wall at 40 m: nothing at the ball's depth behind it
        R, p = pose(t_s)
        c = R.T @ (ball - p)
        depth = sphere_depth_image(K, W, H, c, 0.3, background_m=np.inf).astype(np.float32)
        depth *= 1.0 + np.float32(0.01) * np.random.default_rng(seed).standard_normal(depth.shape, np.float32)
        depth[~(depth <= 18.0)] = np.nan
        return DepthPose(int(round(t_s * 1e9)), depth, R, p)

    t = 0.3  # the ball 14 m from the start, the camera 0.9 m on: ~13 m ahead
    truth_px = int(np.isfinite(wall(t, ball_far(t), 0).depth_m).sum())
    got = {}
    for grow in (1.0, 0.5):
        cfg = DepthCueConfig(enabled=True, grow_fraction=grow)
        sizes, errs = [], []
        for seed in range(10):
            cur, prev = wall(t, ball_far(t), seed), wall(t - 0.1, ball_far(t - 0.1), 100 + seed)
            regions = approach_regions(cur, prev, RAYS, K, cfg)
            assert len(regions) <= 1
            if regions:
                sizes.append(regions[0].points_world_m.shape[0])
                loc = locate_points(regions[0].points_world_m, *pose(t), DepthLookupConfig())
                errs.append(np.linalg.norm(loc.p_world_m - ball_far(t)))
        got[grow] = (np.median(sizes) / truth_px, np.median(errs))
    assert got[0.5][0] > 0.9 and got[0.5][0] > got[1.0][0]  # the whole silhouette, more than the seeds
    assert got[0.5][1] < 0.03 < got[1.0][1]  # and the fit on it is right (0.041 m on the seeds alone)
    # the static scene of the other tests still gives no region with growth on
    cfg = DepthCueConfig(enabled=True)
    assert cfg.grow_fraction < 1
    for k in range(5):
        cur, prev = render(0.1 + 0.05 * k, noise_rel=0.01, seed=k), render(0.05 * k, noise_rel=0.01, seed=100 + k)
        assert approach_regions(cur, prev, RAYS, K, cfg) == []


def test_growth_adds_no_region_only_enlarges_them():
    """Seeds smaller than `min_area_px` do not grow into regions: a speck coming closer fast (3×3,
    5 pixels after the median) inside a patch coming closer at half that speed gives no region,
    with growth as without (seeds that grew past the minimum added false detections on the fresh
    `static` logs)."""
    cfg = DepthCueConfig(enabled=True)
    cur, prev = render(0.2), render(0.1)
    # a 6×6 patch of the wall at 15 m coming closer at ~4 m/s (half of what is asked there), with
    # a 3×3 speck in it at ~15 m/s (5 pixels after the 3×3 median: below min_area_px)
    cur_d = cur.depth_m.copy()
    cur_d[60:66, 100:106] -= 0.4
    cur_d[61:64, 101:104] -= 1.1
    cur = DepthPose(cur.t_ns, cur_d, cur.R_world_depth, cur.p_world_depth_m)
    for grow in (1.0, 0.5):
        assert approach_regions(cur, prev, RAYS, K, dataclasses.replace(cfg, grow_fraction=grow)) == []


def test_growth_keeps_two_obstacles_bridged_by_a_slower_mover_apart():
    """Two obstacles coming closer fast, 1.3 m apart in depth, joined in the image by a strip
    coming closer at half the speed asked: growth merged them into one region between them
    (review: n 192, median depth 12.6 m for 11.7 and 13.6). A grown component holding several
    seeds now keeps its seeds alone: two regions, each at its own depth, as without growth."""
    cur, prev = render(0.2), render(0.1)
    d = cur.depth_m.copy()
    d[55:65, 80:90] -= 2.5  # A: ~25 m/s
    d[55:65, 130:140] -= 1.2  # B: ~12 m/s, 1.3 m behind A
    d[58:62, 90:130] -= 0.45  # the bridge: ~4.5 m/s, above half the ~6.4 m/s asked, below all of it
    cur = DepthPose(cur.t_ns, d, cur.R_world_depth, cur.p_world_depth_m)
    got = {}
    for grow in (1.0, 0.5):
        regions = approach_regions(cur, prev, RAYS, K, DepthCueConfig(enabled=True, grow_fraction=grow))
        got[grow] = sorted(round(r.depth_m, 1) for r in regions)
    assert len(got[1.0]) == 2 and got[0.5] == got[1.0]


def test_grown_regions_are_ordered_and_cut_by_their_size_after_the_depth_tolerance():
    """A small seed touching a large slower patch 2 m behind it grows over the patch, then the
    depth tolerance takes the patch off again: it was still ordered (and cut by `max_regions`) by
    its grown size, before another, larger region (review: sizes [14, 36], and with one region
    allowed the 36-pixel one was dropped)."""
    cur, prev = render(0.2), render(0.1)
    d = cur.depth_m.copy()
    d[40:70, 40:75] -= 0.45  # a large patch coming closer at ~4.5 m/s: half the speed asked, not all
    d[52:56, 75:79] -= 2.5  # a 4x4 seed (~25 m/s) touching it, 2 m nearer
    d[100:108, 150:158] -= 1.5  # an 8x8 seed (~15 m/s) elsewhere
    cur = DepthPose(cur.t_ns, d, cur.R_world_depth, cur.p_world_depth_m)
    for max_regions in (5, 1):
        cfg = DepthCueConfig(enabled=True, max_regions=max_regions)
        sizes = [r.points_world_m.shape[0] for r in approach_regions(cur, prev, RAYS, K, cfg)]
        assert sizes == sorted(sizes, reverse=True) and sizes[0] == 36, (max_regions, sizes)


def test_remap_samples_the_border_at_non_finite_and_huge_coordinates():
    """`approach_speed` passes NaN/inf map coordinates (NaN depth, z = 0) to `cv2.remap` as they
    are: OpenCV must sample the border (NaN) there, never a pixel of the image."""
    src = np.arange(20, dtype=np.float32).reshape(4, 5)
    u = np.array([[np.nan, np.inf, -np.inf, 1e30, -1e30, 2.0, 2.0]], dtype=np.float32)
    v = np.array([[1.0, 1.0, 1.0, 1.0, 1.0, np.nan, 1.0]], dtype=np.float32)
    out = cv2.remap(src, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    assert np.isnan(out[0, :6]).all()
    assert out[0, 6] == src[1, 2]


def test_approach_speed_warns_of_nothing_at_zero_depth_with_the_camera_still():
    """Zero depth (the usual invalid code) with two identical poses gives z = 0 exactly, hence
    0·inf in the projection: NaN there, silently (a RuntimeWarning reached the user: review)."""
    import warnings

    cur = render(0.2)
    zero = cur.depth_m.copy()
    zero[10:20, 10:20] = 0.0
    a = DepthPose(cur.t_ns - 100_000_000, zero, cur.R_world_depth, cur.p_world_depth_m)
    b = DepthPose(cur.t_ns, zero, cur.R_world_depth, cur.p_world_depth_m)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = approach_speed(b, a, RAYS.astype(np.float32), K, 5)
    assert np.isnan(s[10:20, 10:20]).all()


def test_stereo_depth_noise_needs_its_z2_model():
    """A stereo camera's depth error grows with z² (D435-like: 0.2 % + 0.0038 /m·z, 5.9 % at the
    15 m wall). Without the minimum filter (whose bias hides noise, and slows the ball: 7.7 m/s
    read for 13), the relative model alone (1 %) takes the wall's noise for approach; with
    `noise_quad_per_m` set to the camera's, only the ball (about 5 m, closing at 13 m/s) passes."""
    from evproc.depth_cue import depth_sigma_m

    noisy = dict(noise_rel=0.002, noise_quad=0.0038)
    cur = render(0.3, ball_at(0.3), seed=1, **noisy)
    prev = render(0.2, ball_at(0.2), seed=2, **noisy)
    rel_only = approach_regions(cur, prev, RAYS, K, DepthCueConfig(enabled=True, min_filter_px=1))
    assert sum(r.depth_m > 12.0 for r in rel_only) >= 2  # the wall's noise
    cfg = DepthCueConfig(enabled=True, min_filter_px=1, noise_rel=0.002, noise_quad_per_m=0.0038)
    assert depth_sigma_m(cfg, 10.0) == pytest.approx(0.002 * 10 + 0.0038 * 100)
    found = approach_regions(cur, prev, RAYS, K, cfg)
    assert len(found) == 1 and 4.5 < found[0].depth_m < 5.5
    assert found[0].speed_m_s == pytest.approx(13.0, abs=2.0)
