"""The calibration board as printed: scale and bowl warp of its corners, ray hits on the
warped surface, and the rendered corners against the projected true ones."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.phantom.aruco_scene import (
    Backdrop,
    Exposure,
    PlanarScene,
    StaticPose,
    render_background,
    render_scene,
)
from opticnav.phantom.checkerboard import Chessboard
from opticnav.phantom.render import SensorOptions


def test_printed_corners_are_scaled_and_warped():
    b = Chessboard(print_scale=1.004, warp_mm=0.5)
    pts = b.object_points()
    nominal = b.nominal_object_points()
    np.testing.assert_allclose(pts[:, :2], nominal[:, :2] * 1.004)
    step = np.linalg.norm(np.diff(pts[:9, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, 25.0 * 1.004)
    outer = [0, 8, 45, 53]  # the four outer inner corners of the 9 x 6 grid
    np.testing.assert_allclose(pts[outer, 2], 0.5)
    c = b.grid_centre_xy
    r2 = np.sum((pts[:, :2] - c) ** 2, axis=1)
    np.testing.assert_allclose(pts[:, 2], 0.5 * r2 / r2[outer[0]])
    assert b.to_json() == Chessboard().to_json()  # board.json keeps the nominal spec
    wavy = Chessboard(waviness_mm=0.1, waviness_seed=9)
    x0, y0, x1, y1 = wavy.bounds_xy()
    g = np.random.default_rng(0)
    xy = np.column_stack([g.uniform(x0, x1, 40000), g.uniform(y0, y1, 40000)])
    assert np.sqrt(np.mean(wavy.surface_z(xy) ** 2)) == pytest.approx(0.1, rel=0.25)
    waves = wavy.truth_json()["waviness_waves"]
    z = sum(w["amp_mm"] * np.cos(w["kx_rad_per_mm"] * xy[:, 0] + w["ky_rad_per_mm"] * xy[:, 1]
                                 + w["phase_rad"]) for w in waves)
    np.testing.assert_allclose(z, wavy.surface_z(xy), atol=1e-12)  # the truth file's model
    t = b.truth_json()
    assert t["print_scale"] == 1.004 and t["warp_mm"] == 0.5
    np.testing.assert_allclose(t["object_points_mm"], pts)


@pytest.mark.parametrize("warp, waviness", [(0.0, 0.0), (0.5, 0.0), (-2.0, 0.0), (0.0, 0.2),
                                            (0.5, 0.1)])
def test_rays_hit_the_warped_surface_where_they_aim(warp, waviness):
    b = Chessboard(warp_mm=warp, waviness_mm=waviness, waviness_seed=4)
    rng = np.random.default_rng(0)
    targets = np.column_stack([rng.uniform(-40, 240, 50), rng.uniform(-40, 160, 50)])
    targets = np.column_stack([targets, b.surface_z(targets)])
    origin = np.array([90.0, 60.0, -600.0])
    dirs = targets - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    s = b.intersect_local(origin, dirs)
    np.testing.assert_allclose(origin + s[:, None] * dirs, targets, atol=1e-9)


def _render_and_detect(board, *, focal_px, rvec, distance_mm, backdrop_mm, sensor, win):
    """Render the board tilted by ``rvec`` with its grid centre ``distance_mm`` in front of
    a 640 x 400 camera: (cam, world_from_board, the true corners projected, the corners
    found by findChessboardCorners + cornerSubPix (win px) in the same order)."""
    K = np.array([[focal_px, 0, 319.5], [0, focal_px, 199.5], [0, 0, 1]])
    cam = Camera("c", 640, 400, K, np.zeros(5), Rigid3.identity())
    R = cv2.Rodrigues(np.array(rvec, dtype=float))[0]
    centre = np.array([*board.grid_centre_xy, 0.0])
    pose = Rigid3(R, np.array([0.0, 0.0, distance_mm]) - R @ centre)  # world_from_board
    backdrop = Backdrop.random(np.random.default_rng(1), depth_mm=backdrop_mm, colour=False,
                               card_bgr=(0.3, 0.3, 0.3))
    scene = PlanarScene(board, StaticPose(pose.R, pose.t), backdrop)
    bg = render_background(cam, scene, supersample=1)
    img = render_scene(cam, scene, Exposure(), background=bg, options=sensor,
                       rng=np.random.default_rng(2))
    ok, corners = cv2.findChessboardCorners(img, (9, 6))
    assert ok
    corners = cv2.cornerSubPix(img, corners, (win, win), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
    found = corners.reshape(-1, 2).astype(float)
    truth = cam.project(pose.apply(board.object_points()))
    if np.linalg.norm(found[0] - truth[0]) > np.linalg.norm(found[0] - truth[-1]):
        found = found[::-1]  # OpenCV may start from the other end
    return cam, pose, truth, found


def _rms_px(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_rendered_corners_are_the_projected_printed_corners():
    # a strongly tilted board, warped 3 mm and printed 2 % large: the true corners project
    # over a pixel away from the nominal flat ones, and the rendered ones follow the truth
    board = Chessboard(print_scale=1.02, warp_mm=3.0)
    cam, pose, truth, found = _render_and_detect(
        board, focal_px=700.0, rvec=(0.75, -0.35, 0.1), distance_mm=480.0,
        backdrop_mm=1000.0, sensor=SensorOptions(supersample=3, read_noise_e=2.0,
                                                 full_well_e=20000.0), win=5)
    flat = cam.project(pose.apply(board.nominal_object_points()))
    unwarped = cam.project(pose.apply(Chessboard(print_scale=1.02).object_points()))
    err_truth, err_flat, err_unwarped = (_rms_px(found, v) for v in (truth, flat, unwarped))
    assert np.max(np.linalg.norm(truth - flat, axis=1)) > 3.0
    assert err_truth < 0.08 and err_flat > 1.0 and err_unwarped > 0.3


def test_print_jitter_moves_the_pattern_and_the_truth_alike():
    # the printer's placement error: the designed corner q is printed at p with
    # p - d(p) = q; d has the asked RMS, no affine part, and the pattern looked up at p is
    # the designed one at p - d(p)
    b = Chessboard(print_jitter_mm=0.06, waviness_seed=3)
    q = b.nominal_object_points()[:, :2]
    p = b.object_points()[:, :2]
    np.testing.assert_allclose(p - b.print_displacement(p), q, atol=1e-12)
    d = p - q
    assert np.sqrt(np.mean(d ** 2)) == pytest.approx(0.06, rel=0.35)
    A = np.column_stack([q, np.ones(len(q))])
    affine = np.linalg.lstsq(A, d, rcond=None)[0]
    assert np.max(np.abs(affine[:2])) < 3e-6  # no scale or shear of the whole print
    assert np.max(np.linalg.norm(d, axis=1)) > 0.08
    # neighbouring corners move nearly independently (correlation length below a square)
    r = np.corrcoef(d[:-1, 0][np.arange(53) % 9 != 8], d[1:, 0][np.arange(53) % 9 != 8])[0, 1]
    assert abs(r) < 0.8
    assert Chessboard().print_displacement(q).tolist() == np.zeros_like(q).tolist()
    t = b.truth_json()
    np.testing.assert_allclose(t["object_points_mm"], b.object_points())
    with pytest.raises(ValueError, match="print_jitter_mm"):
        Chessboard(print_jitter_mm=-0.01)


def test_rendered_corners_follow_the_print_jitter():
    # a large placement error (0.15 mm RMS, ~0.3 px here): the detected corners match the
    # displaced truth, not the nominal corners
    board = Chessboard(print_jitter_mm=0.15, waviness_seed=5)
    cam, pose, truth, found = _render_and_detect(
        board, focal_px=1400.0, rvec=(0.3, -0.2, 0.05), distance_mm=1100.0,
        backdrop_mm=1500.0, sensor=SensorOptions(supersample=4, read_noise_e=1.0,
                                                 full_well_e=40000.0), win=4)
    nominal = cam.project(pose.apply(board.nominal_object_points()))
    rms = {"truth": _rms_px(found, truth), "nominal": _rms_px(found, nominal)}
    shift = _rms_px(truth, nominal)
    print(f"\nprint jitter: corners vs truth {rms['truth']:.3f} px, vs nominal "
          f"{rms['nominal']:.3f} px (truth - nominal {shift:.3f} px)")
    assert shift > 0.2
    assert rms["truth"] < 0.35 * rms["nominal"]
