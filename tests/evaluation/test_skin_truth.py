"""score_skin against a hand-made ground truth: a plane z = 650 mm, three moles."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from opticnav.evaluation.skin_truth import DISTRACTOR_BITS, InlierSet, score_skin
from opticnav.io.atomic import write_csv
from opticnav.phantom.skin import MASK_BITS

MOLES = np.array([[0.0, 0.0, 650.0], [10.0, 0.0, 650.0], [0.0, 10.0, 650.0]])


@pytest.fixture()
def root(tmp_path):
    gt = tmp_path / "gt"
    (gt / "masks" / "000000").mkdir(parents=True)
    rows = [(0, i, *m, d, "cam1|cam2" if i < 2 else "cam1")
            for i, (m, d) in enumerate(zip(MOLES, (2.0, 1.0, 3.0)))]
    write_csv(gt / "skin_features.csv",
              ("frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm", "visible"), rows)
    (gt / "surface.json").write_text(json.dumps({"frames": [
        {"type": "plane", "normal": [0, 0, 1], "point_mm": [0, 0, 650.0]}]}))
    mask = np.zeros((100, 100), np.uint8)
    mask[50, 60] = MASK_BITS["highlight"]
    mask[70, 70] = MASK_BITS["drape"]  # not a distractor bit
    cv2.imwrite(str(gt / "masks" / "000000" / "cam1.png"), mask)
    return tmp_path


def test_scores(root):
    pts = np.array([[0.06, 0.0, 650.0],     # mole 0, 0.06 mm off
                    [10.0, 0.08, 650.0],    # mole 1, 0.08 mm off (too small for recall)
                    [0.0, 10.0, 650.0],     # mole 2: cam2 does not see it
                    [30.0, 30.0, 650.5],    # off the surface, on a highlight in cam1
                    [40.0, 30.0, 650.0]])   # on the drape: not a distractor mark
    px_a = np.array([[1, 1], [2, 2], [3, 3], [60, 50], [70, 70]], float)
    s = score_skin(root, [InlierSet("cam1", "cam2", pts, px_a, px_a + 5)])
    assert s.n == 2 and s.rms_mm == pytest.approx(np.sqrt((0.06 ** 2 + 0.08 ** 2) / 2))
    assert s.precision == pytest.approx(4 / 5)
    assert s.recall == 1.0          # only mole 0 is >= 1.5 mm and seen by two cameras
    assert s.n_inliers == 5 and s.n_off_features == 2 and s.n_on_distractors == 1
    assert DISTRACTOR_BITS & (MASK_BITS["drape"] | MASK_BITS["iodine"]) == 0


def test_missed_mole_lowers_recall(root):
    far = np.array([[5.0, 5.0, 650.0]])
    s = score_skin(root, [InlierSet("cam1", "cam2", far, np.zeros((1, 2)), np.zeros((1, 2)))])
    assert s.recall == 0.0 and s.n == 0 and np.isnan(s.rms_mm) and s.precision == 1.0


def test_mole_only_figures_leave_out_the_spots(tmp_path):
    """With a ``kind`` column: a found mole and a missed 2 mm spot give recall 1/2 over all
    features and 1 over moles; the RMS over moles leaves the spot's 0.5 mm error out."""
    gt = tmp_path / "gt"
    gt.mkdir()
    rows = [(0, 0, 0.0, 0.0, 650.0, 2.0, "mole", "cam1|cam2"),
            (0, 1, 10.0, 0.0, 650.0, 2.0, "spot", "cam1|cam2"),
            (0, 2, 20.0, 0.0, 650.0, 2.0, "spot", "cam1|cam2")]
    write_csv(gt / "skin_features.csv",
              ("frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm", "kind", "visible"), rows)
    (gt / "surface.json").write_text(json.dumps({"frames": [
        {"type": "plane", "normal": [0, 0, 1], "point_mm": [0, 0, 650.0]}]}))
    pts = np.array([[0.1, 0.0, 650.0], [10.5, 0.0, 650.0]])  # spot 2 missed
    s = score_skin(tmp_path, [InlierSet("cam1", "cam2", pts, np.zeros((2, 2)),
                                        np.zeros((2, 2)))])
    assert s.recall == pytest.approx(2 / 3) and s.recall_moles == 1.0
    assert s.rms_mm == pytest.approx(np.sqrt((0.1 ** 2 + 0.5 ** 2) / 2))
    assert s.rms_moles_mm == pytest.approx(0.1) and s.n_moles == 1


def test_without_kind_the_mole_only_figures_are_nan(root):
    pts = np.array([[0.06, 0.0, 650.0]])
    s = score_skin(root, [InlierSet("cam1", "cam2", pts, np.zeros((1, 2)), np.zeros((1, 2)))])
    assert np.isnan(s.recall_moles) and np.isnan(s.rms_moles_mm) and s.n_moles == 0
