"""Chessboard of the calibration recording, as printed, and its random views.

Board frame (as ``opticnav.calib.boards``): origin at the first inner corner, x along a
row of inner corners, y along a column, z = x cross y (away from the viewer of the
printed face); the nominal object point of inner corner (i, j) is
``(i * square_mm, j * square_mm, 0)``, row-major (i along a row). The squares are
``(cols + 1) x (rows + 1)``, the top-left one (x < 0, y < 0) black, and a white margin
surrounds them.

The board as printed differs from that nominal spec (what the user types, and what
``to_json`` writes into ``calib/board.json``) in two ways, both written to the ground
truth by ``truth_json``:

* ``print_scale``: the printer scaled the whole print (squares and margin) by this
  factor (1.002 = +0.2 %); the squares measure ``square_mm * print_scale``;
* ``warp_mm``: the board is not flat but a paraboloid bowl
  ``z = warp_mm * r^2 / R^2``, r the in-plane distance from the centre of the inner-corner
  grid and R that distance at the grid's outer corners (so the four outer inner corners
  lie ``warp_mm`` behind the tangent plane at the centre; positive = away from the
  viewer, a bowl seen from its inside). In-plane positions are those of the flat print
  (the bending's change of arc length, below 2e-3 mm for 0.5 mm over the board, is
  neglected), and the shading keeps the flat board's normal (a tilt below 0.5 degree).
* ``waviness_mm``: on top of the bowl, the cockle of paper glued on a board: a smooth
  random height field, the sum of ``WAVES`` plane waves of wavelengths 50-150 mm,
  random directions and phases (from ``waviness_seed``), of RMS height ``waviness_mm``
  over the board. Unlike the bowl, no low-order model of the board absorbs it
  (``opticnav.calib.warp`` models it by one height per corner).
* ``print_jitter_mm``: the printer's in-plane placement error of the pattern (a laser
  printer's line placement: the paper feed's and drum's speed variations move whole
  print lines along y, the scan's nonlinearity moves dots along x): the pattern
  designed at q is printed at p with ``p - d(p) = q``, d_x a function of x alone and d_y
  of y alone (so every edge stays straight and a corner found over any window is the
  true one), each the sum of ``JITTER_WAVES`` waves of wavelengths half a square to two
  (12.5-50 mm) and random phases from ``waviness_seed``, less their affine part over the corner
  grid (a whole-print scale or shear is ``print_scale``'s kind of error), of RMS
  ``print_jitter_mm`` per axis over the board. Its correlation length is below a square,
  so neighbouring corners move nearly independently and no model of the board's scale,
  bowl or cockle absorbs it (``opticnav.calib.warp``'s in-plane print model does). The
  true corners are the printed ones (``p`` solved by fixed-point steps to 1e-13 mm); the
  paper's outline is not displaced.

``object_points`` returns the corners as printed and rendered (the truth);
``nominal_object_points`` the spec's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3

#: plane waves of the board's cockle (``waviness_mm``)
WAVES = 8
#: plane waves per axis of the printer's placement error (``print_jitter_mm``)
JITTER_WAVES = 12


@dataclass(frozen=True)
class Chessboard:
    """``cols x rows`` inner corners, ``square_mm`` squares, a ``margin_mm`` white border."""

    cols: int = 9
    rows: int = 6
    square_mm: float = 25.0
    margin_mm: float = 25.0
    black_bgr: tuple[float, float, float] = (0.06, 0.06, 0.06)
    white_bgr: tuple[float, float, float] = (0.85, 0.86, 0.86)
    print_scale: float = 1.0  # the printed size over the nominal one
    warp_mm: float = 0.0  # bowl depth at the outer inner corners (module docstring)
    waviness_mm: float = 0.0  # RMS height of the random cockle (module docstring)
    waviness_seed: int = 0
    print_jitter_mm: float = 0.0  # RMS per axis of the in-plane print placement error
    _waves: np.ndarray = field(init=False, repr=False, compare=False)
    _jitter: np.ndarray = field(init=False, repr=False, compare=False)
    _jitter_affine: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if int(self.cols) != self.cols or int(self.rows) != self.rows or min(self.cols,
                                                                             self.rows) < 2:
            raise ValueError("Chessboard.cols/rows: integers >= 2")
        if not self.square_mm > 0 or not self.margin_mm >= 0:
            raise ValueError("Chessboard.square_mm > 0, margin_mm >= 0")
        if not (np.isfinite(self.print_scale) and 0.9 <= self.print_scale <= 1.1):
            raise ValueError(f"Chessboard.print_scale: in [0.9, 1.1], got {self.print_scale!r}")
        if not (np.isfinite(self.warp_mm) and abs(self.warp_mm) <= 10.0):
            raise ValueError(f"Chessboard.warp_mm: in [-10, 10] mm, got {self.warp_mm!r}")
        if not (np.isfinite(self.waviness_mm) and 0 <= self.waviness_mm <= 2.0):
            raise ValueError(f"Chessboard.waviness_mm: in [0, 2] mm, got {self.waviness_mm!r}")
        g = np.random.default_rng([int(self.waviness_seed), 0x57A7E])
        lam = g.uniform(50.0, 150.0, WAVES)
        ang = g.uniform(0, 2 * np.pi, WAVES)
        # rows: kx, ky (rad/mm), phase, amplitude (mm); RMS of the sum = waviness_mm
        waves = np.column_stack([2 * np.pi / lam * np.cos(ang), 2 * np.pi / lam * np.sin(ang),
                                 g.uniform(0, 2 * np.pi, WAVES),
                                 np.full(WAVES, self.waviness_mm / np.sqrt(WAVES / 2))])
        object.__setattr__(self, "_waves", waves)
        if not (np.isfinite(self.print_jitter_mm) and 0 <= self.print_jitter_mm <= 0.2):
            raise ValueError("Chessboard.print_jitter_mm: in [0, 0.2] mm, got "
                             f"{self.print_jitter_mm!r}")
        g = np.random.default_rng([int(self.waviness_seed), 0x917E4])
        n = 2 * JITTER_WAVES
        lam = g.uniform(12.5, 50.0, n) * self.square_mm / 25.0
        # x errors vary along x only (the laser's scan), y errors along y only (the feed):
        # every edge of the pattern stays straight, so a corner fitted over any window is
        # the crossing of its edges
        ang = np.repeat([0.0, np.pi / 2], JITTER_WAVES)
        # rows: kx, ky (rad/mm), phase, amplitude (mm), axis (0: x, 1: y)
        jitter = np.column_stack([2 * np.pi / lam * np.cos(ang), 2 * np.pi / lam * np.sin(ang),
                                  g.uniform(0, 2 * np.pi, n),
                                  np.full(n, self.print_jitter_mm / np.sqrt(JITTER_WAVES / 2)),
                                  np.repeat([0.0, 1.0], JITTER_WAVES)])
        object.__setattr__(self, "_jitter", jitter)
        object.__setattr__(self, "_jitter_affine", np.zeros((3, 2)))
        if self.print_jitter_mm:
            # the waves' affine part over the corner grid (a shift, scale or shear of the
            # whole print: ``print_scale``'s business, not the local placement error) is
            # removed: d(p) = waves(p) - [p, 1] @ affine
            q = self.nominal_object_points()[:, :2] * self.print_scale
            A = np.column_stack([q, np.ones(len(q))])
            for _ in range(4):  # of the printed corners' displacement p - q (d at p)
                step = np.linalg.lstsq(A, self.printed_xy(q) - q, rcond=None)[0]
                object.__setattr__(self, "_jitter_affine", self._jitter_affine + step)

    def to_json(self) -> dict:
        """The nominal spec (``calib/board.json``: what the user would type)."""
        return {"type": "chessboard", "inner_corners": [int(self.cols), int(self.rows)],
                "square_mm": float(self.square_mm)}

    @property
    def printed_square_mm(self) -> float:
        return self.square_mm * self.print_scale

    @property
    def grid_centre_xy(self) -> np.ndarray:
        """Centre of the inner-corner grid as printed (board frame, mm)."""
        s = self.printed_square_mm
        return np.array([(self.cols - 1) * s / 2, (self.rows - 1) * s / 2])

    @property
    def warp_radius_mm(self) -> float:
        """R: in-plane distance from the grid centre to its outer corners, as printed."""
        return float(np.hypot(*self.grid_centre_xy))

    def surface_z(self, xy: np.ndarray) -> np.ndarray:
        """Board-frame z (mm) of the printed surface at in-plane points (M, 2)."""
        xy = np.asarray(xy, float)
        z = self._cockle_z(xy)
        if self.warp_mm == 0:
            return z
        d = xy - self.grid_centre_xy
        return z + self.warp_mm * np.einsum("mi,mi->m", d, d) / self.warp_radius_mm ** 2

    def _cockle_z(self, xy: np.ndarray) -> np.ndarray:
        if self.waviness_mm == 0:
            return np.zeros(len(xy))
        kx, ky, ph, amp = self._waves.T
        return np.cos(xy[:, :1] * kx + xy[:, 1:2] * ky + ph) @ amp

    def intersect_local(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter s (M,) of the first hit of rays ``origin + s dirs`` (board frame;
        origin (3,) or (M, 3), dirs (M, 3)) with the printed surface; NaN or <= 0 if none."""
        o = np.broadcast_to(origin, dirs.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.warp_mm == 0:
                return self._refine_cockle(o, dirs, -o[:, 2] / dirs[:, 2])
            a = self.warp_mm / self.warp_radius_mm ** 2
            p = o[:, :2] - self.grid_centre_xy
            A = a * np.einsum("mi,mi->m", dirs[:, :2], dirs[:, :2])
            B = 2 * a * np.einsum("mi,mi->m", p, dirs[:, :2]) - dirs[:, 2]
            C = a * np.einsum("mi,mi->m", p, p) - o[:, 2]
            disc = B * B - 4 * A * C
            # the root that tends to the plane's -C / B as the warp vanishes
            s = -2 * C / (B + np.sign(B) * np.sqrt(disc))
        return self._refine_cockle(o, dirs, s)

    def _refine_cockle(self, o: np.ndarray, dirs: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Newton steps from the bowl's hit to the hit of the full surface (the cockle's
        slope is below 0.03 and its height below 1 mm: 2 steps reach 1e-9 mm)."""
        if self.waviness_mm == 0:
            return s
        a = self.warp_mm / self.warp_radius_mm ** 2
        kx, ky, ph, amp = self._waves.T
        with np.errstate(invalid="ignore"):
            for _ in range(2):
                p = o + s[:, None] * dirs
                arg = p[:, :1] * kx + p[:, 1:2] * ky + ph
                d = p[:, :2] - self.grid_centre_xy
                f = p[:, 2] - a * np.einsum("mi,mi->m", d, d) - np.cos(arg) @ amp
                sin = np.sin(arg) * amp
                g = 2 * a * d - np.column_stack([sin @ kx, sin @ ky])
                s = s - f / (dirs[:, 2] - np.einsum("mi,mi->m", g, dirs[:, :2]))
        return s

    def print_displacement(self, xy: np.ndarray) -> np.ndarray:
        """d (M, 2), mm: the pattern printed at paper point p was designed at p - d(p)
        (``print_jitter_mm``; zero without it)."""
        xy = np.asarray(xy, float)
        if self.print_jitter_mm == 0:
            return np.zeros((len(xy), 2))
        kx, ky, ph, amp, axis = self._jitter.T
        c = np.cos(xy[:, :1] * kx + xy[:, 1:2] * ky + ph) * amp
        waves = np.column_stack([c[:, axis == 0].sum(axis=1), c[:, axis == 1].sum(axis=1)])
        return waves - np.column_stack([xy, np.ones(len(xy))]) @ self._jitter_affine

    def printed_xy(self, designed_xy: np.ndarray) -> np.ndarray:
        """Paper points p (M, 2) where the designed pattern points q land: p - d(p) = q
        (fixed-point steps, a contraction as |grad d| <= 2.4 / mm * print_jitter_mm < 0.5)."""
        q = np.asarray(designed_xy, float)
        if self.print_jitter_mm == 0:
            return q.copy()
        p = q + self.print_displacement(q)
        for _ in range(30):
            p_new = q + self.print_displacement(p)
            if np.max(np.abs(p_new - p)) < 1e-13:
                return p_new
            p = p_new
        return p

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) inner corners as printed (scale, placement error, warp),
        row-major, mm."""
        xy = self.printed_xy(self.nominal_object_points()[:, :2] * self.print_scale)
        return np.column_stack([xy, self.surface_z(xy)])

    def nominal_object_points(self) -> np.ndarray:
        """(cols*rows, 3) inner corners of the spec, row-major (i along a row), mm."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.column_stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm,
                                np.zeros(i.size)])

    def truth_json(self) -> dict:
        """The board as printed (``gt/board_true.json``)."""
        return {"nominal": self.to_json(), "print_scale": float(self.print_scale),
                "printed_square_mm": self.printed_square_mm, "warp_mm": float(self.warp_mm),
                "warp_model": "z = warp_mm * |xy - centre_xy|^2 / radius^2 (board frame, mm; "
                              "+z away from the viewer of the printed face)",
                "warp_centre_xy_mm": self.grid_centre_xy.tolist(),
                "warp_radius_mm": self.warp_radius_mm,
                "waviness_mm": float(self.waviness_mm),
                "waviness_model": "z += sum_k amp_k cos(kx_k x + ky_k y + phase_k)",
                "waviness_waves": [dict(zip(("kx_rad_per_mm", "ky_rad_per_mm", "phase_rad",
                                             "amp_mm"), map(float, w))) for w in self._waves]
                if self.waviness_mm else [],
                "print_jitter_mm": float(self.print_jitter_mm),
                "print_jitter_model": "the pattern at paper point p was designed at p - d(p); "
                                      "d_axis(p) = sum_k amp_k cos(kx_k x + ky_k y + phase_k) "
                                      "over the waves of that axis, less "
                                      "[x, y, 1] @ print_jitter_affine (3 x 2; mm)",
                "print_jitter_waves": [dict(zip(("kx_rad_per_mm", "ky_rad_per_mm",
                                                 "phase_rad", "amp_mm", "axis"),
                                                (*map(float, w[:4]), "xy"[int(w[4])])))
                                       for w in self._jitter] if self.print_jitter_mm else [],
                "print_jitter_affine": self._jitter_affine.tolist(),
                "object_points_mm": self.object_points().tolist(),
                "object_points_order": "row-major, corner (i, j) at index j * cols + i"}

    def bounds_xy(self) -> tuple[float, float, float, float]:
        s, m = self.printed_square_mm, self.margin_mm * self.print_scale
        return (-s - m, -s - m, self.cols * s + m, self.rows * s + m)

    def centre_xy(self) -> np.ndarray:
        x0, y0, x1, y1 = self.bounds_xy()
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    def outline_xy(self) -> np.ndarray:
        x0, y0, x1, y1 = self.bounds_xy()
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)

    def albedo(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.bounds_xy()
        x, y = xy[:, 0], xy[:, 1]
        s = self.printed_square_mm
        with np.errstate(invalid="ignore"):
            inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
            if self.print_jitter_mm:
                x, y = (xy - self.print_displacement(xy)).T  # the designed pattern's point
            a = np.floor(x / s) + 1  # square column 0 .. cols
            b = np.floor(y / s) + 1
            in_squares = (a >= 0) & (a <= self.cols) & (b >= 0) & (b <= self.rows)
        black = in_squares & (np.mod(np.where(in_squares, a + b, 1), 2) == 0)
        out = np.empty((len(xy), 3))
        out[:] = self.white_bgr
        out[black] = self.black_bgr
        return out, inside


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def sample_calibration_poses(rig: Rig, board: Chessboard, n_views: int,
                             rng: np.random.Generator, *, depth_mm=(450.0, 800.0),
                             max_tilt_rad: float = np.radians(42.0),
                             margin_px: float = 12.0, max_z_mm: float = 950.0,
                             ) -> list[Rigid3]:
    """``n_views`` world_from_board poses that every camera of the rig sees whole.

    The views are spread over the image of the first camera (its image is cut in a
    4 x 3 grid of cells, visited in a shuffled cycle) at depths in ``depth_mm``, tilted
    about the board's x and y by up to ``max_tilt_rad`` (every other view at least 60%
    of it) and rolled by up to 25 degrees. A pose is kept when the whole board
    (margin included) lies ``margin_px`` inside every image, in front of ``max_z_mm``
    (the backdrop), and is seen at less than 65 degrees from every camera.
    """
    ref = rig.cameras[0]
    cells = [(cx, cy) for cx in range(4) for cy in range(3)]
    order: list[tuple[int, int]] = []
    x0, y0, x1, y1 = board.bounds_xy()
    f = np.linspace(0, 1, 9)
    edges = np.vstack([np.column_stack([x0 + (x1 - x0) * f, np.full(9, y0)]),
                       np.column_stack([np.full(9, x1), y0 + (y1 - y0) * f]),
                       np.column_stack([x0 + (x1 - x0) * f, np.full(9, y1)]),
                       np.column_stack([np.full(9, x0), y0 + (y1 - y0) * f])])
    edges = np.column_stack([edges, np.zeros(len(edges))])
    centre_local = np.array([*board.centre_xy(), 0.0])
    poses: list[Rigid3] = []
    attempts = 0
    cell_failures = 0
    while len(poses) < n_views:
        attempts += 1
        if cell_failures > 80 and order:  # this cell cannot hold the board: skip it
            order.pop()
            cell_failures = 0
        if attempts > 400 * max(n_views, 1):
            raise RuntimeError("sample_calibration_poses: could not place the board; "
                               "is it larger than the common field of view?")
        if not order:
            order = [cells[i] for i in rng.permutation(len(cells))]
        cx, cy = order[-1]
        u = (cx + rng.uniform(0.15, 0.85)) / 4 * ref.width
        v = (cy + rng.uniform(0.15, 0.85)) / 3 * ref.height
        depth = rng.uniform(*depth_mm)
        strong = len(poses) % 2 == 0
        lo = 0.6 * max_tilt_rad if strong else 0.0
        tx = rng.choice([-1, 1]) * rng.uniform(lo, max_tilt_rad)
        ty = rng.uniform(-max_tilt_rad, max_tilt_rad)
        roll = rng.uniform(-np.radians(25), np.radians(25))
        R = _rot("x", tx) @ _rot("y", ty) @ _rot("z", roll)
        o, d = ref.rays(np.array([[u, v]]))
        centre_world = o[0] + d[0] * depth / d[0, 2]
        t = centre_world - R @ centre_local
        pose = Rigid3(R, t)
        pts = pose.apply(edges)
        cell_failures += 1
        if np.max(pts[:, 2]) > max_z_mm:
            continue
        ok = True
        normal = R[:, 2]
        for cam in rig.cameras:
            px = cam.project(pts)
            if not np.all(np.isfinite(px)) or not np.all(cam.in_image(px, margin_px=margin_px)):
                ok = False
                break
            view = centre_world - cam.center_world
            if abs(view @ normal) / np.linalg.norm(view) < np.cos(np.radians(65)):
                ok = False
                break
        if ok:
            poses.append(pose)
            order.pop()
            cell_failures = 0
    return poses
