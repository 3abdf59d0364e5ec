"""Calibrate one, two or N cameras (Zhang) from images of a chessboard or ChArUco board.

  opticnav calibrate --board chessboard:9x6:25 CALIB_DIR --out rig.yaml
  opticnav calibrate --board chessboard:9x6:25 --camera left='data/left*.jpg' \\
      --camera right='data/right*.jpg' --out rig.yaml

CALIB_DIR is laid out like a capture without rig.yaml (frames/NNNNNN/<camera>.png
or <camera>.mp4 per camera); its board.json is used when --board is not given.
With --camera NAME=GLOB the images of each camera are paired by sorted file name
order (every camera needs the same number of images).

Board specs: chessboard:COLSxROWS:SQUARE_MM (inner corners), or
charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy] (squares, e.g.
charuco:5x7:40:20:DICT_6X6_250).

--line-time-us writes each camera's rolling-shutter row time to the rig
(line_time_us, shared/capture-format.md); the tracker then gives every pose at its
frame's time (row 0's exposure).

Writes rig.yaml (world = first camera) and calibration_report.json beside it
(or --report PATH); --sksurgery DIR also writes SciKit-Surgery's text files
(stereo rigs). Blurred views (board edge width over square size, relative to the
camera's other views) and near-duplicate views are rejected before calibrating; a
whole set is never rejected unless --strict-blur (warnings name the views); see
opticnav.calib.blur and opticnav.calib.calibration for the measures.
Chessboard corners are refined by a fit of the blurred X-junction model
(opticnav.calib.xcorner; --corner-refine opencv keeps cornerSubPix's).

The board's out-of-plane warp (a paraboloid with two parameters, opticnav.calib.warp)
is estimated with the calibration and reported (--no-board-warp takes it as flat), and
so is its cockle (one height per corner beyond the bowl, with a prior) when every
corner is identified in at least 10 views (--no-board-cockle: the bowl alone), and
with the cockle the print's in-plane placement error (one displacement per corner beyond
a shift, rotation and scale; --no-board-print: not estimated).
The report gives, per camera pair, the calibration's own uncertainty propagated to the
points the pair triangulates at the board's median distance (or
--uncertainty-distance-mm): the bias every tracked pose shares, 1 sigma.
The board's scale is not observable: an error s of the square size scales every length
the rig measures (depth error s x z: 0.1 % is 0.6 mm at 600 mm). Measure the printed
squares and give the measured size in --board.
"""

from __future__ import annotations

import glob
from pathlib import Path

from opticnav.calib.boards import load_board_json, parse_board_spec
from opticnav.calib.detection import CHESSBOARD_METHODS, CORNER_REFINEMENTS
from opticnav.errors import InputError
from opticnav.geometry.camera import NAME_RE

BOARD_FILE = "board.json"  # beside a calibration recording, as the phantom writes it


def add_arguments(p) -> None:
    p.add_argument("calib_dir", nargs="?", metavar="CALIB_DIR",
                   help="calibration recording (frames/NNNNNN/<camera>.png or <camera>.mp4)")
    p.add_argument("--camera", action="append", default=[], metavar="NAME=GLOB",
                   help="images of one camera (repeat per camera; paired by sorted order)")
    p.add_argument("--board", metavar="SPEC",
                   help="board spec (default: CALIB_DIR/board.json)")
    p.add_argument("--out", required=True, metavar="RIG_YAML", help="rig file to write")
    p.add_argument("--report", metavar="PATH",
                   help="report JSON (default: calibration_report.json beside --out)")
    p.add_argument("--sksurgery", metavar="DIR",
                   help="also write SciKit-Surgery calib.*.txt files (two cameras)")
    p.add_argument("--detector", choices=CHESSBOARD_METHODS, default="classic",
                   help="chessboard detector: classic (findChessboardCorners + cornerSubPix)"
                        " or sb (findChessboardCornersSB)")
    p.add_argument("--corner-refine", choices=CORNER_REFINEMENTS, default="xfit",
                   help="chessboard corners: xfit (fit of the blurred X-junction model, "
                        "default) or opencv (the detector's own sub-pixel corners)")
    p.add_argument("--blur-ratio", type=float, default=1.6, metavar="K",
                   help="reject a view whose edge width over square size exceeds K x the "
                        "camera's median (default 1.6)")
    p.add_argument("--max-edge-width-frac", type=float, default=0.25, metavar="FRACTION",
                   help="name views whose edges rise over more than this share of a square "
                        "as blurred (default 0.25); kept unless --strict-blur")
    p.add_argument("--strict-blur", action="store_true",
                   help="also reject the views above --max-edge-width-frac, and fail if too "
                        "few views remain")
    p.add_argument("--no-blur-check", action="store_true", help="keep blurred views")
    p.add_argument("--duplicate-shift", type=float, default=0.01, metavar="FRACTION",
                   help="near-duplicate if the median corner shift is below this fraction of "
                        "the image diagonal (default 0.01; 0 disables)")
    p.add_argument("--min-views", type=int, default=3, help="usable views needed per camera")
    p.add_argument("--holdout-folds", type=int, default=5,
                   help="k of the k-fold hold-out error (0 disables)")
    p.add_argument("--no-joint-refinement", action="store_true",
                   help="keep the mono intrinsics fixed when fitting the extrinsics")
    p.add_argument("--fix-k3", action="store_true", help="fix k3 = 0")
    p.add_argument("--no-board-warp", action="store_true",
                   help="take the board as flat (default: estimate its warp, a paraboloid "
                        "with two parameters, with the calibration)")
    p.add_argument("--no-board-cockle", action="store_true",
                   help="model the board's warp by the paraboloid alone (default: also "
                        "estimate its cockle, one height per corner, when every corner is "
                        "identified in at least 10 views)")
    p.add_argument("--no-board-print", action="store_true",
                   help="do not estimate the print's in-plane placement error (default: one "
                        "displacement per corner, with the cockle)")
    p.add_argument("--uncertainty-distance-mm", type=float, metavar="MM",
                   help="distance of the working volume of the report's triangulation "
                        "uncertainty (default: the board's median distance)")
    p.add_argument("--board-scale-uncertainty", type=float, default=0.001, metavar="FRACTION",
                   help="relative uncertainty of the board's square size, for the report's "
                        "depth error (default 0.001: an unmeasured print; measure it)")
    p.add_argument("--line-time-us", action="append", default=[], metavar="[NAME=]US",
                   help="rolling-shutter row time written to the rig: US for every camera, "
                        "or NAME=US per camera (repeat); measured, or the sensor's data "
                        "sheet (readout time / rows)")
    p.add_argument("--quiet", action="store_true", help="print no tables")


# -- loading ------------------------------------------------------------------

def parse_camera_args(items: list[str]) -> dict[str, list[Path]]:
    """``NAME=GLOB`` items -> camera name -> sorted files; ``InputError`` if malformed."""
    out: dict[str, list[Path]] = {}
    for it in items:
        name, sep, pattern = it.partition("=")
        if not sep or not name or not pattern:
            raise InputError(f"expected NAME=GLOB, got {it!r}", field="--camera")
        if not NAME_RE.match(name):
            raise InputError(f"camera name {name!r} must match [A-Za-z0-9_-]+",
                             field="--camera")
        if name in out:
            raise InputError(f"camera {name!r} given twice", field="--camera")
        files = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_file())
        if not files:
            raise InputError(f"no files match {pattern!r} for camera '{name}'",
                             field="--camera")
        out[name] = files
    counts = {n: len(f) for n, f in out.items()}
    if len(set(counts.values())) > 1:
        desc = ", ".join(f"'{n}' has {k}" for n, k in counts.items())
        raise InputError(f"cameras have different image counts ({desc}); images are paired by "
                         "sorted order, so every camera needs the same number",
                         field="--camera")
    return out


def parse_line_times(items: list[str]) -> float | dict[str, float] | None:
    """``--line-time-us`` items: one bare number (every camera) or NAME=US items."""
    if not items:
        return None

    def number(text, item):
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        if not (v >= 0 and v < float("inf")):
            raise InputError(f"expected a number of microseconds >= 0, got {item!r}",
                             field="--line-time-us")
        return v

    if len(items) == 1 and "=" not in items[0]:
        return number(items[0], items[0])
    out: dict[str, float] = {}
    for it in items:
        name, sep, value = it.partition("=")
        if not sep or not NAME_RE.match(name):
            raise InputError(f"expected NAME=US (one per camera) or a single US, got {it!r}",
                             field="--line-time-us")
        if name in out:
            raise InputError(f"camera {name!r} given twice", field="--line-time-us")
        out[name] = number(value, it)
    return out


# -- run ------------------------------------------------------------------------

def run(args) -> int:
    from opticnav.calib.calibration import CalibrationOptions
    from opticnav.calib.report import print_report
    from opticnav.calib.workflow import run_calibration

    if bool(args.calib_dir) == bool(args.camera):
        raise InputError("give either CALIB_DIR or --camera NAME=GLOB (one per camera)",
                         field="CALIB_DIR")
    if args.board:
        spec = parse_board_spec(args.board)
    elif args.calib_dir and (Path(args.calib_dir) / BOARD_FILE).is_file():
        spec = load_board_json(Path(args.calib_dir) / BOARD_FILE)
    else:
        raise InputError(f"no --board given and no {BOARD_FILE} in the recording",
                         field="--board")
    try:
        options = CalibrationOptions(
            blur_relative_factor=None if args.no_blur_check else args.blur_ratio,
            max_edge_width_frac=None if args.no_blur_check else args.max_edge_width_frac,
            strict_blur=args.strict_blur and not args.no_blur_check,
            duplicate_shift_frac=args.duplicate_shift or None, min_views=args.min_views,
            holdout_folds=args.holdout_folds, joint_refinement=not args.no_joint_refinement,
            fix_k3=args.fix_k3, estimate_warp=not args.no_board_warp,
            estimate_cockle=not args.no_board_cockle,
            estimate_print=not args.no_board_print,
            uncertainty_distance_mm=args.uncertainty_distance_mm,
            board_scale_uncertainty=args.board_scale_uncertainty)
    except ValueError as e:
        raise InputError(str(e), field="options") from None
    result = run_calibration(
        spec, args.out, recording=Path(args.calib_dir) if args.calib_dir else None,
        images=parse_camera_args(args.camera) if args.camera else None, options=options,
        method=args.detector, refine=args.corner_refine, report_path=args.report,
        sksurgery_dir=args.sksurgery, line_times_us=parse_line_times(args.line_time_us))
    if not args.quiet:
        print_report(result.report)
        print(f"wrote {result.rig_path} and {result.report_path}")
        if args.sksurgery:
            print(f"wrote SciKit-Surgery files to {args.sksurgery} "
                  "(opticnav.calib.export.write_stereo_calibration)")
    return 0
