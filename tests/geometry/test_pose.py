import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.pose import refine_pose
from opticnav.geometry.rigid import Rigid3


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
