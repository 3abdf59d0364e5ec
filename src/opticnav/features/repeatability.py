"""Detector repeatability under a known 2-D affine transform between two images."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from opticnav._checks import as_array, as_points
from opticnav.features.keypoints import Keypoints

__all__ = ["repeatability", "map_points"]


def map_points(xy, tst_from_ref_2x3) -> np.ndarray:
    """Apply a 2x3 affine map (pixel-centre convention) to (N, 2) points."""
    a = as_array(tst_from_ref_2x3, (2, 3), "tst_from_ref_2x3")
    p = as_points(xy, 2, "xy")
    return p @ a[:, :2].T + a[:, 2]


def _xy_scale(kp, name):
    if isinstance(kp, Keypoints):
        return kp.xy, kp.scale
    return as_points(kp, 2, name), None


def repeatability(kp_ref, kp_tst, tst_from_ref_2x3, shape_tst, *, tol_px: float = 2.5,
                  scale_tol: float | None = None) -> float:
    """Share of reference keypoints re-detected in the transformed (test) image.

    kp_ref, kp_tst:   ``Keypoints`` (or (N, 2) arrays of pixel positions) of the reference and
                      of the test image.
    tst_from_ref_2x3: affine map of reference pixel coordinates to test pixel coordinates
                      (e.g. ``cv2.getRotationMatrix2D``; for ``cv2.resize`` by f:
                      ``[[f, 0, (f-1)/2], [0, f, (f-1)/2]]``).
    shape_tst:        (H, W) of the test image; reference keypoints that map outside it are
                      not counted.
    tol_px:           a reference keypoint is repeated if a test keypoint lies within
                      ``tol_px`` of its mapped position.
    scale_tol:        if given (needs ``Keypoints``), that test keypoint must also have a
                      scale within a factor ``1 + scale_tol`` of the mapped reference scale
                      (reference scale x the map's linear zoom ``sqrt(|det A|)``).

    Returns repeated / counted in [0, 1], or NaN if no reference keypoint maps inside.
    """
    a = as_array(tst_from_ref_2x3, (2, 3), "tst_from_ref_2x3")
    if len(shape_tst) < 2:
        raise ValueError(f"shape_tst: expected (H, W), got {shape_tst!r}")
    h, w = int(shape_tst[0]), int(shape_tst[1])
    if not tol_px > 0:
        raise ValueError(f"tol_px: expected > 0, got {tol_px!r}")
    xy_r, s_r = _xy_scale(kp_ref, "kp_ref")
    xy_t, s_t = _xy_scale(kp_tst, "kp_tst")
    if scale_tol is not None and (s_r is None or s_t is None):
        raise ValueError("scale_tol: needs Keypoints (with scales) for kp_ref and kp_tst")
    p = map_points(xy_r, a)
    inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    n = int(inside.sum())
    if n == 0:
        return float("nan")
    if len(xy_t) == 0:
        return 0.0
    p = p[inside]
    tree = cKDTree(xy_t)
    if scale_tol is None:
        d, _ = tree.query(p, k=1)
        return float(np.mean(d <= tol_px))
    zoom = float(np.sqrt(abs(np.linalg.det(a[:, :2]))))
    s_map = s_r[inside] * zoom
    lim = np.log1p(scale_tol)
    near = tree.query_ball_point(p, r=tol_px)
    hit = np.array([any(abs(np.log(s_t[j] / s)) <= lim for j in js)
                    for js, s in zip(near, s_map)], bool)
    return float(hit.mean())
