"""The thesis' Tables 5.1-5.5 from the variants' records, and their files
(tables.md, tables.json, tables.csv)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opticnav.evaluation.experiment.spec import (
    NA,
    NO_MASK,
    THESIS,
    ExperimentOptions,
    RenderSpec,
    TrackSpec,
    fmt_mm,
)
from opticnav.io.atomic import write_csv, write_json, write_text


def make_record(t: TrackSpec, spec: RenderSpec, ev: dict | None, *, note: str = "") -> dict:
    r = {"render": spec.key, "conditions": spec.conditions,
         "phantom": "colour" if spec.colour else "grey",
         "trajectory": spec.trajectory, "marker_mm": spec.marker_mm,
         "distance_mm": spec.distance_mm, "rig": t.rig, "refine": t.refine,
         "colour_space": t.colour_space,
         "poses_csv": f"tracks/{spec.key}/{t.key}/poses.csv", "note": note}
    if ev is None:
        from opticnav.evaluation.stats import describe

        empty = describe([])
        ev = {"n_truth": spec.n_frames, "n_tracked": 0, "detection_rate": float("nan"),
              "error_mm": empty, "aligned_error_mm": empty, "homography_error_mm": None}
        r["poses_csv"] = None
    for k in ("n_truth", "n_tracked", "detection_rate", "error_mm", "aligned_error_mm",
              "homography_error_mm", "rotation_error_deg", "aligned_rotation_error_deg",
              "correlation_before", "correlation_after", "axis_scale", "extra"):
        if k in ev:
            r[k] = ev[k]
    return r


def _find(records: Sequence[dict], **kw) -> dict | None:
    hits = [r for r in records if all(r.get(k) == v for k, v in kw.items())]
    if len(hits) > 1:
        raise ValueError(f"{kw}: {len(hits)} records, expected at most one")
    return hits[0] if hits else None


def _stat(r: dict | None, what: str, stat: str) -> float:
    if r is None or r.get(what) is None:
        return float("nan")
    return float(r[what][stat])


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def _pooled_detection(rs: Sequence[dict | None]) -> float:
    rs = [r for r in rs if r is not None and r.get("n_truth")]
    n = sum(r["n_truth"] for r in rs)
    if not n or any(r["poses_csv"] is None for r in rs):
        return float("nan")
    return 100.0 * sum(r["n_tracked"] for r in rs) / n


def _pooled_mean(rs: Sequence[dict | None], what: str) -> float:
    rs = [r for r in rs if r is not None]
    n = sum(r[what]["n"] for r in rs)
    if not n:
        return float("nan")
    return sum(r[what]["n"] * r[what]["mean"] for r in rs if r[what]["n"]) / n


def _true_and_calibrated(records: Sequence[dict], o: ExperimentOptions, **cell
                         ) -> tuple[dict | None, dict | None]:
    """The colour card's reference-size records of a cell with the true and the calibrated
    rig (None for the calibrated one when the sweep does not calibrate)."""
    def one(rig):
        return _find(records, phantom="colour", marker_mm=o.reference_marker_mm, rig=rig,
                     **cell)
    return one("true"), (one("calibrated") if "calibrated" in o.rigs else None)


def _colour_cell_rows(records: Sequence[dict], o: ExperimentOptions, trajectory: str,
                      thesis: float, cells) -> list[list]:
    """Rows (colour space, refinement, conditions, detection %, *cells(true, calibrated),
    thesis) of the reference colour card on ``trajectory``; the thesis' value on the
    (RGB, subpix) rows only."""
    rows = []
    for sp in (NO_MASK, *o.colour_spaces):
        for ref in o.refinements:
            for c in o.conditions:
                rt, rc = _true_and_calibrated(records, o, conditions=c, trajectory=trajectory,
                                              refine=ref, colour_space=sp)
                rows.append([_space_label(sp), ref, c, _pooled_detection([rt]), *cells(rt, rc),
                             thesis if (sp, ref) == ("rgb", "subpix") else NA])
    return rows


def _table(title: str, columns: list[str], rows: list[list], note: str = "", *,
           label_columns: int = 2) -> dict:
    """A table: rows of cells (float, or str), the first ``label_columns`` name the row."""
    return {"title": title, "columns": columns, "rows": rows, "note": note,
            "label_columns": label_columns}


def _space_label(sp: str) -> str:
    return {"none": "none (grey)", "rgb": "RGB", "hsv": "HSV", "hls": "HLS (HSL)"}[sp]


def build_tables(records: Sequence[dict], options: ExperimentOptions,
                 calibration: dict | None = None) -> dict:
    """Tables 5.1-5.5 from the variants' records (floats; the thesis' cells or ``n/a``),
    and the ``conditions`` table (calibration and the reference cell per condition).

    Every table has a ``conditions`` column: each row of the thesis' table is given once
    per image condition of the sweep, the conditions' rows next to each other."""
    o = options
    spaces = (NO_MASK, *o.colour_spaces)
    ref_s, ref_d = o.reference_marker_mm, o.reference_distance_mm
    conds = o.conditions
    tables = {}
    cal = "calibrated" if "calibrated" in o.rigs else None

    # 5.1 detection % per colour space and marker size (colour renders, trajectories pooled)
    if o.colour_spaces:
        cols = ["colour space", "refinement", "conditions"] + [
            f"{fmt_mm(s)} mm (%)" for s in o.marker_sizes_mm] + ["thesis"]
        rows = []
        for sp in spaces:
            for ref in o.refinements:
                for c in conds:
                    vals = [_pooled_detection([_find(records, conditions=c, phantom="colour",
                                                     trajectory=t, marker_mm=s, rig="true",
                                                     refine=ref, colour_space=sp)
                                               for t in o.trajectories])
                            for s in o.marker_sizes_mm]
                    rows.append([_space_label(sp), ref, c, *vals, NA])
        tables["5.1"] = _table(
            "Table 5.1: detection percentage per colour space and marker size "
            f"(colour card at {fmt_mm(ref_d)} mm, {' + '.join(o.trajectories)} pooled, "
            "true rig)", cols, rows,
            "Thesis cells: no per-cell numbers known (n/a); the related paper reports RGB "
            "as the colour space of highest detection percentage.", label_columns=3)

    # 5.2 XY-platform homography error per colour space
    if o.colour_spaces and "square" in o.trajectories:
        cols = ["colour space", "refinement", "conditions", "detection (%)",
                "true rig: mean (mm)", "true rig: RMS (mm)",
                "calibrated rig: mean (mm)", "calibrated rig: RMS (mm)", "thesis accuracy (mm)"]
        rows = _colour_cell_rows(records, o, "square", THESIS["xy_platform_accuracy_mm"],
                                 lambda rt, rc: [_stat(rt, "homography_error_mm", "mean"),
                                                 _stat(rt, "homography_error_mm", "rms"),
                                                 _stat(rc, "homography_error_mm", "mean"),
                                                 _stat(rc, "homography_error_mm", "rms")])
        tables["5.2"] = _table(
            "Table 5.2: XY-platform homography error per colour space "
            f"({fmt_mm(ref_s)} mm colour marker at {fmt_mm(ref_d)} mm, square with diagonals)",
            cols, rows,
            "Thesis: 5.5 mm accuracy with RGB (white marker, OpenCV SUBPIX), other cells "
            "n/a. The homography maps the four corner frames exactly (zero error there).",
            label_columns=3)

    # 5.3 RMSE after SVD alignment on the inclined circle per colour space
    if o.colour_spaces and "circle" in o.trajectories:
        cols = ["colour space", "refinement", "conditions", "detection (%)",
                "true rig: RMSE aligned (mm)", "calibrated rig: RMSE aligned (mm)",
                "calibrated rig: mean error, no alignment (mm)", "thesis RMSE (mm)"]
        rows = _colour_cell_rows(records, o, "circle", THESIS["robot_rmse_aligned_mm"],
                                 lambda rt, rc: [_stat(rt, "aligned_error_mm", "rms"),
                                                 _stat(rc, "aligned_error_mm", "rms"),
                                                 _stat(rc, "error_mm", "mean")])
        tables["5.3"] = _table(
            "Table 5.3: RMSE after SVD (Kabsch) alignment on the inclined circle per colour "
            f"space ({fmt_mm(ref_s)} mm colour marker at {fmt_mm(ref_d)} mm)", cols, rows,
            "Thesis: 2.27 mm with RGB (white marker, robot arm), other cells n/a.",
            label_columns=3)

    # 5.4 error per marker size x distance (grey card, XY platform)
    if "square" in o.trajectories:
        cols = ["marker (mm)", "distance (mm)", "conditions", "detection (%)"]
        for rig in o.rigs:
            for ref in o.refinements:
                cols.append(f"{rig} rig, {ref}: mean error (mm)")
        if cal:
            cols += [f"calibrated rig, {ref}: homography mean (mm)" for ref in o.refinements]
        cols.append("thesis")
        rows = []
        for s in o.marker_sizes_mm:
            for d in o.distances_mm:
                for c in conds:
                    rec = {(rig, ref): _find(records, conditions=c, phantom="grey",
                                             trajectory="square", marker_mm=s, distance_mm=d,
                                             rig=rig, refine=ref, colour_space=NO_MASK)
                           for rig in o.rigs for ref in o.refinements}
                    row = [s, d, c, _pooled_detection([rec[("true", o.refinements[0])]])]
                    row += [_stat(rec[(rig, ref)], "error_mm", "mean")
                            for rig in o.rigs for ref in o.refinements]
                    if cal:
                        row += [_stat(rec[("calibrated", ref)], "homography_error_mm", "mean")
                                for ref in o.refinements]
                    rows.append([*row, NA])
        tables["5.4"] = _table(
            "Table 5.4: position error (no alignment) per marker size and distance "
            "(grey card, XY platform square)", cols, rows,
            "Thesis cells: n/a (no per-cell numbers known).", label_columns=3)

    # 5.5 summary: opticnav vs thesis vs infrared
    conf = [("calibrated", "subpix"), ("calibrated", "edge"), ("true", "edge")]
    conf = [(rig, ref) for rig, ref in conf if rig in o.rigs and ref in o.refinements]
    cols = ["quantity", "conditions"] + [f"opticnav ({ref}, {rig} rig)" for rig, ref in conf] + \
        ["thesis", "infrared"]
    rows = []

    def cell(c, rig, ref, traj, sp):
        return _find(records, conditions=c, phantom="colour", trajectory=traj,
                     marker_mm=ref_s, rig=rig, refine=ref, colour_space=sp)

    ir = THESIS["infrared_accuracy_mm"]
    if "rgb" in o.colour_spaces and "square" in o.trajectories:
        for c in conds:
            rows.append(["XY platform accuracy, RGB: homography error mean (mm)", c]
                        + [_stat(cell(c, rig, ref, "square", "rgb"), "homography_error_mm",
                                 "mean") for rig, ref in conf]
                        + [THESIS["xy_platform_accuracy_mm"], ir])
    if "rgb" in o.colour_spaces and "circle" in o.trajectories:
        for c in conds:
            rows.append(["Robot circle, RGB: RMSE after SVD alignment (mm)", c]
                        + [_stat(cell(c, rig, ref, "circle", "rgb"), "aligned_error_mm", "rms")
                           for rig, ref in conf] + [THESIS["robot_rmse_aligned_mm"], ir])
    if "hls" in o.colour_spaces:
        for c in conds:
            rows.append(["HLS (HSL): positional mean error, no alignment, trajectories "
                         "pooled (mm)", c]
                        + [_pooled_mean([cell(c, rig, ref, t, "hls") for t in o.trajectories],
                                        "error_mm") for rig, ref in conf]
                        + [THESIS["paper_hsl_mean_error_mm"], ir])
    if o.colour_spaces:
        for c in conds:
            best = []
            for _rig, ref in conf:  # detection is measured with the true rig
                det = {sp: _pooled_detection([_find(records, conditions=c, phantom="colour",
                                                    trajectory=t, marker_mm=s, rig="true",
                                                    refine=ref, colour_space=sp)
                                              for t in o.trajectories
                                              for s in o.marker_sizes_mm])
                       for sp in o.colour_spaces}
                fin = {k: v for k, v in det.items() if np.isfinite(v)}
                top = max(fin.values()) if fin else None
                best.append(" = ".join(_space_label(k) for k, v in fin.items() if v == top)
                            if fin else NA)
            rows.append(["Colour space of highest detection percentage", c] + best
                        + [_space_label(THESIS["paper_best_detection_space"]), NA])
    tables["5.5"] = _table(
        f"Table 5.5: summary, opticnav vs thesis vs infrared ({fmt_mm(ref_s)} mm colour "
        f"marker at {fmt_mm(ref_d)} mm)", cols, rows,
        "Thesis: 5.5 mm (XY platform, RGB, white marker), 2.27 mm (robot, RMSE after SVD, "
        "RGB, white marker); related paper: HSL mean error 5.38 mm, RGB highest detection. "
        "Infrared trackers: about 0.25 mm. The phantom's card is coloured, not white.",
        label_columns=2)

    tables["conditions"] = _conditions_table(records, o, calibration or {})
    return tables


def _conditions_table(records: Sequence[dict], o: ExperimentOptions, calibration: dict
                      ) -> dict:
    """Ideal next to realistic: the calibration and the reference cell's tracking."""
    ref_s, ref_d = o.reference_marker_mm, o.reference_distance_mm
    grey = "square" in o.trajectories
    traj = "square" if grey else "circle"
    cols = ["conditions", "rig", "refinement", "calibration RMS (px)",
            "calibrated fx error (%)", "calibrated principal point error (px)",
            "calibrated baseline error (mm)", "detection (%)", "RMSE, no alignment (mm)",
            "RMSE after SVD (mm)", "rotation error median (deg)"]
    rows = []
    for c in o.conditions:
        cs = calibration.get(c, {})
        for rig in o.rigs:
            for ref in o.refinements:
                r = _find(records, conditions=c, phantom="grey", trajectory=traj,
                          marker_mm=ref_s, distance_mm=ref_d, rig=rig, refine=ref,
                          colour_space=NO_MASK)
                if rig == "calibrated" and cs.get("calibrated"):
                    calib = [_nan(cs["report"].get("rms_px")),
                             100.0 * max(abs(v) / cs["focal_true_px"][k]
                                         for k, v in cs["focal_error_px"].items()),
                             max(cs["principal_point_error_px"].values()),
                             cs["baseline_calibrated_mm"] - cs["baseline_true_mm"]]
                else:
                    calib = [float("nan")] * 4
                rows.append([c, rig, ref, *calib, _pooled_detection([r]),
                             _stat(r, "error_mm", "rms"), _stat(r, "aligned_error_mm", "rms"),
                             _stat(r, "rotation_error_deg", "median")])
    return _table(
        f"Image conditions: calibration and tracking of the {fmt_mm(ref_s)} mm grey marker at "
        f"{fmt_mm(ref_d)} mm ({'XY platform square' if grey else 'inclined circle'}), "
        "ideal next to realistic", cols, rows,
        "Calibration columns: opticnav's calibration of each condition's chessboard "
        "recording (realistic: the board as printed, bent and off in scale, filmed through "
        "the webcam pipeline) against the true rig; fx error = the larger of the two "
        "cameras'. '-' on the true rig: no calibration involved.", label_columns=3)


def _cell_text(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def json_value(v):
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_value(x) for x in v]
    return v


def tables_markdown(tables: dict, options: ExperimentOptions, calibration: dict,
                    seconds: dict) -> str:
    lines = ["# Markers experiment: the stereo-webcam ArUco thesis on opticnav's phantom", "",
             f"seed {options.seed}; marker sizes "
             f"{', '.join(fmt_mm(s) for s in options.marker_sizes_mm)} mm; distances "
             f"{', '.join(fmt_mm(d) for d in options.distances_mm)} mm; trajectories "
             f"{', '.join(options.trajectories)}; colour spaces "
             f"{', '.join(options.colour_spaces) or 'none'}; image conditions "
             f"{', '.join(options.conditions)}; refinements "
             f"{', '.join(options.refinements)}; render scale {options.render_scale:g}.",
             "'-' = not measured (no frames), 'n/a' = the thesis has no published number.", ""]
    for cond in options.conditions:
        c = calibration.get(cond, {})
        if c.get("calibrated"):
            lines.append(
                f"Calibrated rig, {cond}: RMS {_cell_text(c['report'].get('rms_px'))} px; "
                f"baseline {c['baseline_calibrated_mm']:.2f} mm "
                f"(true {c['baseline_true_mm']:.2f} mm); fx error "
                + ", ".join(f"{k} {v:+.2f} px" for k, v in c["focal_error_px"].items())
                + "; principal point error "
                + ", ".join(f"{k} {v:.2f} px"
                            for k, v in c["principal_point_error_px"].items()) + ".")
            lines.append("")
        elif options.calibrate:
            lines += [f"Calibration failed, {cond}: {c.get('stderr', '')}", ""]
    for key in sorted(tables, key=lambda k: (k != "conditions", k)):  # conditions first
        t = tables[key]
        lines += [f"## {t['title']}", "", "| " + " | ".join(t["columns"]) + " |",
                  "|" + "---|" * len(t["columns"])]
        for row in t["rows"]:
            lines.append("| " + " | ".join(_cell_text(v) for v in row) + " |")
        if t["note"]:
            lines += ["", t["note"]]
        lines.append("")
    lines.append(f"Wall time {seconds['wall_s']:.0f} s (render {seconds['render_s']:.0f} s, "
                 f"track {seconds['track_s']:.0f} s, calibrate {seconds['calibrate_s']:.0f} s "
                 "of worker time).")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, options, records, tables, calibration, seconds, thresholds):
    write_json(out / "records.json", json_value(records))
    write_json(out / "tables.json", json_value({
        "options": options.to_json(), "thesis": THESIS, "tables": tables,
        "calibration": calibration, "thresholds": thresholds, "seconds": seconds}))
    rows = []
    for key in sorted(tables):
        t = tables[key]
        for i, row in enumerate(t["rows"]):
            label = " / ".join(_cell_text(v) for v in row[:t["label_columns"]])
            for c, v in zip(t["columns"], row):
                rows.append([key, i, label, c, v if isinstance(v, str) else
                             (float(v) if v is not None else float("nan"))])
    write_csv(out / "tables.csv", ["table", "row", "row_label", "column", "value"], rows)
    write_text(out / "tables.md", tables_markdown(tables, options, calibration, seconds))

