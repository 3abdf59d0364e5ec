"""Bundle adjustment with the board's warp, on exact and noisy projections of warped boards."""

from __future__ import annotations

import numpy as np
import pytest

from _calib_views import SPEC, bowl, make_rig, synthetic_views
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.warp import BoardWarp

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
