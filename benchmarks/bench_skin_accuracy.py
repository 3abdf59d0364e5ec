"""Benchmark: skin acceptance on full-size phantoms, ideal next to realistic, both textures.

``python -m benchmarks.bench_skin_accuracy [--seeds 201 202] [--textures noise pores]
[--conditions ideal realistic] [--phantoms DIR]``. Per seed (even positions in the list:
a tilted plane; odd: the back-like cylinder), texture and surgery condition, a full-size
4-camera 2592x1920 skin phantom (``make_skin_phantom``; reused from ``--phantoms DIR`` when
already rendered there) is run as ``opticnav skin`` runs it (``analyze_capture``: SURF and
MSER, default options) and as ``opticnav fiducials`` + ``opticnav compare``
(``locate_to_files``, ``compare_files``). Its features.csv is scored against the ground
truth (``opticnav.evaluation.skin_truth``): the RMS over every true feature (moles and
pigment spots), precision, recall over moles and spots and over moles only ("rec.mol": the
targets' "moles >= 1.5 mm", the one checked), the RMS over moles only ("rms.mol"), inliers
off every true feature ("off") and, of those, on highlights / hair / blood ("distr."), and
summary.json's features/cm^2.

Targets (issue 10, ideal): RMS <= 0.10 mm MSER, <= 0.15 mm SURF; precision >= 0.99; recall
(moles >= 1.5 mm) >= 0.95. (Issue 12, realistic): RMS <= 0.15 mm, precision >= 0.99, recall
>= 0.9. Fiducials: mean distance to the truth <= 0.08 mm. The study's densities: 3.4
features/cm^2 (SURF), 7.0 (MSER). The pipeline's parameters were tuned on seeds 0-32;
the default seeds here were not used for tuning. Each phantom takes 0.5-2 min to render
on 2 idle cores.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from opticnav.evaluation.fiducial_compare import compare_files
from opticnav.evaluation.skin_analysis import analyze_capture
from opticnav.evaluation.skin_truth import inliers_of_table, score_skin
from opticnav.phantom.skin import SkinPhantomOptions, make_skin_phantom
from opticnav.phantom.skin_conditions import SurgeryConditions
from opticnav.skin.fiducial_results import locate_to_files
from opticnav.skin.fiducials import FiducialOptions
from opticnav.skin.pipeline import SkinOptions
from opticnav.skin.results_io import read_features

RMS_MAX = {"ideal": {"mser": 0.10, "surf": 0.15}, "realistic": {"mser": 0.15, "surf": 0.15}}
RECALL_MIN = {"ideal": 0.95, "realistic": 0.9}
PRECISION_MIN = 0.99
FIDUCIAL_MEAN_MAX_MM = 0.08
STUDY_PER_CM2 = {"surf": 3.4, "mser": 7.0}


def phantom(root: Path, seed: int, surface: str, texture: str, conditions: str) -> Path:
    out = root / f"ph_{seed}_{texture}_{conditions}"
    if not (out / "gt" / "skin_features.csv").exists():
        t0 = time.perf_counter()
        make_skin_phantom(out, seed=seed, options=SkinPhantomOptions(
            surface=surface, texture=texture,
            conditions=SurgeryConditions.preset(conditions), workers=2))
        print(f"  rendered {out.name} ({surface}) in {time.perf_counter() - t0:.0f} s",
              flush=True)
    return out


def evaluate(ph: Path, work: Path, conditions: str) -> tuple[list[str], bool]:
    out = work / ph.name
    _, summary = analyze_capture(ph / "capture", out / "skin", options=SkinOptions())
    table = read_features(out / "skin" / "features.csv")
    lines, ok = [], True
    for det in ("surf", "mser"):
        s = score_skin(ph, inliers_of_table(table, det))
        dens = summary["detectors"][det]["features_per_cm2"]
        good = (s.rms_mm <= RMS_MAX[conditions][det] and s.precision >= PRECISION_MIN
                and s.recall_moles >= RECALL_MIN[conditions])
        ok &= good
        lines.append(f"  {ph.name:<28}{det:<6}{s.rms_mm:8.3f}{s.n:7d}{s.precision:9.4f}"
                     f"{s.recall:8.3f}{s.recall_moles:8.3f}{s.rms_moles_mm:8.3f}{s.n_inliers:8d}{s.n_off_features:7d}{s.n_on_distractors:7d}"
                     f"{dens:9.2f} "
                     f"({dens / STUDY_PER_CM2[det]:.1f}x study)  "
                     f"{'PASS' if good else 'MISSED'}")
    locate_to_files(ph / "capture", out / "fid", options=FiducialOptions())
    c = compare_files(out / "fid" / "fiducials.csv", ph / "gt" / "fiducials.csv")
    mean = c["groups"][0]["total"]["distance_to_gt_mm"]["mean"]
    t = c["groups"][0]["total"]
    good = mean <= FIDUCIAL_MEAN_MAX_MM
    ok &= good
    lines.append(f"  {ph.name:<28}fiducials: mean distance to GT {mean:.4f} mm, found "
                 f"{t['gt_found']}/{t['gt_expected']}  {'PASS' if good else 'MISSED'}")
    return lines, ok


def run(root: Path, seeds, textures, conditions) -> int:
    print(f"  {'phantom':<28}{'det':<6}{'rms_mm':>8}{'n':>7}{'precis.':>9}{'recall':>8}"
          f"{'rec.mol':>8}{'rms.mol':>8}"
          f"{'inliers':>8}{'off':>7}{'distr.':>7}{'feat/cm2':>9}")
    failed = 0
    with tempfile.TemporaryDirectory(prefix="bench_skin_acc_") as work:
        for i, seed in enumerate(seeds):
            surface = "plane" if i % 2 == 0 else "cylinder"
            for tex in textures:
                for cond in conditions:
                    ph = phantom(root, seed, surface, tex, cond)
                    lines, ok = evaluate(ph, Path(work), cond)
                    print("\n".join(lines), flush=True)
                    failed += not ok
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[201, 202])
    ap.add_argument("--textures", nargs="+", choices=("noise", "pores"),
                    default=["noise", "pores"])
    ap.add_argument("--conditions", nargs="+", choices=("ideal", "realistic"),
                    default=["ideal", "realistic"])
    ap.add_argument("--phantoms", type=Path, default=None,
                    help="render into / reuse phantoms from this folder")
    a = ap.parse_args([] if argv is None else argv)
    if a.phantoms is not None:
        return run(a.phantoms, a.seeds, a.textures, a.conditions)
    with tempfile.TemporaryDirectory(prefix="bench_skin_ph_") as tmp:
        return run(Path(tmp), a.seeds, a.textures, a.conditions)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
