"""Benchmark: calibration under the markers phantom's conditions, against real calibrations.

Run from the repository root: ``python -m benchmarks.bench_conditions [--seeds 301 ...]``.

1. The real range: opticnav's calibration (``detect_recording``/``detect_globs`` with the
   default X-junction corners, then ``calibrate_rig``, as ``opticnav calibrate``) on the
   real sets of ``../shared/data`` that hold a board: OpenCV's stereo sample (13 pairs,
   640x480: left and right mono RMS, stereo RMS) and the ChArUco tutorial photos (4
   views). The RMS values of these calibrations span the real range.
2. Per seed, the markers phantom's calibration recording (20 views, 1080p) rendered
   under ``ideal`` and ``realistic`` (``opticnav.phantom.markers_conditions``), then
   calibrated the same way: per camera and rig RMS, focal and principal point errors,
   baseline error, and the triangulation RMS of exact projections of points over
   160 x 120 mm at 550-650 mm with the calibrated rig (``rig_triangulation_error``).
   The true board is in gt/board_true.json; board.json holds the nominal 25 mm squares.

3. Over more seeds without rendering (``--geometry-seeds``): the same calibration of the
   exact projections of the printed board's corners (``phantom_geometry``: the seed's
   rig, views and board) plus Gaussian corner noise of ``--corner-noise-px`` (0.025 px:
   the X-junction corners' RMS error against the truth on rendered realistic views),
   with the nominal board (``calibrate_rig`` as ``opticnav calibrate``: the nominal
   square size, the board's warp and cockle estimated), with the print's measured size
   given (as the README asks the user to), the same without the print's in-plane model
   (``estimate_print=False``) and with the bowl model alone (``estimate_cockle=False``:
   neither cockle nor print), the realistic board without its cockle, and with the
   bowl and the print scale known (what a calibration could reach at best); the
   worst focal and principal point errors and the triangulation RMS of the calibrated
   rig as in part 2. The true corners include the print's placement error
   (``board_print_jitter_mm``), which only the print's in-plane model absorbs: without
   it, it sets the RMS (the image conditions move the corners by 0.025 px only).

Target: the realistic rig RMS and every realistic per-camera RMS lie inside the real range.
Each seed renders 2 x 40 images at 1080p (about 3 min per condition on 2 idle cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from opticnav.calib.boards import parse_board_spec
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.detection import Detection, detect_globs, detect_recording
from opticnav.evaluation.poses import rig_triangulation_error
from opticnav.geometry.rig import load_rig
from opticnav.phantom.checkerboard import Chessboard, sample_calibration_poses
from opticnav.phantom.markers import make_markers_phantom, phantom_geometry
from opticnav.phantom.markers_conditions import markers_options

SHARED = Path(os.environ.get("OPTICNAV_SHARED_DATA",
                             Path(__file__).resolve().parents[2] / "shared" / "data"))
OPTIONS = CalibrationOptions(holdout_folds=0)


def _points_600() -> np.ndarray:
    x, y, z = np.meshgrid(np.linspace(-80, 80, 9), np.linspace(-60, 60, 7), [550, 600, 650])
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def real_calibrations(shared: Path) -> list[tuple[str, float]]:
    """(label, RMS px) of opticnav's calibrations of the real sets that are present."""
    out = []
    stereo = shared / "opencv_stereo_chessboard_9x6"
    if stereo.is_dir():
        spec = parse_board_spec("chessboard:9x6:25")
        files = {c: sorted(stereo.glob(f"{c}*.jpg")) for c in ("left", "right")}
        views, ids = detect_globs(files, spec, "classic")
        _, rep = calibrate_rig(views, board=spec.to_json(), frame_ids=ids, options=OPTIONS)
        out += [(f"OpenCV stereo sample, {c.name} mono", c.rms_px) for c in rep.cameras]
        out.append(("OpenCV stereo sample, stereo", rep.pairs[0].rms_final_px))
    charuco = shared / "opencv_aruco_charuco_tutorial" / "charuco_calibration"
    if charuco.is_dir():
        spec = parse_board_spec("charuco:5x7:40:20:DICT_6X6_250")
        views, ids = detect_globs({"cam": sorted(charuco.glob("img_*.jpg"))}, spec, "classic")
        _, rep = calibrate_rig(views, board=spec.to_json(), frame_ids=ids, options=OPTIONS)
        out.append(("ChArUco tutorial photos, mono", rep.cameras[0].rms_px))
    return out


def phantom_calibration(root: Path) -> dict:
    true = load_rig(root / "gt" / "rig_true.yaml")
    spec = parse_board_spec("chessboard:9x6:25")  # what calib/board.json says
    views, ids = detect_recording(root / "calib", spec, "classic")
    est, rep = calibrate_rig(views, board=spec.to_json(), frame_ids=ids, options=OPTIONS)
    e = rig_triangulation_error(est, true, _points_600(), a="left", b="right")
    base = (np.linalg.norm(est.b_from_a("left", "right").t)
            / np.linalg.norm(true.b_from_a("left", "right").t) - 1)
    return {
        "rms": {c.name: c.rms_px for c in rep.cameras} | {"rig": rep.pairs[0].rms_final_px},
        "focal_err_pct": max(abs(est[c].K[0, 0] / true[c].K[0, 0] - 1) * 100
                             for c in true.names),
        "pp_err_px": max(float(np.hypot(*(est[c].K[:2, 2] - true[c].K[:2, 2])))
                         for c in true.names),
        "baseline_err_pct": 100 * base,
        "tri_rms_mm": float(np.sqrt(np.nanmean(e ** 2))),
    }


def geometry_calibration(seed: int, conditions: str, *, noise_px: float, views: int,
                         board_known: bool, print_measured: bool = False,
                         cockle: bool = True, estimate_print: bool = True,
                         max_tilt_deg: float | None = None, **fields) -> dict:
    """Calibration of exact projections (+ noise) of a seed's printed board (no images).

    With the nominal board: ``calibrate_rig`` (as ``opticnav calibrate``: the nominal
    square size, the warp estimated, its cockle too unless ``cockle`` is False, and the
    print's in-plane error with it unless ``estimate_print`` is False; the detections
    numbered alike in every view, as ``detect_chessboard`` numbers a 9 x 6 board; also
    ``pred_mm``, the report's triangulation uncertainty at 600 mm). ``max_tilt_deg``: the
    views drawn with that largest tilt instead of the phantom's (``views`` of them, by
    ``sample_calibration_poses``). With the bowl
    and the print scale known (a non-planar board, which ``calibrate_rig`` does not take):
    ``cv2.calibrateCamera`` per camera from the true K; the rig RMS is then the root mean
    square of the cameras'.
    """
    g = phantom_geometry(seed, markers_options(conditions, n_frames=1, calib_views=views,
                                               **fields))
    b = g.board
    poses = g.world_from_board
    if max_tilt_deg is not None:
        poses = sample_calibration_poses(g.rig, b, views, np.random.default_rng([seed, 11]),
                                         max_tilt_rad=np.radians(max_tilt_deg),
                                         max_z_mm=g.backdrop.plane.point_mm[2] - 20.0)
    true_pts = b.object_points()
    rng = np.random.default_rng([seed, 7])
    pixels = {c.name: [c.project(pose.apply(true_pts))
                       + rng.normal(0, noise_px / np.sqrt(2), (len(true_pts), 2))
                       for pose in poses] for c in g.rig.cameras}
    if not board_known:
        # the nominal squares, or the print's measured size (``print_measured``)
        model = b.nominal_object_points() * (b.print_scale if print_measured else 1.0)
        dets = {c: [Detection(px, model, np.arange(len(model)), (g.rig[c].width,
                                                                g.rig[c].height),
                              symmetric=False) for px in pxs] for c, pxs in pixels.items()}
        est, rep = calibrate_rig(dets, board=b.to_json(), options=dataclasses.replace(
            OPTIONS, estimate_cockle=cockle, estimate_print=estimate_print,
            uncertainty_distance_mm=600.0))
        pred = rep.pairs[0].triangulation_uncertainty
        rms = {c.name: c.rms_px for c in rep.cameras} | {"rig": rep.pairs[0].rms_final_px}
        K = {c: est[c].K for c in g.rig.names}
        e = rig_triangulation_error(est, g.rig, _points_600(), a="left", b="right")
        tri = float(np.sqrt(np.nanmean(e ** 2)))
        pred_mm = float("nan") if pred is None else pred["rms_mm"]
    else:
        pred_mm = float("nan")
        model = Chessboard(print_scale=b.print_scale, warp_mm=b.warp_mm).object_points()
        rms, K = {}, {}
        for c, pxs in pixels.items():
            cam = g.rig[c]
            rms[c], K[c], *_ = cv2.calibrateCamera(
                [model.astype(np.float32)] * len(pxs), [p.astype(np.float32) for p in pxs],
                (cam.width, cam.height), cam.K.copy(), np.zeros((1, 5)),
                flags=cv2.CALIB_USE_INTRINSIC_GUESS)
        rms["rig"] = float(np.sqrt(np.mean([rms[c] ** 2 for c in g.rig.names])))
    return {"rms": rms, "tri_rms_mm": tri if not board_known else float("nan"),
            "pred_mm": pred_mm,
            "focal_err_pct": max(abs(K[c][0, 0] / g.rig[c].K[0, 0] - 1) * 100
                                 for c in g.rig.names),
            "pp_err_px": max(float(np.hypot(*(K[c][:2, 2] - g.rig[c].K[:2, 2])))
                             for c in g.rig.names)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[301],
                    help="seeds to render (none: only the real range and part 3)")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shared-data", type=Path, default=SHARED)
    ap.add_argument("--geometry-seeds", type=int, default=10,
                    help="seeds (from --geometry-first-seed) of the calibration without "
                    "images (0: none)")
    ap.add_argument("--corner-noise-px", type=float, default=0.025)
    ap.add_argument("--geometry-first-seed", type=int, default=1001)
    args = ap.parse_args(argv if argv is not None else [])
    real = real_calibrations(args.shared_data)
    if not real:
        print(f"no real sets under {args.shared_data}: cannot measure the real range")
        return 1
    print("real calibrations (opticnav, X-junction corners):")
    for label, rms in real:
        print(f"  {label:<38} RMS {rms:.3f} px")
    lo, hi = min(r for _, r in real), max(r for _, r in real)
    print(f"  real range: {lo:.3f} - {hi:.3f} px")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_conditions_") as tmp:
        for seed in args.seeds:
            for cond in ("ideal", "realistic"):
                root = Path(tmp) / f"{cond}_s{seed}"
                t0 = time.perf_counter()
                make_markers_phantom(root, seed=seed, options=markers_options(
                    cond, n_frames=1, calib_views=args.views, workers=args.workers))
                rows.append((seed, cond, phantom_calibration(root)))
                print(f"seed {seed} {cond}: rendered and calibrated in "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)
    if rows:
        print(f"\n{'seed':>5} {'conditions':>10} {'left px':>8} {'right px':>9} {'rig px':>7} "
              f"{'focal err %':>12} {'pp err px':>10} {'baseline %':>11} {'tri RMS mm':>11}")
    for seed, cond, r in rows:
        print(f"{seed:>5} {cond:>10} {r['rms']['left']:>8.3f} {r['rms']['right']:>9.3f} "
              f"{r['rms']['rig']:>7.3f} {r['focal_err_pct']:>12.3f} {r['pp_err_px']:>10.2f} "
              f"{r['baseline_err_pct']:>+11.3f} {r['tri_rms_mm']:>11.3f}")
    if args.geometry_seeds:
        print(f"\nwithout images, {args.geometry_seeds} seeds, corner noise "
              f"{args.corner_noise_px} px: rig RMS px (min / median / max), worst focal error")
        bowl_only = {"board_waviness_mm": 0.0}
        for cond, known, measured, cockle, fields, label in (
                ("ideal", False, False, True, {}, "nominal board"),
                ("realistic", False, True, True, bowl_only, "no cockle, measured print"),
                ("realistic", False, False, True, {}, "nominal board"),
                ("realistic", False, True, True, {}, "measured print"),
                ("realistic", False, True, True, {"estimate_print": False},
                 "measured, no print model"),
                ("realistic", False, True, False, {}, "measured, bowl model alone"),
                ("realistic", True, False, True, {}, "bowl and scale known")):
            res = [geometry_calibration(args.geometry_first_seed + k, cond,
                                        noise_px=args.corner_noise_px, views=args.views,
                                        board_known=known, print_measured=measured,
                                        cockle=cockle, **fields)
                   for k in range(args.geometry_seeds)]
            rig = np.array([r["rms"]["rig"] for r in res])
            tri = np.array([r["tri_rms_mm"] for r in res])
            tri_text = ("" if known else f"   tri RMS at 600 mm {tri.min():.3f} - "
                        f"{tri.max():.3f} mm")
            print(f"  {cond + ', ' + label:<40} {rig.min():.3f} / {np.median(rig):.3f} / "
                  f"{rig.max():.3f}   focal {max(r['focal_err_pct'] for r in res):.4f} %"
                  f"   pp {max(r['pp_err_px'] for r in res):.2f} px" + tri_text)
    if not rows:
        return 0
    inside = all(lo <= v <= hi for _, cond, r in rows if cond == "realistic"
                 for v in r["rms"].values())
    print(f"  realistic RMS inside the real range {lo:.3f}-{hi:.3f} px on every seed and "
          f"camera: {inside} -> {'PASS' if inside else 'MISSED'}")
    return 0 if inside else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
