
import cv2
import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.rigid_body import (
    RigidBodyModel,
    dice_model,
    fit_rigid_body,
    load_sksurgery_tag_geometry,
    rigid_body_pnp,
)

DATA = SHARED_DATA / "sksurgery_arucotracker_videos"


def test_dice_geometry():
    m = dice_model(cube_mm=30, marker_mm=24, ids=(0, 1, 2, 3, 4, 5))
    for c in m.corners_by_id.values():
        # each tag is a 24 mm square on a face of the 30 mm cube
        sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
        assert np.allclose(sides, 24)
        n = np.cross(c[1] - c[0], c[3] - c[0])
        n /= np.linalg.norm(n)
        centre = c.mean(0)
        assert np.isclose(np.abs(centre).max(), 15) and np.allclose(np.cross(n, centre), 0)
        # TL->TR is +x, TL->BL is -y: their cross product (x cross -y = -z) points inward
        assert n @ centre < 0
    with pytest.raises(ValueError, match="marker_mm"):
        dice_model(cube_mm=10, marker_mm=20, ids=(0,))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_and_pnp_recover_pose(seed):
    rng = np.random.default_rng(seed)
    m = dice_model(cube_mm=30, marker_mm=24, ids=(3, 4, 5, 6, 7))
    world_from_body = Rigid3.from_rodrigues(rng.normal(0, 0.5, 3), [10, -5, 550])
    corners = {i: world_from_body.apply(c) for i, c in m.corners_by_id.items()}
    corners.pop(5)
    fit = fit_rigid_body(m, corners)
    assert fit and fit.tag_ids == (3, 4, 6, 7)
    assert np.abs(fit.world_from_body.as_matrix() - world_from_body.as_matrix()).max() < 1e-9
    cam = Camera("c", 1920, 1080, np.array([[1400, 0, 950], [0, 1400, 530], [0, 0, 1.0]]),
                 np.array([0.05, -0.1, 0.001, 0.0005, 0.02]))
    px = {i: cam.project(c) for i, c in corners.items()}  # exact projections, all faces
    pnp = rigid_body_pnp(cam, m, px)
    assert pnp and pnp.reprojection_px < 1e-6
    assert np.linalg.norm(pnp.world_from_body.t - world_from_body.t) < 1e-4


def test_falsy_and_bad_input(tmp_path):
    m = dice_model(cube_mm=30, marker_mm=24, ids=(0, 1))
    assert not fit_rigid_body(m, {})
    assert not fit_rigid_body(m, {0: np.zeros((4, 3))}, min_tags=2)
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        RigidBodyModel("x", {0: np.zeros((3, 3))})
    (tmp_path / "g.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="16 values"):
        load_sksurgery_tag_geometry(tmp_path / "g.txt")


def test_sksurgery_rigid_bodies_in_real_video():
    video = DATA / "multipattern.avi"
    if not video.is_file():
        pytest.skip(f"{DATA} absent: SciKit-Surgery ArUco videos not available")
    ref = load_sksurgery_tag_geometry(DATA / "reference.txt")
    ptr = load_sksurgery_tag_geometry(DATA / "pointer.txt")
    assert len(ref.ids) == 12 and len(ptr.ids) == 6
    # squares of 14.5 mm with corners in the detector's order
    for c in ref.corners_by_id.values():
        assert np.allclose(np.linalg.norm(np.roll(c, -1, 0) - c, axis=1), 14.5)
    rows = [list(map(float, r.split())) for r in (DATA / "calibration.txt").read_text().split("\n")
            if r.strip()]
    cam = Camera("webcam", 640, 480, np.array(rows[:3]), np.array(rows[3]))
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    cap.release()
    assert ok
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_ARUCO_ORIGINAL),
                                  cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    found = {int(i): c.reshape(4, 2).astype(float) for i, c in zip(ids.ravel(), corners)}
    pr = rigid_body_pnp(cam, ref, found, min_tags=3)
    pp = rigid_body_pnp(cam, ptr, found, min_tags=3)
    # SciKit-Surgery's regression: reference body quality 11/12, pointer 5/6
    assert len(pr.tag_ids) == 11 and len(pp.tag_ids) == 5
    # one consistent planar pose explains all tags of each body to a few pixels (the nominal,
    # not a real, calibration of that webcam)
    assert pr.reprojection_px < 3.0 and pp.reprojection_px < 3.0
    assert 100 < pr.world_from_body.t[2] < 1000
