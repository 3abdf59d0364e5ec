"""Compare fiducial estimates with their ground truth: the study's Table 4.

  opticnav compare OUT/fiducials.csv GT/fiducials.csv [--max-gate-mm 5] [--out DIR]

ESTIMATES is a fiducials.csv (``frame, pair, marker, x_mm, y_mm, z_mm,
triangulation_error_mm``, more columns allowed); GROUND_TRUTH a gt/fiducials.csv
(``frame, marker, x_mm, y_mm, z_mm``, more columns allowed). Each estimate is matched to
the nearest ground-truth marker of the same frame; farther than ``--max-gate-mm`` it is
counted as unmatched (and left out of the statistics). Printed per pair and in total:
n, mean, std, rms, min, q1, median, q3, max of the triangulation error and of the Euclidean
distance to the ground truth (mm), and how many ground-truth markers were found.

If the estimates have a ``method`` (and ``corrected``) column, as opticnav's
fiducials_all.csv, one table is printed per method (and correction). Rows whose ``pair``
joins more than two cameras (multi-view estimates) are listed but not in the total.
``--out DIR`` writes DIR/compare.json. Malformed CSVs exit with code 2.
"""

from __future__ import annotations

import argparse
import math
import sys

from rich.console import Console
from rich.table import Table

from opticnav.errors import InputError
from opticnav.evaluation.fiducial_compare import CompareOptions, compare_files
from opticnav.evaluation.stats import STAT_KEYS


def _fmt(v) -> str:
    if isinstance(v, int):
        return str(v)
    return "nan" if not math.isfinite(v) else f"{v:.4f}"


def render_tables(result: dict) -> list[Table]:
    tables = []
    for g in result["groups"]:
        t = Table(title=f"Table 4 -- {g['label']}: triangulation error and distance to "
                        f"ground truth (mm)")
        t.add_column("pair")
        t.add_column("quantity")
        for k in STAT_KEYS:
            t.add_column(k, justify="right")
        t.add_column("found", justify="right")
        t.add_column("unmatched", justify="right")
        for r in [*g["rows"], g["total"]]:
            for q, name in (("triangulation_error_mm", "triangulation error"),
                            ("distance_to_gt_mm", "distance to GT")):
                first = q == "triangulation_error_mm"
                t.add_row(r["pair"] if first else "", name,
                          *[_fmt(r[q][k]) for k in STAT_KEYS],
                          f"{r['gt_found']}/{r['gt_expected']}" if first else "",
                          str(r["n_unmatched"]) if first else "",
                          end_section=not first)
        tables.append(t)
    return tables


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("estimates", metavar="FIDUCIALS_CSV", help="OUT/fiducials.csv")
    parser.add_argument("ground_truth", metavar="GROUND_TRUTH_CSV", help="gt/fiducials.csv")
    parser.add_argument("--max-gate-mm", type=float, default=CompareOptions().max_gate_mm,
                        help="largest distance of a match to the ground truth (default 5)")
    parser.add_argument("--out", metavar="DIR", help="write DIR/compare.json")


def run(args: argparse.Namespace) -> int:
    try:
        options = CompareOptions(max_gate_mm=args.max_gate_mm)
    except ValueError as e:
        raise InputError(str(e).removeprefix("CompareOptions."), field="--max-gate-mm") \
            from None
    result = compare_files(args.estimates, args.ground_truth, options, out_dir=args.out)
    out = sys.stdout
    console = Console(file=out, width=None if out.isatty() else 160, highlight=False)
    for t in render_tables(result):
        console.print(t)
    console.print(f"{result['n_estimates']} estimate(s), {result['n_unmatched']} unmatched "
                  f"(gate {options.max_gate_mm:g} mm), {result['n_gt']} ground-truth row(s)")
    return 0
