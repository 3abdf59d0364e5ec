"""Rotations and Rigid3 / align (rotation.py, rigid.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.rotation import (
    check_rotation,
    matrix_from_quaternion,
    matrix_from_rodrigues,
    project_to_rotation,
    quaternion_from_matrix,
    rodrigues_from_matrix,
    rotation_angle,
)

SEEDS = [0, 1, 2, 3]


def rotations(rng, n=30):
    """Random rotations plus the awkward ones (identity, tiny, near pi, exactly pi)."""
    Rs = list(Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix())
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for angle in (0.0, 1e-9, 1e-4, np.pi - 1e-6, np.pi):
        Rs.append(Rotation.from_rotvec(axis * angle).as_matrix())
    Rs.append(np.diag([1.0, -1.0, -1.0]))  # pi about x
    return Rs


@pytest.mark.parametrize("seed", SEEDS)
def test_rodrigues_vs_cv2_and_scipy(seed):
    rng = np.random.default_rng(seed)
    for R in rotations(rng):
        r = rodrigues_from_matrix(R)
        np.testing.assert_allclose(matrix_from_rodrigues(r), R, atol=1e-9)
        R_cv, _ = cv2.Rodrigues(r)
        np.testing.assert_allclose(R_cv, R, atol=1e-9)
        assert np.linalg.norm(r) <= np.pi + 1e-12
        np.testing.assert_allclose(rotation_angle(R), Rotation.from_matrix(R).magnitude(),
                                   atol=1e-7)
    for rv in rng.normal(size=(20, 3)):
        np.testing.assert_allclose(matrix_from_rodrigues(rv), cv2.Rodrigues(rv)[0], atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_quaternion_vs_scipy(seed):
    rng = np.random.default_rng(seed)
    for R in rotations(rng):
        q = quaternion_from_matrix(R)
        assert q[0] >= 0
        np.testing.assert_allclose(np.linalg.norm(q), 1.0)
        xyzw = Rotation.from_matrix(R).as_quat()
        ref = np.r_[xyzw[3], xyzw[:3]]
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9
        np.testing.assert_allclose(matrix_from_quaternion(q), R, atol=1e-12)
        np.testing.assert_allclose(matrix_from_quaternion(3.0 * q), R, atol=1e-12)


def test_rotation_bad_input():
    with pytest.raises(ValueError, match="not orthonormal"):
        check_rotation(np.diag([1.0, 1.0, 1.1]))
    with pytest.raises(ValueError, match="reflection"):
        check_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"R: expected shape \(3, 3\)"):
        check_rotation(np.eye(4))
    with pytest.raises(ValueError, match="NaN"):
        check_rotation(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="zero quaternion"):
        matrix_from_quaternion(np.zeros(4))
    with pytest.raises(ValueError, match=r"rvec: expected shape \(3,\)"):
        matrix_from_rodrigues(np.zeros(4))
    M = np.eye(3) + 1e-3 * np.arange(9).reshape(3, 3)
    R = project_to_rotation(M)
    check_rotation(R, tol=1e-12)
    ref = Rotation.align_vectors(M.T, np.eye(3))[0].as_matrix()  # nearest rotation
    np.testing.assert_allclose(R, ref, atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_rigid_compose_inverse_apply(seed):
    rng = np.random.default_rng(seed)
    Rs = Rotation.random(3, random_state=seed).as_matrix()
    b_from_a = Rigid3(Rs[0], rng.uniform(-100, 100, 3))
    c_from_b = Rigid3(Rs[1], rng.uniform(-100, 100, 3))
    x_a = rng.uniform(-500, 500, (10, 3))
    c_from_a = c_from_b @ b_from_a
    np.testing.assert_allclose(c_from_a.apply(x_a), c_from_b.apply(b_from_a.apply(x_a)),
                               atol=1e-9)
    np.testing.assert_allclose(c_from_a.as_matrix(), c_from_b.as_matrix() @ b_from_a.as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(b_from_a.inverse().apply(b_from_a.apply(x_a)), x_a, atol=1e-9)
    np.testing.assert_allclose((b_from_a @ b_from_a.inverse()).as_matrix(), np.eye(4),
                               atol=1e-12)
    ref = Rotation.from_matrix(Rs[0]).apply(x_a) + b_from_a.t
    np.testing.assert_allclose(b_from_a.apply(x_a), ref, atol=1e-9)
    np.testing.assert_allclose(b_from_a.apply_vectors(x_a), x_a @ Rs[0].T, atol=1e-9)
    # constructors
    T = Rigid3.from_matrix(b_from_a.as_matrix())
    np.testing.assert_array_equal(T.R, b_from_a.R)
    np.testing.assert_allclose(Rigid3.from_rodrigues(b_from_a.rvec, b_from_a.t).R, b_from_a.R,
                               atol=1e-12)
    np.testing.assert_allclose(Rigid3.from_quaternion(b_from_a.quaternion, b_from_a.t).R,
                               b_from_a.R, atol=1e-12)
    np.testing.assert_array_equal(Rigid3.identity().as_matrix(), np.eye(4))


def test_rigid_bad_input():
    with pytest.raises(ValueError, match="Rigid3.R"):
        Rigid3(np.ones((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"Rigid3.t: expected shape \(3,\)"):
        Rigid3(np.eye(3), np.zeros(4))
    with pytest.raises(ValueError, match="last row"):
        Rigid3.from_matrix(np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        Rigid3().apply(np.zeros(3))
    assert Rigid3().__matmul__(np.eye(4)) is NotImplemented


@pytest.mark.parametrize("seed", SEEDS)
def test_align_recovers_transform_and_scale(seed):
    rng = np.random.default_rng(seed)
    true = Rigid3(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-100, 100, 3))
    src = rng.uniform(-50, 50, (20, 3))
    dst = true.apply(src)
    a = align(src, dst)
    assert a
    np.testing.assert_allclose(a.dst_from_src.as_matrix(), true.as_matrix(), atol=1e-9)
    assert a.rms_mm < 1e-9
    np.testing.assert_allclose(a.apply(src), dst, atol=1e-9)
    s = align(src, 2.5 * dst, with_scale=True)
    np.testing.assert_allclose(s.scale, 2.5, rtol=1e-12)
    np.testing.assert_allclose(s.apply(src), 2.5 * dst, atol=1e-9)
    # noisy: residuals reported per point; weights can ignore a bad point
    noisy = dst + rng.normal(0, 0.1, dst.shape)
    noisy[0] += 50.0
    w = np.ones(20)
    w[0] = 0.0
    b = align(src, noisy, weights=w)
    assert np.abs(b.dst_from_src.t - true.t).max() < 0.2
    assert b.residuals_mm[0] > 40


def test_align_failures():
    src = np.zeros((2, 3))
    assert not align(src, src)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    res = align(line, line)
    assert not res and np.isnan(res.rms_mm)
    with pytest.raises(ValueError, match="nothing to apply"):
        res.apply(line)
    with pytest.raises(ValueError, match=r"dst: expected shape \(5, 3\)"):
        align(line, line[:4])
    with pytest.raises(ValueError, match="NaN"):
        align(np.full((4, 3), np.nan), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"weights: expected shape \(5,\)"):
        align(line, line, weights=np.ones(4))
