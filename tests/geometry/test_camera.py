"""Camera: projection and distortion against OpenCV (camera.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opticnav.geometry.camera import Camera, distort_normalized, undistort_normalized
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues

SEEDS = [0, 1, 2, 3]
DISTS = [
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [-0.12, 0.05, 0.001, -0.0008, -0.01],  # webcam-like barrel
    [0.08, -0.03, -0.0005, 0.0012, 0.004],  # pincushion
    [-0.28, 0.09, 0.0, 0.0, -0.012],  # strong
]


def make_camera(dist, seed=0) -> Camera:
    rng = np.random.default_rng(seed)
    K = np.array([[1480.0, 0.0, 1296.3], [0.0, 1475.5, 958.1], [0.0, 0.0, 1.0]])
    pose = Rigid3(matrix_from_rodrigues(rng.uniform(-0.2, 0.2, 3)), rng.uniform(-50, 50, 3))
    return Camera("cam1", 2592, 1920, K, dist, pose)


def points_in_view(cam, rng, n=500):
    # sample in camera coordinates inside the field of view, then map to the world
    z = rng.uniform(300, 1200, n)
    xy = rng.uniform([-0.75, -0.55], [0.75, 0.55], (n, 2)) * z[:, None]
    pc = np.c_[xy, z]
    return cam.cam_from_world.inverse().apply(pc)


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_project_vs_cv2(dist, seed):
    rng = np.random.default_rng(seed)
    cam = make_camera(dist, seed)
    X = points_in_view(cam, rng)
    ours = cam.project(X)
    ref, _ = cv2.projectPoints(X, cam.cam_from_world.rvec, cam.cam_from_world.t, cam.K, cam.dist)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < 1e-9


def test_project_nan_behind_and_shapes():
    cam = make_camera(DISTS[1])
    pc = np.array([[0.0, 0.0, -100.0], [10.0, 5.0, 0.0], [1.0, 2.0, 500.0]])
    px = cam.project_cam(pc)
    assert np.isnan(px[:2]).all() and np.isfinite(px[2]).all()
    assert cam.project(np.zeros((0, 3))).shape == (0, 2)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        cam.project(np.zeros(3))
    with pytest.raises(ValueError, match=r"pixels: expected shape \(N, 2\)"):
        cam.normalize(np.zeros((4, 3)))


@pytest.mark.parametrize("dist", DISTS)
def test_normalize_round_trip(dist):
    rng = np.random.default_rng(1)
    cam = make_camera(dist)
    X = points_in_view(cam, rng)
    pc = cam.world_to_cam(X)
    xy = cam.normalize(cam.project(X))
    np.testing.assert_allclose(xy, pc[:, :2] / pc[:, 2:], atol=1e-12)
    xyd = distort_normalized(xy, cam.dist)
    np.testing.assert_allclose(undistort_normalized(xyd, cam.dist), xy, atol=1e-12)
    # undistort <-> distort pixels
    px = cam.project(X)
    np.testing.assert_allclose(cam.distort_points(cam.undistort_points(px)), px, atol=1e-9)


@pytest.mark.parametrize("dist", DISTS[1:])
def test_undistort_points_vs_cv2(dist):
    rng = np.random.default_rng(2)
    cam = make_camera(dist)
    px = cam.project(points_in_view(cam, rng, 300))
    ours = cam.undistort_points(px)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K,
                              criteria=crit).reshape(-1, 2)
    assert np.abs(ours - ref).max() < 1e-6
    # and ours is the exact inverse of the forward model (cv2's fixed point is not)
    assert np.abs(cam.distort_points(ours) - px).max() < 1e-9


def test_undistort_outside_model_is_nan():
    # strong barrel: the model folds back beyond some radius; no silent wrong answer
    d = np.array([-0.6, 0.0, 0.0, 0.0, 0.0])
    xy = undistort_normalized(np.array([[2.0, 0.0], [0.1, 0.0]]), d)
    assert np.isnan(xy[0]).all()
    np.testing.assert_allclose(distort_normalized(xy[1:], d), [[0.1, 0.0]], atol=1e-12)


@pytest.mark.parametrize("dist", DISTS)
def test_rays_contain_the_point(dist):
    rng = np.random.default_rng(3)
    cam = make_camera(dist)
    X = points_in_view(cam, rng, 200)
    o, d = cam.rays(cam.project(X))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_allclose(o, np.broadcast_to(cam.center_world, o.shape))
    v = X - o
    s = np.sum(v * d, axis=1)
    assert np.all(s > 0)  # in front
    dist_to_ray = np.linalg.norm(v - s[:, None] * d, axis=1)
    assert dist_to_ray.max() < 1e-9
    dc = cam.rays_cam(cam.project(X))
    assert np.all(dc[:, 2] > 0)


def test_projection_matrix_and_centre():
    cam = make_camera(DISTS[1])
    rng = np.random.default_rng(4)
    X = points_in_view(cam, rng, 50)
    h = np.c_[X, np.ones(50)] @ cam.projection_matrix().T
    ideal = h[:, :2] / h[:, 2:]
    np.testing.assert_allclose(ideal, cam.undistort_points(cam.project(X)), atol=1e-7)
    np.testing.assert_allclose(cam.world_to_cam(cam.center_world[None]), 0, atol=1e-9)


def test_in_image():
    cam = make_camera(DISTS[0])
    px = np.array([[-0.5, -0.5], [-0.6, 10], [2591.5, 1919.5], [2591.6, 0], [100, 100]])
    assert cam.in_image(px).tolist() == [True, False, True, False, True]
    assert cam.in_image(px, margin_px=200).tolist() == [False, False, False, False, False]


def test_undistort_image_matches_points():
    cam = Camera("c", 320, 240, np.array([[300.0, 0, 160.2], [0, 300.0, 119.7], [0, 0, 1]]),
                 [-0.25, 0.08, 0.0, 0.0, 0.0])
    raw_centre = np.array([[40.3, 35.8]])  # near a corner: large distortion
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float64)
    img = np.exp(-((xx - raw_centre[0, 0]) ** 2 + (yy - raw_centre[0, 1]) ** 2) / 8.0)
    und = cam.undistort_image(img.astype(np.float32))
    ideal = cam.undistort_points(raw_centre)[0]
    x0, y0 = (int(round(v)) for v in ideal)
    win = und[y0 - 8:y0 + 9, x0 - 8:x0 + 9].astype(np.float64)
    gy, gx = np.mgrid[y0 - 8:y0 + 9, x0 - 8:x0 + 9]
    c = np.array([np.sum(win * gx), np.sum(win * gy)]) / win.sum()
    assert np.linalg.norm(c - ideal) < 0.2
    assert cam._undistort_maps is cam._undistort_maps  # cached
    with pytest.raises(ValueError, match=r"image: expected shape \(240, 320\)"):
        cam.undistort_image(np.zeros((10, 10)))


def test_camera_validation():
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    with pytest.raises(ValueError, match="Camera.name"):
        Camera("bad name", 640, 480, K)
    with pytest.raises(ValueError, match="Camera.width"):
        Camera("c", 0, 480, K)
    with pytest.raises(ValueError, match="Camera.height"):
        Camera("c", 640, 480.5, K)
    with pytest.raises(ValueError, match=r"Camera.K: expected shape \(3, 3\)"):
        Camera("c", 640, 480, np.eye(4))
    with pytest.raises(ValueError, match="focal lengths"):
        Camera("c", 640, 480, np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="upper-triangular"):
        Camera("c", 640, 480, K + np.array([[0, 0, 0], [1.0, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="skew"):
        # cv2.projectPoints / initUndistortRectifyMap ignore skew: it is rejected
        Camera("c", 640, 480, K + np.array([[0, 0.5, 0], [0, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match=r"Camera.dist: expected shape \(5,\)"):
        Camera("c", 640, 480, K, np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        Camera("c", 640, 480, K * np.nan)
    with pytest.raises(ValueError, match="cam_from_world"):
        Camera("c", 640, 480, K, np.zeros(5), np.eye(4))
    c = Camera("c", 640, 480, K, np.zeros((1, 5)))
    assert c.size == (640, 480) and c.focal_px == 800.0
    moved = c.with_pose(Rigid3(np.eye(3), [1.0, 2.0, 3.0]))
    np.testing.assert_allclose(moved.center_world, [-1.0, -2.0, -3.0])
