"""Consistency of stereo matches with the other cameras: a camera that sees a point must see
the same feature there.

A match of one pair (keypoint i of camera a, keypoint j of camera b) triangulates to X. Each
other camera c of the frame "sees" X when X lies in front of c and projects inside c's image
(with the whole descriptor window inside it) and inside c's ROI mask. There, the SURF
descriptor is computed in c's (pre-processed, undistorted) image at X's ideal projection, at
the scale the feature has in c (its Gaussian-equivalent scale in a and b times their depth
over c's depth, averaged), and compared with the two matched descriptors:

    cost_c = (SSD(d_c, d_a) + SSD(d_c, d_b)) / 2.

How alike two views of one feature are depends on the images (noise, the angle between
the views, lighting): on the rendered skin phantom the SSD of a correct match is ~0.006, on
the real Middlebury dino ~0.1. The thresholds therefore scale with the frame's own SSD
scale ``s2``: the median SSD of its **loop-closed** matches, those whose two keypoints are
also matched (mutual best, in the pairs with a third camera c) to one and the same keypoint
of c -- three independent matches that agree, almost always correct (97 % inside the
dino's bounding box, 99 % on the skin phantom's surface). With fewer than ``min_loops`` of
them the median SSD of all the frame's matches stands in.

A loop-closed match is confirmed (a third camera's keypoint agrees); any other match is
**confirmed** when some camera that sees it has ``cost_c <= third_view_factor *
s2``. A match that no camera confirms -- no other camera sees it, or those that do see
something else there (because the point is occluded in them, or because the match is
wrong) -- is kept only when its own SSD is at most ``two_view_factor * s2``: two views
alone must agree as closely as a typical correct match. A frame with no camera besides
the pair has nothing to check against and keeps its matches unchanged.

The descriptor is computed at the projection, not searched for among c's keypoints: a
detector finds the same feature again in only a fraction of the views of a real scene
(measured on the Middlebury dino: 20-30 % of the correct matches had a keypoint of c within
2 px of the projection with a similar descriptor, while the descriptor at the projection was
similar for 60-75 %).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from opticnav._checks import as_points
from opticnav.features.keypoints import Keypoints
from opticnav.features.surf import describe_surf
from opticnav.geometry.camera import Camera

__all__ = ["View", "third_view_costs", "loop_closed", "ssd_scale", "consistent_matches"]


@dataclass(frozen=True, eq=False)
class View:
    """One camera's pre-processed image as the check reads it.

    camera: the camera (its ideal pinhole model is used: the image is undistorted);
    image: the grey image the descriptors were computed on (undistorted, CLAHE);
    integral: ``features.surf.integral_image(image)``; mask: None or the (H, W) ROI mask
    (non-zero = usable); levels: ``features.surf.image_levels(image, mask)`` where it was
    computed with the view (SURF's threshold reads it), else None.
    """

    camera: Camera
    image: np.ndarray
    integral: np.ndarray
    mask: np.ndarray | None = None
    levels: tuple[float, float] | None = None


def _ideal_projection(cam: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = cam.world_to_cam(points)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p[:, :2] / z[:, None]
    K = cam.K
    return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]]), z


def third_view_costs(points_mm, *, cam_a: Camera, cam_b: Camera, scale_a, scale_b,
                     desc_a, desc_b, views: Sequence[View], upright: bool = True
                     ) -> np.ndarray:
    """(M, len(views)) descriptor costs of M matches in each other view; NaN where that view
    does not see the point (module docstring).

    ``points_mm`` (M, 3) the matches' triangulated points (world); ``scale_a``, ``scale_b``
    (M,) their keypoints' Gaussian-equivalent scales (px) in a and b; ``desc_a``, ``desc_b``
    (M, D) their SURF descriptors (D = 128: extended). ``upright``: U-SURF descriptors
    (angle 0), else the dominant orientation is computed in each view, as for the matched
    descriptors.
    """
    X = as_points(points_mm, 3, "points_mm")
    m = len(X)
    sa = np.asarray(scale_a, np.float64).reshape(-1)
    sb = np.asarray(scale_b, np.float64).reshape(-1)
    da = np.asarray(desc_a, np.float32)
    db = np.asarray(desc_b, np.float32)
    if sa.shape != (m,) or sb.shape != (m,) or da.ndim != 2 or da.shape[0] != m \
            or db.shape != da.shape or da.shape[1] not in (64, 128):
        raise ValueError(f"scale_a, scale_b, desc_a, desc_b: expected {m} rows each (one per "
                         f"point; SURF descriptors of 64 or 128 values), got {sa.shape}, "
                         f"{sb.shape}, {da.shape}, {db.shape}")
    extended = da.shape[1] == 128
    out = np.full((m, len(views)), np.nan)
    if m == 0:
        return out
    za = cam_a.world_to_cam(X)[:, 2]
    zb = cam_b.world_to_cam(X)[:, 2]
    for k, v in enumerate(views):
        xy, zc = _ideal_projection(v.camera, X)
        h, w = v.image.shape
        sees = (zc > 0) & np.all(np.isfinite(xy), axis=1)
        sees &= (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
        idx = np.flatnonzero(sees)
        if v.mask is not None and len(idx):
            xi = np.rint(xy[idx, 0]).astype(np.intp)
            yi = np.rint(xy[idx, 1]).astype(np.intp)
            idx = idx[v.mask[yi, xi] != 0]
        if len(idx) == 0:
            continue
        sc = 0.5 * (sa[idx] * za[idx] + sb[idx] * zb[idx]) / zc[idx]
        n = len(idx)
        kp = Keypoints(xy[idx], sc, np.zeros(n), np.zeros(n), np.zeros(n, np.int8))
        _, dc, valid = describe_surf(v.image, kp, upright=upright, extended=extended,
                                     integral=v.integral)
        ea = dc - da[idx]
        eb = dc - db[idx]
        cost = 0.5 * (np.einsum("ij,ij->i", ea, ea, dtype=np.float64)
                      + np.einsum("ij,ij->i", eb, eb, dtype=np.float64))
        cost[~valid] = np.nan
        out[idx, k] = cost
    return out


def loop_closed(pairs: Sequence[tuple[str, str, np.ndarray]],
                n_keypoints: Mapping[str, int]) -> list[np.ndarray]:
    """Per pair, (M,) bool: the matches closed by a third camera (module docstring).

    ``pairs``: ``(cam_a, cam_b, indices)`` with ``indices`` (M, 2) keypoint indices in a and
    b; ``n_keypoints``: keypoints per camera. A match (i, j) of (a, b) is closed when some
    camera c has matches (i, k) in the pair of a and c and (j, k) in that of b and c.
    """
    partner: dict[tuple[str, str], np.ndarray] = {}
    for a, b, idx in pairs:
        idx = np.asarray(idx, np.int64).reshape(-1, 2)
        for x, y, col in ((a, b, 0), (b, a, 1)):
            m = np.full(n_keypoints[x], -1, np.int64)
            m[idx[:, col]] = idx[:, 1 - col]
            partner[(x, y)] = m
    out = []
    for a, b, idx in pairs:
        idx = np.asarray(idx, np.int64).reshape(-1, 2)
        closed = np.zeros(len(idx), bool)
        for c in n_keypoints:
            if c in (a, b) or (a, c) not in partner or (b, c) not in partner:
                continue
            ka = partner[(a, c)][idx[:, 0]]
            kb = partner[(b, c)][idx[:, 1]]
            closed |= (ka >= 0) & (ka == kb)
        out.append(closed)
    return out


def ssd_scale(ssd: Sequence[np.ndarray], closed: Sequence[np.ndarray], *,
              min_loops: int) -> float:
    """The frame's SSD scale: the median SSD of the loop-closed matches (of all matches with
    fewer than ``min_loops`` of them; NaN without matches)."""
    s = np.concatenate([np.asarray(x, np.float64).reshape(-1) for x in ssd]) if ssd \
        else np.zeros(0)
    c = np.concatenate([np.asarray(x, bool).reshape(-1) for x in closed]) if closed \
        else np.zeros(0, bool)
    if c.shape != s.shape:
        raise ValueError("ssd, closed: expected one flag per match")
    if np.count_nonzero(c) >= min_loops:
        return float(np.median(s[c]))
    return float(np.median(s)) if len(s) else float("nan")


def consistent_matches(costs, ssd, *, max_cost: float, two_view_max_ssd: float
                       ) -> np.ndarray:
    """(M,) bool: the matches the other views confirm (some cost <= ``max_cost``) or, where
    none does, whose own SSD is <= ``two_view_max_ssd``. ``costs`` (M, V) from
    ``third_view_costs``; with V = 0 (no other camera) every match is kept."""
    c = np.asarray(costs, np.float64)
    s = np.asarray(ssd, np.float64).reshape(-1)
    if c.ndim != 2 or c.shape[0] != len(s):
        raise ValueError(f"costs: expected shape ({len(s)}, V), got {c.shape}")
    if c.shape[1] == 0:
        return np.ones(len(s), bool)
    with np.errstate(invalid="ignore"):
        confirmed = np.any(c <= max_cost, axis=1)
    return confirmed | (s <= two_view_max_ssd)
