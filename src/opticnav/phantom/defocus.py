"""Defocus of a fixed-focus webcam lens: the thin-lens circle of confusion, rendered.

A thin lens of focal length ``f`` focused at distance ``d_f`` (along the optical
axis, camera z) images a point at depth ``d`` as a uniform disc (the geometric
circle of confusion) of diameter, on the sensor,

    c = A * f / (d_f - f) * |d - d_f| / d,        A = f / N (the aperture)

and in pixels ``c_px = c / pitch = f_px * A * |d - d_f| / ((d_f - f) * d)``, with
``f_px = f / pitch`` the camera matrix's focal length (``ThinLens.coc_px``).
Webcam lenses: f about 3-4 mm at f/2-f/2.8, focused at 0.4-1 m or hyperfocal.

``defocus`` blurs a radiance image with a disc of each pixel's own diameter (a
gather approximation of the depth-dependent blur: exact where the depth is smooth
over the disc, approximate within a disc's radius of a depth edge). The discs are
drawn with exact area coverage of each pixel (supersampled 16 x 16), at radii
quantized to ``step_px`` and linearly interpolated between neighbouring radii.
Diffraction and aberrations stay in the sensor's Gaussian PSF.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


@dataclass(frozen=True)
class ThinLens:
    """A fixed-focus lens: in focus at ``focus_mm`` (camera z), f-number, focal length."""

    focus_mm: float = 600.0
    f_number: float = 2.0
    focal_length_mm: float = 3.7

    def __post_init__(self):
        for name in ("focus_mm", "f_number", "focal_length_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"ThinLens.{name}: must be a finite number > 0, got {v!r}")
        if self.focus_mm <= self.focal_length_mm:
            raise ValueError("ThinLens.focus_mm: must exceed focal_length_mm")

    @property
    def aperture_mm(self) -> float:
        return self.focal_length_mm / self.f_number

    def coc_px(self, depth_mm, f_px: float) -> np.ndarray:
        """Circle-of-confusion diameter (px) at camera depth(s) ``depth_mm`` (> 0)."""
        d = np.asarray(depth_mm, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = (f_px * self.aperture_mm * np.abs(d - self.focus_mm)
                 / ((self.focus_mm - self.focal_length_mm) * d))
        return np.where(d > 0, c, 0.0)


@lru_cache(maxsize=64)
def disc_kernel(radius_px: float, supersample: int = 16) -> np.ndarray:
    """Normalized kernel of a uniform disc of ``radius_px``: each tap is the disc's area
    over that pixel (supersampled). Radius 0 is the identity (1 x 1)."""
    if radius_px <= 0:
        return np.ones((1, 1), np.float32)
    half = int(np.ceil(radius_px - 0.5)) if radius_px > 0.5 else 0
    n = 2 * half + 1
    s = supersample
    f = (np.arange(n * s) + 0.5) / s - n / 2  # sub-pixel centres, pixel 0 centred at 0
    x, y = np.meshgrid(f, f)
    inside = (x * x + y * y <= radius_px * radius_px).astype(np.float64)
    k = inside.reshape(n, s, n, s).mean(axis=(1, 3))
    k = (k / k.sum()).astype(np.float32)
    k.setflags(write=False)
    return k


def defocus(radiance: np.ndarray, coc_px: np.ndarray, *, step_px: float = 0.25) -> np.ndarray:
    """Blur ``radiance`` (H, W[, C]) float32 by a disc of diameter ``coc_px`` (H, W) per pixel."""
    if coc_px.shape != radiance.shape[:2]:
        raise ValueError(f"defocus: coc_px {coc_px.shape} must match the image "
                         f"{radiance.shape[:2]}")
    if not step_px > 0:
        raise ValueError("defocus: step_px must be > 0")
    r = np.clip(np.nan_to_num(coc_px, nan=0.0), 0, None) / 2.0
    r_max = float(r.max()) if r.size else 0.0
    img = radiance.astype(np.float32, copy=False)
    if r_max < 1e-6:
        return img.copy()
    levels = np.arange(0.0, r_max + step_px, step_px)
    pos = r / step_px
    lo = np.minimum(np.floor(pos).astype(np.intp), len(levels) - 2)
    w_hi = (pos - lo).astype(np.float32)
    out = np.zeros_like(img)
    for k, radius in enumerate(levels):
        use = (lo == k) | (lo == k - 1)
        if not np.any(use):
            continue
        blurred = cv2.filter2D(img, -1, disc_kernel(float(radius)), borderType=cv2.BORDER_REFLECT)
        w = np.where(lo == k, 1.0 - w_hi, 0.0) + np.where(lo == k - 1, w_hi, 0.0)
        w = w.astype(np.float32)
        out += blurred * (w if img.ndim == 2 else w[:, :, None])
    return out
