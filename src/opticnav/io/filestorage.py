"""Read OpenCV FileStorage files (``rig.yaml``) without cv2's crashing paths.

``cv2.FileNode`` asserts (``cv2.error``) instead of answering on malformed input:
``mat()`` when a matrix's ``rows`` x ``cols`` disagrees with its ``data``, when
``rows``, ``cols``, ``dt`` or ``data`` is missing, when ``dt`` is no type code or
``data`` holds a string (and after a few such errors the process may abort with a
corrupted heap, which no ``except`` catches); ``getNode``, ``keys`` and ``at``
when the node is not a map or a sequence. A node also dangles (reads freed
memory) once its ``cv2.FileStorage`` is gone.

So this module never calls ``mat()``: ``read_storage(path)`` parses the file and
returns its root as a ``Node``, which keeps the storage alive and checks each
node's type through the FileNode API before using it; ``Node.matrix`` checks a
``!!opencv-matrix`` (rows, cols, single-channel dt, numeric data of the declared
count) and builds the array with numpy, converting the values as ``mat()`` would
for a valid file. Every problem is an ``InputError`` naming the file and the
field (``cameras[cam1].K``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError

__all__ = ["Node", "read_storage"]

# OpenCV's single-channel type codes (FileStorage's ``dt``) and their numpy types
_DT = {"u": np.uint8, "c": np.int8, "w": np.uint16, "s": np.int16, "i": np.int32,
       "n": np.uint32, "U": np.uint64, "h": np.float16, "f": np.float32, "d": np.float64}
_DT_RE = re.compile(r"^1?([A-Za-z])\Z")
_MAX_SHOWN = 40  # characters of a bad value quoted in a message


def _shown(text: str) -> str:
    """``repr`` of a value for a message, cut to a readable length."""
    return repr(text if len(text) <= _MAX_SHOWN else text[:_MAX_SHOWN] + "...")


def _cv_message(e: BaseException) -> str:
    """The useful part of a cv2.error raised by the parser (or the SystemError around it)."""
    err = e if isinstance(e, cv2.error) else e.__cause__
    if isinstance(e, UnicodeDecodeError):
        return "bytes that are not UTF-8 text"
    if not isinstance(err, cv2.error):
        return str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
    if getattr(err, "code", None) == cv2.Error.StsParseError:
        # the parser's text ("rig.yaml(5): Incorrect indentation") comes as ``func``
        where, _, msg = str(getattr(err, "func", "")).partition("): ")
        line = where.rpartition("(")[2]
        return f"line {line}: {msg}" if msg and line.isdigit() else str(getattr(err, "func", ""))
    return str(getattr(err, "err", "")) or str(err).strip().splitlines()[-1]


def read_storage(path: str | Path) -> Node:
    """Parse an OpenCV YAML/XML/JSON file; its root node, or ``InputError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError, UnicodeDecodeError) as e:
        # OpenCV 5's binding raises SystemError (caused by cv2.error) on a parse failure,
        # UnicodeDecodeError when the parser's message quotes bytes that are not UTF-8
        raise InputError(f"not a readable OpenCV YAML file ({_cv_message(e)})",
                         path=path) from None
    if not fs.isOpened():
        raise InputError("not a readable OpenCV YAML file", path=path)
    root = Node(fs.root(), fs, path, None)
    if not root.is_map:
        raise InputError("not a readable OpenCV YAML file (the top level is not a map of "
                         "named fields)", path=path)
    return root


@dataclass(frozen=True, eq=False)
class Node:
    """One node of a parsed file; ``field`` is its name in messages (``None``: the root)."""

    node: cv2.FileNode
    storage: cv2.FileStorage  # held so the node never outlives the parsed file
    path: Path
    field: str | None

    # -- what it is --
    @property
    def missing(self) -> bool:
        return self.node.empty() or self.node.isNone()

    @property
    def is_map(self) -> bool:
        return self.node.isMap()

    @property
    def is_seq(self) -> bool:
        return self.node.isSeq()

    @property
    def is_number(self) -> bool:
        return self.node.isInt() or self.node.isReal()

    def error(self, message: str) -> InputError:
        return InputError(message, path=self.path, field=self.field)

    # -- children --
    def get(self, key: str, *, field: str | None = None) -> Node:
        """Child ``key`` of a map (a missing child is a ``Node`` with ``missing``)."""
        if not self.is_map:
            raise self.error(f"expected a map of named fields, cannot hold {key!r}")
        name = field if field is not None else (key if self.field is None
                                                else f"{self.field}.{key}")
        return Node(self.node.getNode(key), self.storage, self.path, name)

    def keys(self) -> list[str]:
        if not self.is_map:
            return []
        try:
            return list(self.node.keys())
        except UnicodeDecodeError:
            raise self.error("a field name is not valid UTF-8 text") from None

    def items(self) -> list[Node]:
        """Elements of a sequence, named ``field[i]``; ``InputError`` if not a sequence."""
        if not self.is_seq:
            raise self.error("missing or not a sequence" if self.missing
                             else "expected a sequence")
        return [Node(self.node.at(i), self.storage, self.path, f"{self.field}[{i}]")
                for i in range(self.node.size())]

    # -- scalars --
    def string(self) -> str:
        if not self.node.isString():
            raise self.error("missing or not a string")
        return self._text(self.node)

    def _text(self, node: cv2.FileNode) -> str:
        try:
            return node.string()
        except UnicodeDecodeError:  # the binding decodes the bytes as UTF-8
            raise self.error("not valid UTF-8 text") from None

    def real(self) -> float:
        """A number (NaN and infinities pass; callers check what they need)."""
        if not self.is_number:
            raise self.error("missing or not a number")
        return float(self.node.real())

    def integer(self, *, lo: int, hi: int) -> int:
        """An integer in ``[lo, hi]`` (a real with an integral value is accepted)."""
        if self.node.isInt():
            v = float(self.node.real())
        elif self.node.isReal() and float(self.node.real()).is_integer():
            v = float(self.node.real())
        else:
            raise self.error("missing or not an integer")
        if not lo <= v <= hi:
            raise self.error(f"{v:.0f} is out of range [{lo}, {hi}]")
        return int(v)

    # -- matrices --
    def matrix(self, shape: tuple[int, int]) -> np.ndarray:
        """A finite float64 ``!!opencv-matrix`` of ``shape``.

        A vector shape ((1, n) or (n, 1)) accepts either orientation.
        """
        if not self.is_map:
            raise self.error("missing or not an !!opencv-matrix" if self.missing
                             else "not an !!opencv-matrix (rows, cols, dt, data)")
        rows = self._dim("rows")
        cols = self._dim("cols")
        dtype = self._dtype()
        data = self.get("data", field=f"{self.field}.data")
        if not data.is_seq:
            raise self.error("missing 'data' (a sequence of numbers)" if data.missing
                             else "'data' is not a sequence [ ... ] of numbers")
        n = data.node.size()
        if n != rows * cols:
            raise self.error(f"rows x cols = {rows}x{cols} but data has {n} values")
        want = {shape, shape[::-1]} if 1 in shape else {shape}
        if (rows, cols) not in want:
            raise self.error(f"expected {shape[0]}x{shape[1]} values, got {rows}x{cols}")
        values = np.empty(n, np.float64)
        for i in range(n):
            v = data.node.at(i)
            if not (v.isInt() or v.isReal()):
                what = _shown(self._text(v)) if v.isString() else "a collection"
                raise self.error(f"data[{i}] is {what}, not a number")
            values[i] = v.real()
        values = self._as_dtype(values, dtype)
        if not np.all(np.isfinite(values)):
            raise self.error("contains NaN or infinite values")
        return values.reshape(shape)

    def _dim(self, key: str) -> int:
        node = self.get(key, field=f"{self.field}.{key}")
        if node.missing:
            raise self.error(f"missing '{key}' (an !!opencv-matrix has rows, cols, dt, data)")
        if not node.node.isInt() or node.node.real() < 1:
            raise self.error(f"'{key}' must be a positive integer")
        return int(node.node.real())

    def _dtype(self) -> tuple[str, type]:
        node = self.get("dt", field=f"{self.field}.dt")
        if node.missing or not node.node.isString():
            raise self.error("missing 'dt' (the element type, d for double)")
        text = self._text(node.node)
        m = _DT_RE.match(text)
        if m is None or m.group(1) not in _DT:
            raise self.error(f"dt {_shown(text)}: expected one channel of a type "
                             f"{'/'.join(_DT)} (d for double)")
        return m.group(1), _DT[m.group(1)]

    def _as_dtype(self, values: np.ndarray, dtype: tuple[str, type]) -> np.ndarray:
        """The values ``mat()`` gives for ``dt`` (integers must be whole and in range)."""
        code, t = dtype
        if np.issubdtype(t, np.integer):
            info = np.iinfo(t)
            bad = ~(np.isfinite(values) & (values == np.round(values))
                    & (values >= info.min) & (values <= info.max))
            if bad.any():
                i = int(np.argmax(bad))
                raise self.error(f"data[{i}] = {values[i]:g} does not fit dt '{code}' "
                                 f"({np.dtype(t).name})")
            return values
        with np.errstate(over="ignore"):
            return values.astype(t).astype(np.float64)
