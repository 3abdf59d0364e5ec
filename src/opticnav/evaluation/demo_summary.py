"""The demo's figures per image condition, and their comparison (ideal next to realistic).

``demo_figures(root)`` reads what the demo's steps wrote under ``root`` (one condition):
``markers_results/calibration_report.json`` (rig RMS), ``markers_results/evaluation.json``
(the marker against its truth), ``skin_results/features.csv`` with ``skin_phantom/gt``
(``evaluation.skin_truth``, frame 0: the demo renders one) and
``skin_results/compare.json`` (the skin markers against their truth).
``write_comparison(out, roots)`` writes ``comparison.json`` and ``comparison.md`` with
one column per condition and the acceptance target of issue 12 for the realistic
phantoms.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from opticnav.errors import InputError
from opticnav.io.atomic import write_json, write_text

# (key, label, target on the realistic phantoms, issue 12); None: no number to meet
QUANTITIES = (
    ("calibration_rms_px", "calibration RMS (px)", "within the real range (bench_conditions)"),
    ("marker_rmse_mm", "marker RMSE, no alignment (mm)", "<= 0.15"),
    ("marker_rmse_aligned_mm", "marker RMSE after SVD alignment (mm)", None),
    ("marker_rotation_median_deg", "marker rotation error median (deg)", "<= 0.2"),
    ("marker_detection_pct", "marker detection (%)", None),
    ("skin_mser_per_mole_rms_mm", "skin MSER per-feature RMS (mm)", "<= 0.15"),
    ("skin_mser_precision", "skin MSER precision", ">= 0.99"),
    ("skin_mser_recall_moles", "skin MSER recall (moles >= 1.5 mm)", ">= 0.9"),
    ("skin_mser_recall", "skin MSER recall (moles and spots >= 1.5 mm)", None),
    ("skin_mser_mole_rms_mm", "skin MSER RMS, moles only (mm)", None),
    ("skin_surf_per_mole_rms_mm", "skin SURF per-feature RMS (mm)", "<= 0.15"),
    ("skin_surf_precision", "skin SURF precision", ">= 0.99"),
    ("skin_surf_recall_moles", "skin SURF recall (moles >= 1.5 mm)", ">= 0.9"),
    ("skin_surf_recall", "skin SURF recall (moles and spots >= 1.5 mm)", None),
    ("skin_surf_mole_rms_mm", "skin SURF RMS, moles only (mm)", None),
    ("fiducials_mean_mm", "fiducials mean distance to truth (mm)", "<= 0.08"),
    ("fiducials_found", "fiducials found", None),
)


def _json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read the demo's result: {e}", path=path) from None


def _float(v) -> float:
    return float("nan") if v is None else float(v)


def demo_figures(root: str | Path) -> dict:
    """The figures of one condition's demo outputs under ``root`` (keys of QUANTITIES)."""
    from opticnav.evaluation.skin_truth import inliers_of_table, score_skin
    from opticnav.skin.results_io import read_features

    root = Path(root)
    mk, skin = root / "markers_results", root / "skin_results"
    cal = _json(mk / "calibration_report.json")
    ev = _json(mk / "evaluation.json")
    if len(ev) != 1:
        raise InputError(f"expected one marker, got {len(ev)}", path=mk / "evaluation.json")
    ev = ev[0]
    out = {"calibration_rms_px": _float(cal.get("rms_px")),
           "marker_rmse_mm": _float(ev["error_mm"]["rms"]),
           "marker_rmse_aligned_mm": _float(ev["aligned_error_mm"]["rms"]),
           "marker_rotation_median_deg": _float(ev["rotation_error_deg"]["median"]),
           "marker_detection_pct": 100.0 * _float(ev["detection_rate"])}
    table = read_features(skin / "features.csv")
    for det in ("mser", "surf"):
        s = score_skin(root / "skin_phantom", inliers_of_table(table, det, 0))
        out[f"skin_{det}_per_mole_rms_mm"] = s.rms_mm
        out[f"skin_{det}_precision"] = s.precision
        out[f"skin_{det}_recall"] = s.recall
        out[f"skin_{det}_recall_moles"] = s.recall_moles
        out[f"skin_{det}_mole_rms_mm"] = s.rms_moles_mm
    cmp = _json(skin / "compare.json")
    total = cmp["groups"][0]["total"] if cmp["groups"] else None
    out["fiducials_mean_mm"] = (_float(total["distance_to_gt_mm"]["mean"]) if total
                                else float("nan"))
    out["fiducials_found"] = (f"{total['gt_found']}/{total['gt_expected']}" if total
                              else "0/0")
    return out


def _cell(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.4g}" if abs(v) < 100 else f"{v:.1f}"


def comparison_rows(figures: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    """(columns, rows of text): one row per quantity, one column per condition."""
    conds = list(figures)
    cols = ["quantity", *conds, "target (realistic, issue 12)"]
    rows = [[label, *(_cell(figures[c][key]) for c in conds), target or ""]
            for key, label, target in QUANTITIES]
    return cols, rows


def write_comparison(out_dir: str | Path, roots: dict[str, str | Path]) -> dict:
    """``demo_figures`` of each condition's ``roots[condition]``; writes
    ``out_dir/comparison.json`` and ``comparison.md`` (atomically); returns
    ``{"figures": ..., "columns": ..., "rows": ...}``."""
    out = Path(out_dir)
    figures = {c: demo_figures(r) for c, r in roots.items()}
    cols, rows = comparison_rows(figures)
    result = {"figures": {c: {k: (None if isinstance(v, float) and not math.isfinite(v)
                                  else v) for k, v in f.items()}
                          for c, f in figures.items()},
              "roots": {c: str(r) for c, r in roots.items()},
              "columns": cols, "rows": rows}
    write_json(out / "comparison.json", result)
    md = ["# opticnav demo: ideal vs realistic image conditions", "",
          "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    write_text(out / "comparison.md", "\n".join(md) + "\n")
    return result
