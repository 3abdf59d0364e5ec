"""Statistics tables (skin.tables) and the HTML report (``opticnav report``)."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.evaluation.skin_report import fig_cloud, figure_png
from opticnav.evaluation.skin_tables import (
    TableOptions,
    build_tables,
    load_results,
    read_gt_features,
)
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_csv, write_image, write_json
from opticnav.skin.results_io import FEATURES_COLUMNS


def _features(rng, n_per=(60, 40), region=False, frame=0):
    rows = []
    for det, n, scale in (("surf", n_per[0], 0.2), ("mser", n_per[1], 0.05)):
        for k in range(n):
            x, y = rng.uniform(-50, 50, 2)
            inl = int(k % 10 != 0)
            z = 600.0 + (0.0 if inl else rng.uniform(5, 20))
            row = [frame, "cam1|cam2", det, x, y, z, float(abs(rng.normal(0, scale))), inl,
                   300.0 + x, 200.0 + y, 280.0 + x, 200.0 + y]
            if region:
                row.append("left" if x < 0 else "right")
            rows.append(row)
    return rows


def _summary(capture=None):
    s = {"frames": [0], "detectors": {
        "surf": {"area_cm2": 90.0, "features_per_cm2": 0.6, "discarded_ratio": 0.1},
        "mser": {"area_cm2": 80.0, "features_per_cm2": 0.45, "discarded_ratio": 0.1}},
        "timings_s": {"preprocess": {"mean": 0.2, "median": 0.2, "max": 0.2},
                      "detect": {"mean": 1.5, "median": 1.5, "max": 1.5},
                      "match": {"mean": 0.3, "median": 0.3, "max": 0.3},
                      "total": {"mean": 2.0, "median": 2.0, "max": 2.0}}}
    if capture is not None:
        s["capture"] = str(capture)
    return s


def _results(path, seed=0, region=False, capture=None):
    rng = np.random.default_rng(seed)
    header = FEATURES_COLUMNS + (("region",) if region else ())
    rows = _features(rng, region=region)
    write_csv(path / "features.csv", header, rows)
    write_json(path / "summary.json", _summary(capture))
    return path, rows


def _capture(root):
    cams = []
    for i, x in enumerate((-60.0, 60.0)):
        K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
        cams.append(Camera(f"cam{i + 1}", 640, 480, K, np.zeros(5),
                           Rigid3(np.eye(3), np.array([-x, 0.0, 0.0]))))
    save_rig(Rig(tuple(cams)), root / "rig.yaml")
    rng = np.random.default_rng(1)
    for c in cams:
        write_image(root / "frames" / "000000" / f"{c.name}.png",
                    rng.integers(60, 160, (480, 640), dtype=np.uint8))
    return root


def test_tables_statistics_and_tests(tmp_path):
    p, rows = _results(tmp_path / "r1")
    t = build_tables([load_results(p)])
    by = {(r["detector"], r["region"]): r for r in t["rows"]}
    surf = by[("surf", "whole")]
    err = np.array([r[6] for r in rows if r[2] == "surf" and r[7] == 1])
    assert surf["triangulation_error_mm"]["n"] == len(err) == 54
    assert surf["triangulation_error_mm"]["mean"] == pytest.approx(err.mean())
    assert surf["triangulation_error_mm"]["std"] == pytest.approx(err.std(ddof=1))
    assert surf["triangulation_error_mm"]["q3"] == pytest.approx(np.percentile(err, 75))
    assert surf["discarded_ratio"] == pytest.approx(6 / 60)
    assert surf["area_cm2"] == 90.0 and surf["features_per_cm2"] == 0.6
    (test,) = t["tests"]
    assert test["welch_t"]["test"] == "welch_t" and test["f_test"]["test"] == "f_variance"
    assert test["welch_t"]["p_value"] < 0.05  # 0.05 vs 0.2 mm spreads
    assert t["timings"][0]["per_frame_s"] == 2.0
    assert t["timings"][0]["stages_s"] == {"preprocess": 0.2, "detect": 1.5, "match": 0.3}
    json.dumps(t)  # JSON-able


def test_tables_regions_captures_total_and_gt(tmp_path):
    p1, rows1 = _results(tmp_path / "r1", seed=1, region=True)
    p2, rows2 = _results(tmp_path / "r2", seed=2, region=True)
    gt = tmp_path / "gt"
    # ground truth: the inlier features themselves, shifted by 0.1 mm in z
    rng = np.random.default_rng(9)
    gt_rows = [(0, i, r[3], r[4], r[5] + rng.uniform(0.05, 0.15), 1.0)
               for i, r in enumerate(rows1) if r[7]]
    write_csv(gt / "skin_features.csv", ("frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm"),
              gt_rows)
    t = build_tables([load_results(p1), load_results(p2)], gt=[read_gt_features(gt)],
                     options=TableOptions(max_gate_mm=1.0))
    regions = {(r["capture"], r["region"]) for r in t["rows"]}
    assert {("r1", "left"), ("r1", "right"), ("r1", "all"), ("r2", "all")} <= regions
    tot = {r["detector"]: r for r in t["totals"]}
    assert tot["surf"]["triangulation_error_mm"]["n"] == 108
    r1 = next(r for r in t["rows"] if r["capture"] == "r1" and r["region"] == "all"
              and r["detector"] == "mser")
    assert r1["distance_to_gt_mm"]["mean"] == pytest.approx(0.1, abs=0.02)
    assert 0.05 <= r1["distance_to_gt_mm"]["min"] <= r1["distance_to_gt_mm"]["max"] <= 0.15
    assert r1["gt_matched_ratio"] == 1.0
    assert [x["capture"] for x in t["tests"]].count("total") == 2


def test_cli_report_self_contained_html(tmp_path, capsys):
    cap = _capture(tmp_path / "capture")
    p1, _ = _results(tmp_path / "r1", capture=cap)
    p2, _ = _results(tmp_path / "r2", seed=5)
    assert main(["report", str(p1), str(p2)]) == 0
    out = capsys.readouterr().out
    assert "total" in out and "MSER vs SURF" in out
    html = (p1 / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    imgs = re.findall(r"src='data:image/png;base64,([^']+)'", html)
    assert len(imgs) == 5  # matches, histogram, box plots, cloud, timings
    assert all(base64.b64decode(s)[:8] == b"\x89PNG\r\n\x1a\n" for s in imgs)
    assert "http://" not in html and "https://" not in html and "<script" not in html
    assert "Welch" in html and "features/cm²" in html
    assert json.loads((p1 / "report_tables.json").read_text())["captures"] == ["r1", "r2"]


def test_cli_report_without_capture_notes_it(tmp_path):
    p, _ = _results(tmp_path / "r1", capture=tmp_path / "gone")
    assert main(["report", str(p), "--quiet"]) == 0
    html = (p / "report.html").read_text()
    assert "capture was not found" in html
    assert len(re.findall("data:image/png", html)) == 4


def test_cli_report_bad_input(tmp_path, capsys):
    assert main(["report", str(tmp_path / "none")]) == 2
    assert "results folder not found" in capsys.readouterr().err
    p, _ = _results(tmp_path / "r1")
    (p / "summary.json").write_text("{not json")
    assert main(["report", str(p)]) == 2
    assert "summary.json" in capsys.readouterr().err
    q, _ = _results(tmp_path / "r2")
    (q / "features.csv").write_text(",".join(FEATURES_COLUMNS) + "\n0,a|b,surf,x\n")
    assert main(["report", str(q)]) == 2
    assert "features.csv" in capsys.readouterr().err
    r, _ = _results(tmp_path / "r3")
    assert main(["report", str(r), "--capture", str(tmp_path / "nope")]) == 2
    assert "--capture" in capsys.readouterr().err


def test_cloud_figure_renders(tmp_path):
    p, _ = _results(tmp_path / "r1")
    png = figure_png(fig_cloud(load_results(p)))
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


# -- patient motion ------------------------------------------------------------------------

def _motion_folder(tmp_path):
    """A patient-tracking folder (3 frames, frame 2 LOST, with its grid) and a gt folder."""
    from _patient import four_camera_rig, synthetic_grid
    from opticnav.skin.motion_io import MotionRow, write_motion
    from opticnav.skin.reference_grid import save_grid

    grid, _ = synthetic_grid(four_camera_rig(), np.random.default_rng(0), n=30)
    out, gt = tmp_path / "track", tmp_path / "gt"
    truth = [Rigid3.from_rodrigues([0, 0.001 * k, 0], [k, -k, 0.2 * k]) for k in range(4)]
    save_grid(grid, out / "reference_grid.npz")
    est = [truth[0], Rigid3(np.eye(3), [0.05, 0, 0]) @ truth[1], None, truth[3]]
    write_motion(out / "patient_motion.csv",
                 [MotionRow(k, "OK" if p else "LOST", p, 28 - k, 0.05)
                  for k, p in enumerate(est)])
    write_csv(gt / "patient_motion.csv", ("frame", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz",
                                          "breathing_mm"),
              [(k, *p.t, *p.rvec, 0.1 * k) for k, p in enumerate(truth)])
    return out, gt


def test_report_of_a_patient_motion(tmp_path, capsys):
    out, gt = _motion_folder(tmp_path)
    assert main(["report", str(out), "--gt", str(gt)]) == 0
    printed = capsys.readouterr().out
    assert "patient motion, 3/4 frames OK" in printed and "TRE rms" in printed
    html = (out / "report.html").read_text()
    assert "Patient motion: track" in html and "TRE against the ground truth" in html
    imgs = re.findall(r"src='data:image/png;base64,([^']+)'", html)
    assert len(imgs) == 1 and base64.b64decode(imgs[0])[:4] == b"\x89PNG"
    m = json.loads((out / "report_tables.json").read_text())["motion"][0]
    ev = m["evaluation"]
    assert ev["lost_frames"] == [2] and ev["targets_from"] == "reference_grid"
    # frame 1 is 0.05 mm off, frame 3 exact: the TRE is known
    assert ev["truths"]["body"]["tre_mm"]["0"]["max"] == pytest.approx(0.05)
    assert ev["truths"]["body"]["tre_mm"]["0"]["min"] == pytest.approx(0.0, abs=1e-9)


def test_report_of_skin_features_and_a_motion(tmp_path):
    out, _ = _motion_folder(tmp_path)
    p, _ = _results(tmp_path / "r1")
    assert main(["report", str(p), str(out), "--quiet"]) == 0
    html = (p / "report.html").read_text()
    assert "Welch" in html and "Patient motion: track" in html
    assert len(re.findall("data:image/png", html)) == 5  # 4 skin figures + motion
