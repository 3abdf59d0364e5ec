"""Colour thresholds: the card's pixels and the inRange bounds of each colour space (pure)."""

from __future__ import annotations

import math

import cv2
import numpy as np

_CVT = {"rgb": cv2.COLOR_BGR2RGB, "hsv": cv2.COLOR_BGR2HSV, "hls": cv2.COLOR_BGR2HLS}


def card_ring_pixels(image_bgr: np.ndarray, corners_px: np.ndarray, *, marker_mm: float,
                     paper_half_mm: float, card_half_mm: float, inset_mm: float = 1.0,
                     step_mm: float = 0.5) -> np.ndarray:
    """BGR samples (M, 3) of the card between the white paper and the card's edge.

    corners_px: the marker's corners TL, TR, BR, BL (4, 2) in the image; the card's
    plane is mapped by the homography of the marker's square (lens distortion over a
    card is well under a pixel).
    """
    h = marker_mm / 2
    src = np.array([[-h, h], [h, h], [h, -h], [-h, -h]], np.float32)
    H = cv2.getPerspectiveTransform(src, np.asarray(corners_px, np.float32))
    g = np.arange(-card_half_mm + inset_mm, card_half_mm - inset_mm + 1e-9, step_mm)
    X, Y = np.meshgrid(g, g)
    ring = np.maximum(np.abs(X), np.abs(Y)) >= paper_half_mm + inset_mm
    pts = np.stack([X[ring], Y[ring]], axis=1).astype(np.float64)
    if not len(pts):
        return np.zeros((0, 3), np.uint8)
    px = cv2.perspectiveTransform(pts[None], H.astype(np.float64))[0]
    u = np.rint(px[:, 0]).astype(int)
    v = np.rint(px[:, 1]).astype(int)
    ok = (u >= 0) & (v >= 0) & (u < image_bgr.shape[1]) & (v < image_bgr.shape[0])
    return np.asarray(image_bgr)[v[ok], u[ok]]


def colour_bounds(samples_bgr: np.ndarray, space: str, *, margin: int, hue_margin: int,
                  ) -> dict:
    """inRange bounds of ``space`` from BGR samples: 1st-99th percentile, widened.

    Hue (HSV/HLS channel 0, OpenCV's [0, 180)) is circular: a card hue across the
    0/180 seam cannot be one inRange interval, so hue is then left unconstrained
    (``hue_wraps``).
    """
    if space not in _CVT:
        raise ValueError(f"space: one of {tuple(_CVT)}, got {space!r}")
    s = np.asarray(samples_bgr, np.uint8).reshape(1, -1, 3)
    if s.shape[1] == 0:
        raise ValueError("samples_bgr: no card pixels")
    conv = cv2.cvtColor(s, _CVT[space]).reshape(-1, 3).astype(np.float64)
    lower, upper = [], []
    wraps = False
    for c in range(3):
        x = conv[:, c]
        is_hue = space != "rgb" and c == 0
        top = 179 if is_hue else 255
        m = hue_margin if is_hue else margin
        lo, hi = np.percentile(x, [1, 99])
        if is_hue:
            shifted = np.mod(x + 90, 180)
            slo, shi = np.percentile(shifted, [1, 99])
            if shi - slo < hi - lo:  # the samples sit across the seam
                wraps = True
                lo, hi = 0.0, 179.0
            elif lo - m < 0 or hi + m > 179:  # the widened interval crosses the seam
                wraps = True
                lo, hi = 0.0, 179.0
        lower.append(int(max(0, math.floor(lo - m))))
        upper.append(int(min(top, math.ceil(hi + m))))
    return {"lower": lower, "upper": upper, "hue_wraps": wraps, "n_pixels": int(s.shape[1])}

