"""Unit tests of opticnav.skin.consistency, and the matching's wrong-match rejection on the
real Middlebury dino views (the data set's bounding box is the ground truth)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import _dino
from opticnav.features.keypoints import Keypoints
from opticnav.features.surf import describe_surf, integral_image
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues
from opticnav.skin.consistency import (
    View,
    consistent_matches,
    loop_closed,
    ssd_scale,
    third_view_costs,
)
from opticnav.skin.pipeline import SkinOptions, process_frame

Z0 = 600.0  # the textured plane z = Z0 (mm, world)
MM_PER_TEXEL = 0.1


def _camera(name, x_mm, tilt_deg):
    """A 640 x 480 camera at (x_mm, 0, 0) looking at the plane's centre."""
    R = matrix_from_rodrigues(np.array([0.0, np.radians(tilt_deg), 0.0]))
    c = np.array([x_mm, 0.0, 0.0])
    K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
    return Camera(name, 640, 480, K, np.zeros(5), Rigid3(R, -R @ c))


def _texture(rng):
    """Blobs of many sizes on grey, 2000 x 2000 texels (200 x 200 mm)."""
    t = np.full((2000, 2000), 150.0, np.float32)
    for _ in range(900):
        x, y = rng.uniform(0, 2000, 2)
        r = rng.uniform(8, 40)
        cv2.circle(t, (int(x), int(y)), int(r), float(rng.uniform(40, 250)), -1)
    return cv2.GaussianBlur(t, (0, 0), 3.0)


def _render(cam, tex):
    """The plane's texture as ``cam`` sees it (plane homography)."""
    R, t = cam.cam_from_world.R, cam.cam_from_world.t
    H = cam.K @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * Z0 + t])
    A = np.array([[MM_PER_TEXEL, 0, -100.0], [0, MM_PER_TEXEL, -100.0], [0, 0, 1]])
    img = cv2.warpPerspective(tex, H @ A, (cam.width, cam.height), flags=cv2.INTER_LINEAR)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    cams = [_camera("a", -60.0, 5.7), _camera("b", 60.0, -5.7), _camera("c", 0.0, 0.0)]
    tex = _texture(rng)
    imgs = {c.name: _render(c, tex) for c in cams}
    views = {c.name: View(c, imgs[c.name], integral_image(imgs[c.name])) for c in cams}
    return cams, views


def _describe(view, X, scale):
    xy = view.camera.project(X)
    n = len(xy)
    kp = Keypoints(xy, np.full(n, scale), np.zeros(n), np.zeros(n), np.zeros(n, np.int8))
    _, d, valid = describe_surf(view.image, kp, upright=True, integral=view.integral)
    assert valid.all()
    return d


def test_third_view_sees_the_same_feature_only_at_the_true_point(scene):
    cams, views = scene
    a, b, c = cams
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-30, 30, 60), rng.uniform(-25, 25, 60), np.full(60, Z0)])
    da, db = _describe(views["a"], X, 4.0), _describe(views["b"], X, 4.0)
    s = np.full(len(X), 4.0)
    good = third_view_costs(X, cam_a=a, cam_b=b, scale_a=s, scale_b=s, desc_a=da, desc_b=db,
                            views=[views["c"]])[:, 0]
    # wrong matches: a's feature matched to what b sees 40 mm further along a's ray (the
    # two rays then meet there, off the surface)
    ray = X - a.center_world
    wrong_X = X + 40.0 * ray / np.linalg.norm(ray, axis=1, keepdims=True)
    db_wrong = _describe(views["b"], wrong_X, 4.0)
    wrong = third_view_costs(wrong_X, cam_a=a, cam_b=b, scale_a=s, scale_b=s, desc_a=da,
                             desc_b=db_wrong, views=[views["c"]])[:, 0]
    assert np.all(np.isfinite(good)) and np.all(np.isfinite(wrong))
    assert np.median(good) < 0.01 and np.median(wrong) > 0.1
    assert np.mean(10 * good < wrong) > 0.95


def test_views_that_do_not_see_the_point_give_nan(scene):
    cams, views = scene
    a, b, _ = cams
    X = np.array([[0.0, 0.0, Z0], [400.0, 0.0, Z0], [0.0, 0.0, -100.0]])  # centre, out, behind
    d = np.tile(np.eye(64, dtype=np.float32)[0], (3, 1))
    s = np.full(3, 3.0)
    cost = third_view_costs(X, cam_a=a, cam_b=b, scale_a=s, scale_b=s, desc_a=d, desc_b=d,
                            views=[views["c"]])
    assert cost.shape == (3, 1) and np.isfinite(cost[0, 0]) and np.isnan(cost[1:, 0]).all()
    masked = View(views["c"].camera, views["c"].image, views["c"].integral,
                  np.zeros((480, 640), np.uint8))
    cost = third_view_costs(X[:1], cam_a=a, cam_b=b, scale_a=s[:1], scale_b=s[:1],
                            desc_a=d[:1], desc_b=d[:1], views=[masked])
    assert np.isnan(cost).all()
    with pytest.raises(ValueError, match="desc_a"):
        third_view_costs(X, cam_a=a, cam_b=b, scale_a=s, scale_b=s, desc_a=d[:2], desc_b=d,
                         views=[views["c"]])


def test_loop_closure_scale_and_decision():
    # cameras a, b, c: (a0, b0, c0) closes a loop; (a1, b1) has a1 -> c1 but b1 -> c2
    pairs = [("a", "b", np.array([[0, 0], [1, 1], [2, 2]])),
             ("a", "c", np.array([[0, 0], [1, 1]])),
             ("b", "c", np.array([[0, 0], [1, 2]]))]
    closed = loop_closed(pairs, {"a": 3, "b": 3, "c": 3})
    assert [c.tolist() for c in closed] == [[True, False, False], [True, False], [True, False]]
    ssd = [np.array([0.01, 0.5, 0.4]), np.array([0.03, 0.2]), np.array([0.02, 0.6])]
    assert ssd_scale(ssd, closed, min_loops=3) == pytest.approx(0.02)
    assert ssd_scale(ssd, closed, min_loops=4) == pytest.approx(np.median(np.concatenate(ssd)))
    costs = np.array([[0.05, np.nan], [np.nan, np.nan], [0.9, 0.5], [np.nan, 0.1]])
    keep = consistent_matches(costs, np.array([0.3, 0.01, 0.3, 0.3]), max_cost=0.1,
                              two_view_max_ssd=0.02)
    assert keep.tolist() == [True, True, False, True]
    assert consistent_matches(np.zeros((2, 0)), np.ones(2), max_cost=0.1,
                              two_view_max_ssd=0.0).all()  # no other camera: nothing to check


# -- real images ---------------------------------------------------------------------------

needs_dino = pytest.mark.skipif(not _dino.DINO.exists(),
                                reason=f"Middlebury dino views not available: {_dino.DINO}")
#: the pipeline for a textured object (SkinOptions.for_objects: the plaster object's feature
#: sizes 0.8-30 mm, no skin density bound or blob-shape tests, SURF's maxima searched on the
#: full sampling grid), SURF only
OBJECT = SkinOptions.for_objects(detectors=("surf",))


@needs_dino
@pytest.mark.parametrize(("triple", "before_correct"), [((3, 4, 5), 274), ((8, 9, 10), 598)])
def test_matches_on_real_views_fall_inside_the_object(triple, before_correct):
    """>= 97 % of the SURF matches, before the surface model, inside the dino's bounding
    box, and at least as many matches inside both the box and the visual hull as main's
    matching gave before the third-camera check (``before_correct``, measured with
    ``benchmarks/bench_matching.py``: 87.7 % and 90.1 % inside the box then). Tuned on
    views 3-5; 8-10 is unseen."""
    fr = process_frame(_dino.rig(triple), _dino.images(triple), options=OBJECT,
                       rng=np.random.default_rng(0))
    p = np.concatenate([pr.points for pr in fr.detectors["surf"].pairs])
    box = _dino.inside_box(p, margin_mm=1.0)
    assert box.mean() >= 0.97, box.mean()
    assert np.count_nonzero(box & _dino.inside_hull(p)) >= before_correct
