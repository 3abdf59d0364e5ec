"""Benchmark: whole processes, as a user times them.

Run from the repository root: ``python -m benchmarks.bench_cli [--frames N] [--repeats R]``.

1. ``opticnav --version`` and ``opticnav --help``: wall time of the process (target
   <= 0.3 s each: the parser reads the commands' docstrings from source and imports only
   the command that runs).
2. ``opticnav markers CAPTURE`` on a stereo 1080p capture of N frames (default 150; the
   synthetic sequence of ``bench_tracking`` written as PNG frame folders) against a plain
   script that reads the same PNGs with ``cv2.imread`` and calls ``detectMarkers`` on each,
   the two run alternately ``repeats`` times in the same run; the ratio of the medians is
   printed (target <= 0.7). Both are whole processes: interpreter start-up, imports and (for
   opticnav) numba's cache load are included. opticnav decodes the PNGs on a thread pool
   while it tracks.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from benchmarks.bench_tracking import synthetic_frames, synthetic_rig
from opticnav.geometry.rig import save_rig

PLAIN = """
import sys
from pathlib import Path
import cv2
det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                              cv2.aruco.DetectorParameters(), cv2.aruco.RefineParameters())
n = 0
for d in sorted(Path(sys.argv[1], "frames").iterdir()):
    for cam in ("left", "right"):
        img = cv2.imread(str(d / f"{cam}.png"), cv2.IMREAD_GRAYSCALE)
        corners, ids, _ = det.detectMarkers(img)
        n += ids is not None
print(n)
"""


def _time(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {r.stderr[-2000:]}")
    return dt


def write_capture(root: Path, n: int) -> Path:
    rig = synthetic_rig()
    frames, _ = synthetic_frames(rig, n)
    save_rig(rig, root / "rig.yaml")
    for index, images in frames:
        d = root / "frames" / f"{index:06d}"
        d.mkdir(parents=True)
        for name, img in images.items():
            cv2.imwrite(str(d / f"{name}.png"), img)
    return root


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv if argv is not None else [])
    exe = [sys.executable, "-m", "opticnav"]
    ok = True
    _time(exe + ["--version"])  # page cache
    for what in (["--version"], ["--help"]):
        t = statistics.median(_time(exe + what) for _ in range(5))
        good = t <= 0.3
        ok &= good
        print(f"opticnav {what[0]}: {t:.3f} s (median of 5; target <= 0.3) -> "
              f"{'PASS' if good else 'MISSED'}")
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        cap = write_capture(Path(tmp) / "capture", args.frames)
        out = Path(tmp) / "out"
        ours = exe + ["markers", str(cap), "--out", str(out), "--no-progress"]
        plain = [sys.executable, "-c", PLAIN, str(cap)]
        _time(ours)  # numba's on-disk cache and the page cache, as a user's second run
        t_ours, t_plain = [], []
        for _ in range(args.repeats):
            t_ours.append(_time(ours))
            t_plain.append(_time(plain))
        mo, mp = statistics.median(t_ours), statistics.median(t_plain)
        ratio = mo / mp
        good = ratio <= 0.7
        ok &= good
        print(f"opticnav markers, {args.frames} stereo 1080p frames: {mo:.2f} s; plain "
              f"imread + detectMarkers script: {mp:.2f} s (medians of {args.repeats}, "
              f"alternating)")
        print(f"  ratio = {ratio:.2f}x (target <= 0.7) -> {'PASS' if good else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
