import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.errors import InputError
from opticnav.evaluation.poses import (
    PoseTrack,
    evaluate_marker,
    homography_error,
    read_poses,
    rig_triangulation_error,
    square_corner_frames,
)
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues, rodrigues_from_matrix
from opticnav.io.atomic import write_csv

HEADER = ["frame", "marker_id", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz",
          "triangulation_error_mm", "cameras"]


def square_with_diagonals(side=100.0, step=0.666):
    c = np.array([[0, 0], [side, 0], [side, side], [0, side]], float)
    path = [c[0], c[1], c[2], c[3], c[0], c[2], c[1], c[3]]
    pts = []
    for a, b in zip(path[:-1], path[1:]):
        n = max(2, int(np.linalg.norm(b - a) / step))
        pts.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
    pts.append(path[-1][None])
    return np.concatenate(pts)


def world_track(xy, world_from_platform):
    P = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
    pos = world_from_platform.apply(P)
    rots = np.repeat(world_from_platform.R[None], len(xy), axis=0)
    return PoseTrack(np.arange(len(xy)), pos, rots)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rigid_offset_removed_by_alignment(seed):
    rng = np.random.default_rng(seed)
    truth = world_track(square_with_diagonals(), Rigid3.from_rodrigues(
        rng.normal(0, 0.3, 3), [0, 0, 600]))
    off = Rigid3.from_rodrigues(rng.normal(0, 0.01, 3), rng.normal(0, 2, 3))
    noise = rng.normal(0, 0.1, truth.positions_mm.shape)
    tracked = PoseTrack(truth.frames, off.apply(truth.positions_mm) + noise,
                        np.einsum("ij,njk->nik", off.R, truth.rotations))
    r = evaluate_marker(tracked, truth, marker_id=0, xy_platform=True)
    assert r.detection_rate == 1.0
    assert r.error_mm["mean"] > 1.0  # the offset is there without alignment
    # after alignment only the noise is left: rms of a 3-D N(0, 0.1) vector is 0.1*sqrt(3)
    assert r.aligned_error_mm["rms"] == pytest.approx(0.1 * np.sqrt(3), rel=0.1)
    assert r.aligned_rotation_error_deg["max"] < 0.05  # alignment fitted on noisy points
    assert r.rotation_error_deg["median"] == pytest.approx(
        np.degrees(np.linalg.norm(rodrigues_from_matrix(off.R))), rel=1e-6)
    assert all(s == pytest.approx(1.0, abs=0.01) for s in r.axis_scale)
    # in-plane noise is 0.1*sqrt(2); the four noisy corners add to it through H
    assert 0.1 < r.homography_error_mm["rms"] < 0.35


def test_homography_removes_projective_distortion():
    xy = square_with_diagonals()
    truth = world_track(xy, Rigid3(np.eye(3), [0, 0, 600]))
    # a projective warp of the platform plane is undone exactly by the homography
    H = np.array([[1.02, 0.01, 3], [-0.02, 0.98, -1], [1e-4, -5e-5, 1]])
    h = np.c_[xy, np.ones(len(xy))] @ H.T
    warped = h[:, :2] / h[:, 2:]
    tracked = world_track(warped, Rigid3(np.eye(3), [0, 0, 600]))
    ci = square_corner_frames(truth.positions_mm)
    e = homography_error(tracked.positions_mm, truth.positions_mm, ci)
    assert e.max() < 1e-4
    assert np.linalg.norm(tracked.positions_mm - truth.positions_mm, axis=1).max() > 1.0


def test_square_corners_found():
    xy = square_with_diagonals(side=80)
    truth = world_track(xy, Rigid3(matrix_from_rodrigues([0.2, 0.1, 0]), [5, 5, 500]))
    ci = square_corner_frames(truth.positions_mm)
    got = sorted(map(tuple, np.round(xy[ci])))
    assert got == sorted([(0.0, 0.0), (80.0, 0.0), (80.0, 80.0), (0.0, 80.0)])


def test_detection_rate_and_missing(tmp_path):
    xy = square_with_diagonals()
    truth = world_track(xy, Rigid3(np.eye(3), [0, 0, 600]))
    keep = np.arange(len(xy)) % 10 != 0
    tracked = PoseTrack(truth.frames[keep], truth.positions_mm[keep], truth.rotations[keep])
    r = evaluate_marker(tracked, truth, marker_id=3)
    assert r.detection_rate == pytest.approx(keep.mean())
    assert r.error_mm["max"] < 1e-9
    r0 = evaluate_marker(None, truth, marker_id=3)
    assert r0.detection_rate == 0.0 and r0.error_mm["n"] == 0


def _write(path, track, mid=0):
    rows = [[int(f), mid, *p, *rodrigues_from_matrix(R), 0.0, "left|right"]
            for f, p, R in zip(track.frames, track.positions_mm, track.rotations)]
    write_csv(path, HEADER, rows)


def test_cli_roundtrip_and_bad_input(tmp_path, capsys):
    xy = square_with_diagonals()
    truth = world_track(xy, Rigid3.from_rodrigues([0.1, 0.2, 0.3], [0, 0, 600]))
    _write(tmp_path / "gt.csv", truth)
    _write(tmp_path / "poses.csv", truth)
    back = read_poses(tmp_path / "gt.csv")[0]
    assert np.abs(back.rotations - truth.rotations).max() < 1e-12
    assert main(["evaluate", str(tmp_path / "poses.csv"), str(tmp_path / "gt.csv"),
                 "--xy-platform", "--out", str(tmp_path / "ev")]) == 0
    assert (tmp_path / "ev" / "evaluation.json").is_file()
    (tmp_path / "bad.csv").write_text("frame,marker_id,x_mm\n0,0,1\n")
    assert main(["evaluate", str(tmp_path / "bad.csv"), str(tmp_path / "gt.csv")]) == 2
    assert "bad.csv" in capsys.readouterr().err
    (tmp_path / "nan.csv").write_text(",".join(HEADER) + "\n0,0,x,0,0,0,0,0,0,a\n")
    with pytest.raises(InputError, match="x_mm"):
        read_poses(tmp_path / "nan.csv")


def test_xy_platform_needs_the_whole_square(tmp_path, capsys):
    xy = square_with_diagonals()[:200]  # only part of the first side and a bit more
    truth = world_track(xy, Rigid3(np.eye(3), [0, 0, 600]))
    with pytest.raises(ValueError, match="square"):
        square_corner_frames(truth.positions_mm)
    _write(tmp_path / "gt.csv", truth)
    assert main(["evaluate", str(tmp_path / "gt.csv"), str(tmp_path / "gt.csv"),
                 "--xy-platform"]) == 2
    err = capsys.readouterr().err
    assert "gt.csv" in err and "square" in err


# -- rig_triangulation_error ------------------------------------------------------------

def _stereo(f=1400.0, baseline=123.0, dist=None):
    K = np.array([[f, 0, 959.5], [0, f, 539.5], [0, 0, 1]])
    d = np.zeros(5) if dist is None else np.asarray(dist)
    return Rig((Camera("left", 1920, 1080, K, d),
                Camera("right", 1920, 1080, K, d, Rigid3(np.eye(3), [-baseline, 0, 0]))))


def test_rig_triangulation_error_zero_for_the_true_rig():
    rig = _stereo(dist=[-0.1, 0.05, 0.001, -0.001, 0.0])
    P = np.random.default_rng(0).uniform([-80, -60, 500], [80, 60, 700], (200, 3))
    e = rig_triangulation_error(rig, rig, P, a="left", b="right")
    assert e.shape == (200,) and np.nanmax(e) < 1e-9


def test_rig_triangulation_error_of_a_focal_error_is_the_depth_scale():
    """Parallel rig, no distortion: z = f b / d, so a focal error eps gives z' = z (1 + eps)
    while x = (u - cx) z / f is unchanged: the error is exactly z * eps."""
    eps = 2e-4
    true, est = _stereo(), _stereo(f=1400.0 * (1 + eps))
    P = np.random.default_rng(1).uniform([-80, -60, 500], [80, 60, 700], (100, 3))
    e = rig_triangulation_error(est, true, P, a="left", b="right")
    np.testing.assert_allclose(e, P[:, 2] * eps, rtol=1e-6)
    # outside the image: NaN
    far = rig_triangulation_error(est, true, [[5000.0, 0, 600]], a="left", b="right")
    assert np.isnan(far[0])


def test_rig_triangulation_error_bad_input():
    rig = _stereo()
    other = Rig((rig["left"], Camera("middle", 1920, 1080, rig["right"].K)))
    with pytest.raises(ValueError, match="rig_true: has no camera 'right'"):
        rig_triangulation_error(rig, other, [[0, 0, 600.0]], a="left", b="right")
    with pytest.raises(ValueError, match="rig_est: has no camera 'middle'"):
        rig_triangulation_error(rig, other, [[0, 0, 600.0]], a="left", b="middle")
    with pytest.raises(ValueError, match=r"points_a_mm: expected shape \(N, 3\)"):
        rig_triangulation_error(rig, rig, [0, 0, 600.0], a="left", b="right")
