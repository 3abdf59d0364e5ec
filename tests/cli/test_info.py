"""``opticnav info``: tables on stdout, problems on stderr and exit 2."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3

W, H = 40, 30


def stereo_rig() -> Rig:
    K = np.array([[500.0, 0, 19.5], [0, 510.0, 14.5], [0, 0, 1]])
    a = np.radians(10.0)
    R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    left = Camera("left", W, H, K, np.array([0.1, -0.02, 0.001, 0.0, 0.0]))
    right = Camera("right", W, H, K, np.zeros(5), Rigid3(R, np.array([-120.0, 0, 0])))
    return Rig((left, right))


def make_capture(root, n=2):
    root.mkdir()
    save_rig(stereo_rig(), root / "rig.yaml")
    for f in range(n):
        d = root / "frames" / f"{f:06d}"
        d.mkdir(parents=True)
        for cam in ("left", "right"):
            cv2.imwrite(str(d / f"{cam}.png"), np.full((H, W), 7, np.uint8))
    return root


def test_info_capture(tmp_path, capsys):
    root = make_capture(tmp_path / "cap", n=3)
    (root / "rois.json").write_text(json.dumps({"left": [[1, 2, 10, 10]]}))
    assert main(["info", str(root)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    for s in ("left", "right", "40x30", "500.00", "510.00", "19.50", "14.50", "0.1 -0.02 0.001",
              "left|right", "120.00", "10.00", "frame count", "3 (frames 0..2)",
              "[1, 2, 10, 10]", "whole image", "no problems found"):
        assert s in out, s


def test_info_bare_rig(tmp_path, capsys):
    save_rig(stereo_rig(), tmp_path / "rig.yaml")
    assert main(["info", str(tmp_path / "rig.yaml")]) == 0
    out, _ = capsys.readouterr()
    assert "120.00" in out and "Camera pairs" in out


def test_info_reports_problems(tmp_path, capsys):
    root = make_capture(tmp_path / "cap")
    (root / "frames" / "000001" / "right.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    cv2.imwrite(str(root / "frames" / "000000" / "left.png"), np.zeros((H, W + 1), np.uint8))
    assert main(["info", str(root)]) == 2
    out, err = capsys.readouterr()
    assert "Cameras" in out
    assert "000001/right.png: corrupt PNG" in err
    assert "000000/left.png: image is 41x30 pixels but camera 'left'" in err
    assert "2 problem(s) found" in err


def test_info_max_problems(tmp_path, capsys):
    root = make_capture(tmp_path / "cap", n=3)
    for f in range(3):
        (root / "frames" / f"{f:06d}" / "left.png").write_bytes(b"junk")
    assert main(["info", "--quick", "--max-problems", "1", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.count("problem: ") == 1 and "and 2 more" in err


@pytest.mark.parametrize("setup, match", [
    ("missing", "capture folder not found"),
    ("no_frames", "no frames/ folder and no videos"),
    ("bad_rois", "rois.json: field 'middle': unknown camera"),
    ("bad_folder", "frame folder name 'abc' is not an integer"),
    ("bad_rig", "rig.yaml"),
])
def test_info_bad_input_exits_2(tmp_path, capsys, setup, match):
    root = tmp_path / "cap"
    if setup != "missing":
        make_capture(root)
    if setup == "no_frames":
        import shutil

        shutil.rmtree(root / "frames")
    elif setup == "bad_rois":
        (root / "rois.json").write_text('{"middle": [[0, 0, 1, 1]]}')
    elif setup == "bad_folder":
        (root / "frames" / "abc").mkdir()
    elif setup == "bad_rig":
        (root / "rig.yaml").write_text("%YAML:1.0\n---\nunits: mm\n")
    assert main(["info", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("opticnav info: error:")
    assert match in err


def test_info_calibration_recording(tmp_path, capsys):
    root = make_capture(tmp_path / "calib")
    (root / "rig.yaml").unlink()
    assert main(["info", str(root)]) == 2  # no rig and no board.json: a problem
    assert "rig.yaml: rig file not found" in capsys.readouterr().err
    (root / "board.json").write_text('{"type": "chessboard", "inner_corners": [9, 6], '
                                     '"square_mm": 25.0}')
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "calibration recording" in out and "left, right" in out


def test_info_video_capture(tmp_path, capsys):
    root = tmp_path / "cap"
    root.mkdir()
    save_rig(stereo_rig(), root / "rig.yaml")
    for cam in ("left", "right"):
        w = cv2.VideoWriter(str(root / f"{cam}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10,
                            (W, H), True)
        for i in range(3):
            w.write(np.full((H, W, 3), 50 * i, np.uint8))
        w.release()
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "one video per camera" in out and "3 (frames 0..2)" in out
