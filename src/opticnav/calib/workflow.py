"""``opticnav calibrate`` as one library call: detect the board in every view, calibrate,
write rig.yaml, calibration_report.json and (stereo rigs) SciKit-Surgery's files."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from opticnav.calib.boards import BoardSpec
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.detection import detect_globs, detect_recording
from opticnav.calib.export import write_stereo_calibration
from opticnav.calib.report import CalibrationReport
from opticnav.errors import InputError
from opticnav.geometry.rig import Rig, save_rig
from opticnav.io.atomic import write_json

REPORT_FILE = "calibration_report.json"


@dataclass(frozen=True)
class CalibrationRun:
    rig: Rig
    report: CalibrationReport
    rig_path: Path
    report_path: Path
    sksurgery_files: tuple[Path, ...] = ()


def run_calibration(spec: BoardSpec, rig_path: str | Path, *,
                    recording: str | Path | None = None,
                    images: Mapping[str, Sequence[Path]] | None = None,
                    options: CalibrationOptions | None = None,
                    method: str = "classic", refine: str = "xfit",
                    report_path: str | Path | None = None,
                    sksurgery_dir: str | Path | None = None,
                    line_times_us: Mapping[str, float] | float | None = None,
                    ) -> CalibrationRun:
    """Calibrate from a recording folder (``recording``: frames/NNNNNN/<camera>.png or
    <camera>.mp4 per camera) or from image files per camera (``images``, paired by order)
    and write the results (atomically). ``report_path`` defaults to calibration_report.json
    beside ``rig_path``; ``sksurgery_dir`` (two-camera rigs) also gets SciKit-Surgery's
    calib.*.txt files. ``line_times_us``: the cameras' rolling-shutter row times (us),
    written to the rig (one number: every camera; a mapping: the cameras named).
    ``InputError`` on bad input, before anything is written."""
    if (recording is None) == (images is None):
        raise InputError("give either a calibration recording or image files per camera",
                         field="CALIB_DIR")
    if images is not None:
        views, ids = detect_globs(dict(images), spec, method, refine)
    else:
        views, ids = detect_recording(Path(recording), spec, method, refine)
    if sksurgery_dir is not None and len(views) != 2:
        raise InputError(f"SciKit-Surgery files hold a stereo pair, the rig has {len(views)} "
                         "cameras", field="--sksurgery")
    if line_times_us is not None:
        lt = (dict.fromkeys(views, float(line_times_us))
              if isinstance(line_times_us, int | float) else dict(line_times_us))
        unknown = sorted(set(lt) - set(views))
        if unknown:
            raise InputError(f"no camera named {unknown[0]!r} (cameras: {', '.join(views)})",
                             field="--line-time-us")
    rig, report = calibrate_rig(views, board=spec.to_json(), frame_ids=ids,
                                options=options or CalibrationOptions())
    if line_times_us is not None:
        try:
            rig = rig.with_line_times(lt)
        except ValueError as e:
            raise InputError(str(e), field="--line-time-us") from None
    rig_path = Path(rig_path)
    report_path = Path(report_path) if report_path else rig_path.parent / REPORT_FILE
    save_rig(rig, rig_path)
    write_json(report_path, report.to_dict())
    files: tuple[Path, ...] = ()
    if sksurgery_dir is not None:
        files = tuple(write_stereo_calibration(rig, sksurgery_dir).values())
    return CalibrationRun(rig, report, rig_path, report_path, files)
