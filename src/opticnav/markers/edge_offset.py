"""A marker's pose from two or more cameras with each camera's *edge offset* estimated too.

An edge-line fit finds a marker's outer edges where the profile crosses the middle
between its dark and bright levels. That is the true edge only when the image is
linear in light: a webcam's tone curve (sRGB-like, gamma about 2.2) moves the mid-level
crossing of a blurred edge towards the dark side, so every edge of the black square
comes out inside by some tenths of a pixel (0.44 px on the realistic phantom: MJPEG,
Bayer, a 2.2 tone curve, defocus), which depends on the blur and the tone curve, not
on the marker. A pose that forces the known marker size onto such corners is pushed
away from the cameras (0.4 mm at 600 mm), against the stereo disparity.

``refine_pose_with_edge_offsets`` therefore fits, with the 6 pose parameters, one
offset ``delta_c`` (px) per camera: the observed corners are taken as the projected
model corners moved by ``delta_c`` inward along both of their edges' normals,

    corner_k = proj(X_k) + delta_c * m_k,   n_{k-1} . m_k = n_k . m_k = 1,

``n`` the inward unit normals of the projected quad's sides (the intersection of the
two sides moved inward by ``delta_c``). The depth then rests on the disparity between
the cameras, which an offset common to a camera's edges leaves unchanged, and the
offset on the marker's size in the image. One camera cannot separate the two (size is
depth), so a single camera keeps the model's size. Levenberg-Marquardt with the
analytic Jacobian (``geometry.pose.levenberg_marquardt_pose``,
``geometry.triangulation.projection_jacobian``; ``m_k`` held per step). The residuals and
Jacobian of each step are one compiled kernel (``_pose_kernels``; the same algebra as
``projection_jacobian`` and ``inward_corner_directions``, against which it is tested).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from opticnav.geometry.camera import Camera
from opticnav.geometry.pose import levenberg_marquardt_pose
from opticnav.geometry.rigid import Rigid3

_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])


def inward_corner_directions(quad_px: np.ndarray) -> np.ndarray:
    """(4, 2) m_k of a quad (4, 2): moving both sides at corner k inward by 1 px moves
    the corner by m_k (NaN for a degenerate corner)."""
    q = np.asarray(quad_px, dtype=np.float64).reshape(4, 2)
    nxt = q[_NEXT]
    d = nxt - q                                         # side k: q_k -> q_{k+1}
    n = np.column_stack([-d[:, 1], d[:, 0]])
    n /= np.maximum(np.sqrt(np.sum(n * n, axis=1))[:, None], 1e-12)
    inward = np.sum((q.mean(axis=0) - 0.5 * (q + nxt)) * n, axis=1) >= 0
    n *= np.where(inward, 1.0, -1.0)[:, None]
    a, b = n[_PREV], n                                  # the sides before and after corner k
    det = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]         # solve [a; b] m = [1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.column_stack([b[:, 1] - a[:, 1], a[:, 0] - b[:, 0]]) / det[:, None]
    return np.where(np.abs(det)[:, None] > 1e-9, m, np.nan)


def refine_pose_with_edge_offsets(cameras: Sequence[Camera], corners_px: Sequence[np.ndarray],
                                  world_from_marker: Rigid3, model_mm: np.ndarray, *,
                                  max_iterations: int = 30,
                                  ) -> tuple[Rigid3, dict[str, float], float]:
    """Pose, per-camera edge offsets (px, > 0: edges found inside the true ones) and the
    RMS (px) of the remaining corner residuals, from two or more cameras."""
    if len(cameras) < 2:
        raise ValueError("cameras: the edge offsets need two or more cameras")
    C = len(cameras)
    obs = [np.asarray(p, dtype=np.float64).reshape(4, 2) for p in corners_px]
    X = np.asarray(model_mm, dtype=np.float64).reshape(4, 3)

    Ks = np.stack([c.K for c in cameras])
    dists = np.stack([np.asarray(c.dist, dtype=np.float64).reshape(5) for c in cameras])
    Rcs = np.stack([c.cam_from_world.R for c in cameras])
    tcs = np.stack([c.cam_from_world.t for c in cameras])
    obs_all = np.ascontiguousarray(np.stack(obs))

    from opticnav.markers._pose_kernels import edge_offset_residual_jac  # numba, at first use

    def residual_jac(R, t, delta):  # projection_jacobian + inward_corner_directions, compiled
        return edge_offset_residual_jac(X, np.ascontiguousarray(R), t, delta, Ks, dists, Rcs,
                                        tcs, obs_all)

    pose, delta, cost = levenberg_marquardt_pose(
        residual_jac, world_from_marker, np.zeros(C), max_iterations=max_iterations,
        step_tol_rad=1e-8, step_tol_mm=1e-6, cost_rtol=1e-12)
    offsets = {c.name: float(d) for c, d in zip(cameras, delta)}
    return pose, offsets, float(np.sqrt(cost / (4 * C)))
