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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from opticnav.errors import InputError
from opticnav.io.atomic import write_json
from opticnav.io.tables import read_table
from opticnav.evaluation.stats import STAT_KEYS, describe

EST_COLUMNS = ("frame", "pair", "marker", "x_mm", "y_mm", "z_mm", "triangulation_error_mm")
GT_COLUMNS = ("frame", "marker", "x_mm", "y_mm", "z_mm")


@dataclass(frozen=True)
class CompareOptions:
    """max_gate_mm: an estimate farther than this from every ground-truth marker of its
    frame is unmatched (> 0)."""

    max_gate_mm: float = 5.0

    def __post_init__(self):
        g = self.max_gate_mm
        if isinstance(g, bool) or not isinstance(g, int | float) or not math.isfinite(g) \
                or g <= 0:
            raise ValueError(f"CompareOptions.max_gate_mm: expected a number > 0, got {g!r}")


def _int_column(col: np.ndarray, path, name) -> np.ndarray:
    if not np.all(np.isfinite(col)) or np.any(col != np.round(col)):
        bad = int(np.flatnonzero(~np.isfinite(col) | (col != np.round(col)))[0])
        raise InputError(f"line {bad + 2}: expected an integer, got {col[bad]!r}", path=path,
                         field=name)
    return col.astype(np.int64)


def _finite(cols: dict, names, path) -> None:
    for name in names:
        bad = np.flatnonzero(~np.isfinite(cols[name]))
        if bad.size:
            raise InputError(f"line {int(bad[0]) + 2}: missing or non-finite value",
                             path=path, field=name)


def read_estimates(path) -> dict[str, np.ndarray]:
    """fiducials.csv as columns (InputError naming the file, column and line)."""
    numeric = ["frame", "marker", "x_mm", "y_mm", "z_mm", "triangulation_error_mm"]
    cols = read_table(path, required=EST_COLUMNS, numeric=numeric)
    _finite(cols, ["x_mm", "y_mm", "z_mm"], path)
    cols["frame"] = _int_column(cols["frame"], path, "frame")
    cols["marker"] = _int_column(cols["marker"], path, "marker")
    cols["pair"] = np.array([str(p) for p in cols["pair"]], dtype=object)
    n = len(cols["frame"])
    cols["method"] = np.array([str(x) for x in cols.get("method", [""] * n)], dtype=object)
    corr = cols.get("corrected")
    if corr is None:
        cols["corrected"] = np.array([""] * n, dtype=object)
    else:
        vals = [str(x).strip() for x in corr]
        bad = [i for i, x in enumerate(vals) if x not in ("0", "1", "")]
        if bad:
            raise InputError(f"line {bad[0] + 2}: expected 0 or 1, got {vals[bad[0]]!r}",
                             path=path, field="corrected")
        cols["corrected"] = np.array(vals, dtype=object)
    return cols


def read_ground_truth(path) -> dict[str, np.ndarray]:
    """gt/fiducials.csv as columns; ``visible`` (cameras joined by '|') kept if present."""
    cols = read_table(path, required=GT_COLUMNS,
                      numeric=["frame", "marker", "x_mm", "y_mm", "z_mm"])
    _finite(cols, ["x_mm", "y_mm", "z_mm"], path)
    cols["frame"] = _int_column(cols["frame"], path, "frame")
    cols["marker"] = _int_column(cols["marker"], path, "marker")
    return cols


def match_to_ground_truth(est: dict, gt: dict, options: CompareOptions = CompareOptions()):
    """Per estimate: (distance to the nearest GT marker of its frame (mm; NaN if none in
    the gate), index of that GT row (-1 if unmatched))."""
    n = len(est["frame"])
    dist = np.full(n, np.nan)
    idx = np.full(n, -1, np.int64)
    E = np.stack([est["x_mm"], est["y_mm"], est["z_mm"]], axis=1)
    G = np.stack([gt["x_mm"], gt["y_mm"], gt["z_mm"]], axis=1)
    for fr in np.unique(est["frame"]):
        ei = np.flatnonzero(est["frame"] == fr)
        gi = np.flatnonzero(gt["frame"] == fr)
        if gi.size == 0:
            continue
        d = np.linalg.norm(E[ei, None, :] - G[None, gi, :], axis=2)
        j = np.argmin(d, axis=1)
        dm = d[np.arange(len(ei)), j]
        ok = dm <= options.max_gate_mm
        dist[ei[ok]] = dm[ok]
        idx[ei[ok]] = gi[j[ok]]
    return dist, idx


def _group_label(method: str, corrected: str) -> str:
    if not method:
        return "all"
    return method + {"1": " (perspective-corrected)", "0": " (uncorrected)"}.get(corrected, "")


def _n_cameras(pair: str) -> int:
    return pair.count("|") + 1


def _expected_gt(gt: dict, pair: str | None) -> np.ndarray:
    """GT rows expected to be found (by the pair's cameras, if ``visible`` says)."""
    vis = gt.get("visible")
    if vis is None:
        return np.ones(len(gt["frame"]), bool)
    if pair is None:
        return np.array([len([c for c in str(v).split("|") if c]) >= 2 for v in vis])
    cams = pair.split("|")
    return np.array([all(c in str(v).split("|") for c in cams) for v in vis])


def _row(label: str, sel: np.ndarray, est: dict, dist: np.ndarray, idx: np.ndarray,
         gt: dict, pair: str | None) -> dict:
    matched = sel & (idx >= 0)
    keys = {(int(gt["frame"][i]), int(gt["marker"][i])) for i in idx[matched]}
    expected = _expected_gt(gt, pair)
    frames = set(int(f) for f in est["frame"][sel])
    exp_keys = {(int(f), int(m)) for f, m, e in zip(gt["frame"], gt["marker"], expected)
                if e and int(f) in frames}
    return {
        "pair": label,
        "n_estimates": int(sel.sum()),
        "n_unmatched": int((sel & (idx < 0)).sum()),
        "gt_found": len(keys & exp_keys) if exp_keys else len(keys),
        "gt_expected": len(exp_keys),
        "triangulation_error_mm": describe(est["triangulation_error_mm"][matched]),
        "distance_to_gt_mm": describe(dist[matched]),
    }


def compare(est: dict, gt: dict, options: CompareOptions = CompareOptions()) -> dict:
    """The comparison as plain data (what compare.json holds)."""
    dist, idx = match_to_ground_truth(est, gt, options)
    groups = []
    keys = list(dict.fromkeys(zip(est["method"], est["corrected"])))
    for method, corrected in keys:
        g = (est["method"] == method) & (est["corrected"] == corrected)
        pairs = sorted(set(est["pair"][g]), key=lambda p: (_n_cameras(p), p))
        rows = [_row(p, g & (est["pair"] == p), est, dist, idx, gt, p) for p in pairs]
        two = g & np.array([_n_cameras(p) <= 2 for p in est["pair"]])
        total = _row("total", two if two.any() else g, est, dist, idx, gt, None)
        groups.append({"method": method, "corrected": corrected,
                       "label": _group_label(method, corrected), "rows": rows,
                       "total": total})
    return {"max_gate_mm": options.max_gate_mm, "n_estimates": int(len(est["frame"])),
            "n_unmatched": int((idx < 0).sum()), "n_gt": int(len(gt["frame"])),
            "groups": groups}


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
    est = read_estimates(args.estimates)
    gt = read_ground_truth(args.ground_truth)
    result = compare(est, gt, options)
    result["estimates"] = str(Path(args.estimates))
    result["ground_truth"] = str(Path(args.ground_truth))
    out = sys.stdout
    console = Console(file=out, width=None if out.isatty() else 160, highlight=False)
    for t in render_tables(result):
        console.print(t)
    console.print(f"{result['n_estimates']} estimate(s), {result['n_unmatched']} unmatched "
                  f"(gate {options.max_gate_mm:g} mm), {result['n_gt']} ground-truth row(s)")
    if args.out:
        write_json(Path(args.out) / "compare.json", result)
    return 0
