"""``opticnav overlay`` as one library call: a patient model drawn on every image of a capture,
placed by a tracked marker or rigid body (or the world), as PNG frames or one mp4 per camera,
with overlay.json."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2

from opticnav.capture.reader import Capture
from opticnav.errors import InputError
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_image, write_json
from opticnav.markers.bodies import BodyTracker
from opticnav.markers.overlay import Mesh, OverlayStyle, draw_overlay, place_model
from opticnav.markers.rigid_body import RigidBodyModel
from opticnav.markers.tracking import Tracker, TrackingOptions


@dataclass(frozen=True)
class OverlayRun:
    n_frames: int
    frames_drawn: int
    out_dir: Path


def overlay_capture(cap: Capture, mesh: Mesh, anchor_from_model: Rigid3, out: str | Path, *,
                    style: OverlayStyle, tracking: TrackingOptions,
                    anchor_marker: int | None = None, anchor_body: str | None = None,
                    bodies: Sequence[RigidBodyModel] = (), video: bool = False,
                    fps: float = 30.0, max_frames: int | None = None) -> OverlayRun:
    """Draw the model on every frame (the anchor's pose each frame; the world without an
    anchor; nothing where the anchor is not seen). Writes OUT/overlay/ and OUT/overlay.json."""
    models = list(bodies)
    if anchor_body is not None and anchor_body not in [m.name for m in models]:
        raise InputError(f"no --rigid-body {anchor_body}=FILE for the anchor",
                         field="anchor-body")
    rig = cap.rig
    tracker = body_tracker = None
    if anchor_marker is not None or anchor_body is not None:
        ids = (None if anchor_body is None else
               tuple(next(m for m in models if m.name == anchor_body).ids))
        if anchor_marker is not None:
            ids = (anchor_marker,)
        tracker = Tracker(rig, TrackingOptions(
            marker_length_mm=tracking.marker_length_mm, marker_ids=ids,
            detector=tracking.detector))
        body_tracker = BodyTracker(rig, models)
    out_dir = Path(out) / "overlay"
    writers: dict[str, cv2.VideoWriter] = {}
    n = drawn = 0
    try:
        for fr in cap.frames(colour=True):
            if max_frames is not None and n >= max_frames:
                break
            pose = Rigid3.identity()
            if tracker is not None:
                res = tracker.track(fr.index, fr.images)
                if anchor_marker is not None:
                    m = res.markers.get(anchor_marker)
                    pose = None if m is None else m.world_from_marker
                else:
                    b = body_tracker.track(res).get(anchor_body)
                    pose = None if b is None else b.world_from_body
            placed = None if pose is None else place_model(pose, anchor_from_model)
            drawn += placed is not None
            for name, img in fr.images.items():
                cam = rig[name]
                shown = (cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img) \
                    if placed is None else draw_overlay(img, cam, mesh, placed, style)
                if video:
                    if name not in writers:
                        path = out_dir / f"{name}.mp4"
                        path.parent.mkdir(parents=True, exist_ok=True)
                        writers[name] = cv2.VideoWriter(str(path),
                                                        cv2.VideoWriter_fourcc(*"mp4v"),
                                                        fps, cam.size)
                        if not writers[name].isOpened():
                            raise InputError("cannot write an mp4 video here", path=path)
                    writers[name].write(shown)
                else:
                    write_image(out_dir / f"{fr.index:06d}" / f"{name}.png", shown)
            n += 1
    finally:
        for w in writers.values():
            w.release()
    write_json(Path(out) / "overlay.json",
               {"n_frames": n, "frames_drawn": drawn, "vertices": len(mesh.vertices_mm),
                "triangles": len(mesh.faces), "style": style.mode,
                "anchor": (f"marker {anchor_marker}" if anchor_marker is not None
                           else f"body {anchor_body}" if anchor_body else "world")})
    return OverlayRun(n, drawn, out_dir)
