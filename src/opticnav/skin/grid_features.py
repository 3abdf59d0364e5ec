"""Skin features of a reference grid found again in a camera image: in windows, or anywhere.

The tracker's detector works on the RAW (distorted) grey image, as it comes from the
camera: no undistortion and no CLAHE per frame (the reference grid's descriptors are taken
on the raw reference images the same way, so both sides agree), and positions are raw
pixels, which ``Camera.project`` predicts directly.

* ``detect_in_windows``: around each predicted position (a window of ``radius_px``), SURF's
  Fast-Hessian maxima at the expected scale (``features.surf.detect_surf_windows``), or the
  MSER regions of a small crop (``skin.mser.detect_mser``), each described by an upright
  SURF descriptor taken on one integral image of the windows' bounding box.
* ``detect_full``: the whole image (re-acquisition): SURF or MSER + SURF descriptors.
* ``match_windows``: per window, the candidate of the grid feature's Laplacian sign with the
  smallest descriptor SSD, if it is below ``max_ssd`` and passes the ratio test against the
  window's second-best distinct candidate; a maximum claimed by two windows goes to the
  better one.
* ``match_descriptors``: grid descriptors against a whole image's (mutual best, ratio,
  sign), for re-acquisition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from opticnav.features.keypoints import Keypoints
from opticnav.features.surf import (
    SurfOptions,
    describe_surf,
    describe_surf_integral,
    detect_and_describe_surf,
    detect_surf_windows,
    integral_image,
)
from opticnav.geometry.camera import Camera
from opticnav.skin.mser import MserOptions, detect_mser, mole_mser_options

__all__ = ["GRID_DETECTORS", "FeatureOptions", "Candidates", "detect_in_windows",
           "detect_full", "match_windows", "match_descriptors"]

GRID_DETECTORS = ("surf", "mser")
#: crops of the windows start on multiples of this (the coarsest SURF step of 4 octaves:
#: the detector's sampling grid is then the full image's)
_ALIGN_PX = 16
#: an upright SURF descriptor's window reaches 10 sqrt(2) x Bay's scale s = 0.733 sigma
_DESCRIPTOR_REACH_PER_SIGMA = 10.5


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class FeatureOptions:
    """The tracker's detector on raw images (validated).

    detector:           "surf" or "mser".
    surf:               SURF options of the full-frame search and of the windows (the
                        windows use ``hessian_threshold x window_threshold_ratio``: a grid
                        feature found at the reference is looked for even where its
                        response has dropped a little); upright descriptors.
    window_threshold_ratio: in (0, 1].
    mser:               MSER options; None = ``MserOptions.for_moles`` per camera from
                        ``mole_diameter_mm`` and the working depths.
    max_ssd:            largest descriptor SSD of a match (unit descriptors: 0..4).
    ratio:              Lowe's ratio on descriptor distances (best / second best).
    """

    detector: str = "surf"
    surf: SurfOptions = field(default_factory=lambda: SurfOptions(hessian_threshold=4.0,
                                                                  upright=True))
    window_threshold_ratio: float = 0.5
    mser: MserOptions | None = None
    mole_diameter_mm: tuple[float, float] = (0.8, 4.0)
    min_depth_mm: float = 400.0
    max_depth_mm: float = 1000.0
    max_ssd: float = 0.3
    ratio: float = 0.9

    def __post_init__(self):
        if self.detector not in GRID_DETECTORS:
            raise ValueError(f"FeatureOptions.detector: expected one of {GRID_DETECTORS}, "
                             f"got {self.detector!r}")
        if not isinstance(self.surf, SurfOptions):
            raise ValueError("FeatureOptions.surf: expected SurfOptions")
        if not self.surf.upright or self.surf.extended:
            raise ValueError("FeatureOptions.surf: upright 64-D descriptors expected "
                             "(upright=True, extended=False)")
        if self.mser is not None and not isinstance(self.mser, MserOptions):
            raise ValueError("FeatureOptions.mser: expected MserOptions or None")
        r = self.window_threshold_ratio
        if not (_num(r) and 0 < r <= 1):
            raise ValueError(f"FeatureOptions.window_threshold_ratio: expected in (0, 1], "
                             f"got {r!r}")
        dm = tuple(self.mole_diameter_mm)
        if len(dm) != 2 or not all(_num(v) and v > 0 for v in dm) or dm[0] > dm[1]:
            raise ValueError(f"FeatureOptions.mole_diameter_mm: expected (min, max) > 0, "
                             f"got {self.mole_diameter_mm!r}")
        object.__setattr__(self, "mole_diameter_mm", dm)
        if not (_num(self.min_depth_mm) and _num(self.max_depth_mm)
                and 0 < self.min_depth_mm < self.max_depth_mm):
            raise ValueError("FeatureOptions.min_depth_mm, max_depth_mm: need 0 < min < max")
        if not (_num(self.max_ssd) and 0 < self.max_ssd <= 4):
            raise ValueError(f"FeatureOptions.max_ssd: expected in (0, 4], got "
                             f"{self.max_ssd!r}")
        if not (_num(self.ratio) and 0 < self.ratio <= 1):
            raise ValueError(f"FeatureOptions.ratio: expected in (0, 1], got {self.ratio!r}")

    def mser_options(self, camera: Camera) -> MserOptions:
        return mole_mser_options(self, camera)

    @property
    def window_surf(self) -> SurfOptions:
        return SurfOptions(**{**self.surf.__dict__, "hessian_threshold":
                              self.surf.hessian_threshold * self.window_threshold_ratio})


@dataclass(frozen=True, eq=False)
class Candidates:
    """Features found in one image (K rows): ``window`` (K,) the window each came from (-1
    for a full-frame search), keypoints in raw image pixels, descriptors (K, 64) float32,
    ``key`` (K,) equal for the same feature found from two windows."""

    window: np.ndarray
    keypoints: Keypoints
    descriptors: np.ndarray
    key: np.ndarray

    def __len__(self) -> int:
        return len(self.window)

    @staticmethod
    def empty() -> Candidates:
        return Candidates(np.zeros(0, np.int64), Keypoints.empty(), np.zeros((0, 64), np.float32),
                          np.zeros(0, np.int64))


def _check_image(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 2:
        raise ValueError(f"image: expected a grey uint8 image, got {a.dtype} {a.shape}")
    return a


def _mser_windows(img: np.ndarray, centres: np.ndarray, sigma: np.ndarray, radius: np.ndarray,
                  options: MserOptions) -> tuple[np.ndarray, Keypoints]:
    """MSER regions of a small crop per window, kept where their centre is in the window."""
    h, w = img.shape
    wins, parts = [], []
    for i, (c, s, r) in enumerate(zip(centres, sigma, radius)):
        half = r + 3.0 * s + 4.0
        x0, x1 = max(0, int(c[0] - half)), min(w, int(math.ceil(c[0] + half)) + 1)
        y0, y1 = max(0, int(c[1] - half)), min(h, int(math.ceil(c[1] + half)) + 1)
        if x1 - x0 < 4 or y1 - y0 < 4:
            continue
        kp = detect_mser(img[y0:y1, x0:x1], options=options)
        if len(kp) == 0:
            continue
        xy = kp.xy + (x0, y0)
        keep = np.flatnonzero(np.sum((xy - c) ** 2, axis=1) <= r * r)
        if len(keep):
            kp = kp.subset(keep)
            parts.append(Keypoints(xy[keep], kp.scale, kp.angle, kp.response, kp.sign))
            wins.append(np.full(len(keep), i, np.int64))
    if not parts:
        return np.zeros(0, np.int64), Keypoints.empty()
    return (np.concatenate(wins),
            Keypoints(*(np.concatenate([getattr(p, f) for p in parts])
                        for f in ("xy", "scale", "angle", "response", "sign"))))


def detect_in_windows(image, camera: Camera, centres_xy, sigma_px, *, radius_px,
                      options: FeatureOptions) -> Candidates:
    """Features near predicted raw pixels ``centres_xy`` (N, 2) of expected scale
    ``sigma_px`` (N,), within ``radius_px`` (N,) or a number; see the module docstring.

    Windows whose centre lies outside the image find nothing. Only one integral image is
    computed, over the windows' bounding box (with the descriptors' reach), aligned to the
    detector's sampling grid.
    """
    img = _check_image(image)
    h, w = img.shape
    c = np.asarray(centres_xy, np.float64).reshape(-1, 2)
    n = len(c)
    sig = np.asarray(sigma_px, np.float64).reshape(n)
    rad = np.broadcast_to(np.asarray(radius_px, np.float64), (n,)).copy()
    inside = (np.all(np.isfinite(c), axis=1) & (c[:, 0] >= 0) & (c[:, 0] <= w - 1)
              & (c[:, 1] >= 0) & (c[:, 1] <= h - 1))
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return Candidates.empty()
    ci, si, ri = c[idx], sig[idx], rad[idx]
    reach = ri + _DESCRIPTOR_REACH_PER_SIGMA * si * 1.15 + 4.0
    x0 = max(0, int(np.floor(np.min(ci[:, 0] - reach))) // _ALIGN_PX * _ALIGN_PX)
    y0 = max(0, int(np.floor(np.min(ci[:, 1] - reach))) // _ALIGN_PX * _ALIGN_PX)
    x1 = min(w, int(np.ceil(np.max(ci[:, 0] + reach))) + 1)
    y1 = min(h, int(np.ceil(np.max(ci[:, 1] + reach))) + 1)
    crop = img[y0:y1, x0:x1]
    ii = integral_image(crop)
    off = np.array([x0, y0], np.float64)
    if options.detector == "surf":
        win, kp, key = detect_surf_windows(ii, ci - off, si, radius_px=ri,
                                           options=options.window_surf)
    else:
        win, kp = _mser_windows(crop, ci - off, si, ri, options.mser_options(camera))
        # the same region seen from two windows has the same centre
        q = np.round(kp.xy * 64.0).astype(np.int64)
        key = q[:, 0] * 1_000_003 + q[:, 1]
    if len(kp) == 0:
        return Candidates.empty()
    kp, desc, valid = describe_surf_integral(ii, kp, upright=True)
    ok = np.flatnonzero(valid)
    kp = kp.subset(ok)
    return Candidates(idx[win[ok]], Keypoints(kp.xy + off, kp.scale, kp.angle, kp.response,
                                              kp.sign),
                      desc[ok], key[ok])


def detect_full(image, camera: Camera, *, options: FeatureOptions) -> Candidates:
    """Every feature of the whole raw image (the re-acquisition's and the reference's
    detector)."""
    img = _check_image(image)
    if options.detector == "surf":
        kp, desc = detect_and_describe_surf(img, options=options.surf)
    else:
        kp = detect_mser(img, options=options.mser_options(camera))
        if len(kp):
            kp, desc, valid = describe_surf(img, kp, upright=True)
            ok = np.flatnonzero(valid)
            kp, desc = kp.subset(ok), desc[ok]
        else:
            desc = np.zeros((0, 64), np.float32)
    n = len(kp)
    return Candidates(np.full(n, -1, np.int64), kp, desc, np.arange(n, dtype=np.int64))


def _ssd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.maximum(np.sum(a * a, axis=-1) + np.sum(b * b, axis=-1) - 2 * np.sum(a * b, axis=-1),
                      0.0)


def match_windows(cands: Candidates, n_windows: int, descriptors, sign, *,
                  options: FeatureOptions) -> tuple[np.ndarray, np.ndarray]:
    """Per window w (of ``n_windows``), the candidate matching the grid feature of descriptor
    ``descriptors[w]`` (64,) and Laplacian sign ``sign[w]``; returns (index (n_windows,) into
    ``cands``, -1 = none; its SSD, NaN = none)."""
    best = np.full(n_windows, -1, np.int64)
    best_ssd = np.full(n_windows, np.nan)
    if len(cands) == 0:
        return best, best_ssd
    desc = np.asarray(descriptors, np.float32).reshape(n_windows, -1)
    sg = np.asarray(sign).reshape(n_windows)
    wv = cands.window
    ok = cands.keypoints.sign == sg[wv]
    ssd = np.where(ok, _ssd(cands.descriptors, desc[wv]), np.inf)
    order = np.lexsort((ssd, wv))
    w_sorted, s_sorted = wv[order], ssd[order]
    starts = np.flatnonzero(np.r_[True, w_sorted[1:] != w_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    for s, e in zip(starts, ends):
        w = w_sorted[s]
        b = s_sorted[s]
        if not (b <= options.max_ssd):
            continue
        kb = cands.key[order[s]]
        second = np.inf
        for j in range(s + 1, e):
            if cands.key[order[j]] != kb:
                second = s_sorted[j]
                break
        if np.isfinite(second) and math.sqrt(b / max(second, 1e-300)) > options.ratio:
            continue
        best[w] = order[s]
        best_ssd[w] = b
    # one image feature, one grid feature: the better window keeps it
    taken = np.flatnonzero(best >= 0)
    if len(taken) > 1:
        keys = cands.key[best[taken]]
        o = np.lexsort((best_ssd[taken], keys))
        dup = np.r_[False, keys[o][1:] == keys[o][:-1]]
        drop = taken[o][dup]
        best[drop] = -1
        best_ssd[drop] = np.nan
    return best, best_ssd


def match_descriptors(cands: Candidates, descriptors, sign, *, options: FeatureOptions
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Grid descriptors (N, 64) and signs (N,) against a whole image's candidates: mutual
    best by SSD, same sign, ratio test, ``max_ssd``. Returns (index (N,) into ``cands``, -1 =
    none; SSD)."""
    d = np.asarray(descriptors, np.float64)
    n = len(d)
    best = np.full(n, -1, np.int64)
    best_ssd = np.full(n, np.nan)
    if len(cands) == 0 or n == 0:
        return best, best_ssd
    c = cands.descriptors.astype(np.float64)
    ssd = np.maximum(np.sum(d * d, 1)[:, None] + np.sum(c * c, 1)[None, :] - 2 * d @ c.T, 0.0)
    ssd[np.asarray(sign).reshape(n)[:, None] != cands.keypoints.sign[None, :]] = np.inf
    if ssd.shape[1] >= 2:
        two = np.partition(ssd, 1, axis=1)[:, :2]
        b1, b2 = two[:, 0], two[:, 1]
    else:
        b1, b2 = ssd[:, 0], np.full(n, np.inf)
    j = np.argmin(ssd, axis=1)
    mutual = np.argmin(ssd, axis=0)[j] == np.arange(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio_ok = ~np.isfinite(b2) | (np.sqrt(b1 / b2) <= options.ratio)
    ok = (b1 <= options.max_ssd) & mutual & ratio_ok
    best[ok] = j[ok]
    best_ssd[ok] = b1[ok]
    return best, best_ssd
