"""Bundle adjustment with the board's warp, on exact and noisy projections of warped boards."""

from __future__ import annotations

import numpy as np
import pytest

from _calib_views import SPEC, bowl, make_rig, synthetic_views
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.uncertainty import working_volume_points
from opticnav.calib.warp import BoardWarp
from opticnav.evaluation.poses import rig_triangulation_error

FAST = CalibrationOptions(holdout_folds=0)


def _focal_err(rig, true):
    return max(abs(rig[c.name].K[0, 0] / c.K[0, 0] - 1) for c in true.cameras)


def _pp_err(rig, true):
    return max(np.abs(rig[c.name].K[:2, 2] - c.K[:2, 2]).max() for c in true.cameras)


def test_exact_projections_of_a_bowl_recover_the_rig_and_the_warp():
    true = make_rig()
    views = synthetic_views(true, n_views=14, board_points=bowl(0.5), seed=3)
    rig, rep = calibrate_rig(views, options=FAST)
    assert rep.rms_px < 1e-4
    assert _focal_err(rig, true) < 1e-6 and _pp_err(rig, true) < 1e-3
    assert abs(rig.baseline_mm("cam0", "cam1") - 123.0) < 1e-4
    w = rep.board_warp
    assert w["depth_mm"] == pytest.approx(0.5, abs=1e-5)
    # the bowl r^2 / R^2 in the model's terms: kx = depth hx^2 / R^2
    assert w["kx_mm"] == pytest.approx(0.5 * 100 ** 2 / (100 ** 2 + 62.5 ** 2), abs=1e-5)
    assert "board warp" in rep.method and not any("warped" in m for m in rep.warnings)
    # the same views with the board taken as flat: the bias of issue 12 (0.5 % focal)
    flat, frep = calibrate_rig(views, options=CalibrationOptions(holdout_folds=0,
                                                                 estimate_warp=False))
    assert _focal_err(flat, true) > 0.002 and frep.board_warp is None


def test_noisy_projections_meet_the_focal_target_and_the_reported_sigma():
    true = make_rig()
    views = synthetic_views(true, n_views=20, noise_px=0.02, seed=5, board_points=bowl(0.5))
    rig, rep = calibrate_rig(views, options=FAST)
    assert _focal_err(rig, true) <= 0.0002  # issue 12: <= 0.02 % with a 0.5 mm warp
    w = rep.board_warp
    assert abs(w["depth_mm"] - 0.5) < 3 * w["depth_std_mm"] + 1e-4
    for c in true.cameras:
        std = rep.camera(c.name).std_final
        for i, k in ((0, "cx"), (1, "cy")):
            assert abs(rig[c.name].K[i, 2] - c.K[i, 2]) < 3 * std[k] + 0.01
    # the report's triangulation uncertainty predicts the rig's actual error there
    # (measured: 0.093 mm predicted, 0.084 mm actual; seeds 6, 7: 0.090 / 0.054, 0.090 / 0.117)
    u = rep.pairs[0].triangulation_uncertainty
    e = rig_triangulation_error(rig, true, working_volume_points(u["distance_mm"]),
                                a="cam0", b="cam1")
    assert 1 / 3 < np.sqrt(np.mean(e ** 2)) / u["rms_mm"] < 3


def test_mono_calibration_estimates_an_anisotropic_warp():
    true = make_rig(1)
    board = BoardWarp.flat_for([SPEC.object_points()]).with_curvatures(0.4, -0.25)
    views = synthetic_views(true, n_views=12, board_points=board.apply(SPEC.object_points()),
                            seed=7)
    rig, rep = calibrate_rig(views, options=FAST)
    assert rep.rms_px < 1e-4 and _focal_err(rig, true) < 1e-6
    assert rep.board_warp["kx_mm"] == pytest.approx(0.4, abs=1e-5)
    assert rep.board_warp["ky_mm"] == pytest.approx(-0.25, abs=1e-5)


def test_a_large_warp_is_estimated_and_warned_about():
    true = make_rig()
    views = synthetic_views(true, n_views=12, board_points=bowl(2.0), seed=11)
    rig, rep = calibrate_rig(views, options=FAST)
    assert rep.board_warp["depth_mm"] == pytest.approx(2.0, abs=1e-4)
    assert _focal_err(rig, true) < 1e-6
    assert any("warped by +2.00 mm" in m for m in rep.warnings)


def _cockled_board():
    """The phantom's board as printed: a 0.5 mm bowl and a 0.12 mm RMS cockle (its seed 3)."""
    from opticnav.phantom.checkerboard import Chessboard

    return Chessboard(warp_mm=0.5, waviness_mm=0.12, waviness_seed=3).object_points()


def test_exact_projections_of_a_cockled_board_recover_the_rig_and_the_heights():
    true = make_rig()
    board = _cockled_board()
    views = synthetic_views(true, n_views=12, board_points=board, seed=11, symmetric=False)
    rig, rep = calibrate_rig(views, options=FAST)
    # measured: RMS 5e-4 px, focal 6e-6, principal point 0.025 px, baseline 5e-4 mm
    assert rep.rms_px < 2e-3
    assert _focal_err(rig, true) < 2e-5 and _pp_err(rig, true) < 0.05
    assert abs(rig.baseline_mm("cam0", "cam1") - 123.0) < 5e-3
    # the true heights split as the model does: a plane (the board's pose), the bowl's
    # two curvatures (a least-squares fit) and the rest, the cockle
    w = rep.board_warp
    obj = SPEC.object_points()
    model = BoardWarp.flat_for([obj])
    A = np.column_stack([np.ones(54), obj[:, :2], model.basis(obj)])
    coef = np.linalg.lstsq(A, board[:, 2], rcond=None)[0]
    cockle = board[:, 2] - A @ coef
    assert np.sqrt(np.mean(cockle ** 2)) > 0.08      # the phantom's cockle is not a bowl
    assert w["kx_mm"] == pytest.approx(coef[3], abs=1e-3)
    assert w["ky_mm"] == pytest.approx(coef[4], abs=1e-3)
    est = model.with_cockle(w["cockle_corners_xy_mm"], w["cockle_z_mm"]).cockle_z(obj)
    np.testing.assert_allclose(est, cockle, atol=1e-3)           # measured 2.5e-4 mm
    assert w["cockle_rms_mm"] == pytest.approx(np.sqrt(np.mean(cockle ** 2)), abs=1e-3)
    # the bowl alone leaves the cockle's bias (and residuals)
    bowl_only, brep = calibrate_rig(views, options=CalibrationOptions(
        holdout_folds=0, estimate_cockle=False))
    assert "not estimated" in brep.board_warp["cockle"] and brep.rms_px > 0.05
    # measured: principal point 0.46 px, focal 1.6e-4 (19 and 30 times the cockle's)
    assert _pp_err(bowl_only, true) > 5 * _pp_err(rig, true)
    assert _focal_err(bowl_only, true) > 5 * _focal_err(rig, true)


def test_exact_projections_of_a_misprinted_board_recover_the_rig_and_the_print():
    """The printer's placement error (x errors along x, y along y, 0.065 mm RMS): a fixed
    pattern that no pose or bowl absorbs; the per-corner in-plane model recovers it."""
    from opticnav.phantom.checkerboard import Chessboard

    true = make_rig()
    board = Chessboard(warp_mm=0.5, waviness_mm=0.12, waviness_seed=3, print_jitter_mm=0.065)
    pts = board.object_points()
    views = synthetic_views(true, n_views=12, board_points=pts, seed=11, symmetric=False)
    rig, rep = calibrate_rig(views, options=FAST)
    # measured: RMS 1.6e-3 px, focal 1.5e-5, principal point 0.069 px (the priors' pull)
    assert rep.rms_px < 3e-3
    assert _focal_err(rig, true) < 3e-5 and _pp_err(rig, true) < 0.1
    w = rep.board_warp
    # the truth's in-plane error in the model's terms: its part beyond shifts, rotation
    # and scale (the printed grid less the nominal one, projected on the model's basis)
    model = BoardWarp.flat_for([SPEC.object_points()]).with_cockle(
        w["cockle_corners_xy_mm"], np.zeros(54))
    B = model.print_basis()
    order = model.corner_index(SPEC.object_points())
    truth = np.zeros((54, 2))
    truth[order] = pts[:, :2] - SPEC.object_points()[:, :2]
    expected = (B @ (B.T @ truth.ravel())).reshape(-1, 2)
    assert np.sqrt(np.mean(expected ** 2)) > 0.05
    np.testing.assert_allclose(w["print_dxy_mm"], expected, atol=3e-3)  # measured 1.5e-3
    # without the print model the same views leave its bias (measured: RMS 0.135 px,
    # principal point 1.67 px, focal 4.5e-4)
    off, orep = calibrate_rig(views, options=CalibrationOptions(holdout_folds=0,
                                                                estimate_print=False))
    assert "print_dxy_mm" not in orep.board_warp and orep.rms_px > 0.05
    assert _pp_err(off, true) > 5 * _pp_err(rig, true)
    assert _focal_err(off, true) > 5 * _focal_err(rig, true)


def test_cockle_on_a_bowl_and_on_noise_costs_nothing():
    """A bowl without cockle: the cockle's model finds none and the rig is as good as with
    the bowl alone (noisy corners: the prior and the extra heights add no error)."""
    true = make_rig()
    views = synthetic_views(true, n_views=16, noise_px=0.02, seed=5, board_points=bowl(0.5),
                            symmetric=False)
    rig, rep = calibrate_rig(views, options=FAST)
    ref, rrep = calibrate_rig(views, options=CalibrationOptions(holdout_folds=0,
                                                                estimate_cockle=False))
    w = rep.board_warp
    assert w["cockle_rms_mm"] < 3 * w["cockle_std_mm"] and w["cockle_std_mm"] < 0.02
    assert abs(w["depth_mm"] - 0.5) < 3 * w["depth_std_mm"] + 1e-3
    assert _focal_err(rig, true) <= 0.0002
    assert _focal_err(rig, true) < 1.5 * _focal_err(ref, true) + 2e-5
    assert not any("waves" in m for m in rep.warnings)
