"""Benchmark: render time of one full-size 4-camera skin-phantom frame (and marker accuracy).

    .venv/bin/python -m benchmarks.bench_phantom [--scale 1.0] [--workers 1] [--supersample 2]
        [--conditions ideal|realistic|both] [--texture noise|pores]

Target: one 4 x 2592 x 1920 frame in < 60 s wall on the 2-core machine, for the ideal and
the realistic surgery conditions alike. As machine-independent figures it also reports
the ratio to a baseline rendered side by side: the same four cameras through ``render``
with a constant shade (the cost of the ray generation and sensor model alone), and the
realistic frame's time over the ideal one's (rendered one after the other).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from opticnav.geometry.rig import load_rig
from opticnav.phantom.render import render
from opticnav.phantom.skin import (
    SkinPhantomOptions,
    make_rig,
    make_skin_phantom,
    marker_image_centroid_px,
    measure_bright_disc_px,
    surface_at,
)
from opticnav.phantom.skin_conditions import SurgeryConditions


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def marker_figures(out: Path, options: SkinPhantomOptions) -> dict:
    rig = load_rig(out / "capture" / "rig.yaml")
    with open(out / "gt" / "fiducials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    e_proj, e_exact = [], []
    for r in rows:
        fr = int(r["frame"])
        p = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])]])
        d = float(r["diameter_mm"])
        for name in filter(None, r["visible"].split("|")):
            cam = rig[name]
            img = cv2.imread(str(out / "capture" / "frames" / f"{fr:06d}" / f"{name}.png"), 0)
            proj = cam.project(p)[0]
            meas = measure_bright_disc_px(img, proj, 0.5 * d * cam.focal_px
                                          / cam.world_to_cam(p)[0, 2])
            if meas is None:
                continue
            exact = marker_image_centroid_px(cam, surface_at(options, fr),
                                             [float(r["u_mm"]), float(r["v_mm"])], d)
            e_proj.append(np.linalg.norm(meas - proj))
            e_exact.append(np.linalg.norm(meas - exact))
    e_proj, e_exact = np.array(e_proj), np.array(e_exact)
    return {"n": len(e_proj),
            "vs_projected_centre_px": {"median": float(np.median(e_proj)),
                                       "max": float(e_proj.max())},
            "vs_exact_centroid_px": {"median": float(np.median(e_exact)),
                                     "max": float(e_exact.max())}}


def baseline_frame_s(opts: SkinPhantomOptions) -> float:
    """Wall time of the same four cameras rendered with a constant shade."""
    rig = make_rig(opts, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    for cam in rig.cameras:
        render(cam, lambda o, d, r: np.full(len(d), 0.5, np.float32),
               options=opts.sensor_options, rng=rng)
    return time.perf_counter() - t0


def _one(a, conditions: str, out: Path) -> dict:
    opts = SkinPhantomOptions(surface=a.surface, image_scale=a.scale, workers=a.workers,
                              supersample=a.supersample, texture=a.texture,
                              conditions=SurgeryConditions.preset(conditions))
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    summary = make_skin_phantom(out, seed=a.seed, options=opts)
    result = {
        "conditions": conditions, "texture": a.texture,
        "scale": a.scale, "workers": a.workers, "supersample": a.supersample,
        "surface": a.surface, "cpus": os.cpu_count(),
        "image_size": summary["image_size"],
        "frame_render_wall_s": summary["render_s_per_frame"][0],
        "total_wall_s": time.perf_counter() - wall0,
        "total_cpu_s": _cpu_s() - cpu0,
        "load_average_1min": os.getloadavg()[0],
        "moles_visible_ge2": summary["moles_visible_ge2"],
        "n_moles": summary["n_moles"],
        "markers": marker_figures(out, opts),
    }
    if not a.no_baseline:
        base = baseline_frame_s(opts)
        result["baseline_constant_shade_frame_s"] = base
        result["ratio_to_baseline"] = result["frame_render_wall_s"] / base
    return result


def main(argv: list[str] | None = None) -> int:
    """Returns 1 if a full-size frame took 60 s or more (target missed), else 0."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--supersample", type=int, default=2)
    ap.add_argument("--surface", default="plane", choices=["plane", "cylinder"])
    ap.add_argument("--texture", default="noise", choices=["noise", "pores"])
    ap.add_argument("--conditions", default="both", choices=["ideal", "realistic", "both"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="write the phantom(s) here")
    ap.add_argument("--no-baseline", action="store_true")
    a = ap.parse_args([] if argv is None else argv)
    which = ["ideal", "realistic"] if a.conditions == "both" else [a.conditions]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in which:
            root = a.keep if a.keep is not None else Path(tmp)
            results.append(_one(a, c, root / f"skin_{c}"))
    out = {"runs": results}
    if len(results) == 2:
        out["realistic_over_ideal"] = (results[1]["frame_render_wall_s"]
                                       / results[0]["frame_render_wall_s"])
    print(json.dumps(out, indent=2))
    return int(a.scale == 1.0 and any(r["frame_render_wall_s"] >= 60.0 for r in results))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
