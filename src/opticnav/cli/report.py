"""Statistics tables and a self-contained HTML report over skin-feature results.

  opticnav report OUT [OUT2 ...] [--gt GT_DIR ...] [--capture CAPTURE] [--pair camA|camB]

Each OUT is a results folder of ``opticnav skin`` (features.csv + summary.json) or of
``opticnav track-patient`` (patient_motion.csv); several give a per-capture table and a
total. Printed and written to the FIRST OUT:

  OUT/report.html         one self-contained page (figures embedded as PNG): tables per
                          region, capture and detector (n, mean, std, rms, min, q1, median,
                          q3, max of the inliers' triangulation error; area, features/cm²,
                          discarded ratio), MSER vs SURF Welch t-test and F-test, time per
                          stage; figures: detections and matches on the images of one pair,
                          error histogram per detector, box plots per capture, 3-D inlier
                          (blue) / outlier (red) cloud, time per stage; for a patient
                          motion: translation (of the patch centre) and rotation against
                          frame, estimated and true, inliers and status per frame, and
                          with --gt the TRE table
  OUT/report_tables.json  the same tables as JSON

``--gt``: a phantom's gt folder (gt/skin_features.csv, gt/patient_motion.csv), one for
every OUT or one for all: adds the distance of the inliers to the ground truth, and the
true motion and the TRE. The capture for the image figure is
the one recorded in summary.json (``capture``), else ``--capture``.
"""

from __future__ import annotations

import argparse
import math
import sys

from rich.console import Console
from rich.table import Table

from opticnav.errors import InputError
from opticnav.evaluation.skin_tables import STAT_KEYS, TableOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", nargs="+", metavar="OUT", help="results folder(s)")
    parser.add_argument("--gt", nargs="+", metavar="GT_DIR",
                        help="ground-truth folder(s) with skin_features.csv (one, or one per OUT)")
    parser.add_argument("--capture", metavar="CAPTURE",
                        help="capture of the first OUT (default: the one in its summary.json)")
    parser.add_argument("--pair", metavar="camA|camB", help="pair to draw (default: most matches)")
    parser.add_argument("--frame", type=int, help="frame to draw (default: the first)")
    parser.add_argument("--max-gate-mm", type=float, default=TableOptions().max_gate_mm,
                        help="largest distance to a ground-truth feature (default 2 mm)")
    parser.add_argument("--quiet", action="store_true", help="do not print the tables")


def _fmt(v) -> str:
    if isinstance(v, int):
        return str(v)
    return "nan" if not math.isfinite(v) else f"{v:.4f}"


def print_tables(tables: dict, *, label: str = "capture") -> None:
    """Print ``skin_tables.build_tables``' tables (``label``: what a row's ``capture`` is)."""
    out = sys.stdout
    console = Console(file=out, width=None if out.isatty() else 170, highlight=False)
    quantities = [("triangulation_error_mm", "triangulation error of the inliers (mm)")]
    if tables["has_gt"]:
        quantities.append(("distance_to_gt_mm", "distance of the inliers to the GT (mm)"))
    for m in tables.get("motion", []):
        ev = m.get("evaluation")
        line = f"{m['name']}: patient motion, {m['n_ok']}/{m['n_frames']} frames OK"
        if ev is not None:
            skin = ev["truths"].get("skin", ev["truths"]["body"])
            line += "; TRE rms " + ", ".join(
                f"{d} mm: {_fmt(v['rms'])}" for d, v in skin["tre_mm"].items())
            line += f"; rotation rms {_fmt(skin['rotation_error_deg']['rms'])} deg"
        console.print(line)
    if not tables["rows"]:
        return
    for q, title in quantities:
        t = Table(title=title)
        for c in (label, "region", "detector"):
            t.add_column(c)
        for k in STAT_KEYS:
            t.add_column(k, justify="right")
        for c in ("discarded", "area cm2", "feat/cm2"):
            t.add_column(c, justify="right")
        rows = [*tables["rows"], *tables["totals"]]
        for r in rows:
            t.add_row(r["capture"], r["region"], r["detector"],
                      *[_fmt(r[q][k]) for k in STAT_KEYS], _fmt(r["discarded_ratio"]),
                      _fmt(r["area_cm2"]), _fmt(r["features_per_cm2"]),
                      end_section=r is rows[-len(tables["totals"]) - 1] if tables["totals"]
                      else False)
        console.print(t)
    for test in tables["tests"]:
        if "error" in test:
            console.print(f"{test['capture']} {test['quantity']}: {test['error']}")
            continue
        w, f = test["welch_t"], test["f_test"]
        console.print(f"{test['capture']} {test['quantity']} MSER vs SURF: Welch t = "
                      f"{w['statistic']:.3f} (p = {w['p_value']:.4g}), F = {f['statistic']:.3f} "
                      f"(p = {f['p_value']:.4g})")
    for tm in tables["timings"]:
        stages = ", ".join(f"{k} {v:.3f}" for k, v in tm["stages_s"].items())
        console.print(f"{tm['capture']}: {tm['per_frame_s']:.3f} s/frame ({stages})")


def run(args: argparse.Namespace) -> int:
    from opticnav.evaluation.skin_report import write_skin_report

    try:
        options = TableOptions(max_gate_mm=args.max_gate_mm)
    except ValueError as e:
        raise InputError(str(e).removeprefix("TableOptions."), field="--max-gate-mm") from None
    tables, path = write_skin_report(args.results, gt=args.gt, capture=args.capture,
                                     pair=args.pair, frame=args.frame, options=options)
    if not args.quiet:
        print_tables(tables)
        print(f"wrote {path}", file=sys.stderr)
    return 0
