"""SciKit-Surgery calibration files (opticnav.calib.export)."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.calib.export import (
    read_stereo_calibration,
    stereo_file_names,
    write_stereo_calibration,
)
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3

# -- SciKit-Surgery calibration files --------------------------------------------------

def stereo_rig() -> Rig:
    Kl = np.array([[800.123456, 0, 320.5], [0, 801.25, 240.75], [0, 0, 1]])
    Kr = np.array([[790.0, 0, 310.0], [0, 791.0, 250.0], [0, 0, 1]])
    left = Camera("left", 640, 480, Kl, np.array([0.1, -0.05, 0.001, -0.002, 0.01]))
    r_from_l = Rigid3.from_rodrigues(np.array([0.01, -0.2, 0.005]), np.array([-110.0, 1.5, 8.0]))
    right = Camera("right", 640, 480, Kr, np.array([-0.1, 0.02, 0.0, 0.0, 0.0]), r_from_l)
    return Rig((left, right))


def test_stereo_calibration_round_trip(tmp_path):
    rig = stereo_rig()
    files = write_stereo_calibration(rig, tmp_path, fmt="%.18e")
    assert sorted(p.name for p in files.values()) == sorted(stereo_file_names().values())
    back = read_stereo_calibration(tmp_path, (640, 480))
    assert back.names == ["left", "right"]
    for name in ("left", "right"):
        np.testing.assert_allclose(back[name].K, rig[name].K, rtol=1e-15)
        np.testing.assert_allclose(back[name].dist, rig[name].dist, rtol=1e-15)
    np.testing.assert_allclose(back.b_from_a("left", "right").as_matrix(),
                               rig.b_from_a("left", "right").as_matrix(), atol=1e-12)
    assert back.baseline_mm("left", "right") == pytest.approx(rig.baseline_mm("left", "right"))


def test_stereo_files_as_sksurgery_writes_them(tmp_path):
    rig = stereo_rig()
    write_stereo_calibration(rig, tmp_path)
    text = (tmp_path / "calib.left.intrinsics.txt").read_text()
    assert text.splitlines()[0] == "800.12345600 0.00000000 320.50000000"
    dist = np.loadtxt(tmp_path / "calib.left.distortion.txt")
    assert dist.shape == (5,)  # one line of 5, as savetxt of a (1, 5) array
    l2r = np.loadtxt(tmp_path / "calib.l2r.txt")
    np.testing.assert_allclose(l2r, rig.b_from_a("left", "right").as_matrix(), atol=1e-8)
    # right_from_left: a point in the left frame maps to the right frame's coordinates
    x_left = np.array([5.0, -3.0, 400.0])
    x_world = x_left  # left is the world
    np.testing.assert_allclose(l2r[:3, :3] @ x_left + l2r[:3, 3],
                               rig["right"].world_to_cam(x_world[None])[0], atol=1e-5)
    # the essential and fundamental files satisfy the epipolar constraint
    F = np.loadtxt(tmp_path / "calib.fundamental.txt")
    ul = rig["left"].project(x_world[None])
    ur = rig["right"].project(x_world[None])
    # distortion moves pixels; compare undistorted ones
    ul = rig["left"].undistort_points(ul)[0]
    ur = rig["right"].undistort_points(ur)[0]
    assert abs(np.append(ur, 1) @ F @ np.append(ul, 1)) < 1e-3
    back = read_stereo_calibration(tmp_path, {"cam_l": (640, 480), "cam_r": (640, 480)},
                                   names=("cam_l", "cam_r"))
    assert back.names == ["cam_l", "cam_r"] and back["cam_l"].size == (640, 480)


def test_stereo_calibration_bad_files(tmp_path):
    write_stereo_calibration(stereo_rig(), tmp_path)
    (tmp_path / "calib.right.intrinsics.txt").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match=r"calib\.right\.intrinsics\.txt: expected 3x3 values"):
        read_stereo_calibration(tmp_path, (640, 480))
    (tmp_path / "calib.right.intrinsics.txt").unlink()
    with pytest.raises(InputError, match=r"calib\.right\.intrinsics\.txt: intrinsics file not"):
        read_stereo_calibration(tmp_path, (640, 480))
    (tmp_path / "calib.l2r.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 2 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"calib\.l2r\.txt: not a rigid transform"):
        read_stereo_calibration(tmp_path, (640, 480))
    (tmp_path / "calib.l2r.txt").write_text("a b\n")
    with pytest.raises(InputError, match=r"calib\.l2r\.txt: not a numeric"):
        read_stereo_calibration(tmp_path, (640, 480))
