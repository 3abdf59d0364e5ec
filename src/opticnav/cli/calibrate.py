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

Writes rig.yaml (world = first camera) and calibration_report.json beside it
(or --report PATH); --sksurgery DIR also writes SciKit-Surgery's text files
(stereo rigs). Blur (board edge width, px) and near-duplicate views are
rejected before calibrating; see opticnav.calib.calibration for the measures.
Chessboard corners are refined by a fit of the blurred X-junction model
(opticnav.calib.xcorner; --corner-refine opencv keeps cornerSubPix's).
"""

from __future__ import annotations

import glob
import sys
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError
from opticnav.geometry.camera import NAME_RE
from opticnav.geometry.rig import Rig, save_rig
from opticnav.io.atomic import write_json
from opticnav.calib.boards import (
    CHESSBOARD_METHODS,
    CORNER_REFINEMENTS,
    BoardSpec,
    Detection,
    detect_board,
    load_board_json,
    parse_board_spec,
)
from opticnav.calib.calibration import CalibrationOptions, CalibrationReport, calibrate_rig

BOARD_FILE = "board.json"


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
    p.add_argument("--max-edge-width-px", type=float, default=4.0,
                   help="reject views whose board edge width exceeds this (blur; default 4)")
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
    p.add_argument("--quiet", action="store_true", help="print no tables")


# -- loading ------------------------------------------------------------------

def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError("unreadable image (not an image file or corrupt)", path=path)
    return img


class _Sizes:
    """Checks that every image of a camera has the size of its first one."""

    def __init__(self):
        self.first: dict[str, tuple[tuple[int, int], Path | str]] = {}

    def check(self, camera: str, img: np.ndarray, where: Path | str) -> None:
        size = (img.shape[1], img.shape[0])
        if camera not in self.first:
            self.first[camera] = (size, where)
        elif self.first[camera][0] != size:
            s0, w0 = self.first[camera]
            raise InputError(f"camera '{camera}': image is {size[0]}x{size[1]}, but "
                             f"{w0} is {s0[0]}x{s0[1]}", path=where)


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


def detect_globs(files: dict[str, list[Path]], spec: BoardSpec, method: str,
                 refine: str = "xfit"):
    sizes = _Sizes()
    views = {}
    for cam, paths in files.items():
        dets = []
        for p in paths:
            img = _read_image(p)
            sizes.check(cam, img, p)
            dets.append(detect_board(img, spec, method=method, refine=refine))
        views[cam] = dets
    n = len(next(iter(files.values())))
    return views, list(range(n))


def detect_recording(root: Path, spec: BoardSpec, method: str, refine: str = "xfit"):
    from opticnav.capture.reader import open_capture

    cap = open_capture(root, require_rig=False)
    sizes = _Sizes()
    views: dict[str, list[Detection | None]] = {c: [] for c in cap.cameras}
    ids = []
    for fr in cap.frames():
        ids.append(fr.index)
        for c in cap.cameras:
            img = fr.images.get(c)
            if img is None:
                views[c].append(None)
                continue
            where = (cap.image_path(fr.index, c) if cap.layout == "frames"
                     else f"{cap.videos[c]} frame {fr.index}")
            sizes.check(c, img, where)
            views[c].append(detect_board(img, spec, method=method, refine=refine))
    if not ids:
        raise InputError("no frames in the calibration recording", path=root)
    return views, ids


# -- SciKit-Surgery -----------------------------------------------------------

def write_sksurgery_files(rig: Rig, out_dir: str | Path) -> list[Path]:
    """calib.{left,right}.{intrinsics,distortion}.txt and calib.l2r.txt (4x4 right_from_left)
    with numpy.savetxt, for a two-camera rig (left = first camera)."""
    if len(rig) != 2:
        raise InputError(f"SciKit-Surgery files hold a stereo pair, the rig has {len(rig)} "
                         "cameras", field="--sksurgery")
    from opticnav.io.atomic import atomic_path

    out = Path(out_dir)
    left, right = rig.cameras
    items = {"calib.left.intrinsics.txt": left.K, "calib.left.distortion.txt": left.dist[None],
             "calib.right.intrinsics.txt": right.K,
             "calib.right.distortion.txt": right.dist[None],
             "calib.l2r.txt": rig.b_from_a(left.name, right.name).as_matrix()}
    written = []
    for name, m in items.items():
        with atomic_path(out / name) as tmp:
            np.savetxt(tmp, m, fmt="%.10g")
        written.append(out / name)
    return written


def _sksurgery(rig: Rig, out_dir: str) -> str:
    try:
        from opticnav.live import sksurgery
    except ImportError:
        sksurgery = None
    fn = getattr(sksurgery, "write_stereo_calibration", None) if sksurgery else None
    if fn is not None and len(rig) == 2:
        fn(rig, out_dir)
        return "opticnav.live.sksurgery.write_stereo_calibration"
    write_sksurgery_files(rig, out_dir)
    return "numpy.savetxt (opticnav.cli.calibrate)"


# -- printing -----------------------------------------------------------------

def _fmt(v, nd=3):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def print_report(report: CalibrationReport, file=None) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(file=file or sys.stdout, width=170)
    t = Table(title="Cameras (intrinsics after any joint refinement; σ: mono fit)")
    for h in ("camera", "size", "found", "blur", "dup", "used", "RMS px", "hold-out px",
              "coverage", "X-fit", "fx ± σ", "fy ± σ", "cx ± σ", "cy ± σ"):
        t.add_column(h, justify="right" if h != "camera" else "left")
    for c in report.cameras:
        K = np.asarray(c.K_final or c.K)
        s = c.std
        t.add_row(c.name, f"{c.width}x{c.height}", f"{c.n_detected}/{c.n_frames}",
                  str(c.n_rejected_blur), str(c.n_rejected_duplicate), str(c.n_used),
                  _fmt(c.rms_px), _fmt(c.holdout_rms_px), f"{100 * c.coverage:.0f} %",
                  "-" if c.xfit_share is None else f"{100 * c.xfit_share:.0f} %",
                  f"{K[0, 0]:.2f}±{s['fx']:.2f}", f"{K[1, 1]:.2f}±{s['fy']:.2f}",
                  f"{K[0, 2]:.2f}±{s['cx']:.2f}", f"{K[1, 2]:.2f}±{s['cy']:.2f}")
    con.print(t)
    if report.pairs:
        t = Table(title="Camera pairs")
        for h in ("pair", "views", "RMS fixed px", "RMS final px", "baseline mm",
                  "rotation °", "epipolar RMS px", "epipolar max px"):
            t.add_column(h, justify="right" if h != "pair" else "left")
        for p in report.pairs:
            t.add_row(f"{p.a}-{p.b}", str(p.n_views), _fmt(p.rms_fixed_px), _fmt(p.rms_final_px),
                      _fmt(p.baseline_mm, 2), _fmt(p.rotation_deg, 2), _fmt(p.epipolar_rms_px),
                      _fmt(p.epipolar_max_px))
        con.print(t)
    con.print(f"method: {report.method}")
    con.print(f"rig RMS: {_fmt(report.rms_px)} px over {report.n_frames_used} of "
              f"{report.n_frames} frames")
    for w in report.warnings:
        con.print(f"[yellow]warning:[/yellow] {w}")


# -- run ------------------------------------------------------------------------

def run(args) -> int:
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
            max_edge_width_px=None if args.no_blur_check else args.max_edge_width_px,
            duplicate_shift_frac=args.duplicate_shift or None, min_views=args.min_views,
            holdout_folds=args.holdout_folds, joint_refinement=not args.no_joint_refinement,
            fix_k3=args.fix_k3)
    except ValueError as e:
        raise InputError(str(e), field="options") from None
    if args.camera:
        views, ids = detect_globs(parse_camera_args(args.camera), spec, args.detector,
                                  args.corner_refine)
    else:
        views, ids = detect_recording(Path(args.calib_dir), spec, args.detector,
                                      args.corner_refine)
    rig, report = calibrate_rig(views, board=spec.to_json(), frame_ids=ids, options=options)
    out = Path(args.out)
    save_rig(rig, out)
    report_path = Path(args.report) if args.report else out.parent / "calibration_report.json"
    write_json(report_path, report.to_dict())
    if not args.quiet:
        print_report(report)
        print(f"wrote {out} and {report_path}")
    if args.sksurgery:
        how = _sksurgery(rig, args.sksurgery)
        if not args.quiet:
            print(f"wrote SciKit-Surgery files to {args.sksurgery} ({how})")
    return 0
