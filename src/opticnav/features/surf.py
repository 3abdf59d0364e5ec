"""SURF: Speeded-Up Robust Features (Bay, Ess, Tuytelaars, Van Gool, CVIU 2008).

OpenCV's pip builds do not ship SURF (``cv2.xfeatures2d.SURF_create`` is "nonfree"), so this
is a from-scratch implementation with numba kernels (``_surf_kernels.py``):

* integral image (float64, exact for 8-bit images of any practical size);
* Fast-Hessian detector: box filters Dxx, Dyy, Dxy of size L (9, 15, 21, 27 in octave 1;
  15, 27, 39, 51 in octave 2; 27, 51, 75, 99; ... i.e. ``L = 3 (2**(o+1) (i+1) + 1)``),
  each divided by the filter area L**2, ``det = Dxx Dyy - (0.9 Dxy)**2``, evaluated on a grid
  of step ``initial_step_px * 2**o`` (grid point (r, c) is pixel (r*step, c*step));
  the det(H) rows are streamed in parallel row bands through a 3-row ring buffer fused with
  the non-maximum suppression, so no full-size response array is ever stored; only the inner
  layers are buffered, the lowest and highest layer of each octave (needed only around
  candidates) are evaluated on demand, as are the samples of the quadratic fit;
* threshold, strict 3x3x3 non-maximum suppression in (x, y, scale), then quadratic
  interpolation in (x, y, scale) as Brown & Lowe (2002): fit, and while an offset exceeds
  half a sample move to the neighbouring sample and refit (at most 5 fits), else reject;
* scale: Bay's filter scale is ``s = 1.2 L / 9``. ``Keypoints.scale`` is the
  Gaussian-equivalent sigma instead, ``L / 5.5`` (= 1.364 s): a Gaussian blob of sigma S is
  detected at ``L ~ 5.5 S`` (measured; +-7 % over S = 2..12 px), so SURF's and other
  detectors' scales agree. The orientation and descriptor use Bay's s = 0.733 x sigma;
* Laplacian sign ``sign(Dxx + Dyy)``: +1 for a dark blob on a bright background;
* orientation: Haar wavelets of size 4s at the points of a radius-6s disc sampled with step s,
  Gaussian weighted (sigma 2s); the summed response vector inside a sliding 60-degree sector
  (1-degree steps) that is longest gives the angle;
* descriptor: 20s x 20s window aligned with the angle, 4 x 4 sub-regions of 5 x 5 samples,
  Haar wavelets of size 2s taken in the keypoint frame (the window is resampled on a step-s
  lattice of s x s box means, as OpenCV's SURF does), Gaussian weighted (sigma 3.3s); sum dx,
  sum dy, sum |dx|, sum |dy| per sub-region -> 64-D, unit length (extended: 128-D, sums of
  dx, |dx| split by the sign of dy and sums of dy, |dy| by the sign of dx).

Beyond Bay's layout, octave 1 gets an extra 3 x 3 filter (L = 3, ``extra_fine_layer``) below
L = 9, so that L = 9 is an inner layer: blobs of sigma ~1.5-2.3 px are found too (Bay's
layout starts at sigma ~2.3 px).

Second deviation, sidelobe suppression (``sidelobe_ratio``, default 10; 0 = off): the box
filters' det(H) has sidelobes around every strong blob: with the blob in one corner of an
L x L window (Dxx's and Dyy's outer lobes and one Dxy quadrant), the box det is positive with
the opposite Laplacian sign, at ~0.2-1 % of the blob's peak for a Gaussian blob and 2-20 % for
the phantom's sharp-edged moles. These maxima are artefacts: the Gaussian det(H) there is
negative (a saddle), and they sit on the image *axes'* diagonals of the blob, so they do not
rotate with the image (at 30-150 degrees 3-13 % of them were re-detected, at 90 degrees 88 %).
On the phantom skin texture every opposite-sign maximum was one (~40 % of all features at
threshold 4), which cut SURF's rotation repeatability to ~0.6-0.7. A maximum is dropped if an
opposite-sign maximum at least ``sidelobe_ratio`` times stronger lies within 1.2 x its
filter half-size L/2 (Chebyshev distance, the box's own shape).

Blob shape (``edge_ratio``, ``nested_share``; both off by default). Edge: as SIFT's edge
rejection (Lowe 2004), a maximum whose Hessian (box filters at the filter size nearest to
its interpolated one) has ``tr**2 > (r + 1)**2 / r * det`` lies on a ridge or an edge, not a
blob, and is dropped. Nested: a small blob sitting on a larger, darker structure (a faint
pigment spot on a stroke of iodine paint) has no scale-space maximum of its own: det(H)
at its centre keeps growing with the filter size because the structure adds to it, and the
maximum that is found is the structure's and the spot's together, at 2-4 x the spot's
scale and 3-4 px off it, towards the structure. Its position depends on the relative
weights of its parts (so on the paint and the lighting), not on one feature. A maximum is
dropped when a finer filter (1.8-4.5 x smaller) has a strict 3 x 3 maximum of the same sign
with at least ``nested_share`` of its response 0.35-1 sigma off its centre (a single blob's
finer maxima lie at its centre). Both run before the density bound, so the cells refill.

All positions and sizes of the orientation / descriptor wavelets are continuous (bilinear
interpolation of the integral image): nothing is rounded to whole pixels.

Intensity scale: the detector works on intensities in 0..255. uint8 images are used as they
are, uint16 images are multiplied by 255/65535, bool images map to 0/255, and float images
are taken to be in [0, 1] and multiplied by 255. ``hessian_threshold`` applies to det(H) of
the area-normalised box filters on that 0..255 scale (OpenSURF's 0.0004 on [0, 1] images is
26 here; a sigma-3 blob of contrast 50 grey levels gives det ~ 80).

Adaptive threshold (``contrast_fraction``, ``noise_factor``): how strong a blob must be to
count depends on the image. det(H) of a blob grows with the square of its contrast C: a
Gaussian blob of contrast C grey levels gives det ~ ``DET_PER_CONTRAST2`` x C**2 at its
scale (0.029-0.032 for sigma 1.5-8 px; a sharp disc 0.04-0.08). So a least blob contrast
C_min is asked, ``det > DET_PER_CONTRAST2 * C_min**2``, with C_min the larger of
``contrast_fraction`` x the image's contrast (the 1st to 99th percentile range of its
intensities, inside the mask) and ``noise_factor`` x its noise (Immerkaer's estimate of
the pixel noise's standard deviation, inside the mask); ``hessian_threshold`` stays a
floor. Scaling an image's intensities scales both sides alike; a noisier image asks more.

Scale range (``min_sigma_px``, ``max_sigma_px``): keypoints outside it are dropped, and
octaves whose inner filter sizes all lie outside it are not computed. Density bound
(``max_per_cell``): of the keypoints in each ``cell_px`` x ``cell_px`` square of the
image, only the ``max_per_cell`` strongest are kept.

Coarse search (``search_step_factor`` 2): maxima are searched on a grid twice as coarse,
then refined on the sampling grid. The coarse 3x3x3 suppression merges maxima closer than a
coarse step: a third to a half (33-48 %) of the raw maxima of octave 1 are lost, on the
skin phantom as on the Middlebury dino views. With a density bound that fills most cells
(skin: 93 % of the kept keypoints lie in full cells) the bound, not the grid, decides which
maxima stay: the lost ones are weak neighbours of stronger ones, and the final keypoints
drop by 3 %. Where the bound does not fill the cells (dino: 34-57 %), the grid would
decide, and 19-27 % of the keypoints would be lost: if less than
``_COARSE_MIN_FULL_SHARE`` of the coarse keypoints lie in full cells, the image is searched
again on the full grid (as ``search_step_factor=1``). Without a density bound, the coarse
grid is used as it is.

Angles are radians in image axes (x right, y down), i.e. measured clockwise on screen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from opticnav._checks import as_gray_image
from opticnav.features.keypoints import Keypoints

__all__ = [
    "SurfOptions",
    "integral_image",
    "filter_sizes",
    "detect_surf",
    "describe_surf",
    "detect_and_describe_surf",
    "image_levels",
    "response_threshold",
    "surf_layers",
    "detect_surf_windows",
    "describe_surf_integral",
    "nested_blobs",
]

_MAX_FIT_ITER = 5


def _kernels():
    """The numba kernels (``_surf_kernels``), imported at their first use: importing this
    module (and ``skin.pipeline``) does not import numba, so that a whole ``opticnav skin``
    run decodes its images while numba starts on a thread (``load_kernels``)."""
    from opticnav.features import _surf_kernels

    return _surf_kernels

#: ``search_step_factor`` 2 keeps its coarse-grid keypoints only if at least this share of
#: them lie in cells the density bound filled (module docstring; skin phantom 0.93, the
#: dino views 0.34-0.57)
_COARSE_MIN_FULL_SHARE = 0.75
#: a sidelobe maximum's parent blob lies within this factor of the sidelobe's filter half-size
#: L/2 (Chebyshev distance; measured on the phantom's moles: median 0.85, max 1.3)
_SIDELOBE_REACH = 1.2

#: Gaussian-equivalent sigma per box-filter size L: a Gaussian blob of sigma ``L / 5.5`` gives
#: the strongest (interpolated) det response at filter size L (measured over sigma 2..12 px;
#: the continuous limit is L / 5.07). Bay's filter scale ``1.2 L / 9`` is 0.733 x this sigma.
SIGMA_PER_FILTER_SIZE = 1.0 / 5.5
#: SURF's own scale s (``1.2 L / 9``, which sizes the orientation disc and descriptor window)
#: per unit of Gaussian-equivalent sigma.
BAY_S_PER_SIGMA = (1.2 / 9.0) / SIGMA_PER_FILTER_SIZE


@dataclass(frozen=True)
class SurfOptions:
    """Parameters of the SURF detector (and of ``detect_and_describe_surf``'s descriptor).

    hessian_threshold:   minimum det(H) of a maximum (box filters divided by their area,
                         intensities on the 0..255 scale, see the module docstring). The
                         default 20 gives ~900 (phantom skin) to ~2,300 (dense synthetic
                         spots) features on a 2592 x 1920 image; low-contrast dermoscopy
                         photos need ~2-4 (4: ~450 features on a 512 x 384 px image).
    n_octaves:           number of octaves (octaves whose filters do not fit are skipped).
    n_scales_per_octave: filter sizes per octave (>= 3): 9, 15, 21, 27 in octave 1, 15, 27, 39,
                         51 in octave 2, ...; maxima are searched in the inner ones.
    initial_step_px:     sampling step of octave 1 in pixels, doubling each octave: the grid
                         on which maxima are interpolated.
    search_step_factor:  maxima are searched on a grid this many times coarser (1 or 2; 2
                         is 4 x fewer det(H) evaluations: Bay's own SURF samples octave 1
                         every 2 px), then refined on the sampling grid.
    upright:             U-SURF: no orientation, angle 0.
    extended:            128-D descriptors instead of 64-D.
    max_keypoints:       keep only the strongest ``max_keypoints`` (None = all).
    extra_fine_layer:    add an L = 3 filter below L = 9 in octave 1 (module docstring);
                         False = Bay's exact filter layout.
    sidelobe_ratio:      drop box-filter sidelobe maxima: a maximum is dropped if an
                         opposite-sign maximum at least this many times stronger lies inside
                         1.2 x its L x L filter window (module docstring); 0 = keep all, as
                         Bay's SURF does.
    contrast_fraction:   adaptive threshold (module docstring): least blob contrast as a
                         fraction of the image's contrast; None = not used.
    noise_factor:        least blob contrast in units of the image's noise; None = not used.
    min_sigma_px, max_sigma_px: keypoint scale range (Gaussian-equivalent sigma, px); None =
                         unbounded.
    cell_px, max_per_cell: density bound: at most ``max_per_cell`` keypoints (the strongest)
                         per ``cell_px`` square cell; None = unbounded (both or neither).
    edge_ratio:          drop edge-like maxima (module docstring, "Blob shape"): a keypoint
                         whose Hessian's principal curvatures differ by more than this ratio
                         (Lowe's r; SIFT uses 10); None = keep all.
    nested_share:        drop composite maxima (module docstring, "Blob shape"): a keypoint
                         holding an off-centre finer blob of the same sign with at least
                         this share of its response; None = keep all.
    """

    hessian_threshold: float = 20.0
    n_octaves: int = 4
    n_scales_per_octave: int = 4
    initial_step_px: int = 1
    search_step_factor: int = 1
    upright: bool = False
    extended: bool = False
    max_keypoints: int | None = None
    extra_fine_layer: bool = True
    sidelobe_ratio: float = 10.0
    contrast_fraction: float | None = None
    noise_factor: float | None = None
    min_sigma_px: float | None = None
    max_sigma_px: float | None = None
    cell_px: float | None = None
    max_per_cell: int | None = None
    edge_ratio: float | None = None
    nested_share: float | None = None

    def __post_init__(self):
        if self.edge_ratio is not None and (
                isinstance(self.edge_ratio, bool) or not isinstance(self.edge_ratio, (int, float))
                or not math.isfinite(self.edge_ratio) or self.edge_ratio < 1):
            raise ValueError(f"SurfOptions.edge_ratio: expected None or a finite number >= 1, "
                             f"got {self.edge_ratio!r}")
        v = self.nested_share
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                              or not math.isfinite(v) or not 0 < v <= 1):
            raise ValueError(f"SurfOptions.nested_share: expected None or a number in (0, 1], "
                             f"got {v!r}")
        for name in ("contrast_fraction", "noise_factor", "min_sigma_px", "max_sigma_px",
                     "cell_px"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v) or v <= 0):
                raise ValueError(f"SurfOptions.{name}: expected None or a finite number > 0, "
                                 f"got {v!r}")
        if (self.min_sigma_px is not None and self.max_sigma_px is not None
                and self.min_sigma_px > self.max_sigma_px):
            raise ValueError(f"SurfOptions.min_sigma_px, max_sigma_px: min > max "
                             f"({self.min_sigma_px!r} > {self.max_sigma_px!r})")
        m = self.max_per_cell
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, np.integer))
                              or m < 1):
            raise ValueError(f"SurfOptions.max_per_cell: expected None or an integer >= 1, "
                             f"got {m!r}")
        if (self.cell_px is None) != (m is None):
            raise ValueError("SurfOptions.cell_px, max_per_cell: give both or neither")
        for name in ("hessian_threshold", "sidelobe_ratio"):
            t = getattr(self, name)
            if isinstance(t, bool) or not isinstance(t, (int, float)) \
                    or not math.isfinite(t) or t < 0:
                raise ValueError(f"SurfOptions.{name}: expected a finite number >= 0, "
                                 f"got {t!r}")
        for name, lo, hi in (("n_octaves", 1, 10), ("n_scales_per_octave", 3, 16),
                             ("initial_step_px", 1, 64), ("search_step_factor", 1, 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise ValueError(f"SurfOptions.{name}: expected an integer in [{lo}, {hi}], "
                                 f"got {v!r}")
        for name in ("upright", "extended", "extra_fine_layer"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"SurfOptions.{name}: expected a bool, got "
                                 f"{getattr(self, name)!r}")
        m = self.max_keypoints
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, np.integer))
                              or m < 0):
            raise ValueError(f"SurfOptions.max_keypoints: expected None or an integer >= 0, "
                             f"got {m!r}")


def filter_sizes(octave: int, n_scales: int = 4, *, extra_fine: bool = False) -> np.ndarray:
    """Box-filter sizes L of ``octave`` (0-based): ``3 (2**(octave+1) (i+1) + 1)``.

    ``extra_fine``: prepend L = 3 (the same formula with i = -1) to octave 0.
    """
    i = np.arange(-1 if (extra_fine and octave == 0) else 0, n_scales)
    return (3 * (2 ** (octave + 1) * (i + 1) + 1)).astype(np.int64)


def integral_image(img) -> np.ndarray:
    """Integral image, float64 of shape (H+1, W+1): ``ii[r, c] = img[:r, :c].sum()``.

    The intensities are used as given (no rescaling). Exact for integer images whose total
    sum stays below 2**53 (any 8-bit image up to ~3.5e13 pixels). OpenCV's ``cv2.integral``
    (5x faster than a numba loop on a 2592 x 1920 image).
    """
    a = as_gray_image(img, "img")
    if a.dtype == np.bool_:
        a = a.view(np.uint8)
    elif not (a.dtype == np.uint8 or a.dtype == np.uint16 or a.dtype == np.float64):
        a = a.astype(np.float64)
    return cv2.integral(np.ascontiguousarray(a), sdepth=cv2.CV_64F)


def _to_255(img) -> np.ndarray:
    a = as_gray_image(img, "image")
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.bool_:
        return a.astype(np.float64) * 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float64) * (255.0 / 65535.0)
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError("image: contains NaN or infinite values")
        return a.astype(np.float64) * 255.0
    raise ValueError(f"image: expected uint8, uint16, bool or float pixels, got {a.dtype}")


def _check_mask(mask, shape):
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"mask: expected shape {tuple(shape)} (same as image), got {m.shape}")
    if not (m.dtype == np.bool_ or m.dtype == np.uint8):
        raise ValueError(f"mask: expected uint8 or bool, got {m.dtype}")
    return m != 0


def _sidelobes(xs, ys, ls, resp, sign, ratio) -> np.ndarray:
    """True for sidelobe maxima: an opposite-sign maximum at least ``ratio`` times stronger
    lies within ``_SIDELOBE_REACH`` x the half-size of their box filter (Chebyshev distance,
    the box's own shape). See ``SurfOptions.sidelobe_ratio``.
    """
    n = len(xs)
    out = np.zeros(n, bool)
    if n < 2:
        return out
    half = _SIDELOBE_REACH * 0.5 * ls
    # a parent is at least ``ratio`` x the weakest maximum: few; sorted by x, each maximum's
    # candidate parents are those within its half-size in x (a window search)
    par = np.flatnonzero(resp >= ratio * resp.min())
    par = par[np.argsort(xs[par], kind="stable")]
    px = xs[par]
    lo = np.searchsorted(px, xs - half, side="left")
    hi = np.searchsorted(px, xs + half, side="right")
    cnt = hi - lo
    i = np.repeat(np.arange(n), cnt)
    j = par[np.arange(len(i)) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)]
    hit = ((sign[i] != sign[j]) & (resp[j] >= ratio * resp[i])
           & (np.abs(ys[i] - ys[j]) <= half[i]))
    out[i[hit]] = True
    return out


def image_levels(image, mask=None) -> tuple[float, float]:
    """(contrast, noise) of a grey image in grey levels (0..255 scale), inside ``mask``.

    contrast: the 1st to 99th percentile range of the intensities; noise: Immerkaer's
    estimate of the pixel noise's standard deviation (J. Immerkaer, "Fast noise variance
    estimation", CVIU 1996: sqrt(pi / 2) / 6 x the mean |I * N| of the 3 x 3 operator
    N = [[1, -2, 1], [-2, 4, -2], [1, -2, 1]], which cancels linear and quadratic trends).
    Both are taken at every third pixel in each direction (disjoint 3 x 3 windows).
    """
    a = _to_255(image)
    return _levels(a, _check_mask(mask, a.shape))


_LEVELS_STEP = 3


def _levels(a: np.ndarray, m) -> tuple[float, float]:
    h, w = a.shape
    if h < 3 or w < 3:
        return 0.0, 0.0
    s = _LEVELS_STEP
    f = np.asarray(a, np.float32)

    def row(r0):  # the row's [1, -2, 1] response at the window centres' columns
        rr = f[r0:h - 2 + r0:s]
        return rr[:, 0:w - 2:s] - 2.0 * rr[:, 1:w - 1:s] + rr[:, 2:w:s]

    resp = np.abs(row(0) - 2.0 * row(1) + row(2))
    centre = f[1:h - 1:s, 1:w - 1:s]
    if m is not None:
        keep = m[1:h - 1:s, 1:w - 1:s]
        resp, centre = resp[keep], centre[keep]
    if centre.size == 0:
        return 0.0, 0.0
    lo, hi = np.percentile(centre, [1.0, 99.0])
    noise = math.sqrt(math.pi / 2.0) / 6.0 * float(resp.mean())
    return float(hi - lo), noise


#: det(H) per squared contrast (grey levels) of a Gaussian blob at its own scale (measured:
#: 0.029 at sigma 1.5 px to 0.032 at 8 px; a sharp-edged disc gives 0.04-0.08)
DET_PER_CONTRAST2 = 0.03


def response_threshold(image, options: SurfOptions, mask=None) -> float:
    """The det(H) threshold of ``options`` for this image (module docstring)."""
    a = _to_255(image)
    return _threshold(a, options, _check_mask(mask, a.shape))


def _threshold(a: np.ndarray, options: SurfOptions, m, levels=None) -> float:
    thr = float(options.hessian_threshold)
    if options.contrast_fraction is None and options.noise_factor is None:
        return thr
    contrast, noise = _levels(a, m) if levels is None else map(float, levels)
    c_min = 0.0
    if options.contrast_fraction is not None:
        c_min = max(c_min, options.contrast_fraction * contrast)
    if options.noise_factor is not None:
        c_min = max(c_min, options.noise_factor * noise)
    return max(thr, DET_PER_CONTRAST2 * c_min ** 2)


#: the nested-blob test (``SurfOptions.nested_share``) looks for finer blobs at filter
#: sizes 1.8-4.5 x smaller than the keypoint's (a spot of sigma 1.6-2.7 px under a merged
#: maximum of sigma 5-7.5 px: 2-4.6 x), off its centre by 0.35-1 x its sigma (measured
#: 0.5-0.7; a single blob's finer maxima lie at its centre; its rim, for a disc as large
#: as the keypoint, at ~2 sigma)
_NESTED_SHRINK = (1.8, 4.5)
_NESTED_OFFSET = (0.35, 1.0)


def _blob_filter_sizes(options: SurfOptions) -> np.ndarray:
    """Every octave's filter sizes, sorted, once each: the scales the blob-shape tests
    evaluate det(H) at."""
    return np.unique(np.concatenate([filter_sizes(o, options.n_scales_per_octave)
                                     for o in range(options.n_octaves)]))


def _blob_shape(ii, xs, ys, ls, resp, sign, options: SurfOptions):
    """(edge, nested) bool masks of ``SurfOptions.edge_ratio`` / ``nested_share``."""
    r = options.edge_ratio
    limit = -1.0 if r is None else (r + 1.0) ** 2 / r
    share = -1.0 if options.nested_share is None else float(options.nested_share)
    sizes = _blob_filter_sizes(options)
    if len(xs) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    return _kernels().blob_shape(ii, np.ascontiguousarray(xs, np.float64),
                         np.ascontiguousarray(ys, np.float64),
                         np.ascontiguousarray(ls, np.float64),
                         np.ascontiguousarray(resp, np.float64),
                         np.ascontiguousarray(sign, np.int8), sizes.astype(np.int64),
                         float(limit), share, _NESTED_OFFSET[0], _NESTED_OFFSET[1],
                         _NESTED_SHRINK[0], _NESTED_SHRINK[1])


def nested_blobs(integral, keypoints: Keypoints, *, nested_share: float,
                 options: SurfOptions = SurfOptions()) -> np.ndarray:
    """(N,) bool: keypoints of any detector (MSER's, ...) that are composite by SURF's
    nested-blob test (module docstring, "Blob shape"): a finer box filter has a maximum of
    their sign with at least ``nested_share`` of the det(H) at their own scale (filter
    size 5.5 x sigma, rounded to one of ``options``' sizes), off their centre.
    ``integral``: ``integral_image`` of the image the keypoints were found in."""
    if not isinstance(keypoints, Keypoints):
        raise ValueError(f"keypoints: expected Keypoints, got {type(keypoints).__name__}")
    if not (isinstance(nested_share, (int, float)) and 0 < nested_share <= 1):
        raise ValueError(f"nested_share: expected a number in (0, 1], got {nested_share!r}")
    ii = np.ascontiguousarray(integral, np.float64)
    if len(keypoints) == 0:
        return np.zeros(0, bool)
    ls = keypoints.scale / SIGMA_PER_FILTER_SIZE
    o = replace(options, edge_ratio=None, nested_share=float(nested_share))
    sizes = _blob_filter_sizes(o)
    near = sizes[np.argmin(np.abs(np.log(ls[:, None] / sizes[None, :])), axis=1)]
    h, w = ii.shape[0] - 1, ii.shape[1] - 1
    xi = np.clip(np.rint(keypoints.xy[:, 0]), 0, w - 1).astype(np.int64)
    yi = np.clip(np.rint(keypoints.xy[:, 1]), 0, h - 1).astype(np.int64)
    det_px = _kernels()._det_px
    resp = np.array([det_px(ii, int(y), int(x), int(s)) for x, y, s in zip(xi, yi, near)])
    _, nested = _blob_shape(ii, keypoints.xy[:, 0], keypoints.xy[:, 1], ls, resp,
                            keypoints.sign, o)
    return nested & (resp > 0)


def _cells(xs, ys, cell_px: float) -> np.ndarray:
    cx = np.floor(xs / cell_px).astype(np.int64)
    cy = np.floor(ys / cell_px).astype(np.int64)
    return cy * (int(cx.max(initial=0)) + 1) + cx


def _densest(xs, ys, resp, cell_px: float, max_per_cell: int) -> np.ndarray:
    """Indices of the ``max_per_cell`` strongest keypoints of each square cell."""
    cell = _cells(xs, ys, cell_px)
    order = np.lexsort((-resp, cell))
    c = cell[order]
    start = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
    rank = np.arange(len(c)) - np.repeat(start, np.diff(np.r_[start, len(c)]))
    return np.sort(order[rank < max_per_cell])


def _share_in_full_cells(xs, ys, cell_px: float, max_per_cell: int) -> float:
    """Share of the (bounded) keypoints at xs, ys that lie in cells holding
    ``max_per_cell`` of them (1 for none)."""
    if len(xs) == 0:
        return 1.0
    _, inv, counts = np.unique(_cells(xs, ys, cell_px), return_inverse=True,
                               return_counts=True)
    return float(np.mean(counts[inv] >= max_per_cell))


def _detect(ii, shape, options: SurfOptions, mask, threshold: float) -> Keypoints:
    h, w = shape
    lo_l = -np.inf if options.min_sigma_px is None else \
        options.min_sigma_px / SIGMA_PER_FILTER_SIZE
    hi_l = np.inf if options.max_sigma_px is None else \
        options.max_sigma_px / SIGMA_PER_FILTER_SIZE
    parts = []
    for o in range(options.n_octaves):
        sizes = filter_sizes(o, options.n_scales_per_octave,
                             extra_fine=options.extra_fine_layer)
        step = options.initial_step_px * 2 ** o  # refinement grid
        search = step * options.search_step_factor
        # the middle layers need layer k+1 and a 3x3 neighbourhood inside the image
        if sizes[2] + 2 * search > min(h, w):
            break
        # an octave's keypoints have L between its outermost sizes (interpolated from the
        # inner ones): skip the octaves that cannot give one in the scale range
        if sizes[-1] < lo_l:
            continue
        if 0.5 * (sizes[0] + sizes[1]) > hi_l:
            break
        thr = np.full(len(sizes), threshold)
        n_bands = max(1, min(64, ((h - 1) // search + 1) // 16))
        cap = 256
        while True:
            counts, xs, ys, ls, resp, sign, key = _kernels().detect_octave(
                ii, sizes, search, step, thr, n_bands, cap, _MAX_FIT_ITER)
            if counts.max() <= cap:
                break
            cap = int(counts.max())
        sel = np.arange(cap)[None, :] < counts[:, None]
        key = key[sel]
        _, first = np.unique(key, return_index=True)  # two maxima refined to one sample
        first.sort()
        parts.append(tuple(a[sel][first] for a in (xs, ys, ls, resp, sign)))
    if not parts:
        return Keypoints.empty()
    xs, ys, ls, resp, sign = (np.concatenate(p) for p in zip(*parts))
    ok = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    if options.sidelobe_ratio > 0:
        ok &= ~_sidelobes(xs, ys, ls, resp, sign, options.sidelobe_ratio)
    if mask is not None:
        xi = np.clip(np.rint(xs), 0, w - 1).astype(np.intp)
        yi = np.clip(np.rint(ys), 0, h - 1).astype(np.intp)
        ok &= mask[yi, xi]
    ok &= (ls >= lo_l) & (ls <= hi_l)
    if options.edge_ratio is not None or options.nested_share is not None:
        idx = np.flatnonzero(ok)
        edge, nested = _blob_shape(ii, xs[idx], ys[idx], ls[idx], resp[idx], sign[idx],
                                   options)
        ok[idx[edge | nested]] = False
    idx = np.flatnonzero(ok)
    if options.max_per_cell is not None and len(idx):
        idx = idx[_densest(xs[idx], ys[idx], resp[idx], options.cell_px, options.max_per_cell)]
        if (options.search_step_factor > 1
                and _share_in_full_cells(xs[idx], ys[idx], options.cell_px,
                                         options.max_per_cell) < _COARSE_MIN_FULL_SHARE):
            # the bound does not decide which maxima stay: the coarse grid would (module
            # docstring), so search the full grid
            return _detect(ii, shape, replace(options, search_step_factor=1), mask, threshold)
    order = np.argsort(-resp[idx], kind="stable")
    idx = idx[order]
    if options.max_keypoints is not None:
        idx = idx[: options.max_keypoints]
    return Keypoints(np.column_stack([xs[idx], ys[idx]]), SIGMA_PER_FILTER_SIZE * ls[idx],
                     np.zeros(len(idx)), resp[idx], sign[idx])


def detect_surf(image, *, options: SurfOptions = SurfOptions(), mask=None) -> Keypoints:
    """Fast-Hessian keypoints of a 2-D grey image, strongest first.

    ``mask`` (uint8 or bool, same shape as ``image``): keep only keypoints whose rounded
    position has a non-zero mask value. Angles are 0 (see ``describe_surf`` to compute them).
    """
    if not isinstance(options, SurfOptions):
        raise ValueError(f"options: expected SurfOptions, got {type(options).__name__}")
    img = _to_255(image)
    m = _check_mask(mask, img.shape)
    return _detect(integral_image(img), img.shape, options, m, _threshold(img, options, m))


def _checked_integral(integral, shape) -> np.ndarray:
    """``integral`` if it can be the integral image of an image of ``shape``, else
    ValueError."""
    integral = np.asarray(integral)
    if integral.dtype != np.float64 or integral.shape != (shape[0] + 1, shape[1] + 1):
        raise ValueError(f"integral: expected float64 of shape ({shape[0] + 1}, "
                         f"{shape[1] + 1}) (integral_image of the image), got "
                         f"{integral.dtype} {integral.shape}")
    return integral


def _describe(ii, keypoints: Keypoints, upright, orient, extended):
    xy = np.ascontiguousarray(keypoints.xy, np.float64)
    scale = np.ascontiguousarray(keypoints.scale * BAY_S_PER_SIGMA, np.float64)
    if upright:
        angle = np.zeros(len(keypoints))
    elif orient:
        angle = _kernels().orientations(ii, xy, scale) if len(keypoints) else np.zeros(0)
    else:
        angle = np.ascontiguousarray(keypoints.angle, np.float64)
    if len(keypoints):
        desc, valid = _kernels().descriptors(ii, xy, scale, angle, bool(extended))
    else:
        desc, valid = np.zeros((0, 128 if extended else 64), np.float32), np.zeros(0, bool)
    kp = Keypoints(xy, keypoints.scale, angle, keypoints.response, keypoints.sign)
    return kp, desc, valid


def describe_surf(image, keypoints: Keypoints, *, upright: bool = False, orient: bool = True,
                  extended: bool = False, integral: np.ndarray | None = None
                  ) -> tuple[Keypoints, np.ndarray, np.ndarray]:
    """SURF descriptors of any keypoints (SURF's, MSER's, ...), in the input order.

    ``keypoints.scale`` is the Gaussian-equivalent sigma (px), as every opticnav detector
    reports it; Bay's window scale s is ``BAY_S_PER_SIGMA`` (0.733) x that.
    Angle: ``upright=True`` -> 0 (U-SURF); else ``orient=True`` -> the dominant orientation is
    computed; ``orient=False`` -> ``keypoints.angle`` is used as given.

    Returns ``(keypoints_with_angles, descriptors, valid)``:
      keypoints_with_angles: the input keypoints with ``angle`` set as above;
      descriptors: (N, 64) float32 (N, 128 if ``extended``), unit length (all-zero only if the
        window is perfectly flat);
      valid: (N,) bool, False where some Haar wavelet of the descriptor window leaves the image.
        Those descriptors are still computed, treating the image as 0 outside its border, and
        are usually unreliable: drop them (``detect_and_describe_surf`` does).

    ``integral``: ``integral_image`` of ``image`` (0..255 scale) when the caller already has
    it (describing several keypoint sets of one image); None = computed here.
    """
    img = _to_255(image)
    ii = _checked_integral(integral, img.shape) if integral is not None else None
    if not isinstance(keypoints, Keypoints):
        raise ValueError(f"keypoints: expected Keypoints, got {type(keypoints).__name__}")
    if len(keypoints) and not (np.all(np.isfinite(keypoints.xy))
                               and np.all(np.isfinite(keypoints.scale))
                               and np.all(keypoints.scale > 0)):
        raise ValueError("keypoints: xy and scale must be finite, scale > 0")
    return _describe(integral_image(img) if ii is None else ii, keypoints, upright, orient,
                     extended)


def detect_and_describe_surf(image, *, options: SurfOptions = SurfOptions(),
                             mask=None, integral: np.ndarray | None = None,
                             levels: tuple[float, float] | None = None
                             ) -> tuple[Keypoints, np.ndarray]:
    """Detect SURF keypoints and describe them (``options.upright``, ``options.extended``).

    Returns ``(keypoints, descriptors)`` with angles filled in, strongest first; keypoints
    whose descriptor window leaves the image are dropped. ``max_keypoints`` counts the kept
    keypoints. ``integral``: as ``describe_surf``. ``levels``: ``image_levels(image, mask)``
    when the caller already has it (``skin.pipeline`` computes it with the preprocessing, on
    its threads); None = computed here when the threshold needs it.
    """
    if not isinstance(options, SurfOptions):
        raise ValueError(f"options: expected SurfOptions, got {type(options).__name__}")
    img = _to_255(image)
    m = _check_mask(mask, img.shape)
    ii = integral_image(img) if integral is None else _checked_integral(integral, img.shape)
    det_opts = SurfOptions(**{**options.__dict__, "max_keypoints": None})
    kp = _detect(ii, img.shape, det_opts, m, _threshold(img, options, m, levels))
    kp, desc, valid = _describe(ii, kp, options.upright, True, options.extended)
    idx = np.flatnonzero(valid)
    if options.max_keypoints is not None:
        idx = idx[: options.max_keypoints]
    return kp.subset(idx), desc[idx]


def load_kernels(*, upright: bool) -> None:
    """Load the numba kernels of ``detect_and_describe_surf`` (and so of ``describe_surf``)
    with ``upright`` (U-SURF: no orientation kernel) from numba's on-disk cache, compiling
    them on a first run, by running them on a small synthetic image of three dark blobs.

    numba's one-time start-up (its compiler target, then each kernel) otherwise falls on
    the first real call: ``skin.pipeline`` runs this on a thread while it decodes and
    preprocesses a frame's images. Not to be run while another thread calls a kernel.
    """
    yy, xx = np.mgrid[:96, :96]
    img = np.full((96, 96), 128, np.uint8)
    for cy, cx, r in ((30, 30, 5.0), (60, 64, 7.0), (70, 24, 4.0)):
        img[np.hypot(yy - cy, xx - cx) < r] = 40
    detect_and_describe_surf(img, options=SurfOptions(hessian_threshold=1.0,
                                                      upright=bool(upright)))


# -- windows (tracking) --------------------------------------------------------------------

def _octave_table(options: SurfOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sizes (O, Lmax) padded with 0, layers per octave (O,), steps (O,))."""
    per = [filter_sizes(o, options.n_scales_per_octave, extra_fine=options.extra_fine_layer)
           for o in range(options.n_octaves)]
    width = max(len(p) for p in per)
    tab = np.zeros((len(per), width), np.int64)
    for o, p in enumerate(per):
        tab[o, :len(p)] = p
    steps = np.array([options.initial_step_px * 2 ** o for o in range(options.n_octaves)],
                     np.int64)
    return tab, np.array([len(p) for p in per], np.int64), steps


def surf_layers(sigma_px, *, options: SurfOptions = SurfOptions()) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """(octave, layer) (N,) of the inner filter layer whose size is nearest (in log scale) to
    that of a keypoint of Gaussian-equivalent scale ``sigma_px`` (filter size 5.5 sigma):
    where ``detect_surf`` finds a blob of that scale."""
    sig = np.asarray(sigma_px, np.float64).reshape(-1)
    if not np.all(np.isfinite(sig) & (sig > 0)):
        raise ValueError("sigma_px: expected finite scales > 0")
    tab, nl, _ = _octave_table(options)
    cand_o, cand_k, cand_l = [], [], []
    for o in range(len(nl)):
        for k in range(1, nl[o] - 1):
            cand_o.append(o)
            cand_k.append(k)
            cand_l.append(tab[o, k])
    L = sig / SIGMA_PER_FILTER_SIZE
    best = np.argmin(np.abs(np.log(L[:, None] / np.asarray(cand_l, np.float64)[None, :])),
                     axis=1)
    return (np.asarray(cand_o, np.int64)[best], np.asarray(cand_k, np.int64)[best])


def detect_surf_windows(ii, centres_xy, sigma_px, *, radius_px,
                        options: SurfOptions = SurfOptions(), fine_step_px: int | None = 1
                        ) -> tuple[np.ndarray, Keypoints, np.ndarray]:
    """Fast-Hessian keypoints near given positions: the tracker's detector.

    ii: integral image (``integral_image``) of the image (or of a crop of it: positions are
    then in the crop's pixels; a crop whose origin is a multiple of the coarsest step keeps
    the detector's sampling grid). centres_xy (N, 2) px, sigma_px (N,) the expected scale,
    radius_px (N,) or a number: window n searches the samples within ``radius_px`` of its
    centre, in the octave and layer of ``surf_layers(sigma_px)`` and its two neighbouring
    layers, for maxima above ``options.hessian_threshold``, interpolated as ``detect_surf``
    but on the grid of ``fine_step_px`` (default 1: the maxima of every octave are refined
    on the pixel grid, which makes a position independent of the phase of the octave's
    coarser sampling grid, so a feature moving by a pixel moves by a pixel; None = each
    octave's own step, exactly ``detect_surf``'s positions). No sidelobe suppression and no
    mask.

    Returns ``(window, keypoints, key)``: the window (N,) index of each keypoint, the
    keypoints (angles 0), and a key that is equal for the same maximum found from two
    windows. Within a window each maximum appears once.
    """
    if not isinstance(options, SurfOptions):
        raise ValueError(f"options: expected SurfOptions, got {type(options).__name__}")
    ii = np.ascontiguousarray(ii, np.float64)
    if ii.ndim != 2 or ii.shape[0] < 3 or ii.shape[1] < 3:
        raise ValueError(f"ii: expected an integral image (H+1, W+1), got {ii.shape}")
    c = np.asarray(centres_xy, np.float64).reshape(-1, 2)
    n = len(c)
    sig = np.asarray(sigma_px, np.float64).reshape(-1)
    if sig.shape != (n,):
        raise ValueError(f"sigma_px: expected shape ({n},), got {sig.shape}")
    rad = np.broadcast_to(np.asarray(radius_px, np.float64), (n,)).copy()
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(rad)) and np.all(rad >= 0)):
        raise ValueError("centres_xy, radius_px: expected finite values, radius >= 0")
    if n == 0:
        return np.zeros(0, np.int64), Keypoints.empty(), np.zeros(0, np.int64)
    if fine_step_px is not None and (isinstance(fine_step_px, bool) or
                                     not isinstance(fine_step_px, int) or fine_step_px < 1):
        raise ValueError(f"fine_step_px: expected None or an integer >= 1, got "
                         f"{fine_step_px!r}")
    octave, layer = surf_layers(sig, options=options)
    tab, nl, steps = _octave_table(options)
    fine = int(steps.max()) if fine_step_px is None else int(fine_step_px)
    cap = 8
    while True:
        counts, xs, ys, ls, resp, sign, key = _kernels().detect_windows(
            ii, tab, nl, steps, np.ascontiguousarray(c[:, 0]), np.ascontiguousarray(c[:, 1]),
            octave, layer, rad, float(options.hessian_threshold), cap, _MAX_FIT_ITER, fine)
        if counts.max() <= cap:
            break
        cap = int(counts.max())
    sel = np.arange(cap)[None, :] < counts[:, None]
    win = np.repeat(np.arange(n), counts)
    key = key[sel]
    # one row per (window, maximum): two starting samples can refine to the same one
    _, first = np.unique(np.column_stack([win, key]), axis=0, return_index=True)
    first.sort()
    ls_ = ls[sel][first]
    kp = Keypoints(np.column_stack([xs[sel][first], ys[sel][first]]),
                   SIGMA_PER_FILTER_SIZE * ls_, np.zeros(len(first)), resp[sel][first],
                   sign[sel][first])
    return win[first], kp, key[first]


def describe_surf_integral(ii, keypoints: Keypoints, *, upright: bool = True,
                           extended: bool = False) -> tuple[Keypoints, np.ndarray, np.ndarray]:
    """``describe_surf`` on a precomputed integral image (of the image or a crop of it: the
    keypoints are then in the crop's pixels; ``valid`` is False where the descriptor window
    leaves the crop)."""
    ii = np.ascontiguousarray(ii, np.float64)
    if not isinstance(keypoints, Keypoints):
        raise ValueError(f"keypoints: expected Keypoints, got {type(keypoints).__name__}")
    return _describe(ii, keypoints, upright, True, extended)
