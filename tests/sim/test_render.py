"""Geometry of the renderer (SPEC §7): distortion against OpenCV, depth of known planes, balls."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evproc.sim.camera import R_BASE_OPTICAL, paper_camera, pixel_rays, project
from evproc.sim.render import Renderer
from evproc.sim.scene import AisleGeometry, Ball, build_scene


def _yaw(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _pitch(a: float) -> np.ndarray:  # about body y (left): positive = nose down
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1.0, 0], [-np.sin(a), 0, np.cos(a)]])


@pytest.fixture(scope="module")
def scene():
    return build_scene(AisleGeometry(), 0)


def test_pixel_rays_reproject_onto_pixel_centres_with_opencv() -> None:
    cam = paper_camera()
    rays = pixel_rays(cam)
    img, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    uu, vv = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    err = np.abs(img.reshape(-1, 2) - np.stack([uu.ravel(), vv.ravel()], axis=1)).max()
    assert err < 1e-3
    np.testing.assert_allclose(project(cam, rays), np.stack([uu.ravel(), vv.ravel()], axis=1), atol=1e-3)


def test_depth_of_the_floor_seen_from_above_is_the_height(scene) -> None:
    cam = paper_camera()
    r = Renderer(scene, cam, intensity=False)
    R_wc = _yaw(np.pi / 2) @ _pitch(np.pi / 2) @ R_BASE_OPTICAL  # optical axis straight down
    np.testing.assert_allclose(R_wc[:, 2], [0, 0, -1], atol=1e-12)
    out = r.render(0.0, R_wc, np.array([0.0, 3.0, 0.8]))
    np.testing.assert_allclose(out.depth_m, 0.8, rtol=1e-5)


def test_depth_of_a_tilted_wall_matches_the_analytic_plane(scene) -> None:
    """End wall y = L seen obliquely: z-depth of each pixel from OpenCV's undistortion."""
    cam = paper_camera()
    g = scene.geometry
    r = Renderer(scene, cam, intensity=False)
    R_wc = _yaw(np.pi / 2 + 0.25) @ _pitch(-0.1) @ R_BASE_OPTICAL
    o = np.array([0.1, g.end_y_m - 1.2, 2.2])
    out = r.render(0.0, R_wc, o)
    uu, vv = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(pts, cam.K, cam.D, None, None, None, crit).reshape(-1, 2)
    d_world = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ R_wc.T
    t = (g.end_y_m - o[1]) / d_world[:, 1]
    hit = o + t[:, None] * d_world
    on_wall = (np.abs(hit[:, 0]) < g.half_width_m - g.shelf_depth_m - 0.01) & (hit[:, 2] > 0.01) & (hit[:, 2] < g.ceiling_height_m - 0.01)
    assert on_wall.mean() > 0.5
    np.testing.assert_allclose(out.depth_m[on_wall], t[on_wall], rtol=2e-4)


@pytest.mark.parametrize("point", [(0.0, 0.0, 3.0), (0.8, -0.5, 2.5), (-1.1, 0.6, 2.0), (1.0, 0.7, 2.0)])
def test_rendered_ball_centre_is_opencv_projection(point) -> None:
    """A small ball at a known point in the optical frame: its pixels' centroid is projectPoints'."""
    cam = paper_camera()
    R_wc = _yaw(np.pi / 2) @ R_BASE_OPTICAL
    o = np.array([0.0, 2.0, 1.5])
    p_c = np.array(point)
    centre_w = o + R_wc @ p_c
    sc = build_scene(AisleGeometry(), 0, [Ball(5, 0.03, centre_w, np.zeros(3))])
    out = Renderer(sc, cam, intensity=False).render(0.0, R_wc, o)
    idx = np.flatnonzero(out.label == 5)
    assert idx.size >= 4
    cx, cy = (idx % cam.width).mean(), (idx // cam.width).mean()
    ref, _ = cv2.projectPoints(p_c.reshape(1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    assert np.hypot(cx - ref[0, 0, 0], cy - ref[0, 0, 1]) < 0.35
    # and the ball's depth is that of its near surface
    assert out.depth_m[idx].min() == pytest.approx(np.linalg.norm(p_c) * p_c[2] / np.linalg.norm(p_c) - 0.03, abs=0.03)


def test_render_outputs_are_finite_and_in_range(scene) -> None:
    cam = paper_camera()
    r = Renderer(scene, cam)
    out = r.render(0.0, _yaw(np.pi / 2) @ R_BASE_OPTICAL, np.array([0.1, 0.0, 1.0]))
    I = np.exp(out.log_intensity)
    assert np.all(np.isfinite(out.log_intensity)) and np.all(np.isfinite(out.depth_m))
    assert I.min() > 0 and I.max() < 2.0 and I.std() > 0.05
    assert out.depth_m.max() == pytest.approx(scene.geometry.end_y_m - 0.0, rel=0.2)  # the end wall


