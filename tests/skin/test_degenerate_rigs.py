"""Skin pipeline on degenerate input the fuzz found: turned cameras, shared centres, tiny ROIs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _fuzz import base_rig, make_base_capture
from opticnav.cli.main import main
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues
from opticnav.skin.matching import pair_rectification
from opticnav.skin.mser import detect_mser


def _look_at(centre, target, roll_rad):
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    R = matrix_from_rodrigues(np.array([0.0, 0.0, roll_rad])) @ R  # turned about its axis
    return Rigid3(R, -R @ centre)


@pytest.mark.parametrize("roll_deg", [0, 35, 60, 90, 120, 150, 180, 240, 300])
def test_pair_with_a_turned_camera_rectifies(roll_deg):
    """Camera b turned about its own axis: rows agree after rectification, whatever the roll.

    The orientation used to be chosen from the plain baseline; cv2.stereoRectify judges
    it after half the relative rotation, and called some of these pairs vertical.
    """
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    target = np.array([0.0, 0.0, 650.0])
    a = Camera("a", 640, 480, K, np.zeros(5), _look_at(np.zeros(3), target, 0.0))
    b = Camera("b", 640, 480, K, np.zeros(5),
               _look_at(np.array([200.0, 40.0, 0.0]), target, np.radians(roll_deg)))
    r = pair_rectification(a, b)
    rng = np.random.default_rng(roll_deg)
    pts = np.column_stack([rng.uniform(-60, 60, 40), rng.uniform(-60, 60, 40),
                           rng.uniform(600, 700, 40)])
    ra, rb = r.to_rectified(a.project(pts), "a"), r.to_rectified(b.project(pts), "b")
    np.testing.assert_allclose(ra[:, 1], rb[:, 1], atol=1e-6)
    lo, hi = r.disparity_range(550, 750)
    d = ra[:, 0] - rb[:, 0]
    assert np.all((d >= lo) & (d <= hi))


def test_skin_on_a_rig_whose_cameras_share_a_centre(tmp_path, capsys):
    cap = make_base_capture(tmp_path / "capture")
    rig = base_rig()
    cams = list(rig.cameras)
    cams[2] = Camera("cam3", 64, 48, cams[2].K, cams[2].dist, cams[0].cam_from_world)
    save_rig(Rig(tuple(cams)), cap / "rig.yaml")
    out = tmp_path / "out"
    assert main(["skin", str(cap), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert str(cap / "rig.yaml") in err and "cam1|cam3" in err and "share a centre" in err
    assert not out.exists()  # nothing half-written


@pytest.mark.parametrize("box", [[0, 0, 1, 1], [5, 5, 2, 2], [63, 47, 1, 1], [0, 0, 64, 2]])
def test_mser_in_a_tiny_roi_finds_nothing_and_does_not_fail(box):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (48, 64), dtype=np.uint8)
    mask = np.zeros_like(img)
    x, y, w, h = box
    mask[y:y + h, x:x + w] = 255
    kp = detect_mser(img, mask=mask)  # cv2.MSER raised "Input image is too small"
    assert len(kp) == 0


def test_skin_with_tiny_rois(tmp_path):
    cap = make_base_capture(tmp_path / "capture")
    (cap / "rois.json").write_text(json.dumps({"cam1": [[0, 0, 1e-300, 1e-300]],
                                               "cam2": [[5, 5, 1, 2]]}))
    for det in ("mser", "surf"):
        assert main(["skin", str(cap), "--out", str(tmp_path / det), "--quiet",
                     "--detector", det]) == 0
