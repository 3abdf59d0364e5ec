"""``poses.csv`` (``shared/capture-format.md``): write atomically, read back.

Columns: ``frame, marker_id, x_mm, y_mm, z_mm, rx, ry, rz, triangulation_error_mm,
cameras``. x/y/z: marker centre in the world frame (mm); rx ry rz: Rodrigues vector
of world_from_marker (radians); cameras joined with ``|``; one row per marker seen
in a frame (no row when not seen). A ground-truth ``gt/poses.csv`` (first 8
columns only) is read too: its error is NaN and its cameras empty. Extra columns
after the listed ones are ignored.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_csv
from opticnav.io.tables import parse_number, read_records

POSE_COLUMNS = ("frame", "marker_id", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz",
                "triangulation_error_mm", "cameras")
_REQUIRED = POSE_COLUMNS[:8]


@dataclass(frozen=True, eq=False)
class PoseRow:
    """One row of poses.csv."""

    frame: int
    marker_id: int
    world_from_marker: Rigid3
    triangulation_error_mm: float = float("nan")
    cameras: tuple[str, ...] = ()

    @property
    def position_mm(self) -> np.ndarray:
        return self.world_from_marker.t


def rows_from_results(results: Iterable) -> list[PoseRow]:
    """PoseRows from ``tracking.FrameResult`` objects (markers in id order)."""
    rows = []
    for fr in results:
        for mid in sorted(fr.markers):
            m = fr.markers[mid]
            rows.append(PoseRow(fr.frame, mid, m.world_from_marker, m.triangulation_error_mm,
                                tuple(m.cameras)))
    return rows


def write_poses(path: str | Path, rows: Iterable[PoseRow]) -> None:
    """Write poses.csv atomically (floats at round-trip precision; NaN error written ``nan``)."""
    out = []
    for r in rows:
        t = r.world_from_marker.t
        rv = r.world_from_marker.rvec
        out.append([int(r.frame), int(r.marker_id), float(t[0]), float(t[1]), float(t[2]),
                    float(rv[0]), float(rv[1]), float(rv[2]), float(r.triangulation_error_mm),
                    "|".join(r.cameras)])
    write_csv(path, POSE_COLUMNS, out)


def _num(text: str, path: Path, line: int, col: str, *, integer: bool = False):
    # the triangulation error may be NaN (a marker seen by one camera)
    return parse_number(text, path=path, line=line, column=col, integer=integer,
                        finite=col != "triangulation_error_mm")


def read_poses(path: str | Path) -> list[PoseRow]:
    """Read poses.csv (ours or a phantom's ground truth); InputError naming line and column."""
    path = Path(path)
    idx, records = read_records(path, required=_REQUIRED, what="poses file")
    rows = []
    for line, rec in records:
        frame = _num(rec[idx["frame"]], path, line, "frame", integer=True)
        mid = _num(rec[idx["marker_id"]], path, line, "marker_id", integer=True)
        t = [_num(rec[idx[c]], path, line, c) for c in ("x_mm", "y_mm", "z_mm")]
        rv = [_num(rec[idx[c]], path, line, c) for c in ("rx", "ry", "rz")]
        err = (_num(rec[idx["triangulation_error_mm"]], path, line,
                    "triangulation_error_mm")
               if "triangulation_error_mm" in idx and rec[idx["triangulation_error_mm"]]
               else float("nan"))
        cams = ()
        if "cameras" in idx and rec[idx["cameras"]].strip():
            cams = tuple(rec[idx["cameras"]].strip().split("|"))
        rows.append(PoseRow(frame, mid, Rigid3.from_rodrigues(np.array(rv), np.array(t)),
                            err, cams))
    return rows


def poses_by_frame(rows: Iterable[PoseRow]) -> dict[int, dict[int, PoseRow]]:
    """{frame: {marker_id: row}}."""
    out: dict[int, dict[int, PoseRow]] = {}
    for r in rows:
        out.setdefault(r.frame, {})[r.marker_id] = r
    return out
