"""Synthetic reference grids for the patient-tracking tests: a C-arm's four cameras 650 mm
from a skin patch, grid points with their triangulation covariances, and their pixels in
a frame after a known rigid motion (plus pixel noise and outliers)."""

from __future__ import annotations

import numpy as np

from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.robust import Plane
from opticnav.geometry.triangulation import point_covariance, triangulate_points
from opticnav.skin.reference_grid import ReferenceGrid, RigIdentity


def four_camera_rig(width: int = 2592, height: int = 1920, focal_px: float = 3450.0) -> Rig:
    K = np.array([[focal_px, 0, width / 2], [0, focal_px, height / 2], [0, 0, 1]])
    cams = []
    for sx, sy in [(-150, -115), (150, -115), (-150, 115), (150, 115)]:
        c = np.array([sx, sy, 0.0])
        z = np.array([0, 0, 650.0]) - c
        z /= np.linalg.norm(z)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(f"cam{len(cams) + 1}", width, height, K,
                           np.array([0.02, -0.01, 0.0, 0.0, 0.0]), Rigid3(R, -R @ c)))
    return Rig(tuple(cams))


def synthetic_grid(rig: Rig, rng: np.random.Generator, *, n: int = 200,
                   sigma_px: float = 0.15, extent_mm=(90.0, 120.0),
                   points=None) -> tuple[ReferenceGrid, np.ndarray]:
    """(grid, true points): skin points on a slightly bumpy patch at 650 mm, triangulated
    from noisy pixels (so the grid's points carry the noise their covariance says)."""
    cams = list(rig.cameras)
    if points is None:
        ex, ey = extent_mm
        X = np.column_stack([rng.uniform(-ex, ex, n), rng.uniform(-ey, ey, n),
                             650 + rng.normal(0, 2, n)])
    else:
        X = np.asarray(points, float)
        n = len(X)
    px = np.stack([c.project(X) for c in cams]) + rng.normal(0, sigma_px, (len(cams), n, 2))
    ref = triangulate_points(cams, px).points
    cov = point_covariance(cams, ref, sigma_px=sigma_px)
    desc = np.zeros((len(cams), n, 64), np.float32)
    centre = ref.mean(axis=0)
    beneath = np.array([0.0, 0.0, 1.0])
    grid = ReferenceGrid(RigIdentity.of(rig), "surf", 0, ref, cov, px,
                         np.full((len(cams), n), 2.0), np.ones(n, np.int8), desc,
                         Plane.from_point_normal(centre, [0, 0, -1.0]),
                         centre + 60.0 * beneath, beneath, sigma_px, np.zeros(n))
    return grid, X


def frame_pixels(rig: Rig, points, motion: Rigid3, rng: np.random.Generator, *,
                 sigma_px: float = 0.15) -> np.ndarray:
    """(C, N, 2) pixels of the moved true points, with noise."""
    moved = motion.apply(points)
    px = np.stack([c.project(moved) for c in rig.cameras])
    return px + rng.normal(0, sigma_px, px.shape)
