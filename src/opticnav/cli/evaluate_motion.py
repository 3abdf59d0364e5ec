"""Evaluate a tracked patient motion against ground truth: TRE on the skin and beneath it.

  opticnav evaluate-motion OUT/patient_motion.csv PHANTOM/gt/patient_motion.csv
                           [--depths 0,40,60,80] [--reference-frame N] [--out DIR]

Prints the target registration error (TRE: n, mean, rms, median, max in mm) of targets on
the skin and 40, 60 and 80 mm beneath it (the spine), the rotation error (deg) and the
share of frames tracked, against two truths: "skin", the rigid motion of the true skin
(Kabsch of the phantom's skin features from the reference frame; the tracker's object),
and "body", the phantom's rigid patient motion (adds the breathing offset, which no
skin-only tracker sees). Targets: the phantom's skin features at the reference frame
(gt/skin_features.csv, gt/surface.json beside the ground truth), or without them the
reference grid beside the estimate. With --out writes DIR/motion_evaluation.json.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from opticnav.errors import InputError


def _depths(text: str) -> tuple[float, ...]:
    try:
        d = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--depths: {text!r} is not a list of numbers", field="--depths") \
            from None
    if not d or not all(math.isfinite(v) and v >= 0 for v in d):
        raise InputError(f"--depths: expected depths >= 0 in mm, got {text!r}",
                         field="--depths")
    return d


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("motion", type=Path, help="tracked patient_motion.csv")
    p.add_argument("truth", type=Path, help="ground-truth patient_motion.csv (PHANTOM/gt/)")
    p.add_argument("--depths", default="0,40,60,80", help="target depths beneath the skin, mm")
    p.add_argument("--reference-frame", type=int, default=None, metavar="N",
                   help="the tracker's reference frame (default: its identity row)")
    p.add_argument("--out", type=Path, default=None, help="write motion_evaluation.json here")


def _f(v, fmt=".4f") -> str:
    return "nan" if v is None or not math.isfinite(v) else format(v, fmt)


def run(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from opticnav.evaluation.motion import evaluate_motion_files
    from opticnav.io.atomic import write_json

    res = evaluate_motion_files(args.motion, args.truth, reference_frame=args.reference_frame,
                                depths_mm=_depths(args.depths))
    con = Console(width=None if sys.stdout.isatty() else 140, highlight=False)
    con.print(f"{res['n_ok']}/{res['n_frames']} frames tracked "
              f"({100 * res['tracked_share']:.1f} %), reference frame "
              f"{res['reference_frame']}, {res['n_targets']} targets ({res['targets_from']})"
              + (f"; LOST: {res['lost_frames']}" if res["lost_frames"] else ""))
    for name, tr in res["truths"].items():
        t = Table(title=f"TRE against the {name} truth (mm)")
        for c in ("depth mm", "n", "mean", "rms", "median", "max"):
            t.add_column(c, justify="right")
        for d, s in tr["tre_mm"].items():
            t.add_row(d, str(s["n"]), _f(s["mean"]), _f(s["rms"]), _f(s["median"]),
                      _f(s["max"]))
        con.print(t)
        r = tr["rotation_error_deg"]
        con.print(f"rotation error against the {name} truth: rms {_f(r['rms'], '.5f')} deg, "
                  f"max {_f(r['max'], '.5f')} deg")
    if "nonrigid_mm" in res:
        n = res["nonrigid_mm"]
        con.print(f"skin non-rigidity (RMS residual of the true skin's rigid fit): mean "
                  f"{_f(n['mean'])} mm, max {_f(n['max'])} mm")
    if "breathing_mm" in res:
        con.print(f"breathing offset: max {_f(res['breathing_mm']['max'])} mm")
    if args.out is not None:
        write_json(args.out / "motion_evaluation.json", res)
    return 0
