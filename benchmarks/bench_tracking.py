"""Benchmark: opticnav marker tracking of stereo 1080p frames vs two plain detectMarkers calls.

Run from the repository root: ``python -m benchmarks.bench_tracking [--frames N]``
(``--capture DIR`` to use a recorded or phantom capture instead of the synthetic
sequence). The synthetic sequence: a 30 mm marker at about 600 mm moving at
60 mm/s (30 fps) before a cluttered background, seen by a two-camera rig
(f = 1400 px, 123 mm baseline). Both pipelines run on the same frames in the same
process; the ratio tracker / plain is printed (target <= 0.6), with the tracker's
per-stage times and the frames lost (marker found by the plain detector in both
images but not tracked). numba compilation is excluded (one warm-up frame).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.aruco import DetectorOptions, render_marker_image
from opticnav.markers.tracking import Tracker, TrackingOptions, marker_model_mm


def _yrot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def synthetic_rig() -> Rig:
    K = np.array([[1400.0, 0, 960], [0, 1400, 540], [0, 0, 1]])
    left = Camera("left", 1920, 1080, K, np.zeros(5), Rigid3(_yrot(0.05), np.zeros(3)))
    R = _yrot(-0.05)
    right = Camera("right", 1920, 1080, K, np.zeros(5), Rigid3(R, -R @ np.array([123.0, 0, 0])))
    return Rig((left, right))


def _clutter(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    bg = np.full((h, w), 200, np.uint8)
    for _ in range(120):
        x, y = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        s = int(rng.uniform(10, 60))
        col = int(rng.uniform(20, 120))
        if rng.uniform() < 0.5:
            cv2.rectangle(bg, (x, y), (x + s, y + int(s * rng.uniform(0.5, 1.5))), col, -1)
        else:
            cv2.circle(bg, (x, y), s // 2, col, -1)
    return bg


def synthetic_frames(rig: Rig, n: int, seed: int = 0):
    """[(index, {camera: image})], world_from_marker per frame."""
    rng = np.random.default_rng(seed)
    model = marker_model_mm(30.0)
    bgs = {c.name: _clutter(rng, c.size) for c in rig.cameras}
    R0 = Rigid3.from_rodrigues(np.array([np.pi, 0, 0]), np.zeros(3)).R
    frames, truth = [], []
    for i in range(n):
        a = 2 * np.pi * i / max(n, 1)
        t = np.array([61.5 + 60 * np.cos(a), 40 * np.sin(a), 600.0])
        T = Rigid3(R0 @ Rigid3.from_rodrigues([0.2 * np.sin(a), 0.2, 0], np.zeros(3)).R, t)
        imgs = {}
        for c in rig.cameras:
            q = c.project(T.apply(model))
            img = render_marker_image(q, c.size, seed=1000 * i + len(imgs))
            x0, y0 = np.floor(q.min(axis=0) - 60).astype(int)
            x1, y1 = np.ceil(q.max(axis=0) + 60).astype(int)
            bg = bgs[c.name].copy()
            bg[max(y0, 0):y1, max(x0, 0):x1] = 255
            imgs[c.name] = np.minimum(img, bg)
        frames.append((i, imgs))
        truth.append(T)
    return frames, truth


def run_benchmark(rig: Rig, frames, *, dictionary: str = "DICT_4X4_50") -> dict:
    opts = TrackingOptions(detector=DetectorOptions(dictionary=dictionary))
    Tracker(rig, opts).track(frames[0][0], frames[0][1])  # warm-up: numba, OpenCV
    tracker = Tracker(rig, opts)
    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(
        getattr(cv2.aruco, dictionary)), cv2.aruco.DetectorParameters(),
        cv2.aruco.RefineParameters())
    t_track = t_plain = 0.0
    stages = {"preprocess": 0.0, "detect": 0.0, "pose": 0.0}
    lost = 0
    full = 0
    for index, images in frames:
        t0 = time.perf_counter()
        res = tracker.track(index, images)
        t1 = time.perf_counter()
        plain_ids = [plain.detectMarkers(images[c])[1] for c in rig.names]
        t2 = time.perf_counter()
        t_track += t1 - t0
        t_plain += t2 - t1
        for k in stages:
            stages[k] += res.timing_s[k]
        full += sum(res.full_frame.values())
        both = set.intersection(*[set(() if ids is None else ids.ravel().tolist())
                                  for ids in plain_ids])
        lost += len(both - set(res.markers))
    n = len(frames)
    return {"frames": n, "tracker_ms": 1000 * t_track / n, "plain_ms": 1000 * t_plain / n,
            "ratio": t_track / t_plain, "lost": lost, "full_frame_searches": full,
            "stages_ms": {k: 1000 * v / n for k, v in stages.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--capture", help="a capture folder instead of the synthetic sequence")
    args = ap.parse_args(argv if argv is not None else [])
    if args.capture:
        from opticnav.capture.reader import open_capture

        cap = open_capture(args.capture)
        rig = cap.rig
        frames = [(f.index, f.images) for f, _ in zip(cap.frames(), range(args.frames))]
    else:
        rig = synthetic_rig()
        frames, _ = synthetic_frames(rig, args.frames)
    r = run_benchmark(rig, frames)
    print(f"stereo 1080p, {r['frames']} frames: tracker {r['tracker_ms']:.1f} ms/frame "
          f"(full-frame searches {r['full_frame_searches']}), plain 2x detectMarkers "
          f"{r['plain_ms']:.1f} ms/frame")
    print("  tracker stages (ms/frame): " + ", ".join(f"{k} {v:.2f}"
                                                    for k, v in r["stages_ms"].items()))
    ok = r["lost"] == 0 and r["ratio"] <= 0.6
    print(f"  ratio tracker / plain = {r['ratio']:.2f}x (target <= 0.6), frames lost: {r['lost']}"
          f" -> {'PASS' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
