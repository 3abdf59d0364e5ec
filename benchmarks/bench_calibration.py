"""Benchmark: stereo calibration over phantom seeds, X-junction fit vs OpenCV's corners.

Run from the repository root: ``python -m benchmarks.bench_calibration [--seeds 101 102 ...]``.
Each seed renders the markers phantom's calibration recording (1920 x 1080, 20
chessboard views, ~50 s on 2 cores) into a temporary folder. Its chessboard is then
detected three ways, side by side on the same images: ``findChessboardCorners`` +
``cv2.cornerSubPix`` (``subpix``), OpenCV's accurate detector
``findChessboardCornersSB`` with ``CALIB_CB_ACCURACY`` (``sb``), and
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
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from opticnav.calib.boards import ChessboardSpec
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.detection import detect_chessboard
from opticnav.evaluation.poses import rig_triangulation_error
from opticnav.geometry.rig import load_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.phantom.markers import make_markers_phantom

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


def run_seed(root: Path) -> dict:
    true = load_rig(root / "gt" / "rig_true.yaml")
    poses = _board_poses(root)
    obj = SPEC.object_points()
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
        est, _ = calibrate_rig(views, options=CalibrationOptions(holdout_folds=0))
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv if argv is not None else [])
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_calib_") as tmp:
        detect_chessboard(np.zeros((64, 64), np.uint8), SPEC)  # import / compile outside
        for seed in args.seeds:
            root = Path(tmp) / f"s{seed}"
            t0 = time.perf_counter()
            make_markers_phantom(root, seed=seed, n_frames=1, calib_views=20,
                                 workers=args.workers)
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
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
