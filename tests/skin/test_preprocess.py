"""Unit tests of opticnav.skin.preprocess."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opticnav.capture.rois import Roi
from opticnav.geometry.camera import Camera
from opticnav.skin.preprocess import (
    AutoRoiOptions,
    PreprocessOptions,
    apply_clahe,
    auto_roi,
    preprocess_image,
    roi_mask_raw,
    roi_mask_undistorted,
)

K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])


def _cam(dist=(0, 0, 0, 0, 0)):
    return Camera("c1", 320, 240, K, np.array(dist, float))


def test_options_validation():
    with pytest.raises(ValueError, match="clahe_clip_limit"):
        PreprocessOptions(clahe_clip_limit=0)
    with pytest.raises(ValueError, match="clahe_tiles"):
        PreprocessOptions(clahe_tiles=(0, 8))
    with pytest.raises(ValueError, match="undistort"):
        PreprocessOptions(undistort=1)
    with pytest.raises(ValueError, match="work_width_px"):
        AutoRoiOptions(work_width_px=8)
    with pytest.raises(ValueError, match="min_fraction"):
        AutoRoiOptions(min_fraction=1.5)


def test_preprocess_shape_and_bad_input():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320), dtype=np.uint8)
    out = preprocess_image(_cam((-0.1, 0.01, 0, 0, 0)), img)
    assert out.shape == img.shape and out.dtype == np.uint8
    with pytest.raises(ValueError, match="expected shape"):
        preprocess_image(_cam(), img[:100])
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(_cam(), img.astype(np.float32))
    with pytest.raises(ValueError, match="uint8"):
        apply_clahe(img.astype(np.float64))


def test_clahe_raises_local_contrast():
    img = np.full((240, 320), 100, np.uint8)
    img[::4, ::4] = 110  # faint texture
    out = apply_clahe(img, clip_limit=4.0, tiles=(4, 4))
    assert out.std() > img.std()


def test_roi_masks_raw_and_undistorted():
    cam = _cam()
    assert roi_mask_raw(cam, None) is None and roi_mask_raw(cam, []) is None
    m = roi_mask_raw(cam, [[10, 20, 30, 40], Roi(200, 100, 10, 10)])
    assert m.shape == (240, 320) and m.dtype == np.uint8
    assert m.sum() // 255 == 30 * 40 + 100
    # box wholly outside: empty mask, not an error (the pipeline reports it)
    assert not roi_mask_raw(cam, [[1000, 1000, 5, 5]]).any()
    # zero distortion: identical; with distortion the box's centre maps inside the mask
    assert np.array_equal(roi_mask_undistorted(cam, [[10, 20, 30, 40]]),
                          roi_mask_raw(cam, [[10, 20, 30, 40]]))
    dcam = _cam((-0.3, 0.05, 0, 0, 0))
    mu = roi_mask_undistorted(dcam, [[10, 20, 60, 60]])
    centre = dcam.undistort_points(np.array([[39.5, 49.5]]))[0]
    assert mu[int(round(centre[1])), int(round(centre[0]))] == 255
    assert 0.7 < mu.sum() / (255 * 3600) < 1.6


def _scene():
    img = np.full((480, 640), 40, np.uint8)  # dark drape
    cv2.ellipse(img, (320, 240), (220, 160), 10, 0, 360, 120, -1)  # skin
    cv2.circle(img, (260, 200), 14, 240, -1)  # bright marker on the skin
    cv2.circle(img, (380, 280), 5, 60, -1)  # a mole
    rng = np.random.default_rng(1)
    return cv2.add(img, rng.integers(0, 8, img.shape, dtype=np.uint8))


def test_auto_roi_finds_skin_and_keeps_markers():
    img = _scene()
    m = auto_roi(img, options=AutoRoiOptions(margin_px=4))
    assert m.shape == img.shape and m.dtype == np.uint8
    assert m[240, 320] == 255 and m[200, 260] == 255 and m[280, 380] == 255  # skin, marker, mole
    assert m[10, 10] == 0 and m[470, 630] == 0  # drape corners
    inside = np.zeros_like(img)
    cv2.ellipse(inside, (320, 240), (220, 160), 10, 0, 360, 255, -1)
    frac = (m > 0).sum() / (inside > 0).sum()
    assert 0.92 < frac < 1.02


def test_auto_roi_fallback_whole_image():
    flat = np.full((100, 120), 90, np.uint8)
    assert auto_roi(flat).all()
    with pytest.raises(ValueError, match="AutoRoiOptions"):
        auto_roi(flat, options=PreprocessOptions())
