"""The markerless skin-feature pipeline: one frame of a multi-camera rig -> 3-D skin points.

Per frame:

1. **preprocess** (per camera, once): undistort to the ideal pinhole image (same K), the ROI
   mask (rois.json boxes warped to the undistorted image) and/or ``auto_roi``, CLAHE.
2. **detect** / **describe** (per camera and detector, once): SURF (Fast-Hessian + SURF
   descriptor) and/or MSER (dark regions, of nested ones the most contrasted; SURF descriptor at the
   region's scale, as the study). Keypoints are ideal pixels of the undistorted image.
3. **match** (per pair): keypoints mapped to the rectified pair by homographies (images are
   not resampled), candidates within ``y_tolerance_px`` rows and the disparity range of the
   working depths, SSD of descriptors, ratio test, mutual best, same Laplacian sign.
4. **triangulate**: every match by the two-ray midpoint (rays from ideal pixels); its
   segment length is the triangulation error (mm). Matches whose rays do not meet in
   front of both cameras are dropped. Features matched in more than two cameras (matches
   of all pairs chained through shared keypoints; chains holding two keypoints of one
   camera are inconsistent and left alone) are also triangulated from all their views
   (DLT + reprojection refinement): ``DetectorResult.tracks``.
5. **msac**: a plane (or quadric) by MSAC over all pairs' points of the detector; inliers
   within ``max_distance_mm``, refitted on them (the quadric by Taubin's fit, see
   ``geometry.robust``). ``surface="auto"`` rule: fit both; take the quadric when it
   keeps at least ``auto_min_gain`` (default 5 %) more points than the plane AND at least
   10 more, else the plane (the simpler model wins ties: on a flat back both keep the same
   points, on a curved one the plane loses those far from its best band). A quadric that
   degenerates to a plane pair or a doubled plane (``quadric_is_degenerate``) is rejected
   (also for ``surface="quadric"``, which then falls back to the plane).
6. **area**: the distinct features (chains) with an inlier match, at the mean of their
   inlier points, projected onto the plane (for a quadric: the least-squares plane of the
   inliers, its base plane); Delaunay triangles (OpenCV's Subdiv2D) with every 3-D edge <=
   ``max_edge_mm`` (this is the region's boundary: over-long edges bridge gaps and are
   dropped); ``area_cm2`` is the sum of the 3-D triangle areas (the surface area; equal to
   the projected area on a plane), ``features_per_cm2`` the distinct inlier features per cm^2.

Everything comes back as plain arrays in ``FrameResult``, with per-stage wall times (s).
Pixels in the result are RAW (distorted) image pixels, as ``features.csv`` wants.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from opticnav.errors import InputError
from opticnav.features.keypoints import Keypoints
from opticnav.features.surf import (
    SurfOptions,
    describe_surf,
    detect_and_describe_surf,
    integral_image,
    load_kernels,
    nested_blobs,
)
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.robust import (
    Plane,
    fit_plane,
    fit_plane_msac,
    fit_quadric,
    fit_quadric_msac,
)
from opticnav.geometry.triangulation import refine_points, triangulate_dlt, triangulate_midpoint
from opticnav.skin.consistency import (
    View,
    consistent_matches,
    loop_closed,
    ssd_scale,
    third_view_costs,
)
from opticnav.skin.matching import Matches, MatchOptions, match_rectified, pair_rectification
from opticnav.skin.mser import MserOptions, detect_mser, mole_mser_options
from opticnav.skin.preprocess import (
    AutoRoiOptions,
    PreprocessOptions,
    auto_roi,
    preprocess_image,
    roi_mask_undistorted,
)

__all__ = [
    "DETECTORS", "SURFACES", "SkinOptions", "PairResult", "DetectorResult", "FrameResult",
    "process_frame", "process_capture_frame", "process_capture", "facing_pairs", "skin_area",
    "quadric_is_degenerate", "working_distance_mm",
]

#: SURF's default response floor and adaptive threshold (``SurfOptions``): least blob
#: contrast 10 % of the image's contrast and 8 x its noise
SURF_MIN_RESPONSE = 1.0
SURF_CONTRAST_FRACTION = 0.1
SURF_NOISE_FACTOR = 8.0
#: SURF's blob-shape tests (``SurfOptions.edge_ratio``, ``nested_share``): Lowe's edge
#: ratio, and composite maxima holding an off-centre finer blob of half their response
#: (a faint pigment spot on a darker stroke of iodine paint: measured on the realistic
#: phantoms 201 and 202, they made 59 % and 35 % of SURF's squared per-spot error)
SURF_EDGE_RATIO = 10.0
SURF_NESTED_SHARE = 0.5

DETECTORS = ("surf", "mser")
SURFACES = ("plane", "quadric", "auto")
STAGES = ("preprocess", "detect", "describe", "match", "triangulate", "msac", "area")


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class SkinOptions:
    """Options of the skin pipeline (validated; units in the names).

    detectors:        any of "surf", "mser" (in that order of processing).
    preprocess:       undistortion and CLAHE (``PreprocessOptions``).
    auto_roi:         find the skin region automatically (``auto_roi``), ANDed with the
                      rois.json boxes where both exist.
    surf:             SURF detector options; ``surf_upright``: U-SURF descriptors (the
                      cameras of a C-arm detector share their orientation, so rotation
                      invariance only costs distinctiveness and time). Its pixel sizes
                      follow the physical sizes unless set in ``surf`` itself: the scale
                      range from ``mole_diameter_mm`` (a disc of diameter D has the
                      Gaussian-equivalent sigma D / (2 sqrt 2)) through the pixel size at
                      the working distance, widened by ``surf_size_slack`` both ways; the
                      density bound from ``surf_max_per_cm2`` (the strongest per 1 cm x 1 cm
                      cell of skin at the working distance).
    surf_max_per_cm2: SURF keypoints kept per cm^2 of skin (the strongest; None = all).
    surf_size_slack:  factor (>= 1) widening the SURF scale range (blur, foreshortening,
                      depth over the patch).
    working_distance_mm: camera to skin distance that sets the pixel size (mm / px =
                      distance / focal length); None = from the rig: the depth of the
                      point nearest to all optical axes (their crossing, for a convergent
                      rig), or the middle of the working depths if they do not cross.
    mser:             MSER options; None = derived from the mole diameters
                      (``mole_diameter_mm``) over the working depths (``MserOptions.for_moles``).
    mser_nested_share: drop MSER regions that SURF's nested-blob test finds composite
                      (``features.surf.nested_blobs``: a region merged with a darker
                      structure around it); None = keep all.
    match:            matching tolerances (``MatchOptions``).
    min_depth_mm, max_depth_mm: the working-depth range (camera to skin along the
                      rectified axis), sets the disparity range.
    max_distance_mm:  MSAC inlier threshold (distance to the plane / quadric).
    surface:          "plane", "quadric" or "auto" (rule in the module docstring).
    auto_min_gain:    the quadric's relative inlier gain that "auto" requires.
    max_triangulation_error_mm: matches with a larger triangulation error are outliers
                      before MSAC (None = no such filter).
    pairs:            camera pairs to use (``(a, b)`` in rig order); None = all of them.
    multiview:        refine features seen by > 2 cameras from all their views.
    max_edge_mm:      Delaunay edges longer than this bound the skin region (area).
    msac_max_iterations: cap on MSAC samples.
    min_points:       fewest triangulated points for the outlier removal (else all are
                      outliers: there is no surface to speak of).
    """

    detectors: tuple[str, ...] = DETECTORS
    preprocess: PreprocessOptions = field(default_factory=PreprocessOptions)
    auto_roi: bool = False
    auto_roi_options: AutoRoiOptions = field(default_factory=AutoRoiOptions)
    surf: SurfOptions = field(default_factory=lambda: SurfOptions(
        hessian_threshold=SURF_MIN_RESPONSE, contrast_fraction=SURF_CONTRAST_FRACTION,
        noise_factor=SURF_NOISE_FACTOR, search_step_factor=2, edge_ratio=SURF_EDGE_RATIO,
        nested_share=SURF_NESTED_SHARE))
    surf_upright: bool = True
    surf_dark_only: bool = False
    surf_max_per_cm2: int | None = 8
    surf_size_slack: float = 1.5
    working_distance_mm: float | None = None
    mser: MserOptions | None = None
    mser_nested_share: float | None = SURF_NESTED_SHARE
    mole_diameter_mm: tuple[float, float] = (0.8, 4.0)
    match: MatchOptions = field(default_factory=MatchOptions)
    min_depth_mm: float = 400.0
    max_depth_mm: float = 1000.0
    max_distance_mm: float = 0.25
    surface: str = "auto"
    auto_min_gain: float = 0.05
    max_triangulation_error_mm: float | None = None
    pairs: tuple[tuple[str, str], ...] | None = None
    multiview: bool = True
    max_edge_mm: float = 30.0
    msac_max_iterations: int = 4000
    min_points: int = 10

    def __post_init__(self):
        dets = tuple(self.detectors) if not isinstance(self.detectors, str) else (
            self.detectors,)
        if not dets or any(d not in DETECTORS for d in dets) or len(set(dets)) != len(dets):
            raise ValueError(f"SkinOptions.detectors: expected distinct names from "
                             f"{DETECTORS}, got {self.detectors!r}")
        object.__setattr__(self, "detectors", dets)
        for f, t in (("preprocess", PreprocessOptions), ("auto_roi_options", AutoRoiOptions),
                     ("surf", SurfOptions), ("match", MatchOptions)):
            if not isinstance(getattr(self, f), t):
                raise ValueError(f"SkinOptions.{f}: expected {t.__name__}")
        v = self.mser_nested_share
        if v is not None and not (_num(v) and 0 < v <= 1):
            raise ValueError(f"SkinOptions.mser_nested_share: expected None or a number in "
                             f"(0, 1], got {v!r}")
        if self.mser is not None and not isinstance(self.mser, MserOptions):
            raise ValueError("SkinOptions.mser: expected MserOptions or None")
        for f in ("auto_roi", "surf_upright", "surf_dark_only", "multiview"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"SkinOptions.{f}: expected a bool")
        dm = tuple(self.mole_diameter_mm)
        if len(dm) != 2 or not all(_num(v) and v > 0 for v in dm) or dm[0] > dm[1]:
            raise ValueError(f"SkinOptions.mole_diameter_mm: expected (min, max) > 0, "
                             f"got {self.mole_diameter_mm!r}")
        object.__setattr__(self, "mole_diameter_mm", dm)
        if not (_num(self.min_depth_mm) and _num(self.max_depth_mm)
                and 0 < self.min_depth_mm < self.max_depth_mm):
            raise ValueError(f"SkinOptions.min_depth_mm, max_depth_mm: need 0 < min < max, "
                             f"got {self.min_depth_mm!r}, {self.max_depth_mm!r}")
        m = self.surf_max_per_cm2
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ValueError(f"SkinOptions.surf_max_per_cm2: expected None or an integer "
                             f">= 1, got {m!r}")
        if not (_num(self.surf_size_slack) and self.surf_size_slack >= 1):
            raise ValueError(f"SkinOptions.surf_size_slack: expected a number >= 1, "
                             f"got {self.surf_size_slack!r}")
        w = self.working_distance_mm
        if w is not None and not (_num(w) and w > 0):
            raise ValueError(f"SkinOptions.working_distance_mm: expected None or > 0, "
                             f"got {w!r}")
        for f in ("max_distance_mm", "max_edge_mm"):
            if not (_num(getattr(self, f)) and getattr(self, f) > 0):
                raise ValueError(f"SkinOptions.{f}: expected a number > 0, "
                                 f"got {getattr(self, f)!r}")
        if self.surface not in SURFACES:
            raise ValueError(f"SkinOptions.surface: expected one of {SURFACES}, "
                             f"got {self.surface!r}")
        if not (_num(self.auto_min_gain) and self.auto_min_gain >= 0):
            raise ValueError(f"SkinOptions.auto_min_gain: expected >= 0, "
                             f"got {self.auto_min_gain!r}")
        e = self.max_triangulation_error_mm
        if e is not None and not (_num(e) and e > 0):
            raise ValueError(f"SkinOptions.max_triangulation_error_mm: expected None or > 0, "
                             f"got {e!r}")
        if self.pairs is not None:
            pairs = tuple(tuple(p) for p in self.pairs)
            if not pairs or any(len(p) != 2 or p[0] == p[1] or not all(isinstance(c, str)
                                                                       for c in p)
                                for p in pairs):
                raise ValueError(f"SkinOptions.pairs: expected (camA, camB) name pairs, "
                                 f"got {self.pairs!r}")
            object.__setattr__(self, "pairs", pairs)
        for f, lo in (("msac_max_iterations", 1), ("min_points", 3)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"SkinOptions.{f}: expected an integer >= {lo}, got {v!r}")

    def mser_options(self, camera: Camera) -> MserOptions:
        return mole_mser_options(self, camera)

    def surf_options(self, camera: Camera, working_distance_mm: float) -> SurfOptions:
        """``surf`` with its pixel sizes from the physical ones (class docstring)."""
        o = replace(self.surf, upright=self.surf_upright)
        mm_per_px = working_distance_mm / camera.focal_px
        if o.min_sigma_px is None and o.max_sigma_px is None:
            k = 1.0 / (2.0 * math.sqrt(2.0) * mm_per_px)
            o = replace(o, min_sigma_px=self.mole_diameter_mm[0] * k / self.surf_size_slack,
                        max_sigma_px=self.mole_diameter_mm[1] * k * self.surf_size_slack)
        if o.cell_px is None and self.surf_max_per_cm2 is not None:
            o = replace(o, cell_px=10.0 / mm_per_px, max_per_cell=self.surf_max_per_cm2)
        return o

    def with_(self, **changes) -> SkinOptions:
        return replace(self, **changes)


# -- results ------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PairResult:
    """Matches of one camera pair (M rows, all with a valid triangulation).

    indices (M, 2) keypoint indices in cam_a / cam_b; ssd (M,); px_a, px_b (M, 2) RAW pixels;
    points (M, 3) midpoints (mm, world); error_mm (M,) triangulation error; inlier (M,) bool;
    track (M,) index into ``DetectorResult.tracks`` (-1: none).
    """

    cam_a: str
    cam_b: str
    indices: np.ndarray
    ssd: np.ndarray
    px_a: np.ndarray
    px_b: np.ndarray
    points: np.ndarray
    error_mm: np.ndarray
    inlier: np.ndarray
    track: np.ndarray

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def name(self) -> str:
        return f"{self.cam_a}|{self.cam_b}"


@dataclass(frozen=True, eq=False)
class Tracks:
    """Distinct features: chains of matches through shared keypoints (T chains, C cameras).

    keypoint (T, C) index per camera (-1 = not in that camera); n_views (T,);
    consistent (T,) at most one keypoint per camera; points (T, 3) multi-view refined point
    where n_views >= 3 and consistent (else the mean of the chain's midpoints);
    rms_px (T,) reprojection RMS of the refinement (NaN where not refined);
    inlier (T,) some match of the chain is an MSAC inlier.
    """

    cameras: tuple[str, ...]
    keypoint: np.ndarray
    n_views: np.ndarray
    consistent: np.ndarray
    points: np.ndarray
    rms_px: np.ndarray
    inlier: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoint)


@dataclass(frozen=True, eq=False)
class DetectorResult:
    """One detector's results in one frame."""

    detector: str
    n_keypoints: dict[str, int]
    pairs: tuple[PairResult, ...]
    tracks: Tracks
    surface: str | None  # "plane" / "quadric" fitted, None if too few points
    surface_params: object | None  # geometry.robust Plane or Quadric
    n_matches: int
    n_inliers: int
    discarded_ratio: float  # 1 - inliers / matches (NaN without matches)
    area_cm2: float
    n_area_features: int
    features_per_cm2: float
    timings_s: dict[str, float]
    messages: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class FrameResult:
    """One frame: per detector results; ``timings_s`` per stage summed over detectors
    (``preprocess`` is shared), ``messages`` what was skipped and why."""

    frame: int
    detectors: dict[str, DetectorResult]
    timings_s: dict[str, float]
    messages: tuple[str, ...] = ()


# -- helpers ----------------------------------------------------------------------

def facing_pairs(rig: Rig, surface_normal, *, max_angle_deg: float = 60.0
                 ) -> list[tuple[str, str]]:
    """Pairs whose both cameras face a surface of normal ``surface_normal`` (line of sight).

    A camera faces the surface when the angle between its optical axis and the
    direction towards the surface (``-normal``, or ``+normal``: the sign is free) is at
    most ``max_angle_deg``.
    """
    n = np.asarray(surface_normal, np.float64).reshape(3)
    if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise ValueError("surface_normal: expected a finite non-zero 3-vector")
    n = n / np.linalg.norm(n)
    ok = {}
    for c in rig.cameras:
        z = c.cam_from_world.R[2]  # optical axis in world coordinates
        ok[c.name] = abs(float(z @ n)) >= math.cos(math.radians(max_angle_deg))
    return [(a, b) for a, b in rig.pairs() if ok[a] and ok[b]]


def working_distance_mm(rig: Rig, *, fallback_mm: float) -> float:
    """Mean depth (mm, along each camera's axis) of the point nearest to all optical axes
    (least squares); ``fallback_mm`` for a single camera, axes that do not cross (parallel)
    or a crossing behind a camera."""
    if len(rig) < 2:
        return float(fallback_mm)
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for c in rig.cameras:
        z = c.cam_from_world.R[2]
        P = np.eye(3) - np.outer(z, z)
        A += P
        rhs += P @ c.center_world
    if np.linalg.cond(A) > 1e6:
        return float(fallback_mm)
    X = np.linalg.solve(A, rhs)
    depths = [float(c.cam_from_world.R[2] @ (X - c.center_world)) for c in rig.cameras]
    if min(depths) <= 0:
        return float(fallback_mm)
    return float(np.mean(depths))


def _rays_ideal(cam: Camera, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.column_stack([xy, np.ones(len(xy))]) @ cam.K_inv.T
    d = d @ cam.cam_from_world.R  # R^T d, row-wise
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(cam.center_world, d.shape).copy(), d


def _delaunay(uv: np.ndarray) -> np.ndarray:
    """(T, 3) vertex indices of the Delaunay triangles of 2-D points (OpenCV's Subdiv2D;
    duplicate points are one vertex; collinear points give no triangle)."""
    uv = np.asarray(uv, np.float32)
    lo = np.floor(uv.min(axis=0)) - 1
    hi = np.ceil(uv.max(axis=0)) + 1
    sub = cv2.Subdiv2D((int(lo[0]), int(lo[1]), int(hi[0] - lo[0]) + 1,
                        int(hi[1] - lo[1]) + 1))
    vertex = {}
    for k, (x, y) in enumerate(uv.tolist()):
        vertex.setdefault((x, y), k)
        sub.insert((x, y))
    tris = np.asarray(sub.getTriangleList(), np.float32).reshape(-1, 3, 2)
    if len(tris) == 0:
        return np.zeros((0, 3), np.int64)
    idx = np.array([[vertex.get((float(x), float(y)), -1) for x, y in t] for t in tris.tolist()],
                   np.int64)
    idx = idx[np.all(idx >= 0, axis=1)]
    a, b, c = uv[idx[:, 0]], uv[idx[:, 1]], uv[idx[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return idx[cross != 0]


def _components(n: int, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Connected-component label (the smallest node index) of each of n nodes of the graph
    with edges (r, c): minimum-label propagation with pointer jumping."""
    lab = np.arange(n)
    while True:
        m = np.minimum(lab[r], lab[c])
        new = lab.copy()
        np.minimum.at(new, r, m)
        np.minimum.at(new, c, m)
        new = new[new]
        if np.array_equal(new, lab):
            return lab
        lab = new


def skin_area(points, plane: Plane, *, max_edge_mm: float) -> float:
    """Area (cm^2) of the Delaunay triangulation of points projected on ``plane``.

    Triangles with any 3-D edge longer than ``max_edge_mm`` are dropped; the kept
    triangles' 3-D areas are summed. Fewer than 3 points or collinear ones: 0.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 3:
        return 0.0
    s = _delaunay(plane.to_2d(p))
    if len(s) == 0:
        return 0.0
    a, b, c = p[s[:, 0]], p[s[:, 1]], p[s[:, 2]]
    e = np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                  np.linalg.norm(a - c, axis=1)], axis=1)
    keep = np.all(e <= max_edge_mm, axis=1)
    area_mm2 = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return float(area_mm2[keep].sum() / 100.0)


def quadric_is_degenerate(q, *, rel_tol: float = 0.02) -> bool:
    """True for a quadric that is a pair of planes or a doubled plane (not a skin sheet).

    Its 4x4 matrix ``[[A, b], [b^T, c]]`` then has rank <= 2 (a cylinder has rank 3, a
    general sheet rank 4). A doubled plane is also why the check matters: its first-order
    distance is HALF the true distance (the gradient vanishes on it), so MSAC would count
    points up to twice the threshold as inliers and the "quadric" would win on a flat back.
    """
    M = np.block([[q.A, q.b[:, None]], [q.b[None, :], np.array([[q.c]])]])
    s = np.linalg.svd(M, compute_uv=False)
    return bool(s[2] < rel_tol * s[0])


def _fit_surface(points: np.ndarray, options: SkinOptions, rng: np.random.Generator):
    """(kind, params, inlier mask) of the outlier removal, or (None, None, all False)."""
    n = len(points)
    none = (None, None, np.zeros(n, bool))
    if n < options.min_points:
        return none
    kw = dict(max_distance_mm=options.max_distance_mm, rng=rng,
              max_iterations=options.msac_max_iterations)
    plane = quad = None
    if options.surface in ("plane", "auto"):
        plane = fit_plane_msac(points, **kw)
    if options.surface in ("quadric", "auto") and n >= max(options.min_points, 12):
        quad = fit_quadric_msac(points, **kw)
        if quad and quadric_is_degenerate(quad.params):
            quad = None
            if plane is None:  # "quadric" asked: fall back to the plane
                plane = fit_plane_msac(points, **kw)
    if options.surface == "auto" and plane and quad:
        gain = quad.n_inliers - plane.n_inliers
        if gain >= 10 and gain >= options.auto_min_gain * plane.n_inliers:
            return _core_refit("quadric", quad.params, quad.inliers, points, options)
        return _core_refit("plane", plane.params, plane.inliers, points, options)
    if plane:
        return _core_refit("plane", plane.params, plane.inliers, points, options)
    if quad:
        return _core_refit("quadric", quad.params, quad.inliers, points, options)
    return none


#: the surface's final fit (``_core_refit``): on the inliers within this share of
#: ``max_distance_mm``, this many times
_CORE_SHARE = 0.5
_CORE_ITERATIONS = 4


def _core_refit(kind: str, params, inliers: np.ndarray, points: np.ndarray,
                options: SkinOptions):
    """(kind, params, inliers) with the surface refitted on its core: MSAC's least-squares
    refit on every inlier of the +-``max_distance_mm`` band is pulled by the wrong matches
    inside the band (on a curved back the quadric bends towards them at the patch's
    sides: 0.14 mm off the true cylinder there, measured on the realistic phantom 202), so
    it is refitted on the inliers within half the band (a trimmed least-squares fit), a
    few times, and the inliers are those within ``max_distance_mm`` of that fit."""
    def dist(m):
        return (np.abs(m.signed_distance(points)) if kind == "plane"
                else m.distance(points, iterations=1))

    least = 3 if kind == "plane" else 12
    for _ in range(_CORE_ITERATIONS):
        core = inliers & (dist(params) <= _CORE_SHARE * options.max_distance_mm)
        if core.sum() < max(least, options.min_points):
            break
        new = fit_plane(points[core]) if kind == "plane" else fit_quadric(points[core])
        if new is None or (kind == "quadric" and quadric_is_degenerate(new)):
            break
        params = new
    d = dist(params)
    return kind, params, np.isfinite(d) & (d <= options.max_distance_mm)


# -- per camera ---------------------------------------------------------------------

def _prepare_view(cam: Camera, image: np.ndarray, boxes, options: SkinOptions
                  ) -> tuple[View, list[str]]:
    """One camera's preprocessing (undistort, ROI mask and/or auto ROI, CLAHE, integral
    image) and its messages: OpenCV calls that release the GIL, so the cameras of a frame
    run on threads together."""
    messages = []
    img = preprocess_image(cam, image, options=replace(options.preprocess, clahe=False))
    m = roi_mask_undistorted(cam, boxes) if boxes else None
    if m is not None and not np.any(m):
        messages.append(f"{cam.name}: its ROIs lie outside the image; no features")
    if options.auto_roi:
        a = auto_roi(img, options=options.auto_roi_options)
        m = a if m is None else np.minimum(m, a)
    if options.preprocess.clahe:
        img = preprocess_image(cam, img, options=replace(options.preprocess, undistort=False))
    return View(cam, img, integral_image(img), m), messages


def _thread_budget() -> int:
    """Threads a frame may use: the cores, or fewer where the process was given fewer
    (a batch or ``--jobs`` worker sets OpenCV to one thread: a worker per core is the
    parallelism there, and threads on top would oversubscribe the cores)."""
    return max(1, min(os.cpu_count() or 1, cv2.getNumThreads()))


def _prepare_views(rig: Rig, images: Mapping[str, np.ndarray], names: Sequence[str], rois,
                   options: SkinOptions, messages: list[str]) -> dict[str, View]:
    """``_prepare_view`` of each camera in ``names``, on up to ``_thread_budget()``
    threads; views and messages in the order of ``names``."""
    def one(n):
        return _prepare_view(rig[n], images[n], None if rois is None else rois.get(n), options)

    workers = min(len(names), _thread_budget())
    if workers <= 1:
        done = [one(n) for n in names]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers,
                                thread_name_prefix="opticnav-preprocess") as pool:
            done = list(pool.map(one, names))
    views = {}
    for n, (view, msgs) in zip(names, done):
        views[n] = view
        messages.extend(msgs)
    return views


def _detect_describe(det: str, cam: Camera, img: np.ndarray, mask, options: SkinOptions,
                     timings: dict[str, float], integral: np.ndarray | None = None, *,
                     distance_mm: float) -> tuple[Keypoints, np.ndarray]:
    if mask is not None and not np.any(mask):
        return Keypoints.empty(), np.zeros((0, 64), np.float32)
    if det == "surf":
        t0 = time.perf_counter()
        sopt = options.surf_options(cam, distance_mm)
        kp, desc = detect_and_describe_surf(img, options=sopt, mask=mask, integral=integral)
        if options.surf_dark_only:
            keep = np.flatnonzero(kp.sign > 0)
            kp, desc = kp.subset(keep), desc[keep]
        timings["detect"] += time.perf_counter() - t0  # detection and description together
        return kp, desc
    t0 = time.perf_counter()
    kp = detect_mser(img, options=options.mser_options(cam), mask=mask)
    if options.mser_nested_share is not None and len(kp):
        kp = kp.subset(np.flatnonzero(~nested_blobs(
            integral if integral is not None else integral_image(img), kp,
            nested_share=options.mser_nested_share)))
    t1 = time.perf_counter()
    timings["detect"] += t1 - t0
    if len(kp) == 0:
        return kp, np.zeros((0, 64), np.float32)
    kp, desc, valid = describe_surf(img, kp, upright=options.surf_upright, integral=integral)
    idx = np.flatnonzero(valid)
    timings["describe"] += time.perf_counter() - t1
    return kp.subset(idx), desc[idx]


# -- per detector ---------------------------------------------------------------------

def _empty_pair(a: str, b: str) -> PairResult:
    z2 = np.zeros((0, 2))
    return PairResult(a, b, np.zeros((0, 2), np.int64), np.zeros(0), z2, z2.copy(),
                      np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int64))


def _tracks(rig: Rig, cams: list[str], kps: dict[str, Keypoints],
            raw: dict[str, np.ndarray], pairs: list[dict], options: SkinOptions):
    """Chain matches into distinct features; multi-view refine the consistent ones."""
    offs, total = {}, 0
    for c in cams:
        offs[c] = total
        total += len(kps[c])
    rows, cols = [], []
    for p in pairs:
        rows.append(offs[p["a"]] + p["indices"][:, 0])
        cols.append(offs[p["b"]] + p["indices"][:, 1])
    C = len(cams)
    empty = Tracks(tuple(cams), np.zeros((0, C), np.int64), np.zeros(0, np.int64),
                   np.zeros(0, bool), np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool))
    if total == 0 or not rows or sum(len(r) for r in rows) == 0:
        return empty, [np.zeros(0, np.int64) for _ in pairs]
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    lab = _components(total, r, c)
    used = np.unique(np.concatenate([r, c]))
    tid = np.full(total, -1, np.int64)
    uniq, inv = np.unique(lab[used], return_inverse=True)
    tid[used] = inv
    T = len(uniq)
    keypoint = np.full((T, C), -1, np.int64)
    count = np.zeros((T, C), np.int64)
    for ci, cam in enumerate(cams):
        nodes = np.arange(offs[cam], offs[cam] + len(kps[cam]))
        t = tid[nodes]
        ok = t >= 0
        np.add.at(count[:, ci], t[ok], 1)
        keypoint[t[ok], ci] = nodes[ok] - offs[cam]
    consistent = np.all(count <= 1, axis=1)
    n_views = np.count_nonzero(count, axis=1)
    track_of_pair = [tid[offs[p["a"]] + p["indices"][:, 0]] for p in pairs]
    # mean of midpoints per chain (fallback position)
    pts = np.zeros((T, 3))
    cnt = np.zeros(T)
    for p, t in zip(pairs, track_of_pair):
        np.add.at(pts, t, p["points"])
        np.add.at(cnt, t, 1)
    pts /= np.maximum(cnt, 1)[:, None]
    rms = np.full(T, np.nan)
    multi = np.flatnonzero(consistent & (n_views >= 3))
    if options.multiview and len(multi):
        px = np.full((C, len(multi), 2), np.nan)
        for ci, cam in enumerate(cams):
            k = keypoint[multi, ci]
            ok = k >= 0
            px[ci, ok] = raw[cam][k[ok]]
        cameras = [rig[cam] for cam in cams]
        X0 = triangulate_dlt(cameras, px)
        ref = refine_points(cameras, px, X0)
        good = np.all(np.isfinite(ref.points), axis=1)
        pts[multi[good]] = ref.points[good]
        rms[multi[good]] = ref.rms_px[good]
    return Tracks(tuple(cams), keypoint, n_views, consistent, pts, rms,
                  np.zeros(T, bool)), track_of_pair


def _check_views(rig: Rig, views: dict[str, View], kps: dict[str, Keypoints],
                 descs: dict[str, np.ndarray], pair_data: list[dict],
                 options: SkinOptions) -> None:
    """Drop the matches the other cameras contradict (``skin.consistency``), in place."""
    mo = options.match
    if mo.third_view_factor is None or len(views) < 3:
        return
    closed = loop_closed([(p["a"], p["b"], p["indices"]) for p in pair_data],
                         {c: len(kps[c]) for c in views})
    s2 = ssd_scale([p["ssd"] for p in pair_data], closed, min_loops=mo.min_loops)
    for p, lc in zip(pair_data, closed):
        a, b = p["a"], p["b"]
        # loop-closed matches are confirmed by a keypoint of a third camera already
        todo = np.flatnonzero(~lc)
        if not len(todo):
            continue
        idx = p["indices"][todo]
        costs = third_view_costs(p["points"][todo], cam_a=rig[a], cam_b=rig[b],
                                 scale_a=kps[a].scale[idx[:, 0]],
                                 scale_b=kps[b].scale[idx[:, 1]],
                                 desc_a=descs[a][idx[:, 0]], desc_b=descs[b][idx[:, 1]],
                                 views=[v for c, v in views.items() if c not in (a, b)],
                                 upright=options.surf_upright)
        keep = lc.copy()
        keep[todo] = consistent_matches(
            costs, p["ssd"][todo],
            max_cost=min(mo.third_view_factor * s2, mo.third_view_max_ssd),
            two_view_max_ssd=min(mo.two_view_factor * s2, mo.two_view_max_ssd))
        for k in ("indices", "ssd", "points", "error"):
            p[k] = p[k][keep]


def _run_detector(det: str, rig: Rig, views: dict[str, View], pairs_used,
                  options: SkinOptions, rng: np.random.Generator,
                  messages: list[str]) -> DetectorResult:
    tm = {s: 0.0 for s in STAGES if s != "preprocess"}
    kps: dict[str, Keypoints] = {}
    descs: dict[str, np.ndarray] = {}
    dist = options.working_distance_mm
    if dist is None:
        dist = working_distance_mm(rig, fallback_mm=0.5 * (options.min_depth_mm
                                                            + options.max_depth_mm))
    for name, v in views.items():
        kps[name], descs[name] = _detect_describe(det, rig[name], v.image, v.mask, options, tm,
                                                  v.integral, distance_mm=dist)
    raw = {}
    t0 = time.perf_counter()
    for name, kp in kps.items():
        raw[name] = rig[name].distort_points(kp.xy) if len(kp) else np.zeros((0, 2))
    tm["triangulate"] += time.perf_counter() - t0
    dmsg = []
    for name, kp in kps.items():
        if len(kp) == 0:
            dmsg.append(f"{det}: no features found in camera {name}")
    # match + triangulate per pair
    pair_data = []
    for a, b in pairs_used:
        t0 = time.perf_counter()
        ka, kb = kps[a], kps[b]
        if len(ka) == 0 or len(kb) == 0:
            m = Matches.empty()
        else:
            rect = pair_rectification(rig[a], rig[b])
            drange = rect.disparity_range(options.min_depth_mm, options.max_depth_mm)
            m = match_rectified(rect.to_rectified(ka.xy, "a"), descs[a],
                                rect.to_rectified(kb.xy, "b"), descs[b],
                                disparity_range_px=drange, options=options.match,
                                sign_a=ka.sign, sign_b=kb.sign)
        t1 = time.perf_counter()
        tm["match"] += t1 - t0
        ia, ib = m.indices[:, 0], m.indices[:, 1]
        if len(m):
            oa, da = _rays_ideal(rig[a], ka.xy[ia])
            ob, db = _rays_ideal(rig[b], kb.xy[ib])
            tri = triangulate_midpoint(oa, da, ob, db)
            ok = tri.valid
            pts, err = tri.points[ok], tri.error_mm[ok]
            idx, ssd = m.indices[ok], m.ssd[ok]
        else:
            pts, err, idx, ssd = np.zeros((0, 3)), np.zeros(0), m.indices, m.ssd
        pair_data.append(dict(a=a, b=b, indices=idx, ssd=ssd, points=pts, error=err))
        tm["triangulate"] += time.perf_counter() - t1
    t0 = time.perf_counter()
    _check_views(rig, views, kps, descs, pair_data, options)
    tm["match"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    tracks, track_of_pair = _tracks(rig, list(views), kps, raw, pair_data, options)
    tm["triangulate"] += time.perf_counter() - t0
    # outlier removal over all pairs
    t0 = time.perf_counter()
    all_pts = (np.concatenate([p["points"] for p in pair_data]) if pair_data
               else np.zeros((0, 3)))
    all_err = (np.concatenate([p["error"] for p in pair_data]) if pair_data else np.zeros(0))
    pre = np.ones(len(all_pts), bool)
    if options.max_triangulation_error_mm is not None:
        pre = all_err <= options.max_triangulation_error_mm
    kind, params, inl_sub = _fit_surface(all_pts[pre], options, rng)
    inlier = np.zeros(len(all_pts), bool)
    inlier[np.flatnonzero(pre)] = inl_sub
    if len(all_pts) and kind is None:
        dmsg.append(f"{det}: {len(all_pts)} matches are too few for the outlier removal "
                    f"(needs {options.min_points}); all rejected")
    elif len(all_pts) and not inlier.any():
        dmsg.append(f"{det}: every match was rejected by the outlier removal")
    tm["msac"] += time.perf_counter() - t0
    # assemble pairs
    results, start = [], 0
    t_inl = np.zeros(len(tracks), bool)
    for p, t in zip(pair_data, track_of_pair):
        n = len(p["indices"])
        inl = inlier[start:start + n]
        start += n
        ia, ib = p["indices"][:, 0], p["indices"][:, 1]
        if len(t):
            t_inl[t[inl]] = True
        results.append(PairResult(p["a"], p["b"], p["indices"], p["ssd"], raw[p["a"]][ia],
                                  raw[p["b"]][ib], p["points"], p["error"], inl, t))
    # area over distinct inlier features (mean of their inlier points, or multi-view point)
    t0 = time.perf_counter()
    area = 0.0
    n_area = int(t_inl.sum())
    if kind is not None and n_area >= 3:
        feat = np.zeros((len(tracks), 3))
        cnt = np.zeros(len(tracks))
        for pr in results:
            if len(pr):
                np.add.at(feat, pr.track[pr.inlier], pr.points[pr.inlier])
                np.add.at(cnt, pr.track[pr.inlier], 1)
        feat = feat[t_inl] / cnt[t_inl, None]
        refined = np.isfinite(tracks.rms_px[t_inl])
        feat[refined] = tracks.points[t_inl][refined]
        base = params if kind == "plane" else fit_plane(feat)
        if base is not None:
            area = skin_area(feat, base, max_edge_mm=options.max_edge_mm)
    tm["area"] += time.perf_counter() - t0
    tracks = replace(tracks, inlier=t_inl)
    n_matches = len(all_pts)
    n_inl = int(inlier.sum())
    messages.extend(dmsg)
    return DetectorResult(
        det, {k: len(v) for k, v in kps.items()}, tuple(results), tracks, kind, params,
        n_matches, n_inl, (1.0 - n_inl / n_matches) if n_matches else float("nan"),
        area, n_area, (n_area / area) if area > 0 else float("nan"), tm, tuple(dmsg))


# -- public -----------------------------------------------------------------------------

def _pairs_used(rig: Rig, present: Iterable[str], options: SkinOptions,
                messages: list[str]) -> list[tuple[str, str]]:
    present = set(present)
    if options.pairs is None:
        pairs = rig.pairs()
    else:
        order = {n: i for i, n in enumerate(rig.names)}
        pairs = []
        for a, b in options.pairs:
            for c in (a, b):
                if c not in order:
                    raise InputError(f"pair {a}|{b}: no camera {c!r} in the rig "
                                     f"(cameras: {', '.join(rig.names)})", field="pairs")
            pairs.append((a, b) if order[a] < order[b] else (b, a))
    used = [(a, b) for a, b in pairs if a in present and b in present]
    for a, b in pairs:
        if (a, b) not in used:
            missing = [c for c in (a, b) if c not in present]
            messages.append(f"pair {a}|{b} skipped: no image from {', '.join(missing)}")
    return used


def process_frame(rig: Rig, images: Mapping[str, np.ndarray], *,
                  options: SkinOptions = SkinOptions(),
                  rois: Mapping[str, Sequence] | None = None,
                  rng: np.random.Generator, frame: int = 0) -> FrameResult:
    """Run the pipeline on one frame: ``images`` maps camera names to raw grey uint8 images.

    ``rois``: camera -> raw-image boxes (``Roi`` or ``[x, y, w, h]``); absent = whole image.
    Cameras without an image are skipped (their pairs too) and named in ``messages``;
    fewer than two cameras give an empty result, not an error. ``InputError`` for an
    image of the wrong size or type or a camera not in the rig.
    """
    if not isinstance(rig, Rig):
        raise ValueError(f"rig: expected a Rig, got {type(rig).__name__}")
    if not isinstance(options, SkinOptions):
        raise ValueError(f"options: expected SkinOptions, got {type(options).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng: expected a numpy.random.Generator")
    messages: list[str] = []
    for name, img in images.items():
        if name not in rig:
            raise InputError(f"image for camera {name!r}, which is not in the rig "
                             f"(cameras: {', '.join(rig.names)})", field=name)
        a = np.asarray(img)
        cam = rig[name]
        if a.dtype != np.uint8 or a.ndim != 2:
            raise InputError(f"expected a grey 8-bit image, got {a.dtype} of shape {a.shape}",
                             field=name)
        if a.shape != (cam.height, cam.width):
            raise InputError(f"image is {a.shape[1]}x{a.shape[0]}, the rig says "
                             f"{cam.width}x{cam.height}", field=name)
    present = [n for n in rig.names if n in images]
    pairs = _pairs_used(rig, present, options, messages)
    needed = sorted({c for p in pairs for c in p}, key=rig.names.index)
    if len(present) < 2:
        messages.append(f"frame {frame}: {len(present)} camera image(s); two are needed "
                        "for triangulation")
    t0 = time.perf_counter()
    views = _prepare_views(rig, images, needed, rois, options, messages)
    timings = {s: 0.0 for s in STAGES}
    timings["preprocess"] = time.perf_counter() - t0
    _wait_for_kernels()
    results = {}
    for det in options.detectors:
        r = _run_detector(det, rig, views, pairs, options, rng, messages)
        results[det] = r
        for k, v in r.timings_s.items():
            timings[k] += v
    return FrameResult(int(frame), results, timings, tuple(messages))


# -- captures ------------------------------------------------------------------------------

def process_capture_frame(capture, frame: int, *, options: SkinOptions = SkinOptions(),
                          rois: Mapping[str, Sequence] | None = None,
                          seed: int = 0) -> FrameResult:
    """``process_frame`` on one frame of an opened capture, its MSAC seeded with
    ``default_rng([seed, frame])``: the unit of work of ``process_capture`` (and of a batch
    run), so results do not depend on which process runs which frame."""
    _load_kernels_in_background(upright=options.surf_upright)
    images = capture.read_frame(frame, workers=_thread_budget())
    return process_frame(capture.rig, images, options=options, rois=rois,
                         rng=np.random.default_rng([seed, frame]), frame=frame)


_KERNELS: dict = {}  # "thread": the thread loading SURF's numba kernels, once per process
_KERNELS_LOCK = threading.Lock()


def _load_kernels_in_background(*, upright: bool) -> None:
    """Start ``features.surf.load_kernels`` on a thread, once per process: numba's start-up
    overlaps the decoding and preprocessing of the first frame (which call no kernel)."""
    with _KERNELS_LOCK:
        if "thread" not in _KERNELS:
            t = threading.Thread(target=_load_kernels_quietly, args=(upright,),
                                 name="opticnav-numba", daemon=True)
            _KERNELS["thread"] = t
            t.start()


def _load_kernels_quietly(upright: bool) -> None:
    try:
        load_kernels(upright=upright)
    except Exception:  # noqa: BLE001 -- a real failure shows at the real call, in place
        pass


def _wait_for_kernels() -> None:
    """Join the loading thread, if one was started: no two threads call numba kernels at
    once (numba's workqueue threading layer does not allow it)."""
    t = _KERNELS.get("thread")
    if t is not None:
        t.join()


_WORKER: dict = {}


def _worker_init(root: str):
    import numba

    from opticnav.capture.reader import open_capture

    numba.set_num_threads(1)
    _WORKER["capture"] = open_capture(root)


def _frame_task(args) -> FrameResult:
    fid, options, rois, seed = args
    return process_capture_frame(_WORKER["capture"], fid, options=options, rois=rois,
                                 seed=seed)


def _check_pairs(rig: Rig, options: SkinOptions, rig_path) -> None:
    """``InputError`` naming the rig file for a pair that cannot be rectified."""
    for a, b in _pairs_used(rig, rig.names, options, []):
        try:
            pair_rectification(rig[a], rig[b])
        except ValueError as e:
            raise InputError(f"camera pair {a}|{b}: {str(e).removeprefix('cam_a, cam_b: ')}",
                             path=rig_path, field=f"cameras[{b}]") from None


def process_capture(capture, *, options: SkinOptions = SkinOptions(),
                    frames: Sequence[int] | None = None, jobs: int = 1, seed: int = 0,
                    use_rois: bool = True,
                    progress: Callable[[int, int], None] | None = None) -> list[FrameResult]:
    """Run ``process_frame`` on the frames of an opened capture (``capture.reader.Capture``).

    ``frames``: frame indices (default all); ``jobs`` > 1 runs frames in a process pool
    (each worker reads its own frames; numba limited to one thread per worker). Each
    frame's MSAC uses ``default_rng([seed, frame])`` so results do not depend on ``jobs``.
    ``progress(done, total)`` is called after each frame.
    """
    if capture.rig is None:
        raise InputError("capture has no rig.yaml: the skin pipeline needs a calibrated rig",
                         path=capture.root)
    fids = list(capture.frame_ids) if frames is None else [int(f) for f in frames]
    missing = [f for f in fids if f not in capture.frame_ids]
    if missing:
        raise InputError(f"no frame(s) {missing[:5]} in the capture (it has "
                         f"{len(capture)} frames)", path=capture.root, field="frames")
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs: expected an integer >= 1, got {jobs!r}")
    _check_pairs(capture.rig, options, capture.root / "rig.yaml")
    rois = dict(capture.rois) if use_rois else None
    out: list[FrameResult] = []
    if jobs == 1 or len(fids) <= 1:
        for i, fid in enumerate(fids):
            out.append(process_capture_frame(capture, fid, options=options, rois=rois,
                                             seed=seed))
            if progress:
                progress(i + 1, len(fids))
        return out
    import concurrent.futures as cf
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                initargs=(str(capture.root),)) as ex:
        tasks = [(fid, options, rois, seed) for fid in fids]
        for i, r in enumerate(ex.map(_frame_task, tasks)):
            out.append(r)
            if progress:
                progress(i + 1, len(fids))
    return out
