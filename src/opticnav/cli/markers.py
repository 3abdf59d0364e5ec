"""Track ArUco markers with a calibrated stereo (or N-camera) rig; writes OUT/poses.csv.

  opticnav markers CAPTURE --dictionary DICT_4X4_50 --marker-length-mm 30 --out OUT
  opticnav markers --rig rig.yaml --camera left=0 --camera right=1 --out OUT
  opticnav markers --rig rig.yaml --camera left=left.mp4 --camera right=right.mp4 --out OUT

CAPTURE is a capture folder (rig.yaml + frames/ or one video per camera). With
--camera NAME=SOURCE (a cv2.VideoCapture index, a stream URL or a video file, one
per rig camera) the frames come from those sources instead, through the same code
path; the rig is --rig (or CAPTURE/rig.yaml). Live cameras run until --max-frames
or Ctrl-C.

Methods: refine (default; triangulated corners + pose refined on the reprojection
error in all cameras), triangulate (midpoint/DLT corners + Kabsch), pnp
(single-camera IPPE_SQUARE), disparity (the thesis' rectified z = f b / d).
--refine edge (default) fits the marker's outer edge lines; subpix/none/contour/
apriltag are OpenCV's corner refinements.

--colour-space rgb|hsv|hls --lower a,b,c --upper a,b,c: an inRange mask of the
coloured card; outside the (filled, dilated) mask the image is set to white, so
only the card is searched.

Writes OUT/poses.csv (frame, marker_id, x_mm, y_mm, z_mm, rx, ry, rz,
triangulation_error_mm, cameras) and OUT/summary.json (detection rates overall,
per marker and per camera; triangulation error statistics; timing per stage; the
rolling-shutter compensation of the poses).

Rolling shutter: when the rig gives line_time_us for a camera (opticnav calibrate
--line-time-us), each corner is moved to its frame's time (row 0's exposure) through
the previous and next frames; that needs the frame rate, --fps (without it a warning
says the poses are not compensated).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from opticnav.cli._common import add_marker_arguments
from opticnav.errors import InputError
from opticnav.geometry.rig import Rig, load_rig
from opticnav.markers.aruco import DetectorOptions, get_dictionary
from opticnav.markers.tracking import (
    COLOUR_SPACES,
    ColourMask,
    TrackingOptions,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", nargs="?", metavar="CAPTURE",
                        help="capture folder (rig.yaml + frames/ or <camera>.mp4)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_marker_arguments(parser)
    parser.add_argument("--colour-space", choices=COLOUR_SPACES,
                        help="colour mask space (with --lower/--upper)")
    parser.add_argument("--lower", help="mask lower bound a,b,c (0-255)")
    parser.add_argument("--upper", help="mask upper bound a,b,c (0-255)")
    parser.add_argument("--camera", action="append", default=[], metavar="NAME=SOURCE",
                        help="live camera index, stream URL or video file of a rig camera")
    parser.add_argument("--rig", metavar="RIG_YAML", help="rig file (default CAPTURE/rig.yaml)")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument("--no-roi", action="store_true",
                        help="search the full frame every frame (no ROI prediction)")
    parser.add_argument("--full-frame-every", type=int, default=30,
                        help="search the full frame at least every N frames (default 30)")
    parser.add_argument("--fps", type=float, metavar="HZ",
                        help="frame rate of the capture (frame k at k / HZ s): with a rig "
                             "that has rolling-shutter line times (line_time_us), every "
                             "pose is then given at its frame's time (row 0's exposure)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _triple(text: str | None, field: str) -> tuple[int, int, int]:
    if text is None:
        raise InputError("required with --colour-space", field=field)
    parts = text.split(",")
    try:
        vals = tuple(int(p) for p in parts)
    except ValueError:
        raise InputError(f"expected three integers a,b,c, got {text!r}", field=field) from None
    if len(vals) != 3:
        raise InputError(f"expected three integers a,b,c, got {text!r}", field=field)
    return vals  # type: ignore[return-value]


def _options(args) -> TrackingOptions:
    get_dictionary(args.dictionary)
    mask = None
    if args.colour_space is not None:
        mask = ColourMask(args.colour_space, _triple(args.lower, "lower"),
                          _triple(args.upper, "upper"))
    elif args.lower is not None or args.upper is not None:
        raise InputError("--lower/--upper need --colour-space", field="colour-space")
    if args.max_frames is not None and args.max_frames <= 0:
        raise InputError("must be positive", field="max-frames")
    if args.full_frame_every < 0:
        raise InputError("must be >= 0", field="full-frame-every")
    return TrackingOptions(marker_length_mm=args.marker_length_mm, method=args.method,
                           detector=DetectorOptions(dictionary=args.dictionary,
                                                    refine=args.refine),
                           colour_mask=mask, use_roi=not args.no_roi,
                           full_frame_every=args.full_frame_every, frame_rate_hz=args.fps)


def _rig(args) -> Rig:
    if args.rig is not None:
        return load_rig(args.rig)
    if args.capture is None:
        raise InputError("no rig: give --rig RIG_YAML (or a CAPTURE folder holding rig.yaml)",
                         field="rig")
    path = Path(args.capture) / "rig.yaml"
    if not path.is_file():
        raise InputError("missing rig.yaml: the capture has no rig (give --rig RIG_YAML)",
                         path=path)
    return load_rig(path)


def _parse_cameras(specs: list[str], rig: Rig) -> dict[str, str]:
    out: dict[str, str] = {}
    for s in specs:
        name, sep, src = s.partition("=")
        if not sep or not name or not src:
            raise InputError(f"expected NAME=SOURCE, got {s!r}", field="camera")
        if name not in rig:
            raise InputError(f"camera {name!r} is not in the rig (cameras: "
                             f"{', '.join(rig.names)})", field="camera")
        if name in out:
            raise InputError(f"camera {name!r} given twice", field="camera")
        out[name] = src
    return out


def run(args) -> int:
    from opticnav.capture.reader import open_frame_stream
    from opticnav.evaluation.marker_tracking import track_to_files

    options = _options(args)
    rig = _rig(args)
    sources = _parse_cameras(args.camera, rig) if args.camera else None
    n, frames = open_frame_stream(rig=rig, capture=args.capture, sources=sources,
                                  colour=options.colour_mask is not None,
                                  max_frames=args.max_frames)
    progress = None
    if not args.no_progress and (n is None or n > 20) and sys.stderr.isatty():
        from rich.progress import Progress

        progress = Progress(transient=True)
        task = progress.add_task("tracking markers", total=n)
        progress.start()
    try:
        run = track_to_files(rig, frames, args.out, options=options,
                             progress=None if progress is None else
                             lambda: progress.advance(task))
    finally:
        if progress is not None:
            progress.stop()
    if run.interrupted:
        print("interrupted: writing the frames tracked so far", file=sys.stderr)
    summary = run.summary
    if "note" in summary["rolling_shutter"]:
        print(f"warning: {summary['rolling_shutter']['note']}", file=sys.stderr)
    print(f"{summary['n_frames']} frames, markers found in {100 * summary['detection_rate']:.1f}%"
          f" of them; wrote {run.poses_path}")
    return 0
