"""The calibration's uncertainty propagated to triangulated points, against the analytic
answer of a parallel stereo pair."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.calib.uncertainty import (
    triangulation_covariance,
    triangulation_uncertainty,
    working_volume_points,
)
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3

K = np.array([[1400.0, 0, 960.0], [0, 1400.0, 540.0], [0, 0, 1]])


def _pair(baseline_mm=123.0):
    left = Camera("left", 1920, 1080, K, np.zeros(5))
    right = Camera("right", 1920, 1080, K, np.zeros(5),
                   Rigid3(np.eye(3), np.array([-baseline_mm, 0.0, 0.0])))
    return [left, right]


def test_a_baseline_sigma_is_a_depth_sigma_of_z_over_b():
    """z = f B / d at fixed pixels: sigma_z = z / B sigma_B on the left camera's axis."""
    cams = _pair()
    P = np.array([[0.0, 0.0, 600.0], [0.0, 0.0, 300.0]])
    C = triangulation_covariance(cams, np.array([[0.1 ** 2]]), [("right", "tx")], P)
    assert np.sqrt(C[:, 2, 2]) == pytest.approx(P[:, 2] / 123.0 * 0.1, rel=1e-6)
    assert np.abs(C[:, :2, :2]).max() < 1e-12  # nothing lateral on the axis


def test_a_principal_point_sigma_of_the_reference_moves_points_sideways_and_in_depth():
    """cx of the left camera off by s px at fixed pixels: the left ray turns by s / f and
    the disparity changes by s, so on the left axis dx = -z s / f, dz = z^2 s / (f B)."""
    cams = _pair()
    P = np.array([[0.0, 0.0, 600.0], [0.0, 0.0, 450.0]])
    C = triangulation_covariance(cams, np.array([[1.0]]), [("left", "cx")], P)
    np.testing.assert_allclose(np.sqrt(C[:, 0, 0]), P[:, 2] / 1400.0, rtol=1e-6)
    np.testing.assert_allclose(np.sqrt(C[:, 2, 2]), P[:, 2] ** 2 / (1400.0 * 123.0),
                               rtol=1e-6)
    u = triangulation_uncertainty(cams, np.array([[1.0]]), [("left", "cx")],
                                  distance_mm=600.0)
    V = working_volume_points(600.0)
    assert V[:, 2].min() == pytest.approx(550.0) and np.ptp(V[:, 0]) == pytest.approx(160.0)
    CV = triangulation_covariance(cams, np.array([[1.0]]), [("left", "cx")], V)
    assert u["rms_mm"] == pytest.approx(np.sqrt(np.mean(np.trace(CV, axis1=1, axis2=2))),
                                        rel=1e-9)
    with pytest.raises(ValueError, match="unknown parameter"):
        triangulation_covariance(cams, np.eye(1), [("left", "zz")], P)
