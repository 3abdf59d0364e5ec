"""Rigid bodies of several tags on top of the Tracker: exact fits, rendered dice, real video."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.aruco import DetectorOptions, render_marker_image
from opticnav.markers.bodies import (
    BODY_COLUMNS,
    BodyRow,
    BodyTracker,
    BodyTrackingOptions,
    TagObservation,
    fit_body,
    read_bodies,
    rows_from_bodies,
    write_bodies,
)
from opticnav.markers.rigid_body import dice_model, load_sksurgery_tag_geometry
from opticnav.markers.tracking import Tracker, TrackingOptions

DATA = SHARED_DATA / "sksurgery_arucotracker_videos"
SIZE = (960, 540)
IDS = (3, 4, 5, 6, 7)


def _yrot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def stereo_rig(dist=(0.0, 0, 0, 0, 0)) -> Rig:
    K = np.array([[1400.0, 0, 480], [0, 1400, 270], [0, 0, 1]])
    left = Camera("left", *SIZE, K, np.array(dist), Rigid3(_yrot(0.1), np.zeros(3)))
    R = _yrot(-0.1)
    right = Camera("right", *SIZE, K, np.array(dist), Rigid3(R, -R @ np.array([120.0, 0, 0])))
    return Rig((left, right))


def dice_pose(seed: int) -> Rigid3:
    """A dice near 500 mm in front of the rig, turned so that 2-3 faces face the cameras."""
    rng = np.random.default_rng(seed)
    base = Rigid3.from_rodrigues(np.array([np.pi, 0, 0]), np.zeros(3)).R  # +z face to cameras
    turn = Rigid3.from_rodrigues(np.array([0.5, -0.6, 0.0]) + rng.normal(0, 0.08, 3),
                                 np.zeros(3)).R
    return Rigid3(base @ turn, np.array([60.0, 0.0, 500.0]) + rng.uniform(-15, 15, 3))


def visible(cam: Camera, pose: Rigid3, corners_body: np.ndarray, min_cos: float = 0.35) -> bool:
    c = pose.apply(corners_body)
    n = np.cross(c[1] - c[0], c[3] - c[0])  # x cross -y = -z: into the face
    v = cam.center_world - c.mean(0)
    return float(-n @ v) / (np.linalg.norm(n) * np.linalg.norm(v)) > min_cos


def observations(rig: Rig, model, pose: Rigid3) -> dict[int, TagObservation]:
    """Exact observations of every tag facing at least one camera."""
    out = {}
    for i, c in model.corners_by_id.items():
        Xw = pose.apply(c)
        px = {cam.name: cam.project(Xw) for cam in rig.cameras if visible(cam, pose, c)}
        if px:
            out[i] = TagObservation(Xw if len(px) >= 2 else np.full((4, 3), np.nan), px)
    return out


def render_dice(rig: Rig, model, pose: Rigid3, seed: int) -> dict[str, np.ndarray]:
    images = {}
    for k, cam in enumerate(rig.cameras):
        img = np.full((cam.height, cam.width), 255, np.uint8)
        for j, (i, c) in enumerate(sorted(model.corners_by_id.items())):
            if visible(cam, pose, c):
                one = render_marker_image(cam.project(pose.apply(c)), cam.size, marker_id=i,
                                          seed=seed * 100 + 10 * k + j, pad_px=10)
                img = np.minimum(img, one)
        images[cam.name] = img
    return images


def _angle_rad(Ra, Rb) -> float:
    """Rotation angle between two rotations (via Rodrigues: exact near zero)."""
    return float(np.linalg.norm(cv2.Rodrigues(Ra.T @ Rb)[0]))


# -- exact corners -------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("refine", [True, False])
def test_exact_corners_recover_the_dice_pose(seed, refine):
    rig = stereo_rig(dist=(-0.1, 0.02, 0.001, -0.001, 0.0))
    model = dice_model(cube_mm=40, marker_mm=30, ids=IDS)
    truth = dice_pose(seed)
    tags = observations(rig, model, truth)
    assert len(tags) >= 2
    tip = np.array([0.0, -150.0, 5.0])
    r = fit_body(model, {c.name: c for c in rig.cameras}, tags,
                 BodyTrackingOptions(refine=refine), tip_body_mm=tip)
    assert r is not None and r.method == ("refine" if refine else "kabsch")
    assert r.tag_ids == tuple(sorted(tags))
    np.testing.assert_allclose(r.world_from_body.t, truth.t, atol=1e-6)
    assert _angle_rad(r.world_from_body.R, truth.R) < 1e-8
    assert r.residual_mm < 1e-6 and r.reprojection_rms_px < 1e-6
    np.testing.assert_allclose(r.tip_world_mm, truth.apply(tip[None])[0], atol=1e-6)
    np.testing.assert_allclose(r.world_from_tip.t, r.tip_world_mm)


def test_single_camera_tags_use_pnp_and_refinement_joins_cameras():
    rig = stereo_rig()
    model = dice_model(cube_mm=40, marker_mm=30, ids=IDS)
    truth = dice_pose(0)
    full = observations(rig, model, truth)
    # each tag seen by one camera only (alternately): nothing triangulated
    ids = sorted(full)
    tags = {}
    for k, i in enumerate(ids):
        cam = rig.names[k % 2]
        name = cam if cam in full[i].corners_px else next(iter(full[i].corners_px))
        tags[i] = TagObservation(np.full((4, 3), np.nan), {name: full[i].corners_px[name]})
    assert {n for t in tags.values() for n in t.corners_px} == {"left", "right"}
    cams = {c.name: c for c in rig.cameras}
    r = fit_body(model, cams, tags, BodyTrackingOptions(refine=False))
    assert r.method == "pnp" and np.isnan(r.residual_mm)
    assert np.linalg.norm(r.world_from_body.t - truth.t) < 1e-4
    rr = fit_body(model, cams, tags)
    assert rr.method == "refine" and set(rr.cameras) == {"left", "right"}
    assert np.linalg.norm(rr.world_from_body.t - truth.t) < 1e-6


def test_outlier_tag_is_dropped_and_too_few_tags():
    rig = stereo_rig()
    cams = {c.name: c for c in rig.cameras}
    model = dice_model(cube_mm=40, marker_mm=30, ids=IDS)
    truth = dice_pose(1)
    tags = observations(rig, model, truth)
    tri = [i for i, t in tags.items() if np.all(np.isfinite(t.corners_world_mm))]
    assert len(tri) >= 2
    bad = tri[0]
    # a misplaced tag: its triangulated corners 8 mm off (px kept consistent with them)
    moved = tags[bad].corners_world_mm + np.array([8.0, 0, 0])
    tags[bad] = TagObservation(moved, {c: cams[c].project(moved) for c in tags[bad].corners_px})
    plain = fit_body(model, cams, tags, BodyTrackingOptions(refine=False))
    assert plain.residual_mm > 1.0
    robust = fit_body(model, cams, tags, BodyTrackingOptions(refine=False,
                                                             max_tag_residual_mm=1.0))
    assert bad not in robust.tag_ids
    assert np.linalg.norm(robust.world_from_body.t - truth.t) < 1e-6
    assert fit_body(model, cams, tags, BodyTrackingOptions(min_tags=6)) is None
    assert fit_body(model, cams, {}, BodyTrackingOptions()) is None


def test_options_and_tracker_validation():
    with pytest.raises(ValueError, match="min_tags"):
        BodyTrackingOptions(min_tags=0)
    with pytest.raises(ValueError, match="max_tag_residual_mm"):
        BodyTrackingOptions(max_tag_residual_mm=-1.0)
    with pytest.raises(ValueError, match="max_iterations"):
        BodyTrackingOptions(max_iterations=0)
    rig = stereo_rig()
    a = dice_model(cube_mm=40, marker_mm=30, ids=(1, 2), name="a")
    b = dice_model(cube_mm=40, marker_mm=30, ids=(2, 3), name="b")
    with pytest.raises(InputError, match="tag 2 belongs to both"):
        BodyTracker(rig, [a, b])
    with pytest.raises(InputError, match="distinct"):
        BodyTracker(rig, [a, a])
    with pytest.raises(InputError, match="unknown rigid body"):
        BodyTracker(rig, [a], tips={"zzz": np.zeros(3)})


# -- rendered stereo pair through the Tracker --------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1])
def test_tracker_on_rendered_dice(seed):
    rig = stereo_rig()
    model = dice_model(cube_mm=40, marker_mm=30, ids=IDS, name="Dice")
    truth = dice_pose(seed)
    images = render_dice(rig, model, truth, seed)
    fr = Tracker(rig, TrackingOptions(marker_length_mm=30.0, marker_ids=IDS)).track(0, images)
    expected = {i for i, c in model.corners_by_id.items()
                if any(visible(cam, truth, c) for cam in rig.cameras)}
    assert set(fr.markers) == expected and len(expected) >= 2
    tip = np.array([0.0, 0.0, -120.0])
    bodies = BodyTracker(rig, [model], tips={"Dice": tip}).track(fr)
    b = bodies["Dice"]
    err_mm = float(np.linalg.norm(b.world_from_body.t - truth.t))
    tip_err_mm = float(np.linalg.norm(b.tip_world_mm - truth.apply(tip[None])[0]))
    # measured (seeds 0-3): position 0.008-0.014 mm, rotation 0.05-0.12 mrad, tip (120 mm
    # lever) 0.009-0.021 mm
    assert err_mm < 0.1, err_mm
    assert _angle_rad(b.world_from_body.R, truth.R) < 1e-3
    assert tip_err_mm < 0.2, tip_err_mm
    assert b.residual_mm < 0.2 and b.reprojection_rms_px < 0.3
    # one tag alone (the others hidden) still gives a pose, less accurate
    one = {i: m for i, m in fr.markers.items() if i == min(fr.markers)}
    single = BodyTracker(rig, [model]).track(type(fr)(0, one, fr.detections, fr.full_frame,
                                                      fr.timing_s))
    assert single["Dice"].tag_ids == (min(fr.markers),)
    assert np.linalg.norm(single["Dice"].world_from_body.t - truth.t) < 2.0


# -- bodies.csv --------------------------------------------------------------------------------

def test_bodies_csv_round_trip_and_bad_input(tmp_path):
    rig = stereo_rig()
    model = dice_model(cube_mm=40, marker_mm=30, ids=IDS, name="Dice")
    truth = dice_pose(2)
    r = fit_body(model, {c.name: c for c in rig.cameras}, observations(rig, model, truth),
                 tip_body_mm=np.array([1.0, 2.0, 3.0]))
    rows = rows_from_bodies(7, {"Dice": r}) + [BodyRow(8, "Ptr", truth, float("nan"), 1,
                                                       ("left",), None)]
    path = tmp_path / "bodies.csv"
    write_bodies(path, rows)
    assert path.read_text().splitlines()[0] == ",".join(BODY_COLUMNS)
    back = read_bodies(path)
    assert [(b.frame, b.body, b.n_tags, b.cameras) for b in back] == [
        (7, "Dice", len(r.tag_ids), ("left", "right")), (8, "Ptr", 1, ("left",))]
    np.testing.assert_allclose(back[0].world_from_body.as_matrix(),
                               r.world_from_body.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(back[0].tip_world_mm, r.tip_world_mm)
    assert back[1].tip_world_mm is None and np.isnan(back[1].residual_mm)
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,body,x_mm\n0,a,1\n")
    with pytest.raises(InputError, match="missing column"):
        read_bodies(bad)
    bad.write_text(",".join(BODY_COLUMNS) + "\n0,a,x,0,0,0,0,0,nan,1,left,,,\n")
    with pytest.raises(InputError, match="line 2"):
        read_bodies(bad)
    with pytest.raises(InputError, match="not found"):
        read_bodies(tmp_path / "nope.csv")


# -- real video -------------------------------------------------------------------------------

def _webcam_rig() -> Rig:
    rows = [list(map(float, r.split())) for r in
            (DATA / "calibration.txt").read_text().splitlines() if r.strip()]
    return Rig((Camera("webcam", 640, 480, np.array(rows[:3]), np.array(rows[3])),))


def test_real_multipattern_bodies_in_frame0():
    video = DATA / "multipattern.avi"
    if not video.is_file():
        pytest.skip(f"{DATA} absent: SciKit-Surgery ArUco videos not available")
    ref = load_sksurgery_tag_geometry(DATA / "reference.txt")
    ptr = load_sksurgery_tag_geometry(DATA / "pointer.txt")
    rig = _webcam_rig()
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    cap.release()
    assert ok
    ids = tuple(ref.ids) + tuple(ptr.ids)
    opts = TrackingOptions(marker_length_mm=14.5, marker_ids=ids,
                           detector=DetectorOptions(dictionary="DICT_ARUCO_ORIGINAL",
                                                    refine="subpix"))
    fr = Tracker(rig, opts).track(0, {"webcam": frame})
    bodies = BodyTracker(rig, [ref, ptr], BodyTrackingOptions(min_tags=3)).track(fr)
    # SciKit-Surgery's regression: reference body 11 of 12 tags, pointer 5 of 6
    assert len(bodies["reference"].tag_ids) == 11
    assert len(bodies["pointer"].tag_ids) == 5
    for b in bodies.values():
        assert b.cameras == ("webcam",) and np.isnan(b.residual_mm)
        assert b.reprojection_rms_px < 3.0  # nominal (not real) calibration of the webcam
        assert 100 < b.world_from_body.t[2] < 1000
