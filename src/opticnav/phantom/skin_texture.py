"""Procedural skin albedo in surface millimetres (u, v), with exact feature positions.

The albedo of the skin patch is the product of

* a smooth low-frequency tone (wavelengths >= ~30 mm, a few per cent),
* a pre-rasterized fine background texture (pores, furrows: band-limited noise with
  its energy at 0.2-1.3 mm wavelengths and almost none at mole scale, 1-8 mm, so
  that the background itself makes no mole-like blobs but plenty of weak texture),
  looked up bilinearly (texel ``texel_mm`` <= 0.05 mm),
* the features, evaluated analytically at every ray: soft-edged dark elliptical
  discs (``kind`` ``mole``: darker, sharper, darker centre; ``spot``: pigment spots,
  fainter and softer). A uniform grid of cells lists the features overlapping each
  cell, so each ray only tests the few features near it.

A second, independent model (``model="pores"``, ``opticnav.phantom.skin_pores``) builds
the fine raster from pores, furrows and mottling instead, adds faint freckles and gives the
moles irregular (point-symmetric) outlines. Marks that are not features to find
(``marks``: freckles, and the surgery conditions' blood drops) are rendered by the same
elliptical-disc code but kept apart from ``features``.

Bright adhesive skin markers (flat white discs with a sharp edge) are painted on top.
Their edge is prefiltered analytically over the ray's footprint on the surface (a
linear coverage ramp one footprint wide), so the marker edge is antialiased beyond
what supersampling alone gives. Outside the skin patch lies a dark surgical drape.

Coordinates: a feature's (u, v) is its centre on the surface (mm); ``diameter_mm``
is the equivalent diameter ``2 * sqrt(a * b)`` of its ellipse at half contrast (of the
base ellipse, before any irregular outline).
All randomness comes from the ``rng`` passed in.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numba
import numpy as np
import scipy.fft

from opticnav.phantom.skin_pores import PoresModel, mottle_weight, pores_raster

MOLE, SPOT, FRECKLE, BLOOD = 0, 1, 2, 3
KIND_NAMES = ("mole", "spot", "freckle", "blood")
#: the kinds that are skin features to find (gt/skin_features.csv)
FEATURE_KINDS = (MOLE, SPOT)
MODELS = ("noise", "pores")

# Nominal albedos (radiance at unit irradiance).
SKIN_ALBEDO = 0.47
DRAPE_ALBEDO = 0.16
MARKER_ALBEDO = 0.93


@dataclass(frozen=True)
class SkinFeatures:
    """Moles and pigment spots, one entry per feature (arrays of equal length N)."""

    uv_mm: np.ndarray  # (N, 2) centres
    semi_major_mm: np.ndarray  # (N,) a, at half contrast
    semi_minor_mm: np.ndarray  # (N,) b
    angle_rad: np.ndarray  # (N,) orientation of the major axis from +u
    edge_mm: np.ndarray  # (N,) width of the soft edge (10-90 %)
    contrast: np.ndarray  # (N,) relative darkening at the centre, 0..1
    core: np.ndarray  # (N,) darkening falls to contrast * (1 - core) at the rim
    kind: np.ndarray  # (N,) int, MOLE, SPOT, FRECKLE or BLOOD
    #: (N, 6) irregular outline (a2, p2, a3, p3, a4, p4): the boundary's radius is divided
    #: by 1 + sum_k a_k cos(k theta + p_k); None = elliptic. a3 = 0 keeps the centroid.
    shape: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.uv_mm)

    @property
    def shape_or_zeros(self) -> np.ndarray:
        return (np.zeros((len(self), 6)) if self.shape is None
                else np.ascontiguousarray(self.shape, np.float64).reshape(-1, 6))

    @property
    def reach_mm(self) -> np.ndarray:
        """(N,) radius beyond which a feature has no effect (outline and soft edge)."""
        sh = self.shape_or_zeros
        grow = 1.0 / np.maximum(1.0 - np.abs(sh[:, 0::2]).sum(axis=1), 0.2)
        return self.semi_major_mm * grow + self.edge_mm

    @staticmethod
    def concat(*parts: SkinFeatures) -> SkinFeatures:
        parts = [p for p in parts if p is not None]
        cat = np.concatenate
        return SkinFeatures(
            cat([p.uv_mm.reshape(-1, 2) for p in parts]),
            *(cat([getattr(p, f) for p in parts]) for f in
              ("semi_major_mm", "semi_minor_mm", "angle_rad", "edge_mm", "contrast", "core")),
            cat([p.kind for p in parts]).astype(np.int64),
            cat([p.shape_or_zeros for p in parts]))

    @staticmethod
    def empty() -> SkinFeatures:
        z = np.zeros(0)
        return SkinFeatures(np.zeros((0, 2)), z, z, z, z, z, z, np.zeros(0, np.int64))

    @property
    def diameter_mm(self) -> np.ndarray:
        return 2.0 * np.sqrt(self.semi_major_mm * self.semi_minor_mm)

    @property
    def kind_names(self) -> list[str]:
        return [KIND_NAMES[k] for k in self.kind]


@dataclass(frozen=True)
class SkinMarkers:
    """Adhesive skin markers: flat bright discs, centres (M, 2) mm and diameters (M,) mm."""

    uv_mm: np.ndarray
    diameter_mm: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_mm)


# -- background rasters -----------------------------------------------------------

def _band_limited_noise(shape, texel_mm, rng, weight_fn, *, absolute: bool = False
                        ) -> np.ndarray:
    """Gaussian noise (float32, zero mean) whose power spectrum is ``weight_fn(f)``.

    Unit std, or with ``absolute``, the std that the part of the spectrum the grid can
    hold (below its Nyquist frequency) carries out of a unit-std full spectrum: a coarse
    grid then holds a low-passed version of the same texture, not a rescaled one.
    """
    h, w = shape
    white = rng.standard_normal((h, w), dtype=np.float32)
    spec = scipy.fft.rfft2(white, workers=1)
    fy = np.fft.fftfreq(h, d=texel_mm).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(w, d=texel_mm).astype(np.float32)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    spec *= np.sqrt(weight_fn(f)).astype(np.float32)
    out = scipy.fft.irfft2(spec, s=(h, w), workers=1).astype(np.float32)
    out -= out.mean()
    if absolute:
        fr = np.linspace(0.0, 50.0, 200_001)
        full = np.sum(weight_fn(fr) * 2 * np.pi * fr) * (fr[1] - fr[0])  # integral of W d2f
        return out / np.float32(np.sqrt(full * texel_mm * texel_mm))
    sd = float(out.std())
    return out / sd if sd > 0 else out


def _fine_weight(f: np.ndarray) -> np.ndarray:
    """Spectral weight of the fine texture, f in cycles/mm.

    Pores and furrows at 0.2-1.3 mm wavelengths (peak ~0.45 mm); the mole scale
    (f < ~0.6 cycles/mm) is suppressed by a steep high-pass.
    """
    peak = np.exp(-0.5 * (np.log(np.maximum(f, 1e-6) / 2.2) / 0.45) ** 2)
    highpass = 1.0 / (1.0 + (0.8 / np.maximum(f, 0.05)) ** 8)
    lowpass = 1.0 / (1.0 + (f / 5.0) ** 8)  # nothing the sub-pixel rays cannot resolve
    return peak * highpass * lowpass


def _tone_weight(f: np.ndarray) -> np.ndarray:
    """Low-frequency tone: wavelengths beyond ~30 mm."""
    return np.exp(-0.5 * (f / 0.02) ** 2) * (f > 0)


def _tone_weight_pores(f: np.ndarray) -> np.ndarray:
    """The 'pores' model's tone: wavelengths beyond ~20 mm."""
    return np.exp(-0.5 * (f / 0.03) ** 2) * (f > 0)


@dataclass(frozen=True)
class SkinTexture:
    """A skin patch: background rasters, features and markers, in surface mm.

    ``patch_mm`` = (u_min, u_max, v_min, v_max) of the exposed skin; outside it, drape.
    """

    patch_mm: tuple[float, float, float, float]
    features: SkinFeatures
    markers: SkinMarkers
    fine: np.ndarray  # (H, W) float32, multiplicative, ~1
    fine_origin_mm: tuple[float, float]  # (u, v) of texel [0, 0]
    texel_mm: float
    tone: np.ndarray  # (h, w) float32, multiplicative, ~1
    tone_origin_mm: tuple[float, float]
    tone_texel_mm: float
    cell_mm: float
    cell_origin_mm: tuple[float, float]
    cell_shape: tuple[int, int]  # (n_v, n_u)
    cell_start: np.ndarray  # (n_v * n_u + 1,) int64, CSR
    cell_items: np.ndarray  # int64 feature indices
    skin_albedo: float = SKIN_ALBEDO
    drape_albedo: float = DRAPE_ALBEDO
    marker_albedo: float = MARKER_ALBEDO
    #: rendered like the features but not features to find: freckles, blood drops
    marks: SkinFeatures | None = None
    model: str = "noise"
    #: multiplicative stain raster on the skin (iodine), its origin and texel; None: clean
    stain: np.ndarray | None = None
    stain_origin_mm: tuple[float, float] = (0.0, 0.0)
    stain_texel_mm: float = 0.0

    # -- construction ------------------------------------------------------------
    @staticmethod
    def generate(patch_mm, *, n_features: int, n_markers: int, rng: np.random.Generator,
                 marker_diameter_mm=(8.0, 12.0), texel_mm: float = 0.05,
                 fine_std: float = 0.035, tone_std: float = 0.04,
                 marker_separation_mm: float = 30.0, model: str = "noise",
                 pores: PoresModel | None = None, pad_mm: float = 2.0) -> SkinTexture:
        """Random skin patch with ``n_features`` moles/spots and ``n_markers`` markers.

        ``model``: ``'noise'`` (band-limited fine noise of std ``fine_std``) or ``'pores'``
        (``pores``, default ``PoresModel()``: pores, furrows, mottling, freckles; its own
        tone std replaces ``tone_std``). The rasters reach ``pad_mm`` beyond the patch.
        """
        u0, u1, v0, v1 = (float(x) for x in patch_mm)
        if not (u1 > u0 and v1 > v0):
            raise ValueError("patch_mm: need u_max > u_min and v_max > v_min")
        if not 0.005 <= texel_mm <= 1.0:
            raise ValueError("texel_mm: in [0.005, 1]")
        if n_features < 0 or n_markers < 0:
            raise ValueError("n_features, n_markers: must be >= 0")
        if model not in MODELS:
            raise ValueError(f"model: one of {MODELS}, got {model!r}")
        if pores is not None and not isinstance(pores, PoresModel):
            raise ValueError("pores: None or a PoresModel")
        markers = _place_markers((u0, u1, v0, v1), n_markers, rng, marker_diameter_mm,
                                 marker_separation_mm)
        grow = 1.0
        if model == "pores":
            pores = PoresModel() if pores is None else pores
            grow = 1.0 / (1.0 - pores.mole_irregularity)
        features = _place_features((u0, u1, v0, v1), n_features, rng, markers, grow=grow)
        marks = None
        if model == "pores":
            features = irregular(features, pores.mole_irregularity, rng, odd=False)
            marks = place_freckles((u0, u1, v0, v1), pores, rng, features, markers)
            tone_std = pores.tone_std

        # Fine texture over the patch plus a small border (the drape edge is soft).
        pad = float(pad_mm)
        nw = int(np.ceil((u1 - u0 + 2 * pad) / texel_mm)) + 2
        nh = int(np.ceil((v1 - v0 + 2 * pad) / texel_mm)) + 2
        if nw * nh > 120_000_000:
            raise ValueError(f"texture of {nh}x{nw} texels is too large: raise texel_mm")
        if model == "noise":
            fine = 1.0 + fine_std * _band_limited_noise((nh, nw), texel_mm, rng, _fine_weight,
                                                         absolute=True)
            tone_weight = _tone_weight
        else:
            fine = pores_raster((nh, nw), (u0 - pad, v0 - pad), texel_mm, pores, rng,
                                band_limited_noise=_band_limited_noise,
                                mottle_weight=mottle_weight)
            tone_weight = _tone_weight_pores
        tone_texel = 1.0
        tw = int(np.ceil((u1 - u0 + 2 * pad) / tone_texel)) + 2
        th = int(np.ceil((v1 - v0 + 2 * pad) / tone_texel)) + 2
        # generate on a larger periodic canvas so the tone is not forced periodic
        big = _band_limited_noise((2 * th, 2 * tw), tone_texel, rng, tone_weight)[:th, :tw]
        big = (big - big.mean()) / max(float(big.std()), 1e-12)
        tone = (1.0 + tone_std * big).astype(np.float32)

        cell = 4.0
        cell_origin = (u0 - cell, v0 - cell)
        ncu = int(np.ceil((u1 - u0 + 2 * cell) / cell)) + 1
        ncv = int(np.ceil((v1 - v0 + 2 * cell) / cell)) + 1
        start, items = _build_cells(SkinFeatures.concat(features, marks), cell_origin, cell,
                                    ncu, ncv)
        return SkinTexture(
            patch_mm=(u0, u1, v0, v1), features=features, markers=markers,
            fine=np.ascontiguousarray(fine, dtype=np.float32),
            fine_origin_mm=(u0 - pad, v0 - pad), texel_mm=float(texel_mm),
            tone=tone, tone_origin_mm=(u0 - pad, v0 - pad), tone_texel_mm=tone_texel,
            cell_mm=cell, cell_origin_mm=cell_origin, cell_shape=(ncv, ncu),
            cell_start=start, cell_items=items, marks=marks, model=model)

    @property
    def all_marks(self) -> SkinFeatures:
        """The features followed by the other marks: the kernel's disc list."""
        return SkinFeatures.concat(self.features, self.marks)

    def with_additions(self, *, marks: SkinFeatures | None = None,
                       stain: tuple[np.ndarray, tuple[float, float], float] | None = None
                       ) -> SkinTexture:
        """This texture with more marks (appended to ``marks``) and/or a stain raster
        (raster, origin (u, v) mm, texel mm); the cell lists rebuilt."""
        new_marks = SkinFeatures.concat(self.marks, marks) if marks is not None else self.marks
        all_marks = SkinFeatures.concat(self.features, new_marks)
        ncv, ncu = self.cell_shape
        start, items = _build_cells(all_marks, self.cell_origin_mm, self.cell_mm, ncu, ncv)
        kw = {}
        if stain is not None:
            kw = dict(stain=np.ascontiguousarray(stain[0], np.float32),
                      stain_origin_mm=(float(stain[1][0]), float(stain[1][1])),
                      stain_texel_mm=float(stain[2]))
        return dataclasses.replace(self, marks=new_marks, cell_start=start, cell_items=items,
                                   **kw)

    # -- evaluation --------------------------------------------------------------
    def albedo(self, u_mm, v_mm, footprint_mm=None, *, markers: bool = True,
               marker_uv_mm: np.ndarray | None = None) -> np.ndarray:
        """Albedo (M,) float32 at surface points (u_mm, v_mm) (material coordinates).

        ``footprint_mm`` (M,) is each ray's footprint on the surface (antialiasing of
        the marker edges, widening of sharp mole edges); default 0.05 mm.
        ``marker_uv_mm`` overrides the marker centres.
        """
        u = np.ascontiguousarray(u_mm, dtype=np.float64).ravel()
        v = np.ascontiguousarray(v_mm, dtype=np.float64).ravel()
        fw = (np.full(u.shape, 0.05) if footprint_mm is None
              else np.ascontiguousarray(footprint_mm, dtype=np.float64).ravel())
        return self.albedo_split(u, v, u, v, fw, markers=markers, marker_uv_mm=marker_uv_mm)

    def albedo_split(self, u_mm, v_mm, mu_mm, mv_mm, footprint_mm, *, markers: bool = True,
                     marker_uv_mm: np.ndarray | None = None) -> np.ndarray:
        """Albedo with separate coordinates for the skin (u, v) and the markers (mu, mv).

        On a stretching surface (breathing cylinder) the skin is evaluated in material
        coordinates while the rigid stickers use the surface's current coordinates.
        """
        return _albedo_kernel(
            np.ascontiguousarray(u_mm, np.float64), np.ascontiguousarray(v_mm, np.float64),
            np.ascontiguousarray(mu_mm, np.float64), np.ascontiguousarray(mv_mm, np.float64),
            np.ascontiguousarray(footprint_mm, np.float64),
            self.kernel_args(markers=markers, marker_uv_mm=marker_uv_mm))

    def kernel_args(self, *, markers: bool = True, marker_uv_mm: np.ndarray | None = None,
                    no_drape: bool = False) -> tuple:
        """The texture as a tuple for the numba function ``albedo_point`` (``no_drape``:
        skin everywhere, for a drape drawn by the caller)."""
        f = self.all_marks
        m_uv = self.markers.uv_mm if marker_uv_mm is None else np.asarray(marker_uv_mm, float)
        m_r = 0.5 * self.markers.diameter_mm
        if not markers:
            m_uv = np.zeros((0, 2))
            m_r = np.zeros(0)
        f64 = np.float64
        stain = (np.ones((2, 2), np.float32) if self.stain is None
                 else np.ascontiguousarray(self.stain, np.float32))
        patch = (np.array([-1e9, 1e9, -1e9, 1e9]) if no_drape
                 else np.array(self.patch_mm, f64))
        return (
            patch,
            self.fine, f64(self.fine_origin_mm[0]), f64(self.fine_origin_mm[1]),
            f64(self.texel_mm),
            self.tone, f64(self.tone_origin_mm[0]), f64(self.tone_origin_mm[1]),
            f64(self.tone_texel_mm),
            f64(self.cell_origin_mm[0]), f64(self.cell_origin_mm[1]), f64(self.cell_mm),
            np.int64(self.cell_shape[0]), np.int64(self.cell_shape[1]),
            self.cell_start, self.cell_items,
            np.ascontiguousarray(f.uv_mm, f64).reshape(-1, 2),
            np.ascontiguousarray(f.semi_major_mm, f64), np.ascontiguousarray(f.semi_minor_mm, f64),
            np.cos(f.angle_rad).astype(f64), np.sin(f.angle_rad).astype(f64),
            np.ascontiguousarray(f.edge_mm, f64), np.ascontiguousarray(f.contrast, f64),
            np.ascontiguousarray(f.core, f64), f.shape_or_zeros,
            np.ascontiguousarray(f.kind, np.int64), stain,
            f64(self.stain_origin_mm[0]), f64(self.stain_origin_mm[1]),
            f64(self.stain_texel_mm if self.stain is not None else 0.0),
            np.ascontiguousarray(m_uv, f64).reshape(-1, 2), np.ascontiguousarray(m_r, f64),
            f64(self.skin_albedo), f64(self.drape_albedo), f64(self.marker_albedo))

    def image(self, height_px: int, width_px: int, *, mm_per_px: float,
              origin_mm: tuple[float, float] | None = None, supersample: int = 2,
              markers: bool = True) -> np.ndarray:
        """Orthographic (H, W) float32 albedo image; pixel (c, r) centre at
        ``origin_mm + ((c + 0.5), (r + 0.5)) * mm_per_px``, box-integrated over
        ``supersample x supersample`` sub-pixels. ``origin_mm`` defaults to the patch corner."""
        if origin_mm is None:
            origin_mm = (self.patch_mm[0], self.patch_mm[2])
        s = int(supersample)
        off = (np.arange(s) + 0.5) / s
        us = origin_mm[0] + (np.arange(width_px)[:, None] + off[None, :]).ravel() * mm_per_px
        out = np.empty((height_px, width_px), np.float32)
        band = max(1, 400_000 // (width_px * s * s))
        for r0 in range(0, height_px, band):
            r1 = min(height_px, r0 + band)
            vs = origin_mm[1] + (np.arange(r0, r1)[:, None] + off[None, :]).ravel() * mm_per_px
            uu, vv = np.meshgrid(us, vs)
            a = self.albedo(uu.ravel(), vv.ravel(), np.full(uu.size, mm_per_px / s),
                            markers=markers)
            out[r0:r1] = a.reshape(r1 - r0, s, width_px, s).mean(axis=(1, 3))
        return out


def skin_texture_image(height_px: int, width_px: int, *, mm_per_px: float,
                       rng: np.random.Generator, n_features: int | None = None,
                       n_markers: int = 0, supersample: int = 2) -> np.ndarray:
    """A flat skin-patch albedo image (H, W) float32 in [0, 1], filling the whole image.

    Feature density defaults to the phantom's (~275 moles/spots on 250 x 180 mm).
    For the ground truth too, use ``SkinTexture.generate(...)`` and ``.image(...)``.
    """
    if height_px <= 0 or width_px <= 0 or not mm_per_px > 0:
        raise ValueError("height_px, width_px, mm_per_px: must be > 0")
    w_mm, h_mm = width_px * mm_per_px, height_px * mm_per_px
    if n_features is None:
        n_features = int(round(275 * w_mm * h_mm / (250.0 * 180.0)))
    tex = SkinTexture.generate((0.0, w_mm, 0.0, h_mm), n_features=n_features,
                               n_markers=n_markers, rng=rng,
                               texel_mm=float(np.clip(mm_per_px / (2 * supersample), 0.04, 0.5)))
    img = tex.image(height_px, width_px, mm_per_px=mm_per_px, supersample=supersample)
    return np.clip(img, 0.0, 1.0)


# -- placement ----------------------------------------------------------------------

def _place_markers(patch, n, rng, diam_range, separation_mm) -> SkinMarkers:
    u0, u1, v0, v1 = patch
    d_lo, d_hi = diam_range
    margin = 0.5 * d_hi + 8.0
    uv, diam = [], []
    sep = separation_mm
    tries = 0
    while len(uv) < n:
        tries += 1
        if tries > 20000:
            sep *= 0.8  # crowded patch: relax (never below a marker diameter)
            tries = 0
            if sep < d_hi + 2:
                raise ValueError("cannot place the markers apart: patch too small")
        p = np.array([rng.uniform(u0 + margin, u1 - margin), rng.uniform(v0 + margin, v1 - margin)])
        if uv and np.min(np.linalg.norm(np.array(uv) - p, axis=1)) < sep:
            continue
        uv.append(p)
        diam.append(rng.uniform(d_lo, d_hi))
    return SkinMarkers(np.array(uv, float).reshape(-1, 2), np.array(diam, float))


def _place_features(patch, n, rng, markers: SkinMarkers, *, grow: float = 1.0
                    ) -> SkinFeatures:
    """Non-overlapping moles/spots, 0.8-4 mm, skewed to small, away from the markers
    (``grow``: room for outlines up to that many times the semi-major axis)."""
    u0, u1, v0, v1 = patch
    kind = np.where(rng.random(n) < 0.45, MOLE, SPOT)
    diam = 0.8 + 3.2 * rng.beta(1.3, 3.2, size=n)
    diam = np.sort(diam)[::-1]  # place the big ones first
    aspect = np.where(kind == MOLE, rng.uniform(1.0, 1.2, n), rng.uniform(1.0, 1.4, n))
    a = 0.5 * diam * np.sqrt(aspect)
    b = 0.5 * diam / np.sqrt(aspect)
    angle = rng.uniform(0, np.pi, n)
    edge = np.where(kind == MOLE, rng.uniform(0.12, 0.35, n), rng.uniform(0.3, 0.9, n))
    edge = np.minimum(edge, 1.2 * b)
    contrast = np.where(kind == MOLE, rng.uniform(0.25, 0.6, n), rng.uniform(0.07, 0.28, n))
    core = np.where(kind == MOLE, rng.uniform(0.0, 0.35, n), rng.uniform(0.0, 0.15, n))
    centres = np.empty((n, 2))
    reach = a * grow + edge  # radius beyond which a feature has no effect
    grid: dict[tuple[int, int], list[int]] = {}
    g = 6.0
    for i in range(n):
        for _ in range(5000):
            m = reach[i] + 3.0
            p = np.array([rng.uniform(u0 + m, u1 - m), rng.uniform(v0 + m, v1 - m)])
            if len(markers) and np.any(np.linalg.norm(markers.uv_mm - p, axis=1)
                                       < 0.5 * markers.diameter_mm + reach[i] + 3.0):
                continue
            ci, cj = int(p[0] // g), int(p[1] // g)
            ok = True
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    for k in grid.get((ci + di, cj + dj), ()):
                        if np.hypot(*(centres[k] - p)) < reach[i] + reach[k] + 0.5:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                centres[i] = p
                grid.setdefault((ci, cj), []).append(i)
                break
        else:
            raise ValueError("cannot place the skin features apart: patch too small")
    order = rng.permutation(n)  # ids in random order, not by size
    return SkinFeatures(centres[order], a[order], b[order], angle[order], edge[order],
                        contrast[order], core[order], kind[order].astype(np.int64))


def irregular(features: SkinFeatures, amplitude: float, rng, *, odd: bool) -> SkinFeatures:
    """The features with random irregular outlines, harmonics 2 and 4 (and 3 if ``odd``)
    of amplitudes up to ``amplitude`` (their sum at most ``amplitude``)."""
    n = len(features)
    a = rng.uniform(0.0, 1.0, (n, 3))
    if not odd:
        a[:, 1] = 0.0
    a *= amplitude / np.maximum(a.sum(axis=1, keepdims=True), 1e-12) * rng.uniform(0, 1, (n, 1))
    p = rng.uniform(0.0, 2 * np.pi, (n, 3))
    shape = np.stack([a[:, 0], p[:, 0], a[:, 1], p[:, 1], a[:, 2], p[:, 2]], axis=1)
    return SkinFeatures(features.uv_mm, features.semi_major_mm, features.semi_minor_mm,
                        features.angle_rad, features.edge_mm, features.contrast, features.core,
                        features.kind, shape)


def place_clear(patch, radius_mm, rng, *, obstacles_uv, obstacles_r, clearance_mm: float,
                centres=None, spread_mm: float = 0.0, tries: int = 200):
    """Positions for marks of ``radius_mm`` (N,) on the patch, each at least
    ``clearance_mm`` beyond every obstacle (centres (K, 2), radii (K,)) and clear of the
    marks placed before it; uniform, or around random ``centres`` (normal, ``spread_mm``).
    Returns (uv (M, 2), kept indices (M,)): marks with no room after ``tries`` are dropped."""
    u0, u1, v0, v1 = patch
    obst_uv = np.asarray(obstacles_uv, float).reshape(-1, 2)
    obst_r = np.asarray(obstacles_r, float).reshape(-1)
    uv, keep, placed_r = [], [], []
    for i, r in enumerate(np.asarray(radius_mm, float)):
        for _ in range(tries):
            if centres is None:
                p = np.array([rng.uniform(u0, u1), rng.uniform(v0, v1)])
            else:
                p = centres[rng.integers(len(centres))] + rng.normal(0.0, spread_mm, 2)
            if not (u0 + r + 1 < p[0] < u1 - r - 1 and v0 + r + 1 < p[1] < v1 - r - 1):
                continue
            if len(obst_r) and np.any(np.hypot(*(obst_uv - p).T) < obst_r + r + clearance_mm):
                continue
            if uv and np.any(np.hypot(*(np.array(uv) - p).T) < np.array(placed_r) + r + 1.0):
                continue
            uv.append(p)
            keep.append(i)
            placed_r.append(r)
            break
    return np.array(uv, float).reshape(-1, 2), np.array(keep, np.int64)


def place_freckles(patch, model: PoresModel, rng, features: SkinFeatures,
                   markers: SkinMarkers, *, clearance_mm: float = 2.5) -> SkinFeatures:
    """Faint irregular freckles (``FRECKLE``) in ``model.freckle_clusters`` clusters, at
    least ``clearance_mm`` beyond the reach of every feature and marker (so that a detected
    freckle is never taken for a mole nearby), and apart from each other."""
    u0, u1, v0, v1 = patch
    area_cm2 = (u1 - u0) * (v1 - v0) / 100.0
    n = int(rng.poisson(model.freckles_per_cm2 * area_cm2))
    diam = rng.uniform(*model.freckle_diameter_mm, size=n)
    centres = np.stack([rng.uniform(u0, u1, model.freckle_clusters),
                        rng.uniform(v0, v1, model.freckle_clusters)], axis=1)
    uv, keep = place_clear(
        patch, 0.5 * diam * 1.23 / 0.75 + 0.8, rng,  # widest outline, plus the soft edge
        obstacles_uv=np.concatenate([features.uv_mm.reshape(-1, 2),
                                     markers.uv_mm.reshape(-1, 2)]),
        obstacles_r=np.concatenate([features.reach_mm, 0.5 * markers.diameter_mm]),
        clearance_mm=clearance_mm, centres=centres,
        spread_mm=0.12 * min(u1 - u0, v1 - v0))
    m = len(uv)
    if m == 0:
        return SkinFeatures.empty()
    d = diam[keep]
    aspect = rng.uniform(1.0, 1.5, m)
    a = 0.5 * d * np.sqrt(aspect)
    b = 0.5 * d / np.sqrt(aspect)
    f = SkinFeatures(uv, a, b, rng.uniform(0, np.pi, m),
                     np.minimum(rng.uniform(0.3, 0.8, m), 1.2 * b),
                     rng.uniform(*model.freckle_contrast, size=m), rng.uniform(0.0, 0.2, m),
                     np.full(m, FRECKLE, np.int64))
    return irregular(f, 0.25, rng, odd=True)


def _build_cells(features: SkinFeatures, origin, cell, ncu, ncv):
    """CSR lists of the features whose reach (plus a 1 mm guard) overlaps each cell."""
    lists: list[list[int]] = [[] for _ in range(ncu * ncv)]
    reach = features.reach_mm + 1.0
    for i, (p, r) in enumerate(zip(features.uv_mm, reach)):
        iu0 = max(0, int(np.floor((p[0] - r - origin[0]) / cell)))
        iu1 = min(ncu - 1, int(np.floor((p[0] + r - origin[0]) / cell)))
        iv0 = max(0, int(np.floor((p[1] - r - origin[1]) / cell)))
        iv1 = min(ncv - 1, int(np.floor((p[1] + r - origin[1]) / cell)))
        for iv in range(iv0, iv1 + 1):
            for iu in range(iu0, iu1 + 1):
                lists[iv * ncu + iu].append(i)
    start = np.zeros(ncu * ncv + 1, np.int64)
    start[1:] = np.cumsum([len(x) for x in lists])
    items = np.array([i for x in lists for i in x], np.int64)
    return start, items


# -- the per-ray kernel ---------------------------------------------------------------

@numba.njit(cache=True, inline="always")
def _bilinear(img, x, y):
    h, w = img.shape
    if x < 0.0:
        x = 0.0
    if y < 0.0:
        y = 0.0
    if x > w - 1.000001:
        x = w - 1.000001
    if y > h - 1.000001:
        y = h - 1.000001
    ix = int(x)
    iy = int(y)
    fx = x - ix
    fy = y - iy
    a = img[iy, ix] * (1 - fx) + img[iy, ix + 1] * fx
    b = img[iy + 1, ix] * (1 - fx) + img[iy + 1, ix + 1] * fx
    return a * (1 - fy) + b * fy


@numba.njit(cache=True, inline="always")
def _smoothstep(x):
    """0 for x <= 0, 1 for x >= 1, C1 cubic in between."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


@numba.njit(cache=True, fastmath=True)
def albedo_point(uu, vv, mu, mv, foot, T):
    """Albedo at one surface point: skin/drape at (uu, vv), markers at (mu, mv).

    ``foot`` is the ray's footprint (mm); ``T`` is ``SkinTexture.kernel_args()``.
    """
    (patch, fine, fu0, fv0, texel, tone, tu0, tv0, ttexel, cu0, cv0, cell, ncv, ncu,
     cstart, citems, fuv, fa, fb, fca, fsa, fedge, fcon, fcore, fshape, fkind, stain, su0,
     sv0, stexel, muv, mr, skin_albedo, drape_albedo, marker_albedo) = T
    if not (np.isfinite(uu) and np.isfinite(vv)):
        return 0.0
    # skin vs drape: soft 1 mm transition at the patch border
    dedge = min(uu - patch[0], patch[1] - uu, vv - patch[2], patch[3] - vv)
    wskin = _smoothstep(dedge + 0.5)
    alb = drape_albedo
    if wskin > 0.0:
        t = _bilinear(tone, (uu - tu0) / ttexel, (vv - tv0) / ttexel)
        f = _bilinear(fine, (uu - fu0) / texel, (vv - fv0) / texel)
        skin = skin_albedo * t * f
        ic = int(np.floor((uu - cu0) / cell))
        jc = int(np.floor((vv - cv0) / cell))
        if 0 <= ic < ncu and 0 <= jc < ncv:
            c = jc * ncu + ic
            for q in range(cstart[c], cstart[c + 1]):
                k = citems[q]
                du = uu - fuv[k, 0]
                dv = vv - fuv[k, 1]
                x = du * fca[k] + dv * fsa[k]
                y = -du * fsa[k] + dv * fca[k]
                a = fa[k]
                b = fb[k]
                r = np.sqrt(x * x + y * y)
                rho = np.sqrt((x / a) ** 2 + (y / b) ** 2)
                if fshape[k, 0] != 0.0 or fshape[k, 2] != 0.0 or fshape[k, 4] != 0.0:
                    th = np.arctan2(y / b, x / a)
                    rho *= (1.0 + fshape[k, 0] * np.cos(2.0 * th + fshape[k, 1])
                            + fshape[k, 2] * np.cos(3.0 * th + fshape[k, 3])
                            + fshape[k, 4] * np.cos(4.0 * th + fshape[k, 5]))
                # signed distance to the boundary along the radius from the centre
                sd = r - r / rho if rho > 1e-12 else -b
                half = 0.5 * np.sqrt(fedge[k] ** 2 + 0.25 * foot * foot) + 1e-6
                cover = _smoothstep(0.5 - sd / (2.0 * half))
                if cover > 0.0:
                    rc = min(rho, 1.0)
                    skin *= 1.0 - fcon[k] * cover * (1.0 - fcore[k] * rc * rc)
        if stexel > 0.0:
            skin *= _bilinear(stain, (uu - su0) / stexel, (vv - sv0) / stexel)
        alb = wskin * skin + (1.0 - wskin) * drape_albedo
    # markers: flat stickers on top, edge box-prefiltered over the footprint
    for m in range(mr.shape[0]):
        du = mu - muv[m, 0]
        dv = mv - muv[m, 1]
        rr = mr[m] + foot
        d2 = du * du + dv * dv
        if d2 < rr * rr:
            cov = 0.5 - (np.sqrt(d2) - mr[m]) / max(foot, 1e-6)
            if cov > 1.0:
                cov = 1.0
            if cov > 0.0:
                alb = cov * marker_albedo + (1.0 - cov) * alb
    return alb


@numba.njit(cache=True, parallel=True, fastmath=True)
def _albedo_kernel(u, v, mu, mv, fw, T):
    n = u.shape[0]
    out = np.empty(n, np.float32)
    for i in numba.prange(n):
        out[i] = albedo_point(u[i], v[i], mu[i], mv[i], fw[i], T)
    return out
