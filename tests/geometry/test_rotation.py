"""Unit tests of opticnav.geometry.rotation: printed rotations and the tolerances."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import (
    PRINTED_ROTATION_TOL,
    ROTATION_TOL,
    matrix_from_quaternion,
    orthonormality_error,
    project_to_rotation,
    rotation_from_printed,
)


def test_rigid3_stays_strict():
    R = np.round(matrix_from_quaternion([0.3, 0.1, -0.5, 0.8]), 4)
    with pytest.raises(ValueError, match="not orthonormal"):
        Rigid3(R)


def test_printed_tolerance_separates_4_from_3_decimals():
    """The tolerance fits 4-decimal printouts (all of them) and refuses 3 (nearly all)."""
    rng = np.random.default_rng(11)  # not the seed the tolerance was chosen on
    Rs = [matrix_from_quaternion(q) for q in rng.normal(size=(2000, 4))]
    dev4 = np.array([orthonormality_error(np.round(R, 4)) for R in Rs])
    dev3 = np.array([orthonormality_error(np.round(R, 3)) for R in Rs])
    assert np.all(dev4 <= PRINTED_ROTATION_TOL)
    assert np.mean(dev3 > PRINTED_ROTATION_TOL) > 0.99


@pytest.mark.parametrize("decimals", [4, 5, 8, 17])
def test_rotation_from_printed(decimals):
    rng = np.random.default_rng(100 + decimals)
    for q in rng.normal(size=(50, 4)):
        R = matrix_from_quaternion(q)
        Rp = np.round(R, decimals)
        got, dev = rotation_from_printed(Rp)
        assert dev == orthonormality_error(Rp)
        assert orthonormality_error(got) < 1e-14 and np.linalg.det(got) > 0
        if dev <= 1e-12:
            assert got is Rp or np.array_equal(got, Rp)  # exact already: unchanged
        else:
            np.testing.assert_allclose(got, project_to_rotation(Rp), atol=1e-15)
        # nearest rotation to the printed matrix: no farther from it than the true R is
        assert np.linalg.norm(got - Rp) <= np.linalg.norm(R - Rp) + 1e-15


@pytest.mark.parametrize(("M", "reason"), [
    (np.diag([1.0, 1.0, -1.0]), "reflection"),
    (1.001 * np.eye(3), "not a rotation"),
    (np.zeros((3, 3)), "not a rotation"),
])
def test_rotation_from_printed_rejects(M, reason):
    with pytest.raises(ValueError, match=f"R: .*{reason}"):
        rotation_from_printed(M, "R")
    assert ROTATION_TOL < PRINTED_ROTATION_TOL
