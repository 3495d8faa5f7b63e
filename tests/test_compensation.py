import math

import numpy as np
import pytest

from evproc import compensation as c
from evproc.config import CompensationConfig
from evproc.errors import UsageError
from evproc.geometry import so3_exp, so3_log
from evproc.sync import Window
from evproc.types import CameraModel, DepthFrame, Odometry
from tests.synthetic import observe, paper_camera, pinhole, points_in_view, rotating_events

CAM = paper_camera()
MODEL = c.WarpModel.from_camera(CAM)


def float_prep(P_i, dt):
    """Exact (not pixel-rounded) undistorted coordinates of points in C(t_i)."""
    x, y = pinhole(CAM, P_i)
    return c.Prepared((x - CAM.cx).astype(np.float32), (y - CAM.cy).astype(np.float32), dt.astype(np.float32))


def scene(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    return points_in_view(CAM, n, rng), rng.uniform(0.0, 0.01, n)


def err_px(res, P_ref):
    xr, yr = pinhole(CAM, P_ref)
    return np.hypot(res.x - xr, res.y - yr)


ROTATIONS = [(8, 0, 0), (-8, 0, 0), (0, 8, 0), (0, -8, 0), (0, 0, 8), (0, 0, -8), (5, -4, 6), (-4.6, 4.6, 4.6)]


@pytest.mark.parametrize("omega", ROTATIONS)
def test_rotation_homography_is_exact(omega):
    P_ref, dt = scene()
    w = np.array(omega, float)
    prep = float_prep(observe(P_ref, w * dt[:, None], np.zeros(3), dt), dt)
    res = c.warp_rigid(prep, c.rotations_constant_rate(w, prep.dt_s), MODEL)
    assert res.degraded and "homography" in res.note
    e = err_px(res, P_ref)
    assert e.max() < 0.05
    # and the motion was large: uncompensated positions are far off
    assert err_px(c.warp_none(prep, MODEL), P_ref).max() > 5.0


def test_nonlinear_exact_about_y_on_principal_row_and_x_on_principal_column():
    rng = np.random.default_rng(1)
    n = 2000
    dt = rng.uniform(0, 0.01, n)
    # principal row: y = cy, any x; rotation about y only
    z = rng.uniform(1, 10, n)
    P_row = np.stack([(rng.uniform(0, 240, n) - CAM.cx) / CAM.fx * z, np.zeros(n), z], axis=1)
    w = np.array([0.0, 8.0, 0.0])
    prep = float_prep(observe(P_row, w * dt[:, None], np.zeros(3), dt), dt)
    rot = c.rotations_constant_rate(w, prep.dt_s)
    assert err_px(c.warp_nonlinear(prep, rot, MODEL), P_row).max() < 1e-3
    lin = err_px(c.warp_linear(prep, rot, MODEL), P_row).max()
    assert lin > 0.5  # the linear model is not exact there
    # principal column: x = cx; rotation about x only
    P_col = np.stack([np.zeros(n), (rng.uniform(0, 180, n) - CAM.cy) / CAM.fy * z, z], axis=1)
    w = np.array([-8.0, 0.0, 0.0])
    prep = float_prep(observe(P_col, w * dt[:, None], np.zeros(3), dt), dt)
    rot = c.rotations_constant_rate(w, prep.dt_s)
    assert err_px(c.warp_nonlinear(prep, rot, MODEL), P_col).max() < 1e-3
    # off the principal row a y rotation also moves y: nonlinear is not exact there
    P_off = points_in_view(CAM, n, rng)
    w = np.array([0.0, 8.0, 0.0])
    prep = float_prep(observe(P_off, w * dt[:, None], np.zeros(3), dt), dt)
    assert err_px(c.warp_nonlinear(prep, c.rotations_constant_rate(w, prep.dt_s), MODEL), P_off).max() > 0.5


def test_linear_error_follows_the_small_angle_model():
    f = CAM.fx
    us = np.array([0.0, 30.0, -60.0, 100.0], np.float32)
    thetas = np.array([0.005, 0.01, 0.02, 0.04, 0.08])
    errs = []
    for th in thetas:
        # one event per u on the principal row, rotation Θy = th accumulated over dt = 10 ms
        dt = np.full(us.shape, 0.01, np.float32)
        beta = np.arctan(us / f)
        x_i = f * np.tan(beta + th)  # the point seen at u at t_ref was here at t_i
        prep = c.Prepared(x_i.astype(np.float32), np.zeros_like(us), dt)
        rot = c.rotations_constant_rate(np.array([0.0, th / 0.01, 0.0]), dt)
        res = c.warp_linear(prep, rot, MODEL)
        err = res.x - CAM.cx - us
        # predicted: linear shifts by −fΘ, the exact shift is f(tan(β' − Θ) − tan β'), β' = atan(x_i/f)
        predicted = -f * th - (f * np.tan(np.arctan(x_i / f) - th) - x_i)
        np.testing.assert_allclose(err, predicted, atol=2e-3)
        errs.append(np.abs(err))
    errs = np.array(errs)
    assert np.all(np.diff(errs, axis=0) > 0)  # grows with the angle at every position
    # at the centre the error is f(tan Θ − Θ) ≈ fΘ³/3: doubling Θ multiplies it by ~8
    ratio = errs[4, 0] / errs[3, 0]
    assert 7.5 < ratio < 8.5
    # off-centre it is first order: fΘ tan²β
    assert errs[0, 3] == pytest.approx(f * 0.005 * (100 / f) ** 2, rel=0.1)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_signs_of_linear_and_nonlinear_agree_with_physics(axis):
    """Small rotation, points near the centre: both warps must match the exact homography."""
    rng = np.random.default_rng(4)
    n = 500
    z = rng.uniform(2, 5, n)
    half = 8.0 if axis < 2 else 80.0  # an in-plane rotation is exact anywhere, test it far out
    x = rng.uniform(-half, half, n)
    y = rng.uniform(-half, half, n)
    P_ref = np.stack([x / CAM.fx * z, y / CAM.fy * z, z], axis=1)
    dt = rng.uniform(0, 0.01, n)
    w = np.zeros(3)
    w[axis] = 0.5 if axis < 2 else 2.0
    prep = float_prep(observe(P_ref, w * dt[:, None], np.zeros(3), dt), dt)
    rot = c.rotations_constant_rate(w, prep.dt_s)
    none_err = err_px(c.warp_none(prep, MODEL), P_ref).max()
    assert none_err > 0.4
    for fn in (c.warp_linear, c.warp_nonlinear):
        assert err_px(fn(prep, rot, MODEL), P_ref).max() < 0.02 * none_err + 5e-3


def test_gyro_through_non_identity_imu_to_camera_rotation():
    """The gyro measures ω in the IMU frame; with R_CI ≠ I it must be rotated into C."""
    P_ref, dt = scene(seed=5)
    omega_cam = np.array([3.0, -6.0, 4.0])
    # IMU mounted like base_link (x fwd, y left, z up) vs the optical frame, plus a small tilt
    R_cam_body = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    R_cam_imu = R_cam_body @ so3_exp(np.array([0.05, -0.1, 0.2]))
    omega_imu = R_cam_imu.T @ omega_cam
    t_imu = np.arange(-20, 1) * 1_000_000
    omega_samples = np.tile(omega_imu, (t_imu.shape[0], 1))
    prep = float_prep(observe(P_ref, omega_cam * dt[:, None], np.zeros(3), dt), dt)
    for mode in ("mean10", "integrate"):
        t_ev = (-dt * 1e9).astype(np.int64)
        w_cam = c.gyro_to_camera(omega_samples, R_cam_imu)
        rot = c.event_rotations(mode, t_imu, w_cam, t_ev, 0, prep.dt_s)
        assert err_px(c.warp_rigid(prep, rot, MODEL), P_ref).max() < 0.05
    # the test can fail: using the raw IMU-frame rate is badly wrong
    rot_wrong = c.rotations_constant_rate(omega_imu, prep.dt_s)
    assert err_px(c.warp_rigid(prep, rot_wrong, MODEL), P_ref).max() > 5.0


def test_rigid_with_depth_and_velocity_undoes_translation():
    P_ref, dt = scene(seed=6)
    P_ref[:, 2] = np.clip(P_ref[:, 2], 1.0, 4.0)
    v_cam = np.array([1.5, -1.0, 3.0])  # m/s in C: sideways, up, forward
    for omega in ((0.0, 0.0, 0.0), (2.0, -3.0, 1.0)):
        w = np.array(omega)
        P_i = observe(P_ref, w * dt[:, None], v_cam, dt)
        prep = float_prep(P_i, dt)
        rot = c.rotations_constant_rate(w, prep.dt_s)
        res = c.warp_rigid(prep, rot, MODEL, depth_event_m=P_i[:, 2].astype(np.float32), v_cam_m_s=v_cam)
        assert not res.degraded
        assert err_px(res, P_ref).max() < 0.1
        # without the translation (homography) the residual is large
        assert err_px(c.warp_rigid(prep, rot, MODEL), P_ref).max() > 1.0
    # invalid depth falls back to the homography for that event only
    depth = P_i[:, 2].astype(np.float32)
    depth[:10] = np.nan
    res = c.warp_rigid(prep, rot, MODEL, depth_event_m=depth, v_cam_m_s=v_cam)
    hom = c.warp_rigid(prep, rot, MODEL)
    np.testing.assert_allclose(res.x[:10], hom.x[:10], atol=1e-4)
    assert err_px(res, P_ref)[10:].max() < 0.1


def test_rigid_with_registered_depth_of_a_wall():
    """Depth camera 3 cm below the event camera, rectified, its own K and size; fronto-parallel wall."""
    wall_m = 3.0
    Kd = np.array([[210.0, 0, 199.5], [0, 210.0, 149.5], [0, 0, 1]])  # wider than the event camera
    depth_cam = CameraModel(400, 300, Kd, np.zeros(5), "plumb_bob", "depth_optical")
    t_event_depth = np.array([0.0, 0.03, 0.0])  # depth camera is 3 cm lower (y down)
    reg = c.DepthRegistration.create(depth_cam, CAM, np.eye(3), t_event_depth)
    img = reg.register(np.full((300, 400), wall_m, np.float32))
    valid = np.isfinite(img)
    assert valid.mean() > 0.9
    np.testing.assert_allclose(img[valid], wall_m, atol=1e-5)
    # a translating camera in front of the wall, events on the wall
    rng = np.random.default_rng(7)
    n = 3000
    P_ref = points_in_view(CAM, n, rng, z_m=(wall_m, wall_m), margin_px=30)
    dt = rng.uniform(0, 0.01, n)
    v_cam = np.array([2.0, 1.0, 0.0])
    P_i = observe(P_ref, np.zeros((n, 3)), v_cam, dt)
    prep = float_prep(P_i, dt)
    # depth looked up at the event's raw pixel, as the pipeline does
    from tests.synthetic import raw_pixels

    xr, yr = raw_pixels(CAM, P_i)
    d_ev = img[np.rint(yr).astype(int), np.rint(xr).astype(int)]
    rot = c.rotations_constant_rate(np.zeros(3), prep.dt_s)
    res = c.warp_rigid(prep, rot, MODEL, depth_event_m=d_ev, v_cam_m_s=v_cam)
    ok = np.isfinite(d_ev)
    assert ok.mean() > 0.95
    assert err_px(res, P_ref)[ok].max() < 0.1


def test_registration_keeps_the_nearest_surface():
    cam = CameraModel(40, 30, np.array([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]]), np.zeros(5))
    reg = c.DepthRegistration.create(cam, cam, np.eye(3), np.zeros(3))
    d = np.full((30, 40), 5.0, np.float32)
    d[10:20, 10:20] = 1.0
    d[0, 0] = np.nan
    out = reg.register(d, fill_holes=False)
    np.testing.assert_allclose(out, np.where(np.isnan(d), np.nan, d), atol=1e-6)
    # shifted sideways by 0.2 m: the near square moves by f·0.2/1 = 8 px, the far wall by 1.6 px
    reg2 = c.DepthRegistration.create(cam, cam, np.eye(3), np.array([0.2, 0.0, 0.0]))
    out2 = reg2.register(d, fill_holes=True)
    assert np.allclose(out2[12:18, 19:27], 1.0)
    assert np.nanmax(out2[12:18, 19:27]) == pytest.approx(1.0)


def test_integrate_mode_constant_rate_equals_mean10():
    w = np.array([1.0, -7.0, 3.0])
    t_imu = np.arange(-15, 3) * 1_000_000
    t_ev = np.sort(np.random.default_rng(8).integers(-10_000_000, 0, 2000))
    dt = (-t_ev * 1e-9).astype(np.float32)
    a = c.rotations_integrated(t_imu, np.tile(w, (t_imu.shape[0], 1)), t_ev, 0)
    b = c.rotations_constant_rate(w, dt)
    for u, v in zip((a.x, a.y, a.z), (b.x, b.y, b.z), strict=True):
        np.testing.assert_allclose(u, v, atol=1e-6)


def test_integrate_mode_past_half_a_turn():
    """A long window (a 15,000-event batch at a low event rate: 569 ms on `aggressive-ball_s101`)
    turning past π: the knots' rotation vectors are unwrapped before interpolating (so3_log's jump
    from +π to −π turned 35 events by up to 167°); equal to the constant-rate rotation."""
    w = np.array([0.0, 0.0, 8.0])
    t_imu = np.arange(-500, 2) * 1_000_000
    t_ev = np.sort(np.random.default_rng(10).integers(-500_000_000, 0, 20_000))
    dt = (-t_ev * 1e-9).astype(np.float32)
    a = c.rotations_integrated(t_imu, np.tile(w, (t_imu.shape[0], 1)), t_ev, 0)
    b = c.rotations_constant_rate(w, dt)
    assert float(dt.max()) * 8.0 > np.pi  # past half a turn
    for u, v in zip((a.x, a.y, a.z), (b.x, b.y, b.z), strict=True):
        np.testing.assert_allclose(u, v, atol=1e-4)
    # past several turns (10 rad/s for 1.6 s: 2.5 turns; only one was unwrapped at first)
    w = np.array([0.0, 0.0, 10.0])
    t_imu = np.arange(-1600, 2) * 1_000_000
    t_ev = np.sort(np.random.default_rng(11).integers(-1_600_000_000, 0, 20_000))
    dt = (-t_ev * 1e-9).astype(np.float32)
    a = c.rotations_integrated(t_imu, np.tile(w, (t_imu.shape[0], 1)), t_ev, 0)
    np.testing.assert_allclose(a.z, c.rotations_constant_rate(w, dt).z, atol=2e-3)


def test_integrate_mode_follows_a_varying_rate():
    """Rate changing in size and axis over the window: integrate tracks the true rotation."""

    def rate(ts):  # ts: seconds, relative to t_ref (negative in the past)
        ts = np.asarray(ts, float)[..., None]
        return np.array([2.0, -6.0, 0.0]) + np.array([600.0, 300.0, -900.0]) * (ts + 0.01)

    t_imu = np.arange(-12, 2) * 1_000_000
    rng = np.random.default_rng(9)
    t_ev = np.sort(rng.integers(-10_000_000, 0, 3000))
    # truth: R(Θ_i) = R_{C_i C_ref}, fine integration from t_i to t_ref
    fine_t = np.linspace(-0.01, 0.0, 20001)
    steps = so3_exp(0.5 * (rate(fine_t[1:]) + rate(fine_t[:-1])) * np.diff(fine_t)[:, None])
    cum = [np.eye(3)]
    for S in steps[::-1]:
        cum.append(S @ cum[-1])
    cum = np.array(cum[::-1])  # cum[k] = R_{C(fine_t[k]) C_ref}
    k = np.clip(np.searchsorted(fine_t, t_ev * 1e-9), 0, len(fine_t) - 1)
    truth = so3_log(cum[k])
    est = c.rotations_integrated(t_imu, rate(t_imu * 1e-9), t_ev, 0)
    est = np.stack([est.x, est.y, est.z], axis=1)
    err_int = np.abs(est - truth).max()
    mean10 = c.mean_rate(t_imu, rate(t_imu * 1e-9), 0, 10)
    err_mean = np.abs(mean10[None] * (-t_ev * 1e-9)[:, None] - truth).max()
    assert err_int < 2e-4  # rad (= 0.04 px at f = 200)
    assert err_mean > 10 * err_int
    # warped positions: within 0.05 px of the truth
    P_ref = points_in_view(CAM, t_ev.shape[0], rng)
    dt = -t_ev * 1e-9
    P_i = np.einsum("nij,nj->ni", cum[k], P_ref)
    prep = float_prep(P_i, dt)
    rot = c.rotations_integrated(t_imu, rate(t_imu * 1e-9), t_ev, 0)
    assert err_px(c.warp_rigid(prep, rot, MODEL), P_ref).max() < 0.05


def test_mean_rate_uses_the_last_samples_before_t_ref():
    t = np.arange(30) * 1_000_000
    w = np.zeros((30, 3))
    w[:, 0] = np.arange(30)
    np.testing.assert_allclose(c.mean_rate(t, w, 19_500_000, 10), [14.5, 0, 0])
    np.testing.assert_allclose(c.mean_rate(t, w, 2_000_000, 10), [1.0, 0, 0])
    np.testing.assert_allclose(c.mean_rate(t, w, -5, 10), [4.5, 0, 0])
    assert c.mean_rate(np.empty(0), np.empty((0, 3)), 0) is None


def test_metrics_count_only_events_inside():
    W, H = 10, 8
    x = np.array([2.0, 2.4, 1.6, 2.2, 5.0, 5.49, -0.5, -0.51, 9.49, 9.5, np.nan, 3.0], np.float32)
    y = np.array([3.0, 3.0, 2.6, 3.3, 7.49, 7.0, 0.0, 0.0, 0.0, 0.0, 1.0, 7.5], np.float32)
    m = c.density_metrics(x, y, W, H)
    # inside: (2,3)×4, (5,7)×2, (0,0), (9,0) -> 8 events, 4 pixels
    assert (m.events, m.pixels) == (8, 4)
    assert m.density == pytest.approx(2.0)
    assert m.outside_fraction == pytest.approx(4 / 12)
    img = np.zeros(W * H)
    img[3 * W + 2], img[7 * W + 5], img[0], img[9] = 4, 2, 1, 1
    assert m.contrast == pytest.approx(img.var())
    empty = c.density_metrics(np.empty(0, np.float32), np.empty(0, np.float32), W, H)
    assert math.isnan(empty.density) and empty.events == 0


def test_depth_scale():
    d = np.array([0.1, 0.5, 2.0, 18.0, 50.0, np.nan], np.float32)
    s = c.depth_scale(d, 2.0, 0.5, 18.0, 0.01)
    expect = 1 + 2.0 * (1 / (np.clip(d, 0.5, 18) + 0.01) - 1 / 18.01)
    expect[-1] = 1.0
    np.testing.assert_allclose(s, expect, rtol=1e-6)
    assert s[3] == pytest.approx(1.0) and s[0] == s[1]
    np.testing.assert_allclose(c.depth_scale(d, 0.0, 0.5, 18.0, 0.01), 1.0)


def test_nonlinear_scale_and_eta_multiply_the_displacement():
    P_ref, dt = scene(n=200, seed=10)
    w = np.array([3.0, 5.0, 0.0])
    prep = float_prep(observe(P_ref, w * dt[:, None], np.zeros(3), dt), dt)
    rot = c.rotations_constant_rate(w, prep.dt_s)
    base = c.warp_nonlinear(prep, rot, MODEL)
    x0, y0 = prep.u + CAM.cx, prep.v + CAM.cy
    s = np.full(len(prep), 2.0, np.float32)
    doubled = c.warp_nonlinear(prep, rot, MODEL, scale=s)
    np.testing.assert_allclose(doubled.x - x0, 2 * (base.x - x0), atol=1e-3)
    np.testing.assert_allclose(doubled.y - y0, 2 * (base.y - y0), atol=1e-3)
    # η scales only the translation part; with Θz = 0 that is everything
    half = c.warp_nonlinear(prep, rot, MODEL, eta=0.5)
    np.testing.assert_allclose(half.x - x0, 0.5 * (base.x - x0), atol=1e-3)


def _window(events, t_ref, omega_imu, depth=None, odometry=None, segment="aggressive"):
    t_imu = np.arange(t_ref - 30_000_000, t_ref + 2_000_000, 1_000_000)
    return Window(
        index=0, t_start_ns=t_ref - 10_000_000, t_end_ns=t_ref, events=events, labels=None,
        imu_t_ns=t_imu, omega_imu=np.tile(omega_imu, (t_imu.shape[0], 1)), imu_frame_id="imu",
        imu_gap=False, depth=depth, odometry=odometry, segment=segment,
    )


def test_compensator_on_pixel_events_ranks_the_methods():
    rng = np.random.default_rng(11)
    omega_cam = np.array([4.0, -6.0, 3.0])
    ev, t_ref = rotating_events(CAM, omega_cam, rng, n_points=300, n_events=15_000)
    R_cam_imu = so3_exp(np.array([0.3, 0.2, -1.0]))
    calib = c.Calibration(MODEL, R_cam_imu)
    comp = c.Compensator(calib, CompensationConfig())
    out = comp(_window(ev, t_ref, R_cam_imu.T @ omega_cam))
    dens = {m: out.results[m][1].density for m in c.METHODS}
    assert out.results["rigid"][0].degraded
    assert any("degraded" in n for n in out.notes)
    assert dens["rigid"] > dens["nonlinear"] > dens["linear"] > dens["none"]
    assert dens["rigid"] > 3 * dens["none"]
    rows = c.density_rows(out)
    assert [r["method"] for r in rows] == list(c.METHODS)
    assert rows[0]["segment"] == "aggressive" and rows[0]["events"] + 0 <= len(ev)
    # wrong extrinsics (identity) compensate much worse
    bad = c.Compensator(c.Calibration(MODEL, np.eye(3)), CompensationConfig())(
        _window(ev, t_ref, R_cam_imu.T @ omega_cam)
    )
    assert bad.results["rigid"][1].density < 0.7 * dens["rigid"]


def test_compensator_uses_depth_and_pose():
    rng = np.random.default_rng(12)
    ev, t_ref = rotating_events(CAM, np.zeros(3), rng, n_events=2000)
    depth_cam = CameraModel(240, 180, CAM.K, np.zeros(5), "plumb_bob", "depth")
    calib = c.Calibration(
        MODEL, np.eye(3), R_body_cam=np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float),
        t_body_cam_m=np.array([0.1, 0.0, 0.0]),
        depth=c.DepthRegistration.create(depth_cam, CAM, np.eye(3), np.array([0.0, 0.03, 0.0])),
    )
    odo = Odometry(t_ref, np.zeros(3), np.eye(3), np.array([3.0, 0.0, 0.0]))
    w = _window(ev, t_ref, np.zeros(3), depth=DepthFrame(t_ref, "depth", np.full((180, 240), 4.0, np.float32)),
                odometry=odo)
    out = c.Compensator(calib, CompensationConfig(gamma=1.0))(w)
    assert out.depth_used and out.depth_event_fraction > 0.9
    np.testing.assert_allclose(out.v_cam_m_s, [0.0, 0.0, 3.0], atol=1e-12)  # forward = optical z
    assert not out.results["rigid"][0].degraded
    assert not any("rigid" in n for n in out.notes)


def test_camera_velocity_lever_arm():
    R_body_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical in base_link
    omega_cam = R_body_cam.T @ np.array([0.0, 0.0, 2.0])  # yaw at 2 rad/s
    v = c.camera_velocity(np.eye(3), np.zeros(3), R_body_cam, np.array([0.1, 0, 0]), omega_cam)
    # camera 0.1 m ahead of the yaw axis moves left (+y body) at 0.2 m/s = −x in C
    np.testing.assert_allclose(v, [-0.2, 0.0, 0.0], atol=1e-12)


def test_density_table_and_markdown():
    rows = []
    for w, seg in enumerate(["yaw", "yaw", "aggressive"]):
        for m, d in (("none", 1.0), ("linear", 2.0), ("nonlinear", 2.5 + w), ("rigid", float("nan"))):
            rows.append({"window": w, "segment": seg, "method": m, "density": d})
    table = c.density_table(rows, ["none", "linear", "nonlinear", "rigid"])
    assert [r["segment"] for r in table] == ["yaw", "aggressive", "all"]
    yaw = table[0]
    assert yaw["windows"] == 2 and yaw["nonlinear"] == pytest.approx(3.0)
    assert yaw["gain_nonlinear_pct"] == pytest.approx(50.0)
    assert yaw["gain_none_pct"] == pytest.approx(-50.0)
    assert math.isnan(yaw["rigid"]) and math.isnan(yaw["gain_rigid_pct"])
    assert table[2]["nonlinear"] == pytest.approx(3.5)
    md = c.density_table_markdown(table, ["none", "linear", "nonlinear", "rigid"])
    assert "| yaw | 2 | 1.000 | 2.000 | 3.000 | – |" in md and "+50.0" in md


def test_bad_configuration_is_a_usage_error():
    with pytest.raises(UsageError):
        c.Compensator(c.Calibration(MODEL, np.eye(3)), CompensationConfig(methods=("linear", "magic")))
    with pytest.raises(UsageError):
        c.Compensator(c.Calibration(MODEL, np.eye(3)), CompensationConfig(imu_mode="mean5"))


def test_tf_static_imu_mount_through_a_real_log(tmp_path):
    """IMU mounted rotated w.r.t. the camera, extrinsics only in /tf_static: read the log, rotate
    the gyro with the log's transform, and the rotation is compensated (vs. ignoring the mount)."""
    from evproc.io.reader import open_log
    from evproc.io.writer import LogWriter
    from evproc.sync import SyncParams, Synchronizer
    from evproc.types import ImuSample, Transform

    T0 = 2_000_000_000
    MS = 1_000_000
    omega_cam = np.array([2.0, -5.0, 3.0])
    R_cam_imu = so3_exp(np.array([0.4, -1.2, 0.9]))
    cam = CameraModel(CAM.width, CAM.height, CAM.K, CAM.D, "plumb_bob", "dvs_optical")
    ev, t_ref = rotating_events(cam, omega_cam, np.random.default_rng(13), n_events=20_000, window_ns=30 * MS)
    path = tmp_path / "rot.mcap"
    with LogWriter(path, "mcap") as w:
        w.write_tf_static(T0, [Transform("dvs_optical", "imu_link", R_cam_imu, np.array([0.01, 0.0, 0.02]))])
        w.write_camera_info("/dvs/camera_info", T0, cam)
        imu_t = T0 + np.arange(-15, 35) * MS
        k = 0
        for t in imu_t:
            while k < 30 and T0 + k * MS <= t:
                sel = (ev.t_ns >= k * MS) & (ev.t_ns < (k + 1) * MS)
                part = ev.select(np.flatnonzero(sel))
                part = type(part)(part.t_ns + T0, part.x, part.y, part.p)
                w.write_events("/dvs/events", T0 + k * MS, "dvs_optical", 240, 180, part)
                k += 1
            w.write_imu("/dvs/imu", ImuSample(int(t), "imu_link", R_cam_imu.T @ omega_cam, np.zeros(3)))
    with open_log(path) as log:
        R = log.tf.lookup(log.camera.frame_id, log.imu_frame).R
        np.testing.assert_allclose(R, R_cam_imu, atol=1e-9)
        windows = list(Synchronizer(SyncParams(window_ns=10 * MS)).windows(log.iter_streams({"events", "imu"})))
    assert len(windows) == 3
    cfg = CompensationConfig(methods=("none", "rigid"))
    good = c.Compensator(c.Calibration(c.WarpModel.from_camera(log.camera), R), cfg)
    ignored = c.Compensator(c.Calibration(c.WarpModel.from_camera(log.camera), np.eye(3)), cfg)
    for win in windows:
        assert not win.imu_gap
        g = good(win)
        np.testing.assert_allclose(g.omega_cam, omega_cam, atol=1e-6)
        d_good = g.results["rigid"][1].density
        assert d_good > 2.0 * g.results["none"][1].density
        bad = ignored(win).results["rigid"][1]
        assert bad.density < 0.8 * d_good and bad.contrast < 0.8 * g.results["rigid"][1].contrast
