"""The rigid motion of a deforming skin patch (skin.patch_motion)."""

import math

import numpy as np
import pytest

from opticnav.geometry.pose import point_covariance_under_pose
from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.rotation import matrix_from_rodrigues, rotation_angle
from opticnav.skin.patch_motion import patch_rigid_motion

R0, AXIS_Z, BREATH = 320.0, 650.0 + 320.0, 1.7
MOTION = Rigid3(matrix_from_rodrigues(np.radians([1.2, -2.0, 0.8])), np.array([4.0, -6.0, 3.0]))


def _cylinder(u_mm, v_mm):
    """Points of the cylinder (axis along x, radius R0) at arc length u across, x = v."""
    th = u_mm / R0
    X = np.column_stack([v_mm, R0 * np.sin(th), AXIS_Z - R0 * np.cos(th)])
    radial = np.column_stack([np.zeros_like(th), np.sin(th), -np.cos(th)])
    return X, radial


def _breathing(X, radial):
    """The moved skin: breathing (the radius grows, the skin stretches), then MOTION."""
    return MOTION.apply(X + BREATH * radial)


def _patch_truth():
    """The least-squares rigid motion of the whole patch (a dense uniform sampling)."""
    u, v = np.meshgrid(np.arange(-85, 85.1, 1.0), np.arange(-120, 120.1, 1.0))
    X, radial = _cylinder(u.ravel(), v.ravel())
    return align(X, _breathing(X, radial)).dst_from_src


def _features(rng, n=300):
    """Features crowded in one corner of the patch (70 %), the rest anywhere; the patch's
    corners are always among them (its extent is the whole patch)."""
    k = int(0.7 * n)
    u = np.r_[rng.uniform(20, 85, k), rng.uniform(-85, 85, n - k - 4), [-85, -85, 85, 85]]
    v = np.r_[rng.uniform(40, 120, k), rng.uniform(-120, 120, n - k - 4), [-120, 120, -120, 120]]
    return _cylinder(u, v)


def _errors(pose, truth):
    t = np.array([0.0, 0.0, 710.0])  # 60 mm under the skin
    return (float(np.linalg.norm(pose.apply(t[None]) - truth.apply(t[None]))),
            math.degrees(rotation_angle(pose.R @ truth.R.T)))


def _fit(X, Y, pose0, sigma_mm, **kw):
    n = len(X)
    S = np.broadcast_to(np.eye(3) * sigma_mm ** 2, (n, 3, 3)).copy() if np.ndim(sigma_mm) == 0 \
        else np.einsum("n,ij->nij", np.asarray(sigma_mm) ** 2, np.eye(3))
    opts = dict(degree=2, cutoff=4.685, step_mm=4.0) | kw
    return patch_rigid_motion(X, Y, pose0, information=np.linalg.inv(S), covariance=S, **opts)


def test_the_patch_motion_does_not_depend_on_where_the_features_lie():
    """A breathing cylinder's rigid motion is the whole patch's; the features' own
    least-squares fit is the motion of where they crowd. Exact positions."""
    truth = _patch_truth()
    for seed in (1, 2):
        X, radial = _features(np.random.default_rng(seed))
        Y = _breathing(X, radial)
        own = align(X, Y).dst_from_src
        pm = _fit(X, Y, own, 0.05)
        assert pm and pm.degree == 2 and min(pm.factors) > 0.9, pm.factors  # the stretch is kept
        e_patch, e_own = _errors(pm.pose, truth), _errors(own, truth)
        assert e_patch[0] < 0.003 and e_patch[1] < 0.001, (e_patch, e_own)
        assert e_own[0] > 5 * e_patch[0] and e_own[1] > 5 * e_patch[1], (e_patch, e_own)


def test_noisy_features_count_less():
    """A third of the features 8 times noisier (a highlight, a stain's edge): the robust
    field fit gives them less weight, the pose errs less than without (the same
    features, noise and covariances)."""
    truth = _patch_truth()
    gains = []
    for seed in (3, 4, 5):
        rng = np.random.default_rng(seed)
        X, radial = _features(rng)
        sig = np.where(rng.random(len(X)) < 1 / 3, 0.4, 0.05)
        Y = _breathing(X, radial) + rng.normal(0, 1, X.shape) * sig[:, None]
        pose0 = align(X, Y).dst_from_src
        robust = _fit(X, Y, pose0, 0.05)
        plain = _fit(X, Y, pose0, 0.05, cutoff=1e9)
        assert robust and plain
        assert np.mean(robust.weights[sig > 0.1]) < 0.5 * np.mean(robust.weights[sig < 0.1])
        gains.append(_errors(plain.pose, truth)[0] / _errors(robust.pose, truth)[0])
    assert min(gains) > 1.0 and np.mean(gains) > 1.5, gains


def test_covariance_predicts_the_scatter():
    """Without the robust weights the estimator is linear in the points: its covariance
    at a target 60 mm under the skin matches the scatter over noise draws."""
    rng = np.random.default_rng(6)
    X, radial = _features(rng, n=120)
    Y0 = _breathing(X, radial)
    pose0 = align(X, Y0).dst_from_src
    t = np.array([0.0, 0.0, 710.0])
    pts, pred = [], None
    for _ in range(60):
        pm = _fit(X, Y0 + rng.normal(0, 0.1, X.shape), pose0, 0.1, cutoff=1e9, step_mm=8.0)
        pts.append(pm.pose.apply(t[None])[0])
        pred = np.trace(point_covariance_under_pose(pm.pose, pm.covariance, t))
    measured = np.trace(np.cov(np.array(pts).T))
    assert 0.6 < measured / pred < 1.5, (measured, pred)


def test_too_few_or_degenerate_points_are_falsy():
    rng = np.random.default_rng(7)
    X, radial = _features(rng, n=40)
    Y = _breathing(X, radial)
    assert _fit(X, Y, Rigid3(), 0.05).degree == 2
    assert _fit(X[:20], Y[:20], Rigid3(), 0.05).degree == 1
    assert not _fit(X[:11], Y[:11], Rigid3(), 0.05)
    line = np.column_stack([np.linspace(-50, 50, 30), np.zeros(30), np.full(30, 650.0)])
    assert not _fit(line, line, Rigid3(), 0.05)
    with pytest.raises(ValueError, match="information"):
        patch_rigid_motion(X, Y, Rigid3(), information=np.zeros((3, 3, 3)),
                           covariance=np.zeros((40, 3, 3)), degree=2, cutoff=4.685,
                           step_mm=4.0)


def test_a_rigid_patch_keeps_the_simpler_model():
    """A rigid plane (no stretch), features crowded in a corner, depth three times noisier
    than the plane: the stretch the higher degrees would fit is noise, so the selection
    shrinks it away (small factors) and the pose errs less than the fixed quadratic field.
    On the stretching cylinder (the first test) the same data keep the full field."""
    rng = np.random.default_rng(8)
    err = {"fixed": [], "shrink": []}
    factors = []
    for _ in range(16):
        X, _ = _features(rng, n=140)
        X = np.column_stack([X[:, 0], X[:, 1], np.full(len(X), 650.0)])  # flattened
        sd = np.where(rng.random(len(X)) < 0.5, 0.03, 0.08)
        S = np.einsum("n,ij->nij", sd ** 2, np.diag([1.0, 1.0, 9.0]))
        Y = MOTION.apply(X) + rng.normal(0, 1, X.shape) * np.sqrt(np.diagonal(S, axis1=1, axis2=2))
        pose0 = align(X, Y).dst_from_src
        for sel in err:
            pm = patch_rigid_motion(X, Y, pose0, information=np.linalg.inv(S), covariance=S,
                                    degree=2, cutoff=4.685, step_mm=8.0, selection=sel)
            err[sel].append(_errors(pm.pose, MOTION)[1])
            if sel == "shrink":
                factors.append(pm.factors)
    rms = {k: math.sqrt(np.mean(np.square(v))) for k, v in err.items()}
    assert rms["shrink"] < 0.95 * rms["fixed"], rms
    assert np.mean(factors, axis=0).max() < 0.6, np.mean(factors, axis=0)
