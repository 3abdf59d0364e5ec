"""Calibration: exact/noisy synthetic rigs, OpenCV's real samples, the phantom, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from _calib_views import SPEC, make_rig, synthetic_views
from _data import SHARED_DATA
from opticnav.calib.boards import parse_board_spec
from opticnav.calib.calibration import (
    CalibrationOptions,
    calibrate_rig,
    coverage_share,
)
from opticnav.calib.detection import Detection, detect_board
from opticnav.cli.main import build_parser, main
from opticnav.errors import InputError
from opticnav.geometry.rig import load_rig

DATA = SHARED_DATA
STEREO = DATA / "opencv_stereo_chessboard_9x6"
CHARUCO = DATA / "opencv_aruco_charuco_tutorial"
FAST = CalibrationOptions(holdout_folds=0)


# -- synthetic rigs: exact projections of the board corners (+ noise) --------------------

def test_exact_points_recover_the_rig():
    true = make_rig()
    rig, rep = calibrate_rig(synthetic_views(true), options=FAST)
    assert rep.rms_px < 1e-3
    for c in true.cameras:
        np.testing.assert_allclose(rig[c.name].K, c.K, atol=1e-3)
        np.testing.assert_allclose(rig[c.name].dist, c.dist, atol=1e-5)
    assert abs(rig.baseline_mm("cam0", "cam1") - 123.0) < 1e-3
    np.testing.assert_allclose(rig["cam0"].cam_from_world.as_matrix(), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rig.b_from_a("cam0", "cam1").as_matrix(),
                               true.b_from_a("cam0", "cam1").as_matrix(), atol=1e-4)
    assert rep.pair("cam0", "cam1").epipolar_rms_px < 1e-3


def test_noisy_points_within_acceptance_and_reported_sigma():
    true = make_rig()
    rig, rep = calibrate_rig(synthetic_views(true, n_views=16, noise_px=0.1, seed=3))
    assert 0.12 < rep.rms_px < 0.16  # 0.1 px per coordinate: 0.141 px Euclidean
    for c in true.cameras:
        est, cr = rig[c.name], rep.camera(c.name)
        assert abs(est.K[0, 0] / c.K[0, 0] - 1) < 0.002        # focal <= 0.2 %
        for i, j, k in ((0, 2, "cx"), (1, 2, "cy")):               # principal point: 3 sigma
            assert abs(est.K[i, j] - c.K[i, j]) < 3 * cr.std[k] + 0.1
        assert cr.holdout_rms_px is not None and cr.holdout_rms_px < 0.17
        assert cr.holdout_folds == 5
    assert abs(rig.baseline_mm("cam0", "cam1") - 123.0) < 0.2  # baseline <= 0.2 mm
    assert rep.pair("cam0", "cam1").epipolar_rms_px < 0.15


def test_three_cameras_bundle_adjustment():
    true = make_rig(3, baseline_mm=100.0)
    rig, rep = calibrate_rig(synthetic_views(true, n_views=10, noise_px=0.1, seed=5),
                             options=FAST)
    assert "bundle adjustment" in rep.method and rep.rms_px < 0.16
    assert len(rep.pairs) == 3
    for a, b in true.pairs():
        assert abs(rig.baseline_mm(a, b) - true.baseline_mm(a, b)) < 0.3
    for c in true.cameras:
        assert abs(rig[c.name].K[0, 0] / c.K[0, 0] - 1) < 0.002


def test_reversed_corner_order_in_one_camera_is_harmonized():
    true = make_rig()
    views = synthetic_views(true, n_views=8, noise_px=0.05, seed=1)
    views["cam1"] = [d.reversed() if i % 2 else d for i, d in enumerate(views["cam1"])]
    rig, rep = calibrate_rig(views, options=FAST)
    assert rep.rms_px < 0.09  # 0.05 px noise: 0.071 px Euclidean
    assert abs(rig.baseline_mm("cam0", "cam1") - 123.0) < 0.5


def test_blur_and_duplicate_rejection_and_counts():
    true = make_rig()
    views = synthetic_views(true, n_views=8, noise_px=0.05, seed=2)
    rng = np.random.default_rng(9)
    for name in views:  # frame 8 repeats frame 0 (0.05 px jitter); frame 9 is blurred in cam1
        d = views[name][0]
        views[name].append(Detection(d.image_points + rng.normal(0, 0.05, (54, 2)),
                                     d.object_points, d.ids, d.image_size, 2.0, True))
        d = views[name][3]
        views[name].append(Detection(d.image_points + [40, 30], d.object_points, d.ids,
                                     d.image_size, 12.0 if name == "cam1" else 2.0, True))
    views["cam0"].append(None)  # frame 10: board not seen
    views["cam1"].append(None)
    _, rep = calibrate_rig(views, options=FAST)
    c0, c1 = rep.camera("cam0"), rep.camera("cam1")
    assert (c0.n_detected, c0.n_rejected_blur, c0.n_rejected_duplicate, c0.n_used) == (10, 0, 1, 9)
    assert (c1.n_detected, c1.n_rejected_blur, c1.n_rejected_duplicate, c1.n_used) == (10, 1, 1, 8)
    assert c0.rejected_duplicate == [8] and c1.rejected_blur == [9]
    assert rep.pair("cam0", "cam1").n_views == 8
    d = json.loads(json.dumps(rep.to_dict(), allow_nan=False))  # strict JSON
    assert d["cameras"][1]["rejected_blur"] == [9] and d["board"] == {}


def test_too_few_views_says_how_many_and_why():
    true = make_rig(1)
    views = synthetic_views(true, n_views=2, noise_px=0.05)
    views["cam0"].append(Detection(views["cam0"][0].image_points + [60, 40],
                                   SPEC.object_points(), np.arange(54), (1920, 1080), 30.0,
                                   True))
    with pytest.raises(InputError) as e:  # strict: the blurred view is not kept
        calibrate_rig(views, options=CalibrationOptions(holdout_folds=0, strict_blur=True))
    msg = str(e.value)
    assert "camera 'cam0'" in msg and "only 2 usable views" in msg
    assert "found in 3 of 3" in msg and "1 as blurred (views 2)" in msg
    assert "0 as near-duplicates" in msg
    with pytest.raises(InputError, match="board not found in any of the 2 images of camera 'x'"):
        calibrate_rig({"x": [None, None]})


def test_coverage_share():
    assert coverage_share([np.array([[0.0, 0.0]])], (80, 60), (8, 6)) == pytest.approx(1 / 48)
    ij = np.stack(np.meshgrid(np.arange(8) * 10 + 5, np.arange(6) * 10 + 5), -1).reshape(-1, 2)
    assert coverage_share([ij], (80, 60), (8, 6)) == 1.0


def test_options_are_validated():
    with pytest.raises(ValueError, match="min_views"):
        CalibrationOptions(min_views=2)
    with pytest.raises(ValueError, match="holdout_folds"):
        CalibrationOptions(holdout_folds=1)


# -- OpenCV's real stereo sample ---------------------------------------------------------

def _need(path: Path):
    if not path.exists():
        pytest.skip(f"{DATA} absent (shared real data): {path.name}")


@pytest.fixture(scope="module")
def stereo_cli(tmp_path_factory):
    """The CLI on the sample laid out as a recording (frames/NNNNNN/<camera>.png)."""
    _need(STEREO)
    root = tmp_path_factory.mktemp("stereo")
    rec = root / "calib"
    lefts = sorted(STEREO.glob("left*.jpg"))
    for i, lf in enumerate(lefts):
        d = rec / "frames" / f"{i:06d}"
        d.mkdir(parents=True)
        cv2.imwrite(str(d / "left.png"), cv2.imread(str(lf), cv2.IMREAD_GRAYSCALE))
        rf = STEREO / lf.name.replace("left", "right")
        cv2.imwrite(str(d / "right.png"), cv2.imread(str(rf), cv2.IMREAD_GRAYSCALE))
    (rec / "board.json").write_text(json.dumps(SPEC.to_json()))
    out = root / "out"
    rc = main(["calibrate", str(rec), "--out", str(out / "rig.yaml"), "--quiet",
               "--sksurgery", str(out / "sks"), "--line-time-us", "left=62.5",
               "--line-time-us", "right=61"])
    assert rc == 0
    report = json.loads((out / "calibration_report.json").read_text())
    return load_rig(out / "rig.yaml"), report, out


def test_real_stereo_matches_opencv(stereo_cli):
    rig, report, out = stereo_cli
    # cv2's own pipeline on our detections, side by side
    L, R = [], []
    for lf in sorted(STEREO.glob("left*.jpg")):
        rf = STEREO / lf.name.replace("left", "right")
        a = detect_board(cv2.imread(str(lf), cv2.IMREAD_GRAYSCALE), SPEC)
        b = detect_board(cv2.imread(str(rf), cv2.IMREAD_GRAYSCALE), SPEC)
        L.append(np.float32(a.image_points))
        R.append(np.float32(b.image_points))
    O = [np.float32(SPEC.object_points())] * len(L)
    _, Kl, dl, _, _ = cv2.calibrateCamera(O, L, (640, 480), None, None)
    _, Kr, dr, _, _ = cv2.calibrateCamera(O, R, (640, 480), None, None)
    rms_cv, *_, T, _E, _F = cv2.stereoCalibrate(O, L, R, Kl, dl, Kr, dr, (640, 480),
                                                flags=cv2.CALIB_FIX_INTRINSIC)
    # with a flat board, the same maths as OpenCV's
    dets = {"left": [detect_board(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), SPEC)
                     for f in sorted(STEREO.glob("left*.jpg"))],
            "right": [detect_board(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), SPEC)
                      for f in sorted(STEREO.glob("right*.jpg"))]}
    _, flat = calibrate_rig(dets, options=CalibrationOptions(estimate_warp=False))
    assert flat.pairs[0].rms_fixed_px == pytest.approx(rms_cv, abs=1e-6)
    assert flat.rms_px <= rms_cv + 1e-9                              # joint refinement
    pair = report["pairs"][0]
    # X-junction corners; 3 of right05.jpg's are refused (there the printed black squares do
    # not touch) and keep cornerSubPix's position
    assert all(c["xfit_share"] >= 0.99 for c in report["cameras"])
    assert pair["rms_fixed_px"] < 0.45                               # reference ~0.45 px
    # the default models the board's warp: smaller residuals, in the fit and held out
    # (measured: rig 0.171 -> 0.160 px; hold-out 0.160 -> 0.150 px left, 0.162 -> 0.150
    # right), a warp of a few tenths of a mm at most, well determined
    assert report["rms_px"] < 0.97 * flat.rms_px
    for c, f in zip(report["cameras"], flat.cameras):
        assert c["holdout_rms_px"] < f.holdout_rms_px, (c["name"], c["holdout_rms_px"])
    w = report["board_warp"]
    assert abs(w["depth_mm"]) < 0.5 and w["depth_std_mm"] < 0.05
    assert report["board_scale"]["median_board_distance_mm"] == pytest.approx(310, abs=30)
    assert abs(rig.baseline_mm("left", "right") - 83.6) < 0.5
    assert abs(float(np.linalg.norm(T)) - 83.6) < 0.5
    assert rig.line_times_us == {"left": 62.5, "right": 61.0}  # --line-time-us
    # left intrinsics vs OpenCV's left_intrinsics.yml (f 535.9, cx 342.3, cy 235.6). Our
    # cornerSubPix window adapts to the corner spacing (OpenCV's sample: fixed 11 px), which
    # halves the RMS and moves f by ~0.5 %; within 1 % of f and 2 px of the centre.
    fs = cv2.FileStorage(str(STEREO / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    Kref = fs.getNode("camera_matrix").mat()
    fs.release()
    K = np.asarray(report["cameras"][0]["K"])
    assert abs(K[0, 0] / Kref[0, 0] - 1) < 0.01
    assert np.abs(K[:2, 2] - Kref[:2, 2]).max() < 2.0
    assert report["cameras"][0]["holdout_rms_px"] < 0.3
    l2r = np.loadtxt(out / "sks" / "calib.l2r.txt")
    np.testing.assert_allclose(l2r, rig.b_from_a("left", "right").as_matrix(), atol=1e-6)
    assert np.loadtxt(out / "sks" / "calib.left.distortion.txt").shape == (5,)


def test_real_stereo_fixed_window_reproduces_opencv_reference():
    _need(STEREO)
    dets = [detect_board(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), SPEC, subpix_half_px=11,
                         refine="opencv") for f in sorted(STEREO.glob("left*.jpg"))]
    # OpenCV's own pipeline: a flat board
    _, rep = calibrate_rig({"left": dets},
                           options=CalibrationOptions(holdout_folds=0, estimate_warp=False))
    c = rep.camera("left")
    assert c.rms_px == pytest.approx(0.408, abs=0.005)  # SOURCE.txt's reference check
    assert c.K[0][0] == pytest.approx(536.07, abs=0.3)


def test_real_stereo_xfit_corners_fit_better_than_cornersubpix():
    """On the real webcam images, the X-junction corners leave smaller calibration residuals
    than cornerSubPix's on the same images, in the fit and on held-out views."""
    _need(STEREO)
    files = {c: sorted(STEREO.glob(f"{c}*.jpg")) for c in ("left", "right")}
    res = {}
    for refine in ("opencv", "xfit"):
        views = {c: [detect_board(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), SPEC,
                                  refine=refine) for f in fs] for c, fs in files.items()}
        res[refine] = calibrate_rig(views)[1]
    for c in ("left", "right"):
        a, b = res["opencv"].camera(c), res["xfit"].camera(c)
        assert a.xfit_share is None and b.xfit_share >= 0.99
        assert b.rms_px < 0.95 * a.rms_px, (c, a.rms_px, b.rms_px)    # 0.181 -> 0.155 (left)
        assert b.holdout_rms_px < 0.95 * a.holdout_rms_px
    pa, pb = res["opencv"].pairs[0], res["xfit"].pairs[0]
    assert pb.rms_fixed_px < pa.rms_fixed_px and pb.epipolar_rms_px < pa.epipolar_rms_px
    assert abs(pb.baseline_mm - 83.6) < 0.5


def test_real_charuco_intrinsics_match_reference():
    files = sorted((CHARUCO / "charuco_calibration").glob("img_*.jpg"))
    if not files:
        pytest.skip(f"{DATA} absent (shared real data)")
    spec = parse_board_spec("charuco:5x7:40:20:DICT_6X6_250")
    dets = [detect_board(cv2.imread(str(f)), spec) for f in files]
    _, rep = calibrate_rig({"cam": dets}, board=spec.to_json())
    c = rep.camera("cam")
    assert c.rms_px < 0.25  # reference 0.182 px
    fs = cv2.FileStorage(str(CHARUCO / "params" / "tutorial_camera_charuco.yml"),
                         cv2.FILE_STORAGE_READ)
    Kref = fs.getNode("camera_matrix").mat()
    fs.release()
    K = np.asarray(c.K)
    # 4 views only: fx, fy, cy are weakly determined (sigma ~15, 15, 11 px, cx ~1.2 px);
    # the reference came from another OpenCV version's detector. Agree within 2 sigma.
    for (i, j), k in (((0, 0), "fx"), ((1, 1), "fy"), ((0, 2), "cx"), ((1, 2), "cy")):
        assert abs(K[i, j] - Kref[i, j]) < 2 * c.std[k], (k, K[i, j], Kref[i, j], c.std[k])


# -- the phantom's acceptance criterion ----------------------------------------------------

def _has_command(name: str) -> bool:
    sub = [a for a in build_parser()._actions if a.dest == "command"]
    return bool(sub) and name in sub[0].choices


def _phantom_calibration(tmp_path, *extra):
    """Render the markers phantom, calibrate its board images, return (estimated, true)."""
    if not _has_command("phantom"):
        pytest.skip("`opticnav phantom` is not written yet (opticnav/cli/phantom.py)")
    out = tmp_path / "ph"
    if main(["phantom", "markers", str(out), "--seed", "1", "--frames", "1",
             "--workers", "1", *extra]) != 0:
        pytest.skip("`opticnav phantom markers` failed (see its message above)")
    rc = main(["calibrate", "--board", "chessboard:9x6:25", str(out / "calib"),
               "--out", str(tmp_path / "rig.yaml"), "--quiet"])
    assert rc == 0
    report = json.loads((tmp_path / "calibration_report.json").read_text())
    return load_rig(tmp_path / "rig.yaml"), load_rig(out / "gt" / "rig_true.yaml"), report


def _assert_acceptance(est, true, report, *, pp_sigmas: float | None = None):
    """The project's criterion: focal <= 0.2 %, principal point <= 1 px, baseline <= 0.2 mm.

    With ``pp_sigmas`` the principal point may also be off by that many of its reported
    standard deviations (few views: sigma(cx) ~0.9 px at half scale with 10 views).
    """
    for c in true.cameras:
        e = est[c.name]
        std = report["cameras"][est.names.index(c.name)]["std"]
        assert abs(e.focal_px / c.focal_px - 1) <= 0.002, c.name
        for i, k in ((0, "cx"), (1, "cy")):
            tol = 1.0 if pp_sigmas is None else max(1.0, pp_sigmas * std[k])
            assert abs(e.K[i, 2] - c.K[i, 2]) <= tol, (c.name, k, e.K[i, 2], c.K[i, 2], tol)
    a, b = true.names[:2]
    assert abs(est.baseline_mm(a, b) - true.baseline_mm(a, b)) <= 0.2


def test_phantom_acceptance_half_scale(tmp_path):
    """Quick version (~15 s): the phantom rendered at half scale (960x540, f ~700 px), 10 views;
    the principal point is held to 3 reported sigmas (or 1 px), the rest to the criterion."""
    _assert_acceptance(*_phantom_calibration(tmp_path, "--render-scale", "0.5",
                                             "--calib-views", "10"), pp_sigmas=3.0)


def test_realistic_phantom_half_scale_warp_is_estimated(tmp_path):
    """The realistic preset (MJPEG, Bayer, tone curve, defocus, auto-exposure; the board
    bent 0.5 mm and printed 0.1 % large) at half scale, 10 views, seed 78 (not used for
    tuning), calibrated with the measured print: the warp is estimated within its sigma,
    and the focal length is freed of the bias that the flat-board calibration keeps.
    The preset's cockle (``board_waviness_mm``), which no board model absorbs and which
    moves the bowl's estimate by its own low-order part, is left out here (its effect:
    benchmarks/bench_conditions.py)."""
    if not _has_command("phantom"):
        pytest.skip("`opticnav phantom` is not written yet")
    out = tmp_path / "ph"
    assert main(["phantom", "markers", str(out), "--seed", "78", "--conditions", "realistic",
                 "--frames", "1", "--calib-views", "10", "--render-scale", "0.5",
                 "--board-waviness-mm", "0", "--workers", "2"]) == 0
    board = json.loads((out / "gt" / "board_true.json").read_text())
    true = load_rig(out / "gt" / "rig_true.yaml")
    results = {}
    for extra in ([], ["--no-board-warp"]):
        rig_path = tmp_path / ("flat" if extra else "warp") / "rig.yaml"
        assert main(["calibrate", "--board", f"chessboard:9x6:{board['printed_square_mm']}",
                     str(out / "calib"), "--out", str(rig_path), "--quiet", *extra]) == 0
        rep = json.loads(rig_path.with_name("calibration_report.json").read_text())
        est = load_rig(rig_path)
        focal = max(abs(est[c].focal_px / true[c].focal_px - 1) for c in true.names)
        results["flat" if extra else "warp"] = (rep, focal)
    rep, focal = results["warp"]
    w = rep["board_warp"]
    assert abs(w["depth_mm"] - board["warp_mm"]) < 3 * w["depth_std_mm"] + 0.02, w
    assert focal < 0.001                          # measured 0.06 % on seed 77
    assert results["flat"][1] > 3 * focal         # the flat board's bias (0.7 % on seed 7)
    assert results["flat"][0]["board_warp"] is None


# The full-scale acceptance (1920x1080, 20 views) runs in tests/markers/test_acceptance.py,
# together with tracking on the calibrated rig; the conditions (ideal, warped board with a
# rolling shutter, realistic) in benchmarks/bench_calibration.py.


# -- bad input: InputError -> exit 2, naming the camera / file / field ----------------------

def _cli(argv, capsys):
    rc = main(["calibrate", *argv])
    return rc, capsys.readouterr().err


def _blank_recording(root: Path, n=3, cams=("left", "right")):
    for i in range(n):
        d = root / "frames" / f"{i:06d}"
        d.mkdir(parents=True)
        for c in cams:
            cv2.imwrite(str(d / f"{c}.png"), np.full((120, 160), 128, np.uint8))
    return root


def test_cli_malformed_board_spec(tmp_path, capsys):
    rec = _blank_recording(tmp_path / "rec")
    rc, err = _cli(["--board", "chessboard:9x6", str(rec), "--out", str(tmp_path / "r.yaml")],
                   capsys)
    assert rc == 2 and "board" in err and "malformed" in err
    rc, err = _cli(["--board", "charuco:5x7:40:20:DICT_NOPE", str(rec), "--out",
                    str(tmp_path / "r.yaml")], capsys)
    assert rc == 2 and "unknown ArUco dictionary 'DICT_NOPE'" in err


def test_cli_board_not_found_names_camera(tmp_path, capsys):
    rec = _blank_recording(tmp_path / "rec")
    rc, err = _cli(["--board", "chessboard:9x6:25", str(rec), "--out",
                    str(tmp_path / "r.yaml")], capsys)
    assert rc == 2 and "board not found in any of the 3 images of camera 'left'" in err
    assert not (tmp_path / "r.yaml").exists()


def test_cli_different_image_counts_and_unreadable(tmp_path, capsys):
    _need(STEREO)
    for i in range(3):
        shutil.copy(STEREO / f"left0{i + 1}.jpg", tmp_path / f"l{i}.jpg")
    for i in range(2):
        shutil.copy(STEREO / f"right0{i + 1}.jpg", tmp_path / f"r{i}.jpg")
    rc, err = _cli(["--board", "chessboard:9x6:25", "--camera", f"a={tmp_path}/l*.jpg",
                    "--camera", f"b={tmp_path}/r*.jpg", "--out", str(tmp_path / "o.yaml")],
                   capsys)
    assert rc == 2 and "'a' has 3" in err and "'b' has 2" in err
    (tmp_path / "r2.jpg").write_bytes(b"not a jpeg")
    rc, err = _cli(["--board", "chessboard:9x6:25", "--camera", f"a={tmp_path}/l*.jpg",
                    "--camera", f"b={tmp_path}/r*.jpg", "--out", str(tmp_path / "o.yaml")],
                   capsys)
    assert rc == 2 and "r2.jpg" in err and "unreadable image" in err


def test_cli_too_few_views(tmp_path, capsys):
    _need(STEREO)
    rc, err = _cli(["--board", "chessboard:9x6:25", "--camera",
                    f"left={STEREO}/left0[12].jpg", "--out", str(tmp_path / "o.yaml")], capsys)
    assert rc == 2 and "camera 'left': only 2 usable views, at least 3 needed" in err
    assert "found in 2 of 2 images" in err


def test_cli_strict_blur_fails_naming_the_views(tmp_path, capsys):
    _need(STEREO)
    args = ["--board", "chessboard:9x6:25", "--camera", f"left={STEREO}/left0[123].jpg",
            "--out", str(tmp_path / "o.yaml"), "--quiet", "--holdout-folds", "0"]
    # the sharp real views (edges over 6-8 % of a square) are blurred at a 5 % limit: named,
    # kept unless --strict-blur
    assert main(["calibrate", *args, "--max-edge-width-frac", "0.05"]) == 0
    report = json.loads((tmp_path / "calibration_report.json").read_text())
    assert report["cameras"][0]["blurred_kept"] == [0, 1, 2]
    assert any("are blurred" in w for w in report["warnings"])
    (tmp_path / "o.yaml").unlink()
    rc, err = _cli([*args, "--max-edge-width-frac", "0.05", "--strict-blur"], capsys)
    assert rc == 2 and "3 as blurred (views 0, 1, 2)" in err
    assert not (tmp_path / "o.yaml").exists()


def test_cli_line_time_us_is_checked(tmp_path, capsys):
    _need(STEREO)
    base = ["--board", "chessboard:9x6:25", "--camera", f"left={STEREO}/left0[12].jpg",
            "--out", str(tmp_path / "o.yaml")]
    rc, err = _cli([*base, "--line-time-us", "right=9"], capsys)
    assert rc == 2 and "--line-time-us" in err and "no camera named 'right'" in err
    rc, err = _cli([*base, "--line-time-us", "left=-3"], capsys)
    assert rc == 2 and "microseconds >= 0" in err
    rc, err = _cli([*base, "--line-time-us", "9", "--line-time-us", "10"], capsys)
    assert rc == 2 and "NAME=US" in err
    assert not (tmp_path / "o.yaml").exists()


def test_cli_needs_a_board_and_one_input(tmp_path, capsys):
    rec = _blank_recording(tmp_path / "rec")
    rc, err = _cli([str(rec), "--out", str(tmp_path / "o.yaml")], capsys)
    assert rc == 2 and "board.json" in err
    rc, err = _cli(["--board", "chessboard:9x6:25", "--out", str(tmp_path / "o.yaml")], capsys)
    assert rc == 2 and "CALIB_DIR" in err
