"""patient_motion.csv (opticnav.skin.motion_io): the contract's columns, LOST rows, gt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from opticnav.errors import InputError
from opticnav.geometry.rigid import Rigid3
from opticnav.skin.motion_io import MOTION_COLUMNS, MotionRow, read_motion, write_motion


def test_round_trip_and_columns(tmp_path):
    p = Rigid3.from_rodrigues([0.01, -0.02, 0.03], [1.5, -2.25, 10.0])
    rows = [MotionRow(0, "OK", Rigid3(), 250, 0.0), MotionRow(1, "OK", p, 240, 0.071),
            MotionRow(2, "LOST", None, 3, math.nan)]
    assert write_motion(tmp_path / "m.csv", rows) == 3
    lines = (tmp_path / "m.csv").read_text().splitlines()
    assert lines[0] == ",".join(MOTION_COLUMNS)
    assert lines[0] == "frame,x_mm,y_mm,z_mm,rx,ry,rz,status,inliers,residual_mm"
    assert lines[3] == "2,,,,,,,LOST,3,"
    back = read_motion(tmp_path / "m.csv")
    assert [r.frame for r in back] == [0, 1, 2] and [r.status for r in back] == ["OK", "OK",
                                                                                 "LOST"]
    np.testing.assert_array_equal(back[1].world_k_from_reference.t, p.t)
    assert np.abs(back[1].world_k_from_reference.R - p.R).max() < 1e-15
    assert back[2].world_k_from_reference is None and not back[2]
    assert back[1].inliers == 240 and back[1].residual_mm == 0.071


def test_reads_a_phantom_ground_truth(tmp_path):
    (tmp_path / "gt.csv").write_text("frame,x_mm,y_mm,z_mm,rx,ry,rz,breathing_mm,hidden_fraction\n"
                                     "0,0,0,0,0,0,0,0.0,0.1\n1,1,2,3,0,0,0.01,0.5,0.2\n")
    rows = read_motion(tmp_path / "gt.csv")
    assert all(rows) and rows[1].extra == {"breathing_mm": 0.5, "hidden_fraction": 0.2}
    assert rows[1].inliers == -1


@pytest.mark.parametrize("body, field", [
    ("0,0,0,0,0,0,0,MAYBE,1,0\n", "status"),
    ("0,0,0,0,0,0,0,OK,1,0\n0,0,0,0,0,0,0,OK,1,0\n", "frame"),
    ("0,,,,,,,OK,1,0\n", "x_mm"),
    ("0,0,0,zero,0,0,0,OK,1,0\n", "z_mm"),
])
def test_bad_rows_name_the_field(body, field, tmp_path):
    (tmp_path / "m.csv").write_text(",".join(MOTION_COLUMNS) + "\n" + body)
    with pytest.raises(InputError) as e:
        read_motion(tmp_path / "m.csv")
    assert e.value.field == field and "line" in str(e.value)


def test_write_refuses_an_ok_row_without_pose(tmp_path):
    with pytest.raises(ValueError, match="pose"):
        write_motion(tmp_path / "m.csv", [MotionRow(0, "OK", None)])
    assert not (tmp_path / "m.csv").exists()
