"""Unit tests of opticnav.skin.mser."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.skin.mser import MserOptions, detect_mser, innermost, regions_to_keypoints


def _blobs(centres, *, radius=5.0, core=None, size=(200, 260), bright=None, seed=0):
    """Grey skin (170) with dark soft discs (moles, 70) at sub-pixel centres."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    img = np.full((h, w), 170.0)
    for cx, cy in centres:
        r = np.hypot(xx - cx, yy - cy)
        img -= 100.0 / (1 + np.exp((r - radius) / 0.6))
        if core is not None:
            img -= 40.0 / (1 + np.exp((r - core) / 0.6))
    if bright is not None:
        r = np.hypot(xx - bright[0], yy - bright[1])
        img += 70.0 / (1 + np.exp((r - radius) / 0.6))
    img += np.random.default_rng(seed).normal(0, 1.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


CENTRES = [(40.3, 50.7), (120.55, 60.2), (200.8, 140.45), (70.1, 150.9)]
OPTS = MserOptions(min_area_px=10, max_area_px=800)


def _nearest(kp, c):
    d = np.linalg.norm(kp.xy - np.asarray(c), axis=1)
    return d.min(), int(np.argmin(d))


def test_dark_blobs_subpixel_centres_and_scale():
    img = _blobs(CENTRES)
    kp = detect_mser(img, options=OPTS)
    assert len(kp) == len(CENTRES)
    assert np.all(kp.sign == 1)
    for c in CENTRES:
        d, i = _nearest(kp, c)
        assert d < 0.1
        # a disc of radius r: Gaussian-equivalent scale r / sqrt(2); the innermost stable
        # region of a soft-edged disc is somewhat smaller than its half-contrast disc
        assert 0.5 * 5.0 / np.sqrt(2) < kp.scale[i] <= 1.1 * 5.0 / np.sqrt(2)


def test_nested_regions_keep_innermost():
    img = _blobs(CENTRES, core=2.5)
    kp_all = detect_mser(img, options=MserOptions(min_area_px=10, max_area_px=800,
                                                 innermost_only=False))
    kp = detect_mser(img, options=OPTS)
    assert len(kp) == len(CENTRES) < len(kp_all)
    for c in CENTRES:
        d, i = _nearest(kp, c)
        assert d < 0.1
        assert kp.response[i] < 40  # the core (radius 2.5 px), not the mole (radius 5 px)


def test_bright_only_when_asked():
    img = _blobs(CENTRES[:1], bright=(200.0, 50.0))
    assert len(detect_mser(img, options=OPTS)) == 1
    kp = detect_mser(img, options=MserOptions(min_area_px=10, max_area_px=800, bright=True))
    assert sorted(kp.sign.tolist()) == [-1, 1]
    d, i = _nearest(kp, (200.0, 50.0))
    assert d < 0.1 and kp.sign[i] == -1


def test_mask_and_empty():
    img = _blobs(CENTRES)
    mask = np.zeros(img.shape, np.uint8)
    mask[:100, :160] = 255
    kp = detect_mser(img, options=OPTS, mask=mask)
    assert len(kp) == 2 and np.all(kp.xy[:, 0] < 160) and np.all(kp.xy[:, 1] < 100)
    assert len(detect_mser(img, options=OPTS, mask=np.zeros_like(mask))) == 0
    assert len(detect_mser(np.full((50, 50), 128, np.uint8), options=OPTS)) == 0


def test_bad_input():
    with pytest.raises(ValueError, match="uint8"):
        detect_mser(np.zeros((20, 20)), options=OPTS)
    with pytest.raises(ValueError, match="mask"):
        detect_mser(np.zeros((20, 20), np.uint8), mask=np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="max_area_px"):
        MserOptions(min_area_px=100, max_area_px=50)
    with pytest.raises(ValueError, match="at least one"):
        MserOptions(dark=False)
    with pytest.raises(ValueError, match="focal_px"):
        MserOptions.for_moles(focal_px=-1, min_depth_mm=500, max_depth_mm=800)


def test_for_moles_area_range():
    o = MserOptions.for_moles(focal_px=3450, min_depth_mm=400, max_depth_mm=1000,
                              min_diameter_mm=0.8, max_diameter_mm=4.0)
    d_small = 3450 * 0.8 / 1000  # px
    d_big = 3450 * 4.0 / 400
    assert o.min_area_px <= np.pi / 4 * d_small ** 2
    assert o.max_area_px >= np.pi / 4 * d_big ** 2


def test_innermost_and_regions_to_keypoints():
    big = np.array([(x, y) for x in range(10) for y in range(10)], np.int32)
    small = np.array([(x, y) for x in range(3, 6) for y in range(3, 6)], np.int32)
    other = np.array([(x, y) for x in range(20, 24) for y in range(0, 4)], np.int32)
    keep = innermost([big, small, other], (30, 30))
    assert keep.tolist() == [1, 2]
    kp, ratio = regions_to_keypoints([small, other], +1)
    assert np.allclose(kp.xy, [[4, 4], [21.5, 1.5]])
    assert np.allclose(ratio, 1.0)
    assert len(innermost([], (5, 5))) == 0


@pytest.mark.parametrize("box", [[0, 0, 1, 1], [5, 5, 2, 2], [63, 47, 1, 1], [0, 0, 64, 2]])
def test_tiny_roi_finds_nothing(box):
    """A mask under 3x3 px: cv2.MSER raised "Input image is too small" (found by the fuzz)."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (48, 64), dtype=np.uint8)
    mask = np.zeros_like(img)
    x, y, w, h = box
    mask[y:y + h, x:x + w] = 255
    assert len(detect_mser(img, mask=mask)) == 0


@pytest.mark.parametrize("focal_px", [8.6e7, 1e300])
def test_for_moles_with_an_absurd_focal_length(focal_px):
    """A rig file's focal length x 1e6: the areas overflowed cv2's C int (found by the fuzz)."""
    opts = MserOptions.for_moles(focal_px=focal_px, min_depth_mm=300, max_depth_mm=1500)
    assert 1 <= opts.min_area_px < opts.max_area_px <= 2**31 - 1
    img = np.random.default_rng(0).integers(0, 255, (48, 64), dtype=np.uint8)
    assert len(detect_mser(img, options=opts)) == 0  # no region is that large
    with pytest.raises(ValueError, match="max_area_px"):
        MserOptions(max_area_px=2**40)
