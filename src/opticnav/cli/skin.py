"""Localize markerless skin features (moles) in a capture: features.csv and summary.json.

  opticnav skin CAPTURE --out OUT [--detector surf|mser|both] [--auto-roi] [--jobs N]
                [--frames 0,2,5-9] [--surface plane|quadric|auto] [--scene skin|object]

Per frame: undistortion and CLAHE, SURF and/or MSER features described with SURF, matched
along rectified epipolar lines of every camera pair, triangulated (midpoint; triangulation
error in mm), outliers removed by an MSAC plane or quadric, skin area from a Delaunay
triangulation of the inliers. Writes OUT/features.csv (the contract's columns; header only
if nothing was found) and OUT/summary.json (per detector: statistics of the inliers'
triangulation error, area_cm2, features_per_cm2, discarded_ratio; per-stage timings).
Never writes into the capture. Bad input: one line naming the file, exit code 2.

``--scene object`` runs the pipeline for a textured object that is not skin (a plaster
model, a printed texture: ``SkinOptions.for_objects``): features of 0.8-30 mm, no skin
density bound, none of the skin's blob-shape tests.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from opticnav.errors import InputError


def _parse_frames(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise InputError(f"--frames: {part!r} is not an index or a range a-b",
                             field="--frames") from None
    if not out:
        raise InputError("--frames: no frame given", field="--frames")
    return sorted(set(out))


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """The pipeline's options (also those of ``opticnav batch``)."""
    parser.add_argument("--detector", choices=("surf", "mser", "both"), default="both",
                        help="feature detector(s) (default both)")
    parser.add_argument("--auto-roi", action="store_true",
                        help="find the skin region automatically (with rois.json: both apply)")
    parser.add_argument("--no-rois", action="store_true", help="ignore CAPTURE/rois.json")
    parser.add_argument("--surface", choices=("plane", "quadric", "auto"), default="auto",
                        help="outlier-removal surface model (default auto)")
    parser.add_argument("--max-distance-mm", type=float, default=None, metavar="D",
                        help="MSAC inlier distance to the surface (mm)")
    parser.add_argument("--depth-mm", type=float, nargs=2, default=None,
                        metavar=("MIN", "MAX"), help="working-depth range (mm)")
    parser.add_argument("--seed", type=int, default=0, help="MSAC random seed (default 0)")
    parser.add_argument("--scene", choices=("skin", "object"), default="skin",
                        help="skin (moles and spots; default) or a textured object")


def pipeline_options(args):
    """``SkinOptions`` from the arguments of ``add_pipeline_arguments`` (InputError on a
    bad value)."""
    from opticnav.skin.pipeline import SkinOptions

    kw: dict = {"detectors": ("surf", "mser") if args.detector == "both" else (args.detector,),
                "auto_roi": bool(args.auto_roi), "surface": args.surface}
    if args.max_distance_mm is not None:
        kw["max_distance_mm"] = args.max_distance_mm
    if args.depth_mm is not None:
        kw["min_depth_mm"], kw["max_depth_mm"] = args.depth_mm
    try:
        return SkinOptions.for_objects(**kw) if args.scene == "object" else SkinOptions(**kw)
    except ValueError as e:
        raise InputError(str(e)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", metavar="CAPTURE", help="capture folder (with rig.yaml)")
    parser.add_argument("--out", required=True, metavar="OUT", help="output folder")
    add_pipeline_arguments(parser)
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="frames processed in parallel (processes; default 1)")
    parser.add_argument("--frames", metavar="LIST", help="frame indices, e.g. 0,2,5-9")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from opticnav.evaluation.skin_analysis import analyze_capture

    frames = _parse_frames(args.frames) if args.frames else None
    options = pipeline_options(args)
    run_kw = {"options": options, "frames": frames, "jobs": args.jobs, "seed": args.seed,
              "use_rois": not args.no_rois}
    if args.quiet or not sys.stderr.isatty():  # (rich draws no bar off a terminal anyway)
        n_rows, summary = analyze_capture(args.capture, args.out, **run_kw)
    else:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), TimeRemainingColumn(), transient=True) as prog:
            task = prog.add_task("skin features", total=None)
            n_rows, summary = analyze_capture(
                args.capture, args.out, **run_kw,
                progress=lambda done, total: prog.update(task, completed=done, total=total))
    for m in dict.fromkeys(summary["messages"]):
        print(f"opticnav skin: {m}", file=sys.stderr)
    parts = []
    for det, s in summary["detectors"].items():
        parts.append(f"{det}: {s['n_inliers']}/{s['n_matches']} inliers, triangulation error "
                     f"rms {s['rms']:.3f} mm")
    print(f"{len(summary['frames'])} frame(s), {n_rows} rows -> {Path(args.out) / 'features.csv'}; "
          + "; ".join(parts))
    return 0
