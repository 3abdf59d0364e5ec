"""Axis flips and ordering conventions (conventions.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from opticnav import conventions as cv
from opticnav.geometry.rigid import Rigid3


def random_rigid(rng) -> Rigid3:
    return Rigid3(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(),
                  rng.uniform(-500, 500, 3))


def test_ras_lps_known_point_and_round_trip():
    lps = np.array([[10.0, 20.0, 30.0]])  # 10 mm left, 20 mm posterior, 30 mm superior
    ras = cv.points_ras_from_lps(lps)
    np.testing.assert_array_equal(ras, [[-10.0, -20.0, 30.0]])
    np.testing.assert_array_equal(cv.points_lps_from_ras(ras), lps)
    np.testing.assert_array_equal(cv.ras_from_lps, np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(cv.ras_from_lps @ lps[0], ras[0])
    with pytest.raises(ValueError):
        cv.ras_from_lps[0, 0] = 1.0  # read-only constant
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        cv.points_ras_from_lps(np.zeros(3))


def test_transform_space_conversion_is_consistent_with_points():
    rng = np.random.default_rng(0)
    for _ in range(10):
        b_from_a = random_rigid(rng)
        x_a_lps = rng.uniform(-100, 100, (5, 3))
        M_ras = cv.convert_transform_space(b_from_a, src="LPS", dst="RAS")
        # mapping then converting == converting then mapping
        x_b_ras = cv.points_ras_from_lps(b_from_a.apply(x_a_lps))
        x_a_ras = cv.points_ras_from_lps(x_a_lps)
        np.testing.assert_allclose(x_a_ras @ M_ras[:3, :3].T + M_ras[:3, 3], x_b_ras, atol=1e-9)
        back = cv.convert_transform_space(M_ras, src="RAS", dst="LPS")
        np.testing.assert_allclose(back, b_from_a.as_matrix(), atol=1e-12)
        # still a proper rotation (a conjugation, not a reflection)
        assert np.linalg.det(M_ras[:3, :3]) > 0
        np.testing.assert_array_equal(cv.convert_transform_space(b_from_a, src="LPS",
                                                                 dst="LPS"),
                                      b_from_a.as_matrix())


def test_igtl_and_slicer_matrices():
    rng = np.random.default_rng(1)
    T = random_rigid(rng)
    M = cv.igtl_matrix(T)  # LPS frames sent as LPS: unchanged
    np.testing.assert_array_equal(M, T.as_matrix())
    M_ras = cv.igtl_matrix(T, frames_space="RAS", send_space="LPS")
    back = cv.rigid_from_igtl_matrix(M_ras, frames_space="RAS", send_space="LPS")
    np.testing.assert_allclose(back.as_matrix(), T.as_matrix(), atol=1e-12)
    S = cv.slicer_matrix(T)
    np.testing.assert_allclose(S[:3, 3], cv.ras_from_lps @ T.t)
    with pytest.raises(ValueError, match="src: expected 'RAS' or 'LPS'"):
        cv.convert_transform_space(T, src="XYZ", dst="RAS")
    with pytest.raises(ValueError, match="last row"):
        cv.igtl_matrix(np.ones((4, 4)))


def test_quaternion_order_vs_scipy():
    rng = np.random.default_rng(2)
    for _ in range(20):
        T = random_rigid(rng)
        q = T.quaternion  # (w, x, y, z)
        r = Rotation.from_quat(cv.quat_xyzw_from_wxyz(q))  # scipy: (x, y, z, w)
        np.testing.assert_allclose(r.as_matrix(), T.R, atol=1e-12)
        q2 = cv.quat_wxyz_from_xyzw(r.as_quat())
        assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-12
    with pytest.raises(ValueError, match=r"q_wxyz: expected shape \(4,\)"):
        cv.quat_xyzw_from_wxyz(np.zeros(3))


def test_pixel_conventions():
    px = np.array([[0.0, 0.0], [12.5, 7.25]])
    np.testing.assert_array_equal(cv.pixels_to_matlab(px), px + 1)
    np.testing.assert_array_equal(cv.pixels_from_matlab(cv.pixels_to_matlab(px)), px)
    np.testing.assert_array_equal(cv.pixels_from_corner_origin([[0.5, 0.5]]), [[0.0, 0.0]])
    np.testing.assert_array_equal(cv.pixels_from_corner_origin(cv.pixels_to_corner_origin(px)),
                                  px)
    # OpenCV samples pixel (0, 0)'s value exactly at coordinate (0, 0): a pixel centre
    img = np.arange(16, dtype=np.float32).reshape(4, 4)
    mx = np.array([[0.0, 1.0]], np.float32)
    my = np.array([[0.0, 2.0]], np.float32)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR)
    np.testing.assert_array_equal(out, [[img[0, 0], img[2, 1]]])


def test_aruco_corners_order_and_axes():
    s = 40.0
    corners = cv.aruco_marker_corners(s)
    assert corners.shape == (4, 3)
    np.testing.assert_array_equal(corners[0], [-20, 20, 0])  # TL: x left, y up
    np.testing.assert_array_equal(corners[2], [20, -20, 0])  # BR
    # OpenCV's detector reports corner 0 at the printed marker's top-left
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    marker = cv2.aruco.generateImageMarker(dictionary, 7, 200)
    img = np.full((400, 400), 255, np.uint8)
    img[100:300, 100:300] = marker
    det = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    found, ids, _ = det.detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [7]
    c = found[0].reshape(4, 2)
    np.testing.assert_allclose(c, [[99.5, 99.5], [299.5, 99.5], [299.5, 299.5], [99.5, 299.5]],
                               atol=1.0)
    # and solvePnP IPPE_SQUARE accepts exactly this object-point order
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    cam_from_marker = Rigid3.from_rodrigues([0.2, -0.3, 0.1], [10.0, -5.0, 400.0])
    img_pts, _ = cv2.projectPoints(corners, cam_from_marker.rvec, cam_from_marker.t, K, None)
    ok, rvec, tvec = cv2.solvePnP(corners, img_pts, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok
    np.testing.assert_allclose(tvec.ravel(), cam_from_marker.t, atol=1e-6)
    np.testing.assert_allclose(rvec.ravel(), cam_from_marker.rvec, atol=1e-6)
    # marker-image axes (y down, z into the face) to the ArUco frame
    np.testing.assert_array_equal(cv.aruco_from_marker_image @ [0, 1, 0], [0, -1, 0])
    with pytest.raises(ValueError, match="size_mm"):
        cv.aruco_marker_corners(0.0)


def test_pose_row_round_trip_and_cv2():
    rng = np.random.default_rng(3)
    for _ in range(10):
        T = random_rigid(rng)
        row = cv.pose_row_from_rigid(T)
        np.testing.assert_allclose(row[:3], T.t)
        R_cv, _ = cv2.Rodrigues(np.array(row[3:]))
        np.testing.assert_allclose(R_cv, T.R, atol=1e-9)
        back = cv.rigid_from_pose_row(*row)
        np.testing.assert_allclose(back.as_matrix(), T.as_matrix(), atol=1e-9)
    with pytest.raises(ValueError, match="world_from_marker"):
        cv.pose_row_from_rigid(np.eye(4))


def test_opengl_flip():
    np.testing.assert_array_equal(cv.opengl_from_opencv @ [0, 0, 1.0], [0, 0, -1.0])
    np.testing.assert_array_equal(cv.opengl_from_opencv @ cv.opencv_from_opengl, np.eye(3))
