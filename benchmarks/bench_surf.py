"""Benchmark: opticnav SURF detect+describe vs OpenCV SIFT detectAndCompute on 5 MP skin.

Run from the repository root: ``python -m benchmarks.bench_surf``. Times exclude numba
compilation (a warm-up call on a small image runs first; with a warm on-disk cache that only
loads the kernels).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from opticnav.features.surf import SurfOptions, detect_and_describe_surf


def skin_like(rng: np.random.Generator, h: int, w: int, *, spots_per_px: float = 1 / 2000,
              sigma_range=(1.0, 8.0), max_aspect: float = 2.5, noise: float = 2.0) -> np.ndarray:
    """Skin-like 8-bit texture: light background, dark elliptical spots (sigma 1-8 px),
    low-frequency shading and mild noise."""
    img = np.full((h, w), 200.0)
    low = rng.standard_normal((max(2, h // 64), max(2, w // 64)))
    img += 15.0 * cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC)
    n = int(h * w * spots_per_px)
    xs = rng.uniform(0, w, n)
    ys = rng.uniform(0, h, n)
    sig = np.exp(rng.uniform(np.log(sigma_range[0]), np.log(sigma_range[1]), n))
    ar = np.exp(rng.uniform(0.0, np.log(max_aspect), n))
    th = rng.uniform(0.0, np.pi, n)
    amp = rng.uniform(20.0, 80.0, n)
    spots = np.zeros((h, w))
    for x, y, s, a, q, t in zip(xs, ys, sig, amp, ar, th):
        r = int(np.ceil(3.0 * s * np.sqrt(q)))
        x0, x1 = max(0, int(x) - r), min(w, int(x) + r + 2)
        y0, y1 = max(0, int(y) - r), min(h, int(y) + r + 2)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        u = (xx - x) * np.cos(t) + (yy - y) * np.sin(t)
        v = -(xx - x) * np.sin(t) + (yy - y) * np.cos(t)
        su = s * np.sqrt(q)
        sv = s / np.sqrt(q)
        spots[y0:y1, x0:x1] += a * np.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2))
    img -= spots
    img += rng.normal(0.0, noise, (h, w))
    return np.clip(img, 0, 255).astype(np.uint8)


def _best_of(fn, repeat: int) -> tuple[float, float, object]:
    """Best wall time and best CPU time (all threads) over ``repeat`` calls, last result."""
    best_wall = best_cpu = np.inf
    out = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu, out


TARGET_RATIO = 0.2  # SURF detect+describe time / SIFT detectAndCompute time (CPU and wall)


def _stages(img, opts) -> list[tuple[str, float, float]]:
    """(stage, wall, cpu) of one detect+describe call, stage by stage."""
    from opticnav.features import surf as S

    out = []

    def run(name, fn):
        w, c, r = _best_of(fn, 1)
        out.append((name, w, c))
        return r

    ii = run("integral image", lambda: S.integral_image(img))
    kp = run("Fast-Hessian (streamed, NMS, fit)", lambda: S._detect(ii, img.shape, opts, None))
    xy = np.ascontiguousarray(kp.xy)
    sc = np.ascontiguousarray(kp.scale * S.BAY_S_PER_SIGMA)
    ang = run("orientation", lambda: S._k.orientations(ii, xy, sc))
    run("descriptors", lambda: S._k.descriptors(ii, xy, sc, ang, False))
    return out


def main(*, h: int = 1920, w: int = 2592, n_images: int = 2, repeat: int = 3) -> int:
    """Print the per-stage table and the SURF / SIFT ratios; 1 if the 0.2x target is missed."""
    rng = np.random.default_rng(0)
    print(f"generating {n_images} skin-like images {w}x{h} ...", flush=True)
    imgs = [skin_like(rng, h, w) for _ in range(n_images)]
    opts = SurfOptions()
    t0 = time.perf_counter()
    detect_and_describe_surf(imgs[0][:256, :256], options=opts)  # numba compile / cache load
    warm = time.perf_counter() - t0
    sift = cv2.SIFT_create()
    print(f"numba warm-up (compile or cache load, excluded): {warm:.2f} s; "
          f"cv2 threads: {cv2.getNumThreads()}")
    print(f"SurfOptions: {opts}")
    print("wall = elapsed seconds; cpu = process CPU seconds over all threads (robust when the"
          " machine is shared); best of", repeat)
    stages = [_stages(imgs[0], opts) for _ in range(repeat)]
    print(f"\n{'stage (image 0)':<36} {'wall':>8} {'cpu':>8}")
    for j, (name, _, _) in enumerate(stages[0]):
        print(f"{name:<36} {min(s[j][1] for s in stages):8.4f} "
              f"{min(s[j][2] for s in stages):8.4f}")
    print(f"\n{'image':>5} {'SURF wall':>9} {'SIFT wall':>9} {'ratio':>6} {'SURF cpu':>9} "
          f"{'SIFT cpu':>9} {'ratio':>6} {'SURF kp':>8} {'SIFT kp':>8}")
    tot = np.zeros(4)
    for i, img in enumerate(imgs):
        ws, cs, (kp, _d) = _best_of(lambda img=img: detect_and_describe_surf(img, options=opts),
                                    repeat)
        wf, cf, (kps, _ds) = _best_of(lambda img=img: sift.detectAndCompute(img, None), repeat)
        tot += (ws, wf, cs, cf)
        print(f"{i:>5} {ws:9.3f} {wf:9.3f} {ws / wf:6.3f} {cs:9.3f} {cf:9.3f} {cs / cf:6.3f} "
              f"{len(kp):8d} {len(kps):8d}")
    wall_ratio, cpu_ratio = tot[0] / tot[1], tot[2] / tot[3]
    print(f"{'sum':>5} {tot[0]:9.3f} {tot[1]:9.3f} {wall_ratio:6.3f} {tot[2]:9.3f} "
          f"{tot[3]:9.3f} {cpu_ratio:6.3f}")
    ok = cpu_ratio <= TARGET_RATIO and wall_ratio <= TARGET_RATIO
    print(f"target <= {TARGET_RATIO}x SIFT: cpu {cpu_ratio:.3f}, wall {wall_ratio:.3f} -> "
          f"{'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
