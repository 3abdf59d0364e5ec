"""Epipolar geometry: F/E, eight-point, MSAC, Sampson error, rectification."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.epipolar import (
    Rectification,
    eight_point,
    epipolar_lines,
    essential_from_pose,
    estimate_fundamental,
    fundamental_from_cameras,
    rectify_calibrated,
    rectify_uncalibrated,
    sampson_error,
    skew,
)
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues

SEEDS = [0, 1, 2, 3, 4, 5]


def look_at(center, target, roll=0.0) -> Rigid3:
    c = np.asarray(center, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = matrix_from_rodrigues(z * roll) @ np.stack([x, y, z]).T
    R = R.T
    return Rigid3(R, -R @ c)


def cam(name, center, target, *, f=1000.0, size=(1280, 960), dist=(0, 0, 0, 0, 0), roll=0.0):
    w, h = size
    K = np.array([[f, 0.0, w / 2 + 4.1], [0.0, f * 0.998, h / 2 - 2.3], [0.0, 0.0, 1.0]])
    return Camera(name, w, h, K, np.asarray(dist, float), look_at(center, target, roll))


def converging_pair():
    """~300 mm baseline, converging at 650 mm, with distortion."""
    a = cam("a", [-150, 5, 0], [0, 0, 650], dist=[-0.15, 0.08, 0.001, -0.0008, -0.02], roll=0.02)
    b = cam("b", [150, -3, 8], [0, 0, 650], f=1020.0,
            dist=[-0.12, 0.05, -0.0006, 0.0011, 0.0], roll=-0.015)
    return a, b


def webcam_pair():
    """Two webcams 123 mm apart, nearly parallel, left camera = world."""
    K = np.array([[820.0, 0, 322.5], [0, 821.0, 238.4], [0, 0, 1]])
    left = Camera("left", 640, 480, K, [-0.2, 0.12, 0.0008, -0.0005, -0.03])
    right_from_left = Rigid3(matrix_from_rodrigues([0.004, -0.03, 0.002]), [-123.0, 0.4, 1.2])
    right = Camera("right", 640, 480, K * [[1.01], [1.01], [1]],
                   [-0.18, 0.1, -0.0004, 0.0006, -0.02], right_from_left)
    return left, right


def random_pair(rng):
    """A random converging geometry, no distortion."""
    ca = rng.uniform([-300, -100, -50], [-50, 100, 50])
    cb = rng.uniform([50, -100, -50], [300, 100, 50])
    target = rng.uniform([-50, -50, 500], [50, 50, 900])
    return (cam("a", ca, target, f=rng.uniform(600, 1500), roll=rng.uniform(-0.3, 0.3)),
            cam("b", cb, target, f=rng.uniform(600, 1500), roll=rng.uniform(-0.3, 0.3)))


def visible_points(rng, cams, n, depth=(550, 750)):
    X = rng.uniform([-120, -90, depth[0]], [120, 90, depth[1]], (4 * n, 3))
    ok = np.ones(len(X), bool)
    for c in cams:
        ok &= c.in_image(c.project(X), margin_px=5)
    X = X[ok][:n]
    assert len(X) == n
    return X


# -- F and E --------------------------------------------------------------------

def test_skew_and_essential():
    v = np.array([1.0, -2.0, 3.0])
    w = np.array([0.5, 0.1, -0.7])
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w))
    b_from_a = Rigid3(matrix_from_rodrigues([0.1, -0.2, 0.05]), [-123.0, 2.0, 1.0])
    E = essential_from_pose(b_from_a)
    s = np.linalg.svd(E, compute_uv=False)
    np.testing.assert_allclose(s, [123.0201, 123.0201, 0.0], atol=1e-3)
    with pytest.raises(ValueError, match="b_from_a"):
        essential_from_pose(np.eye(4))


@pytest.mark.parametrize("seed", SEEDS)
def test_fundamental_from_cameras_and_vs_cv2(seed):
    rng = np.random.default_rng(seed)
    a, b = random_pair(rng)
    X = visible_points(rng, (a, b), 60)
    pa, pb = a.project(X), b.project(X)
    F = fundamental_from_cameras(a, b)
    assert sampson_error(F, pa, pb).max() < 1e-9
    Fcv, _ = cv2.findFundamentalMat(pa, pb, cv2.FM_8POINT)
    Fcv = Fcv / np.linalg.norm(Fcv)
    # OpenCV solves the normal equations (A^T A, squared condition number): ~1e-5 agreement
    assert min(np.abs(F - Fcv).max(), np.abs(F + Fcv).max()) < 1e-4
    assert sampson_error(Fcv, pa, pb).max() > sampson_error(F, pa, pb).max()


@pytest.mark.parametrize("seed", SEEDS)
def test_eight_point_noise_free_sampson(seed):
    rng = np.random.default_rng(seed)
    a, b = random_pair(rng)
    X = visible_points(rng, (a, b), 100)
    pa, pb = a.project(X), b.project(X)
    for n in (8, 20, 100):
        F = eight_point(pa[:n], pb[:n])
        assert F is not None
        assert sampson_error(F, pa, pb).max() < 0.05  # held-out points too
        assert abs(np.linalg.det(F)) < 1e-12
        np.testing.assert_allclose(np.linalg.norm(F), 1.0)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_eight_point_with_noise_vs_cv2(seed):
    rng = np.random.default_rng(seed)
    a, b = random_pair(rng)
    X = visible_points(rng, (a, b), 200)
    pa = a.project(X) + rng.normal(0, 0.5, (200, 2))
    pb = b.project(X) + rng.normal(0, 0.5, (200, 2))
    F = eight_point(pa, pb)
    Fcv, _ = cv2.findFundamentalMat(pa, pb, cv2.FM_8POINT)
    e_ours = np.sqrt(np.mean(sampson_error(F, pa, pb) ** 2))
    e_cv = np.sqrt(np.mean(sampson_error(Fcv, pa, pb) ** 2))
    assert abs(e_ours - e_cv) < 0.05 * e_cv
    assert e_ours < 0.6


def test_eight_point_bad_and_degenerate():
    with pytest.raises(ValueError, match="needs >= 8 points, got 7"):
        eight_point(np.zeros((7, 2)), np.zeros((7, 2)))
    with pytest.raises(ValueError, match=r"pts_b: expected shape \(9, 2\)"):
        eight_point(np.zeros((9, 2)), np.zeros((8, 2)))
    with pytest.raises(ValueError, match=r"pts_a: expected shape \(N, 2\)"):
        eight_point(np.zeros((9, 3)), np.zeros((9, 3)))
    same = np.ones((10, 2))
    assert eight_point(same, same) is None
    line = np.stack([np.linspace(0, 100, 12), np.linspace(5, 50, 12)], axis=1)
    assert eight_point(line, line * 2) is None


# -- robust F -------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS[:4])
def test_estimate_fundamental_with_outliers(seed):
    rng = np.random.default_rng(seed)
    a, b = random_pair(rng)
    X = visible_points(rng, (a, b), 150)
    pa = a.project(X) + rng.normal(0, 0.2, (150, 2))
    pb = b.project(X) + rng.normal(0, 0.2, (150, 2))
    out = rng.random(150) < 0.3
    pb[out] = rng.uniform([0, 0], [1280, 960], (out.sum(), 2))
    true_err = sampson_error(fundamental_from_cameras(a, b), pa, pb)
    truth = true_err < 1.0
    res = estimate_fundamental(pa, pb, threshold_px=1.0, rng=np.random.default_rng(seed))
    assert res
    assert np.mean(res.inliers == truth) > 0.97
    assert np.sqrt(np.mean(sampson_error(res.F, pa[~out], pb[~out]) ** 2)) < 0.3
    # reproducible with the same seed
    res2 = estimate_fundamental(pa, pb, threshold_px=1.0, rng=np.random.default_rng(seed))
    np.testing.assert_array_equal(res.F, res2.F)
    assert res.n_iterations == res2.n_iterations


def test_estimate_fundamental_fails_falsy():
    rng = np.random.default_rng(0)
    res = estimate_fundamental(np.zeros((5, 2)), np.zeros((5, 2)), rng=rng)
    assert not res and res.F is None
    same = np.ones((20, 2))
    res = estimate_fundamental(same, same, rng=rng, max_iterations=50)
    assert not res and "degenerate" in res.reason
    with pytest.raises(ValueError, match="threshold"):
        estimate_fundamental(np.zeros((9, 2)), np.zeros((9, 2)), threshold_px=-1, rng=rng)


def test_sampson_error_vs_cv2_and_epipolar_lines():
    rng = np.random.default_rng(4)
    a, b = random_pair(rng)
    X = visible_points(rng, (a, b), 30)
    pa = a.project(X) + rng.normal(0, 1.0, (30, 2))
    pb = b.project(X) + rng.normal(0, 1.0, (30, 2))
    F = fundamental_from_cameras(a, b)
    ours = sampson_error(F, pa, pb)
    ref = np.array([cv2.sampsonDistance(np.r_[p, 1.0], np.r_[q, 1.0], F)
                    for p, q in zip(pa, pb)])
    np.testing.assert_allclose(ours, np.sqrt(ref), rtol=1e-9)
    lb = epipolar_lines(F, pa, from_side="a")
    ref_l = cv2.computeCorrespondEpilines(pa.reshape(-1, 1, 2), 1, F).reshape(-1, 3)
    sign = np.sign(np.sum(lb[:, :2] * ref_l[:, :2], axis=1))[:, None]
    np.testing.assert_allclose(lb, sign * ref_l, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(lb[:, :2], axis=1), 1.0)
    # noise-free: the true match lies on the line
    pa0, pb0 = a.project(X), b.project(X)
    d = np.sum(epipolar_lines(F, pa0, from_side="a") * np.c_[pb0, np.ones(30)], axis=1)
    assert np.abs(d).max() < 1e-9
    d = np.sum(epipolar_lines(F, pb0, from_side="b") * np.c_[pa0, np.ones(30)], axis=1)
    assert np.abs(d).max() < 1e-9
    with pytest.raises(ValueError, match="from_side"):
        epipolar_lines(F, pa, from_side="c")
    with pytest.raises(ValueError, match=r"F: expected shape \(3, 3\)"):
        sampson_error(np.eye(4), pa, pb)


# -- rectification ------------------------------------------------------------------

@pytest.mark.parametrize("pair", ["converging", "webcam"])
@pytest.mark.parametrize("seed", SEEDS[:3])
def test_rectify_calibrated(pair, seed):
    rng = np.random.default_rng(seed)
    a, b = converging_pair() if pair == "converging" else webcam_pair()
    X = visible_points(rng, (a, b), 200, depth=(450, 900) if pair == "webcam" else (550, 750))
    pa, pb = a.project(X), b.project(X)
    rec = rectify_calibrated(a, b)
    assert rec.kind == "calibrated"
    ra, rb = rec.to_rectified(pa, "a"), rec.to_rectified(pb, "b")
    y_rms = np.sqrt(np.mean((ra[:, 1] - rb[:, 1]) ** 2))
    assert y_rms < 0.1
    assert y_rms < 1e-6  # (measured ~1e-12: exact up to rounding)
    # raw -> rectified -> raw
    assert np.abs(rec.from_rectified(ra, "a") - pa).max() < 1e-6
    assert np.abs(rec.from_rectified(rb, "b") - pb).max() < 1e-6
    # disparity formulas
    Xr = rec.triangulate_rectified(ra, rb)
    assert np.abs(Xr - X).max() < 1e-6
    expected_b = np.linalg.norm(a.center_world - b.center_world)
    np.testing.assert_allclose(abs(rec.baseline_mm), expected_b, rtol=1e-9)
    np.testing.assert_allclose(rec.f_px, rec.P_a[1, 1])
    # disparity range covers the points' disparities, by their rectified depth
    z_rect = (rec.R_a @ a.world_to_cam(X).T)[2]
    lo, hi = rec.disparity_range(z_rect.min(), z_rect.max())
    d = ra[:, 0] - rb[:, 0]
    assert np.all(d >= lo - 1e-6) and np.all(d <= hi + 1e-6)
    np.testing.assert_allclose([d.min(), d.max()], [lo, hi], rtol=1e-9)
    # agrees with OpenCV's Q
    h = np.c_[ra, d, np.ones(len(d))] @ rec.Q.T
    np.testing.assert_allclose(h[:, :3] / h[:, 3:], (rec.R_a @ a.world_to_cam(X).T).T,
                               atol=1e-6)


def test_rectification_orientation_and_vertical():
    a, b = webcam_pair()  # b is 123 mm to the right of a
    rec = rectify_calibrated(a, b)
    assert rec.baseline_mm > 0
    lo, hi = rec.disparity_range(400.0, 1000.0)
    assert 0 < lo < hi
    np.testing.assert_allclose(hi, rec.f_px * 123.0065 / 400.0, rtol=1e-4)
    with pytest.raises(ValueError, match="min_depth_mm"):
        rec.disparity_range(500.0, 400.0)
    top = Camera("top", 640, 480, a.K)
    bottom = Camera("bottom", 640, 480, a.K, cam_from_world=Rigid3(np.eye(3), [0, -100.0, 0]))
    with pytest.raises(ValueError, match="vertical"):
        rectify_calibrated(top, bottom)
    with pytest.raises(ValueError, match="alpha"):
        rectify_calibrated(a, b, alpha=2.0)


@pytest.mark.parametrize("pair", ["converging", "webcam"])
@pytest.mark.parametrize("seed", SEEDS[:3])
def test_rectify_uncalibrated_from_f(pair, seed):
    rng = np.random.default_rng(seed)
    a, b = converging_pair() if pair == "converging" else webcam_pair()
    X = visible_points(rng, (a, b), 300, depth=(500, 850))
    pa, pb = a.project(X), b.project(X)
    fit, held = slice(0, 60), slice(60, None)
    F = eight_point(a.undistort_points(pa[fit]), b.undistort_points(pb[fit]))
    rec = rectify_uncalibrated(F, pa[fit], pb[fit], a.size, cam_a=a, cam_b=b)
    assert rec.kind == "uncalibrated"
    ra, rb = rec.to_rectified(pa[held], "a"), rec.to_rectified(pb[held], "b")
    y_rms = np.sqrt(np.mean((ra[:, 1] - rb[:, 1]) ** 2))
    assert y_rms < 0.1
    assert np.abs(rec.from_rectified(ra, "a") - pa[held]).max() < 1e-6
    assert np.abs(rec.from_rectified(rb, "b") - pb[held]).max() < 1e-6
    with pytest.raises(ValueError, match="calibrated"):
        rec.triangulate_rectified(ra, rb)


def test_rectify_uncalibrated_without_cameras_and_bad_input():
    rng = np.random.default_rng(9)
    a, b = random_pair(rng)
    X = visible_points(rng, (a, b), 80)
    pa, pb = a.project(X), b.project(X)  # no distortion: raw == ideal
    rec = rectify_uncalibrated(fundamental_from_cameras(a, b), pa, pb, a.size)
    ra, rb = rec.to_rectified(pa, "a"), rec.to_rectified(pb, "b")
    assert np.sqrt(np.mean((ra[:, 1] - rb[:, 1]) ** 2)) < 0.1
    with pytest.raises(ValueError, match="need >= 8 matches"):
        rectify_uncalibrated(np.eye(3), pa[:5], pb[:5], a.size)
    with pytest.raises(ValueError, match="side"):
        rec.to_rectified(pa, "c")


def _blob_image(cam: Camera, centre, sigma=2.0):
    yy, xx = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    g = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma**2))
    return (g * 255).astype(np.float32)


def _centroid(img, around, r=10):
    x0, y0 = (int(round(v)) for v in around)
    win = img[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1].astype(np.float64)
    yy, xx = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
    return np.array([np.sum(win * xx), np.sum(win * yy)]) / np.sum(win)


@pytest.mark.parametrize("kind", ["calibrated", "uncalibrated"])
def test_rectify_images_matches_point_mapping(kind):
    rng = np.random.default_rng(2)
    a, b = webcam_pair()
    X = visible_points(rng, (a, b), 60, depth=(500, 800))
    pa, pb = a.project(X), b.project(X)
    if kind == "calibrated":
        rec = rectify_calibrated(a, b)
    else:
        F = eight_point(a.undistort_points(pa), b.undistort_points(pb))
        rec = rectify_uncalibrated(F, pa, pb, a.size, cam_a=a, cam_b=b)
    # a blob somewhere central in each raw image
    ca, cb = np.array([300.3, 250.6]), np.array([280.8, 230.2])
    ia, ib = rec.rectify_images(_blob_image(a, ca), _blob_image(b, cb))
    assert ia.shape == (a.height, a.width)
    ta, tb = rec.to_rectified(ca[None], "a")[0], rec.to_rectified(cb[None], "b")[0]
    assert np.linalg.norm(_centroid(ia, ta) - ta) < 0.2
    assert np.linalg.norm(_centroid(ib, tb) - tb) < 0.2
    assert rec._maps is rec._maps  # cached
    with pytest.raises(ValueError, match=r"img_a: expected shape \(480, 640\)"):
        rec.rectify_images(np.zeros((10, 10)), np.zeros((480, 640)))
    assert isinstance(rec, Rectification)
