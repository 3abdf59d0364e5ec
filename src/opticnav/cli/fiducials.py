"""Localize the optical skin markers (bright adhesive discs) of a capture in 3-D.

  opticnav fiducials CAPTURE --out OUT [--marker-diameter-mm 6 15] [--frames 0 2]

Per frame: segments the bright circular markers in every camera, centres each with
opticnav's sub-pixel edge-ellipse fit (and the variants: intensity-weighted centroid,
MSER region centre, SURF strongest blob, as the study did), matches them per camera pair
along the rectified epipolar lines, triangulates (two-ray midpoint), corrects the
perspective bias of a disc's image centre, and clusters the pairs' points so ``marker`` is
consistent within a frame. Also estimates each marker from all cameras (DLT + refine).

Writes
  OUT/fiducials.csv           one row per frame, pair and marker (edge fit, corrected):
                              frame, pair, marker, x_mm, y_mm, z_mm, triangulation_error_mm,
                              then method, corrected, n_views, u_a, v_a, u_b, v_b
  OUT/fiducials_all.csv       every variant (method x corrected 0/1), and the multi-view
                              rows (pair = all cameras joined with '|')
  OUT/fiducials_summary.json  markers per frame, detections per camera, timings (s)
Compare with a ground truth: ``opticnav compare OUT/fiducials.csv GT/fiducials.csv``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from opticnav.errors import InputError
from opticnav.skin.fiducials import METHODS, FiducialOptions, primary_estimates


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = FiducialOptions()
    parser.add_argument("capture", metavar="CAPTURE", help="capture folder (with rig.yaml)")
    parser.add_argument("--out", required=True, metavar="OUT", help="output folder")
    parser.add_argument("--marker-diameter-mm", type=float, nargs=2, metavar=("MIN", "MAX"),
                        default=d.marker_diameter_mm,
                        help=f"marker diameter range, mm (default {d.marker_diameter_mm})")
    parser.add_argument("--min-depth-mm", type=float, default=d.min_depth_mm,
                        help=f"nearest working depth, mm (default {d.min_depth_mm})")
    parser.add_argument("--max-depth-mm", type=float, default=d.max_depth_mm,
                        help=f"farthest working depth, mm (default {d.max_depth_mm})")
    parser.add_argument("--threshold", choices=("relative", "otsu"), default=d.threshold,
                        help="segmentation threshold (default relative to the skin level)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                        help="centre variants (edge is always computed)")
    parser.add_argument("--frames", type=int, nargs="+", metavar="F",
                        help="only these frame indices")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def options_from_args(args: argparse.Namespace) -> FiducialOptions:
    methods = tuple(dict.fromkeys(["edge", *args.methods]))
    try:
        return FiducialOptions(marker_diameter_mm=tuple(args.marker_diameter_mm),
                               min_depth_mm=args.min_depth_mm, max_depth_mm=args.max_depth_mm,
                               threshold=args.threshold, methods=methods)
    except ValueError as e:
        raise InputError(str(e).removeprefix("FiducialOptions.")) from None


def run(args: argparse.Namespace) -> int:
    from opticnav.skin.fiducial_results import locate_to_files

    options = options_from_args(args)

    def progress(fr):
        if not args.quiet:
            print(f"frame {fr.frame}: {fr.n_markers} marker(s), detections "
                  + ", ".join(f"{c}={len(d)}" for c, d in fr.detections.items()),
                  file=sys.stderr)

    results = locate_to_files(args.capture, args.out, options=options, frames=args.frames,
                              progress=progress)
    if not args.quiet:
        n_rows = sum(len(primary_estimates(r)) for r in results)
        print(f"wrote {Path(args.out) / 'fiducials.csv'} ({n_rows} rows, "
              f"{sum(r.n_markers for r in results)} marker(s) over {len(results)} frame(s))",
              file=sys.stderr)
    return 0
