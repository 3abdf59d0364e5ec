"""Skin phantom: rendered images agree with the ground truth; files follow the contract."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from opticnav.errors import InputError
from opticnav.geometry.rig import load_rig
from opticnav.phantom.skin import (
    FEATURE_HEADER,
    FIDUCIAL_HEADER,
    SkinPhantomOptions,
    breathing_offset_mm,
    make_skin_phantom,
    marker_image_centroid_px,
    measure_bright_disc_px,
    surface_at,
)
from opticnav.phantom.skin_texture import SkinTexture, skin_texture_image
from opticnav.phantom.surfaces import Cylinder, Plane

CONTRACT_FEATURES = ["frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm"]
CONTRACT_FIDUCIALS = ["frame", "marker", "x_mm", "y_mm", "z_mm"]


# -- helpers ------------------------------------------------------------------------------

def read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="", encoding="utf-8") as f:
        r = csv.reader(f)
        header = next(r)
        return header, [dict(zip(header, row)) for row in r]


def load_image(out: Path, frame: int, cam: str) -> np.ndarray:
    img = cv2.imread(str(out / "capture" / "frames" / f"{frame:06d}" / f"{cam}.png"),
                     cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint8 and img.ndim == 2
    return img


def surface_from_json(d: dict):
    if d["type"] == "plane":
        return Plane(np.array(d["point_mm"]), np.array(d["normal"]))
    ref = np.cross(d["axis_dir"], [0.0, 1.0, 0.0])  # any perpendicular: distance only
    return Cylinder(np.array(d["axis_point_mm"]), np.array(d["axis_dir"]), d["radius_mm"], ref)


def marker_errors(out: Path, options: SkinPhantomOptions):
    """Per (frame, marker, camera): |measured - projected centre|, |measured - exact centroid|."""
    rig = load_rig(out / "capture" / "rig.yaml")
    _, rows = read_csv(out / "gt" / "fiducials.csv")
    e_proj, e_exact = [], []
    images = {}
    for r in rows:
        fr = int(r["frame"])
        surf = surface_at(options, fr)
        p = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])]])
        d = float(r["diameter_mm"])
        uv = np.array([float(r["u_mm"]), float(r["v_mm"])])
        for name in filter(None, r["visible"].split("|")):
            cam = rig[name]
            img = images.setdefault((fr, name), load_image(out, fr, name))
            proj = cam.project(p)[0]
            depth = cam.world_to_cam(p)[0, 2]
            meas = measure_bright_disc_px(img, proj, 0.5 * d * cam.focal_px / depth)
            assert meas is not None, f"marker {r['marker']} not found in {name} frame {fr}"
            exact = marker_image_centroid_px(cam, surf, uv, d)
            e_proj.append(np.linalg.norm(meas - proj))
            e_exact.append(np.linalg.norm(meas - exact))
    return np.array(e_proj), np.array(e_exact)


def _ring_plane(roi, xx, yy, centre, r0, r1):
    """Background plane fitted to the annulus r0 < r < r1 about ``centre`` (skin gradients)."""
    dd = np.hypot(xx - centre[0], yy - centre[1])
    ring = (dd > r0) & (dd < r1)
    A = np.stack([np.ones(ring.sum()), xx[ring] - centre[0], yy[ring] - centre[1]], 1)
    c = np.linalg.lstsq(A, roi[ring].astype(np.float64), rcond=None)[0]
    return c[0] + c[1] * (xx - centre[0]) + c[2] * (yy - centre[1])


def mole_errors(out: Path, *, min_diameter_mm: float = 2.0, frame: int = 0,
                smooth: float = 0.5):
    """Per visible (mole >= min_diameter_mm, camera): the distance from the projected GT
    centre to the sub-pixel minimum of the blob-smoothed image (local background plane
    removed, so skin-tone gradients do not shift it), and the blob's contrast (DN)."""
    rig = load_rig(out / "capture" / "rig.yaml")
    _, rows = read_csv(out / "gt" / "skin_features.csv")
    e_min, contrast = [], []
    for cam in rig.cameras:
        img = load_image(out, frame, cam.name).astype(np.float32)
        for r in rows:
            if int(r["frame"]) != frame or float(r["diameter_mm"]) < min_diameter_mm:
                continue
            if cam.name not in r["visible"].split("|"):
                continue
            p = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])]])
            g = cam.project(p)[0]
            rad = 0.5 * float(r["diameter_mm"]) * cam.focal_px / cam.world_to_cam(p)[0, 2]
            half = int(np.ceil(3 * rad + 8))
            gx, gy = int(round(g[0])), int(round(g[1]))
            roi = img[gy - half:gy + half + 1, gx - half:gx + half + 1]
            yy, xx = np.mgrid[gy - half:gy + half + 1, gx - half:gx + half + 1]
            flat = roi - _ring_plane(roi, xx, yy, g, 1.5 * rad + 1, 1.5 * rad + 4)
            sm = cv2.GaussianBlur(flat.astype(np.float32), (0, 0), max(0.7, smooth * rad))
            dd = np.hypot(xx - g[0], yy - g[1])
            k = np.argmin(np.where(dd <= max(1.5, 0.5 * rad), sm, np.inf))
            iy, ix = np.unravel_index(k, sm.shape)
            c = sm[iy - 1:iy + 2, ix - 1:ix + 2].astype(np.float64)
            dx = 0.5 * (c[1, 0] - c[1, 2]) / (c[1, 0] - 2 * c[1, 1] + c[1, 2])
            dy = 0.5 * (c[0, 1] - c[2, 1]) / (c[0, 1] - 2 * c[1, 1] + c[2, 1])
            m = np.array([xx[iy, ix] + np.clip(dx, -1, 1), yy[iy, ix] + np.clip(dy, -1, 1)])
            e_min.append(np.linalg.norm(m - g))
            contrast.append(-float(sm[iy, ix]))
    return np.array(e_min), np.array(contrast)


# -- fixtures -----------------------------------------------------------------------------

PLANE_HALF = SkinPhantomOptions(surface="plane", plane_tilt_deg=15.0, image_scale=0.4)


@pytest.fixture(scope="module")
def plane_half(tmp_path_factory):
    out = tmp_path_factory.mktemp("skin_plane") / "out"
    summary = make_skin_phantom(out, seed=11, options=PLANE_HALF)
    return out, summary


# -- tests: images against the ground truth --------------------------------------------

def test_marker_centroids_match_gt_plane(plane_half):
    out, _ = plane_half
    e_proj, e_exact = marker_errors(out, PLANE_HALF)
    assert len(e_proj) >= 6 * 3
    assert np.median(e_proj) < 0.3
    assert np.median(e_exact) < 0.1
    assert np.max(e_exact) < 0.25


@pytest.mark.parametrize("seed", [2, 5])
def test_marker_centroids_cylinder_breathing(tmp_path, seed):
    opts = SkinPhantomOptions(surface="cylinder", cylinder_radius_mm=280.0 + 40 * seed % 100,
                              image_scale=0.25, n_frames=2, breathing_amplitude_mm=8.0,
                              breathing_period_s=2.0, frame_interval_s=1.0, n_markers=7 + seed % 4)
    out = tmp_path / "out"
    make_skin_phantom(out, seed=seed, options=opts)
    e_proj, e_exact = marker_errors(out, opts)
    assert len(e_proj) >= 2 * 6 * 3
    assert np.median(e_proj) < 0.3
    assert np.median(e_exact) < 0.1
    assert np.max(e_exact) < 0.3
    # the surface really moved between the frames: 8 mm at frame 1 (half a period)
    _, rows = read_csv(out / "gt" / "fiducials.csv")
    z = {(int(r["frame"]), int(r["marker"])): float(r["z_mm"]) for r in rows}
    dz = [z[(0, m)] - z[(1, m)] for m in range(opts.n_markers)]
    assert breathing_offset_mm(opts, 1) == pytest.approx(8.0)
    assert np.all(np.array(dz) > 6.0)


def test_moles_project_onto_dark_blobs(plane_half):
    out, _ = plane_half
    e_min, contrast = mole_errors(out, min_diameter_mm=2.0)
    assert len(e_min) > 40
    assert np.all(contrast > 0)  # a dark blob at every projected centre
    assert np.median(e_min) < 0.2
    assert np.mean(e_min < 0.5) > 0.95


def test_gt_shift_is_detected(plane_half):
    """The checks can fail: GT moved by 1 mm makes the marker check fail."""
    out, _ = plane_half
    rig = load_rig(out / "capture" / "rig.yaml")
    _, rows = read_csv(out / "gt" / "fiducials.csv")
    errs = []
    for r in rows:
        p = np.array([[float(r["x_mm"]) + 1.0, float(r["y_mm"]), float(r["z_mm"])]])
        for name in filter(None, r["visible"].split("|")):
            cam = rig[name]
            proj = cam.project(p)[0]
            meas = measure_bright_disc_px(load_image(out, 0, name), proj, 8.0)
            errs.append(np.linalg.norm(meas - proj))
    assert np.median(errs) > 1.0


# -- tests: ground truth and files ----------------------------------------------------------

def check_gt_consistency(out: Path, options: SkinPhantomOptions):
    gt = out / "gt"
    header, feats = read_csv(gt / "skin_features.csv")
    assert header[:6] == CONTRACT_FEATURES and header == list(FEATURE_HEADER)
    header, fids = read_csv(gt / "fiducials.csv")
    assert header[:5] == CONTRACT_FIDUCIALS and header == list(FIDUCIAL_HEADER)
    surf = json.loads((gt / "surface.json").read_text())["frames"]
    assert [s["frame"] for s in surf] == list(range(options.n_frames))
    rig = load_rig(out / "capture" / "rig.yaml")
    rig_true = load_rig(gt / "rig_true.yaml")
    assert (out / "capture" / "rig.yaml").read_bytes() == (gt / "rig_true.yaml").read_bytes()
    assert rig.names == rig_true.names == ["cam1", "cam2", "cam3", "cam4"]
    for a, b in zip(rig.cameras, rig_true.cameras):
        assert np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist)
        assert np.array_equal(a.cam_from_world.R, b.cam_from_world.R)
        assert np.array_equal(a.cam_from_world.t, b.cam_from_world.t)
    assert text_header_ok(out / "capture" / "rig.yaml")
    for fr in range(options.n_frames):
        s = surface_from_json(surf[fr])
        assert surf[fr] == {"frame": fr, **surface_at(options, fr).to_json()}
        for rows, n in ((feats, options.n_moles), (fids, options.n_markers)):
            fr_rows = [r for r in rows if int(r["frame"]) == fr]
            assert len(fr_rows) == n
            pts = np.array([[float(r[c]) for c in ("x_mm", "y_mm", "z_mm")] for r in fr_rows])
            assert np.max(s.distance(pts)) < 1e-9
            for r in fr_rows:
                assert set(filter(None, r["visible"].split("|"))) <= set(rig.names)
        for cam in rig.cameras:
            img = load_image(out, fr, cam.name)
            assert img.shape == (cam.height, cam.width)
    d = np.array([float(r["diameter_mm"]) for r in feats])
    assert 0.75 <= d.min() and d.max() <= 4.2 and np.median(d) < 2.2  # skewed to small
    assert {r["kind"] for r in feats} == {"mole", "spot"}
    dm = np.array([float(r["diameter_mm"]) for r in fids])
    assert np.all((dm >= 8) & (dm <= 12))
    p = np.array([[float(r[c]) for c in ("x_mm", "y_mm", "z_mm")] for r in fids
                  if int(r["frame"]) == 0])
    dist = np.linalg.norm(p[:, None] - p[None], axis=2) + 1e9 * np.eye(len(p))
    assert dist.min() > 20.0  # markers apart


def text_header_ok(path: Path) -> bool:
    return path.read_text(encoding="utf-8").startswith("%YAML:1.0")


def test_gt_consistency_plane(plane_half):
    out, summary = plane_half
    check_gt_consistency(out, PLANE_HALF)
    assert summary["moles_visible_ge2"] >= 0.9 * PLANE_HALF.n_moles


def test_gt_consistency_cylinder_breathing(tmp_path):
    opts = SkinPhantomOptions(surface="cylinder", image_scale=0.1, n_frames=3,
                              breathing_amplitude_mm=5.0, n_moles=150, supersample=1)
    make_skin_phantom(tmp_path / "o", seed=4, options=opts)
    check_gt_consistency(tmp_path / "o", opts)
    radii = [s["radius_mm"] for s in
             json.loads((tmp_path / "o" / "gt" / "surface.json").read_text())["frames"]]
    assert radii[0] == opts.cylinder_radius_mm and radii[1] > radii[0] and radii[2] > radii[1]


def test_refuses_non_empty_out(tmp_path):
    (tmp_path / "junk.txt").write_text("x")
    with pytest.raises(InputError):
        make_skin_phantom(tmp_path, seed=0, options=SkinPhantomOptions(image_scale=0.05))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.txt"]


def test_deterministic_per_seed(tmp_path):
    opts = SkinPhantomOptions(image_scale=0.05, supersample=1)
    make_skin_phantom(tmp_path / "a", seed=7, options=opts)
    make_skin_phantom(tmp_path / "b", seed=7, options=opts)
    make_skin_phantom(tmp_path / "c", seed=8, options=opts)
    fa, fb, fc = (tmp_path / x / "gt" / "skin_features.csv" for x in "abc")
    assert fa.read_bytes() == fb.read_bytes() != fc.read_bytes()
    ia, ib = (load_image(tmp_path / x, 0, "cam2") for x in "ab")
    assert np.array_equal(ia, ib)


@pytest.mark.parametrize("bad", [
    {"surface": "sphere"}, {"n_moles": 100}, {"n_moles": 401}, {"n_markers": 5},
    {"n_markers": 11}, {"cylinder_radius_mm": 200.0}, {"supersample": 0},
    {"image_scale": 0.0}, {"n_frames": 0}, {"marker_diameter_mm": (12.0, 8.0)},
    {"breathing_amplitude_mm": -1.0},
])
def test_options_validated(bad):
    with pytest.raises(ValueError):
        SkinPhantomOptions(**bad)


# -- tests: texture ---------------------------------------------------------------------------

def test_skin_texture_image_basic():
    a = skin_texture_image(300, 400, mm_per_px=0.1, rng=np.random.default_rng(1))
    b = skin_texture_image(300, 400, mm_per_px=0.1, rng=np.random.default_rng(1))
    c = skin_texture_image(300, 400, mm_per_px=0.1, rng=np.random.default_rng(2))
    assert a.shape == (300, 400) and a.dtype == np.float32
    assert 0.0 <= a.min() and a.max() <= 1.0
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_background_has_no_mole_scale_blobs(seed):
    """Background alone: blob (DoG) response at mole scale far below the faintest spot's."""
    rng = np.random.default_rng(seed)
    mm = 0.1
    tex = SkinTexture.generate((0, 60, 0, 60), n_features=40, n_markers=0, rng=rng)
    bg = tex.image(600, 600, mm_per_px=mm, markers=False)
    # the same texture without features (contrast 0)
    f = tex.features
    plain = dataclasses.replace(tex, features=type(f)(
        f.uv_mm, f.semi_major_mm, f.semi_minor_mm, f.angle_rad, f.edge_mm,
        np.zeros_like(f.contrast), f.core, f.kind))
    bg0 = plain.image(600, 600, mm_per_px=mm, markers=False)
    assert np.std(bg0 / tex.skin_albedo) > 0.02  # plenty of weak texture
    for sigma_mm in (0.5, 1.0, 1.5):
        s = sigma_mm / mm
        dog0 = cv2.GaussianBlur(bg0, (0, 0), s) - cv2.GaussianBlur(bg0, (0, 0), 1.6 * s)
        dog = cv2.GaussianBlur(bg, (0, 0), s) - cv2.GaussianBlur(bg, (0, 0), 1.6 * s)
        inner = (slice(50, -50), slice(50, -50))
        # strongest features dominate the weakest background extremes by far
        assert np.abs(dog0[inner]).max() < 0.35 * np.abs(dog[inner]).max()
    # features are exactly where the GT says: the albedo is darkest near each centre
    for (u, v), a in zip(f.uv_mm, f.semi_major_mm):
        if a < 0.8:
            continue
        c, r = int(u / mm), int(v / mm)
        win = bg[r - 3:r + 4, c - 3:c + 4]
        assert win.mean() < bg0[r - 3:r + 4, c - 3:c + 4].mean()
