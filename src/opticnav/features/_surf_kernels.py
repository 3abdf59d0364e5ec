"""Private numba kernels of the SURF detector and descriptor (see ``surf.py``).

All kernels take the integral image ``ii`` (float64, shape (H+1, W+1), ``ii[r, c]`` = sum of
pixels of rows < r and columns < c) and plain arrays. Nothing here validates its arguments.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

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


@njit(cache=True, inline="always")
def _det_run(ra, rb, rc, rd, re, rf, rg, ry, ry1, rh, x_first, n, half, lobe, b, inv_area, out):
    """``_det_row``'s inner loop for step 1 over n consecutive pixels from x_first, written
    with 0-based slices (non-negative indices: no wrap-around checks, so LLVM vectorises)."""
    o0 = x_first - lobe + 1
    o1 = x_first + lobe
    oa = x_first - half
    ob = x_first + half + 1
    oc = x_first - b
    od = x_first + b + 1
    og = x_first - lobe
    oh = x_first + lobe + 1
    ox = x_first
    o1p = x_first + 1
    a0, a1, b0, b1 = ra[o0:], ra[o1:], rb[o0:], rb[o1:]
    c0, c1, d0, d1 = rc[o0:], rc[o1:], rd[o0:], rd[o1:]
    ea, eb, ec, ed = re[oa:], re[ob:], re[oc:], re[od:]
    fa, fb, fc, fd = rf[oa:], rf[ob:], rf[oc:], rf[od:]
    gx, gg, gh, g1 = rg[ox:], rg[og:], rg[oh:], rg[o1p:]
    yx, yg, yh, y1 = ry[ox:], ry[og:], ry[oh:], ry[o1p:]
    zx, zg, zh, z1 = ry1[ox:], ry1[og:], ry1[oh:], ry1[o1p:]
    hx, hg, hh, h1 = rh[ox:], rh[og:], rh[oh:], rh[o1p:]
    s_xy = 0.9 * inv_area
    for j in range(n):
        dyy = (b1[j] - a1[j] - b0[j] + a0[j]) - 3.0 * (d1[j] - c1[j] - d0[j] + c0[j])
        dxx = (fb[j] - eb[j] - fa[j] + ea[j]) - 3.0 * (fd[j] - ed[j] - fc[j] + ec[j])
        dxy = ((yx[j] - gx[j] - yg[j] + gg[j]) + (hh[j] - zh[j] - h1[j] + z1[j])
               - (yh[j] - gh[j] - y1[j] + g1[j]) - (hx[j] - zx[j] - hg[j] + zg[j]))
        dxx *= inv_area
        dyy *= inv_area
        dxy *= s_xy
        out[j] = dxx * dyy - dxy * dxy


@njit(cache=True)
def _det_row(ii, sizes, step, r, out, k_first, k_last):
    """det(H) = Dxx Dyy - (0.9 Dxy)^2 of grid row ``r`` (pixel row r*step) for the filter
    sizes k_first..k_last: ``out[k, c]`` at pixel (r*step, c*step); 0 where the filter does
    not fit."""
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    n_cols = out.shape[1]
    y = r * step
    for k in range(k_first, k_last + 1):
        size = sizes[k]
        half = size // 2
        if y < half or y > h_img - 1 - half:
            for c in range(n_cols):
                out[k, c] = 0.0
            continue
        c_lo = (half + step - 1) // step
        c_hi = (w_img - 1 - half) // step  # inclusive
        lobe = size // 3
        b = (lobe - 1) // 2
        inv_area = 1.0 / (size * size)
        for c in range(min(c_lo, n_cols)):
            out[k, c] = 0.0
        for c in range(max(c_hi + 1, 0), n_cols):
            out[k, c] = 0.0
        # integral-image rows used by this row of samples
        ra = ii[y - half]
        rb = ii[y + half + 1]
        rc = ii[y - b]
        rd = ii[y + b + 1]
        re = ii[y - lobe + 1]
        rf = ii[y + lobe]
        rg = ii[y - lobe]
        ry = ii[y]
        ry1 = ii[y + 1]
        rh = ii[y + lobe + 1]
        if step == 1:
            _det_run(ra, rb, rc, rd, re, rf, rg, ry, ry1, rh, c_lo, c_hi - c_lo + 1, half, lobe,
                     b, inv_area, out[k, c_lo:c_hi + 1])
            continue
        for c in range(c_lo, c_hi + 1):
            x = c * step
            x0 = x - lobe + 1
            x1 = x + lobe
            dyy = ((rb[x1] - ra[x1] - rb[x0] + ra[x0])
                   - 3.0 * (rd[x1] - rc[x1] - rd[x0] + rc[x0]))
            xa = x - half
            xb = x + half + 1
            xc = x - b
            xd = x + b + 1
            dxx = ((rf[xb] - re[xb] - rf[xa] + re[xa])
                   - 3.0 * (rf[xd] - re[xd] - rf[xc] + re[xc]))
            xg = x - lobe
            xh = x + lobe + 1
            x1p = x + 1
            dxy = ((ry[x] - rg[x] - ry[xg] + rg[xg])
                   + (rh[xh] - ry1[xh] - rh[x1p] + ry1[x1p])
                   - (ry[xh] - rg[xh] - ry[x1p] + rg[x1p])
                   - (rh[x] - ry1[x] - rh[xg] + ry1[xg]))
            dxx *= inv_area
            dyy *= inv_area
            dxy *= 0.9 * inv_area
            out[k, c] = dxx * dyy - dxy * dxy


@njit(cache=True, parallel=True)
def hessian_octave(ii, sizes, step, out):
    """det(H) = Dxx Dyy - (0.9 Dxy)^2 for every filter size on the octave's sampling grid.

    ``out`` has shape (len(sizes), Hs, Ws); grid point (r, c) is pixel (r*step, c*step).
    Grid points where the filter does not fit inside the image are set to 0. (Reference /
    test helper: the detector streams the same rows through ``detect_octave``.)
    """
    n_layers, n_rows, n_cols = out.shape
    for r in prange(n_rows):
        row = np.empty((n_layers, n_cols), np.float32)
        _det_row(ii, sizes, step, r, row, 0, n_layers - 1)
        out[:, r, :] = row


@njit(cache=True)
def _det_px(ii, y, x, size):
    """det(H) (as ``_det_row``, float64) at pixel (y, x); 0 where the filter does not fit."""
    half = size // 2
    if y < half or y > ii.shape[0] - 2 - half or x < half or x > ii.shape[1] - 2 - half:
        return 0.0
    dxx, dyy, dxy = hessian_at(ii, y, x, size)
    dxy *= 0.9
    return dxx * dyy - dxy * dxy


@njit(cache=True, inline="always")
def _is_max_in_layer(p, q, n, k, c, v):
    """v = q[k, c] is a strict maximum of its 3x3 neighbourhood in rows p (above), q, n
    (below) of layer k, ties broken lexicographically (an earlier neighbour wins)."""
    if q[k, c - 1] >= v or q[k, c + 1] > v:
        return False
    if p[k, c - 1] >= v or p[k, c] >= v or p[k, c + 1] >= v:
        return False
    if n[k, c - 1] > v or n[k, c] > v or n[k, c + 1] > v:
        return False
    return True


@njit(cache=True)
def _beats_layer(ii, p, q, n, kn, stored, size, y, x, step, c, v, earlier):
    """v beats the 3x3 neighbourhood of layer kn (rows p, q, n of the ring buffer if
    ``stored``, else evaluated on demand at pixel (y, x) +- step with filter ``size``).
    ``earlier``: layer kn precedes (ties lose)."""
    for dr in range(-1, 2):
        for dc in range(-1, 2):
            if stored:
                row = p if dr < 0 else (q if dr == 0 else n)
                nv = row[kn, c + dc]
            else:
                nv = np.float32(_det_px(ii, y + dr * step, x + dc * step, size))
            if nv > v or (earlier and nv == v):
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
def _fit(ii, sizes, k, y, x, f):
    """Quadratic fit of det(H) around pixel (y, x), layer k, samples f px apart.

    The 19 samples are evaluated on demand from the integral image. Returns (ok, offset
    (dx, dy, dk) in samples / layers, interpolated value).
    """
    s0 = sizes[k - 1]
    s1 = sizes[k]
    s2 = sizes[k + 1]
    v = _det_px(ii, y, x, s1)
    vxp = _det_px(ii, y, x + f, s1)
    vxm = _det_px(ii, y, x - f, s1)
    vyp = _det_px(ii, y + f, x, s1)
    vym = _det_px(ii, y - f, x, s1)
    vkp = _det_px(ii, y, x, s2)
    vkm = _det_px(ii, y, x, s0)
    g = np.empty(3)
    a = np.empty((3, 3))
    g[0] = 0.5 * (vxp - vxm)
    g[1] = 0.5 * (vyp - vym)
    g[2] = 0.5 * (vkp - vkm)
    a[0, 0] = vxp + vxm - 2.0 * v
    a[1, 1] = vyp + vym - 2.0 * v
    a[2, 2] = vkp + vkm - 2.0 * v
    a[0, 1] = 0.25 * (_det_px(ii, y + f, x + f, s1) - _det_px(ii, y + f, x - f, s1)
                      - _det_px(ii, y - f, x + f, s1) + _det_px(ii, y - f, x - f, s1))
    a[0, 2] = 0.25 * (_det_px(ii, y, x + f, s2) - _det_px(ii, y, x - f, s2)
                      - _det_px(ii, y, x + f, s0) + _det_px(ii, y, x - f, s0))
    a[1, 2] = 0.25 * (_det_px(ii, y + f, x, s2) - _det_px(ii, y - f, x, s2)
                      - _det_px(ii, y + f, x, s0) + _det_px(ii, y - f, x, s0))
    a[1, 0] = a[0, 1]
    a[2, 0] = a[0, 2]
    a[2, 1] = a[1, 2]
    ok, xo = _solve3(a, g)
    xo[0] = -xo[0]
    xo[1] = -xo[1]
    xo[2] = -xo[2]
    value = v + 0.5 * (g[0] * xo[0] + g[1] * xo[1] + g[2] * xo[2])
    return ok, xo, value


@njit(cache=True)
def _refine(ii, sizes, k, r, c, f, thresholds, max_iter):
    """Interpolate the maximum found at fine-grid sample (k, r, c) (pixel (r f, c f)).

    Brown & Lowe: fit a 3-D quadratic; while an offset exceeds 0.5 move to the neighbouring
    sample and refit (at most ``max_iter`` fits); reject if it does not converge, leaves the
    usable grid, or falls below the final layer's threshold. Returns (ok, x, y, L, value,
    sign, k, r, c) with the final sample's indices.
    """
    n_layers = sizes.shape[0]
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    n_rows = (h_img - 1) // f + 1
    n_cols = (w_img - 1) // f + 1
    kk = np.int64(k)
    rr = np.int64(r)
    cc = np.int64(c)
    good = False
    x = np.zeros(3)
    value = 0.0
    pk = np.int64(-1)
    pr = np.int64(-1)
    pc = np.int64(-1)
    for _ in range(max_iter):
        ok, x, value = _fit(ii, sizes, kk, rr * f, cc * f, f)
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
        lo_r, hi_r, lo_c, hi_c = _row_limits(sizes, kk, f, n_rows, n_cols, h_img, w_img)
        if rr < lo_r or rr > hi_r or cc < lo_c or cc > hi_c:
            break
    if not (good and value > thresholds[kk]):
        return False, 0.0, 0.0, 0.0, 0.0, np.int8(0), kk, rr, cc
    dxx, dyy, _dxy = hessian_at(ii, rr * f, cc * f, sizes[kk])
    sgn = np.int8(1) if dxx + dyy >= 0.0 else np.int8(-1)
    return (True, (cc + x[0]) * f, (rr + x[1]) * f,
            sizes[kk] + x[2] * (sizes[kk + 1] - sizes[kk]), value, sgn, kk, rr, cc)


@njit(cache=True, parallel=True)
def detect_octave(ii, sizes, step, fine, thresholds, n_bands, cap, max_iter):
    """Fast-Hessian keypoints of one octave: det(H) rows are streamed, never stored whole.

    The octave is searched on a grid of ``step`` px (grid point (r, c) = pixel (r step,
    c step)), split into ``n_bands`` bands of rows run in parallel. Each band computes det(H)
    rows for all filter sizes into a 3-row ring buffer and tests the middle row for strict
    3x3x3 maxima above the threshold of their layer k, ``thresholds[k]`` (inner layers
    only). Each maximum is then interpolated (``_refine``) on the grid of ``fine`` px
    (``step`` = ``fine`` or a multiple of it; the fine-grid samples are evaluated on demand).

    Returns (counts (n_bands,), and per band up to ``cap`` rows of) x, y, L, value, sign and
    the final fine-grid sample key k * 2**42 + r * 2**21 + c (for de-duplication).
    ``counts[b] > cap`` means band b overflowed (call again with a larger cap).
    """
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    n_layers = sizes.shape[0]
    n_rows = (h_img - 1) // step + 1
    n_cols = (w_img - 1) // step + 1
    ratio = step // fine
    counts = np.zeros(n_bands, np.int64)
    xs = np.zeros((n_bands, cap))
    ys = np.zeros((n_bands, cap))
    ls = np.zeros((n_bands, cap))
    resp = np.zeros((n_bands, cap))
    sign = np.zeros((n_bands, cap), np.int8)
    key = np.zeros((n_bands, cap), np.int64)
    rows_per_band = (n_rows + n_bands - 1) // n_bands
    for bnd in prange(n_bands):
        r0 = bnd * rows_per_band
        r1 = min(r0 + rows_per_band, n_rows)
        if r0 >= r1:
            continue
        buf = np.zeros((3, n_layers, n_cols), np.float32)
        n_found = 0
        first = max(r0 - 1, 0)
        last = min(r1, n_rows - 1)
        for rr in range(first, last + 1):
            # only the inner layers are stored; the outer two are evaluated on demand
            _det_row(ii, sizes, step, rr, buf[rr % 3], 1, n_layers - 2)
            r = rr - 1  # row to test: needs rows r-1, r, r+1
            if r < r0 or r >= r1 or r < 1:
                continue
            p = buf[(r - 1) % 3]
            q = buf[r % 3]
            nx = buf[rr % 3]
            for k in range(1, n_layers - 1):
                lo_r, hi_r, lo_c, hi_c = _row_limits(sizes, k, step, n_rows, n_cols,
                                                     h_img, w_img)
                if r < lo_r or r > hi_r:
                    continue
                for c in range(lo_c, hi_c + 1):
                    v = q[k, c]
                    if v <= thresholds[k] or not _is_max_in_layer(p, q, nx, k, c, v):
                        continue
                    y0 = r * step
                    x0 = c * step
                    if not _beats_layer(ii, p, q, nx, k - 1, k - 1 >= 1, sizes[k - 1], y0,
                                        x0, step, c, v, True):
                        continue
                    if not _beats_layer(ii, p, q, nx, k + 1, k + 1 <= n_layers - 2,
                                        sizes[k + 1], y0, x0, step, c, v, False):
                        continue
                    ok, x, y, L, val, sg, fk, fr, fc = _refine(
                        ii, sizes, k, r * ratio, c * ratio, fine, thresholds, max_iter)
                    if not ok:
                        continue
                    if n_found < cap:
                        xs[bnd, n_found] = x
                        ys[bnd, n_found] = y
                        ls[bnd, n_found] = L
                        resp[bnd, n_found] = val
                        sign[bnd, n_found] = sg
                        key[bnd, n_found] = (fk << 42) + (fr << 21) + fc
                    n_found += 1
        counts[bnd] = n_found
    return counts, xs, ys, ls, resp, sign, key


@njit(cache=True, parallel=True)
def blob_shape(ii, xs, ys, ls, resp, sign, sizes, edge_limit, nested_share, min_offset,
               max_offset, min_shrink, max_shrink):
    """Per keypoint (x, y, interpolated filter size L, response, Laplacian sign): is it an
    edge, and does it hold a nested blob?

    edge: at the filter size of ``sizes`` nearest to L (log scale) and the nearest pixel,
    ``(Dxx + Dyy)**2 > edge_limit * det`` or ``det <= 0`` (``edge_limit`` <= 0: no test).
    nested: some filter size s of ``sizes`` with ``L / max_shrink <= s <= L / min_shrink``
    has a strict 3 x 3 maximum of det(H) of the keypoint's Laplacian sign and at least
    ``nested_share`` x its response at a pixel whose distance from the keypoint lies in
    [``min_offset``, ``max_offset``] x its Gaussian-equivalent sigma (L / 5.5)
    (``nested_share`` <= 0: no test). Pixels whose filter leaves the image count as 0.
    """
    n = xs.shape[0]
    edge = np.zeros(n, np.bool_)
    nested = np.zeros(n, np.bool_)
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    for i in prange(n):
        L = ls[i]
        y0 = int(math.floor(ys[i] + 0.5))
        x0 = int(math.floor(xs[i] + 0.5))
        if edge_limit > 0:
            best = 0
            for j in range(1, sizes.shape[0]):
                if abs(math.log(sizes[j] / L)) < abs(math.log(sizes[best] / L)):
                    best = j
            s = sizes[best]
            half = s // 2
            if half <= y0 <= h_img - 1 - half and half <= x0 <= w_img - 1 - half:
                dxx, dyy, dxy = hessian_at(ii, y0, x0, s)
                det = dxx * dyy - (0.9 * dxy) ** 2
                tr = dxx + dyy
                edge[i] = det <= 0.0 or tr * tr > edge_limit * det
        if nested_share <= 0:
            continue
        sigma = L / 5.5
        r_hi = max_offset * sigma
        r_lo = min_offset * sigma
        rr = int(math.ceil(r_hi))
        floor_v = nested_share * resp[i]
        for j in range(sizes.shape[0]):
            s = sizes[j]
            if s * max_shrink < L or s * min_shrink > L:
                continue
            for dy in range(-rr, rr + 1):
                for dx in range(-rr, rr + 1):
                    d2 = dx * dx + dy * dy
                    if d2 > r_hi * r_hi or d2 < r_lo * r_lo:
                        continue
                    y = y0 + dy
                    x = x0 + dx
                    v = _det_px(ii, y, x, s)
                    if v < floor_v or v <= 0.0:
                        continue
                    dxx, dyy, dxy = hessian_at(ii, y, x, s)
                    if (dxx + dyy > 0) != (sign[i] > 0):
                        continue
                    peak = True
                    for ey in range(-1, 2):
                        for ex in range(-1, 2):
                            if (ey != 0 or ex != 0) and _det_px(ii, y + ey, x + ex, s) >= v:
                                peak = False
                    if peak:
                        nested[i] = True
                        break
                if nested[i]:
                    break
            if nested[i]:
                break
    return edge, nested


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



# ---------------------------------------------------------------------------------------------
# Fast-Hessian in windows (tracking: maxima near predicted positions only)
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def _det32(ii, y, x, size):
    return np.float32(_det_px(ii, y, x, size))


@njit(cache=True)
def _is_max_px(ii, sizes, k, r, c, step, v, n_layers):
    """v = det at grid sample (k, r, c) beats its 26 neighbours, evaluated on demand, with the
    streamed detector's tie rules (an earlier neighbour in raster / layer order wins)."""
    y = r * step
    x = c * step
    s = sizes[k]
    if _det32(ii, y, x - step, s) >= v or _det32(ii, y, x + step, s) > v:
        return False
    for dc in range(-1, 2):
        if _det32(ii, y - step, x + dc * step, s) >= v:
            return False
        if _det32(ii, y + step, x + dc * step, s) > v:
            return False
    for dr in range(-1, 2):
        for dc in range(-1, 2):
            if _det32(ii, y + dr * step, x + dc * step, sizes[k - 1]) >= v:
                return False
            if _det32(ii, y + dr * step, x + dc * step, sizes[k + 1]) > v:
                return False
    return True


@njit(cache=True, parallel=True)
def detect_windows(ii, sizes_tab, n_layers_tab, steps, cx, cy, octave, layer, radius,
                   threshold, cap, max_iter, fine):
    """Fast-Hessian maxima inside discs around given positions (one window per row).

    Window m searches the grid of octave ``octave[m]`` (sizes ``sizes_tab[o, :n_layers_tab[o]]``,
    step ``steps[o]``) at the samples within ``radius[m]`` px of (cx[m], cy[m]), in the inner
    layers ``layer[m] - 1 .. layer[m] + 1``, for strict 3x3x3 maxima above ``threshold``,
    interpolated as ``detect_octave`` does on the grid of ``min(fine, step)`` px (``fine`` =
    1: every octave's maxima are refined on the pixel grid, so a position does not depend on
    where the octave's coarser samples fall). Returns counts (M,) and per window up to
    ``cap`` rows of x, y, L, value, sign and the final sample key (as ``detect_octave``;
    the octave is in the key's top bits: o * 2**58). ``counts[m] > cap``: overflow.
    """
    h_img = ii.shape[0] - 1
    w_img = ii.shape[1] - 1
    M = cx.shape[0]
    counts = np.zeros(M, np.int64)
    xs = np.zeros((M, cap))
    ys = np.zeros((M, cap))
    ls = np.zeros((M, cap))
    resp = np.zeros((M, cap))
    sign = np.zeros((M, cap), np.int8)
    key = np.zeros((M, cap), np.int64)
    thresholds = np.full(sizes_tab.shape[1], threshold)  # _refine takes one per layer
    for m in prange(M):
        o = octave[m]
        nl = n_layers_tab[o]
        sizes = sizes_tab[o, :nl]
        step = steps[o]
        f = min(fine, step)
        ratio = step // f
        n_rows = (h_img - 1) // step + 1
        n_cols = (w_img - 1) // step + 1
        rad = radius[m]
        r_lo = int(math.ceil((cy[m] - rad) / step))
        r_hi = int(math.floor((cy[m] + rad) / step))
        c_lo = int(math.ceil((cx[m] - rad) / step))
        c_hi = int(math.floor((cx[m] + rad) / step))
        n_found = 0
        for k in range(max(1, layer[m] - 1), min(nl - 2, layer[m] + 1) + 1):
            lo_r, hi_r, lo_c, hi_c = _row_limits(sizes, k, step, n_rows, n_cols, h_img, w_img)
            for r in range(max(r_lo, lo_r), min(r_hi, hi_r) + 1):
                dy = r * step - cy[m]
                for c in range(max(c_lo, lo_c), min(c_hi, hi_c) + 1):
                    dx = c * step - cx[m]
                    if dx * dx + dy * dy > rad * rad:
                        continue
                    v = _det32(ii, r * step, c * step, sizes[k])
                    if v <= threshold or not _is_max_px(ii, sizes, k, r, c, step, v, nl):
                        continue
                    ok, x, y, L, val, sg, fk, fr, fc = _refine(
                        ii, sizes, k, r * ratio, c * ratio, f, thresholds, max_iter)
                    if not ok:
                        continue
                    if n_found < cap:
                        xs[m, n_found] = x
                        ys[m, n_found] = y
                        ls[m, n_found] = L
                        resp[m, n_found] = val
                        sign[m, n_found] = sg
                        key[m, n_found] = (np.int64(o) << 58) + (fk << 42) + (fr << 21) + fc
                    n_found += 1
        counts[m] = n_found
    return counts, xs, ys, ls, resp, sign, key
