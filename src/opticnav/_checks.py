"""The one place that checks array shapes of public functions' arguments."""

from __future__ import annotations

import numpy as np


def as_points(x, dim: int, name: str = "points", *, allow_nan: bool = True) -> np.ndarray:
    """Return ``x`` as a C-contiguous float64 array of shape (N, dim).

    Raises ``ValueError`` naming ``name`` and the expected shape otherwise. A single
    point of shape (dim,) is not accepted: callers pass (1, dim).
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (N, {dim}), got {a.shape}")
    if not allow_nan and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return np.ascontiguousarray(a)


def as_array(x, shape: tuple[int | None, ...], name: str, *, finite: bool = True) -> np.ndarray:
    """Return ``x`` as float64 with the given shape (``None`` = any length)."""
    a = np.asarray(x, dtype=np.float64)
    ok = a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))
    if not ok:
        dims = ["N" if s is None else str(s) for s in shape]
        want = f"({dims[0]},)" if len(dims) == 1 else "(" + ", ".join(dims) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


def as_gray_image(img, name: str = "image") -> np.ndarray:
    """Check a 2-D single-channel image (uint8 or float)."""
    a = np.asarray(img)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D grey image of shape (H, W), got {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise ValueError(f"{name}: image too small {a.shape}")
    return a
