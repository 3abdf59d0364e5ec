"""The study file of ``opticnav batch`` (``shared/capture-format.md``, "Study file").

``STUDY.csv``: a header, then one row per capture. Columns ``patient`` and ``capture`` are
required; ``region`` and ``gt`` (a phantom's gt folder) are optional; further columns are
carried into the study tables. Paths are relative to the study file or absolute.

A malformed study file is an ``InputError`` naming the file, the line and the field: a
missing column, an empty patient or capture, a patient name that is not a folder name, two
rows whose results would share a folder (``OUT/<patient>/<capture folder name>``). Whether
the captures exist is not checked here: a missing capture fails alone in the batch run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from opticnav.errors import InputError
from opticnav.io.tables import read_records

__all__ = ["StudyRow", "Study", "read_study", "RESERVED_NAMES"]

REQUIRED = ("patient", "capture")
#: names at the top of OUT that a patient folder must not take
RESERVED_NAMES = frozenset({"errors.csv", "report.html", "study_tables.json",
                            "study_tables.csv", "study_tests.csv"})


@dataclass(frozen=True)
class StudyRow:
    """One capture of the study: the file's line, the patient, the capture folder
    (absolute), its region ('' if none), its gt folder (absolute, or None) and the further
    columns (name -> value)."""

    line: int
    patient: str
    capture: Path
    region: str
    gt: Path | None
    extra: tuple[tuple[str, str], ...] = ()

    @property
    def name(self) -> str:
        """The capture's folder name: its results go to OUT/<patient>/<name>/."""
        return self.capture.name

    def carried(self, columns) -> dict[str, str]:
        """The values of the carried ``columns`` (region and the further ones)."""
        values = {"region": self.region, **dict(self.extra)}
        return {c: values.get(c, "") for c in columns}


@dataclass(frozen=True)
class Study:
    path: Path
    rows: tuple[StudyRow, ...]
    columns: tuple[str, ...]  # carried into the tables: region (if present), further columns

    @property
    def patients(self) -> list[str]:
        return list(dict.fromkeys(r.patient for r in self.rows))


def _path(text: str, base: Path) -> Path:
    p = Path(text).expanduser()
    return Path(os.path.abspath(p if p.is_absolute() else base / p))


def read_study(path: str | Path) -> Study:
    """Read and check a study file (module docstring)."""
    path = Path(path)
    idx, records = read_records(path, required=REQUIRED, what="study file")
    if not records:
        raise InputError("no captures: the study file has a header only", path=path)
    base = Path(os.path.abspath(path)).parent
    columns = tuple(c for c in idx if c and c not in ("patient", "capture", "gt"))
    rows: list[StudyRow] = []
    seen: dict[tuple[str, str], int] = {}
    for line, rec in records:
        def cell(name: str, rec=rec) -> str:
            return rec[idx[name]].strip() if name in idx else ""

        patient = cell("patient")
        if not patient:
            raise InputError(f"line {line}: empty patient", path=path, field="patient")
        if (patient in (".", "..") or patient.startswith(".") or "/" in patient
                or "\\" in patient or patient in RESERVED_NAMES):
            raise InputError(f"line {line}: {patient!r} cannot name a folder of the results "
                             "(no '/', no leading '.', not a name the batch writes in OUT)",
                             path=path, field="patient")
        cap_text = cell("capture")
        if not cap_text:
            raise InputError(f"line {line}: empty capture path", path=path, field="capture")
        capture = _path(cap_text, base)
        gt_text = cell("gt")
        gt = _path(gt_text, base) if gt_text else None
        key = (patient, capture.name)
        if key in seen:
            raise InputError(f"line {line}: patient {patient!r} already has a capture named "
                             f"{capture.name!r} (line {seen[key]}); their results would share "
                             f"OUT/{patient}/{capture.name}/", path=path, field="capture")
        seen[key] = line
        extra = tuple((c, cell(c)) for c in columns if c != "region")
        rows.append(StudyRow(line, patient, capture, cell("region"), gt, extra))
    return Study(path, tuple(rows), columns)
