"""Non-linear refinement of one rigid object's pose from its points seen in cameras.

``refine_pose``: exact object points (a marker's model), unweighted reprojection error.
``refine_pose_weighted``: uncertain object points (each with a covariance, e.g.
triangulated skin features), each point's residual whitened by its covariance; returns the
pose's covariance too (``point_covariance_under_pose`` propagates it to a target point).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from opticnav._checks import as_array
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import project_to_rotation, skew_rows
from opticnav.geometry.triangulation import projection_jacobian

#: (camera, object points (N, 3) mm in the object frame, observed raw pixels (N, 2))
Observation = tuple[Camera, np.ndarray, np.ndarray]


def refine_pose(observations: Sequence[Observation], world_from_object: Rigid3, *,
                max_iterations: int = 20, step_tol_rad: float = 1e-8,
                step_tol_mm: float = 1e-6, cost_rtol: float = 1e-12,
                ) -> tuple[Rigid3, float]:
    """Levenberg-Marquardt on the 6 pose parameters (rotation by left perturbation).

    Minimises the reprojection error (distortion included) of every observed object
    point in its camera. Stops when a step is below ``step_tol_rad`` and ``step_tol_mm``
    or the cost falls by less than ``cost_rtol`` relatively. Returns the pose and the RMS
    reprojection error per point (px).
    """
    if not observations:
        raise ValueError("observations: at least one (camera, points, pixels) needed")
    obs = [(cam, as_array(X, (None, 3), "points"), as_array(px, (len(X), 2), "pixels"))
           for cam, X, px in observations]
    n = sum(len(X) for _, X, _ in obs)
    R, t = world_from_object.R.copy(), world_from_object.t.copy()

    def residual_jac(R, t):
        rs, Js = [], []
        for cam, X, px in obs:
            RX = X @ R.T
            proj, J = projection_jacobian(cam, RX + t)
            rs.append(proj - px)
            Jw = -np.einsum("nij,njk->nik", J, skew_rows(RX))  # left perturbation
            Js.append(np.concatenate([Jw, J], axis=2))
        return np.concatenate(rs).reshape(-1), np.concatenate(Js).reshape(-1, 6)

    r, J = residual_jac(R, t)
    cost = float(r @ r) if np.all(np.isfinite(r)) else np.inf
    lam = 1e-4
    for _ in range(int(max_iterations)):
        if not np.isfinite(cost):
            break
        H = J.T @ J
        g = J.T @ r
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        except np.linalg.LinAlgError:
            break
        dR, _ = cv2.Rodrigues(step[:3].reshape(3, 1))
        Rn, tn = project_to_rotation(dR @ R), t + step[3:]
        rn, Jn = residual_jac(Rn, tn)
        cn = float(rn @ rn) if np.all(np.isfinite(rn)) else np.inf
        if cn <= cost:
            small = (np.linalg.norm(step[:3]) < step_tol_rad
                     and np.linalg.norm(step[3:]) < step_tol_mm) \
                or cost - cn <= cost_rtol * max(cost, 1e-30)
            R, t, r, J, cost = Rn, tn, rn, Jn, cn
            lam = max(lam / 10, 1e-12)
            if small:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    return Rigid3(R, t), float(np.sqrt(cost / max(n, 1)))


# -- covariance-weighted pose from multi-camera observations of uncertain points ------------

@dataclass(frozen=True, eq=False)
class WeightedPose:
    """Result of ``refine_pose_weighted`` (falsy when it failed).

    world_from_object: the pose; covariance (6, 6): first-order covariance of the pose
    parameters (left rotation perturbation w in rad, then the translation in mm, as
    ``x -> exp(w) R x + t + dt``); chi2 (N,): each point's squared whitened residual
    (NaN where unused); dof (N,): 2 x its number of observations; cost: the sum of chi2
    over the used points.
    """

    world_from_object: Rigid3 | None
    covariance: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    cost: float
    ok: bool

    def __bool__(self) -> bool:
        return self.ok


def _whitened(cameras, X, px, obs, point_cov, sigma_px, R, t):
    """Whitened residuals (N, 2C) and Jacobians (N, 2C, 6) at pose (R, t)."""
    N, C = len(X), len(cameras)
    xr = X @ R.T
    x = xr + t
    r = np.zeros((N, 2 * C))
    Jx = np.zeros((N, 2 * C, 3))
    for i, cam in enumerate(cameras):
        proj, J = projection_jacobian(cam, x)
        m = obs[i] & np.all(np.isfinite(proj), axis=1)
        r[m, 2 * i:2 * i + 2] = proj[m] - px[i, m]
        Jx[m, 2 * i:2 * i + 2] = J[m]
    # covariance of the stacked residual: pixel noise + the point's own uncertainty
    S = np.einsum("ij,njk,lk->nil", R, point_cov, R)
    Cr = sigma_px**2 * np.eye(2 * C) + np.einsum("nai,nij,nbj->nab", Jx, S, Jx)
    L = np.linalg.cholesky(Cr)
    Jp = np.concatenate([-np.einsum("nai,nij->naj", Jx, skew_rows(xr)), Jx], axis=2)
    z = np.linalg.solve(L, r[:, :, None])[:, :, 0]
    A = np.linalg.solve(L, Jp)
    return z, A


def refine_pose_weighted(cameras: Sequence[Camera], points, pixels, world_from_object: Rigid3,
                         *, sigma_px: float, point_covariance=None, use=None,
                         max_iterations: int = 15, step_tol_rad: float = 1e-10,
                         step_tol_mm: float = 1e-8) -> WeightedPose:
    """Maximum-likelihood pose of uncertain points seen in several cameras (LM, 6 params).

    cameras: C cameras; points (N, 3) mm in the object frame; pixels (C, N, 2) raw
    (distorted) observations, NaN = not seen; ``point_covariance`` (N, 3, 3) mm^2 of the
    points in the object frame (None = exact points); ``use`` (N,) bool: points taken into
    the cost (default all with an observation).

    Each point's stacked residual (its predicted minus observed pixels in the cameras that
    saw it) is whitened by its first-order covariance ``sigma_px^2 I + J R S R^T J^T``
    (J its projection Jacobians, S its covariance): points seen once count, points
    triangulated poorly in depth count less along their depth. The covariance of the pose
    is the inverse of the whitened normal matrix at the solution (not scaled by the
    residual). Falsy when there are fewer than 3 used points or the normal matrix is
    singular.
    """
    cams = list(cameras)
    X = as_array(points, (None, 3), "points")
    N, C = len(X), len(cams)
    px = np.asarray(pixels, np.float64)
    if px.shape != (C, N, 2):
        raise ValueError(f"pixels: expected shape ({C}, {N}, 2), got {px.shape}")
    if not (np.isfinite(sigma_px) and sigma_px > 0):
        raise ValueError(f"sigma_px: must be finite and > 0, got {sigma_px!r}")
    S = (np.zeros((N, 3, 3)) if point_covariance is None
         else as_array(point_covariance, (N, 3, 3), "point_covariance"))
    obs = np.all(np.isfinite(px), axis=2)
    u = obs.any(axis=0) if use is None else (np.asarray(use, bool).reshape(N) & obs.any(axis=0))
    idx = np.flatnonzero(u)
    dof = 2.0 * obs.sum(axis=0)
    nan6 = np.full((6, 6), np.nan)
    if len(idx) < 3:
        return WeightedPose(None, nan6, np.full(N, np.nan), dof, np.inf, False)
    Xu, pxu, obsu, Su = X[idx], px[:, idx], obs[:, idx], S[idx]
    R, t = world_from_object.R.copy(), world_from_object.t.copy()
    z, A = _whitened(cams, Xu, pxu, obsu, Su, sigma_px, R, t)
    cost = float(np.sum(z * z))
    lam = 1e-6
    for _ in range(int(max_iterations)):
        H = np.einsum("nai,naj->ij", A, A)
        g = np.einsum("nai,na->i", A, z)
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
        except np.linalg.LinAlgError:
            break
        Rn = project_to_rotation(cv2.Rodrigues(step[:3].reshape(3, 1))[0] @ R)
        tn = t + step[3:]
        zn, An = _whitened(cams, Xu, pxu, obsu, Su, sigma_px, Rn, tn)
        cn = float(np.sum(zn * zn))
        if np.isfinite(cn) and cn <= cost:
            R, t, z, A, cost = Rn, tn, zn, An, cn
            lam = max(lam / 10, 1e-12)
            if np.linalg.norm(step[:3]) < step_tol_rad and np.linalg.norm(step[3:]) < step_tol_mm:
                break
        else:
            lam *= 10
            if lam > 1e6:
                break
    H = np.einsum("nai,naj->ij", A, A)
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e15:
        return WeightedPose(None, nan6, np.full(N, np.nan), dof, np.inf, False)
    chi2 = np.full(N, np.nan)
    chi2[idx] = np.sum(z * z, axis=1)
    return WeightedPose(Rigid3(R, t), np.linalg.inv(H), chi2, dof, cost, True)


def point_covariance_under_pose(pose: Rigid3, covariance, point) -> np.ndarray:
    """(3, 3) mm^2 covariance of ``pose.apply(point)`` for a pose of covariance (6, 6)
    (``WeightedPose.covariance``'s parametrisation); ``point`` (3,) in the object frame."""
    p = as_array(point, (3,), "point")
    cov = as_array(covariance, (6, 6), "covariance")
    xr = pose.R @ p
    J = np.concatenate([-skew_rows(xr[None])[0], np.eye(3)], axis=1)
    return J @ cov @ J.T
