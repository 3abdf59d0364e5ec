"""The calibration report: what ``calibrate_rig`` found and every diagnostic, as plain data
(``calibration_report.json``) and as printed tables."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class CameraReport:
    name: str
    width: int
    height: int
    n_frames: int
    n_detected: int
    n_rejected_blur: int
    n_rejected_duplicate: int
    n_used: int
    rms_px: float
    holdout_rms_px: float | None
    holdout_folds: int
    coverage: float
    K: list
    dist: list
    std: dict              # INTRINSIC_NAMES -> standard deviation
    per_view_rms_px: dict  # frame id -> RMS
    edge_width_px: dict    # frame id -> edge width of every detected view (NaN: not measured)
    # edge width over square size per detected view, the relative limit used, and the
    # blurred views that were kept (above max_edge_width_frac, or rescued: calib.blur)
    edge_width_frac: dict = field(default_factory=dict)
    blur_limit_frac: float | None = None
    blurred_kept: list = field(default_factory=list)
    rejected_blur: list = field(default_factory=list)
    rejected_duplicate: list = field(default_factory=list)
    K_final: list | None = None      # after joint refinement (if any)
    dist_final: list | None = None
    # share of the used corners refined by the X-junction fit (None: the fit was not used)
    xfit_share: float | None = None
    # standard deviations of the final intrinsics (bundle adjustment), None if not refined
    std_final: dict | None = None


@dataclass
class PairReport:
    a: str
    b: str
    n_views: int
    rms_fixed_px: float | None        # stereo RMS, fixed intrinsics (as cv2.stereoCalibrate)
    rms_final_px: float | None        # with the final rig (joint refinement / bundle adjustment)
    baseline_mm: float
    rotation_deg: float
    b_from_a_R: list
    b_from_a_t_mm: list
    epipolar_rms_px: float | None
    epipolar_median_px: float | None
    epipolar_max_px: float | None
    n_epipolar_points: int
    # the calibration's uncertainty at the working volume (calib.uncertainty), None if
    # not computed
    triangulation_uncertainty: dict | None = None


@dataclass
class CalibrationReport:
    board: dict
    options: dict
    n_frames: int
    n_frames_used: int
    reference_camera: str
    method: str
    rms_px: float | None            # rig-wide final RMS (stereo / bundle adjustment)
    cameras: list[CameraReport]
    pairs: list[PairReport]
    warnings: list[str] = field(default_factory=list)
    # the board's warp as estimated (calib.warp: model, kx, ky, depth and their sigmas);
    # None when not estimated
    board_warp: dict | None = None
    # what the board-scale uncertainty does to depth (calibration.board_scale_effect)
    board_scale: dict | None = None

    def to_dict(self) -> dict:
        return plain_json(asdict(self))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def camera(self, name: str) -> CameraReport:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    def pair(self, a: str, b: str) -> PairReport:
        for p in self.pairs:
            if (p.a, p.b) == (a, b):
                return p
        raise KeyError((a, b))


def plain_json(x):
    if isinstance(x, dict):
        return {str(k): plain_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain_json(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fmt(v, nd=3):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def print_report(report: CalibrationReport, file=None) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(file=file or sys.stdout, width=170)
    t = Table(title="Cameras (intrinsics after any joint refinement; σ: mono fit)")
    for h in ("camera", "size", "found", "blur", "dup", "used", "RMS px", "hold-out px",
              "coverage", "X-fit", "fx ± σ", "fy ± σ", "cx ± σ", "cy ± σ"):
        t.add_column(h, justify="right" if h != "camera" else "left")
    for c in report.cameras:
        K = np.asarray(c.K_final or c.K)
        s = c.std
        t.add_row(c.name, f"{c.width}x{c.height}", f"{c.n_detected}/{c.n_frames}",
                  str(c.n_rejected_blur), str(c.n_rejected_duplicate), str(c.n_used),
                  _fmt(c.rms_px), _fmt(c.holdout_rms_px), f"{100 * c.coverage:.0f} %",
                  "-" if c.xfit_share is None else f"{100 * c.xfit_share:.0f} %",
                  f"{K[0, 0]:.2f}±{s['fx']:.2f}", f"{K[1, 1]:.2f}±{s['fy']:.2f}",
                  f"{K[0, 2]:.2f}±{s['cx']:.2f}", f"{K[1, 2]:.2f}±{s['cy']:.2f}")
    con.print(t)
    if report.pairs:
        t = Table(title="Camera pairs")
        for h in ("pair", "views", "RMS fixed px", "RMS final px", "baseline mm",
                  "rotation °", "epipolar RMS px", "epipolar max px"):
            t.add_column(h, justify="right" if h != "pair" else "left")
        for p in report.pairs:
            t.add_row(f"{p.a}-{p.b}", str(p.n_views), _fmt(p.rms_fixed_px), _fmt(p.rms_final_px),
                      _fmt(p.baseline_mm, 2), _fmt(p.rotation_deg, 2), _fmt(p.epipolar_rms_px),
                      _fmt(p.epipolar_max_px))
        con.print(t)
    for p in report.pairs:
        u = p.triangulation_uncertainty
        if u is not None:
            con.print(f"{p.a}-{p.b}: the calibration's own uncertainty moves a triangulated point "
                      f"by {_fmt(u['rms_mm'])} mm RMS (1 σ; depth {_fmt(u['depth_rms_mm'])}, "
                      f"lateral {_fmt(u['lateral_rms_mm'])} mm) at {_fmt(u['distance_mm'], 0)} mm "
                      f"({u.get('distance_from', '')}), the same bias for every pose; "
                      "the board scale's error comes on top")
    con.print(f"method: {report.method}")
    w = report.board_warp
    if w is not None:
        con.print(f"board warp: {w['depth_mm']:+.3f} ± {_fmt(w['depth_std_mm'])} mm at the outer "
                  f"corners (kx {w['kx_mm']:+.3f}, ky {w['ky_mm']:+.3f} mm; {w['model']})")
        if "print_rms_mm" in w:
            con.print(f"board print: corners {w['print_rms_mm']:.3f} mm RMS per axis (max "
                      f"{w['print_max_mm']:.3f} mm) off a regular grid in the board's plane "
                      "(estimated)")
    sc = report.board_scale
    if sc is not None:
        con.print(f"board scale: an error of {100 * sc['relative_uncertainty']:.2f} % gives a "
                  f"depth error of {_fmt(sc['depth_error_mm_at_board_distance'], 2)} mm at the "
                  f"board's median distance ({_fmt(sc['median_board_distance_mm'], 0)} mm), "
                  f"{_fmt(sc['depth_error_mm_per_m'], 2)} mm per metre. {sc['note']}")
    con.print(f"rig RMS: {_fmt(report.rms_px)} px over {report.n_frames_used} of "
              f"{report.n_frames} frames")
    for w in report.warnings:
        con.print(f"[yellow]warning:[/yellow] {w}")
