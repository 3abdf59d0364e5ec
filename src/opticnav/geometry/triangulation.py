"""Triangulation: two-ray midpoint, N-view DLT, reprojection refinement, covariance.

Frames: everything in the world (rig) frame, mm; pixels are raw (distorted)
image pixels in OpenCV's convention unless a name says otherwise. Missing
observations are NaN pixels. Nothing here raises on degenerate geometry: results
carry flags and NaN where a value is undefined.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from opticnav._checks import as_points
from opticnav.geometry.camera import Camera

DEFAULT_MIN_ANGLE_RAD = 1e-6


@dataclass(frozen=True, eq=False)
class MidpointResult:
    """Per-point result of the two-ray midpoint triangulation (N points).

    points: (N, 3) midpoint of the shortest segment between the rays (mm), NaN
        when the rays are parallel or an input is NaN.
    error_mm: (N,) length of that segment (for parallel rays: the distance between
        the lines; NaN for NaN input).
    s_a, s_b: (N,) ray parameters (mm along the unit directions) of the segment's
        ends; negative = behind the ray's origin.
    angle_rad: (N,) angle between the two rays, in [0, pi].
    parallel: (N,) the angle is below ``min_angle_rad`` (depth undefined).
    behind: (N,) ``s_a < 0`` or ``s_b < 0``: the point lies behind a camera.
    valid: (N,) finite, not parallel, not behind.
    """

    points: np.ndarray
    error_mm: np.ndarray
    s_a: np.ndarray
    s_b: np.ndarray
    angle_rad: np.ndarray
    parallel: np.ndarray
    behind: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def triangulate_midpoint(origins_a, dirs_a, origins_b, dirs_b, *,
                         min_angle_rad: float = DEFAULT_MIN_ANGLE_RAD) -> MidpointResult:
    """Midpoint of the shortest segment between rays ``o_a + s d_a`` and ``o_b + t d_b``.

    All inputs (N, 3); directions need not be unit (they are normalised, so the
    ray parameters are in mm). ``min_angle_rad`` (default 1e-6 rad) is the angle
    below which rays count as parallel: the depth is then numerically undefined
    (for a 123 mm baseline, 1e-6 rad is a point ~120 km away). Pass a larger value
    (e.g. 1e-3) to reject geometrically weak pairs.
    """
    oa = as_points(origins_a, 3, "origins_a")
    da = as_points(dirs_a, 3, "dirs_a")
    n = len(oa)
    ob = as_points(origins_b, 3, "origins_b")
    db = as_points(dirs_b, 3, "dirs_b")
    for name, arr in (("dirs_a", da), ("origins_b", ob), ("dirs_b", db)):
        if len(arr) != n:
            raise ValueError(f"{name}: expected shape ({n}, 3) like origins_a, got {arr.shape}")
    if not min_angle_rad >= 0:
        raise ValueError(f"min_angle_rad: must be >= 0, got {min_angle_rad!r}")
    with np.errstate(divide="ignore", invalid="ignore"):
        da = da / np.linalg.norm(da, axis=1, keepdims=True)
        db = db / np.linalg.norm(db, axis=1, keepdims=True)
        cross = np.cross(da, db)
        sin2 = np.sum(cross * cross, axis=1)  # |d_a x d_b|^2, accurate for small angles
        b = np.sum(da * db, axis=1)
        angle = np.arctan2(np.sqrt(sin2), b)
        w = ob - oa
        # Solve [1 -b; b -1] [s; t] = [d_a.w; d_b.w] (Cramer, determinant -sin^2).
        dw_a = np.sum(da * w, axis=1)
        dw_b = np.sum(db * w, axis=1)
        s = (dw_a - b * dw_b) / sin2
        t = (b * dw_a - dw_b) / sin2
        pa = oa + s[:, None] * da
        pb = ob + t[:, None] * db
        points = 0.5 * (pa + pb)
        err = np.linalg.norm(pa - pb, axis=1)
        parallel = angle < min_angle_rad
        # distance between (nearly) parallel lines: the component of w across d_a
        line_dist = np.linalg.norm(w - dw_a[:, None] * da, axis=1)
    err = np.where(parallel, line_dist, err)
    s = np.where(parallel, np.nan, s)
    t = np.where(parallel, np.nan, t)
    points[parallel] = np.nan
    behind = (s < 0) | (t < 0)
    valid = np.all(np.isfinite(points), axis=1) & ~parallel & ~behind
    return MidpointResult(points, err, s, t, angle, parallel, behind, valid)


def triangulate_pair(cam_a: Camera, cam_b: Camera, px_a, px_b, *,
                     min_angle_rad: float = DEFAULT_MIN_ANGLE_RAD) -> MidpointResult:
    """Midpoint triangulation of (N, 2) raw (distorted) pixel matches of two cameras."""
    pa = as_points(px_a, 2, "px_a")
    pb = as_points(px_b, 2, "px_b")
    if pa.shape != pb.shape:
        raise ValueError(f"px_b: expected shape {pa.shape} like px_a, got {pb.shape}")
    oa, da = cam_a.rays(pa)
    ob, db = cam_b.rays(pb)
    return triangulate_midpoint(oa, da, ob, db, min_angle_rad=min_angle_rad)


# -- N views ------------------------------------------------------------------

def _check_views(cameras: Sequence[Camera], pixels) -> np.ndarray:
    """Return pixels as (C, N, 2) float64."""
    cams = list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise ValueError("cameras: expected a non-empty sequence of Camera")
    if isinstance(pixels, np.ndarray):
        arr = np.asarray(pixels, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[2] != 2:
            raise ValueError(f"pixels: expected shape (C, N, 2), got {arr.shape}")
        views = list(arr)
    else:
        views = [as_points(p, 2, f"pixels[{i}]") for i, p in enumerate(pixels)]
    if len(views) != len(cams):
        raise ValueError(f"pixels: expected one (N, 2) array per camera ({len(cams)}), "
                         f"got {len(views)}")
    n = len(views[0])
    for i, v in enumerate(views):
        if v.shape != (n, 2):
            raise ValueError(f"pixels[{i}]: expected shape ({n}, 2), got {v.shape}")
    return np.ascontiguousarray(np.stack(views)) if views else np.zeros((0, n, 2))


def triangulate_dlt(cameras: Sequence[Camera], pixels_per_camera) -> np.ndarray:
    """Linear N-view triangulation (homogeneous DLT, SVD) of raw pixels.

    cameras: C cameras; pixels_per_camera: C arrays (N, 2) of raw (distorted)
    pixels, or one (C, N, 2) array; NaN rows are missing observations. Pixels
    are undistorted to ideal normalized coordinates first. Returns (N, 3) world
    points (mm); NaN where fewer than two cameras observed the point or the
    solution is at infinity. Vectorized (one batched SVD).
    """
    px = _check_views(cameras, pixels_per_camera)
    C, N = px.shape[0], px.shape[1]
    out = np.full((N, 3), np.nan)
    if N == 0:
        return out
    # Work relative to the mean camera centre, scaled by the camera spread, to keep the
    # homogeneous system balanced: X = centre + spread * X'.
    centres = np.array([c.center_world for c in cameras])
    centre = centres.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((centres - centre) ** 2, axis=1))))
    spread = spread if spread > 1e-9 else 1.0
    A = np.zeros((N, 2 * C, 4))
    obs = np.zeros((C, N), bool)
    for i, cam in enumerate(cameras):
        xy = cam.normalize(px[i])
        ok = np.all(np.isfinite(xy), axis=1)
        obs[i] = ok
        R = cam.cam_from_world.R
        t = (cam.cam_from_world.t + R @ centre) / spread
        P = np.concatenate([R, t[:, None]], axis=1)  # normalized camera, centred world
        x = np.where(ok, xy[:, 0], 0.0)[:, None]
        y = np.where(ok, xy[:, 1], 0.0)[:, None]
        r1 = x * P[2] - P[0]
        r2 = y * P[2] - P[1]
        r1[~ok] = 0.0
        r2[~ok] = 0.0
        A[:, 2 * i] = r1
        A[:, 2 * i + 1] = r2
    # Row normalisation (each row ~ unit) before the SVD.
    with np.errstate(invalid="ignore", divide="ignore"):
        norms = np.linalg.norm(A, axis=2, keepdims=True)
        A = np.where(norms > 0, A / np.where(norms > 0, norms, 1.0), 0.0)
    n_views = obs.sum(axis=0)
    use = n_views >= 2
    if not np.any(use):
        return out
    _, S, Vt = np.linalg.svd(A[use])
    X = Vt[:, -1, :]
    w = X[:, 3]
    scale = np.linalg.norm(X[:, :3], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = spread * X[:, :3] / w[:, None] + centre
    bad = ~(np.abs(w) > 1e-12 * scale) | ~(S[:, 2] > 1e-12 * S[:, 0])
    p[bad] = np.nan
    out[use] = p
    return out


# -- projection Jacobian ------------------------------------------------------

def projection_jacobian(camera: Camera, points_world) -> tuple[np.ndarray, np.ndarray]:
    """Raw (distorted) pixels (N, 2) of world points and d(pixel)/d(point) (N, 2, 3), per mm.

    Analytic, including the distortion model. NaN behind the camera.
    """
    X = as_points(points_world, 3, "points_world")
    R = camera.cam_from_world.R
    pc = X @ R.T + camera.cam_from_world.t
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(z > 0, 1.0 / z, np.nan)
    x = pc[:, 0] * iz
    y = pc[:, 1] * iz
    k1, k2, p1, p2, k3 = camera.dist
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    Jd = np.empty((len(X), 2, 2))
    Jd[:, 0, 0] = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    Jd[:, 0, 1] = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    Jd[:, 1, 0] = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    Jd[:, 1, 1] = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    Jn = np.zeros((len(X), 2, 3))
    Jn[:, 0, 0] = iz
    Jn[:, 1, 1] = iz
    Jn[:, 0, 2] = -x * iz
    Jn[:, 1, 2] = -y * iz
    K2 = camera.K[:2, :2]
    J = K2 @ Jd @ Jn @ R
    K = camera.K
    px = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)
    return px, J


def _residuals_and_jacobians(cameras, px, obs, X):
    """Residual (N, 2C) and Jacobian (N, 2C, 3), zero where not observed."""
    C, N = obs.shape
    r = np.zeros((N, 2 * C))
    J = np.zeros((N, 2 * C, 3))
    for i, cam in enumerate(cameras):
        proj, Ji = projection_jacobian(cam, X)
        ri = proj - px[i]
        m = obs[i]
        r[:, 2 * i:2 * i + 2] = np.where(m[:, None], ri, 0.0)
        J[:, 2 * i:2 * i + 2] = np.where(m[:, None, None], Ji, 0.0)
        # an observed point that projects behind the camera: infinite cost
        behind = m & ~np.all(np.isfinite(proj), axis=1)
        r[behind, 2 * i:2 * i + 2] = np.inf
    return r, J


@dataclass(frozen=True, eq=False)
class RefineResult:
    """Refined points (N, 3) mm; ``rms_px`` = sqrt(mean over observing cameras of the
    squared reprojection distance) (N,); ``n_views`` (N,); ``converged`` (N,)."""

    points: np.ndarray
    rms_px: np.ndarray
    n_views: np.ndarray
    converged: np.ndarray


def refine_points(cameras: Sequence[Camera], pixels, points0, *, max_iterations: int = 30,
                  tol_mm: float = 1e-10) -> RefineResult:
    """Minimise the reprojection error of each point (Levenberg-Marquardt, vectorized).

    pixels: C arrays (N, 2) of raw pixels (NaN = not observed) or (C, N, 2);
    points0: (N, 3) starting points (e.g. ``triangulate_dlt``). Points with fewer
    than two observations or a NaN start come back NaN.
    """
    px = _check_views(cameras, pixels)
    N = px.shape[1]
    X = as_points(points0, 3, "points0").copy()
    if len(X) != N:
        raise ValueError(f"points0: expected shape ({N}, 3) like the pixels, got {X.shape}")
    obs = np.all(np.isfinite(px), axis=2)
    n_views = obs.sum(axis=0)
    live = (n_views >= 2) & np.all(np.isfinite(X), axis=1)
    X[~live] = np.nan
    lam = np.full(N, 1e-3)
    converged = np.zeros(N, bool)
    r, J = _residuals_and_jacobians(cameras, px, obs, X)
    cost = np.sum(r * r, axis=1)
    active = live & np.isfinite(cost)
    for _ in range(max_iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Ja, ra = J[idx], r[idx]
        H = np.einsum("nki,nkj->nij", Ja, Ja)
        g = np.einsum("nki,nk->ni", Ja, ra)
        Hd = H + lam[idx, None, None] * (np.eye(3) * np.diagonal(H, axis1=1, axis2=2)[:, None, :]
                                         + 1e-12 * np.eye(3))
        try:
            step = -np.linalg.solve(Hd, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            step = -np.stack([np.linalg.lstsq(h, gg, rcond=None)[0] for h, gg in zip(Hd, g)])
        Xn = X[idx] + step
        obs_i = obs[:, idx]
        rn, Jn = _residuals_and_jacobians(cameras, px[:, idx], obs_i, Xn)
        cn = np.sum(rn * rn, axis=1)
        better = cn <= cost[idx]
        acc = idx[better]
        X[acc] = Xn[better]
        r[acc] = rn[better]
        J[acc] = Jn[better]
        cost[acc] = cn[better]
        lam[acc] = np.maximum(lam[acc] / 10, 1e-12)
        lam[idx[~better]] *= 10
        small = np.linalg.norm(step, axis=1) <= tol_mm * (1 + np.linalg.norm(X[idx], axis=1))
        done = (better & small) | (lam[idx] > 1e10)
        converged[idx[better & small]] = True
        active[idx[done]] = False
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(cost / np.maximum(n_views, 1))
    rms[~live] = np.nan
    return RefineResult(X, rms, n_views, converged | (live & (cost == 0)))


def triangulate_points(cameras: Sequence[Camera], pixels) -> RefineResult:
    """DLT then reprojection refinement: the maximum-likelihood point for Gaussian pixel noise."""
    px = _check_views(cameras, pixels)
    return refine_points(cameras, px, triangulate_dlt(cameras, px))


# -- covariance ---------------------------------------------------------------

def point_covariance(cameras: Sequence[Camera], pixels_or_points, *, sigma_px: float,
                     observed=None) -> np.ndarray:
    """First-order covariance (N, 3, 3) mm^2 of triangulated points.

    Propagates isotropic, independent pixel noise of standard deviation ``sigma_px``
    through the maximum-likelihood triangulation: ``sigma^2 (J^T J)^-1`` with J the
    stacked projection Jacobians (with distortion) of the observing cameras.

    pixels_or_points: either (N, 3) world points (then ``observed`` is an optional
    (C, N) bool mask of the cameras that see each point, default all), or C arrays
    (N, 2) / one (C, N, 2) array of raw pixels (NaN = missing), which are first
    triangulated (``triangulate_points``) to get the linearisation point. NaN where
    the point is undetermined (fewer than two views, or singular J^T J).
    """
    if not (np.isfinite(sigma_px) and sigma_px > 0):
        raise ValueError(f"sigma_px: must be finite and > 0, got {sigma_px!r}")
    cams = list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise ValueError("cameras: expected a non-empty sequence of Camera")
    arr = pixels_or_points if isinstance(pixels_or_points, np.ndarray) else None
    if arr is not None and arr.ndim == 2:
        X = as_points(arr, 3, "pixels_or_points")
        if observed is None:
            obs = np.ones((len(cams), len(X)), bool)
        else:
            obs = np.asarray(observed, dtype=bool)
            if obs.shape != (len(cams), len(X)):
                raise ValueError(f"observed: expected shape ({len(cams)}, {len(X)}), "
                                 f"got {obs.shape}")
    else:
        px = _check_views(cams, pixels_or_points)
        X = triangulate_points(cams, px).points
        obs = np.all(np.isfinite(px), axis=2)
        if observed is not None:
            raise ValueError("observed: only with points; pixels carry their own (NaN) mask")
    N = len(X)
    H = np.zeros((N, 3, 3))
    for i, cam in enumerate(cams):
        proj, J = projection_jacobian(cam, X)
        m = obs[i] & np.all(np.isfinite(proj), axis=1)
        J = np.where(m[:, None, None], J, 0.0)
        H += np.einsum("nki,nkj->nij", J, J)
    cov = np.full((N, 3, 3), np.nan)
    n_obs = obs.sum(axis=0)
    ok = (n_obs >= 2) & np.all(np.isfinite(H), axis=(1, 2))
    if np.any(ok):
        Hk = H[ok]
        cond_ok = np.linalg.cond(Hk) < 1e14
        inv = np.full_like(Hk, np.nan)
        if np.any(cond_ok):
            inv[cond_ok] = np.linalg.inv(Hk[cond_ok])
        cov[ok] = sigma_px**2 * inv
    return cov
