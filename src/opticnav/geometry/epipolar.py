"""Epipolar geometry: essential / fundamental matrices, eight-point, MSAC, rectification.

Convention: for a correspondence x_a <-> x_b (homogeneous pixels) ``x_b^T F x_a = 0``
(OpenCV's ``findFundamentalMat(points1=a, points2=b)``), and for normalized
coordinates ``x_b^T E x_a = 0`` with ``E = [t]_x R`` of ``b_from_a``. F relates
*ideal* (undistorted) pixels; raw (distorted) pixels are undistorted with the
camera first.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import cv2
import numpy as np

from opticnav._checks import as_array, as_points
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.robust import MsacOptions, msac

Side = Literal["a", "b"]


def skew(v) -> np.ndarray:
    """Cross-product matrix [v]_x (3, 3): ``skew(v) @ w == cross(v, w)``."""
    v = as_array(v, (3,), "v")
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _normalize_f(F: np.ndarray) -> np.ndarray:
    """Unit Frobenius norm, largest-magnitude entry positive (a canonical scale)."""
    F = F / np.linalg.norm(F)
    i = np.unravel_index(np.argmax(np.abs(F)), F.shape)
    return F if F[i] >= 0 else -F


def essential_from_pose(b_from_a: Rigid3) -> np.ndarray:
    """E = [t]_x R of the relative pose ``b_from_a`` (not normalised; |t| in mm)."""
    if not isinstance(b_from_a, Rigid3):
        raise ValueError("b_from_a: expected a Rigid3")
    return skew(b_from_a.t) @ b_from_a.R


def fundamental_from_cameras(cam_a: Camera, cam_b: Camera) -> np.ndarray:
    """F (3, 3, unit norm) with ``x_b^T F x_a = 0`` for ideal (undistorted) pixels."""
    b_from_a = cam_b.cam_from_world @ cam_a.cam_from_world.inverse()
    E = essential_from_pose(b_from_a)
    return _normalize_f(cam_b.K_inv.T @ E @ cam_a.K_inv)


def _check_pair(pts_a, pts_b) -> tuple[np.ndarray, np.ndarray]:
    a = as_points(pts_a, 2, "pts_a")
    b = as_points(pts_b, 2, "pts_b")
    if a.shape != b.shape:
        raise ValueError(f"pts_b: expected shape {a.shape} like pts_a, got {b.shape}")
    return a, b


def _hartley(p: np.ndarray) -> np.ndarray | None:
    """3x3 similarity moving the centroid to 0 and the mean distance to sqrt(2)."""
    c = p.mean(axis=0)
    d = float(np.mean(np.linalg.norm(p - c, axis=1)))
    if not d > 0:
        return None
    s = np.sqrt(2.0) / d
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def _eight_point(a: np.ndarray, b: np.ndarray, rel_tol: float = 1e-10) -> np.ndarray | None:
    if len(a) < 8 or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return None
    Ta, Tb = _hartley(a), _hartley(b)
    if Ta is None or Tb is None:
        return None
    an = a @ Ta[:2, :2].T + Ta[:2, 2]
    bn = b @ Tb[:2, :2].T + Tb[:2, 2]
    xa, ya, xb, yb = an[:, 0], an[:, 1], bn[:, 0], bn[:, 1]
    one = np.ones_like(xa)
    A = np.stack([xb * xa, xb * ya, xb, yb * xa, yb * ya, yb, xa, ya, one], axis=1)
    if len(A) < 9:
        A = np.vstack([A, np.zeros((9 - len(A), 9))])
    _, S, Vt = np.linalg.svd(A, full_matrices=False)
    if S[7] < rel_tol * S[0]:
        return None  # the correspondences do not determine F
    F = Vt[-1].reshape(3, 3)
    U, s, Vt2 = np.linalg.svd(F)
    F = U @ np.diag([s[0], s[1], 0.0]) @ Vt2  # enforce rank 2
    F = Tb.T @ F @ Ta
    if not np.all(np.isfinite(F)) or np.linalg.norm(F) == 0:
        return None
    return _normalize_f(F)


def eight_point(pts_a, pts_b) -> np.ndarray | None:
    """Normalised eight-point algorithm (Hartley 1997) on (N >= 8, 2) ideal pixels.

    Translates each image's points to their centroid and scales them to a mean
    distance of sqrt(2), solves the homogeneous system by SVD, enforces rank 2 and
    denormalises. Returns F (unit norm) or None for a degenerate configuration.
    """
    a, b = _check_pair(pts_a, pts_b)
    if len(a) < 8:
        raise ValueError(f"pts_a: the eight-point algorithm needs >= 8 points, got {len(a)}")
    return _eight_point(a, b)


def sampson_error(F, pts_a, pts_b) -> np.ndarray:
    """(N,) Sampson (first-order geometric) error in px of each correspondence.

    ``|x_b^T F x_a| / sqrt((F x_a)_1^2 + (F x_a)_2^2 + (F^T x_b)_1^2 + (F^T x_b)_2^2)``:
    the distance of the 4-D correspondence (x_a, y_a, x_b, y_b) to the epipolar
    variety, to first order.
    """
    F = as_array(F, (3, 3), "F")
    a, b = _check_pair(pts_a, pts_b)
    ha = np.concatenate([a, np.ones((len(a), 1))], axis=1)
    hb = np.concatenate([b, np.ones((len(b), 1))], axis=1)
    Fa = ha @ F.T
    Ftb = hb @ F
    num = np.sum(hb * Fa, axis=1)
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(num) / np.sqrt(den)


def epipolar_lines(F, points, *, from_side: Side = "a") -> np.ndarray:
    """Epipolar lines (N, 3) in the *other* image, scaled so (a, b) is a unit normal.

    ``from_side="a"``: points in image a -> lines ``F x_a`` in image b;
    ``"b"``: points in image b -> lines ``F^T x_b`` in image a. ``line @ [u, v, 1]``
    is then the signed distance (px) of a pixel to the line.
    """
    F = as_array(F, (3, 3), "F")
    p = as_points(points, 2, "points")
    if from_side not in ("a", "b"):
        raise ValueError(f"from_side: expected 'a' or 'b', got {from_side!r}")
    h = np.concatenate([p, np.ones((len(p), 1))], axis=1)
    lines = h @ F.T if from_side == "a" else h @ F
    with np.errstate(divide="ignore", invalid="ignore"):
        return lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)


class FundamentalModel:
    """F for ``msac``: data (N, 4) = [x_a, y_a, x_b, y_b] ideal pixels; residual = Sampson px."""

    min_samples = 8

    def fit(self, data: np.ndarray) -> np.ndarray | None:
        return _eight_point(data[:, :2], data[:, 2:])

    def residuals(self, params: np.ndarray, data: np.ndarray) -> np.ndarray:
        return sampson_error(params, data[:, :2], data[:, 2:])


@dataclass(frozen=True, eq=False)
class FundamentalResult:
    """Result of ``estimate_fundamental``; falsy when it failed."""

    F: np.ndarray | None
    inliers: np.ndarray  # (N,) bool
    sampson_px: np.ndarray  # (N,)
    n_iterations: int
    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def estimate_fundamental(pts_a, pts_b, *, threshold_px: float = 1.0, rng: np.random.Generator,
                         max_iterations: int = 2000, confidence: float = 0.999,
                         min_inliers: int | None = None) -> FundamentalResult:
    """Robust F from (N, 2) ideal-pixel matches: eight-point inside MSAC, refit on inliers.

    Inliers have a Sampson error <= ``threshold_px``. Falsy result (F None) for
    fewer than 8 matches or degenerate data.
    """
    a, b = _check_pair(pts_a, pts_b)
    opts = MsacOptions(threshold=threshold_px, max_iterations=max_iterations,
                       confidence=confidence, min_inliers=min_inliers)
    res = msac(FundamentalModel(), np.concatenate([a, b], axis=1), options=opts, rng=rng)
    return FundamentalResult(res.params if res.ok else None, res.inliers, res.residuals,
                             res.n_iterations, res.ok, res.reason)


# -- rectification ------------------------------------------------------------

def _apply_h(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    h = p @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :2] / h[:, 2:3]


@dataclass(frozen=True, eq=False)
class Rectification:
    """A rectified stereo pair: maps between raw image pixels and rectified pixels.

    ``H_a``, ``H_b`` map *ideal* (undistorted) pixels of each camera to rectified
    pixels (homographies); raw pixels are undistorted with ``cam_a`` / ``cam_b``
    first (if a camera is None its pixels are taken as ideal). After rectification
    correspondences share the same row y.

    Calibrated (``rectify_calibrated``): also ``R_a, R_b`` (rect_from_cam
    rotations), ``P_a, P_b`` (3x4 rectified projections, rectified frame of a), ``Q``
    (4x4, OpenCV's disparity-to-depth matrix), and derived ``f_px``,
    ``baseline_mm``, ``disparity_range``, ``triangulate_rectified``.
    """

    kind: Literal["calibrated", "uncalibrated"]
    H_a: np.ndarray
    H_b: np.ndarray
    size: tuple[int, int]  # rectified image (width, height)
    cam_a: Camera | None = None
    cam_b: Camera | None = None
    R_a: np.ndarray | None = None
    R_b: np.ndarray | None = None
    P_a: np.ndarray | None = None
    P_b: np.ndarray | None = None
    Q: np.ndarray | None = None

    def _side(self, side: str) -> tuple[np.ndarray, Camera | None]:
        if side == "a":
            return self.H_a, self.cam_a
        if side == "b":
            return self.H_b, self.cam_b
        raise ValueError(f"side: expected 'a' or 'b', got {side!r}")

    def to_rectified(self, points, side: Side) -> np.ndarray:
        """(N, 2) raw (distorted) pixels of camera ``side`` -> rectified pixels."""
        H, cam = self._side(side)
        p = as_points(points, 2, "points")
        ideal = cam.undistort_points(p) if cam is not None else p
        return _apply_h(H, ideal)

    def from_rectified(self, points, side: Side) -> np.ndarray:
        """(N, 2) rectified pixels -> raw (distorted) pixels of camera ``side`` (exact inverse)."""
        H, cam = self._side(side)
        p = as_points(points, 2, "points")
        ideal = _apply_h(np.linalg.inv(H), p)
        return cam.distort_points(ideal) if cam is not None else ideal

    # -- images ---------------------------------------------------------------
    def _map(self, H: np.ndarray, cam: Camera | None) -> tuple[np.ndarray, np.ndarray]:
        if cam is None:
            K, dist = np.eye(3), np.zeros(5)
        else:
            K, dist = cam.K, cam.dist
        # initUndistortRectifyMap inverts (newK @ R): rectified -> K^-1 H^-1 -> distort -> K.
        return cv2.initUndistortRectifyMap(K, dist, H @ K, np.eye(3), self.size, cv2.CV_32FC1)

    @cached_property
    def _maps(self):
        return self._map(self.H_a, self.cam_a), self._map(self.H_b, self.cam_b)

    def rectify_images(self, img_a, img_b, *,
                       interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
        """Warp the two raw images to the rectified pair (maps computed once, cached)."""
        out = []
        for img, cam, (mx, my), side in ((img_a, self.cam_a, self._maps[0], "a"),
                                         (img_b, self.cam_b, self._maps[1], "b")):
            im = np.asarray(img)
            if cam is not None and im.shape[:2] != (cam.height, cam.width):
                raise ValueError(f"img_{side}: expected shape ({cam.height}, {cam.width}), "
                                 f"got {im.shape[:2]}")
            if im.ndim < 2:
                raise ValueError(f"img_{side}: expected an image, got shape {im.shape}")
            out.append(cv2.remap(im, mx, my, interpolation))
        return out[0], out[1]

    # -- calibrated extras ------------------------------------------------------
    def _need_calibrated(self) -> None:
        if self.kind != "calibrated" or self.P_a is None or self.P_b is None:
            raise ValueError("needs a calibrated rectification (rectify_calibrated)")

    @property
    def f_px(self) -> float:
        """Focal length of the rectified cameras (px)."""
        self._need_calibrated()
        return float(self.P_a[0, 0])

    @property
    def baseline_mm(self) -> float:
        """Signed baseline B (mm): positive when b is to the right of a (disparity > 0)."""
        self._need_calibrated()
        return float(-self.P_b[0, 3] / self.P_b[0, 0])

    @property
    def disparity_offset_px(self) -> float:
        """cx_a - cx_b of the rectified cameras (0 with OpenCV's CALIB_ZERO_DISPARITY)."""
        self._need_calibrated()
        return float(self.P_a[0, 2] - self.P_b[0, 2])

    def disparity_range(self, min_depth_mm: float, max_depth_mm: float) -> tuple[float, float]:
        """(low, high) of the disparity x_a - x_b (rectified px) for depths in the range.

        Depth = Z along the rectified optical axis; ``d = f B / Z + (cx_a - cx_b)``.
        """
        self._need_calibrated()
        if not (0 < min_depth_mm < max_depth_mm):
            raise ValueError(f"min_depth_mm, max_depth_mm: need 0 < min < max, got "
                             f"{min_depth_mm!r}, {max_depth_mm!r}")
        fb = self.f_px * self.baseline_mm
        d1 = fb / min_depth_mm + self.disparity_offset_px
        d2 = fb / max_depth_mm + self.disparity_offset_px
        return (min(d1, d2), max(d1, d2))

    def triangulate_rectified(self, pa, pb) -> np.ndarray:
        """World points (N, 3) mm from rectified pixel matches by the disparity formulas.

        In the rectified frame of a: ``Z = f B / d``, ``X = x_a Z / f``, ``Y = y_a Z / f``
        with d = x_a - x_b - (cx_a - cx_b), x_a, y_a relative to the principal point;
        then mapped back to the world (cam_a's rectified frame -> cam_a -> world).
        NaN where the depth is not positive (zero or wrong-signed disparity).
        """
        self._need_calibrated()
        a, b = _check_pair(pa, pb)
        P = self.P_a
        fx, fy, cx, cy = P[0, 0], P[1, 1], P[0, 2], P[1, 2]
        d = a[:, 0] - b[:, 0] - self.disparity_offset_px
        with np.errstate(divide="ignore", invalid="ignore"):
            Z = fx * self.baseline_mm / d
        Z = np.where(Z > 0, Z, np.nan)
        X = (a[:, 0] - cx) * Z / fx
        Y = (a[:, 1] - cy) * Z / fy
        rect = np.stack([X, Y, Z], axis=1)
        cam_pts = rect @ self.R_a  # R_a: rect_from_cam, so cam = R_a^T rect
        return self.cam_a.cam_from_world.inverse().apply(cam_pts)


def rectify_calibrated(cam_a: Camera, cam_b: Camera, *, alpha: float = 0.0,
                       new_size: tuple[int, int] | None = None) -> Rectification:
    """Calibrated rectification (cv2.stereoRectify, CALIB_ZERO_DISPARITY).

    alpha: OpenCV's free scaling, 0 = only valid pixels visible, 1 = all source pixels
    kept, -1 = OpenCV's default. The image size is cam_a's (``new_size`` for the
    output). Only horizontal pairs are supported (ValueError for a vertical one).
    """
    if not isinstance(cam_a, Camera) or not isinstance(cam_b, Camera):
        raise ValueError("cam_a, cam_b: expected two Camera objects")
    if not (alpha == -1 or 0 <= alpha <= 1):
        raise ValueError(f"alpha: expected -1 or a value in [0, 1], got {alpha!r}")
    b_from_a = cam_b.cam_from_world @ cam_a.cam_from_world.inverse()  # OpenCV's R, T
    size = tuple(int(v) for v in (new_size or cam_a.size))
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        cam_a.K, cam_a.dist, cam_b.K, cam_b.dist, cam_a.size, b_from_a.R,
        b_from_a.t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=float(alpha),
        newImageSize=size)
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise ValueError("cam_a, cam_b: a vertical stereo pair; only horizontal pairs are "
                         "supported")
    H_a = P1[:, :3] @ R1 @ cam_a.K_inv
    H_b = P2[:, :3] @ R2 @ cam_b.K_inv
    return Rectification("calibrated", H_a, H_b, size, cam_a, cam_b, R1, R2, P1, P2, Q)


def rectify_uncalibrated(F, pts_a, pts_b, size: tuple[int, int], *,
                         cam_a: Camera | None = None, cam_b: Camera | None = None,
                         threshold_px: float = 5.0) -> Rectification:
    """Rectification from F alone (cv2.stereoRectifyUncalibrated, Hartley's homographies).

    F relates ideal (undistorted) pixels. ``pts_a``, ``pts_b`` (N >= 8, 2) are matches
    in the *raw* images; if cameras are given they are undistorted with them (and
    the returned Rectification undistorts likewise), otherwise they are used as is.
    ``size`` is the (width, height) of the images. Matches whose algebraic epipolar
    error exceeds ``threshold_px`` are ignored by OpenCV.
    """
    F = as_array(F, (3, 3), "F")
    a, b = _check_pair(pts_a, pts_b)
    if len(a) < 8:
        raise ValueError(f"pts_a: need >= 8 matches, got {len(a)}")
    if cam_a is not None:
        a = cam_a.undistort_points(a)
    if cam_b is not None:
        b = cam_b.undistort_points(b)
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    w, h = (int(v) for v in size)
    ret, H1, H2 = cv2.stereoRectifyUncalibrated(a[ok], b[ok], F, (w, h),
                                                threshold=float(threshold_px))
    if not ret:
        raise ValueError("F, pts_a, pts_b: cv2.stereoRectifyUncalibrated failed (degenerate)")
    return Rectification("uncalibrated", np.asarray(H1, float), np.asarray(H2, float), (w, h),
                         cam_a, cam_b)
