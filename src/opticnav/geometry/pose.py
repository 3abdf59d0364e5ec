"""Non-linear refinement of one rigid object's pose from its points seen in cameras."""

from __future__ import annotations

from collections.abc import Sequence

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
