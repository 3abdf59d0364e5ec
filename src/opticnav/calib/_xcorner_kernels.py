"""numba kernel of ``opticnav.calib.xcorner`` (private: call ``refine_xcorners``).

One Levenberg-Marquardt fit per corner of the blurred X-junction model

    I(p) = a + b * erf(d1 / (sqrt(2) s)) * erf(d2 / (sqrt(2) s)) + gx * dx + gy * dy,
    d_k = n_k . (p - c),  n_k = (cos th_k, sin th_k),  (dx, dy) = p - c,

over the pixels p (integer centres) within ``radius`` of the rounded start point,
inside the image together with their point reflection about it, and inside two
bands ``|n_k . (p - start)| <= lim_k`` (the limits of a corner on the grid's border,
cut on both sides so that the window stays point-symmetric; ``lim = inf`` disables one).
Parameters, in this order: cx, cy, th1, th2, s, a, b, gx, gy.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

N_PARAMS = 9
_SQRT2 = math.sqrt(2.0)
_K = math.sqrt(2.0 / math.pi)


@njit(cache=True)
def _normal_equations(xs, ys, vals, n, p, JtJ, Jtr):
    JtJ[:, :] = 0.0
    Jtr[:] = 0.0
    cx, cy = p[0], p[1]
    c1, s1, c2, s2 = math.cos(p[2]), math.sin(p[2]), math.cos(p[3]), math.sin(p[3])
    s = p[4]
    inv = 1.0 / (_SQRT2 * s)
    gk = _K / s
    b = p[6]
    J = np.empty(N_PARAMS)
    acc = 0.0
    for k in range(n):
        dx = xs[k] - cx
        dy = ys[k] - cy
        d1 = c1 * dx + s1 * dy
        d2 = c2 * dx + s2 * dy
        e1 = math.erf(d1 * inv)
        e2 = math.erf(d2 * inv)
        g1 = gk * math.exp(-0.5 * (d1 / s) ** 2)  # d e1 / d d1
        g2 = gk * math.exp(-0.5 * (d2 / s) ** 2)
        E = e1 * e2
        r = vals[k] - (p[5] + b * E + p[7] * dx + p[8] * dy)
        acc += r * r
        J[0] = -b * (g1 * e2 * c1 + e1 * g2 * c2) - p[7]
        J[1] = -b * (g1 * e2 * s1 + e1 * g2 * s2) - p[8]
        J[2] = b * g1 * e2 * (-s1 * dx + c1 * dy)
        J[3] = b * e1 * g2 * (-s2 * dx + c2 * dy)
        J[4] = -b * (g1 * e2 * d1 + e1 * g2 * d2) / s
        J[5] = 1.0
        J[6] = E
        J[7] = dx
        J[8] = dy
        for i in range(N_PARAMS):
            Jtr[i] += J[i] * r
            for j in range(i + 1):
                JtJ[i, j] += J[i] * J[j]
    for i in range(N_PARAMS):
        for j in range(i):
            JtJ[j, i] = JtJ[i, j]
    return acc


@njit(cache=True)
def _fit_one(img, x0, y0, th1, th2, s0, radius, lim, max_iter, tol_px, out):
    h, w = img.shape
    r = radius
    ix, iy = int(round(x0)), int(round(y0))
    m = (2 * r + 1) ** 2
    xs = np.empty(m)
    ys = np.empty(m)
    vals = np.empty(m)
    n = 0
    for v in range(iy - r, iy + r + 1):
        # a pixel is used only with its point reflection about the start: a window cut
        # by the image's edge stays point-symmetric
        if v < 0 or v >= h or 2 * iy - v < 0 or 2 * iy - v >= h:
            continue
        for u in range(ix - r, ix + r + 1):
            if u < 0 or u >= w or 2 * ix - u < 0 or 2 * ix - u >= w:
                continue
            if (u - ix) ** 2 + (v - iy) ** 2 > r * r:
                continue
            # the band |n . (p - start)| <= lim, not the half-plane: the window stays
            # point-symmetric on the grid's border too (a cut on one side only biases
            # the fit wherever the model is not exact: tone curve, defocus, demosaicing)
            if abs(lim[0, 0] * (u - x0) + lim[0, 1] * (v - y0)) > lim[0, 2] or \
                    abs(lim[1, 0] * (u - x0) + lim[1, 1] * (v - y0)) > lim[1, 2]:
                continue
            xs[n] = u
            ys[n] = v
            vals[n] = img[v, u]
            n += 1
    p = np.zeros(N_PARAMS)
    p[0], p[1], p[2], p[3], p[4] = x0, y0, th1, th2, s0
    # linear start of a, b, gx, gy with the geometry fixed
    A = np.zeros((4, 4))
    rhs = np.zeros(4)
    c1, sn1, c2, sn2 = math.cos(th1), math.sin(th1), math.cos(th2), math.sin(th2)
    inv = 1.0 / (_SQRT2 * s0)
    row = np.empty(4)
    for k in range(n):
        dx = xs[k] - x0
        dy = ys[k] - y0
        row[0] = 1.0
        row[1] = math.erf((c1 * dx + sn1 * dy) * inv) * math.erf((c2 * dx + sn2 * dy) * inv)
        row[2] = dx
        row[3] = dy
        for i in range(4):
            rhs[i] += row[i] * vals[k]
            for j in range(4):
                A[i, j] += row[i] * row[j]
    for i in range(4):
        A[i, i] += 1e-9
    lin = np.linalg.solve(A, rhs)
    p[5:9] = lin
    JtJ = np.empty((N_PARAMS, N_PARAMS))
    Jtr = np.empty(N_PARAMS)
    JtJ_q = np.empty((N_PARAMS, N_PARAMS))
    Jtr_q = np.empty(N_PARAMS)
    lam = 1e-3
    # the normal equations are formed at every trial point together with its cost, so an
    # accepted step (nearly all of them) costs one pass over the pixels
    cost = _normal_equations(xs, ys, vals, n, p, JtJ, Jtr)
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        M = JtJ.copy()
        for i in range(N_PARAMS):
            M[i, i] += lam * JtJ[i, i] + 1e-12
        step = np.linalg.solve(M, Jtr)
        q = p + step
        q[4] = abs(q[4]) + 1e-6
        c = _normal_equations(xs, ys, vals, n, q, JtJ_q, Jtr_q)
        if c < cost:
            moved = math.hypot(q[0] - p[0], q[1] - p[1])
            p[:] = q
            cost = c
            JtJ[:, :] = JtJ_q
            Jtr[:] = Jtr_q
            lam = max(lam * 0.3, 1e-9)
            if moved < tol_px:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                converged = True  # no step reduces the cost: at the minimum
                break
    out[0:N_PARAMS] = p
    out[N_PARAMS] = math.sqrt(cost / max(n - N_PARAMS, 1))
    out[N_PARAMS + 1] = n
    out[N_PARAMS + 2] = it
    out[N_PARAMS + 3] = 1.0 if converged else 0.0


@njit(cache=True, parallel=True)
def fit_xcorners(img, start, th1, th2, s0, radius, limits, max_iter, tol_px):
    """(n, 13): the 9 parameters, residual RMS (grey levels), pixels, iterations, converged.

    ``limits`` (n, 2, 3): per corner two half-planes (nx, ny, lim).
    """
    n = start.shape[0]
    out = np.empty((n, N_PARAMS + 4))
    for i in prange(n):
        _fit_one(img, start[i, 0], start[i, 1], th1[i], th2[i], s0, radius[i], limits[i],
                 max_iter, tol_px, out[i])
    return out
