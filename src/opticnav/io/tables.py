"""Reading the contract's CSV tables into columns, with errors naming file and column."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opticnav.errors import InputError


def _csv_lines(path: Path, what: str) -> list[list[str]]:
    """Every line of a CSV file as its fields; InputError if missing or unreadable."""
    if not path.is_file():
        raise InputError(f"{what} not found", path=path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            return list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"not a readable CSV file ({e})", path=path) from None


def read_table(path: str | Path, *, required: Sequence[str], numeric: Sequence[str] = (),
               ) -> dict[str, np.ndarray]:
    """Read a CSV with a header into {column: array}.

    ``required`` columns must be present; ``numeric`` ones are parsed as float64
    (InputError naming the file, column and line on a bad value). Other columns
    come back as arrays of str.
    """
    path = Path(path)
    rows = _csv_lines(path, "file")
    if not rows:
        raise InputError("empty file: no header", path=path)
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"missing column(s) {missing}; has {header}", path=path,
                         field=missing[0])
    numbered = [(n, r) for n, r in enumerate(rows[1:], start=2)
                if r and any(x.strip() for x in r)]  # file line numbers, blank lines skipped
    body = [r for _, r in numbered]
    for n, r in numbered:
        if len(r) < len(header):
            raise InputError(f"line {n}: {len(r)} values for {len(header)} columns",
                             path=path)
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [r[j].strip() for r in body]
        if name in numeric:
            try:
                out[name] = np.array([float(x) if x != "" else np.nan for x in col],
                                     dtype=np.float64)
            except ValueError:
                bad = next(k for k, x in enumerate(col) if not _is_float(x))
                raise InputError(f"line {numbered[bad][0]}: not a number: {col[bad]!r}",
                                 path=path,
                                 field=name) from None
        else:
            out[name] = np.array(col, dtype=object)
    for name in numeric:
        if name not in out:
            raise InputError("missing column", path=path, field=name)
    return out


def read_records(path: str | Path, *, required: Sequence[str], what: str = "file",
                 ) -> tuple[dict[str, int], list[tuple[int, list[str]]]]:
    """A CSV with a header, row by row: ({column: index}, [(line number, fields)]).

    Blank lines are skipped. InputError naming the file for a missing file
    (``"<what> not found"``), an unreadable or empty one, missing ``required``
    columns, or a line with fewer fields than the header.
    """
    path = Path(path)
    lines = _csv_lines(path, what)
    if not lines:
        raise InputError("empty file (no header)", path=path)
    header = [h.strip() for h in lines[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", path=path,
                         field=missing[0])
    idx: dict[str, int] = {}
    for j, c in enumerate(header):
        idx.setdefault(c, j)
    records = []
    for line, rec in enumerate(lines[1:], start=2):
        if not rec or all(not x.strip() for x in rec):
            continue
        if len(rec) < len(header):
            raise InputError(f"line {line}: {len(rec)} fields, header has {len(header)}",
                             path=path)
        records.append((line, rec))
    return idx, records


def _is_float(x: str) -> bool:
    try:
        float(x)
        return True
    except ValueError:
        return x == ""


def parse_number(text: str, *, path: str | Path, line: int, column: str,
                 integer: bool = False, finite: bool = True) -> float | int:
    """One CSV cell as int or float; InputError naming the file, line and column.

    ``finite``: reject NaN and infinities (floats only).
    """
    text = text.strip()
    try:
        v = int(text) if integer else float(text)
    except (TypeError, ValueError):
        kind = "an integer" if integer else "a number"
        raise InputError(f"line {line}: {text!r} is not {kind}", path=path,
                         field=column) from None
    if finite and not integer and not math.isfinite(v):
        raise InputError(f"line {line}: not finite", path=path, field=column)
    return v
