"""Stereo matching of skin features along rectified epipolar lines.

Per camera pair the keypoints of both cameras (ideal = undistorted pixels, as detected on
the undistorted image) are mapped to the rectified pair's pixels by the rectifying
homographies; no image is resampled. A candidate pair (i in a, j in b) must satisfy

* ``|y_a - y_b| <= y_tolerance_px`` (rectified rows);
* ``d_low <= x_a - x_b <= d_high``, the disparity range of the working depths
  (``Rectification.disparity_range``), widened by ``disparity_margin_px``;
* optionally the same Laplacian sign (``Keypoints.sign``; 0 = unknown matches anything).

Its cost is the SSD of the two descriptors. Per keypoint of a the best candidate is kept if
(optionally) the ratio test passes -- ``sqrt(ssd_best / ssd_second) <= ratio``, Lowe's test on
descriptor distances -- and (optionally) it is also the best for its keypoint of b
(mutual best). ``max_ssd`` bounds the SSD. Vectorised: b sorted by rectified y, a window
search with ``searchsorted``, candidates expanded in chunks.

Vertical pairs: OpenCV's calibrated rectification needs a mostly horizontal baseline;
``pair_rectification`` rotates both (ideal, distortion-free) cameras by 90 degrees about
their optical axes for a vertical pair, so every pair of a C-arm's 2x2 camera layout gets a
horizontal rectified geometry. The returned ``PairRectification`` maps ideal pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from opticnav._checks import as_points
from opticnav.geometry.camera import Camera
from opticnav.geometry.epipolar import rectify_calibrated
from opticnav.geometry.rigid import Rigid3

__all__ = ["MatchOptions", "Matches", "PairRectification", "pair_rectification",
           "match_rectified"]


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class MatchOptions:
    """Matching tolerances.

    y_tolerance_px:       max |y_a - y_b| in rectified pixels (> 0).
    disparity_margin_px:  widening of the working-depth disparity range (>= 0).
    ratio:                Lowe's ratio on descriptor distances in (0, 1]; None = no test.
    mutual:               keep only mutual best matches.
    same_sign:            require the same Laplacian sign (0 matches anything).
    max_ssd:              upper bound on the SSD (unit descriptors: in [0, 4]); None = none.
    """

    y_tolerance_px: float = 1.0
    disparity_margin_px: float = 4.0
    ratio: float | None = 0.9
    mutual: bool = True
    same_sign: bool = True
    max_ssd: float | None = 0.5

    def __post_init__(self):
        if not (_num(self.y_tolerance_px) and self.y_tolerance_px > 0):
            raise ValueError(f"MatchOptions.y_tolerance_px: expected > 0, "
                             f"got {self.y_tolerance_px!r}")
        if not (_num(self.disparity_margin_px) and self.disparity_margin_px >= 0):
            raise ValueError(f"MatchOptions.disparity_margin_px: expected >= 0, "
                             f"got {self.disparity_margin_px!r}")
        if self.ratio is not None and not (_num(self.ratio) and 0 < self.ratio <= 1):
            raise ValueError(f"MatchOptions.ratio: expected None or in (0, 1], "
                             f"got {self.ratio!r}")
        if self.max_ssd is not None and not (_num(self.max_ssd) and self.max_ssd > 0):
            raise ValueError(f"MatchOptions.max_ssd: expected None or > 0, got {self.max_ssd!r}")
        for f in ("mutual", "same_sign"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"MatchOptions.{f}: expected a bool")


@dataclass(frozen=True, eq=False)
class Matches:
    """M matches: ``indices`` (M, 2) int64 keypoint indices (a, b), ``ssd`` (M,) float64."""

    indices: np.ndarray
    ssd: np.ndarray

    def __len__(self) -> int:
        return len(self.indices)

    @staticmethod
    def empty() -> Matches:
        return Matches(np.zeros((0, 2), np.int64), np.zeros(0))


@dataclass(frozen=True, eq=False)
class PairRectification:
    """Ideal-pixel -> rectified-pixel homographies of a pair, and its disparity range.

    ``H_a``, ``H_b`` (3, 3) map ideal (undistorted, same K) pixels of cam_a / cam_b to the
    rectified pair; ``f_px``, ``baseline_mm``, ``disparity_offset_px`` as
    ``Rectification`` (disparity = x_a - x_b = f B / Z + offset); ``rotated``: the pair
    was vertical and both cameras were turned by 90 degrees.
    """

    H_a: np.ndarray
    H_b: np.ndarray
    f_px: float
    baseline_mm: float
    disparity_offset_px: float
    rotated: bool

    def to_rectified(self, ideal_px, side: str) -> np.ndarray:
        H = {"a": self.H_a, "b": self.H_b}.get(side)
        if H is None:
            raise ValueError(f"side: expected 'a' or 'b', got {side!r}")
        p = as_points(ideal_px, 2, "ideal_px")
        h = p @ H[:, :2].T + H[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            return h[:, :2] / h[:, 2:3]

    def disparity_range(self, min_depth_mm: float, max_depth_mm: float) -> tuple[float, float]:
        if not (_num(min_depth_mm) and _num(max_depth_mm) and 0 < min_depth_mm < max_depth_mm):
            raise ValueError(f"min_depth_mm, max_depth_mm: need 0 < min < max, got "
                             f"{min_depth_mm!r}, {max_depth_mm!r}")
        fb = self.f_px * self.baseline_mm
        d1 = fb / min_depth_mm + self.disparity_offset_px
        d2 = fb / max_depth_mm + self.disparity_offset_px
        return (min(d1, d2), max(d1, d2))


_RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _ideal(cam: Camera, rotate: bool) -> tuple[Camera, np.ndarray]:
    """The distortion-free camera (optionally turned 90 deg about z) and its pixel map G."""
    if not rotate:
        return Camera(cam.name, cam.width, cam.height, cam.K, np.zeros(5),
                      cam.cam_from_world), np.eye(3)
    T = cam.cam_from_world
    turned = Rigid3(_RZ90 @ T.R, _RZ90 @ T.t)
    G = cam.K @ _RZ90 @ cam.K_inv  # ideal pixels of cam -> ideal pixels of the turned cam
    return Camera(cam.name, cam.width, cam.height, cam.K, np.zeros(5), turned), G


def pair_rectification(cam_a: Camera, cam_b: Camera) -> PairRectification:
    """Calibrated rectification of a pair (``rectify_calibrated``) on ideal pixels."""
    if not isinstance(cam_a, Camera) or not isinstance(cam_b, Camera):
        raise ValueError("cam_a, cam_b: expected two Camera objects")
    rel = cam_b.cam_from_world @ cam_a.cam_from_world.inverse()
    t = rel.t
    if np.linalg.norm(t) < 1e-9:
        raise ValueError(f"cam_a, cam_b: {cam_a.name} and {cam_b.name} share a centre "
                         "(no baseline)")
    # cv2.stereoRectify calls a pair horizontal when |x| > |y| of the baseline turned by
    # half the relative rotation; decide as it does (the plain t misjudges pairs whose
    # cameras are turned far from each other)
    t_half = Rigid3.from_rodrigues(-0.5 * rel.rvec, np.zeros(3)).R @ t
    rotate = abs(t_half[1]) > abs(t_half[0])
    ia, Ga = _ideal(cam_a, rotate)
    ib, Gb = _ideal(cam_b, rotate)
    r = rectify_calibrated(ia, ib, alpha=-1)
    return PairRectification(r.H_a @ Ga, r.H_b @ Gb, r.f_px, r.baseline_mm,
                             r.disparity_offset_px, rotate)


def _candidates(ya: np.ndarray, yb_sorted: np.ndarray, tol: float):
    lo = np.searchsorted(yb_sorted, ya - tol, side="left")
    hi = np.searchsorted(yb_sorted, ya + tol, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(ya)), counts)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    jb = np.arange(len(ia)) + start
    return ia, jb


def _group_best(key: np.ndarray, cost: np.ndarray, n: int):
    """Per group key: (best index into the arrays or -1, best cost, second cost or inf)."""
    order = np.lexsort((cost, key))
    k = key[order]
    first = np.ones(len(k), bool)
    first[1:] = k[1:] != k[:-1]
    best = np.full(n, -1, np.int64)
    best_cost = np.full(n, np.inf)
    second = np.full(n, np.inf)
    fi = np.flatnonzero(first)
    best[k[fi]] = order[fi]
    best_cost[k[fi]] = cost[order[fi]]
    nxt = fi + 1
    has2 = nxt < len(k)
    has2[has2] = k[nxt[has2]] == k[fi[has2]]
    second[k[fi[has2]]] = cost[order[nxt[has2]]]
    return best, best_cost, second


def match_rectified(xy_a, desc_a, xy_b, desc_b, *, disparity_range_px: tuple[float, float],
                    options: MatchOptions = MatchOptions(), sign_a=None, sign_b=None,
                    chunk: int = 200_000) -> Matches:
    """Match keypoints given in RECTIFIED pixels (N_a, 2), (N_b, 2) with descriptors.

    ``disparity_range_px``: (low, high) of ``x_a - x_b``; it is widened by
    ``options.disparity_margin_px``. Returns ``Matches`` sorted by index in a.
    """
    if not isinstance(options, MatchOptions):
        raise ValueError(f"options: expected MatchOptions, got {type(options).__name__}")
    pa = as_points(xy_a, 2, "xy_a")
    pb = as_points(xy_b, 2, "xy_b")
    da = np.asarray(desc_a, np.float32)
    db = np.asarray(desc_b, np.float32)
    if da.ndim != 2 or len(da) != len(pa):
        raise ValueError(f"desc_a: expected shape ({len(pa)}, D), got {da.shape}")
    if db.ndim != 2 or len(db) != len(pb) or (len(db) and db.shape[1] != da.shape[1]):
        raise ValueError(f"desc_b: expected shape ({len(pb)}, {da.shape[1]}), got {db.shape}")
    lo, hi = (float(v) for v in disparity_range_px)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"disparity_range_px: expected finite (low, high) with low <= high, "
                         f"got {disparity_range_px!r}")
    lo -= options.disparity_margin_px
    hi += options.disparity_margin_px
    if options.same_sign:
        sa = np.zeros(len(pa), np.int8) if sign_a is None else np.asarray(sign_a, np.int8)
        sb = np.zeros(len(pb), np.int8) if sign_b is None else np.asarray(sign_b, np.int8)
        if sa.shape != (len(pa),) or sb.shape != (len(pb),):
            raise ValueError("sign_a, sign_b: expected one sign per keypoint")
    if len(pa) == 0 or len(pb) == 0:
        return Matches.empty()
    fa = np.all(np.isfinite(pa), axis=1)
    fb = np.all(np.isfinite(pb), axis=1)
    ob = np.flatnonzero(fb)[np.argsort(pb[fb, 1], kind="stable")]
    ia_all, jpos = _candidates(np.where(fa, pa[:, 1], np.inf), pb[ob, 1],
                               options.y_tolerance_px)
    ib_all = ob[jpos]
    keep_ia, keep_ib, keep_c = [], [], []
    for s in range(0, len(ia_all), chunk):
        ia = ia_all[s:s + chunk]
        ib = ib_all[s:s + chunk]
        d = pa[ia, 0] - pb[ib, 0]
        ok = (d >= lo) & (d <= hi)
        if options.same_sign:
            ok &= (sa[ia] == sb[ib]) | (sa[ia] == 0) | (sb[ib] == 0)
        ia, ib = ia[ok], ib[ok]
        diff = da[ia] - db[ib]
        c = np.einsum("ij,ij->i", diff, diff, dtype=np.float64)
        keep_ia.append(ia)
        keep_ib.append(ib)
        keep_c.append(c)
    if not keep_ia:
        return Matches.empty()
    ia = np.concatenate(keep_ia)
    ib = np.concatenate(keep_ib)
    c = np.concatenate(keep_c)
    if len(ia) == 0:
        return Matches.empty()
    best_a, cost_a, second_a = _group_best(ia, c, len(pa))
    sel = best_a[best_a >= 0]
    good = np.ones(len(sel), bool)
    i_sel = ia[sel]
    if options.ratio is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            good &= cost_a[i_sel] <= options.ratio ** 2 * second_a[i_sel]
    if options.max_ssd is not None:
        good &= c[sel] <= options.max_ssd
    if options.mutual:
        best_b, _, _ = _group_best(ib, c, len(pb))
        good &= best_b[ib[sel]] == sel
    sel = sel[good]
    order = np.argsort(ia[sel], kind="stable")
    sel = sel[order]
    return Matches(np.column_stack([ia[sel], ib[sel]]).astype(np.int64), c[sel])
