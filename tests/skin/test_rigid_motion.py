"""The patient's rigid motion from a frame's grid pixels (opticnav.skin.rigid_motion), on
synthetic grids: projected 3-D points with a known rigid motion, pixel noise and outliers."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from _patient import four_camera_rig, frame_pixels, synthetic_grid
from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.rotation import rotation_angle
from opticnav.geometry.triangulation import point_covariance
from opticnav.skin.rigid_motion import STATUS_LOST, MotionOptions, estimate_motion

RIG = four_camera_rig()
MOTION = Rigid3.from_rodrigues([0.03, -0.02, 0.035], [4.0, -6.0, 2.5])  # ~3 deg, ~8 mm


def _target_error(est, grid) -> float:
    t = grid.target_mm[None]
    return float(np.linalg.norm(est.world_k_from_reference.apply(t) - MOTION.apply(t)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_the_motion_with_outliers(seed):
    rng = np.random.default_rng(seed)
    grid, X = synthetic_grid(RIG, rng)
    px = frame_pixels(RIG, X, MOTION, rng)
    bad = rng.random(len(X)) < 0.2  # wrong matches: 20 px off in one camera
    cam = rng.integers(0, 4, len(X))
    px[cam[bad], np.flatnonzero(bad)] += rng.normal(0, 20, (bad.sum(), 2))
    px[0, :30] = np.nan  # hidden in one camera
    px[1:, 30:40] = np.nan  # seen by one camera only
    est = estimate_motion(grid, RIG.cameras, px, options=MotionOptions(),
                          rng=np.random.default_rng(seed))
    assert est, est.reason
    # the wrong observations are not used; nearly all good ones are
    wrong = np.zeros_like(est.used)
    wrong[cam[bad], np.flatnonzero(bad)] = True
    found = np.isfinite(px[..., 0])
    assert not np.any(est.used & wrong)
    assert np.count_nonzero(est.used & ~wrong) >= 0.98 * np.count_nonzero(found & ~wrong)
    err = _target_error(est, grid)
    assert err < 4 * est.uncertainty_mm and err < 0.05
    # (rigid points, 0.25 px noise: over seeds 0-11 the rotation error is 0.007 deg RMS,
    # 0.010-0.012 deg at most, for the patch's pose and the points' own fit alike)
    assert np.degrees(rotation_angle(est.world_k_from_reference.R @ MOTION.R.T)) < 0.015
    assert 0.2 < est.chi2_per_dof < 1.5  # the covariances hold the noise (model error: < 1)
    assert est.residual_mm < 0.1 and est.spread_mm > 40


def test_a_wrong_view_along_the_epipolar_line_does_not_spoil_the_residual():
    """Features seen in two cameras only, one of the views wrong ALONG the epipolar line
    (what the other camera sees of a point 20 mm deeper): the pair triangulates with no
    reprojection error, 20 mm off. The wrong views are rejected, the features keep
    their good view, and the 3-D residual is of the inlier views only: the pose is
    trusted and exact (it was LOST, the residual ~4 mm, when the residual triangulated
    every view found)."""
    rng = np.random.default_rng(7)
    grid, X = synthetic_grid(RIG, rng)
    px = frame_pixels(RIG, X, MOTION, rng)
    bad = np.arange(12)
    moved = MOTION.apply(X[bad])
    c0 = RIG.cameras[0]
    centre = c0.cam_from_world.inverse().t
    ray = (moved - centre) / np.linalg.norm(moved - centre, axis=1)[:, None]
    px[1, bad] = RIG.cameras[1].project(moved + 20.0 * ray)
    px[2:, bad] = np.nan
    est = estimate_motion(grid, RIG.cameras, px, options=MotionOptions(),
                          rng=np.random.default_rng(7))
    assert est, est.reason
    assert not est.used[1, bad].any() and est.used[0, bad].all()
    assert est.residual_mm < 0.1
    assert _target_error(est, grid) < 0.05


def test_too_few_features_is_lost():
    rng = np.random.default_rng(3)
    grid, X = synthetic_grid(RIG, rng, n=40)
    px = frame_pixels(RIG, X, MOTION, rng)
    px[:, 8:] = np.nan
    est = estimate_motion(grid, RIG.cameras, px, options=MotionOptions(), rng=rng)
    assert est.status == STATUS_LOST and est.world_k_from_reference is None
    assert "too few" in est.reason


def test_poor_spread_is_lost():
    """Features along a 4 mm wide strip: the rotation about the strip is poorly defined;
    the pose is not trusted (spread), whatever it is."""
    rng = np.random.default_rng(4)
    n = 60
    line = np.column_stack([rng.uniform(-100, 100, n), rng.uniform(-2, 2, n),
                            650 + rng.normal(0, 0.5, n)])
    grid, X = synthetic_grid(RIG, rng, points=line)
    est = estimate_motion(grid, RIG.cameras, frame_pixels(RIG, X, MOTION, rng),
                          options=MotionOptions(), rng=rng)
    assert not est and "spread" in est.reason


def test_non_rigid_residual_is_lost():
    """The frame's points are stretched by 1 % (not a rigid motion): the residual is far
    beyond what the covariances allow, and the frame is LOST."""
    rng = np.random.default_rng(5)
    grid, X = synthetic_grid(RIG, rng)
    c = X.mean(axis=0)
    stretched = c + (X - c) * np.array([1.01, 0.99, 1.0])
    est = estimate_motion(grid, RIG.cameras, frame_pixels(RIG, stretched, MOTION, rng),
                          options=MotionOptions(), rng=rng)
    assert not est


def test_large_uncertainty_is_lost():
    rng = np.random.default_rng(6)
    grid, X = synthetic_grid(RIG, rng)
    px = frame_pixels(RIG, X, MOTION, rng)
    est = estimate_motion(grid, RIG.cameras, px, options=MotionOptions(
        max_uncertainty_mm=0.001), rng=rng)
    assert not est and "uncertainty" in est.reason
    assert est.candidate is not None  # the rejected pose, for diagnostics only


@pytest.mark.parametrize("seed", range(6))
def test_garbage_is_never_a_wrong_trusted_pose(seed):
    """Most matches wrong (random pixels near the right ones, as a hand over the skin
    gives): the result is LOST or accurate, never a trusted wrong pose."""
    rng = np.random.default_rng(10 + seed)
    grid, X = synthetic_grid(RIG, rng)
    px = frame_pixels(RIG, X, MOTION, rng)
    keep = rng.random(len(X)) < 0.08
    px[:, ~keep] += rng.normal(0, 6, (4, np.count_nonzero(~keep), 2))
    est = estimate_motion(grid, RIG.cameras, px, options=MotionOptions(), rng=rng)
    assert not est or _target_error(est, grid) < 0.5


def test_options_validated():
    for bad in ({"min_inliers": 2}, {"max_uncertainty_mm": 0}, {"inlier_quantile": 1.0},
                {"model_error_mm": -1.0}, {"min_inlier_ratio": 1.5},
                {"patch_selection": "bic"}, {"patch_degree": 4}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MotionOptions(**bad)
    rng = np.random.default_rng(0)
    grid, X = synthetic_grid(RIG, rng, n=20)
    with pytest.raises(ValueError, match="pixels"):
        estimate_motion(grid, RIG.cameras, np.zeros((4, 3, 2)), options=MotionOptions(),
                        rng=rng)


def test_a_breathing_cylinder_gets_its_patch_motion():
    """The skin of a breathing cylinder (radius 320 mm, 1.7 mm radially out: a stretch of
    0.5 % across the patch) is not rigid; its rigid motion is the least-squares fit of the
    whole patch (``evaluation.motion`` takes the truth's features; a dense uniform
    sampling here). The default pose is the patch's (``skin.patch_motion``; that it does
    not follow where the features crowd is tested there), also when one side of the
    patch is seen by two cameras only (poorly placed in depth there; the
    covariance-weighted maximum-likelihood pose follows the other side). Measured over
    seeds 11-15: 0.005-0.014 mm at the target, the features' own exact rigid fit
    0.004-0.028 mm, the ML pose 0.010-0.035 mm."""
    rng = np.random.default_rng(11)
    n, r0, breath = 300, 320.0, 1.7
    axis_z = 650.0 + r0

    def cylinder(u, v):
        th = u / r0
        return (np.column_stack([v, r0 * np.sin(th), axis_z - r0 * np.cos(th)]),
                np.column_stack([np.zeros_like(th), np.sin(th), -np.cos(th)]))

    u, v = rng.uniform(-85, 85, n), rng.uniform(-120, 120, n)
    X, _ = cylinder(u, v)
    grid, X = synthetic_grid(RIG, rng, points=X, sigma_px=0.05)
    seen = np.ones((4, n), bool)
    seen[2:, u > 0] = False  # one side of the patch: two cameras only
    grid = replace(grid, xy_px=np.where(seen[..., None], grid.xy_px, np.nan),
                   cov_mm2=point_covariance(RIG.cameras, grid.points_mm, sigma_px=0.05,
                                            observed=seen))
    _, radial = cylinder(u, v)
    moved = MOTION.apply(X + breath * radial)
    uu, vv = np.meshgrid(np.arange(-85, 85.1, 1.0), np.arange(-120, 120.1, 1.0))
    D, Dr = cylinder(uu.ravel(), vv.ravel())
    truth = align(D, MOTION.apply(D + breath * Dr)).dst_from_src
    px = frame_pixels(RIG, moved, Rigid3(), rng, sigma_px=0.05)
    px[~seen] = np.nan
    t = grid.target_mm[None]
    est = estimate_motion(grid, RIG.cameras, px, options=MotionOptions(),
                          rng=np.random.default_rng(0))
    assert est, est.reason
    err = float(np.linalg.norm(est.world_k_from_reference.apply(t) - truth.apply(t)))
    assert err < 0.02, err
