"""Calibration boards: specs, object points, board.json.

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

Detection in images is ``opticnav.calib.detection``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError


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
