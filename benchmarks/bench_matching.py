"""Benchmark: wrong matches on real multi-view images (Middlebury dinoSparseRing).

``python -m benchmarks.bench_matching [--triples 3,4,5 8,9,10 ...]``. Every triple of
neighbouring views (16, wrapping 16 -> 1; 640 x 480, 23.5 deg apart) runs through the skin
pipeline as a 3-camera rig (``tests/_dino.py`` builds it from the data set's K, R, t). The
object's tight bounding box is known: a correct match triangulates inside it (1 mm margin
for the calibration), so the share of matches inside the box, before the surface model, is
the share of correct matches. The visual hull (the data set's own silhouette recipe, 2 px
tolerance) is a stricter check: a wrong match can land inside the box.

Compared side by side: ``before`` (the matching and detector of main before the
third-camera check: 1 px rows, ratio 0.9, fixed SURF threshold 12, no scale range or
density bound, innermost MSER regions), ``default`` (``SkinOptions()``, made for skin:
mole-sized features, at most 8 SURF keypoints per cm^2 of skin) and ``object`` (the same
with the plaster object's feature sizes, 0.8-30 mm, and no density bound), and
``object_fine`` (``object`` with SURF's maxima searched on the full sampling grid,
``search_step_factor=1``: ``object`` searches a 2x coarser grid, which on these small
textured features finds a third fewer keypoints; ``default`` does so only where its density
bound fills the cells, not on these views: ``features.surf``'s docstring). ``object`` and
``object_fine`` leave out the skin's blob-shape tests (``SurfOptions.edge_ratio``,
``nested_share``, ``SkinOptions.mser_nested_share``), which ``default`` has. ``--variants``
picks some. Target: >= 97 % of all matches inside the box, with at least as many correct
matches as before.

The matching was tuned on views 3-5; 5-7, 12-14 and 13-15 were looked at to diagnose
failures; the other twelve triples are unseen.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from opticnav.features.surf import SurfOptions
from opticnav.skin.matching import MatchOptions
from opticnav.skin.mser import MserOptions
from opticnav.skin.pipeline import SkinOptions, process_frame

# the data set's rig and checks are the tests' (tests/_dino.py; OPTICNAV_SHARED_DATA or
# ../shared/data as tests/_data.py says)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import _dino  # noqa: E402

TUNED = {(3, 4, 5)}
DIAGNOSED = {(5, 6, 7), (12, 13, 14), (13, 14, 15)}
TARGET = 0.97
VARIANTS = ("before", "default", "object", "object_fine")


def before_options(rig) -> SkinOptions:
    """Main's pipeline before the third-camera check (its defaults of that time)."""
    cam = rig.cameras[0]
    mser = MserOptions.for_moles(focal_px=cam.focal_px, min_depth_mm=400.0,
                                 max_depth_mm=1000.0, nested="innermost")
    return SkinOptions(
        surf=SurfOptions(hessian_threshold=12.0, min_sigma_px=1e-3, max_sigma_px=1e3),
        surf_max_per_cm2=None, mser=mser,
        match=MatchOptions(y_tolerance_px=1.0, ratio=0.9, third_view_factor=None))


def variants(rig) -> dict[str, SkinOptions]:
    # the object's features are not skin spots: no blob-shape tests (they drop composite
    # and edge-like maxima, which on this matte textured object match correctly: 41 % of
    # object_fine's correct matches on views 2-4, 5-7 and 12-14)
    skin = SkinOptions()
    obj = SkinOptions(mole_diameter_mm=(0.8, 30.0), surf_max_per_cm2=None,
                      surf=replace(skin.surf, edge_ratio=None, nested_share=None),
                      mser_nested_share=None)
    return {"before": before_options(rig), "default": SkinOptions(), "object": obj,
            "object_fine": obj.with_(surf=replace(obj.surf, search_step_factor=1))}


def measure(triple, names) -> dict:
    rig = _dino.rig(triple)
    images = _dino.images(triple)
    out = {}
    for name, opts in variants(rig).items():
        if name not in names:
            continue
        fr = process_frame(rig, images, options=opts, rng=np.random.default_rng(0))
        for det, dr in fr.detectors.items():
            p = (np.concatenate([pr.points for pr in dr.pairs]) if dr.pairs
                 else np.zeros((0, 3)))
            box = _dino.inside_box(p, margin_mm=1.0)
            hull = box & _dino.inside_hull(p)
            out[(name, det)] = (len(p), int(box.sum()), int(hull.sum()))
    return out


def _pct(n, k) -> str:
    return f"{100.0 * k / n:5.1f}%" if n else "   - "


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--triples", nargs="*", default=None, metavar="A,B,C")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS,
                    help="'before' is always run (the reference)")
    a = ap.parse_args([] if argv is None else argv)
    if not _dino.DINO.exists():
        print(f"skipped: {_dino.DINO} not found")
        return 0
    triples = ([tuple(int(x) for x in t.split(",")) for t in a.triples] if a.triples
               else _dino.triples())
    names = tuple(dict.fromkeys(["before", *a.variants]))
    tot = {(s, n, d): np.zeros(3, int) for s in ("unseen", "all") for n in names
           for d in ("surf", "mser")}
    worst = {n: 1.0 for n in names}
    print("matches / inside the box (share) / inside box and visual hull, per variant")
    for t in triples:
        r = measure(t, names)
        tag = "tuned" if t in TUNED else ("diagnosed" if t in DIAGNOSED else "unseen")
        for det in ("surf", "mser"):
            cells = []
            for n in names:
                m, b, h = r[(n, det)]
                cells.append(f"{n} {m:4d} {b:4d} ({_pct(m, b)}) {h:4d}")
                tot[("all", n, det)] += (m, b, h)
                if tag == "unseen":
                    tot[("unseen", n, det)] += (m, b, h)
                if det == "surf" and m:
                    worst[n] = min(worst[n], b / m)
            print(f"views {t[0]:2d}-{t[1]:2d}-{t[2]:2d} {tag:9s} {det}: " + " | ".join(cells),
                  flush=True)
    failed = False
    for s in ("unseen", "all"):
        for det in ("surf", "mser"):
            cells = []
            for n in names:
                m, b, h = tot[(s, n, det)]
                cells.append(f"{n} {m:5d} {b:5d} ({_pct(m, b)}) {h:5d}")
            print(f"TOTAL {s:6s} {det}: " + " | ".join(cells))
    for n in names[1:]:
        m, b, h = tot[("all", n, "surf")]
        mb, bb, hb = tot[("all", "before", "surf")]
        ok = m and b / m >= TARGET and h >= hb
        failed |= not ok
        print(f"{n}: SURF inside the box {_pct(m, b)} (target >= {100 * TARGET:.0f} %), "
              f"worst triple {100 * worst[n]:.1f} %; correct (box and hull) {h} vs {hb} "
              f"before: {'PASS' if ok else 'MISSED'}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
