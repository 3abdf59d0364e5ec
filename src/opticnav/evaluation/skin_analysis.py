"""``opticnav skin`` as one library call: the markerless pipeline over a capture, written as
features.csv and summary.json (the files a batch run gathers per capture, too)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from opticnav.capture.reader import open_capture
from opticnav.errors import InputError
from opticnav.evaluation.skin_summary import summarize
from opticnav.io.atomic import write_json
from opticnav.skin.pipeline import SkinOptions, process_capture
from opticnav.skin.results_io import write_features

FEATURES_FILE = "features.csv"
SUMMARY_FILE = "summary.json"


def _inside(out: Path, capture: Path) -> bool:
    try:
        out.resolve().relative_to(capture.resolve())
        return True
    except ValueError:
        return False


def check_out_dir(out: Path, capture_dir: Path) -> None:
    """``InputError`` if OUT lies inside the capture or is not a folder."""
    if capture_dir.exists() and _inside(out, capture_dir):
        raise InputError("--out lies inside the capture; results are never written into a "
                         "capture", path=out, field="--out")
    if out.exists() and not out.is_dir():
        raise InputError("--out exists and is not a folder", path=out, field="--out")


def write_results(out: str | Path, results: Sequence, *, options: SkinOptions,
                  capture: str | Path,
                  feature_texts: Sequence[tuple[int, str]] | None = None) -> tuple[int, dict]:
    """OUT/features.csv and OUT/summary.json from per-frame results; (rows, summary).
    ``feature_texts``: the results' rows already formatted (``results_io.feature_text``
    per frame, as a batch's workers make them)."""
    out = Path(out)
    n_rows = write_features(out / FEATURES_FILE, results, texts=feature_texts)
    summary = summarize(results, options=options)
    summary["capture"] = str(capture)
    write_json(out / SUMMARY_FILE, summary)
    return n_rows, summary


def analyze_capture(capture_dir: str | Path, out: str | Path, *, options: SkinOptions,
                    frames: Sequence[int] | None = None, jobs: int = 1, seed: int = 0,
                    use_rois: bool = True,
                    progress: Callable[[int, int], None] | None = None) -> tuple[int, dict]:
    """Run the skin pipeline on a capture and write its results; (rows, summary)."""
    capture_dir, out = Path(capture_dir), Path(out)
    check_out_dir(out, capture_dir)
    if jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {jobs}", field="--jobs")
    cap = open_capture(capture_dir)
    results = process_capture(cap, options=options, frames=frames, jobs=jobs, seed=seed,
                              use_rois=use_rois, progress=progress)
    return write_results(out, results, options=options, capture=capture_dir)
