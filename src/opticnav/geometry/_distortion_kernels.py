"""numba kernel: exact inverse of the 5-coefficient distortion (Newton per point)."""

from __future__ import annotations

import numba
import numpy as np


def undistort_newton(xyd: np.ndarray, dist: np.ndarray, iterations: int, tol: float
                     ) -> np.ndarray:
    """Threads only pay for large batches (a thread launch costs ~ms on a loaded machine)."""
    if len(xyd) >= 20000:
        return _undistort_parallel(xyd, dist, iterations, tol)
    return _undistort_serial(xyd, dist, iterations, tol)


def _undistort_impl(xyd: np.ndarray, dist: np.ndarray, iterations: int, tol: float
                    ) -> np.ndarray:
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    n = xyd.shape[0]
    out = np.empty((n, 2))
    for i in numba.prange(n):
        xd = xyd[i, 0]
        yd = xyd[i, 1]
        x = xd
        y = yd
        ok = False
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dr = 2 * k1 + r2 * (4 * k2 + 6 * k3 * r2)
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            a = radial + dr * x * x + 2 * p1 * y + 6 * p2 * x
            b = dr * x * y + 2 * p1 * x + 2 * p2 * y
            d = radial + dr * y * y + 6 * p1 * y + 2 * p2 * x
            det = a * d - b * b
            if det == 0.0 or not np.isfinite(det):
                break
            sx = (d * fx - b * fy) / det
            sy = (a * fy - b * fx) / det
            x -= sx
            y -= sy
            if abs(sx) + abs(sy) < tol:
                ok = True
                break
        if ok:
            # accept only a true inverse (the model folds over far outside the image)
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ex = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            ey = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            a = radial + (2 * k1 + r2 * (4 * k2 + 6 * k3 * r2)) * x * x + 2 * p1 * y + 6 * p2 * x
            ok = abs(ex) + abs(ey) < 1e-9 and a > 0
        if ok:
            out[i, 0] = x
            out[i, 1] = y
        else:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
    return out


_undistort_parallel = numba.njit(cache=True, parallel=True)(_undistort_impl)
_undistort_serial = numba.njit(cache=True, parallel=False)(_undistort_impl)
