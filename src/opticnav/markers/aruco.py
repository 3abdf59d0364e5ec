"""ArUco / AprilTag marker detection (OpenCV 5 ``ArucoDetector``) and edge-line corner refinement.

Pixels are raw (distorted) image pixels in OpenCV's convention ((0, 0) is the centre
of the top-left pixel). Corners come in ArUco's order: top-left, top-right,
bottom-right, bottom-left of the printed marker (clockwise on the printed face),
matching the marker model ``(-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0),
(-L/2, -L/2, 0)``.

Corner refinement (``DetectorOptions.refine``):

- ``none``, ``subpix``, ``contour``, ``apriltag``: OpenCV's own
  (``CORNER_REFINE_*``). SUBPIX corners of a blurred marker sit a few tenths of a
  pixel inside the true corners (the corner of a blurred square is rounded and
  ``cornerSubPix`` converges to the saddle of the gradient, not to the corner of
  the square);
- ``edge`` (default): opticnav's edge-line fit. For every side of the detected
  quad, intensity profiles across the edge are sampled (bilinear) at many points
  along the side, away from the rounded corners; the edge is located on each
  profile where it crosses the mid-level between the dark (border) and bright
  (quiet zone) plateaux of that side (unbiased for any symmetric blur, incl.
  motion blur); with a ``Camera`` the edge points are undistorted and the 4 lines
  are fitted (robust total least squares) in ideal pinhole pixels, where marker
  edges are straight, else in raw pixels; adjacent lines are intersected and the
  corners are distorted back to raw pixels. Two passes (the second re-centred on
  the first). All markers of an image are sampled with one ``cv2.remap``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from opticnav._checks import as_gray_image
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera

REFINE_METHODS = ("none", "subpix", "contour", "apriltag", "edge")

_OPENCV_REFINE = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "edge": cv2.aruco.CORNER_REFINE_NONE,
}


def dictionary_names() -> tuple[str, ...]:
    """Every predefined dictionary name OpenCV knows (``DICT_4X4_50`` ...)."""
    return tuple(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")))


def get_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined dictionary ``name``; ``InputError`` listing the valid names otherwise."""
    names = dictionary_names()
    if not isinstance(name, str) or name not in names:
        raise InputError(f"unknown ArUco dictionary {name!r}; valid names: {', '.join(names)}",
                         field="dictionary")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def marker_bits(name: str) -> int:
    """Bits per side of a dictionary's markers (4 for DICT_4X4_*)."""
    return int(get_dictionary(name).markerSize)


@dataclass(frozen=True)
class EdgeFitOptions:
    """Edge-line refinement settings (validated).

    samples_per_side: profiles across each side; step_px: sample spacing along a
    profile; profile_half_px: half length of a profile (None: 0.45 module, clamped
    to [1.5, 6] px); end_margin: fraction of the side skipped at each end (at least
    the profile half length plus 1 px); passes: sample/fit passes; max_shift_px: a
    refined corner further than this from the detector's is rejected (kept as
    detected); outlier_sigma: robust rejection threshold (MAD sigmas); locator:
    ``area`` (default: first moment of the normalised profile over +-area_half_px
    around the mid-level crossing; invariant to the edge's sub-pixel phase) or
    ``crossing`` (the mid-level crossing itself).
    """

    samples_per_side: int = 32
    step_px: float = 0.25
    profile_half_px: float | None = None
    end_margin: float = 0.12
    passes: int = 1  # a second pass changes the corners by < 0.001 px median (phantom)
    max_shift_px: float = 3.0
    outlier_sigma: float = 3.0
    locator: str = "area"
    area_half_px: float = 2.5

    def __post_init__(self):
        if int(self.samples_per_side) != self.samples_per_side or self.samples_per_side < 4:
            raise ValueError("EdgeFitOptions.samples_per_side: integer >= 4")
        if not 0.02 <= self.step_px <= 1.0:
            raise ValueError("EdgeFitOptions.step_px: in [0.02, 1]")
        if self.profile_half_px is not None and not 1.0 <= self.profile_half_px <= 20:
            raise ValueError("EdgeFitOptions.profile_half_px: in [1, 20] or None")
        if not 0 <= self.end_margin < 0.45:
            raise ValueError("EdgeFitOptions.end_margin: in [0, 0.45)")
        if int(self.passes) != self.passes or not 1 <= self.passes <= 5:
            raise ValueError("EdgeFitOptions.passes: integer in [1, 5]")
        if self.locator not in ("area", "crossing"):
            raise ValueError("EdgeFitOptions.locator: 'area' or 'crossing'")
        if not 1.0 <= self.area_half_px <= 10:
            raise ValueError("EdgeFitOptions.area_half_px: in [1, 10]")
        if not self.max_shift_px > 0 or not self.outlier_sigma > 0:
            raise ValueError("EdgeFitOptions.max_shift_px/outlier_sigma: must be > 0")


@dataclass(frozen=True)
class DetectorOptions:
    """Marker detection settings (validated; the dictionary name is checked here)."""

    dictionary: str = "DICT_4X4_50"
    refine: str = "edge"
    edge: EdgeFitOptions = field(default_factory=EdgeFitOptions)
    subpix_window_px: int = 5
    detect_inverted: bool = False
    min_perimeter_rate: float = 0.02

    def __post_init__(self):
        get_dictionary(self.dictionary)
        if self.refine not in REFINE_METHODS:
            raise InputError(f"unknown corner refinement {self.refine!r}; valid: "
                             f"{', '.join(REFINE_METHODS)}", field="refine")
        if not isinstance(self.edge, EdgeFitOptions):
            raise ValueError("DetectorOptions.edge: expected EdgeFitOptions")
        if int(self.subpix_window_px) != self.subpix_window_px or self.subpix_window_px < 1:
            raise ValueError("DetectorOptions.subpix_window_px: integer >= 1")
        if not 0 < self.min_perimeter_rate < 4:
            raise ValueError("DetectorOptions.min_perimeter_rate: in (0, 4)")


@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """One detected marker: id and (4, 2) raw pixel corners TL, TR, BR, BL.

    edge_rms_px: RMS distance of the edge points to their fitted lines (edge
    refinement only, else NaN); refined: the edge fit was applied.
    """

    marker_id: int
    corners_px: np.ndarray
    edge_rms_px: float = float("nan")
    refined: bool = False


def _detector_parameters(options: DetectorOptions, *, opencv_refine: str) -> \
        cv2.aruco.DetectorParameters:
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = _OPENCV_REFINE[opencv_refine]
    p.cornerRefinementWinSize = int(options.subpix_window_px)
    p.detectInvertedMarker = bool(options.detect_inverted)
    p.minMarkerPerimeterRate = float(options.min_perimeter_rate)
    return p


class MarkerDetector:
    """Detect markers of one dictionary in grey images, with the chosen corner refinement.

    ``camera`` (optional) is the camera that took the images: the edge-line fit
    then works in undistorted coordinates (straight edges).
    """

    def __init__(self, options: DetectorOptions = DetectorOptions(), camera: Camera | None = None):
        if not isinstance(options, DetectorOptions):
            raise ValueError("options: expected DetectorOptions")
        self.options = options
        self.camera = camera
        self.dictionary = get_dictionary(options.dictionary)
        self.bits = int(self.dictionary.markerSize)
        params = _detector_parameters(options, opencv_refine=options.refine)
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params,
                                                 cv2.aruco.RefineParameters())

    def detect_raw(self, gray: np.ndarray, *, roi: tuple[int, int, int, int] | None = None,
                   ) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's detection only: ids (N,) and corners (N, 4, 2) in full-image pixels.

        roi: (x, y, w, h) box to search (clipped to the image); corners are
        returned in the full image's pixels.
        """
        img = as_gray_image(gray, "gray")
        x0 = y0 = 0
        if roi is not None:
            x0, y0, w, h = (int(v) for v in roi)
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x0 + w, img.shape[1]), min(y0 + h, img.shape[0])
            if x1 - x0 < 8 or y1 - y0 < 8:
                return np.zeros(0, int), np.zeros((0, 4, 2))
            img = np.ascontiguousarray(img[y0:y1, x0:x1])
        corners, ids, _ = self._detector.detectMarkers(img)
        if ids is None or len(ids) == 0:
            return np.zeros(0, int), np.zeros((0, 4, 2))
        c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        c += (x0, y0)
        return np.asarray(ids, dtype=int).ravel(), c

    def detect(self, gray: np.ndarray, *, roi: tuple[int, int, int, int] | None = None,
               ) -> list[MarkerDetection]:
        """Detect (in ``roi`` if given) and refine; markers sorted by id."""
        ids, corners = self.detect_raw(gray, roi=roi)
        return self.refine(gray, ids, corners)

    def refine(self, gray: np.ndarray, ids: np.ndarray, corners: np.ndarray,
               ) -> list[MarkerDetection]:
        """Apply the edge-line refinement (if chosen) to detector output."""
        if len(ids) == 0:
            return []
        order = np.argsort(ids, kind="stable")
        ids, corners = ids[order], corners[order]
        if self.options.refine != "edge":
            return [MarkerDetection(int(i), c.copy()) for i, c in zip(ids, corners)]
        refined, rms, ok = refine_corners_edges(gray, corners, bits=self.bits,
                                                camera=self.camera, options=self.options.edge)
        return [MarkerDetection(int(i), c, float(r), bool(o))
                for i, c, r, o in zip(ids, refined, rms, ok)]


# -- edge-line refinement ---------------------------------------------------------

def _outward_normals(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For quads (N, 4, 2): side starts (N, 4, 2), side vectors (N, 4, 2), unit outward normals."""
    a = q
    b = np.roll(q, -1, axis=1)
    d = b - a
    length = np.linalg.norm(d, axis=2, keepdims=True)
    u = d / np.maximum(length, 1e-12)
    n = np.stack([u[..., 1], -u[..., 0]], axis=2)
    centre = q.mean(axis=1, keepdims=True)
    mid = 0.5 * (a + b)
    sign = np.sign(np.sum((mid - centre) * n, axis=2, keepdims=True))
    sign[sign == 0] = 1.0
    return a, d, n * sign


def _edge_points(gray_f: np.ndarray, q: np.ndarray, bits: int, options: EdgeFitOptions,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel edge points (N, 4, S, 2) raw pixels and validity (N, 4, S)."""
    N = len(q)
    S = int(options.samples_per_side)
    a, d, n = _outward_normals(q)
    side = np.linalg.norm(d, axis=2)  # (N, 4)
    module = side.mean(axis=1) / (bits + 2)  # (N,)
    if options.profile_half_px is None:
        half = np.clip(0.45 * module, 1.5, 6.0)
    else:
        half = np.full(N, float(options.profile_half_px))
    P = int(np.ceil(half.max() / options.step_px))
    offs_unit = np.arange(-P, P + 1) * options.step_px  # (L,) px, same for all
    L = len(offs_unit)
    # sample positions along each side, skipping the rounded corners
    margin = np.maximum(options.end_margin, (half[:, None] + 1.0) / np.maximum(side, 1e-9))
    margin = np.minimum(margin, 0.4)
    tt = np.linspace(0.0, 1.0, S)
    t = margin[..., None] + (1 - 2 * margin[..., None]) * tt  # (N, 4, S)
    base = a[:, :, None, :] + t[..., None] * d[:, :, None, :]  # (N, 4, S, 2)
    pts = base[:, :, :, None, :] + offs_unit[None, None, None, :, None] * n[:, :, None, None, :]
    mx = pts[..., 0].reshape(-1, L).astype(np.float32)
    my = pts[..., 1].reshape(-1, L).astype(np.float32)
    prof = cv2.remap(gray_f, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=np.nan).reshape(N, 4, S, L).astype(np.float64)
    from opticnav.markers._edge_kernels import locate_edges  # (numba: imported at first use)

    s, good = locate_edges(prof, offs_unit, half, float(options.step_px), P,
                           options.locator == "area", float(options.area_half_px))
    edge = base + np.where(good, s, 0.0)[..., None] * n[:, :, None, :]
    return edge, good


def _fit_lines(pts: np.ndarray, w: np.ndarray, outlier_sigma: float,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust TLS lines of point sets (M, S, 2) with weights (M, S).

    Returns homogeneous lines (M, 3) (unit normal, a x + b y + c = 0), RMS of the
    inlier distances (M,) and inlier counts (M,).
    """
    from opticnav.markers._edge_kernels import fit_lines  # (numba: imported at first use)

    return fit_lines(np.ascontiguousarray(pts, dtype=np.float64),
                     np.ascontiguousarray(w, dtype=np.float64), float(outlier_sigma))


def load_kernels() -> None:
    """Start numba (its import, its compiler target) and load the line-fit kernel from its
    on-disk cache by fitting one small line set: a tracking run does it on a thread while
    its first frames are decoded and detected (``evaluation.marker_tracking``). The other
    kernels load at their first call, which then costs milliseconds."""
    x = np.arange(4.0)
    _fit_lines(np.stack([x, 2.0 * x + 1.0], axis=1)[None], np.ones((1, 4)), 3.0)


def refine_corners_edges(gray: np.ndarray, corners_px, *, bits: int = 4,
                         camera: Camera | None = None,
                         options: EdgeFitOptions = EdgeFitOptions(),
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine marker corners (N, 4, 2) raw pixels by fitting the 4 outer edge lines.

    bits: bits per side of the marker (the border is one module wide: the profile
    length is set from the module size). Returns refined corners (N, 4, 2) raw
    pixels, edge RMS (N,) px, and ok (N,) (False: fit failed or moved too far; the
    input corners are returned for that marker).
    """
    img = as_gray_image(gray, "gray")
    q0 = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    N = len(q0)
    if N == 0:
        return q0.copy(), np.zeros(0), np.zeros(0, bool)
    # sample a float crop around the markers only (not the whole image)
    pad = 12.0 + (options.profile_half_px or 6.0)
    lo = np.floor(np.nanmin(q0.reshape(-1, 2), axis=0) - pad).astype(int)
    hi = np.ceil(np.nanmax(q0.reshape(-1, 2), axis=0) + pad).astype(int)
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0] + 1, img.shape[1]), min(hi[1] + 1, img.shape[0])
    if x1 - x0 < 2 or y1 - y0 < 2:
        return q0.copy(), np.full(N, np.nan), np.zeros(N, bool)
    gray_f = img[y0:y1, x0:x1].astype(np.float32)
    offset = np.array([x0, y0], dtype=np.float64)
    q = q0.copy()
    S = int(options.samples_per_side)
    ok = np.ones(N, bool)
    rms = np.full(N, np.nan)
    for _ in range(int(options.passes)):
        edge, good = _edge_points(gray_f, q - offset, bits, options)  # (N, 4, S, 2)
        edge = edge + offset
        flat = edge.reshape(-1, 2)
        if camera is not None:
            und = camera.undistort_points(flat)
            bad = ~np.all(np.isfinite(und), axis=1)
            und[bad] = 0.0
            pts = und.reshape(N, 4, S, 2)
            good = good & ~bad.reshape(N, 4, S)
        else:
            pts = edge
        lines, r, cnt = _fit_lines(pts.reshape(N * 4, S, 2), good.reshape(N * 4, S),
                                   options.outlier_sigma)
        lines = lines.reshape(N, 4, 3)
        # corner k = side (k-1) x side k
        prev = np.roll(lines, 1, axis=1)
        X = np.cross(prev, lines)
        with np.errstate(divide="ignore", invalid="ignore"):
            cq = X[..., :2] / X[..., 2:3]
        if camera is not None:
            fin = np.all(np.isfinite(cq), axis=2)
            tmp = np.where(fin[..., None], cq, 0.0).reshape(-1, 2)
            cq = camera.distort_points(tmp).reshape(N, 4, 2)
            cq[~fin] = np.nan
        enough = (cnt.reshape(N, 4) >= max(4, S // 3)).all(axis=1)
        shift = np.linalg.norm(cq - q0, axis=2).max(axis=1)
        this_ok = enough & np.isfinite(shift) & (shift <= options.max_shift_px)
        q = np.where(this_ok[:, None, None], cq, q0)
        ok = this_ok
        w = cnt.reshape(N, 4)
        rms = np.sqrt(np.sum(w * r.reshape(N, 4) ** 2, axis=1) / np.maximum(w.sum(axis=1), 1))
    rms = np.where(ok, rms, np.nan)
    return q, rms, ok


def detections_by_id(dets: Sequence[MarkerDetection]) -> dict[int, MarkerDetection]:
    """{marker_id: detection}; a dictionary id seen twice in one image is dropped (ambiguous)."""
    out: dict[int, MarkerDetection] = {}
    dup: set[int] = set()
    for d in dets:
        if d.marker_id in out:
            dup.add(d.marker_id)
        out[d.marker_id] = d
    for i in dup:
        del out[i]
    return out


# -- synthetic images (tests, benchmarks) ------------------------------------------

def render_marker_image(corners_px, size: tuple[int, int], *, marker_id: int = 0,
                        dictionary: str = "DICT_4X4_50", dark: float = 30.0,
                        bright: float = 220.0, blur_sigma_px: float = 0.7,
                        noise_dn: float = 1.5, seed: int = 0, upsample: int = 8,
                        pad_px: int = 40) -> np.ndarray:
    """8-bit grey image (H, W) of a marker whose black square has the given raw corners.

    A pinhole (undistorted) test image: the marker (white quiet zone of 4 modules
    around it, white background elsewhere) is warped by the homography of its exact
    corners (4, 2; TL, TR, BR, BL) at ``upsample`` x resolution, area-averaged
    down, Gaussian-blurred and given Gaussian noise. Only a window around the
    marker is rendered (fast at 1080p).
    """
    d = get_dictionary(dictionary)
    bits = int(d.markerSize)
    m = 40
    side = (bits + 2) * m
    pad = 4 * m
    src = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
    src[pad:pad + side, pad:pad + side] = cv2.aruco.generateImageMarker(d, int(marker_id), side)
    s = np.array([[pad - 0.5, pad - 0.5], [pad + side - 0.5, pad - 0.5],
                  [pad + side - 0.5, pad + side - 0.5], [pad - 0.5, pad + side - 0.5]])
    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    W, H = int(size[0]), int(size[1])
    x0 = max(int(np.floor(c[:, 0].min())) - pad_px, 0)
    y0 = max(int(np.floor(c[:, 1].min())) - pad_px, 0)
    x1 = min(int(np.ceil(c[:, 0].max())) + pad_px, W)
    y1 = min(int(np.ceil(c[:, 1].max())) + pad_px, H)
    up = int(upsample)
    dst = (c - (x0, y0) + 0.5) * up - 0.5
    Hm = cv2.getPerspectiveTransform(s.astype(np.float32), dst.astype(np.float32))
    big = cv2.warpPerspective(src, Hm, ((x1 - x0) * up, (y1 - y0) * up), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    win = cv2.resize(big.astype(np.float32), (x1 - x0, y1 - y0),
                     interpolation=cv2.INTER_AREA) / 255.0
    img = np.ones((H, W), np.float32)
    img[y0:y1, x0:x1] = win
    img = dark + (bright - dark) * img
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0.0, noise_dn, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
