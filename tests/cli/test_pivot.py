"""``opticnav pivot``: matrices, folders, bodies.csv / poses.csv, RANSAC, bad input, NDI data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.cli.main import main
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.bodies import BodyRow, load_tip, write_bodies
from opticnav.markers.poses_io import PoseRow, write_poses

NDI = SHARED_DATA / "sksurgery_pivot_calibration_ndi"
TIP = np.array([10.0, -150.0, 5.0])
PIVOT = np.array([30.0, 20.0, -700.0])


def pivot_poses(n=60, seed=0, noise_mm=0.0) -> np.ndarray:
    """world_from_body poses pivoting about PIVOT with the tip at TIP (body frame)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = Rigid3.from_rodrigues(rng.normal(0, 0.4, 3), np.zeros(3)).R
        t = PIVOT - R @ TIP + rng.normal(0, noise_mm, 3)
        out.append(Rigid3(R, t).as_matrix())
    return np.array(out)


def write_matrices(path: Path, T: np.ndarray) -> Path:
    np.savetxt(path, T.reshape(-1, 4), header="stacked 4x4 matrices")
    return path


def test_matrix_file_exact(tmp_path, capsys):
    src = write_matrices(tmp_path / "poses.txt", pivot_poses())
    out = tmp_path / "tip.json"
    assert main(["pivot", str(src), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    np.testing.assert_allclose(d["tip_body_mm"], TIP, atol=1e-6)
    np.testing.assert_allclose(d["pivot_world_mm"], PIVOT, atol=1e-6)
    assert d["residual_mm"] < 1e-6 and d["method"] == "algebraic" and d["n_poses"] == 60
    np.testing.assert_allclose(load_tip(out), TIP, atol=1e-6)
    text = capsys.readouterr().out
    assert "tip_body = (10.000, -150.000, 5.000) mm" in text


def test_folder_of_matrix_files(tmp_path):
    T = pivot_poses(n=12, seed=1)
    folder = tmp_path / "PivotCalibration"
    folder.mkdir()
    for i, m in enumerate(T):
        np.savetxt(folder / f"{i:04d}.txt", m)
    out = tmp_path / "tip.json"
    assert main(["pivot", str(folder), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["n_poses"] == 12
    np.testing.assert_allclose(d["tip_body_mm"], TIP, atol=1e-6)


def test_bodies_and_poses_csv_selection(tmp_path):
    T = pivot_poses(n=30, seed=2, noise_mm=0.2)
    other = pivot_poses(n=5, seed=3)
    rows = [BodyRow(i, "Pointer", Rigid3.from_matrix(m), 0.1, 4, ("left", "right"))
            for i, m in enumerate(T)]
    rows += [BodyRow(i, "Reference", Rigid3.from_matrix(m), 0.1, 3, ("left",))
             for i, m in enumerate(other)]
    bodies = tmp_path / "bodies.csv"
    write_bodies(bodies, rows)
    out = tmp_path / "tip.json"
    assert main(["pivot", str(bodies), "--body", "Pointer", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["n_poses"] == 30
    assert np.linalg.norm(np.array(d["tip_body_mm"]) - TIP) < 1.0
    assert 0.05 < d["residual_mm"] < 0.5
    poses = tmp_path / "poses.csv"
    write_poses(poses, [PoseRow(i, 7, Rigid3.from_matrix(m)) for i, m in enumerate(T)])
    assert main(["pivot", str(poses), "--out", str(out)]) == 0  # a single marker: no selection
    assert json.loads(out.read_text())["source"].endswith("(marker 7)")


def test_ransac_rejects_slipped_poses(tmp_path, capsys):
    T = pivot_poses(n=80, seed=4, noise_mm=0.1)
    T[::5, :3, 3] += np.array([15.0, -10.0, 5.0])  # the tip slipped in 20% of the poses
    src = write_matrices(tmp_path / "p.txt", T)
    out = tmp_path / "tip.json"
    assert main(["pivot", str(src), "--ransac", "--ransac-iterations", "50",
                 "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["method"] == "ransac" and d["n_inliers"] == 64
    assert np.linalg.norm(np.array(d["tip_body_mm"]) - TIP) < 0.2
    assert d["residual_mm"] < d["algebraic"]["residual_mm"]
    assert "RANSAC:" in capsys.readouterr().out


@pytest.mark.parametrize("content, args, match", [
    ("1 2 3\n", [], "rows of 4 values"),
    ("nope\n", [], "not a text file"),
    (None, ["--body", "X"], "select rows"),
])
def test_bad_input_exits_2(tmp_path, capsys, content, args, match):
    src = tmp_path / "p.txt"
    src.write_text(content if content is not None else
                   "\n".join(" ".join(map(str, r)) for r in pivot_poses(4).reshape(-1, 4)))
    assert main(["pivot", str(src), *args]) == 2
    assert match in capsys.readouterr().err


def test_bad_selection_and_degenerate_exit_2(tmp_path, capsys):
    bodies = tmp_path / "bodies.csv"
    write_bodies(bodies, [BodyRow(0, "A", Rigid3()), BodyRow(0, "B", Rigid3())])
    assert main(["pivot", str(bodies)]) == 2
    assert "choose one with --body" in capsys.readouterr().err
    assert main(["pivot", str(bodies), "--body", "C"]) == 2
    assert "no body 'C'" in capsys.readouterr().err
    # rotations about one axis only: the tip is not determined
    rot = [Rigid3.from_rodrigues(np.array([0, 0, a]), np.array([1.0, 2, 3])).as_matrix()
           for a in np.linspace(0, 1, 10)]
    src = write_matrices(tmp_path / "axis.txt", np.array(rot))
    assert main(["pivot", str(src)]) == 2
    assert "do not determine the tip" in capsys.readouterr().err
    assert main(["pivot", str(tmp_path / "missing.txt")]) == 2
    assert main(["pivot", str(src), "--ransac-threshold-mm", "0"]) == 2


def test_real_ndi_recording(tmp_path, capsys):
    f = NDI / "pivot_matrices_all.txt"
    if not f.is_file():
        pytest.skip(f"{NDI} absent: real pivot recording not available")
    out = tmp_path / "tip.json"
    assert main(["pivot", str(f), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    # SciKit-Surgery's regression values for the algebraic one-step method
    assert d["n_poses"] == 1151
    assert d["residual_mm"] == pytest.approx(1.838, abs=1e-3)
    np.testing.assert_allclose(d["tip_body_mm"], [-14.476, 395.143, -7.558], atol=1e-3)
    np.testing.assert_allclose(d["pivot_world_mm"], [-805.285, -85.448, -2112.066], atol=1e-3)
    assert main(["pivot", str(f), "--ransac", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["method"] == "ransac" and r["residual_mm"] < d["residual_mm"]
    folder = NDI / "PivotCalibration"
    if folder.is_dir():
        assert main(["pivot", str(folder), "--out", str(out)]) == 0
        assert json.loads(out.read_text())["residual_mm"] == pytest.approx(1.838, abs=1e-3)
    rank = NDI / "test_case_data_rank_deficient.txt"
    if rank.is_file():  # not a rigid pose (last row not 0 0 0 1): bad input
        capsys.readouterr()
        assert main(["pivot", str(rank)]) == 2
        assert "last row" in capsys.readouterr().err
