"""Acceptance of the skin pipeline on the rendered phantom, and the ``opticnav skin`` CLI.

Phantoms: seeds 7 (plane) and 8 (cylinder) at half size (1296x960 with the focal length
doubled: the same ~0.2 mm per pixel on the skin over a narrower field that still holds the
patch, one ray per pixel), and seeds 31 (plane) and 32 (cylinder) at the full 2592x1920
(about 20 s to render each on 2 cores); the parameters were tuned on other seeds (0-6).

Criteria (per detector): accuracy per mole -- in each camera pair, the inlier nearest to
each true mole centre seen by both cameras (within 1 mm); RMS <= 0.10 mm (MSER), <= 0.15 mm
(SURF). Precision: >= 99 % of the inliers within 0.25 mm of the true surface. Recall: >= 95 %
of the moles >= 1.5 mm across seen by >= 2 cameras have an inlier within 1 mm.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from opticnav.capture.reader import open_capture
from opticnav.cli.main import main
from opticnav.evaluation.skin_truth import inliers_of_result, load_truth, score_skin
from opticnav.phantom.skin import SkinPhantomOptions, make_skin_phantom
from opticnav.skin.pipeline import SkinOptions, process_capture, process_frame
from opticnav.skin.preprocess import auto_roi, preprocess_image
from opticnav.skin.results_io import FEATURES_COLUMNS, read_features

pytestmark = pytest.mark.slow


def _render(tmp_path_factory, surface: str, seed: int) -> Path:
    out = tmp_path_factory.mktemp(f"skin_{surface}") / "ph"
    make_skin_phantom(out, seed=seed, options=SkinPhantomOptions(
        surface=surface, image_scale=0.5, focal_px=6000.0, supersample=1, workers=2))
    return out


@pytest.fixture(scope="module")
def plane_phantom(tmp_path_factory):
    return _render(tmp_path_factory, "plane", 7)


@pytest.fixture(scope="module")
def cylinder_phantom(tmp_path_factory):
    return _render(tmp_path_factory, "cylinder", 8)


def _scores(root: Path, dr) -> dict[str, float]:
    s = score_skin(root, inliers_of_result(dr))
    return {"rms": s.rms_mm, "n": s.n, "precision": s.precision, "recall": s.recall}


def _run(root: Path, options: SkinOptions | None = None):
    options = SkinOptions() if options is None else options
    cap = open_capture(root / "capture")
    images = {c: cap.read(0, c) for c in cap.cameras}
    return process_frame(cap.rig, images, options=options, rng=np.random.default_rng(0))


RMS_MAX = {"mser": 0.10, "surf": 0.15}


@pytest.mark.parametrize("surface", ["plane", "cylinder"])
def test_acceptance(surface, plane_phantom, cylinder_phantom):
    root = plane_phantom if surface == "plane" else cylinder_phantom
    fr = _run(root)
    for det in ("mser", "surf"):
        dr = fr.detectors[det]
        s = _scores(root, dr)
        assert s["n"] > 500, (det, s)
        assert s["rms"] <= RMS_MAX[det], (det, s)
        assert s["precision"] >= 0.99, (det, s)
        assert s["recall"] >= 0.95, (det, s)
        # auto picks the right model; the area is plausible for the 180 x 250 mm patch
        assert dr.surface == ("plane" if surface == "plane" else "quadric"), det
        assert 150 < dr.area_cm2 < 450, (det, dr.area_cm2)
        assert 0.3 < dr.features_per_cm2 < 3, det
        assert 0 <= dr.discarded_ratio < 0.6, det
        multi = dr.tracks.n_views >= 3
        assert np.isfinite(dr.tracks.rms_px[multi & dr.tracks.consistent]).mean() > 0.9
    assert all(v >= 0 for v in fr.timings_s.values())


def test_cylinder_targets_do_not_depend_on_msac_sampling(cylinder_phantom):
    """Precision and recall on the cylinder hold for other MSAC random streams.

    Regression: the quadric's refit on the MSAC inliers was the plain algebraic fit, biased
    on a shallow patch, so it was discarded and the surface was one random 9-point sample's
    quadric, locally 0.1-0.3 mm off the skin: SURF precision 0.98-0.995 and recall 0.90-1.0
    with the rng alone (seeds 1-8). With Taubin's refit: SURF precision >= 0.992, recall
    >= 0.994; MSER >= 0.993 / >= 0.965 (same seeds, rngs 0-2).
    """
    cap = open_capture(cylinder_phantom / "capture")
    images = {c: cap.read(0, c) for c in cap.cameras}
    for r in (1, 2):
        fr = process_frame(cap.rig, images, options=SkinOptions(),
                           rng=np.random.default_rng(r))
        for det in ("mser", "surf"):
            s = _scores(cylinder_phantom, fr.detectors[det])
            assert s["precision"] >= 0.99 and s["recall"] >= 0.95, (r, det, s)
            assert fr.detectors[det].surface == "quadric", (r, det)


def test_cylinder_plane_model_loses_points(cylinder_phantom):
    fr = _run(cylinder_phantom, SkinOptions(detectors=("mser",), surface="plane"))
    auto = _run(cylinder_phantom, SkinOptions(detectors=("mser",)))
    assert fr.detectors["mser"].surface == "plane"
    assert fr.detectors["mser"].n_inliers < 0.5 * auto.detectors["mser"].n_inliers


def test_auto_roi_on_phantom(plane_phantom):
    xyz, _, vis, _ = load_truth(plane_phantom)
    cap = open_capture(plane_phantom / "capture")
    cam = cap.rig["cam1"]
    img = preprocess_image(cam, cap.read(0, "cam1"), options=SkinOptions().preprocess)
    mask = auto_roi(cam.undistort_image(cap.read(0, "cam1")))
    px = cam.undistort_points(cam.project(xyz[["cam1" in v for v in vis]]))
    inside = mask[np.rint(px[:, 1]).astype(int), np.rint(px[:, 0]).astype(int)] > 0
    assert inside.mean() > 0.97
    assert mask[0, 0] == 0 and mask[-1, -1] == 0 and img.shape == mask.shape
    fr = _run(plane_phantom, SkinOptions(detectors=("mser",), auto_roi=True))
    s = _scores(plane_phantom, fr.detectors["mser"])
    assert s["recall"] >= 0.95 and s["precision"] >= 0.99


def _copy_capture(root: Path, dest: Path, cameras=None, n_frames=1) -> Path:
    cap = dest / "capture"
    (cap / "frames").mkdir(parents=True)
    shutil.copy(root / "capture" / "rig.yaml", cap / "rig.yaml")
    for f in range(n_frames):
        d = cap / "frames" / f"{f:06d}"
        d.mkdir()
        for png in sorted((root / "capture" / "frames" / "000000").glob("*.png")):
            if cameras is None or png.stem in cameras:
                shutil.copy(png, d / png.name)
    return cap


def test_cli_writes_contract_files(plane_phantom, tmp_path):
    cap = plane_phantom / "capture"
    before = sorted(p.relative_to(cap) for p in cap.rglob("*"))
    out = tmp_path / "res"
    assert main(["skin", str(cap), "--out", str(out), "--detector", "mser", "--quiet"]) == 0
    assert sorted(p.relative_to(cap) for p in cap.rglob("*")) == before  # capture untouched
    header = (out / "features.csv").read_text().splitlines()[0]
    assert header == ",".join(FEATURES_COLUMNS)
    t = read_features(out / "features.csv")
    assert len(t) > 1000 and set(t.detector) == {"mser"}
    assert set(t.pair) == {"cam1|cam2", "cam1|cam3", "cam1|cam4", "cam2|cam3", "cam2|cam4",
                           "cam3|cam4"}
    s = json.loads((out / "summary.json").read_text())
    d = s["detectors"]["mser"]
    for k in ("n", "mean", "std", "rms", "min", "q1", "median", "q3", "max", "area_cm2",
              "features_per_cm2", "discarded_ratio"):
        assert k in d
    assert d["n"] == int(t.inlier.sum())
    assert d["rms"] == pytest.approx(np.sqrt(np.mean(t.triangulation_error_mm[t.inlier] ** 2)))
    assert set(s["timings_s"]) >= {"preprocess", "detect", "describe", "match", "triangulate",
                                   "msac", "area", "total"}
    # raw pixels: the written u, v reproject the triangulated points to within a few px
    rig = open_capture(cap).rig
    a = t.select((t.pair == "cam1|cam2") & t.inlier)
    assert np.median(np.linalg.norm(rig["cam1"].project(a.xyz_mm) - a.px_a, axis=1)) < 0.5


def test_cli_bad_input_and_honest_empties(plane_phantom, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["skin", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "capture folder not found" in capsys.readouterr().err
    cap = _copy_capture(plane_phantom, tmp_path / "a")
    assert main(["skin", str(cap), "--out", str(cap / "res")]) == 2
    assert "inside the capture" in capsys.readouterr().err
    assert main(["skin", str(cap), "--out", str(out), "--frames", "x"]) == 2
    assert main(["skin", str(cap), "--out", str(out), "--frames", "5"]) == 2
    # ROIs wholly outside the image
    (cap / "rois.json").write_text(json.dumps({"cam1": [[5000, 5000, 10, 10]]}))
    assert main(["skin", str(cap), "--out", str(out)]) == 2
    assert "rois.json" in capsys.readouterr().err
    # one camera only: an empty but valid features.csv, exit 0, a message
    one = _copy_capture(plane_phantom, tmp_path / "b", cameras={"cam1"})
    assert main(["skin", str(one), "--out", str(out), "--quiet"]) == 0
    assert "two are needed" in capsys.readouterr().err
    assert (out / "features.csv").read_text().strip() == ",".join(FEATURES_COLUMNS)
    # no features at all (blank images): header only, every count zero
    blank = _copy_capture(plane_phantom, tmp_path / "c")
    import cv2

    for png in (blank / "frames" / "000000").glob("*.png"):
        img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(png), np.full_like(img, 120))
    out2 = tmp_path / "o2"
    assert main(["skin", str(blank), "--out", str(out2), "--detector", "mser"]) == 0
    assert "no features found" in capsys.readouterr().err
    assert len(read_features(out2 / "features.csv")) == 0
    assert json.loads((out2 / "summary.json").read_text())["detectors"]["mser"]["n"] == 0


def test_parallel_frames_match_serial(plane_phantom, tmp_path):
    cap = open_capture(_copy_capture(plane_phantom, tmp_path, n_frames=2))
    opts = SkinOptions(detectors=("mser",))
    serial = process_capture(cap, options=opts, frames=[1])
    par = process_capture(cap, options=opts, jobs=2)
    assert [r.frame for r in par] == [0, 1]
    a, b = serial[0].detectors["mser"], par[1].detectors["mser"]
    assert a.n_inliers == b.n_inliers
    assert np.array_equal(a.pairs[0].points, b.pairs[0].points)


@pytest.mark.parametrize(("surface", "seed"), [("plane", 31), ("cylinder", 32)])
def test_acceptance_full_size(tmp_path, surface, seed):
    """The criteria on full-size 2592x1920 captures (about 20 s to render each on 2 cores)."""
    out = tmp_path / "ph"
    make_skin_phantom(out, seed=seed, options=SkinPhantomOptions(surface=surface, workers=2))
    fr = _run(out)
    for det in ("mser", "surf"):
        s = _scores(out, fr.detectors[det])
        assert s["rms"] <= RMS_MAX[det], (det, s)
        assert s["precision"] >= 0.99, (det, s)
        assert s["recall"] >= 0.95, (det, s)
        assert fr.detectors[det].surface == ("plane" if surface == "plane" else "quadric")
