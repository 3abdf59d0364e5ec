"""The markers phantom: detected ArUco / chessboard corners against the exact truth, the
data contract of its output, trajectory, motion blur, rolling shutter and the CLI."""

from __future__ import annotations

import csv
import json
import time

import cv2
import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import load_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.phantom.aruco_scene import (
    Backdrop,
    Exposure,
    MarkerCard,
    PlanarScene,
    StaticPose,
    aruco_dictionary,
    render_scene,
    render_scene_radiance,
)
from opticnav.phantom.checkerboard import Chessboard
from opticnav.phantom.markers import (
    MarkersPhantomOptions,
    SquareTrajectory,
    make_markers_phantom,
)
from opticnav.phantom.render import SensorOptions, render_radiance

# supersampling of the static backdrop only (and of the board); the marker's window keeps the
# default object_supersample = 6
FAST_SENSOR = SensorOptions(supersample=1)


def detector(dictionary="DICT_4X4_50"):
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), p)


def detect_marker(img, marker_id, dictionary="DICT_4X4_50"):
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    corners, ids, _ = detector(dictionary).detectMarkers(grey)
    if ids is None or marker_id not in ids.ravel():
        return None
    return corners[list(ids.ravel()).index(marker_id)].reshape(4, 2).astype(float)


def quad_centre(q):
    """Intersection of the quad's diagonals (the image of the marker centre)."""
    a, c = np.append(q[0], 1), np.append(q[2], 1)
    b, d = np.append(q[1], 1), np.append(q[3], 1)
    p = np.cross(np.cross(a, c), np.cross(b, d))
    return p[:2] / p[2]


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def aruco_errors(ph):
    """Corner errors (px) and centre errors (px) of every view of a phantom's capture."""
    corner_err, centre_err, missed = [], [], 0
    model = ph.card.corners_mm()
    for i, pose in enumerate(ph.world_from_marker):
        for cam in ph.rig.cameras:
            img = cv2.imread(str(ph.out_dir / "capture" / "frames" / f"{i:06d}" /
                                 f"{cam.name}.png"), cv2.IMREAD_UNCHANGED)
            q = detect_marker(img, ph.options.marker_id, ph.options.dictionary)
            if q is None:
                missed += 1
                continue
            truth = cam.project(pose.apply(model))
            corner_err += list(np.linalg.norm(q - truth, axis=1))
            centre = cam.project(pose.t[None])[0]
            centre_err.append(float(np.linalg.norm(quad_centre(q) - centre)))
    return np.array(corner_err), np.array(centre_err), missed


def chessboard_errors(ph, method):
    """Corner errors (px) of every calibration view, and the number of views missed."""
    board = Chessboard()
    errs, missed = [], 0
    for k, pose in enumerate(ph.world_from_board):
        truth_w = pose.apply(board.object_points())
        for cam in ph.rig.cameras:
            img = cv2.imread(str(ph.out_dir / "calib" / "frames" / f"{k:06d}" /
                                 f"{cam.name}.png"), cv2.IMREAD_GRAYSCALE)
            if method == "sb":
                ok, c = cv2.findChessboardCornersSB(img, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
            else:
                ok, c = cv2.findChessboardCorners(img, (9, 6))
                if ok:
                    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
                    c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1), crit)
            if not ok:
                missed += 1
                continue
            c = c.reshape(-1, 2).astype(float)
            truth = cam.project(truth_w)
            e = min((np.linalg.norm(c - truth, axis=1), np.linalg.norm(c[::-1] - truth, axis=1)),
                    key=np.mean)  # the detector may start from either end
            errs += list(e)
    return np.array(errs), missed


# -- phantoms shared by the tests ---------------------------------------------------------

@pytest.fixture(scope="module")
def square_small(tmp_path_factory):
    out = tmp_path_factory.mktemp("square") / "ph"
    return make_markers_phantom(out, seed=21, render_scale=0.5, n_frames=4, calib_views=4,
                                workers=2)


@pytest.fixture(scope="module")
def accuracy_phantoms(tmp_path_factory):
    """Two more seeds, both trajectories and two marker sizes, at 0.75 scale."""
    phs = []
    for seed, kind, mm in ((31, "square", 30.0), (32, "circle", 25.0)):
        out = tmp_path_factory.mktemp(f"acc{seed}") / "ph"
        phs.append(make_markers_phantom(out, seed=seed, render_scale=0.75, n_frames=2,
                                        calib_views=0, trajectory=kind, marker_mm=mm,
                                        sensor=FAST_SENSOR, workers=1))
    return phs


# -- accuracy against the truth -------------------------------------------------------------

def test_aruco_corners_match_projected_truth(accuracy_phantoms, square_small):
    errs, centres, missed = [], [], 0
    for ph in accuracy_phantoms:
        e, c, m = aruco_errors(ph)
        errs.append(e)
        centres.append(c)
        missed += m
    errs, centres = np.concatenate(errs), np.concatenate(centres)
    print(f"\nArUco corners (0.75 scale, {len(errs)} corners): median {np.median(errs):.3f} px,"
          f" p90 {np.percentile(errs, 90):.3f}, max {errs.max():.3f}; centre median "
          f"{np.median(centres):.3f} px")
    assert missed == 0
    assert len(errs) == 4 * 2 * 2 * len(accuracy_phantoms)
    assert np.median(errs) < 0.3
    assert errs.max() < 0.8
    # the truth is consistent: the projected centre is the centre of the detected quad
    assert np.median(centres) < 0.15 and centres.max() < 0.4
    e, c, m = aruco_errors(square_small)  # half scale (marker ~35 px): still detected
    assert m == 0 and np.median(e) < 0.4 and np.median(c) < 0.2


def test_rendered_ink_area_is_exact():
    """Detector-free check of the texture: the ink area equals the projected black cells."""
    f, z = 700.0, 600.0
    cam = Camera("c", 160, 120, np.array([[f, 0, 79.5], [0, f, 59.5], [0, 0, 1]]))
    card = MarkerCard(marker_id=7, quiet_cells=3.0)
    R = np.diag([1.0, -1.0, -1.0])  # facing the camera, x right, y up
    rng = np.random.default_rng(0)
    backdrop = Backdrop.random(rng, depth_mm=1000, colour=False, card_bgr=card.card_bgr)
    for shift in ((0.0, 0.0), (0.37, -0.21), (-1.13, 0.66)):
        scene = PlanarScene(card, StaticPose(R, np.array([*shift, z])), backdrop)
        rad = render_scene_radiance(cam, scene, Exposure(), background=np.zeros((120, 160)),
                                    supersample=8)
        paper = card.paper_bgr @ np.array([0.114, 0.587, 0.299])
        ink = card.ink_bgr @ np.array([0.114, 0.587, 0.299])
        irr = scene.lighting.irradiance(R[:, 2])
        half_px = card.paper_half_mm * f / z - 1.5
        c = cam.project(np.array([[*shift, z]]))[0]
        box = rad[int(c[1] - half_px):int(c[1] + half_px), int(c[0] - half_px):int(c[0] + half_px)]
        black_px = np.sum((paper * irr - box) / ((paper - ink) * irr))
        expected = np.sum(~card.cells) * (card.cell_mm * f / z) ** 2
        assert black_px == pytest.approx(expected, rel=2e-3)


def test_chessboard_corners_match_projected_truth(square_small):
    errs, missed = chessboard_errors(square_small, "classic")
    sb, sb_missed = chessboard_errors(square_small, "sb")
    print(f"\nchessboard corners (0.5 scale, views tilted up to 42 deg): findChessboardCorners"
          f" + cornerSubPix median {np.median(errs):.3f} px, p95 {np.percentile(errs, 95):.3f},"
          f" max {errs.max():.3f}; findChessboardCornersSB median {np.median(sb):.3f}, p95 "
          f"{np.percentile(sb, 95):.3f} ({sb_missed} of 8 views missed)")
    assert missed == 0 and len(errs) == 54 * 2 * 4
    assert np.median(errs) < 0.1
    assert np.percentile(errs, 95) < 0.25
    assert sb_missed <= 2 and np.median(sb) < 0.15


def test_calibration_views_cover_image_and_tilt(square_small):
    ph = square_small
    tilts = [np.degrees(np.arccos(abs(p.R[2, 2]))) for p in ph.world_from_board]
    assert max(tilts) > 25
    cam = ph.rig["left"]
    centres = np.array([cam.project(p.apply(Chessboard().object_points()))[26]
                        for p in ph.world_from_board])
    assert np.ptp(centres[:, 0]) > 0.2 * cam.width  # spread over the image


def test_default_1080p_frame_pair(tmp_path):
    t0 = time.perf_counter()
    ph = make_markers_phantom(tmp_path / "ph", seed=41, n_frames=2, calib_views=0,
                              sensor=FAST_SENSOR, workers=2)
    total = time.perf_counter() - t0
    rig = load_rig(tmp_path / "ph" / "capture" / "rig.yaml")
    assert [c.size for c in rig.cameras] == [(1920, 1080), (1920, 1080)]
    left, right = rig.cameras
    assert 1350 < left.K[0, 0] < 1450 and abs(left.K[0, 2] - 959.5) < 25
    assert rig.baseline_mm("left", "right") == pytest.approx(123.0, abs=3)
    assert 1.0 < rig.convergence_deg("left", "right") < 5.0
    e, c, m = aruco_errors(ph)
    print(f"\n1080p: corners median {np.median(e):.3f} px; background "
          f"{ph.seconds['background_per_camera']:.1f} s per camera, then "
          f"{2 * ph.seconds['capture_image_mean']:.2f} s per stereo frame; total {total:.1f} s")
    assert m == 0 and np.median(e) < 0.3 and np.median(c) < 0.15


# -- contract ---------------------------------------------------------------------------

def test_outputs_follow_the_contract(square_small):
    ph = square_small
    out = ph.out_dir
    rig = load_rig(out / "capture" / "rig.yaml")
    true = load_rig(out / "gt" / "rig_true.yaml")
    assert rig.names == true.names == ["left", "right"]
    for a, b, c in zip(rig.cameras, true.cameras, ph.rig.cameras):
        assert a.size == b.size == c.size
        for x, y in ((a, b), (a, c)):
            np.testing.assert_allclose(x.K, y.K, rtol=1e-12)
            np.testing.assert_allclose(x.dist, y.dist, atol=1e-15)
            np.testing.assert_allclose(x.cam_from_world.as_matrix(), y.cam_from_world.as_matrix(),
                                       atol=1e-12)
    np.testing.assert_allclose(rig["left"].cam_from_world.as_matrix(), np.eye(4), atol=1e-15)
    header, rows = read_csv(out / "gt" / "poses.csv")
    assert header[:8] == ["frame", "marker_id", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz"]
    assert [int(r[0]) for r in rows] == list(range(4))
    for r, pose in zip(rows, ph.world_from_marker):
        np.testing.assert_allclose([float(v) for v in r[2:5]], pose.t, rtol=1e-15)
        p = Rigid3.from_rodrigues([float(v) for v in r[5:8]], np.zeros(3))
        np.testing.assert_allclose(p.R, pose.R, atol=1e-12)
    frames = sorted(p.name for p in (out / "capture" / "frames").iterdir())
    assert frames == [f"{i:06d}" for i in range(4)]
    for name in frames:
        for cam in rig.cameras:
            img = cv2.imread(str(out / "capture" / "frames" / name / f"{cam.name}.png"),
                             cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint8 and img.shape == (cam.height, cam.width)
    assert json.loads((out / "calib" / "board.json").read_text()) == {
        "type": "chessboard", "inner_corners": [9, 6], "square_mm": 25.0}
    assert not (out / "calib" / "rig.yaml").exists()
    assert len(list((out / "calib" / "frames").iterdir())) == 4
    header, rows = read_csv(out / "gt" / "calib_poses.csv")
    assert header == ["frame", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz"] and len(rows) == 4
    header, rows = read_csv(out / "gt" / "corners_px.csv")
    assert header == ["frame", "camera", "marker_id", "corner", "u_px", "v_px"]
    assert len(rows) == 4 * 2 * 4
    assert not list(out.glob(".background*"))


def test_square_trajectory_speed_and_geometry(square_small):
    ph = square_small
    tj = json.loads((ph.out_dir / "gt" / "trajectory.json").read_text())
    assert tj["kind"] == "square" and tj["path"] == "ABCDACDBA"
    c = np.array(tj["corners_mm"])
    sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
    np.testing.assert_allclose(sides, 100.0, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(c[0] - c[2]), 100 * np.sqrt(2), rtol=1e-9)
    assert 580 < c.mean(axis=0)[2] < 620  # at the default 600 mm
    normal = np.array(tj["normal"])
    assert np.degrees(np.arccos(-normal[2])) < 15  # facing the cameras
    # whole loop at 30 fps: 20 mm/s, on the sides and diagonals, visiting every corner
    traj = ph.trajectory
    assert isinstance(traj, SquareTrajectory)
    n = int(traj.length_mm / 20.0 * 30.0) + 1
    R, t = traj.pose_at(np.arange(n) / 30.0)
    step = np.linalg.norm(np.diff(t, axis=0), axis=1) * 30.0
    assert np.median(step) == pytest.approx(20.0, rel=1e-9) and step.max() <= 20.0 + 1e-9
    assert np.mean(np.abs(step - 20.0) < 1e-9) > 0.98  # only frames across a corner cut it
    segs = [(c[a], c[b]) for a, b in ((0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3))]

    def dist(p, a, b):
        f = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(p - (a + f[:, None] * (b - a)), axis=1)

    d = np.array([dist(t, a, b) for a, b in segs])
    assert d.min(axis=0).max() < 1e-9
    assert np.all((d < 1e-6).sum(axis=1) > 50)  # every side and diagonal is travelled
    np.testing.assert_allclose(R, np.broadcast_to(R[0], R.shape), atol=0)
    # the written poses are the trajectory at the documented time (mid-exposure)
    header, rows = read_csv(ph.out_dir / "gt" / "poses.csv")
    t_s = np.array([float(r[header.index("t_s")]) for r in rows])
    np.testing.assert_allclose(t_s, np.arange(4) / 30.0 + 0.005, atol=1e-12)


def test_circle_changes_orientation(accuracy_phantoms):
    ph = accuracy_phantoms[1]
    traj = ph.trajectory
    times = np.linspace(0, 2 * np.pi * traj.radius_mm / traj.speed_mm_s, 200)
    R, t = traj.pose_at(times)
    r = np.linalg.norm(t - traj.centre_mm, axis=1)
    np.testing.assert_allclose(r, traj.radius_mm, rtol=1e-12)
    assert np.ptp(t[:, 2]) > traj.radius_mm  # inclined: depth changes
    tilt = np.degrees(np.arccos(np.clip(R[:, :, 2] @ R[0, :, 2], -1, 1)))
    assert tilt.max() > 15


# -- exposure and rolling shutter -------------------------------------------------------

@pytest.fixture(scope="module")
def moving_scene():
    """A marker crossing a small pinhole view at 300 mm/s, near the top of the image."""
    f, z = 700.0, 600.0
    cam = Camera("c", 480, 270, np.array([[f, 0, 239.5], [0, f, 134.5], [0, 0, 1]]))
    card = MarkerCard(marker_id=3)
    rng = np.random.default_rng(5)
    backdrop = Backdrop.random(rng, depth_mm=1000, colour=False, card_bgr=card.card_bgr)
    R = np.diag([1.0, -1.0, -1.0])

    class Linear:
        def pose_at(self, times_s):
            times_s = np.atleast_1d(times_s)
            t = np.array([-30.0, -70.0, z]) + np.outer(times_s, [300.0, 0, 0])
            return np.broadcast_to(R, (len(times_s), 3, 3)).copy(), t

    scene = PlanarScene(card, Linear(), backdrop)
    bg = render_radiance(cam, scene.shade_static, supersample=3)
    return cam, card, scene, bg


def test_motion_blur_blurs_and_still_detects(moving_scene):
    cam, card, scene, bg = moving_scene
    sharp = render_scene_radiance(cam, scene, Exposure(0.1, 0, 0.0, 1), background=bg,
                                  supersample=6)
    blurred = render_scene_radiance(cam, scene, Exposure(0.1 - 0.005, 0, 0.010, 12),
                                    background=bg, supersample=6)
    x0, y0, x1, y1 = scene.window(cam, Exposure(0.1 - 0.005, 0, 0.010, 12))

    def energy(img, axis):  # edge energy in the marker's window
        return np.sum(np.diff(img[y0:y1, x0:x1], axis=axis) ** 2)

    # 3 mm = 3.5 px of horizontal motion during the exposure: vertical edges are smeared,
    # horizontal ones much less
    assert energy(blurred, 1) < 0.5 * energy(sharp, 1)
    assert energy(blurred, 0) > 0.7 * energy(sharp, 0)
    img = render_scene(cam, scene, Exposure(0.1 - 0.005, 0, 0.010, 12), background=bg,
                       options=SensorOptions(), rng=np.random.default_rng(1), supersample=6)
    q = detect_marker(img, 3)
    assert q is not None
    R, t = scene.motion.pose_at(np.array([0.1]))  # mid-exposure
    centre = cam.project(t)[0]
    assert np.linalg.norm(quad_centre(q) - centre) < 0.5


def test_rolling_shutter_rows_see_their_own_time(moving_scene):
    cam, card, scene, bg = moving_scene
    line_s = 60e-6
    exposure = Exposure(0.1, line_s, 0.0, 1)
    img = render_scene(cam, scene, exposure, background=bg, options=SensorOptions(),
                       rng=np.random.default_rng(2), supersample=6)
    q = detect_marker(img, 3)
    assert q is not None
    model = card.corners_mm()

    def project_at(time_s, k):
        R, t = scene.motion.pose_at(np.array([time_s]))
        return cam.project(Rigid3(R[0], t[0]).apply(model[k:k + 1]))[0]

    mid = exposure.row_mid_s((cam.height - 1) / 2)
    naive = np.array([project_at(mid, k) for k in range(4)])
    rolling = naive.copy()
    for _ in range(5):  # each corner is seen when its own row is exposed
        rolling = np.array([project_at(exposure.row_mid_s(rolling[k, 1]), k) for k in range(4)])
    e_naive = np.linalg.norm(q - naive, axis=1)
    e_rolling = np.linalg.norm(q - rolling, axis=1)
    assert np.median(e_naive) > 1.0
    assert np.median(e_rolling) < 0.35
    # top and bottom rows seen at different times: the marker is sheared
    assert abs((rolling[3, 0] - rolling[0, 0]) - (naive[3, 0] - naive[0, 0])) > 0.5


def test_window_render_equals_full_render():
    """Re-ray-casting only the object's window is exact (same rays, static backdrop)."""
    K = np.array([[300.0, 0, 121.3], [0, 301.0, 66.2], [0, 0, 1]])
    cam = Camera("c", 240, 135, K, np.array([0.08, -0.05, 0.001, -0.0008, 0.01]))
    card = MarkerCard(marker_mm=40)
    rng = np.random.default_rng(9)
    backdrop = Backdrop.random(rng, depth_mm=1000, colour=True, card_bgr=(0.2, 0.5, 0.3))
    R = Rigid3.from_rodrigues([np.pi * 0.9, 0.3, 0.1], np.zeros(3)).R

    class Moving:
        def pose_at(self, times_s):
            times_s = np.atleast_1d(times_s)
            t = np.array([20.0, 10.0, 600.0]) + np.outer(times_s, [400.0, 200.0, 0])
            return np.broadcast_to(R, (len(times_s), 3, 3)).copy(), t

    scene = PlanarScene(card, Moving(), backdrop, colour=True)
    exposure = Exposure(0.0, 40e-6, 0.008, 4)
    bg = render_radiance(cam, scene.shade_static, supersample=3)
    windowed = render_scene_radiance(cam, scene, exposure, background=bg, supersample=3)
    full = render_radiance(cam, scene.shader(exposure), supersample=3)
    assert windowed.shape == (135, 240, 3)
    np.testing.assert_allclose(windowed, full, atol=1e-6)
    assert np.abs(windowed - bg).max() > 0.3  # the marker is in the picture


# -- colour, options, determinism, CLI ------------------------------------------------------

def test_colour_scene(tmp_path):
    ph = make_markers_phantom(tmp_path / "ph", seed=51, render_scale=0.5, n_frames=1,
                              calib_views=0, colour=True, sensor=FAST_SENSOR, workers=1)
    img = cv2.imread(str(tmp_path / "ph" / "capture" / "frames" / "000000" / "left.png"),
                     cv2.IMREAD_UNCHANGED)
    assert img.shape == (ph.rig["left"].height, ph.rig["left"].width, 3)
    e, c, m = aruco_errors(ph)  # half scale: marker ~35 px
    assert m == 0 and np.median(e) < 0.45
    # the card differs from the clutter in hue, not in brightness
    card_hsv = cv2.cvtColor(np.uint8([[np.array(ph.card.card_bgr) * 255]]), cv2.COLOR_BGR2HSV)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).reshape(-1, 3).astype(int)
    sat = hsv[:, 1] > 80
    dh = np.abs(hsv[sat, 0] - int(card_hsv[0, 0, 0]))
    dh = np.minimum(dh, 180 - dh)
    assert np.mean(dh > 20) > 0.5  # most saturated pixels (clutter) have another hue


def test_options_are_validated():
    for bad in ({"marker_mm": 10}, {"marker_mm": 45}, {"distance_mm": 800},
                {"trajectory": "zigzag"}, {"n_frames": 0}, {"exposure_ms": -1},
                {"exposure_ms": 40}, {"dictionary": "DICT_NOPE"}, {"marker_id": 50},
                {"calib_views": 2}, {"render_scale": 0}, {"line_time_us": 30,
                                                         "exposure_ms": 20}):
        with pytest.raises(ValueError, match="MarkersPhantomOptions"):
            MarkersPhantomOptions(**bad)
    o = MarkersPhantomOptions(marker_mm=20, marker_id=49, trajectory="circle")
    assert o.n_time_samples >= 2 and MarkersPhantomOptions(exposure_ms=0).n_time_samples == 1
    with pytest.raises(Exception):  # noqa: B017 - frozen
        o.marker_mm = 30


def test_cli_writes_atomically_and_is_deterministic(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["phantom", "markers", str(out), "--seed", "7", "--frames", "2", "--calib-views", "0",
            "--render-scale", "0.2", "--exposure-ms", "5", "--trajectory", "circle"]
    assert main([*args, "--workers", "2"]) == 0
    assert (out / "capture" / "rig.yaml").is_file() and (out / "gt" / "poses.csv").is_file()
    assert main(args) == 2  # not empty
    assert "not empty" in capsys.readouterr().err
    assert main([*args, "--force", "--workers", "1"]) == 0
    ref = make_markers_phantom(tmp_path / "lib", seed=7, n_frames=2, calib_views=0,
                               render_scale=0.2, exposure_ms=5, trajectory="circle", workers=1)
    for name in ("000000/left.png", "000001/right.png"):
        a = cv2.imread(str(out / "capture" / "frames" / name), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(ref.out_dir / "capture" / "frames" / name), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(a, b)  # same seed, any number of workers
    bad = tmp_path / "bad"
    assert main(["phantom", "markers", str(bad), "--seed", "1", "--marker-mm", "80"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib", "out"]  # nothing half-written
    assert "marker_mm" in capsys.readouterr().err


def test_cli_skin_is_wired(tmp_path, capsys):
    rc = main(["phantom", "skin", str(tmp_path / "s"), "--seed", "1", "--set", "nonsense=1"])
    assert rc == 2  # reaches the skin phantom, which rejects the unknown option
    assert capsys.readouterr().err.strip()
    assert not (tmp_path / "s").exists() and not list(tmp_path.iterdir())
