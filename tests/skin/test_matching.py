"""Unit tests of opticnav.skin.matching."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues
from opticnav.phantom.skin import SkinPhantomOptions, make_rig
from opticnav.skin.matching import MatchOptions, match_rectified, pair_rectification


def _desc(n, rng):
    d = rng.normal(size=(n, 64)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _scene(n=300, seed=0):
    rng = np.random.default_rng(seed)
    xy_a = np.column_stack([rng.uniform(0, 1000, n), rng.uniform(0, 800, n)])
    disp = rng.uniform(100, 200, n)
    xy_b = xy_a - np.column_stack([disp, np.zeros(n)]) + rng.normal(0, 0.2, (n, 2))
    da = _desc(n, rng)
    db = da + rng.normal(0, 0.02, da.shape).astype(np.float32)
    perm = rng.permutation(n)
    return xy_a, da, xy_b[perm], db[perm], perm


def test_recovers_all_true_matches():
    xy_a, da, xy_b, db, perm = _scene()
    m = match_rectified(xy_a, da, xy_b, db, disparity_range_px=(100, 200))
    inv = np.argsort(perm)
    assert len(m) == len(xy_a)
    assert np.array_equal(m.indices[:, 1], inv[m.indices[:, 0]])
    assert m.indices.dtype == np.int64 and m.indices.shape == (len(m), 2)
    assert np.all(np.diff(m.indices[:, 0]) > 0) and np.all(m.ssd < 0.1)


def test_epipolar_and_disparity_gates():
    xy_a, da, xy_b, db, _ = _scene()
    shifted = xy_b + [0, 5.0]  # 5 rows off
    assert len(match_rectified(xy_a, da, shifted, db, disparity_range_px=(100, 200))) == 0
    m = match_rectified(xy_a, da, shifted, db, disparity_range_px=(100, 200),
                        options=MatchOptions(y_tolerance_px=6.0))
    assert len(m) == len(xy_a)
    narrow = match_rectified(xy_a, da, xy_b, db, disparity_range_px=(100, 140),
                             options=MatchOptions(disparity_margin_px=0.0))
    d = xy_a[narrow.indices[:, 0], 0] - xy_b[narrow.indices[:, 1], 0]
    assert 0 < len(narrow) < len(xy_a) and np.all((d >= 100) & (d <= 140))


def test_ratio_mutual_and_sign():
    rng = np.random.default_rng(3)
    da = _desc(2, rng)
    xy_a = np.array([[500.0, 100.0], [700.0, 300.0]])
    # b holds two near-identical copies of a[0] on its row: ambiguous
    noise = rng.normal(0, 0.03, (2, 64))
    db = np.vstack([da[0] + noise[0], da[0] + noise[1], da[1]]).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    xy_b = np.array([[380.0, 100.0], [360.0, 100.5], [550.0, 300.0]])
    m = match_rectified(xy_a, da, xy_b, db, disparity_range_px=(100, 200))
    assert m.indices.tolist() == [[1, 2]]
    loose = match_rectified(xy_a, da, xy_b, db, disparity_range_px=(100, 200),
                            options=MatchOptions(ratio=None, mutual=False))
    assert loose.indices[:, 0].tolist() == [0, 1]
    signs = match_rectified(xy_a, da, xy_b, db, disparity_range_px=(100, 200),
                            options=MatchOptions(ratio=None), sign_a=[1, 1],
                            sign_b=[-1, 1, -1])
    assert signs.indices.tolist() == [[0, 1]]


def test_empty_and_bad_input():
    rng = np.random.default_rng(0)
    m = match_rectified(np.zeros((0, 2)), np.zeros((0, 64)), np.ones((3, 2)), _desc(3, rng),
                        disparity_range_px=(0, 10))
    assert len(m) == 0 and m.indices.shape == (0, 2)
    with pytest.raises(ValueError, match="desc_a"):
        match_rectified(np.ones((3, 2)), np.ones((2, 64)), np.ones((3, 2)), _desc(3, rng),
                        disparity_range_px=(0, 10))
    with pytest.raises(ValueError, match="disparity_range_px"):
        match_rectified(np.ones((3, 2)), _desc(3, rng), np.ones((3, 2)), _desc(3, rng),
                        disparity_range_px=(10, 0))
    with pytest.raises(ValueError, match="y_tolerance_px"):
        MatchOptions(y_tolerance_px=0)
    with pytest.raises(ValueError, match="ratio"):
        MatchOptions(ratio=1.5)


@pytest.fixture(scope="module")
def rig():
    return make_rig(SkinPhantomOptions(image_scale=0.25), np.random.default_rng(0))


def test_pair_rectification_all_pairs(rig):
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-80, 80, 50), rng.uniform(-60, 60, 50),
                           rng.uniform(600, 700, 50)])
    rotated = []
    for a, b in rig.pairs():
        r = pair_rectification(rig[a], rig[b])
        rotated.append(r.rotated)
        ia = rig[a].undistort_points(rig[a].project(pts))
        ib = rig[b].undistort_points(rig[b].project(pts))
        ra, rb = r.to_rectified(ia, "a"), r.to_rectified(ib, "b")
        assert np.max(np.abs(ra[:, 1] - rb[:, 1])) < 1e-6
        lo, hi = r.disparity_range(550, 750)
        d = ra[:, 0] - rb[:, 0]
        assert np.all((d >= lo) & (d <= hi))
    assert any(rotated) and not all(rotated)  # the 2x2 layout has vertical pairs
    with pytest.raises(ValueError, match="min_depth_mm"):
        r.disparity_range(800, 700)
    with pytest.raises(ValueError, match="side"):
        r.to_rectified(np.zeros((1, 2)), "c")


def _look_at(centre, target, roll_rad):
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    R = matrix_from_rodrigues(np.array([0.0, 0.0, roll_rad])) @ R  # turned about its axis
    return Rigid3(R, -R @ centre)


@pytest.mark.parametrize("roll_deg", [0, 35, 60, 90, 120, 150, 180, 240, 300])
def test_pair_with_a_turned_camera_rectifies(roll_deg):
    """Camera b turned about its own axis: rows agree after rectification, whatever the roll.

    The orientation used to be chosen from the plain baseline; cv2.stereoRectify judges
    it after half the relative rotation, and called 35, 60, 150, 180 and 300 deg vertical
    (ValueError; found by the fuzz of tests/_fuzz.py).
    """
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    target = np.array([0.0, 0.0, 650.0])
    a = Camera("a", 640, 480, K, np.zeros(5), _look_at(np.zeros(3), target, 0.0))
    b = Camera("b", 640, 480, K, np.zeros(5),
               _look_at(np.array([200.0, 40.0, 0.0]), target, np.radians(roll_deg)))
    r = pair_rectification(a, b)
    rng = np.random.default_rng(roll_deg)
    pts = np.column_stack([rng.uniform(-60, 60, 40), rng.uniform(-60, 60, 40),
                           rng.uniform(600, 700, 40)])
    ra, rb = r.to_rectified(a.project(pts), "a"), r.to_rectified(b.project(pts), "b")
    np.testing.assert_allclose(ra[:, 1], rb[:, 1], atol=1e-6)
    lo, hi = r.disparity_range(550, 750)
    d = ra[:, 0] - rb[:, 0]
    assert np.all((d >= lo) & (d <= hi))
