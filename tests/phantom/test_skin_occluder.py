"""Skin phantom, occluder: the hidden share of the patch written to the ground truth is what
the rendered images hide; features it hides are not listed as visible."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.geometry.rig import load_rig
from opticnav.io.tables import read_table
from opticnav.phantom.skin import (
    OCCLUDER_HEADER,
    OCCLUSION_HEADER,
    SkinPhantomOptions,
    make_skin_phantom,
    surface_at,
)
from opticnav.phantom.skin_occluder import OccluderOptions, solve_diameter

SCALE = 0.2
BASE = dict(surface="plane", image_scale=SCALE, n_frames=2, supersample=1)


def _image(root: Path, frame: int, cam: str) -> np.ndarray:
    return cv2.imread(str(root / "capture" / "frames" / f"{frame:06d}" / f"{cam}.png"), 0)


def _patch_pixels(cam, surf, patch_mm):
    """Per pixel: inside the skin patch (mask) and its skin area (weight, mm^2 / px)."""
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    px = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(float)
    o, d = cam.rays(px)
    t = surf.intersect(cam.center_world, d)
    p = o + t[:, None] * d
    uv = surf.uv(p)
    u0, u1, v0, v1 = patch_mm
    inside = (uv[:, 0] > u0) & (uv[:, 0] < u1) & (uv[:, 1] > v0) & (uv[:, 1] < v1)
    cos = np.abs(np.einsum("ij,ij->i", d, surf.normal_at(p)))
    area = t ** 2 / np.maximum(cos, 1e-6)  # footprint of one pixel, up to a constant
    return inside.reshape(cam.height, cam.width), area.reshape(cam.height, cam.width)


def measured_fractions(clear: Path, occluded: Path, options: SkinPhantomOptions):
    """{(frame, cam): (occluded, shadowed, hidden)} measured from the two renders: skin
    pixels of the patch that changed; dark ones are shadow, the others the shaft."""
    rig = load_rig(clear / "capture" / "rig.yaml")
    out = {}
    for fr in range(options.n_frames):
        surf = surface_at(options, fr)
        for cam in rig.cameras:
            a = _image(clear, fr, cam.name).astype(np.int16)
            b = _image(occluded, fr, cam.name).astype(np.int16)
            inside, area = _patch_pixels(cam, surf, options.patch_mm)
            # half the contrast of the black shaft (~28 DN) and of its shadow (~2 DN) on
            # the skin (~110 DN): unbiased by the blurred edges
            changed = cv2.medianBlur((np.abs(a - b) > 0.5 * np.maximum(a - 15, 0)).astype(
                np.uint8), 3).astype(bool)
            shadow = changed & (b < 12)
            w = area[inside].sum()
            occl = (area * (changed & ~shadow & inside)).sum() / w
            shad = (area * (shadow & inside)).sum() / w
            out[(fr, cam.name)] = (occl, shad, occl + shad)
    return out


def _written(root: Path):
    t = read_table(root / "gt" / "occlusion.csv", required=OCCLUSION_HEADER,
                   numeric=("frame", "hidden_fraction", "occluded_fraction",
                            "shadowed_fraction"))
    return {(int(t["frame"][i]), t["camera"][i]):
            (t["occluded_fraction"][i], t["shadowed_fraction"][i], t["hidden_fraction"][i])
            for i in range(len(t["frame"]))}


@pytest.fixture(scope="module")
def clear(tmp_path_factory):
    root = tmp_path_factory.mktemp("occ") / "clear"
    make_skin_phantom(root, seed=41, options=SkinPhantomOptions(**BASE))
    return root


TARGETS = {None: OccluderOptions(),  # the default shaft, swept over two frames
           0.3: OccluderOptions(hidden_fraction=0.3, sweep_mm=(-20.0, 20.0)),
           0.85: OccluderOptions(hidden_fraction=0.85, sweep_mm=(0.0, 0.0))}


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    """{target: (root, options)}, rendered once; the targets' phantoms have one frame (the
    clear phantom's frame 0 is the same scene: static, same noise streams)."""
    cache = {}

    def get(target):
        if target not in cache:
            opts = SkinPhantomOptions(**{**BASE, "n_frames": 2 if target is None else 1},
                                      occluder=TARGETS[target])
            root = tmp_path_factory.mktemp("occ") / f"occ_{target}"
            make_skin_phantom(root, seed=41, options=opts)
            cache[target] = root, opts
        return cache[target]

    return get


@pytest.mark.parametrize("target", [None, 0.3, 0.85])
def test_hidden_fraction_matches_images(target, clear, occluded):
    root, opts = occluded(target)
    written = _written(root)
    measured = measured_fractions(clear, root, opts)
    assert set(written) == set(measured) and len(written) == opts.n_frames * 4
    for key, w in written.items():
        m = measured[key]
        assert abs(m[2] - w[2]) < 0.015, (key, m, w)  # hidden
        if target is None:  # a thin shaft: its dark flanks are not mistaken for shadow
            assert abs(m[0] - w[0]) < 0.015, (key, m, w)  # occluded by the shaft
    # both the shaft and its shadow hide skin
    assert np.mean([w[0] for w in written.values()]) > 0.03
    assert np.mean([w[1] for w in written.values()]) > 0.02
    motion = read_table(root / "gt" / "patient_motion.csv", required=("hidden_fraction",),
                        numeric=("frame", "hidden_fraction"))
    per_frame = [np.mean([written[(fr, c)][2] for c in ("cam1", "cam2", "cam3", "cam4")])
                 for fr in range(opts.n_frames)]
    assert np.allclose(motion["hidden_fraction"], per_frame)
    summary = json.loads((root / "gt" / "phantom.json").read_text())["summary"]
    if target is not None:
        assert max(per_frame) == pytest.approx(target, abs=0.01)
        if target > 0.8:
            assert min(per_frame) >= 0.8
            # the images agree: >= 80 % hidden in every camera on average
            assert np.mean([measured[k][2] for k in measured]) >= 0.8
        assert summary["occluder_diameter_mm"] > 10.0
    header = (root / "gt" / "occluder.csv").read_text().splitlines()[0].split(",")
    assert header == list(OCCLUDER_HEADER)


def test_visible_column_leaves_out_hidden_features(clear, occluded):
    root, opts = occluded(0.3)
    rig = load_rig(root / "capture" / "rig.yaml")
    cols = ("frame", "x_mm", "y_mm", "z_mm", "diameter_mm")
    a = read_table(clear / "gt" / "skin_features.csv", required=cols + ("visible",),
                   numeric=cols)
    b = read_table(root / "gt" / "skin_features.csv", required=cols + ("visible",),
                   numeric=cols)
    n_hidden = n_kept = 0
    for cam in rig.cameras:
        img_a = _image(clear, 0, cam.name).astype(np.int16)
        img_b = _image(root, 0, cam.name).astype(np.int16)
        changed = np.abs(img_a - img_b) > 12
        for i in np.flatnonzero(a["frame"] == 0):
            was = cam.name in a["visible"][i].split("|")
            now = cam.name in b["visible"][i].split("|")
            assert not (now and not was)
            if not was:
                continue
            p = np.array([[a["x_mm"][i], a["y_mm"][i], a["z_mm"][i]]])
            x, y = np.rint(cam.project(p)[0]).astype(int)
            r = 0.5 * a["diameter_mm"][i] * cam.focal_px / cam.world_to_cam(p)[0, 2]
            if now:
                n_kept += 1
                h = int(np.floor(0.5 * r))  # (the sensor's blur spreads the shaft's edge)
                assert not changed[y - h:y + h + 1, x - h:x + h + 1].any()
            else:
                n_hidden += 1  # something hides each one left out, or comes within the margin
                h = int(np.ceil(r + opts.visible_margin_px)) + 1
                assert changed[y - h:y + h + 1, x - h:x + h + 1].any()
    assert n_hidden > 50 and n_kept > 300


def test_solve_diameter():
    assert solve_diameter(lambda d: d / 100.0, 0.37) == pytest.approx(37.0, abs=0.05)
    with pytest.raises(ValueError, match="hidden_fraction"):
        solve_diameter(lambda d: 0.5 * d / 300.0, 0.9)


@pytest.mark.parametrize("bad", [{"diameter_mm": 0.5}, {"height_mm": (60.0,)},
                                 {"height_mm": (10.0, 120.0)}, {"sweep_mm": (0.0, 500.0)},
                                 {"angle_deg": 100.0}, {"albedo": 1.5},
                                 {"hidden_fraction": 1.0}, {"hidden_fraction": 0.0}])
def test_occluder_options_validated(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        OccluderOptions(**bad)


def test_from_settings():
    o = SkinPhantomOptions.from_settings({"occluder.sweep_mm": (0, 0), "n_frames": 2})
    assert o.occluder == OccluderOptions(sweep_mm=(0.0, 0.0)) and o.n_frames == 2
    assert SkinPhantomOptions.from_settings({"occluder": True}).occluder == OccluderOptions()
    assert SkinPhantomOptions.from_settings({"occluder": False}).occluder is None
    for bad, field in [({"occluder.colour": 1}, "colour"), ({"nope": 1}, "nope"),
                       ({"occluder": False, "occluder.diameter_mm": 5}, "occluder"),
                       ({"surface.x": 1}, "surface")]:
        with pytest.raises(ValueError, match=field):
            SkinPhantomOptions.from_settings(bad)


def test_cli_patient_motion_and_occluder(tmp_path, capsys):
    out = tmp_path / "ph"
    assert main(["phantom", "skin", str(out), "--seed", "3", "--frames", "2",
                 "--motion", "patient", "--hidden-fraction", "0.3", "--texture", "pores",
                 "--set", "image_scale=0.05", "--set", "supersample=1",
                 "--set", "occluder.sweep_mm=(-10, 10)"]) == 0
    assert "2 frames" in capsys.readouterr().out
    for f in ("patient_motion.csv", "occlusion.csv", "occluder.csv", "skin_features.csv"):
        assert (out / "gt" / f).is_file()
    ph = json.loads((out / "gt" / "phantom.json").read_text())
    assert ph["options"]["motion"] == "patient" and ph["options"]["texture"] == "pores"
    assert ph["options"]["occluder"]["hidden_fraction"] == 0.3
    # bad input: exit 2, the field named, nothing written
    bad = tmp_path / "bad"
    assert main(["phantom", "skin", str(bad), "--seed", "3", "--hidden-fraction", "1.5",
                 "--set", "image_scale=0.05"]) == 2
    assert "hidden_fraction" in capsys.readouterr().err
    assert not bad.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ph"]
