"""The calibration task: opticnav's calibration of the chessboard recording, and its summary."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.evaluation.experiment.cache import done_file, read_done
from opticnav.io.atomic import write_json


def calibrate_task(calib_render_dir: str, out_dir: str, identity: dict) -> dict:
    """opticnav's calibration (``run_calibration``, as ``opticnav calibrate`` with its
    defaults) of the calib recording into out_dir/rig.yaml (reused if done)."""
    from opticnav.calib.boards import load_board_json
    from opticnav.calib.workflow import run_calibration

    d = Path(out_dir)
    done = read_done(d)
    if done is not None and done.get("identity") == identity and (d / "rig.yaml").is_file():
        return {**done, "reused": True}
    t0 = time.perf_counter()
    recording = Path(calib_render_dir) / "calib"
    try:
        run = run_calibration(load_board_json(recording / "board.json"), d / "rig.yaml",
                              recording=recording)
        rc, err = 0, ""
    except InputError as e:
        rc, err = 2, f"opticnav calibrate: error: {e}"
    result = {"identity": identity, "rc": rc, "stderr": err,
              "calibrate_s": time.perf_counter() - t0}
    if rc == 0:
        result["report"] = _calibration_digest(run.report.to_dict())
    write_json(done_file(d), result)
    return {**result, "reused": False}


def _calibration_digest(report: dict) -> dict:
    """The few numbers of the calibration report worth a table line (as available)."""
    out = {}
    for k in ("rms_px", "stereo_rms_px", "n_views_used"):
        if k in report:
            out[k] = report[k]
    for k in ("cameras", "pairs"):
        if k in report:
            out[k] = report[k]
    return out


def calibration_dir(out: Path, conditions: str) -> Path:
    """Where the calibration of the ``conditions`` recording goes (rig.yaml, done.json)."""
    return Path(out) / "calibration" / conditions


def calibration_summary(state: dict, out: Path, conditions: str) -> dict:
    """The calibration of one condition against its true rig (plain data)."""
    from opticnav.evaluation.experiment.spec import calib_key

    if not state:
        return {"calibrated": False}
    s = {"calibrated": state.get("rc") == 0, "stderr": state.get("stderr", "")}
    if state.get("rc") == 0:
        from opticnav.geometry.rig import load_rig

        true = load_rig(Path(out) / "renders" / calib_key(conditions) / "gt" / "rig_true.yaml")
        est = load_rig(calibration_dir(out, conditions) / "rig.yaml")
        s["baseline_true_mm"] = true.baseline_mm(*true.names[:2])
        s["baseline_calibrated_mm"] = est.baseline_mm(*est.names[:2])
        s["focal_true_px"] = {c.name: float(c.K[0, 0]) for c in true.cameras}
        s["focal_error_px"] = {c.name: float(est[c.name].K[0, 0] - c.K[0, 0])
                               for c in true.cameras}
        s["principal_point_error_px"] = {
            c.name: float(np.hypot(*(est[c.name].K[:2, 2] - c.K[:2, 2])))
            for c in true.cameras}
        s["report"] = state.get("report", {})
    return s
