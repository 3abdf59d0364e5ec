"""A second, independent skin texture: pores, skin furrows, mottling and faint freckles.

The skin phantom's first texture (``SkinTexture`` model ``'noise'``) draws its fine
background from band-limited noise with no energy at mole scale. This model builds it from
the structures themselves, with other statistics, so that detectors tuned on one texture
can be checked on the other:

* **pores**: dark dots on a jittered square lattice, ``pore_spacing_mm`` apart (offsets of
  +-``pore_jitter`` / 2 cell: neighbours ~0.5-1 mm apart), a share ``pore_probability`` of
  the cells holding one; Gaussian profiles of half-maximum radius ``pore_radius_mm`` and
  central darkening ``pore_contrast``;
* **furrows**: the polygonal micro-relief, dark lines (Gaussian cross-section of sigma
  ``furrow_width_mm``, darkening ``furrow_contrast``) along the edges of the Voronoi cells
  of a second jittered lattice ``furrow_spacing_mm`` apart;
* **mottling**: faint pigment irregularity (std ``mottle_std``) at 1-6 mm wavelengths,
  which the first model leaves out on purpose;
* **freckles** (``place_freckles``): faint, soft, irregular pigment spots (``FRECKLE``) in a
  few clusters, kept clear of the moles: they are *not* features to find and are not in
  ``gt/skin_features.csv`` (they are in ``gt/distractors.csv``);
* moles and spots keep their ground truth but get irregular, point-symmetric outlines
  (even harmonics of amplitude up to ``mole_irregularity``), so their centroid stays the
  ground-truth centre.

Plausible sizes and contrasts: pores of the back are 0.05-0.25 mm openings; the ISIC
dermoscopy photographs in ``shared/data`` (green channel) have a fine background texture
of 1-3 % std and moles 0.4-0.9 darker than the skin around them. The pores, furrows and
mottling are rasterized into the texture's ``fine`` raster (multiplicative, texel
``texel_mm``), prefiltered by a Gaussian of half a texel, so rendering costs the same as
with the first model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from opticnav.phantom._options import integer, number, pair


@dataclass(frozen=True)
class PoresModel:
    """Parameters of the 'pores' texture (validated; mm, relative darkenings)."""

    pore_spacing_mm: float = 0.75
    pore_jitter: float = 0.6
    pore_probability: float = 0.9
    pore_radius_mm: tuple[float, float] = (0.035, 0.08)
    pore_contrast: tuple[float, float] = (0.12, 0.35)
    furrow_spacing_mm: float = 1.1
    furrow_width_mm: float = 0.03
    furrow_contrast: float = 0.07
    mottle_std: float = 0.03
    tone_std: float = 0.05
    freckles_per_cm2: float = 0.3
    freckle_diameter_mm: tuple[float, float] = (1.0, 3.5)
    freckle_contrast: tuple[float, float] = (0.04, 0.12)
    freckle_clusters: int = 5
    mole_irregularity: float = 0.12

    def __post_init__(self):
        own = "PoresModel"
        for name, lo, hi in (("pore_spacing_mm", 0.2, 3.0), ("furrow_spacing_mm", 0.2, 5.0),
                             ("pore_jitter", 0.0, 1.0), ("pore_probability", 0.0, 1.0),
                             ("furrow_width_mm", 0.005, 0.2), ("furrow_contrast", 0.0, 0.3),
                             ("mottle_std", 0.0, 0.3), ("tone_std", 0.0, 0.3),
                             ("freckles_per_cm2", 0.0, 5.0), ("mole_irregularity", 0.0, 0.25)):
            object.__setattr__(self, name, number(own, name, getattr(self, name), lo, hi))
        for name, lo, hi in (("pore_radius_mm", 0.01, 0.3), ("pore_contrast", 0.0, 0.8),
                             ("freckle_diameter_mm", 0.5, 8.0), ("freckle_contrast", 0.0, 0.5)):
            object.__setattr__(self, name, pair(own, name, getattr(self, name), lo, hi))
        integer(own, "freckle_clusters", self.freckle_clusters, 1, 100)


def _jittered_sites(u0, v0, nu, nv, cell, jitter, probability, rng):
    """(nv, nu, 2) site per lattice cell (NaN where the cell holds none)."""
    off = (rng.random((nv, nu, 2)) - 0.5) * jitter + 0.5
    iu, iv = np.meshgrid(np.arange(nu), np.arange(nv))
    sites = np.stack([u0 + (iu + off[..., 0]) * cell, v0 + (iv + off[..., 1]) * cell], axis=-1)
    sites[rng.random((nv, nu)) >= probability] = np.nan
    return sites


@numba.njit(cache=True, parallel=True)
def _splat_pores(fine, u0, v0, texel, sv0, cell, sites, radius, contrast, sigma_f):
    """fine *= (1 - darkening) of every pore (sites on a lattice of rows from ``sv0``, one
    site per cell), prefiltered by a Gaussian of ``sigma_f``. Parallel over raster rows:
    each sums the pores of the lattice rows near it (no races)."""
    h, w = fine.shape
    nv, nu = sites.shape[0], sites.shape[1]
    reach_max = 3.5 * np.sqrt((radius.max() / 1.1774) ** 2 + sigma_f * sigma_f)
    for r in numba.prange(h):
        v = v0 + r * texel
        a0 = max(0, int(np.floor((v - reach_max - sv0) / cell)) - 1)
        a1 = min(nv - 1, int(np.floor((v + reach_max - sv0) / cell)) + 1)
        for iv in range(a0, a1 + 1):
            for iu in range(nu):
                su = sites[iv, iu, 0]
                if not np.isfinite(su):
                    continue
                sv = sites[iv, iu, 1]
                s0 = (radius[iv, iu] / 1.1774) ** 2
                s2 = s0 + sigma_f * sigma_f
                reach = 3.5 * np.sqrt(s2)
                if abs(sv - v) > reach:
                    continue
                amp = contrast[iv, iu] * s0 / s2
                c0 = max(0, int(np.floor((su - reach - u0) / texel)))
                c1 = min(w - 1, int(np.ceil((su + reach - u0) / texel)))
                dv2 = (sv - v) ** 2
                for c in range(c0, c1 + 1):
                    du = u0 + c * texel - su
                    fine[r, c] *= 1.0 - amp * np.exp(-(du * du + dv2) / (2.0 * s2))
    return fine


@numba.njit(cache=True, parallel=True)
def _furrows(fine, u0, v0, texel, su0, sv0, cell, sites, depth, warp_u, warp_v, warp_texel,
             width, contrast, sigma_f):
    """fine *= (1 - darkening) of the Voronoi edges of ``sites`` (lattice origin su0, sv0),
    each edge as dark as the mean ``depth`` of its two sites, the plane warped by the
    displacement rasters (so the edges are not straight)."""
    h, w = fine.shape
    nv, nu = sites.shape[0], sites.shape[1]
    s2 = width * width + sigma_f * sigma_f
    amp = contrast * width / np.sqrt(s2)
    wh, ww = warp_u.shape
    for r in numba.prange(h):
        for c in range(w):
            # warped position (bilinear displacement, texel [0, 0] at (u0, v0))
            x = min(max(c * texel / warp_texel, 0.0), ww - 1.000001)
            y = min(max(r * texel / warp_texel, 0.0), wh - 1.000001)
            ix, iy = int(x), int(y)
            fx, fy = x - ix, y - iy
            du = ((warp_u[iy, ix] * (1 - fx) + warp_u[iy, ix + 1] * fx) * (1 - fy)
                  + (warp_u[iy + 1, ix] * (1 - fx) + warp_u[iy + 1, ix + 1] * fx) * fy)
            dv = ((warp_v[iy, ix] * (1 - fx) + warp_v[iy, ix + 1] * fx) * (1 - fy)
                  + (warp_v[iy + 1, ix] * (1 - fx) + warp_v[iy + 1, ix + 1] * fx) * fy)
            u = u0 + c * texel + du
            v = v0 + r * texel + dv
            ju = int(np.floor((u - su0) / cell))
            jv = int(np.floor((v - sv0) / cell))
            # nearest site
            best = 1e30
            bu = bv = 0.0
            bd = 1.0
            for dj in range(-1, 2):
                for di in range(-1, 2):
                    a, b = jv + dj, ju + di
                    if 0 <= a < nv and 0 <= b < nu:
                        x, y = sites[a, b, 0], sites[a, b, 1]
                        d2 = (x - u) ** 2 + (y - v) ** 2
                        if d2 < best:
                            best, bu, bv, bd = d2, x, y, depth[a, b]
            # distance to the nearest bisector (the cell's edge), and that edge's depth
            edge = 1e30
            ed = 1.0
            for dj in range(-1, 2):
                for di in range(-1, 2):
                    a, b = jv + dj, ju + di
                    if 0 <= a < nv and 0 <= b < nu:
                        x, y = sites[a, b, 0], sites[a, b, 1]
                        ex, ey = x - bu, y - bv
                        n = np.sqrt(ex * ex + ey * ey)
                        if n < 1e-9:
                            continue
                        d = ((x + bu) * 0.5 - u) * ex / n + ((y + bv) * 0.5 - v) * ey / n
                        if d < edge:
                            edge = d
                            ed = 0.5 * (bd + depth[a, b])
            fine[r, c] *= 1.0 - ed * amp * np.exp(-edge * edge / (2.0 * s2))
    return fine


def pores_raster(shape, origin_mm, texel_mm: float, model: PoresModel,
                 rng: np.random.Generator, *, band_limited_noise, mottle_weight) -> np.ndarray:
    """The multiplicative fine raster (H, W) float32 of pores, furrows and mottling.

    ``origin_mm`` is the (u, v) of texel [0, 0]; ``band_limited_noise`` and
    ``mottle_weight`` are the noise generator and spectral weight of ``skin_texture``.
    """
    h, w = shape
    u0, v0 = origin_mm
    sigma_f = 0.5 * texel_mm
    fine = np.ones((h, w), np.float64)
    # pores
    cell = model.pore_spacing_mm
    nu = int(math.ceil(w * texel_mm / cell)) + 2
    nv = int(math.ceil(h * texel_mm / cell)) + 2
    sites = _jittered_sites(u0 - cell, v0 - cell, nu, nv, cell, model.pore_jitter,
                            model.pore_probability, rng)
    radius = rng.uniform(*model.pore_radius_mm, size=(nv, nu))
    contrast = rng.uniform(*model.pore_contrast, size=(nv, nu))
    _splat_pores(fine, u0, v0, texel_mm, v0 - cell, cell, sites, radius, contrast, sigma_f)
    # furrows
    fc = model.furrow_spacing_mm
    fnu = int(math.ceil(w * texel_mm / fc)) + 4
    fnv = int(math.ceil(h * texel_mm / fc)) + 4
    fsites = _jittered_sites(u0 - 2 * fc, v0 - 2 * fc, fnu, fnv, fc, 0.9, 1.0, rng)
    depth = rng.uniform(0.3, 1.3, size=(fnv, fnu))
    wt = 0.25  # displacement raster: ~0.25 fc std, wavelengths of about a cell
    wshape = (int(math.ceil(h * texel_mm / wt)) + 2, int(math.ceil(w * texel_mm / wt)) + 2)
    warp = [0.25 * fc * band_limited_noise(wshape, wt, rng, lambda f: np.exp(
        -0.5 * (np.log(np.maximum(f, 1e-6) * fc) / 0.5) ** 2)).astype(np.float64)
        for _ in range(2)]
    _furrows(fine, u0, v0, texel_mm, u0 - 2 * fc, v0 - 2 * fc, fc, fsites, depth, warp[0],
             warp[1], wt, model.furrow_width_mm, model.furrow_contrast, sigma_f)
    out = fine.astype(np.float32)
    if model.mottle_std > 0:
        out *= 1.0 + np.float32(model.mottle_std) * band_limited_noise(
            (h, w), texel_mm, rng, mottle_weight)
    return out


def mottle_weight(f: np.ndarray) -> np.ndarray:
    """Spectral weight of the mottling, f in cycles/mm: wavelengths ~1-6 mm."""
    return np.exp(-0.5 * (np.log(np.maximum(f, 1e-6) / 0.4) / 0.5) ** 2)
