"""``opticnav fiducials`` as one library call: locate the optical skin markers of a capture and
write fiducials.csv (edge fit, perspective-corrected), fiducials_all.csv (every variant and the
multi-view rows) and fiducials_summary.json (markers and detections per frame, timings)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from opticnav.capture.reader import open_capture
from opticnav.errors import InputError
from opticnav.io.atomic import write_csv, write_json
from opticnav.skin.fiducials import (
    FIDUCIAL_COLUMNS,
    FiducialOptions,
    FrameFiducials,
    estimate_rows,
    locate_capture,
    primary_estimates,
)


def locate_to_files(capture_dir: str | Path, out: str | Path, *, options: FiducialOptions,
                    frames: Sequence[int] | None = None,
                    progress: Callable[[FrameFiducials], None] | None = None,
                    ) -> list[FrameFiducials]:
    """Locate the markers of every (selected) frame and write the three files into OUT."""
    out = Path(out)
    cap = open_capture(capture_dir)
    if out.resolve() == Path(capture_dir).resolve() or \
            Path(capture_dir).resolve() in out.resolve().parents:
        raise InputError("--out must not be inside the capture", path=out)
    t0 = time.perf_counter()
    results = locate_capture(cap, options, frames=frames, progress=progress)
    if frames is not None:
        missing = sorted(set(frames) - {r.frame for r in results})
        if missing:
            raise InputError(f"no such frame(s) {missing}", path=cap.root, field="--frames")
    write_fiducial_files(out, results, options=options, capture_root=cap.root,
                         total_s=time.perf_counter() - t0)
    return results


def write_fiducial_files(out: str | Path, results: Sequence[FrameFiducials], *,
                         options: FiducialOptions, capture_root: str | Path,
                         total_s: float) -> None:
    """fiducials.csv, fiducials_all.csv and fiducials_summary.json of per-frame results
    (``locate_frame``'s, in frame order) into OUT; ``total_s`` is the run's wall time."""
    out = Path(out)
    primary = [e for r in results for e in primary_estimates(r)]
    write_csv(out / "fiducials.csv", FIDUCIAL_COLUMNS, estimate_rows(primary))
    write_csv(out / "fiducials_all.csv", FIDUCIAL_COLUMNS,
              estimate_rows(e for r in results for e in r.estimates))
    stages = sorted({k for r in results for k in r.timings_s})
    summary = {
        "capture": str(Path(capture_root).resolve()),
        "options": {"marker_diameter_mm": list(options.marker_diameter_mm),
                    "min_depth_mm": options.min_depth_mm, "max_depth_mm": options.max_depth_mm,
                    "threshold": options.threshold, "methods": list(options.methods)},
        "n_frames": len(results),
        "frames": [{"frame": r.frame, "n_markers": r.n_markers,
                    "detections": {c: len(d) for c, d in r.detections.items()},
                    "timings_s": r.timings_s} for r in results],
        "timings_s": {k: sum(r.timings_s.get(k, 0.0) for r in results) for k in stages},
        "total_s": float(total_s),
    }
    write_json(out / "fiducials_summary.json", summary)
