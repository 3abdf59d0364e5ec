import numpy as np
import pytest

from _patient import four_camera_rig
from opticnav.geometry.camera import Camera
from opticnav.geometry.pose import (
    point_covariance_under_pose,
    refine_pose,
    refine_pose_weighted,
)
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import rotation_angle
from opticnav.geometry.triangulation import point_covariance, triangulate_points


def _cams():
    K = np.array([[1400.0, 0, 950], [0, 1400, 530], [0, 0, 1]])
    d = np.array([0.05, -0.1, 0.001, 0.0005, 0.02])
    left = Camera("left", 1920, 1080, K, d)
    right = Camera("right", 1920, 1080, K, d, Rigid3.from_rodrigues([0, -0.1, 0], [-123, 0, 0]))
    return left, right


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refine_pose_recovers_a_perturbed_pose(seed):
    rng = np.random.default_rng(seed)
    cams = _cams()
    X = rng.uniform(-20, 20, (8, 3))
    truth = Rigid3.from_rodrigues(rng.normal(0, 0.3, 3), [5, -10, 600])
    obs = [(c, X, c.project(truth.apply(X))) for c in cams]
    start = Rigid3.from_rodrigues(truth.rvec + rng.normal(0, 0.02, 3),
                                  truth.t + rng.normal(0, 2, 3))
    pose, rms = refine_pose(obs, start)
    assert rms < 1e-6
    assert np.linalg.norm(pose.t - truth.t) < 1e-6
    assert np.abs(pose.R - truth.R).max() < 1e-9


def test_refine_pose_with_noise_and_one_camera_per_point():
    rng = np.random.default_rng(4)
    left, right = _cams()
    X = rng.uniform(-20, 20, (12, 3))
    truth = Rigid3.from_rodrigues([0.1, 0.2, 0.3], [0, 0, 550])
    obs = [(left, X[:6], left.project(truth.apply(X[:6])) + rng.normal(0, 0.1, (6, 2))),
           (right, X[6:], right.project(truth.apply(X[6:])) + rng.normal(0, 0.1, (6, 2)))]
    pose, rms = refine_pose(obs, truth)
    assert 0.03 < rms < 0.2  # the residual is the pixel noise, not zero
    assert np.linalg.norm(pose.t - truth.t) < 1.0


def test_refine_pose_bad_input():
    left, _ = _cams()
    with pytest.raises(ValueError, match="at least one"):
        refine_pose([], Rigid3())
    with pytest.raises(ValueError, match=r"pixels: expected shape \(3, 2\)"):
        refine_pose([(left, np.zeros((3, 3)), np.zeros((2, 2)))], Rigid3())


# -- covariance-weighted pose ---------------------------------------------------------------

def _four_cameras():
    """A C-arm's 2x2 cameras 650 mm from the skin (f 3450 px, slight distortion)."""
    return list(four_camera_rig().cameras)


def _skin_points(rng, n=150):
    return np.column_stack([rng.uniform(-90, 90, n), rng.uniform(-120, 120, n),
                            650 + rng.normal(0, 2, n)])


def test_refine_pose_weighted_exact_without_noise():
    rng = np.random.default_rng(1)
    cams = _four_cameras()
    X = _skin_points(rng)
    truth = Rigid3.from_rodrigues([0.03, -0.02, 0.04], [5, -8, 3])
    px = np.stack([c.project(truth.apply(X)) for c in cams])
    px[0, :40] = np.nan  # some points seen by fewer cameras, some by one
    px[1:3, 40:60] = np.nan
    px[1:, 60:70] = np.nan
    S = np.broadcast_to(0.001 * np.eye(3), (len(X), 3, 3))
    r = refine_pose_weighted(cams, X, px, Rigid3(), sigma_px=0.1, point_covariance=S)
    assert r
    assert rotation_angle(r.world_from_object.R @ truth.R.T) < 1e-9
    assert np.abs(r.world_from_object.t - truth.t).max() < 1e-6
    assert np.nanmax(r.chi2) < 1e-8
    assert np.array_equal(r.dof, 2.0 * np.isfinite(px[..., 0]).sum(axis=0))


def test_refine_pose_weighted_covariance_is_the_monte_carlo_one():
    """Pixel noise at the reference and in the frame: the pose's predicted covariance,
    propagated to a target 60 mm under the skin, matches the Monte-Carlo scatter; chi2 per
    degree of freedom is ~1 (the whitening is right)."""
    rng = np.random.default_rng(2)
    cams = _four_cameras()
    X = _skin_points(rng, 120)
    sigma = 0.15
    clean = np.stack([c.project(X) for c in cams])
    truth = Rigid3.from_rodrigues([0.03, -0.02, 0.04], [5, -8, 3])
    moved = np.stack([c.project(truth.apply(X)) for c in cams])
    target = np.array([0.0, 0.0, 710.0])
    errs, covs, chi = [], [], []
    for _ in range(150):
        ref = triangulate_points(cams, clean + rng.normal(0, sigma, clean.shape)).points
        S = point_covariance(cams, ref, sigma_px=sigma)
        px = moved + rng.normal(0, sigma, moved.shape)
        px[0, :30] = np.nan
        px[1:, 30:45] = np.nan  # seen once
        r = refine_pose_weighted(cams, ref, px, Rigid3(), sigma_px=sigma, point_covariance=S)
        pose = r.world_from_object
        errs.append(pose.apply(target[None])[0] - truth.apply(target[None])[0])
        covs.append(point_covariance_under_pose(pose, r.covariance, target))
        chi.append(r.cost / (np.sum(r.dof[np.isfinite(r.chi2)]) - 6))
    mc = np.cov(np.array(errs).T)
    pred = np.mean(covs, axis=0)
    assert np.trace(mc) == pytest.approx(np.trace(pred), rel=0.25)
    assert np.mean(chi) == pytest.approx(1.0, abs=0.1)


def test_refine_pose_weighted_failures():
    cams = _four_cameras()
    X = _skin_points(np.random.default_rng(0), 5)
    px = np.stack([c.project(X) for c in cams])
    px[:, 2:] = np.nan
    assert not refine_pose_weighted(cams, X, px, Rigid3(), sigma_px=0.1)
    with pytest.raises(ValueError, match="pixels"):
        refine_pose_weighted(cams, X, px[:2], Rigid3(), sigma_px=0.1)
    with pytest.raises(ValueError, match="sigma_px"):
        refine_pose_weighted(cams, X, px, Rigid3(), sigma_px=0.0)
