"""Benchmark: calibration over phantom seeds: corners, and conditions (ideal, warped, realistic).

Run from the repository root: ``python -m benchmarks.bench_calibration [--part corners |
conditions] [--seeds 101 102 ...] [--condition-seeds 41 42] [--keep DIR]``.

**Corners** (``--part corners``). Each seed renders the markers phantom's calibration
recording (1920 x 1080, 20 chessboard views, ~50 s on 2 cores) into a temporary folder.
Its chessboard is then detected three ways, side by side on the same images:
``findChessboardCorners`` + ``cv2.cornerSubPix`` (``subpix``), OpenCV's accurate
detector ``findChessboardCornersSB`` with ``CALIB_CB_ACCURACY`` (``sb``), and
``findChessboardCorners`` + the X-junction fit (``xfit``, opticnav's default). For
each the table gives the corner error against the exact
projections of the board (px), the detection time per image, and, after
``calibrate_rig``, the calibrated rig's focal error and its triangulation error of
exact projections of points over 160 x 120 mm at 550-650 mm
(``rig_triangulation_error``: what a perfect detector gets with that rig).
Targets: with the X-junction fit, triangulation RMS <= 0.10 mm on every seed (the
tracking criterion is 0.15 mm, detector included); its corner RMS below both
OpenCV variants' on every seed; its detection time <= 0.25x that of OpenCV's
accurate detector (``sb``). Its time against plain ``cornerSubPix`` is printed
too (measured 3.0x: the fit adds ~35 ms per 1080p image on 2 cores).

**Conditions** (``--part conditions``; issue 12's acceptance). Per seed (41, 42: never
used for tuning) three phantoms of a 30 mm marker on the inclined circle at 600 mm
(30 fps, 30 frames) and 20 board views: ``ideal``; ``warp+rs`` (ideal, but the board
bent into a 0.5 mm bowl and a 10 ms rolling-shutter readout); ``realistic`` (the
preset: MJPEG 80, Bayer + demosaicing + a 2.2 tone curve, auto-exposure, defocus, a
10 ms readout, the board bent 0.5 mm, cockled, printed 0.1 % large with a 0.065 mm
placement error). Each is calibrated by opticnav four ways: ``own`` (the default: warp,
cockle and print error estimated, the print's measured square size given, as a user
must), ``no print`` (without the print error's model), ``flat`` (the board taken as
flat) and ``nominal`` (the unmeasured print, 25 mm); ``pred`` is the report's
triangulation uncertainty at 600 mm; the rig gets the sensor's row time, and the marker is
tracked offline at the frames' times and compared with the truth with no alignment
(RMSE, max, rotation median). ``true rig`` tracks with the phantom's rig (the
tracker's share), ``no RS`` with opticnav's rig but the rolling shutter left
uncompensated. Targets: every variant RMSE <= 0.15 mm, found >= 99 %; ``warp+rs``
focal error <= 0.02 % and RMSE <= 0.10 mm; ``realistic`` rotation median <= 0.2
degrees and the calibration RMS inside the range of real calibrations, measured in
the same run by opticnav on ``../shared/data`` (``bench_conditions.real_calibrations``:
OpenCV's stereo sample, mono and stereo, and the ChArUco photos).
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.bench_conditions import SHARED, geometry_calibration, real_calibrations
from opticnav.calib.boards import ChessboardSpec
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.detection import Detection, detect_chessboard, detect_recording
from opticnav.capture.reader import open_capture
from opticnav.evaluation.poses import PoseTrack, evaluate, read_poses, rig_triangulation_error
from opticnav.geometry.rig import load_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.poses_io import rows_from_results
from opticnav.markers.tracking import TrackingOptions, track_frames
from opticnav.phantom.markers import make_markers_phantom
from opticnav.phantom.markers_conditions import markers_options

SPEC = ChessboardSpec(9, 6, 25.0)
#: label -> (detect_chessboard method, refine)
VARIANTS = {"subpix": ("classic", "opencv"), "sb": ("sb", "opencv"), "xfit": ("classic", "xfit")}


def _points_600() -> np.ndarray:
    x, y, z = np.meshgrid(np.linspace(-80, 80, 9), np.linspace(-60, 60, 7), [550, 600, 650])
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def _board_poses(root: Path) -> list[tuple[int, Rigid3]]:
    with open(root / "gt" / "calib_poses.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [(int(r["frame"]), Rigid3.from_rodrigues(
        [float(r[k]) for k in ("rx", "ry", "rz")],
        [float(r[k]) for k in ("x_mm", "y_mm", "z_mm")])) for r in rows]


def _board_truth(root: Path) -> tuple[np.ndarray, float]:
    """The board's corners as printed (mm) and its print scale (1 without board_true.json)."""
    path = root / "gt" / "board_true.json"
    if not path.is_file():
        return SPEC.object_points(), 1.0
    b = json.loads(path.read_text())
    return np.array(b["object_points_mm"]), b["printed_square_mm"] / b["nominal"]["square_mm"]


def run_seed(root: Path) -> dict:
    """Corner errors against the truth and the calibrated rig, per detector (the print's
    measured size given to the calibration)."""
    true = load_rig(root / "gt" / "rig_true.yaml")
    poses = _board_poses(root)
    obj, scale = _board_truth(root)
    images = {c: [cv2.imread(str(root / "calib" / "frames" / f"{i:06d}" / f"{c}.png"),
                             cv2.IMREAD_GRAYSCALE) for i, _ in poses] for c in true.names}
    out = {}
    for label, (method, refine) in VARIANTS.items():
        views, errs, secs = {}, [], 0.0
        for c in true.names:
            dets = []
            for (_, world_from_board), img in zip(poses, images[c]):
                t0 = time.perf_counter()
                d = detect_chessboard(img, SPEC, method=method, refine=refine)
                secs += time.perf_counter() - t0
                dets.append(d)
                if d is None:
                    continue
                truth = true[c].project(world_from_board.apply(obj))
                p = d.image_points
                if np.linalg.norm(p[0] - truth[0]) > np.linalg.norm(p[0] - truth[-1]):
                    truth = truth[::-1]
                errs.append(np.linalg.norm(p - truth, axis=1))
            views[c] = dets
        est, _ = calibrate_rig(_scaled(views, scale), options=CalibrationOptions(holdout_folds=0))
        e = rig_triangulation_error(est, true, _points_600(), a="left", b="right")
        err = np.concatenate(errs)
        out[label] = {
            "corner_median_px": float(np.median(err)),
            "corner_rms_px": float(np.sqrt(np.mean(err ** 2))),
            "detect_s": secs / sum(len(v) for v in images.values()),
            "focal_err_pct": max(abs(est[c].K[0, 0] / true[c].K[0, 0] - 1) * 100
                                 for c in true.names),
            "tri_rms_mm": float(np.sqrt(np.nanmean(e ** 2))),
        }
    return out


# -- conditions: ideal, a warped board with a rolling shutter, realistic -----------------

#: seeds of the conditions benchmark, never used for tuning (seed 7 was)
CONDITION_SEEDS = (41, 42)
#: variant -> (preset, fields over it): the circle at 30 fps
CONDITION_VARIANTS = {
    "ideal": ("ideal", {}),
    "warp+rs": ("ideal", {"board_warp_mm": 0.5, "line_time_us": 10000.0 / 1080}),
    "realistic": ("realistic", {}),
}


def _scaled(views: dict, scale: float) -> dict:
    """The detections with the object points of a board ``scale`` x the nominal one."""
    return {c: [None if d is None else Detection(d.image_points, d.object_points * scale,
                                                 d.ids, d.image_size, d.sharpness_px,
                                                 d.symmetric, d.xfit_share) for d in v]
            for c, v in views.items()}


def _track_rmse(rig, root: Path, marker_mm: float, fps: float) -> dict:
    cap = open_capture(root / "capture")
    opts = TrackingOptions(marker_length_mm=marker_mm, frame_rate_hz=fps)
    results = list(track_frames(rig, ((f.index, f.images) for f in cap.frames()), opts))
    rows = rows_from_results(results)
    tracked = {0: PoseTrack(np.array([r.frame for r in rows]),
                            np.array([r.world_from_marker.t for r in rows]),
                            np.array([r.world_from_marker.R for r in rows]))} if rows else {}
    [ev] = evaluate(tracked, read_poses(root / "gt" / "poses.csv"))
    return {"rmse_mm": ev.error_mm["rms"], "max_mm": ev.error_mm["max"],
            "rot_median_deg": ev.rotation_error_deg["median"],
            "detection_rate": ev.detection_rate}


def run_condition(root: Path) -> dict:
    """Calibrate and track one rendered phantom (opticnav's own calibration)."""
    ph = json.loads((root / "gt" / "phantom.json").read_text())
    o = ph["options"]
    board = json.loads((root / "gt" / "board_true.json").read_text())
    true = load_rig(root / "gt" / "rig_true.yaml")
    line_us = {n: true.line_time_us(n) for n in true.names if true.line_time_us(n)}
    # what the user gives: the measured print (the truth here) and the sensor's row time
    measured = board["printed_square_mm"] / board["nominal"]["square_mm"]
    views, _ = detect_recording(root / "calib", SPEC, "classic")
    out = {"warp_true_mm": board["warp_mm"], "print_scale": board["print_scale"]}
    rigs = {}
    for label, scale, warp, prt in (("own", measured, True, True),
                                    ("no print", measured, True, False),
                                    ("flat", measured, False, False),
                                    ("nominal", 1.0, True, True)):
        rig, rep = calibrate_rig(_scaled(views, scale), options=CalibrationOptions(
            estimate_warp=warp, estimate_print=prt, holdout_folds=0,
            uncertainty_distance_mm=600.0))
        unc = rep.pairs[0].triangulation_uncertainty
        tri = rig_triangulation_error(rig, true, _points_600(), a="left", b="right")
        rigs[label] = rig
        out[label] = {
            "rms_px": rep.rms_px,
            "focal_err_pct": max(abs(rig[c].K[0, 0] / true[c].K[0, 0] - 1) * 100
                                 for c in true.names),
            "pp_err_px": max(float(np.abs(rig[c].K[:2, 2] - true[c].K[:2, 2]).max())
                             for c in true.names),
            "baseline_err_mm": rig.baseline_mm("left", "right") - true.baseline_mm("left",
                                                                                   "right"),
            "warp_mm": None if rep.board_warp is None else rep.board_warp["depth_mm"],
            "tri_rms_mm": float(np.sqrt(np.nanmean(tri ** 2))),
            "pred_mm": float("nan") if unc is None else unc["rms_mm"]}
    fps, mm = o["fps"], o["marker_mm"]
    for label, rig in rigs.items():  # the user gives the sensor's row time too
        out[label].update(_track_rmse(rig.with_line_times(line_us), root, mm, fps))
    out["true_rig"] = _track_rmse(true, root, mm, fps)
    if line_us:  # the rolling shutter left uncompensated
        out["own_no_rs"] = _track_rmse(rigs["own"], root, mm, fps)
    return out


def conditions_benchmark(seeds, variants, *, frames: int, workers: int,
                         keep: Path | None, shared: Path = SHARED, corners: bool = True) -> bool:
    """Calibration and tracking accuracy under the phantom's conditions (module docstring)."""
    real = real_calibrations(shared)
    print("real calibrations (opticnav, as opticnav calibrate):")
    for label, rms in real:
        print(f"  {label:<38} RMS {rms:.3f} px")
    real_range = (min(r for _, r in real), max(r for _, r in real)) if real else None
    if real_range:
        print(f"  real range: {real_range[0]:.3f} - {real_range[1]:.3f} px")
    else:
        print(f"  no real sets under {shared}: the realistic RMS cannot be checked")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_cond_") as tmp:
        base = keep or Path(tmp)
        for seed in seeds:
            for v in variants:
                root = base / f"{v}-{seed}"
                t0 = time.perf_counter()
                if not (root / "gt" / "poses.csv").is_file():
                    preset, fields = CONDITION_VARIANTS[v]
                    make_markers_phantom(root, seed=seed, options=markers_options(
                        preset, trajectory="circle", n_frames=frames, calib_views=20,
                        workers=workers, **fields))
                r = run_condition(root)
                r["corners"] = run_seed(root) if corners else {}
                rows.append((seed, v, r))
                print(f"{v} seed {seed}: {time.perf_counter() - t0:.0f} s", flush=True)
    print("\ncalibration (own = board warp and print error estimated, measured print; no "
          "print = without the print's in-plane model; flat = board taken flat; nominal = "
          "the unmeasured print, 25 mm; pred = the report's uncertainty at 600 mm)")
    print(f"{'seed':>5} {'variant':>10} {'calib':>8} {'RMS px':>7} {'focal %':>8} "
          f"{'pp px':>6} {'base mm':>8} {'warp mm':>8} {'tri mm':>7} {'pred mm':>8} | "
          f"{'RMSE mm':>8} {'max mm':>7} {'rot med':>8} {'found':>6}")
    for seed, v, r in rows:
        for label in ("own", "no print", "flat", "nominal"):
            m = r[label]
            w = "-" if m["warp_mm"] is None else f"{m['warp_mm']:.3f}"
            print(f"{seed:>5} {v:>10} {label:>8} {m['rms_px']:>7.3f} {m['focal_err_pct']:>8.4f} "
                  f"{m['pp_err_px']:>6.2f} {m['baseline_err_mm']:>+8.3f} {w:>8} "
                  f"{m['tri_rms_mm']:>7.3f} {m['pred_mm']:>8.3f} | {m['rmse_mm']:>8.3f} "
                  f"{m['max_mm']:>7.3f} {m['rot_median_deg']:>8.3f} {m['detection_rate']:>6.2f}")
        t = r["true_rig"]
        print(f"{seed:>5} {v:>10} {'true rig':>8} {'':>67} | {t['rmse_mm']:>8.3f} "
              f"{t['max_mm']:>7.3f} {t['rot_median_deg']:>8.3f} {t['detection_rate']:>6.2f}")
        if "own_no_rs" in r:
            t = r["own_no_rs"]
            print(f"{seed:>5} {v:>10} {'no RS':>8} {'':>67} | {t['rmse_mm']:>8.3f} "
                  f"{t['max_mm']:>7.3f} {t['rot_median_deg']:>8.3f} {t['detection_rate']:>6.2f}")
    print("\ncorners against the truth (px), and the rig each detector's corners calibrate")
    print(f"{'seed':>5} {'variant':>10} {'corners':>7} {'median px':>10} {'RMS px':>8} "
          f"{'focal %':>8} {'tri mm':>7}")
    for seed, v, r in rows:
        for label, m in r["corners"].items():
            print(f"{seed:>5} {v:>10} {label:>7} {m['corner_median_px']:>10.4f} "
                  f"{m['corner_rms_px']:>8.4f} {m['focal_err_pct']:>8.4f} "
                  f"{m['tri_rms_mm']:>7.4f}")
    ok = True
    for seed, v, r in rows:
        own = r["own"]
        checks = {"RMSE <= 0.15 mm": own["rmse_mm"] <= 0.15,
                  "found >= 99 %": own["detection_rate"] >= 0.99}
        if v == "warp+rs":
            checks["focal <= 0.02 %"] = own["focal_err_pct"] <= 0.02
            checks["RMSE <= 0.1 mm (10 ms readout)"] = own["rmse_mm"] <= 0.10
        if v == "realistic":
            checks["rotation median <= 0.2 deg"] = own["rot_median_deg"] <= 0.2
            lo, hi = real_range or (np.nan, np.nan)
            checks[f"RMS in the real range {lo:.3f}-{hi:.3f} px"] = lo <= own["rms_px"] <= hi
        missed = [k for k, good in checks.items() if not good]
        ok &= not missed
        print(f"  {v} seed {seed}: " + ("PASS" if not missed else f"MISSED {missed}"))
    return ok


def corners_benchmark(seeds, workers) -> bool:
    """The X-junction fit against OpenCV's corners (module docstring, first part)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_calib_") as tmp:
        detect_chessboard(np.zeros((64, 64), np.uint8), SPEC)  # import / compile outside
        for seed in seeds:
            root = Path(tmp) / f"s{seed}"
            t0 = time.perf_counter()
            make_markers_phantom(root, seed=seed, n_frames=1, calib_views=20,
                                 workers=workers)
            r = run_seed(root)
            rows.append((seed, r))
            print(f"seed {seed} (rendered and measured in {time.perf_counter() - t0:.0f} s)",
                  flush=True)
    print(f"\n{'seed':>6} {'corners':>7} {'corner median px':>17} {'corner RMS px':>14} "
          f"{'detect s/img':>13} {'focal err %':>12} {'tri RMS mm':>11}")
    for seed, r in rows:
        for label in VARIANTS:
            m = r[label]
            print(f"{seed:>6} {label:>7} {m['corner_median_px']:>17.4f} "
                  f"{m['corner_rms_px']:>14.4f} {m['detect_s']:>13.3f} "
                  f"{m['focal_err_pct']:>12.4f} {m['tri_rms_mm']:>11.4f}")
    worst = max(r["xfit"]["tri_rms_mm"] for _, r in rows)
    best_corners = all(r["xfit"]["corner_rms_px"] < min(r["subpix"]["corner_rms_px"],
                                                        r["sb"]["corner_rms_px"]) for _, r in rows)

    def ratio(a, b):
        return sum(r[a]["detect_s"] for _, r in rows) / sum(r[b]["detect_s"] for _, r in rows)

    ok = worst <= 0.10 and best_corners and ratio("xfit", "sb") <= 0.25
    print(f"  X-junction fit: worst triangulation RMS {worst:.4f} mm (target <= 0.10); "
          f"cornerSubPix: {max(r['subpix']['tri_rms_mm'] for _, r in rows):.4f} mm, "
          f"SB: {max(r['sb']['tri_rms_mm'] for _, r in rows):.4f} mm")
    print(f"  corner RMS below both OpenCV variants' on every seed: {best_corners}")
    print(f"  detection time: xfit / sb = {ratio('xfit', 'sb'):.2f}x (target <= 0.25), "
          f"xfit / subpix = {ratio('xfit', 'subpix'):.2f}x -> {'PASS' if ok else 'MISSED'}")
    return ok


#: the seeds the realistic board (its print error) and the print model were tuned on
TUNING_SEEDS = (1001, 1002, 1003, 1004)
#: capture designs of the geometry part: label -> (views, largest tilt in degrees or None
#: for the phantom's 42)
DESIGNS = {"20 views": (20, None), "60 views": (60, None), "20, 60 deg": (20, 60.0)}


def geometry_benchmark(seeds, *, noise_px: float, designs) -> bool:
    """Ideal next to realistic without rendering: exact projections (+ noise) of each seed's
    printed board in its calibration views (``bench_conditions.geometry_calibration``: the
    print's measured size given), calibrated by opticnav with the print model (``own``) and
    without (``no print``), per capture design. ``tri`` is the triangulation RMS of the
    calibrated rig at 550-650 mm (the marker's RMSE with a perfect detector, no alignment),
    ``pred`` the report's own uncertainty there (1 sigma)."""
    print(f"\nwithout images: corner noise {noise_px} px, the print's size measured; seeds "
          f"{list(TUNING_SEEDS)} tuned on, the others not")
    print(f"{'seed':>5} {'conditions':>10} {'design':>11} {'model':>9} {'RMS px':>7} "
          f"{'focal %':>8} {'pp px':>6} {'tri mm':>7} {'pred mm':>8}")
    worst = {}
    for seed in seeds:
        for cond in ("ideal", "realistic"):
            for design in designs:
                views, tilt = DESIGNS[design]
                for model, ep in (("own", True), ("no print", False)):
                    if cond == "ideal" and not ep:
                        continue
                    r = geometry_calibration(seed, cond, noise_px=noise_px, views=views,
                                             board_known=False, print_measured=True,
                                             estimate_print=ep, max_tilt_deg=tilt)
                    tag = "" if seed not in TUNING_SEEDS else " (tuned)"
                    print(f"{seed:>5} {cond:>10} {design:>11} {model:>9} {r['rms']['rig']:>7.3f} "
                          f"{r['focal_err_pct']:>8.4f} {r['pp_err_px']:>6.2f} "
                          f"{r['tri_rms_mm']:>7.3f} {r['pred_mm']:>8.3f}{tag}", flush=True)
                    if seed not in TUNING_SEEDS:
                        k = (cond, design, model)
                        worst[k] = max(worst.get(k, 0.0), r["tri_rms_mm"])
    for (cond, design, model), w in worst.items():
        print(f"  untuned seeds, {cond}, {design}, {model}: worst tri RMS {w:.3f} mm")
    own = [w for (c, d, m), w in worst.items() if c == "realistic" and m == "own"
           and d == "20 views"]
    ok = bool(own) and max(own) <= 0.15
    print(f"  realistic, own calibration, 20 views: tri RMS <= 0.15 mm on the untuned seeds "
          f"-> {'PASS' if ok else 'MISSED'}")
    return ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("all", "corners", "conditions", "geometry"),
                    default="all")
    ap.add_argument("--geometry-seeds", type=int, nargs="+",
                    default=[*TUNING_SEEDS, 1005, 1006, 1007, 1008, 3105, 1009, 1010],
                    help="seeds of the geometry part (no rendering)")
    ap.add_argument("--designs", nargs="+", choices=list(DESIGNS), default=list(DESIGNS))
    ap.add_argument("--corner-noise-px", type=float, default=0.025)
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104],
                    help="seeds of the corner benchmark")
    ap.add_argument("--condition-seeds", type=int, nargs="+", default=list(CONDITION_SEEDS),
                    help="seeds of the conditions benchmark")
    ap.add_argument("--variants", nargs="+", choices=list(CONDITION_VARIANTS),
                    default=list(CONDITION_VARIANTS))
    ap.add_argument("--frames", type=int, default=30, help="tracked frames (30 fps)")
    ap.add_argument("--keep", type=Path, help="render the phantoms into this folder and keep "
                    "them (a rendered variant is reused)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-corners", action="store_true",
                    help="conditions: skip the per-detector corner table (3 detectors)")
    args = ap.parse_args(argv if argv is not None else [])
    ok = True
    if args.part in ("all", "corners"):
        ok &= corners_benchmark(args.seeds, args.workers)
    if args.part in ("all", "geometry"):
        ok &= geometry_benchmark(args.geometry_seeds, noise_px=args.corner_noise_px,
                                 designs=args.designs)
    if args.part in ("all", "conditions"):
        ok &= conditions_benchmark(args.condition_seeds, args.variants, frames=args.frames,
                                   workers=args.workers, keep=args.keep,
                                   corners=not args.no_corners)
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
