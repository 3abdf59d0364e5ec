"""A bounded, well-spread set of the best features of a reference grid.

The tracker's cost is per grid feature (a window per feature and camera, every frame), and
on realistic skin the pipeline finds several times more of them than on ideal skin (hair,
stains and the texture under glare; 1200-1700 SURF features on a half-size realistic
patch against ~250 on an ideal one). ``select_spread`` keeps at most ``max_features``:

1. **Spread**: the features' reference points are binned on the patch, in squares of
   ``bin_mm`` in the plane of their two principal axes (mm, so a bin is the same skin area
   whatever the camera distance); the bins take turns, each giving its best remaining
   feature, until ``max_features`` are kept. A crowded region (a tuft of hair) then counts
   no more than a sparse one, so the pose is the motion of the whole patch, not of where
   the features happen to crowd: on a skin that breathes (a stretching cylinder) these
   differ by tens of microns.
2. **Best first** within a bin and within a turn: the smallest predicted 3-D error,
   ``quality_mm``; ``grid_quality_mm`` gives it for a grid: the RMS of the point's
   triangulation covariance, scaled by the feature's own pixel noise estimated from its
   reprojection residual (``rms_px * sqrt(n / (2 n - 3))`` for n views, at least
   ``min_sigma_px``) over the grid's. A feature blurred by a highlight or crossed by a hair
   in one view triangulates worse than the others, and is also the one whose position
   moves when the lamps or the patient move (measured on a realistic cylinder, seed 74:
   the best 30 % by this score have a median 3-D error of 0.09-0.11 mm in each of three
   tracked frames, the rest 0.15-0.18 mm).

Deterministic (no randomness), plain indices out.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["select_spread", "grid_quality_mm", "patch_coordinates_mm", "patch_frame"]


def patch_frame(points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (3,), axes (3, 3)) of a patch of points: the columns of ``axes`` are its
    principal axes, largest extent first (the last is the patch's normal direction)."""
    X = np.asarray(points_mm, np.float64)
    c = X.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((X - c).T))
    return c, vec[:, [2, 1, 0]]


def patch_coordinates_mm(points_mm: np.ndarray) -> np.ndarray:
    """(N, 2) coordinates of the points along their two principal axes (mm, about their
    centroid)."""
    X = np.asarray(points_mm, np.float64)
    if len(X) < 3:
        return np.zeros((len(X), 2))
    c, axes = patch_frame(X)
    return (X - c) @ axes[:, :2]


def grid_quality_mm(cov_mm2: np.ndarray, rms_px: np.ndarray, n_views: np.ndarray, *,
                    sigma_px: float, min_sigma_px: float) -> np.ndarray:
    """(N,) predicted RMS 3-D error of each grid point (mm): its covariance (computed for
    ``sigma_px``) rescaled to its own pixel noise (module docstring)."""
    n = np.asarray(n_views, np.float64)
    own = np.asarray(rms_px, np.float64) * np.sqrt(n / np.maximum(2 * n - 3, 1))
    own = np.maximum(own, min_sigma_px)
    tr = np.sqrt(np.maximum(np.trace(cov_mm2, axis1=1, axis2=2), 0.0))
    return tr * own / sigma_px


def select_spread(points_mm, quality_mm, *, max_features: int, bin_mm: float) -> np.ndarray:
    """Indices (sorted) of at most ``max_features`` of the points (N, 3), spread over the
    patch in bins of ``bin_mm`` and best (smallest ``quality_mm``) first; all of them when
    there are no more than ``max_features``."""
    X = np.asarray(points_mm, np.float64)
    q = np.asarray(quality_mm, np.float64)
    n = len(X)
    if isinstance(max_features, bool) or not isinstance(max_features, int) or max_features < 1:
        raise ValueError(f"max_features: expected an integer >= 1, got {max_features!r}")
    if not (isinstance(bin_mm, int | float) and math.isfinite(bin_mm) and bin_mm > 0):
        raise ValueError(f"bin_mm: expected a number > 0, got {bin_mm!r}")
    if q.shape != (n,) or X.shape != (n, 3):
        raise ValueError(f"points_mm (N, 3) and quality_mm (N,) expected, got {X.shape} and "
                         f"{q.shape}")
    if n <= max_features:
        return np.arange(n, dtype=np.int64)
    q = np.where(np.isfinite(q), q, np.inf)
    ab = np.floor(patch_coordinates_mm(X) / bin_mm).astype(np.int64)
    _, cell = np.unique(ab, axis=0, return_inverse=True)
    cell = cell.ravel()
    # the rank of each feature within its bin (0 = the bin's best)
    order = np.lexsort((q, cell))
    first = np.r_[True, cell[order][1:] != cell[order][:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n) - start
    # every bin's best, then every bin's second best, ... each turn best first
    keep = np.lexsort((q, rank))[:max_features]
    return np.sort(keep)
