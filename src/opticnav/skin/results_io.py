"""``features.csv`` (``shared/capture-format.md``): write it from pipeline results, read it back.

Columns, exactly and in this order: ``frame, pair, detector, x_mm, y_mm, z_mm,
triangulation_error_mm, inlier, u_a, v_a, u_b, v_b`` (``pair`` = ``camA|camB``; ``inlier``
1/0; u, v in the RAW images). Written atomically; with no features the file holds the
header only (an empty but valid table). Floats are written with repr precision, so
reading back gives the same numbers.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.io.atomic import csv_text, write_csv_text

__all__ = ["FEATURES_COLUMNS", "FeatureTable", "feature_rows", "feature_text",
           "write_features", "read_features"]

FEATURES_COLUMNS = ("frame", "pair", "detector", "x_mm", "y_mm", "z_mm",
                    "triangulation_error_mm", "inlier", "u_a", "v_a", "u_b", "v_b")


@dataclass(frozen=True, eq=False)
class FeatureTable:
    """features.csv as columns: frame (N,) int, pair (N,) str, detector (N,) str,
    xyz_mm (N, 3), triangulation_error_mm (N,), inlier (N,) bool, px_a (N, 2), px_b (N, 2)."""

    frame: np.ndarray
    pair: np.ndarray
    detector: np.ndarray
    xyz_mm: np.ndarray
    triangulation_error_mm: np.ndarray
    inlier: np.ndarray
    px_a: np.ndarray
    px_b: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, mask) -> FeatureTable:
        m = np.asarray(mask)
        return FeatureTable(self.frame[m], self.pair[m], self.detector[m], self.xyz_mm[m],
                            self.triangulation_error_mm[m], self.inlier[m], self.px_a[m],
                            self.px_b[m])


def feature_rows(results: Iterable) -> Iterable[list]:
    """Rows of features.csv from ``FrameResult`` objects (frame, detector, pair order)."""
    for fr in results:
        for det, dr in fr.detectors.items():
            for pr in dr.pairs:
                name = pr.name
                for k in range(len(pr)):
                    x, y, z = (float(v) for v in pr.points[k])
                    yield [int(fr.frame), name, det, x, y, z, float(pr.error_mm[k]),
                           int(bool(pr.inlier[k])), float(pr.px_a[k, 0]),
                           float(pr.px_a[k, 1]), float(pr.px_b[k, 0]), float(pr.px_b[k, 1])]


def feature_text(results: Iterable) -> tuple[int, str]:
    """(rows, text) of features.csv's rows of ``FrameResult`` objects, without the header
    (``io.atomic.csv_text``): the texts of consecutive frames, joined, are the text of all
    of them (a batch task formats its frame's rows on the worker)."""
    parts: list[list] = [[] for _ in FEATURES_COLUMNS]
    for fr in results:
        for det, dr in fr.detectors.items():
            for pr in dr.pairs:
                n = len(pr)
                pts = np.asarray(pr.points, dtype=np.float64).reshape(n, 3)
                pa = np.asarray(pr.px_a, dtype=np.float64).reshape(n, 2)
                pb = np.asarray(pr.px_b, dtype=np.float64).reshape(n, 2)
                for k, col in enumerate((
                        np.full(n, int(fr.frame), dtype=np.int64), [pr.name] * n, [det] * n,
                        pts[:, 0], pts[:, 1], pts[:, 2],
                        np.asarray(pr.error_mm, dtype=np.float64).reshape(n),
                        np.asarray(pr.inlier, dtype=bool).reshape(n).astype(np.int64),
                        pa[:, 0], pa[:, 1], pb[:, 0], pb[:, 1])):
                    parts[k].append(col)
    columns = [[v for c in p for v in c] if k in (1, 2)
               else np.concatenate(p) if p else np.zeros(0) for k, p in enumerate(parts)]
    return csv_text(FEATURES_COLUMNS, columns)


def write_features(path: str | Path, results: Iterable, *,
                   texts: Sequence[tuple[int, str]] | None = None) -> int:
    """Write features.csv atomically from ``FrameResult`` objects; returns the row count.
    The rows of ``feature_rows``, written column by column (a study frame has ~10^4-10^5);
    ``texts``: the results' ``feature_text``, already made (per frame, in their order)."""
    if texts is None:
        texts = [feature_text(results)]
    write_csv_text(path, FEATURES_COLUMNS, [t for _, t in texts])
    return sum(n for n, _ in texts)


def _float(s: str, path, line: int, col: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise InputError(f"line {line}: {s!r} is not a number", path=path, field=col) from None
    if not math.isfinite(v):
        raise InputError(f"line {line}: {s!r} is not finite", path=path, field=col)
    return v


def read_features(path: str | Path) -> FeatureTable:
    """Read features.csv (extra columns after the contract's are allowed and ignored)."""
    path = Path(path)
    try:
        f = open(path, newline="", encoding="utf-8")
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path=path) from None
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header[:len(FEATURES_COLUMNS)]) != FEATURES_COLUMNS:
            raise InputError(f"expected the header {','.join(FEATURES_COLUMNS)}, got "
                             f"{','.join(header or [])!r}", path=path)
        frame, pair, det, num, inl = [], [], [], [], []
        for line, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) < len(FEATURES_COLUMNS):
                raise InputError(f"line {line}: expected {len(FEATURES_COLUMNS)} columns, got "
                                 f"{len(row)}", path=path)
            try:
                frame.append(int(row[0]))
            except ValueError:
                raise InputError(f"line {line}: {row[0]!r} is not an integer", path=path,
                                 field="frame") from None
            if row[1].count("|") != 1:
                raise InputError(f"line {line}: pair {row[1]!r} is not camA|camB", path=path,
                                 field="pair")
            pair.append(row[1])
            det.append(row[2])
            if row[7] not in ("0", "1"):
                raise InputError(f"line {line}: inlier {row[7]!r} is not 0 or 1", path=path,
                                 field="inlier")
            inl.append(row[7] == "1")
            num.append([_float(row[i], path, line, FEATURES_COLUMNS[i])
                        for i in (3, 4, 5, 6, 8, 9, 10, 11)])
    a = np.asarray(num, np.float64).reshape(-1, 8)
    return FeatureTable(np.asarray(frame, np.int64), np.asarray(pair, dtype=str),
                        np.asarray(det, dtype=str), a[:, 0:3], a[:, 3],
                        np.asarray(inl, bool), a[:, 4:6], a[:, 6:8])
