"""Colour filter array (Bayer mosaic) of a webcam sensor, and demosaicing by OpenCV.

A pattern is named by its top-left 2 x 2 cell read row by row, as data sheets do:
``RGGB`` has R at pixel (row 0, column 0), G at (0, 1) and (1, 0), B at (1, 1).
OpenCV names the same mosaic after the second row's second and third pixels, so
``RGGB`` is ``cv2.COLOR_BayerBG2BGR`` (``_BAYER_CODES`` holds the mapping; a test
checks it by demosaicing a uniform colour).

``mosaic`` samples one channel per pixel from a BGR radiance image (an optical
image already blurred by the lens: the filter sits on the sensor);
``demosaic`` interpolates the two missing channels with OpenCV's bilinear,
edge-aware (``ea``) or variable-number-of-gradients (``vng``, 8-bit only) method.
"""

from __future__ import annotations

import cv2
import numpy as np

PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
DEMOSAIC_METHODS = ("bilinear", "ea", "vng")
_CHANNEL = {"B": 0, "G": 1, "R": 2}  # BGR channel index of a filter colour
#: pattern -> OpenCV's Bayer name (see the module docstring)
_BAYER_CODES = {"RGGB": "BG", "BGGR": "RG", "GRBG": "GB", "GBRG": "GR"}


def _check_pattern(pattern: str) -> None:
    if pattern not in PATTERNS:
        raise ValueError(f"bayer pattern: one of {PATTERNS}, got {pattern!r}")


def channel_map(pattern: str, height: int, width: int) -> np.ndarray:
    """(H, W) int8: the BGR channel (0 B, 1 G, 2 R) each pixel's filter passes."""
    _check_pattern(pattern)
    cell = np.array([[_CHANNEL[pattern[0]], _CHANNEL[pattern[1]]],
                     [_CHANNEL[pattern[2]], _CHANNEL[pattern[3]]]], np.int8)
    return np.tile(cell, ((height + 1) // 2, (width + 1) // 2))[:height, :width]


def mosaic(bgr: np.ndarray, pattern: str, *, sensitivity_bgr=(1.0, 1.0, 1.0)) -> np.ndarray:
    """(H, W) float32 raw signal: each pixel's channel of ``bgr`` (H, W, 3) times that
    channel's relative sensitivity (filter transmission x quantum efficiency x the
    illuminant's spectrum)."""
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"mosaic: expected an (H, W, 3) BGR image, got shape {bgr.shape}")
    h, w = bgr.shape[:2]
    ch = channel_map(pattern, h, w)
    sens = np.asarray(sensitivity_bgr, np.float32)
    raw = np.take_along_axis(bgr.astype(np.float32, copy=False), ch[:, :, None].astype(np.intp),
                             axis=2)[:, :, 0]
    return raw * sens[ch]


def demosaic(raw: np.ndarray, pattern: str, *, method: str = "ea") -> np.ndarray:
    """(H, W, 3) BGR of the same dtype from an (H, W) uint8 or uint16 mosaic."""
    _check_pattern(pattern)
    if method not in DEMOSAIC_METHODS:
        raise ValueError(f"demosaic method: one of {DEMOSAIC_METHODS}, got {method!r}")
    if raw.dtype not in (np.uint8, np.uint16) or raw.ndim != 2:
        raise ValueError("demosaic: expected an (H, W) uint8 or uint16 mosaic")
    if method == "vng" and raw.dtype != np.uint8:
        raise ValueError("demosaic: OpenCV's VNG takes 8-bit mosaics only")
    suffix = {"bilinear": "", "ea": "_EA", "vng": "_VNG"}[method]
    code = getattr(cv2, f"COLOR_Bayer{_BAYER_CODES[pattern]}2BGR{suffix}")
    return cv2.cvtColor(raw, code)
