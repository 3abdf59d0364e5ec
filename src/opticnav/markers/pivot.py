"""Pivot calibration of a tracked instrument's tip (the thesis' future work).

A pointer is pivoted about its tip while its pose ``world_from_body`` is tracked.
The tip is fixed in the body frame (``tip_body``) and in the world (``pivot_world``):
``R_i @ tip_body + t_i = pivot_world`` for every pose i. Stacking
``[R_i | -I] [tip_body; pivot_world] = -t_i`` gives the algebraic one-step method
(Yaniv 2015), solved by least squares; its residual is the RMS of the components of
``A x - b`` (as SciKit-Surgery reports it). A RANSAC variant rejects poses taken
while the tip slipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opticnav._checks import as_array


@dataclass(frozen=True)
class PivotResult:
    """tip_body (3,) mm in the body frame, pivot_world (3,) mm; falsy when it failed."""

    tip_body: np.ndarray
    pivot_world: np.ndarray
    residual_mm: float  # RMS of the components of A x - b
    tip_errors_mm: np.ndarray  # (N,) |R_i tip + t_i - pivot| per pose (NaN for rejected)
    inliers: np.ndarray  # (N,) bool
    ok: bool

    def __bool__(self) -> bool:
        return self.ok


def _as_poses(poses) -> np.ndarray:
    T = as_array(poses, (None, 4, 4), "poses")
    if not np.allclose(T[:, 3], [0, 0, 0, 1]):
        raise ValueError("poses: the last row of every 4x4 pose must be [0, 0, 0, 1]")
    return T


def _solve(T: np.ndarray):
    n = len(T)
    A = np.zeros((3 * n, 6))
    A[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    A[:, 3:] = -np.tile(np.eye(3), (n, 1))
    b = -T[:, :3, 3].reshape(3 * n)
    x, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    if rank < 6:
        return None
    res = A @ x - b
    return x[:3], x[3:], float(np.sqrt(np.mean(res**2)))


def _tip_errors(T, tip, pivot):
    return np.linalg.norm(T[:, :3, :3] @ tip + T[:, :3, 3] - pivot, axis=1)


def pivot_calibration(poses) -> PivotResult:
    """Algebraic one-step pivot calibration from (N, 4, 4) world_from_body poses."""
    T = _as_poses(poses)
    n = len(T)
    if n < 3:
        return PivotResult(np.full(3, np.nan), np.full(3, np.nan), float("nan"),
                           np.full(n, np.nan), np.zeros(n, bool), False)
    sol = _solve(T)
    if sol is None:  # all rotations about one axis: the tip is not determined
        return PivotResult(np.full(3, np.nan), np.full(3, np.nan), float("nan"),
                           np.full(n, np.nan), np.zeros(n, bool), False)
    tip, pivot, res = sol
    return PivotResult(tip, pivot, res, _tip_errors(T, tip, pivot), np.ones(n, bool), True)


def pivot_calibration_ransac(poses, *, max_error_mm: float = 4.0, iterations: int = 10,
                             min_inlier_fraction: float = 0.25,
                             rng: np.random.Generator) -> PivotResult:
    """RANSAC around the one-step method: 3-pose samples, inliers by tip error."""
    T = _as_poses(poses)
    n = len(T)
    if not max_error_mm > 0 or iterations < 1 or not 0 < min_inlier_fraction <= 1:
        raise ValueError("max_error_mm > 0, iterations >= 1, 0 < min_inlier_fraction <= 1")
    best = None
    for _ in range(iterations):
        idx = rng.choice(n, size=3, replace=False) if n >= 3 else np.arange(n)
        sol = _solve(T[idx])
        if sol is None:
            continue
        err = _tip_errors(T, sol[0], sol[1])
        inl = err < max_error_mm
        if inl.sum() >= max(3, min_inlier_fraction * n) and (best is None
                                                              or inl.sum() > best.sum()):
            best = inl
    if best is None:
        return PivotResult(np.full(3, np.nan), np.full(3, np.nan), float("nan"),
                           np.full(n, np.nan), np.zeros(n, bool), False)
    sol = _solve(T[best])
    if sol is None:
        return PivotResult(np.full(3, np.nan), np.full(3, np.nan), float("nan"),
                           np.full(n, np.nan), np.zeros(n, bool), False)
    tip, pivot, res = sol
    return PivotResult(tip, pivot, res, _tip_errors(T, tip, pivot), best, True)


def load_pose_matrices(path) -> np.ndarray:
    """Read 4x4 matrices stacked as text rows (4 rows per matrix), as SciKit-Surgery writes."""
    from opticnav.errors import InputError

    try:
        m = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise InputError(f"not a text file of 4x4 matrices ({e})", path=path) from None
    if m.shape[1] != 4 or m.shape[0] % 4:
        raise InputError(f"expected rows of 4 values in groups of 4, got {m.shape}", path=path)
    return m.reshape(-1, 4, 4)
