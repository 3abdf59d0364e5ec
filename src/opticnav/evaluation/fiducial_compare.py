"""Fiducial estimates against their ground truth: the study's Table 4, as plain data.

Each estimate is matched to the nearest ground-truth marker of the same frame; farther than
``CompareOptions.max_gate_mm`` it is unmatched (and left out of the statistics). Per pair and
in total: n, mean, std, rms, min, q1, median, q3, max of the triangulation error and of the
Euclidean distance to the ground truth (mm), and how many ground-truth markers were found.
``opticnav compare`` prints it (``opticnav.cli.compare``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.evaluation.stats import describe
from opticnav.io.atomic import write_json
from opticnav.io.tables import read_table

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


def compare_files(estimates: str | Path, ground_truth: str | Path,
                  options: CompareOptions = CompareOptions(), *,
                  out_dir: str | Path | None = None) -> dict:
    """``compare`` of two CSV files (InputError naming the file on bad input); with
    ``out_dir`` also writes out_dir/compare.json."""
    result = compare(read_estimates(estimates), read_ground_truth(ground_truth), options)
    result["estimates"] = str(Path(estimates))
    result["ground_truth"] = str(Path(ground_truth))
    if out_dir is not None:
        write_json(Path(out_dir) / "compare.json", result)
    return result
