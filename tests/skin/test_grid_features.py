"""Grid features found again in an image (opticnav.skin.grid_features)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opticnav.features.keypoints import Keypoints
from opticnav.geometry.camera import Camera
from opticnav.skin.grid_features import (
    Candidates,
    FeatureOptions,
    detect_full,
    detect_in_windows,
    match_descriptors,
    match_windows,
)
from opticnav.skin.mser import MserOptions

CAM = Camera("cam1", 480, 400, np.array([[800.0, 0, 240], [0, 800, 200], [0, 0, 1]]))


def _texture(rng, h=400, w=480, n=160):
    """Light skin with dark moles of sigma 1.5-4 px (and faint noise)."""
    img = np.full((h, w), 190.0)
    yy, xx = np.mgrid[0:h, 0:w]
    for x, y, s, a in zip(rng.uniform(20, w - 20, n), rng.uniform(20, h - 20, n),
                          rng.uniform(1.5, 4.0, n), rng.uniform(40, 90, n)):
        r = int(4 * s) + 2
        x0, y0 = int(x) - r, int(y) - r
        sl = (slice(max(0, y0), y0 + 2 * r), slice(max(0, x0), x0 + 2 * r))
        img[sl] -= a * np.exp(-((xx[sl] - x) ** 2 + (yy[sl] - y) ** 2) / (2 * s * s))
    img += rng.normal(0, 1.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _shift(img, dx, dy):
    m = np.float64([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_NEAREST,
                          borderValue=190)


@pytest.mark.parametrize("detector", ["surf", "mser"])
def test_windows_find_the_moved_features(detector):
    """The image moved by (5, -3) px: windows at the old positions plus the motion find the
    features moved by exactly that (to 1e-6 px: same pixels, same estimator), with
    descriptors that match the full-frame search's."""
    rng = np.random.default_rng(0)
    img = _texture(rng)
    opts = FeatureOptions(detector=detector, mser=MserOptions(min_area_px=5, max_area_px=800))
    full = detect_full(img, CAM, options=opts)
    assert len(full) > 60
    moved = _shift(img, 5, -3)
    inner = np.flatnonzero(np.all((full.keypoints.xy > 50) & (full.keypoints.xy < [430, 350]),
                                  axis=1))
    kp = full.keypoints.subset(inner)
    here = detect_in_windows(img, CAM, kp.xy, kp.scale, radius_px=4.0, options=opts)
    b0, _ = match_windows(here, len(inner), full.descriptors[inner], kp.sign, options=opts)
    cands = detect_in_windows(moved, CAM, kp.xy + (5, -3), kp.scale, radius_px=4.0,
                              options=opts)
    best, ssd = match_windows(cands, len(inner), full.descriptors[inner], kp.sign,
                              options=opts)
    ok = (best >= 0) & (b0 >= 0)
    assert ok.mean() > 0.9
    d = np.linalg.norm(cands.keypoints.xy[best[ok]] - (here.keypoints.xy[b0[ok]] + (5, -3)),
                       axis=1)
    assert np.mean(d < 1e-6) > 0.95
    # and near the full-frame search's positions (its coarser octaves refine coarser)
    assert np.median(np.linalg.norm(here.keypoints.xy[b0[ok]] - kp.xy[ok], axis=1)) < 0.1
    assert np.nanmedian(ssd) < 0.05


def test_windows_outside_the_image_find_nothing():
    img = _texture(np.random.default_rng(1))
    c = detect_in_windows(img, CAM, np.array([[-50.0, 10.0], [np.nan, 3.0]]), np.ones(2) * 2,
                          radius_px=4.0, options=FeatureOptions())
    assert len(c) == 0


def _cands(window, desc, sign, key):
    n = len(window)
    kp = Keypoints(np.zeros((n, 2)), np.ones(n), np.zeros(n), np.ones(n), np.asarray(sign))
    return Candidates(np.asarray(window), kp, np.asarray(desc, np.float32), np.asarray(key))


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def test_match_windows_rules():
    rng = np.random.default_rng(2)
    g = np.stack([_unit(rng.normal(size=64)) for _ in range(4)])
    near = [_unit(x + 0.02 * rng.normal(size=64)) for x in g]
    far = _unit(rng.normal(size=64))
    opts = FeatureOptions(max_ssd=0.3, ratio=0.9)
    cands = _cands(
        # window 0: the feature and a stranger; 1: only a look-alike of the other sign;
        # 2: two equally good candidates (ambiguous); 3: the feature, also claimed by
        # window 0's stranger key... (keys: 0..5)
        [0, 0, 1, 2, 2, 3],
        [near[0], far, near[1], near[2], _unit(near[2] + 0.001), near[3]],
        [1, 1, -1, 1, 1, 1], [10, 11, 12, 13, 14, 15])
    best, ssd = match_windows(cands, 4, g, np.array([1, 1, 1, 1]), options=opts)
    assert best.tolist() == [0, -1, -1, 5]
    assert ssd[0] < 0.05 and np.isnan(ssd[1])
    # one image feature claimed by two windows: the better one keeps it
    cands = _cands([0, 1], [near[0], near[0]], [1, 1], [7, 7])
    best, _ = match_windows(cands, 2, np.stack([g[0], _unit(g[0] + 0.2 * g[1])]),
                            np.array([1, 1]), options=FeatureOptions(max_ssd=1.0))
    assert best.tolist() == [0, -1]


def test_match_descriptors_mutual_best():
    rng = np.random.default_rng(3)
    g = np.stack([_unit(rng.normal(size=64)) for _ in range(5)])
    img = np.concatenate([g + 0.01 * rng.normal(size=g.shape),
                          np.stack([_unit(rng.normal(size=64)) for _ in range(20)])])
    img = img / np.linalg.norm(img, axis=1, keepdims=True)
    order = rng.permutation(len(img))
    cands = _cands(np.full(len(img), -1), img[order], np.ones(len(img), np.int8),
                   np.arange(len(img)))
    best, _ = match_descriptors(cands, g, np.ones(5, np.int8), options=FeatureOptions())
    inv = np.argsort(order)
    assert best.tolist() == inv[:5].tolist()
    best, _ = match_descriptors(cands, g, -np.ones(5, np.int8), options=FeatureOptions())
    assert np.all(best == -1)  # the other sign matches nothing


def test_options_validated():
    from opticnav.features.surf import SurfOptions

    for bad in ({"detector": "sift"}, {"max_ssd": 0}, {"ratio": 1.5},
                {"window_threshold_ratio": 0}, {"surf": SurfOptions(upright=False)}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            FeatureOptions(**bad)
