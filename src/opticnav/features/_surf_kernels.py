"""Private numba kernels of the SURF detector and descriptor (see ``surf.py``).

All kernels take the integral image ``ii`` (float64, shape (H+1, W+1), ``ii[r, c]`` = sum of
pixels of rows < r and columns < c) and plain arrays. Nothing here validates its arguments.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# ---------------------------------------------------------------------------------------------
# Integral image
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def integral(img, out):
    """``out[1:, 1:] = img.cumsum(0).cumsum(1)`` (same additions, same order), out[0]=out[:,0]=0."""
    h, w = img.shape
    for c in range(w + 1):
        out[0, c] = 0.0
    for r in range(h):
        out[r + 1, 0] = 0.0
        for c in range(w):
            out[r + 1, c + 1] = out[r, c + 1] + img[r, c]
    _cumsum_rows(out)


@njit(cache=True, parallel=True)
def _cumsum_rows(out):
    h1, w1 = out.shape
    for r in prange(1, h1):
        acc = out[r, 1]
        for c in range(2, w1):
            acc = acc + out[r, c]
            out[r, c] = acc


# ---------------------------------------------------------------------------------------------
# Fast-Hessian
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _box(ii, r0, c0, r1, c1):
    """Sum of pixels in rows r0..r1-1, columns c0..c1-1."""
    return ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]


@njit(cache=True)
def hessian_at(ii, y, x, size):
    """Box-filter (Dxx, Dyy, Dxy) of filter size ``size`` centred on pixel (y, x).

    Each response is divided by the filter area ``size**2``. The caller guarantees that the
    filter lies inside the image (``size // 2 <= y <= H - 1 - size // 2``, same for x).
    """
    lobe = size // 3
    half = size // 2
    b = (lobe - 1) // 2
    inv_area = 1.0 / (size * size)
    # Dyy: band of L rows x (2 lobe - 1) columns, minus 3 x the middle lobe
    dyy = (_box(ii, y - half, x - lobe + 1, y + half + 1, x + lobe)
           - 3.0 * _box(ii, y - b, x - lobe + 1, y + b + 1, x + lobe))
    dxx = (_box(ii, y - lobe + 1, x - half, y + lobe, x + half + 1)
           - 3.0 * _box(ii, y - lobe + 1, x - b, y + lobe, x + b + 1))
    dxy = (_box(ii, y - lobe, x - lobe, y, x)
           + _box(ii, y + 1, x + 1, y + lobe + 1, x + lobe + 1)
           - _box(ii, y - lobe, x + 1, y, x + lobe + 1)
           - _box(ii, y + 1, x - lobe, y + lobe + 1, x))
    return dxx * inv_area, dyy * inv_area, dxy * inv_area


@njit(cache=True, parallel=True)
def hessian_octave(ii, sizes, step, out):
    """det(H) = Dxx Dyy - (0.9 Dxy)^2 for every filter size on the octave's sampling grid.

    ``out`` has shape (len(sizes), Hs, Ws); grid point (r, c) is pixel (r*step, c*step).
    Grid points where the filter does not fit inside the image are set to 0.
    """
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    n_layers, n_rows, n_cols = out.shape
    for r in prange(n_rows):
        y = r * step
        for k in range(n_layers):
            size = sizes[k]
            half = size // 2
            if y < half or y > h_img - 1 - half:
                for c in range(n_cols):
                    out[k, r, c] = 0.0
                continue
            c_lo = (half + step - 1) // step
            c_hi = (w_img - 1 - half) // step  # inclusive
            lobe = size // 3
            b = (lobe - 1) // 2
            inv_area = 1.0 / (size * size)
            for c in range(min(c_lo, n_cols)):
                out[k, r, c] = 0.0
            for c in range(max(c_hi + 1, 0), n_cols):
                out[k, r, c] = 0.0
            # row indices of the integral image used by this row of samples
            ya = y - half
            yb = y + half + 1
            yc = y - b
            yd = y + b + 1
            ye = y - lobe + 1
            yf = y + lobe
            yg = y - lobe
            yh = y + lobe + 1
            if step == 1:
                for x in range(c_lo, c_hi + 1):
                    dyy = (_box(ii, ya, x - lobe + 1, yb, x + lobe)
                           - 3.0 * _box(ii, yc, x - lobe + 1, yd, x + lobe))
                    dxx = (_box(ii, ye, x - half, yf, x + half + 1)
                           - 3.0 * _box(ii, ye, x - b, yf, x + b + 1))
                    dxy = (_box(ii, yg, x - lobe, y, x)
                           + _box(ii, y + 1, x + 1, yh, x + lobe + 1)
                           - _box(ii, yg, x + 1, y, x + lobe + 1)
                           - _box(ii, y + 1, x - lobe, yh, x))
                    dxx *= inv_area
                    dyy *= inv_area
                    dxy *= 0.9 * inv_area
                    out[k, r, x] = dxx * dyy - dxy * dxy
                continue
            for c in range(c_lo, c_hi + 1):
                x = c * step
                dyy = (_box(ii, ya, x - lobe + 1, yb, x + lobe)
                       - 3.0 * _box(ii, yc, x - lobe + 1, yd, x + lobe))
                dxx = (_box(ii, ye, x - half, yf, x + half + 1)
                       - 3.0 * _box(ii, ye, x - b, yf, x + b + 1))
                dxy = (_box(ii, yg, x - lobe, y, x)
                       + _box(ii, y + 1, x + 1, yh, x + lobe + 1)
                       - _box(ii, yg, x + 1, y, x + lobe + 1)
                       - _box(ii, y + 1, x - lobe, yh, x))
                dxx *= inv_area
                dyy *= inv_area
                dxy *= 0.9 * inv_area
                out[k, r, c] = dxx * dyy - dxy * dxy


@njit(cache=True)
def _is_local_max(det, k, r, c, v):
    """Strict 3x3x3 maximum, ties broken lexicographically (earlier neighbour wins)."""
    for dr in range(-1, 2):  # same layer first: rejects most candidates
        for dc in range(-1, 2):
            if dr == 0 and dc == 0:
                continue
            nv = det[k, r + dr, c + dc]
            if dr < 0 or (dr == 0 and dc < 0):
                if nv >= v:
                    return False
            elif nv > v:
                return False
    for dk in (-1, 1):
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                nv = det[k + dk, r + dr, c + dc]
                if dk < 0:
                    if nv >= v:
                        return False
                elif nv > v:
                    return False
    return True


@njit(cache=True)
def _row_limits(sizes, k, step, n_rows, n_cols, h_img, w_img):
    """Grid rows / columns whose 3x3x3 neighbourhood has valid responses (layer k+1 largest)."""
    half = sizes[k + 1] // 2
    lo_r = (half + step - 1) // step + 1
    hi_r = min((h_img - 1 - half) // step - 1, n_rows - 2)
    lo_c = (half + step - 1) // step + 1
    hi_c = min((w_img - 1 - half) // step - 1, n_cols - 2)
    return max(lo_r, 1), hi_r, max(lo_c, 1), hi_c


@njit(cache=True, parallel=True)
def count_maxima(det, sizes, step, threshold, h_img, w_img, flags):
    """Number of thresholded 3x3x3 maxima per grid row (summed over the middle layers).

    ``flags`` (uint8, det's shape) is set to 1 at the maxima (only rows with maxima are
    written, so it must start zeroed).
    """
    n_layers, n_rows, n_cols = det.shape
    counts = np.zeros(n_rows, np.int64)
    for r in prange(n_rows):
        n = 0
        for k in range(1, n_layers - 1):
            lo_r, hi_r, lo_c, hi_c = _row_limits(sizes, k, step, n_rows, n_cols, h_img, w_img)
            if r < lo_r or r > hi_r:
                continue
            for c in range(lo_c, hi_c + 1):
                v = det[k, r, c]
                if v > threshold and _is_local_max(det, k, r, c, v):
                    flags[k, r, c] = 1
                    n += 1
        counts[r] = n
    return counts


@njit(cache=True)
def _solve3(a, g):
    """Solve a x = g for symmetric 3x3 ``a``; returns (ok, x)."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    d = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    x = np.zeros(3)
    if d == 0.0 or not math.isfinite(d):
        return False, x
    c10 = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    c12 = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    c20 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    c21 = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    x[0] = (c00 * g[0] + c10 * g[1] + c20 * g[2]) / d
    x[1] = (c01 * g[0] + c11 * g[1] + c21 * g[2]) / d
    x[2] = (c02 * g[0] + c12 * g[1] + c22 * g[2]) / d
    return True, x


@njit(cache=True)
def _fit(det, k, r, c):
    """Quadratic fit around grid point: returns (ok, offset (dc, dr, dk), interpolated value)."""
    v = det[k, r, c]
    g = np.empty(3)
    a = np.empty((3, 3))
    g[0] = 0.5 * (det[k, r, c + 1] - det[k, r, c - 1])
    g[1] = 0.5 * (det[k, r + 1, c] - det[k, r - 1, c])
    g[2] = 0.5 * (det[k + 1, r, c] - det[k - 1, r, c])
    a[0, 0] = det[k, r, c + 1] + det[k, r, c - 1] - 2.0 * v
    a[1, 1] = det[k, r + 1, c] + det[k, r - 1, c] - 2.0 * v
    a[2, 2] = det[k + 1, r, c] + det[k - 1, r, c] - 2.0 * v
    a[0, 1] = 0.25 * (det[k, r + 1, c + 1] - det[k, r + 1, c - 1]
                      - det[k, r - 1, c + 1] + det[k, r - 1, c - 1])
    a[0, 2] = 0.25 * (det[k + 1, r, c + 1] - det[k + 1, r, c - 1]
                      - det[k - 1, r, c + 1] + det[k - 1, r, c - 1])
    a[1, 2] = 0.25 * (det[k + 1, r + 1, c] - det[k + 1, r - 1, c]
                      - det[k - 1, r + 1, c] + det[k - 1, r - 1, c])
    a[1, 0] = a[0, 1]
    a[2, 0] = a[0, 2]
    a[2, 1] = a[1, 2]
    ok, x = _solve3(a, g)
    x[0] = -x[0]
    x[1] = -x[1]
    x[2] = -x[2]
    value = v + 0.5 * (g[0] * x[0] + g[1] * x[1] + g[2] * x[2])
    return ok, x, value


@njit(cache=True, parallel=True)
def refine_maxima(ii, det, sizes, step, threshold, counts, flags, max_iter):
    """Detect, interpolate and describe-prepare the maxima counted by ``count_maxima``.

    Returns arrays of length sum(counts): x, y (px), size (interpolated filter size L),
    response (interpolated det), sign (Laplacian sign, int8) and keep (bool). A maximum is
    refined as Brown & Lowe: fit a 3-D quadratic; while an offset exceeds 0.5 move to the
    neighbouring sample and refit (at most ``max_iter`` fits); reject if it does not converge
    or leaves the usable grid.
    """
    n_layers, n_rows, n_cols = det.shape
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    offsets = np.zeros(n_rows + 1, np.int64)
    for r in range(n_rows):
        offsets[r + 1] = offsets[r] + counts[r]
    n = offsets[n_rows]
    xs = np.zeros(n)
    ys = np.zeros(n)
    ls = np.zeros(n)
    resp = np.zeros(n)
    sign = np.zeros(n, np.int8)
    keep = np.zeros(n, np.bool_)
    for r in prange(n_rows):
        if counts[r] == 0:
            continue
        j = offsets[r]
        for k in range(1, n_layers - 1):
            lo_r, hi_r, lo_c, hi_c = _row_limits(sizes, k, step, n_rows, n_cols, h_img, w_img)
            if r < lo_r or r > hi_r:
                continue
            for c in range(lo_c, hi_c + 1):
                if flags[k, r, c] == 0:
                    continue
                v = det[k, r, c]
                kk = np.int64(k)
                rr = np.int64(r)
                cc = np.int64(c)
                good = False
                x = np.zeros(3)
                value = v
                pk = np.int64(-1)
                pr = np.int64(-1)
                pc = np.int64(-1)
                for _ in range(max_iter):
                    ok, x, value = _fit(det, kk, rr, cc)
                    if not ok:
                        break
                    if abs(x[0]) <= 0.5 and abs(x[1]) <= 0.5 and abs(x[2]) <= 0.5:
                        good = True
                        break
                    nc = cc + 1 if x[0] > 0.5 else (cc - 1 if x[0] < -0.5 else cc)
                    nr = rr + 1 if x[1] > 0.5 else (rr - 1 if x[1] < -0.5 else rr)
                    nk = kk + 1 if x[2] > 0.5 else (kk - 1 if x[2] < -0.5 else kk)
                    if nk == pk and nr == pr and nc == pc:
                        # oscillating between two samples (peak half-way): keep this fit
                        good = abs(x[0]) < 1.0 and abs(x[1]) < 1.0 and abs(x[2]) < 1.0
                        break
                    pk = kk
                    pr = rr
                    pc = cc
                    kk = nk
                    rr = nr
                    cc = nc
                    if kk < 1 or kk > n_layers - 2:
                        break
                    lo_r2, hi_r2, lo_c2, hi_c2 = _row_limits(sizes, kk, step, n_rows, n_cols,
                                                             h_img, w_img)
                    if rr < lo_r2 or rr > hi_r2 or cc < lo_c2 or cc > hi_c2:
                        break
                if good and value > threshold:
                    xs[j] = (cc + x[0]) * step
                    ys[j] = (rr + x[1]) * step
                    ls[j] = sizes[kk] + x[2] * (sizes[kk + 1] - sizes[kk])
                    resp[j] = value
                    dxx, dyy, _dxy = hessian_at(ii, rr * step, cc * step, sizes[kk])
                    sign[j] = 1 if dxx + dyy >= 0.0 else -1
                    keep[j] = True
                j += 1
    return xs, ys, ls, resp, sign, keep


# ---------------------------------------------------------------------------------------------
# Haar wavelets at continuous positions (bilinear interpolation of the integral image)
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _area(ii, x, y):
    """Integral of the image over (-inf, x] x (-inf, y] in pixel coordinates (bilinear)."""
    h = ii.shape[0] - 1
    w = ii.shape[1] - 1
    u = min(max(x + 0.5, 0.0), float(w))
    v = min(max(y + 0.5, 0.0), float(h))
    c0 = min(int(u), w - 1)
    r0 = min(int(v), h - 1)
    fu = u - c0
    fv = v - r0
    top = ii[r0, c0] + fu * (ii[r0, c0 + 1] - ii[r0, c0])
    bot = ii[r0 + 1, c0] + fu * (ii[r0 + 1, c0 + 1] - ii[r0 + 1, c0])
    return top + fv * (bot - top)


@njit(cache=True, inline="always")
def _inside(x, y, h, w_img, h_img):
    return (x - h >= -0.5 and y - h >= -0.5 and x + h <= w_img - 0.5 and y + h <= h_img - 0.5)


_ORI_BINS = 360  # angular bins of the sliding-sector search (1 degree)
_ORI_SECTOR_BINS = 60  # 60-degree sector


@njit(cache=True, parallel=True)
def orientations(ii, xy, scale):
    """Dominant orientation (radians, image axes: x right, y down) of each keypoint.

    Haar responses of size 4s at the points of a radius-6s disc sampled with step s
    (i^2 + j^2 < 36: 109 points), weighted by a Gaussian of sigma 2s. The wavelets' corners
    fall on the same step-s lattice, so the integral image is read once per lattice point.
    The responses are accumulated in 1-degree bins of their angle; the 60-degree sector with
    the longest summed response vector gives the angle (the angle of that vector).
    """
    n = xy.shape[0]
    out = np.zeros(n)
    nb = _ORI_BINS
    wb = _ORI_SECTOR_BINS
    bin_per_rad = nb / (2.0 * math.pi)
    wgt = np.empty((13, 13))
    for i in range(13):
        for j in range(13):
            wgt[i, j] = math.exp(-((i - 6) ** 2 + (j - 6) ** 2) / 8.0)  # sigma = 2 s
    for p in prange(n):
        s = scale[p]
        x0 = xy[p, 0]
        y0 = xy[p, 1]
        f = np.empty((17, 17))  # F at (x0 + (a-8) s, y0 + (b-8) s), f[b, a]
        for b in range(17):
            for a in range(17):
                if (a - 8) ** 2 + (b - 8) ** 2 > 128:  # corners of the disc's wavelets
                    continue
                f[b, a] = _area(ii, x0 + (a - 8) * s, y0 + (b - 8) * s)
        hx = np.zeros(nb + wb)
        hy = np.zeros(nb + wb)
        for j in range(-6, 7):
            for i in range(-6, 7):
                if i * i + j * j >= 36:
                    continue
                a = i + 8
                b = j + 8
                # 4s x 4s wavelet centred on lattice point (a, b): corners at +-2 steps
                f00 = f[b - 2, a - 2]
                f01 = f[b - 2, a]
                f02 = f[b - 2, a + 2]
                f10 = f[b, a - 2]
                f12 = f[b, a + 2]
                f20 = f[b + 2, a - 2]
                f21 = f[b + 2, a]
                f22 = f[b + 2, a + 2]
                w = wgt[i + 6, j + 6]
                dx = w * (f22 - f02 - 2.0 * f21 + 2.0 * f01 + f20 - f00)
                dy = w * (f22 - 2.0 * f12 - f20 + 2.0 * f10 + f02 - f00)
                if dx == 0.0 and dy == 0.0:
                    continue
                t = math.atan2(dy, dx)
                if t < 0.0:
                    t += 2.0 * math.pi
                k = int(t * bin_per_rad)
                if k >= nb:
                    k = nb - 1
                hx[k] += dx
                hy[k] += dy
        for k in range(wb):
            hx[nb + k] = hx[k]
            hy[nb + k] = hy[k]
        sx = 0.0
        sy = 0.0
        for k in range(wb):
            sx += hx[k]
            sy += hy[k]
        best = sx * sx + sy * sy
        bx = sx
        by = sy
        for k in range(1, nb):
            sx += hx[k + wb - 1] - hx[k - 1]
            sy += hy[k + wb - 1] - hy[k - 1]
            v = sx * sx + sy * sy
            if v > best:
                best = v
                bx = sx
                by = sy
        out[p] = math.atan2(by, bx) if best > 0.0 else 0.0
    return out


@njit(cache=True, parallel=True)
def descriptors(ii, xy, scale, angle, extended):
    """SURF descriptors (64-D, or 128-D if ``extended``) and a window-inside-image flag.

    The 20s x 20s window aligned with the angle is resampled on a 21 x 21 lattice of step s
    in the keypoint frame, each lattice value being the mean image over an s x s box (so the
    resampling is anti-aliased at every scale). The Haar wavelets of size 2s are the 2 x 2
    differences of that lattice, i.e. they are taken in the keypoint frame: 20 x 20 responses
    (dx along the orientation, dy across it) at the sample points (k - 9.5) s, k = 0..19,
    weighted by a Gaussian of sigma 3.3s, summed over 4 x 4 sub-regions of 5 x 5 samples:
    sum dx, sum dy, sum |dx|, sum |dy| (extended: sums of dx, |dx| split by the sign of dy and
    of dy, |dy| split by the sign of dx). Unit length.
    """
    n = xy.shape[0]
    dim = 128 if extended else 64
    out = np.zeros((n, dim), np.float32)
    valid = np.ones(n, np.bool_)
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    gw = np.empty((20, 20))
    for iv in range(20):
        for iu in range(20):
            u = iu - 9.5
            v = iv - 9.5
            gw[iv, iu] = math.exp(-(u * u + v * v) / (2.0 * 3.3 * 3.3))
    for p in prange(n):
        s = scale[p]
        x0 = xy[p, 0]
        y0 = xy[p, 1]
        ca = math.cos(angle[p])
        sa = math.sin(angle[p])
        hs = 0.5 * s
        inv = 1.0 / (s * s)
        lat = np.empty((21, 21))
        ok = True
        for b in range(21):
            v = (b - 10) * s
            for a in range(21):
                u = (a - 10) * s
                px = x0 + u * ca - v * sa
                py = y0 + u * sa + v * ca
                if not _inside(px, py, hs, w_img, h_img):
                    ok = False
                lat[b, a] = inv * (_area(ii, px + hs, py + hs) - _area(ii, px - hs, py + hs)
                                   - _area(ii, px + hs, py - hs) + _area(ii, px - hs, py - hs))
        acc = np.zeros(dim)
        for iv in range(20):
            for iu in range(20):
                w = gw[iv, iu]
                ru = w * (lat[iv, iu + 1] + lat[iv + 1, iu + 1] - lat[iv, iu] - lat[iv + 1, iu])
                rv = w * (lat[iv + 1, iu] + lat[iv + 1, iu + 1] - lat[iv, iu] - lat[iv, iu + 1])
                if extended:
                    base = ((iv // 5) * 4 + iu // 5) * 8
                    if rv < 0.0:
                        acc[base] += ru
                        acc[base + 1] += abs(ru)
                    else:
                        acc[base + 2] += ru
                        acc[base + 3] += abs(ru)
                    if ru < 0.0:
                        acc[base + 4] += rv
                        acc[base + 5] += abs(rv)
                    else:
                        acc[base + 6] += rv
                        acc[base + 7] += abs(rv)
                else:
                    base = ((iv // 5) * 4 + iu // 5) * 4
                    acc[base] += ru
                    acc[base + 1] += rv
                    acc[base + 2] += abs(ru)
                    acc[base + 3] += abs(rv)
        norm = 0.0
        for d in range(dim):
            norm += acc[d] * acc[d]
        if norm > 0.0:
            scl = 1.0 / math.sqrt(norm)
            for d in range(dim):
                out[p, d] = acc[d] * scl
        valid[p] = ok
    return out, valid
