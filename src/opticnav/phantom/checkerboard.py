"""Chessboard of the calibration recording and its random views.

Board frame (as ``opticnav.calib.boards``): origin at the first inner corner, x along a
row of inner corners, y along a column, z = x cross y (away from the viewer of the
printed face); object point of inner corner (i, j) is ``(i * square_mm, j * square_mm, 0)``,
row-major (i along a row). The squares are ``(cols + 1) x (rows + 1)``, the top-left
one (x < 0, y < 0) black, and a white margin surrounds them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3


@dataclass(frozen=True)
class Chessboard:
    """``cols x rows`` inner corners, ``square_mm`` squares, a ``margin_mm`` white border."""

    cols: int = 9
    rows: int = 6
    square_mm: float = 25.0
    margin_mm: float = 25.0
    black_bgr: tuple[float, float, float] = (0.06, 0.06, 0.06)
    white_bgr: tuple[float, float, float] = (0.85, 0.86, 0.86)

    def __post_init__(self):
        if int(self.cols) != self.cols or int(self.rows) != self.rows or min(self.cols,
                                                                             self.rows) < 2:
            raise ValueError("Chessboard.cols/rows: integers >= 2")
        if not self.square_mm > 0 or not self.margin_mm >= 0:
            raise ValueError("Chessboard.square_mm > 0, margin_mm >= 0")

    def to_json(self) -> dict:
        return {"type": "chessboard", "inner_corners": [int(self.cols), int(self.rows)],
                "square_mm": float(self.square_mm)}

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) inner corners, row-major (i along a row), mm."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.column_stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm,
                                np.zeros(i.size)])

    def bounds_xy(self) -> tuple[float, float, float, float]:
        s, m = self.square_mm, self.margin_mm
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
        s = self.square_mm
        with np.errstate(invalid="ignore"):
            inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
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
