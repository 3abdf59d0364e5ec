"""Track the patient from skin features alone: patient_motion.csv, reference_grid.npz, summary.json.

  opticnav track-patient CAPTURE --out OUT [--detector surf|mser]
                         [--reference-frame N | --reference GRID.npz] [--jobs N]

At the reference frame (default 0, the CBCT acquisition) the skin pipeline's inlier
features become the reference grid: 3-D points with covariances, their SURF descriptors in
every camera, the fitted surface (OUT/reference_grid.npz; with --reference, a grid saved
by an earlier run, of the same rig, is used instead). Every other frame: the pose is
predicted (previous pose and velocity), the grid's features are detected and described
only in windows around their predicted projections, matched by descriptor, and the rigid
motion world_k_from_reference is estimated from all cameras at once (MSAC, then a
least-squares refinement weighted by the covariances). A pose that fails the trust checks
(inliers, spread, residual, predicted uncertainty at a target 60 mm under the skin) is
LOST, with empty pose columns; the next frame re-acquires the patient by a full-frame
search. Writes OUT/patient_motion.csv (frame, x_mm, y_mm, z_mm, rx, ry, rz, status,
inliers, residual_mm), OUT/reference_grid.npz and OUT/summary.json (per frame: mode,
residuals, uncertainty, reason of a loss, per-stage times). Never writes into the capture;
bad input: one line naming the file and field, exit code 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from opticnav.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", metavar="CAPTURE", help="capture folder (with rig.yaml)")
    parser.add_argument("--out", required=True, metavar="OUT", help="output folder")
    parser.add_argument("--detector", choices=("surf", "mser"), default="surf",
                        help="feature detector (default surf; with --reference: the grid's)")
    ref = parser.add_mutually_exclusive_group()
    ref.add_argument("--reference-frame", type=int, default=None, metavar="N",
                     help="frame of the reference grid (default 0)")
    ref.add_argument("--reference", metavar="GRID.npz",
                     help="a reference_grid.npz of an earlier run (same rig)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="threads: N-1 decode the next frames while one is tracked")
    parser.add_argument("--seed", type=int, default=0, help="MSAC random seed (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from opticnav.evaluation.patient_tracking import MOTION_FILE, track_patient_to_files

    if args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}", field="--jobs")
    kw = dict(detector=args.detector, reference_frame=args.reference_frame,
              reference=args.reference, jobs=args.jobs, seed=args.seed)
    if args.quiet:
        summary = track_patient_to_files(args.capture, args.out, **kw)
    else:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), TimeRemainingColumn(), transient=True) as prog:
            task = prog.add_task("patient tracking", total=None)
            summary = track_patient_to_files(
                args.capture, args.out, **kw,
                progress=lambda done, total: prog.update(task, completed=done, total=total))
    n, ok = summary["n_tracked_frames"], summary["n_ok"]
    inl = summary["inliers"]
    win = summary["window_frame_ms"]["total"]
    print(f"{summary['n_frames']} frame(s), reference grid of {summary['grid']['n_features']} "
          f"{summary['detector']} features (frame {summary['reference_frame']}); "
          f"{ok}/{n} tracked frames OK, {summary['modes']['acquire']} re-acquired; inliers "
          f"median {inl['median']:.0f}"
          + (f"; {win:.0f} ms per tracked frame" if win is not None else "")
          + f" -> {Path(args.out) / MOTION_FILE}")
    return 0
