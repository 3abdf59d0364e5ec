"""The tracking task: one variant tracked (poses.csv) and evaluated (evaluation.json)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from opticnav.evaluation.experiment.spec import NO_MASK, TrackSpec
from opticnav.evaluation.experiment.tables import json_value
from opticnav.io.atomic import write_json


def track_task(track: TrackSpec, render_dir: str, rig_path: str, marker_mm: float,
                trajectory: str, bounds: dict | None, out_dir: str) -> dict:
    """Track one variant, write its poses.csv and evaluation.json; returns the record."""
    from opticnav.capture.reader import open_capture
    from opticnav.geometry.rig import load_rig
    from opticnav.markers.aruco import DetectorOptions
    from opticnav.markers.poses_io import rows_from_results, write_poses
    from opticnav.markers.tracking import ColourMask, Tracker, TrackingOptions

    t0 = time.perf_counter()
    rig = load_rig(rig_path)
    mask = None
    if track.colour_space != NO_MASK:
        mask = ColourMask(track.colour_space, tuple(bounds["lower"]), tuple(bounds["upper"]))
    opts = TrackingOptions(marker_length_mm=marker_mm,
                           detector=DetectorOptions(refine=track.refine), colour_mask=mask)
    cap = open_capture(Path(render_dir) / "capture", rig=rig)
    tracker = Tracker(rig, opts)
    results = [tracker.track(fr.index, fr.images) for fr in cap.frames(colour=mask is not None)]
    out = Path(out_dir)
    write_poses(out / "poses.csv", rows_from_results(results))
    ev = evaluate_variant(out / "poses.csv", Path(render_dir) / "gt" / "poses.csv",
                          xy_platform=trajectory == "square")
    write_json(out / "evaluation.json", json_value(ev))
    return {"track_s": time.perf_counter() - t0, "evaluation": ev}


def evaluate_variant(poses_csv: str | Path, truth_csv: str | Path, *, xy_platform: bool,
                     ) -> dict:
    """``evaluate`` of the phantom's one marker, as a JSON-able dict.

    A square whose corners cannot be found gives a NaN homography error (noted in
    ``extra``) rather than an exception.
    """
    from opticnav.evaluation.poses import evaluate, read_poses

    tracked, truth = read_poses(poses_csv), read_poses(truth_csv)
    try:
        res = evaluate(tracked, truth, xy_platform=xy_platform)
    except ValueError as e:
        res = evaluate(tracked, truth, xy_platform=False)
        res = [dataclasses.replace(r, extra={"homography_failed": str(e)}) for r in res]
    if len(res) != 1:
        raise ValueError(f"{truth_csv}: expected one marker in the truth, got {len(res)}")
    return res[0].as_dict()

