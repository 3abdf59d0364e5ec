"""The calibration board's out-of-plane warp: a paraboloid with two parameters.

A printed board is not flat: paper on card or foam bends by tenths of a millimetre,
enough to bias a calibration that assumes a plane (a 0.5 mm bowl moved the focal length
of the issue-12 phantom by 0.34 % and its principal point by 4.6 px, and a marker
tracked with that rig by 3 mm). As mrcal does, the board's surface is modelled as

    z = kx * xn^2 + ky * yn^2,   xn = (x - xc) / hx,   yn = (y - yc) / hy

in the board frame (mm; z along the board's normal, the sign of the board's own z
axis), with (xc, yc) the centre of the corner grid and hx, hy its half extents, so
that ``kx`` and ``ky`` are the depths (mm) of the middle of the grid's left/right and
top/bottom edges behind the tangent plane at its centre, and ``depth_mm = kx + ky``
that of its outer corners. A constant or linear term would be a change of the board's
pose, so the two curvatures are all there is to estimate; the in-plane positions are
the nominal ones (bending 0.5 mm changes arc lengths by under 2e-3 mm over a board).
The calibration estimates ``kx, ky`` with everything else (``opticnav.calib.bundle``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

MODEL = "z = kx * xn^2 + ky * yn^2, xn = (x - xc) / hx, yn = (y - yc) / hy (board frame, mm)"


@dataclass(frozen=True)
class BoardWarp:
    """The warp of a board whose corner grid has centre ``centre_xy_mm`` and half extents
    ``half_extent_mm`` (board frame, mm)."""

    centre_xy_mm: tuple[float, float]
    half_extent_mm: tuple[float, float]
    kx_mm: float = 0.0
    ky_mm: float = 0.0

    def __post_init__(self):
        c = tuple(float(v) for v in self.centre_xy_mm)
        h = tuple(float(v) for v in self.half_extent_mm)
        if len(c) != 2 or len(h) != 2 or not all(np.isfinite(c)):
            raise ValueError("BoardWarp.centre_xy_mm/half_extent_mm: two finite numbers each")
        if not all(np.isfinite(v) and v > 0 for v in h):
            raise ValueError(f"BoardWarp.half_extent_mm: must be > 0, got {h}")
        if not (np.isfinite(self.kx_mm) and np.isfinite(self.ky_mm)):
            raise ValueError("BoardWarp.kx_mm/ky_mm: must be finite")
        object.__setattr__(self, "centre_xy_mm", c)
        object.__setattr__(self, "half_extent_mm", h)
        object.__setattr__(self, "kx_mm", float(self.kx_mm))
        object.__setattr__(self, "ky_mm", float(self.ky_mm))

    @staticmethod
    def flat_for(object_points: Sequence[np.ndarray]) -> BoardWarp:
        """A flat warp framed on the bounding box of every given corner (x, y)."""
        xy = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3)[:, :2]
                             for p in object_points])
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        half = np.maximum((hi - lo) / 2, 1e-6)
        return BoardWarp(tuple((lo + hi) / 2), tuple(half))

    @property
    def depth_mm(self) -> float:
        """Depth of the grid's outer corners behind the tangent plane at its centre."""
        return self.kx_mm + self.ky_mm

    @property
    def is_flat(self) -> bool:
        return self.kx_mm == 0.0 and self.ky_mm == 0.0

    def basis(self, object_points: np.ndarray) -> np.ndarray:
        """(N, 2): xn^2 and yn^2 of each corner (the derivatives of z by kx and ky)."""
        p = np.asarray(object_points, np.float64).reshape(-1, 3)
        xn = (p[:, 0] - self.centre_xy_mm[0]) / self.half_extent_mm[0]
        yn = (p[:, 1] - self.centre_xy_mm[1]) / self.half_extent_mm[1]
        return np.column_stack([xn * xn, yn * yn])

    def apply(self, object_points: np.ndarray) -> np.ndarray:
        """(N, 3) corners on the warped board: the nominal (x, y), z from the model."""
        p = np.array(object_points, np.float64).reshape(-1, 3)
        p[:, 2] = p[:, 2] + self.basis(p) @ np.array([self.kx_mm, self.ky_mm])
        return p

    def with_curvatures(self, kx_mm: float, ky_mm: float) -> BoardWarp:
        return BoardWarp(self.centre_xy_mm, self.half_extent_mm, kx_mm, ky_mm)

    def to_json(self) -> dict:
        return {"model": MODEL, "kx_mm": self.kx_mm, "ky_mm": self.ky_mm,
                "depth_mm": self.depth_mm, "centre_xy_mm": list(self.centre_xy_mm),
                "half_extent_mm": list(self.half_extent_mm)}
