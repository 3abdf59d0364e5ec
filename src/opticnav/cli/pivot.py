"""Pivot calibration of a tracked instrument's tip; writes tip.json.

  opticnav pivot poses.txt --out tip.json               4x4 matrices (SciKit-Surgery / NDI)
  opticnav pivot PivotCalibration/ --out tip.json       a folder of one-matrix text files
  opticnav pivot OUT/bodies.csv --body Pointer --out tip.json
  opticnav pivot OUT/poses.csv --marker-id 7 --ransac --out tip.json

POSES is a text file of 4x4 world_from_body matrices stacked as rows (4 rows per
matrix, ``#`` comments allowed), a folder of such files (read in name order), or
an opticnav bodies.csv (select --body NAME) / poses.csv (select --marker-id N);
the selection may be omitted when the file holds a single body / marker.

The algebraic one-step method (Yaniv 2015) solves R_i tip_body + t_i = pivot_world
by least squares; residual_mm is the RMS of the components of A x - b (as
SciKit-Surgery reports it). --ransac adds the RANSAC variant (3-pose samples,
inliers by tip error < --ransac-threshold-mm), whose result is then written.

tip.json: tip_body_mm (body frame), pivot_world_mm (world / tracker frame),
residual_mm, tip_error_rms_mm (RMS of |R_i tip + t_i - pivot| over the inliers),
n_poses, n_inliers, method, source. Bad input exits 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.io.atomic import write_json
from opticnav.markers.pivot import (
    pivot_calibration,
    pivot_calibration_ransac,
    pivot_summary,
    read_pose_series,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("poses", metavar="POSES",
                        help="4x4-matrix text file, folder of them, bodies.csv or poses.csv")
    parser.add_argument("--out", metavar="TIP_JSON", help="write the result here (tip.json)")
    parser.add_argument("--body", metavar="NAME", help="rigid body of a bodies.csv")
    parser.add_argument("--marker-id", type=int, metavar="N", help="marker of a poses.csv")
    parser.add_argument("--ransac", action="store_true", help="also run (and write) RANSAC")
    parser.add_argument("--ransac-iterations", type=int, default=10)
    parser.add_argument("--ransac-threshold-mm", type=float, default=4.0,
                        help="inlier tip error, mm (default 4)")
    parser.add_argument("--ransac-min-inliers", type=float, default=0.25,
                        help="minimum inlier fraction (default 0.25)")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC random seed")


def _print(label: str, d: dict) -> None:
    t, p = d["tip_body_mm"], d["pivot_world_mm"]
    print(f"{label}: tip_body = ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm, "
          f"pivot_world = ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) mm, "
          f"residual = {d['residual_mm']:.3f} mm (RMS tip error {d['tip_error_rms_mm']:.3f} mm, "
          f"{d['n_inliers']}/{d['n_poses']} poses)")


def run(args) -> int:
    if args.ransac_iterations < 1:
        raise InputError("must be >= 1", field="ransac-iterations")
    if not args.ransac_threshold_mm > 0:
        raise InputError("must be > 0", field="ransac-threshold-mm")
    if not 0 < args.ransac_min_inliers <= 1:
        raise InputError("must be in (0, 1]", field="ransac-min-inliers")
    poses, what = read_pose_series(args.poses, body=args.body, marker_id=args.marker_id)
    try:
        r = pivot_calibration(poses)
    except ValueError as e:
        raise InputError(str(e), path=args.poses) from None
    if not r:
        raise InputError(f"{len(poses)} poses do not determine the tip (need >= 3 poses "
                         "rotated about more than one axis)", path=args.poses)
    result = {"method": "algebraic", "source": f"{args.poses} ({what})", **pivot_summary(r)}
    _print("algebraic one-step", result)
    if args.ransac:
        rr = pivot_calibration_ransac(poses, max_error_mm=args.ransac_threshold_mm,
                                      iterations=args.ransac_iterations,
                                      min_inlier_fraction=args.ransac_min_inliers,
                                      rng=np.random.default_rng(args.seed))
        if not rr:
            raise InputError("RANSAC found no consensus (try a larger --ransac-threshold-mm)",
                             path=args.poses)
        result = {"method": "ransac", "source": result["source"], **pivot_summary(rr),
                  "algebraic": pivot_summary(r)}
        _print("RANSAC", result)
    if args.out:
        write_json(Path(args.out), result)
        print(f"wrote {args.out}")
    return 0
