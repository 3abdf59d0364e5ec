"""Evaluate tracked poses against ground truth: detection %, errors, alignment.

  opticnav evaluate POSES.csv GROUND_TRUTH.csv [--xy-platform] [--out DIR]

Prints per marker: detection percentage; position error with no alignment and
after a rigid SVD (Kabsch) alignment (n, mean, std, rms, min, q1, median, q3, max in
mm); Pearson correlation per axis before and after; per-axis scale; rotation error
(deg). With --xy-platform also the thesis' homography error of the square pattern.
With --out writes DIR/evaluation.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("poses", type=Path, help="tracked poses.csv")
    p.add_argument("truth", type=Path, help="ground-truth poses.csv (e.g. OUT/gt/poses.csv)")
    p.add_argument("--xy-platform", action="store_true",
                   help="the trajectory is the XY-platform square: add the homography error")
    p.add_argument("--out", type=Path, default=None, help="write evaluation.json here")


def run(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from opticnav.errors import InputError
    from opticnav.evaluation.poses import evaluate, read_poses
    from opticnav.evaluation.stats import STAT_KEYS
    from opticnav.io.atomic import write_json

    tracked = read_poses(args.poses)
    truth = read_poses(args.truth)
    try:
        results = evaluate(tracked, truth, xy_platform=args.xy_platform)
    except ValueError as e:  # XY-platform mode on a trajectory that is not the whole square
        raise InputError(str(e).removeprefix("truth: "), path=args.truth,
                         field="x_mm, y_mm, z_mm") from None
    con = Console(width=None if sys.stdout.isatty() else 140, highlight=False)
    for r in results:
        t = Table(title=f"marker {r.marker_id}: detected in {r.n_tracked}/{r.n_truth} frames "
                        f"({100 * r.detection_rate:.1f} %)")
        t.add_column("quantity")
        for k in STAT_KEYS:
            t.add_column(k, justify="right")
        rows = [("position error, no alignment (mm)", r.error_mm),
                ("position error, rigid alignment (mm)", r.aligned_error_mm),
                ("rotation error (deg)", r.rotation_error_deg),
                ("rotation error, aligned (deg)", r.aligned_rotation_error_deg)]
        if r.homography_error_mm is not None:
            rows.append(("XY-platform homography error (mm)", r.homography_error_mm))
        for name, d in rows:
            t.add_row(name, *(f"{d[k]:.4g}" if k != "n" else str(d[k]) for k in STAT_KEYS))
        con.print(t)
        con.print("correlation x,y,z before: " + ", ".join(f"{c:.5f}" for c in r.correlation_before)
                  + " | after: " + ", ".join(f"{c:.5f}" for c in r.correlation_after)
                  + " | axis scale: " + ", ".join(f"{s:.5f}" for s in r.axis_scale))
    if args.out is not None:
        write_json(Path(args.out) / "evaluation.json", [r.as_dict() for r in results])
    return 0
