"""Pinhole camera with OpenCV's 5-coefficient distortion ``[k1, k2, p1, p2, k3]``.

Frames: world (the rig's) and camera (OpenCV axes: x right, y down, z forward).
Pixels: OpenCV's, (0, 0) is the centre of the top-left pixel. The camera holds
``cam_from_world``: ``x_cam = R @ x_world + t`` (mm).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from opticnav._checks import as_array, as_points
from opticnav.geometry.rigid import Rigid3

NAME_RE = re.compile(r"^[A-Za-z0-9_-]+\Z")  # \Z: no trailing newline


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply the distortion model to (N, 2) ideal normalized coordinates."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort_normalized(xyd: np.ndarray, dist: np.ndarray, *, iterations: int = 50,
                         tol: float = 1e-15) -> np.ndarray:
    """Invert ``distort_normalized`` by Newton's method per point (exact to ~1e-15).

    Points where Newton does not converge to a true inverse (outside the model's
    invertible region, where it folds over) come back NaN.
    """
    xyd = np.ascontiguousarray(xyd, dtype=np.float64)
    if not np.any(dist):
        return xyd.copy()
    # imported here: importing a camera (a rig, a capture) must not import numba, so that a
    # whole run can decode its images while numba starts on a thread
    from opticnav.geometry._distortion_kernels import undistort_newton

    return undistort_newton(xyd, np.asarray(dist, dtype=np.float64), iterations, tol)


def load_undistort_kernel() -> None:
    """Load ``undistort_normalized``'s numba kernel for batches of fewer than 20 000 points
    (from numba's on-disk cache; compiled on a first run) by running it on one point, so
    that numba's start-up can run on a thread before the first real call (``skin.pipeline``).
    Not to be run while another thread calls a numba kernel."""
    undistort_normalized(np.zeros((1, 2)), np.array([1e-3, 0.0, 0.0, 0.0, 0.0]))


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera: intrinsics, distortion, image size, pose ``cam_from_world``."""

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    cam_from_world: Rigid3 = field(default_factory=Rigid3.identity)

    def __post_init__(self):
        if not isinstance(self.name, str) or not NAME_RE.match(self.name):
            raise ValueError(f"Camera.name: must match [A-Za-z0-9_-]+, got {self.name!r}")
        for f in ("width", "height"):
            v = getattr(self, f)
            if int(v) != v or int(v) <= 0:
                raise ValueError(f"Camera.{f}: must be a positive integer, got {v!r}")
            object.__setattr__(self, f, int(v))
        K = as_array(self.K, (3, 3), "Camera.K").copy()
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("Camera.K: focal lengths must be positive")
        if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise ValueError("Camera.K: must be upper-triangular with last row [0, 0, 1]")
        if abs(K[0, 1]) > 1e-9 * K[0, 0]:
            # cv2.projectPoints and cv2.initUndistortRectifyMap ignore the skew, so a
            # skewed K would make project() and undistort_image() disagree by pixels.
            raise ValueError("Camera.K: skew K[0, 1] must be 0 (OpenCV's camera model)")
        d = as_array(np.asarray(self.dist, dtype=np.float64).reshape(-1), (5,), "Camera.dist")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d.copy())
        if not isinstance(self.cam_from_world, Rigid3):
            raise ValueError("Camera.cam_from_world: expected a Rigid3")

    # -- derived -------------------------------------------------------------
    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, as OpenCV's imageSize."""
        return (self.width, self.height)

    @property
    def focal_px(self) -> float:
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    @cached_property
    def center_world(self) -> np.ndarray:
        """Optical centre in world coordinates (3,), mm."""
        return self.cam_from_world.inverse().t

    @cached_property
    def K_inv(self) -> np.ndarray:
        return np.linalg.inv(self.K)

    def with_pose(self, cam_from_world: Rigid3) -> Camera:
        return Camera(self.name, self.width, self.height, self.K, self.dist, cam_from_world)

    # -- projection ----------------------------------------------------------
    def world_to_cam(self, points_world) -> np.ndarray:
        return self.cam_from_world.apply(points_world)

    def project(self, points_world) -> np.ndarray:
        """Project (N, 3) world points (mm) to (N, 2) distorted pixels; NaN behind the camera."""
        return self.project_cam(self.world_to_cam(points_world))

    def project_cam(self, points_cam) -> np.ndarray:
        """Project (N, 3) points in camera coordinates to (N, 2) distorted pixels."""
        p = as_points(points_cam, 3, "points_cam")
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        xy[~(z > 0)] = np.nan
        return self.normalized_to_pixels(distort_normalized(xy, self.dist))

    def normalized_to_pixels(self, xy) -> np.ndarray:
        K = self.K
        u = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
        v = K[1, 1] * xy[:, 1] + K[1, 2]
        return np.stack([u, v], axis=1)

    def pixels_to_distorted_normalized(self, pixels) -> np.ndarray:
        px = as_points(pixels, 2, "pixels")
        K = self.K
        y = (px[:, 1] - K[1, 2]) / K[1, 1]
        x = (px[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=1)

    def normalize(self, pixels) -> np.ndarray:
        """Distorted pixels (N, 2) -> ideal normalized coordinates (N, 2) (x/z, y/z)."""
        return undistort_normalized(self.pixels_to_distorted_normalized(pixels), self.dist)

    def undistort_points(self, pixels) -> np.ndarray:
        """Distorted pixels (N, 2) -> ideal pinhole pixels (N, 2) with the same K."""
        return self.normalized_to_pixels(self.normalize(pixels))

    def distort_points(self, ideal_pixels) -> np.ndarray:
        """Ideal pinhole pixels (N, 2) -> distorted pixels (N, 2) with the same K."""
        xy = self.pixels_to_distorted_normalized(ideal_pixels)
        return self.normalized_to_pixels(distort_normalized(xy, self.dist))

    def rays_cam(self, pixels) -> np.ndarray:
        """Unit ray directions (N, 3) in camera coordinates through distorted pixels."""
        xy = self.normalize(pixels)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def rays(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """World rays through distorted pixels: origins (N, 3) mm, unit directions (N, 3)."""
        d = self.cam_from_world.R.T @ self.rays_cam(pixels).T
        o = np.broadcast_to(self.center_world, (d.shape[1], 3)).copy()
        return o, np.ascontiguousarray(d.T)

    def in_image(self, pixels, *, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel inside the image (with a margin)."""
        px = as_points(pixels, 2, "pixels")
        return ((px[:, 0] >= -0.5 + margin_px) & (px[:, 0] <= self.width - 0.5 - margin_px)
                & (px[:, 1] >= -0.5 + margin_px) & (px[:, 1] <= self.height - 0.5 - margin_px))

    # -- images --------------------------------------------------------------
    @cached_property
    def _undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        return cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, self.size,
                                           cv2.CV_32FC1)

    def undistort_image(self, image, *, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Undistort an image to the ideal pinhole camera with the same K (maps cached)."""
        img = np.asarray(image)
        if img.shape[:2] != (self.height, self.width):
            raise ValueError(f"image: expected shape ({self.height}, {self.width}) for camera "
                             f"{self.name}, got {img.shape[:2]}")
        mx, my = self._undistort_maps
        return cv2.remap(img, mx, my, interpolation)

    def projection_matrix(self) -> np.ndarray:
        """3x4 P = K [R | t] of the undistorted camera (world -> ideal pixels)."""
        T = self.cam_from_world
        return self.K @ np.concatenate([T.R, T.t[:, None]], axis=1)
