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

    def residual_jac(R, t):
        rs, Js = [], []
        for cam, X, px in obs:
            RX = X @ R.T
            proj, J = projection_jacobian(cam, RX + t)
            rs.append(proj - px)
            Jw = -np.einsum("nij,njk->nik", J, skew_rows(RX))  # left perturbation
            Js.append(np.concatenate([Jw, J], axis=2))
        return np.concatenate(rs).reshape(-1), np.concatenate(Js).reshape(-1, 6)

    pose, _, cost = levenberg_marquardt_pose(
        lambda R, t, _extra: residual_jac(R, t), world_from_object, np.zeros(0),
        max_iterations=max_iterations, step_tol_rad=step_tol_rad, step_tol_mm=step_tol_mm,
        cost_rtol=cost_rtol)
    return pose, float(np.sqrt(cost / max(n, 1)))


def levenberg_marquardt_pose(residual_jac, world_from_object: Rigid3, extra0: np.ndarray, *,
                             max_iterations: int = 20, step_tol_rad: float = 1e-8,
                             step_tol_mm: float = 1e-6, cost_rtol: float = 1e-12,
                             ) -> tuple[Rigid3, np.ndarray, float]:
    """The Levenberg-Marquardt loop of ``refine_pose``, for a pose and ``extra`` parameters.

    ``residual_jac(R, t, extra)`` returns the residuals (M,) and their Jacobian (M, 6 + K):
    by a left rotation perturbation (3), the translation (3, mm) and the K extras. Returns
    the pose, the extras and the final sum of squares.
    """
    R, t = world_from_object.R.copy(), world_from_object.t.copy()
    extra = np.asarray(extra0, dtype=np.float64).copy()
    r, J = residual_jac(R, t, extra)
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
        Rn, tn, en = project_to_rotation(dR @ R), t + step[3:6], extra + step[6:]
        rn, Jn = residual_jac(Rn, tn, en)
        cn = float(rn @ rn) if np.all(np.isfinite(rn)) else np.inf
        tiny = (np.linalg.norm(step[:3]) < step_tol_rad
                and np.linalg.norm(step[3:6]) < step_tol_mm)
        if cn <= cost:
            small = tiny or cost - cn <= cost_rtol * max(cost, 1e-30)
            R, t, extra, r, J, cost = Rn, tn, en, rn, Jn, cn
            lam = max(lam / 10, 1e-12)
            if small:
                break
        else:
            lam *= 10
            if tiny or lam > 1e8:  # no step, not even a tiny one, lowers the cost
                break
    return Rigid3(R, t), extra, cost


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


def _reduced(cameras, X, px, obs, info_ref, sigma_px, R, t):
    """Per point, at pose (R, t): chi2 (N,), and the reduced normal-equation terms M (N, 3, 3),
    m (N, 3) in the 3-D space of the moved point, and B (N, 3, 6) its pose Jacobian.

    With J the stacked projection Jacobians, r the residuals and S the point's covariance,
    C = s^2 I + J S J^T is the residual's covariance; by the Woodbury identity
    J^T C^-1 J = (G - G P^-1 G) / s^2, J^T C^-1 r = (h - G P^-1 h) / s^2 and
    r^T C^-1 r = (r.r - h^T P^-1 h) / s^2, with G = J^T J, h = J^T r and
    P = s^2 S^-1 + G: 3 x 3 algebra per point, whatever the number of cameras.
    """
    N = len(X)
    xr = X @ R.T
    x = xr + t
    G = np.zeros((N, 3, 3))
    h = np.zeros((N, 3))
    rr = np.zeros(N)
    for i, cam in enumerate(cameras):
        proj, J = projection_jacobian(cam, x)
        m = obs[i] & np.all(np.isfinite(proj), axis=1)
        if not m.any():
            continue
        Jm = J[m]
        r = proj[m] - px[i, m]
        G[m] += np.einsum("nai,naj->nij", Jm, Jm)
        h[m] += np.einsum("nai,na->ni", Jm, r)
        rr[m] += np.sum(r * r, axis=1)
    s2 = sigma_px ** 2
    S_inv = np.einsum("ij,njk,lk->nil", R, info_ref, R)  # (R S R^T)^-1 = R S^-1 R^T
    P_inv = np.linalg.inv(s2 * S_inv + G)
    GP = np.einsum("nij,njk->nik", G, P_inv)
    M = (G - np.einsum("nij,njk->nik", GP, G)) / s2
    mvec = (h - np.einsum("nij,nj->ni", GP, h)) / s2
    chi2 = (rr - np.einsum("ni,nij,nj->n", h, P_inv, h)) / s2
    B = np.concatenate([-skew_rows(xr), np.broadcast_to(np.eye(3), (N, 3, 3))], axis=2)
    return chi2, M, mvec, B


def refine_pose_weighted(cameras: Sequence[Camera], points, pixels, world_from_object: Rigid3,
                         *, sigma_px: float, point_covariance=None, use=None,
                         max_iterations: int = 15, step_tol_rad: float = 1e-9,
                         step_tol_mm: float = 1e-6, cost_rtol: float = 1e-9) -> WeightedPose:
    """Maximum-likelihood pose of uncertain points seen in several cameras (LM, 6 params).

    cameras: C cameras; points (N, 3) mm in the object frame; pixels (C, N, 2) raw
    (distorted) observations, NaN = not seen; ``point_covariance`` (N, 3, 3) mm^2 of the
    points in the object frame, positive definite (None = exact points: a tiny 1e-12 mm^2
    is used); ``use`` (N,) bool: points taken into the cost (default all with an
    observation).

    Each point's stacked residual (its predicted minus observed pixels in the cameras that
    saw it) is whitened by its first-order covariance ``sigma_px^2 I + J R S R^T J^T``
    (J its projection Jacobians, S its covariance): points seen once count, points
    triangulated poorly in depth count less along their depth. The covariance of the pose
    is the inverse of the whitened normal matrix at the solution (not scaled by the
    residual). ``chi2`` is given for every observed point (used or not), at the final pose.
    Stops when a step is below both step tolerances or the cost falls by less than
    ``cost_rtol`` relatively.
    Falsy when there are fewer than 3 used points or the normal matrix is singular.
    """
    cams = list(cameras)
    X = as_array(points, (None, 3), "points")
    N, C = len(X), len(cams)
    px = np.asarray(pixels, np.float64)
    if px.shape != (C, N, 2):
        raise ValueError(f"pixels: expected shape ({C}, {N}, 2), got {px.shape}")
    if not (np.isfinite(sigma_px) and sigma_px > 0):
        raise ValueError(f"sigma_px: must be finite and > 0, got {sigma_px!r}")
    S = (np.broadcast_to(1e-12 * np.eye(3), (N, 3, 3)) if point_covariance is None
         else as_array(point_covariance, (N, 3, 3), "point_covariance"))
    obs = np.all(np.isfinite(px), axis=2)
    seen = obs.any(axis=0)
    u = seen if use is None else (np.asarray(use, bool).reshape(N) & seen)
    dof = 2.0 * obs.sum(axis=0)
    nan6 = np.full((6, 6), np.nan)
    if np.count_nonzero(u) < 3:
        return WeightedPose(None, nan6, np.full(N, np.nan), dof, np.inf, False)
    idx = np.flatnonzero(seen)
    Xs, pxs, obss = X[idx], px[:, idx], obs[:, idx]
    info = np.linalg.inv(S[idx])
    us = u[idx]
    R, t = world_from_object.R.copy(), world_from_object.t.copy()

    def terms(R, t):
        chi2, M, m, B = _reduced(cams, Xs, pxs, obss, info, sigma_px, R, t)
        Mu, mu, Bu = M[us], m[us], B[us]
        H = np.einsum("nai,nab,nbj->ij", Bu, Mu, Bu)
        g = np.einsum("nai,na->i", Bu, mu)
        return chi2, float(np.sum(chi2[us])), H, g

    chi2, cost, H, g = terms(R, t)
    lam = 1e-6
    for _ in range(int(max_iterations)):
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
        except np.linalg.LinAlgError:
            break
        Rn = project_to_rotation(cv2.Rodrigues(step[:3].reshape(3, 1))[0] @ R)
        tn = t + step[3:]
        chi2n, cn, Hn, gn = terms(Rn, tn)
        if np.isfinite(cn) and cn <= cost:
            small = (np.linalg.norm(step[:3]) < step_tol_rad
                     and np.linalg.norm(step[3:]) < step_tol_mm) \
                or cost - cn <= cost_rtol * max(cost, 1e-30)
            R, t, chi2, cost, H, g = Rn, tn, chi2n, cn, Hn, gn
            lam = max(lam / 10, 1e-12)
            if small:
                break
        else:
            if np.isfinite(cn) and cn - cost <= cost_rtol * max(cost, 1e-30):
                break  # at the minimum to rounding: nothing left to gain
            lam *= 10
            if lam > 1e6:
                break
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e15:
        return WeightedPose(None, nan6, np.full(N, np.nan), dof, np.inf, False)
    out = np.full(N, np.nan)
    out[idx] = chi2
    return WeightedPose(Rigid3(R, t), np.linalg.inv(H), out, dof, cost, True)


def point_covariance_under_pose(pose: Rigid3, covariance, point) -> np.ndarray:
    """(3, 3) mm^2 covariance of ``pose.apply(point)`` for a pose of covariance (6, 6)
    (``WeightedPose.covariance``'s parametrisation); ``point`` (3,) in the object frame."""
    p = as_array(point, (3,), "point")
    cov = as_array(covariance, (6, 6), "covariance")
    xr = pose.R @ p
    J = np.concatenate([-skew_rows(xr[None])[0], np.eye(3)], axis=1)
    return J @ cov @ J.T
