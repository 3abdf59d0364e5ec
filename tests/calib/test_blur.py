"""Blur rejection relative to the square size and to the other views (issue 10 part 3).

The real-image tests build endoscope-like 1920 x 1080 images from OpenCV's real stereo
sample (640 x 480, upscaled 2.25x into a black-sided frame as a laparoscope's, then
blurred) and from OpenCV's real ChArUco photos; the truth is the calibration of the
original images, scaled.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.calib.blur import decide_blur, square_size_px
from opticnav.calib.boards import ChessboardSpec, parse_board_spec
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.detection import Detection, detect_board
from opticnav.errors import InputError

SPEC = ChessboardSpec(9, 6, 25.0)
STEREO = SHARED_DATA / "opencv_stereo_chessboard_9x6"
CHARUCO = SHARED_DATA / "opencv_aruco_charuco_tutorial" / "charuco_calibration"
SCALE = 2.25  # 640 x 480 -> 1440 x 1080, centred in 1920 x 1080
FAST = CalibrationOptions(holdout_folds=0)


def _grid_detection(spacing_px, edge_px, *, origin=(100.0, 80.0), ids=None):
    obj = SPEC.object_points()
    img = np.asarray(origin) + obj[:, :2] / SPEC.square_mm * spacing_px
    k = np.arange(len(obj)) if ids is None else np.asarray(ids)
    return Detection(img[k], obj[k], k, (1920, 1080), edge_px, symmetric=True)


def test_square_size_px_of_full_and_partial_grids():
    assert square_size_px(_grid_detection(37.0, 3.0)) == pytest.approx(37.0)
    assert square_size_px(_grid_detection(37.0, 3.0, ids=[0, 1, 9, 30, 31])) == \
        pytest.approx(37.0)


def _decide(views, **kw):
    args = dict(camera="c", frame_ids=list(range(len(views))), relative_factor=1.6,
                floor_frac=0.15, max_frac=0.25, strict=False, min_views=3)
    args.update(kw)
    return decide_blur(views, **args)


def test_decision_depends_on_edge_width_over_square_size_only():
    # spacing 40 px; edge widths 3 px (b = 0.075) but one view at 12 px (b = 0.3)
    small = [_grid_detection(40.0, e) for e in (3.0, 3.2, 2.8, 3.1, 12.0)]
    big = [_grid_detection(3 * 40.0, 3 * e) for e in (3.0, 3.2, 2.8, 3.1, 12.0)]
    a, b = _decide(small), _decide(big)
    assert a.rejected == b.rejected == {4}
    assert a.edge_width_frac == pytest.approx(b.edge_width_frac)
    assert "views 4 (30 %)" in a.warnings[0]
    # a distant board (small squares) with the same edge width px is not "more blurred"
    # than the set unless its edges take a larger share of its squares
    c = _decide([_grid_detection(s, 3.0) for s in (40.0, 44.0, 38.0, 20.0)])
    assert not c.rejected  # b = 0.15 for the 20 px squares: at the floor, sharp enough


def test_a_set_blurred_as_a_whole_is_kept_and_named():
    views = [_grid_detection(40.0, e) for e in (11.0, 12.0, 11.5, 12.5)]  # b ~ 0.29
    d = _decide(views)
    assert not d.rejected and d.blurred_kept == (0, 1, 2, 3)
    assert "are blurred" in d.warnings[0] and "kept" in d.warnings[0]
    strict = _decide(views, strict=True)
    assert strict.rejected == {0, 1, 2, 3}


def test_never_rejects_below_min_views_unless_strict():
    views = [_grid_detection(40.0, e) for e in (2.0, 2.0, 12.0, 14.0)]  # b: .05 .05 .3 .35
    d = _decide(views, max_frac=None)
    assert d.rejected == {3} and d.blurred_kept == (2,)  # the less blurred one is rescued
    assert any("kept, since rejecting them would leave fewer than 3" in w for w in d.warnings)
    assert _decide(views, max_frac=None, strict=True).rejected == {2, 3}


def test_views_not_measured_are_kept():
    partial = _grid_detection(40.0, float("nan"), ids=[0, 1, 2, 9, 10, 11])
    d = _decide([partial, None, _grid_detection(40.0, 3.0)])
    assert not d.rejected and np.isnan(d.edge_width_frac[0]) and 1 not in d.edge_width_frac


# -- endoscope-like images from real photographs ------------------------------------------

def _endoscope(gray: np.ndarray, sigma_px: float) -> np.ndarray:
    big = cv2.resize(gray, (1440, 1080), interpolation=cv2.INTER_CUBIC)
    out = np.zeros((1080, 1920), np.uint8)
    out[:, 240:1680] = big
    return cv2.GaussianBlur(out, (0, 0), sigma_px) if sigma_px else out


def _scaled_K(K: np.ndarray, s: float, dx: float) -> np.ndarray:
    K2 = K.copy()
    K2[:2, :2] *= s
    K2[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
    K2[0, 2] += dx
    return K2


@pytest.fixture(scope="module")
def endoscope_set():
    """8 left views of the stereo sample at 1920 x 1080, blurred by sigma 3 px, plus one
    view blurred by sigma 6 px; and the calibration of the 8 original images."""
    if not STEREO.exists():
        pytest.skip(f"{SHARED_DATA} absent (shared real data): {STEREO.name}")
    files = sorted(STEREO.glob("left*.jpg"))
    originals = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files[:8] + files[9:10]]
    native = calibrate_rig({"left": [detect_board(g, SPEC) for g in originals[:8]]},
                           options=FAST)[1].camera("left")
    dets = [detect_board(_endoscope(g, 3.0), SPEC) for g in originals[:8]]
    dets.append(detect_board(_endoscope(originals[8], 6.0), SPEC))
    return dets, native


def test_endoscope_images_calibrate_without_rejecting_the_set(endoscope_set):
    dets, native = endoscope_set
    assert all(d is not None for d in dets)
    # what the fixed 4 px limit rejected in full (issue 10: all 5 real views rejected)
    assert min(d.sharpness_px for d in dets[:9]) > 4.0
    _, rep = calibrate_rig({"left": dets}, options=FAST)
    c = rep.camera("left")
    assert c.rejected_blur == [8]  # blurred relative to the other views: named, dropped
    assert any("rejected as blurred" in w and "views 8" in w for w in rep.warnings)
    assert c.n_used == 8 and all(v < 0.15 for k, v in c.edge_width_frac.items() if k != "8")
    K, Kt = np.asarray(c.K), _scaled_K(np.asarray(native.K), SCALE, 240.0)
    assert abs(K[0, 0] / Kt[0, 0] - 1) < 3 * c.std["fx"] / K[0, 0] + 0.001
    for i, k in ((0, "cx"), (1, "cy")):
        assert abs(K[i, 2] - Kt[i, 2]) < 3 * c.std[k], (k, K[i, 2], Kt[i, 2], c.std[k])
    assert c.rms_px / SCALE < 1.2 * native.rms_px  # corners as good as on the originals


def test_endoscope_images_strict_rejection_fails_naming_the_views(endoscope_set):
    dets, _ = endoscope_set
    strict = CalibrationOptions(holdout_folds=0, strict_blur=True, max_edge_width_frac=0.08)
    with pytest.raises(InputError) as e:
        calibrate_rig({"left": dets}, options=strict)
    msg = str(e.value)
    assert "camera 'left'" in msg and "as blurred (views 0, 1, 2" in msg


def test_charuco_photos_upscaled_and_blurred():
    files = sorted(CHARUCO.glob("img_*.jpg"))
    if not files:
        pytest.skip(f"{SHARED_DATA} absent (shared real data): ChArUco photos")
    spec = parse_board_spec("charuco:5x7:40:20:DICT_6X6_250")
    originals = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    native = calibrate_rig({"c": [detect_board(g, spec) for g in originals]},
                           options=FAST)[1].camera("c")
    h, w = originals[0].shape
    s = 1080 / h
    ims = [cv2.GaussianBlur(cv2.resize(g, (round(w * s), 1080),
                                       interpolation=cv2.INTER_CUBIC), (0, 0), 2.0)
           for g in originals]
    _, rep = calibrate_rig({"c": [detect_board(g, spec) for g in ims]}, options=FAST)
    c = rep.camera("c")
    assert c.n_used == 4 and not c.rejected_blur
    K, Kt = np.asarray(c.K), _scaled_K(np.asarray(native.K), s, 0.0)
    # 4 views: the intrinsics are weakly determined (sigma(fx) ~ 5 % of f); within 2 sigma
    for (i, j), k in (((0, 0), "fx"), ((0, 2), "cx"), ((1, 2), "cy")):
        assert abs(K[i, j] - Kt[i, j]) < 2 * c.std[k], (k, K[i, j], Kt[i, j], c.std[k])
    assert c.rms_px / s < 1.5 * native.rms_px
