"""Overlay a patient model (triangle mesh) on a capture's images, placed by a tracked marker.

  opticnav overlay CAPTURE --mesh head.ply --registration marker_from_model.txt \\
      --anchor-marker 7 --marker-length-mm 30 --out OUT
  opticnav overlay CAPTURE --mesh skin.stl --model-space RAS --anchor-body Ref \\
      --rigid-body Ref=reference.txt --registration ref_from_model.txt --out OUT --video
  opticnav overlay CAPTURE --mesh phantom.obj --registration world_from_model.txt --out OUT

The mesh (PLY ASCII/binary, OBJ or STL; mm) is placed by world_from_model =
world_from_anchor @ anchor_from_model: the anchor is a tracked marker
(--anchor-marker N), a rigid body of several tags (--anchor-body NAME with
--rigid-body NAME=FILE), or, with neither, the world (the rig's frame).
--registration FILE is the 4x4 anchor_from_model (text; --invert-registration if it
holds model_from_anchor; identity when omitted). --model-space RAS converts a mesh
exported from 3D Slicer (RAS) to LPS first.

The vertices are projected with each camera's calibration (lens distortion
included) and drawn as a semi-transparent silhouette (--style fill), a wireframe
or both. Writes OUT/overlay/NNNNNN/<camera>.png (or OUT/overlay/<camera>.mp4 with
--video) for every frame -- unchanged where the anchor was not found -- and
OUT/overlay.json (frames, frames with the model drawn).
"""

from __future__ import annotations

import argparse

from opticnav.capture.reader import open_capture
from opticnav.cli._common import add_marker_arguments
from opticnav.errors import InputError
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.aruco import DetectorOptions, get_dictionary
from opticnav.markers.overlay import (
    MODEL_SPACES,
    OVERLAY_MODES,
    OverlayStyle,
    load_mesh,
    load_registration,
)
from opticnav.markers.rigid_body import load_sksurgery_tag_geometry
from opticnav.markers.tracking import TrackingOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", metavar="CAPTURE", help="capture folder")
    parser.add_argument("--mesh", required=True, help="PLY, OBJ or STL triangle mesh (mm)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--registration", metavar="FILE",
                        help="4x4 anchor_from_model text file (default identity)")
    parser.add_argument("--invert-registration", action="store_true",
                        help="the file holds model_from_anchor")
    parser.add_argument("--model-space", choices=MODEL_SPACES, default="LPS",
                        help="the mesh's anatomical space (Slicer exports RAS; default LPS)")
    anchor = parser.add_mutually_exclusive_group()
    anchor.add_argument("--anchor-marker", type=int, metavar="N", help="place on marker N")
    anchor.add_argument("--anchor-body", metavar="NAME", help="place on rigid body NAME")
    parser.add_argument("--rigid-body", action="append", default=[], metavar="NAME=FILE",
                        help="rigid body of several tags (SciKit-Surgery tag geometry)")
    add_marker_arguments(parser, method=False)
    parser.add_argument("--style", choices=OVERLAY_MODES, default="fill",
                        help="fill (default), wireframe or both")
    parser.add_argument("--alpha", type=float, default=0.4, help="fill opacity (default 0.4)")
    parser.add_argument("--colour", default="0,200,255", help="b,g,r (default 0,200,255)")
    parser.add_argument("--thickness-px", type=int, default=1, help="wireframe line width")
    parser.add_argument("--edge-samples", type=int, default=1,
                        help="segments per edge, to follow the lens distortion (default 1)")
    parser.add_argument("--video", action="store_true",
                        help="write OUT/overlay/<camera>.mp4 instead of PNGs")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of --video")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")


def _style(args) -> OverlayStyle:
    parts = args.colour.split(",")
    return OverlayStyle(mode=args.style, colour_bgr=tuple(parts), alpha=args.alpha,
                        thickness_px=args.thickness_px, edge_samples=args.edge_samples)


def _bodies(specs: list[str]):
    models = []
    for s in specs:
        name, sep, path = s.partition("=")
        if not sep or not name or not path:
            raise InputError(f"expected NAME=FILE, got {s!r}", field="rigid-body")
        models.append(load_sksurgery_tag_geometry(path, name=name))
    return models


def run(args) -> int:
    from opticnav.markers.overlay_video import overlay_capture

    style = _style(args)
    get_dictionary(args.dictionary)
    if args.max_frames is not None and args.max_frames <= 0:
        raise InputError("must be positive", field="max-frames")
    if not args.fps > 0:
        raise InputError("must be > 0", field="fps")
    mesh = load_mesh(args.mesh, model_space=args.model_space)
    anchor_from_model = (load_registration(args.registration, invert=args.invert_registration)
                         if args.registration else Rigid3.identity())
    models = _bodies(args.rigid_body)
    cap = open_capture(args.capture)
    tracking = TrackingOptions(marker_length_mm=args.marker_length_mm,
                               detector=DetectorOptions(dictionary=args.dictionary,
                                                        refine=args.refine))
    run = overlay_capture(cap, mesh, anchor_from_model, args.out, style=style, tracking=tracking,
                          anchor_marker=args.anchor_marker, anchor_body=args.anchor_body,
                          bodies=models, video=args.video, fps=args.fps,
                          max_frames=args.max_frames)
    print(f"{run.n_frames} frames, model drawn in {run.frames_drawn}; wrote {run.out_dir}")
    return 0
