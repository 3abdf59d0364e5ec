"""The study's tables across patients and its report, at the top of a batch run's OUT.

The captures of each patient are pooled (``skin_tables.pool_results``) and tabulated by
``skin_tables.build_tables``: per patient and detector (the study's Tables 2 and 3) n, mean,
std, rms, min, q1, median, q3, max of the inliers' triangulation error, matches, inliers,
discarded ratio, area_cm2 and features_per_cm2 (means over the patient's captures), a
``total`` row per detector over all patients; MSER vs SURF Welch t-test and F-test per
patient and in total; the mean time per frame of every stage per patient (the study's
Fig. 5). With a gt folder (``skin_features.csv``) on EVERY completed capture, the distance
of the inliers to the ground truth is tabulated too. The study file's ``region`` and
further columns are carried per patient (distinct values joined by ``|``).

Writes ``study_tables.json`` (all of it, with a fingerprint of the results it was made
from), ``study_tables.csv`` (a row per patient and detector, then the totals),
``study_tests.csv`` and ``report.html`` (``skin_report``'s tables and figures: box plots
per patient, time per patient and stage, error histogram; the failed captures). When the
fingerprint is unchanged the files are left as they are (a re-run does no work).
"""

from __future__ import annotations

import hashlib
import html
import json
from collections.abc import Sequence
from pathlib import Path

from opticnav.evaluation.batch.resume import read_record
from opticnav.evaluation.batch.study import Study, StudyRow
from opticnav.evaluation.skin_report import (
    CSS,
    fig_boxplots,
    fig_histogram,
    fig_timings,
    figure_png,
    img_tag,
    stats_table,
    tests_table,
    timings_table,
    write_report,
)
from opticnav.evaluation.skin_summary import options_json
from opticnav.evaluation.skin_tables import (
    STAT_KEYS,
    TableOptions,
    build_tables,
    gt_distances,
    load_results,
    pool_results,
    read_gt_features,
)
from opticnav.io.atomic import write_csv, write_json

__all__ = ["TABLES_JSON", "TABLES_CSV", "TESTS_CSV", "REPORT_HTML", "study_tables",
           "write_study_outputs"]

TABLES_JSON = "study_tables.json"
TABLES_CSV = "study_tables.csv"
TESTS_CSV = "study_tests.csv"
REPORT_HTML = "report.html"
OUTPUTS = (TABLES_JSON, TABLES_CSV, TESTS_CSV, REPORT_HTML)


def _joined(values) -> str:
    return "|".join(dict.fromkeys(v for v in values if v))


def study_tables(out: Path, study: Study, rows: Sequence[StudyRow], *,
                 options: TableOptions | None = None):
    """(tables, pooled folders, per-patient GT distances or None) of the rows' results in
    OUT/<patient>/<capture>/ (module docstring). InputError naming a results file that
    cannot be read."""
    options = options or TableOptions()
    with_gt = all(r.gt is not None and (r.gt / "skin_features.csv").is_file() for r in rows)
    by_patient: dict[str, list[StudyRow]] = {}
    for r in rows:
        by_patient.setdefault(r.patient, []).append(r)
    pooled, pooled_gt, patients = [], [], []
    for patient, prow in by_patient.items():
        folders = [load_results(out / patient / r.name, name=r.name) for r in prow]
        gts = [read_gt_features(r.gt) for r in prow] if with_gt else None
        folder, gt = pool_results(folders, name=patient, path=out / patient, gt=gts)
        pooled.append(folder)
        pooled_gt.append(gt)
        patients.append({"patient": patient, "captures": [r.name for r in prow],
                         "n_frames": len(folder.summary["frames"]),
                         **{c: _joined(r.carried([c])[c] for r in prow)
                            for c in study.columns}})
    tables = build_tables(pooled, gt=pooled_gt if with_gt else None, options=options)
    tables["patients"] = patients
    tables["columns"] = list(study.columns)
    dist = ([gt_distances(f.features, g, options.max_gate_mm) for f, g in zip(pooled, pooled_gt)]
            if with_gt else None)
    return tables, pooled, dist


def _fingerprint(study: Study, rows: Sequence[StudyRow], errors, options: TableOptions,
                 out: Path) -> str:
    doc = {"study": str(study.path), "columns": list(study.columns),
           "rows": [[r.patient, r.name, r.carried(study.columns),
                     (read_record(out / r.patient / r.name) or {}).get("fingerprint")]
                    for r in rows],
           "errors": [[e.patient, e.capture, e.file, e.message] for e in errors],
           "options": options_json(options)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode("utf-8")).hexdigest()


def _stat_columns(prefix: str) -> list[str]:
    return [f"{prefix}_{k}" for k in STAT_KEYS]


def _csv_rows(tables: dict) -> tuple[list[str], list[list]]:
    carried = tables["columns"]
    info = {p["patient"]: p for p in tables["patients"]}
    header = ["patient", "detector", "captures", "n_frames", *carried,
              *_stat_columns("triangulation_error_mm"), "n_matches", "n_inliers",
              "discarded_ratio", "area_cm2", "features_per_cm2"]
    if tables["has_gt"]:
        header += [*_stat_columns("distance_to_gt_mm"), "gt_matched_ratio"]
    out = []
    for r in [*tables["rows"], *tables["totals"]]:
        if r["region"] not in ("whole", "all"):
            continue
        p = info.get(r["capture"])
        if p is None:  # the totals
            caps = sum(len(q["captures"]) for q in tables["patients"])
            frames = sum(q["n_frames"] for q in tables["patients"])
            row = ["total", r["detector"], caps, frames, *[""] * len(carried)]
        else:
            row = [p["patient"], r["detector"], len(p["captures"]), p["n_frames"],
                   *[p[c] for c in carried]]
        row += [r["triangulation_error_mm"][k] for k in STAT_KEYS]
        row += [r["n_matches"], r["n_inliers"], r["discarded_ratio"], r["area_cm2"],
                r["features_per_cm2"]]
        if tables["has_gt"]:
            row += [r["distance_to_gt_mm"][k] for k in STAT_KEYS] + [r["gt_matched_ratio"]]
        out.append(row)
    return header, out


TESTS_COLUMNS = ("patient", "quantity", "welch_t", "welch_df", "welch_p", "f_statistic",
                 "f_df1", "f_df2", "f_p", "significant_means", "significant_variances",
                 "note")


def _test_rows(tables: dict) -> list[list]:
    out = []
    for t in tables["tests"]:
        if "error" in t:
            out.append([t["capture"], t["quantity"], *[""] * 9, t["error"]])
            continue
        w, f = t["welch_t"], t["f_test"]
        out.append([t["capture"], t["quantity"], w["statistic"], w["df"][0], w["p_value"],
                    f["statistic"], f["df"][0], f["df"][1], f["p_value"],
                    int(w["significant"]), int(f["significant"]), ""])
    return out


def _report(study: Study, tables: dict | None, pooled, dist, errors, n_rows: int) -> str:
    title = "opticnav study report"
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{title}</title>"
             f"<style>{CSS}</style></head><body><h1>{title}</h1>"]
    n_pat = len(study.patients)
    parts.append(f"<p class='note'>Study {html.escape(str(study.path))}: {len(study.rows)} "
                 f"capture(s) of {n_pat} patient(s); {n_rows} tabulated, {len(errors)} "
                 "failed (listed at the end).</p>")
    if tables is not None:
        cols = tables["columns"]
        parts.append("<h2>Patients</h2><table><tr><th class='l'>patient</th>"
                     "<th class='l'>captures</th><th>frames</th>"
                     + "".join(f"<th class='l'>{html.escape(c)}</th>" for c in cols) + "</tr>")
        for p in tables["patients"]:
            parts.append(f"<tr><td class='l'>{html.escape(p['patient'])}</td><td class='l'>"
                         f"{html.escape(', '.join(p['captures']))}</td><td>{p['n_frames']}"
                         "</td>" + "".join(f"<td class='l'>{html.escape(p[c])}</td>"
                                           for c in cols) + "</tr>")
        parts.append("</table><h2>Statistics</h2>")
        rows = [*tables["rows"], *tables["totals"]]
        parts.append(stats_table(rows, "triangulation_error_mm", "Tables 2 and 3: "
                                 "triangulation error of the inliers per patient and detector "
                                 "(mm)", label="patient"))
        if tables["has_gt"]:
            parts.append(stats_table(rows, "distance_to_gt_mm", "Distance of the inliers to "
                                     f"the ground truth (mm, gate {tables['max_gate_mm']:g} "
                                     "mm)", label="patient"))
        parts.append(f"<h3>MSER vs SURF (alpha {tables['alpha']:g})</h3>")
        parts.append(tests_table(tables["tests"], label="patient"))
        parts.append("<h3>Time per patient and stage (mean s per frame)</h3>")
        parts.append(timings_table(tables["timings"], label="patient"))
        parts.append("<h2>Figures</h2>")
        parts.append(img_tag(figure_png(fig_boxplots(pooled, dist, per="patient")),
                             "box plots per patient"))
        if any(t["stages_s"] for t in tables["timings"]):
            parts.append(img_tag(figure_png(fig_timings(
                tables["timings"], title="Time per patient and stage (the study's Fig. 5)")),
                                 "time per patient and stage (Fig. 5)"))
        parts.append(img_tag(figure_png(fig_histogram(pooled)),
                             "triangulation error histogram"))
    else:
        parts.append("<p>No capture completed: no tables.</p>")
    parts.append(f"<h2>Failed captures ({len(errors)})</h2>")
    if errors:
        parts.append("<table><tr>" + "".join(f"<th class='l'>{c}</th>" for c in
                                             ("patient", "capture", "file", "message"))
                     + "</tr>")
        for e in errors:
            parts.append("<tr>" + "".join(f"<td class='l'>{html.escape(str(v))}</td>" for v in
                                          (e.patient, e.capture, e.file, e.message)) + "</tr>")
        parts.append("</table>")
    else:
        parts.append("<p class='note'>None.</p>")
    parts.append("</body></html>\n")
    return "".join(parts)


def write_study_outputs(out: Path, study: Study, rows: Sequence[StudyRow], errors, *,
                        options: TableOptions | None = None, force: bool = False
                        ) -> dict | None:
    """Write the tables and the report of ``rows`` (the completed captures) into OUT; the
    tables (None if no capture completed, or if the outputs were up to date (same
    fingerprint) and left alone)."""
    options = options or TableOptions()
    key = _fingerprint(study, rows, errors, options, out)
    if not force and all((out / f).is_file() for f in OUTPUTS):
        try:
            old = json.loads((out / TABLES_JSON).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            old = None
        if isinstance(old, dict) and old.get("fingerprint") == key:
            return None
    tables, pooled, dist = (None, [], None)
    if rows:
        tables, pooled, dist = study_tables(out, study, rows, options=options)
    doc = {"fingerprint": key, "study": str(study.path),
           "errors": [{"patient": e.patient, "capture": e.capture, "file": e.file,
                       "message": e.message} for e in errors],
           "tables": tables}
    if tables is not None:
        header, csv_rows = _csv_rows(tables)
        write_csv(out / TABLES_CSV, header, csv_rows)
        write_csv(out / TESTS_CSV, TESTS_COLUMNS, _test_rows(tables))
    else:
        write_csv(out / TABLES_CSV, ["patient", "detector"], [])
        write_csv(out / TESTS_CSV, TESTS_COLUMNS, [])
    write_report(out / REPORT_HTML, _report(study, tables, pooled, dist, errors, len(rows)))
    write_json(out / TABLES_JSON, doc)  # last: its fingerprint says the others are complete
    return tables
