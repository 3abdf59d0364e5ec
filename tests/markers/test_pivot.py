
import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues
from opticnav.markers.pivot import load_pose_matrices, pivot_calibration, pivot_calibration_ransac

DATA = SHARED_DATA / "sksurgery_pivot_calibration_ndi"


def synthetic_pivot(rng, n=200, tip=(10.0, -150.0, 5.0), pivot=(30.0, 20.0, -700.0)):
    tip, pivot = np.array(tip), np.array(pivot)
    poses = []
    for _ in range(n):
        R = matrix_from_rodrigues(rng.normal(0, 0.4, 3))
        poses.append(Rigid3(R, pivot - R @ tip).as_matrix())
    return np.array(poses), tip, pivot


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_on_noise_free_poses(seed):
    poses, tip, pivot = synthetic_pivot(np.random.default_rng(seed))
    r = pivot_calibration(poses)
    assert r
    assert np.abs(r.tip_body - tip).max() < 1e-9
    assert np.abs(r.pivot_world - pivot).max() < 1e-9
    assert r.residual_mm < 1e-9


def test_ransac_rejects_slipped_poses():
    rng = np.random.default_rng(5)
    poses, tip, pivot = synthetic_pivot(rng, n=300)
    poses[:40, :3, 3] += rng.normal(0, 15, (40, 3))  # the tip slipped
    plain = pivot_calibration(poses)
    rob = pivot_calibration_ransac(poses, max_error_mm=1.0, iterations=20, rng=rng)
    assert rob.inliers[40:].all() and not rob.inliers[:40].any()
    assert np.linalg.norm(rob.tip_body - tip) < 1e-6 < np.linalg.norm(plain.tip_body - tip)


def test_degenerate_and_bad_input():
    rng = np.random.default_rng(0)
    # rotations about one axis only: the tip is not observable along it
    poses = np.array([Rigid3(matrix_from_rodrigues([0, 0, a]), [0, 0, 0]).as_matrix()
                      for a in rng.uniform(-1, 1, 20)])
    assert not pivot_calibration(poses)
    assert not pivot_calibration(poses[:2])
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        pivot_calibration(np.zeros((5, 3, 4)))
    bad = np.tile(np.eye(4), (5, 1, 1))
    bad[:, 3, 0] = 1
    with pytest.raises(ValueError, match="last row"):
        pivot_calibration(bad)


def test_real_ndi_recording_matches_scikit_surgery():
    f = DATA / "pivot_matrices_all.txt"
    if not f.is_file():
        pytest.skip(f"{DATA} absent: real pivot recording not available")
    poses = load_pose_matrices(f)
    assert len(poses) == 1151
    r = pivot_calibration(poses)
    # the reference of SciKit-Surgery's own test (algebraic one-step, Yaniv 2015)
    assert r.residual_mm == pytest.approx(1.838, abs=1e-3)
    assert np.allclose(r.tip_body, [-14.476, 395.143, -7.558], atol=1e-3)
    assert np.allclose(r.pivot_world, [-805.285, -85.448, -2112.066], atol=1e-3)
    rob = pivot_calibration_ransac(poses, max_error_mm=4.0, iterations=10,
                                   min_inlier_fraction=0.25, rng=np.random.default_rng(0))
    assert rob.residual_mm < r.residual_mm
