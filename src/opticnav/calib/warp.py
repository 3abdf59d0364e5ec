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

**The cockle.** Paper glued on card also waves (the glue's moisture cockles it) over a
few centimetres, which no paraboloid absorbs and which biases a calibration as the bowl
does. On top of the bowl the model then carries one height per corner of the board
(``cockle_xy_mm`` -> ``cockle_z_mm``, the corners named by their nominal in-plane
position), restricted to the heights that neither a change of the board's pose nor the
bowl can produce: the cockle is orthogonal, over the board's corners, to
``1, x, y, xn^2, yn^2`` (``cockle_basis``). It can only be estimated when each corner
is the same corner in every view (a chessboard whose 180-degree turn changes its colours,
oriented by ``calib.detection``; a ChArUco board), and is estimated with a Gaussian prior
(``opticnav.calib.bundle``).

**The print's placement error.** A printer does not put the pattern where the file says:
its dot grid, its scan's nonlinearity and the paper feed's speed variations (banding)
move corners in the board's plane by some hundredths of a millimetre, a fixed pattern that
every view repeats. Unlike per-view noise it does not average out over views: it biases
the focal length and the principal point nearly as much with 60 views as with 20
(``benchmarks/bench_calibration.py``). As the "released object" calibration of Strobl and
Hirzinger (2011, OpenCV's ``calibrateCameraRO``) does, the model then carries an in-plane
displacement per corner (``print_dxy_mm``, the same corners as the cockle's), restricted
to the fields a change of pose or of the scale cannot produce: orthogonal, over the
corners, to the two shifts, the rotation about the board's normal and the uniform scale
(``print_basis``; the scale is the measured print's, which the user gives). A non-uniform
scale or a shear of the print is kept in it (observable with tilted views).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PRINT_MODEL = ("(x, y) += print_dxy_mm[corner] (an in-plane displacement per corner, orthogonal "
               "over the corners to the shifts, the rotation and the uniform scale)")
MODEL = "z = kx * xn^2 + ky * yn^2, xn = (x - xc) / hx, yn = (y - yc) / hy (board frame, mm)"
COCKLE_MODEL = ("z += cockle_z_mm[corner] (one height per corner, orthogonal over the corners "
                "to 1, x, y, xn^2, yn^2)")
#: decimals of the in-plane position (mm) that name a corner of the cockle
_KEY_DECIMALS = 4


def _keys(xy: np.ndarray) -> list[tuple[float, float]]:
    r = np.round(np.asarray(xy, np.float64).reshape(-1, 2), _KEY_DECIMALS) + 0.0
    return [(float(a), float(b)) for a, b in r]


@dataclass(frozen=True)
class BoardWarp:
    """The warp of a board whose corner grid has centre ``centre_xy_mm`` and half extents
    ``half_extent_mm`` (board frame, mm)."""

    centre_xy_mm: tuple[float, float]
    half_extent_mm: tuple[float, float]
    kx_mm: float = 0.0
    ky_mm: float = 0.0
    # the cockle: corners (nominal in-plane positions, mm) and their heights (mm); empty
    # when the cockle is not modelled
    cockle_xy_mm: tuple[tuple[float, float], ...] = ()
    cockle_z_mm: tuple[float, ...] = ()
    # the print's in-plane placement error at the cockle's corners (dx, dy), mm; empty when
    # it is not modelled
    print_dxy_mm: tuple[tuple[float, float], ...] = ()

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
        xy = tuple(_keys(self.cockle_xy_mm)) if len(self.cockle_xy_mm) else ()
        z = tuple(float(v) for v in self.cockle_z_mm)
        if len(z) != len(xy) or not all(np.isfinite(z)):
            raise ValueError("BoardWarp.cockle_z_mm: one finite height per corner of "
                             f"cockle_xy_mm ({len(xy)}), got {len(z)}")
        if len(set(xy)) != len(xy):
            raise ValueError("BoardWarp.cockle_xy_mm: corners must be distinct")
        object.__setattr__(self, "cockle_xy_mm", xy)
        object.__setattr__(self, "cockle_z_mm", z)
        d = np.asarray(self.print_dxy_mm, np.float64).reshape(-1, 2) if len(
            self.print_dxy_mm) else np.zeros((0, 2))
        if len(d) and (len(d) != len(xy) or not np.all(np.isfinite(d))):
            raise ValueError("BoardWarp.print_dxy_mm: one finite (dx, dy) per corner of "
                             f"cockle_xy_mm ({len(xy)}), got {len(d)}")
        object.__setattr__(self, "print_dxy_mm", tuple(map(tuple, d.tolist())))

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
        return self.kx_mm == 0.0 and self.ky_mm == 0.0 and not any(self.cockle_z_mm)

    @property
    def has_cockle(self) -> bool:
        """Whether the cockle is modelled (its corners given)."""
        return bool(self.cockle_xy_mm)

    @property
    def cockle_rms_mm(self) -> float:
        """RMS of the cockle's heights over the corners (0 when not modelled)."""
        z = np.asarray(self.cockle_z_mm)
        return float(np.sqrt(np.mean(z * z))) if len(z) else 0.0

    @property
    def cockle_max_mm(self) -> float:
        z = np.asarray(self.cockle_z_mm)
        return float(np.abs(z).max()) if len(z) else 0.0

    @property
    def has_print(self) -> bool:
        """Whether the print's in-plane placement error is modelled."""
        return bool(self.print_dxy_mm)

    @property
    def print_rms_mm(self) -> float:
        """RMS per axis of the in-plane placement error over the corners (0: not modelled)."""
        d = np.asarray(self.print_dxy_mm)
        return float(np.sqrt(np.mean(d * d))) if len(d) else 0.0

    @property
    def print_max_mm(self) -> float:
        """Largest displacement (length) of a corner (0: not modelled)."""
        d = np.asarray(self.print_dxy_mm)
        return float(np.linalg.norm(d, axis=1).max()) if len(d) else 0.0

    def print_basis(self) -> np.ndarray:
        """(2C, 2C - 4): orthonormal columns spanning the in-plane displacements of the C
        corners of ``cockle_xy_mm`` (rows dx_0, dy_0, dx_1, ...): every field orthogonal to
        the shifts along x and y, the rotation about z and the uniform scale."""
        xy = np.asarray(self.cockle_xy_mm, np.float64).reshape(-1, 2)
        c = xy - self.centre_xy_mm
        one, zero = np.ones(len(xy)), np.zeros(len(xy))
        fields = [np.column_stack(f).ravel() for f in ((one, zero), (zero, one),
                                                       (-c[:, 1], c[:, 0]), (c[:, 0], c[:, 1]))]
        A = np.column_stack(fields)
        if len(xy) < 3 or np.linalg.matrix_rank(A) < A.shape[1]:
            return np.zeros((2 * len(xy), 0))
        Q = np.linalg.qr(A, mode="complete")[0]
        return Q[:, A.shape[1]:]

    def with_print(self, dxy_mm) -> BoardWarp:
        """This warp with an in-plane displacement (C, 2) mm at the cockle's corners."""
        return BoardWarp(self.centre_xy_mm, self.half_extent_mm, self.kx_mm, self.ky_mm,
                         self.cockle_xy_mm, self.cockle_z_mm,
                         tuple(map(tuple, np.asarray(dxy_mm, np.float64).reshape(-1, 2))))

    def print_dxy(self, object_points: np.ndarray) -> np.ndarray:
        """(N, 2) the in-plane displacement (mm) of each point (0 at points that are no
        corner, or when it is not modelled)."""
        n = len(np.asarray(object_points).reshape(-1, 3))
        if not self.has_print:
            return np.zeros((n, 2))
        idx = self.corner_index(object_points)
        d = np.asarray(self.print_dxy_mm)
        return np.where(idx[:, None] >= 0, d[np.maximum(idx, 0)], 0.0)

    def corner_index(self, object_points: np.ndarray) -> np.ndarray:
        """(N,) index of each point in ``cockle_xy_mm`` by its (x, y); -1 if absent."""
        table = {k: i for i, k in enumerate(self.cockle_xy_mm)}
        p = np.asarray(object_points, np.float64).reshape(-1, 3)
        return np.array([table.get(k, -1) for k in _keys(p[:, :2])], np.int64)

    def cockle_basis(self) -> np.ndarray:
        """(C, C - 5): orthonormal columns spanning the cockle's heights at the C corners of
        ``cockle_xy_mm``: every field orthogonal to 1, x, y, xn^2 and yn^2 there."""
        xy = np.asarray(self.cockle_xy_mm, np.float64).reshape(-1, 2)
        p = np.column_stack([xy, np.zeros(len(xy))])
        A = np.column_stack([np.ones(len(xy)), xy - self.centre_xy_mm, self.basis(p)])
        if len(xy) <= A.shape[1] or np.linalg.matrix_rank(A) < A.shape[1]:
            return np.zeros((len(xy), 0))
        Q = np.linalg.qr(A, mode="complete")[0]
        return Q[:, A.shape[1]:]

    def with_cockle(self, corners_xy_mm, heights_mm) -> BoardWarp:
        """This warp with a cockle over the given corners (heights in mm); the print's
        displacements are kept when the corners are the same."""
        xy = tuple(map(tuple, np.asarray(corners_xy_mm, np.float64).reshape(-1, 2)))
        same = tuple(_keys(xy)) == self.cockle_xy_mm if xy else False
        return BoardWarp(self.centre_xy_mm, self.half_extent_mm, self.kx_mm, self.ky_mm, xy,
                         tuple(np.asarray(heights_mm, np.float64).ravel()),
                         self.print_dxy_mm if same else ())

    def cockle_z(self, object_points: np.ndarray) -> np.ndarray:
        """(N,) the cockle's height (mm) at each point (0 at points that are no corner)."""
        if not self.has_cockle:
            return np.zeros(len(np.asarray(object_points).reshape(-1, 3)))
        idx = self.corner_index(object_points)
        z = np.asarray(self.cockle_z_mm)
        return np.where(idx >= 0, z[np.maximum(idx, 0)], 0.0)

    def basis(self, object_points: np.ndarray) -> np.ndarray:
        """(N, 2): xn^2 and yn^2 of each corner (the derivatives of z by kx and ky)."""
        p = np.asarray(object_points, np.float64).reshape(-1, 3)
        xn = (p[:, 0] - self.centre_xy_mm[0]) / self.half_extent_mm[0]
        yn = (p[:, 1] - self.centre_xy_mm[1]) / self.half_extent_mm[1]
        return np.column_stack([xn * xn, yn * yn])

    def apply(self, object_points: np.ndarray) -> np.ndarray:
        """(N, 3) corners on the warped board: the nominal (x, y), z from the model."""
        p = np.array(object_points, np.float64).reshape(-1, 3)
        dxy = self.print_dxy(p)
        p[:, 2] = (p[:, 2] + self.basis(p) @ np.array([self.kx_mm, self.ky_mm])
                   + self.cockle_z(p))
        p[:, :2] += dxy
        return p

    def with_curvatures(self, kx_mm: float, ky_mm: float) -> BoardWarp:
        return BoardWarp(self.centre_xy_mm, self.half_extent_mm, kx_mm, ky_mm,
                         self.cockle_xy_mm, self.cockle_z_mm, self.print_dxy_mm)

    def to_json(self) -> dict:
        out = {"model": MODEL, "kx_mm": self.kx_mm, "ky_mm": self.ky_mm,
               "depth_mm": self.depth_mm, "centre_xy_mm": list(self.centre_xy_mm),
               "half_extent_mm": list(self.half_extent_mm)}
        if self.has_cockle:
            out |= {"cockle_model": COCKLE_MODEL, "cockle_rms_mm": self.cockle_rms_mm,
                    "cockle_max_mm": self.cockle_max_mm,
                    "cockle_corners_xy_mm": [list(k) for k in self.cockle_xy_mm],
                    "cockle_z_mm": list(self.cockle_z_mm)}
        if self.has_print:
            out |= {"print_model": PRINT_MODEL, "print_rms_mm": self.print_rms_mm,
                    "print_max_mm": self.print_max_mm,
                    "print_dxy_mm": [list(d) for d in self.print_dxy_mm]}
        return out
