"""Per-pixel ray casting through the opticnav camera model, and the sensor model.

Every output pixel is integrated over ``supersample x supersample`` sub-pixel rays,
placed in the n-rooks pattern of ``subpixel_offsets``.
Each ray is cast through the *same* ``Camera`` the pipeline uses: the sub-pixel's
distorted pixel position is undistorted exactly (Newton's method per sub-pixel,
``Camera.rays``), so lens distortion is rendered as the inverse of the model the
pipeline inverts. No image warping is involved.

The scene is a callable ``shade(origin, dirs, rows) -> radiance``:

* ``origin`` (3,) camera centre in world mm, ``dirs`` (M, 3) unit world directions,
* ``rows`` (M,) int, the output image row of each ray (for rolling shutter),
* returns (M,) float radiance, 0 (black) to 1 (white at the nominal exposure), or
  (M, 3) for a colour (BGR, as OpenCV) image.

The sensor then applies, in order: pixel integration (box average of the
sub-pixels), optical blur (Gaussian PSF, sigma in output pixels), vignetting,
exposure, shot noise (Poisson in electrons), read noise (Gaussian electrons)
(``sensor_electrons``), then analog gain and 8-bit quantization (``sensor``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from opticnav.geometry.camera import Camera

Shade = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

#: changes whenever the same options render different images (caches key on it):
#: 2 = n-rooks sub-pixel pattern (1: a regular grid)
RENDERER_VERSION = 2


@dataclass(frozen=True)
class SensorOptions:
    """Sensor and optics of a rendered camera (validated)."""

    supersample: int = 3
    blur_sigma_px: float = 0.6
    vignetting: float = 0.2  # relative loss of gain at the image corner
    full_well_e: float = 6000.0  # electrons at radiance 1
    read_noise_e: float = 6.0
    exposure: float = 1.0  # radiance multiplier before saturation
    black_level_dn: float = 2.0
    gain: float = 1.0  # analog gain: digital numbers per (255 / full_well_e) electrons

    def __post_init__(self):
        if int(self.supersample) != self.supersample or not 1 <= self.supersample <= 8:
            raise ValueError("SensorOptions.supersample: integer in [1, 8]")
        for f in ("blur_sigma_px", "read_noise_e", "black_level_dn"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"SensorOptions.{f}: must be >= 0")
        if not 0 <= self.vignetting < 1:
            raise ValueError("SensorOptions.vignetting: in [0, 1)")
        if not self.full_well_e > 0 or not self.exposure > 0:
            raise ValueError("SensorOptions.full_well_e/exposure: must be > 0")
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ValueError("SensorOptions.gain: must be > 0")


def subpixel_offsets(s: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel sample offsets (x, y), each (s, s) indexed [j, i], within a pixel centred at 0.

    The canonical multi-jittered pattern (Chiu, Shirley and Wang 1994, without the
    jitter): one sample in each of the s x s cells, and the s * s samples fall in
    s * s distinct columns and s * s distinct rows (the n-rooks property). A
    regular s x s grid quantizes the position of an edge parallel to a pixel axis
    to 1 / s px (up to 1 / (2 s) px of error, constant along the whole edge: 0.17 px
    at s = 3, which biases a chessboard corner by as much); this pattern quantizes
    it to 1 / s^2 px at the same cost, and any edge's coverage error averages out
    along its length.
    """
    j, i = np.mgrid[0:s, 0:s].astype(np.float64)
    ox = (i + (j + 0.5) / s) / s - 0.5
    oy = (j + (i + 0.5) / s) / s - 0.5
    return ox, oy


def camera_rays_band(camera: Camera, row0: int, row1: int, supersample: int):
    """World rays for the sub-pixels of output rows [row0, row1).

    Returns origin (3,), dirs (M, 3) unit, rows (M,) with M = (row1-row0)*s * W*s,
    ordered [row, j, column, i] (row-major over an s x s block per pixel, the
    offsets of ``subpixel_offsets``).
    """
    s = supersample
    ox, oy = subpixel_offsets(s)
    n_rows = row1 - row0
    u = np.arange(camera.width, dtype=np.float64)[None, None, :, None] + ox[None, :, None, :]
    v = np.arange(row0, row1, dtype=np.float64)[:, None, None, None] + oy[None, :, None, :]
    shape = (n_rows, s, camera.width, s)
    px = np.stack([np.broadcast_to(u, shape).ravel(), np.broadcast_to(v, shape).ravel()],
                  axis=1)
    origin = camera.center_world
    _, dirs = camera.rays(px)
    rows = np.repeat(np.arange(row0, row1), s * camera.width * s)
    return origin, dirs, rows


def render_radiance(camera: Camera, shade: Shade, *, supersample: int = 3,
                    band_rows: int = 32) -> np.ndarray:
    """Pixel-integrated radiance (H, W) or (H, W, 3) float32 of the scene seen by ``camera``."""
    s = supersample
    out = None
    for r0 in range(0, camera.height, band_rows):
        r1 = min(camera.height, r0 + band_rows)
        origin, dirs, rows = camera_rays_band(camera, r0, r1, s)
        rad = np.asarray(shade(origin, dirs, rows), dtype=np.float32)
        rad = np.where(np.isfinite(rad), rad, 0.0).astype(np.float32)
        channels = rad.shape[1:]
        if out is None:
            out = np.empty((camera.height, camera.width, *channels), np.float32)
        out[r0:r1] = rad.reshape(r1 - r0, s, camera.width, s, *channels).mean(axis=(1, 3))
    return out


@lru_cache(maxsize=8)
def _vignetting_gain(h: int, w: int, strength: float) -> np.ndarray:
    """Radial gain 1 - strength * (r / r_corner)^2, (H, W) float32 (cached: it is per camera)."""
    yy = ((np.arange(h, dtype=np.float32) - (h - 1) / 2) ** 2)[:, None]
    xx = ((np.arange(w, dtype=np.float32) - (w - 1) / 2) ** 2)[None, :]
    r2 = (yy + xx) / np.float32(((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    gain = (1.0 - strength * r2).astype(np.float32)
    gain.setflags(write=False)
    return gain


#: above this many electrons shot noise is drawn from the normal approximation of the
#: Poisson law (its relative error in the tails is then far below one 8-bit step)
_NORMAL_SHOT_NOISE_E = 100.0


def sensor_electrons(radiance: np.ndarray, *, options: SensorOptions,
                     rng: np.random.Generator) -> np.ndarray:
    """Noisy electrons (H, W[, 3]) float32 of pixel-integrated radiance: blur, vignetting,
    exposure, shot and read noise (everything before the analog gain and the ADC)."""
    img = radiance.astype(np.float32)
    if options.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), options.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    h, w = img.shape[:2]
    if options.vignetting > 0:
        gain = _vignetting_gain(h, w, float(options.vignetting))
        img = img * (gain if img.ndim == 2 else gain[:, :, None])
    electrons = np.clip(img * np.float32(options.exposure * options.full_well_e), 0, None)
    low = electrons < _NORMAL_SHOT_NOISE_E
    noisy = electrons + np.sqrt(electrons) * rng.standard_normal(electrons.shape,
                                                                 dtype=np.float32)
    if np.any(low):
        noisy[low] = rng.poisson(electrons[low]).astype(np.float32)
    noisy += rng.normal(0.0, options.read_noise_e, size=noisy.shape).astype(np.float32)
    return noisy


def sensor(radiance: np.ndarray, *, options: SensorOptions, rng: np.random.Generator,
           ) -> np.ndarray:
    """Turn pixel-integrated radiance (H, W[, 3]) into an 8-bit image with blur and noise."""
    noisy = sensor_electrons(radiance, options=options, rng=rng)
    dn = (noisy * np.float32(options.gain * 255.0 / options.full_well_e)
          + np.float32(options.black_level_dn))
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def render(camera: Camera, shade: Shade, *, options: SensorOptions = SensorOptions(),
           rng: np.random.Generator, band_rows: int = 32) -> np.ndarray:
    """Render one camera's 8-bit grey image of the scene."""
    rad = render_radiance(camera, shade, supersample=options.supersample, band_rows=band_rows)
    return sensor(rad, options=options, rng=rng)
