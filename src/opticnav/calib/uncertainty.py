"""What the calibration's own uncertainty does to triangulated points (mm).

A calibration's parameters are uncertain: the bundle adjustment (``calib.bundle``) gives
their covariance ``s^2 (J^T J)^-1`` from the corner residuals (``s`` their standard
deviation). Every point a stereo pair triangulates later inherits that uncertainty as a
*bias* shared by all of them (the same rig is used for every frame), which no residual of
the tracking shows. As mrcal does for a camera's projection, it is propagated here to
the triangulated points of a working volume:

    X(theta) = argmin_X sum_c |project_c(X; theta) - u_c|^2,
    dX/dtheta = -(J_X^T J_X)^-1 J_X^T J_theta,   Sigma_X = dX/dtheta Sigma_theta dX/dtheta^T

at pixels ``u_c`` the calibrated rig projects exactly (zero residual), with ``J_X`` and
``J_theta`` the projections' derivatives by the point and by the cameras' parameters
(``cv2.projectPoints``). The points are expressed in the world frame of the rig (the first
camera's): a principal-point error of camera 0, which turns that frame, shows as a lateral
error growing with distance, as it does in tracked poses compared with the truth without
alignment.

What it does not hold: the board's scale (unobservable, ``calibration.board_scale_effect``),
and errors that are not independent from corner to corner (a print's placement error, a
lens the distortion model does not fit): those bias the calibration by more than the
residuals predict. It is the floor a calibration guarantees, not a bound.

The working volume (``working_volume_points``): a 9 x 7 x 3 grid over x in +-2/15 d,
y in +-1/10 d, z in d (1 +- 1/12) in the first camera's frame (mm), d the distance
(at 600 mm: 160 x 120 mm at 550-650 mm, where the issue-12 marker moves).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from opticnav.geometry.camera import Camera

_INTRINSIC_COLUMNS = {"fx": 6, "fy": 7, "cx": 8, "cy": 9, "k1": 10, "k2": 11, "p1": 12,
                      "p2": 13, "k3": 14}
_EXTRINSIC_COLUMNS = {"rx": 0, "ry": 1, "rz": 2, "tx": 3, "ty": 4, "tz": 5}


def working_volume_points(distance_mm: float) -> np.ndarray:
    """(189, 3) points of the working volume at ``distance_mm`` (module docstring)."""
    d = float(distance_mm)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"distance_mm: must be finite and > 0, got {distance_mm!r}")
    x, y, z = np.meshgrid(np.linspace(-2 / 15, 2 / 15, 9) * d, np.linspace(-0.1, 0.1, 7) * d,
                          np.array([11 / 12, 1.0, 13 / 12]) * d)
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def triangulation_covariance(cameras: Sequence[Camera], covariance: np.ndarray,
                             parameters: Sequence[tuple[str, str]],
                             points_world_mm: np.ndarray) -> np.ndarray:
    """(N, 3, 3) covariance (mm^2) of the points the ``cameras`` triangulate at
    ``points_world_mm`` (N, 3; world frame) that the calibration's parameter
    ``covariance`` (rows named ``(camera, parameter)`` as ``BundleResult``'s) causes.

    Every camera sees every point; a point behind a camera or outside an image is kept
    (the linearisation holds there too). Parameters not named keep no uncertainty.
    """
    cams = list(cameras)
    P = np.asarray(points_world_mm, np.float64).reshape(-1, 3)
    cov = np.asarray(covariance, np.float64)
    names = [c.name for c in cams]
    if cov.shape != (len(parameters), len(parameters)):
        raise ValueError(f"covariance: expected ({len(parameters)}, {len(parameters)}), "
                         f"got {cov.shape}")
    n = len(P)
    JX = np.zeros((len(cams), n, 2, 3))   # d uv / d X per camera
    Jt = np.zeros((len(cams), n, 2, len(parameters)))  # d uv / d theta
    for ci, c in enumerate(cams):
        T = c.cam_from_world
        _, J = cv2.projectPoints(P.reshape(-1, 1, 3), T.rvec.reshape(3, 1),
                                 T.t.reshape(3, 1), c.K, c.dist)
        J = J.reshape(n, 2, -1)
        JX[ci] = J[:, :, 3:6] @ T.R
        for k, (cam, p) in enumerate(parameters):
            if cam not in names:
                raise ValueError(f"parameters: no camera {cam!r} (cameras {names})")
            if cam != c.name:
                continue
            col = _INTRINSIC_COLUMNS.get(p, _EXTRINSIC_COLUMNS.get(p))
            if col is None:
                raise ValueError(f"parameters: unknown parameter {p!r} of camera {cam!r}")
            Jt[ci, :, :, k] = J[:, :, col]
    H = np.einsum("cnki,cnkj->nij", JX, JX)
    G = np.einsum("cnki,cnkp->nip", JX, Jt)
    D = -np.linalg.solve(H, G)            # (N, 3, P): dX / d theta
    return np.einsum("nip,pq,njq->nij", D, cov, D)


def triangulation_uncertainty(cameras: Sequence[Camera], covariance: np.ndarray,
                              parameters: Sequence[tuple[str, str]], *,
                              distance_mm: float) -> dict:
    """The calibration's uncertainty at the working volume at ``distance_mm`` in the first
    camera's frame (= world), for the report: RMS over the points of the 3-D standard
    deviation (``rms_mm``), of its depth component (``depth_rms_mm``), and the largest."""
    P = working_volume_points(distance_mm)
    world = cameras[0].cam_from_world.inverse().apply(P)
    C = triangulation_covariance(cameras, covariance, parameters, world)
    R = cameras[0].cam_from_world.R
    C = R @ C @ R.T  # in camera 0's frame
    s3 = np.sqrt(np.clip(np.trace(C, axis1=1, axis2=2), 0, None))
    return {"distance_mm": float(distance_mm), "n_points": len(P),
            "cameras": [c.name for c in cameras],
            "rms_mm": float(np.sqrt(np.mean(s3 ** 2))), "max_mm": float(s3.max()),
            "depth_rms_mm": float(np.sqrt(np.mean(np.clip(C[:, 2, 2], 0, None)))),
            "lateral_rms_mm": float(np.sqrt(np.mean(np.clip(C[:, 0, 0] + C[:, 1, 1], 0,
                                                               None)))),
            "volume": "9 x 7 x 3 grid, x +-2/15 d, y +-1/10 d, z d (1 +- 1/12), first "
                      "camera's frame"}

