"""Triangulation: midpoint, DLT, refinement, covariance (Monte-Carlo check)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.triangulation import (
    point_covariance,
    projection_jacobian,
    refine_points,
    triangulate_dlt,
    triangulate_midpoint,
    triangulate_pair,
    triangulate_points,
)

SEEDS = [0, 1, 2, 3, 4]


def look_at(center, target) -> Rigid3:
    """cam_from_world of a camera at ``center`` looking at ``target`` (world y down)."""
    c = np.asarray(center, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Rigid3(R, -R @ c)


def make_camera(name, center, target, *, f=900.0, size=(1280, 720), dist=None) -> Camera:
    w, h = size
    K = np.array([[f, 0.0, w / 2 - 3.2], [0.0, f * 1.001, h / 2 + 1.7], [0.0, 0.0, 1.0]])
    d = np.zeros(5) if dist is None else np.asarray(dist, float)
    return Camera(name, w, h, K, d, look_at(center, target))


def stereo_pair(baseline=123.0, depth=600.0):
    """Webcam-like pair, left camera = world, with distortion."""
    left = Camera("left", 1280, 720, np.array([[900.0, 0, 641.3], [0, 901.0, 358.2], [0, 0, 1]]),
                  [-0.11, 0.06, 0.0012, -0.0007, -0.012])
    right = make_camera("right", [baseline, 0.0, 0.0], [baseline * 0.45, 0.0, depth],
                        dist=[-0.09, 0.04, -0.0005, 0.0009, 0.0])
    return [left, right]


def four_rig():
    target = [0.0, 0.0, 650.0]
    centres = [[-160, -110, 0], [160, -110, 10], [-150, 120, -5], [170, 100, 0]]
    dists = [[-0.1, 0.05, 0.001, 0.0, -0.01], [-0.08, 0.02, 0.0, 0.001, 0.0],
             [0.05, -0.02, 0.0, 0.0, 0.0], [-0.12, 0.07, -0.001, -0.001, 0.0]]
    return [make_camera(f"cam{i + 1}", c, target, f=1500.0, size=(2592, 1920), dist=d)
            for i, (c, d) in enumerate(zip(centres, dists))]


def random_points(rng, n, depth=600.0):
    return rng.uniform([-80, -50, depth - 80], [80, 50, depth + 80], (n, 3))


# -- midpoint -------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_pair_exact_noise_free_with_distortion(seed):
    rng = np.random.default_rng(seed)
    cams = stereo_pair()
    X = random_points(rng, 300)
    px = [c.project(X) for c in cams]
    res = triangulate_pair(cams[0], cams[1], px[0], px[1])
    assert res.valid.all()
    assert np.abs(res.points - X).max() < 1e-9
    assert res.error_mm.max() < 1e-9
    # ray parameters are distances from the camera centres
    np.testing.assert_allclose(res.s_a, np.linalg.norm(X - cams[0].center_world, axis=1),
                               atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_midpoint_error_is_skew_line_distance(seed):
    rng = np.random.default_rng(seed)
    n = 200
    da = rng.normal(size=(n, 3))
    db = rng.normal(size=(n, 3))
    da /= np.linalg.norm(da, axis=1, keepdims=True)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    nrm = np.cross(da, db)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    mid = rng.uniform(-500, 500, (n, 3))
    half = rng.uniform(0.0, 20.0, n)
    s = rng.uniform(10, 1000, n)
    t = rng.uniform(10, 1000, n)
    oa = mid + half[:, None] * nrm - s[:, None] * da
    ob = mid - half[:, None] * nrm - t[:, None] * db
    # non-unit directions are accepted
    res = triangulate_midpoint(oa, 3.0 * da, ob, 0.5 * db)
    analytic = np.abs(np.sum((ob - oa) * nrm, axis=1))  # |(o_b - o_a) . n|
    np.testing.assert_allclose(res.error_mm, analytic, atol=1e-9)
    np.testing.assert_allclose(res.error_mm, 2 * half, atol=1e-9)
    np.testing.assert_allclose(res.points, mid, atol=1e-9)
    np.testing.assert_allclose(res.s_a, s, atol=1e-9)
    np.testing.assert_allclose(res.s_b, t, atol=1e-9)
    assert res.valid.all() and not res.behind.any() and not res.parallel.any()


def _rotate_about(v, axis, angle):
    axis = axis / np.linalg.norm(axis)
    return (v * np.cos(angle) + np.cross(axis, v) * np.sin(angle)
            + axis * (axis @ v) * (1 - np.cos(angle)))


def test_near_parallel_and_parallel_flagged():
    da = np.array([[0.0, 0.0, 1.0]] * 4)
    db = np.stack([_rotate_about(da[0], np.array([0.0, 1.0, 0.0]), a)
                   for a in (0.0, 1e-8, 5e-4, 0.1)])
    oa = np.zeros((4, 3))
    ob = np.array([[10.0, 0, 0]] * 4)
    with np.errstate(all="raise"):  # no floating-point warnings escape
        res = triangulate_midpoint(oa, da, ob, db)
    assert res.parallel.tolist() == [True, True, False, False]
    assert np.isnan(res.points[:2]).all()
    assert not res.valid[:2].any()
    np.testing.assert_allclose(res.error_mm[0], 10.0)  # distance between the parallel lines
    np.testing.assert_allclose(res.angle_rad, [0.0, 1e-8, 5e-4, 0.1], atol=1e-12)
    strict = triangulate_midpoint(oa, da, ob, db, min_angle_rad=1e-3)
    assert strict.parallel.tolist() == [True, True, True, False]


def test_behind_flagged():
    # rays from two cameras that meet behind the first camera
    oa = np.array([[0.0, 0, 0], [0.0, 0, 0]])
    ob = np.array([[100.0, 0, 0], [100.0, 0, 0]])
    target = np.array([[50.0, 0, -300.0], [50.0, 0, 300.0]])
    da = np.array([[0.0, 0, 1.0], target[1] - oa[1]])  # first: looks away from the target
    da[0] = -(target[0] - oa[0])
    db = target - ob
    res = triangulate_midpoint(oa, da, ob, db)
    assert res.behind.tolist() == [True, False]
    assert res.valid.tolist() == [False, True]
    assert res.s_a[0] < 0
    np.testing.assert_allclose(res.points[0], target[0], atol=1e-9)


def test_nan_inputs_do_not_crash():
    cams = stereo_pair()
    px = np.array([[np.nan, np.nan], [640.0, 360.0]])
    res = triangulate_pair(cams[0], cams[1], px, px)
    assert not res.valid[0]
    assert np.isnan(res.points[0]).all()


def test_midpoint_bad_shapes():
    good = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"origins_a: expected shape \(N, 3\)"):
        triangulate_midpoint(np.zeros(3), good, good, good)
    with pytest.raises(ValueError, match=r"dirs_b: expected shape \(3, 3\)"):
        triangulate_midpoint(good, good, good, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="min_angle_rad"):
        triangulate_midpoint(good, good, good, good, min_angle_rad=-1.0)
    cams = stereo_pair()
    with pytest.raises(ValueError, match=r"px_b: expected shape \(2, 2\)"):
        triangulate_pair(cams[0], cams[1], np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"px_a: expected shape \(N, 2\)"):
        triangulate_pair(cams[0], cams[1], np.zeros((2, 3)), np.zeros((2, 3)))


# -- DLT and refinement -------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_dlt_and_refine_exact_four_cameras_with_missing(seed):
    rng = np.random.default_rng(seed)
    cams = four_rig()
    X = random_points(rng, 200, depth=650.0)
    px = np.stack([c.project(X) for c in cams])
    # drop random observations, keeping >= 2 per point; the last point keeps one only
    drop = rng.random((4, len(X))) < 0.3
    drop[:, drop.sum(axis=0) > 2] = False
    drop[:, -1] = [False, True, True, True]
    px[drop] = np.nan
    Xd = triangulate_dlt(cams, px)
    assert np.isnan(Xd[-1]).all()
    assert np.abs(Xd[:-1] - X[:-1]).max() < 1e-9
    start = Xd + rng.normal(0, 2.0, Xd.shape)
    ref = refine_points(cams, px, start)
    assert np.abs(ref.points[:-1] - X[:-1]).max() < 1e-9
    assert ref.rms_px[:-1].max() < 1e-9
    assert ref.converged[:-1].all()
    assert np.isnan(ref.points[-1]).all() and np.isnan(ref.rms_px[-1])
    np.testing.assert_array_equal(ref.n_views, (~drop).sum(axis=0))


def test_dlt_single_point_list_input_and_cv2_reference():
    rng = np.random.default_rng(7)
    cams = stereo_pair()
    X = random_points(rng, 50)
    px = [c.project(X) for c in cams]
    one = triangulate_dlt(cams, [p[:1] for p in px])
    assert one.shape == (1, 3)
    np.testing.assert_allclose(one[0], X[0], atol=1e-9)
    # cv2.triangulatePoints on the undistorted pixels with P = K [R | t]
    ideal = [c.undistort_points(p) for c, p in zip(cams, px)]
    h = cv2.triangulatePoints(cams[0].projection_matrix(), cams[1].projection_matrix(),
                              ideal[0].T, ideal[1].T)
    ref = (h[:3] / h[3]).T
    np.testing.assert_allclose(triangulate_dlt(cams, px), ref, atol=1e-6)


def test_refine_reduces_reprojection_error_with_noise():
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        cams = four_rig()
        X = random_points(rng, 100, depth=650.0)
        px = np.stack([c.project(X) for c in cams]) + rng.normal(0, 0.5, (4, 100, 2))
        Xd = triangulate_dlt(cams, px)
        before = refine_points(cams, px, Xd, max_iterations=0).rms_px
        after = triangulate_points(cams, px)
        assert np.all(after.rms_px <= before + 1e-12)
        assert 0.2 < np.median(after.rms_px) < 0.7


def test_nviews_bad_input():
    cams = stereo_pair()
    with pytest.raises(ValueError, match="one \\(N, 2\\) array per camera"):
        triangulate_dlt(cams, [np.zeros((3, 2))])
    with pytest.raises(ValueError, match=r"pixels\[1\]: expected shape \(3, 2\)"):
        triangulate_dlt(cams, [np.zeros((3, 2)), np.zeros((4, 2))])
    with pytest.raises(ValueError, match=r"pixels: expected shape \(C, N, 2\)"):
        triangulate_dlt(cams, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="cameras"):
        triangulate_dlt([], [])
    with pytest.raises(ValueError, match=r"points0: expected shape \(3, 3\)"):
        refine_points(cams, np.zeros((2, 3, 2)), np.zeros((4, 3)))


# -- Jacobian and covariance --------------------------------------------------------

def test_projection_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    for cam in four_rig() + stereo_pair():
        X = random_points(rng, 20, depth=650.0)
        px, J = projection_jacobian(cam, X)
        np.testing.assert_allclose(px, cam.project(X), atol=1e-9)
        h = 1e-4
        num = np.stack([(cam.project(X + h * e) - cam.project(X - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=2)
        np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-8)
    behind = projection_jacobian(stereo_pair()[0], np.array([[0.0, 0.0, -100.0]]))
    assert np.isnan(behind[0]).all()


def _monte_carlo(cams, X, sigma, n, rng):
    px_true = [c.project(X[None, :])[0] for c in cams]
    pix = np.stack([p + rng.normal(0, sigma, (n, 2)) for p in px_true])
    est = triangulate_points(cams, pix).points
    return np.cov(est.T)


@pytest.mark.parametrize("rig", ["stereo", "four"])
def test_covariance_matches_monte_carlo(rig):
    rng = np.random.default_rng(11 if rig == "stereo" else 12)
    cams = stereo_pair(123.0, 600.0) if rig == "stereo" else four_rig()
    depth = 600.0 if rig == "stereo" else 650.0
    pts = np.array([[0.0, 0.0, depth], [40.0, -30.0, depth + 50], [-60.0, 25.0, depth - 60]])
    if rig == "stereo":
        pts[:, 0] += 61.5  # around the pair's middle
    pred = point_covariance(cams, pts, sigma_px=0.3)
    for X, P in zip(pts, pred):
        S = _monte_carlo(cams, X, 0.3, 10_000, rng)
        ratio = np.diag(S) / np.diag(P)
        assert np.all(np.abs(ratio - 1) < 0.10), ratio
        # off-diagonals agree too (correlation within 0.05)
        corr_s = S / np.sqrt(np.outer(np.diag(S), np.diag(S)))
        corr_p = P / np.sqrt(np.outer(np.diag(P), np.diag(P)))
        assert np.abs(corr_s - corr_p).max() < 0.05


def test_covariance_from_pixels_and_missing_views():
    rng = np.random.default_rng(5)
    cams = four_rig()
    X = random_points(rng, 10, depth=650.0)
    px = np.stack([c.project(X) for c in cams])
    px[2:, 0] = np.nan  # point 0 seen by two cameras only
    px[1:, 1] = np.nan  # point 1 seen by one camera: undetermined
    from_px = point_covariance(cams, px, sigma_px=0.3)
    obs = np.all(np.isfinite(px), axis=2)
    from_pts = point_covariance(cams, X, sigma_px=0.3, observed=obs)
    np.testing.assert_allclose(from_px[[0, *range(2, 10)]], from_pts[[0, *range(2, 10)]],
                               rtol=1e-6)
    assert np.isnan(from_px[1]).all()
    # fewer views -> larger uncertainty
    full = point_covariance(cams, X, sigma_px=0.3)
    assert np.trace(from_pts[0]) > np.trace(full[0])
    # covariance scales with sigma^2
    np.testing.assert_allclose(point_covariance(cams, X, sigma_px=0.6), 4 * full)


def test_covariance_bad_input():
    cams = stereo_pair()
    with pytest.raises(ValueError, match="sigma_px"):
        point_covariance(cams, np.zeros((1, 3)), sigma_px=0.0)
    with pytest.raises(ValueError, match=r"observed: expected shape \(2, 1\)"):
        point_covariance(cams, np.array([[0.0, 0, 600]]), sigma_px=0.3,
                         observed=np.ones((3, 1), bool))
    with pytest.raises(ValueError, match=r"pixels_or_points: expected shape \(N, 3\)"):
        point_covariance(cams, np.zeros((4, 2)), sigma_px=0.3)
