"""``opticnav compare``: Table 4 from fiducials.csv and a ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.evaluation.fiducial_compare import (
    CompareOptions,
    compare,
    read_estimates,
    read_ground_truth,
)
from opticnav.io.atomic import write_csv, write_text

EST_HEADER = ("frame", "pair", "marker", "x_mm", "y_mm", "z_mm", "triangulation_error_mm")
GT_HEADER = ("frame", "marker", "x_mm", "y_mm", "z_mm", "diameter_mm", "visible")
GT = [(0, 0, 0.0, 0.0, 600.0), (0, 1, 50.0, 0.0, 600.0), (1, 0, 0.0, 10.0, 610.0)]


def _gt(path, visible="a|b|c"):
    write_csv(path, GT_HEADER, [(*r, 10.0, visible) for r in GT])
    return path


def _est(path, rows, header=EST_HEADER):
    write_csv(path, header, rows)
    return path


def test_compare_statistics_and_matching(tmp_path):
    rows = [
        (0, "a|b", 0, 0.1, 0.0, 600.0, 0.01),
        (0, "a|b", 1, 50.0, 0.2, 600.0, 0.03),
        (0, "a|c", 0, 0.0, 0.0, 600.3, 0.02),
        (0, "a|c", 7, 20.0, 20.0, 600.0, 0.5),   # 28 mm from any marker: unmatched
        (1, "a|b", 0, 0.0, 10.0, 610.4, 0.04),
    ]
    est = read_estimates(_est(tmp_path / "e.csv", rows))
    gt = read_ground_truth(_gt(tmp_path / "g.csv"))
    res = compare(est, gt, CompareOptions(max_gate_mm=5.0))
    assert res["n_unmatched"] == 1
    (g,) = res["groups"]
    ab, ac = g["rows"]
    assert ab["pair"] == "a|b" and ac["pair"] == "a|c"
    assert ab["distance_to_gt_mm"]["n"] == 3
    assert ab["distance_to_gt_mm"]["mean"] == pytest.approx((0.1 + 0.2 + 0.4) / 3)
    assert ab["distance_to_gt_mm"]["max"] == pytest.approx(0.4)
    assert ab["gt_found"] == ab["gt_expected"] == 3
    assert ac["n_unmatched"] == 1 and ac["gt_found"] == 1 and ac["gt_expected"] == 2
    tot = g["total"]
    assert tot["distance_to_gt_mm"]["n"] == 4
    d = np.array([0.1, 0.2, 0.3, 0.4])
    assert tot["distance_to_gt_mm"]["rms"] == pytest.approx(np.sqrt(np.mean(d * d)))
    assert tot["triangulation_error_mm"]["median"] == pytest.approx(0.025)
    assert tot["gt_found"] == tot["gt_expected"] == 3


def test_compare_groups_by_method_and_multiview(tmp_path):
    header = (*EST_HEADER, "method", "corrected")
    rows = [
        (0, "a|b", 0, 0.1, 0.0, 600.0, 0.01, "edge", 1),
        (0, "a|b", 0, 0.3, 0.0, 600.0, 0.01, "edge", 0),
        (0, "a|b|c", 0, 0.05, 0.0, 600.0, 0.01, "edge", 1),
    ]
    est = read_estimates(_est(tmp_path / "e.csv", rows, header))
    res = compare(est, read_ground_truth(_gt(tmp_path / "g.csv")))
    labels = [g["label"] for g in res["groups"]]
    assert labels == ["edge (perspective-corrected)", "edge (uncorrected)"]
    corr = res["groups"][0]
    assert [r["pair"] for r in corr["rows"]] == ["a|b", "a|b|c"]
    assert corr["total"]["distance_to_gt_mm"]["n"] == 1  # the multi-view row is not pooled
    assert corr["total"]["distance_to_gt_mm"]["mean"] == pytest.approx(0.1)


def test_cli_compare_prints_table_and_writes_json(tmp_path, capsys):
    e = _est(tmp_path / "e.csv", [(0, "a|b", 0, 0.1, 0.0, 600.0, 0.01)])
    g = _gt(tmp_path / "g.csv")
    assert main(["compare", str(e), str(g), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "Table 4" in out and "distance to GT" in out and "a|b" in out
    js = json.loads((tmp_path / "o" / "compare.json").read_text())
    assert js["groups"][0]["total"]["distance_to_gt_mm"]["mean"] == pytest.approx(0.1)


@pytest.mark.parametrize("content, match", [
    ("frame,pair,marker,x_mm,y_mm\n0,a|b,0,1,2\n", "missing column"),
    ("frame,pair,marker,x_mm,y_mm,z_mm,triangulation_error_mm\n0,a|b,0,abc,0,0,0\n",
     "not a number"),
    ("frame,pair,marker,x_mm,y_mm,z_mm,triangulation_error_mm\n0.5,a|b,0,1,0,0,0\n",
     "integer"),
    ("frame,pair,marker,x_mm,y_mm,z_mm,triangulation_error_mm\n0,a|b,0,,0,0,0\n",
     "non-finite"),
    ("frame,pair,marker,x_mm,y_mm,z_mm,triangulation_error_mm\n0,a|b,0\n", "values for"),
    ("", "empty file"),
])
def test_cli_compare_malformed_estimates_exit_2(tmp_path, capsys, content, match):
    e = tmp_path / "e.csv"
    write_text(e, content)
    assert main(["compare", str(e), str(_gt(tmp_path / "g.csv"))]) == 2
    err = capsys.readouterr().err
    assert match in err and "e.csv" in err


def test_cli_compare_malformed_ground_truth_and_gate(tmp_path, capsys):
    e = _est(tmp_path / "e.csv", [(0, "a|b", 0, 0.1, 0.0, 600.0, 0.01)])
    g = tmp_path / "g.csv"
    write_text(g, "frame,marker,x_mm,y_mm\n0,0,1,2\n")
    assert main(["compare", str(e), str(g)]) == 2
    assert "z_mm" in capsys.readouterr().err
    assert main(["compare", str(e), str(tmp_path / "missing.csv")]) == 2
    assert "file not found" in capsys.readouterr().err
    assert main(["compare", str(e), str(_gt(tmp_path / "g2.csv")), "--max-gate-mm", "0"]) == 2
    assert "max_gate_mm" in capsys.readouterr().err


def test_compare_options_validated():
    with pytest.raises(ValueError, match="max_gate_mm"):
        CompareOptions(max_gate_mm=float("nan"))
