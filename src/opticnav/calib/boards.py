"""Calibration boards: specs, object points and detection in one image.

Two kinds of board:

- ``chessboard:9x6:25``: a chessboard of 9 x 6 *inner corners* (columns x rows),
  25 mm squares. Object points are ``(i * square_mm, j * square_mm, 0)`` in
  row-major order (i along a row), ids ``0 .. cols*rows-1``.
- ``charuco:5x7:40:20:DICT_6X6_250``: a ChArUco board of 5 x 7 *squares*, 40 mm
  squares, 20 mm markers, dictionary ``DICT_6X6_250``; append ``:legacy`` for
  boards made with OpenCV < 4.6 or calib.io when the row count is even (see
  ``cv2.aruco.CharucoBoard.setLegacyPattern``; odd row counts are unaffected).
  Object points and ids are OpenCV's ChArUco corner ids (inner corners,
  row-major, ``(squares_x - 1) * (squares_y - 1)`` of them).

``board.json`` (written by the phantom beside a calibration recording) holds
``{"type": "chessboard", "inner_corners": [9, 6], "square_mm": 25.0}`` or
``{"type": "charuco", "squares": [5, 7], "square_mm": 40, "marker_mm": 20,
"dictionary": "DICT_6X6_250", "legacy": false}``.

Detection returns a ``Detection`` (image points (N, 2) px, object points (N, 3)
mm, ids (N,)) and the board's edge width (``sharpness_px``, see
``edge_width_px``), the blur measure used by the calibration.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError

CHESSBOARD_METHODS = ("classic", "sb")
#: chessboard corner refinement: the X-junction model fit (``opticnav.calib.xcorner``),
#: or the detector's own (``cornerSubPix`` for ``classic``, ``CALIB_CB_ACCURACY`` for ``sb``)
CORNER_REFINEMENTS = ("xfit", "opencv")


@dataclass(frozen=True)
class ChessboardSpec:
    """A chessboard of ``cols x rows`` inner corners with ``square_mm`` squares."""

    cols: int
    rows: int
    square_mm: float

    def __post_init__(self):
        for f in ("cols", "rows"):
            v = getattr(self, f)
            if int(v) != v or int(v) < 2:
                raise ValueError(f"ChessboardSpec.{f}: must be an integer >= 2, got {v!r}")
            object.__setattr__(self, f, int(v))
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"ChessboardSpec.square_mm: must be > 0, got {self.square_mm!r}")
        object.__setattr__(self, "square_mm", float(self.square_mm))

    kind = "chessboard"

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) corner positions in mm, row-major, z = 0."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm,
                         np.zeros(self.n_corners)], axis=1)

    def to_json(self) -> dict:
        return {"type": "chessboard", "inner_corners": [self.cols, self.rows],
                "square_mm": self.square_mm}

    def __str__(self) -> str:
        return f"chessboard:{self.cols}x{self.rows}:{self.square_mm:g}"


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board of ``squares_x x squares_y`` squares."""

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str
    legacy: bool = False
    _board: object = field(default=None, init=False, repr=False, compare=False)

    kind = "charuco"

    def __post_init__(self):
        for f in ("squares_x", "squares_y"):
            v = getattr(self, f)
            if int(v) != v or int(v) < 3:
                raise ValueError(f"CharucoSpec.{f}: must be an integer >= 3, got {v!r}")
            object.__setattr__(self, f, int(v))
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"CharucoSpec.square_mm: must be > 0, got {self.square_mm!r}")
        if not (np.isfinite(self.marker_mm) and 0 < self.marker_mm < self.square_mm):
            raise ValueError("CharucoSpec.marker_mm: must be > 0 and smaller than square_mm, "
                             f"got {self.marker_mm!r}")
        code = getattr(cv2.aruco, str(self.dictionary), None)
        if not str(self.dictionary).startswith("DICT_") or not isinstance(code, int):
            raise ValueError(f"CharucoSpec.dictionary: unknown ArUco dictionary "
                             f"{self.dictionary!r} (e.g. DICT_6X6_250)")
        object.__setattr__(self, "square_mm", float(self.square_mm))
        object.__setattr__(self, "marker_mm", float(self.marker_mm))
        object.__setattr__(self, "legacy", bool(self.legacy))
        d = cv2.aruco.getPredefinedDictionary(code)
        n_markers = (self.squares_x * self.squares_y) // 2
        if n_markers > d.bytesList.shape[0]:
            raise ValueError(f"CharucoSpec.dictionary: {self.dictionary} has "
                             f"{d.bytesList.shape[0]} markers, the board needs {n_markers}")
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm,
                                       self.marker_mm, d)
        board.setLegacyPattern(self.legacy)
        object.__setattr__(self, "_board", board)

    @property
    def board(self):
        """The ``cv2.aruco.CharucoBoard`` (mm units)."""
        return self._board

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner-corner grid (cols, rows), as a chessboard's."""
        return (self.squares_x - 1, self.squares_y - 1)

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) ChArUco corner positions in mm, indexed by corner id."""
        return np.asarray(self._board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def to_json(self) -> dict:
        return {"type": "charuco", "squares": [self.squares_x, self.squares_y],
                "square_mm": self.square_mm, "marker_mm": self.marker_mm,
                "dictionary": self.dictionary, "legacy": self.legacy}

    def __str__(self) -> str:
        s = (f"charuco:{self.squares_x}x{self.squares_y}:{self.square_mm:g}:"
             f"{self.marker_mm:g}:{self.dictionary}")
        return s + (":legacy" if self.legacy else "")


BoardSpec = ChessboardSpec | CharucoSpec

_SIZE_RE = re.compile(r"^(\d+)[xX](\d+)$")


def _num(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{what} must be a number, got {text!r} in {spec!r}",
                         field="board") from None
    if not (np.isfinite(v) and v > 0):
        raise InputError(f"{what} must be > 0, got {text!r} in {spec!r}", field="board")
    return v


def parse_board_spec(text: str) -> BoardSpec:
    """Parse ``chessboard:COLSxROWS:SQUARE_MM`` or
    ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]``; ``InputError`` if malformed."""
    spec = str(text).strip()
    parts = spec.split(":")
    kind = parts[0].lower()
    usage = ("expected chessboard:COLSxROWS:SQUARE_MM (inner corners, e.g. chessboard:9x6:25) "
             "or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT (squares, e.g. "
             "charuco:5x7:40:20:DICT_6X6_250)")
    if kind not in ("chessboard", "charuco"):
        raise InputError(f"unknown board type {parts[0]!r} in {spec!r}; {usage}", field="board")
    n_parts = (3,) if kind == "chessboard" else (5, 6)
    if len(parts) not in n_parts:
        raise InputError(f"malformed board spec {spec!r}; {usage}", field="board")
    m = _SIZE_RE.match(parts[1])
    if not m:
        raise InputError(f"board size must be COLSxROWS, got {parts[1]!r} in {spec!r}",
                         field="board")
    cols, rows = int(m.group(1)), int(m.group(2))
    square = _num(parts[2], "square size (mm)", spec)
    try:
        if kind == "chessboard":
            return ChessboardSpec(cols, rows, square)
        marker = _num(parts[3], "marker size (mm)", spec)
        legacy = False
        if len(parts) == 6:
            if parts[5].lower() != "legacy":
                raise InputError(f"the optional 6th field must be 'legacy', got {parts[5]!r}",
                                 field="board")
            legacy = True
        return CharucoSpec(cols, rows, square, marker, parts[4], legacy)
    except ValueError as e:
        raise InputError(f"{e} (in {spec!r})", field="board") from None


def board_from_json(obj: dict, path: str | Path | None = None) -> BoardSpec:
    """A board spec from ``board.json``'s content; ``InputError`` naming the field."""
    if not isinstance(obj, dict):
        raise InputError("expected a JSON object", path=path)
    kind = obj.get("type")

    def pair(key):
        v = obj.get(key)
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
            raise InputError("expected a list of two integers", path=path, field=key)
        return v

    def pos(key):
        v = obj.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
            raise InputError(f"expected a positive number, got {v!r}", path=path, field=key)
        return float(v)

    try:
        if kind == "chessboard":
            c, r = pair("inner_corners")
            return ChessboardSpec(c, r, pos("square_mm"))
        if kind == "charuco":
            c, r = pair("squares")
            d = obj.get("dictionary")
            if not isinstance(d, str):
                raise InputError("expected a dictionary name such as DICT_6X6_250", path=path,
                                 field="dictionary")
            return CharucoSpec(c, r, pos("square_mm"), pos("marker_mm"), d,
                               bool(obj.get("legacy", False)))
    except ValueError as e:
        raise InputError(str(e), path=path, field="board") from None
    raise InputError(f"unknown board type {kind!r} (chessboard or charuco)", path=path,
                     field="type")


def load_board_json(path: str | Path) -> BoardSpec:
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path=path) from None
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg}, line {e.lineno})", path=path) from None
    return board_from_json(obj, path)


# -- detection ----------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Detection:
    """Board corners found in one image."""

    image_points: np.ndarray   # (N, 2) px, distorted (raw image)
    object_points: np.ndarray  # (N, 3) mm, board frame
    ids: np.ndarray            # (N,) int, corner ids of the board
    image_size: tuple[int, int]  # (width, height)
    sharpness_px: float = float("nan")  # edge width (10-90 % rise), NaN if not measured
    # True for a chessboard: its corner grid maps onto itself under a 180-degree turn,
    # so the detector's order may be reversed between cameras (see ``reversed``).
    symmetric: bool = False
    # share of the corners refined by the X-junction fit (NaN: the fit was not used)
    xfit_share: float = float("nan")

    def __post_init__(self):
        ip = np.ascontiguousarray(self.image_points, dtype=np.float64).reshape(-1, 2)
        op = np.ascontiguousarray(self.object_points, dtype=np.float64).reshape(-1, 3)
        ids = np.ascontiguousarray(self.ids, dtype=np.int64).reshape(-1)
        if not (len(ip) == len(op) == len(ids)):
            raise ValueError("Detection: image_points, object_points and ids differ in length")
        object.__setattr__(self, "image_points", ip)
        object.__setattr__(self, "object_points", op)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "image_size", (int(self.image_size[0]),
                                                int(self.image_size[1])))

    def __len__(self) -> int:
        return len(self.ids)

    def reversed(self) -> Detection:
        """The same corners in the other (180-degree turned) order; symmetric boards only."""
        if not self.symmetric:
            raise ValueError("Detection.reversed: only for symmetric (chessboard) detections")
        return Detection(self.image_points[::-1], self.object_points, self.ids,
                         self.image_size, self.sharpness_px, True, self.xfit_share)


def _gray(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ValueError(f"image: expected (H, W) or (H, W, 3), got {np.asarray(image).shape}")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def edge_width_px(gray: np.ndarray, pattern_size: tuple[int, int],
                  corners: np.ndarray) -> float:
    """Mean black-to-white edge width (px, 10 %-90 % rise) of a full chessboard grid.

    This is ``cv2.estimateChessboardSharpness``: it samples intensity profiles
    between neighbouring cell centres and measures how many pixels the
    transition takes. A focused board is ~1.5-3 px (OpenCV suggests below ~3 px),
    a Gaussian blur of sigma 2 px gives ~6 px. Unlike the variance of the
    Laplacian, it does not depend on the board's size in the image or on the
    scene's texture. ``corners`` must be the full grid in row-major order.
    """
    c = np.ascontiguousarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    try:
        r, _ = cv2.estimateChessboardSharpness(gray, pattern_size, c)
    except cv2.error:
        return float("nan")
    v = float(r[0])
    return v if np.isfinite(v) and v > 0 else float("nan")


def _subpix_half_window(points: np.ndarray, cols: int) -> int:
    """cornerSubPix half window: 11 px (OpenCV's sample) but < 0.4 x corner spacing."""
    grid = points.reshape(-1, cols, 2)
    d_row = np.linalg.norm(np.diff(grid, axis=1), axis=2).min() if cols > 1 else np.inf
    d_col = np.linalg.norm(np.diff(grid, axis=0), axis=2).min() if grid.shape[0] > 1 else np.inf
    spacing = float(min(d_row, d_col))
    return int(np.clip(np.floor(0.4 * spacing), 2, 11))


def detect_chessboard(gray, spec: ChessboardSpec, *, method: str = "classic",
                      refine: str = "xfit", max_detect_px: int = 1280,
                      subpix_half_px: int | None = None) -> Detection | None:
    """Find all inner corners of a chessboard; None if not found.

    ``classic``: ``findChessboardCorners`` (on a copy scaled down to at most
    ``max_detect_px`` on the long side, for speed) then ``cornerSubPix`` at
    full resolution. The ``cornerSubPix`` half window is ``subpix_half_px`` or,
    by default, 11 px (OpenCV's calibration sample) reduced to 0.4 x the
    smallest corner spacing, so that the window never reaches a neighbouring
    corner (a fixed 11 px window biases small boards: on OpenCV's stereo sample
    the fixed window gives a mono RMS of 0.41 px, the adaptive one 0.18 px).
    ``sb``: ``findChessboardCornersSB`` with
    ``CALIB_CB_ACCURACY`` (slower).

    ``refine="xfit"`` (default) then fits the blurred X-junction model at every
    corner (``opticnav.calib.xcorner``; 0.006 px median error on the phantom
    against 0.034 px for ``cornerSubPix``), keeping the detector's corner where a
    fit is refused; ``refine="opencv"`` keeps the detector's corners.
    """
    if method not in CHESSBOARD_METHODS:
        raise ValueError(f"method: expected one of {CHESSBOARD_METHODS}, got {method!r}")
    if refine not in CORNER_REFINEMENTS:
        raise ValueError(f"refine: expected one of {CORNER_REFINEMENTS}, got {refine!r}")
    g = _gray(gray)
    h, w = g.shape
    ps = spec.pattern_size
    if method == "sb":
        ok, c = cv2.findChessboardCornersSB(
            g, ps, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
        if not ok or c is None:
            return None
        pts = c.reshape(-1, 2).astype(np.float64)
    else:
        scale = min(1.0, max_detect_px / max(h, w))
        small = g if scale == 1.0 else cv2.resize(g, (round(w * scale), round(h * scale)),
                                                  interpolation=cv2.INTER_AREA)
        flags = (cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
                 | cv2.CALIB_CB_FAST_CHECK)
        ok, c = cv2.findChessboardCorners(small, ps, flags=flags)
        if not ok or c is None:
            return None
        pts = c.reshape(-1, 2).astype(np.float64)
        if scale != 1.0:
            pts = (pts + 0.5) / scale - 0.5
        hw = subpix_half_px or _subpix_half_window(pts, spec.cols)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        pts = cv2.cornerSubPix(g, pts.astype(np.float32).reshape(-1, 1, 2), (hw, hw),
                               (-1, -1), crit).reshape(-1, 2).astype(np.float64)
    share = float("nan")
    if refine == "xfit":
        from opticnav.calib.xcorner import refine_xcorners

        fit = refine_xcorners(g, pts, (spec.rows, spec.cols))
        pts = fit.points
        share = float(np.mean(fit.refined))
    sharp = edge_width_px(g, ps, pts)
    return Detection(pts, spec.object_points(), np.arange(spec.n_corners), (w, h), sharp,
                     symmetric=True, xfit_share=share)


def detect_charuco(gray, spec: CharucoSpec, *, min_corners: int = 6) -> Detection | None:
    """Detect a ChArUco board (``cv2.aruco.CharucoDetector``); None if fewer than
    ``min_corners`` corners (4 are needed for a homography, 6 leave a margin)."""
    g = _gray(gray)
    h, w = g.shape
    det = cv2.aruco.CharucoDetector(spec.board)
    cc, ci, _mc, _mi = det.detectBoard(g)
    if cc is None or ci is None or len(ci) < min_corners:
        return None
    ids = ci.reshape(-1).astype(np.int64)
    order = np.argsort(ids)
    ids = ids[order]
    pts = cc.reshape(-1, 2).astype(np.float64)[order]
    obj = spec.object_points()[ids]
    sharp = float("nan")
    if len(ids) == spec.n_corners:  # the full grid: measure the edge width
        sharp = edge_width_px(g, spec.pattern_size, pts)
    return Detection(pts, obj, ids, (w, h), sharp)


def detect_board(image, spec: BoardSpec, *, method: str = "classic", refine: str = "xfit",
                 subpix_half_px: int | None = None) -> Detection | None:
    """Detect ``spec`` in a grey or BGR image; None when the board is not found.

    ``method``, ``refine`` and ``subpix_half_px`` apply to chessboards (see
    ``detect_chessboard``); ChArUco corners are OpenCV's (the X-junction model does
    not hold beside the markers).
    """
    if isinstance(spec, ChessboardSpec):
        return detect_chessboard(image, spec, method=method, refine=refine,
                                 subpix_half_px=subpix_half_px)
    if isinstance(spec, CharucoSpec):
        return detect_charuco(image, spec)
    raise ValueError(f"spec: expected ChessboardSpec or CharucoSpec, got {type(spec).__name__}")
