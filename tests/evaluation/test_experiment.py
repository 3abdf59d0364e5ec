"""``opticnav experiment markers``: the thesis' tables re-run on the phantom.

The end-to-end test runs a tiny sweep (one grey and one colour render of a 30 mm
marker at 600 mm, square trajectory, RGB, SUBPIX; a scaled-down rig so it is fast;
ideal conditions) and checks its tables against ``evaluate`` run directly on the same
files; a copy of it is then re-run under ideal and realistic conditions (grey only): the
ideal renders are reused, the realistic ones are new renders under the realistic preset,
and the realistic rows sit next to the ideal ones.
"""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.evaluation.experiment.colour import colour_bounds
from opticnav.evaluation.experiment.render_task import render_identity
from opticnav.evaluation.experiment.spec import (
    NA,
    THESIS,
    ExperimentOptions,
    calibration_spec,
    plan_renders,
    plan_tracks,
)
from opticnav.evaluation.poses import evaluate, read_poses

TINY = ["--quick", "--sizes", "30", "--distances", "600", "--trajectories", "square",
        "--colour-spaces", "rgb", "--refinements", "subpix", "--render-scale", "0.25",
        "--calib-views", "6", "--jobs", "2", "--no-progress", "--conditions", "ideal"]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp") / "out"
    rc = main(["experiment", "markers", str(out), *TINY])
    assert rc == 0
    tables = json.loads((out / "tables.json").read_text())
    return out, tables


GREY, COLOUR = "ideal/grey-square-m30-d600", "ideal/colour-square-m30-d600"


def _direct(out, render, variant, *, xy):
    """evaluate() on the variant's poses.csv and the render's ground truth."""
    tracked = read_poses(out / "tracks" / render / variant / "poses.csv")
    truth = read_poses(out / "renders" / render / "gt" / "poses.csv")
    (ev,) = evaluate(tracked, truth, xy_platform=xy)
    return ev


def _row(table, *labels):
    n = table["label_columns"]
    hits = [r for r in table["rows"] if tuple(r[:n]) == labels]
    assert len(hits) == 1, (labels, table["rows"])
    return dict(zip(table["columns"], hits[0]))


def test_tiny_sweep_outputs(sweep):
    out, tables = sweep
    for name in ("tables.md", "tables.csv", "records.json", "experiment.json",
                 "calibration/ideal/rig.yaml", "plots/trajectory_square.png",
                 "plots/error_vs_distance.png", "plots/error_vs_marker.png"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "renders").iterdir()) == ["ideal"]
    assert sorted(p.name for p in (out / "renders" / "ideal").iterdir()) == [
        "calib", "colour-square-m30-d600", "grey-square-m30-d600"]
    # no circle: no 5.3
    assert set(tables["tables"]) == {"5.1", "5.2", "5.4", "5.5", "conditions"}
    cal = tables["calibration"]["ideal"]
    assert cal["calibrated"]
    assert abs(cal["baseline_calibrated_mm"] - cal["baseline_true_mm"]) < 3.0


def test_tables_match_evaluate_run_directly(sweep):
    out, tables = sweep
    t = tables["tables"]
    # 5.2: homography error of the colour square with the RGB mask, both rigs
    r = _row(t["5.2"], "RGB", "subpix", "ideal")
    for rig in ("true", "calibrated"):
        ev = _direct(out, COLOUR, f"{rig}-subpix-rgb", xy=True)
        assert r[f"{rig} rig: mean (mm)"] == pytest.approx(ev.homography_error_mm["mean"],
                                                           rel=1e-12)
        assert r[f"{rig} rig: RMS (mm)"] == pytest.approx(ev.homography_error_mm["rms"],
                                                          rel=1e-12)
    ev = _direct(out, COLOUR, "true-subpix-rgb", xy=True)
    assert r["detection (%)"] == pytest.approx(100 * ev.detection_rate)
    # 5.1: detection of the colour card, the grey image and the RGB mask
    for label, space in (("none (grey)", "none"), ("RGB", "rgb")):
        ev = _direct(out, COLOUR, f"true-subpix-{space}", xy=True)
        assert _row(t["5.1"], label, "subpix", "ideal")["30 mm (%)"] == pytest.approx(
            100 * ev.detection_rate)
    # 5.4: error with no alignment, grey card, per rig
    r = _row(t["5.4"], 30.0, 600.0, "ideal")
    for rig in ("true", "calibrated"):
        ev = _direct(out, GREY, f"{rig}-subpix-none", xy=True)
        assert r[f"{rig} rig, subpix: mean error (mm)"] == pytest.approx(ev.error_mm["mean"],
                                                                         rel=1e-12)
    ev = _direct(out, GREY, "calibrated-subpix-none", xy=True)
    assert r["calibrated rig, subpix: homography mean (mm)"] == pytest.approx(
        ev.homography_error_mm["mean"], rel=1e-12)
    # 5.5: the XY-platform line is 5.2's calibrated RGB value
    s = _row(t["5.5"], "XY platform accuracy, RGB: homography error mean (mm)", "ideal")
    assert s["opticnav (subpix, calibrated rig)"] == _row(
        t["5.2"], "RGB", "subpix", "ideal")["calibrated rig: mean (mm)"]
    # the tracked values are real measurements: finite, and the phantom is well tracked
    assert 0 < s["opticnav (subpix, calibrated rig)"] < 5
    assert r["detection (%)"] == 100.0


def test_thesis_columns_hold_only_known_values(sweep):
    _, tables = sweep
    t = tables["tables"]
    for key in ("5.1", "5.4"):
        assert all(row[t[key]["columns"].index("thesis")] == NA for row in t[key]["rows"])
    thesis_52 = {tuple(row[:3]): row[-1] for row in t["5.2"]["rows"]}
    assert thesis_52 == {("none (grey)", "subpix", "ideal"): NA, ("RGB", "subpix", "ideal"): 5.5}
    cols = t["5.5"]["columns"]
    got = {row[0]: (row[cols.index("thesis")], row[cols.index("infrared")])
           for row in t["5.5"]["rows"]}
    assert {row[1] for row in t["5.5"]["rows"]} == {"ideal"}
    assert got == {"XY platform accuracy, RGB: homography error mean (mm)": (5.5, 0.25),
                   "Colour space of highest detection percentage": ("RGB", NA)}
    assert tables["thesis"] == THESIS


def test_csv_and_markdown_agree_with_json(sweep):
    out, tables = sweep
    with open(out / "tables.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    t52 = tables["tables"]["5.2"]
    r = _row(t52, "RGB", "subpix", "ideal")
    hit = [x for x in rows if x["table"] == "5.2" and x["row_label"] == "RGB / subpix / ideal"
           and x["column"] == "calibrated rig: mean (mm)"]
    assert len(hit) == 1 and float(hit[0]["value"]) == r["calibrated rig: mean (mm)"]
    md = (out / "tables.md").read_text()
    assert "| RGB | subpix | ideal |" in md and "5.5" in md and "n/a" in md


def test_rerun_reuses_renders(sweep):
    out, tables = sweep
    done = out / "renders" / GREY / "done.json"
    before = done.stat().st_mtime_ns
    assert main(["experiment", "markers", str(out), *TINY]) == 0
    assert done.stat().st_mtime_ns == before
    again = json.loads((out / "tables.json").read_text())
    assert again["tables"] == tables["tables"]  # tracking is deterministic


@pytest.mark.parametrize("extra", [
    ["--colour-spaces", "lab"],
    ["--sizes", "10"],
    ["--sizes", "30,abc"],
    ["--sizes", "30,30"],
    ["--distances", "900"],
    ["--refinements", "contour"],
    ["--trajectories", "triangle"],
    ["--conditions", "foggy"],
    ["--conditions", "ideal,ideal"],
    ["--jobs", "0"],
])
def test_bad_input_exits_2(tmp_path, extra, capsys):
    assert main(["experiment", "markers", str(tmp_path / "o"), "--quick", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("opticnav experiment: error:") and "\n" == err[-1]
    assert not (tmp_path / "o").exists()


def test_foreign_non_empty_out_exits_2(tmp_path):
    (tmp_path / "keep.txt").write_text("not an experiment")
    assert main(["experiment", "markers", str(tmp_path), "--quick"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def test_plan_and_options():
    o = ExperimentOptions(conditions=("ideal",))
    renders = plan_renders(o)
    assert len(renders) == 4 * 3 + 2 * 4  # grey size x distance, colour trajectory x size
    sq = next(r for r in renders if r.trajectory == "square")
    step = o.square_mm / o.square_samples_per_side
    assert sq.speed_mm_s == pytest.approx(step) and sq.fps == 1.0
    assert sq.speed_mm_s * sq.exposure_ms / 1000 == pytest.approx(o.motion_blur_mm)
    assert sq.n_frames == math.ceil(o.square_mm * (6 + 2 * math.sqrt(2)) / step)
    colour = next(r for r in renders if r.colour)
    assert len(plan_tracks(colour, o)) == 2 * 2 * 4  # rig x refinement x (none + 3 spaces)
    q = ExperimentOptions.quick()
    assert q.conditions == ("ideal", "realistic")  # both by default
    assert len(plan_renders(q)) == 2 * 3
    with pytest.raises(ValueError, match="marker_sizes_mm"):
        ExperimentOptions(marker_sizes_mm=(50.0,))
    with pytest.raises(ValueError, match="colour_spaces"):
        ExperimentOptions(colour_spaces=("lab",))
    with pytest.raises(ValueError, match="conditions"):
        ExperimentOptions(conditions=("foggy",))


def test_every_cell_under_every_condition_with_its_own_cache_identity():
    o = ExperimentOptions()
    renders = plan_renders(o)
    ideal = [r for r in renders if r.conditions == "ideal"]
    real = [r for r in renders if r.conditions == "realistic"]
    assert len(ideal) == len(real) == 4 * 3 + 2 * 4
    assert len({r.key for r in renders}) == len(renders)  # distinct folders and records
    assert [r.key.removeprefix("ideal/") for r in ideal] == \
        [r.key.removeprefix("realistic/") for r in real]
    for a, b in zip(ideal, real):
        # the same cell: only the image conditions differ
        assert {k: v for k, v in a.to_json().items() if k not in ("key", "conditions")} == \
            {k: v for k, v in b.to_json().items() if k not in ("key", "conditions")}
        ia, ib = render_identity(a, o, 0), render_identity(b, o, 0)
        assert ia != ib  # a cached ideal render is never taken for a realistic one
        assert ia["phantom"]["webcam"]["jpeg_quality"] == 0
        assert ib["phantom"]["webcam"]["jpeg_quality"] == 80
        assert ib["phantom"]["board_warp_mm"] == 0.5 and ib["phantom"]["line_time_us"] > 0
        # the sweep's exposure holds under both
        assert ia["phantom"]["exposure_ms"] == ib["phantom"]["exposure_ms"] == a.exposure_ms
    ca, cb = calibration_spec(o, "ideal"), calibration_spec(o, "realistic")
    assert (ca.key, cb.key) == ("ideal/calib", "realistic/calib")
    assert render_identity(ca, o, 20) != render_identity(cb, o, 20)


def test_colour_bounds_hue_seam():
    import cv2

    def bgr_of_hue(h_opencv):
        hsv = np.array([[[h, 200, 150] for h in h_opencv]], np.uint8)
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR).reshape(-1, 3)

    b = colour_bounds(bgr_of_hue([58, 60, 62]), "hsv", margin=20, hue_margin=8)
    assert not b["hue_wraps"] and b["lower"][0] <= 58 and b["upper"][0] >= 62
    assert b["upper"][0] - b["lower"][0] < 30
    seam = colour_bounds(bgr_of_hue([177, 179, 0, 2]), "hls", margin=20, hue_margin=8)
    assert seam["hue_wraps"] and (seam["lower"][0], seam["upper"][0]) == (0, 179)


def test_colour_masks_keep_the_card_all_round_the_inclined_circle(tmp_path):
    """The circle turns the card away from the light (30 % darker at its far side). The
    inRange bounds come from 4 of its 12 frames (0, 3, 6, 9); every colour space must
    still find the marker in every frame, the 8 others included."""
    out = tmp_path / "out"
    rc = main(["experiment", "markers", str(out), "--quick", "--sizes", "30", "--distances",
               "600", "--trajectories", "circle", "--circle-frames", "12", "--colour-spaces",
               "rgb,hsv,hls", "--refinements", "edge", "--render-scale", "0.5",
               "--no-calibrate", "--jobs", "2", "--no-progress", "--conditions", "ideal"])
    assert rc == 0
    done = json.loads((out / "renders" / "ideal" / "colour-circle-m30-d600" / "done.json")
                      .read_text())
    assert done["identity"]["threshold_frames"] == 4
    for space in ("rgb", "hsv", "hls"):
        ev = json.loads((out / "tracks" / "ideal" / "colour-circle-m30-d600"
                         / f"true-edge-{space}"
                         / "evaluation.json").read_text())
        assert ev["n_truth"] == 12 and ev["detection_rate"] == 1.0, (space, ev["n_tracked"])


def test_realistic_rows_next_to_ideal_and_ideal_renders_reused(sweep, tmp_path):
    """The sweep re-run (on a copy) under both conditions, grey card only: the ideal
    renders are reused, the realistic ones are rendered under the realistic preset and
    calibrated from their own recording; each table row of a cell is there once per
    condition, realistic right after ideal, and the realistic values are those of
    evaluate on the realistic files."""
    src, _ = sweep
    out = tmp_path / "out"
    shutil.copytree(src, out)
    done = out / "renders" / GREY / "done.json"
    before = done.read_bytes()
    mtime = done.stat().st_mtime_ns
    argv = [*TINY[:TINY.index("--conditions")], "--conditions", "ideal,realistic"]
    argv[argv.index("rgb")] = "none"  # grey card only
    assert main(["experiment", "markers", str(out), *argv]) == 0
    assert done.read_bytes() == before and done.stat().st_mtime_ns == mtime  # reused
    real = "realistic/grey-square-m30-d600"
    ph = json.loads((out / "renders" / real / "gt" / "phantom.json").read_text())
    assert ph["conditions"] == "realistic" and ph["options"]["webcam"]["jpeg_quality"] == 80
    calib = json.loads((out / "renders" / "realistic" / "calib" / "gt" / "phantom.json")
                       .read_text())
    assert calib["options"]["board_warp_mm"] == 0.5  # the board as printed
    tables = json.loads((out / "tables.json").read_text())
    t = tables["tables"]
    assert [tuple(r[:3]) for r in t["5.4"]["rows"]] == [(30.0, 600.0, "ideal"),
                                                       (30.0, 600.0, "realistic")]
    assert [tuple(r[:3]) for r in t["conditions"]["rows"]] == [
        ("ideal", "true", "subpix"), ("ideal", "calibrated", "subpix"),
        ("realistic", "true", "subpix"), ("realistic", "calibrated", "subpix")]
    ev = _direct(out, real, "true-subpix-none", xy=False)
    r = _row(t["5.4"], 30.0, 600.0, "realistic")
    c = _row(t["conditions"], "realistic", "true", "subpix")
    if ev.n_tracked:
        assert r["true rig, subpix: mean error (mm)"] == pytest.approx(ev.error_mm["mean"],
                                                                      rel=1e-12)
        assert c["RMSE, no alignment (mm)"] == pytest.approx(ev.error_mm["rms"], rel=1e-12)
    assert c["detection (%)"] == pytest.approx(100 * ev.detection_rate)
    # the realistic calibration is its own: its rig file, or a failure noted in its rows
    cal = tables["calibration"]["realistic"]
    rc = _row(t["conditions"], "realistic", "calibrated", "subpix")
    if cal["calibrated"]:
        est = json.loads((out / "calibration" / "realistic" / "calibration_report.json")
                         .read_text())
        assert rc["calibration RMS (px)"] == pytest.approx(est["rms_px"])
        assert est["rms_px"] != pytest.approx(tables["calibration"]["ideal"]["report"]["rms_px"])
    else:
        rec = [x for x in json.loads((out / "records.json").read_text())
               if x["render"] == real and x["rig"] == "calibrated"]
        assert len(rec) == 1 and rec[0]["note"] == "calibration failed"
        assert rc["calibration RMS (px)"] is None  # NaN in JSON
    md = (out / "tables.md").read_text()
    assert md.index("| 30.0 | 600.0 | ideal |") < md.index("| 30.0 | 600.0 | realistic |")
