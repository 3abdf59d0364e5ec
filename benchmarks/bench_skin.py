"""Benchmark: the markerless pipeline on one 4-camera 2592x1920 phantom frame.

``python -m benchmarks.bench_skin [--seed N] [--texture pores|noise] [--capture DIR]
[--repeats R]``. The frame is a full-size skin phantom (default: the 'pores' texture, seed
11), or ``--capture``.

1. Whole processes, as a user times them: ``opticnav skin CAPTURE --detector surf`` against
   a plain script that reads the same four PNGs with ``cv2.imread`` and calls OpenCV SIFT's
   ``detectAndCompute`` on each, the two run alternately ``repeats`` times in the same run
   (after one warm-up run of each: numba's on-disk cache and the page cache, as a user's
   second run); the ratio of the medians is printed. Target <= 0.5. Interpreter start-up,
   imports, numba's cache load, reading the PNGs and writing features.csv and summary.json
   are all included.
2. In one process, side by side: the SURF pipeline (undistort + CLAHE, detect, describe,
   match over the six pairs with the other cameras' check, triangulate, MSAC, area) and the
   MSER pipeline, against SIFT ``detectAndCompute`` on the same four images (best of
   ``repeats`` after a warm-up), with the per-stage table. Targets: SURF <= 0.5x SIFT's
   time, MSER <= 1.0x.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.bench_cli import _time as time_process
from opticnav.capture.reader import open_capture
from opticnav.phantom.skin import SkinPhantomOptions, make_skin_phantom
from opticnav.skin.pipeline import SkinOptions, process_frame

TARGETS = {"surf": 0.5, "mser": 1.0}
WHOLE_TARGET = 0.5

PLAIN_SIFT = """
import sys
from pathlib import Path
import cv2
sift = cv2.SIFT_create()
n = 0
for p in sorted(Path(sys.argv[1], "frames", "000000").glob("*.png")):
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    kp, desc = sift.detectAndCompute(img, None)
    n += len(kp)
print(n)
"""


def _best(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def whole_process(capture_dir: Path, repeats: int) -> bool:
    with tempfile.TemporaryDirectory(prefix="bench_skin_") as tmp:
        ours = [sys.executable, "-m", "opticnav", "skin", str(capture_dir), "--detector",
                "surf", "--out", str(Path(tmp) / "out"), "--quiet"]
        plain = [sys.executable, "-c", PLAIN_SIFT, str(capture_dir)]
        time_process(ours)
        time_process(plain)
        t_ours, t_plain = [], []
        for _ in range(repeats):
            t_ours.append(time_process(ours))
            t_plain.append(time_process(plain))
        load = os.getloadavg()
    mo, mp = statistics.median(t_ours), statistics.median(t_plain)
    ratio = mo / mp
    ok = ratio <= WHOLE_TARGET
    print(f"whole processes: opticnav skin --detector surf {mo:.2f} s; plain imread + SIFT "
          f"detectAndCompute script {mp:.2f} s (medians of {repeats}, alternating; rounds: "
          + ", ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(t_ours, t_plain)) + ")")
    print(f"  ratio = {ratio:.2f}x (target <= {WHOLE_TARGET}) -> {'PASS' if ok else 'MISSED'}; "
          f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min, "
          f"{os.cpu_count()} CPUs)")
    return ok


def in_process(capture_dir: Path, repeat: int) -> int:
    cap = open_capture(capture_dir)
    images = {c: cap.read(cap.frame_ids[0], c) for c in cap.cameras}
    sift = cv2.SIFT_create()
    t_sift, kp = _best(lambda: [sift.detectAndCompute(im, None) for im in images.values()],
                       repeat)
    print(f"\nin one process (load average {os.getloadavg()[0]:.1f}): OpenCV SIFT "
          f"detectAndCompute, 4 images: {t_sift:.3f} s "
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
              f"{np.mean(list(r.n_keypoints.values())):.0f} keypoints per camera, "
              f"{r.n_matches} matches, {r.n_inliers} inliers, {r.area_cm2:.0f} cm2, "
              f"{r.features_per_cm2:.2f} features/cm2")
        print(f"  {'stage':<14}{'s':>8}")
        for stage, s in fr.timings_s.items():
            print(f"  {stage:<14}{s:8.3f}")
    return failed


def run(capture_dir: Path, repeats: int) -> int:
    ok = whole_process(capture_dir, repeats)
    failed = in_process(capture_dir, repeats)
    return 0 if ok and not failed else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--texture", choices=("pores", "noise"), default="pores")
    ap.add_argument("--capture", type=Path, default=None, help="use this capture instead")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args([] if argv is None else argv)
    if a.capture is not None:
        return run(a.capture, a.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "skin"
        t0 = time.perf_counter()
        make_skin_phantom(out, seed=a.seed, options=SkinPhantomOptions(texture=a.texture,
                                                                       workers=2))
        print(f"rendered a full-size 4-camera phantom ({a.texture}, seed {a.seed}) in "
              f"{time.perf_counter() - t0:.1f} s")
        return run(out / "capture", a.repeats)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
