"""demo_summary: the figures read back from a demo's result files, side by side per condition."""

from __future__ import annotations

import json

import pytest

from opticnav.errors import InputError
from opticnav.evaluation.demo_summary import QUANTITIES, demo_figures, write_comparison
from opticnav.io.atomic import write_csv
from opticnav.skin.results_io import FEATURES_COLUMNS


def _stats(mean, rms, median):
    return {"n": 4, "mean": mean, "rms": rms, "median": median}


def _fake_root(root, *, rms_px, err_rms, fid_mean, mole_z):
    (root / "markers_results").mkdir(parents=True)
    (root / "markers_results" / "calibration_report.json").write_text(
        json.dumps({"rms_px": rms_px}))
    (root / "markers_results" / "evaluation.json").write_text(json.dumps([{
        "detection_rate": 0.75, "error_mm": _stats(0.1, err_rms, 0.1),
        "aligned_error_mm": _stats(0.01, 0.02, 0.01),
        "rotation_error_deg": _stats(0.1, 0.2, 0.15)}]))
    gt = root / "skin_phantom" / "gt"
    write_csv(gt / "skin_features.csv", ["frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm",
                                         "visible"], [[0, 0, 0.0, 0.0, 650.0, 2.0, "a|b"]])
    (gt / "surface.json").write_text(json.dumps({"frames": [
        {"frame": 0, "type": "plane", "point_mm": [0, 0, 650], "normal": [0, 0, 1]}]}))
    write_csv(root / "skin_results" / "features.csv", FEATURES_COLUMNS,
              [[0, "a|b", det, 0.0, 0.0, mole_z, 0.01, 1, 0, 0, 0, 0]
               for det in ("mser", "surf")])
    (root / "skin_results" / "compare.json").write_text(json.dumps({"groups": [{"total": {
        "distance_to_gt_mm": _stats(fid_mean, fid_mean, fid_mean),
        "gt_found": 7, "gt_expected": 8}}]}))


def test_figures_and_comparison(tmp_path):
    _fake_root(tmp_path, rms_px=0.011, err_rms=0.02, fid_mean=0.03, mole_z=650.05)
    _fake_root(tmp_path / "realistic", rms_px=0.25, err_rms=0.4, fid_mean=0.09, mole_z=650.5)
    f = demo_figures(tmp_path)
    assert f["calibration_rms_px"] == 0.011 and f["marker_rmse_mm"] == 0.02
    assert f["marker_rotation_median_deg"] == 0.15 and f["marker_detection_pct"] == 75.0
    assert f["skin_mser_per_mole_rms_mm"] == pytest.approx(0.05)
    assert f["skin_surf_precision"] == 1.0 and f["skin_mser_recall"] == 1.0
    assert f["fiducials_mean_mm"] == 0.03 and f["fiducials_found"] == "7/8"
    assert set(f) == {k for k, _, _ in QUANTITIES}
    res = write_comparison(tmp_path, {"ideal": tmp_path, "realistic": tmp_path / "realistic"})
    assert res["columns"][:3] == ["quantity", "ideal", "realistic"]
    row = {r[0]: r for r in res["rows"]}
    assert row["calibration RMS (px)"][1:3] == ["0.011", "0.25"]
    # the realistic mole is 0.5 mm off the plane: not precise, and beyond no gate (1 mm)
    assert row["skin MSER precision"][1:3] == ["1", "0"]
    assert row["skin MSER per-feature RMS (mm)"][1:3] == ["0.05", "0.5"]
    back = json.loads((tmp_path / "comparison.json").read_text())
    assert back["figures"]["realistic"]["marker_rmse_mm"] == 0.4
    md = (tmp_path / "comparison.md").read_text()
    assert "| marker RMSE, no alignment (mm) | 0.02 | 0.4 | <= 0.15 |" in md


def test_missing_result_names_the_file(tmp_path):
    _fake_root(tmp_path, rms_px=0.011, err_rms=0.02, fid_mean=0.03, mole_z=650.0)
    (tmp_path / "markers_results" / "evaluation.json").unlink()
    with pytest.raises(InputError, match="evaluation.json"):
        demo_figures(tmp_path)
