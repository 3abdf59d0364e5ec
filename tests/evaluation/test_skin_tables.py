"""skin_tables.pool_results: several captures' results as one (a patient of a study)."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.evaluation.skin_tables import (
    ResultsFolder,
    build_tables,
    gt_distances,
    pool_results,
)
from opticnav.evaluation.stats import describe
from opticnav.skin.results_io import FeatureTable


def _folder(rng, name, frames, area, per_frame_s, *, xyz=None, gt_offset_mm=0.1):
    n = 40 * len(frames)
    frame = np.repeat(frames, 40)
    det = np.array(["surf", "mser"] * (n // 2), dtype=object)
    xyz = rng.uniform(-50, 50, (n, 3)) if xyz is None else xyz
    ft = FeatureTable(frame, np.array(["cam1|cam2"] * n, dtype=object), det, xyz,
                      np.abs(rng.normal(0, 0.2, n)), rng.random(n) < 0.8,
                      rng.uniform(0, 500, (n, 2)), rng.uniform(0, 500, (n, 2)))
    summary = {"frames": list(frames),
               "detectors": {d: {"area_cm2": area, "features_per_cm2": 1.0 / area}
                             for d in ("surf", "mser")},
               "timings_s": {"detect": {"mean": per_frame_s}, "total": {"mean": per_frame_s}}}
    gt = {"frame": frame[::4].astype(float), "x_mm": xyz[::4, 0] + gt_offset_mm,
          "y_mm": xyz[::4, 1], "z_mm": xyz[::4, 2]}
    return ResultsFolder(name, None, ft, np.full(n, "whole", dtype=object), summary), gt


def test_pooled_statistics_are_those_of_the_concatenated_captures():
    rng = np.random.default_rng(5)
    a, ga = _folder(rng, "a", [0, 1], 100.0, 2.0)
    # b: the same frame numbers as a, its features 0.6 mm from a's, its own GT 1.5 mm away
    # (a's GT of the same frame number is nearer: pooling must not mix them)
    xyz_b = np.concatenate([a.features.xyz_mm + [0.6, 0, 0], rng.uniform(-50, 50, (40, 3))])
    b, gb = _folder(rng, "b", [0, 1, 2], 80.0, 4.0, xyz=xyz_b, gt_offset_mm=1.5)
    pooled, gt = pool_results([a, b], name="P1", path="/out/P1", gt=[ga, gb])
    assert pooled.name == "P1" and len(pooled.features) == len(a.features) + len(b.features)
    assert pooled.summary["frames"] == [0, 1, 2, 3, 4]
    # frames kept apart: distances to the pooled GT are those of each capture to its own
    d = gt_distances(pooled.features, gt, 2.0)
    ref = np.concatenate([gt_distances(a.features, ga, 2.0), gt_distances(b.features, gb, 2.0)])
    np.testing.assert_array_equal(np.isnan(d), np.isnan(ref))
    np.testing.assert_allclose(d[~np.isnan(d)], ref[~np.isnan(ref)], rtol=0, atol=0)
    assert np.nanmax(d[len(a.features):]) == pytest.approx(1.5)
    naive = FeatureTable(*[np.concatenate([getattr(f.features, k) for f in (a, b)]) for k in (
        "frame", "pair", "detector", "xyz_mm", "triangulation_error_mm", "inlier", "px_a",
        "px_b")])
    naive_gt = {k: np.concatenate([ga[k], gb[k]]) for k in ga}
    mixed = gt_distances(naive, naive_gt, 2.0)  # frames not kept apart: b meets a's GT
    assert np.nanmax(mixed[len(a.features):len(a.features) + 80]) < 1.0
    tables = build_tables([pooled], gt=[gt])
    row = next(r for r in tables["rows"] if r["detector"] == "mser")
    err = np.concatenate([f.features.triangulation_error_mm[(f.features.detector == "mser")
                                                           & f.features.inlier]
                          for f in (a, b)])
    assert row["triangulation_error_mm"] == describe(err)
    assert row["area_cm2"] == pytest.approx(90.0)  # mean over the captures
    tm = tables["timings"][0]
    assert tm["per_frame_s"] == pytest.approx((2 * 2.0 + 3 * 4.0) / 5)  # frame-weighted
    assert tm["stages_s"]["detect"] == pytest.approx((2 * 2.0 + 3 * 4.0) / 5)
    assert tm["n_frames"] == 5


def test_pool_needs_folders_and_one_gt_each():
    rng = np.random.default_rng(1)
    a, ga = _folder(rng, "a", [0], 10.0, 1.0)
    with pytest.raises(ValueError, match="folders"):
        pool_results([], name="P", path="/p")
    with pytest.raises(ValueError, match="gt"):
        pool_results([a], name="P", path="/p", gt=[ga, ga])
