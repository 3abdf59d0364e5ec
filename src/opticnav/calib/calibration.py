"""Zhang calibration of one, two or N cameras from board detections.

Input: per camera, one ``Detection`` (or None) per frame of a calibration
recording (frame i of every camera taken at the same instant). Output: a
``Rig`` whose world frame is the first camera's (R = I, t = 0) and a
``CalibrationReport`` with every diagnostic, serializable to JSON.

Steps, and the measures they use:

1. **Blur rejection** (per camera view, ``opticnav.calib.blur``). The measure is
   the board's *edge width* (``detection.edge_width_px`` =
   ``cv2.estimateChessboardSharpness``: the pixels an edge takes to rise from 10 % to
   90 % between a black and a white cell) over the board's square size in that view
   (px), so that it holds at any image size and board distance. A view is rejected
   when it is blurred relative to the camera's other views
   (``blur_relative_factor`` x their median, above ``blur_floor_frac``); views whose
   edges take more than ``max_edge_width_frac`` of a square are named in a warning and
   kept, unless ``strict_blur``. A whole set is never rejected unless ``strict_blur``.
   Partial ChArUco views (not every corner seen) cannot be measured and are kept
   (NaN in the report).
2. **Near-duplicate rejection** (per frame, greedy in frame order). A frame is a
   near-duplicate of an already kept frame when every camera that sees the board
   in it also saw it in the kept frame, at least half of its corner ids are
   shared, and the median shift of the shared corners is below
   ``duplicate_shift_frac`` x the image diagonal (default 1 %, 22 px at
   1920x1080) in every such camera. Such a frame adds no constraint but weighs
   its pose twice.
3. **Intrinsics** per camera: ``cv2.calibrateCameraExtended`` on a flat board, 5
   coefficients (k1 k2 p1 p2 k3; k3 fixed at 0 with ``fix_k3``); then, with
   ``estimate_warp`` (the default), a bundle adjustment (``calib.bundle``) of the
   intrinsics, the board poses and the board's warp (``calib.warp``: a paraboloid
   with two curvatures, as mrcal's, and, with ``estimate_cockle``, the cockle: one
   height per corner beyond the bowl, with a Gaussian prior of ``cockle_prior_mm``
   against corners of noise ``corner_noise_px``; estimated when every view numbers
   its corners alike, i.e. no detection is ``symmetric``, and each camera keeps at
   least ``cockle_min_views`` views; for a rig of two or more cameras in step 5's
   bundle adjustment only, the mono fits and hold-out errors keeping the bowl).
   Standard deviations of fx fy cx cy k1 k2 p1 p2
   k3, per-view RMS and the image *coverage*: the share of the cells of a
   ``coverage_grid`` (default 8 x 6) grid over the image that contain at least one
   used corner.
4. **Hold-out error** per camera, k-fold over views (``holdout_folds``, default
   5, fewer if there are fewer views): views are dealt into k folds (view i in
   fold i mod k); for each fold the intrinsics (and warp) are fitted on the other
   views, each left-out view's board pose is fitted with ``solvePnP`` under those
   intrinsics, and its corner residuals are kept. ``holdout_rms_px`` is the RMS
   over all left-out corners. It runs only when every training set keeps at
   least ``min_views`` views.
5. **Extrinsics**. Every camera pair sharing at least ``min_views`` kept
   frames: ``cv2.stereoCalibrateExtended`` with fixed intrinsics (on the board
   warped as the cameras' mean estimate). The cameras are chained to the first
   through a maximum spanning tree of the pairs (weighted by shared views). Then a
   bundle adjustment over all board poses, camera extrinsics, the intrinsics
   (``joint_refinement``) and the board's warp (``estimate_warp``). Without
   ``estimate_warp``, two cameras are refined by OpenCV as before: a second
   ``stereoCalibrateExtended`` of intrinsics and extrinsics together
   (``CALIB_USE_INTRINSIC_GUESS | CALIB_USE_EXTRINSIC_GUESS``).
6. **Epipolar error** per pair with the final rig: corners seen by both cameras
   are undistorted to ideal pixels and the symmetric distance (px) of each point
   to the epipolar line of its partner is reported (RMS, median, max).
7. **Triangulation uncertainty** per pair with the reference camera
   (``calib.uncertainty``): the final bundle adjustment's covariance of the two
   cameras' parameters, propagated to the points the pair triangulates in a working
   volume at the board's median distance or ``uncertainty_distance_mm``
   (``PairReport.triangulation_uncertainty``:
   RMS of the 3-D standard deviation, its depth and lateral parts, mm): the bias that
   the calibration's own noise leaves in every tracked point. Board scale and
   non-random errors come on top.

RMS values are the root mean square of the Euclidean corner residual (px), as
OpenCV's calibration functions return them. The report also gives the board's warp
(``board_warp``: curvatures, depth at the outer corners and their sigmas; a warning
above ``warn_warp_mm``; the cockle's heights, RMS, max and sigma, or why it was not
estimated; a warning when its RMS exceeds ``warn_cockle_mm``) and what an error of the
board's scale does to depth (``board_scale``): the scale is not observable, a relative
error s of the square size scales every length the rig measures (depth error s x z), so
the user must measure the print.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from opticnav.calib.blur import BlurDecision, decide_blur
from opticnav.calib.bundle import INTRINSIC_NAMES, bundle_adjust
from opticnav.calib.detection import Detection
from opticnav.calib.report import CalibrationReport, CameraReport, PairReport, plain_json
from opticnav.calib.uncertainty import triangulation_uncertainty
from opticnav.calib.warp import BoardWarp
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3


@dataclass(frozen=True)
class CalibrationOptions:
    """Options of ``calibrate_rig`` (validated)."""

    # blur rejection (``opticnav.calib.blur``): edge width over square size
    blur_relative_factor: float | None = 1.6  # x the camera's median; None disables
    blur_floor_frac: float = 0.15             # never rejected below this
    max_edge_width_frac: float | None = 0.25  # warned above (rejected with strict_blur)
    strict_blur: bool = False
    duplicate_shift_frac: float | None = 0.01  # of the image diagonal; None disables
    min_views: int = 3
    coverage_grid: tuple[int, int] = (8, 6)  # cells across, cells down
    holdout_folds: int = 5                   # 0 disables the hold-out error
    joint_refinement: bool = True
    fix_k3: bool = False
    max_iterations: int = 100
    estimate_warp: bool = True      # the board's out-of-plane warp (calib.warp)
    warn_warp_mm: float = 1.0       # warn when the warp's depth exceeds this
    # the board's cockle (calib.warp: one height per corner beyond the bowl), with
    # estimate_warp, when every corner is identified in every view and the board is seen
    # in at least cockle_min_views views; a Gaussian prior of cockle_prior_mm per height
    # against corners of noise corner_noise_px
    estimate_cockle: bool = True
    cockle_min_views: int = 10
    cockle_prior_mm: float = 0.5
    corner_noise_px: float = 0.1
    warn_cockle_mm: float = 0.25    # warn when the cockle's RMS exceeds this
    # the print's in-plane placement error (calib.warp: a displacement per corner), with
    # the cockle (the same corners), with a Gaussian prior of print_prior_mm per axis
    estimate_print: bool = True
    print_prior_mm: float = 0.1
    warn_print_mm: float = 0.1      # warn when its RMS per axis exceeds this
    # relative uncertainty of the board's scale (printed square / the size given); only
    # reported: a scale error s scales every length the rig measures (depth error s x z)
    board_scale_uncertainty: float = 0.001
    # the distance (mm, along the reference camera's axis) of the working volume where the
    # triangulation uncertainty is reported (calib.uncertainty); None: the board's median
    # distance
    uncertainty_distance_mm: float | None = None

    def __post_init__(self):
        if self.blur_relative_factor is not None and not self.blur_relative_factor >= 1:
            raise ValueError("CalibrationOptions.blur_relative_factor: must be >= 1 or None")
        if not 0 <= self.blur_floor_frac < 1:
            raise ValueError("CalibrationOptions.blur_floor_frac: must be in [0, 1)")
        if self.max_edge_width_frac is not None and not 0 < self.max_edge_width_frac < 1:
            raise ValueError("CalibrationOptions.max_edge_width_frac: in (0, 1) or None")
        if not isinstance(self.strict_blur, bool):
            raise ValueError("CalibrationOptions.strict_blur: must be a bool")
        if self.duplicate_shift_frac is not None and not 0 <= self.duplicate_shift_frac < 1:
            raise ValueError("CalibrationOptions.duplicate_shift_frac: must be in [0, 1) or None")
        if int(self.min_views) != self.min_views or self.min_views < 3:
            raise ValueError("CalibrationOptions.min_views: must be an integer >= 3")
        g = tuple(self.coverage_grid)
        if len(g) != 2 or any(int(v) != v or v < 1 for v in g):
            raise ValueError("CalibrationOptions.coverage_grid: two positive integers")
        object.__setattr__(self, "coverage_grid", (int(g[0]), int(g[1])))
        if int(self.holdout_folds) != self.holdout_folds or self.holdout_folds < 0 \
                or self.holdout_folds == 1:
            raise ValueError("CalibrationOptions.holdout_folds: 0 (off) or an integer >= 2")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError("CalibrationOptions.max_iterations: must be a positive integer")
        if not isinstance(self.estimate_warp, bool):
            raise ValueError("CalibrationOptions.estimate_warp: must be a bool")
        if not self.warn_warp_mm > 0:
            raise ValueError("CalibrationOptions.warn_warp_mm: must be > 0")
        if not isinstance(self.estimate_cockle, bool):
            raise ValueError("CalibrationOptions.estimate_cockle: must be a bool")
        if int(self.cockle_min_views) != self.cockle_min_views or self.cockle_min_views < 3:
            raise ValueError("CalibrationOptions.cockle_min_views: an integer >= 3")
        if not isinstance(self.estimate_print, bool):
            raise ValueError("CalibrationOptions.estimate_print: must be a bool")
        if not 0 <= self.board_scale_uncertainty < 0.1:
            raise ValueError("CalibrationOptions.board_scale_uncertainty: in [0, 0.1)")
        u = self.uncertainty_distance_mm
        if u is not None and not (np.isfinite(u) and u > 0):
            raise ValueError("CalibrationOptions.uncertainty_distance_mm: > 0 or None, got "
                             f"{u!r}")
        for name in ("cockle_prior_mm", "corner_noise_px", "warn_cockle_mm", "print_prior_mm",
                     "warn_print_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"CalibrationOptions.{name}: must be > 0, got {v!r}")

    @property
    def cockle_prior_px_per_mm(self) -> float:
        """Weight of the cockle's prior in the bundle adjustment (``calib.bundle``)."""
        return self.corner_noise_px / self.cockle_prior_mm

    @property
    def print_prior_px_per_mm(self) -> float:
        """Weight of the print error's prior in the bundle adjustment (``calib.bundle``)."""
        return self.corner_noise_px / self.print_prior_mm


# -- small helpers ------------------------------------------------------------

def _f32(a, d):
    return np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 1, d)


def coverage_share(points_px: Sequence[np.ndarray], size: tuple[int, int],
                   grid: tuple[int, int] = (8, 6)) -> float:
    """Share of the ``grid`` (cells across, cells down) cells holding at least one point."""
    w, h = size
    gx, gy = grid
    hit = np.zeros((gy, gx), dtype=bool)
    for p in points_px:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        ix = np.floor((p[:, 0] + 0.5) / w * gx).astype(int)
        iy = np.floor((p[:, 1] + 0.5) / h * gy).astype(int)
        ok = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gy)
        hit[iy[ok], ix[ok]] = True
    return float(hit.mean())


def _xfit_share(dets: Sequence[Detection]) -> float | None:
    """Share of the corners of ``dets`` refined by the X-junction fit; None if never used."""
    used = [(d.xfit_share, len(d)) for d in dets if np.isfinite(d.xfit_share)]
    if not used:
        return None
    return float(sum(s * n for s, n in used) / sum(n for _, n in used))


def _rms(res: np.ndarray) -> float:
    """RMS of Euclidean residual lengths; res is (N, 2)."""
    res = np.asarray(res).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(res * res, axis=1)))) if len(res) else float("nan")


def _project(obj, rvec, tvec, K, dist):
    p, _ = cv2.projectPoints(np.ascontiguousarray(obj, dtype=np.float64).reshape(-1, 1, 3),
                             np.asarray(rvec, dtype=np.float64).reshape(3, 1),
                             np.asarray(tvec, dtype=np.float64).reshape(3, 1), K, dist)
    return p.reshape(-1, 2)


def _mono_flags(options: CalibrationOptions) -> int:
    return cv2.CALIB_FIX_K3 if options.fix_k3 else 0


def _criteria(options: CalibrationOptions):
    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, int(options.max_iterations), 1e-12)


@dataclass
class _Mono:
    K: np.ndarray
    dist: np.ndarray
    rms: float
    std: np.ndarray
    per_view: np.ndarray
    warp: BoardWarp | None  # the board's warp fitted with the intrinsics (None: flat)


def calibrate_intrinsics(dets: Sequence[Detection], size: tuple[int, int],
                         options: CalibrationOptions = CalibrationOptions(), *,
                         warp: BoardWarp | None = None) -> _Mono:
    """``cv2.calibrateCameraExtended`` on the given views (k1 k2 p1 p2 k3, flat board);
    with ``warp`` (the frame of the board's warp model) and ``options.estimate_warp``,
    then a bundle adjustment of the intrinsics, board poses and warp (``calib.bundle``),
    and of the cockle when ``warp`` carries its corners (``cockle_warp``)."""
    obj = [_f32(d.object_points, 3) for d in dets]
    img = [_f32(d.image_points, 2) for d in dets]
    rms, K, dist, rv, tv, std_i, _std_e, pve = cv2.calibrateCameraExtended(
        obj, img, tuple(size), None, None, flags=_mono_flags(options),
        criteria=_criteria(options))
    m = _Mono(np.asarray(K, np.float64), np.asarray(dist, np.float64).ravel()[:5], float(rms),
              np.asarray(std_i).ravel()[:9], np.asarray(pve).ravel(), None)
    if warp is None or not options.estimate_warp:
        return m
    cam = Camera("mono", *size, m.K, m.dist)
    starts = {i: Rigid3.from_rodrigues(np.ravel(r), np.ravel(t)) for i, (r, t) in
              enumerate(zip(rv, tv))}
    b = bundle_adjust([cam], [list(dets)], warp=warp, refine_intrinsics=True,
                      estimate_warp=True, fix_k3=options.fix_k3,
                      max_iterations=options.max_iterations, world_from_board=starts,
                      estimate_cockle=warp.has_cockle,
                      cockle_prior_px_per_mm=options.cockle_prior_px_per_mm,
                      estimate_print=warp.has_print,
                      print_prior_px_per_mm=options.print_prior_px_per_mm)
    c = b.cameras[0]
    return _Mono(c.K, c.dist, b.rms_px, b.intrinsics_std[0],
                 np.array([b.per_view_rms_px[0][i] for i in range(len(dets))]), b.warp)


def cockle_warp(warp: BoardWarp, dets: Sequence[Detection], n_views: int,
                options: CalibrationOptions) -> tuple[BoardWarp, str | None]:
    """``warp`` with a (zero) cockle over every corner of ``dets`` when it can be
    estimated (and, with ``estimate_print``, the print's zero in-plane displacements),
    else ``warp`` and the reason why not."""
    if not options.estimate_cockle:
        return warp, "not estimated (estimate_cockle off)"
    if any(d.symmetric for d in dets):
        return warp, ("not estimated: the board's corners cannot be told apart under a "
                      "180-degree turn (a chessboard whose square counts are both even or "
                      "both odd, or whose colours could not be read)")
    if n_views < options.cockle_min_views:
        return warp, (f"not estimated: {n_views} views, at least {options.cockle_min_views} "
                      "needed")
    xy = np.unique(np.round(np.concatenate([d.object_points[:, :2] for d in dets]), 4),
                   axis=0)
    w = warp.with_cockle(xy, np.zeros(len(xy)))
    if w.cockle_basis().shape[1] == 0:
        return warp, "not estimated: too few corners"
    if options.estimate_print:
        w = w.with_print(np.zeros((len(xy), 2)))
    return w, None


def _board_points(d: Detection, warp: BoardWarp | None) -> np.ndarray:
    return d.object_points if warp is None else warp.apply(d.object_points)


def holdout_error(dets: Sequence[Detection], size: tuple[int, int],
                  options: CalibrationOptions, *,
                  warp: BoardWarp | None = None) -> tuple[float | None, int]:
    """k-fold hold-out RMS (px) and the number of folds (0 if not run); see module doc."""
    n = len(dets)
    k = min(options.holdout_folds, n)
    if k < 2 or n - math.ceil(n / k) < options.min_views:
        return None, 0
    res = []
    for fold in range(k):
        test = [d for i, d in enumerate(dets) if i % k == fold]
        train = [d for i, d in enumerate(dets) if i % k != fold]
        m = calibrate_intrinsics(train, size, options, warp=warp)
        for d in test:
            obj = _board_points(d, m.warp)
            ok, rv, tv = cv2.solvePnP(_f32(obj, 3), _f32(d.image_points, 2),
                                      m.K, m.dist, flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                continue
            res.append(_project(obj, rv, tv, m.K, m.dist) - d.image_points)
    if not res:
        return None, 0
    return _rms(np.concatenate(res)), k


def _common(a: Detection, b: Detection):
    ids, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    return ids, ia, ib


def stereo_pair(da: Sequence[Detection], db: Sequence[Detection], ma: _Mono, mb: _Mono,
                size: tuple[int, int], options: CalibrationOptions, *, joint: bool = False,
                guess: tuple[np.ndarray, np.ndarray] | None = None,
                warp: BoardWarp | None = None):
    """``cv2.stereoCalibrateExtended`` on views seen by both cameras (common corner ids).

    Returns (rms, R, T, Ka, dista, Kb, distb) with ``x_b = R x_a + T``. ``warp``: the
    board's warp applied to the object points (None: flat).
    """
    obj, ia_, ib_ = [], [], []
    for a, b in zip(da, db):
        _, ia, ib = _common(a, b)
        obj.append(_f32(_board_points(a, warp)[ia], 3))
        ia_.append(_f32(a.image_points[ia], 2))
        ib_.append(_f32(b.image_points[ib], 2))
    if joint:
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | _mono_flags(options)
    else:
        flags = cv2.CALIB_FIX_INTRINSIC
    R0 = T0 = None
    if guess is not None:
        flags |= cv2.CALIB_USE_EXTRINSIC_GUESS
        R0, T0 = np.asarray(guess[0], np.float64), np.asarray(guess[1], np.float64).reshape(3, 1)
    out = cv2.stereoCalibrateExtended(
        obj, ia_, ib_, ma.K.copy(), ma.dist.copy(), mb.K.copy(), mb.dist.copy(), tuple(size),
        R0, T0, flags=flags, criteria=_criteria(options))
    rms, Ka, dista, Kb, distb, R, T = out[:7]
    return (float(rms), np.asarray(R, np.float64), np.asarray(T, np.float64).ravel(),
            np.asarray(Ka, np.float64), np.asarray(dista, np.float64).ravel()[:5],
            np.asarray(Kb, np.float64), np.asarray(distb, np.float64).ravel()[:5])


def epipolar_errors(ca: Camera, cb: Camera, da: Sequence[Detection],
                    db: Sequence[Detection]) -> np.ndarray:
    """Symmetric point-to-epipolar-line distances (px) on undistorted corners."""
    T = cb.cam_from_world @ ca.cam_from_world.inverse()
    t = T.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(cb.K).T @ tx @ T.R @ np.linalg.inv(ca.K)
    pa, pb = [], []
    for a, b in zip(da, db):
        _, ia, ib = _common(a, b)
        pa.append(a.image_points[ia])
        pb.append(b.image_points[ib])
    if not pa or not sum(len(p) for p in pa):
        return np.zeros(0)
    ha = np.concatenate([ca.undistort_points(np.concatenate(pa)), np.ones((sum(map(len, pa)), 1))],
                        axis=1)
    hb = np.concatenate([cb.undistort_points(np.concatenate(pb)), np.ones((len(ha), 1))], axis=1)
    lb = ha @ F.T   # epipolar lines in b
    la = hb @ F     # epipolar lines in a
    db_ = np.abs(np.sum(lb * hb, axis=1)) / np.hypot(lb[:, 0], lb[:, 1])
    da_ = np.abs(np.sum(la * ha, axis=1)) / np.hypot(la[:, 0], la[:, 1])
    e = 0.5 * (da_ + db_)
    return e[np.isfinite(e)]


# -- the pipeline -------------------------------------------------------------

def _reject_duplicates(kept_views: list[list[Detection | None]], sizes, frac: float | None):
    """Frame indices that are near-duplicates of an earlier kept frame."""
    n_frames = len(kept_views[0])
    dup = set()
    if frac is None:
        return dup
    diag = [math.hypot(*s) for s in sizes]
    kept: list[int] = []
    for f in range(n_frames):
        cams_f = [c for c in range(len(kept_views)) if kept_views[c][f] is not None]
        if not cams_f:
            continue
        for g in kept:
            if not all(kept_views[c][g] is not None for c in cams_f):
                continue
            same = True
            for c in cams_f:
                a, b = kept_views[c][f], kept_views[c][g]
                _, ia, ib = _common(a, b)
                if len(ia) < 0.5 * len(a):
                    same = False
                    break
                shift = np.median(np.linalg.norm(a.image_points[ia] - b.image_points[ib],
                                                 axis=1))
                if shift >= frac * diag[c]:
                    same = False
                    break
            if same:
                dup.add(f)
                break
        else:
            kept.append(f)
    return dup


def harmonize_order(raw: list[list[Detection | None]]) -> int:
    """Make chessboard corner orders agree across the cameras of each frame (in place).

    A chessboard's grid maps onto itself under a 180-degree turn, so the detector
    may number the corners from opposite ends in two cameras. Cameras of a rig
    have similar roll, so the first-to-last corner direction should agree with the
    first camera that sees the board; a view whose direction points the other way
    (negative dot product) is reversed. Returns the number of views reversed.
    """
    n = 0
    for f in range(len(raw[0])):
        ref = None
        for c in range(len(raw)):
            d = raw[c][f]
            if d is None or not d.symmetric:
                continue
            v = d.image_points[-1] - d.image_points[0]
            if ref is None:
                ref = v
            elif float(v @ ref) < 0:
                raw[c][f] = d.reversed()
                n += 1
    return n


def _blur_list(bd: BlurDecision, fid) -> str:
    if not bd.rejected:
        return ""
    return " (views " + ", ".join(str(fid[f]) for f in sorted(bd.rejected)) + ")"


def _rot_deg(R) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def calibrate_rig(views: Mapping[str, Sequence[Detection | None]], *,
                  board: dict | None = None,
                  frame_ids: Sequence | None = None,
                  options: CalibrationOptions = CalibrationOptions()
                  ) -> tuple[Rig, CalibrationReport]:
    """Calibrate the cameras of ``views`` (name -> one Detection or None per frame).

    The first camera is the world frame. ``InputError`` (naming the camera) when a
    camera never sees the board, has fewer than ``min_views`` usable views, or
    shares too few views with the others to be placed in the rig.
    """
    names = list(views)
    if not names:
        raise InputError("no cameras given")
    n_frames = {len(views[c]) for c in names}
    if len(n_frames) != 1:
        counts = ", ".join(f"{c}: {len(views[c])}" for c in names)
        raise InputError(f"cameras have different numbers of frames ({counts})")
    F = n_frames.pop()
    fid = list(range(F)) if frame_ids is None else list(frame_ids)
    if len(fid) != F:
        raise ValueError("frame_ids: one id per frame expected")
    raw = [list(views[c]) for c in names]
    harmonize_order(raw)

    # image sizes and blur
    sizes, blur, blur_dec = [], [], []
    kept = []
    for ci, c in enumerate(names):
        ds = [d for d in raw[ci] if d is not None]
        if not ds:
            raise InputError(f"board not found in any of the {F} images of camera '{c}'",
                             field=c)
        s = {d.image_size for d in ds}
        if len(s) != 1:
            raise InputError(f"camera '{c}': images of different sizes {sorted(s)}", field=c)
        sizes.append(s.pop())
        bd = decide_blur(raw[ci], camera=c, frame_ids=fid,
                         relative_factor=options.blur_relative_factor,
                         floor_frac=options.blur_floor_frac,
                         max_frac=options.max_edge_width_frac, strict=options.strict_blur,
                         min_views=options.min_views)
        blur_dec.append(bd)
        blur.append(set(bd.rejected))
        kept.append([None if f in bd.rejected else d for f, d in enumerate(raw[ci])])
    dup = _reject_duplicates(kept, sizes, options.duplicate_shift_frac)
    for ci in range(len(names)):
        kept[ci] = [None if f in dup else d for f, d in enumerate(kept[ci])]

    # the frame of the board's warp model: the bounding box of every corner detected
    flat = BoardWarp.flat_for([d.object_points for row in raw for d in row if d is not None])
    warp0 = flat if options.estimate_warp else None
    cockle_note = None
    if warp0 is not None:
        n_kept = min(sum(d is not None for d in row) for row in kept)
        warp0, cockle_note = cockle_warp(warp0, [d for row in kept for d in row
                                                 if d is not None], n_kept, options)
    # a rig's cameras get the cockle in the final bundle adjustment only (their mono fits
    # and hold-out errors keep the bowl: the cockle doubled a stereo calibration's time)
    warp_mono = warp0 if len(names) == 1 or warp0 is None else flat

    # intrinsics
    monos, creports = [], []
    for ci, c in enumerate(names):
        idx = [f for f in range(F) if kept[ci][f] is not None]
        n_det = sum(d is not None for d in raw[ci])
        n_dup = sum(raw[ci][f] is not None and f not in blur[ci] for f in dup)
        if len(idx) < options.min_views:
            raise InputError(
                f"camera '{c}': only {len(idx)} usable views, at least {options.min_views} "
                f"needed (board found in {n_det} of {F} images; rejected {len(blur[ci])} as "
                f"blurred{_blur_list(blur_dec[ci], fid)} and {n_dup} as near-duplicates)",
                field=c)
        dets = [kept[ci][f] for f in idx]
        m = calibrate_intrinsics(dets, sizes[ci], options, warp=warp_mono)
        ho, k = (holdout_error(dets, sizes[ci], options, warp=warp_mono) if options.holdout_folds
                 else (None, 0))
        monos.append(m)
        creports.append(CameraReport(
            name=c, width=sizes[ci][0], height=sizes[ci][1], n_frames=F, n_detected=n_det,
            n_rejected_blur=len(blur[ci]), n_rejected_duplicate=n_dup, n_used=len(idx),
            rms_px=m.rms, holdout_rms_px=ho, holdout_folds=k,
            coverage=coverage_share([d.image_points for d in dets], sizes[ci],
                                    options.coverage_grid),
            K=m.K.tolist(), dist=m.dist.tolist(),
            std=dict(zip(INTRINSIC_NAMES, m.std.tolist())),
            per_view_rms_px={str(fid[f]): float(e) for f, e in zip(idx, m.per_view)},
            edge_width_px={str(fid[f]): float(d.sharpness_px)
                           for f, d in enumerate(raw[ci]) if d is not None},
            edge_width_frac={str(fid[f]): v for f, v in blur_dec[ci].edge_width_frac.items()},
            blur_limit_frac=blur_dec[ci].limit_frac,
            blurred_kept=[fid[f] for f in blur_dec[ci].blurred_kept],
            rejected_blur=[fid[f] for f in sorted(blur[ci])],
            rejected_duplicate=[fid[f] for f in sorted(dup) if raw[ci][f] is not None
                                and f not in blur[ci]],
            xfit_share=_xfit_share(dets)))

    cams = [Camera(c, *sizes[ci], monos[ci].K, monos[ci].dist) for ci, c in enumerate(names)]
    warnings = [w for bd in blur_dec for w in bd.warnings]
    for r in creports:
        if r.coverage < 0.5:
            warnings.append(f"camera '{r.name}': corners cover only {100 * r.coverage:.0f} % of "
                            f"the image ({options.coverage_grid[0]}x{options.coverage_grid[1]} "
                            "grid); distortion is poorly constrained near the edges")
        if r.xfit_share is not None and r.xfit_share < 0.9:
            warnings.append(f"camera '{r.name}': the X-junction fit was refused for "
                            f"{100 * (1 - r.xfit_share):.0f} % of the corners (their detector "
                            "corners were kept): blurred, low-contrast or saturated board?")
        if r.holdout_rms_px is not None and r.holdout_rms_px > 2 * r.rms_px + 0.1:
            warnings.append(f"camera '{r.name}': hold-out RMS {r.holdout_rms_px:.3f} px is much "
                            f"larger than the fit RMS {r.rms_px:.3f} px (over-fitting: add views)")

    N = len(names)
    pairs_fixed = {}
    method = "calibrateCameraExtended"
    warp = None  # the final board warp (None: flat, not estimated)
    warp_std = ((float("nan"), float("nan")), float("nan"))
    cockle_std = print_std = float("nan")
    if warp0 is not None:
        ks = np.array([[m.warp.kx_mm, m.warp.ky_mm] for m in monos])
        warp = warp0.with_curvatures(*ks.mean(axis=0))
        if warp0.has_cockle:
            warp = warp.with_cockle(warp0.cockle_xy_mm,
                                    np.mean([m.warp.cockle_z(np.column_stack(
                                        [warp0.cockle_xy_mm, np.zeros(len(warp0.cockle_xy_mm))]))
                                        for m in monos], axis=0))
        if warp0.has_print:
            corners = np.column_stack([warp0.cockle_xy_mm, np.zeros(len(warp0.cockle_xy_mm))])
            warp = warp.with_print(np.mean([m.warp.print_dxy(corners) for m in monos], axis=0))
        method += " + bundle adjustment of intrinsics, board poses and board warp"
    rms_rig = creports[0].rms_px if N == 1 else None
    bundle = None  # the rig's final bundle adjustment (its parameters' covariance)
    if N >= 2:
        for i in range(N):
            for j in range(i + 1, N):
                fr = [f for f in range(F) if kept[i][f] is not None and kept[j][f] is not None
                      and len(_common(kept[i][f], kept[j][f])[0]) >= 4]
                if len(fr) < options.min_views:
                    pairs_fixed[(i, j)] = (fr, None)
                    continue
                size = sizes[i]
                r = stereo_pair([kept[i][f] for f in fr], [kept[j][f] for f in fr],
                                monos[i], monos[j], size, options, warp=warp)
                pairs_fixed[(i, j)] = (fr, r)
        # maximum spanning tree from camera 0
        placed = {0: Rigid3.identity()}
        while len(placed) < N:
            best = None
            for (i, j), (fr, r) in pairs_fixed.items():
                if r is None or (i in placed) == (j in placed):
                    continue
                if best is None or len(fr) > best[0]:
                    best = (len(fr), i, j, r)
            if best is None:
                missing = [names[k] for k in range(N) if k not in placed]
                counts = ", ".join(f"{names[i]}-{names[j]}: {len(fr)}"
                                   for (i, j), (fr, _) in pairs_fixed.items())
                raise InputError(
                    f"camera(s) {missing} share fewer than {options.min_views} usable views "
                    f"with the placed cameras, cannot chain them into the rig (shared views: "
                    f"{counts})", field=missing[0])
            _, i, j, r = best
            j_from_i = Rigid3(r[1], r[2])
            if i in placed:
                placed[j] = j_from_i @ placed[i]
            else:
                placed[i] = j_from_i.inverse() @ placed[j]
        cams = [c.with_pose(placed[k]) for k, c in enumerate(cams)]
        if N == 2 and not options.estimate_warp:
            fr, r = pairs_fixed[(0, 1)]
            method = "stereoCalibrateExtended (fixed intrinsics)"
            rms_rig = r[0]
            if options.joint_refinement:
                rj = stereo_pair([kept[0][f] for f in fr], [kept[1][f] for f in fr],
                                 monos[0], monos[1], sizes[0], options, joint=True,
                                 guess=(r[1], r[2]))
                rms_rig = rj[0]
                cams = [Camera(names[0], *sizes[0], rj[3], rj[4]),
                        Camera(names[1], *sizes[1], rj[5], rj[6], Rigid3(rj[1], rj[2]))]
                method += " + joint refinement of intrinsics and extrinsics"
        else:
            b = bundle_adjust(cams, kept, warp=warp or flat,
                refine_intrinsics=options.joint_refinement,
                estimate_warp=options.estimate_warp, fix_k3=options.fix_k3,
                max_iterations=options.max_iterations,
                estimate_cockle=warp is not None and warp.has_cockle,
                cockle_prior_px_per_mm=options.cockle_prior_px_per_mm,
                estimate_print=warp is not None and warp.has_print,
                print_prior_px_per_mm=options.print_prior_px_per_mm)
            cams, rms_rig, bundle = list(b.cameras), b.rms_px, b
            if options.estimate_warp:
                warp, warp_std = b.warp, (b.warp_std_mm, b.depth_std_mm)
                cockle_std, print_std = b.cockle_std_mm, b.print_std_mm
            if options.joint_refinement:
                for k in range(N):
                    creports[k].std_final = dict(zip(INTRINSIC_NAMES,
                                                     b.intrinsics_std[k].tolist()))
            method = ("pairwise stereoCalibrateExtended (fixed intrinsics), chained; bundle "
                      "adjustment of board poses, extrinsics"
                      + (" and intrinsics" if options.joint_refinement else "")
                      + (" and board warp" if options.estimate_warp else ""))
        for k, c in enumerate(cams):
            creports[k].K_final = c.K.tolist()
            creports[k].dist_final = c.dist.tolist()

    rig = Rig(tuple(cams))
    preports = []
    for (i, j), (fr, r) in pairs_fixed.items():
        a, b = cams[i], cams[j]
        T = rig.b_from_a(a.name, b.name)
        da = [kept[i][f] for f in fr]
        db = [kept[j][f] for f in fr]
        e = epipolar_errors(a, b, da, db) if fr else np.zeros(0)
        rms_final = None
        if r is not None and fr:
            rms_final = _pair_rms(a, b, da, db, warp)
        preports.append(PairReport(
            a=a.name, b=b.name, n_views=len(fr), rms_fixed_px=None if r is None else r[0],
            rms_final_px=rms_final, baseline_mm=rig.baseline_mm(a.name, b.name),
            rotation_deg=_rot_deg(T.R), b_from_a_R=T.R.tolist(), b_from_a_t_mm=T.t.tolist(),
            epipolar_rms_px=float(np.sqrt(np.mean(e * e))) if len(e) else None,
            epipolar_median_px=float(np.median(e)) if len(e) else None,
            epipolar_max_px=float(e.max()) if len(e) else None, n_epipolar_points=len(e)))
    used = sum(any(kept[c][f] is not None for c in range(N)) for f in range(F))
    board_warp = None
    if warp is not None:
        board_warp = {**warp.to_json(), "kx_std_mm": warp_std[0][0],
                      "ky_std_mm": warp_std[0][1], "depth_std_mm": warp_std[1]}
        if warp.has_cockle:
            board_warp["cockle_std_mm"] = cockle_std
        if warp.has_print:
            board_warp["print_std_mm"] = print_std
        else:
            board_warp["cockle"] = cockle_note
        if abs(warp.depth_mm) > options.warn_warp_mm:
            warnings.append(f"the board is warped by {warp.depth_mm:+.2f} mm at its outer "
                            f"corners (modelled and estimated; above {options.warn_warp_mm} "
                            "mm): mount the print on a flat rigid plate (glass, aluminium)")
        if warp.cockle_rms_mm > options.warn_cockle_mm:
            warnings.append(f"the board's surface waves by {warp.cockle_rms_mm:.2f} mm RMS "
                            f"(max {warp.cockle_max_mm:.2f} mm) beyond its bowl (the cockle, "
                            f"modelled and estimated; above {options.warn_cockle_mm} mm): "
                            "mount the print on a flat rigid plate (glass, aluminium)")
        if warp.print_rms_mm > options.warn_print_mm:
            warnings.append(f"the board's corners are {warp.print_rms_mm:.3f} mm RMS per axis "
                            f"(max {warp.print_max_mm:.3f} mm) off a regular grid in its plane "
                            "(the print's placement error, modelled and estimated; above "
                            f"{options.warn_print_mm} mm): print on a better printer or use a "
                            "professionally made board")
    z = _board_distance_mm(cams[0], [d for d in kept[0] if d is not None], warp)
    for p in preports:
        given = options.uncertainty_distance_mm
        p.triangulation_uncertainty = _pair_uncertainty(bundle, rig, p.a, p.b,
                                                        z if given is None else given)
        if p.triangulation_uncertainty is not None:
            p.triangulation_uncertainty["distance_from"] = (
                "the board's median distance" if given is None else "uncertainty_distance_mm")
    report = CalibrationReport(
        board=board or {}, options=plain_json(asdict(options)), n_frames=F, n_frames_used=used,
        reference_camera=names[0], method=method, rms_px=rms_rig, cameras=creports,
        pairs=preports, warnings=warnings, board_warp=board_warp,
        board_scale=board_scale_effect(options.board_scale_uncertainty, z))
    return rig, report


SCALE_NOTE = ("A relative error s of the board's scale (the printed square size over the size "
              "given) scales every length the calibrated rig measures, positions, baseline "
              "and depth alike: a depth error of s x z at distance z (0.1 % is 0.6 mm at "
              "600 mm). No residual shows it. Measure the printed squares (over the whole "
              "grid, with a steel rule or calipers) and give the measured size.")


def board_scale_effect(relative_uncertainty: float, board_distance_mm: float) -> dict:
    """What a board-scale error does to depth (mm), for the report."""
    u = float(relative_uncertainty)
    return {"relative_uncertainty": u, "depth_error_mm_per_m": 1000.0 * u,
            "median_board_distance_mm": board_distance_mm,
            "depth_error_mm_at_board_distance": u * board_distance_mm,
            "note": SCALE_NOTE}


def _pair_uncertainty(bundle, rig: Rig, a: str, b: str, distance_mm: float) -> dict | None:
    """``calib.uncertainty.triangulation_uncertainty`` of the pair (a, b) at the board's
    median distance, from the final bundle adjustment's covariance; None without one, for
    a pair without the reference camera, or with a singular covariance."""
    if (bundle is None or bundle.camera_covariance is None or a != rig.names[0]
            or not np.isfinite(distance_mm)):
        return None
    rows = [k for k, (c, _) in enumerate(bundle.camera_parameters) if c in (a, b)]
    cov = bundle.camera_covariance[np.ix_(rows, rows)]
    if not np.all(np.isfinite(cov)):
        return None
    return triangulation_uncertainty(
        [rig[a], rig[b]], cov, [bundle.camera_parameters[k] for k in rows],
        distance_mm=distance_mm)


def _board_distance_mm(cam: Camera, dets: Sequence[Detection], warp: BoardWarp | None) -> float:
    """Median distance (mm) of the board's corners' centroid from ``cam`` over its views."""
    z = []
    for d in dets:
        obj = _board_points(d, warp)
        ok, rv, tv = cv2.solvePnP(_f32(obj, 3), _f32(d.image_points, 2), cam.K, cam.dist)
        if ok:
            R = cv2.Rodrigues(rv)[0]
            z.append(float(np.linalg.norm(R @ obj.mean(axis=0) + tv.ravel())))
    return float(np.median(z)) if z else float("nan")


def _pair_rms(a: Camera, b: Camera, da, db, warp: BoardWarp | None = None) -> float:
    """Stereo RMS of the final rig on a pair's shared views: each board pose is fitted
    to both cameras at once (rigid rig), intrinsics, extrinsics and warp held fixed."""
    b_from_a = b.cam_from_world @ a.cam_from_world.inverse()
    res = []
    for x, y in zip(da, db):
        _, ia, ib = _common(x, y)
        obj = _board_points(x, warp)[ia]
        ok, rv, tv = cv2.solvePnP(_f32(obj, 3), _f32(x.image_points[ia], 2), a.K, a.dist)

        def fun(p, obj=obj, x=x, y=y, ia=ia, ib=ib):
            ra = _project(obj, p[:3], p[3:], a.K, a.dist) - x.image_points[ia]
            rvb, tvb = cv2.composeRT(p[:3], p[3:], b_from_a.rvec, b_from_a.t)[:2]
            rb = _project(obj, rvb, tvb, b.K, b.dist) - y.image_points[ib]
            return np.concatenate([ra.ravel(), rb.ravel()])

        sol = least_squares(fun, np.concatenate([rv.ravel(), tv.ravel()]), method="lm")
        res.append(sol.fun.reshape(-1, 2))
    return _rms(np.concatenate(res))
