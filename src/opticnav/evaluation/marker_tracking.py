"""``opticnav markers`` as one library call: track ArUco markers over a frame stream, write
poses.csv and summary.json (detection rates, triangulation and reprojection statistics,
per-stage timings)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav._kernel_loading import load_in_background
from opticnav.evaluation.stats import describe
from opticnav.geometry.rig import Rig
from opticnav.io.atomic import write_json
from opticnav.markers.aruco import load_kernels
from opticnav.markers.poses_io import rows_from_results, write_poses
from opticnav.markers.rolling_shutter import MODES
from opticnav.markers.tracking import FrameResult, Tracker, TrackingOptions


@dataclass(frozen=True)
class TrackingRun:
    summary: dict
    poses_path: Path
    interrupted: bool  # Ctrl-C: the frames tracked so far were written


def summarize(results: list[FrameResult], rig: Rig, options: TrackingOptions,
              read_s: float, wall_s: float) -> dict:
    """summary.json content from the per-frame results."""
    n = len(results)
    ids = sorted({i for r in results for i in r.markers})
    per_marker = {}
    for i in ids:
        errs = [r.markers[i].triangulation_error_mm for r in results if i in r.markers]
        rms = [r.markers[i].reprojection_rms_px for r in results if i in r.markers]
        per_marker[str(i)] = {
            "detection_rate": sum(i in r.markers for r in results) / max(n, 1),
            "triangulation_error_mm": describe(errs),
            "reprojection_rms_px": describe(rms),
        }
    per_cam = {c: sum(bool(r.detections.get(c)) for r in results) / max(n, 1)
               for c in rig.names}
    stages = ["preprocess", "detect", "pose"]
    timing = {f"{s}_ms": 1000 * float(np.mean([r.timing_s[s] for r in results])) if n else
              float("nan") for s in stages}
    timing["read_ms"] = 1000 * read_s / max(n, 1)
    timing["total_ms_per_frame"] = 1000 * wall_s / max(n, 1)
    timing["full_frame_searches"] = int(sum(sum(r.full_frame.values()) for r in results))
    modes = [m.shutter for r in results for m in r.markers.values()]
    shutter = {"line_times_us": dict(rig.line_times_us),
               "frame_rate_hz": options.frame_rate_hz,
               "poses": {k: modes.count(k) for k in MODES if k in modes}}
    if rig.line_times_us and options.frame_rate_hz is None:
        shutter["note"] = ("rolling shutter not compensated: the frame rate is unknown "
                           "(opticnav markers --fps)")
    return {
        "n_frames": n,
        "method": options.method,
        "rolling_shutter": shutter,
        "refine": options.detector.refine,
        "dictionary": options.detector.dictionary,
        "marker_length_mm": options.marker_length_mm,
        "detection_rate": sum(bool(r.markers) for r in results) / max(n, 1),
        "per_marker": per_marker,
        "per_camera_detection_rate": per_cam,
        "timing": timing,
    }


def track_to_files(rig: Rig, frames: Iterable[tuple[int, dict]], out: str | Path, *,
                   options: TrackingOptions,
                   progress: Callable[[], None] | None = None) -> TrackingRun:
    """Track every frame of ``frames`` ((index, images) pairs), write OUT/poses.csv and
    OUT/summary.json. ``progress()`` is called after each frame. A KeyboardInterrupt stops
    the loop; what was tracked is still written (``interrupted``)."""
    # numba starts on a thread while the first frames are decoded and their markers detected
    # (its kernels are serial: the tracker may call one while the thread loads another)
    load_in_background("numba-markers", load_kernels)
    tracker = Tracker(rig, options)
    results: list[FrameResult] = []
    read_s = 0.0
    interrupted = False
    t_start = time.perf_counter()
    try:
        it = iter(frames)
        while True:
            t0 = time.perf_counter()
            try:
                index, images = next(it)
            except StopIteration:
                break
            read_s += time.perf_counter() - t0
            results.extend(tracker.push(index, images))  # offline: one frame behind
            if progress is not None:
                progress()
    except KeyboardInterrupt:
        interrupted = True
    results.extend(tracker.flush())
    wall = time.perf_counter() - t_start
    out = Path(out)
    write_poses(out / "poses.csv", rows_from_results(results))
    summary = summarize(results, rig, options, read_s, wall)
    write_json(out / "summary.json", summary)
    return TrackingRun(summary, out / "poses.csv", interrupted)
