"""Statistics tables over skin-feature results folders (features.csv + summary.json).

A results folder is what ``opticnav skin CAPTURE --out OUT`` writes. For one or more
folders (captures) this builds, as plain data:

* ``rows``: per capture, per region and per detector: the descriptive statistics
  (``stats.descriptive.describe``: n, mean, std, rms, min, q1, median, q3, max, mm) of the
  INLIERS' ``triangulation_error_mm``; with a ground truth also of their distance to the
  nearest ground-truth skin feature of the same frame (within ``max_gate_mm``); and
  ``n_matches``, ``n_inliers``, ``discarded_ratio`` (1 - inliers / matches), ``area_cm2``,
  ``features_per_cm2`` (from summary.json; for the whole region only). A region is the
  value of a ``region`` (or ``roi``) column of features.csv if there is one, else
  ``whole``. Each detector also gets a ``total`` row pooling every capture.
* ``tests``: per capture and in total, MSER vs SURF: Welch's two-sample t-test of the
  means and the F-test of the variances (``stats.descriptive.t_test`` / ``f_test``) of
  the inliers' triangulation errors (and distances to the ground truth).
* ``timings``: per capture, the mean time per frame of every stage (s) from summary.json,
  and the total per frame.

The ground truth (``gt_dirs``: one phantom ``gt`` folder per capture, or one for all) is
read from ``GT/skin_features.csv`` (``frame, id, x_mm, y_mm, z_mm``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.evaluation.stats import STAT_KEYS, describe, f_test, t_test
from opticnav.io.tables import read_table
from opticnav.skin.results_io import FeatureTable, read_features

__all__ = ["TableOptions", "ResultsFolder", "load_results", "pool_results", "gt_distances",
           "build_tables", "STAT_KEYS"]

WHOLE = "whole"
REGION_COLUMNS = ("region", "roi")


@dataclass(frozen=True)
class TableOptions:
    """max_gate_mm: a feature farther than this from every ground-truth feature is not
    matched to the ground truth (> 0). alpha: significance level of the tests."""

    max_gate_mm: float = 2.0
    alpha: float = 0.05

    def __post_init__(self):
        for name in ("max_gate_mm", "alpha"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"TableOptions.{name}: expected a number > 0, got {v!r}")
        if self.alpha >= 1:
            raise ValueError(f"TableOptions.alpha: expected < 1, got {self.alpha!r}")


@dataclass(frozen=True, eq=False)
class ResultsFolder:
    """One results folder: its name (the folder's), features, region per feature, summary."""

    name: str
    path: Path
    features: FeatureTable
    region: np.ndarray  # (N,) str
    summary: dict


def load_results(path: str | Path, *, name: str | None = None) -> ResultsFolder:
    """Read OUT/features.csv and OUT/summary.json (InputError naming the file)."""
    p = Path(path)
    if not p.is_dir():
        raise InputError("results folder not found", path=p)
    feats = read_features(p / "features.csv")
    header = read_table(p / "features.csv", required=())
    region = np.full(len(feats), WHOLE, dtype=object)
    for col in REGION_COLUMNS:
        if col in header:
            region = np.array([str(x) if str(x) else WHOLE for x in header[col]], dtype=object)
            break
    sp = p / "summary.json"
    if not sp.is_file():
        raise InputError("file not found", path=sp)
    try:
        summary = json.loads(sp.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not a readable JSON file ({e})", path=sp) from None
    if not isinstance(summary, dict):
        raise InputError("expected a JSON object", path=sp)
    if "detectors" in summary and not isinstance(summary["detectors"], dict):
        raise InputError("expected an object", path=sp, field="detectors")
    return ResultsFolder(name or p.resolve().name, p, feats, region, summary)


def pool_results(folders: Sequence[ResultsFolder], *, name: str, path: str | Path,
                 gt: Sequence[dict] | None = None) -> tuple[ResultsFolder, dict | None]:
    """Several results folders (e.g. the captures of one patient) as one, with their ground
    truths (one per folder) pooled alike.

    Features are concatenated; frame numbers are offset per folder (by the frames of the
    folders before it) so frames of different captures stay apart, in the ground truth too.
    The summary holds, per detector, ``area_cm2`` and ``features_per_cm2`` as the means over
    the folders (as the totals of ``build_tables``), ``timings_s`` as the frame-weighted
    means of the folders' per-frame means, and ``frames`` (offset).
    """
    folders = list(folders)
    if not folders:
        raise ValueError("folders: need at least one results folder")
    if gt is not None and len(gt) != len(folders):
        raise ValueError(f"gt: expected {len(folders)} ground truths, got {len(gt)}")
    parts, regions, frames, gts = [], [], [], []
    offset = 0
    dets: dict[str, dict[str, list]] = {}
    weighted: dict[str, list[tuple[float, int]]] = {}
    for k, f in enumerate(folders):
        ft = f.features
        own = [int(x) for x in f.summary.get("frames", [])
               if isinstance(x, int | float) and not isinstance(x, bool)]
        top = max([*own, *ft.frame.tolist(), -1])
        if gt is not None and len(gt[k]["frame"]):
            top = max(top, int(np.nanmax(gt[k]["frame"])))
        parts.append(FeatureTable(ft.frame + offset, ft.pair, ft.detector, ft.xyz_mm,
                                  ft.triangulation_error_mm, ft.inlier, ft.px_a, ft.px_b))
        regions.append(f.region)
        frames += [x + offset for x in own]
        if gt is not None:
            gts.append({**gt[k], "frame": np.asarray(gt[k]["frame"]) + offset})
        for det, s in f.summary.get("detectors", {}).items():
            if isinstance(s, dict):
                d = dets.setdefault(str(det), {"area_cm2": [], "features_per_cm2": []})
                for key in d:
                    d[key].append(_nan(s.get(key)))
        n = len(own)
        for stage, t in _timings(f.summary)["stages_s"].items():
            weighted.setdefault(stage, []).append((t, n))
        weighted.setdefault("total", []).append((_timings(f.summary)["per_frame_s"], n))
        offset += top + 1
    cat = [np.concatenate([getattr(p, a) for p in parts]) for a in (
        "frame", "pair", "detector", "xyz_mm", "triangulation_error_mm", "inlier", "px_a",
        "px_b")]
    timings = {}
    for stage, vals in weighted.items():
        ok = [(t, n) for t, n in vals if math.isfinite(t) and n > 0]
        total = sum(n for _, n in ok)
        timings[stage] = {"mean": sum(t * n for t, n in ok) / total if total
                          else float("nan")}
    summary = {"frames": frames, "timings_s": timings,
               "detectors": {d: {k: _finite_mean(v) for k, v in s.items()}
                             for d, s in dets.items()}}
    pooled_gt = None
    if gt is not None:
        pooled_gt = {c: np.concatenate([np.asarray(g[c]) for g in gts])
                     for c in ("frame", "x_mm", "y_mm", "z_mm")}
    return ResultsFolder(name, Path(path), FeatureTable(*cat),
                         np.concatenate(regions), summary), pooled_gt


def read_gt_features(gt_dir: str | Path) -> dict[str, np.ndarray]:
    """GT/skin_features.csv as columns (frame, id, x_mm, y_mm, z_mm)."""
    path = Path(gt_dir) / "skin_features.csv"
    return read_table(path, required=("frame", "id", "x_mm", "y_mm", "z_mm"),
                      numeric=("frame", "id", "x_mm", "y_mm", "z_mm"))


def gt_distances(features: FeatureTable, gt: dict, max_gate_mm: float) -> np.ndarray:
    """(N,) distance of every feature to the nearest GT feature of its frame (NaN beyond
    the gate or without GT for that frame)."""
    out = np.full(len(features), np.nan)
    G = np.stack([gt["x_mm"], gt["y_mm"], gt["z_mm"]], axis=1)
    for fr in np.unique(features.frame):
        ei = np.flatnonzero(features.frame == fr)
        gi = np.flatnonzero(gt["frame"] == fr)
        if gi.size == 0:
            continue
        # chunked nearest neighbour (features x GT can be ~1e4 x 3e2)
        for s in range(0, len(ei), 2048):
            e = ei[s:s + 2048]
            d = np.linalg.norm(features.xyz_mm[e, None, :] - G[None, gi, :], axis=2).min(axis=1)
            out[e] = np.where(d <= max_gate_mm, d, np.nan)
    return out


def _detectors(folders: Sequence[ResultsFolder]) -> list[str]:
    seen: dict[str, None] = {}
    for f in folders:
        for d in f.summary.get("detectors", {}):
            seen[str(d)] = None
        for d in f.features.detector:
            seen[str(d)] = None
    return list(seen)


def _nan(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return x


def _row(capture: str, region: str, detector: str, feats: FeatureTable, sel: np.ndarray,
         dist: np.ndarray | None, summ: dict | None) -> dict:
    inl = sel & feats.inlier
    n_match = int(sel.sum())
    n_inl = int(inl.sum())
    row = {"capture": capture, "region": region, "detector": detector,
           "triangulation_error_mm": describe(feats.triangulation_error_mm[inl]),
           "n_matches": n_match, "n_inliers": n_inl,
           "discarded_ratio": (1 - n_inl / n_match) if n_match else float("nan"),
           "area_cm2": float("nan"), "features_per_cm2": float("nan")}
    if dist is not None:
        row["distance_to_gt_mm"] = describe(dist[inl])
        row["gt_matched_ratio"] = (float(np.isfinite(dist[inl]).sum()) / n_inl) if n_inl \
            else float("nan")
    if summ is not None:
        row["area_cm2"] = _nan(summ.get("area_cm2"))
        row["features_per_cm2"] = _nan(summ.get("features_per_cm2"))
    return row


def _tests(a: np.ndarray, b: np.ndarray, alpha: float) -> dict:
    out = {}
    try:
        out["welch_t"] = t_test(a, b, alpha=alpha).as_dict()
        out["f_test"] = f_test(a, b, alpha=alpha).as_dict()
    except ValueError as e:
        out["error"] = str(e)
    return out


def build_tables(folders: Sequence[ResultsFolder], *, gt: Sequence[dict] | None = None,
                 options: TableOptions = TableOptions()) -> dict:
    """The statistics tables (module docstring) as a JSON-able dict.

    ``gt``: one ground truth (``read_gt_features``) per folder, or a single one for all.
    """
    folders = list(folders)
    if not folders:
        raise ValueError("folders: need at least one results folder")
    if gt is not None:
        gt = list(gt)
        if len(gt) == 1 and len(folders) > 1:
            gt = gt * len(folders)
        if len(gt) != len(folders):
            raise ValueError(f"gt: expected 1 or {len(folders)} ground truths, got {len(gt)}")
    dets = _detectors(folders)
    dists = [None if gt is None else gt_distances(f.features, g, options.max_gate_mm)
             for f, g in zip(folders, gt or [None] * len(folders))]
    rows, tests, timings = [], [], []
    pooled: dict[str, dict[str, list]] = {d: {"err": [], "dist": [], "n": [0, 0], "area": [],
                                              "fpc": []} for d in dets}
    for f, dist in zip(folders, dists):
        ft = f.features
        regions = list(dict.fromkeys(f.region.tolist())) or [WHOLE]
        sdet = f.summary.get("detectors", {})
        for det in dets:
            dsel = ft.detector == det
            for reg in regions:
                sel = dsel & (f.region == reg)
                summ = sdet.get(det) if (reg == WHOLE and isinstance(sdet.get(det), dict)) \
                    else None
                rows.append(_row(f.name, reg, det, ft, sel, dist, summ))
            if len(regions) > 1:
                rows.append(_row(f.name, "all", det, ft, dsel, dist, None))
            inl = dsel & ft.inlier
            p = pooled[det]
            p["err"].append(ft.triangulation_error_mm[inl])
            if dist is not None:
                p["dist"].append(dist[inl])
            p["n"][0] += int(dsel.sum())
            p["n"][1] += int(inl.sum())
            if isinstance(sdet.get(det), dict):
                p["area"].append(_nan(sdet[det].get("area_cm2")))
                p["fpc"].append(_nan(sdet[det].get("features_per_cm2")))
        if "mser" in dets and "surf" in dets:
            a = ft.triangulation_error_mm[(ft.detector == "mser") & ft.inlier]
            b = ft.triangulation_error_mm[(ft.detector == "surf") & ft.inlier]
            t = {"capture": f.name, "quantity": "triangulation_error_mm",
                 **_tests(a, b, options.alpha)}
            tests.append(t)
            if dist is not None:
                a = dist[(ft.detector == "mser") & ft.inlier]
                b = dist[(ft.detector == "surf") & ft.inlier]
                tests.append({"capture": f.name, "quantity": "distance_to_gt_mm",
                              **_tests(a, b, options.alpha)})
        timings.append({"capture": f.name, **_timings(f.summary)})
    totals = []
    for det in dets:
        p = pooled[det]
        err = np.concatenate(p["err"]) if p["err"] else np.zeros(0)
        n_m, n_i = p["n"]
        row = {"capture": "total", "region": "all", "detector": det,
               "triangulation_error_mm": describe(err), "n_matches": n_m, "n_inliers": n_i,
               "discarded_ratio": (1 - n_i / n_m) if n_m else float("nan"),
               "area_cm2": _finite_mean(p["area"]),
               "features_per_cm2": _finite_mean(p["fpc"])}
        if gt is not None:
            d = np.concatenate(p["dist"]) if p["dist"] else np.zeros(0)
            row["distance_to_gt_mm"] = describe(d)
            row["gt_matched_ratio"] = float(np.isfinite(d).sum() / n_i) if n_i else float("nan")
        totals.append(row)
    if len(folders) > 1 and "mser" in pooled and "surf" in pooled:
        a = _cat(pooled["mser"]["err"])
        b = _cat(pooled["surf"]["err"])
        tests.append({"capture": "total", "quantity": "triangulation_error_mm",
                      **_tests(a, b, options.alpha)})
        if gt is not None:
            tests.append({"capture": "total", "quantity": "distance_to_gt_mm",
                          **_tests(_cat(pooled["mser"]["dist"]), _cat(pooled["surf"]["dist"]),
                                   options.alpha)})
    return {"captures": [f.name for f in folders], "detectors": dets,
            "has_gt": gt is not None, "rows": rows, "totals": totals, "tests": tests,
            "timings": timings, "max_gate_mm": options.max_gate_mm, "alpha": options.alpha}


def _cat(parts) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def _finite_mean(values) -> float:
    v = np.asarray([x for x in values if math.isfinite(x)], np.float64)
    return float(v.mean()) if v.size else float("nan")


def _timings(summary: dict) -> dict:
    """Mean seconds per frame of each stage (summary.json ``timings_s``), and the total."""
    t = summary.get("timings_s", {})
    stages = {}
    if isinstance(t, dict):
        for k, v in t.items():
            if isinstance(v, dict):
                stages[str(k)] = _nan(v.get("mean"))
            else:
                stages[str(k)] = _nan(v)
    per_frame = stages.pop("total", float("nan"))
    if not math.isfinite(per_frame):
        per_frame = float(sum(v for v in stages.values() if math.isfinite(v)))
    return {"stages_s": stages, "per_frame_s": per_frame,
            "n_frames": len(summary.get("frames", [])) if isinstance(summary.get("frames"),
                                                                      list) else 0}
