"""The second skin texture ('pores'): pores 0.5-1 mm apart, furrows, faint freckles that
are not features, moles that keep their ground truth; statistics against the real
dermoscopy photographs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from _data import SHARED_DATA
from opticnav.geometry.rig import load_rig
from opticnav.io.tables import read_table
from opticnav.phantom.skin import (
    DISTRACTOR_HEADER,
    SkinPhantomOptions,
    make_skin_phantom,
)
from opticnav.phantom.skin_pores import PoresModel
from opticnav.phantom.skin_texture import FRECKLE, SkinFeatures, SkinTexture

ISIC = SHARED_DATA / "isic_uda1_dermoscopy_cc0"
MM_PER_PX = 0.02  # about the dermoscopy photographs' (1022 px over ~20 mm)


def _texture(seed, model="pores", n_features=0, size_mm=(30.0, 30.0), texel_mm=0.01):
    return SkinTexture.generate((0.0, size_mm[0], 0.0, size_mm[1]), n_features=n_features,
                                n_markers=0, rng=np.random.default_rng(seed),
                                texel_mm=texel_mm, model=model)


def _bands(g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fine, middle, smooth): the scales < 6 px, 6-40 px (Gaussian sigmas) of an image,
    and its blur at 6 px (the 40 px blur on a 4x smaller image: the same, faster)."""
    g = g.astype(np.float32)
    b6 = cv2.GaussianBlur(g, (0, 0), 6)
    h, w = g.shape
    small = cv2.resize(g, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    b40 = cv2.resize(cv2.GaussianBlur(small, (0, 0), 10), (w, h), interpolation=cv2.INTER_LINEAR)
    return g - b6, b6 - b40, b6


def _texture_std(g: np.ndarray) -> tuple[float, float]:
    """Relative std of the fine and middle scales of a skin image."""
    hp, lp, _ = _bands(g)
    m = float(np.median(g))
    return float(hp[50:-50, 50:-50].std() / m), float(lp[50:-50, 50:-50].std() / m)


@pytest.mark.parametrize("seed", [0, 1])
def test_pores_spacing_and_density(seed):
    """Dark dots detected in the albedo: as many as the lattice holds, 0.5-1 mm apart."""
    tex = _texture(seed, size_mm=(16.0, 16.0))
    mm = 0.01
    img = tex.image(1400, 1400, mm_per_px=mm, origin_mm=(1.0, 1.0), markers=False,
                    supersample=1)
    s = 0.05 / mm  # pore scale in px
    dog = cv2.GaussianBlur(img, (0, 0), s) - cv2.GaussianBlur(img, (0, 0), 2 * s)
    dog /= np.median(img)
    mins = (dog == cv2.erode(dog, np.ones((25, 25), np.uint8))) & (dog < -0.03)
    pts = np.argwhere(mins)[:, ::-1] * mm
    pts = pts[(pts > 0.5).all(axis=1) & (pts < 13.5).all(axis=1)]
    m = PoresModel()
    expect = m.pore_probability / m.pore_spacing_mm ** 2 * 13.0 ** 2
    assert len(pts) == pytest.approx(expect, rel=0.15)
    d, _ = cKDTree(pts).query(pts, k=2)
    nn = d[:, 1]
    assert 0.5 <= np.median(nn) <= 1.0
    assert np.mean((nn >= 0.4) & (nn <= 1.1)) > 0.85


@pytest.mark.skipif(not ISIC.is_dir(), reason=f"no dermoscopy photographs at {ISIC}")
def test_texture_statistics_within_the_real_range():
    """Fine and middle-scale texture std of the 'pores' skin lie within what the ISIC
    dermoscopy photographs (green channel, skin around the mole) show."""
    real = []
    for f in sorted(ISIC.glob("*.jpg")):
        g = cv2.imread(str(f))[:, :, 1].astype(np.float32)
        hp, lp, b = _bands(g)
        h, w = g.shape
        yy, xx = np.mgrid[0:h, 0:w]
        centre = np.hypot(xx - w / 2, yy - h / 2) < 0.5 * min(h, w)
        t, _ = cv2.threshold(b[centre].astype(np.uint8), 0, 255,
                             cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        skin = cv2.erode((centre & (b >= t)).astype(np.uint8), np.ones((41, 41), np.uint8))
        m = float(np.median(g[skin > 0]))
        real.append((hp[skin > 0].std() / m, lp[skin > 0].std() / m))
    real = np.array(real)
    assert len(real) >= 8
    lo, hi = np.percentile(real, 10, axis=0), np.percentile(real, 90, axis=0)
    for seed in (2, 3):
        tex = _texture(seed, size_mm=(24.0, 18.0), texel_mm=MM_PER_PX)
        img = tex.image(767, 1022, mm_per_px=MM_PER_PX, origin_mm=(1.5, 1.0),
                        markers=False, supersample=1)
        fine, mid = _texture_std(img)
        assert lo[0] <= fine <= hi[0], (fine, lo, hi)
        assert lo[1] <= mid <= hi[1], (mid, lo, hi)


def test_moles_keep_their_centre_with_irregular_outlines():
    """The outlines are irregular (point-symmetric): the darkness centroid of each mole in
    the albedo is its ground-truth centre."""
    tex = _texture(4, n_features=25, size_mm=(45.0, 45.0), texel_mm=0.04)
    f = tex.features
    assert f.shape is not None and np.all(f.shape[:, 2] == 0.0)  # no odd harmonic
    assert np.median(f.shape[:, 0] + f.shape[:, 4]) > 0.03
    # the same skin with the features' contrast set to 0: the background to subtract
    plain = type(tex)(**{**tex.__dict__, "features": SkinFeatures(
        f.uv_mm, f.semi_major_mm, f.semi_minor_mm, f.angle_rad, f.edge_mm,
        np.zeros(len(f)), f.core, f.kind, f.shape)})
    mm = 0.02
    errs, spread = [], []
    for i in range(len(f)):
        r = f.reach_mm[i] + 0.3
        n = int(np.ceil(2 * r / mm))
        o = (f.uv_mm[i, 0] - n * mm / 2, f.uv_mm[i, 1] - n * mm / 2)
        a = tex.image(n, n, mm_per_px=mm, origin_mm=o, markers=False, supersample=2)
        b = plain.image(n, n, mm_per_px=mm, origin_mm=o, markers=False, supersample=2)
        w = np.clip(1.0 - a / b, 0.0, None)
        w[w < 0.02 * w.max()] = 0.0
        yy, xx = (np.mgrid[0:n, 0:n] + 0.5) * mm
        c = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum() + o
        errs.append(np.linalg.norm(c - f.uv_mm[i]))
        # how far the half-contrast outline is from an ellipse: radius spread in angle
        mask = w > 0.5 * w.max() * (1 - f.core[i])
        ang = np.arctan2(yy[mask] + o[1] - f.uv_mm[i, 1], xx[mask] + o[0] - f.uv_mm[i, 0])
        spread.append(np.histogram(ang, 16)[0].std() / np.histogram(ang, 16)[0].mean())
    assert np.max(errs) < 0.01  # mm, against diameters of 0.8-4 mm
    assert np.median(spread) > 0.04


def test_freckles_are_distractors_not_features(tmp_path):
    opts = SkinPhantomOptions(texture="pores", image_scale=0.3, supersample=1)
    out = tmp_path / "ph"
    make_skin_phantom(out, seed=5, options=opts)
    gt = out / "gt"
    cols = ("frame", "x_mm", "y_mm", "z_mm", "size_mm", "contrast", "u_mm", "v_mm")
    d = read_table(gt / "distractors.csv", required=DISTRACTOR_HEADER, numeric=cols)
    assert (gt / "distractors.csv").read_text().splitlines()[0] == ",".join(DISTRACTOR_HEADER)
    assert set(d["kind"]) == {"freckle"}
    n = len(d["frame"])
    area_cm2 = opts.patch_width_mm * opts.patch_length_mm / 100
    assert n >= 0.6 * PoresModel().freckles_per_cm2 * area_cm2
    fcols = ("frame", "x_mm", "y_mm", "z_mm", "diameter_mm")
    f = read_table(gt / "skin_features.csv", required=fcols + ("kind",), numeric=fcols)
    assert set(f["kind"]) == {"mole", "spot"} and len(f["frame"]) == opts.n_moles
    fx = np.stack([f[c] for c in ("x_mm", "y_mm", "z_mm")], 1)
    dx = np.stack([d[c] for c in ("x_mm", "y_mm", "z_mm")], 1)
    gap = cKDTree(fx).query(dx)[0] - 0.5 * d["size_mm"] - 0.5 * f["diameter_mm"].max()
    assert gap.min() > 1.0  # never mistaken for a mole within 1 mm
    assert np.all((0.04 <= d["contrast"]) & (d["contrast"] <= 0.12))
    assert np.all((1.0 <= d["size_mm"]) & (d["size_mm"] <= 3.5))
    assert json.loads((gt / "phantom.json").read_text())["options"]["texture"] == "pores"
    # freckles are in the images where the gt says: a faint dark blob at each
    rig = load_rig(out / "capture" / "rig.yaml")
    cam = rig["cam1"]
    img = cv2.imread(str(out / "capture" / "frames" / "000000" / "cam1.png"), 0)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    dips = []
    for i in range(n):
        if "cam1" not in d["visible"][i].split("|") or d["size_mm"][i] < 2.0:
            continue
        x, y = np.rint(cam.project(dx[i:i + 1])[0]).astype(int)
        r = int(np.ceil(0.5 * d["size_mm"][i] * cam.focal_px / 650)) + 6
        ring = np.concatenate([img[y - r, x - r:x + r], img[y + r, x - r:x + r],
                               img[y - r:y + r, x - r], img[y - r:y + r, x + r]])
        dips.append(1 - img[y, x] / np.median(ring))
    assert len(dips) >= 10 and np.median(dips) > 0.02


def test_noise_texture_unchanged_and_marks_kind():
    """The first model has no marks; freckles carry their own kind."""
    tex = _texture(6, model="noise", n_features=10, size_mm=(40.0, 40.0), texel_mm=0.1)
    assert tex.marks is None and tex.model == "noise" and tex.features.shape is None
    tex = _texture(6, n_features=10, size_mm=(60.0, 60.0), texel_mm=0.1)
    assert tex.marks is not None and np.all(tex.marks.kind == FRECKLE)


@pytest.mark.parametrize("bad", [{"pore_spacing_mm": 0.1}, {"pore_radius_mm": (0.1, 0.05)},
                                 {"freckle_contrast": (0.0, 0.9)}, {"mole_irregularity": 0.5},
                                 {"freckle_clusters": 0}])
def test_pores_model_validated(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PoresModel(**bad)


def test_texture_option_validated():
    with pytest.raises(ValueError, match="texture"):
        SkinPhantomOptions(texture="smooth")
    with pytest.raises(ValueError, match="model"):
        _texture(0, model="smooth")


def test_isic_reference_path():
    assert isinstance(ISIC, Path)
