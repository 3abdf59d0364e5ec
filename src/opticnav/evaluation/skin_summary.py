"""``summary.json`` of ``opticnav skin``: per-detector statistics and per-stage timings.

``summarize(results, options=...)`` builds a plain JSON-able dict from ``FrameResult``s:

* ``detectors.<name>``: the descriptive statistics (``stats.descriptive.describe``: n, mean,
  std, rms, min, q1, median, q3, max, mm) of ``triangulation_error_mm`` over the INLIER
  matches of every pair and frame, plus ``n_matches``, ``n_inliers``, ``discarded_ratio``
  (1 - inliers / matches, pooled over frames), ``area_cm2`` and ``features_per_cm2`` (means
  over the frames that have an area), ``surface`` (fitted model per frame),
  ``per_pair`` (n_matches, n_inliers, discarded_ratio) and ``all_matches`` (the same
  statistics over every match, inliers or not);
* ``timings_s``: per stage (preprocess, detect, describe, match, triangulate, msac, area;
  preprocess shared, the others per detector) the mean, median and max over frames, and
  ``total``;
* ``frames``, ``messages``.

Later tooling (full statistics tables, t-tests/F-test, the HTML report) builds on this and
on features.csv; keep the keys stable.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from opticnav.evaluation.stats import describe

__all__ = ["summarize", "options_json"]


def _timing_stats(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "max": float("nan")}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}


def _mean(values) -> float:
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    return float(v.mean()) if v.size else float("nan")


def options_json(options) -> dict | None:
    """An options dataclass as plain JSON data (nested dataclasses as dicts, tuples as
    lists); None stays None."""
    if options is None:
        return None

    def conv(o):
        if dataclasses.is_dataclass(o):
            return {f.name: conv(getattr(o, f.name)) for f in dataclasses.fields(o)}
        if isinstance(o, tuple | list):
            return [conv(x) for x in o]
        if isinstance(o, np.generic):
            return o.item()
        return o

    return conv(options)


def summarize(results: Sequence, *, options=None) -> dict:
    """summary.json content from ``FrameResult`` objects (see the module docstring)."""
    results = list(results)
    dets: list[str] = []
    for fr in results:
        for d in fr.detectors:
            if d not in dets:
                dets.append(d)
    out: dict = {"frames": [int(fr.frame) for fr in results], "detectors": {}}
    stage_names: list[str] = []
    for fr in results:
        for k in fr.timings_s:
            if k not in stage_names:
                stage_names.append(k)
    for det in dets:
        inl_err, all_err = [], []
        n_match = n_inl = 0
        areas, fpc, surfaces = [], [], []
        per_pair: dict[str, dict[str, int]] = {}
        det_t: dict[str, list[float]] = {}
        for fr in results:
            dr = fr.detectors.get(det)
            if dr is None:
                continue
            n_match += dr.n_matches
            n_inl += dr.n_inliers
            if dr.area_cm2 > 0:
                areas.append(dr.area_cm2)
                fpc.append(dr.features_per_cm2)
            surfaces.append(dr.surface)
            for pr in dr.pairs:
                inl_err.append(pr.error_mm[pr.inlier])
                all_err.append(pr.error_mm)
                p = per_pair.setdefault(pr.name, {"n_matches": 0, "n_inliers": 0})
                p["n_matches"] += len(pr)
                p["n_inliers"] += int(np.count_nonzero(pr.inlier))
            for k, v in dr.timings_s.items():
                det_t.setdefault(k, []).append(v)
        for p in per_pair.values():
            p["discarded_ratio"] = (1 - p["n_inliers"] / p["n_matches"]) if p["n_matches"] \
                else float("nan")
        stats = describe(np.concatenate(inl_err) if inl_err else [])
        out["detectors"][det] = {
            **stats,
            "n_matches": int(n_match),
            "n_inliers": int(n_inl),
            "discarded_ratio": (1 - n_inl / n_match) if n_match else float("nan"),
            "area_cm2": _mean(areas),
            "features_per_cm2": _mean(fpc),
            "surface": surfaces,
            "per_pair": per_pair,
            "all_matches": describe(np.concatenate(all_err) if all_err else []),
            "timings_s": {k: _timing_stats(v) for k, v in det_t.items()},
        }
    timings = {}
    for k in stage_names:
        timings[k] = _timing_stats([fr.timings_s.get(k, 0.0) for fr in results])
    timings["total"] = _timing_stats([sum(fr.timings_s.values()) for fr in results])
    out["timings_s"] = timings
    out["messages"] = [m for fr in results for m in fr.messages]
    out["options"] = options_json(options)
    return out
