"""Benchmark: the whole markerless pipeline on one 4-camera 2592x1920 phantom frame.

``python -m benchmarks.bench_skin [--seed N] [--capture DIR]``. Measured side by side in
the same process: the SURF pipeline (undistort + CLAHE, detect, describe, match over the
six pairs, triangulate, MSAC, area) and the MSER pipeline, against OpenCV SIFT
``detectAndCompute`` on the same four images. Targets: SURF pipeline <= 0.5x SIFT's
time, MSER pipeline <= 1.0x. Times are the best of ``--repeat`` runs after a warm-up
(numba kernels loaded, undistortion maps cached). Prints the per-stage table.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from opticnav.capture.reader import open_capture
from opticnav.phantom.skin import SkinPhantomOptions, make_skin_phantom
from opticnav.skin.pipeline import SkinOptions, process_frame

TARGETS = {"surf": 0.5, "mser": 1.0}


def _best(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def run(capture_dir: Path, repeat: int) -> int:
    cap = open_capture(capture_dir)
    images = {c: cap.read(cap.frame_ids[0], c) for c in cap.cameras}
    sift = cv2.SIFT_create()
    t_sift, kp = _best(lambda: [sift.detectAndCompute(im, None) for im in images.values()],
                       repeat)
    print(f"OpenCV SIFT detectAndCompute, 4 images: {t_sift:.3f} s "
          f"({sum(len(k[0]) for k in kp)} keypoints)")
    failed = 0
    for det in ("surf", "mser"):
        opts = SkinOptions(detectors=(det,))
        process_frame(cap.rig, images, options=opts, rng=np.random.default_rng(0))  # warm-up
        t, fr = _best(lambda opts=opts: process_frame(cap.rig, images, options=opts,
                                                      rng=np.random.default_rng(0)), repeat)
        r = fr.detectors[det]
        ratio = t / t_sift
        ok = ratio <= TARGETS[det]
        failed += not ok
        print(f"\n{det.upper()} pipeline: {t:.3f} s = {ratio:.2f}x SIFT "
              f"(target <= {TARGETS[det]}x: {'PASS' if ok else 'MISSED'}); "
              f"{r.n_matches} matches, {r.n_inliers} inliers, {r.area_cm2:.0f} cm2")
        print(f"  {'stage':<14}{'s':>8}")
        for stage, s in fr.timings_s.items():
            print(f"  {stage:<14}{s:8.3f}")
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--capture", type=Path, default=None, help="use this capture instead")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args([] if argv is None else argv)
    if a.capture is not None:
        return run(a.capture, a.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "skin"
        t0 = time.perf_counter()
        make_skin_phantom(out, seed=a.seed, options=SkinPhantomOptions(workers=2))
        print(f"rendered a full-size 4-camera phantom in {time.perf_counter() - t0:.1f} s")
        return run(out / "capture", a.repeat)


if __name__ == "__main__":
    raise SystemExit(main())
