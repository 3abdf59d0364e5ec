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
from pathlib import Path

import numpy as np

from opticnav._checks import as_array
from opticnav.errors import InputError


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
    try:
        m = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise InputError(f"not a text file of 4x4 matrices ({e})", path=path) from None
    if m.shape[1] != 4 or m.shape[0] % 4:
        raise InputError(f"expected rows of 4 values in groups of 4, got {m.shape}", path=path)
    return m.reshape(-1, 4, 4)


# -- pose series from files, and the result as plain data -------------------------------

def _select(values: list, wanted, what: str, option: str, path: Path):
    found = sorted(set(values))
    if not found:
        raise InputError("holds no pose rows", path=path)
    if wanted is None:
        if len(found) > 1:
            raise InputError(f"holds several {what}s ({', '.join(map(str, found))}): choose one "
                             f"with {option}", path=path, field=option.lstrip("-"))
        return found[0]
    if wanted not in found:
        raise InputError(f"no {what} {wanted!r} (found: {', '.join(map(str, found))})",
                         path=path, field=option.lstrip("-"))
    return wanted


def read_pose_series(path: str | Path, *, body: str | None = None,
                     marker_id: int | None = None) -> tuple[np.ndarray, str]:
    """(N, 4, 4) world_from_body poses and a description of what was read: a text file of
    stacked 4x4 matrices, a folder of such files (name order), a bodies.csv (``body``) or a
    poses.csv (``marker_id``); InputError naming the file and the selection field."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
        if not files:
            raise InputError("folder holds no matrix files", path=path)
        return np.concatenate([load_pose_matrices(p) for p in files]), f"{len(files)} files"
    if not path.is_file():
        raise InputError("poses file not found", path=path)
    if path.suffix.lower() == ".csv":
        with open(path, encoding="utf-8") as f:
            header = [h.strip() for h in f.readline().split(",")]
        if "body" in header:
            from opticnav.markers.bodies import read_bodies

            if marker_id is not None:
                raise InputError("a bodies.csv is selected with --body, not --marker-id",
                                 path=path, field="marker-id")
            rows = read_bodies(path)
            name = _select([r.body for r in rows], body, "body", "--body", path)
            T = [r.world_from_body.as_matrix() for r in rows if r.body == name]
            return np.array(T), f"body {name}"
        if "marker_id" in header:
            from opticnav.markers.poses_io import read_poses

            if body is not None:
                raise InputError("a poses.csv is selected with --marker-id, not --body",
                                 path=path, field="body")
            rows = read_poses(path)
            mid = _select([r.marker_id for r in rows], marker_id, "marker", "--marker-id", path)
            T = [r.world_from_marker.as_matrix() for r in rows if r.marker_id == mid]
            return np.array(T), f"marker {mid}"
        raise InputError("a CSV with neither a 'body' nor a 'marker_id' column", path=path)
    if body is not None or marker_id is not None:
        raise InputError("--body / --marker-id select rows of a bodies.csv / poses.csv",
                         path=path)
    return load_pose_matrices(path), "4x4 matrices"


def pivot_summary(r: PivotResult) -> dict:
    """What tip.json holds of one result (mm)."""
    inl = r.inliers
    err = r.tip_errors_mm[inl]
    return {
        "tip_body_mm": [float(x) for x in r.tip_body],
        "pivot_world_mm": [float(x) for x in r.pivot_world],
        "residual_mm": float(r.residual_mm),
        "tip_error_rms_mm": float(np.sqrt(np.mean(err**2))) if len(err) else float("nan"),
        "n_poses": int(len(inl)),
        "n_inliers": int(inl.sum()),
    }
