"""Atomic output: write to a temporary file beside the target, then rename.

A reader never sees a half-written file; on error the target is untouched.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from opticnav.errors import InputError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path (same folder, same suffix); rename it to ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix or ".tmp",
                               dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes 0600 files: give the target the usual mode
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, replace: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path`` (``NAME.tmp-XXXX``); on success it becomes
    ``path`` (an existing folder is swapped out and removed), on error it is removed.

    A non-empty ``path`` is refused (``InputError``) unless ``replace``.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError("exists and is not a folder", path=path)
    if path.is_dir() and any(path.iterdir()) and not replace:
        raise InputError("folder is not empty (use --force to replace it)", path=path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{path.name}.tmp-", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{path.name}.old-", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: str | Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, allow_nan=True) + "\n")


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence]) -> None:
    """Write a CSV with a header; floats with repr precision (round-trip exact)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([repr(float(v)) if isinstance(v, float) else v for v in r])


_CSV_SPECIAL = frozenset(',"\r\n')


def csv_text(header: Sequence[str], columns: Sequence) -> tuple[int, str]:
    """(rows, text) of a CSV's rows, without its header, from whole columns (equal lengths),
    as ``write_csv`` writes the same rows (floats with repr precision) but without a Python
    loop per row: a float array column becomes ``repr`` strings in one pass. Columns: 1-D
    numpy arrays (float, integer, or bool written 0/1) or sequences of text. Rows are
    written independently of each other, so the texts of consecutive parts of the columns,
    joined, are the text of the whole (``write_csv_text``)."""
    import numpy as np

    if len(columns) != len(header):
        raise ValueError(f"write_csv_columns: {len(columns)} columns for {len(header)} names")
    cols, text, n = [], [], None
    for name, c in zip(header, columns):
        is_text = not isinstance(c, np.ndarray)
        a = None if is_text else c
        if a is not None and a.ndim != 1:
            raise ValueError(f"write_csv_columns: column {name!r} has shape {a.shape}, "
                             "expected (N,)")
        if n is None:
            n = len(c)
        elif len(c) != n:
            raise ValueError(f"write_csv_columns: column {name!r} has {len(c)} rows, "
                             f"expected {n}")
        if is_text:
            cols.append([str(v) for v in c])
            text.append(cols[-1])
        elif a.dtype.kind == "f":
            cols.append(list(map(repr, a.astype(np.float64).tolist())))
        elif a.dtype.kind in "iub":
            cols.append(list(map(str, a.astype(np.int64).tolist())))
        else:
            raise ValueError(f"write_csv_columns: column {name!r} has dtype {a.dtype}")
    if not n:
        return 0, ""
    if any(set(v) & _CSV_SPECIAL for c in text for v in set(c)):
        buf = io.StringIO(newline="")
        csv.writer(buf).writerows(zip(*cols))  # some text needs the csv module's quoting
        return n, buf.getvalue()
    return n, "\r\n".join(map(",".join, zip(*cols))) + "\r\n"  # csv's line ends


def write_csv_text(path: str | Path, header: Sequence[str], parts: Iterable[str]) -> None:
    """Write a CSV atomically: the header, then the rows' texts (``csv_text``) in order."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerow(header)
        for part in parts:
            f.write(part)


def write_csv_columns(path: str | Path, header: Sequence[str], columns: Sequence) -> int:
    """Write a CSV from whole columns (``csv_text``), the same bytes as ``write_csv`` of the
    same rows. Returns the row count."""
    n, text = csv_text(header, columns)
    write_csv_text(path, header, [text])
    return n


def write_image(path: str | Path, image) -> None:
    """Write a PNG (or any cv2 format by suffix) atomically."""
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise OSError(f"{path}: could not encode image")
    write_bytes(path, buf.tobytes())
