import cv2
import numpy as np
import pytest

from evproc import geometry as g
from evproc.errors import InputError
from tests.synthetic import paper_camera


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_so3_exp_known_and_log_roundtrip():
    np.testing.assert_allclose(g.so3_exp(np.array([0, 0, np.pi / 2])), rz(np.pi / 2), atol=1e-12)
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-2, 190), [0, 1e-9, 1e-5, np.pi - 1e-4, np.pi - 1e-6]])
    angles = np.concatenate([angles, [np.pi - 2e-3] * 5])
    r = axes * angles[:, None]
    R = g.so3_exp(r)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    back = g.so3_log(R)
    np.testing.assert_allclose(g.so3_exp(back), R, atol=1e-9)
    regular = angles < np.pi - 1e-2
    np.testing.assert_allclose(back[regular], r[regular], atol=1e-9)


def test_skew_is_cross_product():
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.7, -1.1])
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b))


def test_quaternion_ros_order():
    s = np.sqrt(0.5)
    np.testing.assert_allclose(g.quat_to_matrix([0, 0, s, s]), rz(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix([0, 0, 0, 1]), np.eye(3))
    rng = np.random.default_rng(2)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(g.matrix_to_quat(g.quat_to_matrix(q)), q, atol=1e-12)
    # matches the axis-angle form: q = (n sin(φ/2), cos(φ/2))
    n, phi = np.array([1.0, 2.0, -2.0]) / 3.0, 0.7
    q = np.concatenate([n * np.sin(phi / 2), [np.cos(phi / 2)]])
    np.testing.assert_allclose(g.quat_to_matrix(q), g.so3_exp(n * phi), atol=1e-12)
    with pytest.raises(InputError):
        g.quat_to_matrix([0, 0, 0, 0])


def test_slerp_float_path_matches_the_matrix_path():
    """The plain-float path of one pair (used per window) equals exp(s·log(R0ᵀR1)) with the
    vectorised so3_log/so3_exp, from tiny angles to just below π (where so3_log takes over)."""
    rng = np.random.default_rng(4)
    for angle in (0.0, 1e-6, 1e-3, 0.3, 2.0, np.pi - 2e-3, np.pi - 1e-4):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R0 = g.so3_exp(rng.normal(size=3))
        R1 = R0 @ g.so3_exp(angle * axis)
        for s in (0.0, 0.3, 1.0, 1.5):
            ref = R0 @ g.so3_exp(s * g.so3_log(R0.T @ R1)[None])[0]
            np.testing.assert_allclose(g.slerp(R0, R1, s), ref, atol=1e-9)


def test_slerp_midpoint():
    np.testing.assert_allclose(g.slerp(np.eye(3), rz(1.0), 0.5), rz(0.5), atol=1e-12)
    np.testing.assert_allclose(g.slerp(rz(0.2), rz(1.0), 0.25), rz(0.4), atol=1e-12)


def test_integrate_gyro_constant_and_varying():
    t = np.arange(11) * 1_000_000
    w = np.array([0.5, -2.0, 3.0])
    R = g.integrate_gyro(t, np.tile(w, (11, 1)))
    np.testing.assert_allclose(R[-1], g.so3_exp(w * 0.01), atol=1e-12)
    # varying rate: compare to a 100x finer integration
    def rate(ts):
        return np.stack([np.sin(20 * ts), 3 * ts * 50, np.cos(30 * ts)], axis=-1) * 4.0

    tc = np.arange(21) * 1_000_000
    tf = np.arange(2001) * 10_000
    Rc = g.integrate_gyro(tc, rate(tc * 1e-9))[-1]
    Rf = g.integrate_gyro(tf, rate(tf * 1e-9))[-1]
    assert np.linalg.norm(g.so3_log(Rc.T @ Rf)) < 1e-5
    # and it is not trivially equal to the zero-order hold of the first sample
    assert np.linalg.norm(g.so3_log(g.so3_exp(rate(0.0) * 0.02).T @ Rf)) > 1e-3


def test_undistortion_lut_inverts_the_distortion():
    cam = paper_camera()
    lx, ly = g.undistortion_lut(cam)
    assert lx.shape == (180, 240) and lx.dtype == np.float32
    xd, yd = g.distort_normalized((lx - cam.cx) / cam.fx, (ly - cam.cy) / cam.fy, cam.D)
    ys, xs = np.mgrid[0:180, 0:240]
    assert np.abs(xd * cam.fx + cam.cx - xs).max() < 1e-3
    assert np.abs(yd * cam.fy + cam.cy - ys).max() < 1e-3
    # barrel distortion: the corners move outwards
    assert lx[0, 0] < -5 and ly[0, 0] < -5
    ideal = paper_camera(distorted=False)
    lx0, ly0 = g.undistortion_lut(ideal)
    np.testing.assert_allclose(lx0, xs, atol=1e-4)
    np.testing.assert_allclose(ly0, ys, atol=1e-4)


def test_project_points_matches_opencv():
    cam = paper_camera()
    rng = np.random.default_rng(3)
    P = np.stack([rng.uniform(-1, 1, 100), rng.uniform(-0.8, 0.8, 100), rng.uniform(1, 5, 100)], axis=1)
    x, y, front = g.project_points(P, cam)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(np.stack([x, y], axis=1), ref.reshape(-1, 2), atol=1e-9)
    assert front.all()
    x, y, front = g.project_points(np.array([[0.0, 0.0, -1.0]]), cam)
    assert not front[0] and np.isnan(x[0])
    xu, yu, _ = g.project_points(P, cam, distort=False)
    np.testing.assert_allclose(xu, cam.fx * P[:, 0] / P[:, 2] + cam.cx)


def test_unsupported_distortion_model():
    cam = paper_camera()
    bad = type(cam)(cam.width, cam.height, cam.K, cam.D, "equidistant")
    with pytest.raises(InputError):
        g.undistortion_lut(bad)


def test_pinhole_rays():
    cam = paper_camera()
    r = g.pinhole_rays(cam, np.array([cam.cx, cam.cx + cam.fx]), np.array([cam.cy, cam.cy - cam.fy]))
    np.testing.assert_allclose(r, [[0, 0, 1], [1, -1, 1]])


def test_norms_have_numpys_bits():
    from evproc.geometry import norm, row_norms

    rng = np.random.default_rng(3)
    for dtype in (np.float64, np.float32):
        for _ in range(200):
            v = (rng.normal(size=3) * 10.0 ** rng.integers(-3, 4)).astype(dtype)
            assert norm(v) == float(np.linalg.norm(v)) and type(norm(v)) is float
        a = rng.normal(size=(37, 3)).astype(dtype)
        got = row_norms(a)
        assert got.dtype == dtype and got.tobytes() == np.linalg.norm(a, axis=1).tobytes()
    assert norm(np.array([3.0, 4.0, 12.0])) == 13.0
