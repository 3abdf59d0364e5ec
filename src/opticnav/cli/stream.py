"""Track markers and rigid bodies in real time and stream them to 3D Slicer (OpenIGTLink).

  opticnav stream --rig rig.yaml --camera left=0 --camera right=1 \\
      --dictionary DICT_4X4_50 --marker-length-mm 30 \\
      --rigid-body Pointer=pointer.txt --tip Pointer=tip.json --igtl-port 18944

Every --camera NAME=SOURCE (a cv2.VideoCapture index, a stream URL or a video
file; one per rig camera) is read in lock-step through the same Tracker code path
as ``opticnav markers``. --rigid-body NAME=FILE adds a body of several tags
(SciKit-Surgery tag geometry: rows ``id cx cy cz x1 y1 z1 ... x4 y4 z4`` in mm);
--tip NAME=tip.json (from ``opticnav pivot``) gives it a tip.

OpenIGTLink (opticnav is the server, as PLUS is; in Slicer: OpenIGTLinkIF, new
connector, type client, port --igtl-port): one TRANSFORM per frame for every
marker seen (``Marker<id>``), every body (its name) and every tip (``<name>Tip``:
the body's axes, origin at the tip). Matrices are world_from_marker / body in mm,
the rig's frame taken as LPS (conventions.igtl_matrix; --frames-space RAS flips x
and y). Messages are dropped while no client is connected (--wait-for-client S
waits for one before the first frame).

Prints the achieved frame rate and the latency (from the start of a frame's grab to
its messages queued) every --report-every-s seconds and at the end. --out DIR
also writes DIR/poses.csv, DIR/bodies.csv and DIR/stream.json (timing). Live
cameras run until --max-frames or Ctrl-C.
"""

from __future__ import annotations

import argparse

import numpy as np

from opticnav.cli._common import add_marker_arguments
from opticnav.errors import InputError
from opticnav.geometry.rig import Rig, load_rig
from opticnav.live.igtl import DEFAULT_PORT, check_device_name
from opticnav.live.tracker import TIP_SUFFIX
from opticnav.markers.aruco import DetectorOptions, get_dictionary
from opticnav.markers.bodies import (
    load_tip,
)
from opticnav.markers.rigid_body import RigidBodyModel, load_sksurgery_tag_geometry
from opticnav.markers.tracking import TrackingOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", required=True, metavar="RIG_YAML", help="rig file")
    parser.add_argument("--camera", action="append", default=[], metavar="NAME=SOURCE",
                        help="camera index, stream URL or video file of a rig camera")
    add_marker_arguments(parser)
    parser.add_argument("--rigid-body", action="append", default=[], metavar="NAME=FILE",
                        help="rigid body of several tags (SciKit-Surgery tag geometry)")
    parser.add_argument("--tip", action="append", default=[], metavar="NAME=TIP_JSON",
                        help="tip of a rigid body (tip.json of opticnav pivot)")
    parser.add_argument("--min-tags", type=int, default=1,
                        help="tags needed for a rigid body pose (default 1)")
    parser.add_argument("--bodies-only", action="store_true",
                        help="send rigid bodies and tips only, not single markers")
    parser.add_argument("--igtl-port", type=int, default=DEFAULT_PORT,
                        help=f"OpenIGTLink server port (default {DEFAULT_PORT}; 0: any free)")
    parser.add_argument("--igtl-host", default="127.0.0.1",
                        help="127.0.0.1 (default, this machine only) or an interface name")
    parser.add_argument("--frames-space", choices=("LPS", "RAS"), default="LPS",
                        help="anatomical space the rig frame is taken to be (default LPS)")
    parser.add_argument("--wait-for-client", type=float, default=0.0, metavar="SECONDS",
                        help="wait up to this long for Slicer to connect before starting")
    parser.add_argument("--linger-s", type=float, default=0.5,
                        help="keep the connection this long after the last frame (default 0.5)")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument("--report-every-s", type=float, default=1.0,
                        help="print the frame rate every N seconds (default 1; 0: only at end)")
    parser.add_argument("--out", metavar="DIR", help="also write poses.csv, bodies.csv here")


def _pairs(specs: list[str], option: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for s in specs:
        name, sep, value = s.partition("=")
        if not sep or not name or not value:
            raise InputError(f"expected NAME=VALUE, got {s!r}", field=option)
        if name in out:
            raise InputError(f"{name!r} given twice", field=option)
        out[name] = value
    return out


def parse_cameras(specs: list[str], rig: Rig) -> dict[str, str]:
    cams = _pairs(specs, "camera")
    for name in cams:
        if name not in rig:
            raise InputError(f"camera {name!r} is not in the rig (cameras: "
                             f"{', '.join(rig.names)})", field="camera")
    missing = [n for n in rig.names if n not in cams]
    if missing:
        raise InputError(f"no --camera for rig camera(s) {', '.join(missing)}", field="camera")
    return {n: cams[n] for n in rig.names}


def parse_bodies(body_specs: list[str], tip_specs: list[str],
                 ) -> tuple[list[RigidBodyModel], dict[str, np.ndarray]]:
    models = []
    for name, path in _pairs(body_specs, "rigid-body").items():
        try:
            check_device_name(name)
        except ValueError as e:
            raise InputError(str(e), field="rigid-body") from None
        models.append(load_sksurgery_tag_geometry(path, name=name))
    tips = {}
    names = [m.name for m in models]
    for name, path in _pairs(tip_specs, "tip").items():
        if name not in names:
            raise InputError(f"tip for {name!r}, which is not a --rigid-body (bodies: "
                             f"{', '.join(names) or 'none'})", field="tip")
        try:
            check_device_name(name + TIP_SUFFIX)
        except ValueError as e:
            raise InputError(str(e), field="tip") from None
        tips[name] = load_tip(path)
    return models, tips


def _options(args) -> TrackingOptions:
    get_dictionary(args.dictionary)
    if args.max_frames is not None and args.max_frames <= 0:
        raise InputError("must be positive", field="max-frames")
    if not 0 <= args.igtl_port <= 65535:
        raise InputError("expected 0..65535", field="igtl-port")
    for f in ("wait_for_client", "linger_s", "report_every_s"):
        if not getattr(args, f) >= 0:
            raise InputError("must be >= 0", field=f.replace("_", "-"))
    if args.min_tags < 1:
        raise InputError("must be >= 1", field="min-tags")
    return TrackingOptions(marker_length_mm=args.marker_length_mm, method=args.method,
                           detector=DetectorOptions(dictionary=args.dictionary,
                                                    refine=args.refine))


def run(args) -> int:
    from opticnav.live.stream import StreamOptions, run_stream

    tracking = _options(args)
    try:
        options = StreamOptions(
            port=args.igtl_port, host=args.igtl_host, frames_space=args.frames_space,
            wait_for_client_s=args.wait_for_client, linger_s=args.linger_s,
            report_every_s=args.report_every_s, max_frames=args.max_frames,
            bodies_only=args.bodies_only, min_tags=args.min_tags)
    except ValueError as e:
        raise InputError(str(e)) from None
    rig = load_rig(args.rig)
    specs = parse_cameras(args.camera, rig)
    models, tips = parse_bodies(args.rigid_body, args.tip)
    stats = run_stream(rig, specs, tracking=tracking, options=options, bodies=models, tips=tips,
                       out=args.out, say=lambda m: print(m, flush=True))
    print(f"{stats['n_frames']} frames in {stats['wall_s']:.2f} s: {stats['fps']:.1f} fps; "
          f"latency mean {stats['latency_ms_mean']:.1f} ms, p95 {stats['latency_ms_p95']:.1f} "
          f"ms; {stats['messages_sent']} messages sent "
          f"({', '.join(stats['devices']) or 'nothing tracked'})")
    return 0
