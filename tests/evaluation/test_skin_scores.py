"""skin_scores against hand-computed answers on a synthetic truth (a plane and a cylinder)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opticnav.errors import InputError
from opticnav.evaluation.skin_scores import skin_scores, surface_distance_mm
from opticnav.io.atomic import write_csv
from opticnav.skin.results_io import FeatureTable

HEADER = ["frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm", "kind", "visible"]


def _gt(tmp_path, moles, surface):
    gt = tmp_path / "gt"
    write_csv(gt / "skin_features.csv", HEADER,
              [[0, i, *xyz, d, "mole", vis] for i, (xyz, d, vis) in enumerate(moles)])
    (gt / "surface.json").write_text(json.dumps({"frames": [{"frame": 0, **surface}]}))
    return gt


def _table(rows):
    """rows: (detector, pair, xyz, inlier)"""
    n = len(rows)
    return FeatureTable(np.zeros(n, int), np.array([r[1] for r in rows]),
                        np.array([r[0] for r in rows]),
                        np.array([r[2] for r in rows], float).reshape(n, 3),
                        np.zeros(n), np.array([r[3] for r in rows], bool),
                        np.zeros((n, 2)), np.zeros((n, 2)))


PLANE = {"type": "plane", "point_mm": [0.0, 0.0, 650.0], "normal": [0.0, 0.0, -2.0]}


def test_plane_scores_by_hand(tmp_path):
    moles = [((0, 0, 650), 2.0, "cam1|cam2|cam3"),   # big, seen by all
             ((20, 0, 650), 1.0, "cam1|cam2"),       # small: not in the recall
             ((40, 0, 650), 3.0, "cam2|cam3"),       # big, not seen by cam1
             ((60, 0, 650), 2.0, "cam1")]            # seen by one camera: not in the recall
    gt = _gt(tmp_path, moles, PLANE)
    f = _table([
        ("mser", "cam1|cam2", (0.1, 0, 650), True),      # mole 0, 0.1 mm
        ("mser", "cam1|cam2", (20, 0.2, 650), True),     # mole 1, 0.2 mm
        ("mser", "cam1|cam2", (40, 0, 650.5), True),     # near mole 2, but cam1 does not see it
        ("mser", "cam2|cam3", (0, 0.3, 650), True),      # mole 0 in the other pair, 0.3 mm
        ("mser", "cam2|cam3", (41.5, 0, 650), True),     # 1.5 mm from mole 2: beyond the gate
        ("mser", "cam1|cam2", (0, 0, 660), False),       # outlier: not counted anywhere
        ("surf", "cam1|cam3", (0, 0, 650.1), True),
    ])
    s = skin_scores(f, gt)
    m = s["mser"]
    # matches: mole 0 in cam1|cam2 (0.1) and in cam2|cam3 (0.3), mole 1 in cam1|cam2 (0.2)
    assert m["n_mole_matches"] == 3
    assert m["per_mole_rms_mm"] == pytest.approx(np.sqrt((0.1**2 + 0.2**2 + 0.3**2) / 3))
    # precision: 4 of the 5 inliers within 0.25 mm of the plane (650.5 is 0.5 mm off)
    assert m["n_inliers"] == 5 and m["precision"] == pytest.approx(4 / 5)
    # recall: big moles seen by >= 2 cameras are 0 and 2; only 0 is found
    assert m["n_recall_moles"] == 2 and m["recall"] == pytest.approx(0.5)
    assert s["surf"]["precision"] == 1.0 and s["surf"]["n_mole_matches"] == 1
    assert s["surf"]["recall"] == pytest.approx(0.5)


def test_cylinder_distance_and_empty_detector(tmp_path):
    cyl = {"type": "cylinder", "axis_point_mm": [0.0, 0.0, 970.0], "axis_dir": [0.0, 1.0, 0.0],
           "radius_mm": 320.0}
    p = np.array([[0.0, 5.0, 650.0], [0.0, -3.0, 649.0], [320.0, 0.0, 970.0]])
    assert surface_distance_mm(cyl, p) == pytest.approx([0.0, 1.0, 0.0])
    gt = _gt(tmp_path, [((0, 0, 650), 2.0, "cam1|cam2")], cyl)
    s = skin_scores(_table([("mser", "cam1|cam2", (0, 0, 655), False)]), gt)
    assert s["mser"]["n_inliers"] == 0 and np.isnan(s["mser"]["precision"])
    assert np.isnan(s["mser"]["per_mole_rms_mm"]) and s["mser"]["recall"] == 0.0


def test_missing_truth_names_the_file(tmp_path):
    gt = _gt(tmp_path, [((0, 0, 650), 2.0, "cam1|cam2")], PLANE)
    (gt / "surface.json").write_text("{not json")
    with pytest.raises(InputError, match="surface.json"):
        skin_scores(_table([("mser", "cam1|cam2", (0, 0, 650), True)]), gt)
