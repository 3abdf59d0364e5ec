"""Skin phantom, patient motion: gt/patient_motion.csv is the motion the surface, the
features and the rendered images really make."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from opticnav.geometry.rig import load_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import rotation_angle
from opticnav.io.tables import read_table
from opticnav.phantom.skin import (
    MOTION_HEADER,
    SkinPhantomOptions,
    make_skin_phantom,
    measure_bright_disc_px,
)
from opticnav.phantom.skin_motion import PatientMotion

CONTRACT_MOTION = ["frame", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz"]
XYZ = ("x_mm", "y_mm", "z_mm")


def _xyz(table, frame):
    sel = table["frame"] == frame
    return np.stack([table[c][sel] for c in XYZ], axis=1)


def _motions(gt: Path) -> dict[int, Rigid3]:
    t = read_table(gt / "patient_motion.csv", required=CONTRACT_MOTION,
                   numeric=CONTRACT_MOTION)
    return {int(f): Rigid3.from_rodrigues([t["rx"][i], t["ry"][i], t["rz"][i]],
                                          [t["x_mm"][i], t["y_mm"][i], t["z_mm"][i]])
            for i, f in enumerate(t["frame"])}


def _numeric(path: Path):
    return read_table(path, required=("frame",) + XYZ, numeric=("frame",) + XYZ)


def test_motion_profile_and_pivot():
    rng = np.random.default_rng(0)
    pivot = np.array([3.0, -4.0, 700.0])
    m = PatientMotion.random(9, pivot_mm=pivot, shift_mm=10.0, rotation_rad=np.radians(3.0),
                             rng=rng)
    assert np.allclose(m.world_k_from_reference(0).as_matrix(), np.eye(4))
    last = m.world_k_from_reference(8)
    assert np.degrees(rotation_angle(last.R)) == pytest.approx(3.0)
    # the pivot only translates, by the full shift
    assert np.linalg.norm(last.apply(pivot[None])[0] - pivot) == pytest.approx(10.0)
    s = [m.profile(k) for k in range(9)]
    assert np.all(np.diff(s) > 0) and s[0] == 0.0 and s[-1] == pytest.approx(1.0)
    # smooth: zero velocity at both ends (first step much smaller than the middle one)
    assert s[1] - s[0] < 0.2 * (s[5] - s[4])
    assert PatientMotion.static(5).world_k_from_reference(3).t.tolist() == [0.0, 0.0, 0.0]


def _pair(tmp_path_factory, surface: str, seed: int, *, scale: float):
    """The same phantom static (breathing only) and with patient motion (same seed)."""
    base = dict(surface=surface, image_scale=scale, n_frames=3, supersample=1,
                breathing_amplitude_mm=2.0, breathing_period_s=2.0, frame_interval_s=0.5)
    root = tmp_path_factory.mktemp(f"motion_{surface}")
    make_skin_phantom(root / "static", seed=seed, options=SkinPhantomOptions(**base))
    opts = SkinPhantomOptions(**base, motion="patient")
    make_skin_phantom(root / "moved", seed=seed, options=opts)
    return root / "static", root / "moved", opts


@pytest.fixture(scope="module")
def plane_pair(tmp_path_factory):
    return _pair(tmp_path_factory, "plane", 21, scale=0.25)


@pytest.mark.parametrize("surface", ["plane", "cylinder"])
def test_gt_moves_with_the_written_motion(surface, plane_pair, tmp_path_factory):
    static, moved, opts = (plane_pair if surface == "plane"
                           else _pair(tmp_path_factory, "cylinder", 22, scale=0.06))
    header = (moved / "gt" / "patient_motion.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == CONTRACT_MOTION and header == list(MOTION_HEADER)
    motions = _motions(moved / "gt")
    assert sorted(motions) == [0, 1, 2]
    assert np.allclose(motions[0].as_matrix(), np.eye(4), atol=0)
    last = motions[2]
    assert np.degrees(rotation_angle(last.R)) == pytest.approx(opts.patient_rotation_deg)
    surf_static = json.loads((static / "gt" / "surface.json").read_text())["frames"]
    surf_moved = json.loads((moved / "gt" / "surface.json").read_text())["frames"]
    for name in ("skin_features.csv", "fiducials.csv"):
        a, b = _numeric(static / "gt" / name), _numeric(moved / "gt" / name)
        for k in range(3):
            # x_k = R x_ref + t: the breathing skin of the static phantom, carried rigidly
            expect = motions[k].apply(_xyz(a, k))
            assert np.max(np.abs(_xyz(b, k) - expect)) < 1e-9
            if k == 2:
                # the motion is large: the skin moved by ~10 mm or more
                assert np.min(np.linalg.norm(_xyz(b, k) - _xyz(a, k), axis=1)) > 5.0
    for k in range(3):
        s, m = surf_static[k], surf_moved[k]
        M = motions[k]
        if surface == "plane":
            assert np.allclose(M.R @ s["normal"], m["normal"], atol=1e-12)
            assert np.allclose(M.apply(np.array([s["point_mm"]]))[0], m["point_mm"], atol=1e-9)
        else:
            assert np.allclose(M.R @ s["axis_dir"], m["axis_dir"], atol=1e-12)
            assert np.allclose(M.apply(np.array([s["axis_point_mm"]]))[0],
                               m["axis_point_mm"], atol=1e-9)
            assert m["radius_mm"] == s["radius_mm"]
    bm = read_table(moved / "gt" / "patient_motion.csv", required=("breathing_mm",),
                    numeric=("breathing_mm",))["breathing_mm"]
    assert bm[0] == 0.0 and bm[2] == pytest.approx(2.0)  # half a breathing period


def test_images_show_the_moved_patient(plane_pair):
    """The bright skin markers sit in the images where the moved ground truth projects
    them (and far from where the unmoved one does)."""
    static, moved, _ = plane_pair
    rig = load_rig(moved / "capture" / "rig.yaml")
    fm, fs = _numeric(moved / "gt" / "fiducials.csv"), _numeric(static / "gt" / "fiducials.csv")
    diam = read_table(moved / "gt" / "fiducials.csv", required=("diameter_mm",),
                      numeric=("diameter_mm",))["diameter_mm"]
    err_moved, err_static = [], []
    for cam in rig.cameras:
        img = cv2.imread(str(moved / "capture" / "frames" / "000002" / f"{cam.name}.png"), 0)
        pm, ps = _xyz(fm, 2), _xyz(fs, 2)
        for j, (p, q) in enumerate(zip(pm, ps)):
            g = cam.project(p[None])[0]
            if not cam.in_image(g[None], margin_px=20)[0]:
                continue
            r_px = 0.5 * diam[fm["frame"] == 2][j] * cam.focal_px / cam.world_to_cam(p[None])[0, 2]
            meas = measure_bright_disc_px(img, g, r_px)
            assert meas is not None
            err_moved.append(np.linalg.norm(meas - g))
            err_static.append(np.linalg.norm(meas - cam.project(q[None])[0]))
    assert len(err_moved) >= 20
    assert np.median(err_moved) < 0.3 and np.max(err_moved) < 0.6
    assert np.min(err_static) > 5.0


def test_surface_at_needs_the_motion():
    from opticnav.phantom.skin import surface_at

    with pytest.raises(ValueError, match="motion"):
        surface_at(SkinPhantomOptions(motion="patient", n_frames=3), 1)


@pytest.mark.parametrize("bad", [{"motion": "walk"}, {"patient_shift_mm": -1.0},
                                 {"patient_rotation_deg": 11.0},
                                 {"patient_pivot_depth_mm": 400.0}])
def test_motion_options_validated(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        SkinPhantomOptions(**bad)
