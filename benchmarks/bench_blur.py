"""Benchmark: blur rejection on endoscope-like images made from real photographs (issue 10.3).

Run from the repository root: ``python -m benchmarks.bench_blur``.

A laparoscope films a 3 mm chessboard at 1920 x 1080 through soft optics: its edges are
5-8 px wide, so a fixed edge-width limit (the former 4.0 px) rejected every view and
the calibration failed. Here such images are made from real photographs that the unit
tests (``tests/calib/test_blur.py``: the stereo sample's *left* views 0-7 and 9 at 2.25x,
Gaussian sigma 3 and 6 px) did not use:

* ``stereo right``: all 13 *right* views of OpenCV's stereo sample (640 x 480),
  upscaled 2.25x into a black-sided 1920 x 1080 frame, blurred by a Gaussian of sigma
  ``s`` = 0 (upscaled only), 2 and 4 px; in the ``+motion`` sets two views (1 and 7)
  are smeared on top by a 31 px horizontal motion kernel (blurred relative to the others).
* ``charuco``: OpenCV's ChArUco tutorial photos upscaled to 1080 rows (2.7x) and blurred
  by sigma 2.5 px.

Per set: views found, edge width (px) and edge width over square size (min-max), how
many views the former fixed 4 px rule would reject, which views the relative rule
rejects (and the warnings), and the calibration against the calibration of the
original images (scaled to the new size): RMS / scale against the native RMS, focal
error in % and in sigmas, principal point error in sigmas. ``--strict-blur`` is run
too, with the default limits (what the user asks for when they want views dropped).

Targets: no set rejected in full; the smeared views that are found, and only they,
rejected in the ``+motion`` sets; focal and principal point within 3 sigma of the scaled native
calibration.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from benchmarks.bench_conditions import SHARED
from opticnav.calib.boards import parse_board_spec
from opticnav.calib.calibration import CalibrationOptions, calibrate_rig
from opticnav.calib.detection import detect_board
from opticnav.errors import InputError

FAST = CalibrationOptions(holdout_folds=0)
STRICT = CalibrationOptions(holdout_folds=0, strict_blur=True)
OLD_LIMIT_PX = 4.0  # the former fixed edge-width limit
MOTION_VIEWS = (1, 7)


def _endoscope(gray: np.ndarray, scale: float, sigma_px: float, width: int = 1920) -> np.ndarray:
    h, w = gray.shape
    size = (round(w * scale), round(h * scale))
    big = cv2.resize(gray, size, interpolation=cv2.INTER_CUBIC)
    out = np.zeros((size[1], max(width, size[0])), np.uint8)
    dx = (out.shape[1] - size[0]) // 2
    out[:, dx:dx + size[0]] = big
    return cv2.GaussianBlur(out, (0, 0), sigma_px) if sigma_px else out


def _smear(gray: np.ndarray, length_px: int = 31) -> np.ndarray:
    k = np.zeros((1, length_px), np.float32)
    k[:] = 1.0 / length_px
    return cv2.filter2D(gray, -1, k, borderType=cv2.BORDER_REPLICATE)


def _dx(gray: np.ndarray, scale: float, width: int = 1920) -> float:
    return float(max(0, (width - round(gray.shape[1] * scale)) // 2))


def _scaled_K(K: np.ndarray, s: float, dx: float) -> np.ndarray:
    K2 = np.array(K, float)
    K2[:2, :2] *= s
    K2[:2, 2] = (K2[:2, 2] + 0.5) * s - 0.5
    K2[0, 2] += dx
    return K2


def measure_set(label, images, spec, native, scale, dx, expected_rejected) -> dict:
    dets = [detect_board(g, spec) for g in images]
    found = [d for d in dets if d is not None]
    out = {"label": label, "n": len(images), "found": len(found)}
    edge = np.array([d.sharpness_px for d in found])
    out["old_rejected"] = int(np.sum(edge > OLD_LIMIT_PX))
    out["edge_px"] = (float(np.nanmin(edge)), float(np.nanmax(edge)))
    try:
        _, rep = calibrate_rig({"c": dets}, options=FAST)
    except InputError as e:
        out["error"] = str(e)
        return out
    c = rep.camera("c")
    frac = np.array([v for v in c.edge_width_frac.values() if np.isfinite(v)])
    out["frac"] = (float(frac.min()), float(frac.max()))
    out["rejected"] = list(c.rejected_blur)
    out["used"] = c.n_used
    out["warnings"] = [w for w in rep.warnings if "blur" in w]
    K, Kt = np.asarray(c.K), _scaled_K(native.K, scale, dx)
    out["rms_ratio"] = c.rms_px / scale / native.rms_px
    out["rms_px"] = c.rms_px
    out["fx_err_pct"] = 100 * (K[0, 0] / Kt[0, 0] - 1)
    out["fx_sigma"] = abs(K[0, 0] - Kt[0, 0]) / c.std["fx"]
    out["pp_sigma"] = max(abs(K[0, 2] - Kt[0, 2]) / c.std["cx"],
                          abs(K[1, 2] - Kt[1, 2]) / c.std["cy"])
    # a smeared view that is not even found cannot be rejected
    expected = sorted(i for i in expected_rejected if dets[i] is not None)
    out["expected_ok"] = sorted(out["rejected"]) == expected
    try:
        _, srep = calibrate_rig({"c": dets}, options=STRICT)
        out["strict"] = f"calibrated with {srep.camera('c').n_used} views"
    except InputError as e:
        out["strict"] = "InputError: " + str(e)[:90]
    return out


def _originals(files, spec):
    """The photographs (grey) and the calibration of the originals."""
    originals = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    native = calibrate_rig({"c": [detect_board(g, spec) for g in originals]},
                           options=FAST)[1].camera("c")
    return originals, native


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared-data", type=Path, default=SHARED)
    args = ap.parse_args(argv if argv is not None else [])
    rows = []
    stereo = args.shared_data / "opencv_stereo_chessboard_9x6"
    if stereo.is_dir():
        spec = parse_board_spec("chessboard:9x6:25")
        originals, native = _originals(sorted(stereo.glob("right*.jpg")), spec)
        s = 2.25
        dx = _dx(originals[0], s)
        for sigma in (0.0, 2.0, 4.0):
            ims = [_endoscope(g, s, sigma) for g in originals]
            rows.append(measure_set(f"stereo right, sigma {sigma:g}", ims, spec, native, s,
                                    dx, []))
            ims = [_smear(im) if i in MOTION_VIEWS else im for i, im in enumerate(ims)]
            rows.append(measure_set(f"stereo right, sigma {sigma:g} +motion", ims, spec,
                                    native, s, dx, list(MOTION_VIEWS)))
    charuco = args.shared_data / "opencv_aruco_charuco_tutorial" / "charuco_calibration"
    if charuco.is_dir():
        spec = parse_board_spec("charuco:5x7:40:20:DICT_6X6_250")
        originals, native = _originals(sorted(charuco.glob("img_*.jpg")), spec)
        s = 1080 / originals[0].shape[0]
        ims = [_endoscope(g, s, 2.5, width=0) for g in originals]
        rows.append(measure_set(f"charuco x{s:.2f}, sigma 2.5", ims, spec, native, s, 0.0, []))
    if not rows:
        print(f"no real sets under {args.shared_data}")
        return 1
    print(f"{'set':<34} {'found':>6} {'edge px':>11} {'edge/square':>12} {'4px rule':>9} "
          f"{'rejected':>9} {'RMS/s vs native':>16} {'fx err %':>9} {'fx sig':>7} "
          f"{'pp sig':>7}")
    ok = True
    for r in rows:
        if "error" in r:
            print(f"{r['label']:<34} {r['found']:>3}/{r['n']:<2} FAILED: {r['error']}")
            ok = False
            continue
        good = (r["used"] > 0 and r["expected_ok"] and r["fx_sigma"] <= 3
                and r["pp_sigma"] <= 3)
        ok &= good
        print(f"{r['label']:<34} {r['found']:>3}/{r['n']:<2} "
              f"{r['edge_px'][0]:>5.1f}-{r['edge_px'][1]:<5.1f} "
              f"{r['frac'][0]:>6.3f}-{r['frac'][1]:<5.3f} {r['old_rejected']:>5}/{r['found']:<3} "
              f"{str(r['rejected']):>9} {r['rms_ratio']:>16.2f} {r['fx_err_pct']:>+9.3f} "
              f"{r['fx_sigma']:>7.1f} {r['pp_sigma']:>7.1f}  {'ok' if good else 'MISSED'}")
        for w in r["warnings"]:
            print(f"    warning: {w[:150]}")
        print(f"    --strict-blur: {r['strict']}")
    print("no set rejected in full, the smeared views found rejected, intrinsics within 3 sigma "
          f"of the native calibration: {'PASS' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
