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

from opticnav.phantom.skin_texture import BLOOD, albedo_point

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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def segment_distance(px, py, pz, qx, qy, qz, ax, ay, az, bx, by, bz):
    """(distance, s): closest approach of segment p-q to segment a-b; s in [0, 1] is where
    along p-q (Ericson, Real-Time Collision Detection, 5.1.9)."""
    d1x, d1y, d1z = qx - px, qy - py, qz - pz
    d2x, d2y, d2z = bx - ax, by - ay, bz - az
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


@numba.njit(cache=True)
def light_blocked(px, py, pz, lx, ly, lz, lradius, occ):
    """Share (0..1) of the light (a disc of ``lradius`` facing the point) that the capsule
    hides from the point p. The disc is taken as a strip across the shaft's shadow (1-D
    overlap of the shaft's and the light's widths where the shaft passes the ray)."""
    d, s = segment_distance(px, py, pz, lx, ly, lz, occ[0], occ[1], occ[2], occ[3], occ[4],
                            occ[5])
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


# -- the surgery conditions' parameters (``cp``) and the output channels ----------------

CP_WET, CP_F0, CP_ROUGH, CP_AMBIENT = 0, 1, 2, 3
CP_DRAPE, CP_RAISED, CP_USCALE, CP_DRAPE_ALB, CP_WEAVE, CP_WEAVE_MM = 4, 5, 6, 7, 8, 9
CP_BUMP_U0, CP_BUMP_V0, CP_BUMP_TEXEL = 10, 11, 12
CP_FOLD_U0, CP_FOLD_V0, CP_FOLD_TEXEL = 13, 14, 15
CP_HAIR_U0, CP_HAIR_V0, CP_HAIR_CELL, CP_HAIR_NCU, CP_HAIR_NCV, CP_NHAIR = 16, 17, 18, 19, 20, 21
CP_OPENING = 22  # 22..25: the drape opening (u_min, u_max, v_min, v_max), material mm
N_CP = 26

#: per-ray flags (the masks' bits) of what is not a feature
F_HIGHLIGHT, F_HAIR, F_BLOOD, F_OCCLUDER, F_SHADOW, F_DRAPE, F_IODINE = 1, 2, 4, 8, 16, 32, 64
#: radiance of the specular reflection above which a ray is 'highlight' (~5 DN)
HIGHLIGHT_MIN = 0.02
DRAPE_WALL_SHADE = 0.35  # the drape's cut edge, in its own shade


@numba.njit(cache=True, inline="always")
def _wave_offset(wave, side, x):
    """The drape edge's outward offset (mm) on ``side`` at position x along it: ``wave``
    (4, N + 1) tabulates it, column 0 holding (x of entry 1, 1 / step)."""
    f = (x - wave[side, 0]) * wave[side, 1]
    n = wave.shape[1] - 3
    f = min(max(f, 0.0), n - 1e-9)
    j = int(f)
    a = f - j
    return wave[side, 2 + j] * (1.0 - a) + wave[side, 3 + j] * a


@numba.njit(cache=True)
def inside_opening(mu, mv, cp, wave):
    """The material point (mu, mv) lies in the drape's (wavy) opening."""
    return (cp[CP_OPENING] - _wave_offset(wave, 0, mv) < mu
            < cp[CP_OPENING + 1] + _wave_offset(wave, 1, mv)
            and cp[CP_OPENING + 2] - _wave_offset(wave, 2, mu) < mv
            < cp[CP_OPENING + 3] + _wave_offset(wave, 3, mu))


@numba.njit(cache=True, inline="always")
def _tangents(stype, geo, nx, ny, nz):
    """(e_u, e_v) at a hit of normal n: d point / du, d point / dv."""
    if stype == 0:
        return geo[6], geo[7], geo[8], geo[9], geo[10], geo[11]
    ax, ay, az = geo[3], geo[4], geo[5]
    return ay * nz - az * ny, az * nx - ax * nz, ax * ny - ay * nx, ax, ay, az


@numba.njit(cache=True, inline="always")
def _bilinear(img, x, y):
    h, w = img.shape
    x = min(max(x, 0.0), w - 1.000001)
    y = min(max(y, 0.0), h - 1.000001)
    ix = int(x)
    iy = int(y)
    fx = x - ix
    fy = y - iy
    return ((img[iy, ix] * (1 - fx) + img[iy, ix + 1] * fx) * (1 - fy)
            + (img[iy + 1, ix] * (1 - fx) + img[iy + 1, ix + 1] * fx) * fy)


@numba.njit(cache=True)
def light_terms(px, py, pz, nx, ny, nz, sx, sy, sz, wx, wy, wz, lights, d_ref, occ, has_occ,
                f0, rough):
    """(irradiance, specular radiance, unshadowed irradiance) at p: Lambert on the
    geometric normal n, and the wet film's GGX lobe (roughness ``rough``, widened by each
    light's angular size; Schlick Fresnel ``f0``; Smith-Schlick shadowing) on the shading
    normal s, seen along w (unit, towards the camera). Radiance in the renderer's units
    (radiance = albedo x irradiance for a white Lambertian, i.e. pi x the physical)."""
    irr = 0.0
    spec = 0.0
    free = 0.0
    for j in range(lights.shape[0]):
        lx, ly, lz = lights[j, 0] - px, lights[j, 1] - py, lights[j, 2] - pz
        dist = np.sqrt(lx * lx + ly * ly + lz * lz)
        cosg = (lx * nx + ly * ny + lz * nz) / dist
        if cosg <= 0.0:
            continue
        en = lights[j, 3] * (d_ref / dist) ** 2
        b = 1.0
        if has_occ:
            b = 1.0 - light_blocked(px, py, pz, lights[j, 0], lights[j, 1], lights[j, 2],
                                    lights[j, 4], occ)
        irr += en * cosg * b
        free += en * cosg
        if rough > 0.0 and b > 0.0:
            ux, uy, uz = lx / dist, ly / dist, lz / dist
            nl = sx * ux + sy * uy + sz * uz
            nv = sx * wx + sy * wy + sz * wz
            if nl > 0.0 and nv > 0.0:
                hx, hy, hz = ux + wx, uy + wy, uz + wz
                hn = np.sqrt(hx * hx + hy * hy + hz * hz)
                hx, hy, hz = hx / hn, hy / hn, hz / hn
                nh = sx * hx + sy * hy + sz * hz
                a2 = rough * rough + (lights[j, 4] / (2.0 * dist)) ** 2
                # far out in the lobe's tail D < 0.006: below 1e-4 radiance, skipped
                if 2.0 * (1.0 - nh) > 7.3 * np.sqrt(a2):
                    continue
                vh = wx * hx + wy * hy + wz * hz
                den = nh * nh * (a2 - 1.0) + 1.0
                D = a2 / (np.pi * den * den)
                F = f0 + (1.0 - f0) * (1.0 - vh) ** 5
                k = 0.5 * np.sqrt(a2)
                G = nl / (nl * (1.0 - k) + k) * nv / (nv * (1.0 - k) + k)
                spec += np.pi * en * b * F * D * G / (4.0 * nv)
    return irr, spec, free


@numba.njit(cache=True, inline="always")
def _marker_cover(mu, mv, muv, mr):
    for m in range(mr.shape[0]):
        du, dv = mu - muv[m, 0], mv - muv[m, 1]
        if du * du + dv * dv < mr[m] * mr[m]:
            return True
    return False


@numba.njit(cache=True)
def _on_kind(mu, mv, T, kind):
    """(mu, mv) lies within a mark of ``kind`` (its base ellipse)."""
    (patch, fine, fu0, fv0, texel, tone, tu0, tv0, ttexel, cu0, cv0, cell, ncv, ncu,
     cstart, citems, fuv, fa, fb, fca, fsa, fedge, fcon, fcore, fshape, fkind, stain, su0,
     sv0, stexel, muv, mr, skin_albedo, drape_albedo, marker_albedo) = T
    ic = int(np.floor((mu - cu0) / cell))
    jc = int(np.floor((mv - cv0) / cell))
    if 0 <= ic < ncu and 0 <= jc < ncv:
        c = jc * ncu + ic
        for q in range(cstart[c], cstart[c + 1]):
            k = citems[q]
            if fkind[k] != kind:
                continue
            du, dv = mu - fuv[k, 0], mv - fuv[k, 1]
            x = du * fca[k] + dv * fsa[k]
            y = -du * fsa[k] + dv * fca[k]
            if (x / fa[k]) ** 2 + (y / fb[k]) ** 2 <= 1.0:
                return True
    return False


@numba.njit(cache=True)
def hair_cover(ox, oy, oz, dx, dy, dz, t_max, mu, mv, alpha, cp, hpts, hw, hstart, hitems):
    """(coverage, ray parameter, hair) of the hair that covers most of the ray's footprint
    before the surface hit at ``t_max`` (hairs of the cell of the material point (mu, mv);
    coverage 0 if none): the 1-D overlap of the hair's width and the footprint."""
    best = 0.0
    best_t = 0.0
    best_h = -1
    ic = int(np.floor((mu - cp[CP_HAIR_U0]) / cp[CP_HAIR_CELL]))
    jc = int(np.floor((mv - cp[CP_HAIR_V0]) / cp[CP_HAIR_CELL]))
    ncu = int(cp[CP_HAIR_NCU])
    if not (0 <= ic < ncu and 0 <= jc < int(cp[CP_HAIR_NCV])):
        return best, best_t, best_h
    c = jc * ncu + ic
    ex, ey, ez = ox + t_max * dx, oy + t_max * dy, oz + t_max * dz
    for q in range(hstart[c], hstart[c + 1]):
        h = hitems[q]
        r = 0.5 * hw[h]
        for j in range(hpts.shape[1] - 1):
            dist, s = segment_distance(ox, oy, oz, ex, ey, ez, hpts[h, j, 0], hpts[h, j, 1],
                                       hpts[h, j, 2], hpts[h, j + 1, 0], hpts[h, j + 1, 1],
                                       hpts[h, j + 1, 2])
            f = max(s * t_max * alpha, 1e-6)
            lo = max(dist - r, -0.5 * f)
            hi = min(dist + r, 0.5 * f)
            cov = (hi - lo) / f
            if cov > best:
                best = min(cov, 1.0)
                best_t = s * t_max
                best_h = h
    return best, best_t, best_h


@numba.njit(cache=True, parallel=True, fastmath=False)
def shade_kernel(origin, dirs, stype, geo, alpha, lights, d_ref, k_stretch, background, T,
                 occ, has_occ, occ_albedo, cp, geo_d, wave, bump_u, bump_v, folds, hpts, hw,
                 halb, hstart, hitems, want_flags):
    """(radiance (M,) float32, flags (M,) uint8 or (0,)) of the rays (origin (3,), unit
    dirs (M, 3)); with ``want_flags`` the bits ``F_*`` of what each ray met. Parallel over
    chunks of rays, each shaded by the serial ``_shade_rays``."""
    n = dirs.shape[0]
    out = np.empty(n, np.float32)  # every ray writes its entry
    flags = np.zeros(n if want_flags else 0, np.uint8)
    chunk = 4096
    for c in numba.prange((n + chunk - 1) // chunk):
        _shade_rays(out, flags, origin, dirs, c * chunk, min(n, (c + 1) * chunk), stype, geo,
                    alpha, lights, d_ref, k_stretch, background, T, occ, has_occ, occ_albedo,
                    cp, geo_d, wave, bump_u, bump_v, folds, hpts, hw, halb, hstart, hitems)
    return out, flags


@numba.njit(cache=True, fastmath=False)
def _shade_rays(out, flags, origin, dirs, i0, i1, stype, geo, alpha, lights, d_ref, k_stretch,
                background, T, occ, has_occ, occ_albedo, cp, geo_d, wave, bump_u, bump_v,
                folds, hpts, hw, halb, hstart, hitems):
    """Rays i0..i1 of ``shade_kernel``: fills their entries of ``out`` (and ``flags``)."""
    ox, oy, oz = origin[0], origin[1], origin[2]
    wet = cp[CP_WET] > 0.0
    ambient = cp[CP_AMBIENT]
    drape_model = cp[CP_DRAPE] > 0.0
    raised = cp[CP_RAISED] > 0.0
    n_hair = int(cp[CP_NHAIR])
    masks = flags.shape[0] > 0
    muv, mr, stain, su0, sv0, stexel = T[30], T[31], T[26], T[27], T[28], T[29]
    for i in range(i0, i1):
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        t, u, v, nx, ny, nz = surface_hit(stype, geo, ox, oy, oz, dx, dy, dz)
        drape = 0  # 1: the drape's top, 2: its cut edge
        if drape_model:
            if raised:
                t2, u2, v2, nx2, ny2, nz2 = surface_hit(stype, geo_d, ox, oy, oz, dx, dy, dz)
                u2 *= cp[CP_USCALE]
                if t2 > 0 and not inside_opening(u2 / k_stretch, v2, cp, wave):
                    drape = 1
                    t, u, v, nx, ny, nz = t2, u2, v2, nx2, ny2, nz2
                elif t > 0 and not inside_opening(u / k_stretch, v, cp, wave):
                    drape = 2
            elif t > 0 and not inside_opening(u / k_stretch, v, cp, wave):
                drape = 1
        if has_occ:
            to = capsule_hit(ox, oy, oz, dx, dy, dz, occ)
            if to < INF and (not t > 0 or to < t):
                px, py, pz = ox + to * dx, oy + to * dy, oz + to * dz
                cx, cy, cz = capsule_normal(px, py, pz, occ)
                out[i] = occ_albedo * (irradiance(px, py, pz, cx, cy, cz, lights, d_ref,
                                                     occ, False) + ambient)
                if masks:
                    flags[i] |= F_OCCLUDER
                continue
        if not t > 0:
            out[i] = background
            continue
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        cos_view = abs(dx * nx + dy * ny + dz * nz)
        foot = t * alpha / np.sqrt(max(cos_view, 0.05))
        mu = u / k_stretch
        # the wet film: shading normal tilted by its micro-relief; markers stay matte
        rough = 0.0
        sx, sy, sz = nx, ny, nz
        if wet and drape == 0 and not _marker_cover(u, v, muv, mr):
            rough = cp[CP_ROUGH]
            eux, euy, euz, evx, evy, evz = _tangents(stype, geo, nx, ny, nz)
            bu = (mu - cp[CP_BUMP_U0]) / cp[CP_BUMP_TEXEL]
            bv = (v - cp[CP_BUMP_V0]) / cp[CP_BUMP_TEXEL]
            gu = _bilinear(bump_u, bu, bv)
            gv = _bilinear(bump_v, bu, bv)
            sx, sy, sz = nx - gu * eux - gv * evx, ny - gu * euy - gv * evy, nz - gu * euz \
                - gv * evz
            sn = np.sqrt(sx * sx + sy * sy + sz * sz)
            sx, sy, sz = sx / sn, sy / sn, sz / sn
        if rough > 0.0:
            irr, spec, free = light_terms(px, py, pz, nx, ny, nz, sx, sy, sz, -dx, -dy, -dz,
                                          lights, d_ref, occ, has_occ, cp[CP_F0], rough)
        else:
            irr = irradiance(px, py, pz, nx, ny, nz, lights, d_ref, occ, has_occ)
            spec = 0.0
            free = irradiance(px, py, pz, nx, ny, nz, lights, d_ref, occ, False) \
                if (masks and has_occ) else irr
        lit = irr + ambient
        if drape == 1:  # the drape's top: folded, woven cloth
            p = cp[CP_WEAVE_MM]
            att = np.exp(-(np.pi * foot / p) ** 2)  # the weave prefiltered over the footprint
            rad = lit * cp[CP_DRAPE_ALB] * _bilinear(
                folds, (mu - cp[CP_FOLD_U0]) / cp[CP_FOLD_TEXEL],
                (v - cp[CP_FOLD_V0]) / cp[CP_FOLD_TEXEL]) * (
                1.0 + cp[CP_WEAVE] * att * np.sin(2 * np.pi * mu / p) * np.sin(2 * np.pi * v / p))
        elif drape == 2:  # its cut edge
            rad = lit * cp[CP_DRAPE_ALB] * DRAPE_WALL_SHADE
        else:
            film = 1.0 - cp[CP_F0] if rough > 0.0 else 1.0  # what the film reflects away
            rad = albedo_point(mu, v, u, v, foot, T) * lit * film + spec
        cov = 0.0
        if n_hair > 0 and drape == 0:
            cov, th, h = hair_cover(ox, oy, oz, dx, dy, dz, t, mu, v, alpha, cp, hpts, hw,
                                    hstart, hitems)
            if cov > 0.0:
                hx, hy, hz = ox + th * dx, oy + th * dy, oz + th * dz
                hirr = irradiance(hx, hy, hz, nx, ny, nz, lights, d_ref, occ, has_occ)
                rad = cov * halb[h] * (hirr + ambient) + (1.0 - cov) * rad
        out[i] = rad
        if masks:
            if spec * (1.0 - cov) > HIGHLIGHT_MIN:
                flags[i] |= F_HIGHLIGHT
            if cov > 0.0:
                flags[i] |= F_HAIR
            if drape == 0 and _on_kind(mu, v, T, BLOOD):
                flags[i] |= F_BLOOD
            if drape == 0 and stexel > 0.0 and _bilinear(stain, (mu - su0) / stexel,
                                                          (v - sv0) / stexel) < 0.97:
                flags[i] |= F_IODINE
            if free > 0.0 and irr < 0.5 * free:
                flags[i] |= F_SHADOW
            if drape > 0:
                flags[i] |= F_DRAPE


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


@numba.njit(cache=True, parallel=True)
def drape_kernel(points, uv, centre, stype, geo_d, u_scale, k_stretch, cp, wave, raised):
    """Per point (world, with its material (u, v)): under the drape (outside the opening),
    or its line of sight to the camera ``centre`` cut by the raised drape."""
    n = points.shape[0]
    blocked = np.zeros(n, np.bool_)
    for i in numba.prange(n):
        if not inside_opening(uv[i, 0], uv[i, 1], cp, wave):
            blocked[i] = True
            continue
        if raised:
            dx, dy, dz = points[i, 0] - centre[0], points[i, 1] - centre[1], \
                points[i, 2] - centre[2]
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            t2, u2, v2, nx2, ny2, nz2 = surface_hit(stype, geo_d, centre[0], centre[1],
                                                    centre[2], dx / dist, dy / dist, dz / dist)
            if t2 > 0 and t2 < dist and not inside_opening(u2 * u_scale / k_stretch, v2, cp,
                                                           wave):
                blocked[i] = True
    return blocked
