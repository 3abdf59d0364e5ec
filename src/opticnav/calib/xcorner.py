"""Sub-pixel chessboard corners by fitting a blurred X-junction model.

A chessboard's inner corner is where two straight edges cross (an *X-junction*):
around it the image is ``a + b * sign(d1) * sign(d2)``, with ``d1``, ``d2`` the
signed distances to the two edge lines, blurred by the optics and the pixel.
``refine_xcorners`` fits, per corner, by Levenberg-Marquardt over every pixel of a
disc around it,

    I(p) = a + b * erf(d1 / (sqrt(2) s)) * erf(d2 / (sqrt(2) s)) + gx * dx + gy * dy

with 9 parameters: the corner (cx, cy), the directions of both lines (any angle
between them: perspective shears the board), the blur ``s`` (px), the grey level
``a`` and contrast ``b``, and a linear illumination gradient (gx, gy).

Why it is accurate: the sharp X-junction is point-symmetric about its corner
whatever the angle between the lines, and so is a Gaussian blur; the product of
erfs is point-symmetric too, so the least-squares optimum sits on the corner even
where the model is not the exact blurred image (non-perpendicular lines). It uses
every pixel near both edges, while ``cv2.cornerSubPix`` weighs gradients in a
fixed window. On the markers phantom (1920 x 1080, blur 0.6 px, shot and read
noise; ``python -m benchmarks.bench_calibration``, 4 seeds) the fit lands 0.007 px
(median; RMS 0.013 px) from the true corners, ``cornerSubPix`` 0.038 px (RMS
0.048 px), and a rig calibrated from 20 views then triangulates exact projections of
points at 550-650 mm with 0.031-0.054 mm RMS error instead of 0.050-0.25 mm. On
OpenCV's real stereo sample it lowers the calibration RMS from 0.181 to 0.157 px
(left) and 0.249 to 0.229 px (right) (``tests/test_calibrate.py``). It costs ~35 ms
per 1080p board image on 2 cores (numba).

The disc's radius is ``radius_frac`` x the smallest height of the grid cells at
that corner (the distance to the nearest edge that does not pass through it) less
``margin_px``, within [``min_radius_px``, ``max_radius_px``]. On the grid's border
the disc is also cut at ``border_radius_frac`` x the outer cell's height (less
``margin_px``) off the grid, since a printed board's outer squares may be cut short
by its edge (OpenCV's stereo sample) and what lies beyond is unknown; the cut is made
on both sides of the border line (a band), and pixels whose point reflection about the
start lies outside the image are left out, so that the window stays point-symmetric.
A window cut on one side only biased the border corners of the realistic phantom
(tone curve, defocus, demosaicing, MJPEG) by +-0.02 px, alternating along the border,
which moved the calibrated principal point by 0.4 px (3 sigma). The grid must be
complete and in row-major order (``grid_shape`` = (rows, cols)), as
``cv2.findChessboardCorners`` returns it. A fit is refused, and the start point
kept, when it did not converge, moved the corner by more than ``max_shift_px``,
or found a contrast ``|b|`` below ``min_contrast`` grey levels or a blur outside
(0.05, radius / 2) px. A refused corner is fitted once more from where its refined
neighbours put it (``retry_from_neighbours``: a homography from the grid to the image
over the refined corners within two rows and columns): on a blurred board the
detector's corner can be several pixels off (15 px on OpenCV's stereo sample upscaled
to 1920 x 1080 and blurred by sigma 3 px), beyond ``max_shift_px``.
``XCornerFit.refined`` says which corners were refined.

Not for ChArUco boards: their white squares hold markers, so the X-junction
model does not hold around the corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opticnav._checks import as_gray_image, as_points


@dataclass(frozen=True)
class XCornerOptions:
    """Options of ``refine_xcorners`` (validated)."""

    radius_frac: float = 0.7
    border_radius_frac: float = 0.45
    margin_px: float = 2.0
    min_radius_px: int = 3
    max_radius_px: int = 30
    start_blur_px: float = 1.0
    max_iterations: int = 40
    tol_px: float = 1e-5
    max_shift_px: float = 2.0
    min_contrast: float = 8.0
    retry_from_neighbours: bool = True

    def __post_init__(self):
        for f in ("radius_frac", "border_radius_frac"):
            if not 0 < getattr(self, f) < 1:
                raise ValueError(f"XCornerOptions.{f}: in (0, 1)")
        if not self.margin_px >= 0:
            raise ValueError("XCornerOptions.margin_px: must be >= 0")
        for f in ("min_radius_px", "max_radius_px", "max_iterations"):
            v = getattr(self, f)
            if int(v) != v or v < 1:
                raise ValueError(f"XCornerOptions.{f}: a positive integer")
        if self.min_radius_px < 2 or self.max_radius_px < self.min_radius_px:
            raise ValueError("XCornerOptions.min_radius_px/max_radius_px: 2 <= min <= max")
        for f in ("start_blur_px", "tol_px", "max_shift_px"):
            if not getattr(self, f) > 0:
                raise ValueError(f"XCornerOptions.{f}: must be > 0")
        if not self.min_contrast >= 0:
            raise ValueError("XCornerOptions.min_contrast: must be >= 0")


@dataclass(frozen=True)
class XCornerFit:
    """Result of ``refine_xcorners``; truthy when every corner was refined."""

    points: np.ndarray          # (N, 2) px: refined, or the start point where refused
    refined: np.ndarray         # (N,) bool
    blur_px: np.ndarray         # (N,) fitted blur s (px; NaN where refused)
    residual_rms: np.ndarray    # (N,) grey levels
    radius_px: np.ndarray       # (N,) int, the disc's radius

    def __bool__(self) -> bool:
        return bool(self.refined.size) and bool(self.refined.all())


def _grid_geometry(pts: np.ndarray, rows: int, cols: int):
    """Per corner: normal angles of the row and column lines, smallest cell height (px),
    and the outward half-planes (n, 2, 3) of the border corners (row/column normal
    pointing off the grid, and the height of the cell in that direction)."""
    P = pts.reshape(rows, cols, 2)
    du = np.gradient(P, axis=1).reshape(-1, 2)  # along a row
    dv = np.gradient(P, axis=0).reshape(-1, 2)  # along a column
    lu = np.linalg.norm(du, axis=1)
    lv = np.linalg.norm(dv, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = du / lu[:, None]
        v = dv / lv[:, None]
    sin = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    height = np.minimum(lu, lv) * sin
    n_row = np.column_stack([-u[:, 1], u[:, 0]])  # normal of the line along a row
    n_col = np.column_stack([-v[:, 1], v[:, 0]])
    th_row = np.arctan2(n_row[:, 1], n_row[:, 0])
    th_col = np.arctan2(n_col[:, 1], n_col[:, 0])
    j, i = (a.ravel() for a in np.mgrid[0:rows, 0:cols])
    limits = np.zeros((len(pts), 2, 3))
    limits[:, :, 2] = np.inf
    # first/last row: off the grid is -dv/+dv, across the row line (normal n_row)
    side = np.where(j == 0, -1.0, np.where(j == rows - 1, 1.0, 0.0))
    s = np.sign(np.sum(n_row * dv, axis=1)) * side
    on = side != 0
    limits[on, 0, :2] = n_row[on] * s[on, None]
    limits[on, 0, 2] = (lv * sin)[on]
    side = np.where(i == 0, -1.0, np.where(i == cols - 1, 1.0, 0.0))
    s = np.sign(np.sum(n_col * du, axis=1)) * side
    on = side != 0
    limits[on, 1, :2] = n_col[on] * s[on, None]
    limits[on, 1, 2] = (lu * sin)[on]
    return th_row, th_col, height, limits


def refine_xcorners(gray, corners_px, grid_shape: tuple[int, int], *,
                    options: XCornerOptions = XCornerOptions()) -> XCornerFit:
    """Refine the (rows * cols, 2) row-major chessboard corners of a grey image (px).

    ``grid_shape`` is (rows, cols) of inner corners. Pixel centres are integer
    coordinates (OpenCV's convention, ``docs/conventions.md``).
    """
    img = as_gray_image(gray, "gray")
    pts = as_points(corners_px, 2, "corners_px", allow_nan=False)
    rows, cols = (int(v) for v in grid_shape)
    if rows < 2 or cols < 2 or rows * cols != len(pts):
        raise ValueError(f"grid_shape: expected (rows, cols) with rows * cols = {len(pts)} "
                         f"and both >= 2, got {tuple(grid_shape)}")
    from opticnav.calib._xcorner_kernels import fit_xcorners

    o = options
    th_row, th_col, height, limits = _grid_geometry(pts, rows, cols)
    bad_grid = ~np.isfinite(height) | (height <= 0) | ~np.all(np.isfinite(limits[..., :2]), (1, 2))
    r = np.floor(o.radius_frac * np.where(bad_grid, 0.0, height) - o.margin_px)
    limits[..., 2] = o.border_radius_frac * limits[..., 2] - o.margin_px
    limits = np.nan_to_num(limits, nan=np.inf, posinf=np.inf)
    radius = np.clip(r, o.min_radius_px, o.max_radius_px).astype(np.int64)
    img64 = np.ascontiguousarray(img, dtype=np.float64)

    def fit(start):
        out = fit_xcorners(img64, start, np.nan_to_num(th_row), np.nan_to_num(th_col),
                           float(o.start_blur_px), radius, np.ascontiguousarray(limits),
                           int(o.max_iterations), float(o.tol_px))
        blur = np.abs(out[:, 4])
        ok = (out[:, 12] > 0) & np.all(np.isfinite(out[:, :9]), axis=1) & ~bad_grid
        ok &= np.linalg.norm(out[:, :2] - start, axis=1) <= o.max_shift_px
        ok &= np.abs(out[:, 6]) >= o.min_contrast
        ok &= (blur > 0.05) & (blur < radius / 2)
        return out, ok

    out, ok = fit(pts)
    start = pts
    if o.retry_from_neighbours and not ok.all() and ok.sum() >= 6:
        # a refused corner may have had a wrong start (the detector's corner several px
        # off on a blurred board): start again where its refined neighbours put it
        pred = _predict_from_neighbours(out[:, :2], ok, rows, cols)
        again = ~ok & np.all(np.isfinite(pred), axis=1)
        if again.any():
            start2 = np.where(again[:, None], pred, pts)
            out2, ok2 = fit(start2)
            take = again & ok2
            out = np.where(take[:, None], out2, out)
            ok = ok | take
            start = np.where(take[:, None], start2, pts)
    fitted = out[:, :2]
    blur = np.abs(out[:, 4])
    points = np.where(ok[:, None], fitted, start)
    return XCornerFit(points, ok, np.where(ok, blur, np.nan), out[:, 9], radius)


def _predict_from_neighbours(points: np.ndarray, ok: np.ndarray, rows: int, cols: int,
                             half: int = 2) -> np.ndarray:
    """(N, 2) positions of each corner predicted by a homography from the grid to the
    image fitted to the refined corners (``ok``) within ``half`` rows and columns of it
    (NaN where fewer than 6 are refined there)."""
    import cv2

    pred = np.full((rows * cols, 2), np.nan)
    j, i = (a.ravel() for a in np.mgrid[0:rows, 0:cols])
    grid = np.column_stack([i, j]).astype(np.float64)
    for k in np.flatnonzero(~ok):
        near = ok & (np.abs(i - i[k]) <= half) & (np.abs(j - j[k]) <= half)
        if near.sum() < 6:
            continue
        H, _ = cv2.findHomography(grid[near], points[near], 0)
        if H is None:
            continue
        h = H @ np.array([grid[k, 0], grid[k, 1], 1.0])
        pred[k] = h[:2] / h[2]
    return pred
