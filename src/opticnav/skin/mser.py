"""MSER skin features (moles): OpenCV's MSER, innermost of nested regions, moment centres.

Polarity: OpenCV's MSER on a grey image finds dark regions first and then, in a second
pass on the inverted image, bright ones; ``setPass2Only(True)`` gives the second pass
only. Dark-on-bright regions (moles) are therefore found with pass 2 on the inverted
image, bright regions (optional) with pass 2 on the image itself, so the polarity of
every region is known exactly (``Keypoints.sign``: +1 dark blob, -1 bright blob, as
SURF's Laplacian sign).

Nested regions: MSERs of one polarity form a tree (level sets: nested or disjoint). Of a
chain of nested regions around one mole only one becomes a feature (``nested``):

* ``"contrast"`` (default): the region that stands out most from its surroundings -- the
  largest difference between its mean intensity and that of the ring just outside it
  (``contrast_ring_ratio`` times its equivalent radius wide, at least 2 px). A region is
  kept when it has more contrast than every region nested in it and than the region it
  is nested in. Inner regions of a mottled mole have mole all around them (little
  contrast), outer regions that leak into the skin texture have skin inside (little
  contrast); the mole's own outline has the most. Measured on the 'pores' skin phantom
  (seed 41), whose moles are mottled: per-mole RMS 0.083 mm against 0.108 mm for
  ``"innermost"``; on the 'noise' texture (seed 40) 0.053 against 0.067 mm.
* ``"innermost"``: the region that contains no other (the darkest core of a mole).
* ``"all"``: every region.

Painting the regions into a label image in order of decreasing area labels each pixel
with the smallest region covering it; a region's parent is the label under it just before
it is painted.

Centre and scale: the region's pixel moments (mean and covariance of the pixel centres,
OpenCV's pixel convention). A uniform disc of radius r has per-axis variance r^2 / 4, and
its Gaussian-equivalent (LoG) scale is r / sqrt(2); so the scale is
``sigma = sqrt(2) * (det C)^(1/4)`` -- the same unit as SURF's keypoint scale, so that
``describe_surf`` can describe MSER features as in the study. ``angle`` is the ellipse's
major axis direction (radians, image axes) and ``response`` the region's area in px
(larger = more support).

Sizes: ``MserOptions.for_moles`` turns mole diameters (mm) and the working-depth range
(mm) into MSER's pixel areas: the smallest mole at the farthest depth gives ``min_area``,
the largest at the nearest depth ``max_area``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from opticnav._checks import as_gray_image
from opticnav.features.keypoints import Keypoints

__all__ = ["NESTED", "MserOptions", "detect_mser", "regions_to_keypoints", "innermost",
           "nesting", "region_contrast", "most_contrasted"]

NESTED = ("contrast", "innermost", "all")

_MAX_INT = 2**31 - 1  # cv2.MSER_create's areas are C ints


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class MserOptions:
    """Parameters of ``detect_mser``.

    delta:             MSER's intensity step (grey levels, >= 1).
    min_area_px:       smallest region area in pixels (>= 1).
    max_area_px:       largest region area in pixels (> min_area_px).
    max_variation:     largest relative area change over ``delta`` (> 0).
    min_diversity:     OpenCV's min_diversity in [0, 1).
    dark:              detect dark-on-bright regions (moles).
    bright:            also detect bright-on-dark regions.
    nested:            which of nested regions to keep: "contrast", "innermost" or "all"
                       (module docstring).
    contrast_ring_ratio: width of the ring around a region that "contrast" compares it
                       with, in units of the region's equivalent radius (> 0).
    max_eccentricity:  reject elongated regions: ratio of the ellipse axes (>= 1; None = any).
    weighted_centre:   intensity-weighted centroid (see ``regions_to_keypoints``).
    """

    delta: int = 4
    min_area_px: int = 12
    max_area_px: int = 4000
    max_variation: float = 0.5
    min_diversity: float = 0.2
    dark: bool = True
    bright: bool = False
    nested: str = "contrast"
    contrast_ring_ratio: float = 0.3
    max_eccentricity: float | None = 4.0
    weighted_centre: bool = True

    def __post_init__(self):
        for f, lo in (("delta", 1), ("min_area_px", 1), ("max_area_px", 2)):
            v = getattr(self, f)
            if (isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo
                    or v > _MAX_INT):
                raise ValueError(f"MserOptions.{f}: expected an integer in [{lo}, {_MAX_INT}] "
                                 f"(cv2.MSER takes C ints), got {v!r}")
            object.__setattr__(self, f, int(v))
        if self.max_area_px <= self.min_area_px:
            raise ValueError(f"MserOptions.max_area_px: must exceed min_area_px "
                             f"({self.min_area_px}), got {self.max_area_px}")
        if not (_num(self.max_variation) and self.max_variation > 0):
            raise ValueError(f"MserOptions.max_variation: expected > 0, "
                             f"got {self.max_variation!r}")
        if not (_num(self.min_diversity) and 0 <= self.min_diversity < 1):
            raise ValueError(f"MserOptions.min_diversity: expected in [0, 1), "
                             f"got {self.min_diversity!r}")
        if self.nested not in NESTED:
            raise ValueError(f"MserOptions.nested: expected one of {NESTED}, "
                             f"got {self.nested!r}")
        if not (_num(self.contrast_ring_ratio) and self.contrast_ring_ratio > 0):
            raise ValueError(f"MserOptions.contrast_ring_ratio: expected > 0, "
                             f"got {self.contrast_ring_ratio!r}")
        for f in ("dark", "bright", "weighted_centre"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"MserOptions.{f}: expected a bool")
        if not (self.dark or self.bright):
            raise ValueError("MserOptions: at least one of dark, bright must be True")
        e = self.max_eccentricity
        if e is not None and not (_num(e) and e >= 1):
            raise ValueError(f"MserOptions.max_eccentricity: expected None or >= 1, got {e!r}")

    @staticmethod
    def for_moles(*, focal_px: float, min_depth_mm: float, max_depth_mm: float,
                  min_diameter_mm: float = 0.8, max_diameter_mm: float = 4.0,
                  **kwargs) -> MserOptions:
        """Pixel areas from mole diameters (mm) over the working-depth range (mm).

        The area bounds get a 0.6x / 1.5x slack for blur, foreshortening and thresholding.
        Other ``MserOptions`` fields pass through ``kwargs``.
        """
        for name, v in (("focal_px", focal_px), ("min_depth_mm", min_depth_mm),
                        ("max_depth_mm", max_depth_mm), ("min_diameter_mm", min_diameter_mm),
                        ("max_diameter_mm", max_diameter_mm)):
            if not (_num(v) and v > 0):
                raise ValueError(f"{name}: expected a number > 0, got {v!r}")
        if max_depth_mm < min_depth_mm or max_diameter_mm < min_diameter_mm:
            raise ValueError("max_depth_mm/max_diameter_mm must not be below their minimum")
        d_min_px = focal_px * min_diameter_mm / max_depth_mm
        d_max_px = focal_px * max_diameter_mm / min_depth_mm
        # areas beyond a C int (a focal length of millions of px) mean "any size"
        a_min = min(max(5, int(math.floor(0.6 * math.pi / 4 * min(d_min_px, 1e6) ** 2))),
                    _MAX_INT - 1)
        a_max = min(max(a_min + 1, int(math.ceil(1.5 * math.pi / 4 * min(d_max_px, 1e6) ** 2))),
                    _MAX_INT)
        return MserOptions(min_area_px=a_min, max_area_px=a_max, **kwargs)


def innermost(regions, shape: tuple[int, int]) -> np.ndarray:
    """Indices of the regions (list of (K, 2) x, y pixel arrays) that contain no other.

    Regions of one polarity are nested or disjoint; see the module docstring.
    """
    n = len(regions)
    if n == 0:
        return np.zeros(0, np.intp)
    areas = np.fromiter((len(r) for r in regions), np.int64, n)
    order = np.argsort(-areas, kind="stable")
    labels = np.full(shape, -1, np.int32)
    for i in order:
        r = regions[i]
        labels[r[:, 1], r[:, 0]] = i
    kept = np.zeros(n, np.int64)
    lab = labels[labels >= 0]
    np.add.at(kept, lab, 1)
    return np.flatnonzero(kept == areas)


def nesting(regions, shape: tuple[int, int]) -> np.ndarray:
    """(N,) index of the smallest region containing each region (-1: none).

    Regions (list of (K, 2) x, y pixel arrays) of one polarity, nested or disjoint.
    """
    n = len(regions)
    parent = np.full(n, -1, np.int64)
    if n == 0:
        return parent
    areas = np.fromiter((len(r) for r in regions), np.int64, n)
    labels = np.full(shape, -1, np.int32)
    for i in np.argsort(-areas, kind="stable"):
        r = regions[i]
        parent[i] = labels[r[0, 1], r[0, 0]]
        labels[r[:, 1], r[:, 0]] = i
    return parent


def region_contrast(image, regions, *, ring_ratio: float = 0.3) -> np.ndarray:
    """(N,) mean intensity of each region minus that of the ring just outside it.

    The ring is the region dilated by ``max(2, ring_ratio * sqrt(area / pi))`` px (a disc),
    minus the region, clipped to the image. Positive for regions brighter than their
    surroundings (MSER's pass-2 regions are bright in the image they were found on).
    """
    img = np.asarray(image)
    h, w = img.shape
    out = np.zeros(len(regions))
    kernels: dict[int, np.ndarray] = {}
    for i, r in enumerate(regions):
        rad = max(2, int(round(ring_ratio * math.sqrt(len(r) / math.pi))))
        x0 = max(0, int(r[:, 0].min()) - rad)
        y0 = max(0, int(r[:, 1].min()) - rad)
        x1 = min(w, int(r[:, 0].max()) + rad + 1)
        y1 = min(h, int(r[:, 1].max()) + rad + 1)
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        m[r[:, 1] - y0, r[:, 0] - x0] = 1
        k = kernels.get(rad)
        if k is None:
            k = kernels[rad] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                         (2 * rad + 1, 2 * rad + 1))
        ring = cv2.dilate(m, k) > m
        sub = img[y0:y1, x0:x1]
        inside = float(sub[m > 0].mean())
        out[i] = inside - float(sub[ring].mean()) if ring.any() else 0.0
    return out


def most_contrasted(parent, contrast) -> np.ndarray:
    """Indices of the regions with more contrast than every region nested in them and than
    the region they are nested in (``parent`` from ``nesting``)."""
    parent = np.asarray(parent, np.int64)
    c = np.asarray(contrast, np.float64)
    n = len(c)
    if n == 0:
        return np.zeros(0, np.intp)
    # children before parents: a region's parent is larger, so sort by depth in the tree
    depth = np.zeros(n, np.int64)
    for i in range(n):
        j, d = parent[i], 0
        while j >= 0:
            d += 1
            j = parent[j]
        depth[i] = d
    best_below = np.full(n, -np.inf)
    for i in np.argsort(-depth, kind="stable"):
        p = parent[i]
        if p >= 0:
            best_below[p] = max(best_below[p], c[i], best_below[i])
    above = np.where(parent >= 0, c[np.maximum(parent, 0)], -np.inf)
    return np.flatnonzero((c > best_below) & (c > above))


def regions_to_keypoints(regions, sign: int, *, weights_image=None
                         ) -> tuple[Keypoints, np.ndarray]:
    """Keypoints from MSER regions (moments), and the (N,) ellipse axis ratios.

    ``weights_image``: the image MSER ran on (regions BRIGHT in it); if given, the centre
    is the intensity-weighted centroid with weights ``I - min(I over the region) + 1``
    (sub-pixel: it varies continuously with the intensities, where the binary region's
    centroid jumps by whole pixels as the threshold admits or drops a pixel). The scale
    and shape always come from the binary region's moments.
    """
    n = len(regions)
    if n == 0:
        return Keypoints.empty(), np.zeros(0)
    lengths = np.fromiter((len(r) for r in regions), np.int64, n)
    pts = np.concatenate(regions).astype(np.float64)
    seg = np.repeat(np.arange(n), lengths)
    cnt = lengths.astype(np.float64)
    mx = np.bincount(seg, pts[:, 0], n) / cnt
    my = np.bincount(seg, pts[:, 1], n) / cnt
    dx = pts[:, 0] - mx[seg]
    dy = pts[:, 1] - my[seg]
    # + 1/12: the variance of a pixel's uniform footprint (continuous-area moments)
    cxx = np.bincount(seg, dx * dx, n) / cnt + 1.0 / 12
    cyy = np.bincount(seg, dy * dy, n) / cnt + 1.0 / 12
    cxy = np.bincount(seg, dx * dy, n) / cnt
    if weights_image is not None:
        iv = weights_image[_regions_y(pts), _regions_x(pts)].astype(np.float64)
        lo = np.full(n, np.inf)
        np.minimum.at(lo, seg, iv)
        w = iv - lo[seg] + 1.0
        sw = np.bincount(seg, w, n)
        mx = np.bincount(seg, w * pts[:, 0], n) / sw
        my = np.bincount(seg, w * pts[:, 1], n) / sw
    tr = cxx + cyy
    disc = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0))
    l1 = 0.5 * tr + disc
    l2 = np.maximum(0.5 * tr - disc, 1e-12)
    sigma = math.sqrt(2.0) * (l1 * l2) ** 0.25
    angle = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    ratio = np.sqrt(l1 / l2)
    kp = Keypoints(np.column_stack([mx, my]), sigma, angle, cnt, np.full(n, sign, np.int8))
    return kp, ratio


def _regions_x(pts: np.ndarray) -> np.ndarray:
    return pts[:, 0].astype(np.intp)


def _regions_y(pts: np.ndarray) -> np.ndarray:
    return pts[:, 1].astype(np.intp)


def _detect_one(img: np.ndarray, options: MserOptions, sign: int, mask) -> Keypoints:
    m = cv2.MSER_create(delta=options.delta, min_area=options.min_area_px,
                        max_area=options.max_area_px, max_variation=options.max_variation,
                        min_diversity=options.min_diversity)
    m.setPass2Only(True)
    src = 255 - img if sign > 0 else img
    regions, _ = m.detectRegions(src)
    regions = list(regions)
    if options.nested == "innermost":
        regions = [regions[i] for i in innermost(regions, img.shape)]
    elif options.nested == "contrast" and regions:
        keep = most_contrasted(nesting(regions, img.shape),
                               region_contrast(src, regions,
                                               ring_ratio=options.contrast_ring_ratio))
        regions = [regions[i] for i in keep]
    kp, ratio = regions_to_keypoints(regions, sign,
                                     weights_image=src if options.weighted_centre else None)
    keep = np.ones(len(kp), bool)
    if options.max_eccentricity is not None:
        keep &= ratio <= options.max_eccentricity
    if mask is not None and len(kp):
        xi = np.clip(np.rint(kp.xy[:, 0]), 0, img.shape[1] - 1).astype(np.intp)
        yi = np.clip(np.rint(kp.xy[:, 1]), 0, img.shape[0] - 1).astype(np.intp)
        keep &= mask[yi, xi] != 0
    return kp.subset(np.flatnonzero(keep))


def detect_mser(image, *, options: MserOptions = MserOptions(), mask=None) -> Keypoints:
    """MSER keypoints of a uint8 grey image (dark first, then bright, each by area).

    ``mask`` (uint8 or bool, same shape): keep regions whose centre lies in the mask.
    """
    if not isinstance(options, MserOptions):
        raise ValueError(f"options: expected MserOptions, got {type(options).__name__}")
    img = as_gray_image(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 pixels, got {img.dtype}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != img.shape:
            raise ValueError(f"mask: expected shape {img.shape} (same as image), "
                             f"got {mask.shape}")
        if not np.any(mask):
            return Keypoints.empty()
    # run MSER on the mask's bounding box only (speed), then shift back
    x0 = y0 = 0
    if mask is not None:
        rows = np.flatnonzero(np.any(mask, axis=1))
        cols = np.flatnonzero(np.any(mask, axis=0))
        y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        img, mask = img[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    if img.shape[0] < 3 or img.shape[1] < 3:  # a tiny ROI: cv2.MSER needs 3x3 pixels
        return Keypoints.empty()
    img = np.ascontiguousarray(img)
    parts = []
    if options.dark:
        parts.append(_detect_one(img, options, +1, mask))
    if options.bright:
        parts.append(_detect_one(img, options, -1, mask))
    off = np.array([x0, y0], np.float64)
    return Keypoints(np.concatenate([p.xy for p in parts]) + off,
                     np.concatenate([p.scale for p in parts]),
                     np.concatenate([p.angle for p in parts]),
                     np.concatenate([p.response for p in parts]),
                     np.concatenate([p.sign for p in parts]))


def mole_mser_options(options, camera) -> MserOptions:
    """The MSER options of a skin run at ``camera``: ``options.mser`` when it is set, else
    ``MserOptions.for_moles`` from ``options.mole_diameter_mm`` (min, max) and the depth
    range ``options.min_depth_mm .. max_depth_mm`` at the camera's focal length (used by
    ``SkinOptions`` and the tracker's ``FeatureOptions``)."""
    if options.mser is not None:
        return options.mser
    return MserOptions.for_moles(focal_px=camera.focal_px, min_depth_mm=options.min_depth_mm,
                                 max_depth_mm=options.max_depth_mm,
                                 min_diameter_mm=options.mole_diameter_mm[0],
                                 max_diameter_mm=options.mole_diameter_mm[1])
