"""ArUco detection and the edge-line corner refinement, against exactly known corners."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.errors import InputError
from opticnav.markers.aruco import (
    REFINE_METHODS,
    DetectorOptions,
    EdgeFitOptions,
    MarkerDetector,
    dictionary_names,
    get_dictionary,
    refine_corners_edges,
    render_marker_image,
)


def _random_quad(rng, centre, size_px, *, near_axis=False):
    # near-axis-aligned edges keep one sub-pixel phase along a side: the hard case
    a = rng.uniform(-0.03, 0.03) if near_axis else rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    base = np.array([[-1.0, -1], [1, -1], [1, 1], [-1, 1]]) * size_px / 2
    return (base * (1 + rng.uniform(-0.12, 0.12, (4, 1)))) @ R.T + centre


def _corner_errors(det, truth):
    """Corner distances (4,), matching the detection's rotation to the truth's order."""
    c = det.corners_px
    return min((np.linalg.norm(np.roll(c, k, axis=0) - truth, axis=1) for k in range(4)),
               key=lambda e: e.mean())


def test_unknown_dictionary_lists_valid_names():
    with pytest.raises(InputError) as e:
        get_dictionary("DICT_4X4_51")
    assert "DICT_4X4_50" in str(e.value) and "DICT_APRILTAG_36h11" in str(e.value)
    with pytest.raises(InputError):
        DetectorOptions(dictionary="nope")
    assert "DICT_6X6_250" in dictionary_names()


def test_options_are_validated():
    with pytest.raises(InputError):
        DetectorOptions(refine="magic")
    with pytest.raises(ValueError):
        EdgeFitOptions(samples_per_side=2)
    with pytest.raises(ValueError):
        EdgeFitOptions(step_px=0)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_edge_fit_beats_subpix(seed):
    """Median corner error of the edge fit <= 0.05 px, several times better than SUBPIX."""
    rng = np.random.default_rng(seed)
    errs = {r: [] for r in ("subpix", "edge")}
    detectors = {r: MarkerDetector(DetectorOptions(refine=r)) for r in errs}
    for k in range(6):
        truth = _random_quad(rng, rng.uniform(140, 180, 2), rng.uniform(45, 90),
                             near_axis=k % 2 == 0)
        img = render_marker_image(truth, (320, 320), marker_id=int(rng.integers(50)),
                                  blur_sigma_px=rng.uniform(0.5, 1.0), noise_dn=2.0,
                                  seed=seed * 100 + k)
        for r, d in detectors.items():
            found = d.detect(img)
            assert len(found) == 1, r
            errs[r].extend(_corner_errors(found[0], truth))
    med = {r: float(np.median(v)) for r, v in errs.items()}
    assert med["edge"] <= 0.05, med
    assert np.percentile(errs["edge"], 90) <= 0.06, med
    assert med["edge"] < 0.5 * med["subpix"], med


def test_all_opencv_refinements_detect():
    truth = np.array([[100.0, 90], [170, 95], [165, 165], [95, 160]])
    img = render_marker_image(truth, (260, 260), marker_id=7)
    for r in REFINE_METHODS:
        found = MarkerDetector(DetectorOptions(refine=r)).detect(img)
        assert [d.marker_id for d in found] == [7], r
        assert np.max(_corner_errors(found[0], truth)) < 1.5, r


def test_roi_detection_returns_full_image_pixels():
    truth = np.array([[400.0, 300], [470, 302], [468, 372], [398, 370]])
    img = render_marker_image(truth, (640, 480), marker_id=3)
    d = MarkerDetector(DetectorOptions(refine="edge"))
    full = d.detect(img)
    roi = d.detect(img, roi=(350, 250, 170, 170))
    assert len(full) == len(roi) == 1
    np.testing.assert_allclose(roi[0].corners_px, full[0].corners_px, atol=1e-9)
    assert d.detect(img, roi=(0, 0, 200, 200)) == []


def test_edge_fit_keeps_corners_when_it_cannot_fit():
    img = np.full((100, 100), 128, np.uint8)  # flat: no edges
    q = np.array([[[30.0, 30], [70, 30], [70, 70], [30, 70]]])
    out, rms, ok = refine_corners_edges(img, q)
    assert not ok[0] and np.isnan(rms[0])
    np.testing.assert_array_equal(out, q)
