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
from pathlib import Path

import cv2

from opticnav.capture.reader import open_capture
from opticnav.cli._common import add_marker_arguments
from opticnav.errors import InputError
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_image, write_json
from opticnav.markers.aruco import DetectorOptions, get_dictionary
from opticnav.markers.bodies import BodyTracker
from opticnav.markers.overlay import (
    MODEL_SPACES,
    OVERLAY_MODES,
    OverlayStyle,
    draw_overlay,
    load_mesh,
    load_registration,
    place_model,
)
from opticnav.markers.rigid_body import load_sksurgery_tag_geometry
from opticnav.markers.tracking import Tracker, TrackingOptions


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
    if args.anchor_body is not None and args.anchor_body not in [m.name for m in models]:
        raise InputError(f"no --rigid-body {args.anchor_body}=FILE for the anchor",
                         field="anchor-body")
    cap = open_capture(args.capture)
    rig = cap.rig
    tracking = args.anchor_marker is not None or args.anchor_body is not None
    tracker = body_tracker = None
    if tracking:
        ids = (None if args.anchor_body is None else
               tuple(next(m for m in models if m.name == args.anchor_body).ids))
        if args.anchor_marker is not None:
            ids = (args.anchor_marker,)
        tracker = Tracker(rig, TrackingOptions(
            marker_length_mm=args.marker_length_mm, marker_ids=ids,
            detector=DetectorOptions(dictionary=args.dictionary, refine=args.refine)))
        body_tracker = BodyTracker(rig, models)
    out = Path(args.out) / "overlay"
    writers: dict[str, cv2.VideoWriter] = {}
    n = drawn = 0
    try:
        for fr in cap.frames(colour=True):
            if args.max_frames is not None and n >= args.max_frames:
                break
            pose = Rigid3.identity()
            if tracker is not None:
                res = tracker.track(fr.index, fr.images)
                if args.anchor_marker is not None:
                    m = res.markers.get(args.anchor_marker)
                    pose = None if m is None else m.world_from_marker
                else:
                    b = body_tracker.track(res).get(args.anchor_body)
                    pose = None if b is None else b.world_from_body
            placed = None if pose is None else place_model(pose, anchor_from_model)
            drawn += placed is not None
            for name, img in fr.images.items():
                cam = rig[name]
                shown = (cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img) \
                    if placed is None else draw_overlay(img, cam, mesh, placed, style)
                if args.video:
                    if name not in writers:
                        path = out / f"{name}.mp4"
                        path.parent.mkdir(parents=True, exist_ok=True)
                        writers[name] = cv2.VideoWriter(str(path),
                                                        cv2.VideoWriter_fourcc(*"mp4v"),
                                                        args.fps, cam.size)
                        if not writers[name].isOpened():
                            raise InputError("cannot write an mp4 video here", path=path)
                    writers[name].write(shown)
                else:
                    write_image(out / f"{fr.index:06d}" / f"{name}.png", shown)
            n += 1
    finally:
        for w in writers.values():
            w.release()
    write_json(Path(args.out) / "overlay.json",
               {"n_frames": n, "frames_drawn": drawn, "vertices": len(mesh.vertices_mm),
                "triangles": len(mesh.faces), "style": style.mode,
                "anchor": (f"marker {args.anchor_marker}" if args.anchor_marker is not None
                           else f"body {args.anchor_body}" if args.anchor_body else "world")})
    print(f"{n} frames, model drawn in {drawn}; wrote {out}")
    return 0
