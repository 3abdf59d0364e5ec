"""Rigid transforms ``b_from_a`` (x_b = R @ x_a + t) and Kabsch/Umeyama alignment."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opticnav._checks import as_array, as_points
from opticnav.geometry.rotation import (
    check_rotation,
    matrix_from_quaternion,
    matrix_from_rodrigues,
    quaternion_from_matrix,
    rodrigues_from_matrix,
)


@dataclass(frozen=True)
class Rigid3:
    """A proper rigid transform ``b_from_a``: ``x_b = R @ x_a + t`` (t in mm).

    Compose as chains read: ``c_from_a = c_from_b @ b_from_a``.
    """

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "R", check_rotation(self.R, "Rigid3.R"))
        object.__setattr__(self, "t", as_array(self.t, (3,), "Rigid3.t").copy())

    @staticmethod
    def identity() -> Rigid3:
        return Rigid3()

    @staticmethod
    def from_matrix(T) -> Rigid3:
        T = as_array(T, (4, 4), "T")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("T: last row must be [0, 0, 0, 1]")
        return Rigid3(T[:3, :3], T[:3, 3])

    @staticmethod
    def from_rodrigues(rvec, t) -> Rigid3:
        return Rigid3(matrix_from_rodrigues(rvec), t)

    @staticmethod
    def from_quaternion(q_wxyz, t) -> Rigid3:
        return Rigid3(matrix_from_quaternion(q_wxyz), t)

    def as_matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def rvec(self) -> np.ndarray:
        """Rodrigues vector (3,) of R, radians."""
        return rodrigues_from_matrix(self.R)

    @property
    def quaternion(self) -> np.ndarray:
        """(w, x, y, z) of R, w >= 0."""
        return quaternion_from_matrix(self.R)

    def inverse(self) -> Rigid3:
        return Rigid3(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Rigid3) -> Rigid3:
        if not isinstance(other, Rigid3):
            return NotImplemented
        return Rigid3(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, points) -> np.ndarray:
        """Map (N, 3) points from frame a to frame b."""
        p = as_points(points, 3, "points")
        return p @ self.R.T + self.t

    def apply_vectors(self, vectors) -> np.ndarray:
        """Rotate (N, 3) direction vectors (no translation)."""
        return as_points(vectors, 3, "vectors") @ self.R.T


@dataclass(frozen=True)
class Alignment:
    """Result of ``align``: ``dst ≈ scale * R @ src + t``. Falsy when it failed."""

    dst_from_src: Rigid3 | None
    scale: float
    residuals_mm: np.ndarray  # (N,) distances |dst - aligned src|
    ok: bool

    def __bool__(self) -> bool:
        return self.ok

    @property
    def rms_mm(self) -> float:
        r = self.residuals_mm
        return float(np.sqrt(np.mean(r**2))) if r.size else float("nan")

    def apply(self, src) -> np.ndarray:
        if not self.ok:
            raise ValueError("alignment failed: nothing to apply")
        return self.scale * (as_points(src, 3, "src") @ self.dst_from_src.R.T) + self.dst_from_src.t


def align(src, dst, *, with_scale: bool = False, weights=None) -> Alignment:
    """Least-squares rigid (Kabsch) or similarity (Umeyama) alignment of point sets.

    src, dst: (N, 3) corresponding points. Returns an ``Alignment`` with the
    residuals; falsy (ok=False) for fewer than 3 points or a collinear set.
    """
    src = as_points(src, 3, "src", allow_nan=False)
    dst = as_points(dst, 3, "dst", allow_nan=False)
    if src.shape != dst.shape:
        raise ValueError(f"dst: expected shape {src.shape} like src, got {dst.shape}")
    n = len(src)
    if n < 3:
        return Alignment(None, float("nan"), np.full(n, np.nan), False)
    w = np.ones(n) if weights is None else as_array(weights, (n,), "weights")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    a = src - mu_s
    b = dst - mu_d
    C = (b * w[:, None]).T @ a  # 3x3 cross-covariance
    U, S, Vt = np.linalg.svd(C)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        return Alignment(None, float("nan"), np.full(n, np.nan), False)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    if with_scale:
        var_s = float(w @ np.sum(a * a, axis=1))
        scale = float(np.sum(S * np.diag(D)) / var_s)
    else:
        scale = 1.0
    t = mu_d - scale * R @ mu_s
    res = np.linalg.norm(dst - (scale * src @ R.T + t), axis=1)
    return Alignment(Rigid3(R, t), scale, res, True)
