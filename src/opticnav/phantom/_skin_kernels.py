"""numba kernels of the skin phantom's ray caster (private: see ``opticnav.phantom.skin``).

Every ray: the first hit among the skin surface (plane or cylinder) and the occluder
(a capsule: the instrument shaft), then the radiance there: albedo times the irradiance
of the point lights (Lambert, inverse square, each light blocked by the occluder over the
share of its disc that the shaft hides: soft shadows of extended lights, hard ones of
point lights). The same helpers give the ground truth's visibility and shadow tests, so
the images and the ground truth cannot disagree.

Lights are rows ``(x, y, z, intensity, radius_mm)``; intensity 1 gives irradiance 1 at
normal incidence at the distance ``d_ref``. The occluder is ``(ax, ay, az, bx, by, bz,
radius_mm)``: the capsule of that radius about the segment a-b (world mm).
"""

from __future__ import annotations

import numba
import numpy as np

from opticnav.phantom.skin_texture import albedo_point

INF = np.inf


@numba.njit(cache=True, inline="always")
def surface_hit(stype, geo, ox, oy, oz, dx, dy, dz):
    """(t, u, v, nx, ny, nz): nearest hit of the ray on the plane (stype 0) or the outer
    cylinder (stype 1); t is NaN where it misses. ``geo`` as ``SkinScene.geometry``."""
    t = np.nan
    u = 0.0
    v = 0.0
    nx = ny = nz = 0.0
    if stype == 0:
        denom = dx * geo[3] + dy * geo[4] + dz * geo[5]
        if denom != 0.0:
            t = ((geo[0] - ox) * geo[3] + (geo[1] - oy) * geo[4]
                 + (geo[2] - oz) * geo[5]) / denom
        if t > 0:
            px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
            qx, qy, qz = px - geo[0], py - geo[1], pz - geo[2]
            u = qx * geo[6] + qy * geo[7] + qz * geo[8]
            v = qx * geo[9] + qy * geo[10] + qz * geo[11]
            nx, ny, nz = geo[3], geo[4], geo[5]
    else:
        ax, ay, az = geo[3], geo[4], geo[5]
        radius = geo[12]
        qx, qy, qz = ox - geo[0], oy - geo[1], oz - geo[2]
        qa = qx * ax + qy * ay + qz * az
        opx, opy, opz = qx - qa * ax, qy - qa * ay, qz - qa * az
        da = dx * ax + dy * ay + dz * az
        dpx, dpy, dpz = dx - da * ax, dy - da * ay, dz - da * az
        A = dpx * dpx + dpy * dpy + dpz * dpz
        B = 2.0 * (dpx * opx + dpy * opy + dpz * opz)
        C = opx * opx + opy * opy + opz * opz - radius * radius
        disc = B * B - 4.0 * A * C
        if disc >= 0.0 and A > 0.0:
            t = (-B - np.sqrt(disc)) / (2.0 * A)
        if t > 0:
            px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
            qx, qy, qz = px - geo[0], py - geo[1], pz - geo[2]
            v = qx * ax + qy * ay + qz * az
            rx, ry, rz = qx - v * ax, qy - v * ay, qz - v * az
            ang = np.arctan2(rx * geo[9] + ry * geo[10] + rz * geo[11],
                             rx * geo[6] + ry * geo[7] + rz * geo[8])
            u = ang * radius
            rn = np.sqrt(rx * rx + ry * ry + rz * rz)
            nx, ny, nz = rx / rn, ry / rn, rz / rn
    return t, u, v, nx, ny, nz


@numba.njit(cache=True, inline="always")
def capsule_hit(ox, oy, oz, dx, dy, dz, occ):
    """Ray parameter of the first hit on the capsule ``occ`` (unit ``d``), INF if none."""
    ax, ay, az, bx, by, bz, r = occ[0], occ[1], occ[2], occ[3], occ[4], occ[5], occ[6]
    bax, bay, baz = bx - ax, by - ay, bz - az
    oax, oay, oaz = ox - ax, oy - ay, oz - az
    baba = bax * bax + bay * bay + baz * baz
    bard = bax * dx + bay * dy + baz * dz
    baoa = bax * oax + bay * oay + baz * oaz
    rdoa = dx * oax + dy * oay + dz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    if h < 0.0:
        return INF
    # the cylindrical body (Quilez's capsule intersection)
    if a > 1e-12 * baba:
        t = (-b - np.sqrt(h)) / a
        y = baoa + t * bard
        if 0.0 < y < baba:
            return t if t > 0.0 else INF
    else:  # ray parallel to the axis: only the caps
        y = baoa
    # the spherical caps
    if y <= 0.0:
        cx, cy, cz = oax, oay, oaz
    else:
        cx, cy, cz = ox - bx, oy - by, oz - bz
    b2 = dx * cx + dy * cy + dz * cz
    c2 = cx * cx + cy * cy + cz * cz - r * r
    h2 = b2 * b2 - c2
    if h2 > 0.0:
        t = -b2 - np.sqrt(h2)
        return t if t > 0.0 else INF
    return INF


@numba.njit(cache=True, inline="always")
def capsule_normal(px, py, pz, occ):
    """Outward unit normal of the capsule at a point on it."""
    ax, ay, az = occ[0], occ[1], occ[2]
    bax, bay, baz = occ[3] - ax, occ[4] - ay, occ[5] - az
    s = ((px - ax) * bax + (py - ay) * bay + (pz - az) * baz) / (bax * bax + bay * bay
                                                                 + baz * baz)
    s = min(max(s, 0.0), 1.0)
    nx, ny, nz = px - (ax + s * bax), py - (ay + s * bay), pz - (az + s * baz)
    n = np.sqrt(nx * nx + ny * ny + nz * nz)
    return nx / n, ny / n, nz / n


@numba.njit(cache=True, inline="always")
def _segment_distance(px, py, pz, qx, qy, qz, occ):
    """(distance, s): closest approach of segment p-q to the capsule's axis segment;
    s in [0, 1] is where along p-q (Ericson, Real-Time Collision Detection, 5.1.9)."""
    ax, ay, az = occ[0], occ[1], occ[2]
    d1x, d1y, d1z = qx - px, qy - py, qz - pz
    d2x, d2y, d2z = occ[3] - ax, occ[4] - ay, occ[5] - az
    rx, ry, rz = px - ax, py - ay, pz - az
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    c = d1x * rx + d1y * ry + d1z * rz
    b = d1x * d2x + d1y * d2y + d1z * d2z
    den = a * e - b * b
    s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-12 * a * e else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t = 0.0
        s = min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t = 1.0
        s = min(max((b - c) / a, 0.0), 1.0)
    cx = px + d1x * s - (ax + d2x * t)
    cy = py + d1y * s - (ay + d2y * t)
    cz = pz + d1z * s - (az + d2z * t)
    return np.sqrt(cx * cx + cy * cy + cz * cz), s


@numba.njit(cache=True, inline="always")
def light_blocked(px, py, pz, lx, ly, lz, lradius, occ):
    """Share (0..1) of the light (a disc of ``lradius`` facing the point) that the capsule
    hides from the point p. The disc is taken as a strip across the shaft's shadow (1-D
    overlap of the shaft's and the light's widths where the shaft passes the ray)."""
    d, s = _segment_distance(px, py, pz, lx, ly, lz, occ)
    r = occ[6]
    if s <= 0.0 or s >= 1.0:
        return 0.0
    if lradius <= 0.0:
        return 1.0 if d < r else 0.0
    w = lradius * s  # the light's half-width seen at the shaft, in the shaft's plane
    lo = max(d - r, -w)
    hi = min(d + r, w)
    return max(hi - lo, 0.0) / (2.0 * w)


@numba.njit(cache=True, inline="always")
def irradiance(px, py, pz, nx, ny, nz, lights, d_ref, occ, has_occ):
    """Irradiance at p (normal n) from every light, less what the occluder hides."""
    total = 0.0
    for j in range(lights.shape[0]):
        lx, ly, lz = lights[j, 0] - px, lights[j, 1] - py, lights[j, 2] - pz
        dist = np.sqrt(lx * lx + ly * ly + lz * lz)
        irr = max((lx * nx + ly * ny + lz * nz) / dist, 0.0) * (d_ref / dist) ** 2
        if irr > 0.0 and has_occ:
            irr *= 1.0 - light_blocked(px, py, pz, lights[j, 0], lights[j, 1], lights[j, 2],
                                       lights[j, 4], occ)
        total += lights[j, 3] * irr
    return total


@numba.njit(cache=True, parallel=True, fastmath=False)
def shade_kernel(origin, dirs, stype, geo, alpha, lights, d_ref, k_stretch, background, T,
                 occ, has_occ, occ_albedo):
    """Radiance (M,) float32 of the rays (origin (3,), unit dirs (M, 3))."""
    n = dirs.shape[0]
    out = np.empty(n, np.float32)
    ox, oy, oz = origin[0], origin[1], origin[2]
    for i in numba.prange(n):
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        t, u, v, nx, ny, nz = surface_hit(stype, geo, ox, oy, oz, dx, dy, dz)
        if has_occ:
            to = capsule_hit(ox, oy, oz, dx, dy, dz, occ)
            if to < INF and (not t > 0 or to < t):
                px, py, pz = ox + to * dx, oy + to * dy, oz + to * dz
                cx, cy, cz = capsule_normal(px, py, pz, occ)
                out[i] = occ_albedo * irradiance(px, py, pz, cx, cy, cz, lights, d_ref, occ,
                                                 False)
                continue
        if not t > 0:
            out[i] = background
            continue
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        cos_view = abs(dx * nx + dy * ny + dz * nz)
        foot = t * alpha / np.sqrt(max(cos_view, 0.05))
        irr = irradiance(px, py, pz, nx, ny, nz, lights, d_ref, occ, has_occ)
        out[i] = albedo_point(u / k_stretch, v, u, v, foot, T) * irr
    return out


@numba.njit(cache=True, parallel=True)
def occlusion_kernel(points, normals, centre, occ, lights, d_ref):
    """Per point: (occluded, lit): the capsule cuts the segment to the camera ``centre``;
    lit = irradiance with the occluder / without it (1 where unlit anyway)."""
    n = points.shape[0]
    occluded = np.zeros(n, np.bool_)
    lit = np.ones(n)
    for i in numba.prange(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        dx, dy, dz = px - centre[0], py - centre[1], pz - centre[2]
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        t = capsule_hit(centre[0], centre[1], centre[2], dx / dist, dy / dist, dz / dist, occ)
        occluded[i] = t < dist
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        free = irradiance(px, py, pz, nx, ny, nz, lights, d_ref, occ, False)
        if free > 0.0:
            lit[i] = irradiance(px, py, pz, nx, ny, nz, lights, d_ref, occ, True) / free
    return occluded, lit
